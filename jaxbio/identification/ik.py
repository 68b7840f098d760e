"""Marker-based inverse kinematics used inside identification (one frame; callers vmap/scan).

Gauss-Newton with a small Levenberg damping on the weighted marker error, with steps taken in
the tangent space of ``q`` (``nv`` values) and mapped back by :func:`integrate_q` (quaternions
of ball and free joints stay unit). :func:`refine` has an implicit derivative: at the solution
``q*`` of ``min_q |W (m(q, p) - y)|^2``, ``dq* = -(J^T J)^-1 J^T (dr/dp dp)`` (the Gauss-Newton
form of the implicit function theorem; exact when the residual vanishes). A loss built on
``m(q*(p), p) - y`` then has the projected Jacobian ``(I - J J^+) dr/dp`` of variable projection
(Golub & Pereyra 1973; Kaufman 1975): joint centres and marker offsets can be identified from
marker data without carrying the per-frame coordinates as parameters.
"""

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import spatial as sp
from ..kinematics import marker_positions, marker_velocity_jacobian
from ..skeleton import Skeleton


def integrate_q(skel: Skeleton, q: Float[Array, " nq"], dq: Float[Array, " nv"]) -> Array:
    """Configuration reached from ``q`` by the tangent step ``dq``.

    MuJoCo ``mj_integratePos`` with unit time step: hinge/slide add, ball and free joints
    rotate their quaternion by the body-frame rotation vector, the free joint's position adds
    the world-frame step.
    """
    out = []
    for j, (a, n), (b, _) in zip(skel.joints, skel.q_slices, skel.v_slices, strict=True):
        if j.kind == "ball":
            out.append(sp.quat_integrate(q[a : a + 4], dq[b : b + 3], 1.0))
        elif j.kind == "free":
            out.append(q[a : a + 3] + dq[b : b + 3])
            out.append(sp.quat_integrate(q[a + 3 : a + 7], dq[b + 3 : b + 6], 1.0))
        else:
            out.append(q[a : a + n] + dq[b : b + n])
    return jnp.concatenate(out)


def _residual(skel, meas, weight, q):
    return ((marker_positions(skel, q) - meas) * weight[:, None]).ravel()


def _jacobian(skel, weight, q, locked=()):
    """Jacobian of :func:`_residual` in the tangent space of :func:`integrate_q`.

    The geometric marker Jacobian: one forward pass, ~12x cheaper than forward-mode autodiff
    over the nv tangents. The columns of ``locked`` speeds (indices) are zero: with the
    damping, their steps and implicit derivatives vanish.
    """
    J = (marker_velocity_jacobian(skel, q) * weight[:, None, None]).reshape(-1, skel.nv)
    if locked:
        J = J.at[:, jnp.asarray(locked)].set(0.0)
    return J


def _step(skel, meas, weight, q, damping, locked=()):
    """One damped Gauss-Newton step in the tangent space; returns the new q."""
    r = _residual(skel, meas, weight, q)
    J = _jacobian(skel, weight, q, locked)
    H = J.T @ J
    mu = damping * jnp.trace(H) / skel.nv + 1e-12
    dq = -jnp.linalg.solve(H + mu * jnp.eye(skel.nv, dtype=q.dtype), J.T @ r)
    return integrate_q(skel, q, dq)


def solve(
    skel: Skeleton,
    markers: Float[Array, "nmarker 3"],
    weight: Float[Array, " nmarker"],
    q0: Float[Array, " nq"],
    iterations: int = 10,
    damping: float = 1e-6,
    locked: tuple[int, ...] = (),
) -> Float[Array, " nq"]:
    """Least-squares pose of one frame from marker positions (``iterations`` GN steps).

    Args:
        skel: skeleton with markers.
        markers: measured marker positions [m] (nmarker, 3); entries with zero weight are
            ignored (replace NaN gaps by any finite value and give them weight 0).
        weight: per-marker weights (1/SD, or 0 for missing), (nmarker,).
        q0: starting configuration (nq,).
        iterations: number of Gauss-Newton steps.
        damping: Levenberg damping relative to the mean diagonal of J^T J.
        locked: speed indices (``nv`` layout) held at ``q0`` (locked coordinates).

    Returns:
        The configuration (nq,).
    """
    if iterations <= 0:
        return q0
    # a loop primitive, not a Python loop: one copy of the step in the compiled program
    return jax.lax.fori_loop(
        0, iterations, lambda _, q: _step(skel, markers, weight, q, damping, locked), q0
    )


