"""Synthetic 3D trials with known truth for identification.

Jumps, squats, arm swings, a somersault-like rotation, gait-like support, lateral sway and a
trampoline flight.

How a trial is made consistent:

- joint coordinates follow designed smooth trajectories (keyframes joined by quintic
  smoothsteps, plus band-limited random motion), turned into quintic splines so that their
  velocities and accelerations are exact;
- the floating base is *integrated* (RK4, 1 ms sub-steps): at every instant the root
  accelerations solve the six root equations (linear and angular momentum balance) with the
  external loads of that instant. During flight the loads are zero, so the CoM is ballistic and
  the angular momentum about it is conserved; during contact a PD law on the root (feed-forward
  reference + position/orientation feedback) sets the required ground wrench, scaled by a smooth
  contact factor (ramps at touchdown and take-off) and realised as one force + centre of pressure
  (CoP) + free vertical moment per contact on the ground plane z = 0, split between the contacts
  in proportion to their contact factors with CoPs placed around the total CoP at the feet's
  relative positions (the split leaves the total wrench unchanged);
- the recorded loads are exactly those applied in the integration, so the root residual of the
  truth model is zero to round-off at every sample.

The feet are not kinematically constrained to the floor (the loads act at the CoP on the
contact body whatever its position); designs keep them near it. Everything numeric runs as one
vmapped, jitted scan over trials. Requires a free root joint and hinge/slide joints elsewhere.
"""

import math
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import spatial as sp
from ..kinematics import center_of_mass, marker_positions
from ..skeleton import Skeleton
from .fit import jit as _jit
from .losses import body_motion, momentum_residual
from .params import normal_pair, single_hinge_joints, with_hinge_axes


def _fast_jit(fun, static_argnums=()):
    return _jit(fun, fast_compile=True, static_argnums=static_argnums)


# ---- skeleton helpers ---------------------------------------------------------------------


def auto_markers(skel: Skeleton, radius: float = 0.05, per_body: int = 3) -> Skeleton:
    """Skeleton with ``per_body`` (3 or 4) markers on every body, placed around the segment.

    The segment axis runs from the body origin to its first child's origin (or to twice the
    CoM for a leaf); markers sit at 25/50/75 % (and 90 %) along it, ``radius`` off the axis in
    alternating perpendicular directions, like skin markers and clusters. Existing markers are
    replaced.
    """
    names, bodies, pos = [], [], []
    kids = skel.children
    for i, bn in enumerate(skel.body_names):
        if kids[i]:
            axis = np.asarray(skel.body_pos[kids[i][0]], float)
        else:
            axis = 2 * np.asarray(skel.com[i], float)
        L = np.linalg.norm(axis)
        if L < 1e-6:
            axis, L = np.array([0.0, 0.0, 0.1]), 0.1
        u = axis / L
        tmp = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
        e1 = np.cross(u, tmp)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        fr = [(0.25, e1), (0.5, e2), (0.75, -e1), (0.9, -e2)][:per_body]
        for k, (f, e) in enumerate(fr):
            names.append(f"{bn}_m{k}")
            bodies.append(i)
            pos.append(f * axis + radius * e)
    return Skeleton(
        body_names=skel.body_names,
        parent=skel.parent,
        joints=skel.joints,
        joint_body=skel.joint_body,
        mass=skel.mass,
        com=skel.com,
        inertia=skel.inertia,
        body_pos=skel.body_pos,
        body_quat=skel.body_quat,
        marker_names=tuple(names),
        marker_body=tuple(bodies),
        marker_pos=np.asarray(pos),
        gravity=skel.gravity,
    )


@dataclass
class Truth:
    """Ground truth of a perturbed skeleton (physical units).

    Attributes:
        skeleton: the true skeleton.
        mass: true masses [kg] (nbody,).
        com_ref: true CoM offsets in the *reference* body frame (before joint moves) [m].
        joint: true joint-centre offsets in the parent frame [m] (nbody, 3), zero for roots.
        axis: true unit axes of the tilted hinges (body frame), by joint index.
    """

    skeleton: Skeleton
    mass: np.ndarray
    com_ref: np.ndarray
    joint: np.ndarray
    axis: dict = field(default_factory=dict)


def perturb(
    skel: Skeleton,
    rng: np.random.Generator,
    *,
    mass_rel: float = 0.2,
    com_rel: float = 0.2,
    com_abs: float = 0.01,
    joint_range: tuple[float, float] = (0.01, 0.03),
    axis_deg: float = 0.0,
    axis_rng: np.random.Generator | None = None,
) -> Truth:
    """A "true" skeleton that differs from ``skel`` (the tables) as a real subject would.

    Masses: factors uniform in [1 - mass_rel, 1 + mass_rel], renormalised to the same total mass
    (redrawn until every factor stays within the bound). CoM offsets: each coordinate moves by
    a uniform fraction in [-com_rel, com_rel] of itself plus a uniform [-com_abs, com_abs] m.
    Inertias about the CoM scale with mass. Joint centres (every non-root body) move by a
    random direction of length uniform in ``joint_range``, within both segments (the body's
    CoM, markers and child joints keep their anatomical place), as in
    :class:`jaxbio.identification.ParamMap`. With ``axis_deg > 0``, the axis of every hinge that
    is its body's only joint (a knee, an elbow) tilts in a random direction by an angle uniform
    in [axis_deg / 2, axis_deg] degrees, drawn from ``axis_rng`` (default ``rng``, after all
    other draws) so that the rest of the truth does not depend on it.
    """
    m0 = np.asarray(skel.mass, float)
    M = m0.sum()
    for _ in range(1000):
        f = 1 + rng.uniform(-mass_rel, mass_rel, m0.size)
        m = m0 * f
        m *= M / m.sum()
        if np.all(np.abs(m / m0 - 1) <= mass_rel + 1e-12):
            break
    c0 = np.asarray(skel.com, float)
    com_ref = (
        c0
        + rng.uniform(-com_rel, com_rel, c0.shape) * c0
        + rng.uniform(-com_abs, com_abs, c0.shape)
    )
    J = np.asarray(skel.inertia, float) * (m / m0)[:, None, None]
    d = np.zeros((skel.nbody, 3))
    for i, p in enumerate(skel.parent):
        if p >= 0:
            v = rng.standard_normal(3)
            d[i] = v / np.linalg.norm(v) * rng.uniform(*joint_range)
    R0 = np.stack(
        [np.asarray(sp.quat_to_matrix(jnp.asarray(qq))) for qq in np.asarray(skel.body_quat)]
    )
    shift = -np.einsum("bji,bj->bi", R0, d)
    body_pos = np.asarray(skel.body_pos, float) + d
    for i, p in enumerate(skel.parent):
        if p >= 0:
            body_pos[i] += shift[p]
    com = com_ref + shift
    mpos = np.asarray(skel.marker_pos, float).copy()
    for k, b in enumerate(skel.marker_body):
        mpos[k] += shift[b]
    truth = eqx.tree_at(
        lambda s: (s.mass, s.com, s.inertia, s.body_pos, s.marker_pos),
        skel,
        tuple(jnp.asarray(x) for x in (m, com, J, body_pos, mpos)),
    )
    axes = {}
    if axis_deg > 0:
        r = rng if axis_rng is None else axis_rng
        for j in single_hinge_joints(skel, True):
            a0 = np.asarray(skel.joints[j].axis, float)
            a0 = a0 / np.linalg.norm(a0)
            e = normal_pair(a0)
            phi = r.uniform(0, 2 * np.pi)
            ang = np.radians(r.uniform(0.5 * axis_deg, axis_deg))
            axes[j] = np.cos(ang) * a0 + np.sin(ang) * (np.cos(phi) * e[0] + np.sin(phi) * e[1])
    truth = with_hinge_axes(truth, axes)
    return Truth(truth, m, com_ref, d, axes)


