"""Signal processing for recorded trajectories: filtering, differentiation, resampling.

Zero-phase low-pass filtering, numerical differentiation and resampling of analog
(force-plate) data to the kinematic rate.

These are host-side tools (numpy/scipy) that act on whole trajectories along one time axis;
they run before the jitted core. :func:`derivative` and :func:`derivatives` also accept
``jax.Array`` input and then use only ``jax.numpy``, so they trace under ``jit``/``vmap`` and
differentiate.

Conventions:
- Samples are uniformly spaced; sample ``k`` of a signal at rate ``r`` is at ``t = k / r``
  (the first sample of every stream is at ``t = 0``, as in C3D files, where the analog samples
  of a video frame start at that frame's time).
- NaN is never filtered or resampled silently: a NaN anywhere in the input raises
  ``ValueError`` (gap filling is a separate, explicit step).
"""

import math

import numpy as np

__all__ = ["derivative", "derivatives", "lowpass", "lowpass_design_cutoff", "resample"]


def _as_float_array(x, name: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"`{name}` must be a real numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.result_type(arr.dtype, np.float32), copy=False)
    return arr


def _check_finite(arr: np.ndarray, name: str) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        first = np.unravel_index(np.argmax(bad), arr.shape)
        raise ValueError(
            f"`{name}` contains {int(bad.sum())} NaN/inf value(s) (first at index "
            f"{tuple(int(i) for i in first)}); fill or cut the gaps before filtering or "
            "resampling, jaxbio does not pass NaN through silently"
        )


def _check_rate(rate, name: str) -> float:
    try:
        r = float(rate)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a positive number [Hz], got {rate!r}") from None
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"`{name}` must be a positive number [Hz], got {rate!r}")
    return r


def _check_axis(ndim: int, axis: int, name: str = "x") -> int:
    if not -ndim <= axis < ndim:
        raise ValueError(f"`axis` = {axis} is out of range for `{name}` with {ndim} dimension(s)")
    return axis % ndim


def lowpass_design_cutoff(cutoff_hz: float, rate_hz: float, order: int = 4) -> float:
    """Design cutoff of each pass that puts the two-pass filter's -3 dB point at ``cutoff_hz``.

    A Butterworth filter of order ``n`` run forwards and backwards has the squared magnitude
    response of the single pass, ``|H(f)|^2 = 1 / (1 + (w(f)/w_d)^(2n))`` with the pre-warped
    frequency ``w(f) = tan(pi f / rate)``. At the design cutoff the two-pass gain is therefore
    1/2 (-6 dB). Requiring a gain of 1/sqrt(2) (-3 dB) at ``cutoff_hz`` gives
    ``w_d = w(cutoff_hz) / (sqrt(2) - 1)^(1/(2n))`` (Winter 2009, sec. 3.4.4.3, correction
    factor ``C = (2^(1/npass) - 1)^(1/(2n))`` with npass = 2, applied to the pre-warped
    frequency).

    Args:
        cutoff_hz: wanted -3 dB frequency of the zero-phase filter [Hz].
        rate_hz: sample rate [Hz].
        order: order of the Butterworth filter of each pass.

    Returns:
        The cutoff [Hz] to give ``scipy.signal.butter`` for each pass.

    Raises:
        ValueError: if the corrected cutoff reaches the Nyquist frequency.
    """
    c = (math.sqrt(2.0) - 1.0) ** (1.0 / (2 * order))
    w = math.tan(math.pi * cutoff_hz / rate_hz) / c
    fd = math.atan(w) * rate_hz / math.pi
    if not fd < 0.5 * rate_hz * (1 - 1e-9):
        raise ValueError(
            f"`cutoff_hz` = {cutoff_hz} Hz is too close to the Nyquist frequency "
            f"({0.5 * rate_hz} Hz) for the double-pass correction"
        )
    return fd


