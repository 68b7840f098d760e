"""Level-by-level tree recursions shared by kinematics and dynamics.

The skeleton is expanded into *nodes*: one per joint (a body with several joints becomes a chain
of nodes, the last one carrying the body's mass) and one per jointless body (welded). Nodes are
grouped by depth into a padded ``(L levels, W slots)`` layout.

Two kinds of work are separated:

- what a joint does *relative to the frame before it* (its transform, its motion subspace and
  the bias acceleration in that frame) depends only on its own coordinates: it is computed for
  all nodes at once, one ``vmap`` per joint kind (one call per CustomJoint);
- what is sequential along the tree (composing world poses, transporting velocities,
  accelerations and wrenches) is the same arithmetic for every joint kind: it is one
  ``lax.scan`` over the levels, outward then inward, every level processing its ``W`` slots at
  once (the first level, usually a six-speed floating base, runs on its own so that the other
  levels' motion subspaces need only as many rows as their widest joint). Inside the loop
  every quantity is a tuple of per-component ``(W,)`` arrays (structure of arrays), so all
  arithmetic is elementwise; parents are read by a gather over the ``W`` slots and children's
  wrenches summed into their parents by a segment sum.

The traced program therefore has the size of one level plus one call per joint kind, whatever
the depth of the model: compilation takes seconds, and so does that of its gradient (the
transposed scan). Padded slots carry zero mass and a zero motion subspace and contribute
nothing. Calls outside ``jit`` run one jitted program per skeleton layout.

Spatial quantities of a node are in world orientation at the node's frame origin:
``w`` angular velocity, ``v`` velocity of the body point at the origin, ``alpha`` angular
acceleration, ``a`` spatial linear acceleration at the origin (classical minus w x v).
"""

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from . import spatial as sp
from ._xla import classic_emitter_options, filter_jit_with_options


@dataclass(frozen=True)
class KindGroup:
    """Joints computed by one vmapped call: same kind (or one CustomJoint)."""

    joints: tuple[int, ...]  # joint indices
    slots: np.ndarray  # flat slot (level * W + position) of each joint's node
    q_idx: np.ndarray  # (k, nq) indices into q
    v_idx: np.ndarray  # (k, nv) indices into qd
    stackable: bool


@dataclass(frozen=True)
class Plan:
    """Static layout of the expanded tree on ``nlevel`` x ``width`` slots."""

    nlevel: int
    width: int
    nv_max: int  # speeds of the widest joint (rows of each slot's motion subspace)
    parent_slot: np.ndarray  # (L, W) position of each slot's parent in the level before
    sub_rows: tuple[int, int]  # subspace rows of the first level and of the others
    offset_body: np.ndarray  # (L*W,) body whose fixed offset the slot applies (nbody: none)
    mass_body: np.ndarray  # (L*W,) body whose inertia the slot carries (nbody: none)
    groups: tuple[KindGroup, ...]
    group_rows: np.ndarray  # (L*W,) row of each slot in the stacked group results (last: none)
    slot_v_idx: np.ndarray  # (L*W*nv_max,) index into [qd, 0] of each slot speed
    dof_slot: np.ndarray  # (nv,) slot of each speed's node
    dof_sub: np.ndarray  # (nv,) index of each speed in the flattened subspace parts
    node_slot: np.ndarray  # (nnode,) slot of each node
    node_parent: np.ndarray  # (nnode,) parent node (-1: world)
    body_slot: np.ndarray  # (nbody,) slot of each body's mass-carrying node


_PLANS: dict = {}


