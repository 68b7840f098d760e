"""Marker gaps: find the runs of missing samples and fill the short ones.

A marker sample is missing when any of its coordinates is NaN (or infinite); readers such as
:func:`jaxbio.io.c3d.read_c3d` write missing markers that way. A gap is a maximal run of
missing frames of one marker, given as ``(marker, start, stop)`` with ``start`` the first
missing frame and ``stop`` one past the last (Python slice convention, ``stop - start``
frames long).

:func:`fill_gaps` fills only interior gaps of at most ``max_frames`` frames (or
``max_gap_s`` seconds); longer gaps and gaps that touch the first or last frame (nothing to
interpolate from on one side) stay NaN. With ``method="spline"`` the filled values come from
the cubic spline (not-a-knot, :class:`scipy.interpolate.CubicSpline`) through every valid
sample of the stretch of frames between two unfilled gaps, so a cubic trajectory is
reproduced exactly; the influence of a sample on the spline decays by a factor of about
``2 - sqrt(3) = 0.27`` per sample, so in practice the fill depends on a few neighbours each
side. ``method="linear"`` joins the two samples around each gap by a straight line. These are
host-side tools on whole trajectories (numpy), run before the jitted core.
"""

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

__all__ = ["Gap", "fill_gaps", "find_gaps", "gap_report"]

_METHODS = ("spline", "linear")


class Gap(NamedTuple):
    """One run of missing frames of one marker.

    Attributes:
        marker: marker name (when names are given) or index.
        start: first missing frame.
        stop: one past the last missing frame.
    """

    marker: int | str
    start: int
    stop: int

    @property
    def length(self) -> int:
        """Number of missing frames."""
        return self.stop - self.start


def _as_markers(markers) -> tuple[np.ndarray, bool]:
    """Markers as (nframe, nmarker, ndim) float array; flag if a single (nframe, ndim) came."""
    arr = np.asarray(markers)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"`markers` must be a real numeric array, got dtype {arr.dtype}")
    if arr.ndim == 2:
        return arr[:, None, :].astype(np.result_type(arr.dtype, np.float32)), True
    if arr.ndim != 3:
        raise ValueError(
            "`markers` must have shape (nframe, nmarker, 3) (or (nframe, 3) for one marker), "
            f"got {arr.shape}"
        )
    return arr.astype(np.result_type(arr.dtype, np.float32), copy=False), False


def _check_names(names: Sequence[str] | None, nmarker: int) -> Sequence[str] | None:
    if names is not None and len(names) != nmarker:
        raise ValueError(f"`names` must have one entry per marker ({nmarker}), got {len(names)}")
    return names


