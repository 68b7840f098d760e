"""Identification data and loss terms: CoM trajectory, root residuals, markers, priors.

Data for a batch of trials live in a :class:`TrialBatch` (arrays with leading axes
(trial, frame), padded to the longest trial with a ``valid`` mask). A loss is a
:class:`Loss` holding weighted terms; every term is a pure function of the parameters and the
batch and returns *residuals* (already divided by their nominal noise SD and multiplied by
``sqrt(weight)``), so the objective is ``0.5 |r|^2`` and least-squares solvers use the residual
vector directly.

Terms:

- :class:`CoMTrajectory`: whole-body CoM from kinematics and segment parameters minus the CoM
  obtained by integrating twice the external forces (measured GRF + estimated medial-lateral
  component + gravity, divided by the body mass) from the identified initial position and
  velocity of the trial. The integrator is Numerov's (Stormer-Cowell) fourth-order formula
  ``x[k+1] - 2 x[k] + x[k-1] = h^2 (a[k+1] + 10 a[k] + a[k-1]) / 12`` started by the third-order
  ``x[1] = x[0] + h v[0] + h^2 (7 a[0] + 6 a[1] - a[2]) / 24`` (``integrator="numerov"``), or the
  trapezoidal rule exact for piecewise-linear force (``integrator="trapezoid"``).
- :class:`RootResidual`: the 6 generalised forces of the floating base (linear and angular
  momentum balance about the root body origin, world frame): rate of change of momentum minus
  gravity minus external loads, from the segment parameters and body motion. They equal the
  first six entries of :func:`jaxbio.inverse_dynamics` ``tau`` for a free root (angular part
  rotated to the world frame).
- :class:`MarkerError`: model markers minus measured markers at the least-squares pose of the
  current skeleton (variable projection, :func:`jaxbio.identification.ik.refine`).
- :class:`Prior`: the parameter map's standardised prior residuals.
- :class:`Smoothness`: second differences (and a weak ridge) of the medial-lateral force
  spline coefficients.

Sign and frame conventions follow jaxbio: world frame z up, x forward, y left; forces in N,
moments in N m, lengths in m.
"""

import dataclasses
from collections.abc import Sequence
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..kinematics import forward_kinematics
from ..skeleton import Skeleton
from . import ik
from .params import ParamMap, TrialParams


class BodyMotion(eqx.Module):
    """World-frame motion of every body (leading axes as the batch, then nbody).

    Attributes:
        R: body axes in world, (..., nbody, 3, 3).
        p: body origins [m], (..., nbody, 3).
        w: angular velocity [rad/s], (..., nbody, 3).
        alpha: angular acceleration [rad/s^2], (..., nbody, 3).
        a: classical linear acceleration of the body origin [m/s^2], (..., nbody, 3).
        v: velocity of the body origin [m/s], (..., nbody, 3), or None.
    """

    R: Array
    p: Array
    w: Array
    alpha: Array
    a: Array
    v: Array | None = None


def body_motion(skel: Skeleton, q, qd, qdd) -> BodyMotion:
    """:class:`BodyMotion` of one frame from :func:`jaxbio.forward_kinematics`."""
    k = forward_kinematics(skel, q, qd, qdd)
    return BodyMotion(
        k.rotation,
        k.position,
        k.angular_velocity,
        k.angular_acceleration,
        k.linear_acceleration,
        k.linear_velocity,
    )


class TrialBatch(eqx.Module):
    """Arrays of several trials for identification, padded to a common number of frames.

    Shapes use ``B`` trials, ``T`` frames, ``C`` contacts, ``K`` spline basis functions and
    ``M`` markers. Build with :func:`make_batch`.

    Attributes:
        dt: sample interval of each trial [s], (B,).
        valid: 1 for real frames, 0 for padding, (B, T).
        q, qd, qdd: generalised coordinates/velocities/accelerations, (B, T, nq|nv).
        contact_body: body index of each contact (static).
        force: measured force of each contact on the body, world [N], (B, T, C, 3).
        cop: point of application (centre of pressure) [m], (B, T, C, 3).
        moment: free moment of each contact [N m], (B, T, C, 3).
        contact: 1 while the contact is loaded, (B, T, C).
        basis: spline basis of the medial-lateral force, (B, T, K) (K may be 0).
        ml_axis: world axis of the estimated force component per trial (B,) (1 = y). An
            array, not a static field, so that estimating another axis (the SE check on the
            measured AP force) runs the programs compiled for the ML axis.
        estimate_ml: whether the medial-lateral force is estimated (the measured component
            along ``ml_axis`` is then ignored) (static).
        markers: measured markers [m], (B, T, M, 3), zeros where missing.
        marker_weight: 1 where a marker is seen, 0 where missing, (B, T, M).
        motion: cached :class:`BodyMotion` (B, T, nbody, ...) for a fixed kinematic model, or
            None (computed from ``q`` in the loss).
        root_weight: per-frame weight of the root residuals (B, T), e.g. 0 around contact
            transitions, or None (1).
        ml_scale: per-frame multiplier of each contact's medial-lateral spline (B, T, C), or
            None (the 0/1 ``contact`` flag). See ``ml_shape`` of :func:`make_batch`.
        smooth_scale: multiplier of the :class:`Smoothness` term's second-difference
            penalty per trial (B,) or per trial and knot (B, K-2), or None (1).
    """

    dt: Float[Array, " B"]
    valid: Float[Array, "B T"]
    q: Float[Array, "B T nq"]
    qd: Float[Array, "B T nv"]
    qdd: Float[Array, "B T nv"]
    contact_body: tuple[int, ...] = eqx.field(static=True)
    force: Float[Array, "B T C 3"]
    cop: Float[Array, "B T C 3"]
    moment: Float[Array, "B T C 3"]
    contact: Float[Array, "B T C"]
    basis: Float[Array, "B T K"]
    ml_axis: Int[Array, " B"]
    estimate_ml: bool = eqx.field(static=True, default=False)
    markers: Float[Array, "B T M 3"] | None = None
    marker_weight: Float[Array, "B T M"] | None = None
    motion: BodyMotion | None = None
    root_weight: Float[Array, "B T"] | None = None
    ml_scale: Float[Array, "B T C"] | None = None
    smooth_scale: Float[Array, " B"] | Float[Array, "B K2"] | None = None

    @property
    def ml_weight(self) -> Float[Array, "... T C"]:
        """Multiplier of the medial-lateral spline of each contact (``ml_scale`` or ``contact``)."""
        return self.contact if self.ml_scale is None else self.ml_scale

    @property
    def ntrial(self) -> int:
        """Number of trials B."""
        return int(self.valid.shape[0])

    @property
    def nframe(self) -> int:
        """Padded number of frames T."""
        return int(self.valid.shape[1])

    @property
    def ncontact(self) -> int:
        """Number of contacts C."""
        return len(self.contact_body)

    @property
    def nbasis(self) -> int:
        """Spline basis functions per contact K."""
        return int(self.basis.shape[-1])


