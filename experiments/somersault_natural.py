"""Joint loads of a front somersault in natural coordinates, checked against the RNEA.

The somersault paper solves the inverse dynamics of a 3D whole-body model defined in natural
coordinates (points and unit vectors, rigid-body, joint and driving constraints, joint loads
as Lagrange multipliers). This runs that formulation (:mod:`jaxbio.natural`) on a synthetic
standing front somersault of a 53 kg, 1.63 m athlete (the paper's gymnast's mass and height;
de Leva whole-body template, 16 segments, 41 DOF): push-off from both feet, forward rotation
and a tucked flight, integrated so that the recorded ground loads are consistent with the
motion (:mod:`jaxbio.identification.synthetic`), sampled at 100 Hz as the paper's cameras.

Positions are solved frame after frame by Newton-Raphson on the constraints, each frame
starting from the previous one (the paper's eq. 3), velocities and accelerations from the
constraint derivatives (eq. 4), the multipliers from the equations of motion (eq. 5). The
same frames go through the recursive Newton-Euler algorithm; the two must agree to round-off.
Outputs (atomically, to --out): ``timeseries.csv`` (joint torques and the reactions at the
right ankle, knee, hip, the neck and the right shoulder, world components: x anterior,
y medial-lateral, z vertical), ``summary.json`` (peaks, engine agreement, timings) and
``somersault_natural.png`` (the paper's Figs. 5, 6 and 8 for this motion).

The paper's other step follows: the medial-lateral ground reaction is dropped from the
"measured" force and found again by minimising the difference between the CoM of the
segment kinematics and the CoM obtained by integrating the forces, in the frontal plane
(:mod:`jaxbio.identification`, segment parameters fixed; noise-free data here, see
``jaxbio identify`` and experiments/identify_synthetic.py for noisy data). This is not the
paper's handspring vault (no springboard, no table, no recorded data), so its peak values are
not the paper's.

    python experiments/somersault_natural.py [--out DIR] [--overwrite] [--seed N]
"""

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxbio  # noqa: E402
from jaxbio import natural, templates  # noqa: E402
from jaxbio.identification import synthetic  # noqa: E402
from jaxbio.studies import atomic_output_dir  # noqa: E402
from jaxbio.studies._common import json_default  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# joint -> (body whose proximal joint it is, its flexion coordinate)
JOINTS = {
    "r_ankle": ("r_foot", "r_ankle_flex"),
    "r_knee": ("r_shank", "r_knee_flex"),
    "r_hip": ("r_thigh", "r_hip_flex"),
    "neck": ("head", "neck_flex"),
    "r_shoulder": ("r_upperarm", "r_shoulder_flex"),
}


def make_trial(seed: int, rate: float):
    """The athlete's model and a consistent synthetic somersault (dict of numpy arrays)."""
    skel = templates.whole_body_model(53.0, 1.63, "female")
    rng = np.random.default_rng(seed)
    des = synthetic.design("somersault", skel, rng, amp=0.03)
    trial = synthetic.simulate(skel, [des], rate=rate, contact_bodies=("r_foot", "l_foot"))[0]
    return skel, trial


def loads_of(skel, trial):
    """Per-frame ground loads on the feet (the recorded force, CoP and free moment)."""
    bodies = (skel.body_index("r_foot"), skel.body_index("l_foot"))
    return jaxbio.ExternalLoads(
        bodies,
        jnp.asarray(trial["force"]),
        jnp.asarray(trial["cop"]),
        jnp.asarray(trial["moment"]),
    )


def solve_natural(skel, q, qd, qdd, loads):
    """Positions frame after frame (warm start), then the multipliers of every frame."""
    x0 = natural.solve_positions(skel, q[0])

    def step(x_prev, qk):
        x = natural.solve_positions(skel, qk, guess=x_prev, iterations=4)
        return x, x

    _, xs = jax.lax.scan(step, x0, q)
    # two more Newton steps from the warm-started positions: at low frame rates the four steps
    # of the scan leave residuals of ~1e-11
    res = jax.vmap(lambda a, b, c, ld, g: natural.inverse_dynamics(skel, a, b, c, ld, g, 2))(
        q, qd, qdd, loads, xs
    )
    return jax.block_until_ready(res)


