"""Inverse dynamics with joint reactions, mass matrix, bias forces, forward dynamics.

All functions act on one frame and are pure; callers ``vmap`` over frames/trials and ``jit``.

Sign conventions: ``tau`` are the generalised forces the joints must produce (MuJoCo's
``qfrc_inverse`` without passive forces). The joint reaction of body i is the force and moment
that its parent exerts on it across the joint(s), in world frame, the moment taken about the
body frame origin; for a body on the world it is what the world exerts (a residual for a
floating base). It includes the actuation: it is the "internal effort" of the method of
fictitious sections (the seated pushing paper, Fig. 3).
"""

import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve
from jaxtyping import Array, Float

from . import _tree, _unrolled
from ._xla import classic_emitter_options, filter_jit_with_options
from .kinematics import forward_kinematics
from .loads import ExternalLoads
from .skeleton import Skeleton, check_q


class InverseDynamicsResult(eqx.Module):
    """Result of :func:`inverse_dynamics` for one frame.

    Attributes:
        tau: generalised forces [N m or N], (nv,).
        joint_force: force the parent exerts on each body, world frame [N], (nbody, 3).
        joint_moment: moment the parent exerts on each body about the body origin, world
            frame [N m], (nbody, 3).
        body_position: world position of each body origin [m], (nbody, 3) (the point the
            moments are taken about).
    """

    tau: Float[Array, " nv"]
    joint_force: Float[Array, "nbody 3"]
    joint_moment: Float[Array, "nbody 3"]
    body_position: Float[Array, "nbody 3"]

    def moment_about(self, points: Float[Array, "nbody 3"]) -> Float[Array, "nbody 3"]:
        """Joint moments taken about other world points (one per body), e.g. joint centres."""
        return self.joint_moment + jnp.cross(self.body_position - points, self.joint_force)


def _check_loads(skel: Skeleton, loads: ExternalLoads | None):
    if loads is None:
        return
    if not isinstance(loads, ExternalLoads):
        raise TypeError(f"`loads` must be jaxbio.ExternalLoads or None, got {type(loads).__name__}")
    if loads.force.ndim != 2:
        raise ValueError(
            f"`loads` must hold one frame (force of shape (nload, 3)), got {loads.force.shape}; "
            "use jax.vmap over frames"
        )
    for b in loads.body:
        if not 0 <= b < skel.nbody:
            raise ValueError(f"`loads` acts on body index {b}, not in [0, {skel.nbody})")


@functools.partial(filter_jit_with_options, options=classic_emitter_options)
def _rnea(skel: Skeleton, q, qd, qdd, loads, gravity=True):
    """Recursive Newton-Euler algorithm (Featherstone 2008, Table 5.1).

    Forces are accumulated at each node's origin in world orientation, so that moment arms
    stay short (good float32 accuracy) and the joint reactions come out directly.
    """
    dtype = jnp.result_type(q, skel.mass)
    pl, st = _tree.forward(skel, q, qd, qdd)
    g = skel.gravity.astype(dtype) if gravity else jnp.zeros(3, dtype)
    F, N = _tree.backward(skel, pl, st, loads, g)
    tau = _tree.project_tau(skel, pl, st, F, N, dtype)
    return (
        tau,
        _tree.soa_rows(F, pl.body_slot),
        _tree.soa_rows(N, pl.body_slot),
        st.body_array(pl, "p"),
    )


_METHODS = ("auto", "levels", "unrolled")


def _use_unrolled(skel: Skeleton, method: str, q) -> bool:
    """Whether :func:`inverse_dynamics` runs the unrolled engine for ``method``."""
    if method not in _METHODS:
        raise ValueError(f"`method` must be one of {_METHODS}, got {method!r}")
    if method == "levels":
        return False
    if method == "unrolled":
        return True  # _unrolled.rnea names an unsupported joint
    # auto: closed-form joints, a concrete skeleton (its numbers are folded into the program)
    # and frames mapped over by vmap, not differentiated (see _unrolled.batched)
    return (
        _unrolled.supports(skel) and not _unrolled.traced_parameters(skel) and _unrolled.batched(q)
    )


