"""Synthetic identification experiment: recover masses, CoMs, joint centres and the ML GRF.

Runs the `jaxbio identify` pipeline on configs/identify_synthetic.toml (human44 truth model
perturbed from the tables; jumps with flight, squats, arm swings, a somersault, gait, sway;
markers 1 mm, forces 1 % + 2 N) and prints errors vs truth against the targets.

    python experiments/identify_synthetic.py [--noise-free] [--out DIR] [--set KEY=VALUE ...]
"""

import argparse
import sys
import time
from pathlib import Path

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxbio import cli_identify  # noqa: E402
from jaxbio.studies import atomic_output_dir  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "identify_synthetic.toml"))
    ap.add_argument(
        "--noise-free",
        action="store_true",
        help="consistency check: no noise, the generator's kinematics and ML force, 1 kHz "
        "samples, negligible priors (recovers masses > 2 kg to ~1e-5)",
    )
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args(argv)
    sets = list(args.set)
    if args.noise_free:
        # 1 kHz: at 250 Hz the sampled landing transients integrate to the true CoM only
        # within ~3e-5 m, which biases the estimates at the noise-free weights; the ML force
        # is taken as measured because its spline basis cannot represent the generator's
        # exactly (add --set identify.estimate_ml=true to include it)
        sets = [
            "synthetic.noise=false",
            "synthetic.use_true_kinematics=true",
            "synthetic.rate=1000",
            "identify.estimate_ml=false",
            "weights.prior=1e-8",
            "kinematics.prior_weight=1e-8",
            "preprocess.cutoff=0.0",
            "weights.sigma_com=1e-4",
            "weights.sigma_force=1.0",
            "weights.sigma_moment=0.2",
            "weights.smooth=1e-6",
            "optimiser.tol=1e-14",
            "optimiser.steps=80",
            *sets,
        ]
    cfg = cli_identify.load_config(args.config, sets)
    out = Path(
        args.out
        or (ROOT / cfg["output"]["folder"]).as_posix() + ("_noisefree" if args.noise_free else "")
    )
    t0 = time.perf_counter()

    def say(m):
        print(f"[{time.perf_counter() - t0:6.1f} s] {m}", file=sys.stderr, flush=True)

    with atomic_output_dir(out, overwrite=True) as tmp:
        summary = cli_identify.run(cfg, tmp, base_dir=Path(args.config).resolve().parent, say=say)
    print(cli_identify.results_table(summary))
    te = summary["truth_errors"]
    print("\nmass errors (all segments):")
    for r in te["mass"]:
        print(
            f"  {r['body']:12s} true {r['true']:7.3f} est {r['estimate']:7.3f} kg  "
            f"error {r['error_pct']:+6.2f} %  SE {r['se']:.3f}  in 2SE: {r['within_2se']}"
        )
    print("CoM errors [mm] (reference frame x y z, SE):")
    for r in te["com"]:
        e, s = r["error_mm"], r["se_mm"]
        print(
            f"  {r['body']:12s} "
            + " ".join(f"{a:+6.2f}" for a in e)
            + "   SE "
            + " ".join(f"{a:5.2f}" for a in s)
        )
    if "joint_centres" in te:
        print("joint-centre errors [mm] (x y z; * = flagged not excited; SE):")
        for r in te["joint_centres"]:
            print(
                f"  {r['body']:12s} "
                + " ".join(
                    f"{a:+6.2f}{'*' if f else ' '}"
                    for a, f in zip(r["error_mm"], r["flagged"], strict=True)
                )
                + "  SE "
                + " ".join(f"{a:5.2f}" for a in r["se_mm"])
            )
    print(f"\ntotal {summary['elapsed_s']:.1f} s; outputs in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
