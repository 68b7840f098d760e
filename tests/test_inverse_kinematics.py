import jax

jax.config.update("jax_enable_x64", True)

from pathlib import Path  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.optimize  # noqa: E402

from jaxbio.inverse_kinematics import (  # noqa: E402
    CoordinateTasks,
    ik_frame,
    inverse_kinematics,
    marker_errors,
    retract,
)
from jaxbio.joints import Ball, Free, Hinge, Slide  # noqa: E402
from jaxbio.kinematics import forward_kinematics, marker_positions  # noqa: E402
from jaxbio.skeleton import Skeleton  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
Y = np.array([0.0, 1.0, 0.0])

# 12 markers, three per body, none collinear with a joint axis
MARKER_POS = np.array(
    [
        [0.1, 0.1, 0.0], [0.1, -0.1, 0.0], [-0.1, 0.0, 0.05],
        [0.05, 0.02, -0.1], [0.0, 0.05, -0.3], [-0.04, 0.0, -0.2],
        [0.05, 0.0, -0.1], [0.0, 0.04, -0.3], [-0.03, -0.02, -0.2],
        [0.1, 0.0, -0.02], [0.15, 0.03, -0.05], [-0.05, 0.0, -0.05],
    ]
)  # fmt: skip
MARKER_BODY = (0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3)
N3D = 6  # frames of the 3d tests (one shape, so the solver compiles once per variant)


def leg(kind="3d"):
    """Pelvis-thigh-shank-foot chain.

    "3d": free root, ball hip, hinge knee/ankle, slide at the ankle (nq 14, nv 12).
    "planar": slides x/z + hinge root, hinge hip/knee/ankle (all scalar coordinates).
    """
    if kind == "3d":
        root = [Free("root")]
        hip = [Ball("hip", np.zeros(3))]
    else:
        root = [
            Slide("tx", np.array([1.0, 0, 0]), np.zeros(3)),
            Slide("tz", np.array([0, 0, 1.0]), np.zeros(3)),
            Hinge("tilt", Y, np.zeros(3)),
        ]
        hip = [Hinge("hip", Y, np.zeros(3))]
    joints = tuple(root + hip) + (
        Hinge("knee", Y, np.zeros(3)),
        Hinge("ankle", Y, np.zeros(3)),
        Slide("ankle_slide", np.array([0, 0, 1.0]), np.zeros(3)),
    )
    jb = (0,) * len(root) + (1, 2, 3, 3)
    nb = 4
    return Skeleton(
        ("pelvis", "thigh", "shank", "foot"), (-1, 0, 1, 2), joints, jb,
        np.ones(nb), np.zeros((nb, 3)), np.tile(np.eye(3) * 0.01, (nb, 1, 1)),
        np.array([[0, 0, 1.0], [0, 0.1, -0.05], [0, 0, -0.4], [0, 0, -0.4]]),
        np.tile([1.0, 0, 0, 0], (nb, 1)),
        tuple(f"m{i}" for i in range(12)), MARKER_BODY, MARKER_POS,
    )  # fmt: skip


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def random_q3d(rng, n, smooth=False):
    """Random 3d-leg poses; with ``smooth`` a trajectory (small changes from frame to frame)."""
    a = rng.normal(size=(4, 12))
    qs = []
    for t in range(n):
        z = np.sin(0.3 * t + a[0]) * a[1] if smooth else rng.normal(size=12)
        root_quat = unit([1.0, *(0.3 * z[0:3])])
        hip = unit([1.0, *(0.3 * z[3:6])])
        pos = np.array([0.0, 0.0, 1.0]) + 0.2 * z[6:9]
        rest = [-0.5 + 0.2 * z[9], 0.2 * z[10], 0.01 * z[11]]
        qs.append(np.concatenate([pos, root_quat, hip, rest]))
    return np.array(qs)


def synth(skel, q):
    return np.array(jax.vmap(lambda qq: marker_positions(skel, qq))(jnp.asarray(q)))


def same_pose_3d(q1, q2):
    """Max difference of two 3d-leg configurations (quaternions compared up to sign)."""
    q1, q2 = np.asarray(q1), np.asarray(q2)
    out = np.abs(q1[..., :3] - q2[..., :3]).max()
    for a, b in ((3, 7), (7, 11)):
        dot = np.abs((q1[..., a:b] * q2[..., a:b]).sum(-1))
        out = max(out, np.abs(1 - dot).max())
    return max(out, np.abs(q1[..., 11:] - q2[..., 11:]).max())


