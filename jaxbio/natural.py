"""Natural coordinates: the constraint formulation of multibody dynamics (second engine).

The somersault paper computes joint loads in a model defined in natural coordinates (Garcia
de Jalon and Bayo 1994; Nikravesh 1988): every segment is described by Cartesian points and
unit vectors, the joints are algebraic constraints between them, each degree of freedom is
driven by an appended constraint, and the joint loads are the Lagrange multipliers of

    M xdd = Q - Phi_x^T lambda,         Phi(x, q(t)) = 0.

This module builds that formulation from any :class:`~jaxbio.Skeleton`, so that it is a
second, independent route to what :func:`jaxbio.inverse_dynamics` computes by recursion
(DESIGN: the two formulations must agree; tests hold them to round-off).

Coordinates. Body ``i`` has twelve: its frame origin ``p`` and its three unit axes ``u, v, w``
(the columns of its world rotation), ``x[i] = (p, u, v, w)``. A body-fixed point with local
coordinates ``c`` is at ``p + c0 u + c1 v + c2 w``, linear in ``x``, so the mass matrix is
constant: ``M_i = [[m, m c^T], [m c, J]] (x) I3`` with ``J`` the second moments of mass about
the origin. (The paper's segments use two or three points and one vector instead of a point
and three vectors; both are linear in each other and give the same dynamics.)

Constraints, twelve per body, so ``Phi_x`` is square and the multipliers are unique:

- rigid body (6): ``u.u = v.v = w.w = 1``, ``u.v = u.w = v.w = 0``;
- joint (6), between the body and its parent (or the world): the body origin equals the
  point that its joints carry it to, ``p - p*(x_parent, q) = 0``, and three dot products
  ``w.v* = u.w* = v.u* = 0`` with the axes ``u*, v*, w*`` that its joints carry it to. All the
  joints of one body (any kinds, none for a weld) form one such group; the joint coordinates
  ``q`` enter only here, so every coordinate is driven, as in the paper.

Positions come from Newton-Raphson on the constraints (the paper's eq. 3), velocities and
accelerations from their first and second time derivatives (eq. 4), the multipliers from the
equations of motion (eq. 5). The joint coordinates are treated as massless coordinates of the
constraint system, so the generalised joint force is ``tau = Phi_q^T lambda`` (in velocity
coordinates, through :func:`jaxbio.inverse_kinematics.retract`), and the reaction of a joint
is the wrench that its six multipliers exert on the child.

Cost: ``Phi_x`` is block lower-triangular in tree order (a body's rows involve only its own
and its parent's coordinates), so every solve runs level by level over the tree with 12 x 12
blocks, O(nbody) work per frame. This engine is a reference and a modelling tool; the fast
path is :func:`jaxbio.inverse_dynamics`.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import spatial as sp
from ._xla import classic_emitter_options, filter_jit_with_options
from .dynamics import _check_loads
from .inverse_kinematics import retract
from .kinematics import forward_kinematics
from .loads import ExternalLoads
from .skeleton import Skeleton, check_q

NCOORD = 12  # natural coordinates per body: p, u, v, w


def _jit(fn):
    return filter_jit_with_options(fn, options=classic_emitter_options)


def _check_x(skel: Skeleton, x, name: str):
    if jnp.shape(x) != (skel.nbody, 4, 3):
        raise ValueError(
            f"`{name}` must be natural coordinates of shape (nbody, 4, 3) = "
            f"({skel.nbody}, 4, 3), got {jnp.shape(x)}"
        )


def _check_iterations(iterations):
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"`iterations` must be a non-negative integer, got {iterations!r}")


class NaturalResult(eqx.Module):
    """Inverse dynamics in natural coordinates, for one frame.

    The first four fields mean what they mean in :class:`jaxbio.InverseDynamicsResult`.

    Attributes:
        tau: generalised joint forces [N m or N], (nv,).
        joint_force: force the parent (or world) exerts on each body, world frame [N], (nbody, 3).
        joint_moment: moment it exerts about the body origin, world frame [N m], (nbody, 3).
        body_position: world position of each body origin [m], (nbody, 3).
        multipliers: Lagrange multipliers, (nbody, 12): per body its six rigid-body rows, then
            its three joint-position rows (minus the joint force, world frame) and three joint
            orientation rows.
        x: natural coordinates, (nbody, 4, 3): origin and unit axes of each body.
        xd: their time derivatives, (nbody, 4, 3).
        xdd: their second time derivatives, (nbody, 4, 3).
        constraint_residual: largest |Phi| at the solved positions.
    """

    tau: Float[Array, " nv"]
    joint_force: Float[Array, "nbody 3"]
    joint_moment: Float[Array, "nbody 3"]
    body_position: Float[Array, "nbody 3"]
    multipliers: Float[Array, "nbody 12"]
    x: Float[Array, "nbody 4 3"]
    xd: Float[Array, "nbody 4 3"]
    xdd: Float[Array, "nbody 4 3"]
    constraint_residual: Float[Array, ""]


def coordinates(skel: Skeleton, q: Float[Array, " nq"]) -> Float[Array, "nbody 4 3"]:
    """Natural coordinates of a configuration by composing the joint transforms (no solve).

    Args:
        skel: the skeleton.
        q: configuration (nq,).

    Returns:
        (nbody, 4, 3): per body its origin, then its x, y and z axes, in world frame.
    """
    check_q(skel, q)
    return _coordinates(skel, q)


@_jit
def _coordinates(skel, q):
    kin = forward_kinematics(skel, q)
    axes = jnp.swapaxes(kin.rotation, -1, -2)  # rows = columns of R = the body axes
    return jnp.concatenate([kin.position[:, None, :], axes], axis=1)


def relative_poses(
    skel: Skeleton, q: Float[Array, " nq"]
) -> tuple[Float[Array, "nbody 3 3"], Float[Array, "nbody 3"]]:
    """Pose of each body in its parent's frame (the world's for a root) for configuration ``q``.

    This is where the joint coordinates enter the constraints: ``A_i`` rotates body ``i``'s
    axes into its parent's, ``b_i`` is its origin in the parent frame: the body's fixed offset
    followed by its joints in order. Each joint kind is evaluated once for all joints of that
    kind (``jax.vmap`` over their parameters), and the composition runs over joint slots, not
    bodies, so the program does not grow with the number of bodies.
    """
    dtype = jnp.result_type(q, skel.body_pos)
    Rj, tj = _joint_transforms(skel, q, dtype)
    eye = jnp.eye(3, dtype=dtype)
    free_body = np.zeros(skel.nbody, bool)
    for j, jt in enumerate(skel.joints):
        if jt.kind == "free":
            free_body[skel.joint_body[j]] = True  # a free joint replaces the body offset
    R0 = jax.vmap(sp.quat_to_matrix)(skel.body_quat.astype(dtype))
    A = jnp.where(free_body[:, None, None], eye, R0)
    b = jnp.where(free_body[:, None], 0.0, skel.body_pos.astype(dtype))
    # identity appended as the "no joint in this slot" entry
    Rj = jnp.concatenate([Rj, eye[None]])
    tj = jnp.concatenate([tj, jnp.zeros((1, 3), dtype)])
    none = len(skel.joints)
    nslot = max((len(js) for js in skel.body_joints), default=0)
    for k in range(nslot):
        pick = np.asarray([js[k] if k < len(js) else none for js in skel.body_joints])
        b = b + jnp.einsum("bij,bj->bi", A, tj[pick])
        A = jnp.einsum("bij,bjk->bik", A, Rj[pick])
    return A, b


def _joint_transforms(skel: Skeleton, q, dtype):
    """Rotation and translation of every joint relative to the frame before it, (nj, 3, 3)."""
    nj = len(skel.joints)
    R = [None] * nj
    t = [None] * nj
    groups: dict = {}
    for j, jt in enumerate(skel.joints):
        if jt.kind == "free" and skel.body_joints[skel.joint_body[j]][0] != j:
            raise NotImplementedError(
                f"free joint {jt.name!r} is not the first joint of its body: not supported"
            )
        key = (type(jt), jt.nq, jax.tree_util.tree_structure(dataclasses.replace(jt, name="")))
        groups.setdefault(key, []).append(j)
    eye = jnp.eye(3, dtype=dtype)
    origin = jnp.zeros(3, dtype)
    for members in groups.values():
        joints = [dataclasses.replace(skel.joints[j], name="") for j in members]
        stacked = jax.tree.map(lambda *a: jnp.stack(a), *joints)
        idx = np.asarray(
            [
                np.arange(skel.q_slices[j][0], skel.q_slices[j][0] + skel.q_slices[j][1])
                for j in members
            ]
        )
        Rg, tg = jax.vmap(lambda jt, qj: jt.frame(qj, eye, origin))(stacked, q[idx].astype(dtype))
        for n, j in enumerate(members):
            R[j], t[j] = Rg[n], tg[n]
    if nj == 0:
        return jnp.zeros((0, 3, 3), dtype), jnp.zeros((0, 3), dtype)
    return jnp.stack(R), jnp.stack(t)


def _body_rows(x_i, x_p, A_i, b_i):
    """The 12 constraint rows of one body from its coordinates and its parent's (4, 3)."""
    p, E = x_i[0], x_i[1:4]  # E rows: the body axes u, v, w
    # axes and origin that the joints carry the body to: R_t = R_par A, p_t = p_par + R_par b
    Et = A_i.T @ x_p[1:4]
    pt = x_p[0] + b_i @ x_p[1:4]
    G = E @ E.T
    return jnp.concatenate(
        [
            jnp.stack(
                [
                    0.5 * (G[0, 0] - 1.0),
                    0.5 * (G[1, 1] - 1.0),
                    0.5 * (G[2, 2] - 1.0),
                    G[0, 1],
                    G[0, 2],
                    G[1, 2],
                ]
            ),
            p - pt,
            jnp.stack([E[2] @ Et[1], E[0] @ Et[2], E[1] @ Et[0]]),
        ]
    )


