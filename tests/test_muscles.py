"""Muscle recruitment: analytic cases, scipy references, MuJoCo moment arms and couplings."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import lsq_linear, minimize

from jaxbio.muscles import MuscleModel, recruit

MYOLEG = (
    Path(__file__).resolve().parents[2]
    / "shared/data/myosuite_myo_sim_myolegs/myo_sim/leg/myolegs.xml"
)

# two hinges, three muscles (tendons spanning one or both joints), one coupled slide
ARM = """
<mujoco>
  <worldbody>
    <body name="upper">
      <joint name="shoulder" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03"/>
      <site name="s0" pos="0.05 0 0.04"/>
      <site name="s1" pos="0.25 0 0.03"/>
      <body name="fore" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0"/>
        <joint name="slack" type="slide" axis="1 0 0"/>
        <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.02"/>
        <site name="s2" pos="0.05 0 0.02"/>
      </body>
    </body>
    <site name="w0" pos="-0.05 0 0.05"/>
  </worldbody>
  <tendon>
    <spatial name="t_shoulder"><site site="w0"/><site site="s0"/></spatial>
    <spatial name="t_elbow"><site site="s1"/><site site="s2"/></spatial>
    <spatial name="t_both"><site site="w0"/><site site="s1"/><site site="s2"/></spatial>
  </tendon>
  <equality>
    <joint joint1="slack" joint2="elbow" polycoef="0 0.01 0.002 0 0"/>
  </equality>
  <actuator>
    <muscle name="m_shoulder" tendon="t_shoulder" force="400"/>
    <muscle name="m_elbow" tendon="t_elbow" force="300"/>
    <muscle name="m_both" tendon="t_both" force="500"/>
    <motor name="not_a_muscle" joint="shoulder"/>
  </actuator>