def inverse_dynamics(
    skel: Skeleton,
    q: Float[Array, " nq"],
    qd: Float[Array, " nv"],
    qdd: Float[Array, " nv"],
    loads: ExternalLoads | None = None,
    method: str = "auto",
) -> InverseDynamicsResult:
    """Generalised forces and joint reactions by the recursive Newton-Euler algorithm (RNEA).

    Args:
        skel: the skeleton.
        q: configuration (nq,).
        qd: generalised velocities (nv,).
        qdd: generalised accelerations (nv,).
        loads: external wrenches on bodies for this frame (world frame), or None.
        method: ``"levels"``: recursions vectorised over tree depth (any joint);
            ``"unrolled"``: one scalar program unrolled over the bodies (Hinge, Slide, Ball and
            Free joints only; much faster under ``jax.vmap``, see :mod:`jaxbio._unrolled`);
            ``"auto"`` (default): ``"unrolled"`` when the skeleton has only those joints, its
            parameters are not traced (a skeleton closed over by ``jit``) and the frames are
            mapped over by ``jax.vmap`` (at least ``jaxbio._unrolled.MIN_BATCH`` frames)
            without differentiation; else ``"levels"`` (which compiles much faster for a
            single frame, a small batch, a traced skeleton or a gradient). Both give the same
            results up to round-off.

    Returns:
        :class:`InverseDynamicsResult`: ``tau`` solves M(q) qdd + C(q, qd) + g(q) = tau +
        J^T f_ext, with the joint reactions of every body.
    """
    check_q(skel, q)
    check_q(skel, qd, "qd", skel.nv)
    check_q(skel, qdd, "qdd", skel.nv)
    _check_loads(skel, loads)
    if _use_unrolled(skel, method, q):
        return InverseDynamicsResult(*_unrolled.rnea(skel, q, qd, qdd, loads))
    return InverseDynamicsResult(*_rnea(skel, q, qd, qdd, loads))


def quasi_static(
    skel: Skeleton, q: Float[Array, " nq"], loads: ExternalLoads | None = None
) -> InverseDynamicsResult:
    """Quasi-static joint efforts: :func:`inverse_dynamics` with qd = qdd = 0.

    Only gravity and the external loads are balanced at each frame (the seated pushing paper's
    eqs. 3-5, generalised to 3D trees).
    """
    check_q(skel, q)
    z = jnp.zeros(skel.nv, jnp.result_type(q, skel.mass))
    return inverse_dynamics(skel, q, z, z, loads)


def joint_centres(skel: Skeleton, q: Float[Array, " nq"]) -> Float[Array, "nbody 3"]:
    """World position of each body's joint centre: its first joint's anchor.

    A body without joints, or with a free or custom first joint, uses its frame origin.
    """
    check_q(skel, q)
    kin = forward_kinematics(skel, q)
    anchors = []
    for i in range(skel.nbody):
        js = skel.body_joints[i]
        jt = skel.joints[js[0]] if js else None
        a = getattr(jt, "anchor", None) if jt is not None and jt.kind != "custom" else None
        anchors.append(np.zeros(3) if a is None else a)
    local = jnp.stack([jnp.asarray(a, kin.position.dtype) for a in anchors])
    return kin.position + jnp.einsum("bij,bj->bi", kin.rotation, local)


_FRAMES = ("world", "child", "parent")


