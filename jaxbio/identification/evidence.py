"""Per-trial smoothing of the medial-lateral force by maximum marginal likelihood (evidence).

With the segment parameters fixed, a trial's residuals are affine in its own parameters (the
initial CoM state and the ML-force spline coefficients), and the :class:`~.losses.Smoothness`
term is a Gaussian prior on the coefficients. For a scale ``lam`` of that prior's
second-difference precision, the log evidence of the trial's data is, up to a constant,

    log p(y | lam) = -1/2 Q(lam) - 1/2 log det A(lam) + 1/2 log det P(lam),

with ``A = J_d^T J_d + P`` the posterior precision, ``P = lam D^T D + R^T R`` the prior
precision of the penalised coefficients (second differences ``D`` and the weak ridge ``R``)
and ``Q`` the minimum of the penalised objective. The unpenalised initial CoM state has a flat
prior (restricted likelihood). The data rows are the standardised, prewhitened residuals of
the fit, so their noise variance is taken as one: only the smoothing is chosen here.

A slow trial (standing, squatting) whose force has little content above a few hertz gets a
heavier smoothing than a trial with impacts (landings, heel strikes), whose data support the
fast changes. Within one trial, :func:`select_smoothing` gives the knots near contact changes
(touchdown, take-off: where the ML/vertical force ratio changes fast) a scale of their own, so
that a transient is not smoothed as heavily as the steady support around it, nor the steady
support as lightly as the transient.
"""

import numpy as np

from .losses import Loss, TrialBatch
from .params import ParamMap


def _check(loss, scales, groups=None):
    names = [t.name for t in loss.terms]
    if names.count("smoothness") != 1:
        raise ValueError(
            f"smoothing_evidence: `loss` must hold one Smoothness term, got terms {names}"
        )
    scales = np.asarray(10.0 ** np.linspace(-2, 3, 41) if scales is None else scales, float)
    if scales.ndim != 1 or not np.all(scales > 0):
        raise ValueError("smoothing_evidence: `scales` must be a 1-D array of positive values")
    return scales


def _trial_blocks(param_map, loss, batch, theta, skeleton):
    """Per trial: Gauss-Newton blocks of the data, second-difference and ridge rows.

    The second-difference rows (one per knot and contact) are divided by the current scale.
    """
    from .fit import Problem, jacobians, make_flat

    B = batch.ntrial
    flat = make_flat(theta, B)
    problem = Problem(param_map, loss, skeleton, batch, flat)
    g, t = flat.split(theta)
    rt, _, _, Jtt, _ = jacobians(problem, g, t)
    rt, Jtt = np.asarray(rt, float), np.asarray(Jtt, float)
    C, K = batch.ncontact, batch.nbasis
    s0, shape = loss.trial_row_layout(param_map, skeleton, theta, batch)["smoothness"]
    # the smoothness rows: second differences (contact-major), then the ridge
    s1, s2 = s0 + C * max(K - 2, 0), s0 + int(np.prod(shape))
    data = np.ones(rt.shape[1], bool)
    data[s0:s2] = False
    s_now = np.ones((B, max(K - 2, 0)))
    if batch.smooth_scale is not None:
        sc = np.asarray(batch.smooth_scale, float)
        s_now = np.broadcast_to(sc.reshape(B, -1), s_now.shape)
    out = []
    for b in range(B):
        J, r = Jtt[b], rt[b]
        Jd, rd = J[data], r[data]
        d = np.sqrt(np.tile(s_now[b], C))[:, None]
        out.append(
            {
                "H_d": Jd.T @ Jd,
                "g_d": Jd.T @ rd,
                "q_d": rd @ rd,
                "J2": J[s0:s1] / d,
                "r2": r[s0:s1] / d[:, 0],
                "JR": J[s1:s2],
                "rR": r[s1:s2],
            }
        )
    return out, C, K


def _log_evidence(blk, lams, rows):
    """Log evidence of one trial with second-difference row ``j`` scaled by ``lams[rows[j]]``."""
    w = np.asarray(lams, float)[rows]
    J2, r2 = blk["J2"], blk["r2"]
    H_2, g_2 = (J2 * w[:, None]).T @ J2, (J2 * w[:, None]).T @ r2
    H_R, g_R = blk["JR"].T @ blk["JR"], blk["JR"].T @ blk["rR"]
    P = H_2 + H_R
    pen = np.diag(P) > 0
    A = blk["H_d"] + P
    grad = blk["g_d"] + g_2 + g_R
    try:
        cA = np.linalg.cholesky(A)
        cP = np.linalg.cholesky(P[np.ix_(pen, pen)])
    except np.linalg.LinAlgError:
        return -np.inf
    step = np.linalg.solve(cA.T, np.linalg.solve(cA, grad))
    Q = blk["q_d"] + r2 @ (w * r2) + blk["rR"] @ blk["rR"] - grad @ step
    return -0.5 * Q - np.sum(np.log(np.diag(cA))) + np.sum(np.log(np.diag(cP)))


