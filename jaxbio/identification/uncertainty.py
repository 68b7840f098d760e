"""Gauss-Newton uncertainty of identified parameters, and flags for what the data do not excite.

At the optimum ``theta*`` the objective is ``0.5 |r|^2`` with residual blocks (one per loss
term: CoM trajectory, root residuals, markers, smoothness, priors). With ``H = J^T J`` the
Gauss-Newton Hessian, the covariance is the sandwich

    Cov(theta) = H^-1 (sum_k c_k J_k^T J_k) H^-1,

where ``c_k = s_k^2 tau_k`` scales data block ``k`` by its residual variance ``s_k^2`` (mean
square of the standardised residuals at the optimum, over the entries the term does not leave
out: a frame a term gives zero weight, such as the root residuals near contact changes or a
marker not seen, is not counted) and by its correlation time ``tau_k =
(1 + rho) / (1 - rho)`` (AR(1) estimate from the lag-1 autocorrelation ``rho`` of the residuals
along time, clipped to [1, T/5]): residuals of CoM trajectories (integrated force noise) and
of filtered data are strongly autocorrelated, and treating them as independent would shrink the
standard errors by the square root of tau. Prior blocks keep ``c = 1``. With
``c_k = 1`` for every block this is ``H^-1``.

Physical quantities (masses [kg], CoM offsets [m], joint centres [m], ...) get their covariance
by the delta method ``G Cov G^T`` with ``G = d physical / d theta``. A quantity is flagged as
*not excited* when its posterior SD exceeds ``prior_ratio`` (0.5) of its prior SD (the data
hardly add to the prior), and combinations of quantities are flagged from the eigenvectors of
the prior-whitened posterior covariance whose eigenvalue exceeds ``prior_ratio^2``. Directions
with zero curvature (``J^T J`` singular and no prior) get infinite SE.
"""

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .losses import Loss, TrialBatch
from .params import ParamMap

_TIME_TERMS = ("com_trajectory", "root_residual", "angular_momentum", "marker_error")


@dataclass
class Uncertainty:
    """Uncertainty of the identified physical quantities.

    Attributes:
        names: label of each quantity (``mass[r_thigh]``, ``com[r_thigh].z``, ...).
        value: estimates.
        se: standard errors (inf where not identifiable).
        corr: correlation matrix.
        prior_sd: prior SD of each quantity (inf without prior).
        flags: human-readable warnings about quantities the data do not excite.
        flagged: names of the flagged quantities.
        term_scale: per loss term, ``{"variance": s^2, "tau": tau, "rho": lag-1
            autocorrelation, "n": rows, "acf": autocorrelations per residual column
            (k, L+1), "col_variance": mean square per residual column (k,)}``.
        whitened_eig: eigenvalues of the prior-whitened posterior covariance (ascending).
        trial_cov: per-trial covariance of the per-trial parameters (B, n_t, n_t).
        ml_se: SE of the estimated medial-lateral force of each contact (B, T, C) [N], or None.
        ml_total_se: SE of the estimated total medial-lateral force (the sum over contacts)
            (B, T) [N], or None. In double support the split between the feet is poorly
            determined while the total is not: this includes the contacts' covariance, which
            the root sum of squares of ``ml_se`` does not.
        cov: covariance matrix of the quantities.
        global_cov: covariance of the flattened shared parameters ``theta["body"]`` (the
            optimiser's coordinates, not the physical quantities), (n_g, n_g), or None.
        ml_se_factor: factor (B, T) by which ``ml_se`` and ``ml_total_se`` were scaled after
            the fit (an empirical check of the SEs), or None (not scaled).
        ml_se_check: that check's report (per trial: error, SE and their ratio), or None.
    """

    names: list[str]
    value: np.ndarray
    se: np.ndarray
    corr: np.ndarray
    prior_sd: np.ndarray
    flags: list[str] = field(default_factory=list)
    flagged: list[str] = field(default_factory=list)
    term_scale: dict = field(default_factory=dict)
    whitened_eig: np.ndarray | None = None
    trial_cov: np.ndarray | None = None
    ml_se: np.ndarray | None = None
    ml_total_se: np.ndarray | None = None
    cov: np.ndarray | None = None
    global_cov: np.ndarray | None = None
    ml_se_factor: np.ndarray | None = None
    ml_se_check: dict | None = None

    def table(self) -> list[dict]:
        """One dict per quantity: name, value, se, prior_sd, flagged."""
        fl = set(self.flagged)
        return [
            {
                "name": n,
                "value": float(v),
                "se": float(s),
                "prior_sd": float(p),
                "flagged": n in fl,
            }
            for n, v, s, p in zip(self.names, self.value, self.se, self.prior_sd, strict=True)
        ]


