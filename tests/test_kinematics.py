"""Forward kinematics, centres of mass, markers and Jacobians against MuJoCo C and finite
differences.

The inline models exercise free and ball joints, several joints on one body, rotated body
frames (quat, euler, axisangle), off-centre joint anchors, hinge/slide ``ref`` values, rotated
inertial frames, a welded body, a second tree on the world and sites (one on the world, which is
not a marker).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from jax.test_util import check_jvp, check_vjp
from mujoco_reference import random_state, rel_err

import jaxbio
from jaxbio._xla import fast_compile_options

MIX_XML = """
<mujoco model="kinematics_mix">
  <compiler angle="radian"/>
  <option gravity="0.4 -0.3 -9.81"/>
  <worldbody>
    <site name="world_site" pos="1 0 0"/>
    <body name="torso" pos="0.1 -0.2 1.0" quat="0.9 0.1 -0.2 0.3">
      <freejoint name="root"/>
      <inertial pos="0.02 0.01 0.1" mass="10" fullinertia="0.3 0.25 0.2 0.01 -0.02 0.015"/>
      <site name="sternum" pos="0.1 0.05 0.2"/>
      <body name="thigh" pos="0 0.1 -0.1" euler="0.17 0.35 -0.26">
        <joint name="hip" type="ball" pos="0.01 0 0.02"/>
        <inertial pos="0.01 -0.02 -0.18" mass="6" quat="0.8 0.2 0.1 -0.3"
                  diaginertia="0.11 0.1 0.02"/>
        <body name="shank" pos="0 0 -0.4" axisangle="1 0 0 0.26">
          <joint name="knee" type="hinge" axis="0 1 0" pos="0 0.01 0.02" ref="0.3"/>
          <joint name="knee_tx" type="slide" axis="0 0.2 1" ref="0.05"/>
          <joint name="knee_add" type="hinge" axis="1 0 0.1" pos="0.01 0 0"/>
          <inertial pos="0 0.01 -0.2" mass="3" diaginertia="0.05 0.045 0.006"/>
          <site name="tibia" pos="0.03 0.02 -0.1"/>
          <body name="foot" pos="0.02 0 -0.42" euler="0 -0.17 0.09">
            <inertial pos="0.06 0 -0.03" mass="1.1" diaginertia="0.001 0.004 0.0045"/>
            <site name="toe" pos="0.15 0.01 -0.05"/>
          </body>
        </body>
      </body>
      <body name="arm" pos="0 -0.2 0.3" quat="0.7 0 0.7 0">
        <joint name="arm_slide" type="slide" axis="1 0 0" ref="-0.1"/>
        <joint name="shoulder" type="ball" pos="0 0 0.03"/>
        <inertial pos="0 0 -0.15" mass="2" diaginertia="0.02 0.021 0.003"/>
      </body>
    </body>
    <body name="door" pos="1 1 0.5" euler="0.5 0 0">
      <joint name="door_hinge" type="hinge" axis="0 0 1" pos="0 0.2 0" ref="-0.4"/>
      <inertial pos="0.2 0.1 0" mass="4" diaginertia="0.2 0.3 0.15"/>
      <site name="handle" pos="0.35 0.0 0.05"/>
    </body>
  </worldbody>
</mujoco>
"""

# hinges and slides only (nq == nv): Jacobians with respect to q act on qd directly
ARM_XML = """
<mujoco model="kinematics_arm">
  <compiler angle="radian"/>
  <worldbody>
    <body name="upper" pos="0 0 1.2" quat="0.95 0.1 0.2 0.2">
      <joint name="sh_flex" type="hinge" axis="0 1 0" pos="0 0 0.02"/>
      <joint name="sh_abd" type="hinge" axis="1 0 0.2" ref="0.2"/>
      <inertial pos="0 0 -0.15" mass="2" diaginertia="0.02 0.02 0.003"/>
      <site name="elbow_lat" pos="0.0 0.04 -0.3"/>
      <body name="fore" pos="0 0 -0.3" euler="0 0.3 0">
        <joint name="elbow" type="hinge" axis="0 1 0" pos="0.01 0 0"/>
        <joint name="telescope" type="slide" axis="0 0 -1" ref="0.02"/>
        <inertial pos="0 0 -0.12" mass="1.2" diaginertia="0.007 0.007 0.001"/>
        <site name="wrist" pos="0.01 0.02 -0.25"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

NSTATE = 4
# qdd ~ N(0, 5), not the shared default of 8: the states these tolerances were set on
QDD_SCALE = 5.0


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


