"""The unrolled inverse dynamics engine (``method="unrolled"``) against the level-vectorised one
(``method="levels"``) and MuJoCo C (``mj_inverse``, ``cfrc_int``), with and without external
loads, in float64 and float32, for gradients, and the dispatch of ``method``."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco_reference import (
    TREE_FLYER_XML,
    mujoco_dynamics,
    pure_rigid_body,
    random_states,
    rel_err,
)

import jaxbio
from jaxbio import ExternalLoads, Hinge, Skeleton, _unrolled
from jaxbio._xla import fast_compile_options
from jaxbio.joints import CustomJoint

FAST_COMPILE = fast_compile_options()
FIELDS = ("tau", "joint_force", "joint_moment", "body_position")


def _both(skel, loads_body=None, dtype=None):
    """One jitted, vmapped program returning both engines' results (one compilation)."""

    def one(q, qd, qdd, lf=None, lp=None, lm=None):
        loads = None if loads_body is None else ExternalLoads(loads_body, lf, lp, lm)
        return (
            jaxbio.inverse_dynamics(skel, q, qd, qdd, loads, method="unrolled"),
            jaxbio.inverse_dynamics(skel, q, qd, qdd, loads, method="levels"),
        )

    return jax.jit(jax.vmap(one), compiler_options=FAST_COMPILE)


def _model(source):
    if source.endswith(".xml") and "\n" not in source:
        m = mujoco.MjModel.from_xml_path(source)
    else:
        m = mujoco.MjModel.from_xml_string(source)
    return pure_rigid_body(m)


@pytest.fixture
def models(bench_models):
    return {
        "tree": TREE_FLYER_XML,
        "planar8": str(bench_models / "planar8.xml"),
        "human44": str(bench_models / "human44.xml"),
    }


@pytest.mark.parametrize("name", ["tree", "planar8", "human44"])
def test_matches_levels_and_mujoco(models, name):
    m = _model(models[name])
    skel = jaxbio.load_mjcf(m, warn=False)
    assert _unrolled.supports(skel)
    q, qd, qdd = random_states(m, 3, np.random.default_rng(7))
    unrolled, levels = _both(skel)(*map(jnp.asarray, (q, qd, qdd)))
    for field in FIELDS:
        got, ref = getattr(unrolled, field), getattr(levels, field)
        assert got.shape == ref.shape and got.dtype == ref.dtype
        assert rel_err(got, ref) < 1e-13, (field, rel_err(got, ref))
    for k in range(q.shape[0]):
        ref = mujoco_dynamics(m, q[k], qd[k], qdd[k], want_mass_matrix=False)
        for field, val in ref.items():
            got = getattr(unrolled, field)[k]
            assert rel_err(got, val) < 1e-12, (field, rel_err(got, val))


def test_with_loads_matches_levels_and_jacobian_transpose():
    m = _model(TREE_FLYER_XML)
    skel = jaxbio.load_mjcf(m, warn=False)
    rng = np.random.default_rng(3)
    q, qd, qdd = random_states(m, 3, rng)
    bodies = (0, 2, 3, 6, 7)  # base (welded), frame (massless), arm, flyer (free), flap
    n = len(bodies)
    lf = rng.normal(0, 50, (3, n, 3))
    lp = rng.normal(0, 0.5, (3, n, 3))
    lm = rng.normal(0, 5, (3, n, 3))
    args = [jnp.asarray(x) for x in (q, qd, qdd, lf, lp, lm)]
    unrolled, levels = _both(skel, bodies)(*args)
    for field in FIELDS:
        assert rel_err(getattr(unrolled, field), getattr(levels, field)) < 1e-13, field
    # tau(loads) - tau(no loads) = -J^T f from mj_applyFT
    free, _ = _both(skel)(*args[:3])
    for k in range(3):
        d = mujoco.MjData(m)
        d.qpos[:] = q[k]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        qfrc = np.zeros(m.nv)
        for i, b in enumerate(bodies):
            mujoco.mj_applyFT(m, d, lf[k, i], lm[k, i], lp[k, i], b + 1, qfrc)
        assert rel_err(unrolled.tau[k] - free.tau[k], -qfrc) < 1e-12