def opensim_objective(skel, q, targets, weights, cvalue=None, cweight=None):
    """OpenSim's IK goal written out directly (Simbody Markers + QValue goals)."""
    x = marker_positions(skel, q)
    present = jnp.isfinite(targets).all(-1) & (weights > 0)
    w = jnp.where(present, weights, 0.0)
    d2 = jnp.where(present, ((x - jnp.nan_to_num(targets)) ** 2).sum(-1), 0.0)
    f = (w * d2).sum() / (2 * w.sum())
    if cweight is not None:
        f = f + 0.5 * (cweight * (q - cvalue) ** 2).sum()
    return f


# ---------------------------------------------------------------------------------------------
# tangent space


def test_retract_is_identity_at_zero_and_keeps_unit_quaternions():
    skel = leg()
    rng = np.random.default_rng(1)
    q = jnp.asarray(random_q3d(rng, 1)[0])
    np.testing.assert_allclose(retract(skel, q, jnp.zeros(skel.nv)), q, atol=1e-15)
    q2 = retract(skel, q, jnp.asarray(rng.normal(size=skel.nv)))
    np.testing.assert_allclose(np.linalg.norm(q2[3:7]), 1.0, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(q2[7:11]), 1.0, atol=1e-14)


@pytest.mark.slow  # ~10 s; the geometric Jacobian is checked against mj_jac in test_kinematics
def test_tangent_jacobian_equals_velocity_recursion():
    # d x(retract(q, dv)) / d dv must be the marker velocity per unit qd: v_b + w_b x (x - p_b)
    skel = leg()
    q = jnp.asarray(random_q3d(np.random.default_rng(2), 1)[0])
    J = jax.jit(jax.jacfwd(lambda dv: marker_positions(skel, retract(skel, q, dv))))(
        jnp.zeros(skel.nv)
    )
    idx = np.asarray(skel.marker_body)

    @jax.jit
    def velocity(qd):
        kin = forward_kinematics(skel, q, qd)
        x = marker_positions(skel, q)
        p = kin.position[idx]
        return kin.linear_velocity[idx] + jnp.cross(kin.angular_velocity[idx], x - p)

    V = jax.vmap(velocity, out_axes=2)(jnp.eye(skel.nv))
    np.testing.assert_allclose(J, V, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# exact recovery


@pytest.mark.parametrize("warm", [pytest.param(True, marks=pytest.mark.slow), False])
def test_recovers_known_q_from_noise_free_markers(warm):
    skel = leg()
    q_true = random_q3d(np.random.default_rng(3), N3D, smooth=warm)
    res = inverse_kinematics(skel, synth(skel, q_true), np.ones(12), warm_start=warm, throw=True)
    assert same_pose_3d(res.q, q_true) < 1e-10
    assert float(np.max(res.marker_rms)) < 1e-10
    assert bool(np.all(res.converged))


def test_missing_marker_is_ignored_not_zero():
    skel = leg()
    q_true = random_q3d(np.random.default_rng(4), N3D, smooth=True)
    m = synth(skel, q_true)
    m[1:4, 5] = np.nan  # thigh marker missing in three frames
    m[2, 9] = np.nan  # and a foot marker in one
    res = inverse_kinematics(skel, m, np.ones(12), throw=True)
    assert same_pose_3d(res.q, q_true) < 1e-10
    assert np.isnan(np.asarray(res.marker_error)[1:4, 5]).all()
    assert np.isfinite(np.asarray(res.marker_rms)).all()
    # with noise the NaN frames must equal the same problem with that marker's weight set to 0
    noisy = m + 0.005 * np.random.default_rng(5).normal(size=m.shape)
    w = np.ones((N3D, 12))
    w[1:4, 5] = 0.0
    w[2, 9] = 0.0
    a = inverse_kinematics(skel, noisy, np.ones(12), warm_start=False, tol=1e-12)
    b = inverse_kinematics(skel, np.nan_to_num(noisy), w, warm_start=False, tol=1e-12)
    assert same_pose_3d(a.q, b.q) < 1e-9


def test_ik_frame_matches_trajectory_solver_and_jits():
    skel = leg()
    q_true = random_q3d(np.random.default_rng(6), 1)[0]
    m = synth(skel, q_true[None])[0]
    f = jax.jit(lambda mm, q0: ik_frame(skel, mm, jnp.ones(12), q0, init="root", max_iter=80))
    res = f(jnp.asarray(m), skel.neutral_q())
    assert same_pose_3d(res.q, q_true) < 1e-10
    assert bool(res.converged)
    d, rms, mx = marker_errors(skel, res.q, jnp.asarray(m))
    assert float(rms) < 1e-10 and float(mx) < 1e-10


# ---------------------------------------------------------------------------------------------
# objective, limits, locks, coordinate tasks: against scipy on the written-out objective


def noisy_planar(n=3, seed=7):
    skel = leg("planar")
    rng = np.random.default_rng(seed)
    q = np.column_stack(
        [0.1 * rng.normal(size=n), 1 + 0.1 * rng.normal(size=n), 0.2 * rng.normal(size=n),
         0.3 + 0.2 * rng.normal(size=n), -0.8 + 0.2 * rng.normal(size=n),
         0.2 * rng.normal(size=n), 0.01 * rng.normal(size=n)]
    )  # fmt: skip
    m = synth(skel, q) + 0.01 * rng.normal(size=(n, 12, 3))
    w = rng.uniform(0.5, 20.0, size=12)
    return skel, q, m, w


@jax.jit
def _objective_and_grad(skel, z, free_idx, q0, targets, weights, cvalue, cweight):
    def f(z):
        q = q0.at[free_idx].set(z)
        return opensim_objective(skel, q, targets, weights, cvalue, cweight)

    return jax.value_and_grad(f)(z)


def scipy_solution(skel, targets, weights, q0, lower, upper, locked, cvalue=None, cweight=None):
    """The same problem solved by scipy's L-BFGS-B on the written-out objective."""
    free = np.nonzero(~np.asarray(locked))[0]
    q0 = jnp.asarray(q0, float)

    def fun(z):
        f, g = _objective_and_grad(
            skel, jnp.asarray(z), free, q0, targets, weights, cvalue, cweight
        )
        return float(f), np.asarray(g)

    lo, hi = np.asarray(lower)[free], np.asarray(upper)[free]
    bounds = [
        (a if np.isfinite(a) else None, b if np.isfinite(b) else None)
        for a, b in zip(lo, hi, strict=True)
    ]
    z0 = np.clip(np.asarray(q0)[free], lo, hi)
    out = scipy.optimize.minimize(
        fun, z0, jac=True, method="L-BFGS-B", bounds=bounds,
        options=dict(ftol=1e-16, gtol=1e-13, maxiter=5000),
    )  # fmt: skip
    return np.asarray(q0.at[free].set(out.x))


def test_limits_and_locks_give_the_box_constrained_optimum():
    skel, q_true, m, w = noisy_planar()
    nq = skel.nq
    lower = np.full(nq, -np.inf)
    upper = np.full(nq, np.inf)
    # the knee (index 4) is pushed against its limit, the hip is limited from below
    lower[4], upper[4] = -0.5, 0.2
    lower[3], upper[3] = 0.35, 1.5
    locked = np.zeros(nq, bool)
    locked[6] = True  # the ankle slide keeps its initial value
    q0 = np.zeros(nq)
    q0[1] = 1.0
    q0[6] = 0.004
    res = inverse_kinematics(
        skel, m, w, q0=q0, lower=lower, upper=upper, locked=locked, tol=1e-12, throw=True
    )
    q = np.asarray(res.q)
    assert np.all(q >= lower - 1e-15) and np.all(q <= upper + 1e-15)
    np.testing.assert_array_equal(q[:, 6], 0.004)
    assert np.any(np.isclose(q[:, 4], -0.5, atol=0, rtol=0))  # the knee limit is active
    for t in range(m.shape[0]):
        ref = scipy_solution(skel, m[t], w, q[t] * ~locked + q0 * locked, lower, upper, locked)
        f_ours = float(opensim_objective(skel, q[t], m[t], w))
        f_ref = float(opensim_objective(skel, ref, m[t], w))
        assert f_ours <= f_ref + 1e-14
        np.testing.assert_allclose(q[t], ref, atol=2e-6)
        np.testing.assert_allclose(float(res.cost[t]), f_ours, rtol=1e-12)


def test_coordinate_tasks_use_opensim_scaling():
    skel, q_true, m, w = noisy_planar(seed=8)
    cvalue = np.zeros(skel.nq)
    cvalue[3], cvalue[5] = 0.6, -0.2
    cweight = np.zeros(skel.nq)
    cweight[3], cweight[5] = 0.05, 0.5
    q0 = np.zeros(skel.nq)
    q0[1] = 1.0
    res = inverse_kinematics(
        skel, m, w, q0=q0, coordinate_tasks=CoordinateTasks(cvalue, cweight), tol=1e-12
    )
    inf = np.full(skel.nq, np.inf)
    for t in range(m.shape[0]):
        ref = scipy_solution(
            skel, m[t], w, np.asarray(res.q[t]), -inf, inf, np.zeros(skel.nq, bool), cvalue, cweight
        )
        np.testing.assert_allclose(res.q[t], ref, atol=2e-6)
    # the tasks matter: without them the solution differs
    plain = inverse_kinematics(skel, m, w, q0=q0, tol=1e-12)
    assert np.abs(np.asarray(plain.q) - np.asarray(res.q)).max() > 1e-3


def test_warm_start_equals_cold_start_at_convergence():
    skel = leg()
    rng = np.random.default_rng(9)
    q_true = random_q3d(rng, N3D, smooth=True)
    m = synth(skel, q_true) + 0.003 * rng.normal(size=(N3D, 12, 3))
    warm = inverse_kinematics(skel, m, np.ones(12), tol=1e-12, throw=True)
    cold = inverse_kinematics(skel, m, np.ones(12), warm_start=False, tol=1e-12, throw=True)
    assert same_pose_3d(warm.q, cold.q) < 1e-7  # both converged (gradient test 1e-8)
    np.testing.assert_allclose(warm.cost, cold.cost, rtol=1e-10)


def test_float32_smoke_and_dtype_preserved():
    skel = leg().astype(jnp.float32)
    q_true = random_q3d(np.random.default_rng(10), N3D, smooth=True)
    m = synth(leg(), q_true).astype(np.float32)
    res = inverse_kinematics(skel, m, np.ones(12, np.float32), tol=1e-5)
    assert res.q.dtype == jnp.float32 and res.marker_rms.dtype == jnp.float32
    assert float(np.max(res.marker_rms)) < 1e-4
    assert res.coordinate_sd.dtype == jnp.float32
    ref = inverse_kinematics(leg(), m.astype(np.float64), np.ones(12), tol=1e-10)
    np.testing.assert_allclose(res.coordinate_sd, ref.coordinate_sd, rtol=1e-3)


# ---------------------------------------------------------------------------------------------
# bad inputs


def test_bad_inputs_name_the_argument():
    skel = leg()
    m = synth(skel, random_q3d(np.random.default_rng(11), 2))
    w = np.ones(12)
    with pytest.raises(ValueError, match="marker_targets"):
        inverse_kinematics(skel, m[:, :5], w)
    with pytest.raises(ValueError, match="weights"):
        inverse_kinematics(skel, m, np.ones(11))
    with pytest.raises(ValueError, match="weights"):
        inverse_kinematics(skel, m, -w)
    with pytest.raises(ValueError, match="q0"):
        inverse_kinematics(skel, m, w, q0=np.zeros(5))
    with pytest.raises(ValueError, match="lower"):
        inverse_kinematics(skel, m, w, lower=np.zeros(3))
    lo = np.full(skel.nq, -np.inf)
    lo[3] = 0.0  # a quaternion component
    with pytest.raises(ValueError, match="lower"):
        inverse_kinematics(skel, m, w, lower=lo)
    lk = np.zeros(skel.nq, bool)
    lk[8] = True  # one component of the ball joint
    with pytest.raises(ValueError, match="locked"):
        inverse_kinematics(skel, m, w, locked=lk)
    cw = np.zeros(skel.nq)
    cw[4] = 1.0
    with pytest.raises(ValueError, match="coordinate_tasks"):
        inverse_kinematics(skel, m, w, coordinate_tasks=(np.zeros(skel.nq), cw))
    with pytest.raises(ValueError, match="init"):
        inverse_kinematics(skel, m, w, init="random")
    with pytest.raises(ValueError, match="max_iter"):
        inverse_kinematics(skel, m, w, max_iter=0)
    with pytest.raises(ValueError, match="q_init"):
        ik_frame(skel, m[0], w, np.zeros((2, skel.nq)))
    no_markers = Skeleton(
        ("b",), (-1,), (Hinge("h", Y, np.zeros(3)),), (0,), np.ones(1), np.zeros((1, 3)),
        np.eye(3)[None] * 0.01, np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]),
    )  # fmt: skip
    with pytest.raises(ValueError, match="markers"):
        inverse_kinematics(no_markers, np.zeros((1, 0, 3)), np.zeros(0))


