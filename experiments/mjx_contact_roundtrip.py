"""One model, forward and inverse: MJX simulates the template standing on the floor, jaxbio's
inverse dynamics gives the simulated actuation back.

The whole-body template (``jaxbio.templates.whole_body_model``) is written to MJCF with three
contact spheres under each foot and a floor (``jaxbio.io.to_mjcf``), and MJX simulates a batch
of squats with arm swings, each variant with its own depth, rate and swing, in one
``jax.vmap`` over the batch. Each joint is driven through ``qfrc_applied`` by a PD law around a
reference motion plus a feed-forward from jaxbio's own inverse dynamics of that reference
(the body weight shared equally by the feet, under the CoM); the floating base is not driven.

From what MJX recorded at each instant (``qpos``, ``qvel``, ``qacc`` and the contact wrenches
on the feet, ``jaxbio.io.mjx_external_loads``), jaxbio's inverse dynamics must give back:
- MuJoCo's own balance ``M qacc + c - J^T f`` at every instant (to round-off: the equations
  of motion are the same);
- hence the torques MJX applied at every joint and zero at the floating base, up to the
  residual of MuJoCo's constraint solver (reported);
- Newton's second law for the whole body: the floor force equals ``m (a_CoM - g)``, with the
  CoM acceleration from jaxbio's kinematics;
- the CoM trajectory of the identification losses: the CoM integrated from the floor force
  (``jaxbio.identification.integrate_com``, the integrator of the CoM-trajectory
  loss) follows the CoM of the kinematics.

Outputs in ``--out``: ``summary.json``, ``trials.csv`` (one row per variant) and a figure.
About 2-3 minutes on a 2-core CPU, mostly compilation.

    python experiments/mjx_contact_roundtrip.py --out experiments/out/mjx_contact
"""

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np


