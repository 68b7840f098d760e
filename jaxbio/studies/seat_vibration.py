"""Seated occupant under low-frequency lateral whole-body vibration (the vibration paper).

A seated person is rocked sideways by the seat, which turns about a horizontal, forward axis
2 m below the head (the paper: 1 Hz, 0.1 rad). The pelvis and legs follow the seat; the
upper body bends laterally against the motion so that the head stays upright. The
vibrations are slow enough for the muscles to respond to each oscillation, so the analysis
is inverse dynamics followed by muscle recruitment at every frame: the muscle forces and
the support reactions (seat, footrest, armrests; compression only, with Coulomb friction)
that balance the body at the least polynomial criterion ``sum (f/N)^3``. Results: the head
acceleration, the compression of the lumbar joint (muscle forces included) and the envelope
of muscle activity ``max_i f_i/N_i`` over the cycle, with and without the armrests.

The model (:func:`build_model`) is jaxbio's 16-segment whole-body template, not the paper's
700-muscle AnyBody model: the trunk has 14 line muscles (:data:`TRUNK_MUSCLES`; erector
spinae, rectus abdominis, obliques, quadratus lumborum and psoas on each side, straight
lines through via points) and every other coordinate a pair of joint torque actuators (the
"joint muscles" of AnyBody models). Its lumbar joint sits at the omphalion level on the
trunk axis: a proxy for the paper's L4/L5 disc, which lies a few centimetres lower and more
posterior. Strengths are configurable assumptions of the order of published cross-sections
times a specific tension, not values fitted to anything.

Pieces:

- :func:`build_model`, :func:`seated_pose`, :func:`support_points`: the occupant and its
  supports.
- :func:`sine_rocking`, :func:`recorded_rocking`: the seat angle (the paper's sinusoid, or a
  recorded time history as the paper suggests) and its derivatives.
- :func:`rocking_motion`: poses, velocities and accelerations of seat and occupant.
- :func:`analyse`: inverse dynamics, recruitment, joint and support forces for one set-up.
- :data:`SCHEMA`, :func:`run`: the ``jaxbio run`` entry.

Frames: x forward, y left, z up (the seat at rest); the seat angle is a rotation about +x
(positive tilts the seat's left side up).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time as _time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import templates
from ..config import ConfigError, Option, StudyConfig, Table
from ..dynamics import inverse_dynamics
from ..kinematics import forward_kinematics
from ..muscles import (
    LineMuscles,
    _pyramid,
    joint_actuators,
    point_wrenches,
    recruit,
    recruit_minmax,
    subtree_wrenches,
)
from ._common import json_default, study_table, subject_table

__all__ = [
    "PAPER",
    "SCHEMA",
    "TRUNK_MUSCLES",
    "VibrationResults",
    "analyse",
    "build_model",
    "results_table",
    "recorded_rocking",
    "rocking_motion",
    "run",
    "seated_pose",
    "sine_rocking",
    "support_points",
    "trunk_muscles",
]

PAPER = {
    "frequency_hz": 1.0,
    "amplitude_rad": 0.1,
    "pivot_below_head_m": 2.0,
    "power": 3,
    "head_acceleration_g": "slightly below 0.6",
    "lumbar_compression": "about doubled at the lateral extremes relative to upright",
    "max_activity": "exceeds 80 % of strength",
    "without_armrests": "cannot be balanced (the equilibrium equations have no solution)",
}
"""The set-up and findings of the paper (its Figures 2-4 and discussion), for comparison."""

G = 9.81

# Trunk line muscles, one per side (s = +1 left, -1 right). Points are in body frames (x
# forward, y left, z up at the standing pose; the pelvis origin at the mid-hip point, the
# abdomen's at the lumbar joint, the thorax's at the thoracic joint), given as
# (body, x [m], s * y [m], z) where a z of ("L", k) means k times that segment's length.
# Strengths [N] per side: assumptions of the order of cross-section x specific tension.
TRUNK_MUSCLES = {
    "erector_spinae_lumbar": (
        1200.0,
        [("pelvis", -0.07, 0.035, ("L", 0.5)), ("abdomen", -0.07, 0.03, ("L", 0.7))],
    ),
    "erector_spinae_thoracic": (
        1200.0,
        [
            ("pelvis", -0.07, 0.03, ("L", 0.4)),
            ("abdomen", -0.075, 0.035, ("L", 0.5)),
            ("thorax", -0.08, 0.04, ("L", 0.4)),
        ],
    ),
    "rectus_abdominis": (
        600.0,
        [
            ("pelvis", 0.09, 0.03, 0.0),
            ("abdomen", 0.11, 0.04, ("L", 0.5)),
            ("thorax", 0.10, 0.05, 0.03),
        ],
    ),
    "external_oblique": (
        900.0,
        [("thorax", 0.03, 0.14, 0.03), ("pelvis", 0.05, 0.12, ("L", 0.6))],
    ),
    "internal_oblique": (
        800.0,
        [("pelvis", 0.0, 0.13, ("L", 0.7)), ("thorax", 0.08, 0.08, 0.0)],
    ),
    "quadratus_lumborum": (
        500.0,
        [("pelvis", -0.04, 0.08, ("L", 0.7)), ("abdomen", -0.04, 0.05, ("L", 0.95))],
    ),
    "psoas": (
        1200.0,
        [
            ("abdomen", -0.02, 0.03, ("L", 0.3)),
            ("pelvis", 0.04, 0.07, 0.0),
            ("thigh", -0.01, -0.02, -0.06),
        ],
    ),
}

# Strengths [N m] of the joint torque actuators, by coordinate-name pattern (first match; a
# pattern starting with "_" matches anywhere in the name, the others at its start).
JOINT_STRENGTHS = (
    ("neck_", 60.0),
    ("lumbar_rot", 40.0),
    ("thoracic_rot", 40.0),
    ("lumbar_", 20.0),
    ("thoracic_", 20.0),
    ("_shoulder_", 80.0),
    ("_elbow_", 60.0),
    ("_pronation", 10.0),
    ("_wrist_", 15.0),
    ("_hip_", 150.0),
    ("_knee_", 150.0),
    ("_ankle_", 100.0),
    ("_subtalar", 40.0),
)


def _opt(kind, default, doc, **kw):
    return Option(kind, default, doc, **kw)


def _shares(v):
    return None if all(x >= 0 for x in v) and sum(v) <= 1.0 + 1e-9 else "3 shares >= 0, sum <= 1"


SCHEMA = Table(
    {
        "study": study_table("seat_vibration", "lateral whole-body vibration"),
        "subject": subject_table(),
        "posture": Table(
            {
                "hip_flexion_deg": _opt(float, 90.0, "hip flexion [deg]"),
                "knee_flexion_deg": _opt(float, 90.0, "knee flexion [deg]"),
                "shoulder_abduction_deg": _opt(float, 10.0, "shoulder abduction [deg]"),
                "shoulder_flexion_deg": _opt(float, 0.0, "shoulder flexion [deg]"),
                "elbow_flexion_deg": _opt(float, 90.0, "elbow flexion [deg]"),
                "compensation": _opt(
                    list,
                    [0.4, 0.4, 0.2],
                    "shares of the seat angle countered by lumbar, thoracic and neck lateral "
                    "bending (sum 1: the head stays upright)",
                    item=float,
                    length=3,
                    check=_shares,
                ),
            },
            doc="the seated posture and how the upper body compensates the rocking",
        ),
        "seat": Table(
            {
                "pivot_below_head_m": _opt(
                    float, 2.0, "depth of the rocking axis below the head's top [m]", positive=True
                ),
                "ischial_depth_m": _opt(
                    float, 0.09, "ischial tuberosities below the hip joint centres [m]"
                ),
                "ischial_back_m": _opt(float, 0.03, "ischial tuberosities behind the hips [m]"),
                "ischial_half_width_m": _opt(
                    float, 0.06, "half the distance between the tuberosities [m]", positive=True
                ),
                "thigh_contact": _opt(bool, True, "the thighs rest on the seat pan"),
                "thigh_radius_m": _opt(
                    float, 0.07, "thigh axis to seat surface [m]", positive=True
                ),
                "footrest": _opt(bool, True, "the feet rest on the footrest (heel and ball)"),
                "armrests": _opt(bool, True, "the elbows rest on armrests (vertical reaction)"),
                "backrest": _opt(bool, True, "the back rests on an upright backrest"),
                "backrest_depth_m": _opt(
                    float, 0.11, "back surface behind the trunk axis [m]", positive=True
                ),
                "friction": _opt(
                    float, 0.8, "Coulomb friction, seat, backrest and footrest", minimum=0.0
                ),
                "compare_without_armrests": _opt(
                    bool, True, "also analyse the set-up without the armrests"
                ),
            },
            doc="the seat, its supports and the rocking axis",
        ),
        "vibration": Table(
            {
                "source": _opt(
                    str,
                    "sine",
                    "the seat motion: a sinusoid or a recorded file",
                    choices=("sine", "file"),
                ),
                "path": _opt(
                    str, None, "CSV of the recorded seat angle (time_s and the angle column)"
                ),
                "angle_column": _opt(
                    str, "roll_rad", "angle column of the file (radians; *_deg: degrees)"
                ),
                "cutoff_hz": _opt(
                    float,
                    6.0,
                    "low-pass of the recorded angle before differentiating [Hz]",
                    positive=True,
                ),
                "amplitude_rad": _opt(float, 0.1, "seat angle amplitude [rad]", minimum=0.0),
                "frequency_hz": _opt(float, 1.0, "seat oscillation frequency [Hz]", positive=True),
                "cycles": _opt(float, 1.0, "cycles analysed", positive=True),
                "rate_hz": _opt(float, 100.0, "frames per second", positive=True),
            },
            doc="the rocking of the seat (a sinusoid, or a recorded time history)",
        ),
        "recruitment": Table(
            {
                "criterion": _opt(
                    str,
                    "polynomial",
                    "recruitment criterion: sum (f/N)^p, or min/max (the limit p -> infinity)",
                    choices=("polynomial", "minmax"),
                ),
                "power": _opt(float, 3.0, "degree p of the criterion sum (f/N)^p", minimum=2.0),
                "muscle_strength_scale": _opt(
                    float, 1.0, "factor on the trunk muscle strengths", positive=True
                ),
                "joint_strength_scale": _opt(
                    float, 1.0, "factor on the joint actuator strengths", positive=True
                ),
                "contact_strength_N": _opt(
                    float, 1e4, "strength of a support actuator [N] (nearly free)", positive=True
                ),
                "reserve": _opt(
                    float,
                    1.0,
                    "reserve strength [N, N m]: small, so that reserves show imbalance",
                    positive=True,
                ),
                "iterations": _opt(int, 60, "interior-point iterations", minimum=5),
                "balance_tolerance": _opt(
                    float,
                    0.01,
                    "unbalanced root force above this share of body weight: not balanced",
                    positive=True,
                ),
                "balance_moment_tolerance_Nm": _opt(
                    float, 1.0, "unbalanced root moment above this: not balanced", positive=True
                ),
            },
            doc="muscle recruitment (criterion, strengths, reserves)",
        ),
        "output": Table(
            {
                "folder": _opt(str, "outputs/seat_vibration", "output folder"),
                "tables": _opt(bool, True, "write CSV time series"),
                "figures": _opt(bool, True, "write the figure"),
                "dpi": _opt(int, 150, "figure resolution", minimum=30),
            },
            doc="what to write",
        ),
    }
)


# ---------------------------------------------------------------------------------------------
# Model, posture, supports, motion
# ---------------------------------------------------------------------------------------------


def build_model(cfg: dict):
    """The whole-body template for the configured subject (:func:`templates.whole_body_model`)."""
    s = cfg["subject"]
    return templates.whole_body_model(s["mass_kg"], s["stature_m"], s["sex"])


def _segment_length(skel, body: str) -> float:
    """Distance from a trunk body's origin to its child's (the template's segment length)."""
    b = skel.body_index(body)
    kids = [c for c in skel.children[b] if abs(float(skel.body_pos[c][1])) < 1e-9]
    if not kids:
        raise ValueError(f"body {body!r} has no child on its axis")
    return float(np.linalg.norm(np.asarray(skel.body_pos[kids[0]])))


def trunk_muscles(skel, *, strength_scale: float = 1.0, table=None) -> LineMuscles:
    """The trunk line muscles (:data:`TRUNK_MUSCLES`, both sides) on the whole-body template."""
    table = TRUNK_MUSCLES if table is None else table
    lengths = {b: _segment_length(skel, b) for b in ("pelvis", "abdomen", "thorax")}
    paths = {}
    for side, s in (("l", 1.0), ("r", -1.0)):
        for name, (N, pts) in table.items():
            path = []
            for body, x, y, z in pts:
                if isinstance(z, tuple):
                    z = z[1] * lengths[body]
                b = f"{side}_{body}" if body in ("thigh",) else body
                path.append((b, (x, s * y, z)))
            paths[f"{side}_{name}"] = (strength_scale * N, path)
    return LineMuscles.from_paths(skel, paths)


def _dof(skel, name: str) -> int:
    return skel.dof_names.index(name)


def seated_pose(skel, posture: dict) -> np.ndarray:
    """The seated pose ``q`` (nq,): trunk upright, thighs forward, shanks down, feet flat.

    Signs are those of the template (flexion of a hanging segment about +y is negative).
    The root is at the origin with the identity orientation; :func:`rocking_motion` places it.
    """
    q = np.array(skel.neutral_q(), float)
    q[0:3] = 0.0
    d = math.radians
    vals = {}
    for sd, s in (("r", -1.0), ("l", 1.0)):
        vals[f"{sd}_hip_flex"] = -d(posture["hip_flexion_deg"])
        vals[f"{sd}_knee_flex"] = d(posture["knee_flexion_deg"])
        vals[f"{sd}_ankle_flex"] = -d(posture["hip_flexion_deg"] - posture["knee_flexion_deg"])
        vals[f"{sd}_shoulder_flex"] = -d(posture["shoulder_flexion_deg"])
        vals[f"{sd}_shoulder_abd"] = s * d(posture["shoulder_abduction_deg"])
        vals[f"{sd}_elbow_flex"] = -d(posture["elbow_flexion_deg"])
    for name, v in vals.items():
        q[_qpos_index(skel, name)] = v
    return q


def _qpos_index(skel, dof: str) -> int:
    return skel.q_slices[skel.joint_index(dof)][0]


def support_points(skel, seat: dict) -> dict[str, list]:
    """Support points by group (``seat``, ``feet``, ``elbows``, ``backrest``): (body, point).

    Points are in the body frames. The seat pan carries the ischial tuberosities and the
    thighs, the footrest the heels and the balls of the feet, the armrests the elbows, the
    backrest the back of the pelvis (sacrum) and of the thorax (shoulder blades).
    """
    out: dict[str, list] = {"seat": [], "feet": [], "elbows": [], "backrest": []}
    Lp = _segment_length(skel, "pelvis")
    Lthigh = float(np.linalg.norm(np.asarray(skel.body_pos[skel.body_index("r_shank")])))
    foot_len = {}
    for sd in ("r", "l"):
        heel = np.asarray(skel.marker_pos[skel.marker_names.index(f"{sd}_HEEL")])
        toe = np.asarray(skel.marker_pos[skel.marker_names.index(f"{sd}_TTIP")])
        foot_len[sd] = (heel, toe)
    for sd, s in (("r", -1.0), ("l", 1.0)):
        out["seat"].append(
            (
                "pelvis",
                (
                    -seat["ischial_back_m"],
                    s * seat["ischial_half_width_m"],
                    -seat["ischial_depth_m"],
                ),
            )
        )
        if seat["thigh_contact"]:
            # under the thigh at 2/3 of its length: the thigh frame's -x is down when flexed 90 deg
            out["seat"].append((f"{sd}_thigh", (-seat["thigh_radius_m"], 0.0, -2.0 / 3.0 * Lthigh)))
        if seat["footrest"]:
            heel, toe = foot_len[sd]
            out["feet"].append((f"{sd}_foot", tuple(heel)))
            out["feet"].append((f"{sd}_foot", tuple(heel + 0.75 * (toe - heel))))
        if seat["armrests"]:
            # under the elbow: the forearm frame's -x is down when the elbow is flexed 90 deg
            out["elbows"].append((f"{sd}_forearm", (-0.03, 0.0, -0.02)))
        if seat["backrest"]:
            d = seat["backrest_depth_m"]
            out["backrest"].append(("pelvis", (-d, s * 0.05, 0.7 * Lp)))
            out["backrest"].append(("thorax", (-d, s * 0.08, 0.1)))
    return out


def _rot_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])