def plan(skel) -> Plan:
    """Build (and cache by static structure) the padded level plan of a skeleton."""
    kinds = tuple((type(j), j.nq, j.nv) for j in skel.joints)
    key = (skel.parent, skel.joint_body, kinds)
    hit = _PLANS.get(key)
    if hit is not None:
        return hit
    nbody = skel.nbody
    node_body, node_joint, node_parent, first = [], [], [], []
    body_last = np.zeros(nbody, dtype=int)
    for b in range(nbody):
        par_node = -1 if skel.parent[b] < 0 else int(body_last[skel.parent[b]])
        js = skel.body_joints[b] or (-1,)
        for k, j in enumerate(js):
            node_body.append(b)
            node_joint.append(j)
            node_parent.append(par_node)
            first.append(k == 0)
            par_node = len(node_body) - 1
        body_last[b] = par_node
    n = len(node_body)
    depth = np.zeros(n, dtype=int)
    for i in range(n):
        depth[i] = 0 if node_parent[i] < 0 else depth[node_parent[i]] + 1
    L = int(depth.max()) + 1 if n else 0
    level_size = tuple(int((depth == d).sum()) for d in range(L))
    W = max(level_size, default=1)
    node_pos = np.zeros(n, dtype=int)
    for d in range(L):
        for p, i in enumerate([i for i in range(n) if depth[i] == d]):
            node_pos[i] = p
    node_slot = depth * W + node_pos
    nslot = L * W
    parent_slot = np.zeros((L, W), dtype=int)
    offset_body = np.full(nslot, nbody)
    mass_body = np.full(nslot, nbody)
    for i in range(n):
        par = node_parent[i]
        # the carry before level 0 is the world frame, held in every slot
        parent_slot[depth[i], node_pos[i]] = node_pos[par] if par >= 0 else 0
        j = node_joint[i]
        # a free joint's coordinates are the world pose itself: no body offset before it
        if first[i] and not (j >= 0 and skel.joints[j].kind == "free"):
            offset_body[node_slot[i]] = node_body[i]
        if body_last[node_body[i]] == i:
            mass_body[node_slot[i]] = node_body[i]
    joint_node = {node_joint[i]: i for i in range(n) if node_joint[i] >= 0}
    q_sl, v_sl = skel.q_slices, skel.v_slices
    by_kind: dict = {}
    for j, jt in enumerate(skel.joints):
        gk = (jt.kind, 0) if jt.kind in ("hinge", "slide", "ball", "free") else ("custom", j)
        by_kind.setdefault(gk, []).append(j)
    groups, rows = [], np.full(nslot, -1)
    row = 0
    for gk, js in by_kind.items():
        slots = np.array([node_slot[joint_node[j]] for j in js])
        q_idx = np.array([np.arange(q_sl[j][0], q_sl[j][0] + q_sl[j][1]) for j in js])
        v_idx = np.array([np.arange(v_sl[j][0], v_sl[j][0] + v_sl[j][1]) for j in js])
        groups.append(KindGroup(tuple(js), slots, q_idx, v_idx, gk[0] != "custom"))
        rows[slots] = np.arange(row, row + len(js))
        row += len(js)
    group_rows = np.where(rows < 0, row, rows)  # `row`: the identity row appended last
    nv_max = max((jt.nv for jt in skel.joints), default=1)
    slot_v_idx = np.full((nslot, nv_max), skel.nv)
    level_nv = [
        max(
            [
                skel.joints[node_joint[i]].nv
                for i in range(n)
                if depth[i] == d and node_joint[i] >= 0
            ]
            or [0]
        )
        for d in range(L)
    ]
    # the first level (the floating base) and the others keep subspaces of their own widths
    nv0, nv1 = (level_nv or [0])[0], max(level_nv[1:], default=0)
    dof_slot = np.zeros(skel.nv, dtype=int)
    dof_sub = np.zeros(skel.nv, dtype=int)
    for j in range(len(skel.joints)):
        s = node_slot[joint_node[j]]
        for e in range(v_sl[j][1]):
            a = v_sl[j][0] + e
            slot_v_idx[s, e] = a
            dof_slot[a] = s
            lv, pos = divmod(int(s), W)
            dof_sub[a] = pos * nv0 + e if lv == 0 else W * nv0 + (s - W) * nv1 + e
    out = Plan(
        nlevel=L,
        width=W,
        nv_max=nv_max,
        parent_slot=parent_slot,
        sub_rows=(nv0, nv1),
        offset_body=offset_body,
        mass_body=mass_body,
        groups=tuple(groups),
        group_rows=group_rows,
        slot_v_idx=slot_v_idx.reshape(-1),
        dof_slot=dof_slot,
        dof_sub=dof_sub,
        node_slot=node_slot,
        node_parent=np.array(node_parent, dtype=int),
        body_slot=node_slot[body_last],
    )
    _PLANS[key] = out
    return out