def _ar1_tau(r, valid):
    """Correlation time (1 + rho) / (1 - rho) of residuals r (B, T, k) along T.

    ``rho`` from the same lag sums as :func:`_acf`, pooled over the columns.
    """
    r = r * valid[..., None]
    num = np.sum(r[:, 1:] * r[:, :-1])
    den = np.sum(r * r)
    if den <= 0:
        return 1.0, 0.0
    rho = float(np.clip(num / den, -0.99, 0.9999))
    tau = (1 + rho) / (1 - rho)
    T = max(int(valid.sum(axis=1).max()), 1)
    return float(np.clip(tau, 1.0, max(T / 5.0, 1.0))), rho


def _acf(r, valid, max_lag: int = 32):
    """Autocorrelations (k, L+1) of residuals r (B, T, k) along T, per column, pooled over B.

    The biased estimator (sums over all valid frames divided by the lag-0 sum), so that every
    column's sequence is positive semi-definite; ``L = min(max_lag, T // 5)``.

    Where a term leaves frames out (zeros, such as the root residuals near contact changes),
    the lag products are those within each run of kept frames, and the estimate is the
    runs' biased estimates pooled (weighted by their sums of squares): positive semi-definite,
    but shrunk at lag ``j`` by about ``(n - j) / n`` for runs of ``n`` frames. The unshrunk
    alternatives (each lag over the pairs it keeps; Burg's method over the runs) measured
    worse: not positive definite on the Hamner residuals, and too sharp a spectrum for
    residuals low-passed far below the Nyquist frequency (BENCHMARKS.md, twenty-first round).
    """
    r = r * valid[..., None]
    T = r.shape[1]
    L = int(max(1, min(max_lag, T // 5)))
    den = np.sum(r * r, axis=(0, 1))
    out = np.zeros((r.shape[2], L + 1))
    for j in range(L + 1):
        out[:, j] = np.sum(r[:, j:] * r[:, : T - j], axis=(0, 1))
    good = den > 0
    out[good] /= den[good][:, None]
    out[~good] = 0.0
    out[~good, 0] = 1.0
    return out


def gauss_newton(
    param_map: ParamMap,
    loss: Loss,
    trials: TrialBatch,
    theta: dict,
    *,
    skeleton,
    prior_ratio: float = 0.5,
    scale: bool = True,
    max_params: int = 8000,
    fast_compile: bool = False,
) -> Uncertainty:
    """Gauss-Newton (sandwich) uncertainty at ``theta`` with excitation flags.

    Args:
        param_map: the parameter map of the fit.
        loss: the loss of the fit.
        trials: the data.
        theta: the optimum.
        skeleton: base skeleton of ``param_map``.
        prior_ratio: flag a quantity whose posterior SD exceeds this fraction of its prior SD.
        scale: scale data blocks by residual variance and correlation time (else ``H^-1``).
        max_params: refuse dense covariance beyond this many parameters.
        fast_compile: compile the Jacobian with fast-compile XLA options.

    Returns:
        :class:`Uncertainty`.
    """
    from .fit import Problem, make_flat

    flat = make_flat(theta, trials.ntrial)
    P = flat.n_g + trials.ntrial * flat.n_t
    if P > max_params:
        raise ValueError(
            f"dense uncertainty needs {P} parameters <= `max_params`={max_params}; pass "
            "uncertainty=False to fit, or raise max_params"
        )
    problem = Problem(param_map, loss, skeleton, trials, flat)
    g, t = flat.split(theta)
    from .fit import jacobians

    rt, rg, Jtg, Jtt, Jg = jacobians(problem, g, t, fast_compile=fast_compile)
    rt, rg = np.asarray(rt), np.asarray(rg)
    Jtg, Jtt, Jg = np.asarray(Jtg), np.asarray(Jtt), np.asarray(Jg)
    B, m_t = rt.shape
    c_row = np.ones(m_t)
    term_scale = {}
    valid = np.asarray(trials.valid)
    for name, (a, shape) in loss.trial_row_layout(param_map, skeleton, theta, trials).items():
        n = int(np.prod(shape))
        blk = rt[:, a : a + n]
        if n and name in _TIME_TERMS:
            T, k = shape
            rb = blk.reshape(B, T, k)
            # only the entries that carry a residual count: a term gives exactly zero where
            # it leaves a frame out (root residuals near contact changes, markers not seen,
            # the angular momentum outside flight), and counting those would shrink the
            # variance by the fraction left out
            act = (rb != 0) & (valid[..., None] > 0)
            nrow = float(act.sum())
            var = float(np.sum(rb * rb) / max(nrow, 1.0))
            tau, rho = _ar1_tau(rb, valid)
            c = var * tau if scale else 1.0
            term_scale[name] = {
                "variance": var,
                "tau": tau,
                "rho": rho,
                "n": int(nrow),
                "acf": _acf(rb, valid).tolist(),
                "col_variance": (
                    np.sum(rb * rb, axis=(0, 1)) / np.maximum(act.sum(axis=(0, 1)), 1)
                ).tolist(),
            }
            c_row[a : a + n] = c
    # dense assembly of H and of the scaled "meat"
    n_g, n_t = flat.n_g, flat.n_t
    H = np.zeros((P, P))
    Mt = np.zeros((P, P))

    def put(Mat, Jtg_, Jtt_, Jg_, w):
        Hgg2 = np.einsum("bmi,bmj->ij", Jtg_ * w[None, :, None], Jtg_) + Jg_.T @ Jg_
        Hgt2 = np.einsum("bmi,bmj->bij", Jtg_ * w[None, :, None], Jtt_)
        Htt2 = np.einsum("bmi,bmj->bij", Jtt_ * w[None, :, None], Jtt_)
        Mat[:n_g, :n_g] = Hgg2
        for k in range(B):
            s = n_g + k * n_t
            Mat[:n_g, s : s + n_t] = Hgt2[k]
            Mat[s : s + n_t, :n_g] = Hgt2[k].T
            Mat[s : s + n_t, s : s + n_t] = Htt2[k]

    put(H, Jtg, Jtt, Jg, np.ones(m_t))
    put(Mt, Jtg, Jtt, Jg, c_row)
    # Jacobi scaling first: parameters of very different curvature (initial CoM states and
    # spline coefficients against prior-dominated masses) stay resolvable in the eigenbasis
    dsc = np.sqrt(np.maximum(np.diag(H), 1e-300))
    Hs = H / np.outer(dsc, dsc)
    ev, V = np.linalg.eigh(Hs)
    cut = max(ev.max(), 1e-300) * 1e-12
    good = ev > cut
    Hinv = ((V[:, good] / ev[good]) @ V[:, good].T) / np.outer(dsc, dsc)
    cov = Hinv @ Mt @ Hinv
    null = V[:, ~good] / dsc[:, None]
    # physical quantities by the delta method (they depend on the shared parameters only)
    phys = lambda gv: jnp.concatenate(  # noqa: E731
        [
            v.reshape(-1)
            for v in param_map.physical(
                {"body": flat.unravel_g(gv), "trial": {}}, skeleton
            ).values()
        ]
        or [jnp.zeros((0,), gv.dtype)]
    )
    value = np.asarray(phys(g))
    G = np.asarray(jax.jacfwd(phys)(g)) if value.size else np.zeros((0, n_g))
    Gfull = np.zeros((value.size, P))
    Gfull[:, :n_g] = G
    cov_p = Gfull @ cov @ Gfull.T
    se = np.sqrt(np.clip(np.diag(cov_p), 0, None))
    if null.shape[1]:
        # a null direction (normalised in theta) that moves a quantity makes it unidentifiable
        nul = null / np.linalg.norm(null, axis=0, keepdims=True)
        leak = np.linalg.norm(Gfull @ nul, axis=1)
        scale_v = np.maximum(np.abs(value), 1e-3)
        se = np.where(leak > 1e-6 * scale_v, np.inf, se)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(np.isfinite(se) & (se > 0), se, np.nan)
        corr = cov_p / np.outer(d, d)
    names = [n for v in param_map.physical_names().values() for n in v]
    psd = np.concatenate(
        [np.asarray(v, float) for v in param_map.prior_sd().values()] or [np.zeros(0)]
    )
    use_prior = any(t.name == "prior" and t.weight > 0 for t in loss.terms)
    if not use_prior:
        psd = np.full_like(psd, np.inf)
    flags, flagged = [], []
    for i, n in enumerate(names):
        if not np.isfinite(se[i]):
            flags.append(f"{n}: not identifiable (zero curvature of the objective)")
            flagged.append(n)
        elif np.isfinite(psd[i]) and se[i] > prior_ratio * psd[i]:
            flags.append(
                f"{n}: not excited by the data (posterior SD {se[i]:.3g} is "
                f"{se[i] / psd[i]:.0%} of the prior SD {psd[i]:.3g})"
            )
            flagged.append(n)
    weig = None
    if value.size and np.all(np.isfinite(psd)) and np.all(np.isfinite(se)):
        Cw = cov_p / np.outer(psd, psd)
        weig, W = np.linalg.eigh(Cw)
        for j in np.nonzero(weig > prior_ratio**2)[0][::-1]:
            vec = W[:, j]
            top = np.argsort(-np.abs(vec))[:4]
            if np.abs(vec[top[0]]) > 0.9:  # a single quantity, already flagged above
                continue
            combo = " ".join(f"{vec[i]:+.2f}*{names[i]}" for i in top)
            flags.append(
                f"combination {combo}: posterior SD {np.sqrt(weig[j]):.0%} of prior (not excited)"
            )
    trial_cov = None
    ml_se = ml_total_se = None
    if n_t:
        trial_cov = np.stack(
            [
                cov[n_g + k * n_t : n_g + (k + 1) * n_t, n_g + k * n_t : n_g + (k + 1) * n_t]
                for k in range(B)
            ]
        )
        if "ml" in theta["trial"] and trials.estimate_ml:
            ml_se, ml_total_se = ml_force_se(theta["trial"], trials, trial_cov)
    return Uncertainty(
        names=names,
        value=value,
        se=se,
        corr=corr,
        prior_sd=psd,
        flags=flags,
        flagged=flagged,
        term_scale=term_scale,
        whitened_eig=weig,
        trial_cov=trial_cov,
        ml_se=ml_se,
        ml_total_se=ml_total_se,
        cov=cov_p,
        global_cov=cov[:n_g, :n_g],
    )


def ml_force_se(theta_trial: dict, trials: TrialBatch, trial_cov) -> tuple:
    """SE of the estimated ML force per contact (B, T, C) and of its total (B, T) [N].

    Args:
        theta_trial: the per-trial parameters (their layout locates the spline coefficients).
        trials: the data (basis and per-frame multipliers of the ML splines).
        trial_cov: covariance of each trial's flattened parameters (B, n_t, n_t).
    """
    t0 = jax.tree_util.tree_map(lambda x: x[0], theta_trial)
    # position of the ml coefficients in the per-trial vector
    probe = jax.tree_util.tree_map(jnp.zeros_like, t0)
    probe["ml"] = jnp.arange(probe["ml"].size, dtype=float).reshape(probe["ml"].shape) + 1
    pv = np.asarray(jax.flatten_util.ravel_pytree(probe)[0])
    C, K = t0["ml"].shape
    idx = np.zeros((C, K), int)
    for pos, val in enumerate(pv):
        if val > 0:
            idx.flat[int(val) - 1] = pos
    basis = np.asarray(trials.basis)
    cont = np.asarray(trials.ml_weight)
    B = trials.ntrial
    ml_se = np.zeros((B, trials.nframe, C))
    ml_total_se = np.zeros((B, trials.nframe))
    for k in range(B):
        # d force[t, c] / d coef[c, :] = cont[t, c] * basis[t, :]
        G = cont[k][:, :, None] * basis[k][:, None, :]  # (T, C, K)
        Ck = np.asarray(trial_cov[k])[np.ix_(idx.ravel(), idx.ravel())].reshape(C, K, C, K)
        var_c = np.einsum("tci,cicj,tcj->tc", G, Ck, G)
        ml_se[k] = np.sqrt(np.clip(var_c, 0, None))
        var_sum = np.einsum("tci,cidj,tdj->t", G, Ck, G)
        ml_total_se[k] = np.sqrt(np.clip(var_sum, 0, None))
    return ml_se, ml_total_se


def two_step_trial_cov(
    param_map: ParamMap,
    loss: Loss,
    trials: TrialBatch,
    theta: dict,
    global_cov,
    *,
    skeleton,
) -> np.ndarray:
    """Covariance that fixed shared parameters add to a re-estimate of the per-trial ones.

    A second step that re-estimates each trial's parameters ``t_b`` with the shared ones
    ``g`` held at a first step's estimate inherits that estimate's uncertainty: by the
    implicit function theorem at the optimum, ``d t_b / d g = -(J_t^T J_t)^-1 J_t^T J_g``,
    and ``D_b Cov(g) D_b^T`` adds to the second step's own covariance (the two-step
    correction of Murphy and Topel, 1985, without its cross term between the steps).

    Args:
        param_map: the parameter map with the shared parameters free.
        loss: the second step's loss (its residuals at the optimum).
        trials: the data.
        theta: the optimum (shared parameters from the first step).
        global_cov: covariance of the flattened shared parameters (n_g, n_g)
            (:attr:`Uncertainty.global_cov`).
        skeleton: base skeleton of ``param_map``.

    Returns:
        The added covariance per trial (B, n_t, n_t).
    """
    from .fit import Problem, jacobians, make_flat

    flat = make_flat(theta, trials.ntrial)
    cov_g = np.asarray(global_cov, float)
    if cov_g.shape != (flat.n_g, flat.n_g):
        raise ValueError(
            f"two_step_trial_cov: `global_cov` must be ({flat.n_g}, {flat.n_g}) for the "
            f"shared parameters of `theta`, got {cov_g.shape}"
        )
    problem = Problem(param_map, loss, skeleton, trials, flat)
    g, t = flat.split(theta)
    _, _, Jtg, Jtt, _ = jacobians(problem, g, t, fast_compile=True)
    Jtg, Jtt = np.asarray(Jtg, float), np.asarray(Jtt, float)
    out = np.zeros((trials.ntrial, flat.n_t, flat.n_t))
    for b in range(trials.ntrial):
        A = Jtt[b].T @ Jtt[b]
        D = -np.linalg.pinv(A, hermitian=True) @ (Jtt[b].T @ Jtg[b])
        out[b] = D @ cov_g @ D.T
    return out