def sine_rocking(amplitude: float, frequency: float, t) -> tuple[np.ndarray, ...]:
    """Seat angle ``amplitude sin(2 pi f t)`` and its exact derivatives at times ``t``."""
    t = np.asarray(t, float)
    w = 2.0 * math.pi * frequency
    return (
        amplitude * np.sin(w * t),
        amplitude * w * np.cos(w * t),
        -amplitude * w * w * np.sin(w * t),
    )


def recorded_rocking(
    path, rate_hz: float, *, cutoff_hz: float = 6.0, column: str = "roll_rad"
) -> tuple[np.ndarray, ...]:
    """A recorded seat-angle time history: resampled, low-passed and differentiated.

    The paper's suggestion: replace the sinusoid by the recorded motion of a real seat. The
    file is a CSV table with a header row holding ``time_s`` and the angle column (``roll_rad``
    in radians, or any ``*_deg`` column in degrees). The angle is interpolated (cubic) onto
    ``rate_hz``, low-passed (zero-phase Butterworth, ``cutoff_hz``) and differentiated twice.

    Args:
        path: the CSV file.
        rate_hz: frames per second of the analysis.
        cutoff_hz: low-pass cut-off [Hz].
        column: angle column.

    Returns:
        (t (T,) from 0, theta, theta', theta'').

    Raises:
        FileNotFoundError: no such file.
        ValueError: a missing column, fewer than 8 samples, times not strictly increasing,
            non-finite values; each message names the file.
    """
    from scipy.interpolate import CubicSpline

    from .. import signals

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"seat motion file not found: {str(path)!r}")
    with open(path) as fh:
        header = [h.strip() for h in fh.readline().strip().split(",")]
    for need in ("time_s", column):
        if need not in header:
            raise ValueError(
                f"{path}: column {need!r} not in the header (found: {', '.join(header)})"
            )
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{path}: not a numeric CSV table after the header ({e})") from None
    if data.shape[1] != len(header):
        raise ValueError(f"{path}: rows have {data.shape[1]} values, the header {len(header)}")
    t_in, a_in = data[:, header.index("time_s")], data[:, header.index(column)]
    if column.endswith("_deg"):
        a_in = np.radians(a_in)
    if len(t_in) < 8:
        raise ValueError(f"{path}: needs 8 samples or more, got {len(t_in)}")
    if not (np.all(np.isfinite(t_in)) and np.all(np.isfinite(a_in))):
        raise ValueError(f"{path}: holds NaN or inf (fill gaps before use)")
    if not np.all(np.diff(t_in) > 0):
        k = int(np.argmin(np.diff(t_in)))
        raise ValueError(f"{path}: time must increase strictly (row {k + 2} to {k + 3})")
    t = np.arange(0.0, t_in[-1] - t_in[0] + 0.5 / rate_hz, 1.0 / rate_hz)
    t = t[t <= t_in[-1] - t_in[0] + 1e-12]
    a = CubicSpline(t_in - t_in[0], a_in)(t)
    a = signals.lowpass(a, cutoff_hz, rate_hz)
    return t, a, signals.derivative(a, rate_hz, 1), signals.derivative(a, rate_hz, 2)


