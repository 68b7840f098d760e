"""Inverse dynamics unrolled to scalar arithmetic, for skeletons of closed-form joints.

The recursive Newton-Euler algorithm of :mod:`jaxbio.dynamics` (same conventions, same
outputs), written as one Python loop over the bodies and their joints that runs at trace time.
Every 3-vector is a tuple of three scalars and every rotation a tuple of nine (row-major), and
all products are written out by hand: the traced program has no gathers, no concatenations in
the recursion and no dot products. Under ``jax.vmap`` over frames every scalar becomes a
``(batch,)`` array, so the whole computation is one elementwise program over the batch that
XLA fuses and vectorises.

Skeleton parameters that are concrete (not traced: the usual case of a skeleton closed over by
``jax.jit``) are folded at trace time: products with exact zeros and ones of the model (axis
components, identity body orientations, zero offsets...) are not emitted. Traced parameters
(gradients with respect to the skeleton, a skeleton passed as a ``jit`` argument) take the
general path, with the same results up to round-off.

Only :class:`~jaxbio.joints.Hinge`, :class:`~jaxbio.joints.Slide`,
:class:`~jaxbio.joints.Ball` and :class:`~jaxbio.joints.Free` joints are supported;
:func:`supports` says whether a skeleton qualifies and :func:`rnea` raises
``NotImplementedError`` otherwise (callers fall back to the level-vectorised recursions).
"""

import os
from functools import reduce

import jax
import jax.numpy as jnp
import numpy as np

from .joints import Ball, Free, Hinge, Slide
from .loads import ExternalLoads

_SUPPORTED = (Hinge, Slide, Ball, Free)

# A scalar is a Python float (a folded constant of the model) or a 0-d JAX array.
Scalar = float | jax.Array
Vec = tuple[Scalar, Scalar, Scalar]
Mat = tuple[Scalar, Scalar, Scalar, Scalar, Scalar, Scalar, Scalar, Scalar, Scalar]

_ZERO: Vec = (0.0, 0.0, 0.0)
_EYE: Mat = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def supports(skel) -> bool:
    """Whether every joint of ``skel`` is a Hinge, Slide, Ball or Free joint."""
    return all(type(j) in _SUPPORTED for j in skel.joints)