def test_nonconverged_frames_raise_with_throw():
    skel = leg()
    m = synth(skel, random_q3d(np.random.default_rng(12), N3D))
    with pytest.raises(RuntimeError, match="did not converge"):
        inverse_kinematics(skel, m, np.ones(12), max_iter=1, first_iter=1, throw=True)


# ---------------------------------------------------------------------------------------------
# how well the markers determine each coordinate


@pytest.mark.slow
def test_coordinate_sd_matches_the_spread_of_solutions_under_marker_noise():
    """Monte Carlo: one pose, 400 noisy copies of its markers (unequal weights), each solved
    on its own; the spread of the solutions is the predicted standard deviation."""
    from jaxbio.inverse_kinematics import coordinate_uncertainty

    skel = leg("planar")
    rng = np.random.default_rng(21)
    q_true = np.array([0.1, 1.0, 0.2, -0.3, -0.6, 0.25, 0.01])
    n, sigma = 400, 0.004
    clean = synth(skel, np.tile(q_true, (n, 1)))
    noisy = clean + rng.normal(0.0, sigma, clean.shape)
    w = np.linspace(0.5, 2.0, 12)
    res = inverse_kinematics(
        skel, noisy, w, q0=q_true, warm_start=False, init="q0", tol=1e-12, marker_noise=sigma,
        throw=True,
    )  # fmt: skip
    spread = np.asarray(res.q - q_true).std(axis=0)
    predicted = np.asarray(res.coordinate_sd).mean(axis=0)
    np.testing.assert_allclose(spread, predicted, rtol=0.12)
    # the standalone function at the same solutions agrees with the solver's own
    sd = coordinate_uncertainty(skel, res.q, noisy, w, noise=sigma)
    np.testing.assert_allclose(np.asarray(sd), np.asarray(res.coordinate_sd), rtol=1e-8)


