"""Benchmark: batched MJX forward simulation of the whole-body template with foot contact,
and jaxbio's inverse dynamics of every simulated instant (``experiments/mjx_contact_roundtrip.py``).

Prints one table row per batch size: compilation + first call, the compiled simulation's
wall time, simulation steps per second (all variants together), the inverse-dynamics
frames per second of the analysis, and the identities' worst errors (joint torques against
MuJoCo's own M qacc + c - J^T f and against what MJX applied, relative; floating-base
residual [N]; MJX's constraint-solver residual). float64, as the experiment.

    python benchmarks/mjx_contact.py --variants 8 64 --duration 0.5
"""

import argparse
import importlib.util
import os
import pathlib
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", nargs="+", type=int, default=[8, 64])
    ap.add_argument("--duration", type=float, default=0.5)
    ap.add_argument("--dt", type=float, default=0.001)
    args = ap.parse_args()
    spec = importlib.util.spec_from_file_location(
        "mjx_contact_roundtrip", HERE.parent / "experiments" / "mjx_contact_roundtrip.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rows = []
    for k in args.variants:
        with tempfile.TemporaryDirectory() as tmp:
            s = mod.main(
                [
                    "--out",
                    os.path.join(tmp, "out"),
                    "--variants",
                    str(k),
                    "--duration",
                    str(args.duration),
                    "--dt",
                    str(args.dt),
                    "--no-plot",
                ]
            )
        rows.append(s)
        import jax

        dev = jax.devices()[0]
        print(f"\ndevice: {dev.platform} {getattr(dev, 'device_kind', '')}", flush=True)
        print(
            "| variants | steps each | first call [s] | compiled [s] | sim steps/s | "
            "ID frames/s | vs M qacc + c - J^T f (rel) | joint torque err (rel) | "
            "root residual [N] | solver residual |"
        )
        print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            n = r["variants"] * r["steps"]
            print(
                f"| {r['variants']} | {r['steps']} | {r['mjx_seconds_first_call']:.1f} | "
                f"{r['mjx_seconds_compiled']:.2f} | {n / r['mjx_seconds_compiled']:,.0f} | "
                f"{n / r['inverse_dynamics_seconds']:,.0f} | "
                f"{r['equations_of_motion_error_relative']:.1e} | "
                f"{r['joint_torque_error_relative']:.1e} | "
                f"{r['root_force_residual_max_N']:.1e} | "
                f"{r['constraint_solver_residual_max']:.1e} |",
                flush=True,
            )


if __name__ == "__main__":
    sys.exit(main())
