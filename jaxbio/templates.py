"""Ready-made body models built from anthropometric tables.

:func:`seated_sagittal_model` is the 8-segment sagittal model of the seated maximal ramp
pushing study (Fig. 2 of the seated pushing paper): lower arm, upper arm, trunk and head,
pelvis, thigh, shank, instep and foot sole, joined at the landmarks wrist, elbow, shoulder,
lumbosacral hinge, greater trochanter, lateral condyle, lateral malleolus, head of the fifth
metatarsal and heel. Bilateral segments are lumped (two arms, two legs in one sagittal chain).
It is a planar model in the jaxbio sense: a 3D :class:`~jaxbio.skeleton.Skeleton` whose root
translates in x-z and whose joints all rotate about the lab y axis (left), so ``nq = nv = 10``
(8 bodies x 3 - 7 hinges x 2, as in the paper).

Frames and angles. Each body's origin is its proximal joint as seen from the pelvis (the root):
the pelvis origin is the hip (greater trochanter), the trunk's the lumbosacral hinge, the
upper arm's the shoulder, the lower arm's the elbow, the thigh's the hip, the shank's the
knee (lateral condyle), the instep's the lateral malleolus and the foot sole's the fifth
metatarsal head. At ``q = 0`` the model stands with its hip at the lab origin: pelvis, trunk,
arms and legs vertical, the foot sole horizontal.
Every hinge angle is a rotation about +y: positive pitches the upward end of a segment
forward (+x) and its downward end backward. Hinge ``k`` is the pitch of the body relative to
its parent, so a segment's absolute pitch is the sum of the hinges from the root.

Geometry and inertia come from de Leva (1996) through :mod:`jaxbio.anthropometry`, scaled by
stature: lower arm = forearm (EJC-WJC) + hand (WJC-MET3, along the forearm); trunk and head =
middle trunk (OMPH-XYPH) + upper trunk (XYPH-SUPR) + head with neck (CERV-VERT, CERV put at
SUPR), with the lumbosacral hinge at the omphalion level (top of de Leva's lower trunk) and the
shoulder at SUPR level; pelvis = lower trunk (MIDH-OMPH); the foot (HEEL-TTIP) is split into
the instep (malleolus-fifth metatarsal head) and the foot sole (fifth metatarsal head-heel)
with the foot landmarks placed by the proportions below, keeping de Leva's foot mass, CoM
(along the foot) and transverse (sagittal-plane) moment of inertia about it.
"""

import math
from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import anthropometry
from .joints import Free, Hinge, Slide
from .skeleton import Skeleton

__all__ = [
    "SEATED_JOINTS",
    "SEATED_LANDMARKS",
    "SEATED_SEGMENTS",
    "SEATED_SEGMENT_LANDMARKS",
    "planar_center_of_mass",
    "planar_coordinates_from_markers",
    "planar_forward_kinematics",
    "planar_marker_positions",
    "planar_points",
    "seated_default_setup",
    "seated_posture",
    "seated_sagittal_model",
    "whole_body_model",
    "foot_contact_spheres",
]

SEATED_SEGMENTS = (
    "lower_arm",
    "upper_arm",
    "trunk_head",
    "pelvis",
    "thigh",
    "shank",
    "instep",
    "foot_sole",
)
"""The eight segments in the paper's order (q_0 ... q_7 of Fig. 2), wrist to heel."""

SEATED_LANDMARKS = (
    "wrist",
    "elbow",
    "shoulder",
    "lumbosacral",
    "greater_trochanter",
    "lateral_condyle",
    "lateral_malleolus",
    "fifth_metatarsal_head",
    "heel",
)
"""The nine anatomical landmarks (Skeleton markers), in the paper's order."""

SEATED_JOINTS = ("elbow", "shoulder", "lumbosacral", "hip", "knee", "ankle", "mtp")
"""The seven hinges between segments, in the paper's order (wrist side first)."""

SEATED_SEGMENT_LANDMARKS = {
    "lower_arm": ("elbow", "wrist"),
    "upper_arm": ("shoulder", "elbow"),
    "trunk_head": ("lumbosacral", "shoulder"),
    "pelvis": ("greater_trochanter", "lumbosacral"),
    "thigh": ("greater_trochanter", "lateral_condyle"),
    "shank": ("lateral_condyle", "lateral_malleolus"),
    "instep": ("lateral_malleolus", "fifth_metatarsal_head"),
    "foot_sole": ("fifth_metatarsal_head", "heel"),
}
"""For each segment, (landmark at its origin, landmark that gives its direction)."""

# Tree order of the bodies (a parent before its children) and the hinge on each non-root body.
_BODIES = (
    "pelvis",
    "trunk_head",
    "upper_arm",
    "lower_arm",
    "thigh",
    "shank",
    "instep",
    "foot_sole",
)
_PARENT = ("", "pelvis", "trunk_head", "upper_arm", "pelvis", "thigh", "shank", "instep")
_HINGE = {
    "trunk_head": "lumbosacral",
    "upper_arm": "shoulder",
    "lower_arm": "elbow",
    "thigh": "hip",
    "shank": "knee",
    "instep": "ankle",
    "foot_sole": "mtp",
}

# Foot proportions (fractions of de Leva's foot length HEEL-TTIP, and of stature), standing
# foot flat: the lateral malleolus 0.22 foot lengths ahead of the heel and 0.039 statures
# above the floor (Drillis & Contini 1966 ankle height), the fifth metatarsal head 0.68 foot
# lengths ahead of the heel on the floor line.
FOOT_MALLEOLUS_X = 0.22
FOOT_MALLEOLUS_Z = 0.039
FOOT_MT5_X = 0.68


def _R_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _point_inertia(m: float, d: np.ndarray) -> np.ndarray:
    """Inertia of a point mass m at offset d about the origin: m (|d|^2 I - d d^T)."""
    return m * (float(d @ d) * np.eye(3) - np.outer(d, d))