def test_coordinate_sd_locked_unobserved_and_ball_joints():
    from jaxbio.inverse_kinematics import coordinate_uncertainty

    skel = leg()  # free root, ball hip: nq 14, nv 12
    q = random_q3d(np.random.default_rng(22), N3D)
    m = synth(skel, q) + np.random.default_rng(23).normal(0.0, 0.002, (N3D, 12, 3))
    locked = np.zeros(skel.nq, bool)
    locked[13] = True  # the ankle slide
    res = inverse_kinematics(skel, m, np.ones(12), q0=q, warm_start=False, locked=locked)
    sd = np.asarray(res.coordinate_sd)
    assert sd.shape == (N3D, skel.nv)
    assert np.all(sd[:, 11] == 0.0)  # locked: not solved for
    assert np.all(np.isfinite(sd[:, :11])) and np.all(sd[:, :11] > 0)
    sd2 = coordinate_uncertainty(skel, res.q, m, np.ones(12), locked=locked)
    np.testing.assert_allclose(np.asarray(sd2), sd, rtol=1e-8)
    # twice the noise, twice the spread
    sd4 = coordinate_uncertainty(skel, res.q, m, np.ones(12), noise=2e-3, locked=locked)
    np.testing.assert_allclose(np.asarray(sd4), 2 * sd, rtol=1e-12)
    # without the foot's markers the ankle is not determined at all
    w = np.ones(12)
    w[9:] = 0.0
    blind = np.asarray(coordinate_uncertainty(skel, res.q, m, w, locked=locked))
    assert np.all(np.isinf(blind[:, 10])) and np.all(np.isfinite(blind[:, :10]))
    with pytest.raises(ValueError, match="noise"):
        coordinate_uncertainty(skel, res.q, m, np.ones(12), noise=0.0)
    with pytest.raises(ValueError, match="`q` must have shape"):
        coordinate_uncertainty(skel, res.q[:2], m, np.ones(12))
    with pytest.raises(ValueError, match="marker_noise"):
        inverse_kinematics(skel, m, np.ones(12), marker_noise=-1.0)


