"""Marker-based inverse kinematics: weighted least squares solved by Levenberg-Marquardt.

For every frame the solver minimises OpenSim's inverse-kinematics objective (the goal of
Simbody's ``Assembler`` as OpenSim's ``InverseKinematicsSolver`` sets it up)::

    f(q) = 1/2 sum_i (w_i / W) ||x_i(q) - m_i||^2  +  1/2 sum_j c_j (q_j - q*_j)^2

with ``x_i(q)`` the model marker positions (:func:`jaxbio.kinematics.marker_positions`),
``m_i`` the measured positions, ``w_i >= 0`` the marker weights, ``W = sum_i w_i`` over the
markers observed in that frame (Simbody ``Markers::calcGoal`` divides by twice the total
weight), and ``c_j`` the weights of the coordinate tasks (Simbody ``QValue``: ``(q - q*)^2/2``,
added with the task weight). A marker whose measurement is NaN has weight 0 in that frame: it
is left out of both sums, never treated as a position at the origin. The minimiser of ``f`` is
therefore the minimiser of OpenSim's IK for the same weights.

Algorithm: Levenberg-Marquardt (Marquardt's diagonal scaling, Nielsen's damping update;
Madsen, Nielsen & Tingleff 2004, *Methods for non-linear least squares problems*, sec. 3.2) on
the model Hessian ``J^T J + S``, where ``S`` is the structured secant estimate of the
second-order term of NL2SOL (Dennis, Gay & Welsch 1981); it matters for models that fit the
markers poorly (residuals of centimetres), where plain Gauss-Newton converges only linearly.
The unknowns are the tangent coordinates (one per degree of freedom): hinge, slide and custom
coordinates are updated additively, ball and free joints by the exponential map of a rotation
vector in the frame after the joint (the convention of their ``qd``), so quaternions stay unit
and no step is spent on their norm. The Jacobian with respect to the tangent step comes from
``jax.jacfwd`` through that retraction.

Clamped coordinates (box limits) use a projected step with an active set: a coordinate on a
bound whose gradient points out of the box is held fixed for that step, the others are solved
for, and the result is projected back into the box. Locked coordinates are removed from the
unknowns and keep their initial value.

Trajectories are solved either sequentially with a warm start (a ``lax.scan`` over frames, each
frame starting from the previous solution and secant estimate, as OpenSim's ``track``), or as
independent frames (``vmap``) from an initial pose. Every frame runs at most its iteration
budget and stops early (masked, under ``vmap``) once converged.
"""

import functools
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import spatial as sp
from ._xla import classic_emitter_options, filter_jit_with_options, full_precision
from .kinematics import forward_kinematics, marker_velocity_jacobian_and_positions
from .skeleton import Skeleton

# inputs may be numpy or jax arrays
_In = Array | np.ndarray

__all__ = [
    "CoordinateTasks",
    "IKFrameResult",
    "IKResult",
    "coordinate_uncertainty",
    "ik_frame",
    "inverse_kinematics",
    "marker_errors",
    "retract",
]


class CoordinateTasks(eqx.Module):
    """Coordinate tasks: pull coordinate ``j`` towards ``value[..., j]`` with weight ``weight[j]``.

    Attributes:
        value: target coordinates in ``q`` layout, (nq,) for all frames or (nframe, nq)
            per frame; NaN disables the task in that frame. Radians or metres.
        weight: task weight per ``q`` entry, (nq,); 0 means no task. Entries belonging to
            ball/free joint quaternions must be 0.
    """

    value: Float[Array, "*vframe nq"] = eqx.field(converter=jnp.asarray)
    weight: Float[Array, " nq"] = eqx.field(converter=jnp.asarray)


class IKFrameResult(eqx.Module):
    """Solution of one frame.

    Attributes:
        q: solved configuration (nq,).
        cost: objective ``f(q)`` at the solution (see module docstring).
        iterations: Levenberg-Marquardt iterations used.
        converged: whether a convergence test passed within the budget: the largest step
            component is below ``tol``, the cost stopped changing at rounding level, the
            residual is orthogonal to every free Jacobian column to 1e-8 (MINPACK's gradient
            test, with the bounds' active set), or no step lowers the cost any more at a point
            that passes that test to 1e-6 (a ``tol`` below what the arithmetic resolves).
        sd: standard deviation [rad or m] of every coordinate for independent marker noise
            of ``marker_noise`` per axis (nv,), the speeds' layout: see
            :func:`coordinate_uncertainty` (0 for locked coordinates).
    """

    q: Float[Array, " nq"]
    cost: Float[Array, ""]
    iterations: Int[Array, ""]
    converged: Bool[Array, ""]
    sd: Float[Array, " nv"]


class IKResult(eqx.Module):
    """Inverse kinematics of a trajectory.

    Attributes:
        q: configurations (nframe, nq), MuJoCo qpos layout, radians and metres.
        marker_rms: root-mean-square distance [m] between model and measured markers over the
            markers observed in each frame with a positive weight, (nframe,); NaN if none.
        marker_max: largest such distance [m], (nframe,).
        marker_error: distance [m] per marker, NaN where not observed or weight 0,
            (nframe, nmarker).
        cost: objective value per frame, (nframe,).
        converged: convergence flag per frame, (nframe,).
        iterations: iterations used per frame, (nframe,).
        coordinate_sd: how well the markers determine each coordinate: its standard
            deviation [rad or m] for independent marker noise of ``marker_noise`` per axis,
            to first order at the solution (:func:`coordinate_uncertainty`), (nframe, nv) in
            the speeds' layout; 0 for locked coordinates, ``inf`` where not determined.
        marker_positions: the model's markers at the solution [m], world frame,
            (nframe, nmarker, 3).
    """

    q: Float[Array, "nframe nq"]
    marker_rms: Float[Array, " nframe"]
    marker_max: Float[Array, " nframe"]
    marker_error: Float[Array, "nframe nmarker"]
    cost: Float[Array, " nframe"]
    converged: Bool[Array, " nframe"]
    iterations: Int[Array, " nframe"]
    coordinate_sd: Float[Array, "nframe nv"]
    marker_positions: Float[Array, "nframe nmarker 3"]


# ---------------------------------------------------------------------------------------------
# tangent-space structure


def _dof_layout(skel: Skeleton):
    """Per velocity coordinate: its q index if the joint is scalar-parametrised, else -1."""
    q_of_v = []
    for j, (a, _), (_b, m) in zip(skel.joints, skel.q_slices, skel.v_slices, strict=True):
        if j.kind in ("ball", "free"):
            q_of_v += [-1] * m
        else:
            q_of_v += [a + k for k in range(m)]
    return tuple(q_of_v)


def _quat_exp(theta):
    """Unit quaternion of the rotation vector ``theta`` (exponential map), safe at zero."""
    n2 = sp.dot(theta, theta)
    small = n2 < 1e-12
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    half = 0.5 * n
    # sin(|t|/2)/|t| and cos(|t|/2) with their Taylor series near zero
    s = jnp.where(small, 0.5 - n2 / 48.0, jnp.sin(half) / n)
    c = jnp.where(small, 1.0 - n2 / 8.0, jnp.cos(half))
    return jnp.concatenate([c[None], s * theta])