def _cubic_design(time, breaks, h: float, nbasis: int | None = None):
    """Cubic B-spline design matrix on ``time`` for ``breaks``, (T, nbasis).

    Three knots at spacing ``h`` extend the breakpoints on either side; ``nbasis`` larger
    than the ``len(breaks) + 2`` they give adds columns of basis functions that are zero on
    ``time``.
    """
    from scipy.interpolate import BSpline

    time = np.asarray(time, dtype=np.float64)
    knots = np.concatenate(
        [breaks[0] - h * np.arange(3, 0, -1), breaks, breaks[-1] + h * np.arange(1, 4)]
    )
    n = len(knots) - 4
    tt = np.clip(time, knots[3], knots[n] - 1e-12)
    B = BSpline.design_matrix(tt, knots, 3).toarray()
    if nbasis is not None and nbasis > n:
        B = np.concatenate([B, np.zeros((B.shape[0], nbasis - n))], 1)
    return B


def _uniform_breaks(time, h: float, t0: float | None = None):
    time = np.asarray(time, dtype=np.float64)
    t0 = float(time[0]) if t0 is None else float(t0)
    nseg = int(np.ceil((time[-1] - t0) / h - 1e-9)) + 1
    return t0 + h * np.arange(nseg + 1)


def bspline_basis(time, knot_spacing: float, nbasis: int | None = None, t0: float | None = None):
    """Uniform cubic B-spline design matrix on ``time`` (host-side numpy), (T, nbasis).

    Knots are ``t0 + k knot_spacing``; ``nbasis`` defaults to what covers ``time`` (more
    columns are basis functions beyond ``time``, zero there).
    """
    h = float(knot_spacing)
    br = _uniform_breaks(time, h, t0)
    if nbasis is not None and nbasis < len(br) + 2:
        br = br[: max(int(nbasis) - 2, 2)]
    return _cubic_design(time, br, h, nbasis)


def refined_bspline_basis(time, knot_spacing: float, events=(), half_width: float = 0.0):
    """Cubic B-spline design matrix on ``time`` with knots refined near ``events``, (T, n).

    The breakpoints are those of :func:`bspline_basis` (``time[0] + k knot_spacing``), with
    the midpoint inserted into every interval that comes within ``half_width`` of an event
    time (contact changes: touchdown and take-off, where the ML/vertical force ratio changes
    fast). Without events this is :func:`bspline_basis`.
    """
    h = float(knot_spacing)
    br = _uniform_breaks(time, h)
    ev = np.asarray(list(events), dtype=np.float64)
    if ev.size and half_width > 0:
        near = [
            np.any((ev + half_width >= a) & (ev - half_width <= b))
            for a, b in zip(br[:-1], br[1:], strict=True)
        ]
        mids = 0.5 * (br[:-1] + br[1:])[np.asarray(near, bool)]
        br = np.sort(np.concatenate([br, mids]))
    return _cubic_design(time, br, h)


def contact_events(trial: dict) -> np.ndarray:
    """Times where any contact flag of ``trial`` changes (touchdown, take-off) [s]."""
    c = np.asarray(trial["contact"]) > 0
    if c.ndim == 1:
        c = c[:, None]
    ch = np.flatnonzero(np.any(c[1:] != c[:-1], axis=1))
    t = np.asarray(trial["time"], dtype=np.float64)
    return 0.5 * (t[ch] + t[ch + 1])


def near_contact_change(trial: dict, times, half_width: float) -> np.ndarray:
    """Which of ``times`` [s] lie within ``half_width`` [s] of a contact change of a trial.

    Contact changes as :func:`contact_events` gives them; all False without changes or with
    ``half_width <= 0``.
    """
    times = np.asarray(times, dtype=np.float64)
    ev = contact_events(trial)
    if not ev.size or half_width <= 0:
        return np.zeros(times.shape, bool)
    return np.min(np.abs(times[..., None] - ev), axis=-1) <= half_width


def transition_knots(trials: Sequence[dict], basis, half_width: float) -> np.ndarray:
    """Which second-difference rows of the ML spline lie near a contact change, (B, K-2).

    Row ``j`` couples coefficients ``j, j+1, j+2``; it is marked (1) when the peak of basis
    function ``j+1`` lies within ``half_width`` [s] of a contact change of its trial
    (:func:`contact_events`), else 0. Basis functions without support on a trial are 0.
    """
    basis = np.asarray(basis)
    B, _, K = basis.shape
    out = np.zeros((B, max(K - 2, 0)), int)
    if K < 3:
        return out
    for b, tr in enumerate(trials):
        t = np.asarray(tr["time"], dtype=np.float64)
        bb = basis[b, : len(t), 1 : K - 1]  # basis j+1 for row j
        peak = t[np.argmax(bb, axis=0)]
        out[b] = near_contact_change(tr, peak, half_width) & np.any(bb > 0, axis=0)
    return out