def mujoco_kinematics(m, q, qd, qdd):
    """Poses, CoMs, sites, body-origin velocities and accelerations from MuJoCo C."""
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, qdd
    mujoco.mj_inverse(m, d)
    mujoco.mj_rnePostConstraint(m, d)  # fills cacc
    nb = m.nbody - 1
    vel, acc = np.zeros((nb, 6)), np.zeros((nb, 6))
    r = np.zeros(6)
    for b in range(1, m.nbody):
        # XBODY: the body frame origin (BODY would be the inertial frame), world orientation
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, b, r, 0)
        vel[b - 1] = r
        mujoco.mj_objectAcceleration(m, d, mujoco.mjtObj.mjOBJ_XBODY, b, r, 0)
        acc[b - 1] = r
    body_sites = m.site_bodyid > 0
    return dict(
        position=d.xpos[1:].copy(),
        rotation=d.xmat[1:].reshape(-1, 3, 3).copy(),
        segment_com=d.xipos[1:].copy(),
        com=d.subtree_com[0].copy(),
        markers=d.site_xpos[body_sites].copy(),
        angular_velocity=vel[:, :3],
        linear_velocity=vel[:, 3:],
        angular_acceleration=acc[:, :3],
        # MuJoCo's cacc carries -gravity at the world: an accelerometer reading, a - g
        proper_acceleration=acc[:, 3:],
    )


def _everything(skel, q, qd, qdd):
    """All kinematic outputs of one frame, so that each model compiles one program."""
    kin = jaxbio.forward_kinematics(skel, q, qd, qdd)
    seg, com = jaxbio.center_of_mass(skel, q)
    foot = skel.body_index("foot")
    return dict(
        kin=kin,
        segment_com=seg,
        com=com,
        markers=jaxbio.marker_positions(skel, q),
        # Jacobian of the deepest body, at its CoM
        J_foot=jaxbio.body_jacobian(skel, q, foot, point=skel.com[foot]),
    )


EVERYTHING = jit(_everything)
H_FD = 3e-5  # [s]: truncation O(h^2) and rounding O(eps / h^2) both ~1e-8 relative


@pytest.fixture(scope="module")
def mix():
    """The model, NSTATE random states, MuJoCo's outputs and jaxbio's in one jitted call.

    The batch also holds q(-h) and q(+h) along q(t) = q0 (+) (qd t + qdd t^2 / 2) (integrated on
    the configuration manifold) for the finite-difference checks.
    """
    m = mujoco.MjModel.from_xml_string(MIX_XML)
    skel = jaxbio.load_mjcf(m)
    rng = np.random.default_rng(7)
    states = [random_state(m, rng, QDD_SCALE) for _ in range(NSTATE)]
    q0, qd0, qdd0 = states[0]
    for t in (-H_FD, H_FD):
        qt = q0.copy()
        mujoco.mj_integratePos(m, qt, qd0 * t + 0.5 * qdd0 * t * t, 1.0)
        states.append((qt, qd0 + qdd0 * t, qdd0))
    outs = [EVERYTHING(skel, *map(jnp.asarray, s)) for s in states]
    out = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *outs)
    refs = [mujoco_kinematics(m, *s) for s in states[:NSTATE]]
    ref = {k: np.stack([r[k] for r in refs]) for k in refs[0]}
    return m, skel, states, out, ref


def _got(skel, out, field):
    kin = out["kin"]
    if field == "proper_acceleration":
        return (kin.linear_acceleration - skel.gravity)[:NSTATE]
    if hasattr(kin, field):
        return getattr(kin, field)[:NSTATE]
    return out[field][:NSTATE]


@pytest.mark.parametrize(
    "field",
    [
        "position",
        "rotation",
        "segment_com",
        "com",
        "markers",
        "angular_velocity",
        "linear_velocity",
        "angular_acceleration",
        "proper_acceleration",
    ],
)
def test_matches_mujoco(mix, field):
    _, skel, _, out, ref = mix
    got = _got(skel, out, field)
    assert got.shape == ref[field].shape, field
    assert rel_err(got, ref[field]) < 1e-12, (field, rel_err(got, ref[field]))


def test_world_sites_are_not_markers(mix):
    m, skel, *_ = mix
    assert skel.marker_names == ("sternum", "tibia", "toe", "handle")
    assert m.nsite == 5


