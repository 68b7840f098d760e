"""Coordinate pre-processing as OpenSim's InverseDynamicsTool does it, re-implemented in numpy.

OpenSim 4 (``InverseDynamicsTool::run``) turns a coordinate file into the ``q, qd, qdd`` it
feeds to its inverse-dynamics solver in these steps (read from the OpenSim and Simbody
sources; each step here is an independent implementation):

1. If ``lowpass_cutoff_frequency_for_coordinates >= 0``: ``Storage::pad(n // 2)`` extends
   time and every column at both ends by ``n // 2`` samples of odd (point) reflection about
   the end sample (``Signal::Pad``): ``x[-k] = 2 x[0] - x[k]``, ``x[n-1+k] = 2 x[n-1] -
   x[n-1-k]``. Then ``Storage::lowpassIIR(fc)``: if the padded times are not uniform to
   machine epsilon (``mean step - min step > eps``), the columns are first resampled at the
   smallest step on the grid ``t0, t0 + dt, ...`` (accumulated sums, up to the last time),
   through interpolating natural quintic splines; then each column goes through
   ``Signal::LowpassIIR``, a third-order Butterworth filter by the bilinear transform with
   pre-warping (:func:`lowpass_iir_like_opensim`), run forwards and then backwards, where each
   pass copies its first three input samples unchanged as the filter's start-up. The cutoff
   is used as given (no double-pass correction); at or above half the rate it is set to
   0.49 times the rate.
2. Rotational coordinates are converted from degrees to radians
   (:func:`jaxbio.io.opensim_files.coordinates_to_radians`).
3. ``GCVSplineSet(5, storage)``: each column becomes a ``GCVSpline`` of degree 5 fitted with
   an error variance of 0 (``SplineFitter::fitFromErrorVariance``, Woltring's GCVSPL in mode
   3 with ``VAL = 0``). With zero variance GCVSPL shrinks its smoothing parameter to the
   lower bound ``p el = 1e-15``, so the spline interpolates the samples: it is the natural
   interpolating quintic spline (the unique C4 piecewise quintic through the samples whose
   third and fourth derivatives vanish at both end knots), continued outside the end knots
   by its quadratic Taylor polynomial (:class:`NaturalSpline`).
4. ``q``, ``qd`` and ``qdd`` are the spline and its first two derivatives at the rows of the
   processed storage between the tool's start and end times (:func:`opensim_id_times`); with
   resampling these are the resampled times, not the file's.

The functions act on whole trajectories (time on axis 0) on the host, before the jitted core.
"""

import math

import numpy as np

from .signals import derivatives

__all__ = [
    "NaturalSpline",
    "interpolate_like_opensim",
    "lowpass_iir_like_opensim",
    "opensim_coordinate_spline",
    "opensim_id_times",
    "pad_like_opensim",
    "prepare_coordinates",
    "quintic_spline_derivatives",
]

# SimTK::Eps, the double machine epsilon OpenSim compares time steps with.
_EPS = float(np.finfo(float).eps)
# Storage::MAX_RESAMPLE_SIZE in OpenSim 4.
_MAX_RESAMPLE_SIZE = 100000


def _as_samples(t, x, name: str = "x") -> tuple[np.ndarray, np.ndarray]:
    tt = np.asarray(t, dtype=float)
    xx = np.asarray(x, dtype=float)
    if tt.ndim != 1:
        raise ValueError(f"`t` must have shape (nframe,), got {tt.shape}")
    if xx.ndim < 1 or xx.shape[0] != tt.shape[0]:
        raise ValueError(
            f"`{name}` must have time on axis 0 with nframe = {tt.shape[0]} samples, "
            f"got shape {xx.shape}"
        )
    if not np.all(np.isfinite(tt)):
        raise ValueError("`t` holds NaN or inf")
    if not np.all(np.isfinite(xx)):
        bad = np.argwhere(~np.isfinite(xx))[0]
        raise ValueError(
            f"`{name}` holds NaN or inf (first at index {tuple(int(i) for i in bad)}); fill gaps "
            "before pre-processing"
        )
    if tt.shape[0] > 1 and not np.all(np.diff(tt) > 0):
        k = int(np.argmin(np.diff(tt) > 0))
        raise ValueError(
            f"`t` must be strictly increasing, but t[{k}] = {tt[k]} >= t[{k + 1}] = {tt[k + 1]}"
        )
    return tt, xx