def _take(x, idx):
    """Static-index take along axis 0 (slices when the indices are a contiguous run)."""
    idx = np.asarray(idx)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return x[int(idx[0]) : int(idx[0]) + idx.size]
    # int32: under ``jax.enable_x64(False)`` an int64 index fails inside a jitted trace
    return x[idx.astype(np.int32)]


def _stack_joints(joints):
    """Stack same-kind joints into one Module with a leading axis on every array leaf."""
    if len(joints) == 1:
        return jax.tree_util.tree_map(lambda x: x[None], joints[0])
    treedef = jax.tree_util.tree_structure(joints[0])
    leaves = [jax.tree_util.tree_leaves(j) for j in joints]
    return jax.tree_util.tree_unflatten(
        treedef, [jnp.stack(xs) for xs in zip(*leaves, strict=True)]
    )


_roll1 = sp._roll1
_roll2 = sp._roll2


def _usum(x, axis):
    """Sum over a short axis as a chain of adds of slices.

    XLA:CPU lowers a reduction to a loop that costs ~10 ns per element; adds of slices fuse
    with their producers and consumers into one elementwise loop.
    """
    axis = axis % x.ndim
    n = x.shape[axis]
    if n > 16:
        return x.sum(axis)
    parts = [jax.lax.index_in_dim(x, k, axis, keepdims=False) for k in range(n)]
    out = parts[0]
    for t in parts[1:]:
        out = out + t
    return out


def _v_matvec(R, v):
    """Batched (..., 3, 3) @ (..., 3) as multiplies and adds (no dot/TF32, no reduction)."""
    return _usum(R * v[..., None, :], -1)


def _v_matmul(A, B):
    return _usum(A[..., :, :, None] * B[..., None, :, :], -2)


def _v_cross(a, b):
    return _roll1(a) * _roll2(b) - _roll2(a) * _roll1(b)


class TreeState:
    """Outputs of the outward recursion, kept as structure-of-arrays on the padded slots.

    ``soa[name]`` is a tuple of (L, W) component arrays for ``"R"`` (9, row-major), ``"p"``
    and, when computed, ``"w"``, ``"v"``, ``"alpha"``, ``"a"`` (3 each). The motion subspace
    is kept per part (the first level and the others have their own number of rows):
    ``subspace`` is a list of (levels, rows ``ang``, rows ``lin``), each row a 3-tuple of
    (levels, W) arrays. :meth:`rows`, :meth:`body_array` and :meth:`dof_array` assemble
    ordinary arrays.
    """

    def __init__(self, soa, subspace):
        self.soa = soa
        self.subspace = subspace

    def rows(self, name: str, slots) -> jnp.ndarray:
        """``name`` at the flat slots ``slots``: (n, 3) or (n, 3, 3) for ``"R"``."""
        comps = [_take(c.reshape(-1), slots) for c in self.soa[name]]
        out = jnp.stack(comps, -1)
        return out.reshape(out.shape[:-1] + (3, 3)) if name == "R" else out

    def body_array(self, pl: "Plan", name: str):
        """A per-node quantity at each body's mass-carrying node: (nbody, ...)."""
        return self.rows(name, pl.body_slot)

    def dof_array(self, pl: "Plan", name: str):
        """Subspace rows (``"ang"``/``"lin"``) of every speed in qvel order: (nv, 3)."""
        k = 1 if name == "ang" else 2
        flat = []
        for part in self.subspace:
            rows = part[k]
            if rows:
                # (levels, W, nrow) per component, flattened slot-major
                flat.append(jnp.stack([jnp.stack([r[c] for r in rows], -1) for c in range(3)], -1))
        parts = [f.reshape(-1, 3) for f in flat]
        return _take(jnp.concatenate(parts), pl.dof_sub)


def slot_rows(pl: "Plan", x, idx):
    """Rows of a padded (L, W, ...) array at the flat slots ``idx``."""
    return _take(x.reshape((-1,) + x.shape[2:]), idx)


def soa_rows(comps, slots):
    """Stack (L, W) components at flat slots into (n, ncomp)."""
    return jnp.stack([_take(c.reshape(-1), slots) for c in comps], -1)