def retract(skel: Skeleton, q: Float[Array, " nq"], dv: Float[Array, " nv"]) -> Float[Array, " nq"]:
    """Move configuration ``q`` by the tangent step ``dv`` (a ``qd * dt``-sized vector).

    Hinge, slide and custom coordinates add ``dv``; a ball joint's quaternion is multiplied on
    the right by ``exp(dv/2)`` (rotation vector in the frame after the joint, as its ``qd``); a
    free joint's position adds the world-frame ``dv[0:3]`` and its quaternion turns by the
    body-frame ``dv[3:6]``. Quaternions are renormalised.

    Args:
        skel: the skeleton.
        q: configuration (nq,).
        dv: tangent step (nv,).

    Returns:
        The moved configuration (nq,).
    """
    q_of_v = np.asarray(_dof_layout(skel), dtype=np.int64)
    scalar_v = np.nonzero(q_of_v >= 0)[0]
    if scalar_v.size == skel.nv:
        return q + dv  # no quaternion: q and dv have the same layout
    # scalar coordinates: one gathered add; quaternion joints: exponential map
    add = np.full(skel.nq, skel.nv)
    add[q_of_v[scalar_v]] = scalar_v
    out = q + jnp.concatenate([dv, jnp.zeros(1, dv.dtype)])[add]
    for j, (a, _n), (b, _m) in zip(skel.joints, skel.q_slices, skel.v_slices, strict=True):
        if j.kind == "ball":
            qn = sp.quat_multiply(q[a : a + 4], _quat_exp(dv[b : b + 3]))
            out = out.at[a : a + 4].set(qn / jnp.sqrt(sp.dot(qn, qn)))
        elif j.kind == "free":
            qn = sp.quat_multiply(q[a + 3 : a + 7], _quat_exp(dv[b + 3 : b + 6]))
            pos = q[a : a + 3] + dv[b : b + 3]
            out = out.at[a : a + 7].set(jnp.concatenate([pos, qn / jnp.sqrt(sp.dot(qn, qn))]))
    return out


class _Structure(eqx.Module):
    """Static description of the unknowns (hashable, so it is a jit cache key)."""

    free_v: tuple[int, ...] = eqx.field(static=True)  # velocity indices that are unknowns
    free_q: tuple[int, ...] = eqx.field(static=True)  # their q index, -1 for quaternion dofs
    nv: int = eqx.field(static=True)


def _structure(skel: Skeleton, locked_v: np.ndarray) -> _Structure:
    q_of_v = _dof_layout(skel)
    free_v = tuple(int(k) for k in range(skel.nv) if not locked_v[k])
    return _Structure(free_v, tuple(q_of_v[k] for k in free_v), skel.nv)


# ---------------------------------------------------------------------------------------------
# one frame


def _marker_world(skel: Skeleton, q, expand=None):
    """Marker positions from one forward-kinematics pass, gathered per marker at once."""
    kin = forward_kinematics(skel, q if expand is None else expand(q))
    idx = np.asarray(skel.marker_body)
    R = kin.rotation[idx]
    # R p as an elementwise multiply-add (no dot: keeps float32 exact on tensor-core GPUs)
    return kin.position[idx] + (R * skel.marker_pos[:, None, :]).sum(-1)


def _weighting(targets, wm):
    """Per-marker residual scale sqrt(w_i / W) (0 for missing markers) and the clean targets."""
    present = jnp.isfinite(targets).all(-1) & (wm > 0)
    w = jnp.where(present, wm, 0.0)
    wtot = w.sum()
    scale = jnp.sqrt(w / jnp.where(wtot > 0, wtot, 1.0))
    return scale, jnp.where(present[:, None], targets, 0.0)


def _coord_residual(q, cvalue, cweight):
    on = jnp.isfinite(cvalue) & (cweight > 0)
    cw = jnp.sqrt(jnp.where(on, cweight, 0.0))
    return jnp.where(on, cw * (q - jnp.where(on, cvalue, 0.0)), 0.0), cw


def _residual(skel, q, targets, wm, cvalue, cweight, expand=None):
    """Weighted residual vector (half its squared norm is the objective) and the markers."""
    x = _marker_world(skel, q, expand)
    scale, m = _weighting(targets, wm)
    r_mark = ((x - m) * scale[:, None]).reshape(-1)
    if cweight is None:
        return r_mark, x
    return jnp.concatenate([r_mark, _coord_residual(q, cvalue, cweight)[0]]), x


def _marker_jacobian(skel, q, slot, nfree, expand):
    """Marker Jacobian (nmarker, 3, nfree) and positions (nmarker, 3) at ``q``.

    With respect to the free tangent unknowns (``slot``: where each speed reads the unknowns,
    ``nfree`` for none), through the retraction and ``expand``.
    """
    dtype = q.dtype
    x0 = jnp.zeros(nfree, dtype)

    def step(x):
        y = retract(skel, q, jnp.concatenate([x, jnp.zeros(1, dtype)])[slot])
        return y if expand is None else expand(y)

    if skel.nq == skel.nv:
        # q and qd of the same layout (no ball or free joints): the coordinates' tangent is the
        # speeds' one, so the geometric marker Jacobian (one forward pass) times the cheap
        # derivative of the (expanded) coordinates with respect to the unknowns
        def both(x):
            y = step(x)
            return y, y

        dq, qf = jax.jacfwd(both, has_aux=True)(x0)
        Jv, xm = marker_velocity_jacobian_and_positions(skel, qf)
        return jnp.einsum("kav,vf->kaf", Jv, dq), xm

    def markers(x):
        xm = _marker_world(skel, step(x))
        return xm, xm

    return jax.jacfwd(markers, has_aux=True)(x0)


class _Frame(eqx.Module):
    """What the solver needs of one frame (arrays only, so frames stack for scan/vmap)."""

    targets: Array  # (nmarker, 3)
    weights: Array  # (nmarker,)
    cvalue: Array | None  # (nq,) or None
    q_init: Array  # (nq,)
    budget: Array  # iteration budget, int
    mode: Array  # int: 0 all coordinates at once, 1 root stage first, 2 tree stages
    fresh: Array  # bool: start from q_init (else from the previous frame, when warm-started)
    candidate: Array  # bool: one of several starts of the first frame (keep the best)


