"""Synthetic standing trials simulated by MJX with foot-floor contact (identification ground
truth): the force-plate representation of MuJoCo's wrenches, the sampling, the configuration
checks, and (slow) the physics of a simulated trial against Newton's law."""

import numpy as np
import pytest

from jaxbio.identification.mjx_trials import _floor_wrench, _window_mean


def test_floor_wrench_is_the_same_wrench_with_its_cop_on_the_floor():
    rng = np.random.default_rng(3)
    f = rng.normal(size=(50, 2, 3)) * 100.0
    f[..., 2] = np.abs(f[..., 2]) + 10.0
    f[0, 1] = [5.0, -3.0, 0.0]  # unloaded: no vertical force
    p = rng.normal(size=(50, 2, 3))
    m = rng.normal(size=(50, 2, 3)) * 10.0
    for floor in (0.0, 0.05):
        cop, mo = _floor_wrench(f, p, m, floor)
        # the same moment about the origin
        np.testing.assert_allclose(
            np.cross(cop, f) + mo, np.cross(p, f) + m, rtol=0, atol=1e-9 * np.abs(m).max()
        )
        np.testing.assert_array_equal(cop[..., 2], floor)
        # where loaded, the moment about the CoP is a free moment about the vertical
        loaded = np.ones((50, 2), bool)
        loaded[0, 1] = False
        np.testing.assert_allclose(mo[loaded][:, :2], 0.0, atol=1e-9)
        # unloaded: the point is projected on the floor
        np.testing.assert_allclose(cop[0, 1, :2], p[0, 1, :2])


@pytest.mark.parametrize("dec", [1, 4, 5])
def test_window_mean_averages_over_one_sample_interval(dec):
    t = np.arange(200.0)
    x = np.stack([3.0 + 0.5 * t, np.sin(0.3 * t)], -1)[None]  # (1, T, 2)
    idx = np.arange(10, 190, dec)
    out = _window_mean(x, dec, idx)[0]
    # a linear signal is kept at the sample instants (a centred, normalised window)
    np.testing.assert_allclose(out[:, 0], x[0, idx, 0], rtol=1e-12)
    # the window is dec steps long: the mean of a sine over it is sinc-attenuated
    gain = np.sin(0.3 * dec / 2) / (dec * np.sin(0.3 / 2)) if dec % 2 else None
    if dec == 1:
        np.testing.assert_array_equal(out[:, 1], x[0, idx, 1])
    elif gain is not None:
        np.testing.assert_allclose(out[:, 1], gain * x[0, idx, 1], atol=1e-12)
    else:
        # trapezoid over dec steps: gain = sin(w dec / 2) cot(w / 2) / dec
        g = np.sin(0.3 * dec / 2) / np.tan(0.3 / 2) / dec
        np.testing.assert_allclose(out[:, 1], g * x[0, idx, 1], atol=1e-12)


def test_mjx_generator_refuses_what_it_cannot_simulate(tmp_path):
    from jaxbio.cli_identify import load_config
    from jaxbio.config import ConfigError

    cfg = tmp_path / "c.toml"
    cfg.write_text(
        'precision = "float32"\n'
        '[model]\nsource = "mjcf"\npath = "m.xml"\ncontact_bodies = ["r_foot"]\n'
        '[synthetic]\nenabled = true\ngenerator = "mjx"\ntrials = ["squat", "cmj", "gait"]\n'
    )
    with pytest.raises(ConfigError) as e:
        load_config(cfg)
    msg = str(e.value)
    assert "4 problems" in msg
    assert "synthetic.generator: 'mjx' needs model.source = 'template'" in msg
    assert "synthetic.trials:" in msg and "got cmj, gait" in msg
    assert "model.contact_bodies:" in msg and "precision:" in msg
    with pytest.raises(ConfigError, match="synthetic.generator"):
        cfg.write_text('[synthetic]\nenabled = true\ngenerator = "rk4"\n')
        load_config(cfg)


def test_simulate_checks_its_arguments():
    from jaxbio.identification import mjx_trials
    from jaxbio.identification import synthetic as syn
    from jaxbio.templates import foot_contact_spheres, whole_body_model

    skel = whole_body_model(70.0, 1.7, "male")
    contacts = foot_contact_spheres(skel)
    d = syn.TrialDesign("cmj", 1.0, np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3)),
                        np.zeros((2, skel.nq - 7)), [[], []])  # fmt: skip
    with pytest.raises(ValueError, match="standing trials"):
        mjx_trials.simulate(skel, [d], contacts=contacts)
    with pytest.raises(ValueError, match="empty"):
        mjx_trials.simulate(skel, [], contacts=contacts)
    d.name = "stand"
    with pytest.raises(ValueError, match=r"`rate` \(300.0 Hz\) must divide"):
        mjx_trials.simulate(skel, [d], contacts=contacts, rate=300.0)
    with pytest.raises(ValueError, match="no spheres on the contact bodies"):
        mjx_trials.simulate(skel, [d], contacts={"r_foot": contacts["r_foot"]})