def _rod(p, along: np.ndarray, pitch: float = 0.0):
    """(mass, com, inertia) of a de Leva segment lying along the unit vector ``along``.

    The principal axes are the sagittal (x), transverse (y) and longitudinal (segment) axes of
    a segment pointing along ``along`` in the x-z plane, i.e. the vertical-segment axes
    pitched by ``pitch`` about y.
    """
    m = float(p.mass)
    J = np.diag(np.asarray(p.inertia, dtype=np.float64))
    R = _R_y(pitch)
    return m, np.asarray(along) * float(p.com), R @ J @ R.T


def _combine(parts):
    """Mass, CoM and inertia about the CoM of rigidly joined parts (mass, com, J_about_com)."""
    m = sum(pm for pm, _, _ in parts)
    c = sum(pm * pc for pm, pc, _ in parts) / m
    J = sum(pJ + _point_inertia(pm, pc - c) for pm, pc, pJ in parts)
    return m, c, J


def _segments(body_mass, stature, sex, lengths, names):
    """De Leva parameters (float64 numpy) and lengths of the segments ``names``."""
    lengths = dict(lengths or {})
    bad = sorted(set(lengths) - set(names))
    if bad:
        raise ValueError(f"`lengths` has unknown segment(s) {bad}; expected among {list(names)}")
    seg = anthropometry.segment_parameters(
        float(body_mass), float(stature), sex, lengths, segments=names
    )
    seg = {
        k: jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), v) for k, v in seg.items()
    }
    return seg, {k: float(v.length) for k, v in seg.items()}