def make_batch(
    trials: Sequence[dict],
    skel: Skeleton,
    *,
    contact_bodies: Sequence[str | int],
    knot_spacing: float | None = None,
    estimate_ml: bool = False,
    ml_axis: int = 1,
    use_markers: bool = False,
    cache_motion: bool = True,
    transition_mask: float = 0.0,
    ml_shape: str = "vertical",
    knot_refine: float = 0.0,
) -> TrialBatch:
    """Pad and stack trials (host-side dicts of numpy arrays) into a :class:`TrialBatch`.

    Each trial dict holds ``time`` (T,), ``q`` (T, nq), ``qd``, ``qdd`` (T, nv), ``force``,
    ``cop``, ``moment`` (T, C, 3), ``contact`` (T, C) and, with ``use_markers``, ``markers``
    (T, M, 3, NaN where missing). Samples must be uniform in time. Velocities,
    accelerations and loads may be left out (zeros) for a marker-only batch.

    Args:
        trials: the trials.
        skel: skeleton used to resolve contact bodies and to cache body motion.
        contact_bodies: body of each contact, in the order of the trial arrays.
        knot_spacing: spacing [s] of the medial-lateral force spline knots (None: no basis).
        estimate_ml: estimate the force component along ``ml_axis`` (ignore its measurement).
        ml_axis: world axis of that component (1 = y, medial-lateral).
        use_markers: carry the markers.
        cache_motion: precompute :class:`BodyMotion` with ``skel`` (valid while the joint
            centres are not identified in the same fit).
        transition_mask: give the root residuals zero weight within this many seconds of a
            change of any contact flag (touchdown, take-off: where soft-tissue and filtering
            effects break the rigid-body balance).
        ml_shape: how the estimated medial-lateral force of a contact is represented.
            ``"vertical"``: the contact's measured vertical force (divided by body weight)
            times a cubic spline, i.e. the spline is the ratio of the medial-lateral to the
            vertical force, scaled to newtons at one body weight. The force then vanishes off
            contact and follows the loading and unloading transients of the vertical force,
            while the ratio (the inclination of the ground reaction in the frontal plane,
            set by where the CoM is over the CoP) varies slowly. ``"contact"``: the spline
            itself in newtons, switched on and off by the 0/1 contact flag.
        knot_refine: halve the knot spacing within this many seconds of a contact change
            (:func:`refined_bspline_basis`; 0: uniform knots).

    Returns:
        The batch (arrays in ``skel``'s dtype).
    """
    if not trials:
        raise ValueError("`trials` is empty")
    if ml_shape not in ("vertical", "contact"):
        raise ValueError(f"`ml_shape` must be 'vertical' or 'contact', got {ml_shape!r}")
    if ml_axis not in (0, 1, 2):
        raise ValueError(f"`ml_axis` must be the world axis 0, 1 or 2, got {ml_axis!r}")
    cb = tuple(b if isinstance(b, int) else skel.body_index(b) for b in contact_bodies)
    nt = [len(t["time"]) for t in trials]
    T = max(nt)
    C = len(cb)
    dtype = np.dtype(skel.dtype)

    def pad(x, fill=0.0):
        x = np.asarray(x, dtype=dtype)
        out = np.full((T, *x.shape[1:]), fill, dtype=dtype)
        out[: x.shape[0]] = x
        return out

    dts, basis = [], []
    for i, t in enumerate(trials):
        tt = np.asarray(t["time"], dtype=np.float64)
        if tt.ndim != 1 or tt.size < 3:
            raise ValueError(f"trial {i}: `time` must be 1-D with at least 3 samples")
        d = np.diff(tt)
        if not np.allclose(d, d[0], rtol=1e-6, atol=1e-9):
            raise ValueError(
                f"trial {i}: samples must be uniform in time (dt {d.min()}..{d.max()})"
            )
        dts.append(d[0])
        for k, shp in (("force", (C, 3)), ("cop", (C, 3)), ("moment", (C, 3)), ("contact", (C,))):
            if k not in t and C == 0:
                continue
            got = np.shape(t[k])[1:]
            if tuple(got) != shp:
                raise ValueError(
                    f"trial {i}: `{k}` must have shape (T, {', '.join(map(str, shp))}) for "
                    f"{C} contact bodies, got {np.shape(t[k])}"
                )
    if knot_spacing is not None:
        bs = [
            refined_bspline_basis(
                t["time"],
                knot_spacing,
                contact_events(t) if C and knot_refine > 0 else (),
                knot_refine,
            )
            for t in trials
        ]
        nb = max(b.shape[1] for b in bs)
        for b in bs:  # padded with unsupported (zero) basis functions
            basis.append(pad(np.concatenate([b, np.zeros((b.shape[0], nb - b.shape[1]))], 1)))
    else:
        basis = [np.zeros((T, 0), dtype) for _ in trials]
    q = np.stack([pad(t["q"]) for t in trials])
    # padded frames repeat the last configuration (valid quaternions)
    for i, n in enumerate(nt):
        q[i, n:] = q[i, n - 1]

    def stack(k, shape=()):
        return jnp.asarray(
            np.stack([pad(t[k]) if k in t else np.zeros((T, *shape), dtype) for t in trials])
        )

    markers = weight = None
    if use_markers:
        mk = np.stack([pad(t["markers"], np.nan) for t in trials])
        seen = np.isfinite(mk).all(-1)
        weight = jnp.asarray(seen.astype(dtype))
        markers = jnp.asarray(np.where(seen[..., None], mk, 0.0))
    valid = np.zeros((len(trials), T), dtype)
    for i, n in enumerate(nt):
        valid[i, :n] = 1.0
    root_w = None
    if transition_mask > 0 and C:
        rw = np.ones((len(trials), T), dtype)
        for i, t in enumerate(trials):
            c = np.asarray(t["contact"]) > 0
            change = np.nonzero(np.any(c[1:] != c[:-1], axis=1))[0]
            k = int(round(transition_mask / dts[i]))
            for j in change:
                rw[i, max(j - k, 0) : j + k + 2] = 0.0
        root_w = jnp.asarray(rw)
    ml_scale = None
    if estimate_ml and ml_shape == "vertical" and C:
        weight_n = float(np.sum(np.asarray(skel.mass))) * float(
            np.linalg.norm(np.asarray(skel.gravity))
        )
        if not weight_n > 0:
            raise ValueError(
                "`ml_shape='vertical'` needs a positive body weight (masses and gravity), "
                f"got {weight_n} N"
            )
        vert = np.stack([pad(np.asarray(t["force"])[..., 2]) for t in trials])
        cont = np.stack([pad(t["contact"]) for t in trials])
        ml_scale = jnp.asarray(np.clip(vert, 0.0, None) / weight_n * (cont > 0))
    batch = TrialBatch(
        dt=jnp.asarray(np.asarray(dts, dtype)),
        valid=jnp.asarray(valid),
        q=jnp.asarray(q),
        qd=stack("qd", (skel.nv,)),
        qdd=stack("qdd", (skel.nv,)),
        contact_body=cb,
        force=stack("force", (C, 3)),
        cop=stack("cop", (C, 3)),
        moment=stack("moment", (C, 3)),
        contact=stack("contact", (C,)),
        basis=jnp.asarray(np.stack(basis)),
        ml_axis=jnp.full((len(trials),), int(ml_axis), jnp.int32),
        estimate_ml=bool(estimate_ml),
        markers=markers,
        marker_weight=weight,
        root_weight=root_w,
        ml_scale=ml_scale,
    )
    if cache_motion:
        batch = with_motion(batch, skel)
    return batch