@pytest.mark.slow
def test_simulated_standing_trial_obeys_newton_and_stands_on_its_feet():
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxbio.identification import mjx_trials
    from jaxbio.identification import synthetic as syn
    from jaxbio.identification.losses import integrate_com
    from jaxbio.kinematics import forward_kinematics
    from jaxbio.templates import foot_contact_spheres, whole_body_model

    base = whole_body_model(75.0, 1.75, "male")
    rng = np.random.default_rng(1)
    truth = syn.perturb(base, rng)
    design = syn.design("sway", base, rng)
    (tr,) = mjx_trials.simulate(
        truth.skeleton, [design], contacts=foot_contact_spheres(base), rate=250.0
    )
    ref = syn.simulate(truth.skeleton, [design], rate=250.0)[0]
    assert set(ref) <= set(tr)  # the keys of the kinematic generator, and diagnostics
    for k in ("q", "force", "cop", "moment", "markers", "com"):
        assert tr[k].shape == ref[k].shape and np.isfinite(tr[k]).all(), k
    mass = float(np.sum(np.asarray(truth.skeleton.mass)))
    F = tr["force"].sum(axis=1)
    # standing: both feet loaded all the time, the body weight carried on average
    assert (tr["contact"] == 1).all()
    assert abs(F[:, 2].mean() / (mass * 9.81) - 1.0) < 0.01
    # MuJoCo's constraint solver stops short of its optimum with stiff elliptic contacts; the
    # recorded loads and kinematics still agree far below the force noise (2 N)
    assert tr["mjx"]["constraint_solver_residual_max"] < 1e-3
    assert tr["mjx"]["tracking_error_max_deg"] < 10.0
    # planted: the feet stay where they stand (soft contacts: sub-millimetre creep)
    assert tr["mjx"]["feet_ik_residual_max"] < 1e-9
    assert tr["mjx"]["feet_motion_max_m"] < 0.003
    # the medial-lateral force is the body's: the sway moves the CoM sideways
    assert np.abs(F[:, 1]).max() > 30.0
    # Newton: the CoM integrated from the recorded forces (the identification's integrator)
    # follows the CoM of the recorded kinematics, up to the initial position and velocity
    h = tr["time"][1]
    acc = F / mass + np.asarray(truth.skeleton.gravity)
    c = np.asarray(integrate_com(jnp.asarray(acc), jnp.zeros(3), jnp.zeros(3), h))
    A = np.stack([np.ones_like(tr["time"]), tr["time"]], 1)
    res = tr["com"] - c
    res -= A @ np.linalg.lstsq(A, res, rcond=None)[0]
    assert np.abs(res).max() < 5e-5, np.abs(res).max(axis=0)
    # the CoP of each foot lies within the hull of its contact spheres (on the floor)
    for j, b in enumerate(("r_foot", "l_foot")):
        i = truth.skeleton.body_index(b)
        pts = foot_contact_spheres(base)[b]
        for k in range(0, len(tr["time"]), 50):
            kin = forward_kinematics(truth.skeleton, jnp.asarray(tr["q"][k]))
            w = (np.asarray(kin.rotation[i]) @ pts.T).T + np.asarray(kin.position[i])
            lo, hi = w[:, :2].min(0) - 0.005, w[:, :2].max(0) + 0.005
            assert (lo <= tr["cop"][k, j, :2]).all() and (tr["cop"][k, j, :2] <= hi).all()


def test_smooth_shift_moves_the_cart_table_cop_by_the_asked_amount():
    from jaxbio.identification.mjx_trials import _smooth_shift

    h, a = 1e-3, 0.09
    t = np.arange(0.0, 2.0, h)
    dp = np.stack([np.where((t > 0.8) & (t < 1.1), 0.02, 0.0), 0.01 * np.sin(3 * t)], 1)
    dc = _smooth_shift(dp, a, h)
    # (1 - a d2/dt2) dc = dp in the interior, zero slope at the ends
    d2 = (dc[2:] - 2 * dc[1:-1] + dc[:-2]) / h**2
    np.testing.assert_allclose(dc[1:-1] - a * d2, dp[1:-1], atol=1e-12)
    np.testing.assert_allclose(dc[1] - dc[0], 0.0, atol=1e-3 * h)
    # a low-pass of dp: bounded by it, and the step spread over ~sqrt(a) = 0.3 s
    assert np.abs(dc[:, 0]).max() < 0.02 and dc[int(0.6 / h), 0] > 0.002