def seated_sagittal_model(
    body_mass: float,
    stature: float,
    sex: str = "male",
    *,
    lengths: Mapping[str, float] | None = None,
    foot_sole_mass_fraction: float = 0.3,
    gravity: float = 9.81,
) -> Skeleton:
    """The paper's 8-segment sagittal seated model for one subject (de Leva 1996).

    Args:
        body_mass: body mass [kg].
        stature: body height [m].
        sex: "male" or "female" (selects de Leva's table).
        lengths: measured de Leva segment lengths [m] by table name (``forearm``, ``hand``,
            ``upper_arm``, ``middle_trunk``, ``upper_trunk``, ``head_neck``, ``lower_trunk``,
            ``thigh``, ``shank``, ``foot``) replacing the stature-scaled means.
        foot_sole_mass_fraction: share of the foot mass given to the foot sole segment
            (the instep takes the rest); the two parts keep de Leva's foot CoM along the foot.
        gravity: magnitude of gravitational acceleration [m/s^2] (acts along -z).

    Returns:
        A :class:`~jaxbio.skeleton.Skeleton` with bodies ``pelvis, trunk_head, upper_arm,
        lower_arm, thigh, shank, instep, foot_sole`` (tree order; the paper's order is
        :data:`SEATED_SEGMENTS`), joints ``pelvis_tx, pelvis_tz, pelvis_tilt`` (root slides
        along x and z and hinge about y at the hip) and the hinges :data:`SEATED_JOINTS`, the
        nine :data:`SEATED_LANDMARKS` as markers plus ``vertex`` (top of the head, for
        drawing). Masses are whole-body values (bilateral segments counted twice) and sum
        to ``body_mass`` (de Leva's fractions, which add up to 1 within 1e-4, are rescaled).

    Raises:
        ValueError: for a non-positive ``body_mass`` or ``stature``, an unknown ``sex`` or
            length name, or ``foot_sole_mass_fraction`` outside (0, 1).
    """
    if not (isinstance(body_mass, int | float) and body_mass > 0):
        raise ValueError(f"`body_mass` must be a positive number [kg], got {body_mass!r}")
    if not (isinstance(stature, int | float) and stature > 0):
        raise ValueError(f"`stature` must be a positive number [m], got {stature!r}")
    if not 0.0 < foot_sole_mass_fraction < 1.0:
        raise ValueError(
            f"`foot_sole_mass_fraction` must be in (0, 1), got {foot_sole_mass_fraction!r}"
        )
    names = (
        "forearm",
        "hand",
        "upper_arm",
        "middle_trunk",
        "upper_trunk",
        "head_neck",
        "lower_trunk",
        "thigh",
        "shank",
        "foot",
    )
    seg, L = _segments(body_mass, stature, sex, lengths, names)
    up, down = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])

    def scaled(parts, k):
        return [(k * m, c, k * J) for m, c, J in parts]

    # lower arm: forearm from the elbow (origin) down to the wrist, hand beyond the wrist
    m, c, J = _rod(seg["forearm"], down)
    mh, ch, Jh = _rod(seg["hand"], down)
    lower_arm = scaled([_combine([(m, c, J), (mh, ch + down * L["forearm"], Jh)])], 2.0)[0]
    upper_arm = scaled([_rod(seg["upper_arm"], down)], 2.0)[0]
    # trunk and head from the lumbosacral hinge (omphalion level) up: the middle and upper
    # trunk have their proximal landmark on top, so their CoM is measured from the top
    L_mid, L_upt, L_hn = L["middle_trunk"], L["upper_trunk"], L["head_neck"]
    pm = seg["middle_trunk"]
    pu = seg["upper_trunk"]
    ph = seg["head_neck"]
    mid = (float(pm.mass), up * (L_mid - float(pm.com)), np.diag(np.asarray(pm.inertia)))
    upt = (float(pu.mass), up * (L_mid + L_upt - float(pu.com)), np.diag(np.asarray(pu.inertia)))
    head = (
        float(ph.mass),
        up * (L_mid + L_upt + L_hn - float(ph.com)),
        np.diag(np.asarray(ph.inertia)),
    )
    trunk = _combine([mid, upt, head])
    shoulder_height = L_mid + L_upt
    vertex_height = L_mid + L_upt + L_hn
    # pelvis: de Leva's lower trunk, proximal landmark OMPH on top, from the hip up
    pl = seg["lower_trunk"]
    L_pel = L["lower_trunk"]
    pelvis = (float(pl.mass), up * (L_pel - float(pl.com)), np.diag(np.asarray(pl.inertia)))
    thigh = scaled([_rod(seg["thigh"], down)], 2.0)[0]
    shank = scaled([_rod(seg["shank"], down)], 2.0)[0]
    # foot: heel at the floor, malleolus above, fifth metatarsal head on the floor ahead
    Lf = L["foot"]
    h_a = FOOT_MALLEOLUS_Z * float(stature)
    heel = np.array([0.0, 0.0, 0.0])
    mall = np.array([FOOT_MALLEOLUS_X * Lf, 0.0, h_a])
    mt5 = np.array([FOOT_MT5_X * Lf, 0.0, 0.0])
    pf = seg["foot"]
    m_foot = 2.0 * float(pf.mass)
    c_foot_x = float(pf.com)  # from the heel along the foot
    ms = foot_sole_mass_fraction * m_foot
    mi = m_foot - ms
    c_sole = 0.5 * (heel + mt5)
    # instep CoM on the malleolus-MT5 line, placed so the foot CoM x is de Leva's
    x_i = (m_foot * c_foot_x - ms * c_sole[0]) / mi
    u = (x_i - mall[0]) / (mt5[0] - mall[0])
    if not 0.0 <= u <= 1.0:
        raise ValueError(
            f"`foot_sole_mass_fraction` = {foot_sole_mass_fraction} puts the instep CoM off "
            "the malleolus-metatarsal line; use a smaller value"
        )
    c_inst = mall + u * (mt5 - mall)
    c_f = (mi * c_inst + ms * c_sole) / m_foot
    # de Leva's foot moments (sagittal, transverse, longitudinal); in the sagittal model only
    # the transverse (y) moment enters the dynamics. Split it so that both parts together
    # have de Leva's y moment about the foot CoM (parallel axes); give each part the
    # longitudinal moment (about x, along the foot) in proportion to its mass and a
    # vertical-axis moment equal to its y moment, which makes a valid inertia tensor.
    _, I_trans, I_long = 2.0 * np.asarray(pf.inertia, dtype=np.float64)
    d_i, d_s = c_inst - c_f, c_sole - c_f
    Iyy_rest = I_trans - mi * (d_i[0] ** 2 + d_i[2] ** 2) - ms * (d_s[0] ** 2 + d_s[2] ** 2)
    if not Iyy_rest > 0:
        raise ValueError(
            f"`foot_sole_mass_fraction` = {foot_sole_mass_fraction} leaves no inertia for the "
            "foot parts; use a value nearer 0.3"
        )

    def part(mp):
        share = mp / m_foot
        return np.diag([share * I_long, share * Iyy_rest, share * Iyy_rest])

    J_inst, J_sole = part(mi), part(ms)
    instep = (mi, c_inst - mall, J_inst)  # origin at the malleolus
    sole = (ms, c_sole - mt5, J_sole)  # origin at the MT5 head

    parts = {
        "pelvis": pelvis,
        "trunk_head": trunk,
        "upper_arm": upper_arm,
        "lower_arm": lower_arm,
        "thigh": thigh,
        "shank": shank,
        "instep": instep,
        "foot_sole": sole,
    }
    # de Leva's fractions sum to 1 +- 1e-4 (rounding; 0.9999 for females): rescale so that
    # the segments add up to the body mass exactly
    k_mass = float(body_mass) / sum(v[0] for v in parts.values())
    parts = {b: (k_mass * v[0], v[1], k_mass * v[2]) for b, v in parts.items()}
    body_pos = {
        "pelvis": np.zeros(3),
        "trunk_head": up * L_pel,
        "upper_arm": up * shoulder_height,
        "lower_arm": down * L["upper_arm"],
        "thigh": np.zeros(3),
        "shank": down * L["thigh"],
        "instep": down * L["shank"],
        "foot_sole": mt5 - mall,
    }
    yaxis = np.array([0.0, 1.0, 0.0])
    joints = [
        Slide("pelvis_tx", np.array([1.0, 0.0, 0.0]), np.zeros(3)),
        Slide("pelvis_tz", np.array([0.0, 0.0, 1.0]), np.zeros(3)),
        Hinge("pelvis_tilt", yaxis, np.zeros(3)),
    ]
    joint_body = [0, 0, 0]
    for i, b in enumerate(_BODIES[1:], start=1):
        joints.append(Hinge(_HINGE[b], yaxis, np.zeros(3)))
        joint_body.append(i)
    markers = {
        "wrist": ("lower_arm", down * L["forearm"]),
        "elbow": ("lower_arm", np.zeros(3)),
        "shoulder": ("upper_arm", np.zeros(3)),
        "lumbosacral": ("trunk_head", np.zeros(3)),
        "greater_trochanter": ("pelvis", np.zeros(3)),
        "lateral_condyle": ("shank", np.zeros(3)),
        "lateral_malleolus": ("instep", np.zeros(3)),
        "fifth_metatarsal_head": ("foot_sole", np.zeros(3)),
        "heel": ("foot_sole", heel - mt5),
        "vertex": ("trunk_head", up * vertex_height),
    }
    mnames = (*SEATED_LANDMARKS, "vertex")
    skel = Skeleton(
        body_names=_BODIES,
        parent=tuple(-1 if p == "" else _BODIES.index(p) for p in _PARENT),
        joints=tuple(joints),
        joint_body=tuple(joint_body),
        mass=np.array([parts[b][0] for b in _BODIES]),
        com=np.stack([parts[b][1] for b in _BODIES]),
        inertia=np.stack([0.5 * (parts[b][2] + parts[b][2].T) for b in _BODIES]),
        body_pos=np.stack([body_pos[b] for b in _BODIES]),
        body_quat=np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (len(_BODIES), 1)),
        marker_names=mnames,
        marker_body=tuple(_BODIES.index(markers[n][0]) for n in mnames),
        marker_pos=np.stack([markers[n][1] for n in mnames]),
        gravity=np.array([0.0, 0.0, -float(gravity)]),
    )
    # the foot CoM height follows from the chosen split; keep the check explicit
    assert np.isfinite(c_f).all()
    return skel.validate()


