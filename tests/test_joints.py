"""Joint models: closed-form frames, and CustomJoint against Hinge and against finite
differences and a Lagrangian derivation for a coupled (OpenSim-knee-like) joint."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco_reference import rel_err, unit

import jaxbio
from jaxbio import Ball, CustomJoint, Free, Hinge, Skeleton, Slide
from jaxbio import spatial as sp
from jaxbio._xla import fast_compile_options

# Compilation dominates the run time of these tests.
FAST_COMPILE = fast_compile_options()


def jit(f):
    return jax.jit(f, compiler_options=FAST_COMPILE)


RNG = np.random.default_rng(77)
R_BEFORE = np.asarray(sp.quat_to_matrix(jnp.asarray(unit([0.9, 0.2, -0.3, 0.1]))))
P_BEFORE = np.array([0.3, -0.1, 0.8])


# ---------------------------------------------------------------- closed-form joint frames


def test_hinge_keeps_its_anchor_and_rotates_by_q_minus_ref():
    axis, anchor = unit([0.2, 1.0, -0.3]), np.array([0.05, 0.02, -0.1])
    j = Hinge("h", axis=axis, anchor=anchor, ref=0.4)
    R, p = j.frame(jnp.asarray([1.1]), jnp.asarray(R_BEFORE), jnp.asarray(P_BEFORE))
    np.testing.assert_allclose(p + R @ anchor, P_BEFORE + R_BEFORE @ anchor, atol=1e-15)
    np.testing.assert_allclose(R_BEFORE.T @ R, sp.axis_angle_matrix(axis, 0.7), atol=1e-15)
    R0, p0 = j.frame(j.neutral(jnp.float64), jnp.asarray(R_BEFORE), jnp.asarray(P_BEFORE))
    np.testing.assert_allclose(R0, R_BEFORE, atol=1e-15)
    np.testing.assert_allclose(p0, P_BEFORE, atol=1e-15)


def test_slide_translates_along_its_axis_by_q_minus_ref():
    axis = unit([1.0, 0.5, 0.2])
    j = Slide("s", axis=axis, anchor=np.zeros(3), ref=-0.2)
    R, p = j.frame(jnp.asarray([0.3]), jnp.asarray(R_BEFORE), jnp.asarray(P_BEFORE))
    np.testing.assert_allclose(R, R_BEFORE, atol=0)
    np.testing.assert_allclose(p, P_BEFORE + 0.5 * R_BEFORE @ axis, atol=1e-15)


def test_ball_keeps_its_anchor_and_composes_the_quaternion():
    anchor = np.array([0.0, 0.03, 0.05])
    quat = unit(RNG.normal(size=4))
    j = Ball("b", anchor=anchor)
    R, p = j.frame(jnp.asarray(quat), jnp.asarray(R_BEFORE), jnp.asarray(P_BEFORE))
    np.testing.assert_allclose(R, R_BEFORE @ np.asarray(sp.quat_to_matrix(quat)), atol=1e-15)
    np.testing.assert_allclose(p + R @ anchor, P_BEFORE + R_BEFORE @ anchor, atol=1e-15)
    np.testing.assert_array_equal(j.neutral(jnp.float64), [1, 0, 0, 0])


def test_free_joint_places_the_body_in_the_world():
    quat = unit(RNG.normal(size=4))
    q = np.concatenate([[0.1, 0.2, 0.3], quat])
    R, p = Free("f").frame(jnp.asarray(q), jnp.asarray(R_BEFORE), jnp.asarray(P_BEFORE))
    np.testing.assert_allclose(R, sp.quat_to_matrix(quat), atol=1e-15)
    np.testing.assert_allclose(p, q[:3], atol=0)
    assert (Free("f").nq, Free("f").nv, Ball("b", anchor=np.zeros(3)).nv) == (7, 6, 3)


# ---------------------------------------------------------------- CustomJoint == Hinge


def _hinge_transform(q, p):
    R = sp.axis_angle_matrix(p["axis"], q[0] - p["ref"])
    return R, p["anchor"] - sp.matvec(R, p["anchor"])


def _universal_transform(q, p):
    """Two successive rotations about anchored axes: the same as two hinges on one body."""
    R1 = sp.axis_angle_matrix(p["a1"], q[0])
    R2 = sp.axis_angle_matrix(p["a2"], q[1])
    R = sp.matmul(R1, R2)
    return R, p["anchor"] - sp.matvec(R, p["anchor"])


MID_AXIS, MID_ANCHOR, MID_REF = unit([0.3, 1.0, 0.2]), np.array([0.02, -0.01, 0.04]), 0.25
TIP_A1, TIP_A2, TIP_ANCHOR = (
    unit([1.0, 0.0, 0.2]),
    unit([0.0, 1.0, -0.1]),
    np.array([0.0, 0.01, 0.03]),
)


SIDE_AXIS, SIDE_ANCHOR = unit([0.0, 0.4, 1.0]), np.array([0.01, 0.0, -0.02])


def _chain(custom: bool) -> Skeleton:
    """A slide base carrying two branches; the custom version has a CustomJoint hinge next to a
    Hinge at depth 1 and two different CustomJoints side by side at depth 2."""
    side = Hinge("side", axis=unit([1.0, 0.0, 0.3]), anchor=np.array([0.0, 0.02, 0.0]))
    if custom:
        mid = CustomJoint(
            "mid",
            _hinge_transform,
            dict(
                axis=jnp.asarray(MID_AXIS), anchor=jnp.asarray(MID_ANCHOR), ref=jnp.asarray(MID_REF)
            ),
            1,
        )
        tip = (
            CustomJoint(
                "tip",
                _universal_transform,
                dict(
                    a1=jnp.asarray(TIP_A1), a2=jnp.asarray(TIP_A2), anchor=jnp.asarray(TIP_ANCHOR)
                ),
                2,
            ),
        )
        side_tip = CustomJoint(
            "side_tip",
            _hinge_transform,
            dict(
                axis=jnp.asarray(SIDE_AXIS), anchor=jnp.asarray(SIDE_ANCHOR), ref=jnp.asarray(0.0)
            ),
            1,
        )
    else:
        mid = Hinge("mid", axis=MID_AXIS, anchor=MID_ANCHOR, ref=MID_REF)
        tip = (
            Hinge("tip_1", axis=TIP_A1, anchor=TIP_ANCHOR),
            Hinge("tip_2", axis=TIP_A2, anchor=TIP_ANCHOR),
        )
        side_tip = Hinge("side_tip", axis=SIDE_AXIS, anchor=SIDE_ANCHOR)
    rng = np.random.default_rng(2)
    return Skeleton(
        body_names=("base", "mid", "side", "tip", "side_tip"),
        parent=(-1, 0, 0, 1, 2),
        joints=(
            Slide("base_x", axis=unit([1.0, 0.3, 0.0]), anchor=np.zeros(3)),
            mid,
            side,
            *tip,
            side_tip,
        ),
        joint_body=(0, 1, 2) + ((3,) if custom else (3, 3)) + (4,),
        mass=np.array([3.0, 2.0, 1.5, 1.0, 0.7]),
        com=rng.normal(0, 0.1, (5, 3)),
        inertia=np.stack(
            [
                np.diag(d)
                for d in (
                    [0.05, 0.04, 0.03],
                    [0.03, 0.03, 0.01],
                    [0.02, 0.025, 0.01],
                    [0.01, 0.012, 0.005],
                    [0.004, 0.005, 0.003],
                )
            ]
        ),
        body_pos=np.array(
            [[0.0, 0.0, 1.0], [0.1, 0.0, -0.3], [0.0, -0.2, 0.1], [0.0, 0.05, -0.35], [0, 0, -0.2]]
        ),
        body_quat=np.stack([unit(rng.normal(size=4)) for _ in range(5)]),
        gravity=np.array([0.1, 0.0, -9.81]),
    )


@jit
def _everything(skel, q, qd, qdd):
    return dict(
        kin=jaxbio.forward_kinematics(skel, q, qd, qdd),
        res=jaxbio.inverse_dynamics(skel, q, qd, qdd),
        M=jaxbio.mass_matrix(skel, q),
    )


@pytest.fixture(scope="module")
def hinge_vs_custom():
    hinge, custom = _chain(False), _chain(True)
    assert custom.nq == hinge.nq == 6 and custom.nv == hinge.nv == 6
    np.testing.assert_array_equal(hinge.neutral_q(), [0, MID_REF, 0, 0, 0, 0])
    rng = np.random.default_rng(5)
    out = []
    for _ in range(3):
        q, qd, qdd = rng.uniform(-1.5, 1.5, 6), rng.normal(0, 2, 6), rng.normal(0, 5, 6)
        args = (jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd))
        out.append((_everything(hinge, *args), _everything(custom, *args)))
    return out


@pytest.mark.parametrize(
    "field",
    [
        "position",
        "rotation",
        "angular_velocity",
        "linear_velocity",
        "angular_acceleration",
        "linear_acceleration",
        "tau",
        "joint_force",
        "joint_moment",
        "M",
    ],
)
def test_custom_joint_reproduces_hinges(hinge_vs_custom, field):
    worst = 0.0
    for a, b in hinge_vs_custom:
        if field == "M":
            x, y = a["M"], b["M"]
        elif hasattr(a["kin"], field):
            x, y = getattr(a["kin"], field), getattr(b["kin"], field)
        else:
            x, y = getattr(a["res"], field), getattr(b["res"], field)
        worst = max(worst, rel_err(y, x))
    assert worst < 1e-13, (field, worst)


# ---------------------------------------------------------------- coupled, knee-like joint


def _knee_transform(q, p):
    """Flexion about y; a small coupled ab/adduction and a femoral roll-back: the translation
    of the tibia frame is a polynomial of the flexion angle (cf. OpenSim's knee)."""
    th = q[0]
    R = sp.matmul(
        sp.axis_angle_matrix(jnp.asarray([0.0, 1.0, 0.0], th.dtype), th),
        sp.axis_angle_matrix(jnp.asarray([1.0, 0.0, 0.0], th.dtype), p["add"] * jnp.sin(th)),
    )
    powers = jnp.stack([th, th**2, th**3])
    return R, p["coef"] @ powers  # coef: (3 components, 3 powers)


def _knee_skeleton() -> Skeleton:
    coef = jnp.asarray([[0.01, -0.004, 0.0008], [0.0, 0.002, 0.0], [-0.003, -0.002, 0.001]])
    knee = CustomJoint("knee", _knee_transform, dict(coef=coef, add=jnp.asarray(0.08)), 1)
    rng = np.random.default_rng(12)
    return Skeleton(
        body_names=("thigh", "shank", "foot"),
        parent=(-1, 0, 1),
        joints=(
            Hinge("hip", axis=np.array([0.0, 1.0, 0.0]), anchor=np.zeros(3)),
            knee,
            Hinge("ankle", axis=unit([0.1, 1.0, 0.0]), anchor=np.array([0.0, 0.0, 0.01])),
        ),
        joint_body=(0, 1, 2),
        mass=np.array([7.0, 3.0, 1.0]),
        com=np.array([[0, 0, -0.2], [0, 0, -0.18], [0.05, 0, -0.02]]) + rng.normal(0, 0.01, (3, 3)),
        inertia=np.stack(
            [np.diag(d) for d in ([0.1, 0.1, 0.02], [0.04, 0.04, 0.005], [0.002, 0.004, 0.004])]
        ),
        body_pos=np.array([[0.0, 0.1, 0.9], [0.0, 0.0, -0.42], [0.0, 0.0, -0.4]]),
        body_quat=np.stack([[1.0, 0, 0, 0], unit([1.0, 0.05, 0.0, 0.02]), [1.0, 0, 0, 0]]),
    )


H_FD = 3e-5  # [s]: truncation O(h^2) and rounding O(eps / h^2) both ~1e-8 relative


def _lagrangian(skel, q, qd):
    kin = jaxbio.forward_kinematics(skel, q, qd)
    r = jnp.einsum("bij,bj->bi", kin.rotation, skel.com)
    v_com = kin.linear_velocity + jnp.cross(kin.angular_velocity, r)
    w_b = jnp.einsum("bji,bj->bi", kin.rotation, kin.angular_velocity)
    ke = 0.5 * (skel.mass * (v_com**2).sum(-1)).sum() + 0.5 * jnp.einsum(
        "bi,bij,bj->", w_b, skel.inertia, w_b
    )
    pe = -(skel.mass * ((kin.position + r) @ skel.gravity)).sum()
    return ke - pe


@jit
def _knee_outputs(skel, q0, qd0, qdd):
    def q_at(t):
        return q0 + qd0 * t + 0.5 * qdd * t * t

    def poses(t):
        kin = jaxbio.forward_kinematics(skel, q_at(t))
        return kin.rotation, kin.position

    # Euler-Lagrange: tau = d/dt dL/dqd - dL/dq; the time derivative along (qd, qdd) is a JVP
    dL_dqd = jax.grad(_lagrangian, argnums=2)
    _, ddt_dL_dqd = jax.jvp(lambda a, b: dL_dqd(skel, a, b), (q0, qd0), (qd0, qdd))
    tau_lagrange = ddt_dL_dqd - jax.grad(_lagrangian, argnums=1)(skel, q0, qd0)
    return dict(
        minus=poses(-H_FD),
        zero=poses(0.0),
        plus=poses(H_FD),
        kin=jaxbio.forward_kinematics(skel, q0, qd0, qdd),
        tau=jaxbio.inverse_dynamics(skel, q0, qd0, qdd).tau,
        tau_lagrange=tau_lagrange,
    )


@pytest.fixture(scope="module")
def knee():
    skel = _knee_skeleton().validate()
    q0 = jnp.asarray([0.3, 0.9, -0.2])
    qd0 = jnp.asarray([1.5, -2.5, 3.0])
    qdd = jnp.asarray([-4.0, 6.0, 10.0])
    return skel, _knee_outputs(skel, q0, qd0, qdd)


def test_coupled_joint_velocities_are_derivatives_of_positions(knee):
    _, out = knee
    (Rm, pm), (R0, _), (Rp, pp) = out["minus"], out["zero"], out["plus"]
    kin = out["kin"]
    h = H_FD
    v_fd = (pp - pm) / (2 * h)
    W = np.einsum("bij,bkj->bik", np.asarray((Rp - Rm) / (2 * h)), np.asarray(R0))
    w_fd = 0.5 * np.stack(
        [W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], -1
    )
    assert rel_err(kin.linear_velocity, v_fd) < 5e-8
    assert rel_err(kin.angular_velocity, w_fd) < 5e-8


def test_coupled_joint_accelerations_are_second_derivatives_of_positions(knee):
    _, out = knee
    (Rm, pm), (R0, p0), (Rp, pp) = out["minus"], out["zero"], out["plus"]
    kin = out["kin"]
    h = H_FD
    a_fd = (pp - 2 * p0 + pm) / h**2
    assert rel_err(kin.linear_acceleration, a_fd) < 1e-6
    # R'' = ([alpha]x + [w]x^2) R, so alpha = vee(R'' R^T - [w]x^2)
    Rdd = np.asarray((Rp - 2 * R0 + Rm) / h**2)
    w = np.asarray(kin.angular_velocity)
    Wx = np.stack([np.asarray(sp.skew(jnp.asarray(x))) for x in w])
    A = np.einsum("bij,bkj->bik", Rdd, np.asarray(R0)) - Wx @ Wx
    al_fd = 0.5 * np.stack(
        [A[:, 2, 1] - A[:, 1, 2], A[:, 0, 2] - A[:, 2, 0], A[:, 1, 0] - A[:, 0, 1]], -1
    )
    assert rel_err(kin.angular_acceleration, al_fd) < 1e-6


def test_coupled_joint_dynamics_match_euler_lagrange(knee):
    _, out = knee
    assert rel_err(out["tau"], out["tau_lagrange"]) < 1e-12


def test_custom_joint_neutral_and_sizes():
    skel = _knee_skeleton()
    assert (skel.nq, skel.nv) == (3, 3)
    np.testing.assert_array_equal(skel.neutral_q(), [0, 0, 0])
    assert skel.joints[1].kind == "custom" and skel.dof_names == ("hip", "knee", "ankle")