</mujoco>
"""


def _random_problem(rng, nu=30, nd=6, scale=20.0):
    R = rng.standard_normal((nu, nd)) * 0.04
    N = rng.uniform(200.0, 1500.0, nu)
    tau = rng.standard_normal(nd) * scale
    return R, tau, N


def test_single_muscle_is_analytic():
    # min a^2 + (tau - A a)^2 / rho^2 with A = N r: a = A tau / (rho^2 + A^2) while below 1
    r, N, rho = 0.05, 400.0, 2.0
    for tau in (3.0, 10.0):
        res = recruit(np.array([[r]]), np.array([tau]), np.array([N]), power=2.0, reserve=rho)
        A = N * r
        a = A * tau / (rho**2 + A**2)
        np.testing.assert_allclose(float(res.activity[0]), a, rtol=1e-10)
        np.testing.assert_allclose(float(res.reserve[0]), tau - A * a, rtol=1e-9)
    # beyond the muscle's strength (A = 20 N m): it saturates, the reserve takes the rest
    res = recruit(np.array([[r]]), np.array([60.0]), np.array([N]), power=2.0, reserve=rho)
    np.testing.assert_allclose(float(res.activity[0]), 1.0, atol=1e-9)
    np.testing.assert_allclose(float(res.reserve[0]), 40.0, rtol=1e-8)
    # pushing the wrong way: no tension at all
    res = recruit(np.array([[r]]), np.array([-5.0]), np.array([N]), power=2.0, reserve=rho)
    assert abs(float(res.force[0])) < 1e-8


def test_identical_muscles_share_equally():
    R = np.full((3, 1), 0.04)
    res = recruit(R, np.array([12.0]), np.full(3, 500.0), reserve=1e-3)
    f = np.asarray(res.force)
    np.testing.assert_allclose(f, f.mean(), rtol=1e-9)
    np.testing.assert_allclose(f.sum() * 0.04, 12.0, rtol=1e-6)  # cheap muscles, dear reserve


def test_quadratic_recruitment_matches_bounded_least_squares():
    rng = np.random.default_rng(0)
    probs = [_random_problem(rng, scale=s) for s in (5.0, 20.0, 80.0) for _ in range(3)]
    R = np.stack([p[0] for p in probs])
    tau = np.stack([p[1] for p in probs])
    N = np.stack([p[2] for p in probs])
    res = recruit(R, tau, N, power=2.0, reserve=1.5)
    for k, (Rk, tk, Nk) in enumerate(probs):
        A = Rk * Nk[:, None]
        M = np.vstack([np.eye(len(Nk)), A.T / 1.5])
        b = np.concatenate([np.zeros(len(Nk)), tk / 1.5])
        ref = lsq_linear(M, b, bounds=(0.0, 1.0), method="bvls", tol=1e-14)
        np.testing.assert_allclose(np.asarray(res.activity[k]), ref.x, atol=1e-9)
        np.testing.assert_allclose(float(res.objective[k]), 2 * ref.cost, rtol=1e-10)
        assert float(res.kkt[k]) < 1e-10
    # the reserves are what the muscles leave of tau
    np.testing.assert_allclose(
        np.einsum("kmd,km->kd", R, np.asarray(res.force)) + np.asarray(res.reserve), tau
    )
    # some frames saturate muscles, some leave muscles silent: the bounds are exercised
    act = np.asarray(res.activity)
    assert (act > 1 - 1e-6).any() and (act < 1e-6).any()


def test_cubic_criterion_matches_a_general_optimiser():
    rng = np.random.default_rng(1)
    R, tau, N = _random_problem(rng, nu=12, nd=3, scale=15.0)
    res = recruit(R, tau, N, power=3.0, reserve=2.0)
    A = R * N[:, None]

    def f(a):
        r = tau - A.T @ a
        return np.sum(a**3) + np.sum((r / 2.0) ** 2)

    def g(a):
        r = tau - A.T @ a
        return 3 * a**2 - 2 * A @ (r / 4.0)

    ref = minimize(f, np.full(12, 0.5), jac=g, bounds=[(0, 1)] * 12, method="L-BFGS-B",
                   options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10000})  # fmt: skip
    assert float(res.objective) <= ref.fun * (1 + 1e-9)
    np.testing.assert_allclose(np.asarray(res.activity), ref.x, atol=2e-5)
    assert float(res.kkt) < 1e-9


def test_minmax_criterion_matches_the_linear_program_and_bounds_the_polynomial_ones():
    from scipy.optimize import linprog

    from jaxbio.muscles import recruit_minmax

    rng = np.random.default_rng(5)
    nu, nd, T = 12, 4, 3
    R = rng.normal(0.0, 0.05, (T, nu, nd))
    N = rng.uniform(200.0, 1500.0, nu)
    tau = rng.normal(0.0, 20.0, (T, nd))
    res = recruit_minmax(R, tau, N)
    for k in range(T):
        # min beta  s.t.  (R N)^T a = tau, 0 <= a_i <= beta
        A = (R[k] * N[:, None]).T
        c = np.r_[np.zeros(nu), 1.0]
        lp = linprog(
            c,
            A_ub=np.hstack([np.eye(nu), -np.ones((nu, 1))]),
            b_ub=np.zeros(nu),
            A_eq=np.hstack([A, np.zeros((nd, 1))]),
            b_eq=tau[k],
            bounds=[(0, None)] * (nu + 1),
            method="highs",
        )
        assert lp.status == 0
        np.testing.assert_allclose(float(res.objective[k]), lp.x[-1], rtol=1e-6)
        np.testing.assert_allclose(float(np.max(res.activity[k])), lp.x[-1], rtol=1e-6)
        np.testing.assert_allclose(A @ np.asarray(res.activity[k]), tau[k], atol=1e-5)
        # every polynomial criterion has a largest activity at least as large
        for p in (2.0, 3.0):
            poly = recruit(R[k], tau[k], N, power=p, reserve=1e-3, iterations=60)
            assert float(np.max(poly.activity)) >= lp.x[-1] * (1 - 1e-6)
    # a torque no tension can make: beta = 1 and the reserves carry the rest
    big = recruit_minmax(R[0], 1e4 * tau[0], N)
    assert float(big.objective) == 1.0 and float(np.abs(big.reserve).max()) > 1.0


def test_recruitment_in_float32_and_under_jit_and_grad():
    rng = np.random.default_rng(2)
    R, tau, N = _random_problem(rng, nu=20, nd=4)
    r64 = recruit(R, tau, N)
    r32 = recruit(R.astype(np.float32), tau.astype(np.float32), N.astype(np.float32))
    assert r32.force.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(r32.force), np.asarray(r64.force), atol=1e-3 * N.max())
    # jitted by the caller, and the objective is smooth in the torques (no active bound moves)
    fj = jax.jit(lambda t: recruit(R, t, N).objective)
    np.testing.assert_allclose(float(fj(jnp.asarray(tau))), float(r64.objective), rtol=1e-12)


def test_bad_inputs_are_named():
    R = np.zeros((3, 2))
    with pytest.raises(ValueError, match="`tau` must end in nd = 2"):
        recruit(R, np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="`strength` must end in nu = 3"):
        recruit(R, np.zeros(2), np.ones(4))
    with pytest.raises(ValueError, match="`power` must be >= 2"):
        recruit(R, np.zeros(2), np.ones(3), power=1.0)
    with pytest.raises(ValueError, match="`tau` holds NaN"):
        recruit(R, np.array([0.0, np.nan]), np.ones(3))
    with pytest.raises(ValueError, match="`reserve` must be positive"):
        recruit(R, np.zeros(2), np.ones(3), reserve=0.0)
    with pytest.raises(ValueError, match="`strength` must be positive"):
        recruit(R, np.zeros(2), np.array([1.0, 0.0, 1.0]))


def test_muscle_model_reads_muscles_couplings_and_moment_arms():
    import mujoco

    mm = MuscleModel.from_mjcf(ARM)
    assert mm.names == ("m_shoulder", "m_elbow", "m_both")  # the motor is not a muscle
    np.testing.assert_allclose(mm.strength, [400.0, 300.0, 500.0])
    assert mm.driven_names == ("shoulder", "elbow")  # the slide follows the elbow
    m = mujoco.MjModel.from_xml_string(ARM)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    q = mm.coupled_qpos(rng.uniform(-0.6, 0.6, (4, m.nq)))
    np.testing.assert_allclose(q[:, 2], 0.01 * q[:, 1] + 0.002 * q[:, 1] ** 2)
    R = mm.moment_arms(q)

    def lengths(qq):
        d.qpos[:] = qq
        mujoco.mj_fwdPosition(m, d)
        return d.actuator_length[:3].copy()

    # moment arm = -d(length)/dq (a shortening muscle produces positive torque)
    h = 1e-6
    for k in range(4):
        for j in range(m.nv):
            e = np.zeros(m.nq)
            e[j] = h
            fd = -(lengths(q[k] + e) - lengths(q[k] - e)) / (2 * h)
            np.testing.assert_allclose(R[k, :, j], fd, atol=1e-8)
    # coupling matrix: velocities of all dofs per unit velocity of the driven ones
    G = mm.coupling_matrix(q)
    for k in range(4):
        e = np.zeros(m.nq)
        e[1] = h
        fd = (mm.coupled_qpos(q[k] + e) - mm.coupled_qpos(q[k] - e)) / (2 * h)
        np.testing.assert_allclose(G[k, :, 1], fd, atol=1e-9)
    Rd, td = mm.driven_problem(q, np.ones((4, m.nv)))
    np.testing.assert_allclose(td[:, 1], 1.0 + G[:, 2, 1])
    np.testing.assert_allclose(Rd, np.einsum("tmv,tvd->tmd", R, G))
    with pytest.raises(ValueError, match="`qpos` must have shape"):
        mm.moment_arms(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="no muscle actuators"):
        MuscleModel.from_mjcf("<mujoco><worldbody/></mujoco>")


@pytest.mark.skipif(not MYOLEG.is_file(), reason="shared MyoSuite data absent")
def test_myoleg_flexed_legs_held_against_gravity_are_recruited():
    import jaxbio

    mm = MuscleModel.from_mjcf(MYOLEG)
    assert len(mm.names) == 80 and len(mm.driven) == 14
    skel = jaxbio.load_mjcf(MYOLEG)
    q = np.array(mm.model.qpos0)
    for side in ("r", "l"):
        for name, v in (("hip_flexion", 0.6), ("knee_angle", 0.9), ("ankle_angle", 0.3)):
            q[mm.model.jnt_qposadr[mm.model.joint(f"{name}_{side}").id]] = v
    q = mm.coupled_qpos(q[None])
    # quasi-static torques with gravity, the root held (its residual is not the muscles')
    tau = np.asarray(jaxbio.quasi_static(skel, jnp.asarray(q[0])).tau)[None]
    Rd, td = mm.driven_problem(q, tau)
    res = recruit(Rd, td, mm.strength, reserve=1.0)
    assert float(res.kkt[0]) < 1e-9
    # the muscles carry the knee and hip torques: reserves below 2 % of them
    for name in ("knee_angle_r", "hip_flexion_r"):
        k = mm.driven_names.index(name)
        assert abs(float(res.reserve[0, k])) < 0.02 * abs(td[0, k]) + 0.05
    assert float(np.asarray(res.activity).max()) < 1.0


def test_strength_and_passive_force_are_mujocos_muscle_model():
    import mujoco

    mm = MuscleModel.from_mjcf(ARM)
    m, d = mm.model, mujoco.MjData(mm.model)
    rng = np.random.default_rng(4)
    q = mm.coupled_qpos(rng.uniform(-1.0, 1.0, (5, m.nq)))
    qd = rng.uniform(-1.0, 1.0, (5, m.nv))
    S = mm.strength_at(q, qd)
    P = mm.passive_force(q)
    for k in range(5):
        # MuJoCo's actuator force at full activation = gain(l, v) + bias(l): minus the tension
        d.qpos[:], d.qvel[:] = q[k], 0.0
        d.act[:] = 1.0
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(-d.actuator_force[:3], mm.strength_at(q[k : k + 1])[0] + P[k],
                                   rtol=1e-12, atol=1e-9)  # fmt: skip
        d.qvel[:] = qd[k]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(-d.actuator_force[:3], S[k] + P[k], rtol=1e-12, atol=1e-9)
    assert (S > 0).all() and (S <= mm.strength * 1.4 + 1e-9).all()


BOX = """
<mujoco>
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="box" pos="0 0 0.5">
      <freejoint/>
      <inertial pos="0 0 0" mass="12" diaginertia="0.2 0.3 0.4"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_contact_actuators_support_a_body_equally_on_a_symmetric_base():
    import jaxbio
    from jaxbio.muscles import contact_actuators

    skel = jaxbio.load_mjcf(BOX)
    q = np.array([[0.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0]])
    corners = [("box", (sx * 0.2, sy * 0.1, -0.5)) for sx in (1, -1) for sy in (1, -1)]
    mu = 0.6
    Rc, names = contact_actuators(skel, q, corners, mu=mu)
    assert Rc.shape == (1, 16, 6) and len(names) == 16
    tau = np.asarray(jaxbio.quasi_static(skel, jnp.asarray(q[0])).tau)[None]
    W = 12.0 * 9.81
    res = recruit(Rc, tau, np.full(16, W), reserve=1e-3)
    # the cheapest support shares the weight equally: every edge carries W sqrt(1+mu^2) / 16
    np.testing.assert_allclose(np.asarray(res.force[0]), W * np.sqrt(1 + mu**2) / 16, rtol=1e-7)
    np.testing.assert_allclose(np.asarray(res.reserve[0]), 0.0, atol=1e-6 * W)
    # a body whose weight acts outside the support cannot be held by the contacts alone
    far = [("box", (1.0 + sx * 0.05, sy * 0.05, -0.5)) for sx in (1, -1) for sy in (1, -1)]
    Rf, _ = contact_actuators(skel, q, far, mu=mu)
    res = recruit(Rf, tau, np.full(16, W), reserve=1e-3)
    assert abs(float(res.reserve[0, 4])) > 0.1 * W * 0.95  # the tipping moment is left over
    with pytest.raises(ValueError, match="`q` must have shape"):
        contact_actuators(skel, np.zeros((1, 6)), corners)


