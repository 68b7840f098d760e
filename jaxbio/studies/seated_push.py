"""Seated maximal ramp pushing: joint efforts, dynamic versus quasi-static (the seated paper).

A seated subject pushes a horizontal bar with both hands as fast as possible up to the
maximal force and holds it (initial equilibrium, transient ramp, final equilibrium). From
markers at nine landmarks and three force sensors (seat plate, feet plate, bar dynamometer),
the 8-segment sagittal model (:func:`jaxbio.templates.seated_sagittal_model`) gives the
forces and moments at its seven joints by inverse dynamics and by the quasi-static method of
fictitious sections, the global centre of mass (CM) and centre of pressure (CoP), the
Gaughran-Dempster estimate of the pushing force (eq. 7 of the paper) and the share of the
segments' inertial terms in the force jump.

Pieces (all host-side, numpy in and out; the dynamics run jitted over frames):

- :class:`SyntheticProtocol` and :func:`synthesize_trial`: a recording-like
  :class:`~jaxbio.trials.Trial` with ground truth, since the paper's recordings are not public.
- :func:`detect_phases`: initial/transient/final phases from the horizontal bar force.
- :func:`batched_inverse_dynamics`: :func:`jaxbio.dynamics.inverse_dynamics` vmapped over
  fixed-size chunks of frames (one compilation serves every trial length).
- :func:`fictitious_sections`: the paper's quasi-static equations (3)-(5), an independent
  planar implementation used to validate the dynamics at rest.
- :func:`recompute_bar_wrench`: validation 1, the bar force from the other loads.
- :func:`gaughran_dempster`: eq. (7).
- :func:`analyse`: the whole pipeline for one trial, returning :class:`SeatedPushResults`.
- :data:`SCHEMA`, :func:`run`: the ``jaxbio run`` entry (configuration and output folder).

Sign conventions: lab frame x forward (towards the bar), y left, z up. Loads are those the
environment applies to the body (the bar pushes the subject backwards, so the bar's Fx is
negative; the pushing force is ``-Fx``). A joint effort is the force and moment that the
segment nearer the pelvis exerts on the segment farther from it across the joint, in the lab
frame, the moment about the joint centre (y component ``My``; positive pitches the distal
segment's upward end forward).
"""

import json
import math
import time as _time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import forceplates, signals, templates
from ..config import Option, StudyConfig, Table
from ..dynamics import inverse_dynamics
from ..loads import ExternalLoads
from ..skeleton import Skeleton
from ..trials import PlateRecord, Trial
from ._common import json_default, study_table, subject_table

__all__ = [
    "PAPER",
    "SCHEMA",
    "PhaseTimes",
    "SeatedPushResults",
    "SyntheticProtocol",
    "analyse",
    "batched_inverse_dynamics",
    "build_model",
    "detect_phases",
    "fictitious_sections",
    "gaughran_dempster",
    "load_trial",
    "recompute_bar_wrench",
    "results_table",
    "run",
    "synthesize_trial",
    "truth_comparison",
    "write_outputs",
]

PAPER = {
    "rate_hz": 250.0,
    "cutoff_hz": 25.0,
    "phase_times_s": (0.16, 0.82),
    "bar_force_error_mean_pct": 0.01,
    "inertial_sacrum_N": 22.4,
    "inertial_knees_N": 9.7,
    "inertial_sacrum_pct_of_jump": 28.3,
    "inertial_knees_pct_of_jump": 12.2,
    "friction_coefficient": 0.35,
}
"""Numbers stated in the seated pushing paper, for comparison."""

JOINT_BODIES = {
    "elbow": "lower_arm",
    "shoulder": "upper_arm",
    "lumbosacral": "trunk_head",
    "hip": "thigh",
    "knee": "shank",
    "ankle": "instep",
    "mtp": "foot_sole",
}
"""Each joint of :data:`jaxbio.templates.SEATED_JOINTS` and the body it carries."""

LOAD_ORDER = ("bar", "seat", "feet")
"""Order of the external loads in every :class:`~jaxbio.loads.ExternalLoads` of this study."""