def _solve(
    skel, st: _Structure, fr: _Frame, cweight, lower, upper, table, tol, S0=None, expand=None
):
    """Projected Levenberg-Marquardt on the free tangent coordinates of one frame.

    The model Hessian is ``J^T J + S``: Gauss-Newton plus a structured secant estimate ``S`` of
    the second-order term ``sum_k r_k d2 r_k`` (Dennis, Gay & Welsch 1981, the NL2SOL update).
    With residuals of several centimetres (a model that fits the markers poorly) plain
    Gauss-Newton converges only linearly; the secant term restores fast local convergence.
    ``S`` starts at ``S0`` (the previous frame's estimate in a warm-started sequence) or zero,
    and is dropped whenever a step of the augmented model is rejected.

    One ``while_loop`` holds the only linearisation (so the compiled program holds one copy of
    the Jacobian). The loop frees the coordinates in stages, row ``fr.mode`` of the static
    ``table`` (stage of each free coordinate): in phase ``k`` the coordinates of stage ``<= k``
    are unknowns and the others are held; a phase ends on convergence, on a stall or when its
    share of half the budget is spent, and the last phase (all coordinates) gets the rest.

    Returns:
        (:class:`IKFrameResult`, marker positions (nmarker, 3), final ``S``).
    """
    dtype = fr.q_init.dtype
    nfree = len(st.free_v)
    free_v = np.asarray(st.free_v, dtype=np.int32)
    qidx = np.asarray(st.free_q, dtype=np.int64)
    scalar_np = qidx >= 0
    scalar = jnp.asarray(scalar_np)
    qsafe = np.where(scalar_np, qidx, 0)
    lo = jnp.where(scalar, lower[qsafe], -jnp.inf)
    hi = jnp.where(scalar, upper[qsafe], jnp.inf)
    cvalue = fr.cvalue
    scale, m = _weighting(fr.targets, fr.weights)
    if cweight is not None:
        # d r_coord / d dv: sqrt(c_j) on the scalar coordinate j of each free dof
        onehot = np.zeros((skel.nq, nfree))
        onehot[qsafe[scalar_np], np.nonzero(scalar_np)[0]] = 1.0

    # static gathers instead of scatters (cheaper to compile and to batch):
    # box of every q entry (infinite unless a free scalar coordinate) ...
    free_scalar_q = np.zeros(skel.nq, bool)
    free_scalar_q[qsafe[scalar_np]] = True
    lo_q = jnp.where(jnp.asarray(free_scalar_q), lower, -jnp.inf)
    hi_q = jnp.where(jnp.asarray(free_scalar_q), upper, jnp.inf)
    # ... and where each tangent coordinate reads the unknowns (nfree: a zero slot)
    slot = np.full(st.nv, nfree)
    slot[free_v] = np.arange(nfree)

    def coords(q):
        return jnp.where(scalar, q[qsafe], 0.0)

    def clip_q(q):
        return jnp.clip(q, lo_q, hi_q)

    def step_q(q, x):
        return retract(skel, q, jnp.concatenate([x, jnp.zeros(1, dtype)])[slot])

    def linearise(q):
        Jm, xm = _marker_jacobian(skel, q, slot, nfree, expand)
        r = ((xm - m) * scale[:, None]).reshape(-1)
        J = (Jm * scale[:, None, None]).reshape(-1, nfree)
        if cweight is not None:
            rc, cw = _coord_residual(q, cvalue, cweight)
            r = jnp.concatenate([r, rc])
            J = jnp.concatenate([J, cw[:, None] * jnp.asarray(onehot, dtype)])
        return r, J, xm

    if nfree == 0:
        r, xm = _residual(skel, fr.q_init, fr.targets, fr.weights, cvalue, cweight, expand)
        q_out = fr.q_init if expand is None else expand(fr.q_init)
        res = IKFrameResult(
            q_out,
            0.5 * jnp.sum(r * r),
            jnp.asarray(0),
            jnp.asarray(True),
            jnp.zeros(skel.nv, dtype),
        )
        return res, xm, jnp.zeros((0, 0), dtype)

    eye = jnp.eye(nfree, dtype=dtype)
    eps = jnp.asarray(jnp.finfo(dtype).eps, dtype)
    table_np = np.asarray(table, dtype=int).reshape(len(table), nfree)  # static tuples
    stages = jnp.asarray(table_np)[fr.mode]
    last = jnp.asarray(table_np.max(axis=1, initial=0))[fr.mode]
    budget = jnp.asarray(fr.budget)
    per_phase = jnp.maximum(budget // (2 * jnp.maximum(last, 1)), 1)

    def body(s):
        # the first pass only linearises at the start point (lam < 0 marks it)
        q, r, J, S, cost, lam, nu, phase = (
            s["q"],
            s["r"],
            s["J"],
            s["S"],
            s["cost"],
            s["lam"],
            s["nu"],
            s["phase"],
        )
        first = lam < 0
        free_now = stages <= phase
        S = jnp.where(phase < last, 0.0, S)
        g = J.T @ r
        Hgn = J.T @ J
        H = Hgn + S
        c = coords(q)
        active = (scalar & (c <= lo) & (g > 0)) | (scalar & (c >= hi) & (g < 0)) | ~free_now
        keep = ~active
        dg = jnp.diagonal(Hgn)
        d = jnp.maximum(dg, 1e-9 * (1.0 + jnp.max(dg)))
        damp = jnp.maximum(lam, 0.0) * jnp.diag(d)
        both = keep[:, None] & keep[None, :]
        fixed = jnp.where(active, 1.0, 0.0) * eye
        # the augmented model's step is used only where it is a descent direction of positive
        # curvature, else the Gauss-Newton step. Both systems go to one batched LU solve: two
        # independent LAPACK calls in a vmapped while loop can deadlock XLA's CPU runtime.
        b = jnp.where(keep, -g, 0.0)
        A_aug = jnp.where(both, H + damp, 0.0) + fixed
        A_gn = jnp.where(both, Hgn + damp, 0.0) + fixed
        X = jnp.linalg.solve(jnp.stack([A_aug, A_gn]), jnp.stack([b, b])[..., None])[..., 0]
        dx_aug, dx_gn = X[0], X[1]
        use_aug = jnp.all(jnp.isfinite(dx_aug)) & (dx_aug @ (A_aug @ dx_aug) > 0) & (g @ dx_aug < 0)
        dx = jnp.where(use_aug, dx_aug, dx_gn)
        H = jnp.where(use_aug, H, Hgn)
        dx = jnp.where(first | ~jnp.all(jnp.isfinite(dx)), 0.0, dx)
        q_try = jnp.where(first, q, clip_q(step_q(q, dx)))
        # the step actually taken after projection (equal to dx for unbounded coordinates)
        dx_eff = jnp.where(scalar, coords(q_try) - c, dx)
        r_new, J_new, x_new = linearise(q_try)
        cost_new = 0.5 * jnp.sum(r_new * r_new)
        pred = -(g @ dx_eff + 0.5 * dx_eff @ (H @ dx_eff))
        rho = (cost - cost_new) / jnp.where(pred > 0, pred, eps)
        ok = jnp.isfinite(cost_new) & (cost_new <= cost) & (pred >= 0)
        accept = first | ok
        # secant update of S (Dennis, Gay & Welsch 1981, eq. 3.4, with their sizing factor)
        y_sharp = (J_new - J).T @ r_new
        y = J_new.T @ r_new - g
        sv = dx_eff
        sSs = sv @ (S @ sv)
        tau = jnp.where(
            jnp.abs(sSs) > 0, jnp.minimum(1.0, jnp.abs(sv @ y_sharp) / jnp.abs(sSs)), 1.0
        )
        S_sized = tau * S
        ys = y @ sv
        z = y_sharp - S_sized @ sv
        good = ys > 1e-12 * jnp.sqrt((y @ y) * (sv @ sv)) + jnp.finfo(dtype).tiny
        ys_safe = jnp.where(good, ys, 1.0)
        S_upd = (
            S_sized
            + (jnp.outer(z, y) + jnp.outer(y, z)) / ys_safe
            - (z @ sv) * jnp.outer(y, y) / (ys_safe * ys_safe)
        )
        S = jnp.where(first, S, jnp.where(ok, jnp.where(good, S_upd, S), 0.0))
        lam_acc = jnp.where(first, 1e-3, lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3))
        lam = jnp.where(accept, lam_acc, lam * nu)
        nu = jnp.where(accept, 2.0, 2.0 * nu)
        small_step = jnp.max(jnp.abs(dx_eff), initial=0.0) <= tol
        no_gain = cost - cost_new <= 4 * eps * cost
        q = jnp.where(accept, q_try, q)
        r = jnp.where(accept, r_new, r)
        J = jnp.where(accept, J_new, J)
        xm = jnp.where(accept, x_new, s["x"])
        cost = jnp.where(accept, cost_new, cost)
        # MINPACK's gradient test: the residual is orthogonal to every free Jacobian column
        g_now = J.T @ r
        c_now = coords(q)
        blocked = (scalar & (c_now <= lo) & (g_now > 0)) | (scalar & (c_now >= hi) & (g_now < 0))
        pg = jnp.where(blocked | ~free_now, 0.0, g_now)
        colnorm = jnp.sqrt(jnp.sum(J * J, axis=0)) * jnp.sqrt(2.0 * cost)
        ortho = jnp.all(jnp.abs(pg) <= 1e-8 * colnorm)
        stalled = ~first & (lam > 1e16)
        # a stall where no step lowers the computed cost any more (MINPACK's "no further
        # reduction is possible" at rounding level) is a minimum if the point is stationary to
        # 1e-6: the tolerance asked for more than the arithmetic can tell
        at_rounding = stalled & jnp.all(jnp.abs(pg) <= 1e-6 * colnorm)
        conv = (~first & accept & (small_step | no_gain)) | ortho | at_rounding
        it = s["it"] + jnp.where(first, 0, 1)
        # a phase ends on convergence, stall or its budget; the last one frees everything
        to_next = (phase < last) & (conv | stalled | (it >= (phase + 1) * per_phase))
        phase = phase + jnp.where(to_next, 1, 0)
        lam = jnp.where(to_next, 1e-3, lam)
        nu = jnp.where(to_next, 2.0, nu)
        done = ~to_next & (conv | stalled) & (phase == last)
        return dict(
            q=q,
            r=r,
            J=J,
            S=S,
            x=xm,
            cost=cost,
            lam=lam,
            nu=nu,
            it=it,
            phase=phase,
            done=done,
            conv=conv & ~to_next & (phase == last),
        )

    nres = 3 * fr.targets.shape[0] + (0 if cweight is None else skel.nq)
    s0 = dict(
        q=clip_q(fr.q_init),
        r=jnp.zeros(nres, dtype),
        J=jnp.zeros((nres, nfree), dtype),
        S=jnp.zeros((nfree, nfree), dtype) if S0 is None else S0,
        x=jnp.zeros(fr.targets.shape, dtype),
        cost=jnp.asarray(jnp.inf, dtype),
        lam=jnp.asarray(-1.0, dtype),
        nu=jnp.asarray(2.0, dtype),
        it=jnp.asarray(0),
        phase=jnp.asarray(0),
        done=jnp.asarray(False),
        conv=jnp.asarray(False),
    )

    def cond(s):
        return (s["lam"] < 0) | ((s["it"] < budget) & ~s["done"])

    s = jax.lax.while_loop(cond, body, s0)
    q_out = s["q"] if expand is None else expand(s["q"])
    # the spread per metre of marker noise, from the last accepted linearisation
    row_var = jnp.concatenate(
        [jnp.repeat(scale * scale, 3), jnp.zeros(nres - 3 * fr.targets.shape[0], dtype)]
    )
    sd = jnp.zeros(skel.nv, dtype).at[free_v].set(_gauss_newton_sd(s["J"], row_var))
    res = IKFrameResult(q_out, s["cost"], s["it"], s["conv"], sd)
    return res, s["x"], s["S"]