def test_velocities_and_accelerations_are_time_derivatives_of_poses(mix):
    """Second-order central differences of FK poses along q(t) vs FK velocities/accelerations."""
    _, _, _, out, _ = mix
    h = H_FD
    kin = out["kin"]
    i0, im, ip = 0, NSTATE, NSTATE + 1
    p, R = kin.position, kin.rotation
    v_fd = (p[ip] - p[im]) / (2 * h)
    a_fd = (p[ip] - 2 * p[i0] + p[im]) / h**2
    W = np.einsum("bij,bkj->bik", (R[ip] - R[im]) / (2 * h), R[i0])  # dR/dt R^T = [w]x
    w_fd = 0.5 * np.stack(
        [W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], -1
    )
    # angular acceleration: central difference of the angular velocities at -h and +h
    al_fd = (kin.angular_velocity[ip] - kin.angular_velocity[im]) / (2 * h)
    assert rel_err(kin.linear_velocity[i0], v_fd) < 5e-8
    assert rel_err(kin.angular_velocity[i0], w_fd) < 5e-8
    assert rel_err(kin.linear_acceleration[i0], a_fd) < 1e-7
    assert rel_err(kin.angular_acceleration[i0], al_fd) < 5e-8


def test_body_jacobian_matches_mujoco_and_velocities(mix):
    m, skel, states, out, _ = mix
    kin = out["kin"]
    d = mujoco.MjData(m)
    for k in range(NSTATE):
        q, qd, _ = states[k]
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        b = skel.body_index("foot")
        Jw, Jv = out["J_foot"][0][k], out["J_foot"][1][k]
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jacp, jacr, d.xipos[b + 1], b + 1)
        assert rel_err(Jv, jacp) < 1e-12 and rel_err(Jw, jacr) < 1e-12
        # J qd is the velocity of the point
        offset = kin.rotation[k, b] @ np.asarray(skel.com[b])
        v_point = kin.linear_velocity[k, b] + np.cross(kin.angular_velocity[k, b], offset)
        np.testing.assert_allclose(Jv @ qd, v_point, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Jw @ qd, kin.angular_velocity[k, b], rtol=0, atol=1e-12)


def _momentum(skel, kin):
    r = np.einsum("...bij,bj->...bi", kin.rotation, skel.com)
    v_com = kin.linear_velocity + np.cross(kin.angular_velocity, r)
    return (skel.mass[:, None] * v_com).sum(-2)


def test_com_velocity_is_momentum_over_mass(mix):
    m, skel, states, out, _ = mix
    momentum = _momentum(skel, out["kin"])
    d = mujoco.MjData(m)
    for k in range(NSTATE):
        q, qd, _ = states[k]
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jacSubtreeCom(m, d, jacp, 0)
        np.testing.assert_allclose(momentum[k] / skel.total_mass, jacp @ qd, rtol=0, atol=1e-12)


def test_marker_positions_are_body_points(mix):
    """Each marker is its body's origin plus the rotated offset (no MuJoCo involved)."""
    _, skel, _, out, _ = mix
    kin = out["kin"]
    for k, b in enumerate(skel.marker_body):
        expect = kin.position[:, b] + kin.rotation[:, b] @ skel.marker_pos[k]
        np.testing.assert_allclose(out["markers"][:, k], expect, rtol=0, atol=1e-15)


# ---------------------------------------------------------------- nq == nv arm


def _arm_outputs(skel, q, qd):
    return (
        jaxbio.com_jacobian(skel, q),
        jaxbio.marker_jacobian(skel, q),
        jaxbio.forward_kinematics(skel, q, qd),
    )


@pytest.fixture(scope="module")
def arm():
    m = mujoco.MjModel.from_xml_string(ARM_XML)
    skel = jaxbio.load_mjcf(m)
    rng = np.random.default_rng(3)
    q, qd, _ = random_state(m, rng, QDD_SCALE)
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    return m, d, skel, q, qd, jit(_arm_outputs)(skel, q, qd)


def test_com_jacobian_times_qd_is_momentum_over_mass(arm):
    m, d, skel, q, qd, (J, _, kin) = arm
    np.testing.assert_allclose(J @ qd, _momentum(skel, kin) / skel.total_mass, rtol=0, atol=1e-12)
    jacp = np.zeros((3, m.nv))
    mujoco.mj_jacSubtreeCom(m, d, jacp, 0)
    np.testing.assert_allclose(J, jacp, rtol=0, atol=1e-12)


def test_marker_jacobian_matches_mujoco_site_jacobians(arm):
    m, d, skel, q, _, (_, J, _) = arm
    assert J.shape == (2, 3, skel.nq)
    for k in range(m.nsite):
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, None, k)
        np.testing.assert_allclose(J[k], jacp, rtol=0, atol=1e-12)


def test_marker_gradients(arm):
    _, _, skel, q, _, _ = arm
    check_grads(lambda qq: jaxbio.marker_positions(skel, qq), (q,))


def test_body_jacobian_refuses_a_bad_body_index(arm):
    _, _, skel, q, _, _ = arm
    with pytest.raises(ValueError, match="`body`"):
        jaxbio.body_jacobian(skel, q, skel.nbody + 3)