def _motion_all_impl(skel, q, qd, qdd):
    f = jax.vmap(jax.vmap(lambda a, b, c: body_motion(skel, a, b, c)))
    return f(q, qd, qdd)


_MOTION = {}


def _motion_all(skel, q, qd, qdd):
    if "f" not in _MOTION:
        from .fit import jit

        _MOTION["f"] = jit(_motion_all_impl, fast_compile=True)
    return _MOTION["f"](skel, q, qd, qdd)


def with_motion(batch: TrialBatch, skel: Skeleton) -> TrialBatch:
    """Batch with its :class:`BodyMotion` cache computed from ``skel`` (jitted, vmapped)."""
    m = _motion_all(skel, batch.q, batch.qd, batch.qdd)
    return eqx.tree_at(lambda b: b.motion, batch, m, is_leaf=lambda x: x is None)


# ---- per-trial physics --------------------------------------------------------------------
def total_forces(batch_k: TrialBatch, tp: TrialParams) -> Float[Array, "T C 3"]:
    """Contact forces of one trial with the estimated medial-lateral component (if any)."""
    f = batch_k.force
    if batch_k.estimate_ml:
        # ml force of contact c: scale_c(t) * basis(t) @ coef_c
        ml = jnp.einsum("tk,ck->tc", batch_k.basis, tp.ml_coef) * batch_k.ml_weight
        f = jnp.where(jnp.arange(3) == batch_k.ml_axis, ml[..., None], f)
    return f


def segment_com(skel: Skeleton, motion: BodyMotion):
    """World CoM of every segment and whole-body CoM, for motion with leading frame axis."""
    seg = motion.p + jnp.einsum("...bij,bj->...bi", motion.R, skel.com)
    m = skel.mass
    return seg, jnp.einsum("...bi,b->...i", seg, m) / m.sum()


def momentum_residual(skel: Skeleton, motion: BodyMotion, force, cop, moment, ref_body: int = 0):
    """Linear and angular momentum balance of the whole body, world frame, for one frame.

    Args:
        skel: skeleton (masses, CoMs, inertias, gravity).
        motion: body motion of one frame (nbody, ...).
        force: external forces (nload, 3) [N].
        cop: their points of application (nload, 3) [m].
        moment: free moments (nload, 3) [N m].
        ref_body: body whose origin is the moment reference point (the floating base).

    Returns:
        (6,) = [sum m_i (a_ci - g) - sum F ; sum (dL_i/dt about the reference) - moments of
        gravity and loads] [N; N m]. Zero for consistent data.
    """
    R, w, al = motion.R, motion.w, motion.alpha
    r = jnp.einsum("bij,bj->bi", R, skel.com)
    a_c = motion.a + jnp.cross(al, r) + jnp.cross(w, jnp.cross(w, r))
    f = skel.mass[:, None] * (a_c - skel.gravity)
    w_b = jnp.einsum("bji,bj->bi", R, w)
    al_b = jnp.einsum("bji,bj->bi", R, al)
    Jw = jnp.einsum("bij,bj->bi", skel.inertia, w_b)
    n_b = jnp.einsum("bij,bj->bi", skel.inertia, al_b) + jnp.cross(w_b, Jw)
    n_c = jnp.einsum("bij,bj->bi", R, n_b)
    p0 = motion.p[ref_body]
    c = motion.p + r
    F = f.sum(0) - force.sum(0)
    N = (n_c + jnp.cross(c - p0, f)).sum(0) - (jnp.cross(cop - p0, force) + moment).sum(0)
    return jnp.concatenate([F, N])


def centroidal_momentum(skel: Skeleton, motion: BodyMotion):
    """Whole-body CoM [m] and angular momentum about it [N m s], world frame, one frame.

    ``L = sum_i R_i J_i R_i^T w_i + m_i (c_i - c) x (v_i - v_c)``: first derivatives of the
    kinematics only (``motion.v`` is needed).
    """
    if motion.v is None:
        raise ValueError("centroidal_momentum needs `motion.v` (body_motion computes it)")
    R, w = motion.R, motion.w
    c_b, c = segment_com(skel, motion)
    v_b = motion.v + jnp.cross(w, c_b - motion.p)
    m = skel.mass
    vc = (m[:, None] * v_b).sum(0) / m.sum()
    w_b = jnp.einsum("bji,bj->bi", R, w)
    spin = jnp.einsum("bij,bjk,bk->bi", R, skel.inertia, w_b)
    orbit = m[:, None] * jnp.cross(c_b - c, v_b - vc)
    return c, (spin + orbit).sum(0)