def _gauss_newton_sd(J, row_var):
    """Standard deviations of least-squares unknowns for residual noise variances per row.

    ``sqrt(diag(A^-1 J^T diag(row_var) J A^-1))`` with ``A = J^T J``; ``inf`` for unknowns
    with weight in a direction that ``J`` does not see.
    """
    n = J.shape[1]
    dtype = J.dtype
    A = J.T @ J
    B = (J * row_var[:, None]).T @ J
    lam, V = jnp.linalg.eigh(A)
    ok = lam > jnp.max(lam) * 10 * jnp.finfo(dtype).eps * n
    inv = jnp.where(ok, 1.0 / jnp.where(ok, lam, 1.0), 0.0)
    Ainv = (V * inv) @ V.T
    var = jnp.diagonal(Ainv @ B @ Ainv)
    blind = jnp.sum(jnp.where(ok, 0.0, V * V), axis=1) > 1e-6
    return jnp.where(blind, jnp.inf, jnp.sqrt(jnp.maximum(var, 0.0)))


# ---------------------------------------------------------------------------------------------
# argument checking


def _as_mask(skel: Skeleton, locked, name: str) -> np.ndarray:
    """Host-side locked flags in velocity layout from a (nq,) boolean array (or None)."""
    locked_v = np.zeros(skel.nv, bool)
    if locked is None:
        return locked_v
    try:
        arr = np.asarray(locked)
    except Exception as e:  # a traced array cannot define the static structure
        raise TypeError(f"`{name}` must be a concrete boolean array (nq,), not traced") from e
    if arr.shape != (skel.nq,):
        raise ValueError(f"`{name}` must have shape (nq,) = ({skel.nq},), got {arr.shape}")
    arr = arr.astype(bool)
    for j, (a, n), (b, m) in zip(skel.joints, skel.q_slices, skel.v_slices, strict=True):
        seg = arr[a : a + n]
        if j.kind in ("ball", "free"):
            if seg.any() and not seg.all():
                raise ValueError(
                    f"`{name}`: {j.kind} joint '{j.name}' must be locked as a whole "
                    f"(all {n} entries of its q slice), got {seg.tolist()}"
                )
            locked_v[b : b + m] = seg.all()
        else:
            locked_v[b : b + m] = seg
    return locked_v