def joint_reactions(
    skel: Skeleton,
    q: Float[Array, " nq"],
    result,
    frame: str = "child",
    about: str = "joint",
) -> tuple[Float[Array, "nbody 3"], Float[Array, "nbody 3"]]:
    """Joint reactions expressed in a body frame and taken about the joint centre.

    :func:`inverse_dynamics` (and :func:`jaxbio.natural.inverse_dynamics`) report the force
    and moment that the parent exerts on each body in world components, the moment about the
    body origin. Anatomical readings (compression along the shank, a knee's
    varus-valgus moment) want them in the segment's own axes, about the joint centre.

    Args:
        skel: the skeleton.
        q: the configuration the result was computed at (nq,).
        result: an inverse-dynamics result (fields ``joint_force``, ``joint_moment``,
            ``body_position``).
        frame: ``"child"`` (the body's own axes), ``"parent"`` (its parent's; the world's
            for a root) or ``"world"``.
        about: ``"joint"`` (:func:`joint_centres`) or ``"origin"`` (the body frame origin).

    Returns:
        (force, moment), each (nbody, 3), in ``frame`` components.
    """
    if frame not in _FRAMES:
        raise ValueError(f"`frame` must be one of {_FRAMES}, got {frame!r}")
    if about not in ("joint", "origin"):
        raise ValueError(f"`about` must be 'joint' or 'origin', got {about!r}")
    for name in ("joint_force", "joint_moment", "body_position"):
        if not hasattr(result, name):
            raise TypeError(
                f"`result` must be an inverse-dynamics result with `{name}`, "
                f"got {type(result).__name__}"
            )
    if jnp.shape(result.joint_force) != (skel.nbody, 3):
        raise ValueError(
            f"`result` must hold one frame: joint_force of shape ({skel.nbody}, 3), got "
            f"{jnp.shape(result.joint_force)}; use jax.vmap over frames"
        )
    check_q(skel, q)
    force = result.joint_force
    moment = result.joint_moment
    if about == "joint":
        moment = moment + jnp.cross(result.body_position - joint_centres(skel, q), force)
    if frame == "world":
        return force, moment
    R = forward_kinematics(skel, q).rotation
    if frame == "parent":
        eye = jnp.eye(3, dtype=R.dtype)[None]
        R = jnp.concatenate([eye, R])[np.asarray(skel.parent) + 1]
    to_local = jnp.swapaxes(R, -1, -2)
    return jnp.einsum("bij,bj->bi", to_local, force), jnp.einsum("bij,bj->bi", to_local, moment)


def bias_forces(
    skel: Skeleton, q: Float[Array, " nq"], qd: Float[Array, " nv"]
) -> Float[Array, " nv"]:
    """Coriolis, centrifugal and gravity generalised forces C(q, qd) + g(q) (nv,)."""
    check_q(skel, q)
    check_q(skel, qd, "qd", skel.nv)
    return _rnea(skel, q, qd, jnp.zeros_like(qd), None)[0]


