"""Inverse dynamics, joint reactions, mass matrix, bias forces and forward dynamics.

Checked against closed forms (pendulum, double pendulum, slide, free flight), internal
identities (RNEA with zero acceleration = bias forces, M qdd + bias = tau, power balance...),
MuJoCo C (``mj_inverse``, ``cfrc_int``, ``mj_fullM``) on inline models and on the benchmark
models, external loads against -J^T f, and gradients by ``check_grads``.
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from jax.test_util import check_jvp, check_vjp
from mujoco_reference import TREE_XML, mujoco_dynamics, pure_rigid_body, random_state, rel_err, unit

import jaxbio
from jaxbio import Ball, ExternalLoads, Free, Hinge, Skeleton, Slide
from jaxbio._xla import fast_compile_options

G = 9.81
RNG = np.random.default_rng(1234)


# Compilation dominates the run time of these tests.
FAST_COMPILE = fast_compile_options()


def jit(f):
    return jax.jit(f, compiler_options=FAST_COMPILE)


def check_grads(g, args):
    """``jax.test_util.check_grads(g, args, order=1, modes=("fwd", "rev"))``, built from its own
    ``check_jvp``/``check_vjp`` so that the primal, the JVP and the VJP are each one top-level
    program compiled with FAST_COMPILE."""
    f = jit(g)
    jvp = jit(lambda a, t: jax.jvp(g, a, t))
    vjp = jit(lambda a, ct: jax.vjp(g, *a)[1](ct))
    check_jvp(f, jvp, args)
    check_vjp(f, lambda *a: (f(*a), lambda ct: vjp(a, ct)), args)


def _quat_to_matrix(q):
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, unit(q))
    return out.reshape(3, 3)


def _spd(rng, scale):
    """A random symmetric positive-definite inertia satisfying the triangle inequality."""
    A = rng.normal(size=(3, 3))
    Q, _ = np.linalg.qr(A)
    d = scale * rng.uniform(0.6, 1.0, 3)
    return Q @ np.diag(d) @ Q.T


# ================================================================ analytic cases

# pendulum
M_P, L_P, I_P = 1.7, 0.45, 0.031
# double pendulum: masses, link length, CoM distances, inertias about the CoM (y axis)
M1, M2, L1, LC1, LC2, I1, I2 = 2.1, 1.3, 0.6, 0.27, 0.31, 0.07, 0.04
# slide: mass and (tilted) axis
M_S, AXIS_S = 3.2, unit([0.6, 0.0, 0.8])
# free flyer: mass, CoM offset, inertia about the CoM (body frame)
M_F = 4.0
C_F = np.array([0.05, -0.03, 0.12])
I_F = _spd(np.random.default_rng(5), 0.2)


def analytic_skeleton() -> Skeleton:
    """Four independent trees on the world: pendulum, double pendulum, slider, flyer."""
    y = np.array([0.0, 1.0, 0.0])
    z3 = np.zeros(3)
    return Skeleton(
        body_names=("pendulum", "link1", "link2", "slider", "flyer"),
        parent=(-1, -1, 1, -1, -1),
        joints=(
            Hinge("swing", axis=y, anchor=z3),
            Hinge("shoulder", axis=y, anchor=z3),
            Hinge("elbow", axis=y, anchor=z3),
            Slide("rail", axis=AXIS_S, anchor=z3),
            Free("fly"),
        ),
        joint_body=(0, 1, 2, 3, 4),
        mass=np.array([M_P, M1, M2, M_S, M_F]),
        com=np.array([[0, 0, -L_P], [0, 0, -LC1], [0, 0, -LC2], [0.1, 0.2, 0.0], C_F]),
        inertia=np.stack(
            [
                np.diag([0.03, I_P, 0.02]),
                np.diag([0.06, I1, 0.02]),
                np.diag([0.035, I2, 0.01]),
                np.diag([0.1, 0.1, 0.1]),
                I_F,
            ]
        ),
        body_pos=np.array([[0, 0, 2.0], [1.0, 0, 2.0], [0, 0, -L1], [0, 1.0, 0], [0, 0, 0]]),
        body_quat=np.tile([1.0, 0, 0, 0], (5, 1)),
        gravity=np.array([0.0, 0.0, -G]),
    )


def _random_analytic_state(rng):
    q = np.concatenate([rng.uniform(-2, 2, 4), rng.normal(0, 0.5, 3), unit(rng.normal(size=4))])
    return q, rng.normal(0, 2.0, 10), rng.normal(0, 5.0, 10)


@jit
def _id_and_back(skel, q, qd, qdd):
    res = jaxbio.inverse_dynamics(skel, q, qd, qdd)
    return res, jaxbio.forward_dynamics(skel, q, qd, res.tau)


@pytest.fixture(scope="module")
def analytic():
    skel = analytic_skeleton().validate()
    states = [_random_analytic_state(RNG) for _ in range(5)]
    outs = [_id_and_back(skel, *map(jnp.asarray, s)) for s in states]
    return skel, states, [o[0] for o in outs], [o[1] for o in outs]


def test_single_pendulum(analytic):
    _, states, results, _ = analytic
    for (q, _, qdd), res in zip(states, results, strict=True):
        expect = M_P * G * L_P * np.sin(q[0]) + (I_P + M_P * L_P**2) * qdd[0]
        assert abs(float(res.tau[0]) - expect) < 1e-10 * max(1.0, abs(expect))


def test_double_pendulum(analytic):
    """Spong & Vidyasagar's equations with angles from the downward vertical."""
    _, states, results, _ = analytic
    for (q, qd, qdd), res in zip(states, results, strict=True):
        t1, t2 = q[1], q[2]
        d1, d2 = qd[1], qd[2]
        c2, s2 = np.cos(t2), np.sin(t2)
        m11 = M1 * LC1**2 + M2 * (L1**2 + LC2**2 + 2 * L1 * LC2 * c2) + I1 + I2
        m12 = M2 * (LC2**2 + L1 * LC2 * c2) + I2
        m22 = M2 * LC2**2 + I2
        h = -M2 * L1 * LC2 * s2
        g1 = (M1 * LC1 + M2 * L1) * G * np.sin(t1) + M2 * LC2 * G * np.sin(t1 + t2)
        g2 = M2 * LC2 * G * np.sin(t1 + t2)
        tau1 = m11 * qdd[1] + m12 * qdd[2] + h * (2 * d1 * d2 + d2**2) + g1
        tau2 = m12 * qdd[1] + m22 * qdd[2] - h * d1**2 + g2
        np.testing.assert_allclose(res.tau[1:3], [tau1, tau2], rtol=1e-10, atol=1e-10)