def lowpass(
    x,
    cutoff_hz: float,
    rate_hz: float,
    order: int = 4,
    axis: int = 0,
    *,
    correct_double_pass: bool = True,
    padlen: int | None = None,
) -> np.ndarray:
    """Zero-phase low-pass Butterworth filter (forward-backward pass) along ``axis``.

    The filter is ``scipy.signal.butter(order, ...)`` in second-order sections, run forwards
    and backwards by ``scipy.signal.sosfiltfilt``: no phase lag, and a magnitude response
    equal to the square of the single pass, so it rolls off like a Butterworth of order
    ``2 * order`` (12 * order dB per octave).

    Cutoff convention: with ``correct_double_pass=True`` (default) ``cutoff_hz`` is the -3 dB
    frequency of the complete zero-phase filter (gain 1/sqrt(2) at ``cutoff_hz``); the design
    cutoff of each pass is raised by :func:`lowpass_design_cutoff` (Winter 2009). With
    ``correct_double_pass=False`` each pass is designed at ``cutoff_hz`` and the zero-phase
    filter has gain 1/2 (-6 dB) there (the convention of a plain ``filtfilt(butter(...))``).
    The seated pushing data of the source paper were sampled at 250 Hz and low-passed at
    25 Hz.

    Padding: the signal is extended at both ends by odd reflection (point symmetry about the
    end sample, which keeps the end value and slope) over ``padlen`` samples before filtering
    and trimmed afterwards. The default is six periods of the cutoff, ``ceil(6 rate /
    cutoff)``, at least scipy's default and at most ``n - 1``; it lets the start-up transient
    decay (a straight line then passes with an error below 1e-8 of its slope times 1 s).

    Args:
        x: signal, any shape, time along ``axis``; must be finite (no NaN gaps).
        cutoff_hz: cutoff frequency [Hz], 0 < cutoff_hz < rate_hz / 2.
        rate_hz: sample rate [Hz].
        order: Butterworth order of each pass (>= 1).
        axis: time axis.
        correct_double_pass: see the cutoff convention above.
        padlen: number of samples of odd extension at each end (None: default above).

    Returns:
        The filtered signal, same shape as ``x``, float dtype of ``x`` (at least float32).

    Raises:
        ValueError: on NaN/inf in ``x``, a cutoff outside (0, Nyquist), a bad order or axis,
            or a signal too short to filter.
    """
    arr = _as_float_array(x, "x")
    rate = _check_rate(rate_hz, "rate_hz")
    cutoff = _check_rate(cutoff_hz, "cutoff_hz")
    if not cutoff < 0.5 * rate:
        raise ValueError(
            f"`cutoff_hz` must be below the Nyquist frequency rate_hz / 2 = {0.5 * rate} Hz, "
            f"got {cutoff_hz}"
        )
    if not (isinstance(order, int | np.integer) and order >= 1):
        raise ValueError(f"`order` must be a positive integer, got {order!r}")
    if arr.ndim == 0:
        raise ValueError("`x` must have a time axis, got a scalar")
    ax = _check_axis(arr.ndim, axis)
    _check_finite(arr, "x")
    n = arr.shape[ax]
    fd = lowpass_design_cutoff(cutoff, rate, order) if correct_double_pass else cutoff
    import scipy.signal  # here, not at import: it costs ~2 s of start-up

    sos = scipy.signal.butter(order, fd, btype="low", fs=rate, output="sos")
    min_pad = 3 * (2 * len(sos) + 1 - min((sos[:, 2] == 0).sum(), (sos[:, 5] == 0).sum()))
    if padlen is None:
        padlen = max(min_pad, math.ceil(6 * rate / cutoff))
        padlen = min(padlen, n - 1)
    if n < 2 or padlen < 0 or padlen > n - 1:
        raise ValueError(
            f"`x` has {n} samples along axis {axis}; filtering with padlen = {padlen} needs at "
            f"least padlen + 1 samples (and at least 2)"
        )
    y = scipy.signal.sosfiltfilt(sos, arr, axis=ax, padtype="odd", padlen=padlen)
    return y.astype(arr.dtype, copy=False)


def _namespace(x):
    try:
        import jax

        if isinstance(x, jax.Array):
            import jax.numpy as jnp

            return jnp
    except ImportError:  # pragma: no cover - jax is a dependency
        pass
    return np