def _check_bounds(skel: Skeleton, lower, upper, dtype):
    nq = skel.nq
    lo = jnp.full((nq,), -jnp.inf, dtype) if lower is None else jnp.asarray(lower, dtype)
    hi = jnp.full((nq,), jnp.inf, dtype) if upper is None else jnp.asarray(upper, dtype)
    for name, arr in (("lower", lo), ("upper", hi)):
        if arr.shape != (nq,):
            raise ValueError(f"`{name}` must have shape (nq,) = ({nq},), got {arr.shape}")
    qv = np.asarray(_dof_layout(skel))
    quat_q = np.setdiff1d(np.arange(nq), qv[qv >= 0])
    if quat_q.size and not isinstance(lo, jax.core.Tracer):
        if np.isfinite(np.asarray(lo)[quat_q]).any() or np.isfinite(np.asarray(hi)[quat_q]).any():
            raise ValueError(
                "`lower`/`upper`: entries of ball/free joint q slices must be -inf/+inf "
                f"(limits apply to scalar coordinates only); q indices {quat_q.tolist()}"
            )
    if not isinstance(lo, jax.core.Tracer) and not isinstance(hi, jax.core.Tracer):
        bad = np.nonzero(np.asarray(lo) > np.asarray(hi))[0]
        if bad.size:
            raise ValueError(f"`lower` > `upper` at q indices {bad.tolist()}")
    return lo, hi


def _check_weights(weights, nframe, nmarker, dtype):
    w = jnp.asarray(weights, dtype)
    if w.shape not in ((nmarker,), (nframe, nmarker)):
        raise ValueError(
            f"`weights` must have shape (nmarker,) = ({nmarker},) or (nframe, nmarker) = "
            f"({nframe}, {nmarker}), got {w.shape}"
        )
    if not isinstance(w, jax.core.Tracer):
        wn = np.asarray(w)
        if np.isnan(wn).any() or (wn < 0).any():
            raise ValueError("`weights` must be finite and >= 0 (0 disables a marker)")
    return jnp.broadcast_to(w, (nframe, nmarker))


def _check_tasks(skel, tasks, nframe, dtype):
    if tasks is None:
        return None, None
    if isinstance(tasks, tuple | list) and len(tasks) == 2:
        tasks = CoordinateTasks(*tasks)
    if not isinstance(tasks, CoordinateTasks):
        raise TypeError(
            "`coordinate_tasks` must be a CoordinateTasks(value, weight) or a (value, weight) "
            f"pair, got {type(tasks).__name__}"
        )
    nq = skel.nq
    value = jnp.asarray(tasks.value, dtype)
    weight = jnp.asarray(tasks.weight, dtype)
    if weight.shape != (nq,):
        raise ValueError(
            f"`coordinate_tasks.weight` must have shape (nq,) = ({nq},), got {weight.shape}"
        )
    if value.shape not in ((nq,), (nframe, nq)):
        raise ValueError(
            f"`coordinate_tasks.value` must have shape (nq,) = ({nq},) or (nframe, nq) = "
            f"({nframe}, {nq}), got {value.shape}"
        )
    if not isinstance(weight, jax.core.Tracer):
        wn = np.asarray(weight)
        if np.isnan(wn).any() or (wn < 0).any():
            raise ValueError("`coordinate_tasks.weight` must be finite and >= 0")
        qv = np.asarray(_dof_layout(skel))
        quat_q = np.setdiff1d(np.arange(nq), qv[qv >= 0])
        if quat_q.size and (wn[quat_q] != 0).any():
            raise ValueError(
                "`coordinate_tasks.weight`: entries of ball/free joint q slices must be 0 "
                f"(tasks act on scalar coordinates only); q indices {quat_q.tolist()}"
            )
    return jnp.broadcast_to(value, (nframe, nq)), weight


def _check_targets(skel, marker_targets, dtype):
    m = jnp.asarray(marker_targets)
    if not jnp.issubdtype(m.dtype, jnp.floating):
        m = m.astype(dtype)
    if m.ndim != 3 or m.shape[1:] != (len(skel.marker_names), 3):
        raise ValueError(
            f"`marker_targets` must have shape (nframe, nmarker, 3) with nmarker = "
            f"{len(skel.marker_names)} (the skeleton's markers, in order), got {m.shape}"
        )
    return m


# ---------------------------------------------------------------------------------------------
# public API


def ik_frame(
    skel: Skeleton,
    marker_targets: Float[_In, "nmarker 3"],
    weights: Float[_In, " nmarker"],
    q_init: Float[_In, " nq"],
    *,
    coordinate_value: Float[_In, " nq"] | None = None,
    coordinate_weight: Float[_In, " nq"] | None = None,
    lower: Float[_In, " nq"] | None = None,
    upper: Float[_In, " nq"] | None = None,
    locked=None,
    max_iter: int = 50,
    tol: float = 1e-8,
    init: str = "q0",
    expand=None,
    marker_noise: float = 1e-3,
) -> IKFrameResult:
    """Solve the inverse kinematics of one frame from ``q_init`` (see the module docstring).

    Pure and not jitted: callers ``vmap`` over frames and ``jit``. ``locked`` (a concrete
    (nq,) boolean array) is static structure; everything else may be traced.

    Args:
        skel: skeleton with markers.
        marker_targets: measured marker positions [m], (nmarker, 3), NaN where missing.
        weights: marker weights (nmarker,), >= 0.
        q_init: starting configuration (nq,); locked coordinates keep its values.
        coordinate_value: coordinate task targets (nq,), optional.
        coordinate_weight: coordinate task weights (nq,), optional (0 = no task).
        lower: lower limits (nq,) of clamped coordinates (-inf elsewhere), optional.
        upper: upper limits (nq,), optional.
        locked: coordinates held at ``q_init`` (nq,) booleans, optional.
        max_iter: iteration budget.
        tol: convergence tolerance on the largest step component [rad or m].
        init: ``"q0"`` (solve all coordinates from ``q_init``), ``"root"`` or ``"tree"``
            (staged solves, see :func:`inverse_kinematics`).
        expand: optional map ``q -> q`` applied before the kinematics (see
            :func:`inverse_kinematics`).
        marker_noise: marker noise [m] for ``IKFrameResult.sd`` (default 1 mm).

    Returns:
        :class:`IKFrameResult`.
    """
    dtype = jnp.result_type(q_init, skel.marker_pos)
    q_init = jnp.asarray(q_init, dtype)
    if q_init.shape != (skel.nq,):
        raise ValueError(
            f"`q_init` must have shape (nq,) = ({skel.nq},), got {q_init.shape}; ik_frame acts "
            "on one frame, use inverse_kinematics for trajectories"
        )
    m = _check_targets(skel, jnp.asarray(marker_targets)[None], dtype)[0]
    w = _check_weights(weights, 1, m.shape[0], dtype)[0]
    cv, cw = (None, None)
    if coordinate_weight is not None:
        value = jnp.zeros(skel.nq, dtype) if coordinate_value is None else coordinate_value
        cv, cw = _check_tasks(skel, CoordinateTasks(value, coordinate_weight), 1, dtype)
        cv = cv[0]
    lo, hi = _check_bounds(skel, lower, upper, dtype)
    locked_v = _as_mask(skel, locked, "locked")
    st = _structure(skel, locked_v)
    table = _stage_table(skel, st)
    mode = jnp.asarray(_MODES[init])
    fr = _Frame(
        m, w, cv, q_init, jnp.asarray(max_iter), mode, jnp.asarray(True), jnp.asarray(False)
    )
    tol = jnp.asarray(tol, dtype)
    res, _, _ = _solve(skel, st, fr, cw, lo, hi, table, tol, None, expand)
    return eqx.tree_at(lambda r: r.sd, res, res.sd * jnp.asarray(marker_noise, dtype))