class NaturalSpline:
    """Natural interpolating spline of odd degree ``2m - 1`` through samples, as GCVSPL fits.

    Between the first and last knots it is the unique piecewise polynomial of degree
    ``2m - 1``, ``2m - 2`` times continuously differentiable, through every sample, whose
    derivatives of order ``m`` to ``2m - 2`` vanish at both end knots (the natural end
    conditions of Woltring's GCVSPL; for the quintic, m = 3: third and fourth derivatives
    zero). Outside it continues as the Taylor polynomial of degree ``m - 1`` at the nearest
    end knot, as GCVSPL's ``SPLDER`` evaluates it (quadratic for the quintic, linear for the
    cubic).

    Args:
        t: knots (sample times), strictly increasing, (n,), n >= 2m.
        x: sample values, (n,) or (n, ncol).
        degree: 1, 3, 5 or 7.

    Raises:
        ValueError: on a bad degree, too few samples, non-increasing ``t`` or NaN.
    """

    def __init__(self, t, x, degree: int = 5):
        if degree not in (1, 3, 5, 7):
            raise ValueError(f"`degree` must be 1, 3, 5 or 7, got {degree!r}")
        tt, xx = _as_samples(t, x)
        m = (degree + 1) // 2
        if tt.shape[0] < 2 * m:
            raise ValueError(
                f"a natural spline of degree {degree} needs at least {2 * m} samples, got "
                f"{tt.shape[0]}"
            )
        zero = np.zeros(xx.shape[1:])
        ends = [(k, zero) for k in range(m, degree)]
        bc = (ends, ends) if ends else None
        self.t = tt
        self.degree = degree
        self.half_order = m
        import scipy.interpolate

        self._spline = scipy.interpolate.make_interp_spline(tt, xx, k=degree, bc_type=bc, axis=0)
        # value and derivatives 0..m-1 at both ends, for the Taylor continuation
        self._left = [self._spline(tt[0], nu=k) for k in range(m)]
        self._right = [self._spline(tt[-1], nu=k) for k in range(m)]

    def __call__(self, t, nu: int = 0) -> np.ndarray:
        """Derivative of order ``nu`` (0: the value) at times ``t``, shape t.shape + x[0].shape."""
        if not (isinstance(nu, int | np.integer) and nu >= 0):
            raise ValueError(f"`nu` must be a non-negative integer, got {nu!r}")
        tq = np.asarray(t, dtype=float)
        flat = np.atleast_1d(tq).ravel()
        inside = np.clip(flat, self.t[0], self.t[-1])
        out = np.asarray(self._spline(inside, nu=nu)) if nu <= self.degree else None
        if out is None:
            out = np.zeros((flat.shape[0],) + self._left[0].shape)
        for side, t0, derivs in (
            (flat < self.t[0], self.t[0], self._left),
            (flat > self.t[-1], self.t[-1], self._right),
        ):
            if not np.any(side):
                continue
            h = (flat[side] - t0).reshape((-1,) + (1,) * (out.ndim - 1))
            acc = np.zeros((h.shape[0],) + out.shape[1:])
            for k in range(nu, self.half_order):
                acc = acc + derivs[k] * h ** (k - nu) / math.factorial(k - nu)
            out[side] = acc
        return out.reshape(tq.shape + out.shape[1:])