def test_lead_in_starts_at_rest_and_meets_the_motion_smoothly():
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxbio import spatial as sp
    from jaxbio.identification.mjx_trials import _lead_in

    dt, T, ns, nl = 1e-4, 40, 3000, 1800  # a fine step: central differences to ~1e-6
    rng = np.random.default_rng(0)
    nv = 6 + 3
    qd = np.repeat(rng.normal(size=(2, 1, nv)), T, 1)
    qdd = np.repeat(rng.normal(size=(2, 1, nv)) * 3, T, 1)
    quat = rng.normal(size=(2, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    q = np.concatenate([rng.normal(size=(2, 3)), quat, rng.normal(size=(2, 3))], -1)[
        :, None
    ].repeat(T, 1)
    qo, qdo, qddo = _lead_in(q, qd, qdd, ns, nl, dt)
    assert qo.shape == (2, ns + T, 10) and qdo.shape == qddo.shape == (2, ns + T, nv)
    np.testing.assert_array_equal(qo[:, ns:], q)
    # at rest while held, then moving; unit quaternions throughout
    np.testing.assert_array_equal(qdo[:, : ns - nl], 0.0)
    np.testing.assert_array_equal(qo[:, 0], qo[:, ns - nl - 1])
    np.testing.assert_allclose(np.linalg.norm(qo[..., 3:7], axis=-1), 1.0, atol=1e-12)
    # velocities and accelerations are the derivatives of the lead-in (central differences),
    # continuous into the motion's first frame
    lead = slice(ns - nl, ns + 1)
    x = qo[:, lead]
    for cols_q, cols_v in ((slice(0, 3), slice(0, 3)), (slice(7, 10), slice(6, 9))):
        fd = (x[:, 2:, cols_q] - x[:, :-2, cols_q]) / (2 * dt)
        np.testing.assert_allclose(fd, qdo[:, lead][:, 1:-1, cols_v], atol=1e-6)
        fd2 = (qdo[:, lead][:, 2:, cols_v] - qdo[:, lead][:, :-2, cols_v]) / (2 * dt)
        np.testing.assert_allclose(fd2, qddo[:, lead][:, 1:-1, cols_v], atol=1e-4)
    # the root's body-frame angular velocity is the rate of its orientation:
    # q(t - dt)^-1 q(t + dt) = (1, omega dt) to first order
    k = ns - nl // 2
    conj = np.array([1.0, -1.0, -1.0, -1.0])
    dq = np.asarray(sp.quat_multiply(conj * qo[0, k - 1, 3:7], qo[0, k + 1, 3:7]))
    np.testing.assert_allclose(2 * dq[1:] / (2 * dt), qdo[0, k, 3:6], rtol=1e-4, atol=1e-6)


def test_second_difference_ignores_the_padding_after_a_trial():
    from jaxbio.identification.mjx_trials import _second_difference

    h = 1e-3
    t = np.arange(300) * h
    x = np.stack([np.sin(5 * t), np.sin(5 * t)], 0)[..., None]  # (2, T, 1)
    x[1, 200:] = x[1, 199]  # the second trial is 200 frames, padded with its last pose
    d1, d2 = _second_difference(x, h, [300, 200])
    exact2 = -25 * np.sin(5 * t)
    np.testing.assert_allclose(d2[0, 1:-1, 0], exact2[1:-1], atol=1e-4)
    # the last frame of the short trial carries no kink from the padding
    np.testing.assert_allclose(d2[1, :199, 0], d2[0, :199, 0], atol=1e-12)
    np.testing.assert_allclose(d2[1, 199, 0], exact2[199], atol=0.1)
    # (taken as 300 frames, the padding's kink would be an acceleration of ~1e3)
    assert abs(_second_difference(x, h)[1][1, 199, 0]) > 1e3
    np.testing.assert_array_equal(d1[1, 200:], 0.0)
    np.testing.assert_array_equal(d2[1, 200:], 0.0)


@pytest.mark.slow
def test_identify_on_an_mjx_trial_end_to_end(tmp_path):
    import json

    from jaxbio.cli import main

    cfg = tmp_path / "mjx.toml"
    cfg.write_text(
        'precision = "float64"\n'
        '[model]\nsource = "template"\nbody_mass = 70.0\nstature = 1.70\nmarkers = "auto"\n'
        'contact_bodies = ["r_foot", "l_foot"]\n'
        '[synthetic]\nenabled = true\ngenerator = "mjx"\nseed = 2\ntrials = ["stand"]\n'
        "rate = 250.0\n"
        "[kinematics]\njoint_centres = false\n"
        "[identify]\nestimate_ml = true\n"
        '[optimiser]\nname = "lm"\nsteps = 6\n'
        "[output]\nplots = false\n"
    )
    out = tmp_path / "out"
    assert main(["identify", str(cfg), "--out", str(out), "-q"]) == 0
    s = json.loads((out / "summary.json").read_text())
    (sim,) = s["mjx_simulation"]
    assert sim["trial"] == "stand" and sim["feet_motion_max_m"] < 0.003
    assert sim["tracking_error_max_deg"] < 5.0
    (ml,) = s["ml_force"]
    assert ml["reference"] == "true_force" and ml["also"]["reference"].startswith("true force")
    # the standing trial's ML force is estimated to within a fifth of its peak, inside its SE
    assert ml["also"]["rms_pct_of_peak"] < 20.0 and ml["within_2se"] > 0.8
