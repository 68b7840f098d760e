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
fast changes.
"""

import numpy as np

from .losses import Loss, TrialBatch
from .params import ParamMap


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
    from .fit import Problem, jit, make_flat

    names = [t.name for t in loss.terms]
    if names.count("smoothness") != 1:
        raise ValueError(
            f"smoothing_evidence: `loss` must hold one Smoothness term, got terms {names}"
        )
    scales = np.asarray(10.0 ** np.linspace(-2, 3, 41) if scales is None else scales, float)
    if scales.ndim != 1 or not np.all(scales > 0):
        raise ValueError("smoothing_evidence: `scales` must be a 1-D array of positive values")
    B = batch.ntrial
    flat = make_flat(theta, B)
    problem = Problem(param_map, loss, skeleton, batch, flat)
    g, t = flat.split(theta)
    rt, _, _, Jtt, _ = jit(lambda p, g_, t_: p.jacobians(g_, t_))(problem, g, t)
    rt, Jtt = np.asarray(rt, float), np.asarray(Jtt, float)
    C, K = batch.ncontact, batch.nbasis
    s0, shape = loss.trial_row_layout(param_map, skeleton, theta, batch)["smoothness"]
    # the smoothness rows: second differences, then the ridge (see Smoothness.residuals)
    s1, s2 = s0 + C * max(K - 2, 0), s0 + int(np.prod(shape))
    data = np.ones(rt.shape[1], bool)
    data[s0:s2] = False
    s_now = (
        np.ones(B) if batch.smooth_scale is None else np.asarray(batch.smooth_scale, float)
    ).reshape(B)
    out = np.full((B, len(scales)), -np.inf)
    for b in range(B):
        J, r = Jtt[b], rt[b]
        Jd, rd = J[data], r[data]
        J2, r2 = J[s0:s1], r[s0:s1]
        JR, rR = J[s1:s2], r[s1:s2]
        H_d, g_d = Jd.T @ Jd, Jd.T @ rd
        H_2, g_2 = J2.T @ J2 / s_now[b], J2.T @ r2 / s_now[b]
        H_R, g_R = JR.T @ JR, JR.T @ rR
        pen = np.diag(H_2 + H_R) > 0
        q_d, q_2, q_R = rd @ rd, r2 @ r2 / s_now[b], rR @ rR
        for i, lam in enumerate(scales):
            P = lam * H_2 + H_R
            A = H_d + P
            grad = g_d + lam * g_2 + g_R
            try:
                cA = np.linalg.cholesky(A)
                cP = np.linalg.cholesky(P[np.ix_(pen, pen)])
            except np.linalg.LinAlgError:
                continue
            step = np.linalg.solve(cA.T, np.linalg.solve(cA, grad))
            Q = q_d + lam * q_2 + q_R - grad @ step
            out[b, i] = -0.5 * Q - np.sum(np.log(np.diag(cA))) + np.sum(np.log(np.diag(cP)))
    return scales, out