def rocking_motion(skel, q_seated, *, seat_height_offset, pivot, shares, theta, theta_d, theta_dd):
    """Poses, velocities and accelerations of the rocking seat and its occupant.

    The seat turns by ``theta(t)`` about the world x axis through ``pivot``. The pelvis
    (root) turns with the seat; lumbar, thoracic and neck lateral bending take
    ``-share * theta`` each; every other coordinate keeps its seated value. Velocities and
    accelerations follow exactly from the angle's derivatives (:func:`sine_rocking`,
    :func:`recorded_rocking`).

    Args:
        skel: the whole-body template.
        q_seated: seated pose (nq,) from :func:`seated_pose` (root at the origin).
        seat_height_offset: root position (3,) at rest [m].
        pivot: world point (3,) on the rocking axis [m].
        shares: (lumbar, thoracic, neck) shares of the compensation.
        theta: seat angle (T,) [rad].
        theta_d: its first time derivative (T,) [rad/s].
        theta_dd: its second time derivative (T,) [rad/s^2].

    Returns:
        (theta (T,), q (T, nq), qd (T, nv), qdd (T, nv)).
    """
    th, thd, thdd = (jnp.asarray(x, float) for x in (theta, theta_d, theta_dd))
    p0 = jnp.asarray(seat_height_offset, float)
    P = jnp.asarray(pivot, float)
    ex = jnp.array([1.0, 0.0, 0.0])
    bend = [
        (_qpos_index(skel, n), _dof(skel, n), s)
        for n, s in zip(("lumbar_bend", "thoracic_bend", "neck_bend"), shares, strict=True)
    ]

    def one(a, ad, add):
        r = _rot_x(a) @ (p0 - P)
        q = jnp.asarray(q_seated, float)
        q = q.at[0:3].set(P + r).at[3:7].set(jnp.array([jnp.cos(a / 2), jnp.sin(a / 2), 0.0, 0.0]))
        qd = jnp.zeros(skel.nv).at[0:3].set(ad * jnp.cross(ex, r)).at[3:6].set(ad * ex)
        acc = add * jnp.cross(ex, r) + ad * ad * jnp.cross(ex, jnp.cross(ex, r))
        qdd = jnp.zeros(skel.nv).at[0:3].set(acc).at[3:6].set(add * ex)
        for qi, vi, s in bend:
            q = q.at[qi].add(-s * a)
            qd = qd.at[vi].set(-s * ad)
            qdd = qdd.at[vi].set(-s * add)
        return q, qd, qdd

    q, qd, qdd = jax.vmap(one)(th, thd, thdd)
    return np.asarray(th), np.asarray(q), np.asarray(qd), np.asarray(qdd)