def planar_forward_kinematics(skel: Skeleton, q) -> tuple[jax.Array, jax.Array]:
    """Pitch and x-z origin of every body of a planar model, by plane trigonometry.

    Equal to :func:`jaxbio.kinematics.forward_kinematics` for models that pass the planar
    check (root slides along x and z, hinges about y at the body origins, identity
    ``body_quat``), but a much smaller computation graph, so it compiles in a fraction of
    the time; used for posture solves and trajectory generation.

    Args:
        skel: a planar model.
        q: configuration (nq,).

    Returns:
        ``(pitch (nbody,) [rad], origin (nbody, 2) [m])``, origin as (x, z).
    """
    _check_planar(skel)
    q = jnp.asarray(q)
    pos = skel.body_pos
    pitch, origin = [], []
    for i in range(skel.nbody):
        par = skel.parent[i]
        if par < 0:
            th = jnp.zeros((), q.dtype)
            x = pos[i, 0] + 0.0 * q[0]
            z = pos[i, 2] + 0.0 * q[0]
        else:
            th = pitch[par]
            c, s = jnp.cos(th), jnp.sin(th)
            x = origin[par][0] + c * pos[i, 0] + s * pos[i, 2]
            z = origin[par][1] - s * pos[i, 0] + c * pos[i, 2]
        for jdx in skel.body_joints[i]:
            j = skel.joints[jdx]
            k = skel.q_slices[jdx][0]
            ax = j.axis
            if j.kind == "slide":
                # slides act along their axis in the frame before the joint (rotated by th)
                d = q[k] - j.ref
                c, s = jnp.cos(th), jnp.sin(th)
                x = x + (c * ax[0] + s * ax[2]) * d
                z = z + (-s * ax[0] + c * ax[2]) * d
            else:
                th = th + ax[1] * (q[k] - j.ref)
        pitch.append(th)
        origin.append((x, z))
    return jnp.stack(pitch), jnp.stack([jnp.stack(o) for o in origin])


def planar_points(skel: Skeleton, q, body, offset) -> jax.Array:
    """World positions (npoint, 3) of points fixed on bodies of a planar model.

    Args:
        skel: a planar model.
        q: configuration (nq,).
        body: body index of each point (sequence of ints).
        offset: point positions in their body frames [m], (npoint, 3).

    Returns:
        World positions [m], (npoint, 3) (y copied from the offsets).
    """
    pitch, origin = planar_forward_kinematics(skel, q)
    idx = jnp.asarray(np.asarray(body, dtype=np.int32))
    th = pitch[idx]
    c, s = jnp.cos(th), jnp.sin(th)
    off = jnp.asarray(offset)
    x = origin[idx, 0] + c * off[:, 0] + s * off[:, 2]
    z = origin[idx, 1] - s * off[:, 0] + c * off[:, 2]
    return jnp.stack([x, off[:, 1] + 0.0 * x, z], axis=-1)


def planar_marker_positions(skel: Skeleton, q) -> jax.Array:
    """:func:`jaxbio.kinematics.marker_positions` for a planar model, by plane trigonometry."""
    return planar_points(skel, q, skel.marker_body, skel.marker_pos)


def planar_center_of_mass(skel: Skeleton, q) -> tuple[jax.Array, jax.Array]:
    """:func:`jaxbio.kinematics.center_of_mass` for a planar model: (segment_com, com)."""
    seg = planar_points(skel, q, range(skel.nbody), skel.com)
    m = skel.mass
    return seg, (seg * m[:, None]).sum(0) / m.sum()


def _check_planar(skel: Skeleton):
    if skel.joints[0].kind != "slide" or skel.joints[1].kind != "slide":
        raise ValueError("a planar model must start with two root slides (x, z)")
    for j in skel.joints:
        if j.kind not in ("slide", "hinge"):
            raise ValueError(f"joint '{j.name}' of kind {j.kind!r} is not planar")
        if isinstance(j.axis, jax.core.Tracer):
            continue  # values are checked when the model is concrete (outside jit)
        ax = np.asarray(j.axis, dtype=np.float64)
        if j.kind == "hinge" and not np.allclose(np.abs(ax), [0.0, 1.0, 0.0]):
            raise ValueError(f"joint '{j.name}' is not a hinge about y (axis {ax.tolist()})")
        if j.kind == "hinge" and not np.allclose(np.asarray(j.anchor), 0.0):
            raise ValueError(f"joint '{j.name}' must be anchored at its body origin")
    if isinstance(skel.body_quat, jax.core.Tracer):
        return
    if not np.allclose(np.asarray(skel.body_quat), [1.0, 0.0, 0.0, 0.0]):
        raise ValueError("planar coordinates need identity body_quat on every body")