def traced_parameters(skel) -> bool:
    """Whether any array of ``skel`` is traced (a ``jit`` argument, differentiated, vmapped)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(skel))


MIN_BATCH = 32
"""Smallest ``vmap`` batch for which ``method="auto"`` picks the unrolled engine (a batch of a
few frames is a program of near-scalar loops, which compiles for minutes)."""


def batched(x) -> bool:
    """Whether ``x`` is mapped over by ``jax.vmap`` (>= MIN_BATCH frames), not differentiated.

    The unrolled program pays off when every scalar is a vector over frames: a single-frame
    program of scalars compiles much slower than the level-vectorised one, and so, for now,
    does its gradient (the materialisation points of :func:`_stage` do not carry over to the
    transposed program).
    """
    try:
        from jax._src.interpreters.batching import BatchTracer
    except ImportError:  # pragma: no cover - internal layout of another JAX version
        return False
    found = False
    while isinstance(x, jax.core.Tracer):
        if isinstance(x, BatchTracer):
            bdim = x.batch_dim
            if not isinstance(bdim, int) or x.val.shape[bdim] < MIN_BATCH:
                return False
            found, x = True, x.val
        elif hasattr(x, "primal") or hasattr(x, "tangent"):
            return False  # forward or reverse mode differentiation
        else:
            break
    return found


# ---------------------------------------------------------------- scalar algebra with folding


def _const(x) -> bool:
    return type(x) is float


def _mul(a: Scalar, b: Scalar) -> Scalar:
    if _const(a):
        if a == 0.0:
            return 0.0
        if a == 1.0:
            return b
        if _const(b):
            return a * b
        if a == -1.0:
            return -b
        return a * b
    if _const(b):
        if b == 0.0:
            return 0.0
        if b == 1.0:
            return a
        if b == -1.0:
            return -a
    return a * b


def _add(a: Scalar, b: Scalar) -> Scalar:
    if _const(a) and a == 0.0:
        return b
    if _const(b) and b == 0.0:
        return a
    return a + b


def _sub(a: Scalar, b: Scalar) -> Scalar:
    if _const(b) and b == 0.0:
        return a
    if _const(a) and a == 0.0:
        return -b
    return a - b


def _sum(terms) -> Scalar:
    return reduce(_add, terms, 0.0)


def _vadd(a: Vec, b: Vec) -> Vec:
    return (_add(a[0], b[0]), _add(a[1], b[1]), _add(a[2], b[2]))


def _vsub(a: Vec, b: Vec) -> Vec:
    return (_sub(a[0], b[0]), _sub(a[1], b[1]), _sub(a[2], b[2]))


def _vscale(s: Scalar, a: Vec) -> Vec:
    return (_mul(s, a[0]), _mul(s, a[1]), _mul(s, a[2]))


def _dot(a: Vec, b: Vec) -> Scalar:
    return _sum((_mul(a[0], b[0]), _mul(a[1], b[1]), _mul(a[2], b[2])))


def _cross(a: Vec, b: Vec) -> Vec:
    return (
        _sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
        _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
        _sub(_mul(a[0], b[1]), _mul(a[1], b[0])),
    )


def _mv(R: Mat, v: Vec) -> Vec:
    """R v."""
    return (_dot(R[0:3], v), _dot(R[3:6], v), _dot(R[6:9], v))


def _mtv(R: Mat, v: Vec) -> Vec:
    """R^T v."""
    return (_dot(R[0::3], v), _dot(R[1::3], v), _dot(R[2::3], v))


def _mm(A: Mat, B: Mat) -> Mat:
    """A B."""
    cols = (B[0::3], B[1::3], B[2::3])
    return tuple(_dot(A[3 * i : 3 * i + 3], cols[k]) for i in range(3) for k in range(3))


def _col(R: Mat, k: int) -> Vec:
    return (R[k], R[3 + k], R[6 + k])


def _quat_mat(w: Scalar, x: Scalar, y: Scalar, z: Scalar) -> Mat:
    """Rotation of a (not necessarily unit) quaternion, as :func:`jaxbio.spatial.quat_to_matrix`."""
    s = 2.0 / (w * w + x * x + y * y + z * z)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return (
        1.0 - s * (yy + zz),
        s * (xy - wz),
        s * (xz + wy),
        s * (xy + wz),
        1.0 - s * (xx + zz),
        s * (yz - wx),
        s * (xz - wy),
        s * (yz + wx),
        1.0 - s * (xx + yy),
    )


def _axis_angle_mat(axis: Vec, angle: Scalar) -> Mat:
    """Rodrigues' formula, as :func:`jaxbio.spatial.axis_angle_matrix`; folds constant axes."""
    s, c = jnp.sin(angle), jnp.cos(angle)
    c1 = 1.0 - c
    x, y, z = axis
    cxy, cxz, cyz = _mul(c1, _mul(x, y)), _mul(c1, _mul(x, z)), _mul(c1, _mul(y, z))
    sx, sy, sz = _mul(s, x), _mul(s, y), _mul(s, z)
    return (
        _sub(1.0, _mul(c1, _add(_mul(y, y), _mul(z, z)))),
        _sub(cxy, sz),
        _add(cxz, sy),
        _add(cxy, sz),
        _sub(1.0, _mul(c1, _add(_mul(x, x), _mul(z, z)))),
        _sub(cyz, sx),
        _sub(cxz, sy),
        _add(cyz, sx),
        _sub(1.0, _mul(c1, _add(_mul(x, x), _mul(y, y)))),
    )


# ---------------------------------------------------------------- inputs


def _scalars(x) -> list:
    """Elements of a parameter array, row-major: Python floats when concrete, else 0-d slices."""
    if isinstance(x, jax.core.Tracer):
        flat = jnp.reshape(x, (-1,))
        return [flat[i] for i in range(flat.shape[0])]
    return [float(v) for v in np.asarray(x, dtype=np.float64).reshape(-1)]