# ---------------------------------------------------------------------------------------------
# OpenSim: the Hamner running trial (37 coordinates, ~8 cm marker RMS: many local minima)

HAMNER = DATA / "opensim_hamner2010_running"


def _hamner_q(path, info):
    from jaxbio.io.opensim_files import coordinates_to_radians, read_table

    t = coordinates_to_radians(read_table(path), {c.name: c.motion_type for c in info.coordinates})
    q = np.zeros((t.nrow, len(info.coordinates)))
    for j, lab in enumerate(t.labels):
        q[:, info.q_index(lab)] = t.data[:, j]
    return t, q


@pytest.mark.slow
@pytest.mark.oracle
def test_hamner_ik_cli_matches_opensim(tmp_path):
    if not (HAMNER / "Setup_IK.xml").is_file():
        pytest.skip("shared Hamner data not available")
    osim = pytest.importorskip("opensim")
    from jaxbio.cli import main
    from jaxbio.inverse_kinematics import _residual
    from jaxbio.io.opensim import load_osim_with_info
    from jaxbio.io.opensim_files import read_table, read_trc

    model = HAMNER / "outputReference" / "subject02_scaled.osim"
    out = tmp_path / "ik.mot"
    rc = main(["ik", "--setup", str(HAMNER / "Setup_IK.xml"), "--model", str(model),
               "--out", str(out), "-q"])  # fmt: skip
    assert rc == 0
    sto = osim.Storage(str(out))
    assert sto.getSize() == 600 and sto.isInDegrees()
    ref_file = HAMNER / "produced_opensim46" / "subject02_running_ik_opensim46.mot"
    ours_t = read_table(out)
    ref_t = read_table(ref_file)
    assert ours_t.labels == ref_t.labels  # OpenSim's column order
    skel, info = load_osim_with_info(model)
    _, q = _hamner_q(out, info)
    _, q_ref = _hamner_q(ref_file, info)
    # the same objective at both solutions: ours is at least as good in every frame
    from jaxbio.cli_ik import ik_problem
    from jaxbio.io.opensim_setup import read_ik_setup

    setup = read_ik_setup(HAMNER / "Setup_IK.xml")
    prob = ik_problem(skel, info, read_trc(HAMNER / "subject02_running.trc"), setup.tasks)
    w = jnp.asarray(prob["weights"])

    @jax.jit
    def cost(qq, tg):
        r = _residual(skel, qq, tg, w, None, None)[0]
        return 0.5 * jnp.sum(r * r)

    c_ours = np.asarray(jax.vmap(cost)(jnp.asarray(q), jnp.asarray(prob["targets"])))
    c_ref = np.asarray(jax.vmap(cost)(jnp.asarray(q_ref), jnp.asarray(prob["targets"])))
    assert np.all(c_ours <= c_ref * (1 + 1e-9))
    errs = read_table(tmp_path / "run_ik_marker_errors.sto").column("marker_error_RMS")
    ref_errs = read_table(
        HAMNER / "produced_opensim46" / "subject02_running_ik_opensim46_marker_errors.sto"
    ).column("marker_error_RMS")
    assert np.all(errs <= ref_errs + 1e-6)  # per-frame marker RMS no worse than OpenSim's
    # OpenSim run to convergence (accuracy 1e-8) on the first second agrees with ours
    osim.Logger.setLevelString("error")
    tool = osim.InverseKinematicsTool(str(HAMNER / "Setup_IK.xml"))
    m = osim.Model(str(model))
    m.initSystem()
    tool.setModel(m)
    tool.setMarkerDataFileName(str(HAMNER / "subject02_running.trc"))
    tool.set_accuracy(1e-8)
    tool.setStartTime(0.0)
    tool.setEndTime(1.0)
    tool.setOutputMotionFileName(str(tmp_path / "osim_tight.mot"))
    tool.setResultsDir(str(tmp_path / "osim"))
    tool.set_report_errors(False)
    tool.run()
    _, q_tight = _hamner_q(tmp_path / "osim_tight.mot", info)
    n = q_tight.shape[0]
    rot = np.array([c.motion_type == "rotational" for c in info.coordinates])
    d = q[:n] - q_tight
    rms = np.sqrt((np.where(rot, np.degrees(d), d) ** 2).mean(0))
    assert rms[rot].max() < 0.05  # degrees
    assert rms[~rot].max() < 1e-4  # metres