def planar_coordinates_from_markers(
    skel: Skeleton,
    markers,
    marker_names,
    segment_landmarks: Mapping[str, tuple[str, str]] = SEATED_SEGMENT_LANDMARKS,
) -> np.ndarray:
    """Generalised coordinates of a planar model from its landmarks, frame by frame.

    Each body's pitch is the angle, in the x-z plane, of the vector from the landmark at its
    origin to its direction landmark (``segment_landmarks``), relative to that vector's
    direction at ``q = 0``; hinges are the pitch of the body minus its parent's; the root
    slides put the root body's origin landmark where it was measured. Exact for markers
    that move with the model (noise-free synthetic data); with measured markers it is the
    paper's segment-angle reconstruction (the y coordinates are ignored).

    Args:
        skel: a planar model (root slides along x and z and a root hinge about y, then
            hinges about y at the body origins; identity ``body_quat``).
        markers: marker positions [m], (nframe, nmarker, 3) or (nmarker, 3); NaN not allowed.
        marker_names: labels of the ``markers`` columns.
        segment_landmarks: body -> (origin landmark, direction landmark).

    Returns:
        ``q`` (nframe, nq) (or (nq,) for one frame), float64 numpy, angles unwrapped in time.

    Raises:
        ValueError: for a non-planar model, a missing body or landmark, or NaN markers.
    """
    _check_planar(skel)
    X = np.asarray(markers, dtype=np.float64)
    single = X.ndim == 2
    if single:
        X = X[None]
    if X.ndim != 3 or X.shape[2] != 3 or X.shape[1] != len(marker_names):
        raise ValueError(
            f"`markers` must have shape (nframe, {len(marker_names)}, 3) matching "
            f"`marker_names`, got {np.shape(markers)}"
        )
    names = list(marker_names)
    missing = sorted({n for pair in segment_landmarks.values() for n in pair} - set(names))
    if missing:
        raise ValueError(f"`markers` lack landmark(s) {missing}; have {names}")
    absent = [b for b in skel.body_names if b not in segment_landmarks]
    if absent:
        raise ValueError(f"`segment_landmarks` has no landmarks for body(ies) {absent}")
    used = sorted({names.index(n) for pair in segment_landmarks.values() for n in pair})
    if not np.isfinite(X[:, used]).all():
        raise ValueError("`markers` contain NaN/inf at the landmarks; fill the gaps first")
    q0 = np.asarray(skel.neutral_q(jnp.float64))
    ref = np.asarray(planar_marker_positions(skel, jnp.asarray(q0)))
    mn = list(skel.marker_names)
    pitch = {}
    for b in skel.body_names:
        a, d = segment_landmarks[b]
        v_ref = ref[mn.index(d)] - ref[mn.index(a)]
        v = X[:, names.index(d)] - X[:, names.index(a)]
        phi_ref = math.atan2(v_ref[2], v_ref[0])
        phi = np.unwrap(np.arctan2(v[:, 2], v[:, 0]))
        # a rotation by theta about +y turns the x-z angle phi into phi - theta
        pitch[b] = phi_ref - phi
    q = np.zeros((X.shape[0], skel.nq))
    root = skel.body_names[0]
    a0 = segment_landmarks[root][0]
    q[:, 0] = X[:, names.index(a0), 0] - ref[mn.index(a0), 0]
    q[:, 1] = X[:, names.index(a0), 2] - ref[mn.index(a0), 2]
    for jdx, (j, b) in enumerate(zip(skel.joints, skel.joint_body, strict=True)):
        if j.kind != "hinge":
            continue
        par = skel.parent[b]
        rel = pitch[skel.body_names[b]] - (pitch[skel.body_names[par]] if par >= 0 else 0.0)
        sign = float(np.sign(np.asarray(j.axis)[1]))
        q[:, skel.q_slices[jdx][0]] = sign * rel + float(j.ref)
    # keep hinge angles near 0 (not 2 pi away) at the first frame
    for jdx, j in enumerate(skel.joints):
        if j.kind == "hinge":
            k = skel.q_slices[jdx][0]
            q[:, k] -= 2 * math.pi * np.round(q[0, k] / (2 * math.pi))
    return q[0] if single else q


def seated_default_setup(skel: Skeleton, *, bar_height_ratio: float = 0.9) -> dict:
    """A plausible seat and bar for the seated model: heights [m] and thigh clearance.

    The seat height puts the thigh level with the knee when the shank is vertical and the
    foot flat (popliteal height = knee height - clearance); the bar is at ``bar_height_ratio``
    times the shoulder height of the upright seated subject. The clearance (height of the
    greater trochanter above the seat surface, half the thigh's thickness) is 0.2 thigh
    lengths.

    Returns:
        ``{"seat_height": ..., "bar_height": ..., "seat_clearance": ...}`` [m].
    """
    p = {n: np.asarray(skel.body_pos[skel.body_index(n)]) for n in skel.body_names}
    L_thigh = -p["shank"][2]
    L_shank = -p["instep"][2]
    h_ankle = -p["foot_sole"][2]
    clearance = 0.2 * L_thigh
    knee = L_shank + h_ankle
    seat = knee - clearance
    shoulder = seat + clearance + p["trunk_head"][2] + p["upper_arm"][2]
    return {
        "seat_height": float(seat),
        "bar_height": float(bar_height_ratio * shoulder),
        "seat_clearance": float(clearance),
    }


def _posture_residual(skel: Skeleton, q, targets, with_x: bool, hard_w: float):
    """Residuals of :func:`seated_posture` (hard targets first, then soft)."""
    mi = {n: skel.marker_index(n) for n in SEATED_LANDMARKS}
    bi = {n: skel.body_index(n) for n in skel.body_names}
    ji = {n: skel.q_slices[skel.joint_index(n)][0] for n in skel.joint_names}
    x = planar_marker_positions(skel, q)
    pitch, _ = planar_forward_kinematics(skel, q)
    troch_z, hip_x, bar_z, bar_x = targets[0], targets[1], targets[2], targets[3]
    r = [
        x[mi["greater_trochanter"], 2] - troch_z,
        x[mi["greater_trochanter"], 0] - hip_x,
        x[mi["heel"], 2],
        x[mi["fifth_metatarsal_head"], 2],
        x[mi["wrist"], 2] - bar_z,
    ]
    if with_x:
        r.append(x[mi["wrist"], 0] - bar_x)
    r = [hard_w * v for v in r]
    soft = [
        pitch[bi["trunk_head"]] - targets[4],
        pitch[bi["pelvis"]] - targets[5],
        # the shank hangs down: a positive pitch moves its lower end back (knee ahead)
        pitch[bi["shank"]] - targets[6],
        -q[ji["elbow"]] - targets[7],
        -pitch[bi["upper_arm"]] - targets[8],
        10.0 * q[ji["mtp"]],
    ]
    return jnp.stack(r + soft)


@eqx.filter_jit
def _posture_residual_jacobian(skel, q, targets, with_x, hard_w):
    r = _posture_residual(skel, q, targets, with_x, hard_w)
    J = jax.jacfwd(lambda v: _posture_residual(skel, v, targets, with_x, hard_w))(q)
    return r, J