def _runs(missing: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of the runs of True in a 1-D boolean array."""
    d = np.diff(np.concatenate([[0], missing.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist(), strict=True))


def find_gaps(markers, names: Sequence[str] | None = None) -> list[Gap]:
    """Runs of missing frames of every marker.

    Args:
        markers: positions, (nframe, nmarker, 3) (or (nframe, 3) for one marker); a frame of a
            marker is missing when any coordinate is NaN or infinite.
        names: marker names, to report gaps by name instead of index.

    Returns:
        Gaps ordered by marker, then start frame.

    Raises:
        ValueError: on a wrong shape or a ``names`` of the wrong length.
    """
    arr, _ = _as_markers(markers)
    names = _check_names(names, arr.shape[1])
    missing = ~np.isfinite(arr).all(axis=-1)
    gaps = []
    for m in range(arr.shape[1]):
        label = names[m] if names is not None else m
        gaps += [Gap(label, a, b) for a, b in _runs(missing[:, m])]
    return gaps


def _max_frames(rate, max_gap_s, max_frames) -> int:
    if (max_gap_s is None) == (max_frames is None):
        raise ValueError(
            "give exactly one of `max_gap_s` [s] and `max_frames`, got "
            f"max_gap_s={max_gap_s!r}, max_frames={max_frames!r}"
        )
    if max_frames is not None:
        if not (isinstance(max_frames, int | np.integer) and max_frames >= 0):
            raise ValueError(f"`max_frames` must be an integer >= 0, got {max_frames!r}")
        return int(max_frames)
    try:
        r, g = float(rate), float(max_gap_s)
    except (TypeError, ValueError):
        raise ValueError(
            f"`rate` and `max_gap_s` must be numbers, got {rate!r} and {max_gap_s!r}"
        ) from None
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"`rate` must be a positive number [Hz], got {rate!r}")
    if not (math.isfinite(g) and g >= 0):
        raise ValueError(f"`max_gap_s` must be a number >= 0 [s], got {max_gap_s!r}")
    # a gap of k missing frames spans k / rate seconds of missing samples
    return int(math.floor(g * r + 1e-9))


def fill_gaps(
    markers,
    rate: float,
    max_gap_s: float | None = None,
    *,
    max_frames: int | None = None,
    method: str = "spline",
) -> np.ndarray:
    """Fill interior marker gaps of at most ``max_frames`` frames; leave the others NaN.

    Args:
        markers: positions, (nframe, nmarker, 3) (or (nframe, 3)); never modified.
        rate: sample rate [Hz] (used to convert ``max_gap_s``).
        max_gap_s: longest gap to fill [s]: ``floor(max_gap_s * rate)`` missing frames.
        max_frames: longest gap to fill in frames (instead of ``max_gap_s``).
        method: ``"spline"`` (cubic spline through the valid samples around, see the module
            docstring) or ``"linear"``.

    Returns:
        A new array of the shape and float dtype of ``markers``, short gaps filled.

    Raises:
        ValueError: on a wrong shape, an unknown method, or not exactly one of ``max_gap_s``
            and ``max_frames``.
    """
    if method not in _METHODS:
        raise ValueError(f"`method` must be one of {_METHODS}, got {method!r}")
    limit = _max_frames(rate, max_gap_s, max_frames)
    arr, single = _as_markers(markers)
    out = arr.copy()
    n = arr.shape[0]
    missing = ~np.isfinite(arr).all(axis=-1)
    for m in range(arr.shape[1]):
        runs = _runs(missing[:, m])
        if not runs:
            continue
        fill = [(a, b) for a, b in runs if a > 0 and b < n and b - a <= limit]
        if not fill:
            continue
        keep = [(a, b) for a, b in runs if (a, b) not in fill]
        # stretches between unfilled gaps: fit each on its own valid samples
        bounds = [0] + [x for ab in keep for x in ab] + [n]
        for lo, hi in zip(bounds[0::2], bounds[1::2], strict=True):
            inside = [(a, b) for a, b in fill if lo <= a and b <= hi]
            if not inside:
                continue
            t = np.arange(lo, hi)
            ok = ~missing[lo:hi, m]
            tv, xv = t[ok], arr[lo:hi, m][ok]
            tq = np.concatenate([np.arange(a, b) for a, b in inside])
            if method == "linear" or len(tv) < 4:
                vals = np.stack([np.interp(tq, tv, xv[:, c]) for c in range(xv.shape[1])], -1)
            else:
                from scipy.interpolate import CubicSpline

                vals = CubicSpline(tv, xv, axis=0, bc_type="not-a-knot")(tq)
            out[tq, m] = vals
    return out[:, 0] if single else out


def gap_report(
    markers,
    rate: float,
    names: Sequence[str] | None = None,
    *,
    max_gap_s: float | None = None,
) -> str:
    """A text table of the gaps of each marker that has any.

    Columns: marker, number of gaps, missing frames, percent missing, longest gap (frames
    and seconds) and, with ``max_gap_s``, how many gaps :func:`fill_gaps` would fill.

    Args:
        markers: positions, (nframe, nmarker, 3) (or (nframe, 3)).
        rate: sample rate [Hz].
        names: marker names (default: indices).
        max_gap_s: longest fillable gap [s], to count the fillable gaps.

    Returns:
        The report; one line ``"no gaps"`` when nothing is missing.
    """
    arr, _ = _as_markers(markers)
    names = _check_names(names, arr.shape[1])
    limit = None if max_gap_s is None else _max_frames(rate, max_gap_s, None)
    r = float(rate)
    n = arr.shape[0]
    gaps = find_gaps(arr)
    if not gaps:
        return "no gaps"
    head = f"{'marker':<16}{'gaps':>6}{'missing':>9}{'%':>7}{'longest':>9}{'[s]':>8}"
    if limit is not None:
        head += f"{'fillable':>10}"
    lines = [head]
    for m in range(arr.shape[1]):
        mine = [g for g in gaps if g.marker == m]
        if not mine:
            continue
        lost = sum(g.length for g in mine)
        longest = max(g.length for g in mine)
        label = str(names[m]) if names is not None else str(m)
        line = f"{label:<16}{len(mine):>6}{lost:>9}{100.0 * lost / n:>7.1f}{longest:>9}"
        line += f"{longest / r:>8.3f}"
        if limit is not None:
            ok = sum(1 for g in mine if g.start > 0 and g.stop < n and g.length <= limit)
            line += f"{ok:>10}"
        lines.append(line)
    return "\n".join(lines)