def _opensim_ik(osim, setup, model, trc, out, accuracy, end_time):
    tool = osim.InverseKinematicsTool(str(setup))
    m = osim.Model(str(model))
    m.initSystem()
    tool.setModel(m)
    tool.setMarkerDataFileName(str(trc))
    tool.set_accuracy(accuracy)
    tool.setStartTime(0.0)
    tool.setEndTime(end_time)
    tool.setOutputMotionFileName(str(out))
    tool.setResultsDir(str(out.parent / "osim_results"))
    tool.set_report_errors(False)
    tool.run()


@pytest.mark.slow
@pytest.mark.oracle
def test_well_fitting_trial_recovers_the_motion_where_opensim_default_accuracy_stops_short(
    tmp_path,
):
    """Markers of the Hamner model placed by a known motion plus 1 mm noise: a trial that fits
    (marker RMS ~1 mm). jaxbio's IK recovers the motion and equals OpenSim run to convergence;
    OpenSim at the setup's accuracy (1e-4) stops early in weakly observed coordinates (forearm
    pronation ~13 deg from the optimum, whose cost it exceeds several-fold)."""
    if not (HAMNER / "Setup_IK.xml").is_file():
        pytest.skip("shared Hamner data not available")
    osim = pytest.importorskip("opensim")
    osim.Logger.setLevelString("error")
    from jaxbio.cli import main
    from jaxbio.cli_ik import ik_problem
    from jaxbio.inverse_kinematics import _residual
    from jaxbio.io.opensim import expand_coupled, load_osim_with_info, world_to_osim
    from jaxbio.io.opensim_files import read_trc, write_trc
    from jaxbio.io.opensim_setup import read_ik_setup

    model = HAMNER / "outputReference" / "subject02_scaled.osim"
    setup = HAMNER / "Setup_IK.xml"
    skel, info = load_osim_with_info(model)
    n = 120
    t_true, q_true = _hamner_q(
        HAMNER / "produced_opensim46" / "subject02_running_ik_opensim46.mot", info
    )
    time, q_true = t_true.time[:n], q_true[:n]
    x = jax.vmap(lambda q: marker_positions(skel, expand_coupled(info, q)))(jnp.asarray(q_true))
    x = np.asarray(world_to_osim(x)) + np.random.default_rng(0).normal(0.0, 1e-3, x.shape)
    trc = write_trc(tmp_path / "fit.trc", (time, list(skel.marker_names), x))
    out = tmp_path / "ours.mot"
    rc = main(["ik", "--setup", str(setup), "--model", str(model), "--markers", str(trc),
               "--out", str(out), "-q"])  # fmt: skip
    assert rc == 0
    _opensim_ik(osim, setup, model, trc, tmp_path / "os_default.mot", 1e-4, time[-1])
    _opensim_ik(osim, setup, model, trc, tmp_path / "os_tight.mot", 1e-8, time[-1])
    q = {k: _hamner_q(tmp_path / f"{k}.mot", info)[1] for k in ("ours", "os_default", "os_tight")}

    prob = ik_problem(skel, info, read_trc(trc), read_ik_setup(setup).tasks)
    w = jnp.asarray(prob["weights"])
    cost = jax.jit(
        jax.vmap(lambda qq, tg: 0.5 * jnp.sum(_residual(skel, qq, tg, w, None, None)[0] ** 2))
    )
    c = {k: np.asarray(cost(jnp.asarray(v), jnp.asarray(prob["targets"]))) for k, v in q.items()}
    assert np.all(c["ours"] <= c["os_tight"] * (1 + 1e-6))
    assert np.all(c["ours"] <= c["os_default"] * (1 + 1e-9))
    assert c["os_default"].mean() > 2 * c["ours"].mean()  # OpenSim at 1e-4 is not at the optimum

    rot = np.array([co.motion_type == "rotational" for co in info.coordinates])

    def rms(a, b):
        d = a - b
        return np.sqrt((np.where(rot, np.degrees(d), d) ** 2).mean(0))

    assert rms(q["ours"], q["os_tight"])[rot].max() < 0.02  # degrees
    assert rms(q["ours"], q["os_tight"])[~rot].max() < 1e-4  # metres
    names = np.array([co.name for co in info.coordinates])
    to_truth = dict(zip(names[rot], rms(q["ours"], q_true)[rot], strict=True))
    # 1 mm of marker noise moves the well-observed angles < 0.5 deg and the forearm's ~1.2 deg
    assert max(v for k, v in to_truth.items() if not k.startswith("pro_sup")) < 0.5
    assert max(to_truth["pro_sup_r"], to_truth["pro_sup_l"]) < 2.0
    # the predicted spread for 1 mm of noise (written by jaxbio ik) is the actual error
    from jaxbio.io.opensim_files import read_table

    sd = read_table(tmp_path / "run_ik_coordinate_sd.sto")
    assert sd.in_degrees and sd.labels == read_table(out).labels
    for c in ("pro_sup_r", "hip_flexion_l", "knee_angle_r", "arm_rot_l"):
        predicted = float(np.median(sd.column(c)))
        assert 0.7 < to_truth[c] / predicted < 1.4, (c, to_truth[c], predicted)
    # OpenSim at its default accuracy: pronation stuck ~13 deg away from the optimum
    assert rms(q["os_default"], q["ours"])[list(names).index("pro_sup_r")] > 5.0