def smoothing_evidence(
    param_map: ParamMap,
    loss: Loss,
    batch: TrialBatch,
    theta: dict,
    *,
    skeleton,
    scales=None,
):
    """Log evidence of each trial over a grid of smoothing scales, at the linearisation ``theta``.

    Args:
        param_map: parameter map whose per-trial parameters are free (shared ones fixed).
        loss: the loss; must hold one :class:`~.losses.Smoothness` term.
        batch: the data; ``batch.smooth_scale`` (if set) is the scale at ``theta``.
        theta: parameters at which the residuals are linearised (exact for affine residuals).
        skeleton: base skeleton of ``param_map``.
        scales: candidate multipliers of the second-difference penalty (default
            ``10 ** linspace(-2, 3, 41)``).

    Returns:
        ``(scales, log_evidence)``: the grid (S,) and the log evidence (B, S).
    """
    scales = _check(loss, scales)
    blocks, C, K = _trial_blocks(param_map, loss, batch, theta, skeleton)
    rows = np.zeros(C * max(K - 2, 0), int)
    out = np.array([[_log_evidence(blk, [lam], rows) for lam in scales] for blk in blocks])
    return scales, out.reshape(len(blocks), len(scales))


def select_smoothing(
    param_map: ParamMap,
    loss: Loss,
    batch: TrialBatch,
    theta: dict,
    *,
    skeleton,
    groups,
    scales=None,
    sweeps: int = 6,
):
    """Smoothing scales per trial and knot group that maximise the evidence (on a grid).

    Each trial's second-difference rows are split into groups (e.g. 0: steady support, 1:
    knots near contact changes), each with its own scale. The scales start at the best
    common one and are then improved one group at a time over the grid (coordinate ascent)
    until no group changes.

    Args:
        param_map: parameter map whose per-trial parameters are free (shared ones fixed).
        loss: the loss; must hold one :class:`~.losses.Smoothness` term.
        batch: the data; ``batch.smooth_scale`` (if set) is the scale at ``theta``.
        theta: parameters at which the residuals are linearised.
        skeleton: base skeleton of ``param_map``.
        groups: group of each second-difference row (knot), integers ``0..G-1``, (B, K-2);
            the rows of every contact at a knot share its group.
        scales: the grid (default ``10 ** linspace(-2, 3, 41)``).
        sweeps: at most this many passes over the groups.

    Returns:
        ``(best, log_evidence)``: the chosen scales (B, G) and the log evidence there (B,).
    """
    scales = _check(loss, scales)
    blocks, C, K = _trial_blocks(param_map, loss, batch, theta, skeleton)
    groups = np.asarray(groups)
    B, nk = batch.ntrial, max(K - 2, 0)
    if groups.shape != (B, nk) or not np.issubdtype(groups.dtype, np.integer):
        raise ValueError(
            f"select_smoothing: `groups` must be integers of shape (B, K-2) = ({B}, {nk}), "
            f"got {groups.dtype} {groups.shape}"
        )
    G = int(groups.max()) + 1 if groups.size else 1
    if groups.size and groups.min() < 0:
        raise ValueError("select_smoothing: `groups` must be >= 0")
    best = np.ones((B, G))
    ev_best = np.full(B, -np.inf)
    for b, blk in enumerate(blocks):
        rows = np.tile(groups[b], C)
        common = [_log_evidence(blk, [lam] * G, rows) for lam in scales]
        i = int(np.argmax(common))
        idx = np.full(G, i)
        ev = common[i]
        present = [g for g in range(G) if np.any(rows == g)]
        for _ in range(sweeps if len(present) > 1 else 0):
            moved = False
            for g in present:
                trial = []
                for j in range(len(scales)):
                    k = idx.copy()
                    k[g] = j
                    trial.append(_log_evidence(blk, scales[k], rows))
                j = int(np.argmax(trial))
                if trial[j] > ev + 1e-9 and j != idx[g]:
                    idx[g], ev, moved = j, trial[j], True
            if not moved:
                break
        best[b], ev_best[b] = scales[idx], ev
    return best, ev_best
