"""MJCF import: sources, layout, what is converted, what is reported, what is refused."""

import warnings

import jax
import mujoco
import numpy as np
import pytest

import jaxbio
from jaxbio.io.mjcf import MjcfReport, import_report

PLAIN_XML = """
<mujoco model="plain">
  <compiler angle="radian"/>
  <option gravity="0.1 0 -9.7"/>
  <worldbody>
    <site name="on_world" pos="0 0 1"/>
    <body name="pelvis" pos="0.3 -0.2 1.0" quat="2 0.2 0 0.4">
      <freejoint name="root"/>
      <inertial pos="0.01 0.02 0.03" mass="10" fullinertia="0.3 0.25 0.2 0.01 -0.02 0.015"/>
      <site name="ASIS" pos="0.1 0.1 0"/>
      <body name="thigh" pos="0 0.1 -0.1">
        <joint name="hip" type="ball" pos="0 0 0.02"/>
        <inertial pos="0 0 -0.2" mass="7" diaginertia="0.1 0.1 0.02"/>
        <body name="shank" pos="0 0 -0.4" euler="0.1 0.2 0.3">
          <joint name="knee" type="hinge" axis="0 2 0" pos="0 0 0.01" ref="0.25"/>
          <joint name="knee_tx" type="slide" axis="0 0 1" ref="-0.01"/>
          <inertial pos="0 0 -0.2" mass="3" quat="0.9 0.1 0.2 0" diaginertia="0.04 0.04 0.005"/>
          <site name="KNEE" pos="0 0.05 0"/>
          <body name="marker_plate" pos="0 0 -0.2">
            <site name="SHANK" pos="0.05 0 0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

EXTRAS_XML = """
<mujoco model="extras">
  <worldbody>
    <body name="upper" pos="0 0 1">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.5" stiffness="2"
             range="-1 1" limited="true"/>
      <geom name="g_upper" type="capsule" size="0.03" fromto="0 0 0 0 0 -0.3"/>
      <site name="s1" pos="0 0 0"/>
      <body name="lower" pos="0 0 -0.3" gravcomp="1">
        <joint name="elbow" type="hinge" axis="0 1 0" armature="0.01" frictionloss="0.1"/>
        <geom type="capsule" size="0.025" fromto="0 0 0 0 0 -0.25"/>
        <site name="s2" pos="0 0 -0.25"/>
      </body>
    </body>
  </worldbody>
  <tendon>
    <spatial name="biceps_tendon"><site site="s1"/><site site="s2"/></spatial>
  </tendon>
  <actuator>
    <motor name="elbow_motor" joint="elbow"/>
  </actuator>
  <equality>
    <joint name="couple" joint1="shoulder" joint2="elbow"/>
  </equality>
