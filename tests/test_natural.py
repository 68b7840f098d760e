"""Natural coordinates: a second inverse dynamics engine that must agree with the RNEA."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbio
from jaxbio import natural
from jaxbio.inverse_kinematics import retract

# every joint kind, a body with two joints, a welded body, rotated body frames, off-origin
# joint anchors and centres of mass, full inertia tensors
XML = """
<mujoco>
  <worldbody>
    <body name="trunk" pos="0.1 -0.2 1.0" quat="0.9 0.1 0.3 -0.2">
      <freejoint name="root"/>
      <inertial pos="0.02 0.01 0.1" mass="30" fullinertia="1.1 0.9 0.5 0.05 -0.02 0.03"/>
      <body name="arm" pos="0.1 0.2 0.3" quat="0.8 0.0 0.6 0.0">
        <joint name="shoulder" type="ball" pos="0.01 0.02 0.0"/>
        <inertial pos="0.0 0.0 -0.15" mass="2.5" diaginertia="0.02 0.021 0.004"/>
        <body name="forearm" pos="0 0 -0.3" quat="0.7 0.7 0.1 0.0">
          <joint name="elbow" type="hinge" axis="0.6 0.8 0" pos="0 0.01 0.02"/>
          <joint name="slide" type="slide" axis="0 0 1" pos="0 0 0"/>
          <inertial pos="0.01 0.0 -0.12" mass="1.5" diaginertia="0.01 0.011 0.002"/>
          <body name="hand" pos="0 0.02 -0.28" quat="0.9 0 0 0.43">
            <inertial pos="0 0.01 -0.05" mass="0.5" diaginertia="0.001 0.0012 0.0004"/>
          </body>
        </body>
      </body>
      <body name="thigh" pos="0 -0.1 -0.1">
        <joint name="hip" type="hinge" axis="0 1 0" pos="0 0 0.03"/>
        <inertial pos="0.0 0.0 -0.2" mass="8" diaginertia="0.15 0.15 0.03"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def skel():
    return jaxbio.load_mjcf(XML)


def _state(skel, rng, scale=0.7):
    q = retract(skel, skel.neutral_q(jnp.float64), jnp.asarray(rng.normal(size=skel.nv) * scale))
    qd = jnp.asarray(rng.normal(size=skel.nv))
    qdd = jnp.asarray(rng.normal(size=skel.nv))
    return q, qd, qdd


def _loads(skel, rng):
    bodies = [skel.body_index("hand"), skel.body_index("thigh")]
    return jaxbio.ExternalLoads.on(
        skel,
        bodies,
        rng.normal(size=(2, 3)) * 100,
        rng.normal(size=(2, 3)),
        rng.normal(size=(2, 3)) * 5,
    )


@pytest.fixture(scope="module")
def frames(skel):
    """Two random frames with external loads, the natural engine vmapped over them."""
    rng = np.random.default_rng(0)
    states = [_state(skel, rng) for _ in range(2)]
    q, qd, qdd = (jnp.stack(s) for s in zip(*states, strict=True))
    loads = jax.tree.map(lambda *a: jnp.stack(a), *[_loads(skel, rng) for _ in range(2)])
    res = jax.vmap(natural.inverse_dynamics, in_axes=(None, 0, 0, 0, 0))(skel, q, qd, qdd, loads)
    return q, qd, qdd, loads, res


def _frame(tree, k):
    return jax.tree.map(lambda a: a[k], tree)


