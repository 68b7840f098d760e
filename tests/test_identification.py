"""Tests of jaxbio.identification: losses, parameter maps, fit, uncertainty, synthetic data."""

import jax

jax.config.update("jax_enable_x64", True)

import os  # noqa: E402

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
import pytest  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import jaxbio  # noqa: E402
from jaxbio.identification import ik  # noqa: E402
from jaxbio.identification import losses as L  # noqa: E402
from jaxbio.identification import params as PM  # noqa: E402
from jaxbio.identification import synthetic as S  # noqa: E402
from jaxbio.identification.fit import LevenbergMarquardt, fit  # noqa: E402
from jaxbio.identification.fit import jit as fjit  # noqa: E402
from jaxbio.identification.whole_body import (  # noqa: E402
    whole_body,
    whole_body_prior_sd,
    whole_body_se,
)

# a small 3D biped: free pelvis, trunk (2 hinges), legs (hip 2, knee 1, ankle 1)
MINI = """
<mujoco model="mini">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="pelvis" pos="0 0 0.9">
      <freejoint name="root"/>
      <inertial pos="0 0 0.05" mass="10" diaginertia="0.08 0.06 0.07"/>
      <body name="trunk" pos="0 0 0.12">
        <joint name="lumbar_flex" axis="0 1 0"/>
        <joint name="lumbar_bend" axis="1 0 0"/>
        <inertial pos="0.01 0 0.25" mass="30" diaginertia="1.2 1.0 0.4"/>
      </body>
      <body name="r_thigh" pos="0 -0.09 0">
        <joint name="r_hip_flex" axis="0 1 0"/>
        <joint name="r_hip_add" axis="1 0 0"/>
        <inertial pos="0 0 -0.18" mass="9" diaginertia="0.16 0.16 0.04"/>
        <body name="r_shank" pos="0 0 -0.42">
          <joint name="r_knee_flex" axis="0 1 0"/>
          <inertial pos="0 0 -0.19" mass="3.5" diaginertia="0.05 0.05 0.006"/>
          <body name="r_foot" pos="0 0 -0.42">
            <joint name="r_ankle_flex" axis="0 1 0"/>
            <inertial pos="0.05 0 -0.03" mass="1.2" diaginertia="0.001 0.005 0.005"/>
          </body>
        </body>
      </body>
      <body name="l_thigh" pos="0 0.09 0">
        <joint name="l_hip_flex" axis="0 1 0"/>
        <joint name="l_hip_add" axis="1 0 0"/>
        <inertial pos="0 0 -0.18" mass="9" diaginertia="0.16 0.16 0.04"/>
        <body name="l_shank" pos="0 0 -0.42">
          <joint name="l_knee_flex" axis="0 1 0"/>
          <inertial pos="0 0 -0.19" mass="3.5" diaginertia="0.05 0.05 0.006"/>
          <body name="l_foot" pos="0 0 -0.42">
            <joint name="l_ankle_flex" axis="0 1 0"/>
            <inertial pos="0.05 0 -0.03" mass="1.2" diaginertia="0.001 0.005 0.005"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def mini():
    return S.auto_markers(jaxbio.load_mjcf(MINI))


def _random_state(skel, rng, T):
    """Smooth random trajectories (q, qd, qdd exact) of T frames at 100 Hz."""
    t = np.arange(T) * 0.01
    nj = skel.nq - 7
    A = 0.3 * rng.standard_normal((3, nj))
    f = rng.uniform(0.3, 1.2, (3, nj))
    ph = rng.uniform(0, 2 * np.pi, (3, nj))
    arg = 2 * np.pi * f[None] * t[:, None, None] + ph[None]
    qj = (A * np.sin(arg)).sum(1)
    qdj = (A * 2 * np.pi * f * np.cos(arg)).sum(1)
    qddj = (-A * (2 * np.pi * f) ** 2 * np.sin(arg)).sum(1)
    # root: translation and rotation about a fixed axis with known derivatives
    p = np.stack([0.1 * np.sin(2 * t), 0.05 * np.sin(3 * t), 0.9 + 0.05 * np.sin(4 * t)], 1)
    v = np.stack([0.2 * np.cos(2 * t), 0.15 * np.cos(3 * t), 0.2 * np.cos(4 * t)], 1)
    a = np.stack([-0.4 * np.sin(2 * t), -0.45 * np.sin(3 * t), -0.8 * np.sin(4 * t)], 1)
    ax = np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])
    ang = 0.6 * np.sin(1.5 * t)
    w = 0.9 * np.cos(1.5 * t)
    wd = -1.35 * np.sin(1.5 * t)
    quat = np.concatenate([np.cos(ang / 2)[:, None], np.sin(ang / 2)[:, None] * ax], 1)
    q = np.concatenate([p, quat, qj], 1)
    # body-frame angular velocity equals world for rotation about a fixed axis through R(ax)
    qd = np.concatenate([v, w[:, None] * ax, qdj], 1)
    qdd = np.concatenate([a, wd[:, None] * ax, qddj], 1)
    return t, q, qd, qdd


_markers = fjit(
    lambda sk, q: jax.vmap(lambda qq: jaxbio.marker_positions(sk, qq))(q), fast_compile=True
)


def _consistent_trial(skel, rng, T=120):
    """A smooth random trial whose two contact loads make the root residual of ``skel`` zero."""
    t, q, qd, qdd = _random_state(skel, rng, T)
    tr = {"time": t, "q": q, "qd": qd, "qdd": qdd, "contact": np.ones((T, 2))}
    tr["markers"] = np.asarray(_markers(skel, jnp.asarray(q)))
    return _consistent_trial_from(skel, tr)


def _required_wrench_impl(skel, q, qd, qdd):
    mo = jax.vmap(lambda a, b, c: L.body_motion(skel, a, b, c))(q, qd, qdd)
    z = jnp.zeros((1, 3), q.dtype)
    return jax.vmap(lambda m: L.momentum_residual(skel, m, z, z, z))(mo), mo.p[:, 0]


_required_wrench = fjit(_required_wrench_impl, fast_compile=True)


def _consistent_trial_from(skel, tr):
    """Loads of ``tr`` replaced by two contacts that balance the motion exactly: 60 % / 40 % of
    the required force at two points, the rest of the moment as free moments."""
    W, p0 = _required_wrench(skel, tr["q"], tr["qd"], tr["qdd"])
    W, p0 = np.asarray(W), np.asarray(p0)
    F = W[:, :3]
    cop = np.stack([p0 + [0.1, -0.1, -0.9], p0 + [-0.05, 0.12, -0.9]], 1)
    f = np.stack([0.6 * F, 0.4 * F], 1)
    mom = W[:, 3:] - (np.cross(cop[:, 0] - p0, f[:, 0]) + np.cross(cop[:, 1] - p0, f[:, 1]))
    out = dict(tr)
    out.update(force=f, cop=cop, moment=np.stack([0.5 * mom, 0.5 * mom], 1))
    return out


# ---- physics of the loss terms ------------------------------------------------------------
def test_momentum_residual_equals_root_generalised_forces(mini):
    rng = np.random.default_rng(0)
    t, q, qd, qdd = _random_state(mini, rng, 3)
    F = rng.standard_normal((2, 3)) * 100
    P = rng.standard_normal((2, 3))
    M = rng.standard_normal((2, 3))
    loads = jaxbio.ExternalLoads((4, 7), F, P, M)

    def both(q, qd, qdd):
        tau = jaxbio.inverse_dynamics(mini, q, qd, qdd, loads).tau
        mo = L.body_motion(mini, q, qd, qdd)
        r = L.momentum_residual(mini, mo, jnp.asarray(F), jnp.asarray(P), jnp.asarray(M))
        return tau, r, mo.R[0]

    f = fjit(jax.vmap(both), fast_compile=True)
    taus, rs, R0s = f(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd))
    for k in range(3):
        tau, r, R0 = taus[k], rs[k], np.asarray(R0s[k])
        np.testing.assert_allclose(r[:3], tau[:3], atol=1e-10)
        np.testing.assert_allclose(R0.T @ np.asarray(r[3:]), tau[3:6], atol=1e-10)


@pytest.mark.parametrize("integrator,deg", [("numerov", 4), ("trapezoid", 3)])
def test_integrators_exact_for_polynomials(integrator, deg):
    # Numerov with its start is exact for positions of degree <= 4; the trapezoidal scheme
    # (exact for piecewise-linear acceleration) for degree <= 3
    h = 0.01
    t = np.arange(50) * h
    c = np.array([0.3, -1.2, 2.0, 0.7, -0.9])[: deg + 1]
    x = sum(c[k] * t**k for k in range(deg + 1))
    v0 = c[1]
    a = sum(k * (k - 1) * c[k] * t ** (k - 2) for k in range(2, deg + 1))
    acc = jnp.asarray(np.stack([a, 2 * a, -a], 1))
    X = np.stack([x, 2 * x, -x], 1)
    out = L.integrate_com(
        acc, jnp.asarray([c[0], 2 * c[0], -c[0]]), jnp.asarray([v0, 2 * v0, -v0]), h, integrator
    )
    np.testing.assert_allclose(out, X, atol=1e-12)


def test_numerov_fourth_order():
    errs = []
    for h in (0.02, 0.01):
        t = np.arange(int(1.0 / h) + 1) * h
        x = np.sin(3 * t)
        acc = jnp.asarray(-9 * np.sin(3 * t))[:, None]
        out = L.integrate_com(acc, jnp.zeros(1), jnp.asarray([3.0]), h)
        errs.append(np.abs(np.asarray(out)[:, 0] - x).max())
    assert errs[0] / errs[1] > 12  # ~16 for fourth order


@pytest.mark.parametrize("T", [50, 4])
def test_cumulative_integral_exact_for_cubics(T):
    # fourth order inside, the quadratic rule at the ends: exact for cubics throughout, also
    # when the valid frames end before the padding
    h = 0.02
    t = np.arange(T) * h
    y = np.stack([2.0 - t + 3 * t**2, t**3 - 0.5 * t**2], 1)
    ex = np.stack([2 * t - t**2 / 2 + t**3, t**4 / 4 - t**3 / 6], 1)
    np.testing.assert_allclose(L.cumulative_integral(jnp.asarray(y), h), ex, atol=1e-13)
    if T > 10:
        v = (np.arange(T) < T - 7).astype(float)
        pad = y.copy()
        pad[T - 7 :] = 1e3  # garbage in the padded frames
        out = L.cumulative_integral(jnp.asarray(pad), h, jnp.asarray(v))
        np.testing.assert_allclose(np.asarray(out)[: T - 7], ex[: T - 7], atol=1e-13)


def test_angular_momentum_is_the_integral_of_the_loads_moments(mini):
    # consistent loads: L about the CoM from the velocities equals L(0) plus the integrated
    # moments of the loads about the moving CoM (up to the rule's h^4 error)
    rng = np.random.default_rng(12)
    tr = _consistent_trial(mini, rng, T=120)
    batch = L.make_batch([tr], mini, contact_bodies=("r_foot", "l_foot"))
    bk = jax.tree_util.tree_map(lambda x: x[0], batch)
    tp = PM.param_map(mini, ntrial=1).trial_params(
        PM.param_map(mini, ntrial=1).init(mini, jnp.zeros((1, 3)), jnp.zeros((1, 3)))
    )
    tp = jax.tree_util.tree_map(lambda x: x[0], tp)
    ctx = L.TrialContext(mini, tp, bk, bk.motion, {})
    term = L.AngularMomentum(1.0, 1.0)
    r = np.asarray(term.residuals(ctx))
    _, Lk = jax.vmap(lambda mo: L.centroidal_momentum(mini, mo))(bk.motion)
    scale = np.abs(np.asarray(Lk)).max()
    assert scale > 1.0  # the motion has angular momentum
    assert np.abs(r).max() < 1e-5 * scale
    # cut into windows, each with its own initial momentum: still consistent, and with loads
    # that are not, each window's residuals have zero mean (its own least-squares L(0))
    r_w = np.asarray(L.AngularMomentum(1.0, 1.0, window=0.3).residuals(ctx))
    assert np.abs(r_w).max() < 1e-5 * scale
    bad = eqx.tree_at(lambda b: b.moment, bk, bk.moment + 5.0)
    ctx_b = L.TrialContext(mini, tp, bad, bk.motion, {})
    r_b = np.asarray(L.AngularMomentum(1.0, 1.0, window=0.3).residuals(ctx_b))
    for a in range(0, 120, 30):  # 0.3 s windows of 100 Hz frames
        np.testing.assert_allclose(r_b[a : a + 30].mean(0), 0.0, atol=1e-9)
        assert np.abs(r_b[a : a + 30]).max() > 0.5
    whole = np.asarray(L.AngularMomentum(1.0, 1.0).residuals(ctx_b))
    np.testing.assert_allclose(whole.mean(0), 0.0, atol=1e-9)
    assert np.abs(whole - r_b).max() > 0.5  # the windows' own L(0) differ from one L(0)
    # and the momentum is I_c w for a rigid rotation: the centroidal inertia at the pose
    q = jnp.asarray(tr["q"][10])
    qd = np.zeros(mini.nv)
    qd[3:6] = [0.4, -1.1, 0.7]
    mo = L.body_motion(mini, q, jnp.asarray(qd), jnp.zeros(mini.nv))
    _, Lr = L.centroidal_momentum(mini, mo)
    _, Ic = jaxbio.centroidal_inertia(mini, q)
    R0 = np.asarray(mo.R[0])
    np.testing.assert_allclose(Lr, np.asarray(Ic) @ (R0 @ qd[3:6]), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("margin", [0.0, 0.035])
def test_angular_momentum_in_flight_is_its_deviation_from_each_phase_mean(mini, margin):
    # flight-only reading: every flight phase conserves L, so each of its frames gives L less
    # the phase's mean; frames in contact, or within `margin` of one, give nothing
    rng = np.random.default_rng(13)
    tr = _consistent_trial(mini, rng, T=70)
    c = np.ones((70, 2))
    c[10:25] = 0.0  # a flight phase
    c[40:60] = 0.0  # and another one
    c[48, 0] = 1.0  # one foot touches briefly: two phases of the second
    tr["contact"] = c
    batch = L.make_batch([tr], mini, contact_bodies=("r_foot", "l_foot"))
    bk = jax.tree_util.tree_map(lambda x: x[0], batch)
    ctx = L.TrialContext(mini, None, bk, bk.motion, {})
    r = np.asarray(L.AngularMomentum(1.0, 0.5, flight_only=True, margin=margin).residuals(ctx))
    Lk = np.asarray(jax.vmap(lambda mo: L.centroidal_momentum(mini, mo)[1])(bk.motion))
    k = 0 if margin == 0 else 3  # 100 Hz frames: 4 or more from contact remain
    want = np.zeros_like(Lk)
    for a, b in ((10, 25), (40, 48), (49, 60)):
        a, b = a + k, b - k
        want[a:b] = (Lk[a:b] - Lk[a:b].mean(0)) / 0.5
    np.testing.assert_allclose(r, want, atol=1e-12)
    assert np.abs(want).max() > 0.1


def _ar2_acf(a1, a2, n):
    acf = [1.0, a1 / (1 - a2)]
    while len(acf) < n:
        acf.append(a1 * acf[-1] + a2 * acf[-2])
    return np.array(acf)


def test_ar_prewhitening_is_the_cholesky_whitening_of_the_process():
    # the AR(p) whitener applied to every unit vector gives M with M C M^T = I for the
    # Toeplitz covariance C of a stationary AR(2) process (startup frames included)
    a1, a2, T = 1.2, -0.5, 30
    acf = _ar2_acf(a1, a2, T)
    C = acf[np.abs(np.subtract.outer(np.arange(T), np.arange(T)))]
    W = L.ar_whitening(np.stack([acf[:6], acf[:6]]), 3)
    # predictor coefficients of order 3 are those of the process (the third is zero)
    np.testing.assert_allclose(-W[0, 3, 1:] / W[0, 3, 0], [a1, a2, 0.0], atol=1e-12)
    valid = jnp.ones(T)
    M = np.stack(
        [
            np.asarray(L.prewhiten(jnp.asarray(np.stack([e, -e], 1)), W, valid))[:, 0]
            for e in np.eye(T)
        ],
        1,
    )
    np.testing.assert_allclose(M @ C @ M.T, np.eye(T), atol=1e-12)
    # AR(1) rows reproduce the scalar Cochrane-Orcutt path
    r = jnp.asarray(np.random.default_rng(0).standard_normal((T, 3)))
    W1 = L.ar_whitening(np.array([[1.0, 0.7]] * 3), 1)
    np.testing.assert_allclose(L.prewhiten(r, W1, valid), L.prewhiten(r, 0.7, valid), atol=1e-14)
    # a simulated AR(2) series: the whitener from its sample autocorrelation leaves white
    # innovations of the series' variance
    from jaxbio.identification.uncertainty import _acf

    rng = np.random.default_rng(1)
    x = np.zeros(20000)
    for t in range(2, len(x)):
        x[t] = a1 * x[t - 1] + a2 * x[t - 2] + rng.standard_normal()
    rb = x[None, :, None]
    ac = _acf(rb, np.ones((1, len(x))), max_lag=8)
    e = np.asarray(L.prewhiten(jnp.asarray(x[:, None]), L.ar_whitening(ac, 4), jnp.ones(len(x))))
    rho_e = np.sum(e[1:, 0] * e[:-1, 0]) / np.sum(e[:, 0] ** 2)
    assert abs(rho_e) < 0.03 and abs(np.var(e) / np.var(x) - 1) < 0.05
    with pytest.raises(ValueError, match="order"):
        L.ar_whitening(acf[:3], 3)
    with pytest.raises(ValueError, match="columns"):
        L.prewhiten(r, W, valid)


def test_prewhitening_starts_each_run_of_kept_frames_afresh():
    # frames a term leaves out (valid 0) are missing data: each run of kept frames after a
    # gap is whitened as a series of its own, from the order-0 row on
    a1, a2 = 1.2, -0.5
    W = L.ar_whitening(np.stack([_ar2_acf(a1, a2, 6)] * 2), 3)
    rng = np.random.default_rng(3)
    T = 40
    r = rng.standard_normal((T, 2))
    valid = np.ones(T)
    valid[12:18] = 0.0  # a gap
    valid[35:] = 0.0  # padding
    rm = jnp.asarray(r * valid[:, None])
    for rho in (W, 0.7):
        e = np.asarray(L.prewhiten(rm, rho, jnp.asarray(valid)))
        for a, b in ((0, 12), (18, 35)):
            alone = L.prewhiten(jnp.asarray(r[a:b]), rho, jnp.ones(b - a))
            np.testing.assert_allclose(e[a:b], alone, atol=1e-13)
        assert np.all(e[valid == 0] == 0)
        # the first kept frame after the gap is the residual itself (order 0)
        np.testing.assert_allclose(e[18], r[18], atol=1e-14)


def test_autocorrelations_of_a_term_with_gaps_pool_its_runs():
    # frames a term leaves out are zeros: the estimate takes no lag product across a gap, so
    # it is the runs' own biased estimates pooled by their sums of squares, and it stays
    # positive semi-definite (the AR whitener built from it is stable)
    from jaxbio.identification.uncertainty import _acf, _ar1_tau

    rng = np.random.default_rng(5)
    T = 400
    x = rng.standard_normal((2, T, 2))
    for t in range(1, T):
        x[:, t] += 0.8 * x[:, t - 1]
    keep = np.ones((2, T), bool)
    keep[0, 50:58] = keep[0, 200:207] = keep[1, 90:120] = False
    valid = np.ones((2, T))
    valid[1, 350:] = 0.0  # padding of the shorter trial
    xm = x * keep[..., None]
    ac = _acf(xm, valid, max_lag=6)
    runs = []
    for b in range(2):
        edges = np.flatnonzero(np.diff(np.r_[0, keep[b] & (valid[b] > 0), 0]))
        runs += [x[b, i:j] for i, j in zip(edges[::2], edges[1::2], strict=True)]
    for c in range(2):
        num = [sum(np.sum(u[j:, c] * u[: len(u) - j, c]) for u in runs) for j in range(7)]
        np.testing.assert_allclose(ac[c], np.array(num) / num[0], rtol=1e-12)
        C = ac[c][np.abs(np.subtract.outer(np.arange(7), np.arange(7)))]
        assert np.linalg.eigvalsh(C).min() > 0
    num1 = sum(np.sum(u[1:] * u[:-1]) for u in runs)
    _, rho = _ar1_tau(xm, valid)
    np.testing.assert_allclose(rho, num1 / sum(np.sum(u * u) for u in runs), rtol=1e-12)


# ---- parameter map ------------------------------------------------------------------------
@pytest.mark.parametrize("com_param", ["moment", "offset"])
def test_param_map_identity_total_mass_and_truth_roundtrip(mini, com_param):
    rng = np.random.default_rng(1)
    pm = PM.param_map(mini, joint_centres=True, ntrial=2, ncontact=2, nbasis=5, com_param=com_param)
    th = pm.init(mini)
    sk = pm.to_skeleton(th, mini)
    for k in ("mass", "com", "inertia", "body_pos", "marker_pos"):
        np.testing.assert_allclose(getattr(sk, k), getattr(mini, k), atol=1e-14)
    truth = S.perturb(mini, rng)
    # theta that represents the truth: log-mass ratios, CoM offsets, joint offsets (cm)
    th2 = dict(th)
    th2["body"] = dict(th["body"])
    th2["body"]["mass"] = jnp.log(truth.mass / np.asarray(mini.mass))
    m0, c0 = np.asarray(mini.mass)[:, None], np.asarray(mini.com)
    if com_param == "moment":  # first moment in units of the base mass: m c / m0 - c0
        d = truth.mass[:, None] * truth.com_ref / m0 - c0
    else:
        d = truth.com_ref - c0
    th2["body"]["com"] = jnp.asarray(d / 0.01)
    th2["body"]["joint"] = jnp.asarray(truth.joint[list(pm.joint_bodies)] / 0.01)
    sk2 = pm.to_skeleton(th2, mini)
    for k in ("mass", "com", "inertia", "body_pos", "marker_pos"):
        np.testing.assert_allclose(getattr(sk2, k), getattr(truth.skeleton, k), atol=1e-12)
    np.testing.assert_allclose(sk2.mass.sum(), mini.mass.sum(), rtol=1e-14)
    # the joint-centre move leaves the reference pose unchanged (markers and CoMs in world)
    q0 = mini.neutral_q()[None]
    np.testing.assert_allclose(_markers(sk2, q0), _markers(mini, q0), atol=1e-12)


def test_cholesky_inertia_is_physical(mini):
    pm = PM.param_map(mini, masses=False, inertia="cholesky")
    th = pm.init(mini)
    np.testing.assert_allclose(pm.to_skeleton(th, mini).inertia, mini.inertia, atol=1e-12)
    rng = np.random.default_rng(2)
    th["body"]["inertia"] = th["body"]["inertia"] + rng.standard_normal(th["body"]["inertia"].shape)
    pm.to_skeleton(th, mini).validate()  # positive-definite, triangle inequality


def test_hinge_axis_parameters_tilt_the_axis(mini):
    pm = PM.param_map(mini, masses=False, com=False, joint_axes=True)
    names = [mini.joints[j].name for j in pm.axis_joints]
    # the hinges that are their body's only joint; the two-hinge hips and trunk are not freed
    assert names == ["r_knee_flex", "r_ankle_flex", "l_knee_flex", "l_ankle_flex"]
    th = pm.init(mini)
    sk = pm.to_skeleton(th, mini)
    for j in pm.axis_joints:
        np.testing.assert_allclose(sk.joints[j].axis, mini.joints[j].axis, atol=1e-15)
    rng = np.random.default_rng(11)
    t = rng.uniform(-8, 8, th["body"]["axis"].shape)  # centiradians
    th["body"]["axis"] = jnp.asarray(t)
    sk = pm.to_skeleton(th, mini)
    for k, j in enumerate(pm.axis_joints):
        a, a0 = np.asarray(sk.joints[j].axis), np.asarray(mini.joints[j].axis)
        assert abs(np.linalg.norm(a) - 1) < 1e-14
        ang = np.arccos(np.clip(a @ a0, -1, 1))
        np.testing.assert_allclose(ang, np.arctan(np.linalg.norm(t[k] * 0.01)), rtol=1e-9)
    np.testing.assert_allclose(pm.prior_residuals(th, mini), (t * 0.01 / 0.1).ravel(), rtol=1e-12)
    assert pm.physical_names()["axis"][:2] == ["axis[r_knee_flex].u", "axis[r_knee_flex].v"]
    with pytest.raises(ValueError, match="'r_thigh' is not jointed by a single hinge"):
        PM.param_map(mini, joint_axes=["r_thigh"])


def test_hinge_axes_are_recovered_from_markers(mini):
    # truth: the right knee axis tilted by 6 deg, the left ankle's by 4 deg; noise-free
    # markers of a trial with large knee and ankle motion; the fit starts from the table axes
    pm = PM.param_map(
        mini, masses=False, com=False, joint_axes=["r_shank", "l_foot"], ntrial=1, trial_state=False
    )
    th_true = pm.init(mini)
    tilt = np.array([[np.tan(np.radians(6.0)), 0.0], [0.3, -0.6]])
    tilt[1] *= np.tan(np.radians(4.0)) / np.linalg.norm(tilt[1])
    th_true["body"]["axis"] = jnp.asarray(tilt / 0.01)
    truth = pm.to_skeleton(th_true, mini)
    rng = np.random.default_rng(12)
    t, q, _, _ = _random_state(mini, rng, 60)
    q = q.copy()
    q[:, mini.q_slices[mini.joint_index("r_knee_flex")][0]] = -0.8 + 0.7 * np.sin(2 * np.pi * t)
    q[:, mini.q_slices[mini.joint_index("l_ankle_flex")][0]] = 0.4 * np.sin(2 * np.pi * 1.3 * t)
    markers = np.asarray(_markers(truth, jnp.asarray(q)))
    batch = L.make_batch(
        [{"time": t, "q": q, "markers": markers}],
        mini,
        contact_bodies=(),
        use_markers=True,
        cache_motion=False,
    )
    loss = L.Loss((L.MarkerError(1.0, 1e-3, iterations=4), L.Prior(1e-8)))
    sol = fit(pm, loss, batch, skeleton=mini, max_steps=30, tol=1e-14, throw=False)
    assert sol.status == "converged", sol.message
    est = pm.to_skeleton(sol.theta, mini)
    for j in pm.axis_joints:
        a, a_true = np.asarray(est.joints[j].axis), np.asarray(truth.joints[j].axis)
        assert np.degrees(np.arccos(min(1.0, a @ a_true))) < 1e-3


# ---- gradients of every loss term vs finite differences -----------------------------------
@pytest.fixture(scope="module")
def grad_problem(mini):
    rng = np.random.default_rng(3)
    trials = [_consistent_trial(mini, rng, T=12) for _ in range(2)]
    for tr in trials:
        tr["markers"] = tr["markers"] + 1e-3 * rng.standard_normal(tr["markers"].shape)
    batch = L.make_batch(
        trials,
        mini,
        contact_bodies=("r_foot", "l_foot"),
        knot_spacing=0.1,
        estimate_ml=True,
        use_markers=True,
    )
    pm = PM.param_map(
        mini,
        joint_centres=["r_shank", "l_thigh"],
        joint_axes=["r_shank"],
        ntrial=2,
        ncontact=2,
        nbasis=batch.nbasis,
    )
    th = pm.init(mini, jnp.zeros((2, 3)), jnp.zeros((2, 3)))
    vec, unravel = ravel_pytree(th)
    vec = vec + 0.05 * jnp.asarray(rng.standard_normal(vec.shape))
    return pm, batch, vec, unravel


@pytest.mark.parametrize(
    "term",
    [
        L.CoMTrajectory(1.0, 1e-2),
        L.CoMTrajectory(1.0, 1e-2, rho=L.ar_whitening(np.tile(_ar2_acf(1.2, -0.5, 4), (3, 1)), 3)),
        L.RootResidual(1.0, 10.0, 2.0),
        L.RootResidual(1.0, 10.0, 2.0, rho=L.ar_whitening(np.tile([1.0, 0.6, 0.3], (6, 1)), 2)),
        L.AngularMomentum(1.0, 0.2),
        L.AngularMomentum(1.0, 0.2, rho=L.ar_whitening(np.tile([1.0, 0.6, 0.3], (3, 1)), 2)),
        L.AngularMomentum(1.0, 0.2, window=0.05),
        L.MarkerError(1.0, 1e-3, iterations=6),
        L.Smoothness(1.0, 5.0),
        L.Prior(1.0),
    ],
    ids=lambda t: t.name,
)
def test_loss_term_gradients(mini, grad_problem, term):
    pm, batch, vec, unravel = grad_problem
    loss = L.Loss((term,))

    def f(v):
        return loss.value(pm, mini, unravel(v), batch)

    # reverse mode (first-order optimisers) and forward mode (the Jacobians of the LM solver)
    # against central differences along random directions
    fj = fjit(f, fast_compile=True)
    g = fjit(jax.grad(f), fast_compile=True)(vec)
    jvp = fjit(lambda v, d: jax.jvp(f, (v,), (d,))[1], fast_compile=True)
    rng = np.random.default_rng(4)
    for _ in range(2):
        d = jnp.asarray(rng.standard_normal(vec.shape))
        eps = 1e-5
        fd = (fj(vec + eps * d) - fj(vec - eps * d)) / (2 * eps)
        np.testing.assert_allclose(g @ d, fd, rtol=2e-6, atol=1e-8)
        np.testing.assert_allclose(jvp(vec, d), fd, rtol=2e-6, atol=1e-8)


def test_rescaled_terms_scale_their_sds_and_keep_the_rest():
    rho = L.ar_whitening(np.tile([1.0, 0.6, 0.3], (6, 1)), 2)
    r = L.RootResidual(2.0, 10.0, 3.0, components=(0, 2, 4)).rescaled(1.5, rho)
    assert (r.weight, r.sigma_force, r.sigma_moment, r.components) == (2.0, 15.0, 4.5, (0, 2, 4))
    assert r.rho is rho
    c = L.CoMTrajectory(1.0, (1e-3, 2e-3, 4e-3), axes=(0, 1), integrator="trapezoid")
    c2 = c.rescaled(2.0)
    np.testing.assert_allclose(c2.sigma, (2e-3, 4e-3, 8e-3))
    assert (c2.axes, c2.integrator, c2.rho) == ((0, 1), "trapezoid", 0.0)
    a = L.AngularMomentum(1.0, 0.5, flight_only=True, margin=0.1, window=0.3).rescaled(3.0)
    assert (a.sigma, a.flight_only, a.margin, a.window) == (1.5, True, 0.1, 0.3)
    assert L.Smoothness(1.0, 20.0).rescaled(5.0).sigma == 20.0  # not a data term


def test_row_layout_is_the_stacking_order_of_the_terms(mini, grad_problem):
    # the terms' rows lie in the order of the loss's terms (not the sorted names)
    pm, batch, vec, unravel = grad_problem
    terms = (L.RootResidual(1.0, 10.0, 2.0), L.AngularMomentum(1.0, 0.2), L.CoMTrajectory())
    loss = L.Loss(terms)
    th = unravel(vec)
    lay = loss.trial_row_layout(pm, mini, th, batch)
    assert list(lay) == [t.name for t in terms]
    rt, _ = loss.residual_blocks(pm, mini, th, batch)
    for t in terms:
        a, shape = lay[t.name]
        alone = L.Loss((t,)).residual_blocks(pm, mini, th, batch)[0]
        np.testing.assert_array_equal(np.asarray(rt)[:, a : a + int(np.prod(shape))], alone)


@pytest.mark.parametrize("locked", [(), (8, 11)], ids=["free", "locked"])
def test_ik_refine_projected_jacobian(mini, locked):
    # at a zero-residual optimum, the implicit derivative of the refined pose is exact; locked
    # coordinates stay at the start (and so have no derivative)
    rng = np.random.default_rng(5)
    _, q, _, _ = _random_state(mini, rng, 1)
    m = jaxbio.marker_positions(mini, q[0])
    w = jnp.ones(m.shape[0])
    q_start = jnp.asarray(q[0])
    if locked:
        # start away from the optimum in the free coordinates only
        free = np.ones(mini.nq, bool)
        free[:7] = False
        free[[v + 1 for v in locked]] = False  # hinges: q index = v index + 1 past the root
        q_start = jnp.where(jnp.asarray(free), q_start + 0.05, q_start)

    def pose(bp):
        sk = eqx.tree_at(lambda s: s.body_pos, mini, bp)
        return ik.refine(sk, m, w, q_start, 12, 1e-6, locked)

    if locked:
        q_hat = fjit(pose, fast_compile=True)(jnp.asarray(mini.body_pos))
        np.testing.assert_array_equal(
            np.asarray(q_hat)[[v + 1 for v in locked]], q[0][[v + 1 for v in locked]]
        )
        np.testing.assert_allclose(q_hat, q[0], atol=1e-7)

    bp = jnp.asarray(mini.body_pos)
    d = jnp.asarray(rng.standard_normal(bp.shape)) * 1e-2
    _, jv = fjit(lambda b, dd: jax.jvp(pose, (b,), (dd,)), fast_compile=True)(bp, d)
    eps = 1e-6
    pj = fjit(pose, fast_compile=True)
    fd = (pj(bp + eps * d) - pj(bp - eps * d)) / (2 * eps)
    np.testing.assert_allclose(jv, fd, atol=1e-6)


# ---- fitting ------------------------------------------------------------------------------
def _dyn_setup(mini, trials, truth_skel=None, ml_shape="contact", **pm_kw):
    # the ML force of these trials is a smooth function of time under permanent contact,
    # which the plain spline ("contact" shape) represents to the recovery tolerance
    batch = L.make_batch(
        trials,
        mini,
        contact_bodies=("r_foot", "l_foot"),
        knot_spacing=0.04,
        estimate_ml=True,
        ml_shape=ml_shape,
    )
    pm = PM.param_map(mini, ntrial=batch.ntrial, ncontact=2, nbasis=batch.nbasis, **pm_kw)
    ref = truth_skel if truth_skel is not None else mini
    com = np.asarray(jax.vmap(jax.vmap(lambda mo: L.segment_com(ref, mo)[1]))(batch.motion))
    v0 = (com[:, 1] - com[:, 0]) / np.asarray(batch.dt)[:, None]
    th0 = pm.init(mini, jnp.asarray(com[:, 0]), jnp.asarray(v0))
    return batch, pm, th0


@pytest.fixture(scope="module")
def recovery(mini):
    rng = np.random.default_rng(6)
    truth = S.perturb(mini, rng, joint_range=(0.0, 0.0))
    trials = [_consistent_trial(truth.skeleton, rng, T=100) for _ in range(3)]
    return truth, trials


def test_noise_free_recovery(mini, recovery):
    truth, trials = recovery
    batch, pm, th0 = _dyn_setup(mini, trials)
    loss = L.Loss(
        (L.CoMTrajectory(1.0, 1e-4), L.RootResidual(1.0, 1.0, 0.2), L.Smoothness(1e-8, 20.0))
    )
    sol = fit(
        pm,
        loss,
        batch,
        skeleton=mini,
        theta0=th0,
        max_steps=60,
        tol=1e-14,
        progress=False,
        fast_compile=True,
    )
    assert sol.status == "converged", sol.message
    np.testing.assert_allclose(sol.skeleton.mass, truth.mass, rtol=1e-4)
    np.testing.assert_allclose(pm.coms(sol.theta, mini), truth.com_ref, atol=1e-5)
    # medial-lateral force recovered from kinematics (the measured one was ignored)
    f = jax.vmap(L.total_forces)(batch, sol.trial_params)
    true_y = np.stack([t["force"][:, :, 1] for t in trials])
    np.testing.assert_allclose(
        np.asarray(f)[..., 1].sum(-1), true_y.sum(-1), atol=1e-3 * np.abs(true_y).max()
    )


def _noisy_data_loss():
    return L.Loss(
        (
            L.CoMTrajectory(1.0, 1e-3),
            L.RootResidual(1.0, 2.0, 0.5),
            L.Smoothness(1.0, 20.0),
            L.Prior(1.0),
        )
    )


def test_unexcited_parameter_is_flagged(mini, recovery):
    truth, trials = recovery
    # freeze the left knee: the left shank moves rigidly with the thigh, so how mass and CoM
    # are split between them cannot be told from the data
    k = mini.q_slices[mini.joint_index("l_knee_flex")][0]
    kv = mini.v_slices[mini.joint_index("l_knee_flex")][0]
    locked = []
    for tr in trials:
        tr = dict(tr)
        q = tr["q"].copy()
        qd = tr["qd"].copy()
        qdd = tr["qdd"].copy()
        q[:, k], qd[:, kv], qdd[:, kv] = 0.3, 0.0, 0.0
        tr.update(q=q, qd=qd, qdd=qdd)
        locked.append(_consistent_trial_from(truth.skeleton, tr))
    batch, pm, th0 = _dyn_setup(mini, locked, mass_sd=0.2, com_sd=0.02)
    loss = _noisy_data_loss()
    sol = fit(
        pm, loss, batch, skeleton=mini, theta0=th0, max_steps=40, progress=False, fast_compile=True
    )
    flagged = " ".join(sol.uncertainty.flags)
    assert "l_shank" in flagged
    # the moving right shank is not flagged for its mass
    assert "mass[r_shank]" not in sol.uncertainty.flagged


def test_ml_force_standard_errors_are_the_propagated_covariance(mini, recovery):
    # SE of each contact's ML force and of their sum: the per-trial covariance propagated
    # through the force model by autodiff, an independent route to the explicit basis sums
    _, trials = recovery
    batch, pm, th0 = _dyn_setup(mini, trials, mass_sd=0.2, com_sd=0.02)
    loss = _noisy_data_loss()
    sol = fit(
        pm, loss, batch, skeleton=mini, theta0=th0, max_steps=8, progress=False, fast_compile=True
    )
    unc = sol.uncertainty
    assert unc.ml_se is not None and unc.ml_total_se is not None
    for k in range(batch.ntrial):
        tk = jax.tree_util.tree_map(lambda x, k=k: x[k], sol.theta["trial"])
        vec, unravel = ravel_pytree(tk)
        bk = jax.tree_util.tree_map(lambda x, k=k: x[k], batch)

        def ml(v, bk=bk, unravel=unravel):
            tr = jax.tree_util.tree_map(lambda x: x[None], unravel(v))
            tp = jax.tree_util.tree_map(lambda x: x[0], pm.trial_params({"trial": tr}))
            return L.total_forces(bk, tp)[..., int(batch.ml_axis[0])]  # (T, C)

        J = np.asarray(jax.jacfwd(ml)(vec))  # (T, C, n_t)
        C = unc.trial_cov[k]
        var_c = np.einsum("tci,ij,tcj->tc", J, C, J)
        Js = J.sum(1)
        var_sum = np.einsum("ti,ij,tj->t", Js, C, Js)
        np.testing.assert_allclose(unc.ml_se[k], np.sqrt(var_c), rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(unc.ml_total_se[k], np.sqrt(var_sum), rtol=1e-8, atol=1e-10)
        # two feet in permanent contact: the split is less certain than the total
        assert np.all(unc.ml_total_se[k] < np.sqrt(var_c.sum(1)))


def test_residual_variance_counts_only_the_frames_a_term_keeps(mini, recovery):
    # the root residuals are left out around contact changes: the variance that scales the
    # term's SD is their mean square over the frames kept, against the objective's value
    from jaxbio.identification.uncertainty import gauss_newton

    _, trials = recovery
    tr = [dict(t) for t in trials]
    c = tr[0]["contact"].copy()
    c[40:60, 1] = 0.0  # the left contact lifts off and comes back: two changes
    tr[0]["contact"] = c
    rng = np.random.default_rng(3)
    for t in tr:  # residuals everywhere (consistent loads would leave none)
        t["force"] = t["force"] + rng.normal(0.0, 5.0, t["force"].shape)
    batch = L.make_batch(
        tr, mini, contact_bodies=("r_foot", "l_foot"), knot_spacing=0.04, transition_mask=0.05
    )
    pm = PM.param_map(mini, ntrial=batch.ntrial, ncontact=2, nbasis=batch.nbasis)
    com = np.asarray(jax.vmap(jax.vmap(lambda mo: L.segment_com(mini, mo)[1]))(batch.motion))
    th = pm.init(mini, jnp.asarray(com[:, 0]), jnp.zeros_like(jnp.asarray(com[:, 0])))
    loss = L.Loss((L.RootResidual(1.0, 10.0, 2.0), L.Prior(1.0)))
    unc = gauss_newton(pm, loss, batch, th, skeleton=mini)
    kept = np.asarray(batch.valid) * np.asarray(batch.root_weight)
    assert 0 < kept.sum() < np.asarray(batch.valid).sum()  # frames were left out
    ts = unc.term_scale["root_residual"]
    assert ts["n"] == int(kept.sum()) * 6
    rr_only = L.Loss((L.RootResidual(1.0, 10.0, 2.0),))
    ss = 2.0 * float(rr_only.value(pm, mini, th, batch))
    np.testing.assert_allclose(ts["variance"], ss / (kept.sum() * 6), rtol=1e-10)
    np.testing.assert_allclose(np.mean(ts["col_variance"]), ts["variance"], rtol=1e-10)


def test_nan_gives_diverged_status(mini, recovery):
    _, trials = recovery
    bad = [dict(t) for t in trials]
    f = bad[0]["force"].copy()
    f[10, 0, 2] = np.nan
    bad[0]["force"] = f
    batch, pm, th0 = _dyn_setup(mini, bad)
    loss = L.Loss((L.CoMTrajectory(1.0, 1e-3), L.RootResidual(1.0, 2.0, 0.5)))
    with pytest.warns(RuntimeWarning, match="diverged"):
        sol = fit(
            pm,
            loss,
            batch,
            skeleton=mini,
            theta0=th0,
            max_steps=5,
            progress=False,
            fast_compile=True,
            throw=False,
        )
    assert sol.status == "diverged"
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(sol.theta))
    with pytest.raises(RuntimeError, match="diverged"):
        fit(
            pm,
            loss,
            batch,
            skeleton=mini,
            theta0=th0,
            max_steps=5,
            progress=False,
            fast_compile=True,
        )
    # first-order solvers detect it too
    with pytest.raises(RuntimeError, match="diverged"):
        fit(
            pm,
            loss,
            batch,
            optax.adam(1e-2),
            skeleton=mini,
            theta0=th0,
            max_steps=5,
            progress=False,
            fast_compile=True,
        )


@pytest.mark.parametrize(
    "optimiser", [pytest.param(None, marks=pytest.mark.slow), "adam"], ids=["lm", "adam"]
)
def test_checkpoint_resume_reproduces(mini, recovery, tmp_path, optimiser):
    _, trials = recovery
    batch, pm, th0 = _dyn_setup(mini, trials[:1])
    loss = L.Loss((L.CoMTrajectory(1.0, 1e-3), L.RootResidual(1.0, 2.0, 0.5), L.Prior(1.0)))
    opt = LevenbergMarquardt() if optimiser is None else optax.adam(1e-2)
    kw = dict(
        skeleton=mini, theta0=th0, tol=0.0, progress=False, fast_compile=True, uncertainty=False
    )
    full = fit(pm, loss, batch, opt, max_steps=6, **kw)
    path = tmp_path / "ckpt.npz"
    part = fit(pm, loss, batch, opt, max_steps=3, checkpoint_every=1, checkpoint_path=path, **kw)
    assert part.steps == 3 and os.path.exists(path)
    resumed = fit(pm, loss, batch, opt, max_steps=6, checkpoint_every=2, checkpoint_path=path, **kw)
    assert resumed.steps == 6
    for a, b in zip(
        jax.tree_util.tree_leaves(full.theta), jax.tree_util.tree_leaves(resumed.theta), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(full.loss_history, resumed.loss_history, rtol=1e-13)
    # a checkpoint of another problem is refused
    pm2 = PM.param_map(mini, com=False, ntrial=batch.ntrial, ncontact=2, nbasis=batch.nbasis)
    with pytest.raises(ValueError, match="another problem"):
        fit(pm2, loss, batch, opt, max_steps=6, checkpoint_path=path, **{**kw, "theta0": None})


def test_a_refit_of_the_same_structure_runs_the_programs_compiled_before(mini, recovery):
    # the reweighted refit and the ML force's re-estimates are fits of the same structure with
    # other values (SDs, starting point): they run the programs the first fit compiled
    import importlib

    F = importlib.import_module("jaxbio.identification.fit")  # the module, not the function

    _, trials = recovery
    batch, pm, th0 = _dyn_setup(mini, trials[:1])
    loss = L.Loss((L.CoMTrajectory(1.0, 1e-3), L.RootResidual(1.0, 2.0, 0.5), L.Prior(1.0)))
    kw = dict(skeleton=mini, max_steps=2, tol=0.0, progress=False)
    opt = LevenbergMarquardt(split=True)  # the CPU's default, on every backend here
    first = fit(pm, loss, batch, opt, theta0=th0, **kw)
    progs = [F.program(f, False) for f in (F._jacobians, F._lm_update, F._objective)]
    kept = {
        k: v
        for k, v in F._PROGRAMS.items()
        if k[0] in (F._jacobians, F._lm_update) and not k[1]  # fit's default compile mode
    }
    sizes = [p.structures() for p in progs]
    assert min(sizes) >= 1
    traced = {k: v._cache_size() for k, v in kept.items()}
    loss2 = L.Loss(tuple(t.rescaled(2.0) if t.sd_fields else t for t in loss.terms))
    again = fit(pm, loss2, batch, opt, theta0=first.theta, **kw)
    assert again.uncertainty is not None
    assert [p.structures() for p in progs] == sizes
    # the same programs ran, and traced nothing new
    assert all(F._PROGRAMS.get(k) is v for k, v in kept.items())
    assert {k: v._cache_size() for k, v in kept.items()} == traced
    # never more than PROGRAM_SLOTS structures are kept (the order: the test below)
    n0 = len(F._PROGRAMS)
    assert n0 <= F.PROGRAM_SLOTS
    F.clear_programs()
    assert len(F._PROGRAMS) == 0
    # the flat views of two fits have one static structure, and unravel as ravel_pytree does
    f1, f2 = F.make_flat(th0, batch.ntrial), F.make_flat(first.theta, batch.ntrial)
    assert jax.tree_util.tree_structure(f1) == jax.tree_util.tree_structure(f2)
    for tree, unravel in ((th0["body"], f1.unravel_g), (first.theta["trial"], f1.unravel_t)):
        if unravel is f1.unravel_t:
            tree = jax.tree_util.tree_map(lambda x: x[0], tree)
        v, ref = ravel_pytree(tree)
        for a, b in zip(
            jax.tree_util.tree_leaves(ref(v)), jax.tree_util.tree_leaves(unravel(v)), strict=True
        ):
            assert a.shape == b.shape and a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="flat vector"):
        f1.unravel_g(jnp.zeros(f1.n_g + 1))


def test_split_and_fused_steps_take_the_same_iterates(mini, recovery):
    # the step as two programs (Jacobians, then update; a rejected step reuses the Jacobians)
    # or as one: the same Levenberg-Marquardt iterates
    _, trials = recovery
    batch, pm, th0 = _dyn_setup(mini, trials[:1])
    loss = L.Loss((L.CoMTrajectory(1.0, 1e-3), L.RootResidual(1.0, 2.0, 0.5), L.Prior(1.0)))
    kw = dict(skeleton=mini, theta0=th0, max_steps=4, tol=0.0, progress=False)
    kw.update(uncertainty=False)
    a = fit(pm, loss, batch, LevenbergMarquardt(split=True), **kw)
    b = fit(pm, loss, batch, LevenbergMarquardt(split=False), **kw)
    assert a.steps == b.steps == 4
    # (rounding only: XLA fuses the two programs differently from the one)
    np.testing.assert_allclose(a.loss_history, b.loss_history, rtol=1e-9)
    for x, y in zip(
        jax.tree_util.tree_leaves(a.theta), jax.tree_util.tree_leaves(b.theta), strict=True
    ):
        np.testing.assert_allclose(x, y, rtol=1e-8, atol=1e-11)


def test_make_batch_refuses_an_axis_that_is_not_a_world_axis(mini, recovery):
    _, trials = recovery
    with pytest.raises(ValueError, match="`ml_axis` must be the world axis 0, 1 or 2, got 3"):
        L.make_batch(trials[:1], mini, contact_bodies=("r_foot", "l_foot"), ml_axis=3)


def test_programs_are_kept_for_the_most_recent_structures(monkeypatch):
    import importlib

    F = importlib.import_module("jaxbio.identification.fit")
    monkeypatch.setattr(F, "PROGRAM_SLOTS", 2)
    F.clear_programs()
    p = F.program(jnp.sin)
    for n in (1, 2, 3, 2):
        np.testing.assert_allclose(p(jnp.full(n, 0.5)), np.sin(np.full(n, 0.5)))
    assert p.structures() == 2
    # the 1-vector's program went first; the 2-vector's was used last
    assert [k[3][0][0] for k in F._PROGRAMS] == [(3,), (2,)]
    F.clear_programs()


def test_programs_are_shared_between_threads(monkeypatch):
    # fits from several threads at once: each structure gets one program, made by whichever
    # thread comes first (the others wait for it), and the kept programs stay a bounded LRU
    import importlib
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor

    F = importlib.import_module("jaxbio.identification.fit")
    made, lock = [], threading.Lock()
    real_jit = F.jit

    def slow_jit(fun, **kw):  # making a program takes a while, so the threads overlap
        time.sleep(0.02)
        with lock:
            made.append(fun)
        return real_jit(fun, **kw)

    monkeypatch.setattr(F, "jit", slow_jit)
    F.clear_programs()
    p = F.program(jnp.cos)

    def work(i):
        n = 1 + i % 4
        return n, np.asarray(p(jnp.full(n, 0.25 * i)))

    with ThreadPoolExecutor(8) as ex:
        out = list(ex.map(work, range(64)))
    for i, (n, y) in enumerate(out):
        np.testing.assert_allclose(y, np.cos(np.full(n, 0.25 * i)), rtol=1e-6)
    assert len(made) == 4 and p.structures() == 4
    monkeypatch.setattr(F, "PROGRAM_SLOTS", 2)
    F.clear_programs()
    with ThreadPoolExecutor(8) as ex:
        out = list(ex.map(work, range(64)))
    for i, (n, y) in enumerate(out):
        np.testing.assert_allclose(y, np.cos(np.full(n, 0.25 * i)), rtol=1e-6)
    assert p.structures() == 2
    F.clear_programs()


@pytest.mark.slow
def test_adam_lbfgs_decreases(mini, recovery):
    from jaxbio.identification.fit import AdamLBFGS

    _, trials = recovery
    batch, pm, th0 = _dyn_setup(mini, trials[:1])
    loss = L.Loss((L.CoMTrajectory(1.0, 1e-3), L.RootResidual(1.0, 2.0, 0.5), L.Prior(1.0)))
    sol = fit(
        pm,
        loss,
        batch,
        AdamLBFGS(adam_steps=5, learning_rate=1e-2),
        skeleton=mini,
        theta0=th0,
        max_steps=15,
        progress=False,
        uncertainty=False,
        fast_compile=True,
    )
    assert sol.loss_history[-1] < sol.loss_history[0]


def test_float32_loss_keeps_dtype(mini, recovery):
    _, trials = recovery
    batch, pm, th0 = _dyn_setup(mini, trials[:1])
    loss = L.Loss((L.CoMTrajectory(1.0, 1e-3), L.RootResidual(1.0, 2.0, 0.5), L.Prior(1.0)))
    m32 = mini.astype(jnp.float32)
    b32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32) if eqx_is_float(x) else x, batch)
    pm32 = PM.param_map(m32, ntrial=1, ncontact=2, nbasis=batch.nbasis)
    th32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), th0)
    v = fjit(lambda p, s, t, b: loss.value(p, s, t, b), fast_compile=True)(pm32, m32, th32, b32)
    assert v.dtype == jnp.float32 and np.isfinite(v)


def test_float32_fit_agrees_with_float64(mini, recovery):
    # float64 is the default for identification; a float32 fit must work too and land near it
    _, trials = recovery
    batch, pm, th0 = _dyn_setup(mini, trials[:1], mass_sd=0.2, com_sd=0.02)
    loss = _noisy_data_loss()
    kw = dict(max_steps=6, tol=1e-6, progress=False, fast_compile=True)
    ref = fit(pm, loss, batch, skeleton=mini, theta0=th0, **kw)
    f32 = lambda x: x.astype(jnp.float32) if eqx_is_float(x) else x  # noqa: E731
    m32 = jax.tree_util.tree_map(f32, mini)
    b32 = jax.tree_util.tree_map(f32, batch)
    pm32 = jax.tree_util.tree_map(f32, pm)
    sol = fit(pm32, loss, b32, skeleton=m32, theta0=jax.tree_util.tree_map(f32, th0), **kw)
    assert sol.status != "diverged", sol.message
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(sol.theta))
    # (measured: masses 2.5e-4 relative, CoMs 3.4e-5 m apart)
    np.testing.assert_allclose(sol.skeleton.mass, ref.skeleton.mass, rtol=2e-3)
    np.testing.assert_allclose(pm32.coms(sol.theta, m32), pm.coms(ref.theta, mini), atol=5e-4)
    assert np.all(np.isfinite(sol.uncertainty.se[np.isfinite(ref.uncertainty.se)]))


def eqx_is_float(x):
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)


# ---- synthetic generator ------------------------------------------------------------------
@pytest.mark.slow
def test_synthetic_trials_are_consistent(mini):
    rng = np.random.default_rng(7)
    truth = S.perturb(mini, rng)
    kinds = ("cmj", "sway", "trampoline")
    des = [S.design(k, mini, rng) for k in kinds]
    trials = S.simulate(truth.skeleton, des, rate=100.0)
    sk = truth.skeleton
    assert trials[2]["contact"].sum() == 0  # the trampoline trial is all flight
    for tr in trials:
        mo = jax.vmap(lambda a, b, c: L.body_motion(sk, a, b, c))(tr["q"], tr["qd"], tr["qdd"])
        r = jax.vmap(lambda m, f, c, mm: L.momentum_residual(sk, m, f, c, mm))(
            mo, jnp.asarray(tr["force"]), jnp.asarray(tr["cop"]), jnp.asarray(tr["moment"])
        )
        assert np.abs(np.asarray(r)).max() < 1e-8
        # ground reactions inside the friction cone |F_h| <= mu F_z, vertical force >= 0
        f = np.asarray(tr["force"])
        assert (f[..., 2] >= 0).all()
        assert (np.hypot(f[..., 0], f[..., 1]) <= S.FRICTION * f[..., 2] + 1e-9).all()
        # flight: no load, CoM acceleration = gravity
        flight = tr["contact"].sum(1) == 0
        if flight.any():
            _, com = L.segment_com(sk, mo)
            com = np.asarray(com)
            acc = (com[2:] - 2 * com[1:-1] + com[:-2]) / 0.01**2
            inner = flight[1:-1] & flight[2:] & flight[:-2]
            np.testing.assert_allclose(
                acc[inner], np.tile([0, 0, -9.81], (inner.sum(), 1)), atol=1e-3
            )


@pytest.mark.slow
def test_ml_shape_follows_the_vertical_force(mini):
    rng = np.random.default_rng(11)
    tr = _consistent_trial(mini, rng, T=60)
    tr["contact"] = (np.asarray(tr["force"])[..., 2] > 0).astype(float)
    kw = dict(contact_bodies=("r_foot", "l_foot"), knot_spacing=0.04, estimate_ml=True)
    b_v = L.make_batch([tr], mini, cache_motion=False, **kw)
    b_c = L.make_batch([tr], mini, cache_motion=False, ml_shape="contact", **kw)
    weight = float(np.sum(np.asarray(mini.mass))) * float(np.linalg.norm(mini.gravity))
    fz = np.clip(np.asarray(tr["force"])[..., 2], 0, None)
    np.testing.assert_allclose(np.asarray(b_v.ml_weight)[0], fz / weight * tr["contact"])
    np.testing.assert_array_equal(np.asarray(b_c.ml_weight)[0], tr["contact"])
    # the estimated force is the weight times the spline: one coefficient vector, both shapes
    K = b_v.nbasis
    tp = PM.TrialParams(com0=jnp.zeros(3), vcom0=jnp.zeros(3), ml_coef=jnp.ones((2, K)) * 50.0)
    bk = jax.tree_util.tree_map(lambda x: x[0], b_v)
    f = np.asarray(L.total_forces(bk, tp))[..., 1]
    np.testing.assert_allclose(f, 50.0 * fz / weight * tr["contact"], rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="ml_shape"):
        L.make_batch([tr], mini, cache_motion=False, ml_shape="ratio", **kw)


def test_prior_conflicts_are_flagged(mini):
    from jaxbio.cli_identify import _prior_conflicts

    m_thigh = float(mini.mass[mini.body_index("r_thigh")])
    z_trunk = float(mini.com[mini.body_index("trunk"), 2])
    rows = [
        {"name": "mass[r_thigh]", "value": m_thigh * 1.1, "se": 0.1, "prior_sd": 0.2 * m_thigh},
        {"name": "mass[trunk]", "value": 30.0 - 4 * 6.0, "se": 0.5, "prior_sd": 6.0},
        {"name": "com[trunk].z", "value": z_trunk + 0.07, "se": 0.01, "prior_sd": 0.02},
        {"name": "unrelated", "value": 1.0, "se": 1.0, "prior_sd": 1.0},
    ]
    flags = _prior_conflicts(rows, mini)
    assert len(flags) == 2
    assert flags[0].startswith("mass[trunk]") and "-4.0 prior SDs" in flags[0]
    assert flags[1].startswith("com[trunk].z") and "+3.5 prior SDs" in flags[1]
    assert rows[0]["prior_z"] == pytest.approx(0.5)
    assert "prior_z" not in rows[3]


@pytest.mark.slow
def test_mass_transfer_across_a_joint_is_invisible_to_linear_momentum(mini):
    """With CoMs free, moving mass d from a child to its parent at the joint centre (the
    parent's first moment gains d times the joint position) leaves the whole-body CoM and the
    linear momentum balance unchanged for any motion: CoM trajectories alone cannot separate
    the masses of jointed segments; only the angular momentum balance (through the mass-scaled
    inertia) can."""
    rng = np.random.default_rng(3)
    _, q, qd, qdd = _random_state(mini, rng, 40)
    child = mini.body_index("r_shank")
    parent = mini.parent[child]
    (joint,) = [j for j, b in zip(mini.joints, mini.joint_body, strict=True) if b == child]
    anchor_child = np.asarray(joint.anchor)
    # joint centre in the parent frame: the child origin plus its rotated anchor (q-independent
    # for a hinge about its own anchor)
    R_c = np.asarray(jaxbio.spatial.quat_to_matrix(mini.body_quat[child]))
    anchor_parent = np.asarray(mini.body_pos[child]) + R_c @ anchor_child
    d = 0.7
    m = np.asarray(mini.mass).copy()
    h = m[:, None] * np.asarray(mini.com)
    m[child] -= d
    m[parent] += d
    h[child] -= d * anchor_child
    h[parent] += d * anchor_parent
    moved = eqx.tree_at(
        lambda s: (s.mass, s.com), mini, (jnp.asarray(m), jnp.asarray(h / m[:, None]))
    )

    def run(sk):
        mo = jax.vmap(lambda a, b, c: L.body_motion(sk, a, b, c))(
            jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd)
        )
        z = jnp.zeros((1, 3), q.dtype)
        res = jax.vmap(lambda mm: L.momentum_residual(sk, mm, z, z, z))(mo)
        return L.segment_com(sk, mo)[1], res

    com0, r0 = run(mini)
    com1, r1 = run(moved)
    np.testing.assert_allclose(com1, com0, rtol=0, atol=1e-13)
    np.testing.assert_allclose(r1[:, :3], r0[:, :3], rtol=0, atol=1e-10)
    # the angular balance does see it (inertias kept), but weakly: moving 20 % of the shank's
    # mass changes it by ~0.2 N m in this motion, against moments of ~100 N m
    dn = np.max(np.abs(np.asarray(r1[:, 3:] - r0[:, 3:])))
    assert 0.05 < dn < 0.01 * np.max(np.abs(np.asarray(r0[:, 3:])))
    # what the data determine: the whole-body CoM in every posture (unchanged), and the
    # centroidal inertia, which the inertias scaled with mass change, by well under 1 %
    mo = jax.vmap(lambda a, b, c: L.body_motion(mini, a, b, c))(
        jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd)
    )
    (c0, I0), (c1, I1) = whole_body(mini, mo), whole_body(moved, mo)
    np.testing.assert_allclose(c1, com0, rtol=0, atol=1e-13)
    np.testing.assert_allclose(c0, com0, rtol=0, atol=1e-13)
    norm = lambda x: np.linalg.norm(np.asarray(x), axis=(1, 2))  # noqa: E731
    dI = norm(I1 - I0) / norm(I0)
    assert 1e-5 < dI.max() < 1e-2, dI.max()


def test_whole_body_se_is_the_delta_method_of_finite_differences(mini):
    rng = np.random.default_rng(5)
    _, q, qd, qdd = _random_state(mini, rng, 6)
    mo = jax.jit(jax.vmap(lambda a, b, c: L.body_motion(mini, a, b, c)))(
        jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd)
    )
    heavy = [n for n, m in zip(mini.body_names, np.asarray(mini.mass), strict=True) if m > 1.0]
    pm = PM.param_map(mini, masses=heavy, com=heavy, ntrial=1)
    th = pm.init(mini)
    g0, unravel = ravel_pytree(th["body"])
    g = g0 + 0.1 * rng.standard_normal(g0.size)  # away from the tables
    th = {"body": unravel(g), "trial": th["trial"]}
    A = rng.standard_normal((g.size, g.size))
    cov = 1e-3 * A @ A.T
    se_c, se_I = whole_body_se(pm, mini, th, cov, mo)
    assert se_c.shape == (6, 3) and se_I.shape == (6, 3, 3)
    # the batch form is the engine's centroidal_inertia frame by frame
    c, inertia = whole_body(mini, mo)
    c_q, I_q = jax.jit(jax.vmap(lambda x: jaxbio.centroidal_inertia(mini, x)))(jnp.asarray(q))
    np.testing.assert_allclose(c, c_q, rtol=0, atol=1e-13)
    np.testing.assert_allclose(inertia, I_q, rtol=1e-12, atol=1e-14)

    @jax.jit
    @jax.vmap
    def f(gv):
        sk = pm.to_skeleton({"body": unravel(gv), "trial": th["trial"]}, mini)
        c, inertia = whole_body(sk, mo)
        return jnp.concatenate([jnp.ravel(c), jnp.ravel(inertia)])

    h = 1e-6
    steps = h * np.eye(g.size)
    G = np.asarray(f(g + steps) - f(g - steps)).T / (2 * h)
    ref = np.sqrt(np.einsum("ai,ij,aj->a", G, cov, G))
    got = np.concatenate([se_c.ravel(), se_I.ravel()])
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-12)
    assert np.all(se_c > 0)
    with pytest.raises(ValueError, match="global_cov"):
        whole_body_se(pm, mini, th, cov[1:, 1:], mo)
    pm_j = PM.param_map(mini, joint_centres=True, ntrial=1)
    with pytest.raises(ValueError, match="param_map"):
        whole_body_se(pm_j, mini, pm_j.init(mini), np.eye(3), mo)


def test_whole_body_prior_sd_of_one_free_com_is_its_mass_share(mini):
    """One free CoM offset with prior SD s moves the whole-body CoM by (m_b / M) s along every
    world axis, whatever the posture (the body's axes are orthonormal)."""
    rng = np.random.default_rng(8)
    _, q, qd, qdd = _random_state(mini, rng, 5)
    mo = jax.jit(jax.vmap(lambda a, b, c: L.body_motion(mini, a, b, c)))(
        jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd)
    )
    b = mini.body_index("r_thigh")
    pm = PM.param_map(mini, masses=False, com=["r_thigh"], com_sd=0.02, ntrial=1)
    sd_c, sd_I = whole_body_prior_sd(pm, mini, pm.init(mini), mo)
    m = np.asarray(mini.mass)
    np.testing.assert_allclose(sd_c, np.full((5, 3), m[b] * 0.02 / m.sum()), rtol=1e-10)
    assert np.all(np.isfinite(sd_I)) and sd_I.max() > 0
    # with the masses free too (total fixed), the prior lets the CoM move further
    pm2 = PM.param_map(mini, com=["r_thigh"], com_sd=0.02, ntrial=1)
    sd2, _ = whole_body_prior_sd(pm2, mini, pm2.init(mini), mo)
    assert np.all(sd2 > sd_c)


def test_identification_programs_are_traced_at_full_precision():
    # every program jitted through identification.fit.jit (loss, LM step, Jacobians) is
    # traced with full-precision products: no TF32 for float32 on GPUs
    from jaxbio.identification.fit import jit as fit_jit

    seen = []

    def f(x):
        seen.append(jax.config.jax_default_matmul_precision)
        return x @ x

    for fast in (False, True):
        seen.clear()
        fit_jit(f, fast_compile=fast)(jnp.ones((2, 2)))
        assert seen == ["highest"]
    eqn = jax.make_jaxpr(fit_jit(f))(jnp.ones((2, 2))).jaxpr.eqns[0]
    inner = eqn.params["jaxpr"].jaxpr.eqns[0]
    assert inner.params["precision"] == (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)


def test_unmeasured_support_is_found_where_a_foot_is_off_the_plates(mini):
    from jaxbio.cli_identify import unmeasured_support

    rng = np.random.default_rng(21)
    tr = _consistent_trial(mini, rng, T=120)  # 100 Hz, loads balance the motion
    q, force = tr["q"], np.asarray(tr["force"])
    flag, short0 = unmeasured_support(mini, q, 100.0, force)
    assert not flag.any() and np.abs(short0[2:-2]).max() < 0.02
    # a foot off the plates from 0.40 to 0.70 s: nothing measured there; the shortfall is the
    # missing vertical force in body weights, and the flag covers it plus 0.05 s either side
    off = force.copy()
    off[40:70] = 0.0
    flag, short = unmeasured_support(mini, q, 100.0, off)
    np.testing.assert_array_equal(np.flatnonzero(flag), np.arange(35, 75))
    weight = float(np.sum(np.asarray(mini.mass))) * 9.81
    np.testing.assert_allclose(short - short0, (force - off)[..., 2].sum(1) / weight, atol=1e-9)
    assert short[40:70].min() > 0.7
    # one foot of two off the plates (40 % of the support missing): below the 0.5 BW deficit
    part = force.copy()
    part[40:70, 1] = 0.0
    assert not unmeasured_support(mini, q, 100.0, part)[0].any()
    # flight: the CoM falls with g and no load is measured; no support is missing
    t = tr["time"]
    fall = q.copy()
    fall[:, 2] -= 0.5 * 9.81 * t**2
    flag, short = unmeasured_support(mini, fall, 100.0, np.zeros_like(force))
    assert not flag.any()
    expect = short0 + force[..., 2].sum(1) / weight - 1.0  # the same motion, less g
    np.testing.assert_allclose(short[2:-2], expect[2:-2], atol=1e-6)


def test_trial_boundaries_move_into_the_nearest_flight_phase():
    from jaxbio.cli_identify import split_points

    # running-like contact: 6 frames of flight every 40 frames, starting at frame 20
    free = np.zeros(600, bool)
    for a in range(20, 600, 40):
        free[a : a + 6] = True
    b = split_points(0, 600, 90, free, 15)
    assert b[0] == 0  # no flight within 15 frames of the start: it stays
    assert np.all(np.diff(b) >= 8)
    for k in b[1:-1]:
        assert free[k], k  # every inner boundary: the first frame of a trial is in flight
        assert free[k - 1] or free[k + 1]  # inside the flight run, not at a stance edge
    assert free[b[-1] - 1]  # the last trial ends in flight
    nominal = [0, 90, 180, 270, 360, 450, 540, 600]
    assert len(b) == len(nominal)
    assert max(abs(x - y) for x, y in zip(b, nominal, strict=True)) <= 15
    # without the search, or without flight, the nominal split
    assert split_points(0, 600, 90, free, 0) == nominal
    assert split_points(0, 600, 90, np.zeros(600, bool), 15) == nominal
    # the span's start moves only forwards, its end only backwards
    b = split_points(25, 590, 90, free, 15)
    assert b[0] >= 25 and b[-1] <= 590
    # a span shorter than two minimal trials stays whole
    assert split_points(0, 12, 90, np.ones(12, bool), 15) == [0, 12]


def test_fast_loads_are_low_passed_before_they_are_sampled_at_the_frames():
    from pathlib import Path

    from jaxbio.cli_identify import _antialiased_inputs
    from jaxbio.io.opensim_setup import ExternalLoadSeries
    from jaxbio.opensim_id import IDInputs

    # 1 kHz plate data: a 2 Hz force plus a 180 Hz component, which sampling at 100 Hz frames
    # folds to 20 Hz; the point moves, the torque is a free moment
    lt = np.arange(3000) / 1000.0
    slow = np.stack([30 * np.sin(2 * np.pi * 2 * lt), 10 + 0 * lt, 700 + 50 * lt], 1)
    fast = np.stack([0 * lt, 0 * lt, 80 * np.sin(2 * np.pi * 180 * lt)], 1)
    point = np.stack([0.1 * lt, 0 * lt, 0.05 + 0 * lt], 1)
    torque = np.stack([0 * lt, 2 * np.cos(2 * np.pi * lt), 0 * lt], 1)
    s = ExternalLoadSeries("plate", "foot", slow + fast, point, torque, "ground", "ground")
    q = np.zeros((300, 1))
    frames = np.arange(300) / 100.0
    inp = IDInputs(Path("trial.mot"), frames, q, (True,), None, lt, (s,))
    msgs = []
    out = _antialiased_inputs(inp, frames, 6.0, msgs.append)
    f = out.load_series[0]
    # the 180 Hz part is gone; the 2 Hz force passes (6 Hz cutoff), away from the ends
    inner = slice(300, 2700)
    np.testing.assert_allclose(f.force[inner], slow[inner], atol=0.5)
    assert np.abs(s.force[inner][::10, 2] - slow[inner][::10, 2]).max() > 40  # would alias
    # the wrench about the origin is the low-passed one, at the unfiltered points
    mo = np.cross(f.point, f.force) + f.torque
    mo_raw = np.cross(point, slow) + torque
    np.testing.assert_allclose(mo[inner], mo_raw[inner], atol=0.1)
    np.testing.assert_array_equal(f.point, point)
    assert any("low-passed at 6.0 Hz" in m for m in msgs)
    # without a cutoff: 0.8 of the frames' Nyquist frequency (40 Hz)
    out = _antialiased_inputs(inp, frames, 0.0, msgs.append)
    assert np.abs(out.load_series[0].force[inner, 2] - slow[inner, 2]).max() < 1.0
    assert "low-passed at 40.0 Hz" in msgs[-1]
    # loads at the frames' rate, or expressed in a body: unchanged
    assert _antialiased_inputs(inp, lt, 6.0, msgs.append) is None
    sb = s._replace(point_expressed_in="foot", force_expressed_in="foot")
    out = _antialiased_inputs(
        IDInputs(Path("t.mot"), frames, q, (True,), None, lt, (sb,)), frames, 6.0, msgs.append
    )
    assert out.load_series[0] is sb and "expressed in a body" in msgs[-2]


def test_refined_knots_follow_a_contact_transition():
    from jaxbio.identification.losses import (
        bspline_basis,
        contact_events,
        refined_bspline_basis,
    )

    t = np.arange(0.0, 1.2, 0.004)
    uni = bspline_basis(t, 0.04)
    # without events: the uniform basis
    np.testing.assert_array_equal(refined_bspline_basis(t, 0.04), uni)
    contact = np.zeros((t.size, 2))
    contact[125:, 0] = 1.0  # touchdown between frames 124 and 125
    ev = contact_events({"time": t, "contact": contact})
    np.testing.assert_allclose(ev, [0.5 * (t[124] + t[125])])
    ref = refined_bspline_basis(t, 0.04, ev, 0.1)
    # intervals within 0.1 s of the event split in two: 5 or 6 more functions
    assert 5 <= ref.shape[1] - uni.shape[1] <= 6
    np.testing.assert_allclose(ref.sum(1), 1.0, atol=1e-12)  # partition of unity
    # a fast transition at the event is represented better (for a jump narrower than the
    # knots the squared error scales with the spacing: a factor ~1/sqrt(2) on the RMS), a slow
    # one as well as before
    fast = np.tanh((t - ev[0]) / 0.008)
    slow = np.sin(2 * np.pi * 0.8 * t)

    def err(B, y):
        c, *_ = np.linalg.lstsq(B, y, rcond=None)
        return np.sqrt(np.mean((B @ c - y) ** 2))

    assert err(ref, fast) < 0.7 * err(uni, fast)
    assert err(ref, slow) <= err(uni, slow) * (1 + 1e-9)


def test_register_markers_moves_misplaced_markers_back(mini):
    from jaxbio.identification import register_markers

    rng = np.random.default_rng(21)
    _, q, _, _ = _random_state(mini, rng, 60)
    meas = np.array(_markers(mini, jnp.asarray(q)))
    meas[10:20, 3] = np.nan  # a gap
    # the model to register: two markers 3 cm off their place on the segment
    off = np.zeros_like(np.asarray(mini.marker_pos))
    off[2] = [0.03, 0.0, -0.01]
    off[7] = [0.0, 0.03, 0.0]
    bad = eqx.tree_at(lambda s: s.marker_pos, mini, mini.marker_pos + off)
    q0 = q + 0.01 * rng.standard_normal(q.shape) * (np.arange(mini.nq) >= 7)
    reg, sol = register_markers(bad, meas, q0, rate=100.0, stride=5, marker_sd=0.05)
    assert sol.status in ("converged", "max_steps")

    # marker error at each frame's least-squares pose, every frame (not only the fitted ones)
    w = jnp.asarray(np.isfinite(meas).all(-1), float)
    y = jnp.asarray(np.nan_to_num(meas))

    def rms(sk):
        qh = jax.vmap(lambda m, ww, qq: ik.refine(sk, m, ww, qq, 10))(y, w, jnp.asarray(q0))
        e = (_markers(sk, qh) - y) * w[..., None]
        return float(jnp.sqrt(jnp.sum(e**2) / jnp.sum(w)))

    assert rms(bad) > 5e-3
    assert rms(reg) < 2e-4, rms(reg)
    # the two misplaced markers moved back (to within the turn about their hinge that a
    # constant coordinate offset absorbs: no motion trial can tell those apart)
    for k in (2, 7):
        err = np.linalg.norm(np.asarray(reg.marker_pos[k] - mini.marker_pos[k]))
        assert err < 0.2 * np.linalg.norm(off[k]), (k, err)
    with pytest.raises(ValueError, match="`markers` must have shape"):
        register_markers(bad, meas[:, :3], q0)


def test_smoothing_evidence_is_the_restricted_likelihood(mini, recovery):
    # with the segments fixed, the residuals are affine in the per-trial parameters: the
    # evidence differences between smoothing scales equal those of the dense restricted
    # (flat prior on the initial CoM state) Gaussian likelihood of the data rows
    from jaxbio.identification.evidence import smoothing_evidence
    from jaxbio.identification.fit import Problem, make_flat

    batch, pm, th = _segments_fixed(mini, recovery, seed=3)
    W = L.ar_whitening(np.tile([1.0, 0.8, 0.5], (6, 1)), 2)
    loss = L.Loss(
        (
            L.CoMTrajectory(1.0, 1e-3, rho=0.9),
            L.RootResidual(1.0, 5.0, 1.0, rho=W),
            L.Smoothness(1.0, 20.0),
        )
    )
    scales = np.array([0.05, 1.0, 30.0])
    _, ev = smoothing_evidence(pm, loss, batch, th, skeleton=mini, scales=scales)
    flat = make_flat(th, 2)
    g, t = flat.split(th)
    rt, _, _, Jtt, _ = Problem(pm, loss, mini, batch, flat).jacobians(g, t)
    rt, Jtt, t = np.asarray(rt), np.asarray(Jtt), np.asarray(t)
    C, K = batch.ncontact, batch.nbasis
    n_s = C * (K - 2) + C * K
    for b in range(2):
        c = rt[b] - Jtt[b] @ t[b]  # affine: r(theta) = c + J theta
        nd = len(c) - n_s
        Jd, y = Jtt[b][:nd], -c[:nd]
        np.testing.assert_allclose(c[nd:], 0.0, atol=1e-9)  # the prior rows pass through 0
        J2, JR = Jtt[b][nd : nd + C * (K - 2)], Jtt[b][nd + C * (K - 2) :]
        pen = np.abs(np.vstack([J2, JR])).sum(0) > 0
        dense = np.array(
            [_dense_evidence(Jd, y, J2, JR, np.full(len(J2), lam), pen) for lam in scales]
        )
        np.testing.assert_allclose(ev[b] - ev[b, 1], dense - dense[1], rtol=1e-7, atol=1e-6)
    with pytest.raises(ValueError, match="Smoothness"):
        smoothing_evidence(pm, L.Loss((L.CoMTrajectory(1.0, 1e-3),)), batch, th, skeleton=mini)


def _segments_fixed(mini, recovery, seed):
    """Two trials, a map with the segments fixed, and random ML-force coefficients."""
    _, trials = recovery
    batch, _, th0 = _dyn_setup(mini, trials[:2])
    pm = PM.param_map(mini, masses=False, com=False, ntrial=2, ncontact=2, nbasis=batch.nbasis)
    th = pm.init(mini, th0["trial"]["com0"], th0["trial"]["vcom0"])
    rng = np.random.default_rng(seed)
    th["trial"]["ml"] = jnp.asarray(rng.standard_normal(th["trial"]["ml"].shape))
    return batch, pm, th


def _dense_evidence(Jd, y, J2, JR, w, pen):
    """Dense Gaussian restricted log likelihood of data y = Jd theta + e (e ~ N(0, I)), with
    the prior precision J2^T diag(w) J2 + JR^T JR on the penalised coefficients ``pen`` and
    a flat prior on the others."""
    X, Z = Jd[:, ~pen], Jd[:, pen]
    P = ((J2 * w[:, None]).T @ J2 + JR.T @ JR)[np.ix_(pen, pen)]
    S = np.eye(len(y)) + Z @ np.linalg.solve(P, Z.T)
    Si = np.linalg.inv(S)
    XSX = X.T @ Si @ X
    proj = Si - Si @ X @ np.linalg.solve(XSX, X.T @ Si)
    return -0.5 * y @ proj @ y - 0.5 * np.linalg.slogdet(S)[1] - 0.5 * np.linalg.slogdet(XSX)[1]


def test_select_smoothing_by_knot_group_maximises_the_restricted_likelihood(mini, recovery):
    # two smoothing scales per trial (knots near contact changes and the rest): one group
    # gives the grid maximum of smoothing_evidence; two groups reach an evidence at least as
    # high, and its gain over the common scale equals that of the dense restricted likelihood
    # with the second differences scaled row by row; the batch's per-knot smooth_scale enters
    # the Smoothness rows as that scaling
    from jaxbio.identification.evidence import select_smoothing, smoothing_evidence
    from jaxbio.identification.fit import Problem, make_flat

    batch, pm, th = _segments_fixed(mini, recovery, seed=4)
    loss = L.Loss((L.CoMTrajectory(1.0, 1e-3), L.RootResidual(1.0, 5.0, 1.0), L.Smoothness()))
    C, K = batch.ncontact, batch.nbasis
    scales = 10.0 ** np.linspace(-2, 3, 11)
    one, ev1 = select_smoothing(
        pm, loss, batch, th, skeleton=mini, groups=np.zeros((2, K - 2), int), scales=scales
    )
    _, ev = smoothing_evidence(pm, loss, batch, th, skeleton=mini, scales=scales)
    np.testing.assert_allclose(one[:, 0], scales[np.argmax(ev, axis=1)])
    np.testing.assert_allclose(ev1, ev.max(axis=1), rtol=1e-12)
    groups = np.zeros((2, K - 2), int)
    groups[:, : (K - 2) // 3] = 1
    two, ev2 = select_smoothing(pm, loss, batch, th, skeleton=mini, groups=groups, scales=scales)
    assert two.shape == (2, 2) and np.all(ev2 >= ev1 - 1e-9)
    flat = make_flat(th, 2)
    g, t = flat.split(th)
    rt, _, _, Jtt, _ = Problem(pm, loss, mini, batch, flat).jacobians(g, t)
    rt, Jtt, t = np.asarray(rt), np.asarray(Jtt), np.asarray(t)
    n_s = C * (K - 2) + C * K
    for b in range(2):
        c = rt[b] - Jtt[b] @ t[b]
        nd = len(c) - n_s
        Jd, y = Jtt[b][:nd], -c[:nd]
        J2, JR = Jtt[b][nd : nd + C * (K - 2)], Jtt[b][nd + C * (K - 2) :]
        pen = np.abs(np.vstack([J2, JR])).sum(0) > 0
        rows = np.tile(groups[b], C)
        d2 = _dense_evidence(Jd, y, J2, JR, two[b][rows], pen)
        d1 = _dense_evidence(Jd, y, J2, JR, np.full(len(rows), one[b, 0]), pen)
        # (the dense inverse of the data covariance resolves the difference to ~1e-6)
        np.testing.assert_allclose(ev2[b] - ev1[b], d2 - d1, rtol=1e-5, atol=1e-5)
    # per-knot smooth_scale = the group scales row by row
    row_scale = np.take_along_axis(two, groups, axis=1)
    b2 = eqx.tree_at(
        lambda x: x.smooth_scale, batch, jnp.asarray(row_scale), is_leaf=lambda x: x is None
    )
    r_rows = Problem(pm, loss, mini, b2, flat).jacobians(g, jnp.asarray(t))[0]
    s0, _ = loss.trial_row_layout(pm, mini, th, batch)["smoothness"]
    got = np.asarray(r_rows)[:, s0 : s0 + C * (K - 2)]
    base = rt[:, s0 : s0 + C * (K - 2)]
    np.testing.assert_allclose(got, base * np.sqrt(np.tile(row_scale, (1, C))), rtol=1e-12)
    with pytest.raises(ValueError, match="groups"):
        select_smoothing(pm, loss, batch, th, skeleton=mini, groups=np.zeros((2, 3), int))


def test_transition_knots_mark_the_knots_near_contact_changes():
    t = np.arange(0, 1.0, 0.01)
    contact = np.ones((len(t), 2))
    contact[50:, 1] = 0.0  # take-off of the second contact between 0.49 and 0.50 s
    basis = L.refined_bspline_basis(t, 0.1)[None]
    rows = L.transition_knots([{"time": t, "contact": contact}], basis, 0.15)
    peaks = t[np.argmax(basis[0], axis=0)][1:-1]
    np.testing.assert_array_equal(rows[0], (np.abs(peaks - 0.495) <= 0.15).astype(int))
    assert 0 < rows.sum() < rows.size
    none = L.transition_knots([{"time": t, "contact": np.ones((len(t), 2))}], basis, 0.15)
    assert not none.any()


def test_two_step_covariance_is_the_implicit_derivative_of_the_re_estimate(mini, recovery):
    # the per-trial re-estimate with the segments held at g moves by D dg when g moves by dg;
    # two_step_trial_cov with Cov(g) = e_i e_i^T returns D e_i (D e_i)^T, compared here with
    # the finite difference of the re-estimate (residuals affine in t: two Gauss-Newton steps
    # solve it)
    from jaxbio.identification.fit import Problem, make_flat
    from jaxbio.identification.uncertainty import two_step_trial_cov

    _, trials = recovery
    batch, pm, th0 = _dyn_setup(mini, trials[:2], inertia="scale")
    loss = L.Loss((L.CoMTrajectory(1.0, 1e-3), L.RootResidual(1.0, 5.0, 1.0), L.Smoothness()))
    flat = make_flat(th0, 2)
    g0, t0 = flat.split(th0)

    def re_estimate(g):
        t = t0
        for _ in range(2):
            rt, _, _, Jtt, _ = Problem(pm, loss, mini, batch, flat).jacobians(g, t)
            step = jnp.stack(
                [jnp.linalg.solve(Jtt[b].T @ Jtt[b], Jtt[b].T @ rt[b]) for b in range(2)]
            )
            t = t - step
        return np.asarray(t)

    t_star = re_estimate(g0)
    theta = flat.join(g0, jnp.asarray(t_star))
    rng = np.random.default_rng(5)
    for i in rng.choice(flat.n_g, size=3, replace=False):
        e = np.zeros(flat.n_g)
        e[i] = 1.0
        added = two_step_trial_cov(pm, loss, batch, theta, np.outer(e, e), skeleton=mini)
        h = 1e-5
        fd = (re_estimate(g0 + h * e) - re_estimate(g0 - h * e)) / (2 * h)
        for b in range(2):
            # (Gauss-Newton: the residuals times their cross-curvature in (t, g) are left
            # out, which these small residuals make a ~1e-4 relative effect)
            np.testing.assert_allclose(added[b], np.outer(fd[b], fd[b]), rtol=1e-3, atol=1e-9)
        assert np.abs(fd).max() > 1e-6  # the segments do move the re-estimate
    with pytest.raises(ValueError, match="global_cov"):
        two_step_trial_cov(pm, loss, batch, theta, np.eye(2), skeleton=mini)