def _traced(x) -> list:
    """Elements of a per-frame input (always traced values, never folded)."""
    flat = jnp.reshape(jnp.asarray(x), (-1,))
    return [flat[i] for i in range(flat.shape[0])]


def _vec(xs, k: int = 0) -> Vec:
    return (xs[k], xs[k + 1], xs[k + 2])


def _stage_mode() -> str:
    """Which materialisation points the unrolled program gets.

    ``all`` (states and wrenches; XLA CPU), ``wrench`` (the inward pass only) or ``none``
    (every fusion left to XLA; the GPU default: there XLA does not duplicate the cones, and
    fewer kernels are faster: 1.06e8 against 8.0e7 frames/s staged, human44 float32 at 1e6
    frames on an H200, BENCHMARKS.md). ``JAXBIO_UNROLLED_STAGE`` overrides the default.
    """
    mode = os.environ.get("JAXBIO_UNROLLED_STAGE")
    if mode is None:
        return "none" if jax.default_backend() in ("gpu", "cuda", "rocm") else "all"
    if mode not in ("all", "wrench", "none"):
        raise ValueError(f"JAXBIO_UNROLLED_STAGE must be 'all', 'wrench' or 'none', got {mode!r}")
    return mode


def _stage(*groups):
    """Materialise the traced scalars of ``groups`` (tuples of scalars); returns the groups.

    XLA CPU fuses every cheap elementwise producer into each of its consumers, so without
    materialisation points every output of the unrolled program recomputes its whole cone of
    dependencies (a program of ~10^5 operations per frame that takes minutes to compile). A
    reduction is a fusion boundary that the simplifier keeps; the product of ``(x, 1)`` is
    exact and is not routed to the library kernels that a sum reduction goes to. The bodies'
    states and wrenches are staged, so each fusion computes one body's step.
    """
    flat = [x for g in groups for x in g]
    for i, x in enumerate(flat):
        if not _const(x):
            flat[i] = jnp.prod(jnp.stack([x, jnp.ones_like(x)]))
    res, k = [], 0
    for g in groups:
        res.append(tuple(flat[k : k + len(g)]))
        k += len(g)
    return res


# ---------------------------------------------------------------- recursion


class _Node:
    """One joint of a body (or the single node of a jointless body) in the outward pass."""

    __slots__ = ("R", "p", "w", "v", "al", "a", "parent", "dofs", "F", "N", "last")

    def __init__(self, R, p, parent):
        self.R, self.p, self.parent = R, p, parent
        self.dofs = []  # (dof index, ang, lin)