def estimate_ml(skel, trial, knot_spacing: float = 0.05, steps: int = 30):
    """The paper's medial-lateral ground reaction: minimise the frontal-plane CoM error.

    The measured force keeps its vertical and antero-posterior components; its
    medial-lateral one is ignored and replaced by a spline (the ratio to the vertical force,
    zero off contact) and found, with the initial CoM position and velocity, so that the CoM
    obtained by integrating the forces follows the CoM of the segment kinematics along y.
    Returns the estimated and the true (applied) ML force of both feet, (T,) each.
    """
    from jaxbio.identification import losses as L
    from jaxbio.identification import params as PM
    from jaxbio.identification.fit import fit

    batch = L.make_batch(
        [trial],
        skel,
        contact_bodies=("r_foot", "l_foot"),
        knot_spacing=knot_spacing,
        estimate_ml=True,
    )
    pm = PM.param_map(skel, masses=False, com=False, ntrial=1, ncontact=2, nbasis=batch.nbasis)
    loss = L.Loss((L.CoMTrajectory(1.0, 1e-3, axes=(1,)), L.Smoothness(1.0)))
    sol = fit(pm, loss, batch, skeleton=skel, max_steps=steps, progress=False, throw=False)
    tp = jax.tree.map(lambda a: a[0], pm.trial_params(sol.theta))
    bk = jax.tree.map(lambda a: a[0], batch)
    force = np.asarray(L.total_forces(bk, tp))[: len(trial["time"])]
    if not np.all(np.isfinite(force)):
        raise FloatingPointError("the medial-lateral force estimate holds NaN or inf")
    return force[:, :, 1].sum(1), np.asarray(trial["force"])[:, :, 1].sum(1), sol


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "outputs" / "somersault_natural"))
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=100.0, help="frames per second")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)
    if args.rate <= 0:
        ap.error(f"--rate must be positive, got {args.rate}")
    t0 = time.perf_counter()
    skel, trial = make_trial(args.seed, args.rate)
    T = trial["q"].shape[0]
    print(f"[{time.perf_counter() - t0:6.1f} s] somersault: {T} frames at {args.rate:g} Hz")
    q, qd, qdd = (jnp.asarray(trial[k]) for k in ("q", "qd", "qdd"))
    loads = loads_of(skel, trial)

    t1 = time.perf_counter()
    nat = solve_natural(skel, q, qd, qdd, loads)
    t_nat = time.perf_counter() - t1
    t1 = time.perf_counter()
    nat = solve_natural(skel, q, qd, qdd, loads)
    t_nat_run = time.perf_counter() - t1
    print(
        f"[{time.perf_counter() - t0:6.1f} s] natural coordinates: {skel.nbody * 12} coordinates, "
        f"{skel.nbody * 12} constraints; {t_nat:.1f} s with compilation, {t_nat_run:.2f} s run"
    )
    rnea = jax.jit(jax.vmap(lambda a, b, c, ld: jaxbio.inverse_dynamics(skel, a, b, c, ld)))
    ref = jax.block_until_ready(rnea(q, qd, qdd, loads))

    for name, arr in (("tau", nat.tau), ("joint_force", nat.joint_force)):
        if not np.all(np.isfinite(np.asarray(arr))):
            print(f"error: the natural-coordinate {name} holds NaN or inf", file=sys.stderr)
            return 1
    agree = {}
    for name in ("tau", "joint_force", "joint_moment"):
        a, b = np.asarray(getattr(nat, name)), np.asarray(getattr(ref, name))
        agree[name] = float(np.abs(a - b).max() / np.abs(b).max())
    residual = float(np.asarray(nat.constraint_residual).max())
    print(
        f"agreement with the RNEA (max |difference| / max |value|): tau {agree['tau']:.1e}, "
        f"joint force {agree['joint_force']:.1e}, joint moment {agree['joint_moment']:.1e}; "
        f"largest constraint residual {residual:.1e}"
    )

    t1 = time.perf_counter()
    ml_est, ml_true, ml_sol = estimate_ml(skel, trial)
    ml_rms = float(np.sqrt(np.mean((ml_est - ml_true) ** 2)))
    ml_peak = float(np.abs(ml_true).max())
    print(
        f"[{time.perf_counter() - t0:6.1f} s] ML ground reaction from the frontal-plane CoM "
        f"trajectory ({ml_sol.status}, {ml_sol.steps} steps, {time.perf_counter() - t1:.1f} s): "
        f"RMS error {ml_rms:.2f} N = {100 * ml_rms / max(ml_peak, 1e-9):.1f} % of the peak "
        f"{ml_peak:.1f} N"
    )

    time_s = np.asarray(trial["time"])
    contact = np.asarray(trial["contact"]).max(axis=1) > 0
    rows = {
        "time_s": time_s,
        "contact": contact.astype(int),
        "ml_force_true_N": ml_true,
        "ml_force_estimated_N": ml_est,
    }
    summary_joints = {}
    for jn, (body, dof) in JOINTS.items():
        b = skel.body_index(body)
        d = skel.dof_names.index(dof)
        F = np.asarray(nat.joint_force[:, b])
        M = np.asarray(nat.joint_moment[:, b])  # about the body origin = the joint centre
        tau = np.asarray(nat.tau[:, d])
        for k, ax in enumerate("xyz"):
            rows[f"{jn}_force_{ax}_N"] = F[:, k]
        for k, ax in enumerate("xyz"):
            rows[f"{jn}_moment_{ax}_Nm"] = M[:, k]
        rows[f"{dof}_torque_Nm"] = tau
        summary_joints[jn] = {
            "flexion_torque_peak_Nm": [float(tau.min()), float(tau.max())],
            "force_peak_N": {
                ax: [float(F[:, k].min()), float(F[:, k].max())]
                for k, ax in enumerate(("anterior", "medial_lateral", "vertical"))
            },
            "force_magnitude_peak_N": float(np.linalg.norm(F, axis=1).max()),
        }
    grf = np.asarray(trial["force"]).sum(axis=1)
    summary = {
        "model": "de Leva whole-body template, 53 kg, 1.63 m, female (16 segments, 41 DOF)",
        "motion": "synthetic standing front somersault (push-off, forward rotation, tuck)",
        "frames": T,
        "rate_hz": args.rate,
        "seed": args.seed,
        "natural_coordinates": skel.nbody * 12,
        "agreement_with_rnea_relative": agree,
        "max_constraint_residual": residual,
        "seconds_natural_with_compile": t_nat,
        "seconds_natural_run": t_nat_run,
        "ground_reaction_peak_N": float(np.linalg.norm(grf, axis=1).max()),
        "ground_reaction_peak_body_weights": float(
            np.linalg.norm(grf, axis=1).max() / (float(skel.total_mass) * 9.81)
        ),
        "ml_ground_reaction": {
            "method": "frontal-plane CoM trajectory error minimised over a spline ML force "
            "(ratio to the vertical force) and the initial CoM state; noise-free data",
            "status": ml_sol.status,
            "steps": int(ml_sol.steps),
            "rms_error_N": ml_rms,
            "peak_N": ml_peak,
            "rms_error_pct_of_peak": 100 * ml_rms / max(ml_peak, 1e-9),
        },
        "joints": summary_joints,
    }
    with atomic_output_dir(args.out, overwrite=args.overwrite) as tmp:
        with open(tmp / "timeseries.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            keys = list(rows)
            w.writerow(keys)
            for i in range(T):
                w.writerow([f"{rows[k][i]:.6g}" for k in keys])
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=json_default))
        if not args.no_plot:
            _plot(tmp / "somersault_natural.png", time_s, contact, rows, grf)
    for jn, s in summary_joints.items():
        lo, hi = s["flexion_torque_peak_Nm"]
        print(
            f"  {jn:<11} flexion torque {lo:8.1f} .. {hi:7.1f} N m, "
            f"reaction up to {s['force_magnitude_peak_N']:7.1f} N"
        )
    print(f"[{time.perf_counter() - t0:6.1f} s] outputs written to {args.out}")
    return 0