def seated_posture(
    skel: Skeleton,
    seat_height: float,
    bar_height: float,
    *,
    bar_distance: float | None = None,
    seat_clearance: float | None = None,
    hip_x: float = 0.0,
    trunk_lean: float = math.radians(5.0),
    pelvis_tilt: float = math.radians(-15.0),
    shank_tilt: float = math.radians(5.0),
    elbow_flexion: float = math.radians(40.0),
    shoulder_flexion: float = math.radians(70.0),
    return_info: bool = False,
):
    """A plausible seated pushing pose of :func:`seated_sagittal_model` by least squares.

    Hard targets (weight 1000 per metre): the greater trochanter ``seat_clearance`` above the
    seat surface (thigh on the seat) and at ``x = hip_x``; heel and fifth metatarsal head on
    the floor (z = 0); the wrist at the bar height and, when ``bar_distance`` is given, at
    ``x = hip_x + bar_distance``. Soft targets (weight 1 per radian): the trunk pitched
    forward by ``trunk_lean`` from vertical, the pelvis pitched by ``pelvis_tilt`` (negative:
    posterior, as when seated), the shank by ``shank_tilt`` (knee ahead of the ankle), the
    elbow flexion, the shoulder flexion (arm raised forward from hanging) and a straight
    foot (``mtp`` = 0, weight 10). Solved by ``scipy.optimize.least_squares`` with the
    Jacobian from ``jax.jacfwd`` of :func:`planar_marker_positions`.

    Args:
        skel: the model from :func:`seated_sagittal_model`.
        seat_height: seat surface height above the floor [m].
        bar_height: bar (wrist) height above the floor [m].
        bar_distance: horizontal distance from the hip to the bar [m]; None lets the soft
            targets decide.
        seat_clearance: trochanter height above the seat [m]; None: 0.2 thigh lengths.
        hip_x: lab x of the hip [m].
        trunk_lean: trunk pitch, forward [rad] (soft target).
        pelvis_tilt: pelvis pitch [rad] (soft target; negative is posterior).
        shank_tilt: shank pitch [rad] (soft target; positive puts the knee ahead).
        elbow_flexion: elbow flexion [rad] (soft target).
        shoulder_flexion: upper arm raised forward from hanging [rad] (soft target).
        return_info: also return a dict with the residuals.

    Returns:
        ``q`` (nq,) as a numpy float64 array, or ``(q, info)`` with ``return_info``.

    Raises:
        ValueError: if the model lacks the seated landmarks, or no pose meets the hard
            targets within 0.1 mm (e.g. a bar out of reach).
    """
    missing = [n for n in SEATED_LANDMARKS if n not in skel.marker_names]
    if missing:
        raise ValueError(f"`skel` is not the seated model: missing landmark(s) {missing}")
    if seat_clearance is None:
        seat_clearance = float(0.2 * -np.asarray(skel.body_pos[skel.body_index("shank")])[2])
    ji = {n: skel.q_slices[skel.joint_index(n)][0] for n in skel.joint_names}
    hard_w = 1000.0
    with_x = bar_distance is not None
    targets = jnp.asarray(
        [
            seat_height + seat_clearance,
            hip_x,
            bar_height,
            hip_x + (bar_distance if with_x else 0.0),
            trunk_lean,
            pelvis_tilt,
            shank_tilt,
            elbow_flexion,
            shoulder_flexion,
        ],
        dtype=skel.dtype,
    )
    cache = {}

    def evaluate(v):
        key = v.tobytes()
        if key not in cache:
            cache.clear()
            r, J = _posture_residual_jacobian(
                skel, jnp.asarray(v, skel.dtype), targets, with_x, hard_w
            )
            cache[key] = (np.asarray(r, np.float64), np.asarray(J, np.float64))
        return cache[key]

    q_init = np.zeros(skel.nq)
    # start from a sitting guess: hip and knee flexed 90 degrees, arm forward
    q_init[ji["pelvis_tz"]] = seat_height + seat_clearance
    q_init[ji["hip"]] = -math.pi / 2
    q_init[ji["knee"]] = math.pi / 2
    q_init[ji["shoulder"]] = -shoulder_flexion
    q_init[ji["elbow"]] = -elbow_flexion
    import scipy.optimize

    sol = scipy.optimize.least_squares(
        lambda v: evaluate(v)[0],
        q_init,
        jac=lambda v: evaluate(v)[1],
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
        max_nfev=1000,
    )
    q = np.asarray(sol.x)
    r = evaluate(q)[0]
    nhard = 6 if with_x else 5
    hard = r[:nhard] / hard_w
    if not np.all(np.abs(hard) < 1e-4):
        raise ValueError(
            "no seated pose meets the seat, floor and bar targets within 0.1 mm (residuals "
            f"{np.round(hard, 5).tolist()} m); check `seat_height` = {seat_height}, "
            f"`bar_height` = {bar_height} and `bar_distance` = {bar_distance}"
        )
    if return_info:
        info = {
            "hard_residuals_m": hard.tolist(),
            "soft_residuals_rad": r[nhard:].tolist(),
            "seat_clearance": float(seat_clearance),
        }
        return q, info
    return q


# Widths of the 3D whole-body model (fractions of stature): the shoulder joint centres 0.2
# statures apart (0.35 m at 1.75 m; Drillis & Contini's shoulder width, 0.259 statures, is
# biacromial and so lateral to the joint centres), the hip joint centres 0.1 statures apart.
SHOULDER_JOINT_WIDTH = 0.2
HIP_JOINT_WIDTH = 0.1

WHOLE_BODY_SEGMENTS = {
    "pelvis": "lower_trunk",
    "abdomen": "middle_trunk",
    "thorax": "upper_trunk",
    "head": "head_neck",
    "upperarm": "upper_arm",
    "forearm": "forearm",
    "hand": "hand",
    "thigh": "thigh",
    "shank": "shank",
    "foot": "foot",
}
"""Body of :func:`whole_body_model` (``r_``/``l_`` prefixed when bilateral) -> de Leva segment."""