def _joint_locals(skel, pl: Plan, q, qd, want_motion, dtype):
    """Every joint's transform (and subspace, bias) relative to the frame before it.

    Returns padded (L, W, ...) arrays: rotation, translation, and with ``want_motion`` the
    subspace ``ang``/``lin`` (nv_max rows, at the frame after the joint) and the bias (6,).
    Slots without a joint hold the identity and zeros.
    """
    eye = jnp.eye(3, dtype=dtype)
    zero3 = jnp.zeros(3, dtype)
    Rs, ps, angs, lins, biases = [], [], [], [], []
    nvm = pl.nv_max
    for g in pl.groups:
        jq = q[g.q_idx.astype(np.int32)]
        jqd = qd[g.v_idx.astype(np.int32)] if qd is not None else jnp.zeros(g.v_idx.shape, dtype)
        k = len(g.joints)

        def local(jt, qq, qv, want=want_motion):
            Ra, pa = jt.frame(qq, eye, zero3)
            if not want:
                return Ra, pa
            ang, lin, bias = jt.motion(qq, qv, eye, zero3, Ra, pa, pa)
            if bias is None:
                bias = jnp.zeros(6, dtype)
            return Ra, pa, ang, lin, bias

        if g.stackable:
            out = jax.vmap(local)(_stack_joints([skel.joints[j] for j in g.joints]), jq, jqd)
        else:
            out = jax.tree_util.tree_map(
                lambda x: x[None], local(skel.joints[g.joints[0]], jq[0], jqd[0])
            )
        Rs.append(out[0].astype(dtype))
        ps.append(out[1].astype(dtype))
        if want_motion:
            pad = ((0, 0), (0, nvm - out[2].shape[1]), (0, 0))
            angs.append(jnp.pad(out[2].astype(dtype), pad))
            lins.append(jnp.pad(out[3].astype(dtype), pad))
            biases.append(out[4].astype(dtype).reshape(k, 6))
    L, W = pl.nlevel, pl.width
    shape = (L, W)
    R = _take(jnp.concatenate(Rs + [eye[None]]), pl.group_rows).reshape(shape + (3, 3))
    p = _take(jnp.concatenate(ps + [zero3[None]]), pl.group_rows).reshape(shape + (3,))
    if not want_motion:
        return R, p, None, None, None
    z = jnp.zeros((1, nvm, 3), dtype)
    ang = _take(jnp.concatenate(angs + [z]), pl.group_rows).reshape(shape + (nvm, 3))
    lin = _take(jnp.concatenate(lins + [z]), pl.group_rows).reshape(shape + (nvm, 3))
    bias = _take(jnp.concatenate(biases + [jnp.zeros((1, 6), dtype)]), pl.group_rows)
    return R, p, ang, lin, bias.reshape(shape + (6,))


def _offsets(skel, pl: Plan, dtype):
    """Each slot's fixed body offset (rotation, translation); the identity where none."""
    R0 = jax.vmap(sp.quat_to_matrix)(skel.body_quat).astype(dtype)
    R0 = jnp.concatenate([R0, jnp.eye(3, dtype=dtype)[None]])
    p0 = jnp.concatenate([skel.body_pos.astype(dtype), jnp.zeros((1, 3), dtype)])
    shape = (pl.nlevel, pl.width)
    return _take(R0, pl.offset_body).reshape(shape + (3, 3)), _take(p0, pl.offset_body).reshape(
        shape + (3,)
    )


# Structure-of-arrays algebra for the scan bodies: a 3-vector is a tuple of 3 arrays, a 3x3
# matrix a row-major tuple of 9; every operation is elementwise over the slots (and, under
# vmap, the frames), so neither the loop nor its transpose contains reductions or reshapes.


def _mv(A, v):
    return tuple(A[3 * i] * v[0] + A[3 * i + 1] * v[1] + A[3 * i + 2] * v[2] for i in range(3))


def _mtv(A, v):
    return tuple(A[i] * v[0] + A[3 + i] * v[1] + A[6 + i] * v[2] for i in range(3))