@pytest.mark.skipif(not MYOLEG.is_file(), reason="shared MyoSuite data absent")
def test_myoleg_standing_on_contacts_recruits_the_knee_extensors():
    import jaxbio
    from jaxbio.muscles import contact_actuators

    mm = MuscleModel.from_mjcf(MYOLEG, include_root=True)
    assert mm.driven_names[:6] == tuple(f"root_{k}" for k in range(6))
    skel = jaxbio.load_mjcf(MYOLEG)
    q = np.array(mm.model.qpos0)
    for side in ("r", "l"):
        for name, v in (("hip_flexion", 0.3), ("knee_angle", 0.5), ("ankle_angle", 0.2)):
            q[mm.model.jnt_qposadr[mm.model.joint(f"{name}_{side}").id]] = v
    q = mm.coupled_qpos(q[None])
    feet = [(b, (0.0, 0.0, 0.0)) for b in ("calcn_r", "toes_r", "calcn_l", "toes_l")]
    Rc, _ = contact_actuators(skel, q, feet, mu=0.8)
    tau = np.asarray(jaxbio.quasi_static(skel, jnp.asarray(q[0])).tau)[None]
    Rd, td = mm.driven_problem(q, tau, extra=Rc)
    W = float(np.sum(np.asarray(skel.mass))) * 9.81
    res = recruit(Rd, td, np.concatenate([mm.strength, np.full(16, W)]), reserve=1.0)
    assert float(res.kkt[0]) < 1e-10
    np.testing.assert_allclose(np.asarray(res.reserve[0]), 0.0, atol=0.01)
    # the contacts carry the weight (root vertical force) ...
    fc = np.asarray(res.force[0, 80:])
    np.testing.assert_allclose(fc @ Rd[0, 80:, 2], W, rtol=1e-4)
    # ... and in a semi-squat the vasti are the most active muscles
    a = np.asarray(res.activity[0, :80])
    top = {mm.names[i] for i in np.argsort(-a)[:2]}
    assert top == {"vaslat_r", "vaslat_l"}