def test_slide_mass(analytic):
    skel, states, results, _ = analytic
    for (_, _, qdd), res in zip(states, results, strict=True):
        gvec = np.asarray(skel.gravity)
        expect = M_S * (qdd[3] - AXIS_S @ gvec)
        assert abs(float(res.tau[3]) - expect) < 1e-10 * max(1.0, abs(expect))
        # the rail carries the whole force m (a - g)
        np.testing.assert_allclose(
            res.joint_force[3], M_S * (AXIS_S * qdd[3] - gvec), rtol=0, atol=1e-10
        )


def test_free_body_in_flight(analytic):
    """Newton's law at the CoM and Euler's equations in the body frame, moved to the origin."""
    skel, states, results, _ = analytic
    gvec = np.asarray(skel.gravity)
    for (q, qd, qdd), res in zip(states, results, strict=True):
        R = _quat_to_matrix(q[7:11])
        w_b = qd[7:10]  # the origin velocity qd[4:7] does not enter tau
        a, dw_b = qdd[4:7], qdd[7:10]
        w, dw = R @ w_b, R @ dw_b
        r = R @ C_F
        a_com = a + np.cross(dw, r) + np.cross(w, np.cross(w, r))
        force = M_F * (a_com - gvec)
        n_com_b = I_F @ dw_b + np.cross(w_b, I_F @ w_b)  # Euler's equations
        n_origin_b = n_com_b + np.cross(C_F, R.T @ force)
        np.testing.assert_allclose(res.tau[4:7], force, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(res.tau[7:10], n_origin_b, rtol=1e-10, atol=1e-10)
        # the world's reaction on the flyer is the same wrench, in world frame
        np.testing.assert_allclose(res.joint_force[4], force, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(res.joint_moment[4], R @ n_origin_b, rtol=1e-10, atol=1e-10)


def test_pendulum_reaction_is_newton_at_the_com(analytic):
    _, states, results, _ = analytic
    for (q, qd, qdd), res in zip(states, results, strict=True):
        s, c = np.sin(q[0]), np.cos(q[0])
        # CoM at (-L sin q, 0, -L cos q) below the pivot
        a_com = L_P * np.array([-c * qdd[0] + s * qd[0] ** 2, 0.0, s * qdd[0] + c * qd[0] ** 2])
        np.testing.assert_allclose(
            res.joint_force[0], M_P * (a_com - [0, 0, -G]), rtol=0, atol=1e-10
        )


# ================================================================ MuJoCo reference

NSTATE = 4
H_FD = 1e-5  # [s]: truncation O(h^2) ~1e-9 relative, rounding ~1e-10


def _kinetic_energy(skel, q, qd):
    kin = jaxbio.forward_kinematics(skel, q, qd)
    r = jnp.einsum("bij,bj->bi", kin.rotation, skel.com)
    v_com = kin.linear_velocity + jnp.cross(kin.angular_velocity, r)
    w_b = jnp.einsum("bji,bj->bi", kin.rotation, kin.angular_velocity)
    rot = 0.5 * jnp.einsum("bi,bij,bj->", w_b, skel.inertia, w_b)
    return 0.5 * (skel.mass * (v_com**2).sum(-1)).sum() + rot


@jit
def _all_dynamics(skel, q, qd, qdd):
    """The dynamics outputs of one frame, so that the model compiles a single program."""
    return dict(
        res=jaxbio.inverse_dynamics(skel, q, qd, qdd),
        M=jaxbio.mass_matrix(skel, q),
        bias=jaxbio.bias_forces(skel, q, qd),
        tau_no_qdd=jaxbio.inverse_dynamics(skel, q, qd, jnp.zeros_like(qd)).tau,
        static=jaxbio.quasi_static(skel, q),
        ke=_kinetic_energy(skel, q, qd),
    )


@pytest.fixture(scope="module")
def tree():
    """TREE_XML, NSTATE random states plus q(-h), q(+h) along state 0, jaxbio and MuJoCo outputs."""
    m = pure_rigid_body(mujoco.MjModel.from_xml_string(TREE_XML))
    skel = jaxbio.load_mjcf(m)
    rng = np.random.default_rng(11)
    states = [random_state(m, rng) for _ in range(NSTATE)]
    q0, qd0, qdd0 = states[0]
    for t in (-H_FD, H_FD):
        qt = q0.copy()
        mujoco.mj_integratePos(m, qt, qd0 * t + 0.5 * qdd0 * t * t, 1.0)
        states.append((qt, qd0 + qdd0 * t, qdd0))
    outs = [_all_dynamics(skel, *map(jnp.asarray, s)) for s in states]
    out = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *outs)
    refs = [mujoco_dynamics(m, *s) for s in states[:NSTATE]]
    ref = {k: np.stack([r[k] for r in refs]) for k in refs[0]}
    return m, skel, states, out, ref


@pytest.mark.parametrize("field", ["tau", "joint_force", "joint_moment", "M"])
def test_tree_matches_mujoco(tree, field):
    _, _, _, out, ref = tree
    got = out["M"] if field == "M" else getattr(out["res"], field)
    got = got[:NSTATE]
    assert got.shape == ref[field].shape
    assert rel_err(got, ref[field]) < 1e-12, (field, rel_err(got, ref[field]))


def test_moment_about_other_points(tree):
    """moment_about(c) with c MuJoCo's subtree CoM of the root is cfrc_int's moment, unchanged."""
    _, _, _, out, ref = tree
    res = jax.tree_util.tree_map(lambda x: x[:NSTATE], out["res"])
    got = jax.vmap(lambda r, c: r.moment_about(c))(res, ref["root_com"])
    assert rel_err(got, ref["moment_about_root_com"]) < 1e-12


def test_massless_welded_body_transmits_the_wrench(tree):
    """The massless 'frame' carries exactly what its only child 'arm' carries."""
    _, skel, _, out, _ = tree
    res = out["res"]
    f, a = skel.body_index("frame"), skel.body_index("arm")
    np.testing.assert_allclose(res.joint_force[:, f], res.joint_force[:, a], rtol=0, atol=1e-12)
    # moments about the two origins differ by the lever arm
    arm_about_frame = res.joint_moment[:, a] + np.cross(
        res.body_position[:, a] - res.body_position[:, f], res.joint_force[:, a]
    )
    np.testing.assert_allclose(res.joint_moment[:, f], arm_about_frame, rtol=0, atol=1e-12)


def test_zero_acceleration_gives_bias_forces(tree):
    out = tree[3]
    assert rel_err(out["tau_no_qdd"], out["bias"]) < 1e-14


def test_mass_matrix_times_qdd_plus_bias_is_tau(tree):
    _, _, states, out, _ = tree
    qdd = np.stack([s[2] for s in states])
    lhs = np.einsum("kij,kj->ki", out["M"], qdd) + out["bias"]
    assert rel_err(lhs, out["res"].tau) < 1e-13


def test_mass_matrix_is_symmetric_positive_definite(tree):
    M = tree[3]["M"]
    np.testing.assert_array_equal(M, np.swapaxes(M, 1, 2))
    assert np.linalg.eigvalsh(M).min() > 0


def test_root_carries_the_weight_at_rest(tree):
    _, skel, _, out, _ = tree
    np.testing.assert_allclose(
        out["static"].joint_force[:, 0],
        np.broadcast_to(-skel.total_mass * np.asarray(skel.gravity), (NSTATE + 2, 3)),
        rtol=1e-13,
    )


def test_forward_dynamics_inverts_inverse_dynamics(analytic):
    _, states, _, qdd_back = analytic
    assert rel_err(np.stack(qdd_back), np.stack([s[2] for s in states])) < 1e-12


def test_kinetic_energy_from_mass_matrix_equals_segment_sum(tree):
    _, _, states, out, _ = tree
    qd = np.stack([s[1] for s in states])
    ke_M = 0.5 * np.einsum("ki,kij,kj->k", qd, out["M"], qd)
    np.testing.assert_allclose(ke_M, out["ke"], rtol=1e-13)


def test_power_balance(tree):
    """d/dt KE = qd . (tau - g(q)) along q(t) = q0 (+) (qd t + qdd t^2 / 2), central differences."""
    _, _, states, out, _ = tree
    qd = states[0][1]
    dke = (out["ke"][NSTATE + 1] - out["ke"][NSTATE]) / (2 * H_FD)
    power = qd @ (out["res"].tau[0] - out["static"].tau[0])
    assert abs(dke - power) < 2e-8 * abs(power)


# ================================================================ benchmark models


_INVERSE_DYNAMICS = jit(jaxbio.inverse_dynamics)


def _compare_with_mujoco(m, skel, nstate, rng):
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(1, m.nbody)]
    assert list(skel.body_names) == names
    worst = {}
    for _ in range(nstate):
        q, qd, qdd = random_state(m, rng)
        ref = mujoco_dynamics(m, q, qd, qdd, want_mass_matrix=False)
        res = _INVERSE_DYNAMICS(skel, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd))
        for k in ("tau", "joint_force", "joint_moment"):
            worst[k] = max(worst.get(k, 0.0), rel_err(getattr(res, k), ref[k]))
    return worst