# ---------------------------------------------------------------------------------------------
# Analysis
# ---------------------------------------------------------------------------------------------


@dataclass
class VibrationResults:
    """Time series and summary of one set-up (arrays over frames T).

    Attributes:
        time: [s]; theta: seat angle [rad].
        q, qd, qdd: the motion.
        head_acceleration_g: |acceleration of the head's centre of mass| / g.
        lumbar_force: force of the pelvis on the abdomen through the lumbar joint, muscle
            forces excluded (the bone-on-bone force), in the abdomen frame [N] (T, 3):
            (antero-posterior shear, lateral shear, compression > 0).
        lumbar_force_no_muscles: the joint force of inverse dynamics with the support forces
            applied, the muscles' pull counted as joint force (the "internal effort" of the
            seated-pushing paper) [N] (T, 3).
        muscle_force: trunk muscle tensions [N] (T, nm); muscle_names.
        activity_envelope_muscles: max f/N over the line muscles (T,).
        activity_envelope: max f/N over muscles and joint actuators (T,).
        support_normal: sum of the normal support forces by group [N] {group: (T,)}.
        root_force: force the supports must apply to the body, from inverse dynamics (the
            root's joint force), world frame [N] (T, 3).
        root_reserve_force, root_reserve_moment: |unbalanced force| [N], |moment| [N m] (T,).
        kkt: recruitment KKT residual (T,).
        balanced: every frame balanced within the tolerance.
        summary: scalar results.
    """

    time: np.ndarray
    theta: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    head_acceleration_g: np.ndarray
    lumbar_force: np.ndarray
    lumbar_force_no_muscles: np.ndarray
    muscle_force: np.ndarray
    muscle_names: tuple
    activity_envelope_muscles: np.ndarray
    activity_envelope: np.ndarray
    support_normal: dict
    root_force: np.ndarray
    root_reserve_force: np.ndarray
    root_reserve_moment: np.ndarray
    kkt: np.ndarray
    balanced: bool
    summary: dict