def _mm(A, B):
    return tuple(
        A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j]
        for i in range(3)
        for j in range(3)
    )


def _cr(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _add(*vs):
    return tuple(sum(c[1:], c[0]) for c in zip(*vs, strict=True))


def _sub(a, b):
    return tuple(x - y for x, y in zip(a, b, strict=True))


def _scale(s, a):
    return tuple(s * x for x in a)


def _lincomb(cs, vs, like):
    """sum_e cs[e] vs[e] (3-vectors), zeros shaped like ``like`` when there are none."""
    if not vs:
        return tuple(jnp.zeros_like(like[0]) for _ in range(3))
    return _add(*[_scale(c, v) for c, v in zip(cs, vs, strict=True)])


def _comps(x, n):
    """Split the trailing axis (or axes, flattened) of ``x`` into a tuple of ``n`` arrays."""
    flat = x.reshape(x.shape[: x.ndim - (2 if n == 9 else 1)] + (n,))
    return tuple(flat[..., k] for k in range(n))


def _gather(t, idx):
    return tuple(c[idx] for c in t)


def _fwd_step(want_S, want_vel, want_acc, nvm):
    """One level of the outward recursion on SoA slot arrays."""

    def step(carry, x):
        idx = x["idx"]
        R_par, p_par = _gather(carry["R"], idx), _gather(carry["p"], idx)
        R_b = _mm(R_par, x["R0"])
        p_b = _add(p_par, _mv(R_par, x["p0"]))
        R = _mm(R_b, x["Rl"])
        p = _add(p_b, _mv(R_b, x["pl"]))
        new = dict(R=R, p=p)
        out = dict(R=R, p=p)
        if want_S:
            ang = [_mv(R_b, x["ang"][e]) for e in range(nvm)]
            lin = [_mv(R_b, x["lin"][e]) for e in range(nvm)]
            out["ang"], out["lin"] = ang, lin
        if want_vel:
            d = _sub(p, p_par)
            w_b = _gather(carry["w"], idx)
            v_b = _add(_gather(carry["v"], idx), _cr(w_b, d))
            qd = x["qd"]
            vj_ang = _lincomb(qd, ang, p)
            vj_lin = _lincomb(qd, lin, p)
            new["w"] = out["w"] = _add(w_b, vj_ang)
            new["v"] = out["v"] = _add(v_b, vj_lin)
        if want_acc:
            al_b = _gather(carry["alpha"], idx)
            a_b = _add(_gather(carry["a"], idx), _cr(al_b, d))
            qdd = x["qdd"]
            new["alpha"] = out["alpha"] = _add(
                al_b,
                _lincomb(qdd, ang, p),
                _cr(w_b, vj_ang),
                _mv(R_b, x["bias"][:3]),
            )
            new["a"] = out["a"] = _add(
                a_b,
                _lincomb(qdd, lin, p),
                _cr(w_b, vj_lin),
                _cr(v_b, vj_ang),
                _mv(R_b, x["bias"][3:]),
            )
        return new, out

    return step


def forward(skel, q, qd=None, qdd=None, subspace=False) -> tuple[Plan, TreeState]:
    """Outward recursion: node poses; motion subspaces, velocities, accelerations when asked.

    The outward pass of the recursive Newton-Euler algorithm (Featherstone 2008, Table 5.1):
    the first level (usually the floating base, six speeds) on its own, the others as one scan
    whose subspaces have as many rows as the widest joint below the first level.
    ``subspace``: also return the world motion subspaces (implied by ``qd``).
    """
    pl = plan(skel)
    soa, sub = _forward_arrays(skel, q, qd, qdd, subspace)
    levels = [(0, 1), (1, pl.nlevel)]
    subspace = [(lv,) + part for lv, part in zip(levels, sub, strict=False)]
    return pl, TreeState(soa, subspace)


@functools.partial(filter_jit_with_options, options=classic_emitter_options)
def _forward_arrays(skel, q, qd, qdd, subspace):
    """The arrays of :func:`forward`, jitted.

    Outside ``jit``, a call compiles one program per skeleton layout instead of running (and
    compiling) hundreds of small operations; inside ``jit`` it is inlined.
    """
    pl = plan(skel)
    dtype = jnp.result_type(q, skel.body_pos)
    want_vel = qd is not None
    want_acc = qdd is not None
    want_S = subspace or want_vel
    L, W, nvm = pl.nlevel, pl.width, pl.nv_max
    Rl, pl_, ang_l, lin_l, bias_l = _joint_locals(skel, pl, q, qd, want_S, dtype)
    R0, p0 = _offsets(skel, pl, dtype)
    xs = dict(
        idx=jnp.asarray(pl.parent_slot, jnp.int32),
        R0=_comps(R0, 9),
        p0=_comps(p0, 3),
        Rl=_comps(Rl, 9),
        pl=_comps(pl_, 3),
    )
    if want_S:
        xs["ang"] = [_comps(ang_l[:, :, e], 3) for e in range(nvm)]
        xs["lin"] = [_comps(lin_l[:, :, e], 3) for e in range(nvm)]
    for name, val in (("qd", qd), ("qdd", qdd)):
        if val is not None:
            flat = jnp.concatenate([val.astype(dtype), jnp.zeros(1, dtype)])
            slots = _take(flat, pl.slot_v_idx).reshape(L, W, nvm)
            xs[name] = [slots[:, :, e] for e in range(nvm)]
    if want_acc:
        xs["bias"] = _comps(bias_l, 6)
    nv0, nv1 = pl.sub_rows if want_S else (0, 0)
    return _outward(xs, W, L, nv0, nv1, want_S, want_vel, want_acc)


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5, 6, 7))
def _outward(xs, W, L, nv0, nv1, want_S, want_vel, want_acc):
    """The outward recursion on SoA slot arrays: the first level, then a scan over the others.

    Jitted so that calls outside ``jit`` compile it once per layout instead of once per call;
    inside ``jit`` it is inlined.
    """
    dtype = xs["p0"][0].dtype
    z = jnp.zeros(W, dtype)
    one = jnp.ones(W, dtype)
    carry = dict(R=(one, z, z, z, one, z, z, z, one), p=(z, z, z))
    if want_vel:
        carry.update(w=(z, z, z), v=(z, z, z))
    if want_acc:
        carry.update(alpha=(z, z, z), a=(z, z, z))

    def rows(tree, lo, hi, ne):
        """Levels lo:hi of the xs, the subspace rows cut to ``ne``."""
        out = jax.tree_util.tree_map(lambda x: x[lo:hi], tree)
        for k in ("ang", "lin", "qd", "qdd"):
            if k in out:
                out[k] = out[k][:ne]
        return out

    first = jax.tree_util.tree_map(lambda x: x[0], rows(xs, 0, 1, nv0))
    carry, out0 = _fwd_step(want_S, want_vel, want_acc, nv0)(carry, first)
    outs = [jax.tree_util.tree_map(lambda x: x[None], out0)]
    if L > 1:
        _, out1 = jax.lax.scan(
            _fwd_step(want_S, want_vel, want_acc, nv1), carry, rows(xs, 1, L, nv1)
        )
        outs.append(out1)
    names = ["R", "p"] + (["w", "v"] if want_vel else []) + (["alpha", "a"] if want_acc else [])
    soa = {
        k: tuple(jnp.concatenate([o[k][c] for o in outs]) for c in range(len(out0[k])))
        for k in names
    }
    sub = [(o["ang"], o["lin"]) for o in outs] if want_S else []
    return soa, sub


