"""Synthetic standing trials simulated by MuJoCo MJX with ground contact.

The trials of :mod:`jaxbio.identification.synthetic` are made consistent by integrating the
floating base under loads that a root PD law asks for: the feet are not held by the floor, and
the ground reaction, the medial-lateral force included, is whatever that law needs. Here the
floor is physical instead. The skeleton (the truth) is written to MJCF with contact spheres
under the feet (:func:`jaxbio.io.to_mjcf`), and MJX simulates each designed standing trial:

- the designed motion (:func:`jaxbio.identification.synthetic.simulate` at the simulation
  step) is first made realisable on a floor: a smooth start from rest, both feet planted flat
  (leg inverse kinematics, frame by frame) and the centre of pressure it needs kept on the
  feet (the root shifted horizontally by the cart-table solution of the CoP correction);
- every joint is driven through ``qfrc_applied`` by the inverse-dynamics torques of that
  motion with its loads (feed-forward) plus a PD law around its joint angles; the floating
  base is not driven, so the body's motion and the ground reaction come out of MuJoCo's
  contact dynamics (stiff soft contacts with elliptic friction cones, three spheres per
  foot);
- what MuJoCo applies to each foot (``cfrc_ext``, :func:`jaxbio.io.mjx_external_loads`) is
  written as a force at the centre of pressure on the floor plus a free moment, as a force
  plate would record it; between samples the wrench is averaged over the sample interval (a
  force plate's anti-aliasing filter: the soft contacts ring at the simulation rate);
- the kinematics at the sample instants are MuJoCo's (``qpos``, ``qvel``, ``qacc``), the
  markers and the CoM come from jaxbio's kinematics of that state.

Every trial of a batch is simulated in one ``jax.vmap``-ed, jitted scan. The output dicts
have the keys of :func:`jaxbio.identification.synthetic.simulate`, so
:func:`~jaxbio.identification.synthetic.add_noise` and the identification pipeline take
them as they are.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..skeleton import Skeleton

STANDING_KINDS = ("squat", "arm_swing", "stand", "sway", "trunk")


def _floor_wrench(force, point, moment, floor: float):
    """Force-plate form (CoP on the plane z = ``floor``, free moment) of wrenches (..., 3).

    The wrenches are given as a force at ``point`` plus a moment about it. The CoP is where
    the horizontal moment vanishes; where the vertical force is below 1e-6 of the wrench's
    size (unloaded) the point is projected on the floor instead. Either way ``cop x force +
    moment`` is the wrench's moment about the origin, so the representation is exact.
    """
    m0 = np.cross(point, force) + moment
    fz = force[..., 2]
    scale = np.maximum(np.linalg.norm(force, axis=-1), 1e-300)
    loaded = np.abs(fz) > 1e-6 * scale
    safe = np.where(loaded, fz, 1.0)
    # moment about c = (x, y, floor): m0 - c x f; its x, y components vanish for
    # x = (floor fx - m0_y) / fz, y = (m0_x + floor fy) / fz
    x = np.where(loaded, (floor * force[..., 0] - m0[..., 1]) / safe, point[..., 0])
    y = np.where(loaded, (m0[..., 0] + floor * force[..., 1]) / safe, point[..., 1])
    cop = np.stack([x, y, np.full_like(x, floor)], -1)
    return cop, m0 - np.cross(cop, force)


def _window_mean(x, dec: int, idx):
    """Mean of ``x`` (N, T, ...) over ``dec`` steps centred on each index of ``idx``.

    Trapezoidal weights for an even ``dec`` (the end samples count half); edges are clamped.
    """
    h = dec // 2
    offs = np.arange(-h, h + 1)
    w = np.ones(offs.size)
    if dec % 2 == 0:
        w[0] = w[-1] = 0.5
    w = w / w.sum()
    T = x.shape[1]
    out = 0.0
    for o, wi in zip(offs, w, strict=True):
        out = out + wi * x[:, np.clip(idx + o, 0, T - 1)]
    return out


def _leg_joints(skel: Skeleton, foot: str) -> list[int]:
    """Indices of the one-coordinate joints between the root body and ``foot``."""
    out = []
    b = skel.body_index(foot)
    while skel.parent[b] >= 0:
        for j in skel.body_joints[b]:
            a, n = skel.q_slices[j]
            if n != 1:
                raise ValueError(
                    f"`contact_bodies`: the joints between the root and '{foot}' must have one "
                    f"coordinate each (hinges/slides) to plant the foot, joint "
                    f"'{skel.joint_names[j]}' has {n}"
                )
            out.append(j)
        b = skel.parent[b]
    return sorted(out)


def _second_difference(x, h, lengths=None):
    """Central first and second differences along axis 1 of ``x`` (N, T, ...).

    Trial ``n`` is ``lengths[n]`` frames long (all ``T`` by default): its last frame takes the
    second difference of the one before (the frames after it are padding, at rest), the
    first frame likewise.
    """
    N, T = x.shape[:2]
    lengths = [T] * N if lengths is None else list(lengths)
    d1 = np.zeros_like(x)
    d2 = np.zeros_like(x)
    for n, L in enumerate(lengths):
        y = x[n, :L]
        a = np.empty_like(y)
        a[1:-1] = (y[2:] - 2 * y[1:-1] + y[:-2]) / (h * h)
        a[0], a[-1] = a[1], a[-2]
        v = np.gradient(y, h, axis=0)
        d1[n, :L], d2[n, :L] = v, a
    return d1, d2


def _smooth_shift(dp, a: float, h: float):
    """Solve (1 - a d^2/dt^2) dc = dp (zero slope at both ends) along axis 0 of dp (T, k).

    The CoM shift ``dc`` that moves the centre of pressure of the cart-table model (CoP = CoM
    - a CoM'', a = CoM height / g) by ``dp``: a two-sided exponential smoothing of ``dp``.
    """
    from scipy.linalg import solve_banded

    T = dp.shape[0]
    r = a / (h * h)
    ab = np.zeros((3, T))
    ab[0, 1:] = -r
    ab[1, :] = 1 + 2 * r
    ab[1, 0] = ab[1, -1] = 1 + r
    ab[2, :-1] = -r
    return solve_banded((1, 1), ab, dp)


def _lead_in(q, qd, qdd, ns: int, nl: int, dt: float):
    """Prepend ``ns`` frames to motions (N, T, ...) with a free root: rest, then a smooth start.

    The first ``ns - nl`` frames hold a pose at rest; the last ``nl`` frames follow, for every
    coordinate, the quintic that leaves that pose at rest and meets the motion's first frame
    with its position, velocity and acceleration (the root orientation as a body-frame
    rotation vector about the first orientation; its angular velocity exact, its angular
    acceleration by central differences). The pose held is the first one moved back
    by half the lead-in at the first velocity. A trial that starts moving is so entered
    without a jolt.
    """
    import jax
    import jax.numpy as jnp

    from .. import spatial as sp

    if ns <= 0:
        return q, qd, qdd
    nl = max(1, min(nl, ns))
    rest = ns - nl
    # the quintic spans nl + 1 steps, from the held pose (s = 0) to the first frame (s = 1);
    # the coordinates in a vector space: translation, rotation vector, joints
    span = (nl + 1) * dt
    v0, a0 = qd[:, 0, None], qdd[:, 0, None]
    end = np.concatenate([q[:, 0, :3], np.zeros_like(q[:, 0, :3]), q[:, 0, 7:]], -1)[:, None]
    begin = end - 0.5 * span * v0
    # p(u) = begin + c3 u^3 + c4 u^4 + c5 u^5 on u in [0, 1]: at rest at u = 0; at u = 1 the
    # end value, slope v0 span and curvature a0 span^2
    A = np.array([[1.0, 1.0, 1.0], [3.0, 4.0, 5.0], [6.0, 12.0, 20.0]])
    rhs = np.stack([end - begin, v0 * span, a0 * span**2])
    coef = [begin, 0.0, 0.0, *np.einsum("ij,j...->i...", np.linalg.inv(A), rhs)]
    u = (np.arange(nl + 1) / (nl + 1.0))[None, :, None]
    x = sum(c * u**k for k, c in enumerate(coef))
    dx = sum(k * c * u ** (k - 1) for k, c in enumerate(coef) if k >= 1) / span
    ddx = sum(k * (k - 1) * c * u ** (k - 2) for k, c in enumerate(coef) if k >= 2) / span**2
    rot = jax.vmap(jax.vmap(lambda q0, r: sp.quat_integrate(q0, r, jnp.ones((), r.dtype))))
    quat = np.asarray(
        rot(jnp.asarray(np.repeat(q[:, :1, 3:7], nl + 1, 1)), jnp.asarray(x[..., 3:6]))
    )
    lead = np.concatenate([x[..., :3], quat, x[..., 6:]], -1)
    # the body-frame angular velocity of R0 exp(r) is J(r) r' (J: the right Jacobian of the
    # rotation group); the angular acceleration by central differences of it
    r, rd = x[..., 3:6], dx[..., 3:6]
    th = np.linalg.norm(r, axis=-1, keepdims=True)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    c1 = np.where(small, 0.5, (1 - np.cos(ths)) / ths**2)
    c2 = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths**3)
    rxrd = np.cross(r, rd)
    dx[..., 3:6] = rd - c1 * rxrd + c2 * np.cross(r, rxrd)
    w = np.concatenate([dx[..., 3:6], qd[:, :1, 3:6]], 1)
    ddx[..., 3:6] = np.gradient(w, dt, axis=1)[:, :-1]
    q_out = np.concatenate([np.repeat(lead[:, :1], rest, 1), lead[:, 1:], q], 1)
    z = np.zeros_like(qd[:, :1])
    qd_out = np.concatenate([np.repeat(z, rest, 1), dx[:, 1:], qd], 1)
    qdd_out = np.concatenate([np.repeat(z, rest, 1), ddx[:, 1:], qdd], 1)
    return q_out, qd_out, qdd_out


def _plant_and_balance(skel, q, qd, qdd, lengths, contacts, contact_bodies, radius, dt, *,
                       margin=(0.03, 0.04, 0.01), iterations=6, say=None):  # fmt: skip
    """Make designed standing motions (N, T, ...) realisable on a floor, and their loads.

    The designed kinematics keep the feet near, not on, fixed places (the kinematic generator
    does not hold them), and the centre of pressure they need may leave the feet. Here:

    1. each foot is planted flat at its first-frame place (yaw kept, the lowest contact sphere
       1 mm into the floor): the root is translated by the mean drift of the feet (lowered by
       a smooth maximum of their lifts), then the leg coordinates are solved by Gauss-Newton
       for the exact foot poses, frame by frame;
    2. the CoP that the planted motion needs (the external wrench that makes the root's
       generalised forces vanish, on the floor) is kept inside the feet: where it leaves the
       box between the heels + ``margin[0]``, the toes - ``margin[1]`` and the feet's centre
       lines less ``margin[2]``, the root is shifted horizontally by the cart-table solution
       of that CoP correction (:func:`_smooth_shift`) and the legs re-solved, a few times;
    3. the needed wrench is split between the feet (by the CoP's place between them) into
       force-plate loads consistent with the final kinematics.

    Velocities and accelerations of the root translation and of the legs are recomputed by
    central differences (the root orientation and the other joints are not changed).

    Returns:
        ``(q, qd, qdd, force, cop, moment, info)``, loads (N, T, C, 3), ``info`` with the
        largest IK residual, root shift and remaining CoP excursion per trial (N,).
    """
    import jax
    import jax.numpy as jnp

    from .. import spatial as sp
    from ..kinematics import center_of_mass, forward_kinematics
    from .losses import body_motion, momentum_residual

    if len(contact_bodies) != 2:
        raise ValueError(f"`contact_bodies`: two feet expected, got {list(contact_bodies)}")
    if skel.q_slices[0][1] != 7 or skel.parent[0] >= 0:
        raise ValueError("`skel`: the MJX trials need a free root joint on the first body")
    feet = [skel.body_index(b) for b in contact_bodies]
    leg_joints = sorted({j for b in contact_bodies for j in _leg_joints(skel, b)})
    lq = np.array([skel.q_slices[j][0] for j in leg_joints])
    lv = np.array([skel.v_slices[j][0] for j in leg_joints])
    q, qd, qdd = q.copy(), qd.copy(), qdd.copy()
    N, T = q.shape[:2]
    valid = np.arange(T)[None, :] < np.asarray(lengths)[:, None]
    sph = [np.asarray(contacts[b], float) for b in contact_bodies]

    fk = jax.jit(jax.vmap(lambda x: forward_kinematics(skel, x)))
    kin0 = fk(jnp.asarray(q[:, 0]))
    R0 = np.asarray(kin0.rotation)[:, feet]
    yaw = np.arctan2(R0[..., 1, 0], R0[..., 0, 0])
    c, s_ = np.cos(yaw), np.sin(yaw)
    Rt = np.zeros(yaw.shape + (3, 3))
    Rt[..., 0, 0], Rt[..., 0, 1], Rt[..., 1, 0], Rt[..., 1, 1] = c, -s_, s_, c
    Rt[..., 2, 2] = 1.0
    pt = np.asarray(kin0.position)[:, feet].copy()
    pt[..., 2] = [radius - 0.001 - p[:, 2].min() for p in sph]
    # sphere centres of the planted feet (world), for the support box and the foot centres
    world = [np.einsum("nij,kj->nki", Rt[:, k], sph[k]) + pt[:, k, None] for k in range(2)]
    centre = np.stack([w[..., :2].mean(1) for w in world], 1)  # (N, 2, 2)
    heel = np.array([max(w[n, :, 0].min() for w in world) for n in range(N)])
    toe = np.array([min(w[n, :, 0].max() for w in world) for n in range(N)])
    lo = np.stack([heel + margin[0], centre[..., 1].min(1) + margin[2]], 1)
    hi = np.stack([toe - margin[1], centre[..., 1].max(1) - margin[2]], 1)

    def resid(x, qq, R, p):
        qq = qq.at[lq].set(x)
        kin = forward_kinematics(skel, qq)
        out = []
        for k, b in enumerate(feet):
            E = R[k].T @ kin.rotation[b]
            out += [kin.position[b] - p[k], sp.vee(E)]
        return jnp.concatenate(out)

    def ik_batch(steps):
        def ik(qq, R, p):
            def body(_, x):
                r = resid(x, qq, R, p)
                J = jax.jacfwd(resid)(x, qq, R, p)
                dx = jnp.linalg.solve(J.T @ J + 1e-12 * jnp.eye(x.size), J.T @ r)
                # steps of at most 0.2 rad (no leap past a straight knee)
                return x - dx * jnp.minimum(1.0, 0.2 / (jnp.abs(dx).max() + 1e-30))

            x = jax.lax.fori_loop(0, steps, body, qq[lq])
            return qq.at[lq].set(x), jnp.abs(resid(x, qq, R, p)).max()

        return jax.jit(jax.vmap(ik))

    ik_first, ik_next = ik_batch(8), ik_batch(3)

    def wrench(qq, v, a):
        # the external wrench the motion needs: the whole-body momentum rates less gravity
        # (force, and moment about the root's origin), which zero the root's generalised
        # forces of inverse dynamics
        mo = body_motion(skel, qq, v, a)
        z = jnp.zeros((1, 3), qq.dtype)
        W = momentum_residual(skel, mo, z, z, z, 0)
        return W[:3], mo.p[0], W[3:]

    wrench_b = jax.jit(jax.vmap(wrench))
    comz = jax.jit(jax.vmap(lambda x: center_of_mass(skel, x)[1][2]))
    g = float(np.linalg.norm(np.asarray(skel.gravity)))

    def flat(x):
        return jnp.asarray(x.reshape((N * T,) + x.shape[2:]))

    def rep(x):
        return np.repeat(x[:, None], T, 1).reshape((N * T,) + x.shape[1:])

    shift = np.zeros((N, T, 2))
    dc = np.zeros((N, T, 2))
    info = {}
    for it in range(iterations):
        if it == 0:
            # the feet's drift taken out by translating the whole body
            kin = fk(flat(q))
            e = np.asarray(kin.position)[:, feet].reshape(N, T, 2, 3) - pt[:, None]
            q[..., :2] -= e[..., :2].mean(2)
            # lowered by a smooth maximum of the two feet's lifts (>= the larger one; a plain
            # maximum has a kink where the feet swap, an acceleration spike in the root)
            half = 0.5 * (e[..., 0, 2] - e[..., 1, 2])
            q[..., 2] -= 0.5 * (e[..., 0, 2] + e[..., 1, 2]) + np.sqrt(half**2 + 0.002**2)
        else:
            q[..., :2] += dc
            shift += dc
        ik_b = ik_first if it == 0 else ik_next
        qf, res = ik_b(flat(q), jnp.asarray(rep(Rt)), jnp.asarray(rep(pt)))
        q = np.array(qf).reshape(q.shape)
        res = np.asarray(res).reshape(N, T)
        info["ik_residual_max"] = np.where(valid, res, 0.0).max(1)
        if not (info["ik_residual_max"] < 1e-6).all():
            raise ValueError(
                f"the feet cannot be planted: the leg inverse kinematics leaves "
                f"{info['ik_residual_max'].max():.2g} (m, rad); the designed motion reaches too "
                f"far"
            )
        for idx_q, idx_v in ((np.arange(3), np.arange(3)), (lq, lv)):
            d1, d2 = _second_difference(q[..., idx_q], dt, lengths)
            qd[..., idx_v], qdd[..., idx_v] = d1, d2
        F, P, M = (np.asarray(x).reshape(N, T, 3) for x in wrench_b(flat(q), flat(qd), flat(qdd)))
        cop, free = _floor_wrench(F, P, M, 0.0)
        dp = np.clip(cop[..., :2], lo[:, None], hi[:, None]) - cop[..., :2]
        dp[~valid] = 0.0
        info["cop_outside_max_m"] = np.abs(dp).max((1, 2))
        if say is not None:
            out_mm = info["cop_outside_max_m"].max() * 1e3
            say(f"MJX trials: planting pass {it + 1}: the CoP up to {out_mm:.1f} mm outside "
                f"the feet's box")  # fmt: skip
        if info["cop_outside_max_m"].max() < 1e-3 or it == iterations - 1:
            break
        dc = np.zeros_like(dp)
        zc = np.asarray(comz(flat(q))).reshape(N, T)
        for n in range(N):
            a = float(zc[n][valid[n]].mean()) / g
            dc[n] = _smooth_shift(dp[n], a, dt)
    info["root_shift_max_m"] = np.abs(shift).max((1, 2))
    # the wrench split between the feet by the CoP's place on the line between their centres
    u = centre[:, 1] - centre[:, 0]
    wl = np.clip(np.einsum("ntk,nk->nt", cop[..., :2] - centre[:, None, 0], u)
                 / np.sum(u * u, -1)[:, None], 0.0, 1.0)  # fmt: skip
    w = np.stack([1 - wl, wl], -1)  # (N, T, 2)
    mid = np.einsum("ntc,nck->ntk", w, centre)
    cops = np.zeros((N, T, 2, 3))
    cops[..., :2] = centre[:, None] + (cop[..., None, :2] - mid[..., None, :])
    force = w[..., None] * F[..., None, :]
    moment = w[..., None] * free[..., None, :]
    return q, qd, qdd, force, cops, moment, info


def simulate(
    skel: Skeleton,
    designs,
    *,
    contacts: dict,
    rate: float = 250.0,
    dt: float = 1e-3,
    contact_bodies=("r_foot", "l_foot"),
    radius: float = 0.02,
    friction: float = 0.9,
    solver_iterations: int = 50,
    gains_hz: tuple[float, float] = (3.0, 6.0),
    settle: float = 0.5,
    say=None,
) -> list[dict]:
    """Simulate designed standing trials on ``skel`` (the truth) in MJX, with floor contact.

    Args:
        skel: the true skeleton (free root, hinge/slide joints), float64.
        designs: :class:`~jaxbio.identification.synthetic.TrialDesign` of standing kinds
            (``STANDING_KINDS``: both feet planted throughout).
        contacts: contact sphere centres per body (body frames), e.g.
            :func:`jaxbio.templates.foot_contact_spheres` of the template.
        rate: sample rate of the recorded data [Hz]; ``1 / (rate dt)`` must be an integer.
        dt: MuJoCo time step [s].
        contact_bodies: the bodies whose contact loads are recorded (one force plate each).
        radius: contact sphere radius [m].
        friction: sliding friction coefficient of the contacts.
        solver_iterations: MuJoCo constraint-solver iterations.
        gains_hz: PD natural frequencies of the leg joints and of the other joints [Hz]
            (critically damped; the inertia of each joint from the mass matrix).
        settle: time [s] the body stands at the first designed pose before the trial starts
            (the contacts settle; not recorded).
        say: progress callback (a message string), or None.

    Returns:
        One dict per trial: ``time`` (T,), ``q`` (T, nq), ``qd``, ``qdd`` (T, nv), ``force``,
        ``cop``, ``moment`` (T, C, 3) in the world frame with the CoP on the floor,
        ``contact_factor`` (T, C) (vertical force over body weight), ``contact`` (T, C)
        (vertical force above 1 N), ``com`` (T, 3), ``markers`` (T, M, 3) noise-free,
        ``name``, and the simulation's diagnostics under ``mjx`` (joint tracking error,
        constraint solver residual, the lowest CoM height, the ML force peak, the planting's
        IK residual and balance shift, how far the feet moved on the floor).

    Raises:
        ValueError: for a design that is not a standing kind, a ``rate`` that does not divide
            the simulation rate, or a simulation that diverges or falls.
    """
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    from ..dynamics import inverse_dynamics, mass_matrix
    from ..io import mjx_external_loads, to_mjcf
    from ..kinematics import forward_kinematics
    from ..loads import ExternalLoads
    from . import synthetic as syn
    from .synthetic import _markers_com

    say = say or (lambda m: None)
    if not designs:
        raise ValueError("`designs` is empty")
    bad = [d.name for d in designs if d.name not in STANDING_KINDS]
    if bad:
        raise ValueError(
            f"`designs`: MJX trials are standing trials ({', '.join(STANDING_KINDS)}), got "
            f"{', '.join(bad)}"
        )
    if np.dtype(skel.dtype) != np.float64:
        raise ValueError(f"`skel` must be float64 for the simulation, got {np.dtype(skel.dtype)}")
    if not (dt > 0 and rate > 0):
        raise ValueError(f"`dt` and `rate` must be positive, got dt={dt}, rate={rate}")
    dec = int(round(1.0 / (rate * dt)))
    if dec < 1 or abs(dec * rate * dt - 1.0) > 1e-9:
        raise ValueError(
            f"`rate` ({rate} Hz) must divide the simulation rate 1/dt ({1.0 / dt:g} Hz)"
        )
    missing = [b for b in contact_bodies if b not in contacts]
    if missing:
        raise ValueError(f"`contacts` has no spheres on the contact bodies {missing}")
    cb = tuple(skel.body_index(b) for b in contact_bodies)
    mass = float(np.sum(np.asarray(skel.mass)))
    weight = mass * float(np.linalg.norm(np.asarray(skel.gravity)))

    # The designed motion at the simulation step: kinematics and loads consistent with it, and
    # the joint torques that produce it (the feed-forward).
    t0 = time.time()
    ref = syn.simulate(skel, list(designs), rate=1.0 / dt, contact_bodies=contact_bodies)
    N = max(len(r["time"]) for r in ref)

    def padded(key, zero=False):
        return np.stack([np.concatenate([r[key], (0.0 if zero else 1.0)
                                         * np.repeat(r[key][-1:], N - len(r[key]), 0)])
                         for r in ref])  # fmt: skip

    q_ref, qd_ref, qdd_ref = padded("q"), padded("qd", True), padded("qdd", True)
    # the settling phase: at rest, then a smooth start into the first frame's motion
    ns = int(round(settle / dt))
    q_ref, qd_ref, qdd_ref = _lead_in(q_ref, qd_ref, qdd_ref, ns, int(round(0.6 * ns)), dt)
    # feet planted, the CoP kept inside them, and loads consistent with that motion
    q_ref, qd_ref, qdd_ref, f_ref, c_ref, m_ref, plant = _plant_and_balance(
        skel, q_ref, qd_ref, qdd_ref, [ns + len(r["time"]) for r in ref], contacts,
        contact_bodies, radius, dt, say=say,
    )  # fmt: skip
    say(f"MJX trials: feet planted (IK residual {plant['ik_residual_max'].max():.1e}), root "
        f"shifted up to {plant['root_shift_max_m'].max() * 1e3:.0f} mm to keep the CoP on the "
        f"feet (left {plant['cop_outside_max_m'].max() * 1e3:.1f} mm outside)")  # fmt: skip

    @jax.jit
    def feedforward(q, qd, qdd, f, c, m):
        def one(q, qd, qdd, f, c, m):
            return inverse_dynamics(skel, q, qd, qdd, ExternalLoads(cb, f, c, m)).tau

        return jax.vmap(jax.vmap(one))(q, qd, qdd, f, c, m)

    tau_all = np.asarray(feedforward(*(jnp.asarray(a) for a in (q_ref, qd_ref, qdd_ref, f_ref,
                                                                    c_ref, m_ref))))  # fmt: skip
    # the loads carry the planted motion: no generalised force left on the floating base
    root_res = float(np.abs(tau_all[..., :6]).max())
    if not root_res < 1e-6 * weight:
        raise ValueError(f"internal: the planted motion's loads leave {root_res:.3g} on the root")
    tau_ff = tau_all[..., 6:]
    say(f"MJX trials: designed motion and feed-forward torques at {1 / dt:g} Hz "
        f"({time.time() - t0:.1f} s)")  # fmt: skip

    xml = to_mjcf(
        skel,
        contacts=contacts,
        contact_radius=radius,
        floor=0.0,
        friction=friction,
        options={
            "timestep": repr(dt),
            "tolerance": "1e-10",
            "iterations": str(int(solver_iterations)),
            "ls_iterations": "20",
            # elliptic friction cones, ten times harder than the normal direction: MuJoCo's
            # soft contacts otherwise let a loaded foot creep sideways (2 cm in a sway trial)
            "cone": "elliptic",
            "impratio": "10",
        },
    )
    m = mujoco.MjModel.from_xml_string(xml)
    # stiff contacts: time constant 2 dt (MuJoCo's lower limit for a stable step), critically
    # damped; the feet then move by ~1-2 mm on the floor instead of ~15 mm at MuJoCo's 20 ms
    m.geom_solref[:] = [2.0 * dt, 1.0]
    # PD gains k_p = I w^2, k_d = 2 I w; I: the diagonal of the mass matrix at the start pose,
    # at least the body mass at 0.22 m for the leg joints (they move the whole body while the
    # feet stand). The damping acts through MuJoCo's joint damping, which its Euler step
    # treats implicitly (a stiff foot on a soft contact stays stable).
    names = skel.dof_names
    inertia = np.diag(np.asarray(mass_matrix(skel, jnp.asarray(q_ref[0, 0]))))[6:]
    legs = np.array([any(k in n for k in ("hip", "knee", "ankle", "subtalar", "mtp"))
                     for n in names[6:]])  # fmt: skip
    inertia = np.where(legs, np.maximum(inertia, mass * 0.05), inertia)
    om = np.where(legs, 2 * math.pi * gains_hz[0], 2 * math.pi * gains_hz[1])
    kp, kd = inertia * om**2, 2 * inertia * om
    m.dof_damping[6:] = kd
    mx = mjx.put_model(m)

    # start pose: the first planted one (its lowest spheres 1 mm into the floor)
    qs0 = jnp.asarray(q_ref[:, 0])
    qd0 = jnp.asarray(qd_ref[:, 0])
    kp_j, kd_j = jnp.asarray(kp), jnp.asarray(kd)
    pick = np.asarray(cb)

    def run(q_start, v_start, q_r, qd_r, ff):
        d = mjx.make_data(mx).replace(qpos=q_start, qvel=v_start)

        def step(d, x):
            qr, qdr, f = x
            tau = f + kp_j * (qr[7:] - d.qpos[7:]) + kd_j * qdr[6:]
            d = d.replace(qfrc_applied=jnp.concatenate([jnp.zeros(6), tau]))
            d = mjx.forward(mx, d)
            lo = mjx_external_loads(mx, d, skel)
            applied = d.qfrc_applied + d.qfrc_passive
            balance = mjx.mul_m(mx, d, d.qacc) + d.qfrc_bias - d.qfrc_constraint
            rec = (d.qpos, d.qvel, d.qacc, lo.force[pick], lo.point[pick], lo.moment[pick],
                   jnp.abs(balance - applied).max())  # fmt: skip
            return mjx.euler(mx, d), rec

        return jax.lax.scan(step, d, (q_r, qd_r, ff))[1]

    t1 = time.time()
    sim = jax.jit(jax.vmap(run))
    out = sim(qs0, qd0, jnp.asarray(q_ref), jnp.asarray(qd_ref), jnp.asarray(tau_ff))
    q, qd, qdd, f, p, mo, solver = (np.asarray(a) for a in jax.block_until_ready(out))
    say(f"MJX trials: {len(ref)} x {N + ns} steps of {dt * 1e3:g} ms simulated "
        f"({time.time() - t1:.1f} s with compilation)")  # fmt: skip
    if not np.isfinite(q).all():
        raise ValueError("the MJX simulation diverged (NaN state); try a smaller `dt`")

    # Sample: kinematics at the instants, loads averaged over the sample interval.
    cop_all, mom_all = _floor_wrench(f, p, mo, 0.0)
    feet_fk = jax.jit(jax.vmap(lambda x: forward_kinematics(skel, x).position[pick]))
    m0 = np.cross(cop_all, f) + mom_all
    trials = []
    for i, (d, r) in enumerate(zip(designs, ref, strict=True)):
        n = len(r["time"])
        idx = ns + np.arange(0, n, dec)
        fs = _window_mean(f[i : i + 1], dec, idx)[0]
        ms = _window_mean(m0[i : i + 1], dec, idx)[0]
        cop, mom = _floor_wrench(fs, np.zeros_like(fs), ms, 0.0)
        qi = q[i, idx]
        mk, com = _markers_com(skel, jnp.asarray(qi[None]))
        mk, com = np.asarray(mk)[0], np.asarray(com)[0]
        if com[:, 2].min() < 0.5 * com[0, 2]:
            raise ValueError(f"trial '{d.name}': the simulated body fell (CoM height "
                             f"{com[:, 2].min():.2f} m); lower the motion's amplitude")  # fmt: skip
        track = np.degrees(np.abs(q[i, ns : ns + n, 7:] - q_ref[i, ns : ns + n, 7:]).max())
        # how far the feet slid or rolled on the floor during the recorded trial
        pos = np.asarray(feet_fk(jnp.asarray(qi)))
        slip = float(np.linalg.norm(pos - pos[:1], axis=-1).max())
        factor = np.maximum(fs[..., 2], 0.0) / weight
        trials.append(
            {
                "name": d.name,
                "time": np.arange(idx.size) / rate,
                "q": qi,
                "qd": qd[i, idx],
                "qdd": qdd[i, idx],
                "force": fs,
                "cop": cop,
                "moment": mom,
                "contact_factor": factor,
                "contact": (fs[..., 2] > 1.0).astype(np.float64),
                "com": com,
                "markers": mk,
                "mjx": {
                    "tracking_error_max_deg": float(track),
                    "constraint_solver_residual_max": float(solver[i, ns : ns + n].max()),
                    "com_height_min_m": float(com[:, 2].min()),
                    "ml_force_peak_N": float(np.abs(fs[..., 1].sum(-1)).max()),
                    "feet_ik_residual_max": float(plant["ik_residual_max"][i]),
                    "balance_root_shift_max_m": float(plant["root_shift_max_m"][i]),
                    "balance_cop_left_outside_m": float(plant["cop_outside_max_m"][i]),
                    "feet_motion_max_m": slip,
                },
            }
        )
    return trials