def test_model_marker_locations_are_written_as_opensim_does(tmp_path):
    # Setup_IK.xml asks for report_marker_locations: OpenSim's <name>_ik_model_marker_locations
    # table (marker_tx/_ty/_tz in the ground frame); checked against OpenSim's own marker
    # positions at the same coordinates when the opensim package is there
    if not (HAMNER / "Setup_IK.xml").is_file():
        pytest.skip("shared Hamner data not available")
    from jaxbio.cli import main
    from jaxbio.io.opensim_files import read_table, read_trc

    text = (HAMNER / "Setup_IK.xml").read_text()
    text = text.replace("<time_range>0.00000000       9.983</time_range>",
                        "<time_range>0.5 0.6</time_range>")  # fmt: skip
    setup = tmp_path / "Setup_IK.xml"
    setup.write_text(text)
    model = HAMNER / "outputReference" / "subject02_scaled.osim"
    trc_file = HAMNER / "subject02_running.trc"
    out = tmp_path / "ik.mot"
    rc = main(["ik", "--setup", str(setup), "--model", str(model), "--markers", str(trc_file),
               "--out", str(out), "-q"])  # fmt: skip
    assert rc == 0
    loc = read_table(tmp_path / "run_ik_model_marker_locations.sto")
    errs = read_table(tmp_path / "run_ik_marker_errors.sto")
    names = [lab[:-3] for lab in loc.labels[::3]]
    assert loc.labels == tuple(f"{n}_{a}" for n in names for a in ("tx", "ty", "tz"))
    assert len(names) == 37 and loc.nrow == errs.nrow == 7
    # the model markers minus the measured ones give the per-frame RMS error of the table
    trc = read_trc(trc_file)
    rows = [int(np.argmin(np.abs(np.asarray(trc.time) - t))) for t in loc.time]
    meas = np.stack(
        [np.asarray(trc.markers)[rows, list(trc.marker_names).index(n)] for n in names], 1
    )
    model_xyz = np.asarray(loc.data).reshape(loc.nrow, -1, 3)
    rms = np.sqrt(np.mean(np.sum((model_xyz - meas) ** 2, -1), 1))
    np.testing.assert_allclose(rms, errs.column("marker_error_RMS"), rtol=1e-6)
    osim = pytest.importorskip("opensim")
    osim.Logger.setLevelString("error")
    om = osim.Model(str(model))
    state = om.initSystem()
    mot = read_table(out)
    coords = om.getCoordinateSet()
    for k in (0, 6):
        for j, lab in enumerate(mot.labels):
            c = coords.get(lab)
            v = mot.data[k, j]
            c.setValue(state, np.radians(v) if c.getMotionType() == 1 else v, False)
        om.realizePosition(state)
        for i, n in enumerate(names):
            p = om.getMarkerSet().get(n).getLocationInGround(state)
            np.testing.assert_allclose(model_xyz[k, i], [p.get(0), p.get(1), p.get(2)], atol=2e-6)


def test_solver_products_ask_for_full_precision(monkeypatch):
    # on GPUs XLA's default precision for float32 products is TF32 (10-bit mantissa): the
    # solver and the uncertainty are traced under "highest" (checked here while tracing)
    import jaxbio.inverse_kinematics as ik_mod

    seen = []

    def spy(name):
        orig = getattr(ik_mod, name)

        def wrapped(*a, **k):
            seen.append((name, jax.config.jax_default_matmul_precision))
            return orig(*a, **k)

        monkeypatch.setattr(ik_mod, name, wrapped)

    spy("_solve")
    spy("_uncertainty_body")
    skel = leg().astype(jnp.float32)
    q_true = random_q3d(np.random.default_rng(10), 5, smooth=True)
    targets = np.asarray(synth(leg(), q_true), np.float32)
    w = np.ones(12, np.float32)
    # frame counts and block sizes no other test uses, so that both programs are traced anew
    res = ik_mod.inverse_kinematics(skel, targets, w, chunk_size=5)
    ik_mod.coordinate_uncertainty(skel, res.q, targets, w)
    names = {n for n, _ in seen}
    assert names == {"_solve", "_uncertainty_body"}
    assert all(p == "highest" for _, p in seen), seen