def cumulative_integral(y, h, valid=None):
    """Running integral of samples y (T, k) at step ``h`` from the first sample, (T, k).

    Each interval integrates the cubic through four neighbouring samples (exact for cubics,
    fourth order): ``h/24 (-y[k-1] + 13 y[k] + 13 y[k+1] - y[k+2])`` inside, one-sided
    ``h/24 (9 y[k] + 19 y[k+1] - 5 y[k+2] + y[k+3])`` for the first interval and its mirror
    image for the last one, before the end or before the first frame that ``valid`` (T,)
    marks 0. Needs T >= 4.
    """
    T = y.shape[0]
    if T < 4:
        raise ValueError(f"cumulative_integral needs at least 4 samples, got {T}")
    z = jnp.zeros_like(y[:2])
    ext = jnp.concatenate([z, y, z])  # ext[k + 2] = y[k]
    n = T - 1
    ym2, ym, y0, y1, y2, y3 = (ext[j : j + n] for j in range(6))  # y[k-2] ... y[k+3]
    fwd = h * (9 * y0 + 19 * y1 - 5 * y2 + y3) / 24
    bwd = h * (9 * y1 + 19 * y0 - 5 * ym + ym2) / 24
    cub = h * (-ym + 13 * y0 + 13 * y1 - y2) / 24
    k = jnp.arange(n)
    ok2 = k + 2 < T
    if valid is not None:
        ok2 = ok2 & (jnp.concatenate([valid[2:], jnp.zeros(1, valid.dtype)]) > 0)
    seg = jnp.where((k == 0)[:, None], fwd, jnp.where(ok2[:, None], cub, bwd))
    return jnp.concatenate([jnp.zeros_like(y[:1]), jnp.cumsum(seg, 0)])


def integrate_com(acc, com0, vcom0, h, integrator: str = "numerov"):
    """Positions from accelerations (T, 3), initial position/velocity and step ``h``.

    ``"numerov"``: x[k+1] = 2x[k] - x[k-1] + h^2 (a[k+1] + 10a[k] + a[k-1]) / 12 (fourth
    order), started by x[1] = x[0] + h v0 + h^2 (7a[0] + 6a[1] - a[2]) / 24. ``"trapezoid"``:
    velocity by the trapezoidal rule, position exact for piecewise-linear acceleration,
    x[k+1] = x[k] + h v[k] + h^2 (2a[k] + a[k+1]) / 6. Both are cumulative sums (no scan).
    """
    h2 = h * h
    if integrator == "numerov":
        d0 = h * vcom0 + h2 * (7 * acc[0] + 6 * acc[1] - acc[2]) / 24
        b = h2 * (acc[2:] + 10 * acc[1:-1] + acc[:-2]) / 12
        d = jnp.concatenate([d0[None], d0 + jnp.cumsum(b, 0)])
    elif integrator == "trapezoid":
        v = vcom0 + jnp.concatenate(
            [jnp.zeros_like(acc[:1]), jnp.cumsum(0.5 * h * (acc[1:] + acc[:-1]), 0)]
        )
        d = h * v[:-1] + h2 * (2 * acc[:-1] + acc[1:]) / 6
    else:
        raise ValueError(f"`integrator` must be 'numerov' or 'trapezoid', got {integrator!r}")
    return jnp.concatenate([com0[None], com0 + jnp.cumsum(d, 0)])


def force_com(skel: Skeleton, batch_k: TrialBatch, tp: TrialParams, integrator="numerov"):
    """CoM trajectory of one trial from the external forces, (T, 3).

    The double integral of sum(F)/M + g from the trial's initial state.
    """
    F = total_forces(batch_k, tp).sum(-2)
    acc = F / skel.mass.sum() + skel.gravity
    return integrate_com(acc, tp.com0, tp.vcom0, batch_k.dt, integrator)


def _run_position(valid):
    """Frames since the start of each run of kept frames (``valid > 0``), (T,) int."""
    i = jnp.arange(valid.shape[0])
    last_gap = jax.lax.cummax(jnp.where(valid > 0, -1, i))
    return i - last_gap - 1


def prewhiten(r, rho, valid):
    """Prewhitening along time of residuals r (T, k) by an AR(1) or AR(p) model.

    AR(1) (Cochrane-Orcutt), ``rho`` a scalar: ``e[0] = r[0]``,
    ``e[t] = (r[t] - rho r[t-1]) / sqrt(1 - rho^2)``: for residuals that follow an AR(1)
    process with coefficient ``rho`` and variance ``s^2``, ``e`` is white with the same
    variance, so a least-squares fit on ``e`` is the generalised least-squares estimate
    (correlated errors, such as double-integrated force noise in CoM trajectories or filtered
    acceleration noise, are not counted as independent samples).

    AR(p), ``rho`` the whitening rows ``W`` (k, p+1, p+1) of :func:`ar_whitening`, one set
    per column of ``r``: ``e[t] = sum_j W[min(m, p), j] r[t-j]``, the innovations of the
    order-``min(m, p)`` predictor scaled to the residuals' variance (the exact Cholesky
    whitening of a stationary AR(p) process), with ``m`` the number of kept frames just
    before ``t``.

    Frames with ``valid == 0`` (padding, or frames a term leaves out, such as the root
    residuals near contact changes) stay zero, and each run of kept frames after such a gap
    is whitened from its own start, as a series of its own: the frames of the gap are missing
    data, not residuals of zero, and a predictor over them would count the first frames after
    each gap as innovations of the full order (weighted by ``1 / sqrt(v_p)``).
    """
    if isinstance(rho, int | float) and rho == 0:
        return r
    pos = _run_position(valid)
    if getattr(rho, "ndim", 0) == 3:
        W = jnp.asarray(rho, r.dtype)
        p = W.shape[-1] - 1
        T = r.shape[0]
        if W.shape[0] != r.shape[1]:
            raise ValueError(
                f"prewhiten: `rho` has whitening rows for {W.shape[0]} columns, the residuals "
                f"have {r.shape[1]}"
            )
        # e[t] = sum_j W[min(m_t, p), j] r[t-j], accumulated over the lags (memory O(T k),
        # also under the forward-mode Jacobian's tangents); rows m < j hold zeros at lag j
        rows = W[:, jnp.minimum(pos, p), :]  # (k, T, p+1)
        e = rows[:, :, 0].T * r
        for j in range(1, min(p, T - 1) + 1):
            e = e + rows[:, :, j].T * jnp.concatenate([jnp.zeros_like(r[:j]), r[: T - j]])
        return e * valid[:, None]
    rho = jnp.asarray(rho, r.dtype)
    prev = jnp.concatenate([jnp.zeros_like(r[:1]), r[:-1]])
    e = (r - rho * prev) / jnp.sqrt(1 - rho * rho)
    e = jnp.where((pos == 0)[:, None], r, e)
    return e * valid[:, None]