def _parents_x(skel: Skeleton, x):
    """Each body's parent coordinates (the world frame's for a root), (nbody, 4, 3)."""
    world = jnp.concatenate([jnp.zeros((1, 3), x.dtype), jnp.eye(3, dtype=x.dtype)])[None]
    return jnp.concatenate([world, x])[np.asarray(skel.parent) + 1]


def _phi(skel: Skeleton, x, A, b):
    """Constraint rows (nbody, 12) from natural coordinates and relative poses."""
    dtype = x.dtype
    return jax.vmap(_body_rows)(x, _parents_x(skel, x), A.astype(dtype), b.astype(dtype))


class _Blocks(eqx.Module):
    """``Phi_x`` by blocks: it is block lower-triangular in tree order.

    The rows of body i depend only on its own coordinates (``D_i``, 12 x 12) and on its
    parent's (``P_i``), so ``Phi_x y = r`` is solved root to leaves and ``Phi_x^T l = s``
    leaves to root, one tree level at a time: O(nbody) work, like a recursive algorithm.
    """

    D_inv: Array  # (nbody, 12, 12)
    D: Array
    P: Array  # zero for roots


def _blocks(skel: Skeleton, x, A, b) -> _Blocks:
    dtype = x.dtype
    xp = _parents_x(skel, x)
    args = (x, xp, A.astype(dtype), b.astype(dtype))
    D = jax.vmap(jax.jacfwd(_body_rows, argnums=0))(*args).reshape(skel.nbody, 12, 12)
    P = jax.vmap(jax.jacfwd(_body_rows, argnums=1))(*args).reshape(skel.nbody, 12, 12)
    root = np.asarray(skel.parent) < 0
    P = jnp.where(root[:, None, None], 0.0, P)
    return _Blocks(jnp.linalg.inv(D), D, P)