_MODES = {"q0": 0, "root": 1, "tree": 2}


def _stage_table(skel: Skeleton, st: _Structure) -> tuple[tuple[int, ...], ...]:
    """Stage of every free tangent coordinate for each cold-start mode (static).

    Row 0 (``init="q0"``): all 0; row 1 (``"root"``): root joints 0, the rest 1; row 2
    (``"tree"``): the depth of the joint's body in the tree, renumbered without gaps.
    """
    depth = np.zeros(skel.nbody, int)
    for b, p in enumerate(skel.parent):
        depth[b] = 0 if p < 0 else depth[p] + 1
    per_v = np.zeros(skel.nv, int)
    for body, (b, m) in zip(skel.joint_body, skel.v_slices, strict=True):
        per_v[b : b + m] = depth[body]
    free = np.asarray(st.free_v, dtype=np.int64)
    stage = per_v[free] if free.size else np.zeros(0, int)
    _, dense = np.unique(stage, return_inverse=True)
    return (
        tuple(0 for _ in stage),
        tuple(int(k > 0) for k in stage),
        tuple(int(k) for k in dense.reshape(-1)),
    )


def _cold_starts(q0, lower, upper, keep, fractions=(0.25, 0.5, 0.75)) -> np.ndarray:
    """Cold starts: ``q0``, then ``q0`` with bounded coordinates moved into their range.

    Every bounded coordinate not in ``keep`` goes to ``lower + f (upper - lower)`` for each
    fraction ``f``; the result is (1 + nfraction, nq).
    """
    q0 = np.asarray(q0, float)
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    box = np.isfinite(lo) & np.isfinite(hi) & ~np.asarray(keep, bool)
    lo_s, hi_s = np.where(box, lo, 0.0), np.where(box, hi, 0.0)
    return np.stack([q0] + [np.where(box, lo_s + f * (hi_s - lo_s), q0) for f in fractions])


def _root_q(skel: Skeleton) -> np.ndarray:
    out = np.zeros(skel.nq, bool)
    for body, (a, n) in zip(skel.joint_body, skel.q_slices, strict=True):
        if skel.parent[body] == -1:
            out[a : a + n] = True
    return out


def marker_errors(
    skel: Skeleton,
    q: Float[_In, " nq"],
    marker_targets: Float[_In, "nmarker 3"],
    weights: Float[_In, " nmarker"] | None = None,
) -> tuple[Float[Array, " nmarker"], Float[Array, ""], Float[Array, ""]]:
    """Distance of each model marker from its measurement, and their RMS and maximum.

    Markers with a NaN measurement or a zero weight are excluded (their distance is NaN).

    Returns:
        (distance (nmarker,) [m], rms [m], max [m]); rms and max are NaN if no marker counts.
    """
    return _errors(_marker_world(skel, q), jnp.asarray(marker_targets), weights)


def _errors(x, marker_targets, weights):
    use = jnp.isfinite(marker_targets).all(-1)
    if weights is not None:
        use = use & (jnp.asarray(weights) > 0)
    diff = x - jnp.where(use[:, None], marker_targets, 0.0)
    d = jnp.sqrt(jnp.sum(diff * diff, -1))
    n = use.sum()
    d0 = jnp.where(use, d, 0.0)
    rms = jnp.where(n > 0, jnp.sqrt(jnp.sum(d0 * d0) / jnp.maximum(n, 1)), jnp.nan)
    mx = jnp.where(n > 0, jnp.max(d0, initial=0.0), jnp.nan)
    return jnp.where(use, d, jnp.nan), rms, mx


@functools.partial(filter_jit_with_options, options=classic_emitter_options)
def _run(skel, st, frames: _Frame, cw, lo, hi, table, tol, warm, carry, expand):
    """Solve a block of frames; ``carry`` = (q, S, cost) of the frame before the block (warm).

    A candidate frame (one of several starts of the same first frame) replaces the carry only
    if its cost is lower than the carry's, so the next frame starts from the best candidate.
    Traced at full precision (:func:`jaxbio._xla.full_precision`: no TF32 on GPUs).
    """
    with full_precision():
        return _run_body(skel, st, frames, cw, lo, hi, table, tol, warm, carry, expand)


def _run_body(skel, st, frames, cw, lo, hi, table, tol, warm, carry, expand):
    if warm:

        def step(carry, fr):
            q_prev, S_prev, c_prev = carry
            fr = eqx.tree_at(lambda f: f.q_init, fr, jnp.where(fr.fresh, fr.q_init, q_prev))
            S_in = jnp.where(fr.fresh, 0.0, S_prev)
            res, x, S = _solve(skel, st, fr, cw, lo, hi, table, tol, S_in, expand)
            worse = fr.candidate & ~(res.cost < c_prev)
            new = (
                jnp.where(worse, q_prev, res.q),
                jnp.where(worse, S_prev, S),
                jnp.where(worse, c_prev, res.cost),
            )
            return new, (res, x)

        carry, (out, x) = jax.lax.scan(step, carry, frames)
    else:
        out, x, _ = jax.vmap(lambda fr: _solve(skel, st, fr, cw, lo, hi, table, tol, None, expand))(
            frames
        )
    d, rms, mx = jax.vmap(_errors)(x, frames.targets, frames.weights)
    res = IKResult(out.q, rms, mx, d, out.cost, out.converged, out.iterations, out.sd, x)
    return res, carry