def derivative(x, rate_hz: float, order: int = 1, axis: int = 0):
    """First or second time derivative by second-order accurate finite differences.

    With ``h = 1 / rate_hz``: inside, central differences
    ``x'_k = (x_{k+1} - x_{k-1}) / (2h)`` and ``x''_k = (x_{k+1} - 2 x_k + x_{k-1}) / h^2``;
    at the two ends, second-order one-sided formulas
    ``x'_0 = (-3 x_0 + 4 x_1 - x_2) / (2h)`` and
    ``x''_0 = (2 x_0 - 5 x_1 + 4 x_2 - x_3) / h^2`` (mirrored at the last sample). The error
    is O(h^2) everywhere, and quadratics (cubics, for the central formulas) are differentiated
    exactly, ends included.

    Numpy input is computed with numpy (dtype kept, at least float32); ``jax.Array`` input
    with ``jax.numpy`` (traceable, differentiable). Differentiation amplifies noise: low-pass
    filter measured data first (see :func:`derivatives`).

    Args:
        x: signal, time along ``axis``; at least 3 samples (order 1) or 4 (order 2).
        rate_hz: sample rate [Hz].
        order: 1 or 2.
        axis: time axis.

    Returns:
        The derivative, same shape as ``x``, in units of x per s (order 1) or per s^2.

    Raises:
        ValueError: on a bad ``order``, ``rate_hz`` or ``axis``, or too few samples.
    """
    xp = _namespace(x)
    arr = x if xp is not np else _as_float_array(x, "x")
    rate = _check_rate(rate_hz, "rate_hz")
    if order not in (1, 2):
        raise ValueError(f"`order` must be 1 or 2, got {order!r}")
    if arr.ndim == 0:
        raise ValueError("`x` must have a time axis, got a scalar")
    ax = _check_axis(arr.ndim, axis)
    n = arr.shape[ax]
    need = 3 if order == 1 else 4
    if n < need:
        raise ValueError(
            f"`x` needs at least {need} samples along axis {axis} for a second-order accurate "
            f"derivative of order {order}, got {n}"
        )
    a = xp.moveaxis(arr, ax, 0)
    if order == 1:
        inner = (a[2:] - a[:-2]) * (0.5 * rate)
        first = (-3.0 * a[0] + 4.0 * a[1] - a[2]) * (0.5 * rate)
        last = (3.0 * a[-1] - 4.0 * a[-2] + a[-3]) * (0.5 * rate)
    else:
        r2 = rate * rate
        inner = (a[2:] - 2.0 * a[1:-1] + a[:-2]) * r2
        first = (2.0 * a[0] - 5.0 * a[1] + 4.0 * a[2] - a[3]) * r2
        last = (2.0 * a[-1] - 5.0 * a[-2] + 4.0 * a[-3] - a[-4]) * r2
    out = xp.concatenate([first[None], inner, last[None]], axis=0)
    return xp.moveaxis(out, 0, ax)


def derivatives(
    x,
    rate_hz: float,
    axis: int = 0,
    *,
    cutoff_hz: float | None = None,
    filter_order: int = 4,
):
    """Signal, first and second derivative, optionally after zero-phase low-pass filtering.

    With ``cutoff_hz`` given, ``x`` is first filtered by :func:`lowpass` (``filter_order``,
    default cutoff convention) and the returned signal is the filtered one; the derivatives
    are then :func:`derivative` of that signal.

    Args:
        x: signal, time along ``axis``.
        rate_hz: sample rate [Hz].
        axis: time axis.
        cutoff_hz: low-pass cutoff [Hz], or None for no filtering.
        filter_order: Butterworth order of each filter pass.

    Returns:
        ``(x, xd, xdd)``, each the shape of ``x``.
    """
    if cutoff_hz is not None:
        x = lowpass(x, cutoff_hz, rate_hz, order=filter_order, axis=axis)
    elif _namespace(x) is np:
        x = _as_float_array(x, "x")
    return x, derivative(x, rate_hz, 1, axis), derivative(x, rate_hz, 2, axis)


def _integer_ratio(from_rate: float, to_rate: float, method: str) -> int:
    ratio = from_rate / to_rate
    q = round(ratio)
    if q < 1 or abs(ratio - q) > 1e-9 * max(1.0, ratio):
        raise ValueError(
            f"method='{method}' needs an integer ratio `from_rate` / `to_rate` >= 1, got "
            f"{from_rate} / {to_rate} = {ratio:.6g}; use method='interp' for other ratios"
        )
    return int(q)


