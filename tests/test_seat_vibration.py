"""Line muscles, joint forces with muscles, and the whole-body vibration study."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbio import templates
from jaxbio.config import ConfigError, load_study_config
from jaxbio.kinematics import body_jacobian, forward_kinematics
from jaxbio.muscles import (
    LineMuscles,
    contact_actuators,
    contact_forces,
    joint_actuators,
    point_wrenches,
    subtree_wrenches,
)
from jaxbio.studies import seat_vibration as sv

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "seat_vibration.toml"


@pytest.fixture(scope="module")
def skel():
    return templates.whole_body_model(75.0, 1.75)


@pytest.fixture(scope="module")
def pose(skel):
    rng = np.random.default_rng(3)
    q = np.zeros(skel.nq)
    q[0:3] = [0.1, -0.2, 1.0]
    u = rng.normal(size=4)
    q[3:7] = u / np.linalg.norm(u)
    q[7:] = rng.normal(0.0, 0.3, skel.nq - 7)
    return q


@pytest.fixture(scope="module")
def muscles(skel):
    return LineMuscles.from_paths(
        skel,
        {
            "back": (
                1000.0,
                [
                    ("pelvis", (-0.07, 0.04, 0.07)),
                    ("abdomen", (-0.07, 0.035, 0.1)),
                    ("thorax", (-0.08, 0.04, 0.1)),
                ],
            ),
            "psoas": (
                800.0,
                [
                    ("abdomen", (-0.02, 0.03, 0.05)),
                    ("pelvis", (0.04, 0.07, 0.0)),
                    ("l_thigh", (-0.01, -0.02, -0.06)),
                ],
            ),
            "arm": (300.0, [("thorax", (0.0, -0.15, 0.2)), ("r_forearm", (0.0, 0.0, -0.05))]),
        },
    )


def test_line_muscle_moment_arms_are_minus_the_length_derivative(skel, pose, muscles):
    R = np.asarray(jax.jit(lambda q: muscles.moment_arms(skel, q))(jnp.asarray(pose)))
    lengths = jax.jit(lambda q: muscles.lengths(skel, q))
    L = lambda q: np.asarray(lengths(jnp.asarray(q)))  # noqa: E731
    h = 1e-6
    # root translations (qvel 0..2 = qpos 0..2) and every hinge (qvel k = qpos k + 1)
    for v, p in [(0, 0), (1, 1), (2, 2)] + [(k, k + 1) for k in range(6, skel.nv)]:
        e = np.zeros(skel.nq)
        e[p] = h
        fd = -(L(pose + e) - L(pose - e)) / (2 * h)
        np.testing.assert_allclose(R[:, v], fd, atol=1e-8, err_msg=skel.dof_names[v])
    assert np.abs(R[0, skel.dof_names.index("lumbar_flex")]) > 0.03  # the back muscle acts
    np.testing.assert_allclose(R[2, 6 : skel.dof_names.index("r_shoulder_flex")], 0.0, atol=1e-12)


def test_line_muscle_forces_are_internal_and_give_R_transpose_t(skel, pose, muscles):
    q = jnp.asarray(pose)
    t = jnp.array([300.0, 500.0, 120.0])
    F, M = muscles.body_wrenches(skel, q, t)
    kin = forward_kinematics(skel, q)
    np.testing.assert_allclose(np.asarray(F).sum(0), 0.0, atol=1e-10)
    # net moment about the world origin vanishes too (pairs along one line)
    Mw = np.asarray(M) + np.cross(np.asarray(kin.position), np.asarray(F))
    np.testing.assert_allclose(Mw.sum(0), 0.0, atol=1e-10)
    tau = np.zeros(skel.nv)
    for b in range(skel.nbody):
        Jw, Jv = body_jacobian(skel, q, b)
        tau += np.asarray(Jv.T @ F[b] + Jw.T @ M[b])
    R = np.asarray(muscles.moment_arms(skel, q))
    np.testing.assert_allclose(tau, R.T @ np.asarray(t), atol=1e-10)
    np.testing.assert_allclose(tau[:6], 0.0, atol=1e-10)  # no generalised force on the root


def test_subtree_wrenches_match_a_direct_sum(skel, pose):
    q = jnp.asarray(pose)
    rng = np.random.default_rng(0)
    F, M = rng.normal(size=(skel.nbody, 3)), rng.normal(size=(skel.nbody, 3))
    Fs, Ms = (np.asarray(x) for x in subtree_wrenches(skel, q, jnp.asarray(F), jnp.asarray(M)))
    p = np.asarray(forward_kinematics(skel, q).position)
    for i in range(skel.nbody):
        sub = [b for b in range(skel.nbody) if _ancestor(skel, i, b)]
        np.testing.assert_allclose(Fs[i], F[sub].sum(0), atol=1e-12)
        direct = sum(M[b] + np.cross(p[b] - p[i], F[b]) for b in sub)
        np.testing.assert_allclose(Ms[i], direct, atol=1e-12)


def _ancestor(skel, i, b):
    while b >= 0:
        if b == i:
            return True
        b = skel.parent[b]
    return False


def test_point_wrenches_and_contact_forces(skel, pose):
    q = jnp.asarray(pose)
    pts = [("r_foot", (0.05, 0.0, -0.07)), ("pelvis", (0.0, 0.06, -0.09))]
    n = np.array([0.0, np.sin(0.2), np.cos(0.2)])
    Rc, _ = contact_actuators(skel, q, pts, mu=0.6, normal=n)
    e = np.array([10.0, 0.0, 3.0, 1.0, 5.0, 5.0, 0.0, 2.0])
    f, x, bodies = contact_forces(skel, q, pts, jnp.asarray(e), mu=0.6, normal=jnp.asarray(n))
    F, M = point_wrenches(skel, q, bodies, x, f)
    tau = np.zeros(skel.nv)
    for b in set(bodies):
        Jw, Jv = body_jacobian(skel, q, b)
        tau += np.asarray(Jv.T @ F[b] + Jw.T @ M[b])
    np.testing.assert_allclose(tau, Rc[0].T @ e, atol=1e-10)
    # every force lies in its friction cone around the normal
    fn = np.asarray(f) @ n
    ft = np.linalg.norm(np.asarray(f) - fn[:, None] * n, axis=1)
    assert np.all(fn > 0) and np.all(ft <= 0.6 * fn + 1e-12)
    with pytest.raises(ValueError, match="`normal` must be"):
        contact_actuators(skel, q, pts, normal=np.zeros((3, 3)))


def test_line_muscle_and_joint_actuator_errors_are_named(skel):
    with pytest.raises(ValueError, match="unknown body 'spine'"):
        LineMuscles.from_paths(skel, {"m": (100.0, [("spine", (0, 0, 0)), ("pelvis", (0, 0, 0))])})
    with pytest.raises(ValueError, match="two points or more"):
        LineMuscles.from_paths(skel, {"m": (100.0, [("pelvis", (0, 0, 0))])})
    with pytest.raises(ValueError, match="strength must be > 0"):
        LineMuscles.from_paths(skel, {"m": (0.0, [("pelvis", (0, 0, 0)), ("thorax", (0, 0, 0))])})
    with pytest.raises(ValueError, match="unknown coordinate 'knee'"):
        joint_actuators(skel, {"knee": 10.0})
    R, N, names = joint_actuators(skel, {"r_knee_flex": 100.0})
    k = skel.dof_names.index("r_knee_flex")
    assert names == ("r_knee_flex+", "r_knee_flex-") and list(N) == [100.0, 100.0]
    assert R[0, k] == 1.0 and R[1, k] == -1.0 and np.count_nonzero(R) == 2


# ---------------------------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------------------------


def _cfg(*overrides):
    return load_study_config(CONFIG, overrides=list(overrides)).data


def test_rocking_motion_is_consistent_and_keeps_the_head_upright(skel):
    cfg = _cfg()
    q0 = sv.seated_pose(skel, cfg["posture"])
    f, A = 1.0, 0.1
    t = np.linspace(0.0, 1.0, 9)
    kw = dict(
        seat_height_offset=np.array([0.0, 0.0, 0.09]),
        pivot=np.array([0.0, 0.0, -1.1]),
        shares=(0.4, 0.4, 0.2),
    )

    def motion(tt):
        a, ad, add = sv.sine_rocking(A, f, tt)
        return sv.rocking_motion(skel, q0, theta=a, theta_d=ad, theta_dd=add, **kw)

    th, q, qd, qdd = motion(t)
    np.testing.assert_allclose(th, A * np.sin(2 * np.pi * f * t), atol=1e-15)
    h = 1e-5
    _, qm, qdm, _ = motion(t - h)
    _, qp, qdp, _ = motion(t + h)
    fk = jax.jit(jax.vmap(lambda a, b, c: forward_kinematics(skel, a, b, c)))
    kin, km, kp = fk(q, qd, qdd), fk(qm, qdm, qdd), fk(qp, qdp, qdd)
    # body velocities against differences of positions, accelerations against differences of
    # velocities (every body: the angular rates enter through the lever arms)
    np.testing.assert_allclose(
        kin.linear_velocity, (kp.position - km.position) / (2 * h), atol=1e-8
    )
    np.testing.assert_allclose(
        kin.linear_acceleration, (kp.linear_velocity - km.linear_velocity) / (2 * h), atol=1e-6
    )
    np.testing.assert_allclose(
        kin.angular_acceleration,
        (kp.angular_velocity - km.angular_velocity) / (2 * h),
        atol=1e-6,
    )
    # the pelvis turns with the seat; the head stays upright
    R = np.asarray(kin.rotation)
    np.testing.assert_allclose(
        R[:, skel.body_index("head")], np.tile(np.eye(3), (len(t), 1, 1)), atol=1e-14
    )
    c, s = np.cos(th), np.sin(th)
    o, z = np.ones_like(c), np.zeros_like(c)
    Rx = np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], 1)
    np.testing.assert_allclose(R[:, skel.body_index("pelvis")], Rx, atol=1e-14)


@pytest.fixture(scope="module")
def cycle(skel):
    cfg = _cfg("vibration.rate_hz=20.0", "seat.friction=1.0")
    return cfg, sv.analyse(skel, cfg)


def test_recruitment_balances_the_body_and_is_mirror_symmetric(skel, cycle):
    cfg, res = cycle
    s = res.summary
    assert s["balanced"] and s["root_unbalanced_force_N_max"] < 1.0
    assert s["kkt_max"] < 1e-6
    # half a period later the seat angle is mirrored, and so is everything else
    T = len(res.time)
    half = (T - 1) // 2
    np.testing.assert_allclose(res.theta[half:], -res.theta[: T - half], atol=1e-12)
    np.testing.assert_allclose(
        res.lumbar_force[half:, 2], res.lumbar_force[: T - half, 2], rtol=1e-6
    )
    np.testing.assert_allclose(
        res.lumbar_force[half:, 1], -res.lumbar_force[: T - half, 1], rtol=1e-6, atol=1e-6
    )
    names = res.muscle_names
    left = [names.index(n) for n in names if n.startswith("l_")]
    right = [names.index("r_" + names[k][2:]) for k in left]
    np.testing.assert_allclose(
        res.muscle_force[half:][:, left],
        res.muscle_force[: T - half][:, right],
        rtol=1e-5,
        atol=1e-4,
    )
    # the bone carries more than inverse dynamics' joint force: muscles compress the joint
    assert np.all(res.lumbar_force[:, 2] >= res.lumbar_force_no_muscles[:, 2] - 1e-6)
    assert 0.3 < s["head_acceleration_peak_g"] < 1.0


def test_minmax_recruitment_lowers_the_largest_activity(skel, cycle):
    cfg, poly = cycle
    mm = sv.analyse(skel, {**cfg, "recruitment": {**cfg["recruitment"], "criterion": "minmax"}})
    assert mm.balanced
    assert np.all(mm.activity_envelope <= poly.activity_envelope + 1e-3)
    assert np.max(mm.activity_envelope) < np.max(poly.activity_envelope) - 0.02


def test_static_upright_is_symmetric_and_the_lumbar_joint_carries_the_upper_body(skel, cycle):
    cfg, _ = cycle
    res = sv.analyse(skel, cfg, amplitude=0.0, armrests=False)
    names = res.muscle_names
    for n in names:
        if n.startswith("l_"):
            np.testing.assert_allclose(
                res.muscle_force[:, names.index(n)],
                res.muscle_force[:, names.index("r_" + n[2:])],
                rtol=1e-6,
                atol=1e-6,
            )
    np.testing.assert_allclose(res.head_acceleration_g, 0.0, atol=1e-12)
    np.testing.assert_allclose(res.lumbar_force[:, 1], 0.0, atol=1e-6)
    # without muscles the lumbar joint carries the weight of everything above it
    above = [b for b in range(skel.nbody) if _ancestor(skel, skel.body_index("abdomen"), b)]
    w = float(np.sum(np.asarray(skel.mass)[above])) * sv.G
    np.testing.assert_allclose(res.lumbar_force_no_muscles[:, 2], w, rtol=1e-9)


def test_balance_needs_the_friction_the_rocking_asks_for(skel):
    # With the seat pan and footrest alone (both normal to the seat), the supports can give a
    # lateral force of at most mu times their normal force. The root force of inverse
    # dynamics, in the seat frame, says what they must give; where its ratio exceeds mu the
    # body slides and the recruitment leaves an unbalanced force, elsewhere it need not.
    for f, mu in ((1.0, 0.5), (0.5, 0.5)):
        cfg = _cfg(
            f"vibration.rate_hz={20.0 * f}",  # 21 frames: one compiled program
            f"vibration.frequency_hz={f}",
            f"seat.friction={mu}",
            "seat.backrest=false",
            "seat.armrests=false",
        )
        res = sv.analyse(skel, cfg)
        F = res.root_force
        c, s = np.cos(res.theta), np.sin(res.theta)
        lateral = c * F[:, 1] + s * F[:, 2]  # along the seat's y axis
        normal = -s * F[:, 1] + c * F[:, 2]
        need = np.max(np.abs(lateral) / normal)
        if need > mu:
            assert not res.balanced
            # at least the excess over the friction cone is left unbalanced
            excess = np.max(np.abs(lateral) - mu * normal)
            assert res.summary["root_unbalanced_force_N_max"] > 0.5 * excess
        else:
            assert res.summary["root_unbalanced_force_N_max"] < 1.0
        assert (f == 1.0) == (need > mu)  # 0.55 at 1 Hz, 0.21 at 0.5 Hz (analytic estimate)


def test_a_recorded_seat_motion_gives_the_results_of_the_same_motion_in_closed_form(
    skel, cycle, tmp_path
):
    cfg, sine = cycle
    t = np.linspace(0.0, 1.0, 501)
    path = tmp_path / "seat.csv"
    rows = "\n".join(
        f"{a:.6f},{b:.10f},0"
        for a, b in zip(t, np.degrees(0.1 * np.sin(2 * np.pi * t)), strict=True)
    )
    path.write_text("time_s,roll_deg,unused\n" + rows + "\n")
    rec = _cfg(
        "vibration.rate_hz=20.0",
        "seat.friction=1.0",
        'vibration.source="file"',
        'vibration.path="seat.csv"',
        'vibration.angle_column="roll_deg"',
        "vibration.cutoff_hz=6.0",
    )
    res = sv.analyse(skel, rec, base_dir=tmp_path)
    assert len(res.time) == len(sine.time)
    inner = slice(3, -3)  # filter and one-sided differences at the ends
    np.testing.assert_allclose(res.theta, sine.theta, atol=2e-4)
    np.testing.assert_allclose(res.qdd[inner], sine.qdd[inner], rtol=0.03, atol=0.03)
    np.testing.assert_allclose(res.lumbar_force[inner, 2], sine.lumbar_force[inner, 2], rtol=0.03)
    # bad files are named with what is wrong
    bad = tmp_path / "bad.csv"
    bad.write_text("time,roll_rad\n0,0\n")
    with pytest.raises(ValueError, match="column 'time_s' not in the header"):
        sv.recorded_rocking(bad, 20.0)
    bad.write_text("time_s,roll_rad\n" + "\n".join(f"{k % 5},0" for k in range(10)) + "\n")
    with pytest.raises(ValueError, match="increase strictly"):
        sv.recorded_rocking(bad, 20.0)
    bad.write_text("time_s,roll_rad\n" + "\n".join(f"{k},nan" for k in range(10)) + "\n")
    with pytest.raises(ValueError, match="NaN"):
        sv.recorded_rocking(bad, 20.0)
    with pytest.raises(FileNotFoundError, match="not found"):
        sv.recorded_rocking(tmp_path / "missing.csv", 20.0)


def test_config_errors_are_named():
    with pytest.raises(ConfigError, match="compensation"):
        _cfg("posture.compensation=[0.8, 0.4, 0.2]")
    with pytest.raises(ConfigError, match="frequency_hz"):
        _cfg("vibration.frequency_hz=-1.0")
    with pytest.raises(ConfigError, match="armrest"):
        _cfg("seat.armrest=true")


def test_a_missing_motion_file_is_a_config_error(skel, tmp_path):
    cfg = _cfg('vibration.source="file"')
    with pytest.raises(ConfigError, match="vibration.path"):
        sv.analyse(skel, cfg)
    cfg = _cfg('vibration.source="file"', 'vibration.path="nowhere.csv"')
    with pytest.raises(ConfigError, match="not found"):
        sv.analyse(skel, cfg, base_dir=tmp_path)


def test_run_writes_the_outputs(tmp_path, skel):
    from jaxbio.studies import atomic_output_dir

    config = load_study_config(CONFIG, overrides=["vibration.rate_hz=20.0", "output.dpi=40"])
    out = tmp_path / "vib"
    with atomic_output_dir(out) as tmp:
        summary = sv.run(config, tmp)
    names = {p.name for p in out.iterdir()}
    assert {"summary.json", "timeseries.csv", "muscles.csv", "vibration.png"} <= names
    assert "timeseries_no_armrests.csv" in names
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["with_armrests"]["frames"] == 21
    data = np.loadtxt(out / "timeseries.csv", delimiter=",", skiprows=1)
    assert data.shape[0] == 21 and np.all(np.isfinite(data))
    assert "head acceleration" in sv.results_table(summary)
    assert jax.config.jax_enable_x64