def ar_whitening(acf, order: int) -> np.ndarray:
    """Whitening rows of AR(``order``) models from autocorrelations (Levinson-Durbin).

    Args:
        acf: autocorrelations at lags ``0..L`` (L >= order), ``(L+1,)`` or one row per
            residual column ``(k, L+1)``; ``acf[..., 0]`` is normalised to 1.
        order: AR order ``p``.

    Returns:
        ``W`` (k, p+1, p+1): row ``m`` holds ``[1, -phi_m1, ..., -phi_mm, 0...] / sqrt(v_m)``,
        the order-``m`` one-step predictor and its relative innovation variance ``v_m``, for
        :func:`prewhiten`. Reflection coefficients are clipped to |k| <= 0.999, so a sample
        autocorrelation that is not positive definite still gives a stable whitener.
    """
    a = np.atleast_2d(np.asarray(acf, float))
    if order < 1 or a.shape[1] <= order:
        raise ValueError(
            f"ar_whitening: `order` must be 1..{a.shape[1] - 1} for {a.shape[1]} "
            f"autocorrelation lags, got {order}"
        )
    if not np.all(np.isfinite(a)) or np.any(a[:, 0] <= 0):
        raise ValueError("ar_whitening: `acf` must be finite with a positive lag-0 value")
    a = a / a[:, :1]
    W = np.zeros((a.shape[0], order + 1, order + 1))
    for c, rc in enumerate(a):
        W[c, 0, 0] = 1.0
        phi = np.zeros(0)
        v = 1.0
        for m in range(1, order + 1):
            k = (rc[m] - phi @ rc[m - 1 : 0 : -1]) / v
            k = float(np.clip(k, -0.999, 0.999))
            phi = np.concatenate([phi - k * phi[::-1], [k]])
            v *= 1.0 - k * k
            W[c, m, 0] = 1.0
            W[c, m, 1 : m + 1] = -phi
            W[c, m] /= np.sqrt(v)
    return W


class TrialContext(eqx.Module):
    """What the terms of one trial share: skeleton, parameters, data and body motion."""

    skel: Skeleton
    tp: TrialParams
    batch: TrialBatch
    motion: BodyMotion
    theta_body: dict


# ---- terms --------------------------------------------------------------------------------
class AbstractTerm(eqx.Module):
    """A loss term.

    ``scope`` is ``"trial"`` (residuals per trial, shape (T, k)) or ``"global"`` (residuals of
    the shared parameters, shape (k,)).
    """

    weight: eqx.AbstractVar[float]
    scope: ClassVar[str] = "trial"
    name: ClassVar[str] = "term"
    sd_fields: ClassVar[tuple[str, ...]] = ()  # nominal SDs of a data term, see `rescaled`

    def rescaled(self, factor: float, rho=None):
        """A copy with the nominal SDs (``sd_fields``) times ``factor``.

        With ``rho`` given, also with that time whitening (the reweighting and the GLS
        re-estimate of ``jaxbio identify`` use this).
        """
        kw = {
            n: tuple(x * factor for x in v) if isinstance(v, tuple) else v * factor
            for n in self.sd_fields
            for v in [getattr(self, n)]
        }
        if rho is not None:
            kw["rho"] = rho
        return dataclasses.replace(self, **kw)


class CoMTrajectory(AbstractTerm):
    """CoM from kinematics minus CoM from double-integrated forces, per axis, / ``sigma``.

    Attributes:
        weight: term weight.
        sigma: nominal SD per world axis [m], scalar or (3,).
        axes: world axes compared.
        integrator: ``"numerov"`` or ``"trapezoid"``.
        rho: AR(1) coefficient for prewhitening along time (0: none), or AR(p) whitening
            rows (one set per axis), see :func:`prewhiten`.
    """

    weight: float = 1.0
    sigma: float | tuple = 1e-3
    axes: tuple[int, ...] = eqx.field(static=True, default=(0, 1, 2))
    integrator: str = eqx.field(static=True, default="numerov")
    rho: float | np.ndarray = 0.0
    name: ClassVar[str] = "com_trajectory"
    sd_fields: ClassVar[tuple[str, ...]] = ("sigma",)

    def residuals(self, ctx: TrialContext):
        """(T, naxes) standardised CoM differences of one trial."""
        _, c_kin = segment_com(ctx.skel, ctx.motion)
        c_f = force_com(ctx.skel, ctx.batch, ctx.tp, self.integrator)
        ax = jnp.asarray(self.axes)
        s = jnp.broadcast_to(jnp.asarray(self.sigma, c_kin.dtype), (3,))[ax]
        r = (c_kin - c_f)[:, ax] / s
        r = r * ctx.batch.valid[:, None]
        return jnp.sqrt(self.weight) * prewhiten(r, self.rho, ctx.batch.valid)


class RootResidual(AbstractTerm):
    """Floating-base (root) generalised forces from the segment parameters, / SDs.

    Attributes:
        weight: term weight.
        sigma_force: nominal SD of the force residual [N].
        sigma_moment: nominal SD of the moment residual [N m].
        ref_body: the floating base (moment reference).
        rho: AR(1) coefficient for prewhitening along time (0: none), or AR(p) whitening
            rows (one set per component), see :func:`prewhiten`.
        components: which of the six residuals (force x y z, moment x y z) are used.
    """

    weight: float = 1.0
    sigma_force: float = 10.0
    sigma_moment: float = 2.0
    ref_body: int = eqx.field(static=True, default=0)
    rho: float | np.ndarray = 0.0
    components: tuple[int, ...] = eqx.field(static=True, default=(0, 1, 2, 3, 4, 5))
    name: ClassVar[str] = "root_residual"
    sd_fields: ClassVar[tuple[str, ...]] = ("sigma_force", "sigma_moment")

    def residuals(self, ctx: TrialContext):
        """(T, 6) standardised root residuals of one trial."""
        f = total_forces(ctx.batch, ctx.tp)
        res = jax.vmap(
            lambda mo, fo, p, mm: momentum_residual(ctx.skel, mo, fo, p, mm, self.ref_body)
        )(ctx.motion, f, ctx.batch.cop, ctx.batch.moment)
        dt = res.dtype
        s = jnp.concatenate([jnp.full(3, self.sigma_force, dt), jnp.full(3, self.sigma_moment, dt)])
        w = ctx.batch.valid
        if ctx.batch.root_weight is not None:
            w = w * ctx.batch.root_weight
        idx = jnp.asarray(self.components)
        r = (res / s)[:, idx] * w[:, None]
        return jnp.sqrt(self.weight) * prewhiten(r, self.rho, w)