def _plot(path, t, contact, rows, grf):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(3, 2, figsize=(11, 10), sharex=True)

    def shade(ax):
        if contact.any():
            ax.axvspan(t[contact][0], t[contact][-1], color="0.9", zorder=0)

    ax = axs[0, 0]
    shade(ax)
    for dof in ("r_ankle_flex", "r_knee_flex", "r_hip_flex"):
        ax.plot(t, rows[f"{dof}_torque_Nm"], label=dof)
    ax.set_ylabel("flexion torque [N m]")
    ax.set_title("leg joint torques (paper Fig. 5)")
    ax.legend(fontsize=8)
    ax = axs[0, 1]
    shade(ax)
    for jn, ls in (("r_ankle", "-"), ("r_knee", "--"), ("r_hip", ":")):
        for ax_name, col in (("x", "C0"), ("y", "C1"), ("z", "C2")):
            ax.plot(
                t,
                rows[f"{jn}_force_{ax_name}_N"],
                ls,
                color=col,
                label=f"{jn} {ax_name}" if jn == "r_ankle" or ax_name == "z" else None,
            )
    ax.set_ylabel("force on the distal segment [N] (x AP, y ML, z up)")
    ax.set_title("reactions in the right leg (paper Fig. 6)")
    ax.legend(fontsize=7, ncol=2)
    ax = axs[1, 0]
    shade(ax)
    for ax_name in "xyz":
        ax.plot(t, rows[f"neck_moment_{ax_name}_Nm"], label=f"neck moment {ax_name}")
    ax.plot(t, rows["r_shoulder_flex_torque_Nm"], "k--", label="r_shoulder_flex torque")
    ax.set_ylabel("[N m]")
    ax.set_title("neck and shoulder (paper Figs. 7, 8)")
    ax.legend(fontsize=8)
    ax = axs[1, 1]
    shade(ax)
    for k, name in ((0, "AP"), (2, "vertical")):
        ax.plot(t, grf[:, k], label=name)
    ax.set_ylabel("ground reaction [N]")
    ax.set_title("ground reaction, both feet (as measured)")
    ax.legend(fontsize=8)
    ax = axs[2, 1]
    shade(ax)
    ax.plot(t, rows["ml_force_true_N"], label="applied")
    ax.plot(t, rows["ml_force_estimated_N"], "k--", label="from the frontal-plane CoM trajectory")
    ax.set_ylabel("ML ground reaction [N]")
    ax.set_xlabel("time [s]")
    ax.set_title("medial-lateral ground reaction (not measured)")
    ax.legend(fontsize=8)
    ax = axs[2, 0]
    shade(ax)
    for jn, ls in (("r_hip", "-"), ("r_knee", "--")):
        for ax_name, col in (("x", "C3"), ("z", "C4")):
            ax.plot(t, rows[f"{jn}_moment_{ax_name}_Nm"], ls, color=col, label=f"{jn} {ax_name}")
    ax.set_ylabel("joint moment [N m]")
    ax.set_xlabel("time [s]")
    ax.set_title("leg moments about the AP (x) and vertical (z) axes")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