</mujoco>
"""


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def plain():
    m = mujoco.MjModel.from_xml_string(PLAIN_XML)
    return m, jaxbio.load_mjcf(m)


def test_path_string_and_model_give_the_same_skeleton(tmp_path, plain):
    m, from_model = plain
    path = tmp_path / "plain.xml"
    path.write_text(PLAIN_XML)
    _leaves_equal(jaxbio.load_mjcf(path), from_model)
    _leaves_equal(jaxbio.load_mjcf(str(path)), from_model)
    _leaves_equal(jaxbio.load_mjcf(PLAIN_XML), from_model)
    assert (from_model.nq, from_model.nv) == (m.nq, m.nv) == (7 + 4 + 1 + 1, 6 + 3 + 1 + 1)


def test_topology_and_joints(plain):
    m, skel = plain
    assert skel.body_names == ("pelvis", "thigh", "shank", "marker_plate")
    assert skel.parent == (-1, 0, 1, 2)
    assert [j.kind for j in skel.joints] == ["free", "ball", "hinge", "slide"]
    assert skel.joint_names == ("root", "hip", "knee", "knee_tx")
    assert skel.joint_body == (0, 1, 2, 2)
    knee, slide = skel.joints[2], skel.joints[3]
    np.testing.assert_allclose(knee.axis, [0, 1, 0], atol=0)  # normalised by the compiler
    np.testing.assert_allclose(knee.anchor, [0, 0, 0.01], atol=0)
    assert float(knee.ref) == 0.25 and float(slide.ref) == -0.01
    np.testing.assert_allclose(skel.joints[1].anchor, [0, 0, 0.02], atol=0)
    np.testing.assert_allclose(skel.gravity, [0.1, 0, -9.7], atol=0)


def test_frames_and_inertias(plain):
    m, skel = plain
    np.testing.assert_allclose(
        skel.body_quat[0], np.array([2, 0.2, 0, 0.4]) / np.linalg.norm([2, 0.2, 0, 0.4]), atol=1e-15
    )
    np.testing.assert_allclose(skel.body_quat, m.body_quat[1:], atol=0)
    np.testing.assert_allclose(skel.body_pos, m.body_pos[1:], atol=0)
    # a full inertia given in the body frame comes back in the body frame
    full = np.array([[0.3, 0.01, -0.02], [0.01, 0.25, 0.015], [-0.02, 0.015, 0.2]])
    np.testing.assert_allclose(skel.inertia[0], full, atol=1e-15)
    np.testing.assert_allclose(skel.com[0], [0.01, 0.02, 0.03], atol=1e-15)
    # a rotated principal frame: J = R diag R^T with R from the inertial quat
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.array([0.9, 0.1, 0.2, 0]) / np.linalg.norm([0.9, 0.1, 0.2, 0]))
    R = R.reshape(3, 3)
    np.testing.assert_allclose(skel.inertia[2], R @ np.diag([0.04, 0.04, 0.005]) @ R.T, atol=1e-15)
    np.testing.assert_allclose(skel.mass, [10, 7, 3, 0], atol=0)
    # the jointless site carrier is massless: valid only with allow_massless
    skel.validate(allow_massless=True)
    with pytest.raises(ValueError, match="body 'marker_plate': mass must be positive"):
        skel.validate()


def test_sites_become_markers_except_on_the_world(plain):
    m, skel = plain
    assert skel.marker_names == ("ASIS", "KNEE", "SHANK")
    assert skel.marker_body == (0, 2, 3)
    np.testing.assert_allclose(skel.marker_pos, [[0.1, 0.1, 0], [0, 0.05, 0], [0.05, 0, 0]], atol=0)
    assert m.nsite == 4


def test_plain_model_reports_only_its_world_site(plain):
    m, _ = plain
    with pytest.warns(UserWarning) as rec:
        jaxbio.load_mjcf(PLAIN_XML)
    assert len(rec) == 1 and "on_world" in str(rec[0].message)
    rep = import_report(m)
    assert isinstance(rep, MjcfReport)
    assert rep.not_imported == {
        "sites on the world body (not markers of the skeleton)": ["on_world"]
    }
    no_site = mujoco.MjModel.from_xml_string(
        PLAIN_XML.replace('<site name="on_world" pos="0 0 1"/>', "")
    )
    assert import_report(no_site).summary() == "plain: everything imported"


def test_what_is_not_imported_is_warned_and_reported():
    with pytest.warns(
        UserWarning, match="extras: not imported: 1 tendons \\(biceps_tendon\\)"
    ) as rec:
        skel = jaxbio.load_mjcf(EXTRAS_XML)
    msg = str(rec[0].message)
    for part in (
        "1 actuators (elbow_motor)",
        "1 equality constraints (couple)",
        "dof damping (shoulder)",
        "dof armature (elbow)",
        "joint stiffness (springs) (shoulder)",
        "gravity compensation (lower)",
        "dof friction loss (elbow)",
        "joint limits",
    ):
        assert part in msg, part
    assert (skel.nq, skel.nv) == (2, 2)
    rep = import_report(mujoco.MjModel.from_xml_string(EXTRAS_XML))
    assert rep.not_imported == {
        "tendons": ["biceps_tendon"],
        "actuators": ["elbow_motor"],
        "equality constraints": ["couple"],
        "joint stiffness (springs)": ["shoulder"],
        "dof damping": ["shoulder"],
        "dof armature": ["elbow"],
        "dof friction loss": ["elbow"],
        "joint limits (kept by MuJoCo only)": ["shoulder"],
        "gravity compensation": ["lower"],
    }
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jaxbio.load_mjcf(EXTRAS_XML, warn=False)


def test_fluid_forces_are_reported():
    xml = PLAIN_XML.replace(
        '<option gravity="0.1 0 -9.7"/>',
        '<option gravity="0.1 0 -9.7" density="1.2" viscosity="1e-5"/>',
    )
    with pytest.warns(UserWarning, match="fluid"):
        jaxbio.load_mjcf(xml)


def test_neutral_q_is_mujoco_qpos0(plain):
    m, skel = plain
    np.testing.assert_allclose(skel.neutral_q(), m.qpos0, atol=1e-15)


def test_neutral_q_matches_qpos0_without_free_joints():
    m = mujoco.MjModel.from_xml_string(
        EXTRAS_XML.replace('axis="0 1 0" armature', 'axis="0 1 0" ref="0.3" armature')
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        skel = jaxbio.load_mjcf(m)
    np.testing.assert_allclose(skel.neutral_q(), m.qpos0, atol=0)


def _mujoco_inverse(m, q, qd, qdd):
    """MuJoCo C's pure rigid-body inverse dynamics (constraints, springs, dampers off)."""
    m.opt.disableflags |= (
        mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        | mujoco.mjtDisableBit.mjDSBL_SPRING
        | mujoco.mjtDisableBit.mjDSBL_DAMPER
    )
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, qdd
    mujoco.mj_inverse(m, d)
    return d.qfrc_inverse.copy()