def _levels(skel: Skeleton) -> list[np.ndarray]:
    """Body indices grouped by depth in the tree (roots first)."""
    depth = []
    for k in skel.parent:
        depth.append(0 if k < 0 else depth[k] + 1)
    depth = np.asarray(depth)
    return [np.nonzero(depth == d)[0] for d in range(int(depth.max()) + 1)] if depth.size else []


def _solve(skel: Skeleton, B: _Blocks, r):
    """``y`` with ``Phi_x y = r`` (both (nbody, 12)), root to leaves."""
    y = jnp.zeros_like(r)
    par = np.maximum(np.asarray(skel.parent), 0)
    for idx in _levels(skel):
        rhs = r[idx] - jnp.einsum("bij,bj->bi", B.P[idx], y[par[idx]])
        y = y.at[idx].set(jnp.einsum("bij,bj->bi", B.D_inv[idx], rhs))
    return y


def _solve_transposed(skel: Skeleton, B: _Blocks, s):
    """``l`` with ``Phi_x^T l = s`` (both (nbody, 12)), leaves to root."""
    lam = jnp.zeros_like(s)
    acc = jnp.zeros_like(s)  # what the children's rows put on each body's columns
    par = np.maximum(np.asarray(skel.parent), 0)
    root = np.asarray(skel.parent) < 0
    for idx in reversed(_levels(skel)):
        li = jnp.einsum("bji,bj->bi", B.D_inv[idx], s[idx] - acc[idx])
        lam = lam.at[idx].set(li)
        up = jnp.einsum("bji,bj->bi", B.P[idx], li)
        up = jnp.where(root[idx][:, None], 0.0, up)
        acc = acc.at[par[idx]].add(up)
    return lam


