"""MuJoCo C as the reference of the inverse dynamics tests: an inline MJCF tree, random states
in MuJoCo's layout, ``mj_inverse`` and ``cfrc_int`` in jaxbio's conventions, and the error
measure the comparisons use. Plain helpers, imported by ``test_dynamics`` and ``test_unrolled``.
"""

import mujoco
import numpy as np

# A welded base carrying ball, hinge and slide joints with anchors, refs and tilted axes, a
# massless welded body ("frame") and a site; the optional free flyer adds a floating tree.
_TREE_BODIES = """
    <body name="base" pos="0.1 0.2 0.9" quat="0.96 0.1 0.2 -0.1">
      <inertial pos="0.02 0 0.05" mass="8" fullinertia="0.2 0.18 0.1 0.01 -0.02 0.005"/>
      <site name="base_site" pos="0 0.1 0"/>
      <body name="trunk" pos="0 0 0.2" euler="0.1 -0.2 0.3">
        <joint name="lumbar" type="ball" pos="0.01 -0.02 -0.05"/>
        <inertial pos="0 0.01 0.2" mass="20" quat="0.9 0.1 0.3 0.2" diaginertia="0.9 0.8 0.3"/>
        <body name="frame" pos="0 0.18 0.4" axisangle="0 0 1 0.4">
          <body name="arm" pos="0 0.02 0">
            <joint name="sh_flex" type="hinge" axis="0 1 0" pos="0 0 0.02" ref="0.2"/>
            <joint name="sh_tx" type="slide" axis="0.3 0 1" ref="0.03"/>
            <joint name="sh_abd" type="hinge" axis="1 0 0.2" pos="0.01 0 0"/>
            <inertial pos="0 0 -0.15" mass="2" diaginertia="0.02 0.021 0.003"/>
            <body name="hand" pos="0 0 -0.3" quat="0.8 0 0.6 0">
              <joint name="wrist" type="ball" pos="0 0.01 0.02"/>
              <inertial pos="0.01 0 -0.05" mass="0.5" diaginertia="0.001 0.0012 0.0005"/>
            </body>
          </body>
        </body>
      </body>
      <body name="leg" pos="0 -0.1 -0.1" euler="0.2 0 0">
        <joint name="leg_slide" type="slide" axis="0 0 1" ref="-0.02"/>
        <joint name="knee" type="hinge" axis="0 1 0" pos="0 0 -0.2" ref="-0.3"/>
        <inertial pos="0 0 -0.3" mass="4" diaginertia="0.1 0.095 0.012"/>
      </body>
    </body>"""

_FLYER = """
    <body name="flyer" pos="1 0 1">
      <freejoint name="fly"/>
      <inertial pos="0.05 -0.03 0.12" mass="4" fullinertia="0.2 0.15 0.1 0.01 0.02 -0.01"/>
      <body name="flap" pos="0.2 0 0" quat="0.9 0.1 0.3 0.2">
        <joint name="flap_z" type="hinge" axis="0.1 0 1" pos="0 0.1 0" ref="0.3"/>
        <inertial pos="0.2 0.05 0" mass="1.5" diaginertia="0.03 0.04 0.05"/>
      </body>
    </body>"""


def _tree_xml(name, bodies):
    return f"""
<mujoco model="{name}">
  <compiler angle="radian"/>
  <option gravity="0.2 -0.1 -9.81"/>
  <worldbody>{bodies}
  </worldbody>
</mujoco>
"""


TREE_XML = _tree_xml("tree", _TREE_BODIES)
"""The welded-base tree alone: bodies base, trunk, frame, arm, hand, leg."""

TREE_FLYER_XML = _tree_xml("tree_and_flyer", _TREE_BODIES + _FLYER)
"""The same tree plus a free-floating body ("flyer") with a hinged child ("flap")."""


def unit(v):
    """``v`` as a float64 unit vector."""
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def rel_err(got, ref):
    """Max abs error relative to the max abs reference value."""
    got, ref = np.asarray(got), np.asarray(ref)
    return float(np.abs(got - ref).max() / max(np.abs(ref).max(), 1e-300))


def pure_rigid_body(m):
    """Make mj_inverse pure rigid-body inverse dynamics (no constraints or passive forces)."""
    m.opt.disableflags |= (
        mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        | mujoco.mjtDisableBit.mjDSBL_SPRING
        | mujoco.mjtDisableBit.mjDSBL_DAMPER
    )
    m.dof_armature[:] = 0.0
    m.body_gravcomp[:] = 0.0
    return m


def random_state(m, rng, qdd_scale=8.0):
    """A random (q, qd, qdd) in MuJoCo's layout: unit quaternions, joints away from qpos0.

    qd ~ N(0, 2) and qdd ~ N(0, ``qdd_scale``) per degree of freedom.
    """
    q = m.qpos0.copy()
    for j in range(m.njnt):
        a, t = m.jnt_qposadr[j], m.jnt_type[j]
        if t == mujoco.mjtJoint.mjJNT_FREE:
            q[a : a + 3] = rng.normal(0, 0.5, 3)
            q[a + 3 : a + 7] = unit(rng.normal(size=4))
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            q[a : a + 4] = unit(rng.normal(size=4))
        else:
            q[a] += rng.uniform(-1.2, 1.2)
    return q, rng.normal(0, 2.0, m.nv), rng.normal(0, qdd_scale, m.nv)


def random_states(m, n, rng):
    """n random states of :func:`random_state`, stacked: (q, qd, qdd) with leading axis n."""
    states = [random_state(m, rng) for _ in range(n)]
    return tuple(np.stack(x) for x in zip(*states, strict=True))


def mujoco_dynamics(m, q, qd, qdd, want_mass_matrix=True):
    """tau and joint reactions (moment about the body origin, world frame) from MuJoCo C.

    With ``want_mass_matrix`` also ``M`` (``mj_fullM``), the subtree CoM of each body's root
    (``root_com``) and cfrc_int's moment about it (``moment_about_root_com``).
    """
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, qdd
    mujoco.mj_inverse(m, d)
    mujoco.mj_rnePostConstraint(m, d)
    # cfrc_int: force from the parent, as a spatial force about subtree_com of the root body
    force = d.cfrc_int[1:, 3:].copy()
    c = d.subtree_com[m.body_rootid[1:]]
    moment = d.cfrc_int[1:, :3] + np.cross(c - d.xpos[1:], force)
    out = dict(tau=d.qfrc_inverse.copy(), joint_force=force, joint_moment=moment)
    if want_mass_matrix:
        out["root_com"], out["moment_about_root_com"] = c, d.cfrc_int[1:, :3].copy()
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        out["M"] = M
    return out