def _joint_strengths(skel, scale: float) -> dict[str, float]:
    """Actuator strength of every non-root coordinate, from :data:`JOINT_STRENGTHS`."""
    out = {}
    for dof in skel.dof_names[6:]:
        for pat, s in JOINT_STRENGTHS:
            if (pat in dof) if pat.startswith("_") else dof.startswith(pat):
                out[dof] = scale * s
                break
        else:
            raise ValueError(f"no joint actuator strength for coordinate {dof!r}")
    return out


@eqx.filter_jit
def _frame_quantities(skel, mus, sup_bodies, sup_pts, head_com, q, qd, qdd):
    """Per frame: ID, muscle moment arms, support points and their Jacobians, head acceleration."""
    b = np.asarray(sup_bodies)
    head = skel.body_index("head")

    def one(q, qd, qdd):
        idr = inverse_dynamics(skel, q, qd, qdd)
        Rm = mus.moment_arms(skel, q)

        def points_velocity(v):
            kin = forward_kinematics(skel, q, v)
            rel = jnp.einsum("pij,pj->pi", kin.rotation[b], sup_pts)
            return kin.linear_velocity[b] + jnp.cross(kin.angular_velocity[b], rel)

        Jp = jax.jacfwd(points_velocity)(jnp.zeros_like(qd))  # (npoint, 3, nv)
        kin = forward_kinematics(skel, q, qd, qdd)
        r = kin.rotation[head] @ head_com
        w, al = kin.angular_velocity[head], kin.angular_acceleration[head]
        a_head = kin.linear_acceleration[head] + jnp.cross(al, r) + jnp.cross(w, jnp.cross(w, r))
        return idr.tau, idr.joint_force, kin.rotation, Rm, Jp, a_head

    return jax.vmap(one)(q, qd, qdd)


@eqx.filter_jit
def _subtree_forces(skel, mus, sup_bodies, sup_pts, q, tension, point_force):
    """Per frame: muscle and support forces summed over every body's subtree (nbody, 3)."""
    b = np.asarray(sup_bodies)

    def one(q, t, pf):
        kin = forward_kinematics(skel, q)
        F, M = mus.body_wrenches(skel, q, t)
        x = kin.position[b] + jnp.einsum("pij,pj->pi", kin.rotation[b], sup_pts)
        Fc, Mc = point_wrenches(skel, q, sup_bodies, x, pf, kin=kin)
        Fs, _ = subtree_wrenches(skel, q, F + Fc, M + Mc, kin=kin)
        return Fs

    return jax.vmap(one)(q, tension, point_force)


def _pyramid_np(normal: np.ndarray, mu: float) -> np.ndarray:
    """Friction-pyramid edges (T, 4, 3) around per-frame normals (T, 3) (numpy)."""
    return np.asarray(jax.vmap(lambda n: _pyramid(n, mu))(jnp.asarray(normal)))