def constraints(
    skel: Skeleton, x: Float[Array, "nbody 4 3"], q: Float[Array, " nq"]
) -> Float[Array, "nbody 12"]:
    """The constraint residuals ``Phi(x, q)``: per body 6 rigid-body and 6 joint rows.

    Args:
        skel: the skeleton.
        x: natural coordinates (nbody, 4, 3).
        q: joint coordinates (nq,), which drive the joint rows.

    Returns:
        (nbody, 12), zero for a consistent pair (x, q).
    """
    check_q(skel, q)
    _check_x(skel, x, "x")
    return _constraints(skel, x, q)


@_jit
def _constraints(skel, x, q):
    A, b = relative_poses(skel, q)
    return _phi(skel, x, A, b)


def constraint_jacobian(
    skel: Skeleton, x: Float[Array, "nbody 4 3"], q: Float[Array, " nq"]
) -> Float[Array, "n n"]:
    """``Phi_x``: the square (12 nbody, 12 nbody) Jacobian of :func:`constraints` in ``x``.

    Dense, by autodiff (for inspection and tests); the solvers use its tree-ordered blocks.
    """
    check_q(skel, q)
    _check_x(skel, x, "x")
    return _constraint_jacobian(skel, jnp.asarray(x), q)


@_jit
def _constraint_jacobian(skel, x, q):
    A, b = relative_poses(skel, q)
    return jax.jacfwd(lambda xf: _phi(skel, xf.reshape(x.shape), A, b).reshape(-1))(
        jnp.reshape(x, -1)
    )


def solve_positions(
    skel: Skeleton,
    q: Float[Array, " nq"],
    guess: Float[Array, "nbody 4 3"] | None = None,
    iterations: int = 8,
) -> Float[Array, "nbody 4 3"]:
    """Natural coordinates that satisfy the constraints for ``q``, by Newton-Raphson.

    The paper's eq. 3 is the least-squares step ``(Phi_x^T Phi_x) dx = -Phi_x^T Phi`` of an
    over-determined set; here ``Phi_x`` is square and block-triangular, so the step is
    ``Phi_x dx = -Phi``, solved body by body from the root. The constraints are quadratic, so
    from a guess near
    the solution (the previous frame of a trajectory, say) a few steps reach round-off; like
    any dot-product constraint set they have other, mirrored solutions, so a guess far from
    the pose (e.g. a body turned by more than a right angle) may converge to one of those.

    Args:
        skel: the skeleton.
        q: joint coordinates (nq,).
        guess: starting coordinates (nbody, 4, 3); default: :func:`coordinates` of ``q``.
        iterations: Newton steps (a fixed count, so the function jits and vmaps).

    Returns:
        (nbody, 4, 3) natural coordinates; check with :func:`constraints`.
    """
    check_q(skel, q)
    if guess is not None:
        _check_x(skel, guess, "guess")
    _check_iterations(iterations)
    return _solve_positions(skel, q, guess, iterations)


@_jit
def _solve_positions(skel, q, guess, iterations):
    x0 = _coordinates(skel, q) if guess is None else jnp.asarray(guess)
    return _newton(skel, x0, *relative_poses(skel, q), iterations)


def _newton(skel, x0, A, b, iterations):
    """``iterations`` Newton steps on the constraints for the relative poses (A, b)."""
    shape = (skel.nbody, 4, 3)

    def step(_, x):
        B = _blocks(skel, x, A, b)
        dx = _solve(skel, B, _phi(skel, x, A, b))
        return x - dx.reshape(shape)

    return jax.lax.fori_loop(0, iterations, step, x0.reshape(shape))


