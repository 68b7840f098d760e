import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbio import anthropometry, templates
from jaxbio.kinematics import center_of_mass, marker_positions

M, H = 75.0, 1.75


@pytest.fixture(scope="module")
def skel():
    return templates.seated_sagittal_model(M, H, "male")


def _params(sex="male"):
    return anthropometry.segment_parameters(M, H, sex)


@pytest.mark.parametrize("sex", ["male", "female"])
def test_masses_sum_to_body_mass_and_follow_de_leva(sex):
    s = templates.seated_sagittal_model(M, H, sex)
    p = _params(sex)
    m = dict(zip(s.body_names, np.asarray(s.mass), strict=True))
    assert float(s.total_mass) == pytest.approx(M, rel=1e-12)
    # de Leva's fractions add up to 1 within 1e-4; the model rescales them to the body mass
    table = anthropometry.segment_table(sex)
    names = anthropometry.segment_set("three_trunk")
    total = sum(float(p[k].mass) * (2 if table[k].bilateral else 1) for k in names)
    assert abs(total / M - 1) < 2e-4
    p = {k: type(v)(v.mass * M / total, v.com, v.inertia, v.length) for k, v in p.items()}
    assert m["thigh"] == pytest.approx(2 * float(p["thigh"].mass), rel=1e-12)
    assert m["shank"] == pytest.approx(2 * float(p["shank"].mass), rel=1e-12)
    assert m["upper_arm"] == pytest.approx(2 * float(p["upper_arm"].mass), rel=1e-12)
    assert m["lower_arm"] == pytest.approx(2 * float(p["forearm"].mass + p["hand"].mass), rel=1e-12)
    assert m["pelvis"] == pytest.approx(float(p["lower_trunk"].mass), rel=1e-12)
    assert m["trunk_head"] == pytest.approx(
        float(p["head_neck"].mass + p["upper_trunk"].mass + p["middle_trunk"].mass), rel=1e-12
    )
    assert m["instep"] + m["foot_sole"] == pytest.approx(2 * float(p["foot"].mass), rel=1e-12)


def test_structure_is_the_papers_planar_model(skel):
    assert skel.nq == skel.nv == 10
    assert skel.nbody == 8
    assert set(skel.body_names) == set(templates.SEATED_SEGMENTS)
    kinds = [j.kind for j in skel.joints]
    assert kinds == ["slide", "slide"] + ["hinge"] * 8
    for j in skel.joints[2:]:
        np.testing.assert_array_equal(np.asarray(j.axis), [0.0, 1.0, 0.0])
    assert tuple(skel.joint_names[3:]) != ()
    assert set(skel.joint_names[3:]) == set(templates.SEATED_JOINTS)
    for n in templates.SEATED_LANDMARKS:
        skel.marker_index(n)  # raises if absent
    skel.validate()


def test_landmarks_where_expected_at_neutral(skel):
    p = _params()
    x = np.asarray(templates.planar_marker_positions(skel, jnp.zeros(10)))
    X = {n: x[skel.marker_index(n)] for n in skel.marker_names}
    L = {k: float(v.length) for k, v in p.items()}
    np.testing.assert_allclose(X["greater_trochanter"], 0.0, atol=1e-15)
    np.testing.assert_allclose(X["lumbosacral"], [0, 0, L["lower_trunk"]], atol=1e-14)
    np.testing.assert_allclose(
        X["shoulder"] - X["lumbosacral"],
        [0, 0, L["middle_trunk"] + L["upper_trunk"]],
        atol=1e-14,
    )
    np.testing.assert_allclose(X["elbow"] - X["shoulder"], [0, 0, -L["upper_arm"]], atol=1e-14)
    np.testing.assert_allclose(X["wrist"] - X["elbow"], [0, 0, -L["forearm"]], atol=1e-14)
    np.testing.assert_allclose(X["lateral_condyle"], [0, 0, -L["thigh"]], atol=1e-14)
    np.testing.assert_allclose(
        X["lateral_malleolus"] - X["lateral_condyle"], [0, 0, -L["shank"]], atol=1e-14
    )
    # foot: heel and fifth metatarsal head on one horizontal line, malleolus above it
    assert X["heel"][2] == pytest.approx(X["fifth_metatarsal_head"][2], abs=1e-14)
    h_ankle = X["lateral_malleolus"][2] - X["heel"][2]
    assert h_ankle == pytest.approx(templates.FOOT_MALLEOLUS_Z * H, rel=1e-12)
    lf = L["foot"]
    assert X["fifth_metatarsal_head"][0] - X["heel"][0] == pytest.approx(
        templates.FOOT_MT5_X * lf, rel=1e-12
    )
    assert X["lateral_malleolus"][0] - X["heel"][0] == pytest.approx(
        templates.FOOT_MALLEOLUS_X * lf, rel=1e-12
    )
    np.testing.assert_allclose(x[:, 1], 0.0)


