"""Synthetic standing trials simulated by MuJoCo MJX with ground contact.

The trials of :mod:`jaxbio.identification.synthetic` are made consistent by integrating the
floating base under loads that a root PD law asks for: the feet are not held by the floor, and
the ground reaction, the medial-lateral force included, is whatever that law needs. Here the
floor is physical instead. The skeleton (the truth) is written to MJCF with contact spheres
under the feet (:func:`jaxbio.io.to_mjcf`), and MJX simulates each designed standing trial:

- every joint is driven through ``qfrc_applied`` by the inverse-dynamics torques of the
  designed motion (feed-forward, from :func:`jaxbio.identification.synthetic.simulate` at the
  simulation step) plus a PD law around the designed joint angles; the floating base is not
  driven, so the body's motion and the ground reaction come out of MuJoCo's contact dynamics
  (soft contacts with friction, three spheres per foot);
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
        ``name``, and the simulation's diagnostics under ``mjx`` (tracking error, constraint
        solver residual, the lowest CoM height).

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

    def padded(key):
        return np.stack([np.concatenate([r[key], np.repeat(r[key][-1:], N - len(r[key]), 0)])
                         for r in ref])  # fmt: skip

    q_ref, qd_ref, qdd_ref = padded("q"), padded("qd"), padded("qdd")
    f_ref, c_ref, m_ref = padded("force"), padded("cop"), padded("moment")
    # the settling phase: the first designed pose held, at rest
    ns = int(round(settle / dt))
    if ns > 0:

        def hold(x, rest=False):
            first = np.zeros_like(x[:, :1]) if rest else x[:, :1]
            return np.concatenate([np.repeat(first, ns, 1), x], 1)

        q_ref, qd_ref, qdd_ref = hold(q_ref), hold(qd_ref, True), hold(qdd_ref, True)
        f_ref, c_ref, m_ref = hold(f_ref), hold(c_ref), hold(m_ref)

    @jax.jit
    def feedforward(q, qd, qdd, f, c, m):
        def one(q, qd, qdd, f, c, m):
            return inverse_dynamics(skel, q, qd, qdd, ExternalLoads(cb, f, c, m)).tau[6:]

        return jax.vmap(jax.vmap(one))(q, qd, qdd, f, c, m)

    tau_ff = np.asarray(feedforward(*(jnp.asarray(a) for a in (q_ref, qd_ref, qdd_ref, f_ref,
                                                                   c_ref, m_ref))))  # fmt: skip
    say(f"MJX trials: designed motion and feed-forward torques at {1 / dt:g} Hz "
        f"({time.time() - t0:.1f} s)")  # fmt: skip

    xml = to_mjcf(
        skel,
        contacts={b: contacts[b] for b in contacts},
        contact_radius=radius,
        floor=0.0,
        friction=friction,
        options={
            "timestep": repr(dt),
            "tolerance": "1e-10",
            "iterations": str(int(solver_iterations)),
            "ls_iterations": "20",
        },
    )
    m = mujoco.MjModel.from_xml_string(xml)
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

    # Start pose: the designed one, lowered or raised so that the lowest sphere of the feet
    # sits 1 mm into the floor (about the contacts' rest).
    qs = q_ref[:, 0].copy()
    for k in range(qs.shape[0]):
        kin0 = forward_kinematics(skel, jnp.asarray(qs[k]))
        low = []
        for b, pts in contacts.items():
            j = skel.body_index(b)
            R, o = np.asarray(kin0.rotation[j]), np.asarray(kin0.position[j])
            low.append((o[2] + (R @ np.asarray(pts).T)[2]).min() - radius)
        qs[k, 2] -= min(low) + 0.001
    qs0 = jnp.asarray(qs)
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
                },
            }
        )
    return trials