def pad_like_opensim(t, x, npad: int) -> tuple[np.ndarray, np.ndarray]:
    """Extend time and samples at both ends by odd reflection, as ``Storage::pad`` does.

    ``Signal::Pad``: ``npad`` samples are prepended and appended, reflected about the end
    sample and negated about its value, which keeps the end value and slope:
    ``x_pad[npad - k] = 2 x[0] - x[k]`` and ``x_pad[npad + n - 1 + k] = 2 x[n-1] -
    x[n-1-k]`` for k = 1..npad. The time column is padded by the same rule (so uniform
    times stay uniform). ``InverseDynamicsTool`` pads by ``n // 2``.

    Args:
        t: times [s], (n,).
        x: samples, (n,) or (n, ncol).
        npad: samples to add at each end, 0 <= npad <= n - 1.

    Returns:
        ``(t_pad, x_pad)`` with n + 2 npad rows.

    Raises:
        ValueError: on a bad ``npad`` or shapes.
    """
    tt, xx = _as_samples(t, x)
    n = tt.shape[0]
    if not (isinstance(npad, int | np.integer) and 0 <= npad <= n - 1):
        raise ValueError(f"`npad` must be an integer in [0, n - 1] = [0, {n - 1}], got {npad!r}")

    def one(a):
        if npad == 0:
            return a.copy()
        head = 2.0 * a[0] - a[npad:0:-1]
        tail = 2.0 * a[-1] - a[-2 : -2 - npad : -1]
        return np.concatenate([head, a, tail], axis=0)

    return one(tt), one(xx)


def _butterworth3_coefficients(dt: float, cutoff: float) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of OpenSim's third-order low-pass (Signal::LowpassIIR)."""
    fs = 1.0 / dt
    if cutoff >= 0.5 * fs:
        cutoff = 0.49 * fs
    # bilinear transform of 1 / ((s + 1)(s^2 + s + 1)) with the pre-warped cutoff wa
    wa = math.tan(2.0 * math.pi * cutoff * dt / 2.0)
    wa2, wa3 = wa * wa, wa * wa * wa
    den = (wa + 1.0) * (wa * wa + wa + 1.0)
    b = np.array([wa3, 3.0 * wa3, 3.0 * wa3, wa3]) / den
    a = np.array(
        [
            1.0,
            (3.0 * wa3 + 2.0 * wa2 - 2.0 * wa - 3.0) / den,
            (3.0 * wa3 - 2.0 * wa2 - 2.0 * wa + 3.0) / den,
            (wa - 1.0) * (wa2 - wa + 1.0) / den,
        ]
    )
    return b, a