def test_composite_segments_keep_de_leva_com_and_inertia(skel):
    p = _params()
    seg, _ = templates.planar_center_of_mass(skel, jnp.zeros(10))
    seg = np.asarray(seg)
    b = {n: skel.body_index(n) for n in skel.body_names}
    # lower arm: forearm CoM and hand CoM (beyond the wrist) on the segment line
    mf, mh = float(p["forearm"].mass), float(p["hand"].mass)
    c = mf * float(p["forearm"].com) + mh * (float(p["forearm"].length) + float(p["hand"].com))
    c /= mf + mh
    elbow = np.asarray(templates.planar_marker_positions(skel, jnp.zeros(10)))[
        skel.marker_index("elbow")
    ]
    assert elbow[2] - seg[b["lower_arm"], 2] == pytest.approx(c, rel=1e-12)
    # foot: the instep + sole CoM lies de Leva's fraction of the foot length ahead of the heel
    m = np.asarray(skel.mass)
    heel = np.asarray(templates.planar_marker_positions(skel, jnp.zeros(10)))[
        skel.marker_index("heel")
    ]
    mi, ms = m[b["instep"]], m[b["foot_sole"]]
    cx = (mi * seg[b["instep"], 0] + ms * seg[b["foot_sole"], 0]) / (mi + ms)
    assert cx - heel[0] == pytest.approx(float(p["foot"].com), rel=1e-12)
    # the two foot parts have de Leva's transverse inertia about their common CoM
    cf = (mi * seg[b["instep"]] + ms * seg[b["foot_sole"]]) / (mi + ms)
    J = np.asarray(skel.inertia)
    Jyy = sum(
        J[k, 1, 1] + m[k] * ((seg[k, 0] - cf[0]) ** 2 + (seg[k, 2] - cf[2]) ** 2)
        for k in (b["instep"], b["foot_sole"])
    )
    assert Jyy == pytest.approx(2 * float(p["foot"].inertia[1]), rel=1e-12)


def test_planar_kinematics_match_the_engine(skel):
    rng = np.random.default_rng(3)
    for _ in range(2):
        q = jnp.asarray(rng.normal(scale=0.7, size=10))
        np.testing.assert_allclose(
            templates.planar_marker_positions(skel, q), marker_positions(skel, q), atol=1e-13
        )
        seg_a, com_a = templates.planar_center_of_mass(skel, q)
        seg_b, com_b = center_of_mass(skel, q)
        np.testing.assert_allclose(seg_a, seg_b, atol=1e-13)
        np.testing.assert_allclose(com_a, com_b, atol=1e-13)