def _log(t0, msg):
    print(f"[{time.time() - t0:7.1f} s] {msg}", flush=True)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("experiments/out/mjx_contact"))
    ap.add_argument("--variants", type=int, default=8, help="simulations in the batch")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated time [s]")
    ap.add_argument("--dt", type=float, default=0.001, help="MuJoCo time step [s]")
    ap.add_argument("--body-mass", type=float, default=75.0)
    ap.add_argument("--stature", type=float, default=1.75)
    ap.add_argument("--sex", default="male", choices=("male", "female"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--solver-iterations", type=int, default=50, help="MuJoCo constraint-solver iterations"
    )
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)
    if args.variants < 1:
        ap.error(f"--variants must be at least 1, got {args.variants}")
    if not (args.dt > 0 and args.duration > 10 * args.dt):
        ap.error(f"--duration ({args.duration}) must span more than 10 steps of --dt ({args.dt})")
    if args.out.exists() and any(args.out.iterdir()) and not args.overwrite:
        ap.error(f"--out {args.out} is not empty; pass --overwrite to replace its files")

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    import jaxbio
    from jaxbio.identification import integrate_com
    from jaxbio.io import mjx_external_loads, to_mjcf
    from jaxbio.templates import foot_contact_spheres, whole_body_model

    t0 = time.time()
    skel = whole_body_model(args.body_mass, args.stature, args.sex)
    radius = 0.02
    xml = to_mjcf(
        skel,
        contacts=foot_contact_spheres(skel, radius=radius),
        floor=0.0,
        friction=0.9,
        options={
            "timestep": repr(args.dt),
            "tolerance": "1e-10",
            "iterations": str(args.solver_iterations),
            "ls_iterations": "20",
        },
    )
    m = mujoco.MjModel.from_xml_string(xml)
    mx = mjx.put_model(m)
    names = skel.dof_names
    nv, mass = skel.nv, float(np.sum(np.asarray(skel.mass)))
    weight = mass * 9.81

    # Reference motions: squat depth (hip flexion), squat rate, arm swing, trunk twist.
    rng = np.random.default_rng(args.seed)
    k = args.variants
    depth = np.linspace(0.1, 0.35, k) if k > 1 else np.array([0.2])
    rate = rng.uniform(0.4, 0.8, k)
    swing = rng.uniform(0.3, 0.9, k)
    twist = rng.uniform(0.0, 0.25, k)
    sign = {"hip_flex": -1.0, "knee_flex": 2.0, "ankle_flex": -1.0}  # feet stay flat

    q0 = np.asarray(skel.neutral_q(), dtype=np.float64)
    idx = {n: names.index(n) for n in names}

    def reference(t, p):
        """Reference joint angles (nv - 6,) of variant parameters p at time t (traceable)."""
        d, f, a, w = p
        u = jnp.clip(t / 0.5, 0.0, 1.0)
        ramp = u**3 * (10 - 15 * u + 6 * u**2)  # 0 -> 1 in 0.5 s, smooth to the 2nd derivative
        s = ramp * 0.5 * (1.0 - jnp.cos(2 * jnp.pi * f * t))  # 0 -> 1 -> 0 squat cycles
        c = ramp * jnp.sin(2 * jnp.pi * f * t)
        qj = jnp.zeros(nv)
        for side in ("r", "l"):
            for n, g in sign.items():
                qj = qj.at[idx[f"{side}_{n}"]].set(g * d * s)
            arm = a * c if side == "r" else -a * c
            qj = qj.at[idx[f"{side}_shoulder_flex"]].set(arm)
            qj = qj.at[idx[f"{side}_elbow_flex"]].set(0.4 * a * (1 + c) / 2)
        qj = qj.at[idx["thoracic_rot"]].set(w * c)
        qj = qj.at[idx["lumbar_flex"]].set(0.4 * d * s)  # lean forward in the squat
        return qj[6:] + q0[7:]

    ref_d = jax.jacfwd(reference)
    ref_dd = jax.jacfwd(ref_d)

    # PD gains k_p = I w^2, k_d = 2 I w (critically damped at w). I: the inertia about each
    # joint of everything it carries (the diagonal of M with the pelvis held, neutral pose),
    # and for the leg joints, which move the whole body while the feet stand, at least the
    # body mass at 0.22 m (stiffer legs make the feet chatter on the soft contacts).
    inertia = np.diag(np.asarray(jaxbio.mass_matrix(skel, jnp.asarray(q0))))[6:]
    legs = np.array([any(k in n for k in ("hip", "knee", "ankle", "subtalar")) for n in names[6:]])
    inertia = np.where(legs, np.maximum(inertia, mass * 0.05), inertia)
    om = np.where(legs, 2 * math.pi * 3.0, 2 * math.pi * 6.0)
    kp, kd = inertia * om**2, 2 * inertia * om
    # The damping part acts through MuJoCo's joint damping, which its Euler integrator
    # treats implicitly: a stiff foot on a soft contact stays stable. It is a passive force
    # (qfrc_passive), so what the joints exert is qfrc_applied + qfrc_passive.
    m.dof_damping[6:] = kd
    mx = mjx.put_model(m)

    feet = [skel.body_names.index("r_foot"), skel.body_names.index("l_foot")]

    def com_motion(q, qd, qdd):
        """Whole-body CoM position, velocity and acceleration from jaxbio's kinematics."""
        return jaxbio.center_of_mass_motion(skel, q, qd, qdd)

    def feedforward(q_ref, qd_ref, qdd_ref):
        """Joint torques of the reference by jaxbio's inverse dynamics, the floor force
        m (a_CoM - g) shared by the feet, applied under the CoM."""
        qf = jnp.concatenate([jnp.asarray(q0[:7]), q_ref])
        vf = jnp.concatenate([jnp.zeros(6), qd_ref])
        af = jnp.concatenate([jnp.zeros(6), qdd_ref])
        c, _, cdd = com_motion(qf, vf, af)
        f = 0.5 * mass * (cdd - jnp.asarray(skel.gravity))
        pt = jnp.stack([c * jnp.array([1.0, 0.0, 0.0]), c * jnp.array([1.0, 0.0, 0.0])])
        kin = jaxbio.forward_kinematics(skel, qf)
        pt = pt.at[:, 1].set(kin.position[jnp.array(feet), 1])
        loads = jaxbio.ExternalLoads(tuple(feet), jnp.stack([f, f]), pt, jnp.zeros((2, 3)))
        return jaxbio.inverse_dynamics(skel, qf, vf, af, loads).tau[6:]

    nstep = int(round(args.duration / args.dt))

    def plan(p):
        """Reference angles, rates and feed-forward torques at every step of one variant."""

        def at(t):
            q_ref, qd_ref, qdd_ref = reference(t, p), ref_d(t, p), ref_dd(t, p)
            return q_ref, qd_ref, feedforward(q_ref, qd_ref, qdd_ref)

        return jax.vmap(at)(jnp.arange(nstep) * args.dt)

    def simulate(p):
        q_ref, qd_ref, ff = plan(p)
        d = mjx.make_data(mx)
        # Start at the reference pose, the soles 1 mm into the floor (the contacts' rest).
        qstart = jnp.concatenate([jnp.asarray(q0[:7]), q_ref[0]])
        d = d.replace(qpos=qstart.at[2].add(-0.001))

        def step(d, x):
            q_r, qd_r, tau_ff = x
            tau = tau_ff + kp * (q_r - d.qpos[7:]) + kd * qd_r
            d = d.replace(qfrc_applied=jnp.concatenate([jnp.zeros(6), tau]))
            d = mjx.forward(mx, d)
            loads = mjx_external_loads(mx, d, skel)
            rec = (
                d.time,
                d.qpos,
                d.qvel,
                d.qacc,
                d.qfrc_applied + d.qfrc_passive,
                loads.force,
                loads.point,
                loads.moment,
                # MuJoCo's own M qacc + c - J^T f: what the inverse dynamics must give back
                # whatever the constraint solver's residual
                mjx.mul_m(mx, d, d.qacc) + d.qfrc_bias - d.qfrc_constraint,
            )
            d = mjx.euler(mx, d)
            return d, rec

        return jax.lax.scan(step, d, (q_ref, qd_ref, ff))[1], q_ref

    params = jnp.asarray(np.stack([depth, rate, swing, twist], axis=1))
    _log(t0, f"MJX: {k} variants x {nstep} steps of {args.dt * 1e3:g} ms, compiling")
    sim = jax.jit(jax.vmap(simulate))
    tc = time.time()
    rec = jax.block_until_ready(sim(params))
    t_first = time.time() - tc
    tc = time.time()
    rec = jax.block_until_ready(sim(params))
    t_run = time.time() - tc
    _log(
        t0,
        f"MJX simulation: {t_first:.1f} s with compilation, {t_run:.1f} s compiled "
        f"({k * nstep / t_run:,.0f} steps/s)",
    )
    rec, q_ref = rec
    t, q, qd, qdd, applied, f_ext, p_ext, m_ext, balance = (np.asarray(a) for a in rec)
    track = np.degrees(np.abs(q[..., 7:] - np.asarray(q_ref)).max(axis=(1, 2)))
    if not np.isfinite(q).all():
        raise RuntimeError("the simulation diverged (NaN state); try a smaller --dt")

    # jaxbio's inverse dynamics of every recorded instant, with MJX's contact wrenches.
    bodies = tuple(range(skel.nbody))

    @jax.jit
    def inverse(q, qd, qdd, f, p, mo):
        def one(q, qd, qdd, f, p, mo):
            loads = jaxbio.ExternalLoads(bodies, f, p, mo)
            tau = jaxbio.inverse_dynamics(skel, q, qd, qdd, loads).tau
            tau_free = jaxbio.inverse_dynamics(skel, q, qd, qdd).tau
            return (tau, tau_free, *com_motion(q, qd, qdd))

        return jax.vmap(jax.vmap(one))(q, qd, qdd, f, p, mo)

    args_id = tuple(jnp.asarray(a) for a in (q, qd, qdd, f_ext, p_ext, m_ext))
    jax.block_until_ready(inverse(*args_id))
    tc = time.time()
    out_id = jax.block_until_ready(inverse(*args_id))
    t_id = time.time() - tc
    tau, tau_free, com, com_v, com_a = (np.asarray(a) for a in out_id)
    _log(t0, f"jaxbio inverse dynamics of all {k * nstep:,} instants: {t_id:.2f} s compiled")

    # 1. Actuation recovered.
    joint_err = np.abs(tau[..., 6:] - applied[..., 6:]).max(axis=(1, 2))
    joint_peak = np.abs(applied[..., 6:]).max(axis=(1, 2))
    # ... against MuJoCo's equations of motion themselves (independent of the solver), and
    # the constraint solver's residual, which the comparison with the applied torques carries
    eom_err = np.abs(tau - balance).max(axis=(1, 2)) / np.abs(balance).max(axis=(1, 2))
    solver = np.abs(balance - applied).max(axis=(1, 2))
    root_force_err = np.abs(tau[..., :3]).max(axis=(1, 2))
    root_moment_err = np.abs(tau[..., 3:6]).max(axis=(1, 2))
    # Without the loads the floating base carries the floor's wrench instead.
    root_free = np.abs(tau_free[..., :3]).max(axis=(1, 2))
    # 2. Newton: floor force vs m (a_CoM - g), a_CoM from jaxbio's kinematics of MJX's qacc.
    floor = f_ext.sum(axis=2)
    newton = mass * (com_a - np.asarray(skel.gravity)) - floor
    newton_rms = np.sqrt((newton**2).sum(-1).mean(1))
    # 3. CoM integrated from the floor force by MuJoCo's semi-implicit Euler.
    acc = floor / mass + np.asarray(skel.gravity)
    c_int = np.asarray(
        jax.vmap(integrate_com, in_axes=(0, 0, 0, None))(
            jnp.asarray(acc), jnp.asarray(com[:, 0]), jnp.asarray(com_v[:, 0]), args.dt
        )
    )
    com_err = np.abs(c_int - com).max(axis=(1, 2))
    stand = (q[:, :, 2] > 0.5 * q0[2]).all(axis=1)
    airborne = (floor[..., 2] <= 0).mean(axis=1)

    summary = {
        "model": f"whole_body_model({args.body_mass}, {args.stature}, {args.sex!r})",
        "variants": k,
        "steps": nstep,
        "dt_s": args.dt,
        "mjx_seconds_first_call": t_first,
        "mjx_seconds_compiled": t_run,
        "inverse_dynamics_seconds": t_id,
        "all_standing": bool(stand.all()),
        "tracking_error_max_deg": float(track.max()),
        "fraction_of_instants_without_floor_contact": float(airborne.max()),
        "com_height_min_m": float(com[..., 2].min()),
        "equations_of_motion_error_relative": float(eom_err.max()),
        "constraint_solver_residual_max": float(solver.max()),
        "joint_torque_error_max_Nm": float(joint_err.max()),
        "joint_torque_error_relative": float((joint_err / joint_peak).max()),
        "root_force_residual_max_N": float(root_force_err.max()),
        "root_moment_residual_max_Nm": float(root_moment_err.max()),
        "root_force_without_contact_loads_max_N": float(root_free.max()),
        "newton_residual_rms_N": float(newton_rms.max()),
        "com_integration_error_max_m": float(com_err.max()),
        "peak_vertical_floor_force_bw": float(floor[..., 2].max() / weight),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [
        "variant,depth_rad,rate_hz,swing_rad,twist_rad,standing,joint_err_Nm,"
        "joint_peak_Nm,root_force_res_N,root_moment_res_Nm,newton_rms_N,com_err_m"
    ]
    for i in range(k):
        rows.append(
            ",".join(
                str(x)
                for x in (
                    i,
                    depth[i],
                    rate[i],
                    swing[i],
                    twist[i],
                    int(stand[i]),
                    joint_err[i],
                    joint_peak[i],
                    root_force_err[i],
                    root_moment_err[i],
                    newton_rms[i],
                    com_err[i],
                )
            )
        )
    _write(args.out / "trials.csv", "\n".join(rows) + "\n")
    _write(args.out / "summary.json", json.dumps(summary, indent=2) + "\n")
    if not args.no_plot:
        _plot(
            args.out / "mjx_contact_roundtrip.png",
            t,
            applied,
            tau,
            floor,
            com,
            c_int,
            names,
            weight,
        )
    for key, val in summary.items():
        print(f"  {key}: {val}")
    _log(t0, f"wrote {args.out}")
    return summary


def _write(path: pathlib.Path, text: str):
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _plot(path, t, applied, tau, floor, com, c_int, names, weight):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    i = len(t) - 1
    tt = t[i]
    for n, col in (("r_knee_flex", "C0"), ("r_hip_flex", "C1"), ("r_shoulder_flex", "C2")):
        j = names.index(n)
        ax[0, 0].plot(
            tt, applied[i, :, j], col, lw=2.5, alpha=0.4, label=f"{n}: MJX (applied + damping)"
        )
        ax[0, 0].plot(tt, tau[i, :, j], col + "--", lw=1, label=f"{n}: jaxbio ID")
    ax[0, 0].set(xlabel="time [s]", ylabel="torque [N m]", title="Joint torques, last variant")
    ax[0, 0].legend(fontsize=7)
    for v in range(len(t)):
        ax[0, 1].plot(t[v], floor[v, :, 2] / weight, lw=1)
    ax[0, 1].set(
        xlabel="time [s]",
        ylabel="vertical floor force [BW]",
        title="Floor force of every variant (MJX contacts)",
    )
    ax[1, 0].semilogy(tt, np.abs(tau[i, :, :6]).max(-1) + 1e-18, label="root residual, with loads")
    ax[1, 0].semilogy(
        tt, np.abs(tau[i, :, 6:] - applied[i, :, 6:]).max(-1) + 1e-18, label="joint torque error"
    )
    ax[1, 0].set(xlabel="time [s]", ylabel="[N, N m]", title="jaxbio ID vs MJX, last variant")
    ax[1, 0].legend(fontsize=8)
    ax[1, 1].plot(tt, com[i, :, 2], lw=2.5, alpha=0.4, label="CoM height, kinematics")
    ax[1, 1].plot(tt, c_int[i, :, 2], "k--", lw=1, label="integrated from the floor force")
    ax[1, 1].set(xlabel="time [s]", ylabel="[m]", title="CoM trajectory, last variant")
    ax[1, 1].legend(fontsize=8)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


if __name__ == "__main__":
    main(sys.argv[1:])