def body_poses(skel, q):
    """World rotation (nbody, 3, 3) and origin (nbody, 3) of every body."""
    pl, st = forward(skel, q)
    return st.body_array(pl, "R"), st.body_array(pl, "p")


def slot_mass_arrays(skel, pl: Plan):
    """Mass (L, W), CoM (L, W, 3) and inertia (L, W, 3, 3) carried by each slot (or zero)."""
    dtype = skel.mass.dtype
    m = jnp.concatenate([skel.mass, jnp.zeros(1, dtype)])
    c = jnp.concatenate([skel.com, jnp.zeros((1, 3), skel.com.dtype)])
    J = jnp.concatenate([skel.inertia, jnp.zeros((1, 3, 3), skel.inertia.dtype)])
    shape = (pl.nlevel, pl.width)
    return (
        _take(m, pl.mass_body).reshape(shape),
        _take(c, pl.mass_body).reshape(shape + (3,)),
        _take(J, pl.mass_body).reshape(shape + (3, 3)),
    )


def backward(skel, pl: Plan, st: TreeState, loads, gravity):
    """Inward recursion: wrench transmitted into every node from its parent, at the node origin.

    Returns forces F and moments N as 3-tuples of (L, W) arrays.
    """
    dtype = st.soa["p"][0].dtype
    L, W = pl.nlevel, pl.width
    m, c, J = slot_mass_arrays(skel, pl)
    fe = jnp.zeros((L * W, 3), dtype)
    ne = jnp.zeros((L * W, 3), dtype)
    if loads is not None and len(loads.body):
        idx = pl.body_slot[np.asarray(loads.body, dtype=int)].astype(np.int32)
        force = loads.force.astype(dtype)
        p_at = soa_rows(st.soa["p"], idx)
        fe = fe.at[idx].add(force)
        ne = ne.at[idx].add(loads.moment.astype(dtype) + _v_cross(loads.point - p_at, force))
    cidx = np.zeros((L, W), dtype=int)
    cidx[:-1] = pl.parent_slot[1:]
    xs = dict(
        cidx=jnp.asarray(cidx, jnp.int32),
        m=m.astype(dtype),
        c=_comps(c.astype(dtype), 3),
        J=_comps(J.astype(dtype), 9),
        R=st.soa["R"],
        p=st.soa["p"],
        w=st.soa["w"],
        v=st.soa["v"],
        al=st.soa["alpha"],
        a=st.soa["a"],
        fe=_comps(fe.reshape(L, W, 3), 3),
        ne=_comps(ne.reshape(L, W, 3), 3),
    )
    return _inward(xs, gravity.astype(dtype))