def _one_pass(b: np.ndarray, a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """y[i] = s[i] for i < 3, then the difference equation; columns on axis 1."""
    import scipy.signal

    y = np.empty_like(s)
    y[:3] = s[:3]
    if s.shape[0] > 3:
        # initial state such that the recursion continues from the copied samples
        zi = np.stack(
            [scipy.signal.lfiltic(b, a, y[2::-1, j], s[2::-1, j]) for j in range(s.shape[1])],
            axis=1,
        )
        y[3:], _ = scipy.signal.lfilter(b, a, s[3:], axis=0, zi=zi)
    return y


def lowpass_iir_like_opensim(x, dt: float, cutoff: float) -> np.ndarray:
    """Zero-lag low-pass filter of ``Signal::LowpassIIR`` (OpenSim), along axis 0.

    The filter is the third-order Butterworth low-pass by the bilinear transform with the
    pre-warped cutoff ``wa = tan(pi fc dt)``:
    ``H(z) = wa^3 (1 + z^-1)^3 / (d0 + d1 z^-1 + d2 z^-2 + d3 z^-3)`` with
    ``d0 = (wa + 1)(wa^2 + wa + 1)``, ``d1 = 3 wa^3 + 2 wa^2 - 2 wa - 3``,
    ``d2 = 3 wa^3 - 2 wa^2 - 2 wa + 3``, ``d3 = (wa - 1)(wa^2 - wa + 1)``. It is run
    forwards, then backwards over the reversed output; in each pass the first three samples
    are copied unchanged and the recursion starts at the fourth. ``fc`` at or above half the
    sample rate is replaced by 0.49 times the rate (as OpenSim does, which warns). The
    two-pass gain at ``fc`` is 1/2 (-6 dB).

    Args:
        x: uniformly sampled signal, (n,) or (n, ncol), n >= 4.
        dt: sample interval [s].
        cutoff: cutoff frequency [Hz], > 0.

    Returns:
        The filtered signal, same shape.

    Raises:
        ValueError: on NaN, fewer than 4 samples, or a non-positive ``dt`` or cutoff.
    """
    xx = np.asarray(x, dtype=float)
    if xx.ndim < 1:
        raise ValueError("`x` must have a time axis, got a scalar")
    if not np.all(np.isfinite(xx)):
        raise ValueError("`x` holds NaN or inf; fill gaps before filtering")
    if xx.shape[0] < 4:
        raise ValueError(f"`x` needs at least 4 samples to filter, got {xx.shape[0]}")
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"`dt` must be a positive sample interval, got {dt!r}")
    if not (cutoff > 0 and math.isfinite(cutoff)):
        raise ValueError(f"`cutoff` must be a positive frequency, got {cutoff!r}")
    b, a = _butterworth3_coefficients(float(dt), float(cutoff))
    cols = xx.reshape(xx.shape[0], -1)
    forward = _one_pass(b, a, cols)
    backward = _one_pass(b, a, forward[::-1].copy())
    return backward[::-1].reshape(xx.shape).copy()


def _uniform_grid(t0: float, t1: float, dt: float) -> np.ndarray:
    """OpenSim's resampling grid: t0, t0 + dt, ... by accumulated addition, while <= t1."""
    out = []
    x = t0
    while x <= t1:
        out.append(x)
        x += dt
    return np.asarray(out)