def solve_motion(
    skel: Skeleton,
    x: Float[Array, "nbody 4 3"],
    q: Float[Array, " nq"],
    qd: Float[Array, " nv"],
    qdd: Float[Array, " nv"],
) -> tuple[Float[Array, "nbody 4 3"], Float[Array, "nbody 4 3"]]:
    """Velocities and accelerations of the natural coordinates (the paper's eq. 4).

    ``Phi_x xd = -Phi_q qd`` and ``Phi_x xdd = -Phi_q qdd - gamma``, where ``Phi_q`` is the
    derivative along the joint velocities and ``gamma`` the second derivative of the
    constraints along the motion at zero acceleration (forward-mode autodiff twice).

    Args:
        skel: the skeleton.
        x: solved natural coordinates (nbody, 4, 3).
        q: joint configuration (nq,).
        qd: joint velocities (nv,).
        qdd: joint accelerations (nv,).

    Returns:
        (xd, xdd), each (nbody, 4, 3).
    """
    check_q(skel, q)
    check_q(skel, qd, "qd", skel.nv)
    check_q(skel, qdd, "qdd", skel.nv)
    _check_x(skel, x, "x")
    xd, xdd, _, _ = _motion(skel, x, q, qd, qdd)
    return xd, xdd


@_jit
def _motion(skel, x, q, qd, qdd):
    return _motion_at(skel, x, q, qd, qdd, *relative_poses(skel, q))


def _motion_at(skel, x, q, qd, qdd, A, b):
    """:func:`solve_motion` given the relative poses (A, b) of ``q``; also the blocks, Phi_q."""
    dtype = x.dtype
    shape = (skel.nbody, 4, 3)
    B = _blocks(skel, x, A, b)
    zero_v = jnp.zeros(skel.nv, dtype)

    def phi(x, q):
        A, b = relative_poses(skel, q)
        return _phi(skel, x, A, b)

    Jq = jax.jacfwd(lambda dv: phi(x, retract(skel, q, dv)))(zero_v)  # (nbody, 12, nv)
    xd = -_solve(skel, B, Jq @ qd).reshape(shape)

    def along(t):
        return phi(x + t * xd, retract(skel, q, t * qd))

    gamma = jax.jacfwd(jax.jacfwd(along))(jnp.zeros((), dtype))
    xdd = -_solve(skel, B, Jq @ qdd + gamma).reshape(shape)
    return xd, xdd, B, Jq


def mass_matrix(skel: Skeleton) -> Float[Array, "n n"]:
    """The constant (12 nbody, 12 nbody) mass matrix in natural coordinates.

    Per body ``[[m, m c^T], [m c, J]] (x) I3``, ``J = tr(I)/2 E - I + m c c^T`` the second
    moments of mass about the body origin (``I`` the inertia about the CoM, body frame).
    """
    Mbar = _mass_blocks(skel)
    eye3 = jnp.eye(3, dtype=Mbar.dtype)
    return jax.scipy.linalg.block_diag(*[jnp.kron(Mbar[i], eye3) for i in range(skel.nbody)])


def _mass_blocks(skel: Skeleton, dtype=None):
    """Per body the 4 x 4 factor ``[[m, m c^T], [m c, J]]`` of its mass matrix (nbody, 4, 4)."""
    m = skel.mass if dtype is None else skel.mass.astype(dtype)
    c = skel.com.astype(m.dtype)
    inertia = skel.inertia.astype(m.dtype)
    eye3 = jnp.eye(3, dtype=m.dtype)
    tr = jnp.trace(inertia, axis1=-2, axis2=-1)
    J = 0.5 * tr[:, None, None] * eye3 - inertia + m[:, None, None] * c[:, :, None] * c[:, None, :]
    top = jnp.concatenate([m[:, None, None], (m[:, None] * c)[:, None, :]], axis=2)
    bottom = jnp.concatenate([(m[:, None] * c)[:, :, None], J], axis=2)
    return jnp.concatenate([top, bottom], axis=1)


def generalized_forces(
    skel: Skeleton, x: Float[Array, "nbody 4 3"], loads: ExternalLoads | None = None
) -> Float[Array, "nbody 4 3"]:
    """Gravity and external loads as generalised forces on the natural coordinates.

    A force ``f`` at a world point with body coordinates ``c`` contributes
    ``(f, c0 f, c1 f, c2 f)``; a free moment ``n`` contributes ``(0, n x u, n x v, n x w) / 2``
    (its virtual work on a rigid motion is ``n . dphi``).

    Args:
        skel: the skeleton.
        x: natural coordinates (nbody, 4, 3).
        loads: external loads for this frame, or None.

    Returns:
        (nbody, 4, 3) generalised forces.
    """
    _check_x(skel, x, "x")
    _check_loads(skel, loads)
    dtype = x.dtype
    g = skel.gravity.astype(dtype)
    w = skel.mass.astype(dtype)[:, None] * g[None, :]  # weight of each body
    com = skel.com.astype(dtype)
    Q = jnp.concatenate([w[:, None, :], com[:, :, None] * w[:, None, :]], axis=1)
    if loads is None:
        return Q
    for k, b in enumerate(loads.body):
        R = jnp.stack([x[b, 1], x[b, 2], x[b, 3]], axis=-1)
        c = sp.matTvec(R, loads.point[k].astype(dtype) - x[b, 0])
        f = loads.force[k].astype(dtype)
        n = loads.moment[k].astype(dtype)
        add = jnp.concatenate([f[None], c[:, None] * f[None, :]], axis=0) + 0.5 * jnp.concatenate(
            [jnp.zeros((1, 3), dtype), jnp.stack([sp.cross(n, x[b, r]) for r in (1, 2, 3)])],
            axis=0,
        )
        Q = Q.at[b].add(add)
    return Q