def test_agrees_with_recursive_newton_euler(skel, frames):
    q, qd, qdd, loads, res = frames
    assert float(res.constraint_residual.max()) < 1e-12
    for k in range(2):
        ref = jaxbio.inverse_dynamics(skel, q[k], qd[k], qdd[k], _frame(loads, k))
        for name in ("tau", "joint_force", "joint_moment", "body_position"):
            a, b = np.asarray(getattr(res, name)[k]), np.asarray(getattr(ref, name))
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.abs(b).max(), err_msg=name)
    # the joint-position rows p - p* = 0 act on the child with -lambda: the joint force
    np.testing.assert_allclose(-res.multipliers[..., 6:9], res.joint_force, rtol=1e-9, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("model", ["planar8", "human44"])
def test_bench_models_agree(bench_models, model):
    skel = jaxbio.load_mjcf(str(bench_models / f"{model}.xml"))
    rng = np.random.default_rng(1)
    q, qd, qdd = _state(skel, rng, 0.5)
    loads = jaxbio.ExternalLoads.on(
        skel, [skel.nbody - 1], rng.normal(size=(1, 3)) * 100, rng.normal(size=(1, 3))
    )
    res = natural.inverse_dynamics(skel, q, qd, qdd, loads)
    ref = jaxbio.inverse_dynamics(skel, q, qd, qdd, loads)
    scale = np.abs(np.asarray(ref.tau)).max()
    for name in ("tau", "joint_force", "joint_moment"):
        np.testing.assert_allclose(
            getattr(res, name), getattr(ref, name), rtol=1e-9, atol=1e-9 * scale, err_msg=name
        )


def test_newton_raphson_converges_from_a_perturbed_guess(skel):
    rng = np.random.default_rng(2)
    q, _, _ = _state(skel, rng)
    exact = natural.coordinates(skel, q)
    guess = exact + 0.05 * rng.normal(size=exact.shape)
    assert float(jnp.abs(natural.constraints(skel, guess, q)).max()) > 1e-3
    x = natural.solve_positions(skel, q, guess)
    np.testing.assert_allclose(x, exact, atol=1e-12)
    assert float(jnp.abs(natural.constraints(skel, x, q)).max()) < 1e-14


def test_tree_ordered_solves_invert_the_dense_constraint_jacobian(skel):
    rng = np.random.default_rng(8)
    q, _, _ = _state(skel, rng)
    x = natural.coordinates(skel, q)
    J = natural.constraint_jacobian(skel, x, q)  # dense, by autodiff of the constraints
    assert abs(np.linalg.det(np.asarray(J))) > 1e-12
    r = jnp.asarray(rng.normal(size=(skel.nbody, 12)))

    @jax.jit
    def solves(x, q, r):
        B = natural._blocks(skel, x, *natural.relative_poses(skel, q))
        return natural._solve(skel, B, r), natural._solve_transposed(skel, B, r)

    y, lam = solves(x, q, r)
    np.testing.assert_allclose(J @ y.reshape(-1), r.reshape(-1), atol=1e-11)
    np.testing.assert_allclose(J.T @ lam.reshape(-1), r.reshape(-1), atol=1e-11)


def test_velocities_and_accelerations_are_time_derivatives(skel, frames):
    q, qd, qdd, _, res = frames
    coords = jax.jit(lambda qq: natural.coordinates(skel, qq))
    h = 1e-4
    for k in range(2):

        def at(t, k=k):
            return coords(retract(skel, q[k], t * qd[k] + 0.5 * t * t * qdd[k]))

        x, xp, xm = at(0.0), at(h), at(-h)
        np.testing.assert_allclose(res.x[k], x, atol=1e-12)
        np.testing.assert_allclose(res.xd[k], (xp - xm) / (2 * h), atol=1e-7)
        np.testing.assert_allclose(res.xdd[k], (xp - 2 * x + xm) / h**2, atol=2e-5)


def test_constant_mass_matrix_gives_the_kinetic_energy(skel, frames):
    q, qd, _, _, res = frames
    M = jax.jit(lambda: natural.mass_matrix(skel))()
    np.testing.assert_allclose(M, M.T, atol=1e-15)
    joint_mass = jax.jit(jax.vmap(lambda qq: jaxbio.mass_matrix(skel, qq)))(q)
    for k in range(2):
        xd = res.xd[k].reshape(-1)
        ke_joint = 0.5 * qd[k] @ joint_mass[k] @ qd[k]
        np.testing.assert_allclose(0.5 * xd @ M @ xd, ke_joint, rtol=1e-12)


def test_generalised_forces_do_the_virtual_work_of_the_loads(skel, frames):
    q, qd, _, loads, res = frames
    no_gravity = jaxbio.Skeleton(
        **{**{f: getattr(skel, f) for f in skel.__dataclass_fields__}, "gravity": jnp.zeros(3)}
    )
    one = _frame(loads, 0)
    Q = jax.jit(lambda x, ld: natural.generalized_forces(no_gravity, x, ld))(res.x[0], one)
    power = jnp.sum(Q * res.xd[0])
    # the same power from the body velocities: f . v(point) + n . omega
    kin = jax.jit(lambda a, b: jaxbio.forward_kinematics(skel, a, b))(q[0], qd[0])
    expected = 0.0
    for k, b in enumerate(one.body):
        v_point = kin.linear_velocity[b] + jnp.cross(
            kin.angular_velocity[b], one.point[k] - kin.position[b]
        )
        expected += one.force[k] @ v_point + one.moment[k] @ kin.angular_velocity[b]
    np.testing.assert_allclose(power, expected, rtol=1e-12)


def test_float32_stays_close_to_float64(skel):
    rng = np.random.default_rng(7)
    q, qd, qdd = _state(skel, rng)
    ref = jaxbio.inverse_dynamics(skel, q, qd, qdd)
    s32 = skel.astype(jnp.float32)
    res = natural.inverse_dynamics(
        s32, q.astype(jnp.float32), qd.astype(jnp.float32), qdd.astype(jnp.float32)
    )
    assert res.tau.dtype == jnp.float32
    scale = float(jnp.abs(ref.tau).max())
    np.testing.assert_allclose(res.tau, ref.tau, atol=1e-4 * scale)


def test_bad_inputs_name_the_argument(skel):
    q = skel.neutral_q(jnp.float64)
    v = jnp.zeros(skel.nv)
    with pytest.raises(ValueError, match=r"`guess` must be natural coordinates of shape"):
        natural.solve_positions(skel, q, jnp.zeros((2, 4, 3)))
    with pytest.raises(ValueError, match="`iterations` must be a non-negative integer"):
        natural.solve_positions(skel, q, iterations=-1)
    with pytest.raises(ValueError, match=r"`x` must be natural coordinates of shape"):
        natural.solve_motion(skel, jnp.zeros((5, 3)), q, v, v)
    with pytest.raises(ValueError, match="`qd` must have shape"):
        natural.inverse_dynamics(skel, q, jnp.zeros(3), v)
    with pytest.raises(ValueError, match="`q` must have shape"):
        natural.coordinates(skel, q[:-1])


@pytest.mark.slow
def test_somersault_experiment_engines_agree(tmp_path):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "somersault_natural.py"
    spec = importlib.util.spec_from_file_location("somersault_natural", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "out"
    assert mod.main(["--out", str(out), "--no-plot", "--rate", "50"]) == 0
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert max(summary["agreement_with_rnea_relative"].values()) < 1e-9
    assert summary["max_constraint_residual"] < 1e-12
    ml = summary["ml_ground_reaction"]
    assert ml["status"] != "diverged" and ml["rms_error_N"] < 0.5 * ml["peak_N"]
    assert (out / "timeseries.csv").stat().st_size > 0