def test_coordinates_from_markers_round_trip(skel):
    # a smooth trajectory with hinge angles sweeping past +-pi (unwrapped in time)
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 60)[:, None]
    q = rng.normal(scale=0.5, size=10) + rng.uniform(1.0, 4.0, size=10) * np.sin(
        2 * np.pi * t + rng.uniform(0, 2 * np.pi, size=10)
    )
    q[:, 2:] -= 2 * np.pi * np.round(q[0, 2:] / (2 * np.pi))
    x = np.asarray(jax.vmap(lambda a: templates.planar_marker_positions(skel, a))(q))
    back = templates.planar_coordinates_from_markers(skel, x, skel.marker_names)
    np.testing.assert_allclose(back, q, atol=1e-12)
    one = templates.planar_coordinates_from_markers(skel, x[3], skel.marker_names)
    wrap = np.angle(np.exp(1j * (one[2:] - q[3, 2:])))
    np.testing.assert_allclose(one[:2], q[3, :2], atol=1e-12)
    np.testing.assert_allclose(wrap, 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="lack landmark"):
        templates.planar_coordinates_from_markers(skel, x[:, :3], skel.marker_names[:3])
    bad = x.copy()
    bad[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        templates.planar_coordinates_from_markers(skel, bad, skel.marker_names)


def test_seated_posture_meets_its_targets(skel):
    setup = templates.seated_default_setup(skel)
    q, info = templates.seated_posture(
        skel, setup["seat_height"], setup["bar_height"], return_info=True
    )
    x = np.asarray(templates.planar_marker_positions(skel, jnp.asarray(q)))
    X = {n: x[skel.marker_index(n)] for n in skel.marker_names}
    clearance = info["seat_clearance"]
    assert X["greater_trochanter"][2] == pytest.approx(setup["seat_height"] + clearance, abs=1e-4)
    assert abs(X["heel"][2]) < 1e-6 and abs(X["fifth_metatarsal_head"][2]) < 1e-6
    assert X["wrist"][2] == pytest.approx(setup["bar_height"], abs=1e-4)
    # sitting: thigh roughly horizontal and forward, knee above the ankle, hands ahead
    thigh = X["lateral_condyle"] - X["greater_trochanter"]
    assert thigh[0] > 0.9 * np.linalg.norm(thigh)
    assert X["lateral_condyle"][2] > X["lateral_malleolus"][2] > X["heel"][2]
    assert X["wrist"][0] > X["shoulder"][0] + 0.3
    assert X["lateral_malleolus"][2] > 0.03  # foot not folded
    # with a bar distance the wrist goes there
    q2 = templates.seated_posture(
        skel, setup["seat_height"], setup["bar_height"], bar_distance=0.45
    )
    x2 = np.asarray(templates.planar_marker_positions(skel, jnp.asarray(q2)))
    assert x2[skel.marker_index("wrist"), 0] == pytest.approx(0.45, abs=1e-4)
    with pytest.raises(ValueError, match="no seated pose"):
        templates.seated_posture(skel, setup["seat_height"], 3.0)


def test_bad_arguments_name_the_argument():
    with pytest.raises(ValueError, match="body_mass"):
        templates.seated_sagittal_model(-1.0, H)
    with pytest.raises(ValueError, match="stature"):
        templates.seated_sagittal_model(M, 0.0)
    with pytest.raises(ValueError, match="sex"):
        templates.seated_sagittal_model(M, H, "other")
    with pytest.raises(ValueError, match="lengths"):
        templates.seated_sagittal_model(M, H, lengths={"tibia": 0.4})
    with pytest.raises(ValueError, match="foot_sole_mass_fraction"):
        templates.seated_sagittal_model(M, H, foot_sole_mass_fraction=1.5)


def test_measured_lengths_replace_the_scaled_means():
    s = templates.seated_sagittal_model(M, H, lengths={"thigh": 0.5})
    assert float(np.linalg.norm(np.asarray(s.body_pos[s.body_index("shank")]))) == 0.5


def test_float32_model_keeps_its_dtype(skel):
    s32 = skel.astype(jnp.float32)
    x = templates.planar_marker_positions(s32, jnp.zeros(10, jnp.float32))
    assert x.dtype == jnp.float32
    pitch, origin = templates.planar_forward_kinematics(s32, jnp.full(10, 0.1, jnp.float32))
    assert pitch.dtype == origin.dtype == jnp.float32
    assert math.isfinite(float(origin.sum()))


# ---- 3D whole-body model ------------------------------------------------------------------
@pytest.fixture(scope="module")
def whole():
    return templates.whole_body_model(M, H, "male")


def test_whole_body_masses_are_de_leva_and_sum_to_the_body_mass(whole):
    np.testing.assert_allclose(float(whole.mass.sum()), M, rtol=1e-14)
    table = anthropometry.segment_table("male")
    total = sum(
        table[seg].mass_fraction * (2 if table[seg].bilateral else 1)
        for seg in templates.WHOLE_BODY_SEGMENTS.values()
    )
    for i, b in enumerate(whole.body_names):
        seg = templates.WHOLE_BODY_SEGMENTS[b.removeprefix("r_").removeprefix("l_")]
        np.testing.assert_allclose(
            float(whole.mass[i]), M * table[seg].mass_fraction / total, rtol=1e-12
        )
    assert whole.nq == 42 and whole.nv == 41


def test_whole_body_stands_on_the_floor(whole):
    q = whole.neutral_q()
    pos = dict(zip(whole.marker_names, np.asarray(marker_positions(whole, q)), strict=True))
    for sd in ("r", "l"):
        for m in ("HEEL", "TTIP"):
            assert abs(pos[f"{sd}_{m}"][2]) < 1e-12
        np.testing.assert_allclose(pos[f"{sd}_AJC"][2], templates.FOOT_MALLEOLUS_Z * H)
        # hip and shoulder joint centres at their documented widths
        assert abs(pos[f"{sd}_HJC"][1]) == pytest.approx(0.5 * templates.HIP_JOINT_WIDTH * H)
        assert abs(pos[f"{sd}_SJC"][1]) == pytest.approx(0.5 * templates.SHOULDER_JOINT_WIDTH * H)
    # whole-body CoM of upright standing: 0.55-0.58 of stature for adults
    _, com = center_of_mass(whole, q)
    assert 0.55 < float(com[2]) / H < 0.58
    assert abs(float(com[1])) < 1e-12


def test_whole_body_matches_the_human44_benchmark_segments(whole, bench_models):
    # the human44 benchmark model (an independent MJCF) carries de Leva's masses for 75 kg
    import jaxbio

    ref = jaxbio.load_mjcf(str(bench_models / "human44.xml"), warn=False)
    for i, b in enumerate(whole.body_names):
        m_ref = float(ref.mass[ref.body_index(b)])
        if b.endswith("_foot"):  # human44 splits the foot into foot and toes
            m_ref += float(ref.mass[ref.body_index(b.replace("foot", "toes"))])
        np.testing.assert_allclose(float(whole.mass[i]), m_ref, rtol=2e-3, err_msg=b)
    names = {j.name for j in whole.joints}
    ref_names = {j.name for j in ref.joints if "mtp" not in j.name}
    assert names == ref_names


def test_whole_body_bad_inputs():
    with pytest.raises(ValueError, match="`body_mass` must be a positive number"):
        templates.whole_body_model(0.0, H)
    with pytest.raises(ValueError, match="`stature` must be a positive number"):
        templates.whole_body_model(M, -1.0)
    with pytest.raises(ValueError, match="unknown segment"):
        templates.whole_body_model(M, H, lengths={"tail": 0.3})