class AngularMomentum(AbstractTerm):
    """Whole-body angular momentum about the CoM against the integral of the external moments.

    The rotational counterpart of :class:`CoMTrajectory`: ``L(t)`` from the kinematics and
    the segment parameters (velocities only, no accelerations) minus ``L(0) + int_0^t sum_i
    (p_i - c) x F_i + M_i dt`` (the loads' moments about the moving whole-body CoM; gravity
    has none). Second derivatives of noisy kinematics are what limit the root moment
    residual; here the kinematic noise enters once differentiated. The trial's initial
    momentum ``L(0)`` is eliminated by projection (the mean difference over the valid frames
    is removed, the least-squares ``L(0)``).

    Attributes:
        weight: term weight.
        sigma: nominal SD [N m s], scalar or (3,).
        rho: AR(1) coefficient or AR(p) whitening rows (one set per axis), see
            :func:`prewhiten`.
        flight_only: use only the flight phases (no contact loaded): there ``L`` is
            conserved, ``L(t)`` minus the phase's mean is the residual, and no force noise
            enters.
        margin: with ``flight_only``, frames closer than this to a frame in contact are left
            out [s] (the low-pass of the kinematics spreads take-off and landing into the
            flight by about one cutoff period).
        window: without ``flight_only``, the trial is cut into windows of this length [s],
            each with its own initial momentum (0: one for the whole trial), so that slow
            systematic errors of the integrated moments do not accumulate over the trial.
    """

    weight: float = 1.0
    sigma: float | tuple = 0.5
    rho: float | np.ndarray = 0.0
    flight_only: bool = eqx.field(static=True, default=False)
    margin: float = 0.0
    window: float = eqx.field(static=True, default=0.0)
    name: ClassVar[str] = "angular_momentum"
    sd_fields: ClassVar[tuple[str, ...]] = ("sigma",)

    def residuals(self, ctx: TrialContext):
        """(T, 3) standardised angular momentum differences of one trial."""
        c, Lk = jax.vmap(lambda mo: centroidal_momentum(ctx.skel, mo))(ctx.motion)
        w = ctx.batch.valid
        if self.flight_only:
            return self._flight(Lk, w, ctx.batch.contact, ctx.batch.dt)
        f = total_forces(ctx.batch, ctx.tp)
        mom = (jnp.cross(ctx.batch.cop - c[:, None], f) + ctx.batch.moment).sum(1)
        d = Lk - cumulative_integral(mom, ctx.batch.dt, w)
        T = d.shape[0]
        if self.window > 0:
            t = jnp.arange(T).astype(d.dtype) * ctx.batch.dt
            pid = jnp.floor(t / self.window).astype(jnp.int32)
        else:
            pid = jnp.zeros(T, jnp.int32)
        return self._standardise(_less_group_means(d, w, pid, T), w)

    def _flight(self, Lk, valid, contact, dt):
        # each flight phase conserves L: its frames' deviation from the phase mean, leaving
        # out the frames within `margin` of a frame in contact (where the low-pass of the
        # kinematics spreads the take-off and landing into the flight)
        T = Lk.shape[0]
        if contact.shape[-1] == 0:
            fl = valid > 0
        else:
            on = contact.sum(-1) > 0
            i = jnp.arange(T)
            last = jax.lax.cummax(jnp.where(on, i, -(10**9)))
            nxt = jax.lax.cummin(jnp.where(on, i, 10**9), reverse=True)
            gap = jnp.minimum(i - last, nxt - i).astype(Lk.dtype) * dt
            fl = (valid > 0) & ~on & (gap > self.margin)
        start = fl & ~jnp.concatenate([jnp.zeros(1, bool), fl[:-1]])
        pid = jnp.cumsum(start)
        w = fl.astype(Lk.dtype)
        return self._standardise(_less_group_means(Lk, w, pid, T + 1), w)

    def _standardise(self, d, w):
        s = jnp.broadcast_to(jnp.asarray(self.sigma, d.dtype), (3,))
        r = d / s * w[:, None]
        return jnp.sqrt(self.weight) * prewhiten(r, self.rho, w)


def _less_group_means(d, w, pid, n: int):
    """``d`` (T, k) less the ``w``-weighted mean of its group ``pid`` (T,), times ``w``."""
    tot = jax.ops.segment_sum(d * w[:, None], pid, num_segments=n)
    cnt = jax.ops.segment_sum(w, pid, num_segments=n)
    return (d - (tot / jnp.maximum(cnt, 1.0)[:, None])[pid]) * w[:, None]


class MarkerError(AbstractTerm):
    """Model minus measured markers at the least-squares pose (variable projection), / sigma.

    Attributes:
        weight: term weight.
        sigma: nominal marker noise SD [m].
        iterations: Gauss-Newton steps of the per-frame pose refinement from ``batch.q``.
        locked: speed indices (``nv`` layout) that the refinement holds at ``batch.q``
            (locked coordinates of the model).
    """

    weight: float = 1.0
    sigma: float = 1e-3
    iterations: int = eqx.field(static=True, default=3)
    locked: tuple[int, ...] = eqx.field(static=True, default=())
    name: ClassVar[str] = "marker_error"

    def residuals(self, ctx: TrialContext):
        """(T, 3 nmarker) standardised marker errors of one trial."""
        b = ctx.batch
        if b.markers is None:
            raise ValueError("MarkerError needs a batch built with `use_markers=True`")
        from ..kinematics import marker_positions

        def frame(m, w, q0):
            q = ik.refine(ctx.skel, m, w, q0, self.iterations, 1e-6, self.locked)
            return ((marker_positions(ctx.skel, q) - m) * w[:, None]).ravel()

        r = jax.vmap(frame)(b.markers, b.marker_weight, b.q)
        return r / self.sigma * (jnp.sqrt(self.weight) * b.valid[:, None])