def opensim_coordinate_spline(
    t, q, cutoff_hz: float | None = None
) -> tuple[NaturalSpline, np.ndarray]:
    """The coordinate splines OpenSim's InverseDynamicsTool builds, and the rows they fit.

    Steps 1 and 3 of the module docstring: with ``cutoff_hz`` given (and >= 0, OpenSim's
    test), pad by ``n // 2``, resample if the padded times are not uniform, low-pass filter;
    then fit natural interpolating quintic splines. Without a cutoff the splines go through
    the samples as given. Units are those of ``q`` (convert degrees first or after: the
    steps are linear).

    Args:
        t: sample times [s], strictly increasing, (n,).
        q: coordinates, (n,) or (n, ncoord), finite.
        cutoff_hz: low-pass cutoff [Hz], or None (or negative) for no filtering.

    Returns:
        ``(spline, rows)``: the :class:`NaturalSpline` of degree 5 over all columns and the
        times of the processed rows it interpolates (padded/resampled when filtered).

    Raises:
        ValueError: on NaN, non-increasing times, or too few samples (6 for the quintic;
            with a cutoff, 4 after padding).
    """
    tt, qq = _as_samples(t, q, "q")
    if cutoff_hz is None or cutoff_hz < 0:
        return NaturalSpline(tt, qq, degree=5), tt
    if tt.shape[0] < 2:
        raise ValueError(f"filtering needs at least 2 samples, got {tt.shape[0]}")
    tp, qp = pad_like_opensim(tt, qq, tt.shape[0] // 2)
    steps = np.diff(tp)
    dt = float(np.min(steps))
    mean_dt = (tp[-1] - tp[0]) / (tp.shape[0] - 1)
    if dt < _EPS:
        raise ValueError(f"time steps of `t` are too small to resample (min step {dt})")
    if mean_dt - dt > _EPS:
        if (tp[-1] - tp[0]) / dt > _MAX_RESAMPLE_SIZE:
            dt = (tp[-1] - tp[0]) / _MAX_RESAMPLE_SIZE
        grid = _uniform_grid(float(tp[0]), float(tp[-1]), dt)
        qp = NaturalSpline(tp, qp, degree=5)(grid)
        tp = grid
    qf = lowpass_iir_like_opensim(qp, dt, float(cutoff_hz))
    return NaturalSpline(tp, qf, degree=5), tp


def opensim_id_times(
    t,
    cutoff_hz: float | None = None,
    time_range: tuple[float, float] = (-math.inf, math.inf),
) -> np.ndarray:
    """Frame times of OpenSim's inverse-dynamics output for a coordinate file.

    ``InverseDynamicsTool::run`` reports the rows of its processed coordinate storage (see
    :func:`opensim_coordinate_spline`) from ``findIndex(max(first row, start))`` to
    ``findIndex(min(last row, end))``, where ``findIndex(T)`` is the last row with time
    ``<= T`` (the first row if none). With filtering and the default time range (all times)
    this includes the padded rows.

    Args:
        t: sample times of the coordinate file [s], (n,).
        cutoff_hz: the tool's ``lowpass_cutoff_frequency_for_coordinates`` (None or negative:
            no filtering).
        time_range: the tool's ``time_range`` (start, end) [s].

    Returns:
        The times, (nframe,).

    Raises:
        ValueError: on a bad ``t`` or ``time_range``.
    """
    tt = np.asarray(t, dtype=float)
    if len(time_range) != 2 or not time_range[0] <= time_range[1]:
        raise ValueError(f"`time_range` must be (start, end) with start <= end, got {time_range}")
    if cutoff_hz is None or cutoff_hz < 0:
        tt, _ = _as_samples(tt, np.zeros_like(tt))
        rows = tt
    else:
        _, rows = opensim_coordinate_spline(tt, np.zeros((tt.shape[0], 1)), cutoff_hz)
    start = max(rows[0], float(time_range[0]))
    end = min(rows[-1], float(time_range[1]))
    i0 = max(int(np.searchsorted(rows, start, side="right")) - 1, 0)
    i1 = max(int(np.searchsorted(rows, end, side="right")) - 1, 0)
    return rows[i0 : i1 + 1].copy()


def quintic_spline_derivatives(t, x, t_eval=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Value, first and second derivative of the natural interpolating quintic spline.

    This is OpenSim's ``GCVSpline`` of degree 5 with zero error variance (see
    :class:`NaturalSpline`), as ``GCVSplineSet(5, storage)`` builds it for each coordinate.

    Args:
        t: knots (sample times), strictly increasing, (n,), n >= 6.
        x: samples, (n,) or (n, ncol).
        t_eval: times to evaluate at (default ``t``).

    Returns:
        ``(x, xd, xdd)`` at ``t_eval``.
    """
    spline = NaturalSpline(t, x, degree=5)
    te = spline.t if t_eval is None else np.asarray(t_eval, dtype=float)
    return spline(te, 0), spline(te, 1), spline(te, 2)


def interpolate_like_opensim(t, x, times) -> np.ndarray:
    """Values of sampled data at other times, as OpenSim's ``ExternalForce`` interpolates them.

    ``ExternalForce::extendConnectToModel`` turns each force, point and torque column into a
    ``Constant`` (1 sample), a ``PiecewiseLinearFunction`` (2 or 3 samples) or a
    ``GCVSpline`` of degree 3 with zero error variance (4 samples or more), i.e. the natural
    interpolating cubic spline, continued linearly outside the samples (:class:`NaturalSpline`
    with degree 3). The inverse-dynamics tool evaluates the loads at its frame times
    (:func:`opensim_id_times`), which differ from the data times when coordinates are
    resampled.

    Args:
        t: sample times [s], strictly increasing, (n,).
        x: samples, (n,) or (n, ncol).
        times: query times [s].

    Returns:
        Values at ``times``, shape ``times.shape + x.shape[1:]``.
    """
    tt, xx = _as_samples(t, x)
    tq = np.asarray(times, dtype=float)
    n = tt.shape[0]
    if n == 0:
        raise ValueError("`t` holds no samples")
    if n == 1:
        return np.broadcast_to(xx[0], tq.shape + xx.shape[1:]).copy()
    if n < 4:
        # piecewise linear with linear continuation from the end segments
        flat = np.atleast_1d(tq).ravel()
        idx = np.clip(np.searchsorted(tt, flat, side="right") - 1, 0, n - 2)
        w = ((flat - tt[idx]) / (tt[idx + 1] - tt[idx])).reshape((-1,) + (1,) * (xx.ndim - 1))
        out = xx[idx] + w * (xx[idx + 1] - xx[idx])
        return out.reshape(tq.shape + xx.shape[1:])
    return NaturalSpline(tt, xx, degree=3)(tq)


def prepare_coordinates(
    t,
    q,
    cutoff_hz: float | None = None,
    method: str = "opensim",
    *,
    times=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coordinates, velocities and accelerations from sampled coordinates.

    Methods:
        ``"opensim"``: OpenSim InverseDynamicsTool's processing (module docstring): pad,
        resample if needed, third-order Butterworth forwards and backwards at ``cutoff_hz``
        (if given), natural interpolating quintic splines, evaluated with their first and
        second derivatives at ``times``. To reproduce OpenSim's output rows, pass
        ``times=opensim_id_times(t, cutoff_hz, time_range)``.
        ``"butterworth_fd"``: :func:`jaxbio.signals.derivatives`: zero-phase fourth-order
        Butterworth low-pass at ``cutoff_hz`` (-3 dB point, double-pass corrected) if given,
        then second-order finite differences; needs uniform sampling and evaluates at ``t``.

    Units follow ``q`` (radians for angles give rad/s and rad/s^2); convert degrees with
    :func:`jaxbio.io.opensim_files.coordinates_to_radians` before or after (both steps are
    linear).

    Args:
        t: sample times [s], strictly increasing, (n,).
        q: coordinates, (n,) or (n, ncoord), finite.
        cutoff_hz: low-pass cutoff [Hz] or None for no filtering (for ``"opensim"`` a
            negative value also means none).
        method: ``"opensim"`` or ``"butterworth_fd"``.
        times: evaluation times for ``"opensim"`` (default ``t``).

    Returns:
        ``(q, qd, qdd)``, each of shape ``times.shape + q.shape[1:]``.

    Raises:
        ValueError: on an unknown method, NaN, non-increasing or (for ``"butterworth_fd"``)
            non-uniform times, or ``times`` given with ``"butterworth_fd"``.
    """
    if method == "opensim":
        spline, _ = opensim_coordinate_spline(t, q, cutoff_hz)
        te = np.asarray(t if times is None else times, dtype=float)
        return spline(te, 0), spline(te, 1), spline(te, 2)
    if method == "butterworth_fd":
        tt, qq = _as_samples(t, q, "q")
        if times is not None:
            raise ValueError(
                "`times` is only supported by method 'opensim'; 'butterworth_fd' evaluates at `t`"
            )
        if tt.shape[0] < 4:
            raise ValueError(f"'butterworth_fd' needs at least 4 samples, got {tt.shape[0]}")
        steps = np.diff(tt)
        dt = float(np.mean(steps))
        if np.max(np.abs(steps - dt)) > 1e-6 * dt:
            raise ValueError(
                "'butterworth_fd' needs uniformly sampled `t`; steps range from "
                f"{steps.min()} to {steps.max()} s"
            )
        x, xd, xdd = derivatives(qq, 1.0 / dt, axis=0, cutoff_hz=cutoff_hz)
        return np.asarray(x), np.asarray(xd), np.asarray(xdd)
    raise ValueError(f"`method` must be 'opensim' or 'butterworth_fd', got {method!r}")