def rnea(skel, q, qd, qdd, loads: ExternalLoads | None = None, gravity: bool = True):
    """Recursive Newton-Euler inverse dynamics of one frame, unrolled over the bodies.

    Args:
        skel: a skeleton whose joints are all Hinge, Slide, Ball or Free joints.
        q: configuration (nq,).
        qd: generalised velocities (nv,).
        qdd: generalised accelerations (nv,).
        loads: external wrenches on bodies (world frame) for this frame, or None.
        gravity: whether gravity acts.

    Returns:
        ``(tau (nv,), joint_force (nbody, 3), joint_moment (nbody, 3), body_position
        (nbody, 3))`` as in :class:`jaxbio.dynamics.InverseDynamicsResult`.

    Raises:
        NotImplementedError: a joint of another kind (e.g. ``CustomJoint``).
    """
    for j in skel.joints:
        if type(j) not in _SUPPORTED:
            raise NotImplementedError(
                f"the unrolled inverse dynamics supports Hinge, Slide, Ball and Free joints; "
                f"`skel` has joint '{j.name}' of type {type(j).__name__}"
            )
    stage = _stage_mode()  # which bodies' states and wrenches get materialisation points
    dtype = jnp.result_type(q, skel.mass)
    qs, qds, qdds = _traced(q), _traced(qd), _traced(qdd)
    mass = _scalars(skel.mass)
    com = _scalars(skel.com)
    inertia = _scalars(skel.inertia)
    body_pos = _scalars(skel.body_pos)
    body_quat = _scalars(skel.body_quat)
    g = tuple(_scalars(skel.gravity)) if gravity else _ZERO
    q_sl, v_sl = skel.q_slices, skel.v_slices
    body_joints = skel.body_joints

    nodes: list[_Node] = []
    body_node = [0] * skel.nbody
    for b in range(skel.nbody):
        par = skel.parent[b]
        if par < 0:
            R_par, p_par = _EYE, _ZERO
        else:
            pn = nodes[body_node[par]]
            R_par, p_par = pn.R, pn.p
        R0 = _quat_mat(*body_quat[4 * b : 4 * b + 4])
        R_cur = _mm(R_par, R0)
        p_cur = _vadd(p_par, _mv(R_par, _vec(body_pos, 3 * b)))
        prev = -1 if par < 0 else body_node[par]
        for j in body_joints[b] or (None,):
            jt = None if j is None else skel.joints[j]
            jq = [] if j is None else qs[q_sl[j][0] : q_sl[j][0] + q_sl[j][1]]
            v0 = 0 if j is None else v_sl[j][0]
            # pose after the joint and motion subspace at the new origin
            R_b, p_b = R_cur, p_cur
            subspace: list[tuple[Vec, Vec]] = []
            bias_lin = None
            if isinstance(jt, Hinge):
                axis = tuple(_scalars(jt.axis))
                anchor = tuple(_scalars(jt.anchor))
                ref = _scalars(jt.ref)[0]
                axis_w = _mv(R_b, axis)
                anchor_w = _vadd(p_b, _mv(R_b, anchor))
                R_cur = _mm(R_b, _axis_angle_mat(axis, _sub(jq[0], ref)))
                p_cur = _vsub(anchor_w, _mv(R_cur, anchor))
                subspace.append((axis_w, _cross(axis_w, _vsub(p_cur, anchor_w))))
            elif isinstance(jt, Slide):
                axis = tuple(_scalars(jt.axis))
                ref = _scalars(jt.ref)[0]
                axis_w = _mv(R_b, axis)
                p_cur = _vadd(p_b, _vscale(_sub(jq[0], ref), axis_w))
                subspace.append((_ZERO, axis_w))
            elif isinstance(jt, Ball):
                anchor = tuple(_scalars(jt.anchor))
                anchor_w = _vadd(p_b, _mv(R_b, anchor))
                R_cur = _mm(R_b, _quat_mat(*jq))
                p_cur = _vsub(anchor_w, _mv(R_cur, anchor))
                d = _vsub(p_cur, anchor_w)
                for k in range(3):
                    ax = _col(R_cur, k)
                    subspace.append((ax, _cross(ax, d)))
            elif isinstance(jt, Free):
                R_cur = _quat_mat(*jq[3:7])
                p_cur = (jq[0], jq[1], jq[2])
                for k in range(3):
                    e = tuple(1.0 if i == k else 0.0 for i in range(3))
                    subspace.append((_ZERO, e))
                for k in range(3):
                    subspace.append((_col(R_cur, k), _ZERO))
                # the rotation axes are carried by the translating frame
                omega = _mv(R_cur, _vec(qds, v0 + 3))
                bias_lin = _cross(_vec(qds, v0), omega)
            node = _Node(R_cur, p_cur, prev)
            node.last = j == (body_joints[b] or (None,))[-1]
            # velocities and accelerations before the joint, at the new origin
            if prev < 0:
                w_b = v_b = al_b = a_b = _ZERO
            else:
                pn = nodes[prev]
                d = _vsub(p_cur, pn.p)
                w_b, al_b = pn.w, pn.al
                v_b = _vadd(pn.v, _cross(pn.w, d))
                a_b = _vadd(pn.a, _cross(pn.al, d))
            vj_ang = vj_lin = acc_ang = acc_lin = _ZERO
            for e, (ang, lin) in enumerate(subspace):
                node.dofs.append((v0 + e, ang, lin))
                vj_ang = _vadd(vj_ang, _vscale(qds[v0 + e], ang))
                vj_lin = _vadd(vj_lin, _vscale(qds[v0 + e], lin))
                acc_ang = _vadd(acc_ang, _vscale(qdds[v0 + e], ang))
                acc_lin = _vadd(acc_lin, _vscale(qdds[v0 + e], lin))
            if subspace:
                acc_ang = _vadd(acc_ang, _cross(w_b, vj_ang))
                acc_lin = _vadd(acc_lin, _vadd(_cross(w_b, vj_lin), _cross(v_b, vj_ang)))
            if bias_lin is not None:
                acc_lin = _vadd(acc_lin, bias_lin)
            node.w, node.v = _vadd(w_b, vj_ang), _vadd(v_b, vj_lin)
            node.al, node.a = _vadd(al_b, acc_ang), _vadd(a_b, acc_lin)
            if node.last and stage == "all":
                node.R, node.p, node.w, node.v, node.al, node.a = _stage(
                    node.R, node.p, node.w, node.v, node.al, node.a
                )
            node.F = node.N = _ZERO
            nodes.append(node)
            prev = len(nodes) - 1
        body_node[b] = prev

    # body wrenches (at the node origin, world frame) of the mass-carrying nodes
    for b in range(skel.nbody):
        nd = nodes[body_node[b]]
        m = mass[b]
        J = tuple(inertia[9 * b : 9 * b + 9])
        R, w, al = nd.R, nd.w, nd.al
        r = _mv(R, _vec(com, 3 * b))
        v_c = _vadd(nd.v, _cross(w, r))
        a_c = _vadd(_vadd(nd.a, _cross(al, r)), _cross(w, v_c))
        f = _vscale(m, _vsub(a_c, g))
        w_l, al_l = _mtv(R, w), _mtv(R, al)
        n_c = _mv(R, _vadd(_mv(J, al_l), _cross(w_l, _mv(J, w_l))))
        nd.F, nd.N = f, _vadd(n_c, _cross(r, f))
    if loads is not None:
        force, point, moment = _traced(loads.force), _traced(loads.point), _traced(loads.moment)
        for k, b in enumerate(loads.body):
            nd = nodes[body_node[b]]
            fe = _vec(force, 3 * k)
            ne = _vadd(_vec(moment, 3 * k), _cross(_vsub(_vec(point, 3 * k), nd.p), fe))
            nd.F, nd.N = _vsub(nd.F, fe), _vsub(nd.N, ne)
    # inward pass: children before parents (nodes are in topological order)
    for nd in reversed(nodes):
        if nd.last and stage != "none":
            nd.F, nd.N = _stage(nd.F, nd.N)
        if nd.parent >= 0:
            pn = nodes[nd.parent]
            d = _vsub(nd.p, pn.p)
            pn.F = _vadd(pn.F, nd.F)
            pn.N = _vadd(pn.N, _vadd(nd.N, _cross(d, nd.F)))
    tau: list[Scalar] = [0.0] * skel.nv
    for nd in nodes:
        for a, ang, lin in nd.dofs:
            tau[a] = _add(_dot(ang, nd.N), _dot(lin, nd.F))

    def arr(xs):
        return jnp.stack([jnp.asarray(x, dtype) for x in xs]) if xs else jnp.zeros((0,), dtype)

    def rows(per_body):
        if not per_body:
            return jnp.zeros((0, 3), dtype)
        return jnp.stack([arr(x) for x in per_body])

    last = [nodes[i] for i in body_node]
    return (
        arr(tau),
        rows([nd.F for nd in last]),
        rows([nd.N for nd in last]),
        rows([nd.p for nd in last]),
    )


def inverse_dynamics(skel, q, qd, qdd, loads: ExternalLoads | None = None):
    """:func:`jaxbio.inverse_dynamics` with ``method="unrolled"``.

    Args:
        skel: a skeleton whose joints are all Hinge, Slide, Ball or Free joints.
        q: configuration (nq,).
        qd: generalised velocities (nv,).
        qdd: generalised accelerations (nv,).
        loads: external wrenches on bodies for this frame (world frame), or None.

    Returns:
        :class:`jaxbio.dynamics.InverseDynamicsResult`.
    """
    from .dynamics import inverse_dynamics as _inverse_dynamics

    return _inverse_dynamics(skel, q, qd, qdd, loads, method="unrolled")