def inverse_kinematics(
    skel: Skeleton,
    marker_targets: Float[_In, "nframe nmarker 3"],
    weights: Float[_In, "*wframe nmarker"],
    *,
    coordinate_tasks: CoordinateTasks | tuple | None = None,
    q0: Float[_In, "*qframe nq"] | None = None,
    lower: Float[_In, " nq"] | None = None,
    upper: Float[_In, " nq"] | None = None,
    locked: Sequence[bool] | np.ndarray | None = None,
    max_iter: int = 30,
    first_iter: int | None = None,
    tol: float = 1e-8,
    warm_start: bool = True,
    init: str = "multi",
    expand=None,
    chunk_size: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    throw: bool = False,
    marker_noise: float = 1e-3,
) -> IKResult:
    """Solve marker-based inverse kinematics for every frame of a trajectory.

    Minimises, frame by frame, OpenSim's IK objective (module docstring) over the unlocked
    coordinates, within ``[lower, upper]``.

    With ``warm_start=True`` the frames are solved in order (``lax.scan``): frame 0 from
    ``q0`` with ``first_iter`` iterations, each later frame from the previous solution with
    ``max_iter`` iterations (OpenSim's assemble-then-track). With ``warm_start=False`` the
    frames are independent (``vmap``), each from ``q0`` (one pose or one per frame) with
    ``first_iter`` iterations.

    A solve that starts from ``q0`` (a cold start) is staged to keep away from poor local
    minima when ``q0`` is far from the data: ``init="root"`` first fits the root degrees of
    freedom (the joints of the bodies attached to the world: a rigid registration) with the
    rest held at ``q0``, then all coordinates; ``init="tree"`` then frees the joints one tree
    level deeper at a time (hips and lumbar, then knees and shoulders, ...), each stage
    starting from the previous one; ``init="q0"`` starts the full solve directly. With
    ``init="multi"`` (warm-started sequences) the first frame is solved from several starts,
    one after the other in the same scan: ``q0`` unstaged, and ``q0`` with every bounded
    non-root coordinate at 25, 50 and 75 % of its range, each root-staged and tree-staged; the
    lowest-cost solution is frame 0 and starts frame 1. (Models that fit the markers poorly
    have many local minima; no single start finds the best one on every trial.) Independent
    frames use ``"root"`` for ``"multi"``.

    Args:
        skel: skeleton with markers; ``marker_targets`` follows ``skel.marker_names``.
        marker_targets: measured positions [m], (nframe, nmarker, 3), NaN where missing.
        weights: marker weights, (nmarker,) or (nframe, nmarker), >= 0.
        coordinate_tasks: optional :class:`CoordinateTasks` (or ``(value, weight)``).
        q0: initial pose (nq,) or per frame (nframe, nq); ``skel.neutral_q()`` by default.
            Locked coordinates keep these values.
        lower: lower limits (nq,) for clamped coordinates (-inf where free).
        upper: upper limits (nq,).
        locked: (nq,) booleans (concrete): coordinates removed from the unknowns.
        max_iter: iteration budget per warm-started frame.
        first_iter: budget of a cold solve (from ``q0``), default ``4 * max_iter``.
        tol: convergence tolerance on the largest step component [rad or m].
        warm_start: sequential warm-started solve (True) or independent frames (False).
        init: ``"multi"``, ``"tree"``, ``"root"`` or ``"q0"`` (see above).
        expand: optional pure map ``q -> q`` applied before the kinematics, for coordinates
            that are functions of others (OpenSim coordinate couplers: pass
            ``jax.tree_util.Partial(expand_coupled, info)``, a pytree, so that repeated calls
            reuse the compiled solver). Lock the coordinates it overwrites. The returned
            ``q`` is expanded.
        chunk_size: solve the frames in blocks of this many (the last one padded), carrying
            the warm start across blocks: one compiled program serves trials of any length,
            and ``progress`` is called after each block. Default: one block.
        progress: ``progress(frames_done, nframe)`` after each block.
        throw: raise ``RuntimeError`` if some frame did not converge.
        marker_noise: marker noise [m] per axis for ``IKResult.coordinate_sd`` (default
            1 mm), > 0.

    Returns:
        :class:`IKResult`.

    Raises:
        ValueError: on shapes or values that do not fit the skeleton (the message names the
            argument).
        RuntimeError: when ``throw`` and a frame did not converge.
    """
    if not skel.marker_names:
        raise ValueError("`skel` has no markers; inverse kinematics needs model markers")
    dtype = jnp.result_type(skel.marker_pos, jnp.asarray(marker_targets).dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = skel.marker_pos.dtype
    targets = _check_targets(skel, marker_targets, dtype).astype(dtype)
    nframe, nmarker = targets.shape[:2]
    if nframe == 0:
        raise ValueError("`marker_targets` has no frames (shape[0] == 0)")
    w = _check_weights(weights, nframe, nmarker, dtype)
    cv, cw = _check_tasks(skel, coordinate_tasks, nframe, dtype)
    q0 = np.asarray(skel.neutral_q(dtype) if q0 is None else q0, dtype=dtype)
    if q0.shape not in ((skel.nq,), (nframe, skel.nq)):
        raise ValueError(
            f"`q0` must have shape (nq,) = ({skel.nq},) or (nframe, nq) = ({nframe}, "
            f"{skel.nq}), got {q0.shape}"
        )
    q0 = np.broadcast_to(q0, (nframe, skel.nq))
    lo, hi = _check_bounds(skel, lower, upper, dtype)
    st = _structure(skel, _as_mask(skel, locked, "locked"))
    if int(max_iter) < 1:
        raise ValueError(f"`max_iter` must be >= 1, got {max_iter}")
    first_iter = 4 * int(max_iter) if first_iter is None else int(first_iter)
    if first_iter < 1:
        raise ValueError(f"`first_iter` must be >= 1, got {first_iter}")
    if init not in ("multi", *_MODES):
        raise ValueError(f"`init` must be 'multi', 'tree', 'root' or 'q0', got {init!r}")
    if not (np.isfinite(marker_noise) and marker_noise > 0):
        raise ValueError(
            f"`marker_noise` must be a positive distance in metres, got {marker_noise}"
        )
    table = _stage_table(skel, st)
    nfree = len(st.free_v)
    # the frames are assembled, sliced into blocks and the results joined on the host (numpy):
    # done with jax.numpy, each of these small operations is a compilation of its own
    np_dtype = np.dtype(dtype)
    targets_h = np.asarray(targets)
    w_h = np.asarray(w)
    cv_h = None if cv is None else np.asarray(cv)
    q0_h = q0
    if warm_start:
        mode0 = _MODES["tree" if init == "multi" else init]
        if init == "multi":
            # several starts of the first frame, solved in turn; the best one is kept
            keep = _root_q(skel) | np.asarray(_as_mask(skel, locked, "locked")[_v_of_q(skel)])
            starts = _cold_starts(q0_h[0], np.asarray(lo), np.asarray(hi), keep).astype(np_dtype)
            if expand is not None:
                starts = np.asarray(jax.vmap(expand)(jnp.asarray(starts)))
            cand_q = np.concatenate([q0_h[:1], starts, starts])
            cand_mode = np.r_[0, np.full(len(starts), 1), np.full(len(starts), 2)]
        else:
            cand_q = q0_h[:1]
            cand_mode = np.array([mode0])
        ncand = cand_q.shape[0]
        rows = np.r_[np.zeros(ncand, int), np.arange(1, nframe)]
        first = np.arange(rows.size) < ncand
        frames = _Frame(
            targets_h[rows],
            w_h[rows],
            None if cv_h is None else cv_h[rows],
            np.concatenate([cand_q, q0_h[1:]]),
            np.where(first, first_iter, int(max_iter)),
            np.r_[cand_mode, np.zeros(nframe - 1, int)],
            first,
            first.copy(),
        )
    else:
        ncand = 1
        mode = _MODES["root" if init == "multi" else init]
        frames = _Frame(
            targets_h,
            w_h,
            cv_h,
            q0_h,
            np.full(nframe, first_iter),
            np.full(nframe, mode),
            np.ones(nframe, bool),
            np.zeros(nframe, bool),
        )
    nrow = frames.targets.shape[0]
    tol = np.asarray(tol, np_dtype)
    carry = (q0_h[0], np.zeros((nfree, nfree), np_dtype), np.asarray(np.inf, np_dtype))
    block = nrow if chunk_size is None else int(chunk_size)
    if block < 1:
        raise ValueError(f"`chunk_size` must be >= 1, got {chunk_size}")
    parts = []
    for a in range(0, nrow, block):
        sl = np.arange(a, a + block)
        pad = sl >= nrow
        sl = np.minimum(sl, nrow - 1)
        fr = jax.tree_util.tree_map(lambda x, sl=sl: x[sl], frames)
        if pad.any():
            # padding rows repeat the last one, start from the carry, run no iteration
            fr = eqx.tree_at(
                lambda f: (f.budget, f.fresh, f.candidate),
                fr,
                (np.where(pad, 0, fr.budget), fr.fresh & ~pad, fr.candidate & ~pad),
            )
        out, carry = _run(skel, st, fr, cw, lo, hi, table, tol, bool(warm_start), carry, expand)
        n_real = int((~pad).sum())
        parts.append(jax.tree_util.tree_map(lambda x, n=n_real: np.asarray(x)[:n], out))
        if progress is not None:
            progress(max(0, min(a + block, nrow) - ncand + 1), nframe)
    res = (
        parts[0]
        if len(parts) == 1
        else jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)
    )
    if ncand > 1:
        best = int(np.argmin(np.where(np.isfinite(res.cost[:ncand]), res.cost[:ncand], np.inf)))
        res = jax.tree_util.tree_map(lambda x: np.concatenate([x[best : best + 1], x[ncand:]]), res)
    res = eqx.tree_at(
        lambda r: r.coordinate_sd, res, res.coordinate_sd * np.asarray(marker_noise, np_dtype)
    )
    res = jax.device_put(res)
    if throw:
        conv = np.asarray(res.converged)
        if not conv.all():
            bad = np.nonzero(~conv)[0]
            raise RuntimeError(
                f"inverse kinematics did not converge in {len(bad)} of {nframe} frames "
                f"(first: {bad[:10].tolist()}); raise `max_iter` or check the data, or pass "
                "throw=False to get the result with its `converged` flags"
            )
    return res


