"""Forward kinematics, centres of mass, markers and Jacobians for one frame.

World frame: z up, x forward, y left. Body poses are rotation matrices ``R`` (body axes as
columns in world) and origins ``p``. Velocities are the angular velocity and the linear
velocity of the body origin, accelerations the angular acceleration and the classical linear
acceleration of the body origin, all in world coordinates.

The recursions run level by level over the depth of the tree (:mod:`jaxbio._tree`), all bodies
of one depth at once, with explicit multiply-adds (no TF32 matrix units on GPUs).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _tree
from . import spatial as sp
from .skeleton import Skeleton, check_q


class Kinematics(eqx.Module):
    """World-frame pose (and optionally motion) of every body.

    Attributes:
        rotation: body axes in world, (nbody, 3, 3).
        position: body origin in world [m], (nbody, 3).
        angular_velocity: [rad/s], (nbody, 3), or None.
        linear_velocity: velocity of the body origin [m/s], (nbody, 3), or None.
        angular_acceleration: [rad/s^2], (nbody, 3), or None.
        linear_acceleration: classical acceleration of the body origin [m/s^2], or None.
    """

    rotation: Float[Array, "nbody 3 3"]
    position: Float[Array, "nbody 3"]
    angular_velocity: Float[Array, "nbody 3"] | None = None
    linear_velocity: Float[Array, "nbody 3"] | None = None
    angular_acceleration: Float[Array, "nbody 3"] | None = None
    linear_acceleration: Float[Array, "nbody 3"] | None = None


def forward_kinematics(
    skel: Skeleton,
    q: Float[Array, " nq"],
    qd: Float[Array, " nv"] | None = None,
    qdd: Float[Array, " nv"] | None = None,
) -> Kinematics:
    """World pose of every body, and velocities/accelerations when ``qd``/``qdd`` are given.

    Args:
        skel: the skeleton.
        q: configuration (nq,), MuJoCo qpos layout.
        qd: generalised velocities (nv,), optional.
        qdd: generalised accelerations (nv,), optional (needs ``qd``).

    Returns:
        :class:`Kinematics` for one frame.
    """
    check_q(skel, q)
    if qd is not None:
        check_q(skel, qd, "qd", skel.nv)
    if qdd is not None:
        if qd is None:
            raise ValueError("`qdd` given without `qd`; pass qd (zeros for rest) as well")
        check_q(skel, qdd, "qdd", skel.nv)
    pl, st = _tree.forward(skel, q, qd, qdd)
    out = dict(rotation=st.body_array(pl, "R"), position=st.body_array(pl, "p"))
    if qd is not None:
        out["angular_velocity"] = w = st.body_array(pl, "w")
        out["linear_velocity"] = v = st.body_array(pl, "v")
    if qdd is not None:
        out["angular_acceleration"] = st.body_array(pl, "alpha")
        # classical acceleration of the origin = spatial linear part + w x v
        out["linear_acceleration"] = st.body_array(pl, "a") + jnp.cross(w, v)
    return Kinematics(**out)


def center_of_mass(
    skel: Skeleton, q: Float[Array, " nq"]
) -> tuple[Float[Array, "nbody 3"], Float[Array, "3"]]:
    """World positions of the segment centres of mass and of the whole body [m].

    Returns:
        (segment_com (nbody, 3), com (3,)), com = sum m_i c_i / sum m_i (eq. 1 of the seated
        pushing paper).
    """
    check_q(skel, q)
    R, p = _tree.body_poses(skel, q)
    seg = p + _tree._v_matvec(R, skel.com.astype(p.dtype))
    m = skel.mass
    com = (seg * m[:, None]).sum(0) / m.sum()
    return seg, com


def centroidal_inertia_from_poses(R, p, mass, com, inertia):
    """Whole-body CoM and inertia about it, from body poses with any leading axes.

    Args:
        R: body axes in world, (..., nbody, 3, 3).
        p: body origins [m], (..., nbody, 3).
        mass: segment masses (nbody,) [kg].
        com: segment CoMs in their body frames (nbody, 3) [m].
        inertia: segment inertias about their CoMs in their body frames (nbody, 3, 3)
            [kg m^2].

    Returns:
        (com (..., 3) [m], inertia (..., 3, 3) [kg m^2]) in world axes.
    """
    dt = p.dtype
    m = jnp.asarray(mass, dt)
    seg = p + jnp.einsum("...bij,bj->...bi", R, jnp.asarray(com, dt))
    c = jnp.einsum("...bi,b->...i", seg, m) / m.sum()
    r = seg - c[..., None, :]
    rot = jnp.einsum("...bij,bjk,...blk->...il", R, jnp.asarray(inertia, dt), R)
    rr = jnp.einsum("b,...bi,...bj->...ij", m, r, r)
    eye = jnp.eye(3, dtype=dt)
    return c, rot + jnp.trace(rr, axis1=-2, axis2=-1)[..., None, None] * eye - rr


def centroidal_inertia(
    skel: Skeleton, q: Float[Array, " nq"]
) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    """Whole-body centre of mass and the whole body's inertia about it, in world axes.

    ``I_c = sum_i R_i J_i R_i^T + m_i (|r_i|^2 1 - r_i r_i^T)`` with ``r_i`` the segment CoM
    less the whole-body CoM: the body's resistance to rotation in this posture (its angular
    momentum about the CoM is ``I_c w`` when it turns rigidly at ``w``).

    Returns:
        (com (3,) [m], inertia (3, 3) [kg m^2]).
    """
    check_q(skel, q)
    R, p = _tree.body_poses(skel, q)
    return centroidal_inertia_from_poses(R, p, skel.mass, skel.com, skel.inertia)


def center_of_mass_motion(
    skel: Skeleton,
    q: Float[Array, " nq"],
    qd: Float[Array, " nv"],
    qdd: Float[Array, " nv"] | None = None,
) -> tuple[Float[Array, "3"], Float[Array, "3"], Float[Array, "3"] | None]:
    """Whole-body centre of mass: position, velocity and acceleration (world frame).

    From one forward pass: each segment CoM ``c_i`` (offset ``r_i`` from its body origin)
    moves at ``v_i + w_i x r_i`` and accelerates at ``a_i + alpha_i x r_i + w_i x (w_i x r_i)``;
    the whole-body values are their mass-weighted means. Times the body mass, the velocity
    is the linear momentum and the acceleration the net external force less the weight
    (Newton's law that the CoM-trajectory identification integrates).

    Args:
        skel: the skeleton.
        q: configuration (nq,).
        qd: generalised velocities (nv,).
        qdd: generalised accelerations (nv,), optional.

    Returns:
        (com (3,) [m], com velocity (3,) [m/s], com acceleration (3,) [m/s^2] or None when
        ``qdd`` is None).
    """
    kin = forward_kinematics(skel, q, qd, qdd)
    r = _tree._v_matvec(kin.rotation, skel.com.astype(kin.position.dtype))
    m = skel.mass.astype(kin.position.dtype)
    mean = lambda x: (x * m[:, None]).sum(0) / m.sum()  # noqa: E731
    w = kin.angular_velocity
    c, v = mean(kin.position + r), mean(kin.linear_velocity + jnp.cross(w, r))
    if qdd is None:
        return c, v, None
    a = kin.linear_acceleration + jnp.cross(kin.angular_acceleration, r)
    return c, v, mean(a + jnp.cross(w, jnp.cross(w, r)))


def marker_positions(skel: Skeleton, q: Float[Array, " nq"]) -> Float[Array, "nmarker 3"]:
    """World positions of the skeleton's markers [m], (nmarker, 3)."""
    check_q(skel, q)
    if not skel.marker_names:
        return jnp.zeros((0, 3), jnp.result_type(q, skel.marker_pos))
    R, p = _tree.body_poses(skel, q)
    idx = np.asarray(skel.marker_body)
    return p[idx] + _tree._v_matvec(R[idx], skel.marker_pos.astype(p.dtype))


def marker_jacobian(skel: Skeleton, q: Float[Array, " nq"]) -> Float[Array, "nmarker 3 nq"]:
    """Derivative of marker positions with respect to ``q`` (forward-mode autodiff)."""
    return jax.jacfwd(lambda qq: marker_positions(skel, qq))(q)


def marker_velocity_jacobian(
    skel: Skeleton, q: Float[Array, " nq"]
) -> Float[Array, "nmarker 3 nv"]:
    """Geometric Jacobian of the markers: maps ``qd`` to marker velocities, (nmarker, 3, nv).

    Built from one forward pass: each speed's world motion subspace (angular part ``s``,
    velocity ``l`` of the point ``X`` where the recursion evaluates it) moves marker ``k`` of a
    descendant body at ``s x (p_k - X) + l``. For hinge, slide and custom joints (``nq == nv``)
    this equals :func:`marker_jacobian`; for ball and free joints its columns are the
    body-frame rotation (MuJoCo's ``qvel`` layout) that ``q`` integrates. Much cheaper than
    differentiating the positions (one tangent per speed).
    """
    check_q(skel, q)
    return marker_velocity_jacobian_and_positions(skel, q)[0]


def marker_velocity_jacobian_and_positions(skel: Skeleton, q):
    """Marker velocity Jacobian (nmarker, 3, nv) and marker positions (nmarker, 3), one pass.

    See :func:`marker_velocity_jacobian`.
    """
    dtype = jnp.result_type(q, skel.body_pos)
    nv, nm = skel.nv, len(skel.marker_names)
    if nm == 0:
        return jnp.zeros((0, 3, nv), dtype), jnp.zeros((0, 3), dtype)
    pl, st = _tree.forward(skel, q, subspace=True)
    ang = st.dof_array(pl, "ang")  # (nv, 3) world motion subspace of every speed
    lin = st.dof_array(pl, "lin")
    X = st.rows("p", pl.dof_slot)  # the point each subspace refers to
    R = st.body_array(pl, "R")
    p = st.body_array(pl, "p")
    idx = np.asarray(skel.marker_body)
    pm = p[idx] + _tree._v_matvec(R[idx], skel.marker_pos.astype(dtype))  # (nm, 3)
    D = pm[:, None, :] - X[None, :, :]  # (nm, nv, 3)
    J = _tree._v_cross(jnp.broadcast_to(ang[None], D.shape), D) + lin[None]
    return jnp.swapaxes(J * jnp.asarray(_marker_dof_mask(skel), dtype)[..., None], 1, 2), pm


def _marker_dof_mask(skel: Skeleton) -> np.ndarray:
    """(nmarker, nv) 1 where the speed moves the marker (its joint is on the marker's path)."""
    anc = np.zeros((skel.nbody, skel.nbody), bool)  # anc[b, c]: c is b or an ancestor of b
    for b in range(skel.nbody):
        c = b
        while c >= 0:
            anc[b, c] = True
            c = skel.parent[c]
    dof_body = np.zeros(skel.nv, int)
    for jb, (a, n) in zip(skel.joint_body, skel.v_slices, strict=True):
        dof_body[a : a + n] = jb
    return anc[np.asarray(skel.marker_body)][:, dof_body].astype(float)


def com_jacobian(skel: Skeleton, q: Float[Array, " nq"]) -> Float[Array, "3 nq"]:
    """Derivative of the whole-body centre of mass with respect to ``q``."""
    return jax.jacfwd(lambda qq: center_of_mass(skel, qq)[1])(q)


def body_jacobian(
    skel: Skeleton, q: Float[Array, " nq"], body: int, point=None
) -> tuple[Float[Array, "3 nv"], Float[Array, "3 nv"]]:
    """Geometric Jacobian of a body point: (angular (3, nv), linear (3, nv)) in world frame.

    Maps ``qd`` to the body's angular velocity and the velocity of ``point`` (body frame, the
    origin by default); obtained from the velocity recursion, so it is exact for ball and free
    joints whose ``q`` (quaternions) and ``qd`` have different sizes.

    Raises:
        ValueError: ``body`` is not a body index of ``skel``.
    """
    if not isinstance(body, int | np.integer) or not 0 <= int(body) < skel.nbody:
        raise ValueError(f"`body` must be a body index in [0, {skel.nbody}), got {body!r}")
    body = int(body)
    nv = skel.nv

    def vel(qd):
        kin = forward_kinematics(skel, q, qd)
        w, v = kin.angular_velocity[body], kin.linear_velocity[body]
        if point is not None:
            v = v + sp.cross(w, sp.matvec(kin.rotation[body], jnp.asarray(point)))
        return w, v

    zeros = jnp.zeros(nv, jnp.result_type(q, skel.body_pos))
    Jw, Jv = jax.jacfwd(vel)(zeros)
    return Jw, Jv