def resample(x, from_rate: float, to_rate: float, axis: int = 0, method: str = "mean"):
    """Bring a signal sampled at ``from_rate`` to ``to_rate`` (e.g. force plates to markers).

    Time alignment: sample ``k`` of the input is at ``t = k / from_rate`` and output sample
    ``j`` at ``t_j = j / to_rate``, both streams starting at ``t = 0`` (C3D layout: the analog
    samples of video frame ``j`` are ``j q ... j q + q - 1`` with ``q = from_rate /
    to_rate``). The output has ``floor((n - 1) to_rate / from_rate) + 1`` samples, so an
    analog record of ``nframe * q`` samples gives ``nframe`` frames.

    Methods:
    - ``"mean"`` (integer ratio ``q``): the mean of the input over the window of one output
      period centred on ``t_j``, ``[t_j - T/2, t_j + T/2]`` with ``T = 1 / to_rate``
      (trapezoidal weights: for odd ``q`` the ``q`` samples around ``j q`` with equal weights;
      for even ``q`` the ``q + 1`` samples ``j q - q/2 ... j q + q/2`` with half weight on the
      two end samples). It is centred, so it adds no lag and keeps linear signals exactly;
      at the first and last output samples the window is cut at the end of the record and
      the mean is over the samples present (biased by the local slope there).
    - ``"decimate"`` (integer ratio): zero-phase anti-alias low-pass at 0.8 times the output
      Nyquist frequency (:func:`lowpass`, order 4), then every ``q``-th sample.
    - ``"interp"`` (any ratio): linear interpolation of the input at ``t_j``. No
      anti-aliasing: low-pass the input first when downsampling.

    Args:
        x: signal, time along ``axis``; must be finite.
        from_rate: input sample rate [Hz].
        to_rate: output sample rate [Hz].
        axis: time axis.
        method: ``"mean"``, ``"decimate"`` or ``"interp"``.

    Returns:
        The resampled signal (numpy), time along ``axis``.

    Raises:
        ValueError: on NaN/inf in ``x``, a non-integer ratio for "mean"/"decimate", an
            unknown method, or bad rates or axis.
    """
    arr = _as_float_array(x, "x")
    fr = _check_rate(from_rate, "from_rate")
    tr = _check_rate(to_rate, "to_rate")
    methods = ("mean", "decimate", "interp")
    if method not in methods:
        raise ValueError(f"`method` must be one of {methods}, got {method!r}")
    if arr.ndim == 0:
        raise ValueError("`x` must have a time axis, got a scalar")
    ax = _check_axis(arr.ndim, axis)
    _check_finite(arr, "x")
    n = arr.shape[ax]
    if n < 1:
        raise ValueError(f"`x` has no samples along axis {axis}")
    nout = int(math.floor((n - 1) * tr / fr * (1 + 1e-12))) + 1
    a = np.moveaxis(arr, ax, 0)
    if method == "interp":
        t_in = np.arange(n) / fr
        t_out = np.arange(nout) / tr
        flat = a.reshape(n, -1)
        out = np.stack([np.interp(t_out, t_in, flat[:, c]) for c in range(flat.shape[1])], -1)
        out = out.reshape((nout,) + a.shape[1:]).astype(arr.dtype, copy=False)
        return np.moveaxis(out, 0, ax)
    q = _integer_ratio(fr, tr, method)
    if method == "decimate":
        if q == 1:
            return np.moveaxis(a.copy(), 0, ax)
        y = lowpass(a, 0.8 * 0.5 * tr, fr, order=4, axis=0)
        return np.moveaxis(y[::q][:nout], 0, ax)
    # "mean": trapezoidal box of width q samples centred on each output sample.
    if q % 2:
        w = np.ones(q)
    else:
        w = np.ones(q + 1)
        w[0] = w[-1] = 0.5
    half = (len(w) - 1) // 2
    flat = a.reshape(n, -1)
    # Sum of weights * samples and of weights present, with zero padding outside the record.
    pad = np.zeros((half, flat.shape[1]), dtype=flat.dtype)
    padded = np.concatenate([pad, flat, pad], axis=0)
    present = np.concatenate([np.zeros(half), np.ones(n), np.zeros(half)])
    centres = np.arange(nout) * q + half
    idx = centres[:, None] + np.arange(-half, half + 1)[None, :]
    num = (w[None, :, None] * padded[idx]).sum(axis=1)
    den = (w[None, :] * present[idx]).sum(axis=1)
    out = (num / den[:, None]).reshape((nout,) + a.shape[1:]).astype(arr.dtype, copy=False)
    return np.moveaxis(out, 0, ax)