def _random_state(m, seed=0):
    rng = np.random.default_rng(seed)
    q = m.qpos0.copy()
    q[:] += rng.uniform(-0.5, 0.5, m.nq)
    for j in np.nonzero(m.jnt_type == mujoco.mjtJoint.mjJNT_FREE)[0]:
        a = m.jnt_qposadr[j] + 3
        q[a : a + 4] /= np.linalg.norm(q[a : a + 4])
    return q, rng.normal(0, 2.0, m.nv), rng.normal(0, 10.0, m.nv)


def test_mocap_bodies_are_imported_fixed_and_reported():
    xml = (
        '<mujoco><worldbody><body name="target" mocap="true" pos="0.3 0 1">'
        '<geom size="0.05" mass="0.4"/></body>'
        '<body name="b"><joint axis="0 1 0"/><geom size="0.1" pos="0 0 -0.3"/></body>'
        "</worldbody></mujoco>"
    )
    m = mujoco.MjModel.from_xml_string(xml)
    rep = import_report(m)
    assert rep.not_imported["mocap motion (mocap bodies imported fixed at their model pose)"] == [
        "target"
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        skel = jaxbio.load_mjcf(m)
    assert skel.body_names == ("target", "b") and skel.nv == 1
    q, qd, qdd = _random_state(m)
    res = jaxbio.inverse_dynamics(skel, q, qd, qdd)
    np.testing.assert_allclose(res.tau, _mujoco_inverse(m, q, qd, qdd), rtol=1e-12, atol=1e-12)
    # the fixed body carries its own weight through its weld
    np.testing.assert_allclose(res.joint_force[0], [0.0, 0.0, 0.4 * 9.81], rtol=1e-12)


def test_model_without_bodies_is_a_clear_error():
    xml = '<mujoco><worldbody><geom type="plane" size="1 1 1"/></worldbody></mujoco>'
    with pytest.raises(ValueError, match="no body besides the world body"):
        jaxbio.load_mjcf(xml)


def test_disabled_gravity_flag_is_honoured():
    xml = """<mujoco><option><flag gravity="disable"/></option><worldbody>
      <body><joint axis="0 1 0"/><geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.05"/>
        <body pos="0.5 0 0"><joint axis="0 1 0"/>
          <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.05"/></body></body>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    skel = jaxbio.load_mjcf(m)
    np.testing.assert_array_equal(skel.gravity, np.zeros(3))
    q, qd, qdd = _random_state(m)
    res = jaxbio.inverse_dynamics(skel, q, qd, qdd)
    np.testing.assert_allclose(res.tau, _mujoco_inverse(m, q, qd, qdd), rtol=1e-12, atol=1e-12)


def test_inertial_frame_within_mujoco_tolerance_of_the_body_frame_is_the_body_frame():
    # MuJoCo's compiler treats an inertial frame a few nanometres / a rounding error of a
    # rotation away from the body frame as the body frame (body_sameframe) and simulates that;
    # the import must follow, or a heavy free body differs from MuJoCo by ~1e-6 relative.
    xml = """<mujoco><worldbody>
      <body name="heavy" pos="0 2 1.8" euler="0.1 -0.1 45"><freejoint/>
        <inertial pos="-2.4e-9 -7.6e-10 -1.4e-9" mass="178" diaginertia="8.8218 8.8218 8.8218"/>
        <body name="arm" pos="0.2 0 0"><joint axis="0 0 1"/>
          <inertial pos="0.1 0 0" quat="1 1e-12 0 0" mass="2" diaginertia="0.1 0.2 0.3"/></body>
      </body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    same = mujoco.mjtSameFrame
    assert m.body_sameframe[1] == same.mjSAMEFRAME_BODY  # the premise: MuJoCo ignores ipos
    assert m.body_sameframe[2] == same.mjSAMEFRAME_BODYROT  # ... and this iquat
    skel = jaxbio.load_mjcf(m)
    np.testing.assert_array_equal(skel.com[0], np.zeros(3))
    np.testing.assert_array_equal(skel.inertia[1], np.diag(m.body_inertia[2]))
    for seed in range(3):
        q, qd, qdd = _random_state(m, seed)
        ref = _mujoco_inverse(m, q, qd, qdd)
        res = jaxbio.inverse_dynamics(skel, q, qd, qdd)
        np.testing.assert_allclose(res.tau, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_flex_is_refused():
    xml = """<mujoco><worldbody>
      <flexcomp name="cloth" type="grid" count="3 3 1" spacing="0.1 0.1 0.1" radius="0.01" dim="2"/>
    </worldbody></mujoco>"""
    with pytest.raises(NotImplementedError, match="<flex>"):
        jaxbio.load_mjcf(xml)


def test_missing_file_and_wrong_type(tmp_path):
    missing = tmp_path / "nowhere" / "model.xml"
    with pytest.raises(FileNotFoundError, match="no such MJCF file: .*nowhere/model.xml"):
        jaxbio.load_mjcf(missing)
    with pytest.raises(TypeError, match="`path_or_xml` must be .* got int"):
        jaxbio.load_mjcf(42)


def test_benchmark_model_loads(bench_models):
    path = bench_models / "human44.xml"
    m = mujoco.MjModel.from_xml_path(str(path))
    skel = jaxbio.load_mjcf(path)
    assert (skel.nq, skel.nv, skel.nbody) == (m.nq, m.nv, m.nbody - 1)
    skel.validate(allow_massless=True)


def test_myolegs_loads_and_reports_muscles(shared_data):
    path = shared_data / "myosuite_myo_sim_myolegs" / "myo_sim" / "leg" / "myolegs.xml"
    if not path.exists():
        pytest.skip(f"{path} not found")
    with pytest.warns(UserWarning, match="tendons") as rec:
        skel = jaxbio.load_mjcf(path)
    msg = str(rec[0].message)
    assert "actuators" in msg and "equality constraints" in msg
    m = mujoco.MjModel.from_xml_path(str(path))
    assert (skel.nq, skel.nv) == (m.nq, m.nv)
    rep = import_report(m).not_imported
    assert len(rep["tendons"]) == m.ntendon > 0
    assert len(rep["actuators"]) == m.nu > 0
    assert len(rep["equality constraints"]) == m.neq > 0
    assert len(skel.marker_names) == int((m.site_bodyid > 0).sum())


# ---- export -------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["plain", "template"])
def test_to_mjcf_round_trips_and_mujoco_agrees(which, plain):
    from jaxbio.io import to_mjcf
    from jaxbio.templates import whole_body_model

    skel = plain[1] if which == "plain" else whole_body_model(70.0, 1.7)
    xml = to_mjcf(skel)
    m = mujoco.MjModel.from_xml_string(xml)
    back = jaxbio.load_mjcf(m, warn=False)
    assert back.body_names == skel.body_names and back.marker_names == skel.marker_names
    assert [j.name for j in back.joints] == [j.name for j in skel.joints]
    for f in ("mass", "com", "inertia", "body_pos", "body_quat", "marker_pos", "gravity"):
        np.testing.assert_allclose(getattr(back, f), getattr(skel, f), rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.neutral_q(), skel.neutral_q(), atol=1e-15)
    for seed in range(2):
        q, qd, qdd = _random_state(m, seed)
        ref = _mujoco_inverse(m, q, qd, qdd)
        tau = jaxbio.inverse_dynamics(skel, q, qd, qdd).tau
        np.testing.assert_allclose(tau, ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def test_to_mjcf_refuses_custom_joints(plain):
    import equinox as eqx

    from jaxbio.io import to_mjcf
    from jaxbio.joints import CustomJoint

    cj = CustomJoint("knee_custom", transform=lambda q, p: None, params=None, ncoord=1)
    skel = plain[1]
    k = [j.name for j in skel.joints].index("knee")
    bad = eqx.tree_at(lambda s: s.joints, skel, skel.joints[:k] + (cj,) + skel.joints[k + 1 :])
    with pytest.raises(NotImplementedError, match="joint 'knee_custom' is a CustomJoint"):
        to_mjcf(bad)


def test_unnamed_objects_get_unique_names():
    xml = """<mujoco><worldbody>
      <body name="b"><joint name="joint1" axis="0 1 0"/><geom size="0.1"/>
        <body pos="0 0 -0.3"><joint axis="0 1 0"/><geom size="0.1"/></body></body>
    </worldbody></mujoco>"""
    skel = jaxbio.load_mjcf(xml)
    names = [j.name for j in skel.joints]
    assert names == ["joint1", "joint1_1"]
    assert skel.body_names == ("b", "body2")


@pytest.mark.mjx
def test_exported_model_simulates_in_mjx_with_jaxbio_torques():
    # one model for inverse analysis and MJX forward simulation: jaxbio's inverse dynamics
    # torques, applied in MJX, give back the accelerations they were computed from
    mjx = pytest.importorskip("mujoco.mjx")
    from jaxbio.io import to_mjcf
    from jaxbio.templates import whole_body_model

    skel = whole_body_model(70.0, 1.7)
    m = mujoco.MjModel.from_xml_string(to_mjcf(skel))
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    mx = mjx.put_model(m)
    fwd = jax.jit(
        lambda q, qd, tau: (
            mjx.forward(mx, mjx.make_data(mx).replace(qpos=q, qvel=qd, qfrc_applied=tau)).qacc
        )
    )
    for seed in range(2):
        q, qd, qdd = _random_state(m, seed)
        tau = jaxbio.inverse_dynamics(skel, q, qd, qdd).tau
        np.testing.assert_allclose(fwd(q, qd, tau), qdd, rtol=0, atol=1e-8 * np.abs(qdd).max())


def _mjx_test_models():
    try:
        import mujoco.mjx as mjx_pkg
    except ImportError:  # pragma: no cover - mujoco-mjx is a dependency
        return []
    from pathlib import Path

    root = Path(mjx_pkg.__file__).parent / "test_data"
    return sorted(root.rglob("*.xml"))


@pytest.mark.slow
@pytest.mark.parametrize("path", _mjx_test_models(), ids=lambda p: p.name)
def test_models_of_mujoco_test_suite_match_mujoco(path):
    # MJCF variety jaxbio was not written for: multi-body scenes, mesh inertias, mocap bodies,
    # unnamed bodies, disabled gravity, tendons; tau and joint reactions against MuJoCo C
    from mujoco_reference import mujoco_dynamics, pure_rigid_body, random_state, rel_err

    m = mujoco.MjModel.from_xml_path(str(path))
    if m.nbody < 2:
        with pytest.raises(ValueError, match="no body besides the world body"):
            jaxbio.load_mjcf(m)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        skel = jaxbio.load_mjcf(m)
    if np.any(np.asarray(m.tendon_armature) != 0):
        # tendon armature adds inertia along the tendon in MuJoCo; reported, not imported
        assert any("tendon armature" in k for k in import_report(m).not_imported)
        return
    pure_rigid_body(m)
    idyn = jax.jit(lambda q, qd, qdd: jaxbio.inverse_dynamics(skel, q, qd, qdd))
    rng = np.random.default_rng(0)
    for _ in range(3):
        q, qd, qdd = random_state(m, rng)
        ref = mujoco_dynamics(m, q, qd, qdd, want_mass_matrix=False)
        res = idyn(q, qd, qdd)
        for k in ("tau", "joint_force", "joint_moment"):
            assert rel_err(getattr(res, k), ref[k]) < 1e-11, k