# ---- trial designs ------------------------------------------------------------------------


def smoothstep(x):
    """Quintic smoothstep 6x^5 - 15x^4 + 10x^3 on [0, 1] (C2 at both ends), clipped."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6 * x - 15) + 10)


def keyframes(t, times, values):
    """Piecewise quintic-smoothstep interpolation through (times, values) (C2), held outside."""
    t = np.asarray(t, float)
    out = np.full_like(t, float(values[0]))
    for k in range(len(times) - 1):
        s = smoothstep((t - times[k]) / max(times[k + 1] - times[k], 1e-9))
        out = np.where(t >= times[k], values[k] + (values[k + 1] - values[k]) * s, out)
    return out


def _random_motion(rng, t, amp, fmax=1.5):
    """Band-limited random motion: three sinusoids of random frequency/phase, tapered."""
    out = np.zeros_like(t)
    for _ in range(3):
        f = rng.uniform(0.3, fmax)
        out += amp / 3 * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out


@dataclass
class TrialDesign:
    """Host-side description of one synthetic trial.

    Attributes:
        name: label.
        duration: length [s].
        t: design time grid [s] (N,).
        root_pos: reference root position (N, 3) [m].
        root_euler: reference root orientation as (roll x, pitch y, yaw z) with
            R = Rz(yaw) Ry(pitch) Rx(roll), (N, 3) [rad].
        joints: joint coordinates after the root (N, nq - 7).
        contacts: for each contact, a list of (t_on, t_off) windows [s].
        kp, kd: root position PD gains per world axis before ``t_switch`` [1/s^2, 1/s].
        kp_after, kd_after: the same after ``t_switch`` (landing: damping only in x-y).
        kr, dr: orientation PD gains [1/s^2, 1/s].
        t_switch: time of the gain switch [s].
        ramp: duration of the contact-factor ramps [s].
        foot_offset: contact reference point on each contact body (body frame) [m], (C, 3).
    """

    name: str
    duration: float
    t: np.ndarray
    root_pos: np.ndarray
    root_euler: np.ndarray
    joints: np.ndarray
    contacts: list
    kp: tuple = (100.0, 100.0, 400.0)
    kd: tuple = (20.0, 20.0, 40.0)
    kp_after: tuple = (0.0, 0.0, 400.0)
    kd_after: tuple = (20.0, 20.0, 40.0)
    kr: float = 300.0
    dr: float = 35.0
    t_switch: float = 1e9
    ramp: float = 0.06
    foot_offset: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))


class _Joints:
    """Name-based access to the non-root joint coordinates of a hinge/slide skeleton."""

    def __init__(self, skel: Skeleton, n: int):
        self.idx = {}
        for j, (a, _) in zip(skel.joints, skel.q_slices, strict=True):
            if j.kind == "free":
                continue
            if j.kind not in ("hinge", "slide"):
                raise NotImplementedError(
                    f"synthetic trials support hinge/slide joints besides the free root; joint "
                    f"'{j.name}' is {j.kind}"
                )
            self.idx[j.name] = a - 7
        self.q = np.zeros((n, len(self.idx)))

    def set(self, name, values, add=False):
        if name in self.idx:
            if add:
                self.q[:, self.idx[name]] += values
            else:
                self.q[:, self.idx[name]] = values

    def get(self, name):
        return self.q[:, self.idx[name]] if name in self.idx else 0.0


def _leg(skel: Skeleton):
    """(thigh length, shank length, ankle height at the neutral pose, hip half-width)."""
    try:
        sh, ft, th = (skel.body_index(n) for n in ("r_shank", "r_foot", "r_thigh"))
        Lt = float(-skel.body_pos[sh][2])
        Ls = float(-skel.body_pos[ft][2])
        hw = float(abs(skel.body_pos[th][1]))
        z0 = float(skel.body_pos[0][2]) if skel.parent[0] < 0 else Lt + Ls + 0.07
        return Lt, Ls, z0 - Lt - Ls, hw
    except KeyError:
        z0 = float(skel.body_pos[0][2])
        return 0.4, 0.4, max(z0 - 0.8, 0.05), 0.1


def _hermite(t, knots):
    """Piecewise quintic Hermite through knots (time, position, velocity, acceleration)."""
    t = np.asarray(t, float)
    out = np.full_like(t, float(knots[0][1]))
    for (t0, p0, v0, a0), (t1, p1, v1, a1) in zip(knots[:-1], knots[1:], strict=True):
        T = t1 - t0
        m = (t >= t0) & (t <= t1)
        u = (t[m] - t0) / T
        # coefficients of p(u) with p', p'' scaled by T
        A = np.array([[1, 1, 1], [3, 4, 5], [6, 12, 20]], float)
        c0, c1, c2 = p0, v0 * T, a0 * T * T / 2
        rhs = np.array([p1 - c0 - c1 - c2, v1 * T - c1 - 2 * c2, a1 * T * T - 2 * c2])
        c3, c4, c5 = np.linalg.solve(A, rhs)
        out[m] = c0 + u * (c1 + u * (c2 + u * (c3 + u * (c4 + u * c5))))
        out[t > t1] = p1 + v1 * (t[t > t1] - t1)
    return out


def _leg_ik_one(skel, J, sd, pelvis, pitch, roll, foot):
    """Hip/knee/ankle (and hip adduction) angles of leg ``sd`` ("r"/"l").

    They place its ankle above ``foot`` (x, y offset of the feet centre, z lift) at its
    neutral height plus the lift
    (two-link inverse kinematics in the sagittal plane with a soft reach limit, so the knee
    never locks and the angles stay smooth).
    """
    Lt, Ls, za, _ = _leg(skel)
    dy = foot[:, 1] - pelvis[:, 1]
    dz = za + foot[:, 2] - pelvis[:, 2]
    dx = foot[:, 0] - pelvis[:, 0]
    add = np.arctan2(dy, -dz) - roll
    dzs = -np.sqrt(dz * dz + dy * dy)
    d = np.sqrt(dx * dx + dzs * dzs)
    dmax, wd = 0.985 * (Lt + Ls), 0.03 * (Lt + Ls)
    d = dmax - wd * np.logaddexp(0.0, (dmax - d) / wd)
    ck = np.clip((d * d - Lt * Lt - Ls * Ls) / (2 * Lt * Ls), -1.0, 1.0)
    knee = np.arccos(ck)
    phi = np.arctan2(-dx, -dzs)
    beta = np.arctan2(Ls * np.sin(knee), Lt + Ls * np.cos(knee))
    a1 = phi - beta
    a2 = a1 + knee
    J.set(f"{sd}_hip_flex", a1 - pitch)
    J.set(f"{sd}_knee_flex", knee)
    J.set(f"{sd}_ankle_flex", -a2)
    J.set(f"{sd}_hip_add", add)


def _leg_ik(skel, J, pelvis, pitch, roll, foot):
    """Both legs by :func:`_leg_ik_one` with the same feet-centre target ``foot``."""
    for sd in ("r", "l"):
        _leg_ik_one(skel, J, sd, pelvis, pitch, roll, foot)


def _com_offset_chunk_impl(skel, euler, joints):
    def one(e, qj):
        R = _euler_R(e)
        q = jnp.concatenate([jnp.zeros(3, e.dtype), sp.matrix_to_quat(R), qj])
        return center_of_mass(skel, q)[1]

    return jax.vmap(one)(euler, joints)


_com_offset_chunk = _fast_jit(_com_offset_chunk_impl)


def _com_offset(skel, euler, joints, chunk=128):
    """Whole-body CoM relative to the root origin (world axes) for designed postures (N, 3)."""
    n = euler.shape[0]
    out = []
    for a in range(0, n, chunk):
        e = np.zeros((chunk, 3))
        j = np.zeros((chunk, joints.shape[1]))
        m = min(chunk, n - a)
        e[:m], j[:m] = euler[a : a + m], joints[a : a + m]
        e[m:], j[m:] = euler[a + m - 1], joints[a + m - 1]
        out.append(np.asarray(_com_offset_chunk(skel, jnp.asarray(e), jnp.asarray(j)))[:m])
    return np.concatenate(out)


def _balance(skel, pos, euler, joints, support_xy, weight, smooth=0.3):
    """Shift the root reference horizontally to balance the designed posture.

    The slow part (Gaussian low-pass of SD ``smooth`` seconds at the 100 Hz design rate) of
    the whole-body CoM sits above
    ``support_xy`` where ``weight`` is 1; faster CoM motion is kept (it loads the ground).
    """
    from scipy.ndimage import gaussian_filter1d

    off = gaussian_filter1d(_com_offset(skel, euler, joints), smooth * 100, axis=0, mode="nearest")
    out = pos.copy()
    w = np.asarray(weight, float)[:, None]
    out[:, :2] = (1 - w) * pos[:, :2] + w * (support_xy - off[:, :2])
    return out


def _stance_root(skel, J, pitch, foot_x):
    """Root (x, z) that keeps the ankles at ``foot_x`` and their neutral height (sagittal)."""
    Lt, Ls, za, _ = _leg(skel)
    hip = 0.5 * (J.get("r_hip_flex") + J.get("l_hip_flex"))
    knee = 0.5 * (J.get("r_knee_flex") + J.get("l_knee_flex"))
    a1 = pitch + hip
    a2 = a1 + knee
    x = foot_x + Lt * np.sin(a1) + Ls * np.sin(a2)
    z = za + Lt * np.cos(a1) + Ls * np.cos(a2)
    return x, z


def _flat_feet(J, pitch):
    for s in ("r", "l"):
        J.set(
            f"{s}_ankle_flex", -(pitch + J.get(f"{s}_hip_flex") + J.get(f"{s}_knee_flex")), add=True
        )


_TRUNK_NECK = ("lumbar_flex", "thoracic_flex", "lumbar_bend", "thoracic_bend", "lumbar_rot",
               "thoracic_rot", "neck_flex", "neck_bend", "neck_rot")  # fmt: skip
_TRUNK_NECK_PHASE = (0.0, 0.7, 1.3, 2.1, 0.4, 2.6, 0.9, 1.7, 0.2)


def _trunk_neck(J, t, f, amps, freqs):
    """Trunk and neck joints on sinusoids at unrelated frequencies (``freqs`` times ``f``)."""
    for name, a, fr, p0 in zip(_TRUNK_NECK, amps, freqs, _TRUNK_NECK_PHASE, strict=True):
        J.set(name, a * np.sin(2 * np.pi * fr * f * t + p0))


def _extras(J, rng, t, amp, legs=True, fmax=1.5):
    leg = ("hip_flex", "knee_flex", "ankle_flex", "hip_add")
    for name in J.idx:
        if legs or not name.endswith(leg):
            J.set(name, _random_motion(rng, t, amp, fmax), add=True)


def design(
    kind: str,
    skel: Skeleton,
    rng: np.random.Generator,
    *,
    amp: float = 0.08,
    fmax: float = 1.5,
) -> TrialDesign:
    """A designed trial of ``kind`` for a human-like skeleton (human44 joint names).

    Kinds: ``"cmj"`` (countermovement jump with flight and landing), ``"squat"``,
    ``"arm_swing"``, ``"somersault"`` (push-off with forward rotation and a tucked flight; ends
    airborne), ``"gait"`` (alternating single and double support on planted feet), ``"sway"``
    (side-to-side weight shifts), ``"trunk"`` (trunk and neck flexion, bending and rotation
    over a slow bow: a calibration movement for the trunk and head segments), ``"stand"``
    (random motion while standing), ``"trampoline"`` (the 1.3 s flight of a trampoline bounce:
    no contact, vigorous pike, tuck, arm circles and trunk twists).
    Timings and amplitudes are randomised by ``rng``; ``amp`` [rad] scales the random joint
    motion added everywhere (excitation), ``fmax`` [Hz] is its highest frequency.
    """
    g = 9.81
    Lt, Ls, za, hw = _leg(skel)
    s = rng.uniform(0.9, 1.1)
    feet = np.array([[0.05, 0.0, 0.0], [0.05, 0.0, 0.0]])
    if kind in ("cmj", "somersault"):
        somer = kind == "somersault"
        z0 = za + Lt + Ls
        v_to = (3.0 if somer else 2.1) * rng.uniform(0.95, 1.05)
        t_dip, t_b = 0.25 * s, 0.7 * s
        t_to = t_b + (0.3 if somer else 0.27) * s
        z_b, z_to = z0 - (0.3 if somer else 0.25), z0 - 0.015
        T_f = 2 * v_to / g
        t_land = t_to + T_f
        dur = t_to + 0.55 if somer else t_land + 0.7
        t = np.arange(0.0, dur + 1e-9, 0.01)
        J = _Joints(skel, t.size)
        # pelvis height: stand, dip, push to take-off speed (a = -g at take-off), ballistic,
        # landing absorption, recovery
        zk = [
            (0.0, z0 - 0.02, 0, 0),
            (t_dip, z0 - 0.02, 0, 0),
            (t_b, z_b, 0, 8.0),
            (t_to, z_to, v_to, 0.0),
        ]
        z = _hermite(t, zk)
        fl = t > t_to
        z[fl] = z_to + v_to * (t[fl] - t_to) - 0.5 * g * (t[fl] - t_to) ** 2
        y = np.zeros_like(t)
        x = _hermite(
            t, [(0.0, 0, 0, 0), (t_b, -0.05, 0, 0), (t_to, 0.02, 0.3 if somer else 0.1, 0)]
        )
        vx = 0.3 if somer else 0.1
        x[fl] = 0.02 + vx * (t[fl] - t_to)
        if not somer:
            land = t >= t_land
            tl = [
                (t_land, z_to, -v_to, -g),
                (t_land + 0.22, z0 - 0.22, 0, 10.0),
                (dur, z0 - 0.04, 0, 0),
            ]
            z[land] = _hermite(t[land], tl)
            xl = 0.02 + vx * T_f
            x[land] = xl + _hermite(
                t[land], [(t_land, 0, vx, 0), (t_land + 0.3, 0.03, 0, 0), (dur, 0.03, 0, 0)]
            )
        pitch = keyframes(t, [0.0, t_dip, t_b, t_to], [0.0, 0.0, 0.4, 0.1 if not somer else 0.5])
        if somer:
            pitch = np.where(fl, 0.5 + 6.0 * (t - t_to), pitch)
        else:
            pitch = np.where(
                t > t_land,
                pitch + keyframes(t, [t_land, t_land + 0.22, dur], [0, 0.4, 0.15]),
                pitch,
            )
        roll = np.zeros_like(t)
        pos = np.stack([x, y, z], 1)
        # arms: back at the bottom, forward at take-off; tuck in the somersault flight
        kt = [0.0, t_dip, t_b, t_to, t_to + 0.15]
        for sd in ("r", "l"):
            J.set(f"{sd}_shoulder_flex", keyframes(t, kt, [0.0, 0.0, 0.9, -1.6, -0.8]))
            J.set(
                f"{sd}_elbow_flex",
                keyframes(t, kt, [-0.2, -0.2, -0.1, -0.5, -1.3 if somer else -0.4]),
            )
        _extras(J, rng, t, amp, legs=False, fmax=fmax)
        # feet: at the origin until take-off, moving smoothly to the landing spot in flight
        land_xy = np.array([0.02 + vx * T_f, 0.0])
        w = smoothstep((t - t_to) / max(T_f - 0.05, 0.05))
        foot = np.zeros((t.size, 3))
        foot[:, :2] = w[:, None] * land_xy[None, :]
        euler = np.stack([roll, pitch, np.zeros_like(t)], 1)
        _leg_ik(skel, J, pos, pitch, roll, foot)
        # static balance (CoM over the feet) while standing before the push and after landing
        wb = 1 - smoothstep((t - t_b) / (t_to - t_b))
        if not somer:
            wb = wb + smoothstep((t - t_land - 0.1) / 0.3)
        for _ in range(2):
            pos = _balance(skel, pos, euler, J.q, foot[:, :2] + [0.05, 0.0], wb)
            _leg_ik(skel, J, pos, pitch, roll, foot)
        # flight: a mild knee/hip flexion between take-off and touchdown, or the tuck
        if somer:
            bl = smoothstep((t - t_to) / 0.15)
            shape = (("knee_flex", 2.2), ("hip_flex", -2.1), ("ankle_flex", 0.3))
        else:
            bl = smoothstep((t - t_to) / 0.12) * (1 - smoothstep((t - (t_land - 0.14)) / 0.12))
            shape = (("knee_flex", 0.35), ("hip_flex", -0.35), ("ankle_flex", 0.2))
        for sd in ("r", "l"):
            for jn, val in shape:
                cur = np.broadcast_to(J.get(f"{sd}_{jn}"), t.shape)
                J.set(f"{sd}_{jn}", cur * (1 - bl) + bl * val)
        euler = np.stack([roll, pitch, np.zeros_like(t)], 1)
        c_on = [(-1.0, t_to)] if somer else [(-1.0, t_to), (t_land - 0.01, dur + 1.0)]
        des = TrialDesign(
            kind,
            dur,
            t,
            pos,
            euler,
            J.q,
            [c_on, c_on],
            t_switch=t_to + 0.05,
            foot_offset=feet,
            kp_after=(50.0, 50.0, 250.0),
            kd_after=(20.0, 20.0, 25.0),
        )
        if somer:
            des.kr, des.dr = 150.0, 30.0
        return des
    if kind in ("squat", "arm_swing", "stand", "sway", "trunk"):
        dur = {"squat": 3.0, "arm_swing": 2.5, "stand": 2.0, "sway": 2.5, "trunk": 3.0}[kind] * s
        t = np.arange(0.0, dur + 1e-9, 0.01)
        J = _Joints(skel, t.size)
        pitch = np.zeros_like(t)
        ypos = np.zeros_like(t)
        roll = np.zeros_like(t)
        if kind == "squat":
            per = dur / 2
            ph = 0.5 - 0.5 * np.cos(2 * np.pi * t / per)
            for sd in ("r", "l"):
                J.set(f"{sd}_knee_flex", 1.3 * ph)
                J.set(f"{sd}_hip_flex", -1.1 * ph)
                J.set(f"{sd}_shoulder_flex", -1.3 * ph)
            pitch = 0.45 * ph
        elif kind == "arm_swing":
            f = rng.uniform(0.8, 1.2)
            for sd, sg in (("r", 1), ("l", -1)):
                J.set(f"{sd}_shoulder_flex", -0.3 + 1.2 * np.sin(2 * np.pi * f * t) * sg)
                J.set(f"{sd}_shoulder_abd", -sg * (0.5 + 0.5 * np.sin(2 * np.pi * 0.7 * f * t)))
                J.set(f"{sd}_elbow_flex", -0.5 - 0.4 * np.sin(2 * np.pi * f * t))
            J.set("lumbar_rot", 0.35 * np.sin(2 * np.pi * f * t))
            J.set("thoracic_rot", 0.2 * np.sin(2 * np.pi * f * t))
            J.set("lumbar_flex", 0.2 * np.sin(2 * np.pi * 0.5 * f * t))
        elif kind == "trunk":
            # calibration movement: trunk and neck flexion, bending and rotation at unrelated
            # frequencies over a slow bow at the hips, so that the trunk segments and the head
            # accelerate differently from each other and from the pelvis
            f = rng.uniform(0.5, 0.7)
            ph = 0.5 - 0.5 * np.cos(2 * np.pi * 0.5 * f * t)
            for sd in ("r", "l"):
                J.set(f"{sd}_hip_flex", -0.5 * ph)
                J.set(f"{sd}_shoulder_flex", -0.4 * ph)
            pitch = 0.45 * ph
            _trunk_neck(J, t, f, (0.3, 0.25, 0.2, 0.15, 0.25, 0.15, 0.35, 0.25, 0.4),
                        (1.0, 1.45, 0.85, 1.7, 1.15, 1.9, 2.1, 1.6, 1.3))  # fmt: skip
        elif kind == "sway":
            f = rng.uniform(0.6, 0.9)
            ypos = 0.06 * np.sin(2 * np.pi * f * t)
            roll = -0.5 * ypos
            for sd in ("r", "l"):
                J.set(f"{sd}_hip_add", -roll)
                J.set(f"{sd}_subtalar", roll)
            J.set("lumbar_bend", 0.15 * np.sin(2 * np.pi * f * t + 1.0))
            J.set("r_shoulder_abd", -0.4 - 0.3 * np.sin(2 * np.pi * f * t))
            J.set("l_shoulder_abd", 0.4 - 0.3 * np.sin(2 * np.pi * f * t))
        _extras(J, rng, t, amp if kind != "stand" else 2 * amp, legs=False, fmax=fmax)
        euler = np.stack([roll, pitch, np.zeros_like(t)], 1)
        x, z = _stance_root(skel, J, pitch, 0.0)
        pos = np.stack([x, ypos, z], 1)
        foot = np.zeros((t.size, 3))
        for _ in range(2):
            # CoM above the feet (plus the designed sway), then legs re-solved for the new
            # pelvis position with the feet kept in place
            sup = np.stack([0.05 + 0 * t, ypos], 1)
            pos = _balance(skel, pos, euler, J.q, sup, np.ones_like(t))
            _leg_ik(skel, J, pos, pitch, roll, foot)
        win = [(-1.0, dur + 1.0)]
        return TrialDesign(kind, dur, t, pos, euler, J.q, [win, win], foot_offset=feet)
    if kind == "gait":
        T = 1.1 * s  # stride time
        v = 1.2 / s
        ds = 0.12 * s  # double support
        nst = 2
        dur = nst * T + 0.2
        t = np.arange(0.0, dur + 1e-9, 0.01)
        J = _Joints(skel, t.size)
        ph = 2 * np.pi * t / T
        x = v * t + 0.015 * np.sin(2 * ph) - 0.1
        y = 0.02 * np.sin(ph - 0.5 * np.pi)
        z = za + Lt + Ls - 0.045 + 0.012 * np.cos(2 * ph)
        pos = np.stack([x, y, z], 1)
        pitch = 0.05 + 0.02 * np.sin(2 * ph)
        roll = 0.03 * np.sin(ph)
        yaw = 0.06 * np.sin(ph)
        # stance windows: right foot from k T - ds/2 to k T + T/2 + ds/2, left half a stride on
        windows = {"r": [], "l": []}
        for k in range(-1, nst + 2):
            windows["r"].append((k * T - ds / 2, k * T + T / 2 + ds / 2))
            windows["l"].append((k * T + T / 2 - ds / 2, (k + 1) * T + ds / 2))
        foot = {}
        for sd in ("r", "l"):
            # footprint of each stance: where the pelvis is at mid-stance
            f = np.zeros((t.size, 3))
            prints = [(a, b, v * (a + b) / 2 - 0.1) for a, b in windows[sd]]
            for (a0, b0, x0), (a1, _, x1) in zip(prints[:-1], prints[1:], strict=True):
                inst = (t >= a0) & (t <= b0)
                f[inst, 0] = x0
                sw = (t > b0) & (t < a1)
                u = smoothstep((t[sw] - b0) / (a1 - b0))
                f[sw, 0] = x0 + (x1 - x0) * u
                us = (t[sw] - b0) / (a1 - b0)
                f[sw, 2] = 0.06 * 64 * us**3 * (1 - us) ** 3
            foot[sd] = f
        for sd in ("r", "l"):
            ft = foot[sd]
            _leg_ik_one(skel, J, sd, pos, pitch, roll, ft)
            J.set(f"{sd}_shoulder_flex", 0.35 * np.sin(ph + (0.0 if sd == "r" else np.pi)))
            J.set(f"{sd}_elbow_flex", -0.4 - 0.15 * np.sin(ph + (0.0 if sd == "r" else np.pi)))
        J.set("lumbar_rot", -0.8 * yaw)
        _extras(J, rng, t, 0.5 * amp, legs=False, fmax=fmax)
        euler = np.stack([roll, pitch, yaw], 1)
        cw = [
            [(a if a > 0 else -1.0, b) for a, b in windows[sd] if b > 0 and a < dur]
            for sd in ("r", "l")
        ]
        return TrialDesign(
            kind,
            dur,
            t,
            pos,
            euler,
            J.q,
            cw,
            ramp=0.08,
            kp=(60.0, 100.0, 400.0),
            kd=(15.0, 20.0, 40.0),
            foot_offset=feet,
        )
    if kind == "trampoline":
        # the flight phase of a trampoline bounce (about 2 m high): no ground contact at all,
        # so the CoM is ballistic and the angular momentum about it is conserved whatever the
        # limbs do; the athlete pikes, tucks, swings the arms and twists the trunk. Such motion
        # needs no support, so it can be vigorous without asking the floor for inhuman forces,
        # and it separates the segment masses through the angular momentum balance alone
        T_f = 1.3 * s
        dur = T_f
        t = np.arange(0.0, dur + 1e-9, 0.01)
        J = _Joints(skel, t.size)
        z0 = za + Lt + Ls + 0.3
        vz = 0.5 * g * T_f
        pos = np.stack([0.15 * t, 0.0 * t, z0 + vz * t - 0.5 * g * t * t], 1)
        rate = rng.uniform(2.5, 3.5)  # initial somersault rate [rad/s]
        spin = rng.uniform(-0.8, 0.8)  # initial twist rate [rad/s]
        euler = np.stack([0.0 * t, rate * t, spin * t], 1)
        u = t / dur
        # pike early, open, tuck late (hips flex negative, knees flex positive)
        hip = keyframes(u, [0.0, 0.2, 0.35, 0.55, 0.75, 1.0], [0.0, -1.5, -0.3, -0.2, -2.0, -0.4])
        knee = keyframes(u, [0.0, 0.2, 0.35, 0.55, 0.75, 1.0], [0.1, 0.1, 0.4, 0.2, 2.0, 0.3])
        f = rng.uniform(1.1, 1.5)
        for sd, sg in (("r", 1.0), ("l", -1.0)):
            ph = 0.0 if sd == "r" else rng.uniform(0.5, 1.5)
            J.set(f"{sd}_hip_flex", hip + 0.3 * np.sin(2 * np.pi * 1.7 * f * t + ph))
            J.set(f"{sd}_knee_flex", np.maximum(knee + 0.3 * np.sin(2 * np.pi * 2.1 * f * t), 0))
            J.set(f"{sd}_hip_add", -sg * 0.3 * (1 - np.cos(2 * np.pi * 0.9 * f * t + ph)))
            J.set(f"{sd}_hip_rot", 0.3 * np.sin(2 * np.pi * 1.3 * f * t + ph))
            J.set(f"{sd}_ankle_flex", 0.4 * np.sin(2 * np.pi * 1.9 * f * t + ph))
            # arm circles, opposite phase on the two sides (a twisting action)
            J.set(f"{sd}_shoulder_flex", -1.2 + 1.4 * np.sin(2 * np.pi * f * t + sg))
            J.set(f"{sd}_shoulder_abd", -sg * (0.8 + 0.6 * np.cos(2 * np.pi * 1.4 * f * t + ph)))
            J.set(f"{sd}_shoulder_rot", 0.5 * np.sin(2 * np.pi * 1.6 * f * t + ph))
            J.set(f"{sd}_elbow_flex", -0.9 - 0.7 * np.sin(2 * np.pi * 1.8 * f * t + ph))
        _trunk_neck(J, t, f, (0.35, 0.25, 0.25, 0.2, 0.35, 0.25, 0.4, 0.3, 0.5),
                    (1.2, 1.9, 1.05, 2.2, 1.45, 2.4, 2.3, 1.7, 1.35))  # fmt: skip
        _extras(J, rng, t, amp, legs=True, fmax=fmax)
        # begins and ends at rest relative to the body: the designed motion is tapered in
        # over the first and out over the last 0.1 s
        taper = smoothstep(t / 0.1) * smoothstep((dur - t) / 0.1)
        J.q *= taper[:, None]
        return TrialDesign(kind, dur, t, pos, euler, J.q, [[], []], foot_offset=feet)
    raise ValueError(
        "`kind` must be one of cmj, squat, arm_swing, somersault, gait, sway, trunk, stand, "
        f"trampoline; got {kind!r}"
    )


# ---- simulation ---------------------------------------------------------------------------


def _pp(t, values):
    """Quintic interpolating spline of ``values`` on ``t`` as padded piecewise polynomials."""
    from scipy.interpolate import make_interp_spline

    spl = make_interp_spline(t, values, k=5, axis=0)
    x = np.asarray(t[:-1], float)
    # local Taylor coefficients at each segment's left end (highest power first)
    c = np.stack([spl(x, nu=5 - m) / math.factorial(5 - m) for m in range(6)])
    return x, c


def _ppeval(x, c, t):
    """Evaluate padded piecewise polynomial (breaks x (S,), coefs c (6, S, d)) at t."""
    i = jnp.clip(jnp.searchsorted(x, t, side="right") - 1, 0, x.shape[0] - 1)
    tau = t - x[i]
    v = c[0, i]
    for k in range(1, c.shape[0]):
        v = v * tau + c[k, i]
    return v


def _euler_R(e):
    cx, sx = jnp.cos(e[0]), jnp.sin(e[0])
    cy, sy = jnp.cos(e[1]), jnp.sin(e[1])
    cz, sz = jnp.cos(e[2]), jnp.sin(e[2])
    o, z = jnp.ones_like(cx), jnp.zeros_like(cx)
    Rx = jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, cx, -sx]), jnp.stack([z, sx, cx])])
    Ry = jnp.stack([jnp.stack([cy, z, sy]), jnp.stack([z, o, z]), jnp.stack([-sy, z, cy])])
    Rz = jnp.stack([jnp.stack([cz, -sz, z]), jnp.stack([sz, cz, z]), jnp.stack([z, z, o])])
    return Rz @ Ry @ Rx


def _rotvec_from_R(R):
    """Rotation vector of R (world), robust for angles below pi."""
    c = jnp.clip((jnp.trace(R) - 1) / 2, -1.0, 1.0)
    ang = jnp.arccos(c)
    v = sp.vee(R)  # = sin(ang) axis
    s = jnp.sin(ang)
    f = jnp.where(s > 1e-8, ang / jnp.where(s > 1e-8, s, 1.0), 1.0)
    return v * f


# friction coefficient of the simulated floor (shoe on a laboratory floor: ~0.6-1.0)
FRICTION = 0.8


def _smooth_window(t, on, off, ramp):
    """Contact factor: smoothstep ramps of length ``ramp`` ending at on (up) and off (down)."""
    x_up = jnp.clip((t - on) / ramp, 0.0, 1.0)
    x_dn = jnp.clip((off - t) / ramp, 0.0, 1.0)
    f = lambda x: x * x * x * (x * (6 * x - 15) + 10)  # noqa: E731
    return jnp.max(f(x_up) * f(x_dn))


class _SimData(eqx.Module):
    x: jax.Array
    c_root: jax.Array
    c_joint: jax.Array
    on: jax.Array
    off: jax.Array
    kp: jax.Array
    kd: jax.Array
    kp2: jax.Array
    kd2: jax.Array
    kr: jax.Array
    dr: jax.Array
    t_switch: jax.Array
    ramp: jax.Array
    foot: jax.Array


def _dynamics(skel: Skeleton, cbody, d: _SimData, t, state):
    """Root accelerations and applied loads at time t. state = (p, quat, v, w_body)."""
    p, quat, v, wb = state
    ref = lambda tt: _ppeval(d.x, d.c_root, tt)  # noqa: E731
    refj = lambda tt: _ppeval(d.x, d.c_joint, tt)  # noqa: E731
    one = jnp.ones_like(t)
    qj, qdj = jax.jvp(refj, (t,), (one,))
    qddj = jax.jvp(lambda tt: jax.jvp(refj, (tt,), (one,))[1], (t,), (one,))[1]
    r6, r6d = jax.jvp(ref, (t,), (one,))
    r6dd = jax.jvp(lambda tt: jax.jvp(ref, (tt,), (one,))[1], (t,), (one,))[1]
    p_ref, v_ref, a_ref = r6[:3], r6d[:3], r6dd[:3]
    R_of = lambda tt: _euler_R(ref(tt)[3:])  # noqa: E731
    R_ref, Rd = jax.jvp(R_of, (t,), (one,))
    w_ref_of = lambda tt: sp.vee(jax.jvp(R_of, (tt,), (one,))[1] @ R_of(tt).T)  # noqa: E731
    w_ref, al_ref = jax.jvp(w_ref_of, (t,), (one,))
    R = sp.quat_to_matrix(quat)
    w = R @ wb
    q = jnp.concatenate([p, quat, qj])
    qd = jnp.concatenate([v, wb, qdj])
    qdd0 = jnp.concatenate([jnp.zeros(6, t.dtype), qddj])
    mo = body_motion(skel, q, qd, qdd0)
    zero_l = jnp.zeros((1, 3), t.dtype)

    def resid(x):
        a_r, al_r = x[:3], x[3:]
        m2 = eqx.tree_at(
            lambda m: (m.alpha, m.a),
            mo,
            (mo.alpha + al_r, mo.a + a_r + jnp.cross(al_r, mo.p - mo.p[0])),
        )
        return momentum_residual(skel, m2, zero_l, zero_l, zero_l)

    x0 = jnp.zeros(6, t.dtype)
    b = resid(x0)
    A = jax.jacfwd(resid)(x0)
    after = t > d.t_switch
    kp = jnp.where(after, d.kp2, d.kp)
    kd = jnp.where(after, d.kd2, d.kd)
    a_des = a_ref + kp * (p_ref - p) + kd * (v_ref - v)
    e = _rotvec_from_R(R_ref @ R.T)
    al_des = al_ref + d.kr * e + d.dr * (w_ref - w)
    W = A @ jnp.concatenate([a_des, al_des]) + b
    sc = jax.vmap(lambda on, off: _smooth_window(t, on, off, d.ramp))(d.on, d.off)  # (C,)
    s_tot = 1 - jnp.prod(1 - sc)
    # realise the demanded wrench as ground loads: vertical force kept positive (softplus,
    # >= 1 N), total
    # CoP on z = 0 kept within 0.5 m of the loaded feet (smooth radial squash), free moment
    # about z within +-30 N m; the applied wrench is recomputed from these loads, so the
    # recorded loads and
    # the integrated motion agree exactly whatever the clamps did
    p0 = mo.p[0]
    F = W[:3].at[2].set(50.0 * jax.nn.softplus(W[2] / 50.0) + 1.0)
    # Coulomb friction: the horizontal force stays inside the cone |F_h| <= mu F_z (a smooth
    # squash that leaves forces well inside it nearly unchanged); without it, a demanded
    # wrench near take-off pairs a vertical force of a few newtons with a horizontal one of
    # tens, which no floor can apply
    lim = FRICTION * F[2]
    fh = jnp.sqrt(F[0] ** 2 + F[1] ** 2 + 1e-12)
    x = fh / lim
    F = F.at[:2].multiply(1.0 / (1.0 + x**4) ** 0.25)
    N = W[3:]
    dz = -p0[2]
    dy = (N[0] + dz * F[1]) / F[2]
    dx = (dz * F[0] - N[1]) / F[2]
    Tz = N[2] - (dx * F[1] - dy * F[0])
    Tz = 30.0 * jnp.tanh(Tz / 30.0)
    wgt = sc / jnp.maximum(sc.sum(), 1e-12)
    feet = mo.p[jnp.asarray(cbody)] + jnp.einsum("cij,cj->ci", mo.R[jnp.asarray(cbody)], d.foot)
    feet = feet.at[:, 2].set(0.0)
    mean_foot = (wgt[:, None] * feet).sum(0)
    off = p0[:2] + jnp.stack([dx, dy]) - mean_foot[:2]
    r = jnp.sqrt(off @ off + 1e-12)
    off = off * (0.5 * jnp.tanh(r / 0.5) / r)
    cop_tot = jnp.concatenate([mean_foot[:2] + off, jnp.zeros(1, t.dtype)])
    loaded = s_tot > 0
    cop = jnp.where(loaded, cop_tot + feet - mean_foot, feet)
    forces = (s_tot * wgt)[:, None] * F
    moments = jnp.zeros_like(forces).at[:, 2].set(s_tot * wgt * Tz)
    W = jnp.concatenate([forces.sum(0), (jnp.cross(cop - p0, forces) + moments).sum(0)])
    x = jnp.linalg.solve(A, W - b)
    a_r, al_r = x[:3], x[3:]
    qdd = jnp.concatenate([a_r, R.T @ al_r, qddj])
    qdot = 0.5 * sp.quat_multiply(quat, jnp.concatenate([jnp.zeros(1, t.dtype), wb]))
    deriv = (v, qdot, a_r, R.T @ al_r)
    out = dict(q=q, qd=qd, qdd=qdd, force=forces, cop=cop, moment=moments, contact=sc)
    return deriv, out


def _simulate_one(skel, cbody, d, state0, rate, nsample, sub):
    """RK4 over ``sub`` steps per sample.

    One copy of the dynamics sits inside a loop over stages (fast to compile). The outputs of
    a sample come from the first stage at the sample time.
    """
    h = 1.0 / (rate * sub)
    c_t = jnp.asarray([0.0, 0.5, 0.5, 1.0], d.x.dtype)
    c_w = jnp.asarray([1.0, 2.0, 2.0, 1.0], d.x.dtype) / 6.0

    def sample(state, k):
        t0 = k / rate
        _, out0 = _dynamics(skel, cbody, d, t0, state)
        zeros = jax.tree_util.tree_map(jnp.zeros_like, state)

        def stage(i, carry):
            y0, kprev, acc = carry
            si = i % 4
            ti = t0 + (i // 4) * h + c_t[si] * h
            yi = jax.tree_util.tree_map(lambda a, b: a + c_t[si] * h * b, y0, kprev)
            ki, _ = _dynamics(skel, cbody, d, ti, yi)
            acc = jax.tree_util.tree_map(lambda a, b: a + c_w[si] * b, acc, ki)
            last = si == 3
            y_new = jax.tree_util.tree_map(lambda a, b: a + h * b, y0, acc)
            p, quat, v, wb = y_new
            y_new = (p, quat / jnp.linalg.norm(quat), v, wb)
            y0 = jax.tree_util.tree_map(lambda a, b: jnp.where(last, a, b), y_new, y0)
            acc = jax.tree_util.tree_map(lambda a: jnp.where(last, jnp.zeros_like(a), a), acc)
            kprev = jax.tree_util.tree_map(lambda a, z: jnp.where(last, z, a), ki, zeros)
            return y0, kprev, acc

        state, _, _ = jax.lax.fori_loop(0, 4 * sub, stage, (state, zeros, zeros))
        return state, out0

    _, outs = jax.lax.scan(sample, state0, jnp.arange(nsample, dtype=d.x.dtype))
    return outs


def _simulate_batch_impl(skel, cb, data, state0, rate, N, sub):
    return jax.vmap(lambda dd, s0: _simulate_one(skel, cb, dd, s0, rate, N, sub))(data, state0)


_simulate_batch = _fast_jit(_simulate_batch_impl, static_argnums=(1, 4, 5, 6))


def _markers_com_impl(skel, q):
    mk = jax.vmap(jax.vmap(lambda qq: marker_positions(skel, qq)))(q)
    com = jax.vmap(jax.vmap(lambda qq: center_of_mass(skel, qq)[1]))(q)
    return mk, com


_markers_com = _fast_jit(_markers_com_impl)


def simulate(
    skel: Skeleton,
    designs: list[TrialDesign],
    *,
    rate: float = 250.0,
    contact_bodies=("r_foot", "l_foot"),
    substeps: int | None = None,
) -> list[dict]:
    """Integrate the designed trials on ``skel`` (the truth) and record consistent data.

    Args:
        skel: the true skeleton (free root, hinge/slide joints).
        designs: trial designs (see :func:`design`).
        rate: sample rate of the recorded kinematics and forces [Hz].
        contact_bodies: the bodies that carry the ground loads (one per design contact).
        substeps: RK4 steps per sample (default: about 1 ms steps).

    Returns:
        One dict per trial with numpy arrays: ``time`` (T,), ``q`` (T, nq), ``qd``, ``qdd``
        (T, nv), ``force``, ``cop``, ``moment`` (T, C, 3), ``contact_factor`` (T, C),
        ``contact`` (T, C) (factor > 0), ``com`` (T, 3) true whole-body CoM, ``markers``
        (T, M, 3) noise-free, ``name``.
    """
    if not designs:
        raise ValueError("`designs` is empty")
    cb = tuple(b if isinstance(b, int) else skel.body_index(b) for b in contact_bodies)
    C = len(cb)
    sub = substeps or max(1, int(round(1000.0 / rate)))
    nsample = [int(np.floor(d.duration * rate + 1e-9)) + 1 for d in designs]
    N = max(nsample)
    dtype = np.dtype(skel.dtype)
    # pad the piecewise polynomials to a common number of segments
    pps = []
    for d in designs:
        root = np.concatenate([d.root_pos, d.root_euler], 1)
        xr, cr = _pp(d.t, root)
        xj, cj = _pp(d.t, d.joints) if d.joints.shape[1] else (xr, np.zeros((6, xr.size, 0)))
        pps.append((xr, cr, cj))
    S = max(p[0].size for p in pps)
    W = max(len(w) for d in designs for w in d.contacts)
    datas, states = [], []
    for d, (xr, cr, cj) in zip(designs, pps, strict=True):
        pad = S - xr.size
        x = np.concatenate([xr, xr[-1] + 1e3 * (1 + np.arange(pad))]) if pad else xr
        cr = np.concatenate([cr, np.repeat(cr[:, -1:], pad, 1)], 1) if pad else cr
        cj = np.concatenate([cj, np.repeat(cj[:, -1:], pad, 1)], 1) if pad else cj
        if len(d.contacts) != C:
            raise ValueError(f"design '{d.name}' has {len(d.contacts)} contacts, expected {C}")
        on = np.full((C, W), -10.0)
        off = np.full((C, W), -9.0)
        for c, wins in enumerate(d.contacts):
            for k, (a, b) in enumerate(wins):
                on[c, k], off[c, k] = a, b
        datas.append(
            _SimData(
                *(
                    jnp.asarray(np.asarray(v, dtype))
                    for v in (
                        x,
                        cr,
                        cj,
                        on,
                        off,
                        d.kp,
                        d.kd,
                        d.kp_after,
                        d.kd_after,
                        d.kr,
                        d.dr,
                        d.t_switch,
                        d.ramp,
                        d.foot_offset[:C],
                    )
                )
            )
        )
        e0 = d.root_euler[0]
        R0 = np.asarray(_euler_R(jnp.asarray(e0)))
        q0 = np.asarray(sp.matrix_to_quat(jnp.asarray(R0)))
        v0 = (d.root_pos[1] - d.root_pos[0]) / (d.t[1] - d.t[0])
        de = (d.root_euler[1] - d.root_euler[0]) / (d.t[1] - d.t[0])
        R1 = np.asarray(_euler_R(jnp.asarray(e0 + de * 1e-4)))
        w_world = np.asarray(sp.vee(jnp.asarray((R1 - R0) / 1e-4 @ R0.T)))
        states.append((d.root_pos[0], q0, v0, R0.T @ w_world))
    data = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *datas)
    state0 = tuple(jnp.asarray(np.stack([s[i] for s in states]), dtype) for i in range(4))
    outs = jax.tree_util.tree_map(
        np.asarray, _simulate_batch(skel, cb, data, state0, float(rate), N, sub)
    )
    mk, com = _markers_com(skel, jnp.asarray(outs["q"]))
    mk, com = np.asarray(mk), np.asarray(com)
    trials = []
    for i, d in enumerate(designs):
        n = nsample[i]
        tr = {k: v[i, :n] for k, v in outs.items()}
        tr["contact_factor"] = tr.pop("contact")
        tr["contact"] = (tr["contact_factor"] > 0).astype(dtype)
        tr["time"] = np.arange(n) / rate
        tr["markers"] = mk[i, :n]
        tr["com"] = com[i, :n]
        tr["name"] = d.name
        trials.append(tr)
    return trials


def add_noise(
    trial: dict,
    rng: np.random.Generator,
    *,
    marker_sd: float = 1e-3,
    force_rel: float = 0.01,
    force_abs: float = 2.0,
    cop_sd: float = 2e-3,
    moment_sd: float = 0.2,
    contact_threshold: float = 20.0,
) -> dict:
    """Add measurement noise to a simulated trial.

    Markers (white, ``marker_sd`` [m] per coordinate), forces (white,
    SD sqrt((force_rel |F_i|)^2 + force_abs^2) per component [N]), CoP (``cop_sd`` [m]) and free
    moment (``moment_sd`` [N m]) while loaded. The measured contact flag is
    F_z > ``contact_threshold``. Returns a new dict (the true values stay under ``true_*``).
    """
    out = dict(trial)
    mk = trial["markers"]
    out["markers"] = mk + marker_sd * rng.standard_normal(mk.shape)
    F = trial["force"]
    sd = np.sqrt((force_rel * np.abs(F)) ** 2 + force_abs**2)
    out["force"] = F + sd * rng.standard_normal(F.shape)
    loaded = (trial["contact_factor"] > 0)[..., None]
    out["cop"] = trial["cop"] + loaded * cop_sd * rng.standard_normal(F.shape)
    out["moment"] = trial["moment"] + loaded * moment_sd * rng.standard_normal(F.shape)
    out["contact"] = (out["force"][..., 2] > contact_threshold).astype(F.dtype)
    for k in ("force", "cop", "moment", "markers", "contact"):
        out[f"true_{k}"] = trial[k]
    return out