@jax.jit
def _inward(xs, gravity):
    """The inward recursion as one reverse scan (jitted for the reason given at _outward)."""
    W = xs["m"].shape[1]
    g = tuple(gravity[k] for k in range(3))

    def step(carry, x):
        R, w, al, Jm = x["R"], x["w"], x["al"], x["J"]
        r = _mv(R, x["c"])
        v_c = _add(x["v"], _cr(w, r))
        a_c = _add(x["a"], _cr(al, r), _cr(w, v_c))
        f = _scale(x["m"], _sub(a_c, g))
        w_b = _mtv(R, w)
        al_b = _mtv(R, al)
        n = _mv(R, _add(_mv(Jm, al_b), _cr(w_b, _mv(Jm, w_b))))
        n = _sub(_add(n, _cr(r, f)), x["ne"])
        f = _sub(f, x["fe"])
        Fc, Nc, pc = carry
        ci = x["cidx"]
        d = _sub(pc, _gather(x["p"], ci))
        Nd = _add(Nc, _cr(d, Fc))
        f = tuple(
            fk + jax.ops.segment_sum(Fk, ci, num_segments=W) for fk, Fk in zip(f, Fc, strict=True)
        )
        n = tuple(
            nk + jax.ops.segment_sum(Nk, ci, num_segments=W) for nk, Nk in zip(n, Nd, strict=True)
        )
        return (f, n, x["p"]), (f, n)

    z = jnp.zeros(W, gravity.dtype)
    zv = (z, z, z)
    _, (F, N) = jax.lax.scan(step, (zv, zv, zv), xs, reverse=True)
    return F, N


def project_tau(skel, pl: Plan, st: TreeState, F, N, dtype):
    """Generalised forces tau_k = S_k . (N, F) in qvel order."""
    if skel.nv == 0:
        return jnp.zeros((0,), dtype)
    parts = []
    for (lo, hi), ang, lin in st.subspace:
        if not ang:
            continue
        Fp = [c[lo:hi] for c in F]
        Np = [c[lo:hi] for c in N]
        t = [sum(ang[e][k] * Np[k] + lin[e][k] * Fp[k] for k in range(3)) for e in range(len(ang))]
        parts.append(jnp.stack(t, -1).reshape(-1))
    return _take(jnp.concatenate(parts), pl.dof_sub)