def whole_body_model(
    body_mass: float,
    stature: float,
    sex: str = "male",
    *,
    lengths: Mapping[str, float] | None = None,
    gravity: float = 9.81,
) -> Skeleton:
    """A 3D whole-body model of 16 segments and 41 degrees of freedom (de Leva 1996).

    Bodies, in tree order: ``pelvis`` (root, free joint), ``abdomen``, ``thorax``, ``head``,
    ``r_/l_upperarm``, ``r_/l_forearm``, ``r_/l_hand``, ``r_/l_thigh``, ``r_/l_shank``,
    ``r_/l_foot``; masses, CoMs and principal moments of inertia from de Leva's segments
    (:data:`WHOLE_BODY_SEGMENTS`; the trunk in three parts), scaled by ``body_mass`` and
    ``stature`` (or the measured ``lengths``). Masses sum to ``body_mass`` exactly.

    Frames: z up, x forward, y to the left; at the neutral pose the model stands upright, arms
    hanging, feet flat on the floor (z = 0) with the ankle 0.039 statures above it. Each body's
    origin is its proximal joint centre: the pelvis's is the mid-point of the hip joint centres
    (MIDH), the abdomen's the omphalion level, the thorax's the xiphion level, the head's and
    the shoulders' the suprasternale level. Joint names and axes (hinges; 3-DOF joints as
    three hinges, flexion about y, then about x, then about z): ``lumbar_*``, ``thoracic_*``,
    ``neck_*`` (``flex``, ``bend``, ``rot``); ``*_shoulder_flex/abd/rot``, ``*_elbow_flex``
    (y), ``*_pronation`` (z), ``*_wrist_flex`` (x), ``*_wrist_dev`` (y); ``*_hip_flex/add/rot``,
    ``*_knee_flex`` (y), ``*_ankle_flex`` (y), ``*_subtalar`` (x). That is the layout of the
    ``human44`` benchmark model less its toes, so the synthetic trials of
    :mod:`jaxbio.identification.synthetic` run on it.

    Markers: every joint centre (``*_SJC``, ``*_EJC``, ``*_WJC``, ``*_HJC``, ``*_KJC``,
    ``*_AJC``), ``VERT``, ``*_MET3``, ``*_HEEL`` and ``*_TTIP``.

    Args:
        body_mass: body mass [kg].
        stature: body height [m].
        sex: "male" or "female" (de Leva's table).
        lengths: measured de Leva segment lengths [m] by table name (values of
            :data:`WHOLE_BODY_SEGMENTS`) replacing the stature-scaled means.
        gravity: magnitude of gravitational acceleration [m/s^2] (along -z).

    Returns:
        The validated :class:`~jaxbio.skeleton.Skeleton` (float64).

    Raises:
        ValueError: a non-positive ``body_mass`` or ``stature``, an unknown ``sex`` or
            length name.
    """
    if not (isinstance(body_mass, int | float) and body_mass > 0):
        raise ValueError(f"`body_mass` must be a positive number [kg], got {body_mass!r}")
    if not (isinstance(stature, int | float) and stature > 0):
        raise ValueError(f"`stature` must be a positive number [m], got {stature!r}")
    names = tuple(WHOLE_BODY_SEGMENTS.values())
    seg, L = _segments(body_mass, stature, sex, lengths, names)
    H = float(stature)
    up = np.array([0.0, 0.0, 1.0])

    def vertical(name, proximal_on_top):
        """(mass, com, inertia) of a vertical segment.

        Its origin is at its lower end (``proximal_on_top``) or at its upper end (hanging).
        """
        p = seg[name]
        c = up * (L[name] - float(p.com)) if proximal_on_top else -up * float(p.com)
        return float(p.mass), c, np.diag(np.asarray(p.inertia, np.float64))

    # foot: origin at the ankle, heel-to-toe line on the floor along +x
    h_a = FOOT_MALLEOLUS_Z * H
    Lf = L["foot"]
    heel = np.array([-FOOT_MALLEOLUS_X * Lf, 0.0, -h_a])
    toe = heel + np.array([Lf, 0.0, 0.0])
    pf = seg["foot"]
    I_sag, I_trans, I_long = np.asarray(pf.inertia, np.float64)
    foot = (
        float(pf.mass),
        heel + np.array([float(pf.com), 0.0, 0.0]),
        np.diag([I_long, I_trans, I_sag]),
    )

    parts = {
        "pelvis": vertical("lower_trunk", True),
        "abdomen": vertical("middle_trunk", True),
        "thorax": vertical("upper_trunk", True),
        "head": vertical("head_neck", True),
    }
    for sd in ("r", "l"):
        parts[f"{sd}_upperarm"] = vertical("upper_arm", False)
        parts[f"{sd}_forearm"] = vertical("forearm", False)
        parts[f"{sd}_hand"] = vertical("hand", False)
        parts[f"{sd}_thigh"] = vertical("thigh", False)
        parts[f"{sd}_shank"] = vertical("shank", False)
        parts[f"{sd}_foot"] = foot
    k_mass = float(body_mass) / sum(v[0] for v in parts.values())
    parts = {b: (k_mass * m, c, k_mass * J) for b, (m, c, J) in parts.items()}

    ws, wh = 0.5 * SHOULDER_JOINT_WIDTH * H, 0.5 * HIP_JOINT_WIDTH * H
    hip_height = h_a + L["shank"] + L["thigh"]
    tree = [  # body, parent, position in the parent
        ("pelvis", "", up * hip_height),
        ("abdomen", "pelvis", up * L["lower_trunk"]),
        ("thorax", "abdomen", up * L["middle_trunk"]),
        ("head", "thorax", up * L["upper_trunk"]),
    ]
    ex, ey, ez = np.eye(3)

    def three(base, names):
        return [(f"{base}_{n}", a) for n, a in zip(names, (ey, ex, ez), strict=True)]

    hinges = {
        "abdomen": three("lumbar", ("flex", "bend", "rot")),
        "thorax": three("thoracic", ("flex", "bend", "rot")),
        "head": three("neck", ("flex", "bend", "rot")),
    }
    for sd, sign in (("r", -1.0), ("l", 1.0)):
        tree += [
            (f"{sd}_upperarm", "thorax", np.array([0.0, sign * ws, L["upper_trunk"]])),
            (f"{sd}_forearm", f"{sd}_upperarm", -up * L["upper_arm"]),
            (f"{sd}_hand", f"{sd}_forearm", -up * L["forearm"]),
        ]
        hinges[f"{sd}_upperarm"] = three(f"{sd}_shoulder", ("flex", "abd", "rot"))
        hinges[f"{sd}_forearm"] = [(f"{sd}_elbow_flex", ey), (f"{sd}_pronation", ez)]
        hinges[f"{sd}_hand"] = [(f"{sd}_wrist_flex", ex), (f"{sd}_wrist_dev", ey)]
    for sd, sign in (("r", -1.0), ("l", 1.0)):
        tree += [
            (f"{sd}_thigh", "pelvis", np.array([0.0, sign * wh, 0.0])),
            (f"{sd}_shank", f"{sd}_thigh", -up * L["thigh"]),
            (f"{sd}_foot", f"{sd}_shank", -up * L["shank"]),
        ]
        hinges[f"{sd}_thigh"] = three(f"{sd}_hip", ("flex", "add", "rot"))
        hinges[f"{sd}_shank"] = [(f"{sd}_knee_flex", ey)]
        hinges[f"{sd}_foot"] = [(f"{sd}_ankle_flex", ey), (f"{sd}_subtalar", ex)]
    bodies = tuple(b for b, _, _ in tree)
    joints, joint_body = [Free("root")], [0]
    for i, b in enumerate(bodies):
        for name, axis in hinges.get(b, ()):
            joints.append(Hinge(name, axis, np.zeros(3)))
            joint_body.append(i)
    markers = [("VERT", "head", up * L["head_neck"])]
    for sd in ("r", "l"):
        markers += [
            (f"{sd}_SJC", f"{sd}_upperarm", np.zeros(3)),
            (f"{sd}_EJC", f"{sd}_forearm", np.zeros(3)),
            (f"{sd}_WJC", f"{sd}_hand", np.zeros(3)),
            (f"{sd}_MET3", f"{sd}_hand", -up * L["hand"]),
            (f"{sd}_HJC", f"{sd}_thigh", np.zeros(3)),
            (f"{sd}_KJC", f"{sd}_shank", np.zeros(3)),
            (f"{sd}_AJC", f"{sd}_foot", np.zeros(3)),
            (f"{sd}_HEEL", f"{sd}_foot", heel),
            (f"{sd}_TTIP", f"{sd}_foot", toe),
        ]
    markers.sort(key=lambda mk: bodies.index(mk[1]))  # body order, as MuJoCo keeps sites
    skel = Skeleton(
        body_names=bodies,
        parent=tuple(-1 if p == "" else bodies.index(p) for _, p, _ in tree),
        joints=tuple(joints),
        joint_body=tuple(joint_body),
        mass=np.array([parts[b][0] for b in bodies]),
        com=np.stack([parts[b][1] for b in bodies]),
        inertia=np.stack([parts[b][2] for b in bodies]),
        body_pos=np.stack([pos for _, _, pos in tree]),
        body_quat=np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (len(bodies), 1)),
        marker_names=tuple(n for n, _, _ in markers),
        marker_body=tuple(bodies.index(b) for _, b, _ in markers),
        marker_pos=np.stack([p for _, _, p in markers]),
        gravity=np.array([0.0, 0.0, -float(gravity)]),
    )
    return skel.validate()


