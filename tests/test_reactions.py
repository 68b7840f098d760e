"""Joint reactions in segment frames, about the joint centres."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbio
from jaxbio import natural
from jaxbio.inverse_kinematics import retract
from jaxbio.templates import whole_body_model


@pytest.fixture(scope="module")
def case():
    skel = whole_body_model(70.0, 1.75)
    rng = np.random.default_rng(0)
    q = retract(skel, skel.neutral_q(jnp.float64), jnp.asarray(rng.normal(size=skel.nv) * 0.4))
    qd = jnp.asarray(rng.normal(size=skel.nv))
    qdd = jnp.asarray(rng.normal(size=skel.nv))
    res = jax.jit(lambda a, b, c: jaxbio.inverse_dynamics(skel, a, b, c))(q, qd, qdd)
    return skel, q, res


def test_hinge_torque_is_the_axis_component_of_the_moment_about_the_joint(case):
    skel, q, res = case
    _, moment = jaxbio.joint_reactions(skel, q, res, frame="child", about="joint")
    checked = 0
    for i in range(skel.nbody):
        js = skel.body_joints[i]
        if not js or any(skel.joints[j].kind != "hinge" for j in js):
            continue
        anchors = np.asarray([skel.joints[j].anchor for j in js])
        if not np.allclose(anchors, anchors[0]):
            continue
        # the body's last hinge turns about its axis in the body's own frame
        dof = skel.v_slices[js[-1]][0]
        axis = np.asarray(skel.joints[js[-1]].axis)
        np.testing.assert_allclose(axis @ np.asarray(moment[i]), res.tau[dof], rtol=1e-9, atol=1e-9)
        checked += 1
    assert checked >= 10  # trunk, neck, arms and legs of the template


def test_frames_rotate_the_world_components(case):
    skel, q, res = case
    R = jaxbio.forward_kinematics(skel, q).rotation
    fw, mw = jaxbio.joint_reactions(skel, q, res, frame="world", about="origin")
    np.testing.assert_allclose(fw, res.joint_force, atol=0)
    np.testing.assert_allclose(mw, res.joint_moment, atol=0)
    fc, mc = jaxbio.joint_reactions(skel, q, res, frame="child", about="origin")
    np.testing.assert_allclose(jnp.einsum("bij,bj->bi", R, fc), fw, atol=1e-10)
    np.testing.assert_allclose(jnp.einsum("bij,bj->bi", R, mc), mw, atol=1e-10)
    fp, _ = jaxbio.joint_reactions(skel, q, res, frame="parent", about="origin")
    for i, k in enumerate(skel.parent):
        Rk = np.eye(3) if k < 0 else np.asarray(R[k])
        np.testing.assert_allclose(Rk @ np.asarray(fp[i]), fw[i], atol=1e-10)
    # the joint centre of a hinge body is its anchor: the same point seen from the parent
    c = jaxbio.joint_centres(skel, q)
    assert c.shape == (skel.nbody, 3) and np.all(np.isfinite(np.asarray(c)))


def test_natural_result_reads_the_same(case):
    skel, q, res = case
    # the natural-coordinate result has the same fields and gives the same reactions
    zero = jnp.zeros(skel.nv)
    nat = natural.inverse_dynamics(skel, q, zero, zero)
    ref = jaxbio.quasi_static(skel, q)
    a = jaxbio.joint_reactions(skel, q, nat, frame="parent")
    b = jaxbio.joint_reactions(skel, q, ref, frame="parent")
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9)


def test_bad_arguments_are_named(case):
    skel, q, res = case
    with pytest.raises(ValueError, match="`frame` must be one of"):
        jaxbio.joint_reactions(skel, q, res, frame="segment")
    with pytest.raises(ValueError, match="`about` must be"):
        jaxbio.joint_reactions(skel, q, res, about="com")
    with pytest.raises(TypeError, match="`result` must be an inverse-dynamics result"):
        jaxbio.joint_reactions(skel, q, object())