@partial(jax.custom_jvp, nondiff_argnums=(4, 5, 6))
def refine(skel, markers, weight, q0, iterations=3, damping=1e-6, locked=()):
    """:func:`solve` from ``q0`` with the implicit (variable-projection) derivative.

    Derivatives flow to ``skel`` and ``markers``; none flows to ``q0`` or ``weight``.
    ``locked`` speeds stay at ``q0`` (and have no derivative).
    """
    return solve(skel, markers, weight, jax.lax.stop_gradient(q0), iterations, damping, locked)


@refine.defjvp
def _refine_jvp(iterations, damping, locked, primals, tangents):
    skel, meas, weight, q0 = primals
    t_skel, t_meas, _, _ = tangents
    q = refine(skel, meas, weight, q0, iterations, damping, locked)
    z = jnp.zeros(skel.nv, q.dtype)
    J = _jacobian(skel, weight, q, locked)
    _, dr = jax.jvp(lambda s, m: _residual(s, m, weight, q), (skel, meas), (t_skel, t_meas))
    H = J.T @ J
    # the implicit derivative of the minimiser: no Levenberg damping here (it would bias the
    # weakly determined directions), only a regularisation at round-off level
    mu = 1e-12 * jnp.trace(H) / skel.nv + 1e-14
    dq = -jnp.linalg.solve(H + mu * jnp.eye(skel.nv, dtype=q.dtype), J.T @ dr)
    _, q_dot = jax.jvp(lambda d: integrate_q(skel, q, d), (z,), (dq,))
    return q, q_dot


def track(
    skel: Skeleton,
    markers: Float[Array, "nframe nmarker 3"],
    weight: Float[Array, "nframe nmarker"],
    q_first: Float[Array, " nq"],
    *,
    first_iterations: int = 30,
    iterations: int = 4,
    damping: float = 1e-6,
) -> Float[Array, "nframe nq"]:
    """Inverse kinematics of a whole trial, each frame warm-started from the previous one.

    Args:
        skel: skeleton with markers.
        markers: (nframe, nmarker, 3) positions (finite; missing entries weighted 0).
        weight: (nframe, nmarker) weights.
        q_first: starting guess for the first frame.
        first_iterations: GN steps on the first frame.
        iterations: GN steps on every later frame.
        damping: Levenberg damping (relative).

    Returns:
        (nframe, nq) configurations.
    """
    # frame 0 gets `first_iterations` steps, later frames `iterations`, all through one step
    # function (a single copy in the compiled program)
    n = markers.shape[0]
    counts = jnp.full((n,), iterations).at[0].set(first_iterations)

    def body(q, mwc):
        m, w, c = mwc
        q = jax.lax.fori_loop(0, c, lambda _, qq: _step(skel, m, w, qq, damping), q)
        return q, q

    _, qs = jax.lax.scan(body, q_first, (markers, weight, counts))
    return qs


def pose_from_points(model_pts, world_pts, weight=None):
    """Rigid transform (R, t) with ``world ~ R model + t`` (Kabsch / Umeyama, weighted).

    Used to start the first IK frame from a body's markers. Shapes (n, 3); n >= 3.
    """
    w = jnp.ones(model_pts.shape[0], model_pts.dtype) if weight is None else weight
    w = w / w.sum()
    cm = (w[:, None] * model_pts).sum(0)
    cw = (w[:, None] * world_pts).sum(0)
    H = ((model_pts - cm) * w[:, None]).T @ (world_pts - cw)
    U, _, Vt = jnp.linalg.svd(H)
    d = jnp.sign(jnp.linalg.det(Vt.T @ U.T))
    D = jnp.diag(jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d]))
    R = Vt.T @ D @ U.T
    return R, cw - R @ cm