def test_human44_matches_mujoco(bench_models):
    path = bench_models / "human44.xml"
    m = pure_rigid_body(mujoco.MjModel.from_xml_path(str(path)))
    skel = jaxbio.load_mjcf(path)
    assert (skel.nq, skel.nv) == (44, 43)
    worst = _compare_with_mujoco(m, skel, 2, np.random.default_rng(44))
    assert max(worst.values()) < 1e-12, worst


def test_myolegs_matches_mujoco(shared_data):
    path = shared_data / "myosuite_myo_sim_myolegs" / "myo_sim" / "leg" / "myolegs.xml"
    if not path.exists():
        pytest.skip(f"{path} not found")
    m = pure_rigid_body(mujoco.MjModel.from_xml_path(str(path)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        skel = jaxbio.load_mjcf(path)
    worst = _compare_with_mujoco(m, skel, 2, np.random.default_rng(35))
    assert max(worst.values()) < 1e-12, worst


# ================================================================ external loads


LOADS_XML = """
<mujoco model="loads">
  <compiler angle="radian"/>
  <worldbody>
    <body name="post" pos="0 0 0.5" quat="0.9 0.1 0.3 0.2">
      <inertial pos="0.05 -0.02 0.1" mass="2" fullinertia="0.05 0.04 0.03 0.001 0.002 -0.001"/>
    </body>
    <body name="cart" pos="1 0 0" quat="0.8 0.2 0.1 0.3">
      <joint name="cart_x" type="slide" axis="1 0.2 0"/>
      <inertial pos="0.1 0 0.05" mass="3" diaginertia="0.06 0.05 0.04"/>
    </body>
    <body name="flap" pos="0 1 0.3" euler="0.3 0.1 0">
      <joint name="flap_z" type="hinge" axis="0.1 0 1" pos="0 0.1 0" ref="0.3"/>
      <inertial pos="0.2 0.05 0" mass="1.5" diaginertia="0.03 0.04 0.05"/>
    </body>
    <body name="upper" pos="1 1 1">
      <joint name="ball" type="ball" pos="0 0 0.05"/>
      <inertial pos="0 0.02 -0.2" mass="2.5" diaginertia="0.05 0.05 0.01"/>
      <body name="lower" pos="0 0 -0.4" quat="0.9 0.3 0 0.1">
        <joint name="hinge" type="hinge" axis="0 1 0" pos="0.02 0 0"/>
        <inertial pos="0 0 -0.2" mass="1.2" diaginertia="0.02 0.02 0.005"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
LOADED = (0, 1, 2, 4)  # post, cart, flap, lower


@jit
def _loaded(skel, q, qd, qdd, loads):
    res = jaxbio.inverse_dynamics(skel, q, qd, qdd, loads)
    z = jnp.zeros_like(qd)
    return dict(
        res=res,
        free=jaxbio.inverse_dynamics(skel, q, qd, qdd).tau,
        static=jaxbio.quasi_static(skel, q, loads),
        rest=jaxbio.inverse_dynamics(skel, q, z, z, loads),
        qdd_back=jaxbio.forward_dynamics(skel, q, qd, res.tau, loads),
    )


@pytest.fixture(scope="module")
def loaded():
    """Random states and loads on four bodies; jaxbio's outputs and MuJoCo's kinematics."""
    m = mujoco.MjModel.from_xml_string(LOADS_XML)
    skel = jaxbio.load_mjcf(m).validate()
    rng = np.random.default_rng(21)
    cases = []
    for _ in range(3):
        q, qd, qdd = random_state(m, rng)
        loads = ExternalLoads(
            LOADED,
            rng.normal(0, 50, (4, 3)),
            rng.normal(0, 0.5, (4, 3)) + np.array([0, 0, 0.5]),
            rng.normal(0, 5, (4, 3)),
        )
        out = _loaded(skel, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd), loads)
        d = mujoco.MjData(m)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        cases.append(((q, qd, qdd), loads, out, d))
    return m, skel, cases


def test_welded_body_reaction_is_minus_load_and_weight(loaded):
    _, skel, cases = loaded
    g = np.asarray(skel.gravity)
    for _, loads, out, d in cases:
        res = out["res"]
        o, c, m = d.xpos[1], d.xipos[1], float(skel.mass[0])
        f, p, n = (np.asarray(x[0]) for x in (loads.force, loads.point, loads.moment))
        np.testing.assert_allclose(res.joint_force[0], -f - m * g, rtol=0, atol=1e-11)
        expect = -(n + np.cross(p - o, f)) - np.cross(c - o, m * g)
        np.testing.assert_allclose(res.joint_moment[0], expect, rtol=0, atol=1e-11)


def test_slide_and_hinge_balance_the_loads_at_rest(loaded):
    _, skel, cases = loaded
    g = np.asarray(skel.gravity)
    for _, loads, out, d in cases:
        tau = np.asarray(out["static"].tau)
        # cart: the slide balances load and weight along its world axis
        f1 = np.asarray(loads.force[1])
        expect = -d.xaxis[0] @ (f1 + float(skel.mass[1]) * g)
        assert abs(tau[0] - expect) < 1e-11 * max(1.0, abs(expect))
        # flap: moments about the hinge axis through its world anchor
        axis, anchor = d.xaxis[1], d.xanchor[1]
        f2, p2, n2 = (np.asarray(x[2]) for x in (loads.force, loads.point, loads.moment))
        moment = (
            n2 + np.cross(p2 - anchor, f2) + np.cross(d.xipos[3] - anchor, float(skel.mass[2]) * g)
        )
        assert abs(tau[1] + axis @ moment) < 1e-11 * max(1.0, np.abs(moment).max())


def test_loads_enter_as_minus_jacobian_transpose(loaded):
    """tau(loads) - tau(no loads) = -sum_k (Jv_k^T f_k + Jw_k^T n_k), J^T from mj_applyFT."""
    m, _, cases = loaded
    for _, loads, out, d in cases:
        qfrc = np.zeros(m.nv)
        for k, b in enumerate(loads.body):
            f, p, n = (np.asarray(x[k]) for x in (loads.force, loads.point, loads.moment))
            mujoco.mj_applyFT(m, d, f, n, p, b + 1, qfrc)
        got = np.asarray(out["res"].tau - out["free"])
        assert rel_err(got, -qfrc) < 1e-12


def test_quasi_static_and_forward_dynamics_with_loads(loaded):
    *_, cases = loaded
    for (_, _, qdd), _, out, _ in cases:
        for field in ("tau", "joint_force", "joint_moment"):
            np.testing.assert_array_equal(
                getattr(out["static"], field), getattr(out["rest"], field)
            )
        assert rel_err(out["qdd_back"], qdd) < 1e-12


def test_loads_on_by_names(loaded):
    _, skel, cases = loaded
    loads = cases[0][1]
    named = ExternalLoads.on(
        skel, ["post", "cart", 2, "lower"], loads.force, loads.point, loads.moment
    )
    assert named.body == LOADED and named.nload == 4
    for k in ("force", "point", "moment"):
        np.testing.assert_array_equal(getattr(named, k), getattr(loads, k))
    # point and moment default to the world origin and zero
    bare = ExternalLoads.on(skel, ["cart"], np.ones((1, 3)))
    np.testing.assert_array_equal(bare.point, 0.0)
    np.testing.assert_array_equal(bare.moment, 0.0)
    with pytest.raises(KeyError, match="no body named 'wheel'"):
        ExternalLoads.on(skel, ["wheel"], np.ones((1, 3)))
    both = named.concat(bare)
    assert both.body == LOADED + (1,) and both.force.shape == (5, 3)


def test_load_errors_name_the_argument(loaded):
    _, skel, _ = loaded
    f = np.ones((2, 3))
    with pytest.raises(
        ValueError, match="ExternalLoads.force must have shape .*nload = 2.*\\(3,\\)"
    ):
        ExternalLoads((0, 1), np.ones(3), f, f)
    with pytest.raises(ValueError, match="ExternalLoads.point must have shape .*got \\(2, 2\\)"):
        ExternalLoads((0, 1), f, np.ones((2, 2)), f)
    with pytest.raises(ValueError, match="ExternalLoads.moment .*nload = 2.*got \\(3, 3\\)"):
        ExternalLoads((0, 1), f, f, np.ones((3, 3)))
    q, z = skel.neutral_q(), jnp.zeros(skel.nv)
    bad = ExternalLoads((0, 9), f, f, f)
    with pytest.raises(ValueError, match="`loads` acts on body index 9, not in \\[0, 5\\)"):
        jaxbio.inverse_dynamics(skel, q, z, z, bad)
    with pytest.raises(ValueError, match="`loads` acts on body index -1"):
        jaxbio.quasi_static(skel, q, ExternalLoads((-1,), f[:1], f[:1], f[:1]))
    traj = ExternalLoads((0, 1), np.ones((7, 2, 3)), np.ones((7, 2, 3)), np.ones((7, 2, 3)))
    with pytest.raises(ValueError, match="`loads` must hold one frame.*\\(7, 2, 3\\).*vmap"):
        jaxbio.inverse_dynamics(skel, q, z, z, traj)
    with pytest.raises(TypeError, match="`loads` must be jaxbio.ExternalLoads or None, got dict"):
        jaxbio.forward_dynamics(skel, q, z, z, {"force": f})


def test_loads_on_accepts_numpy_integer_indices(loaded):
    _, skel, _ = loaded
    loads = ExternalLoads.on(skel, np.array([0, 2]), np.ones((2, 3)))
    assert loads.body == (0, 2)


def test_loads_with_mismatched_leading_axes_name_the_argument(loaded):
    _, skel, _ = loaded
    q, z = skel.neutral_q(), jnp.zeros(skel.nv)
    with pytest.raises(ValueError, match="`loads`|ExternalLoads"):
        loads = ExternalLoads((0,), np.ones((1, 3)), np.ones((4, 1, 3)), np.zeros((1, 3)))
        jaxbio.inverse_dynamics(skel, q, z, z, loads)


# ================================================================ gradients


def _grad_skeleton():
    """Small but complete: ball root with an anchor, hinge child with anchor and ref."""
    rng = np.random.default_rng(4)
    return Skeleton(
        body_names=("upper", "lower"),
        parent=(-1, 0),
        joints=(
            Ball("ball", anchor=np.array([0.01, -0.02, 0.05])),
            Hinge("hinge", axis=unit([0.2, 1.0, 0.1]), anchor=np.array([0.02, 0.0, 0.01]), ref=0.1),
        ),
        joint_body=(0, 1),
        mass=np.array([2.5, 1.2]),
        com=rng.normal(0, 0.1, (2, 3)),
        inertia=np.stack([_spd(rng, 0.05) for _ in range(2)]),
        body_pos=np.array([[0.1, 0.0, 1.0], [0.0, 0.03, -0.4]]),
        body_quat=np.stack([unit(rng.normal(size=4)) for _ in range(2)]),
    )


@pytest.fixture(scope="module")
def grad_case():
    skel = _grad_skeleton().validate()
    rng = np.random.default_rng(9)
    q = jnp.asarray(np.concatenate([unit(rng.normal(size=4)), [0.4]]))
    qd, qdd = jnp.asarray(rng.normal(size=4)), jnp.asarray(rng.normal(size=4))
    return skel, q, qd, qdd


def _reactions(res):
    return jnp.concatenate([res.tau, res.joint_force.ravel(), res.joint_moment.ravel()])


def test_gradients_with_respect_to_state(grad_case):
    skel, q, qd, qdd = grad_case

    def f(s):
        return _reactions(jaxbio.inverse_dynamics(skel, s["q"], s["qd"], s["qdd"]))

    check_grads(f, (dict(q=q, qd=qd, qdd=qdd),))


def test_gradients_with_respect_to_parameters(grad_case):
    skel, q, qd, qdd = grad_case
    names = ("mass", "com", "inertia", "body_pos", "anchor0", "anchor1", "axis1")

    def where(s):
        return (
            s.mass,
            s.com,
            s.inertia,
            s.body_pos,
            s.joints[0].anchor,
            s.joints[1].anchor,
            s.joints[1].axis,
        )

    def f(p):
        s = eqx.tree_at(where, skel, tuple(p[k] for k in names))
        return _reactions(jaxbio.inverse_dynamics(s, q, qd, qdd))

    p = dict(zip(names, where(skel), strict=True))
    check_grads(f, (p,))


def _chain_xml(n):
    bodies = ""
    for k in range(n):
        bodies += (
            f'<body name="b{k}" pos="0 0 -0.3"><joint name="j{k}" type="hinge" axis="0 1 0"/>'
            '<inertial pos="0 0 -0.15" mass="1" diaginertia="0.01 0.01 0.002"/>'
        )
    bodies += "</body>" * n
    return f'<mujoco><worldbody><body name="root" pos="0 0 2">{bodies}</body></worldbody></mujoco>'


def _count_eqns(jaxpr):
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            n += _count_eqns(sub)
    return n


def test_level_engine_program_does_not_grow_with_depth():
    """The level recursions are loops over the depth: a chain of 24 bodies traces to the same
    program as a chain of 6 (fast compilation of deep models and of their gradients)."""
    sizes = []
    for n in (6, 24):
        skel = jaxbio.load_mjcf(_chain_xml(n))
        q = jnp.zeros(skel.nv)

        def f(q, skel=skel):
            return jaxbio.inverse_dynamics(skel, q, q, q, method="levels").tau.sum()

        sizes.append(
            (
                _count_eqns(jax.make_jaxpr(f)(q).jaxpr),
                _count_eqns(jax.make_jaxpr(jax.grad(f))(q).jaxpr),
            )
        )
    assert sizes[0] == sizes[1], sizes
    # and the deep chain is right: tilted by th at its first joint, joint j holds the bodies
    # below it, |tau_j| = m g sin(th) sum_{k >= j} (0.3 (k - j) + 0.15)
    n, th = 24, 0.4
    skel = jaxbio.load_mjcf(_chain_xml(n))
    q = jnp.zeros(skel.nv).at[0].set(th)
    tau = np.asarray(jaxbio.quasi_static(skel, q).tau)
    arm = np.array([sum(0.3 * (k - j) + 0.15 for k in range(j, n)) for j in range(n)])
    np.testing.assert_allclose(np.abs(tau), 9.81 * np.sin(th) * arm, rtol=1e-12)
