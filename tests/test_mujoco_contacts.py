"""Contact geometry in ``to_mjcf`` and MuJoCo's contact wrenches read back as jaxbio loads.

Reference: MuJoCo's own equations of motion. With the wrenches MuJoCo applies to the bodies
(``cfrc_ext``) as loads, jaxbio's inverse dynamics of MuJoCo's (qpos, qvel, qacc) must equal
``M qacc + c - J^T f`` computed by MuJoCo (``mj_rne`` less ``qfrc_constraint``), and the
applied generalised forces up to the constraint solver's tolerance.
"""

import xml.etree.ElementTree as ET

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbio
from jaxbio.io import mjx_external_loads, mujoco_external_loads, to_mjcf
from jaxbio.templates import foot_contact_spheres, whole_body_model

mujoco = pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def body():
    return whole_body_model(75.0, 1.75, "male")


def _standing(skel, seed=0, tolerance="1e-13"):
    """A MuJoCo model of the template on the floor, its soles 3 mm deep, random velocities
    and applied forces, after mj_forward."""
    xml = to_mjcf(
        skel,
        contacts=foot_contact_spheres(skel),
        floor=0.0,
        options={"tolerance": tolerance, "iterations": "300"},
    )
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    d.qpos[:] = np.asarray(skel.neutral_q())
    d.qpos[2] -= 0.003
    d.qvel[:] = 0.1 * rng.standard_normal(m.nv)
    d.qfrc_applied[:] = 5.0 * rng.standard_normal(m.nv)
    mujoco.mj_forward(m, d)
    return m, d


def test_to_mjcf_writes_contact_spheres_and_a_floor(body):
    spheres = foot_contact_spheres(body, radius=0.025)
    root = ET.fromstring(to_mjcf(body, contacts=spheres, contact_radius=0.025, floor=0.1))
    floor = root.find("worldbody/geom[@name='floor']")
    assert floor.get("type") == "plane"
    np.testing.assert_allclose([float(x) for x in floor.get("zaxis").split()], [0, 0, 1])
    np.testing.assert_allclose([float(x) for x in floor.get("pos").split()], [0, 0, 0.1])
    m = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(body.neutral_q())
    mujoco.mj_kinematics(m, d)
    for foot in ("r_foot", "l_foot"):
        ids = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{foot}_contact{k}") for k in range(3)
        ]
        assert min(ids) >= 0
        np.testing.assert_allclose(m.geom_pos[ids], spheres[foot], atol=1e-12)
        np.testing.assert_allclose(m.geom_size[ids, 0], 0.025)
        # At the neutral pose every sphere touches the sole's plane (z = 0) from above.
        np.testing.assert_allclose(d.geom_xpos[ids, 2], 0.025, atol=1e-9)
    # Only sphere-floor pairs may collide: sphere bits (2, 1), floor bits (1, 2).
    contype, conaff = m.geom_contype, m.geom_conaffinity
    colliding = [g for g in range(m.ngeom) if contype[g] or conaff[g]]
    assert len(colliding) == 7
    for a in colliding:
        for b in colliding:
            if a < b:
                pair = bool(contype[a] & conaff[b]) or bool(contype[b] & conaff[a])
                names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in (a, b)}
                assert pair == ("floor" in names), names


def test_contact_loads_close_mujocos_equations_of_motion(body):
    m, d = _standing(body)
    assert d.ncon == 6
    loads = mujoco_external_loads(m, d, body)
    floor_force = np.asarray(loads.force).sum(0)
    assert floor_force[2] > 0.5 * 75.0 * 9.81  # the floor carries the body
    res = jaxbio.inverse_dynamics(
        body, jnp.asarray(d.qpos), jnp.asarray(d.qvel), jnp.asarray(d.qacc), loads
    )
    rne = np.zeros(m.nv)
    mujoco.mj_rne(m, d, 1, rne)
    ref = rne - d.qfrc_constraint
    scale = np.abs(rne).max()
    np.testing.assert_allclose(res.tau, ref, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(res.tau, d.qfrc_applied, rtol=0, atol=1e-9 * scale)
    # Without the loads the floating base carries the floor's wrench instead.
    free = jaxbio.inverse_dynamics(
        body, jnp.asarray(d.qpos), jnp.asarray(d.qvel), jnp.asarray(d.qacc)
    )
    assert np.abs(np.asarray(free.tau[:3]) - d.qfrc_applied[:3]).max() > 0.5 * floor_force[2]
    # The loads of bodies off the floor are zero.
    feet = [body.body_names.index(f) for f in ("r_foot", "l_foot")]
    others = np.delete(np.asarray(loads.force), feet, axis=0)
    assert np.abs(others).max() == 0.0


def test_contact_loads_include_xfrc_applied(body):
    m, d = _standing(body, seed=1)
    hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "r_hand")
    d.xfrc_applied[hand] = [10.0, -20.0, 30.0, 1.0, 2.0, -3.0]
    mujoco.mj_forward(m, d)
    loads = mujoco_external_loads(m, d, body)
    i = body.body_names.index("r_hand")
    np.testing.assert_allclose(loads.force[i], [10.0, -20.0, 30.0], atol=1e-12)
    res = jaxbio.inverse_dynamics(
        body, jnp.asarray(d.qpos), jnp.asarray(d.qvel), jnp.asarray(d.qacc), loads
    )
    rne = np.zeros(m.nv)
    mujoco.mj_rne(m, d, 1, rne)
    np.testing.assert_allclose(
        res.tau, rne - d.qfrc_constraint - _xfrc_generalised(m, d), atol=1e-12 * np.abs(rne).max()
    )