def body_wrench(
    x: Float[Array, "nbody 4 3"], G: Float[Array, "nbody 4 3"]
) -> tuple[Float[Array, "nbody 3"], Float[Array, "nbody 3"]]:
    """Force and moment about each body origin equivalent to generalised forces ``G``.

    The rigid-motion part of a generalised force: ``f = G_p``, ``n = sum_k e_k x G_k`` over
    the axes ``e = u, v, w`` (what does work on a rigid motion of the body).
    """
    force = G[:, 0]
    moment = sum(jnp.cross(x[:, r], G[:, r]) for r in (1, 2, 3))
    return force, moment


def inverse_dynamics(
    skel: Skeleton,
    q: Float[Array, " nq"],
    qd: Float[Array, " nv"],
    qdd: Float[Array, " nv"],
    loads: ExternalLoads | None = None,
    guess: Float[Array, "nbody 4 3"] | None = None,
    iterations: int = 8,
) -> NaturalResult:
    """Joint forces and reactions as Lagrange multipliers in natural coordinates.

    Solves the constraints for the positions (:func:`solve_positions`), their derivatives for
    velocities and accelerations (:func:`solve_motion`), then ``Phi_x^T lambda = Q - M xdd``
    for the multipliers. The results mean what :func:`jaxbio.inverse_dynamics` returns and
    agree with it to round-off; ``multipliers`` add the constraint loads of every row.

    Args:
        skel: the skeleton.
        q: configuration (nq,).
        qd: generalised velocities (nv,).
        qdd: generalised accelerations (nv,).
        loads: external wrenches on bodies for this frame (world frame), or None.
        guess: starting natural coordinates for the position solve (default: composed from
            ``q``).
        iterations: Newton steps of the position solve.

    Returns:
        :class:`NaturalResult`.
    """
    check_q(skel, q)
    check_q(skel, qd, "qd", skel.nv)
    check_q(skel, qdd, "qdd", skel.nv)
    _check_loads(skel, loads)
    if guess is not None:
        _check_x(skel, guess, "guess")
    _check_iterations(iterations)
    return _inverse_dynamics(skel, q, qd, qdd, loads, guess, iterations)


@_jit
def _inverse_dynamics(skel, q, qd, qdd, loads, guess, iterations):
    A, b = relative_poses(skel, q)  # the joint coordinates enter only here
    x0 = _coordinates(skel, q) if guess is None else jnp.asarray(guess)
    x = _newton(skel, x0, A, b, iterations)
    residual = jnp.max(jnp.abs(_phi(skel, x, A, b)))
    xd, xdd, B, Jq = _motion_at(skel, x, q, qd, qdd, A, b)
    Mbar = _mass_blocks(skel, x.dtype)
    inertial = jnp.einsum("bij,bjc->bic", Mbar, xdd)  # M xdd, block-diagonal
    Q = generalized_forces(skel, x, loads)
    lam = _solve_transposed(skel, B, (Q - inertial).reshape(skel.nbody, NCOORD))
    tau = jnp.einsum("brv,br->v", Jq, lam)
    # the reaction on body i: what the six joint rows of i exert on i's own coordinates
    G = -jnp.einsum("brc,br->bc", B.D[:, 6:], lam[:, 6:]).reshape(skel.nbody, 4, 3)
    force, moment = body_wrench(x, G)
    return NaturalResult(
        tau=tau,
        joint_force=force,
        joint_moment=moment,
        body_position=x[:, 0],
        multipliers=lam,
        x=x,
        xd=xd,
        xdd=xdd,
        constraint_residual=residual,
    )