def analyse(
    skel,
    cfg: dict,
    *,
    armrests: bool | None = None,
    amplitude: float | None = None,
    base_dir: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> VibrationResults:
    """Inverse dynamics and recruitment over the rocking cycle for one set-up.

    Args:
        skel: the whole-body template (:func:`build_model`).
        cfg: the validated configuration (``config.data``).
        armrests: override ``seat.armrests``.
        amplitude: override ``vibration.amplitude_rad`` (0 gives the static upright posture;
            a recorded motion is scaled to this peak).
        base_dir: folder that a relative ``vibration.path`` is read from (the config's).
        progress: called with a message at each stage.

    Returns:
        :class:`VibrationResults`.
    """
    say = progress or (lambda msg: None)
    seat = dict(cfg["seat"])
    if armrests is not None:
        seat["armrests"] = armrests
    vib, rc = cfg["vibration"], cfg["recruitment"]
    if vib["source"] == "file":
        if not vib["path"]:
            raise ConfigError(["`vibration.path`: a CSV file is needed when source = 'file'"])
        p = Path(vib["path"])
        p = p if p.is_absolute() or base_dir is None else Path(base_dir) / p
        try:
            t, *angle = recorded_rocking(
                p, vib["rate_hz"], cutoff_hz=vib["cutoff_hz"], column=vib["angle_column"]
            )
        except (OSError, ValueError) as e:
            raise ConfigError([f"`vibration.path`: {e}"]) from None
        A = float(np.max(np.abs(angle[0])))
        if amplitude is not None:  # a scaled copy of the recording (0: at rest)
            angle = [x * (amplitude / A if A > 0 else 0.0) for x in angle]
            A = amplitude
        what = f"recorded seat motion {p.name}, peak {A:.3g} rad"
    else:
        A = vib["amplitude_rad"] if amplitude is None else amplitude
        T = max(2, int(round(vib["cycles"] * vib["rate_hz"] / vib["frequency_hz"])) + 1)
        t = np.arange(T) / vib["rate_hz"]
        angle = sine_rocking(A, vib["frequency_hz"], t)
        what = f"seat amplitude {A:.3g} rad at {vib['frequency_hz']:g} Hz"
    T = len(t)
    q_seat = seated_pose(skel, cfg["posture"])

    # place the body: ischial tuberosities on the seat surface (z = 0); the rocking axis
    # pivot_below_head_m below the top of the head
    kin0 = forward_kinematics(skel, jnp.asarray(q_seat))
    vert = np.asarray(skel.marker_pos[skel.marker_names.index("VERT")])
    head_top = np.asarray(kin0.position[skel.body_index("head")]) + vert
    root = np.array([0.0, 0.0, seat["ischial_depth_m"]])
    pivot = np.array([head_top[0], 0.0, root[2] + head_top[2] - seat["pivot_below_head_m"]])
    theta, q, qd, qdd = rocking_motion(
        skel,
        q_seat,
        seat_height_offset=root,
        pivot=pivot,
        shares=tuple(cfg["posture"]["compensation"]),
        theta=angle[0],
        theta_d=angle[1],
        theta_dd=angle[2],
    )
    say(f"{T} frames, {what}")

    mus = trunk_muscles(skel, strength_scale=rc["muscle_strength_scale"])
    # every support point is always computed (one compiled program for every set-up); the
    # ones the set-up lacks get no actuators
    all_groups = support_points(
        skel, {**seat, "armrests": True, "footrest": True, "backrest": True, "thigh_contact": True}
    )
    used = support_points(skel, seat)
    pts, bodies, keys = [], [], []
    for g, lst in all_groups.items():
        for body, p in lst:
            pts.append(p)
            bodies.append(skel.body_index(body))
            keys.append((g, body, tuple(p)))
    sup_pts = jnp.asarray(np.asarray(pts, float))
    head_com = jnp.asarray(skel.com[skel.body_index("head")])
    tau, Fjoint, Rbody, Rm, Jp, a_head = (
        np.asarray(x)
        for x in _frame_quantities(skel, mus, tuple(bodies), sup_pts, head_com, q, qd, qdd)
    )
    seat_axes = np.asarray(jax.vmap(_rot_x)(jnp.asarray(theta)))  # (T, 3, 3): columns x, y, z
    normals = {g: seat_axes[:, :, 0 if g == "backrest" else 2] for g in all_groups}
    Rj, Nj, jnames = joint_actuators(skel, _joint_strengths(skel, rc["joint_strength_scale"]))
    blocks, spans, k0 = [], {}, mus.n + len(Nj)
    edges = {}
    for g in all_groups:
        # a support the set-up lacks keeps its actuators with zero moment arms: they carry
        # nothing, and every set-up shares one compiled recruitment
        idx = [keys.index((g, body, tuple(p))) for body, p in all_groups[g]]
        present = {(b, tuple(x)) for b, x in used[g]}
        on = np.array([(body, tuple(p)) in present for body, p in all_groups[g]])
        mu = 0.0 if g == "elbows" else seat["friction"]
        D = _pyramid_np(normals[g], mu)  # (T, 4, 3)
        Rc = np.einsum("tej,tpjv->tpev", D, Jp[:, idx]) * on[None, :, None, None]
        blocks.append(Rc.reshape(T, 4 * len(idx), skel.nv))
        if on.any():
            edges[g] = (idx, D, on)
            spans[g] = (k0, k0 + 4 * len(idx))
        k0 += 4 * len(idx)
    R = np.concatenate([Rm, np.broadcast_to(Rj, (T, *Rj.shape)), *blocks], axis=1)
    N = np.concatenate(
        [np.asarray(mus.strength), Nj, np.full(k0 - mus.n - len(Nj), rc["contact_strength_N"])]
    )
    n_sup = 4 * sum(len(v) for v in used.values())
    say(
        f"recruitment: {mus.n + len(Nj) + n_sup} actuators ({mus.n} muscles, {len(Nj)} joint, "
        f"{n_sup} support) on {skel.nv} coordinates, "
        + ("min/max criterion" if rc["criterion"] == "minmax" else f"p = {rc['power']:g}")
    )
    if rc["criterion"] == "minmax":
        # supports of strength 1e4 make the feasibility test ill-conditioned with the default
        # reserves of 1e-4: 1e-2 with a test at 1e-4 of max |tau| resolves it
        rec = recruit_minmax(R, tau, N, reserve=1e-2, tol=1e-4, iterations=rc["iterations"])
    else:
        rec = recruit(
            R, tau, N, power=rc["power"], reserve=rc["reserve"], iterations=rc["iterations"]
        )
    force, act, reserve = (np.asarray(x) for x in (rec.force, rec.activity, rec.reserve))
    if not np.all(np.isfinite(force)):
        raise FloatingPointError("recruitment returned non-finite forces")

    # support forces at the points; bone-on-bone force at the lumbar joint = the joint force
    # of inverse dynamics less the muscle and support forces acting on the abdomen's subtree
    point_force = np.zeros((T, len(pts), 3))
    support_normal = {}
    for g, (idx, D, on) in edges.items():
        a, b = spans[g]
        e = force[:, a:b].reshape(T, len(idx), 4) * on[None, :, None]
        f = np.einsum("tpe,tej->tpj", e, D)
        point_force[:, idx] = f
        support_normal[g] = np.einsum("tpj,tj->t", f, normals[g])
    Fsub = np.asarray(
        _subtree_forces(skel, mus, tuple(bodies), sup_pts, q, force[:, : mus.n], point_force)
    )
    Fsup = np.asarray(
        _subtree_forces(skel, mus, tuple(bodies), sup_pts, q, np.zeros((T, mus.n)), point_force)
    )
    abd = skel.body_index("abdomen")
    Rabd = Rbody[:, abd]
    bone = Fjoint[:, abd] - Fsub[:, abd]
    lumbar = np.einsum("tij,ti->tj", Rabd, bone)
    # the joint force of inverse dynamics with the support forces applied (muscles not
    # modelled: their pull counted as joint force)
    lumbar_id = np.einsum("tij,ti->tj", Rabd, Fjoint[:, abd] - Fsup[:, abd])
    head_g = np.linalg.norm(a_head, axis=1) / G

    weight = float(np.sum(np.asarray(skel.mass))) * G
    rf = np.linalg.norm(reserve[:, 0:3], axis=1)
    rm = np.linalg.norm(reserve[:, 3:6], axis=1)
    balanced = bool(
        np.all(rf <= rc["balance_tolerance"] * weight)
        and np.all(rm <= rc["balance_moment_tolerance_Nm"])
    )
    env_m = act[:, : mus.n].max(axis=1)
    env = act[:, : mus.n + len(Nj)].max(axis=1)
    k_up = int(np.argmin(np.abs(theta)))  # a frame at theta = 0
    names = (*mus.names, *jnames)
    k_pk = int(np.argmax(env))
    comp = lumbar[:, 2]
    summary = {
        "frames": T,
        "amplitude_rad": A,
        "source": vib["source"],
        "frequency_hz": vib["frequency_hz"] if vib["source"] == "sine" else None,
        "armrests": seat["armrests"],
        "actuators": {"muscles": mus.n, "joint": len(Nj), "support": n_sup},
        "head_acceleration_peak_g": float(head_g.max()),
        "lumbar_compression_N": {
            "min": float(comp.min()),
            "max": float(comp.max()),
            "at_theta_zero": float(comp[k_up]),
            "at_extremes": float(0.5 * (comp[np.argmax(theta)] + comp[np.argmin(theta)])),
        },
        "lumbar_compression_without_muscles_N": {
            "min": float(lumbar_id[:, 2].min()),
            "max": float(lumbar_id[:, 2].max()),
        },
        "activity_envelope_pct": {
            "muscles_max": 100 * float(env_m.max()),
            "all_max": 100 * float(env.max()),
            "muscles_at_theta_zero": 100 * float(env_m[k_up]),
            "most_active_muscle": mus.names[int(np.argmax(act[:, : mus.n].max(axis=0)))],
            "most_active_actuator": names[int(np.argmax(act[k_pk, : len(names)]))],
        },
        "support_normal_N_max": {g: float(v.max()) for g, v in support_normal.items()},
        "root_unbalanced_force_N_max": float(rf.max()),
        "root_unbalanced_moment_Nm_max": float(rm.max()),
        "balanced": balanced,
        "kkt_max": float(np.max(np.asarray(rec.kkt))),
        "body_weight_N": weight,
    }
    return VibrationResults(
        time=t,
        theta=theta,
        q=q,
        qd=qd,
        qdd=qdd,
        head_acceleration_g=head_g,
        lumbar_force=lumbar,
        lumbar_force_no_muscles=lumbar_id,
        muscle_force=force[:, : mus.n],
        muscle_names=mus.names,
        activity_envelope_muscles=env_m,
        activity_envelope=env,
        support_normal=support_normal,
        root_force=Fjoint[:, 0],
        root_reserve_force=rf,
        root_reserve_moment=rm,
        kkt=np.asarray(rec.kkt),
        balanced=balanced,
        summary=summary,
    )


# ---------------------------------------------------------------------------------------------
# Outputs and the `jaxbio run` entry
# ---------------------------------------------------------------------------------------------


def _write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def _csv(header, cols) -> str:
    data = np.column_stack(cols)
    rows = [",".join(header)] + [",".join(f"{v:.10g}" for v in r) for r in data]
    return "\n".join(rows) + "\n"


def _timeseries_csv(res: VibrationResults) -> str:
    header = [
        "time_s",
        "seat_angle_rad",
        "head_acceleration_g",
        "lumbar_shear_ap_N",
        "lumbar_shear_ml_N",
        "lumbar_compression_N",
        "lumbar_compression_without_muscles_N",
        "activity_envelope_muscles",
        "activity_envelope_all",
        *[f"support_{g}_normal_N" for g in res.support_normal],
        "root_unbalanced_force_N",
        "root_unbalanced_moment_Nm",
        "kkt",
    ]
    cols = [
        res.time,
        res.theta,
        res.head_acceleration_g,
        res.lumbar_force[:, 0],
        res.lumbar_force[:, 1],
        res.lumbar_force[:, 2],
        res.lumbar_force_no_muscles[:, 2],
        res.activity_envelope_muscles,
        res.activity_envelope,
        *res.support_normal.values(),
        res.root_reserve_force,
        res.root_reserve_moment,
        res.kkt,
    ]
    return _csv(header, cols)


def _figure(main: VibrationResults, other: VibrationResults | None, title: str, path, dpi):
    from ..plotting import _figure as new_figure
    from ..plotting import _save

    fig = new_figure(10.0, 7.0)
    axs = fig.subplots(2, 2, sharex=True)
    t = main.time
    ax = axs[0, 0]
    ax.plot(t, main.head_acceleration_g, color="#1f4e9c")
    ax.set_ylabel("head acceleration [g]")
    ax2 = ax.twinx()
    ax2.plot(t, np.degrees(main.theta), color="0.6", lw=0.8, ls="--")
    ax2.set_ylabel("seat angle [deg]", color="0.4")
    ax = axs[0, 1]
    ax.plot(t, main.lumbar_force[:, 2], color="#1f4e9c", label="compression (muscles included)")
    ax.plot(
        t,
        main.lumbar_force_no_muscles[:, 2],
        color="#c0392b",
        ls=":",
        label="inverse dynamics only",
    )
    ax.set_ylabel("lumbar joint force [N]")
    ax.legend(fontsize=8)
    ax = axs[1, 0]
    ax.plot(t, 100 * main.activity_envelope_muscles, color="#1f4e9c", label="trunk muscles")
    ax.plot(t, 100 * main.activity_envelope, color="#1f4e9c", ls="--", label="with joint actuators")
    if other is not None:
        ax.plot(
            t, 100 * other.activity_envelope_muscles, color="#c0392b", label="no armrests: muscles"
        )
    ax.set_ylabel("max muscle activity [% strength]")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=8)
    ax = axs[1, 1]
    for g, v in main.support_normal.items():
        ax.plot(t, v, label=g)
    if other is not None:
        ax.plot(
            t, other.root_reserve_force, color="k", ls=":", label="no armrests: unbalanced force"
        )
    ax.set_ylabel("support normal force [N]")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=8)
    fig.suptitle(title)
    _save(fig, Path(path), dpi)