def _xfrc_generalised(m, d):
    """J^T of xfrc_applied: MuJoCo's own mapping (mj_applyFT per body)."""
    out = np.zeros(m.nv)
    for b in range(1, m.nbody):
        f = d.xfrc_applied[b]
        if f.any():
            mujoco.mj_applyFT(m, d, f[:3], f[3:], d.xipos[b], b, out)
    return out


@pytest.mark.slow
def test_mjx_contact_loads_match_mujoco_c(body):
    import jax
    from mujoco import mjx

    m, d = _standing(body, tolerance="1e-12")
    loads = mujoco_external_loads(m, d, body)
    mx = mjx.put_model(m)
    dx = mjx.make_data(mx).replace(
        qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel), qfrc_applied=jnp.asarray(d.qfrc_applied)
    )

    @jax.jit
    def run(dx):
        dx = mjx.forward(mx, dx)
        return dx, mjx_external_loads(mx, dx, body)

    dx, lx = run(dx)
    scale = np.abs(np.asarray(loads.force)).max()
    np.testing.assert_allclose(lx.force, loads.force, atol=1e-9 * scale)
    np.testing.assert_allclose(lx.point, loads.point, atol=1e-12)
    np.testing.assert_allclose(lx.moment, loads.moment, atol=1e-9 * scale)
    res = jaxbio.inverse_dynamics(body, dx.qpos, dx.qvel, dx.qacc, lx)
    np.testing.assert_allclose(res.tau, d.qfrc_applied, atol=1e-8 * scale)


def test_contact_arguments_are_checked(body):
    with pytest.raises(ValueError, match="no body named 'r_shoe'"):
        to_mjcf(body, contacts={"r_shoe": [0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match=r"contacts\['r_foot'\].*\(k, 3\).*\(2, 2\)"):
        to_mjcf(body, contacts={"r_foot": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="non-finite"):
        to_mjcf(body, contacts={"r_foot": [np.nan, 0.0, 0.0]})
    with pytest.raises(ValueError, match="contact_radius.*-0.01"):
        to_mjcf(body, contacts={"r_foot": [0.0, 0.0, 0.0]}, contact_radius=-0.01)
    with pytest.raises(ValueError, match="friction"):
        to_mjcf(body, friction=-1.0)
    with pytest.raises(ValueError, match="options.*gravity"):
        to_mjcf(body, options={"gravity": "0 0 0"})
    weightless = eqx.tree_at(lambda s: s.gravity, body, jnp.zeros(3))
    with pytest.raises(ValueError, match="floor.*gravity"):
        to_mjcf(weightless, floor=0.0)
    with pytest.raises(ValueError, match="radius"):
        foot_contact_spheres(body, radius=0.0)
    m, d = _standing(body)
    with pytest.raises(TypeError, match="mjx_external_loads"):
        mujoco_external_loads(m, None, body)
    other = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body name='pelvis'><freejoint/>"
        "<geom size='0.1'/></body></worldbody></mujoco>"
    )
    with pytest.raises(ValueError, match="no body named 'abdomen'"):
        mujoco_external_loads(other, mujoco.MjData(other), body)


def test_foot_contact_spheres_need_the_template_feet():
    skel = jaxbio.load_mjcf(
        "<mujoco><worldbody><body name='a'><freejoint/><geom size='0.1'/></body>"
        "</worldbody></mujoco>"
    )
    with pytest.raises(ValueError, match="r_foot, r_HEEL, r_TTIP"):
        foot_contact_spheres(skel)


@pytest.mark.slow
def test_mjx_roundtrip_experiment(tmp_path):
    """The experiment's identities on a short batch: joint torques and a zero floating-base
    residual from MJX's own contact wrenches, Newton's law for the whole body."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).parents[1] / "experiments" / "mjx_contact_roundtrip.py"
    spec = importlib.util.spec_from_file_location("mjx_contact_roundtrip", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(["--out", str(tmp_path), "--variants", "2", "--duration", "0.3", "--no-plot"])
    assert out["all_standing"] and out["tracking_error_max_deg"] < 5.0
    assert out["equations_of_motion_error_relative"] < 1e-12
    assert out["joint_torque_error_relative"] < 1e-10
    assert out["root_force_residual_max_N"] < 1e-8
    assert out["root_moment_residual_max_Nm"] < 1e-8
    assert out["root_force_without_contact_loads_max_N"] > 500.0
    assert out["newton_residual_rms_N"] < 1e-8
    assert out["com_integration_error_max_m"] < 1e-3
    assert (tmp_path / "summary.json").exists() and (tmp_path / "trials.csv").exists()