# ---------------------------------------------------------------------------------------------
# Synthetic trial
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyntheticProtocol:
    """Parameters of a synthetic seated ramp push (SI units, angles in radians).

    Force. The pushing force on the bar is ``push_baseline + push_jump s_f(tau)`` with the
    ramp ``s_f(tau) = 1 - (1 - tau)^ramp_exponent`` on ``tau in [0, 1]`` (a sharp onset and a
    smooth approach to the plateau), placed so that it crosses ``onset_fraction`` of the jump
    at ``onset_s`` and ``1 - plateau_fraction`` at ``plateau_s``: these are the true phase
    boundaries, by the definition :func:`detect_phases` applies. The bar's vertical force on
    the body is ``bar_vertical_baseline + bar_vertical_jump s_f``.

    Motion. Five drivers move smoothly (7th-degree smoothstep, continuous jerk) from the
    seated posture between ``motion_start_s`` (default: the onset) and ``motion_start_s +
    motion_duration_s``: the hip (pelvis origin) by (``hip_shift_x``, ``hip_shift_z``), the
    pelvis pitch by ``pelvis_tilt_change`` (negative: posterior), the trunk's absolute pitch
    by ``trunk_lean_change`` (positive: forward) and the foot (fixed); the hands stay on the bar
    and the feet on the floor exactly, the other joints follow.

    Reactions. The feet carry ``feet_vertical_fraction`` of body weight at rest, changing by
    ``feet_vertical_change`` with the ramp, and ``feet_friction_share`` of the horizontal
    reaction; the feet CoP starts at ``feet_cop_start`` of the heel-to-metatarsal length and
    moves forward by ``feet_cop_shift`` with the ramp; the seat takes the rest, and its CoP
    follows from the moment balance, so that the whole-body Newton-Euler equations hold.

    Noise (seeded, Gaussian): markers ``marker_sd`` [m] per coordinate; force channels
    ``force_relative * |F| + force_absolute`` [N]; moment channels ``force_relative * |M| +
    moment_absolute`` [N m]. ``noise = False`` gives exact channels.
    """

    duration_s: float = 5.0
    rate_hz: float = 250.0
    onset_s: float = 0.16
    plateau_s: float = 0.82
    onset_fraction: float = 0.05
    plateau_fraction: float = 0.05
    ramp_exponent: float = 2.0
    push_baseline: float = 5.0
    push_jump: float = 120.0
    bar_vertical_baseline: float = 0.0
    bar_vertical_jump: float = -20.0
    motion_start_s: float | None = None
    motion_duration_s: float = 0.45
    hip_shift_x: float = -0.01
    hip_shift_z: float = -0.003
    pelvis_tilt_change: float = math.radians(-6.0)
    trunk_lean_change: float = math.radians(10.0)
    feet_vertical_fraction: float = 0.2
    feet_vertical_change: float = -10.0
    feet_friction_share: float = 0.2
    feet_cop_start: float = 0.45
    feet_cop_shift: float = 0.03
    noise: bool = True
    marker_sd: float = 0.001
    force_relative: float = 0.01
    force_absolute: float = 2.0
    moment_absolute: float = 0.2
    seed: int = 0

    def __post_init__(self):
        if not 0 < self.onset_s < self.plateau_s < self.duration_s:
            raise ValueError(
                "need 0 < onset_s < plateau_s < duration_s, got "
                f"{self.onset_s}, {self.plateau_s}, {self.duration_s}"
            )
        if not (0 < self.onset_fraction < 0.5 and 0 < self.plateau_fraction < 0.5):
            raise ValueError("`onset_fraction` and `plateau_fraction` must be in (0, 0.5)")
        if not self.ramp_exponent >= 1:
            raise ValueError(f"`ramp_exponent` must be >= 1, got {self.ramp_exponent}")
        if not 0 <= self.feet_friction_share <= 1:
            raise ValueError("`feet_friction_share` must be in [0, 1]")

    def ramp_window(self) -> tuple[float, float]:
        """Start time and duration [s] of the force ramp (``tau = (t - start) / duration``)."""
        p = self.ramp_exponent
        tau_a = 1.0 - (1.0 - self.onset_fraction) ** (1.0 / p)
        tau_b = 1.0 - self.plateau_fraction ** (1.0 / p)
        T = (self.plateau_s - self.onset_s) / (tau_b - tau_a)
        return self.onset_s - tau_a * T, T

    def ramp(self, t: np.ndarray) -> np.ndarray:
        """The force ramp shape ``s_f`` at times ``t`` (0 before, 1 after)."""
        t0, T = self.ramp_window()
        tau = np.clip((np.asarray(t) - t0) / T, 0.0, 1.0)
        return 1.0 - (1.0 - tau) ** self.ramp_exponent

    def motion(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Motion shape (s, ds/dt, d2s/dt2) at times ``t``: 7th-degree smoothstep."""
        start = self.onset_s if self.motion_start_s is None else self.motion_start_s
        T = self.motion_duration_s
        tau = np.clip((np.asarray(t, dtype=np.float64) - start) / T, 0.0, 1.0)
        s = tau**4 * (35 - 84 * tau + 70 * tau**2 - 20 * tau**3)
        ds = 140 * tau**3 * (1 - tau) ** 3 / T
        dds = 420 * tau**2 * (1 - tau) ** 2 * (1 - 2 * tau) / T**2
        return s, ds, dds


def _landmark_index(skel: Skeleton) -> dict:
    return {n: skel.marker_index(n) for n in templates.SEATED_LANDMARKS}


def _motion_constraints(skel: Skeleton, fixed):
    """G(q) = [hands and feet fixed (5); drivers (5)] for the synthetic motion.

    ``fixed`` holds the wrist x, z, the heel x, z and the fifth metatarsal head z [m].
    """
    mi = _landmark_index(skel)
    ji = {n: skel.q_slices[skel.joint_index(n)][0] for n in skel.joint_names}

    def constraints(q):
        x = templates.planar_marker_positions(skel, q)
        c = jnp.stack(
            [
                x[mi["wrist"], 0],
                x[mi["wrist"], 2],
                x[mi["heel"], 0],
                x[mi["heel"], 2],
                x[mi["fifth_metatarsal_head"], 2],
            ]
        )
        return c - fixed

    def drivers(q):
        return jnp.stack(
            [
                q[ji["pelvis_tx"]],
                q[ji["pelvis_tz"]],
                q[ji["pelvis_tilt"]],
                q[ji["pelvis_tilt"]] + q[ji["lumbosacral"]],
                q[ji["mtp"]],
            ]
        )

    return constraints, drivers


@eqx.filter_jit
def _motion_frames(skel, q0, fixed, d, dd, ddd):
    constraints, drivers = _motion_constraints(skel, fixed)

    def G(q, dt):
        return jnp.concatenate([constraints(q), drivers(q) - dt])

    def frame(dt, ddt, dddt):
        def newton(q, _):
            J = jax.jacfwd(G)(q, dt)
            return q - jnp.linalg.solve(J, G(q, dt)), None

        q, _ = jax.lax.scan(newton, q0, None, length=12)
        J = jax.jacfwd(G)(q, dt)
        zeros = jnp.zeros(5, q.dtype)
        qd = jnp.linalg.solve(J, jnp.concatenate([zeros, ddt]))

        def Gv(qq):
            return jax.jvp(lambda a: G(a, dt), (qq,), (qd,))[1]

        curv = jax.jvp(Gv, (q,), (qd,))[1]
        qdd = jnp.linalg.solve(J, jnp.concatenate([zeros, dddt]) - curv)
        return q, qd, qdd, jnp.max(jnp.abs(G(q, dt)))

    return jax.vmap(frame)(d, dd, ddd)


def _fixed_points(skel: Skeleton, q0) -> np.ndarray:
    mi = _landmark_index(skel)
    x0 = np.asarray(templates.planar_marker_positions(skel, jnp.asarray(q0)))
    return np.array(
        [
            x0[mi["wrist"], 0],
            x0[mi["wrist"], 2],
            x0[mi["heel"], 0],
            x0[mi["heel"], 2],
            x0[mi["fifth_metatarsal_head"], 2],
        ]
    )


def _solve_motion(skel: Skeleton, q0: np.ndarray, d, dd, ddd):
    """Joint trajectories (q, qd, qdd) that meet the constraints and follow the drivers.

    Newton's method on G(q) = [C(q); D(q) - d(t)] = 0 at every frame, then
    G_q qd = [0; d'] and G_q qdd = [0; d''] - (d/dt G_q) qd (the last term by forward-mode
    differentiation twice), so velocities and accelerations are exact.
    """
    fixed = jnp.asarray(_fixed_points(skel, q0))
    q, qd, qdd, res = _motion_frames(
        skel, jnp.asarray(q0), fixed, jnp.asarray(d), jnp.asarray(dd), jnp.asarray(ddd)
    )
    res = float(jnp.max(res))
    if not res < 1e-9:
        raise RuntimeError(f"synthetic motion: constraints not met (max residual {res:.3g})")
    return np.asarray(q), np.asarray(qd), np.asarray(qdd)


@eqx.filter_jit
def _planar_fk_frames(skel, q):
    return jax.vmap(lambda a: templates.planar_forward_kinematics(skel, a))(q)


@eqx.filter_jit
def _planar_markers_frames(skel, q):
    return jax.vmap(lambda a: templates.planar_marker_positions(skel, a))(q)


CHUNK = 256
"""Frames per compiled inverse-dynamics call (trials are padded to a multiple)."""


@eqx.filter_jit
def _id_chunk(skel, q, qd, qdd, loads):
    res = jax.vmap(lambda a, b, c, ld: inverse_dynamics(skel, a, b, c, ld))(q, qd, qdd, loads)
    return res.joint_force, res.joint_moment, res.tau


def batched_inverse_dynamics(
    skel: Skeleton, q, qd, qdd, loads: ExternalLoads, *, chunk: int = CHUNK
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`jaxbio.dynamics.inverse_dynamics` for every frame, vmapped and jitted.

    Frames are processed in chunks of ``chunk`` (the last one padded by repeating its final
    frame), so one compilation serves trials of any length.

    Args:
        skel: the model.
        q: configurations (nframe, nq).
        qd: velocities (nframe, nv).
        qdd: accelerations (nframe, nv).
        loads: external loads with a leading time axis (nframe, nload, 3).
        chunk: frames per compiled call.

    Returns:
        ``(joint_force (nframe, nbody, 3), joint_moment (nframe, nbody, 3), tau (nframe,
        nv))`` as numpy arrays; moments about each body's origin (world frame).
    """
    q, qd, qdd = (np.asarray(a, dtype=np.float64) for a in (q, qd, qdd))
    n = q.shape[0]
    arrays = [
        q,
        qd,
        qdd,
        np.asarray(loads.force),
        np.asarray(loads.point),
        np.asarray(loads.moment),
    ]
    if any(a.shape[0] != n for a in arrays):
        raise ValueError(
            "`q`, `qd`, `qdd` and `loads` must share the frame axis, got "
            f"{[a.shape[0] for a in arrays]}"
        )
    out_f, out_m, out_t = [], [], []
    for a in range(0, n, chunk):
        idx = np.minimum(np.arange(a, a + chunk), n - 1)
        part = [jnp.asarray(x[idx]) for x in arrays]
        ld = ExternalLoads(loads.body, part[3], part[4], part[5])
        f, m, t = _id_chunk(skel, part[0], part[1], part[2], ld)
        k = min(chunk, n - a)
        out_f.append(np.asarray(f)[:k])
        out_m.append(np.asarray(m)[:k])
        out_t.append(np.asarray(t)[:k])
    return np.concatenate(out_f), np.concatenate(out_m), np.concatenate(out_t)


def _loads(skel: Skeleton, bodies: dict, force, point, moment) -> ExternalLoads:
    """Loads in :data:`LOAD_ORDER` from (nframe, 3, 3) arrays."""
    idx = tuple(skel.body_index(bodies[k]) for k in LOAD_ORDER)
    return ExternalLoads(idx, np.asarray(force), np.asarray(point), np.asarray(moment))


def _cross(a, b):
    return np.cross(a, b)


def synthesize_trial(
    skel: Skeleton,
    protocol: SyntheticProtocol | None = None,
    *,
    seat_height: float | None = None,
    bar_height: float | None = None,
    posture: dict | None = None,
    bodies: dict | None = None,
) -> Trial:
    """A synthetic seated maximal ramp push with consistent kinematics and loads.

    Builds the seated posture (:func:`jaxbio.templates.seated_posture`), moves it by the
    protocol's drivers with the hands fixed on the bar and the feet on the floor, applies the
    bar force, and solves the root (floating-base) equations of inverse dynamics for the
    seat and feet reactions and CoPs (see :class:`SyntheticProtocol`), so that the
    whole-body Newton-Euler equations hold to round-off with the exact velocities and
    accelerations. Then samples the nine landmarks and the three force sensors and adds
    sensor noise.

    Args:
        skel: the seated model (:func:`jaxbio.templates.seated_sagittal_model`).
        protocol: the parameters (defaults: :class:`SyntheticProtocol`).
        seat_height: seat surface height [m]; None: from
            :func:`jaxbio.templates.seated_default_setup`.
        bar_height: bar height [m]; None: likewise.
        posture: extra keyword arguments for :func:`jaxbio.templates.seated_posture`.
        bodies: body of each load, default ``{"bar": "lower_arm", "seat": "thigh",
            "feet": "foot_sole"}``.

    Returns:
        A :class:`~jaxbio.trials.Trial` at ``protocol.rate_hz`` with the nine landmark
        markers and the plates ``seat``, ``feet`` (origins on their top surfaces) and
        ``bar`` (origin on the bar axis at the hands), forces on the body in the lab frame
        and moments about the plate origins. ``trial.truth`` holds the exact ``q``, ``qd``,
        ``qdd`` (nframe, 10), the loads (``bar_force``, ``seat_force``, ``seat_cop``,
        ``feet_force``, ``feet_cop``, (nframe, 3)), ``loads`` (:class:`ExternalLoads`),
        ``phase_times_s``, the setup (``seat_height``, ``bar_height``, ``bar_point``,
        ``posture``) and ``root_residual_max`` (whole-body Newton-Euler residual).
    """
    pr = protocol or SyntheticProtocol()
    bodies = bodies or {"bar": "lower_arm", "seat": "thigh", "feet": "foot_sole"}
    setup = templates.seated_default_setup(skel)
    seat_height = setup["seat_height"] if seat_height is None else float(seat_height)
    bar_height = setup["bar_height"] if bar_height is None else float(bar_height)
    q0 = templates.seated_posture(skel, seat_height, bar_height, **(posture or {}))
    n = int(round(pr.duration_s * pr.rate_hz)) + 1
    t = np.arange(n) / pr.rate_hz
    # drivers: hip x, hip z, pelvis pitch, trunk pitch, mtp
    _, drivers = _motion_constraints(skel, jnp.asarray(_fixed_points(skel, q0)))
    d0 = np.asarray(drivers(jnp.asarray(q0)))
    delta = np.array(
        [pr.hip_shift_x, pr.hip_shift_z, pr.pelvis_tilt_change, pr.trunk_lean_change, 0.0]
    )
    s, ds, dds = pr.motion(t)
    q, qd, qdd = _solve_motion(
        skel, q0, d0 + s[:, None] * delta, ds[:, None] * delta, dds[:, None] * delta
    )
    x = np.asarray(_planar_markers_frames(skel, jnp.asarray(q)))
    mi = _landmark_index(skel)
    bar_point = x[0, mi["wrist"]].copy()
    heel, mt5 = x[0, mi["heel"]], x[0, mi["fifth_metatarsal_head"]]
    # bar force on the body (pushing forward means the bar pushes the body backwards)
    sf = pr.ramp(t)
    push = pr.push_baseline + pr.push_jump * sf
    F_bar = np.stack([-push, np.zeros(n), pr.bar_vertical_baseline + pr.bar_vertical_jump * sf], 1)
    P_bar = np.broadcast_to(bar_point, (n, 3)).copy()
    zeros = np.zeros((n, 3))
    # whole-body wrench the supports must supply: the root reaction with the bar load only
    force = np.stack([F_bar, zeros, zeros], 1)
    point = np.stack([P_bar, P_bar, P_bar], 1)
    jf, jm, _ = batched_inverse_dynamics(
        skel, q, qd, qdd, _loads(skel, bodies, force, point, np.zeros((n, 3, 3)))
    )
    Fw, Mw = jf[:, 0], jm[:, 0]
    p0 = q[:, :2]  # pelvis origin (x, z): the root slides
    weight = float(skel.total_mass) * float(-np.asarray(skel.gravity)[2])
    R_FZ = pr.feet_vertical_fraction * weight + pr.feet_vertical_change * sf
    R_FX = pr.feet_friction_share * Fw[:, 0]
    R_SX = Fw[:, 0] - R_FX
    R_SZ = Fw[:, 2] - R_FZ
    X_PF = heel[0] + pr.feet_cop_start * (mt5[0] - heel[0]) + pr.feet_cop_shift * sf
    Z_PF = heel[2]
    # y-moment about the pelvis origin: sum over supports of (z - z0) Fx - (x - x0) Fz = Mw_y
    m_feet = (Z_PF - p0[:, 1]) * R_FX - (X_PF - p0[:, 0]) * R_FZ
    X_PS = p0[:, 0] + ((seat_height - p0[:, 1]) * R_SX - (Mw[:, 1] - m_feet)) / R_SZ
    seat_force = np.stack([R_SX, np.zeros(n), R_SZ], 1)
    feet_force = np.stack([R_FX, np.zeros(n), R_FZ], 1)
    seat_cop = np.stack([X_PS, np.zeros(n), np.full(n, seat_height)], 1)
    feet_cop = np.stack([X_PF, np.zeros(n), np.full(n, Z_PF)], 1)
    force = np.stack([F_bar, seat_force, feet_force], 1)
    point = np.stack([P_bar, seat_cop, feet_cop], 1)
    loads = _loads(skel, bodies, force, point, np.zeros((n, 3, 3)))
    jf, jm, _ = batched_inverse_dynamics(skel, q, qd, qdd, loads)
    root_residual = float(max(np.abs(jf[:, 0]).max(), np.abs(jm[:, 0]).max()))
    # sensors: plate origins on the top surfaces, bar origin on the bar axis
    seat_origin = np.array(
        [
            0.5 * (x[0, mi["greater_trochanter"], 0] + x[0, mi["lateral_condyle"], 0]),
            0.0,
            seat_height,
        ]
    )
    feet_origin = np.array([0.5 * (heel[0] + mt5[0]), 0.0, Z_PF])
    rng = np.random.default_rng(pr.seed)

    def noisy(a, absolute):
        if not pr.noise:
            return a.copy()
        sd = pr.force_relative * np.abs(a) + absolute
        return a + sd * rng.standard_normal(a.shape)

    plates = []
    for name, F, P, o in (
        ("seat", seat_force, seat_cop, seat_origin),
        ("feet", feet_force, feet_cop, feet_origin),
        ("bar", F_bar, P_bar, bar_point),
    ):
        M = _cross(P - o, F)
        half = 0.25 if name != "bar" else 0.02
        corners = o + np.array(
            [[half, half, 0], [-half, half, 0], [-half, -half, 0], [half, -half, 0]]
        )
        plates.append(
            PlateRecord(
                force=noisy(F, pr.force_absolute),
                moment=noisy(M, pr.moment_absolute),
                origin=o,
                rotation=np.eye(3),
                rate=pr.rate_hz,
                corners=corners,
                name=name,
            )
        )
    landmarks = [mi[k] for k in templates.SEATED_LANDMARKS]
    markers = x[:, landmarks].copy()
    if pr.noise:
        markers = markers + pr.marker_sd * rng.standard_normal(markers.shape)
    truth = {
        "q": q,
        "qd": qd,
        "qdd": qdd,
        "markers": x[:, landmarks].copy(),
        "bar_force": F_bar,
        "bar_point": bar_point,
        "seat_force": seat_force,
        "seat_cop": seat_cop,
        "feet_force": feet_force,
        "feet_cop": feet_cop,
        "loads": loads,
        "phase_times_s": (pr.onset_s, pr.plateau_s),
        "seat_height": seat_height,
        "bar_height": bar_height,
        "posture": q0,
        "root_residual_max": root_residual,
        "protocol": asdict(pr),
    }
    return Trial(
        time=t,
        marker_names=tuple(templates.SEATED_LANDMARKS),
        markers=markers,
        rate=pr.rate_hz,
        plates=plates,
        events={"push_onset": [pr.onset_s], "push_plateau": [pr.plateau_s]},
        truth=truth,
        meta={"source": "synthetic", "seed": pr.seed, "noise": pr.noise},
    )


# ---------------------------------------------------------------------------------------------
# Analyses
# ---------------------------------------------------------------------------------------------


class PhaseTimes(NamedTuple):
    """Phase boundaries of a ramp push.

    Attributes:
        onset_s: end of the initial phase [s] (force leaves the baseline).
        plateau_s: end of the transient phase [s] (force within a few % of the plateau).
        onset_index, plateau_index: first sample at or after each boundary.
        baseline: initial force level [N].
        plateau: final force level [N].
    """

    onset_s: float
    plateau_s: float
    onset_index: int
    plateau_index: int
    baseline: float
    plateau: float

    @property
    def jump(self) -> float:
        """Plateau minus baseline [N]."""
        return self.plateau - self.baseline


def detect_phases(
    time,
    force,
    *,
    onset_fraction: float = 0.05,
    plateau_fraction: float = 0.05,
    baseline_s: float = 0.1,
    plateau_window_s: float = 1.0,
    hold_s: float = 0.02,
    smooth_hz: float | None = None,
) -> PhaseTimes:
    """Initial, transient and final phases from the pushing force (the paper's convention).

    The baseline is the median force over the first ``baseline_s`` and the plateau the
    median over the last ``plateau_window_s``. The onset is where the force first rises by
    ``onset_fraction`` of the jump and stays above for ``hold_s``; the end of the transient
    is where it first comes within ``plateau_fraction`` of the jump below the plateau and
    stays there for ``hold_s``. Both times are interpolated linearly between samples. The
    force approaches its plateau slowly, so noise makes that crossing early: with
    ``smooth_hz`` it is found on the force low-passed further at ``smooth_hz`` (zero-phase
    Butterworth, which leaves the smooth approach itself unbiased).

    Args:
        time: sample times [s], (nframe,).
        force: the horizontal pushing force [N], (nframe,) (positive when pushing; low-pass
            filtered data).
        onset_fraction: onset threshold as a fraction of the jump.
        plateau_fraction: distance below the plateau, as a fraction of the jump, that ends
            the transient.
        baseline_s: window of the baseline level at the start [s].
        plateau_window_s: window of the plateau level at the end [s].
        hold_s: how long a threshold must stay crossed [s].
        smooth_hz: extra low-pass for the plateau crossing [Hz], or None.

    Returns:
        :class:`PhaseTimes`.

    Raises:
        ValueError: for mismatched or non-finite inputs, or when the force never crosses the
            thresholds (no ramp in the record).
    """
    t = np.asarray(time, dtype=np.float64)
    f = np.asarray(force, dtype=np.float64)
    if t.ndim != 1 or f.shape != t.shape:
        raise ValueError(
            f"`time` and `force` must be 1-D of equal length, got {t.shape}, {f.shape}"
        )
    if not (np.isfinite(t).all() and np.isfinite(f).all()):
        raise ValueError("`time` and `force` must be finite")
    dt = float(np.median(np.diff(t)))
    base = float(np.median(f[t <= t[0] + baseline_s]))
    plat = float(np.median(f[t >= t[-1] - plateau_window_s]))
    jump = plat - base
    if not abs(jump) > 0:
        raise ValueError("the force has no jump between baseline and plateau")
    u = (f - base) / jump
    hold = max(1, int(round(hold_s / dt)))

    def first_stay(mask, start):
        run = 0
        for k in range(start, len(mask)):
            run = run + 1 if mask[k] else 0
            if run >= hold:
                return k - hold + 1
        return None

    k_on = first_stay(u >= onset_fraction, 0)
    if k_on is None or k_on == 0:
        raise ValueError(
            f"the force never rises by {onset_fraction} of the jump after a baseline "
            f"(baseline {base:.3g} N, plateau {plat:.3g} N)"
        )
    u_on = u
    if smooth_hz is not None:
        u = (signals.lowpass(f, smooth_hz, 1.0 / dt) - base) / jump
    k_pl = first_stay(u >= 1.0 - plateau_fraction, k_on)
    if k_pl is None:
        raise ValueError(f"the force never reaches {1 - plateau_fraction} of the plateau")

    def crossing(k, level, u):
        u0, u1 = u[k - 1], u[k]
        w = (level - u0) / (u1 - u0) if u1 != u0 else 1.0
        return float(t[k - 1] + min(max(w, 0.0), 1.0) * (t[k] - t[k - 1]))

    return PhaseTimes(
        onset_s=crossing(k_on, onset_fraction, u_on),
        plateau_s=crossing(k_pl, 1.0 - plateau_fraction, u),
        onset_index=int(k_on),
        plateau_index=int(k_pl),
        baseline=base,
        plateau=plat,
    )


def fictitious_sections(skel: Skeleton, q, loads: ExternalLoads) -> tuple[np.ndarray, np.ndarray]:
    """Quasi-static joint efforts of a planar model by the method of fictitious sections.

    The paper's equations (3)-(5), written for any planar tree: cutting every joint, each
    segment ``i`` is in static equilibrium under its weight, its external loads, the effort
    ``(F_i, M_i)`` of its parent and the reactions ``(-F_c, -M_c)`` of its children, so from
    the leaves inwards ``F_i = sum_c F_c - sum_e f_e - m_i g`` and
    ``M_i = sum_c [M_c + (o_c - o_i) x F_c] - sum_e [(p_e - o_i) x f_e + tau_e]
    - (G_i - o_i) x m_i g`` (y components in the x-z plane). An independent numpy
    implementation (plane geometry from :func:`jaxbio.templates.planar_forward_kinematics`),
    used to check :func:`jaxbio.dynamics.inverse_dynamics` at zero velocity and acceleration.

    Args:
        skel: a planar model.
        q: configurations (nframe, nq).
        loads: loads with a leading time axis, world frame.

    Returns:
        ``(force (nframe, nbody, 2) as (Fx, Fz), moment (nframe, nbody) My about the body
        origin)``; for the root body, the residual the world would have to supply.
    """
    q = np.asarray(q, dtype=np.float64)
    pitch, origin = (np.asarray(a) for a in _planar_fk_frames(skel, jnp.asarray(q)))
    com = np.asarray(skel.com)
    c, s = np.cos(pitch), np.sin(pitch)
    G = np.stack(
        [
            origin[..., 0] + c * com[:, 0] + s * com[:, 2],
            origin[..., 1] - s * com[:, 0] + c * com[:, 2],
        ],
        -1,
    )
    m = np.asarray(skel.mass)
    g = np.asarray(skel.gravity)[[0, 2]]
    fe = np.asarray(loads.force)[..., [0, 2]]
    pe = np.asarray(loads.point)[..., [0, 2]]
    te = np.asarray(loads.moment)[..., 1]

    def my(r, f):  # y component of r x f in the x-z plane
        return r[..., 1] * f[..., 0] - r[..., 0] * f[..., 1]

    nb = skel.nbody
    F = np.zeros(q.shape[:1] + (nb, 2))
    M = np.zeros(q.shape[:1] + (nb,))
    for i in reversed(range(nb)):
        o = origin[:, i]
        Fi = -m[i] * g - np.zeros_like(o)
        Mi = -my(G[:, i] - o, m[i] * g)
        for k, b in enumerate(loads.body):
            if b == i:
                Fi = Fi - fe[:, k]
                Mi = Mi - my(pe[:, k] - o, fe[:, k]) - te[:, k]
        for ch in skel.children[i]:
            Fi = Fi + F[:, ch]
            Mi = Mi + M[:, ch] + my(origin[:, ch] - o, F[:, ch])
        F[:, i], M[:, i] = Fi, Mi
    return F, M


def recompute_bar_wrench(
    skel: Skeleton, q, qd, qdd, loads: ExternalLoads, bar: int, bar_point
) -> tuple[np.ndarray, np.ndarray]:
    """Validation 1 of the paper: the bar wrench that closes the whole-body equations.

    The bar load is removed and inverse dynamics run with the other measured loads; the
    root reaction that remains is what the bar must supply: its force, and its moment about
    ``bar_point`` (zero for a freely rotating bar if the data are consistent).

    Args:
        skel: the model.
        q: configurations (nframe, nq).
        qd: velocities (nframe, nv).
        qdd: accelerations (nframe, nv).
        loads: all loads (with a leading time axis).
        bar: index of the bar load in ``loads``.
        bar_point: point of the bar [m], (3,) or (nframe, 3).

    Returns:
        ``(force (nframe, 3), moment about bar_point (nframe, 3))`` on the body.
    """
    f = np.array(loads.force)
    mom = np.array(loads.moment)
    f[:, bar] = 0.0
    mom[:, bar] = 0.0
    jf, jm, _ = batched_inverse_dynamics(
        skel, q, qd, qdd, ExternalLoads(loads.body, f, np.asarray(loads.point), mom)
    )
    p0 = np.zeros((q.shape[0], 3))
    _, origin = _planar_fk_frames(skel, jnp.asarray(q))
    origin = np.asarray(origin)
    p0[:, 0], p0[:, 2] = origin[:, 0, 0], origin[:, 0, 1]
    F = jf[:, 0]
    M = jm[:, 0] - np.cross(np.broadcast_to(bar_point, F.shape) - p0, F)
    return F, M


def gaughran_dempster(
    weight: float, com_x, seat_cop, seat_force, feet_cop, feet_force, bar_point, bar_force
) -> np.ndarray:
    """Pushing force predicted by the static whole-body moment balance, eq. (7).

    ``||F_X|| = (d M g - d' R_FZ + h_S R_SX - l_W F_Z) / h`` with ``d = X_g - X_PS``,
    ``d' = X_PF - X_PS``, ``l_W = X_bar - X_PS`` and the seat and bar heights ``h_S``, ``h``
    above the feet CoP (Gaughran and Dempster 1956, as adapted in the paper). It is the
    moment balance about the point of the floor below the seat CoP, exact at equilibrium
    when the supports exert no free moments and the feet CoP is on the floor.

    Args:
        weight: body weight M g [N].
        com_x: global CM x [m], (nframe,).
        seat_cop: seat CoP [m], (nframe, 3).
        seat_force: seat force on the body [N], (nframe, 3).
        feet_cop: feet CoP [m], (nframe, 3).
        feet_force: feet force on the body [N], (nframe, 3).
        bar_point: bar position [m], (3,) or (nframe, 3).
        bar_force: bar force on the body [N], (nframe, 3).

    Returns:
        The predicted pushing force ``||F_X||`` [N], (nframe,).
    """
    seat_cop, feet_cop = np.asarray(seat_cop), np.asarray(feet_cop)
    bar_point = np.broadcast_to(bar_point, seat_cop.shape)
    d = np.asarray(com_x) - seat_cop[:, 0]
    d1 = feet_cop[:, 0] - seat_cop[:, 0]
    lw = bar_point[:, 0] - seat_cop[:, 0]
    h_s = seat_cop[:, 2] - feet_cop[:, 2]
    h = bar_point[:, 2] - feet_cop[:, 2]
    return (d * weight - d1 * feet_force[:, 2] + h_s * seat_force[:, 0] - lw * bar_force[:, 2]) / h


@dataclass
class SeatedPushResults:
    """Everything :func:`analyse` computes for one trial (numpy arrays, SI units).

    Attributes:
        time: (nframe,) [s].
        joints: joint names (:data:`jaxbio.templates.SEATED_JOINTS`).
        q, qd, qdd: filtered coordinates and derivatives (nframe, nq).
        dynamic, quasi_static: joint efforts (nframe, njoint, 3) as (Fx [N], Fz [N],
            My [N m]) (see the module docstring for the convention).
        root_residual: force and moment the world would still have to apply to the pelvis,
            (nframe, 3) as (Fx, Fz, My): the inconsistency of the data.
        com: global CM (nframe, 3); segment_com (nframe, nbody, 3).
        segment_acceleration: CoM accelerations of the segments (nframe, nbody, 3).
        seat_force, feet_force, bar_force: filtered measured loads on the body (nframe, 3).
        seat_cop, feet_cop: CoPs (nframe, 3); cop: global CoP of seat + feet on the floor.
        bar_point: (3,).
        push: pushing force -Fx of the bar (nframe,).
        phases: :class:`PhaseTimes`.
        bar_recomputed: recomputed bar force (nframe, 3); bar_error_pct: (nframe,) error in %
            of the peak measured bar force.
        at_rest_difference: max |inverse dynamics at rest - fictitious sections| per frame.
        gaughran_dempster: eq. (7) force (nframe,).
        summary: the numbers of ``summary.json``.
        markers: measured landmark positions used (nframe, nlandmark, 3).
        model_markers: the model's markers at ``q`` (nframe, nmarker, 3), with
            ``marker_acceleration`` (nframe, nmarker, 3).
        loads: the loads used (:data:`LOAD_ORDER`, leading time axis).
        inertial_segments: the segments of ``summary["inertial_terms"]``.
        skeleton: the model.
    """

    time: np.ndarray
    joints: tuple
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    dynamic: np.ndarray
    quasi_static: np.ndarray
    root_residual: np.ndarray
    com: np.ndarray
    segment_com: np.ndarray
    segment_acceleration: np.ndarray
    seat_force: np.ndarray
    feet_force: np.ndarray
    bar_force: np.ndarray
    seat_cop: np.ndarray
    feet_cop: np.ndarray
    cop: np.ndarray
    bar_point: np.ndarray
    push: np.ndarray
    phases: PhaseTimes
    bar_recomputed: np.ndarray
    bar_error_pct: np.ndarray
    at_rest_difference: np.ndarray
    gaughran_dempster: np.ndarray
    summary: dict
    markers: np.ndarray
    model_markers: np.ndarray
    marker_acceleration: np.ndarray
    loads: ExternalLoads
    inertial_segments: tuple
    skeleton: Skeleton = field(repr=False)


def _plate(trial: Trial, name: str) -> PlateRecord:
    for p in trial.plates:
        if p.name == name:
            return p
    raise KeyError(
        f"trial has no plate named {name!r}; plates are {[p.name for p in trial.plates]}"
    )


def _filtered(record: PlateRecord, cutoff, order) -> PlateRecord:
    if cutoff is None:
        return record
    return PlateRecord(
        force=signals.lowpass(record.force, cutoff, record.rate, order=order),
        moment=signals.lowpass(record.moment, cutoff, record.rate, order=order),
        origin=record.origin,
        rotation=record.rotation,
        rate=record.rate,
        corners=record.corners,
        name=record.name,
    )


@eqx.filter_jit
def _point_frames(skel, q, qd, qdd, body, offset):
    def pts(a):
        return templates.planar_points(skel, a, body, offset)

    def frame(a, v, w):
        p, _ = jax.jvp(pts, (a,), (v,))
        # d2/dt2 p(q(t)) = J qdd + (d/dt J) qd
        acc_qd = jax.jvp(lambda b: jax.jvp(pts, (b,), (v,))[1], (a,), (v,))[1]
        return p, jax.jvp(pts, (a,), (w,))[1] + acc_qd

    return jax.vmap(frame)(q, qd, qdd)


def _point_accelerations(skel: Skeleton, q, qd, qdd, body, offset):
    """World positions and accelerations (nframe, npoint, 3) of body points (forward AD)."""
    p, acc = _point_frames(
        skel,
        jnp.asarray(q),
        jnp.asarray(qd),
        jnp.asarray(qdd),
        tuple(int(b) for b in body),
        jnp.asarray(offset),
    )
    return np.asarray(p), np.asarray(acc)


def _phase_masks(t, ph: PhaseTimes):
    initial = t < ph.onset_s
    final = t >= ph.plateau_s
    return initial, ~initial & ~final, final


def analyse(
    trial: Trial,
    skel: Skeleton,
    *,
    cutoff_hz: float | None = 25.0,
    kinematics_cutoff_hz: float | None = None,
    filter_order: int = 4,
    filter_forces: bool = True,
    plates: dict | None = None,
    bodies: dict | None = None,
    markers: dict | None = None,
    cop_threshold: float = 20.0,
    phase_options: dict | None = None,
    inertial_segments: tuple = ("pelvis", "thigh"),
    friction_coefficient: float = 0.35,
    seat_contact_fraction: float = 0.3,
    kinematics_override: tuple | None = None,
    progress: Callable[[str], None] | None = None,
) -> SeatedPushResults:
    """Run the paper's analyses on one trial.

    Pipeline: landmarks -> segment angles (:func:`jaxbio.templates.
    planar_coordinates_from_markers`) -> zero-phase low-pass at ``cutoff_hz`` and
    derivatives (:func:`jaxbio.signals.derivatives`) -> plates low-passed alike, CoPs
    (:mod:`jaxbio.forceplates`) and loads (seat -> thigh, feet -> foot sole, bar ->
    lower arm) -> dynamic and quasi-static joint efforts (:func:`batched_inverse_dynamics`)
    -> CM and CoP, phases, validations, eq. (7), inertial terms.

    Args:
        trial: the recording (markers at the nine landmarks and the three plates).
        skel: the seated model of the subject.
        cutoff_hz: low-pass cutoff of the plate channels, and of the coordinates unless
            ``kinematics_cutoff_hz`` is given [Hz] (None: no filtering).
        kinematics_cutoff_hz: low-pass cutoff of the landmark-derived coordinates before
            differentiation [Hz] (None: ``cutoff_hz``).
        filter_order: Butterworth order per pass.
        filter_forces: low-pass the plate channels too.
        plates: plate name of each load, default ``{"bar": "bar", "seat": "seat",
            "feet": "feet"}``.
        bodies: body of each load, default ``{"bar": "lower_arm", "seat": "thigh",
            "feet": "foot_sole"}``.
        markers: trial label of each landmark when they differ from the landmark names.
        cop_threshold: minimum vertical force for a CoP [N].
        phase_options: keyword arguments of :func:`detect_phases`.
        inertial_segments: segments whose inertial terms are compared with the force jump
            (the paper's sacrum and knees: pelvis and thigh).
        friction_coefficient: for the slip margins of seat and feet.
        seat_contact_fraction: thigh length resting on the seat (the paper's 30 %), for the
            seat CoP range reported against the contact area.
        kinematics_override: ``(q, qd, qdd)`` to use instead of the marker-derived
            coordinates (e.g. the ground truth of a synthetic trial).
        progress: called with a short message at each stage.

    Returns:
        :class:`SeatedPushResults`.
    """
    say = progress or (lambda msg: None)
    plates = plates or {"bar": "bar", "seat": "seat", "feet": "feet"}
    bodies = bodies or {"bar": "lower_arm", "seat": "thigh", "feet": "foot_sole"}
    rate = float(trial.rate)
    t = np.asarray(trial.time, dtype=np.float64)
    n = t.shape[0]
    # --- kinematics
    labels = {k: (markers or {}).get(k, k) for k in templates.SEATED_LANDMARKS}
    cols = []
    for k in templates.SEATED_LANDMARKS:
        if labels[k] not in trial.marker_names:
            raise KeyError(
                f"trial has no marker {labels[k]!r} for landmark {k!r}; markers are "
                f"{list(trial.marker_names)}"
            )
        cols.append(trial.marker_names.index(labels[k]))
    X = np.asarray(trial.markers, dtype=np.float64)[:, cols]
    if kinematics_override is not None:
        q, qd, qdd = (np.asarray(a, dtype=np.float64) for a in kinematics_override)
        say("kinematics: using the given coordinates")
    else:
        say("kinematics: segment angles from landmarks, low-pass, derivatives")
        q_raw = templates.planar_coordinates_from_markers(skel, X, templates.SEATED_LANDMARKS)
        kc = cutoff_hz if kinematics_cutoff_hz is None else kinematics_cutoff_hz
        q, qd, qdd = signals.derivatives(q_raw, rate, cutoff_hz=kc, filter_order=filter_order)
    # --- loads
    say("loads: plates -> forces, centres of pressure, loads on segments")
    fc = cutoff_hz if filter_forces else None
    rec = {k: _filtered(_plate(trial, plates[k]), fc, filter_order) for k in LOAD_ORDER}
    for k, r in rec.items():
        if r.force.shape[0] != n or not math.isclose(r.rate, rate):
            raise ValueError(
                f"plate {plates[k]!r} has {r.force.shape[0]} samples at {r.rate} Hz; resample "
                f"it to the {n} marker frames at {rate} Hz first (jaxbio.signals.resample)"
            )
    seat_w = forceplates.record_wrench(rec["seat"], threshold=cop_threshold)
    feet_w = forceplates.record_wrench(rec["feet"], threshold=cop_threshold)
    seat_out = forceplates.record_outputs(rec["seat"], threshold=cop_threshold)
    feet_out = forceplates.record_outputs(rec["feet"], threshold=cop_threshold)
    bar_rec = rec["bar"]
    bar_point = np.asarray(bar_rec.origin, dtype=np.float64)
    # the bar acts through its axis: keep its force at the dynamometer origin plus its moment
    force = np.stack([bar_rec.force, seat_w.force, feet_w.force], 1)
    point = np.stack([np.broadcast_to(bar_point, (n, 3)), seat_w.point, feet_w.point], 1)
    moment = np.stack([bar_rec.moment, seat_w.moment, feet_w.moment], 1)
    loads = _loads(skel, bodies, force, point, moment)
    # --- dynamics
    say("dynamics: inverse dynamics over all frames (jit, vmap)")
    jf_d, jm_d, _ = batched_inverse_dynamics(skel, q, qd, qdd, loads)
    z = np.zeros_like(qd)
    jf_s, jm_s, _ = batched_inverse_dynamics(skel, q, z, z, loads)
    jidx = [skel.body_index(JOINT_BODIES[j]) for j in templates.SEATED_JOINTS]

    def efforts(jf, jm):
        return np.stack([jf[:, jidx, 0], jf[:, jidx, 2], jm[:, jidx, 1]], -1)

    dyn, qs = efforts(jf_d, jm_d), efforts(jf_s, jm_s)
    root = np.stack([jf_d[:, 0, 0], jf_d[:, 0, 2], jm_d[:, 0, 1]], -1)
    say("validation: fictitious sections at rest, bar force recomputation")
    F_fs, M_fs = fictitious_sections(skel, q, loads)
    rest_diff = np.maximum(
        np.abs(jf_s[:, :, [0, 2]] - F_fs).max(axis=(1, 2)), np.abs(jm_s[:, :, 1] - M_fs).max(1)
    )
    bar_k = LOAD_ORDER.index("bar")
    F_rec, M_rec = recompute_bar_wrench(skel, q, qd, qdd, loads, bar_k, bar_point)
    F_meas = bar_rec.force
    peak = float(np.max(np.linalg.norm(F_meas[:, [0, 2]], axis=1)))
    err_pct = 100.0 * np.linalg.norm((F_rec - F_meas)[:, [0, 2]], axis=1) / peak
    # --- CM, CoP, accelerations
    say("CM, CoP, segment accelerations")
    nb, nm = skel.nbody, len(skel.marker_names)
    pts, acc = _point_accelerations(
        skel,
        q,
        qd,
        qdd,
        (*range(nb), *skel.marker_body),
        np.concatenate([np.asarray(skel.com), np.asarray(skel.marker_pos)]),
    )
    seg_com, seg_acc = pts[:, :nb], acc[:, :nb]
    model_markers, marker_acc = pts[:, nb : nb + nm], acc[:, nb : nb + nm]
    m = np.asarray(skel.mass)
    com = (seg_com * m[None, :, None]).sum(1) / m.sum()
    Fs, Ff = seat_w.force, feet_w.force
    Ps, Pf = seat_out.cop, feet_out.cop
    # global CoP of the supports on the floor plane z = z_feet: zero y-moment of seat + feet
    z0 = Pf[:, 2]
    Fz = Fs[:, 2] + Ff[:, 2]
    cop_x = (Ps[:, 0] * Fs[:, 2] + Pf[:, 0] * Ff[:, 2] - (Ps[:, 2] - z0) * Fs[:, 0]) / Fz
    cop = np.stack([cop_x, np.zeros(n), z0], 1)
    # --- phases
    push = -F_meas[:, 0]
    ph = detect_phases(t, push, **(phase_options or {}))
    initial, transient, final = _phase_masks(t, ph)
    # --- eq. (7)
    weight = float(skel.total_mass) * float(-np.asarray(skel.gravity)[2])
    gd = gaughran_dempster(weight, com[:, 0], Ps, Fs, Pf, Ff, bar_point, F_meas)
    # --- inertial terms: m_i |a_i| of each segment
    inertial = m[None, :] * np.linalg.norm(seg_acc[..., [0, 2]], axis=-1)
    inertial_x = m[None, :] * np.abs(seg_acc[..., 0])
    jump = ph.jump
    inert = {}
    for name in inertial_segments:
        b = skel.body_index(name)
        inert[name] = {
            "max_norm_N": float(inertial[transient, b].max()) if transient.any() else 0.0,
            "max_horizontal_N": float(inertial_x[transient, b].max()) if transient.any() else 0.0,
        }
        inert[name]["pct_of_jump"] = 100.0 * inert[name]["max_norm_N"] / abs(jump)
    diff = dyn - qs

    def phase_max(mask):
        if not mask.any():
            return {j: [0.0, 0.0, 0.0] for j in templates.SEATED_JOINTS}
        v = np.abs(diff[mask]).max(0)
        return {j: v[k].tolist() for k, j in enumerate(templates.SEATED_JOINTS)}

    mu = friction_coefficient
    troch = model_markers[:, skel.marker_index("greater_trochanter")]
    rel_seat = Ps[:, 0] - troch[:, 0]
    L_thigh = float(np.linalg.norm(np.asarray(skel.body_pos[skel.body_index("shank")])))
    summary = {
        "frames": int(n),
        "rate_hz": rate,
        "duration_s": float(t[-1] - t[0]),
        "phase_times_s": [ph.onset_s, ph.plateau_s],
        "phase_indices": [ph.onset_index, ph.plateau_index],
        "push_baseline_N": ph.baseline,
        "push_plateau_N": ph.plateau,
        "push_jump_N": jump,
        "bar_force_error_mean_pct": float(err_pct.mean()),
        "bar_force_error_max_pct": float(err_pct.max()),
        "bar_moment_recomputed_max_abs_Nm": float(np.abs(M_rec[:, 1]).max()),
        "quasi_static_equals_dynamic_at_rest_max_abs": float(rest_diff.max()),
        "root_residual_max_abs": {
            "Fx_N": float(np.abs(root[:, 0]).max()),
            "Fz_N": float(np.abs(root[:, 1]).max()),
            "My_Nm": float(np.abs(root[:, 2]).max()),
        },
        "gaughran_dempster_fx_final_N": float(gd[final].mean()),
        "measured_fx_final_N": float(push[final].mean()),
        "gaughran_dempster_error_final_pct": float(
            100.0 * (gd[final].mean() - push[final].mean()) / push[final].mean()
        ),
        "inertial_terms": inert,
        "dynamic_minus_quasi_static_max_abs": {
            "initial": phase_max(initial),
            "transient": phase_max(transient),
            "final": phase_max(final),
            "columns": ["Fx_N", "Fz_N", "My_Nm"],
        },
        "com_x_range_m": float(np.ptp(com[:, 0])),
        "com_z_range_m": float(np.ptp(com[:, 2])),
        "cop_x_range_m": float(np.ptp(cop_x)),
        "seat_cop_x_shift_m": float(Ps[final, 0].mean() - Ps[initial, 0].mean()),
        "feet_cop_x_shift_m": float(Pf[final, 0].mean() - Pf[initial, 0].mean()),
        "d_final_minus_initial_m": float(
            (com[final, 0] - Ps[final, 0]).mean() - (com[initial, 0] - Ps[initial, 0]).mean()
        ),
        "seat_cop_from_trochanter_m": [float(rel_seat.min()), float(rel_seat.max())],
        "seat_contact_length_m": seat_contact_fraction * L_thigh,
        "slip_ratio_max": {
            "seat": float(np.max(np.abs(Fs[:, 0]) / np.maximum(Fs[:, 2], 1e-9))),
            "feet": float(np.max(np.abs(Ff[:, 0]) / np.maximum(Ff[:, 2], 1e-9))),
            "friction_coefficient": mu,
        },
    }
    return SeatedPushResults(
        time=t,
        joints=tuple(templates.SEATED_JOINTS),
        q=q,
        qd=qd,
        qdd=qdd,
        dynamic=dyn,
        quasi_static=qs,
        root_residual=root,
        com=com,
        segment_com=seg_com,
        segment_acceleration=seg_acc,
        seat_force=Fs,
        feet_force=Ff,
        bar_force=F_meas,
        seat_cop=Ps,
        feet_cop=Pf,
        cop=cop,
        bar_point=bar_point,
        push=push,
        phases=ph,
        bar_recomputed=F_rec,
        bar_error_pct=err_pct,
        at_rest_difference=rest_diff,
        gaughran_dempster=gd,
        summary=summary,
        markers=X,
        model_markers=model_markers,
        marker_acceleration=marker_acc,
        loads=loads,
        inertial_segments=tuple(inertial_segments),
        skeleton=skel,
    )


# ---------------------------------------------------------------------------------------------
# Configuration, model, trial, outputs
# ---------------------------------------------------------------------------------------------


def _opt(kind, default, doc, **kw):
    return Option(kind, default, doc, **kw)


def _fraction(v):
    return None if 0.0 <= v <= 1.0 else "a number in [0, 1]"


def _window(v):
    return None if v[0] < v[1] else "an array [start, end] with start < end [s]"


SCHEMA = Table(
    {
        "study": study_table("seated_push", "seated maximal ramp pushing"),
        "subject": subject_table(),
        "model": Table(
            {
                "template": _opt(
                    str, "seated_sagittal", "body model", choices=("seated_sagittal",)
                ),
                "foot_sole_mass_fraction": _opt(
                    float, 0.3, "share of foot mass in the sole", minimum=0.01, maximum=0.6
                ),
                "seat_height_m": _opt(
                    float,
                    None,
                    "seat surface height [m] (default: popliteal height)",
                    positive=True,
                ),
                "bar_height_m": _opt(
                    float, None, "bar height [m] (default: 0.9 shoulder height)", positive=True
                ),
                "bar_distance_m": _opt(
                    float, None, "hip-to-bar horizontal distance [m]", positive=True
                ),
                "trunk_lean_deg": _opt(float, 5.0, "initial trunk pitch, forward [deg]"),
                "pelvis_tilt_deg": _opt(float, -15.0, "initial pelvis pitch [deg]"),
                "shank_tilt_deg": _opt(float, 5.0, "initial shank pitch [deg]"),
                "elbow_flexion_deg": _opt(float, 40.0, "initial elbow flexion [deg]"),
                "shoulder_flexion_deg": _opt(float, 70.0, "initial shoulder flexion [deg]"),
                "seat_contact_fraction": _opt(
                    float,
                    0.3,
                    "thigh length resting on the seat (the paper's 30 %)",
                    check=_fraction,
                ),
            },
            doc="the 8-segment sagittal model and the seated set-up",
        ),
        "trial": Table(
            {
                "source": _opt(
                    str, "synthetic", "where the trial comes from", choices=("synthetic", "file")
                ),
                "path": _opt(str, None, "C3D file (source = 'file')"),
                "seed": _opt(int, 0, "random seed of the sensor noise", minimum=0),
                "duration_s": _opt(float, 5.0, "length of the trial [s]", positive=True),
                "rate_hz": _opt(float, 250.0, "sample rate [Hz]", positive=True),
                "onset_s": _opt(float, 0.16, "end of the initial phase [s]", positive=True),
                "plateau_s": _opt(float, 0.82, "end of the transient phase [s]", positive=True),
                "ramp_exponent": _opt(float, 2.0, "ramp shape exponent", minimum=1.0),
                "push_baseline_N": _opt(float, 5.0, "initial pushing force [N]", minimum=0.0),
                "push_jump_N": _opt(float, 120.0, "rise of the pushing force [N]", positive=True),
                "bar_vertical_jump_N": _opt(
                    float, -20.0, "change of the bar's vertical force on the body [N]"
                ),
                "motion_duration_s": _opt(
                    float, 0.45, "duration of the postural motion [s]", positive=True
                ),
                "hip_shift_x_m": _opt(float, -0.01, "hip displacement along x [m]"),
                "hip_shift_z_m": _opt(float, -0.003, "hip displacement along z [m]"),
                "pelvis_tilt_change_deg": _opt(float, -6.0, "pelvis rotation [deg]"),
                "trunk_lean_change_deg": _opt(float, 10.0, "trunk rotation [deg]"),
                "feet_vertical_fraction": _opt(
                    float, 0.2, "feet share of body weight at rest", check=_fraction
                ),
                "feet_vertical_change_N": _opt(
                    float, -10.0, "change of the feet vertical force [N]"
                ),
                "feet_friction_share": _opt(
                    float, 0.2, "feet share of the horizontal reaction", check=_fraction
                ),
                "feet_cop_start": _opt(
                    float, 0.45, "initial feet CoP along heel-MT5", check=_fraction
                ),
                "feet_cop_shift_m": _opt(float, 0.03, "forward feet CoP shift [m]"),
                "noise": Table(
                    {
                        "enabled": _opt(bool, True, "add sensor noise"),
                        "marker_mm": _opt(float, 1.0, "marker noise SD [mm]", minimum=0.0),
                        "force_relative": _opt(
                            float, 0.01, "force noise SD, share of |F|", minimum=0.0
                        ),
                        "force_absolute_N": _opt(
                            float, 2.0, "force noise SD floor [N]", minimum=0.0
                        ),
                        "moment_absolute_Nm": _opt(
                            float, 0.2, "moment noise SD floor [N m]", minimum=0.0
                        ),
                    },
                    doc="sensor noise of the synthetic trial",
                ),
                "plates": Table(
                    {
                        "seat": _opt(str, "seat", "plate under the seat"),
                        "feet": _opt(str, "feet", "plate under the feet"),
                        "bar": _opt(str, "bar", "bar dynamometer"),
                    },
                    doc="plate names in the trial",
                ),
                "markers": Table(doc="landmark -> marker label when they differ", open_keys=True),
            },
            doc="the recording (synthetic or file)",
        ),
        "loads": Table(
            {
                "seat_body": _opt(
                    str, "thigh", "segment loaded by the seat", choices=("thigh", "pelvis")
                ),
                "feet_body": _opt(
                    str, "foot_sole", "segment loaded by the floor", choices=("foot_sole", "instep")
                ),
                "bar_body": _opt(
                    str, "lower_arm", "segment loaded by the bar", choices=("lower_arm",)
                ),
                "cop_threshold_N": _opt(
                    float, 20.0, "minimum vertical force for a CoP [N]", minimum=0.0
                ),
            },
            doc="which segment each sensor loads",
        ),
        "filter": Table(
            {
                "cutoff_hz": _opt(
                    float, 25.0, "low-pass cutoff of the force channels [Hz]", positive=True
                ),
                "kinematics_cutoff_hz": _opt(
                    float,
                    None,
                    "low-pass cutoff of the coordinates [Hz] (default: cutoff_hz)",
                    positive=True,
                ),
                "order": _opt(int, 4, "Butterworth order per pass", minimum=1, maximum=8),
                "forces": _opt(bool, True, "filter the force channels"),
            },
            doc="zero-phase Butterworth low-pass filtering",
        ),
        "analyses": Table(
            {
                "phases": Table(
                    {
                        "onset_fraction": _opt(
                            float,
                            0.05,
                            "onset threshold (share of jump)",
                            minimum=0.001,
                            maximum=0.5,
                        ),
                        "plateau_fraction": _opt(
                            float,
                            0.05,
                            "plateau threshold (share of jump)",
                            minimum=0.001,
                            maximum=0.5,
                        ),
                        "baseline_s": _opt(float, 0.1, "baseline window [s]", positive=True),
                        "plateau_window_s": _opt(float, 1.0, "plateau window [s]", positive=True),
                        "hold_s": _opt(
                            float, 0.02, "time a threshold must stay crossed [s]", minimum=0.0
                        ),
                        "smooth_hz": _opt(
                            float,
                            6.0,
                            "extra low-pass for the plateau crossing [Hz]",
                            positive=True,
                        ),
                    },
                    doc="phase detection from the pushing force",
                ),
                "inertial_segments": _opt(
                    list,
                    ["pelvis", "thigh"],
                    "segments whose inertial terms are compared with the force jump",
                    item=str,
                ),
                "friction_coefficient": _opt(
                    float, 0.35, "seat and feet friction coefficient", minimum=0.0
                ),
            },
            doc="analysis options",
        ),
        "output": Table(
            {
                "folder": _opt(
                    str, "outputs/seated_push", "output folder (relative to the working directory)"
                ),
                "tables": _opt(bool, True, "write CSV and .sto tables"),
                "figures": _opt(bool, True, "write the figures"),
                "animation": _opt(bool, True, "write the GIF animation"),
                "animation_frames": _opt(
                    int, 50, "frames of the animation", minimum=2, maximum=500
                ),
                "animation_window_s": _opt(
                    list,
                    [0.0, 1.5],
                    "time window animated [s]",
                    item=float,
                    length=2,
                    check=_window,
                ),
                "dpi": _opt(int, 150, "figure resolution", minimum=50, maximum=600),
            },
            doc="what to write",
        ),
    }
)
"""Schema of ``configs/seated_push.toml`` (see the file for the meaning of every key)."""


def build_model(cfg: dict) -> Skeleton:
    """The seated model of the configured subject."""
    sub, mod = cfg["subject"], cfg["model"]
    return templates.seated_sagittal_model(
        sub["mass_kg"],
        sub["stature_m"],
        sub["sex"],
        foot_sole_mass_fraction=mod["foot_sole_mass_fraction"],
    )


def _protocol(cfg: dict) -> SyntheticProtocol:
    tr, nz = cfg["trial"], cfg["trial"]["noise"]
    ph = cfg["analyses"]["phases"]
    return SyntheticProtocol(
        duration_s=tr["duration_s"],
        rate_hz=tr["rate_hz"],
        onset_s=tr["onset_s"],
        plateau_s=tr["plateau_s"],
        onset_fraction=ph["onset_fraction"],
        plateau_fraction=ph["plateau_fraction"],
        ramp_exponent=tr["ramp_exponent"],
        push_baseline=tr["push_baseline_N"],
        push_jump=tr["push_jump_N"],
        bar_vertical_jump=tr["bar_vertical_jump_N"],
        motion_duration_s=tr["motion_duration_s"],
        hip_shift_x=tr["hip_shift_x_m"],
        hip_shift_z=tr["hip_shift_z_m"],
        pelvis_tilt_change=math.radians(tr["pelvis_tilt_change_deg"]),
        trunk_lean_change=math.radians(tr["trunk_lean_change_deg"]),
        feet_vertical_fraction=tr["feet_vertical_fraction"],
        feet_vertical_change=tr["feet_vertical_change_N"],
        feet_friction_share=tr["feet_friction_share"],
        feet_cop_start=tr["feet_cop_start"],
        feet_cop_shift=tr["feet_cop_shift_m"],
        noise=nz["enabled"],
        marker_sd=1e-3 * nz["marker_mm"],
        force_relative=nz["force_relative"],
        force_absolute=nz["force_absolute_N"],
        moment_absolute=nz["moment_absolute_Nm"],
        seed=tr["seed"],
    )


def _posture_options(cfg: dict) -> dict:
    m = cfg["model"]
    return {
        "bar_distance": m["bar_distance_m"],
        "trunk_lean": math.radians(m["trunk_lean_deg"]),
        "pelvis_tilt": math.radians(m["pelvis_tilt_deg"]),
        "shank_tilt": math.radians(m["shank_tilt_deg"]),
        "elbow_flexion": math.radians(m["elbow_flexion_deg"]),
        "shoulder_flexion": math.radians(m["shoulder_flexion_deg"]),
    }


def _bodies(cfg: dict) -> dict:
    ld = cfg["loads"]
    return {"bar": ld["bar_body"], "seat": ld["seat_body"], "feet": ld["feet_body"]}


def load_trial(cfg: dict, skel: Skeleton, base: Path | None = None) -> Trial:
    """The configured trial: synthesised, or read from a C3D file.

    Raises:
        ConfigError: if ``trial.source = "file"`` and the path is missing, absent, or no C3D
            reader is available.
    """
    from ..config import ConfigError

    tr = cfg["trial"]
    if tr["source"] == "synthetic":
        if not tr["onset_s"] < tr["plateau_s"] < tr["duration_s"]:
            raise ConfigError(
                [
                    "`trial.onset_s`, `trial.plateau_s`, `trial.duration_s`: expected onset_s < "
                    f"plateau_s < duration_s, got {tr['onset_s']}, {tr['plateau_s']}, "
                    f"{tr['duration_s']}"
                ]
            )
        m = cfg["model"]
        return synthesize_trial(
            skel,
            _protocol(cfg),
            seat_height=m["seat_height_m"],
            bar_height=m["bar_height_m"],
            posture=_posture_options(cfg),
            bodies=_bodies(cfg),
        )
    if not tr["path"]:
        raise ConfigError(
            ["`trial.path`: expected a C3D file path when trial.source = 'file', got nothing"]
        )
    path = Path(tr["path"])
    if not path.is_absolute() and base is not None:
        path = base / path
    if not path.exists():
        raise ConfigError([f"`trial.path`: expected an existing file, got {str(path)!r}"])
    try:
        from ..io.c3d import read_c3d
    except ImportError as e:  # pragma: no cover - reader is part of the package
        raise ConfigError([f"`trial.source`: 'file' needs jaxbio.io.c3d.read_c3d ({e})"]) from e
    return read_c3d(path)


def _columns(prefix_joints, comps):
    return [f"{j}_{c}" for j in prefix_joints for c in comps]


def _write_csv(path: Path, header: list[str], data: np.ndarray):
    import os
    import tempfile

    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(",".join(header) + "\n")
        np.savetxt(fh, data, delimiter=",", fmt="%.10g")
    os.replace(tmp, path)


def _write_sto(path: Path, time, labels, data, name):
    try:
        from ..io.opensim_files import write_sto
    except ImportError:  # pragma: no cover - writer is part of the package
        write_sto = None
    if write_sto is not None:
        write_sto(path, time, list(labels), data, name=name)
        return
    import os
    import tempfile

    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(
            f"{name}\nversion=1\nnRows={len(time)}\nnColumns={len(labels) + 1}\n"
            "inDegrees=no\nendheader\n"
        )
        fh.write("\t".join(["time", *labels]) + "\n")
        np.savetxt(fh, np.column_stack([time, data]), delimiter="\t", fmt="%.12g")
    os.replace(tmp, path)


def write_outputs(
    res: SeatedPushResults,
    folder: Path,
    *,
    tables: bool = True,
    figures: bool = True,
    animation: bool = True,
    animation_frames: int = 50,
    animation_window_s=(0.0, 1.5),
    dpi: int = 150,
    title: str = "",
    extra_summary: dict | None = None,
    reference: dict | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[Path]:
    """Write tables, ``summary.json``, figures and the animation of one analysis.

    Files: ``joint_efforts_dynamic.{csv,sto}``, ``joint_efforts_quasi_static.{csv,sto}``,
    ``coordinates.sto`` (q, qd, qdd), ``loads.csv`` (filtered loads and CoPs, CM, global
    CoP, recomputed bar force), ``summary.json``, ``fig4_joint_efforts.png``,
    ``fig5_dynamic_vs_quasi_static.png``, ``fig5b_dynamic_minus_quasi_static.png``,
    ``fig6_com_cop.png``, ``fig7_configurations.png``, ``fig8_bar_force_accelerations.png``,
    ``fig_validation.png`` and ``animation.gif``. ``reference`` (exact values of a synthetic
    trial, ``{"marker_acceleration": ...}``) is drawn dashed in Fig. 8.

    Returns:
        The files written.
    """
    say = progress or (lambda msg: None)
    folder = Path(folder)
    out = []
    t = res.time
    comps = ("Fx_N", "Fz_N", "My_Nm")
    cols = _columns(res.joints, comps)
    if tables:
        say("tables: CSV and .sto")
        for name, arr in (("dynamic", res.dynamic), ("quasi_static", res.quasi_static)):
            flat = arr.reshape(len(t), -1)
            p = folder / f"joint_efforts_{name}.csv"
            _write_csv(p, ["time_s", *cols], np.column_stack([t, flat]))
            out.append(p)
            p = folder / f"joint_efforts_{name}.sto"
            _write_sto(p, t, cols, flat, f"joint_efforts_{name}")
            out.append(p)
        skel = res.skeleton
        labels = (
            [f"{n}" for n in skel.joint_names]
            + [f"{n}_u" for n in skel.joint_names]
            + [f"{n}_udot" for n in skel.joint_names]
        )
        p = folder / "coordinates.sto"
        _write_sto(p, t, labels, np.column_stack([res.q, res.qd, res.qdd]), "coordinates")
        out.append(p)
        header = ["time_s", "push_N"]
        blocks = [res.push[:, None]]
        for nm, a in (
            ("bar_force", res.bar_force),
            ("seat_force", res.seat_force),
            ("feet_force", res.feet_force),
            ("seat_cop", res.seat_cop),
            ("feet_cop", res.feet_cop),
            ("global_cop", res.cop),
            ("com", res.com),
            ("bar_force_recomputed", res.bar_recomputed),
        ):
            unit = "N" if "force" in nm else "m"
            header += [f"{nm}_x_{unit}", f"{nm}_z_{unit}"]
            blocks.append(a[:, [0, 2]])
        header += ["bar_force_error_pct", "gaughran_dempster_N"]
        blocks += [res.bar_error_pct[:, None], res.gaughran_dempster[:, None]]
        p = folder / "loads.csv"
        _write_csv(p, header, np.column_stack([t[:, None], *blocks]))
        out.append(p)
    summary = dict(res.summary)
    if extra_summary:
        summary.update(extra_summary)
    p = folder / "summary.json"
    import os
    import tempfile

    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".summary.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(summary, fh, indent=2, default=json_default)
        fh.write("\n")
    os.replace(tmp, p)
    out.append(p)
    if figures or animation:
        from .. import plotting

        if figures:
            say("figures: Figs. 4-8 and validation")
            out += plotting.seated_push_figures(
                res, folder, dpi=dpi, title=title, reference=reference
            )
        if animation:
            say(f"animation: {animation_frames} frames")
            p = folder / "animation.gif"
            plotting.animate_sagittal(
                res, p, frames=animation_frames, window_s=tuple(animation_window_s)
            )
            out.append(p)
    return out


def results_table(summary: dict) -> str:
    """A short plain-text table of the main results next to the paper's values."""
    ph = summary["phase_times_s"]
    inert = summary["inertial_terms"]
    rows = [
        ("phases: initial | transient | final [s]", f"{ph[0]:.3f} | {ph[1]:.3f}", "0.16 | 0.82"),
        (
            "bar force recomputed: mean / max error [%]",
            f"{summary['bar_force_error_mean_pct']:.3g} / {summary['bar_force_error_max_pct']:.3g}",
            "~0.01 (mean)",
        ),
        (
            "dynamic at rest vs quasi-static [N, N m]",
            f"{summary['quasi_static_equals_dynamic_at_rest_max_abs']:.2g}",
            "equal",
        ),
        ("pushing force, final phase: measured [N]", f"{summary['measured_fx_final_N']:.1f}", "-"),
        (
            "pushing force, final phase: eq. (7) [N]",
            f"{summary['gaughran_dempster_fx_final_N']:.1f}",
            "-",
        ),
        ("horizontal force jump [N]", f"{summary['push_jump_N']:.1f}", "~79 (22.4 N / 28.3 %)"),
    ]
    paper_inert = {"pelvis": ("22.4 N, 28.3 %", "sacrum"), "thigh": ("9.7 N, 12.2 %", "knees")}
    truth = summary.get("truth", {})
    for name, v in inert.items():
        ref, label = paper_inert.get(name, ("-", name))
        rows.append(
            (
                f"max m_i |a_i| in transient, {name} ({label})",
                f"{v['max_norm_N']:.2f} N, {v['pct_of_jump']:.1f} %",
                ref,
            )
        )
        tv = truth.get("inertial_terms_true_kinematics", {}).get(name)
        if tv:
            rows.append(
                (
                    "  same, exact kinematics (synthetic truth)",
                    f"{tv['max_norm_N']:.2f} N, {tv['pct_of_jump']:.1f} %",
                    "",
                )
            )
    if truth:
        rows.insert(
            2,
            (
                "  same, exact kinematics (synthetic truth)",
                f"{truth['bar_force_error_true_kinematics_mean_pct']:.3g} / "
                f"{truth['bar_force_error_true_kinematics_max_pct']:.3g}",
                "",
            ),
        )
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines = [f"{'result':<{w0}}  {'jaxbio':<{w1}}  paper", "-" * (w0 + w1 + 20)]
    lines += [f"{a:<{w0}}  {b:<{w1}}  {c}" for a, b, c in rows]
    return "\n".join(lines)


def truth_comparison(res: SeatedPushResults, trial: Trial) -> dict:
    """Results of a synthetic trial against its ground truth.

    With the exact kinematics (``trial.truth``) and the loads the analysis used: the bar
    force recomputation error (what remains is sensor noise and filtering of the loads) and
    the inertial terms; plus the phase detection error in samples.

    Returns:
        A dict (JSON-ready) with ``phase_times_s``, ``phase_error_samples``,
        ``bar_force_error_true_kinematics_mean_pct`` / ``_max_pct``,
        ``inertial_terms_true_kinematics`` and the set-up.
    """
    tr = trial.truth
    skel = res.skeleton
    q, qd, qdd = tr["q"], tr["qd"], tr["qdd"]
    F_rec, _ = recompute_bar_wrench(
        skel, q, qd, qdd, res.loads, LOAD_ORDER.index("bar"), res.bar_point
    )
    peak = float(np.max(np.linalg.norm(res.bar_force[:, [0, 2]], axis=1)))
    err = 100.0 * np.linalg.norm((F_rec - res.bar_force)[:, [0, 2]], axis=1) / peak
    _, acc = _point_accelerations(skel, q, qd, qdd, range(skel.nbody), np.asarray(skel.com))
    m = np.asarray(skel.mass)
    _, transient, _ = _phase_masks(res.time, res.phases)
    inert = {}
    for name in res.inertial_segments:
        b = skel.body_index(name)
        v = m[b] * np.linalg.norm(acc[transient, b][:, [0, 2]], axis=-1)
        inert[name] = {
            "max_norm_N": float(v.max()) if v.size else 0.0,
            "pct_of_jump": float(100.0 * v.max() / abs(res.phases.jump)) if v.size else 0.0,
        }
    tp = tr["phase_times_s"]
    return {
        "phase_times_s": list(tp),
        "phase_error_samples": [
            (res.phases.onset_s - tp[0]) * trial.rate,
            (res.phases.plateau_s - tp[1]) * trial.rate,
        ],
        "bar_force_error_true_kinematics_mean_pct": float(err.mean()),
        "bar_force_error_true_kinematics_max_pct": float(err.max()),
        "inertial_terms_true_kinematics": inert,
        "root_residual_max": tr["root_residual_max"],
        "seat_height_m": tr["seat_height"],
        "bar_height_m": tr["bar_height"],
    }


def run(config: StudyConfig, out_dir: Path, progress: Callable[[str], None] | None = None) -> dict:
    """Run the configured study and write its outputs into ``out_dir`` (an empty folder).

    Args:
        config: the validated configuration (:func:`jaxbio.config.load_study_config`).
        out_dir: the folder to write into (the caller makes it and moves it into place).
        progress: called with a message at each stage.

    Returns:
        The summary dict (also written as ``summary.json``).
    """
    say = progress or (lambda msg: None)
    cfg = config.data
    t0 = _time.perf_counter()
    say(
        f"model: {cfg['model']['template']} for {cfg['subject']['mass_kg']} kg, "
        f"{cfg['subject']['stature_m']} m, {cfg['subject']['sex']}"
    )
    skel = build_model(cfg)
    src = cfg["trial"]["source"]
    say(
        f"trial: {src}"
        + (
            " (solving posture, motion and support reactions; compiling inverse dynamics)"
            if src == "synthetic"
            else ""
        )
    )
    base = config.path.parent if config.path is not None else None
    trial = load_trial(cfg, skel, base)
    flt, an = cfg["filter"], cfg["analyses"]
    res = analyse(
        trial,
        skel,
        cutoff_hz=flt["cutoff_hz"],
        kinematics_cutoff_hz=flt["kinematics_cutoff_hz"],
        filter_order=flt["order"],
        filter_forces=flt["forces"],
        plates=dict(cfg["trial"]["plates"]),
        bodies=_bodies(cfg),
        markers=dict(cfg["trial"]["markers"]),
        cop_threshold=cfg["loads"]["cop_threshold_N"],
        phase_options=dict(an["phases"]),
        inertial_segments=tuple(an["inertial_segments"]),
        friction_coefficient=an["friction_coefficient"],
        seat_contact_fraction=cfg["model"]["seat_contact_fraction"],
        progress=say,
    )
    extra = {"study": cfg["study"]["name"], "config": cfg}
    reference = None
    if trial.truth:
        say("ground truth: phases, bar force and inertial terms with the exact kinematics")
        extra["truth"] = truth_comparison(res, trial)
        tr = trial.truth
        _, acc = _point_accelerations(
            skel, tr["q"], tr["qd"], tr["qdd"], skel.marker_body, np.asarray(skel.marker_pos)
        )
        reference = {"marker_acceleration": acc}
    o = cfg["output"]
    write_outputs(
        res,
        out_dir,
        tables=o["tables"],
        figures=o["figures"],
        animation=o["animation"],
        animation_frames=o["animation_frames"],
        animation_window_s=o["animation_window_s"],
        dpi=o["dpi"],
        title=cfg["study"]["name"],
        extra_summary=extra,
        reference=reference,
        progress=say,
    )
    summary = dict(res.summary)
    summary.update(extra)
    summary["elapsed_s"] = _time.perf_counter() - t0
    return summary