def run(config: StudyConfig, out_dir: Path, progress: Callable[[str], None] | None = None) -> dict:
    """Run the configured study and write its outputs into ``out_dir`` (an empty folder).

    Outputs: ``summary.json``; ``timeseries.csv`` and ``muscles.csv`` (and the same without
    armrests, when compared); ``vibration.png``.

    Returns:
        The summary dict.
    """
    say = progress or (lambda msg: None)
    cfg = config.data
    t0 = _time.perf_counter()
    skel = build_model(cfg)
    sub = cfg["subject"]
    say(f"model: whole-body template, {sub['mass_kg']} kg, {sub['stature_m']} m")
    base = config.path.parent if config.path is not None else None
    main = analyse(skel, cfg, base_dir=base, progress=say)
    say("static upright posture (reference)")
    static = analyse(skel, cfg, amplitude=0.0, base_dir=base, progress=None)
    other = None
    if cfg["seat"]["armrests"] and cfg["seat"]["compare_without_armrests"]:
        say("the same without armrests")
        other = analyse(skel, cfg, armrests=False, base_dir=base, progress=None)
    s = main.summary
    c_static = float(np.mean(static.lumbar_force[:, 2]))
    summary = {
        "study": cfg["study"]["name"],
        "paper": PAPER,
        "with_armrests": s,
        "static_upright": {
            "lumbar_compression_N": c_static,
            "activity_envelope_muscles_pct": 100 * float(np.mean(static.activity_envelope_muscles)),
        },
        "lumbar_compression_peak_over_static": float(s["lumbar_compression_N"]["max"] / c_static),
        "lumbar_compression_extremes_over_upright": float(
            s["lumbar_compression_N"]["at_extremes"] / s["lumbar_compression_N"]["at_theta_zero"]
        ),
        "config": cfg,
    }
    if other is not None:
        summary["without_armrests"] = other.summary
    o = cfg["output"]
    out_dir = Path(out_dir)
    if o["tables"]:
        _write_text(out_dir / "timeseries.csv", _timeseries_csv(main))
        _write_text(
            out_dir / "muscles.csv",
            _csv(
                ["time_s", *[f"{m}_N" for m in main.muscle_names]],
                [main.time, *main.muscle_force.T],
            ),
        )
        if other is not None:
            _write_text(out_dir / "timeseries_no_armrests.csv", _timeseries_csv(other))
    if o["figures"]:
        _figure(main, other, cfg["study"]["name"], out_dir / "vibration.png", o["dpi"])
    summary["elapsed_s"] = _time.perf_counter() - t0
    _write_text(out_dir / "summary.json", json.dumps(summary, indent=1, default=json_default))
    return summary