def foot_contact_spheres(
    skel: Skeleton, *, radius: float = 0.02, forefoot_width: float = 0.08
) -> dict[str, np.ndarray]:
    """Contact sphere centres for the feet of :func:`whole_body_model`, for ``to_mjcf``.

    Three spheres per foot, touching the sole's plane at the neutral standing pose: one under
    the heel (the ``HEEL`` marker) and two under the forefoot, ``forefoot_width`` apart
    across the foot, 3 cm behind the toe tip (``TTIP``), about where the first and fifth
    metatarsal heads bear weight.

    Args:
        skel: a skeleton with ``r_foot``/``l_foot`` bodies and their ``*_HEEL``/``*_TTIP``
            markers (the whole-body template).
        radius: sphere radius [m]; the centres sit ``radius`` above the sole.
        forefoot_width: distance between the two forefoot spheres [m].

    Returns:
        ``{"r_foot": (3, 3), "l_foot": (3, 3)}`` centres in the foot frames [m].
    """
    from .kinematics import forward_kinematics

    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"`radius` must be a positive length [m], got {radius}")
    if not (np.isfinite(forefoot_width) and forefoot_width >= 0):
        raise ValueError(
            f"`forefoot_width` must be a non-negative length [m], got {forefoot_width}"
        )
    g = np.asarray(skel.gravity, dtype=np.float64)
    if not np.linalg.norm(g) > 0:
        raise ValueError(f"the skeleton's gravity {g} does not define 'up' for the soles")
    up = -g / np.linalg.norm(g)
    kin = forward_kinematics(skel, skel.neutral_q())
    out = {}
    for side in ("r", "l"):
        body = f"{side}_foot"
        need = [body, f"{side}_HEEL", f"{side}_TTIP"]
        missing = [n for n in need if n not in skel.body_names + tuple(skel.marker_names)]
        if missing:
            raise ValueError(
                f"`skel` lacks {', '.join(missing)}: foot_contact_spheres needs the feet and "
                "heel/toe markers of whole_body_model"
            )
        i = skel.body_names.index(body)
        R = np.asarray(kin.rotation[i], dtype=np.float64)
        mk = {n: np.asarray(skel.marker_pos[skel.marker_names.index(n)]) for n in need[1:]}
        heel, toe = mk[f"{side}_HEEL"], mk[f"{side}_TTIP"]
        up_b = R.T @ up
        fwd = toe - heel
        fwd = fwd - (fwd @ up_b) * up_b
        fwd = fwd / np.linalg.norm(fwd)
        across = np.cross(up_b, fwd)
        ball = toe - 0.03 * fwd
        pts = np.stack(
            [heel, ball + 0.5 * forefoot_width * across, ball - 0.5 * forefoot_width * across]
        )
        out[body] = pts + radius * up_b
    return out