SMALL_XML = """
<mujoco model="unrolled_small">
  <worldbody>
    <body name="upper" pos="0.1 0 1" quat="0.9 0.1 0.3 0.2">
      <joint name="ball" type="ball" pos="0.01 -0.02 0.05"/>
      <inertial pos="0 0.02 -0.2" mass="2.5" fullinertia="0.05 0.045 0.02 0.001 0.002 -0.001"/>
      <body name="lower" pos="0 0.03 -0.4" euler="0.2 0.1 0">
        <joint name="hinge" type="hinge" axis="0.2 1 0.1" pos="0.02 0 0.01" ref="0.1"/>
        <joint name="slide" type="slide" axis="0 0.3 1"/>
        <inertial pos="0 0 -0.2" mass="1.2" diaginertia="0.02 0.02 0.005"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_traced_skeleton_and_quasi_static():
    """A skeleton passed as a jit argument takes the unfolded path; quasi_static dispatches."""
    m = _model(SMALL_XML)
    skel = jaxbio.load_mjcf(m, warn=False)
    q, qd, qdd = map(jnp.asarray, random_states(m, 2, np.random.default_rng(5)))

    def one(s, q, qd, qdd):
        z = jnp.zeros_like(qd)
        return (
            jaxbio.inverse_dynamics(s, q, qd, qdd, method="unrolled"),
            jaxbio.inverse_dynamics(s, q, qd, qdd, method="levels"),
            jaxbio.quasi_static(skel, q),
            jaxbio.inverse_dynamics(s, q, z, z, method="levels"),
        )

    f = jax.jit(jax.vmap(one, (None, 0, 0, 0)), compiler_options=FAST_COMPILE)
    unrolled, levels, static, rest = f(skel, q, qd, qdd)
    for field in FIELDS:
        assert rel_err(getattr(unrolled, field), getattr(levels, field)) < 1e-13, field
        assert rel_err(getattr(static, field), getattr(rest, field)) < 1e-13, field


def test_float32_smoke(bench_models):
    m = _model(str(bench_models / "planar8.xml"))
    skel = jaxbio.load_mjcf(m, warn=False)
    q, qd, qdd = random_states(m, 4, np.random.default_rng(8))
    ref, _ = _both(skel)(*map(jnp.asarray, (q, qd, qdd)))
    s32 = skel.astype(jnp.float32)
    got, lev = _both(s32)(*(jnp.asarray(x, jnp.float32) for x in (q, qd, qdd)))
    for field in FIELDS:
        assert getattr(got, field).dtype == jnp.float32
        assert rel_err(getattr(got, field), getattr(ref, field)) < 1e-5, field
        assert rel_err(getattr(got, field), getattr(lev, field)) < 1e-5, field


@pytest.mark.slow
def test_gradient_matches_levels():
    m = _model(TREE_FLYER_XML)
    skel = jaxbio.load_mjcf(m, warn=False)
    q, qd, qdd = random_states(m, 2, np.random.default_rng(9))
    w = jnp.asarray(np.random.default_rng(1).normal(size=m.nv))

    def loss(q, qd, qdd, method):
        res = jaxbio.inverse_dynamics(skel, q, qd, qdd, method=method)
        return (w * res.tau).sum() + (res.joint_moment**2).sum()

    def both(q, qd, qdd):
        g = jax.grad(loss, argnums=(0, 1, 2))
        return g(q, qd, qdd, "unrolled"), g(q, qd, qdd, "levels")

    gu, gl = jax.jit(jax.vmap(both), compiler_options=FAST_COMPILE)(*map(jnp.asarray, (q, qd, qdd)))
    for a, b in zip(gu, gl, strict=True):
        assert rel_err(a, b) < 1e-12


def _custom_skeleton():
    def transform(q, params):
        c, s = jnp.cos(q[0]), jnp.sin(q[0])
        R = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return R, params * q[0]

    z3 = np.zeros(3)
    return Skeleton(
        body_names=("a", "b"),
        parent=(-1, 0),
        joints=(
            Hinge("h", axis=np.array([0.0, 1.0, 0.0]), anchor=z3),
            CustomJoint("c", transform=transform, params=jnp.array([0.0, 0.0, 0.1]), ncoord=1),
        ),
        joint_body=(0, 1),
        mass=np.array([1.0, 2.0]),
        com=np.array([[0.0, 0.0, -0.2], [0.1, 0.0, 0.0]]),
        inertia=np.stack([np.eye(3) * 0.01] * 2),
        body_pos=np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -0.4]]),
        body_quat=np.tile([1.0, 0.0, 0.0, 0.0], (2, 1)),
    )


def test_other_joints_are_not_supported_and_auto_falls_back():
    skel = _custom_skeleton()
    assert not _unrolled.supports(skel)
    q = jnp.asarray([0.3, -0.2])
    with pytest.raises(NotImplementedError, match="joint 'c' of type CustomJoint"):
        jaxbio.inverse_dynamics(skel, q, q, q, method="unrolled")
    auto = jaxbio.inverse_dynamics(skel, q, q, q, method="auto")
    levels = jaxbio.inverse_dynamics(skel, q, q, q, method="levels")
    np.testing.assert_array_equal(auto.tau, levels.tau)


def test_method_is_checked_and_auto_picks_the_engine(monkeypatch):
    m = _model(TREE_FLYER_XML)
    skel = jaxbio.load_mjcf(m, warn=False)
    q, z = skel.neutral_q(), jnp.zeros(skel.nv)
    with pytest.raises(ValueError, match="`method` must be one of .*'auto'.*got 'fast'"):
        jaxbio.inverse_dynamics(skel, q, z, z, method="fast")
    calls = []
    real = _unrolled.rnea
    monkeypatch.setattr(_unrolled, "rnea", lambda *a, **k: calls.append(1) or real(*a, **k))
    qs = jnp.stack([q] * _unrolled.MIN_BATCH)

    def auto(s, q):
        return jaxbio.inverse_dynamics(s, q, z, z)

    jax.eval_shape(jax.vmap(lambda q: auto(skel, q)), qs)
    assert len(calls) == 1  # concrete skeleton, vmapped frames: unrolled
    jax.eval_shape(jax.vmap(jax.grad(lambda q: auto(skel, q).tau.sum())), qs)
    jax.eval_shape(jax.grad(lambda qs: jax.vmap(lambda q: auto(skel, q))(qs).tau.sum()), qs)
    jax.eval_shape(lambda q: auto(skel, q), q)
    jax.eval_shape(jax.vmap(auto, (None, 0)), skel, qs)
    jax.eval_shape(jax.vmap(lambda q: auto(skel, q)), qs[:2])
    assert len(calls) == 1  # differentiated, one frame, traced skeleton, small batch: levels


@pytest.mark.parametrize("mode", ["none", "wrench"])
def test_staging_modes_give_the_same_numbers(monkeypatch, mode):
    """The materialisation points (GPU default: none) change the program, not the result."""
    m = _model(
        "<mujoco><worldbody><body><freejoint/><geom size='0.1' mass='3'/>"
        "<body pos='0 0.1 -0.4'><joint type='ball'/><geom size='0.05' mass='1'/>"
        "<body pos='0.3 0 0'><joint axis='0 1 0'/><geom size='0.04' mass='0.5'/>"
        "</body></body></body></worldbody></mujoco>"
    )
    skel = jaxbio.load_mjcf(m, warn=False)
    q, qd, qdd = (jnp.asarray(a) for a in random_states(m, 8, np.random.default_rng(3)))

    def run():
        # a fresh function each time, so that the program is traced under the current mode
        f = jax.jit(
            jax.vmap(lambda a, b, c: _unrolled.inverse_dynamics(skel, a, b, c).tau),
            compiler_options=FAST_COMPILE,
        )
        n_eqns = len(
            jax.make_jaxpr(jax.vmap(lambda a, b, c: _unrolled.inverse_dynamics(skel, a, b, c).tau))(
                q, qd, qdd
            ).eqns
        )
        return np.asarray(f(q, qd, qdd)), n_eqns

    monkeypatch.setenv("JAXBIO_UNROLLED_STAGE", "all")
    staged, n_staged = run()
    monkeypatch.setenv("JAXBIO_UNROLLED_STAGE", mode)
    other, n_other = run()
    assert n_other < n_staged  # fewer materialisation points were traced
    np.testing.assert_allclose(other, staged, rtol=1e-12, atol=1e-12 * np.abs(staged).max())
    monkeypatch.setenv("JAXBIO_UNROLLED_STAGE", "some")
    with pytest.raises(ValueError, match="JAXBIO_UNROLLED_STAGE.*'some'"):
        run()