def results_table(summary: dict) -> str:
    """Plain-text table of the main results next to the paper's findings."""
    s = summary["with_armrests"]
    lc = s["lumbar_compression_N"]
    rows = [
        (
            "head acceleration, peak [g]",
            f"{s['head_acceleration_peak_g']:.2f}",
            PAPER["head_acceleration_g"],
        ),
        (
            "lumbar compression, static upright [N]",
            f"{summary['static_upright']['lumbar_compression_N']:.0f}",
            "",
        ),
        (
            "lumbar compression, at theta = 0 / extremes [N]",
            f"{lc['at_theta_zero']:.0f} / {lc['at_extremes']:.0f}",
            "",
        ),
        (
            "lumbar compression, extremes / theta = 0",
            f"{summary['lumbar_compression_extremes_over_upright']:.2f}",
            PAPER["lumbar_compression"],
        ),
        (
            "lumbar compression, peak / static",
            f"{summary['lumbar_compression_peak_over_static']:.2f}",
            "",
        ),
        (
            "muscle activity envelope, peak [%]",
            f"{s['activity_envelope_pct']['muscles_max']:.0f} (joint actuators too: "
            f"{s['activity_envelope_pct']['all_max']:.0f})",
            PAPER["max_activity"],
        ),
        ("balanced with armrests", str(s["balanced"]), ""),
    ]
    if "without_armrests" in summary:
        w = summary["without_armrests"]
        rows.append(
            (
                "without armrests: balanced (unbalanced force max [N])",
                f"{w['balanced']} ({w['root_unbalanced_force_N_max']:.0f})",
                PAPER["without_armrests"],
            )
        )
    width = max(len(r[0]) for r in rows)
    lines = [f"{'quantity':<{width}}  {'jaxbio':<28}  paper"]
    lines += [f"{a:<{width}}  {b:<28}  {c}" for a, b, c in rows]
    return "\n".join(lines)
