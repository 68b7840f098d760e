"""Marker registration on a motion trial: where the model's markers sit on their segments.

OpenSim's Scale tool places markers on a static trial. With only a motion trial (or a model
whose markers were never placed on this subject), the offsets can be found from the motion
itself: each tracked marker's position in its body frame is free, with a Gaussian prior around
the model's value, and the marker error is minimised at the least-squares pose of every frame
(variable projection, :func:`jaxbio.identification.ik.refine`) over a subset of frames. Many
poses of the same segment fix a marker's place on it, which no single frame does. Not every
direction, though: turning all the markers of a hinged segment about the hinge's axis is the
same as a constant offset of its coordinate, and no motion tells them apart; the prior keeps
such directions at the model's values (the markers' fit is the same either way).
"""

import numpy as np

from ..skeleton import Skeleton
from . import losses as L
from . import params as PM
from .fit import Solution, fit


def register_markers(
    skel: Skeleton,
    markers,
    q,
    *,
    tracked=None,
    locked: tuple[int, ...] = (),
    rate: float = 100.0,
    stride: int = 10,
    marker_sd: float = 0.03,
    sigma: float = 0.01,
    iterations: int = 5,
    steps: int = 15,
) -> tuple[Skeleton, Solution]:
    """Marker offsets of ``skel`` fitted to a trial.

    Args:
        skel: model with markers (its marker positions are the prior means).
        markers: measured markers in the world frame [m], (nframe, nmarker, 3) in
            ``skel.marker_names`` order, NaN where missing.
        q: a pose per frame to start from (e.g. IK with ``skel``), (nframe, nq).
        tracked: markers that are registered and fitted (bool (nmarker,) or names); default:
            every marker seen in some frame.
        locked: speed indices (``nv`` layout) the poses keep at ``q`` (locked coordinates).
        rate: frame rate [Hz] (only sets the batch's time step).
        stride: use every ``stride``-th frame.
        marker_sd: prior SD of the offsets [m].
        sigma: marker-error SD of the fit [m] (its weight against the prior).
        iterations: Gauss-Newton steps of each frame's pose per evaluation.
        steps: Levenberg-Marquardt steps.

    Returns:
        ``(registered skeleton, solution)``; ``solution.theta["body"]["marker"]`` holds the
        offsets in cm, ``solution.uncertainty`` their standard errors.

    Raises:
        ValueError: on mismatched shapes, no tracked marker, or a diverged fit.
    """
    mk = np.array(markers, dtype=float)
    q = np.asarray(q, dtype=float)
    nm = len(skel.marker_names)
    if mk.ndim != 3 or mk.shape[1:] != (nm, 3):
        raise ValueError(f"`markers` must have shape (nframe, {nm}, 3), got {mk.shape}")
    if q.shape != (mk.shape[0], skel.nq):
        raise ValueError(f"`q` must have shape ({mk.shape[0]}, {skel.nq}), got {q.shape}")
    if tracked is None:
        keep = np.isfinite(mk).all(-1).any(0)
    elif len(tracked) and isinstance(next(iter(tracked)), str):
        keep = np.array([n in set(tracked) for n in skel.marker_names])
    else:
        keep = np.asarray(tracked, bool)
    if not keep.any():
        raise ValueError("`tracked`: no marker to register")
    mk = mk[::stride].copy()
    mk[:, ~keep] = np.nan
    batch = L.make_batch(
        [{"time": np.arange(len(mk)) * stride / rate, "q": q[::stride], "markers": mk}],
        skel,
        contact_bodies=(),
        use_markers=True,
        cache_motion=False,
    )
    names = [n for n, k in zip(skel.marker_names, keep, strict=True) if k]
    pm = PM.param_map(
        skel, masses=False, com=False, markers=names, marker_sd=marker_sd, ntrial=1,
        trial_state=False,
    )  # fmt: skip
    loss = L.Loss((L.MarkerError(1.0, sigma, iterations=iterations, locked=locked), L.Prior(1.0)))
    sol = fit(pm, loss, batch, skeleton=skel, max_steps=steps, tol=1e-9, throw=False,
              progress=False)  # fmt: skip
    if sol.status == "diverged":
        raise ValueError(f"marker registration diverged: {sol.message}")
    return sol.skeleton, sol