def test_no_markers_gives_an_empty_array():
    xml = '<mujoco><worldbody><body><joint/><geom size="0.1"/></body></worldbody></mujoco>'
    skel = jaxbio.load_mjcf(xml)
    mk = jaxbio.marker_positions(skel, skel.neutral_q())
    assert mk.shape == (0, 3) and mk.dtype == jnp.float64


def test_marker_velocity_jacobian_matches_mujoco():
    """The geometric marker Jacobian (qvel layout) against MuJoCo's mj_jac at the same points,
    on a tree with free, ball, hinge and slide joints (tilted axes, anchors, refs)."""
    from mujoco_reference import TREE_FLYER_XML

    from jaxbio.identification.synthetic import auto_markers

    m = mujoco.MjModel.from_xml_string(TREE_FLYER_XML)
    d = mujoco.MjData(m)
    skel = auto_markers(jaxbio.load_mjcf(m, warn=False), per_body=2)
    assert len(skel.marker_names) >= 2 * (skel.nbody - 1)
    rng = np.random.default_rng(5)
    f = jax.jit(
        lambda qq: (jaxbio.marker_velocity_jacobian(skel, qq), jaxbio.marker_positions(skel, qq))
    )
    for _ in range(3):
        q, _, _ = random_state(m, rng)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        J, P = (np.asarray(x) for x in f(jnp.asarray(q)))
        assert J.shape == (len(skel.marker_names), 3, m.nv)
        for k, b in enumerate(skel.marker_body):
            jacp = np.zeros((3, m.nv))
            mujoco.mj_jac(m, d, jacp, None, P[k], m.body(skel.body_names[b]).id)
            np.testing.assert_allclose(J[k], jacp, rtol=0, atol=1e-12)


def test_center_of_mass_motion_matches_mujoco_and_finite_differences(mix):
    m, skel, states, _, _ = mix
    com_motion = jax.jit(jaxbio.center_of_mass_motion)
    d = mujoco.MjData(m)
    got = [com_motion(skel, *map(jnp.asarray, s)) for s in states]
    for k in range(NSTATE):
        q, qd, _ = states[k]
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jacSubtreeCom(m, d, jacp, 0)
        c, v, _ = got[k]
        np.testing.assert_allclose(c, d.subtree_com[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(v, jacp @ qd, rtol=0, atol=1e-12)
        np.testing.assert_allclose(c, jaxbio.center_of_mass(skel, jnp.asarray(q))[1], atol=1e-14)
    # the acceleration is the time derivative of the velocity along q(t)
    i0, im, ip = 0, NSTATE, NSTATE + 1
    a_fd = (np.asarray(got[ip][1]) - np.asarray(got[im][1])) / (2 * H_FD)
    assert rel_err(got[i0][2], a_fd) < 5e-8
    # without accelerations, none is returned
    c, v, a = jaxbio.center_of_mass_motion(skel, *map(jnp.asarray, states[0][:2]))
    assert a is None and v.shape == (3,)


def test_centroidal_inertia_matches_mujoco_angular_momentum():
    """With the joints still and the root turning at w, MuJoCo's angular momentum of the tree
    about its CoM (``subtree_angmom``) is ``I_c w``: three directions give all of ``I_c``."""
    start = MIX_XML.index('    <body name="door"')
    end = MIX_XML.index("    </body>\n", start) + len("    </body>\n")
    m = mujoco.MjModel.from_xml_string(MIX_XML[:start] + MIX_XML[end:])  # one tree, free root
    skel = jaxbio.load_mjcf(m)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    for _ in range(3):
        q, _, _ = random_state(m, rng)
        c, Ic = jax.jit(jaxbio.centroidal_inertia)(skel, jnp.asarray(q))
        d.qpos[:] = q
        H, W = [], []
        for j in range(3):
            d.qvel[:] = 0.0
            d.qvel[3 + j] = 1.0  # the free joint's angular velocity, in the root's frame
            mujoco.mj_forward(m, d)
            mujoco.mj_subtreeVel(m, d)
            H.append(d.subtree_angmom[1].copy())
            W.append(d.xmat[1].reshape(3, 3)[:, j])
        np.testing.assert_allclose(c, d.subtree_com[1], rtol=0, atol=1e-13)
        ref = np.stack(H, 1) @ np.linalg.inv(np.stack(W, 1))  # H = I_c W
        assert rel_err(Ic, ref) < 1e-12, rel_err(Ic, ref)
        np.testing.assert_allclose(Ic, np.swapaxes(Ic, 0, 1), rtol=0, atol=1e-14)
