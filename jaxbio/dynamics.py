"""Inverse dynamics with joint reactions, mass matrix, bias forces, forward dynamics.

All functions act on one frame and are pure; callers ``vmap`` over frames/trials and ``jit``.

Sign conventions: ``tau`` are the generalised forces the joints must produce (MuJoCo's
``qfrc_inverse`` without passive forces). The joint reaction of body i is the force and moment
that its parent exerts on it across the joint(s), in world frame, the moment taken about the
body frame origin; for a body on the world it is what the world exerts (a residual for a
floating base). It includes the actuation: it is the "internal effort" of the method of
fictitious sections (the seated pushing paper, Fig. 3).
"""

import equinox as eqx
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve
from jaxtyping import Array, Float

from . import _tree, _unrolled
from . import spatial as sp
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


@eqx.filter_jit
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


def bias_forces(
    skel: Skeleton, q: Float[Array, " nq"], qd: Float[Array, " nv"]
) -> Float[Array, " nv"]:
    """Coriolis, centrifugal and gravity generalised forces C(q, qd) + g(q) (nv,)."""
    check_q(skel, q)
    check_q(skel, qd, "qd", skel.nv)
    return _rnea(skel, q, qd, jnp.zeros_like(qd), None)[0]


def mass_matrix(skel: Skeleton, q: Float[Array, " nq"]) -> Float[Array, "nv nv"]:
    """Joint-space inertia matrix M(q) by the composite rigid body algorithm (CRBA).

    Featherstone 2008, Table 6.2, with composite inertias kept at each node's origin in world
    orientation as (mass, first moment h = m c, rotational inertia about the origin).
    """
    check_q(skel, q)
    nv = skel.nv
    dtype = jnp.result_type(q, skel.mass)
    pl, st = _tree.forward(skel, q, subspace=True)
    eye = jnp.eye(3, dtype=dtype)
    # per node composite inertia (m, h, J) and position, as Python lists over nodes
    nnode = len(pl.node_parent)
    m_s, c_s, J_s = _tree.slot_mass_arrays(skel, pl)
    m = _tree.slot_rows(pl, m_s, pl.node_slot).astype(dtype)
    c = _tree.slot_rows(pl, c_s, pl.node_slot).astype(dtype)
    J = _tree.slot_rows(pl, J_s, pl.node_slot).astype(dtype)
    R = st.rows("R", pl.node_slot)
    p = st.rows("p", pl.node_slot)
    r = _tree._v_matvec(R, c)
    J_w = _tree._v_matmul(_tree._v_matmul(R, J), jnp.swapaxes(R, 1, 2))
    rr = (r * r).sum(-1)
    J_o = J_w + m[:, None, None] * (rr[:, None, None] * eye - r[:, :, None] * r[:, None, :])
    mh = m[:, None] * r
    mc = [m[k] for k in range(nnode)]
    hc = [mh[k] for k in range(nnode)]
    Jc = [J_o[k] for k in range(nnode)]
    pos = [p[k] for k in range(nnode)]
    for nd in reversed(range(nnode)):
        par = pl.node_parent[nd]
        if par >= 0:
            d = pos[nd] - pos[par]
            mi, hi, Ji = mc[nd], hc[nd], Jc[nd]
            # shift to the parent origin: h' = h + m d;
            # J' = J + m(|d|^2 I - d d^T) + 2 (d.h) I - d h^T - h d^T
            J_shift = (
                Ji
                + mi * (sp.dot(d, d) * eye - d[:, None] * d[None, :])
                + 2 * sp.dot(d, hi) * eye
                - d[:, None] * hi[None, :]
                - hi[:, None] * d[None, :]
            )
            mc[par] = mc[par] + mi
            hc[par] = hc[par] + hi + mi * d
            Jc[par] = Jc[par] + J_shift
    # dof rows: node of each dof and its subspace at the node origin
    slot_node = {int(s): k for k, s in enumerate(pl.node_slot)}
    dof_node = [slot_node[int(s)] for s in pl.dof_slot]
    ang_d, lin_d = st.dof_array(pl, "ang"), st.dof_array(pl, "lin")
    dof_ang = [ang_d[a] for a in range(nv)]
    dof_lin = [lin_d[a] for a in range(nv)]
    node_dofs = [[] for _ in range(nnode)]
    for a, nd in enumerate(dof_node):
        node_dofs[nd].append(a)
    M = [[None] * nv for _ in range(nv)]
    for a in range(nv):
        nd = dof_node[a]
        s_ang, s_lin = dof_ang[a], dof_lin[a]
        m, h, J = mc[nd], hc[nd], Jc[nd]
        # spatial momentum of the composite body under unit motion s, at the node origin
        f = m * s_lin + sp.cross(s_ang, h)
        n = sp.matvec(J, s_ang) + sp.cross(h, s_lin)
        node = nd
        while node >= 0:
            for b in node_dofs[node]:
                if b <= a:
                    val = sp.dot(dof_ang[b], n) + sp.dot(dof_lin[b], f)
                    M[a][b] = val
                    M[b][a] = val
            par = pl.node_parent[node]
            if par >= 0:
                n = n + sp.cross(pos[node] - pos[par], f)
            node = par
    zero = jnp.zeros((), dtype)
    if nv == 0:
        return jnp.zeros((0, 0), dtype)
    return jnp.stack([jnp.stack([x if x is not None else zero for x in row]) for row in M])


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