class Smoothness(AbstractTerm):
    """Smoothness of the medial-lateral force splines.

    Second differences of the coefficients / ``sigma`` [N], plus a weak ridge (coefficients /
    ``ridge`` [N]) that keeps unsupported basis functions at zero. A trial's
    ``batch.smooth_scale`` multiplies its second-difference penalty (not the ridge), per
    trial or per knot.
    """

    weight: float = 1.0
    sigma: float = 20.0
    ridge: float = 2000.0
    name: ClassVar[str] = "smoothness"

    def residuals(self, ctx: TrialContext):
        """(n, 1) standardised second differences and ridge of one trial."""
        c = ctx.tp.ml_coef
        if c.shape[-1] < 3:
            return jnp.zeros((0, 1), c.dtype)
        d2 = (c[:, 2:] - 2 * c[:, 1:-1] + c[:, :-2]) / self.sigma
        if ctx.batch.smooth_scale is not None:
            d2 = d2 * jnp.sqrt(ctx.batch.smooth_scale)
        rid = c / self.ridge
        return jnp.sqrt(self.weight) * jnp.concatenate([d2.ravel(), rid.ravel()])[:, None]


class Prior(AbstractTerm):
    """The parameter map's prior residuals (Gaussian priors on the shared parameters)."""

    weight: float = 1.0
    scope: ClassVar[str] = "global"
    name: ClassVar[str] = "prior"

    def residuals(self, param_map: ParamMap, base_skel: Skeleton, theta: dict):
        """Prior residuals of the shared parameters."""
        return jnp.sqrt(self.weight) * param_map.prior_residuals(theta, base_skel)


class Loss(eqx.Module):
    """A weighted sum of terms; the objective is ``0.5 |r|^2`` over all their residuals.

    Attributes:
        terms: the loss terms.
    """

    terms: tuple[AbstractTerm, ...]

    def __check_init__(self):
        names = [t.name for t in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"each loss term kind may appear once, got {names}")

    @property
    def trial_terms(self) -> tuple[AbstractTerm, ...]:
        """Terms with per-trial residuals."""
        return tuple(t for t in self.terms if t.scope == "trial")

    @property
    def global_terms(self) -> tuple[AbstractTerm, ...]:
        """Terms on the shared parameters."""
        return tuple(t for t in self.terms if t.scope == "global")

    def trial_residuals(
        self,
        param_map: ParamMap,
        base_skel: Skeleton,
        theta_body: dict,
        theta_trial_k: dict,
        batch_k: TrialBatch,
    ) -> dict[str, Array]:
        """Residuals of one trial (no leading trial axis), by term name, each (T or n, k)."""
        skel = param_map.to_skeleton({"body": theta_body, "trial": {}}, base_skel)
        tp = param_map.trial_params({"body": theta_body, "trial": theta_trial_k})
        needs_motion = any(
            t.name in ("com_trajectory", "root_residual", "angular_momentum") for t in self.terms
        )
        motion = batch_k.motion
        if needs_motion and (motion is None or param_map.changes_kinematics):
            motion = jax.vmap(lambda a, b, c: body_motion(skel, a, b, c))(
                batch_k.q, batch_k.qd, batch_k.qdd
            )
        ctx = TrialContext(skel, tp, batch_k, motion, theta_body)
        return {t.name: t.residuals(ctx) for t in self.trial_terms}

    def trial_row_layout(self, param_map: ParamMap, base_skel: Skeleton, theta: dict, batch):
        """Where each term's rows lie in a trial's flat residual vector.

        ``{name: (start, shape)}`` in term order, as the solvers stack them; from shapes only
        (nothing is run).
        """
        shapes = jax.eval_shape(
            lambda tk, bk: self.trial_residuals(param_map, base_skel, theta["body"], tk, bk),
            jax.tree_util.tree_map(lambda x: x[0], theta["trial"]),
            jax.tree_util.tree_map(lambda x: x[0], batch),
        )
        out, a = {}, 0
        for name in (t.name for t in self.trial_terms):  # the stacking order, not the sorted
            sd = shapes[name]  # keys of the shapes' pytree
            out[name] = (a, tuple(sd.shape))
            a += int(np.prod(sd.shape))
        return out

    def global_residuals(self, param_map: ParamMap, base_skel: Skeleton, theta: dict):
        """Residuals of the global terms by name, each (k,)."""
        return {t.name: t.residuals(param_map, base_skel, theta) for t in self.global_terms}

    def residual_blocks(self, param_map, base_skel, theta, batch):
        """(per-trial residual matrix (B, m_t), global residual vector (m_g,))."""

        def one(tt, bk):
            d = self.trial_residuals(param_map, base_skel, theta["body"], tt, bk)
            return _concat(d, theta)

        rt = jax.vmap(one)(theta["trial"], batch)
        rg = _concat(self.global_residuals(param_map, base_skel, theta), theta)
        return rt, rg

    def value(self, param_map, base_skel, theta, batch):
        """Objective ``0.5 |r|^2``."""
        rt, rg = self.residual_blocks(param_map, base_skel, theta, batch)
        return 0.5 * (jnp.sum(rt * rt) + jnp.sum(rg * rg))


def _concat(d: dict, theta) -> Array:
    parts = [v.reshape(-1) for v in d.values()]
    if not parts:
        leaves = jax.tree_util.tree_leaves(theta)
        return jnp.zeros((0,), leaves[0].dtype if leaves else jnp.float64)
    return jnp.concatenate(parts)


def default_loss(
    *,
    com=1.0,
    root=1.0,
    markers=0.0,
    prior=1.0,
    smooth=1.0,
    sigma_com=1e-3,
    sigma_force=10.0,
    sigma_moment=2.0,
    sigma_marker=1e-3,
    integrator="numerov",
) -> Loss:
    """A :class:`Loss` with the usual terms (a term with weight 0 is left out)."""
    terms = []
    if com:
        terms.append(CoMTrajectory(com, sigma_com, integrator=integrator))
    if root:
        terms.append(RootResidual(root, sigma_force, sigma_moment))
    if markers:
        terms.append(MarkerError(markers, sigma_marker))
    if smooth:
        terms.append(Smoothness(smooth))
    if prior:
        terms.append(Prior(prior))
    return Loss(tuple(terms))