def mass_matrix(skel: Skeleton, q: Float[Array, " nq"]) -> Float[Array, "nv nv"]:
    """Joint-space inertia matrix M(q) by the composite rigid body algorithm (CRBA).

    Featherstone 2008, sec. 6.2, with every quantity in world orientation about one reference
    point (the first node's origin): there the composite inertia of a subtree is the plain sum
    of its bodies' (mass, first moment, rotational inertia), and
    ``M[i, j] = S_i^T I_c(j) S_j`` for the speed ``i`` on the path from the root to the deeper
    speed ``j`` (``I_c(j)``: the composite inertia of the subtree that ``j`` moves; 0 when
    neither speed is on the other's path). The subtree sums and the pairs are static 0/1
    masks of the tree, so the program is a few vectorised products whatever the depth (the
    recursive form, unrolled per node pair, compiled for a minute on a 43-speed model).
    """
    check_q(skel, q)
    nv = skel.nv
    dtype = jnp.result_type(q, skel.mass)
    if nv == 0:
        return jnp.zeros((0, 0), dtype)
    pl, st = _tree.forward(skel, q, subspace=True)
    m_s, c_s, J_s = _tree.slot_mass_arrays(skel, pl)
    m = _tree.slot_rows(pl, m_s, pl.node_slot).astype(dtype)  # (nnode,)
    c = _tree.slot_rows(pl, c_s, pl.node_slot).astype(dtype)  # (nnode, 3) CoM, node frame
    J = _tree.slot_rows(pl, J_s, pl.node_slot).astype(dtype)  # (nnode, 3, 3) about the CoM
    R = st.rows("R", pl.node_slot)
    p = st.rows("p", pl.node_slot)
    ref = p[0]
    x = p - ref + _tree._v_matvec(R, c)  # CoM about the reference point
    J_w = _tree._v_matmul(_tree._v_matmul(R, J), jnp.swapaxes(R, 1, 2))
    eye = jnp.eye(3, dtype=dtype)
    xx = (x * x).sum(-1)
    I_o = J_w + m[:, None, None] * (xx[:, None, None] * eye - x[:, :, None] * x[:, None, :])
    # subtree sums (node k's composite: k and its descendants), elementwise so that no matrix
    # product goes through reduced-precision GPU matmul units
    nnode = len(pl.node_parent)
    sub = np.zeros((nnode, nnode))
    for k in range(nnode):
        a = k
        while a >= 0:
            sub[a, k] = 1.0
            a = int(pl.node_parent[a])
    slot_node = {int(sl): k for k, sl in enumerate(pl.node_slot)}
    dof_node = np.array([slot_node[int(sl)] for sl in pl.dof_slot], dtype=np.int32)
    # composite of the subtree each speed moves, gathered per speed: (nv, nnode) mask
    mask = jnp.asarray(sub[dof_node], dtype)
    mc = (mask * m[None, :]).sum(1)  # (nv,)
    hc = (mask[:, :, None] * (m[:, None] * x)[None]).sum(1)  # (nv, 3) first moment
    Ic = (mask[:, :, None, None] * I_o[None]).sum(1)  # (nv, 3, 3)
    # subspaces about the reference point: linear part of the velocity there
    w = st.dof_array(pl, "ang")
    v = st.dof_array(pl, "lin") - jnp.cross(w, st.rows("p", pl.dof_slot) - ref)
    # momentum of each speed's composite under its unit motion
    f = mc[:, None] * v + jnp.cross(w, hc)
    n = _tree._v_matvec(Ic, w) + jnp.cross(hc, v)
    X = (w[:, None, :] * n[None, :, :]).sum(-1) + (v[:, None, :] * f[None, :, :]).sum(-1)
    # X[i, j] = S_i . (I_c(j) S_j): valid where speed i is on the path to speed j
    on_path = sub[dof_node][:, dof_node] > 0  # on_path[i, j]: node(i) ancestor-or-self of node(j)
    # one entry of every symmetric pair (speeds of one node: the one with i <= j), mirrored,
    # so that M is exactly symmetric
    i_le_j = np.arange(nv)[:, None] <= np.arange(nv)[None, :]
    use = on_path & (~on_path.T | i_le_j)
    mirror = use.T & ~np.eye(nv, dtype=bool)
    return jnp.where(jnp.asarray(use), X, 0.0) + jnp.where(jnp.asarray(mirror), X.T, 0.0)


def forward_dynamics(
    skel: Skeleton,
    q: Float[Array, " nq"],
    qd: Float[Array, " nv"],
    tau: Float[Array, " nv"],
    loads: ExternalLoads | None = None,
) -> Float[Array, " nv"]:
    """Generalised accelerations from forces: solves M(q) qdd = tau - C(q, qd) - g(q) + J^T f.

    Uses CRBA for M, RNEA for the bias and a Cholesky solve.
    """
    check_q(skel, q)
    check_q(skel, qd, "qd", skel.nv)
    check_q(skel, tau, "tau", skel.nv)
    _check_loads(skel, loads)
    bias = _rnea(skel, q, qd, jnp.zeros_like(qd), loads)[0]
    M = mass_matrix(skel, q)
    L = jnp.linalg.cholesky(M)
    return cho_solve((L, True), tau - bias)