def coordinate_uncertainty(
    skel: Skeleton,
    q: Float[_In, "nframe nq"],
    marker_targets: Float[_In, "nframe nmarker 3"],
    weights: Float[_In, "*wframe nmarker"],
    *,
    noise: float = 1e-3,
    coordinate_weight: Float[_In, " nq"] | None = None,
    locked: Sequence[bool] | np.ndarray | None = None,
    expand=None,
) -> Float[Array, "nframe nv"]:
    """How well the markers determine each coordinate: its standard deviation per frame.

    The spread of the IK solution when every measured marker coordinate carries independent
    noise of standard deviation ``noise`` [m], to first order about the solution ``q``
    (Gauss-Newton): with ``J`` the Jacobian of the weighted residual of the module docstring
    with respect to the free tangent coordinates, ``A = J^T J`` (coordinate tasks included)
    and ``B = noise^2 J_m^T diag(w_i / W) J_m`` (marker rows only),
    ``cov = A^-1 B A^-1``. A coordinate that the markers hardly move (a forearm rotation seen
    by two wrist markers close to its axis) gets a large value: an IK solver that stops early
    can leave it far from the optimum, and the data say little about it either way.

    Args:
        skel: skeleton with markers.
        q: IK solution (nframe, nq), e.g. ``IKResult.q``.
        marker_targets: measured positions [m], (nframe, nmarker, 3), NaN where missing.
        weights: marker weights, (nmarker,) or (nframe, nmarker), >= 0.
        noise: marker noise standard deviation [m] per axis (default 1 mm), > 0.
        coordinate_weight: weights (nq,) of coordinate tasks, if the IK had them.
        locked: (nq,) booleans: coordinates that were not solved for (standard deviation 0).
        expand: the coupled-coordinate map used by the IK, if any.

    Returns:
        Standard deviations (nframe, nv) in the speeds' layout [rad or m]; 0 for locked
        coordinates, ``inf`` for those the markers do not determine at all.

    Raises:
        ValueError: on shapes that do not fit the skeleton or a non-positive ``noise``.
    """
    if not skel.marker_names:
        raise ValueError("`skel` has no markers; coordinate uncertainty needs model markers")
    if not (np.isfinite(noise) and noise > 0):
        raise ValueError(f"`noise` must be a positive marker noise in metres, got {noise}")
    dtype = jnp.result_type(skel.marker_pos, jnp.asarray(q).dtype)
    targets = _check_targets(skel, marker_targets, dtype).astype(dtype)
    nframe, nmarker = targets.shape[:2]
    q = jnp.asarray(q, dtype)
    if q.shape != (nframe, skel.nq):
        raise ValueError(
            f"`q` must have shape (nframe, nq) = ({nframe}, {skel.nq}) like `marker_targets`, "
            f"got {q.shape}"
        )
    w = _check_weights(weights, nframe, nmarker, dtype)
    cw = None
    if coordinate_weight is not None:
        _, cw = _check_tasks(
            skel, CoordinateTasks(jnp.zeros(skel.nq, dtype), coordinate_weight), 1, dtype
        )
    st = _structure(skel, _as_mask(skel, locked, "locked"))
    return _uncertainty(skel, st, q, targets, w, cw, jnp.asarray(noise, dtype), expand)


@eqx.filter_jit
def _uncertainty(skel, st, q, targets, w, cw, noise, expand):
    with full_precision():  # no TF32 on GPUs
        return _uncertainty_body(skel, st, q, targets, w, cw, noise, expand)


def _uncertainty_body(skel, st, q, targets, w, cw, noise, expand):
    nfree = len(st.free_v)
    free_v = np.asarray(st.free_v, dtype=np.int32)
    dtype = q.dtype
    if nfree == 0:
        return jnp.zeros(q.shape[:1] + (skel.nv,), dtype)
    qidx = np.asarray(st.free_q, dtype=np.int64)
    scalar_np = qidx >= 0
    slot = np.full(st.nv, nfree)
    slot[free_v] = np.arange(nfree)

    def one(qf, m, wm):
        scale, _ = _weighting(m, wm)
        Jm, _ = _marker_jacobian(skel, qf, slot, nfree, expand)
        Js = (Jm * scale[:, None, None]).reshape(-1, nfree)  # rows of the weighted residual
        row_var = jnp.repeat(scale * scale, 3) * noise * noise
        if cw is not None:  # a coordinate task: a noise-free row sqrt(c_j) on coordinate j
            c = (
                jnp.zeros(nfree, dtype)
                .at[np.nonzero(scalar_np)[0]]
                .set(jnp.where(cw > 0, cw, 0.0)[qidx[scalar_np]])
            )
            Js = jnp.concatenate([Js, jnp.diag(jnp.sqrt(c))])
            row_var = jnp.concatenate([row_var, jnp.zeros(nfree, dtype)])
        sd = _gauss_newton_sd(Js, row_var)
        return jnp.zeros(skel.nv, dtype).at[free_v].set(sd)

    return jax.vmap(one)(q, targets, w)


def _v_of_q(skel: Skeleton) -> np.ndarray:
    """For every q entry, the velocity index of its joint's first dof."""
    out = np.zeros(skel.nq, int)
    for (a, n), (b, _m) in zip(skel.q_slices, skel.v_slices, strict=True):
        out[a : a + n] = b
    return out
