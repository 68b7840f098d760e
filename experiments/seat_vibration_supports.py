"""Which supports keep a seated occupant balanced under lateral rocking (the vibration paper)?

The paper asks where support points should be; its model could not be balanced without arm
support. This runs the study of configs/seat_vibration.toml over support set-ups (armrests,
backrest, seat friction) and over the rocking frequency, and prints for each whether the
equilibrium equations have a solution with compression-only supports (the unbalanced root
force and moment left to the reserves), the peak lumbar compression and the peak muscle
activity.

    python experiments/seat_vibration_supports.py [--config FILE] [--rate HZ] [--json FILE]
"""

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

from jaxbio.config import load_study_config  # noqa: E402
from jaxbio.studies import seat_vibration as sv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "seat_vibration.toml"))
    ap.add_argument("--rate", type=float, default=50.0, help="frames per second")
    ap.add_argument("--frictions", type=float, nargs="+", default=[0.3, 0.5, 0.8])
    ap.add_argument("--frequencies", type=float, nargs="+", default=[0.5, 1.0])
    ap.add_argument("--json", help="write the rows as JSON")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = []
    header = (
        f"{'f [Hz]':>6} {'mu':>4} {'armrests':>8} {'backrest':>8} {'balanced':>8} "
        f"{'F_unbal [N]':>11} {'M_unbal [N m]':>13} {'comp max [N]':>12} {'act max [%]':>11}"
    )
    print(header)
    skel = None
    combos = itertools.product(args.frequencies, args.frictions, (True, False), (True, False))
    for f, mu, arm, back in combos:
        sets = [
            f"vibration.frequency_hz={f}",
            f"vibration.rate_hz={args.rate}",
            f"seat.friction={mu}",
            f"seat.armrests={str(arm).lower()}",
            f"seat.backrest={str(back).lower()}",
        ]
        cfg = load_study_config(args.config, overrides=sets).data
        skel = sv.build_model(cfg) if skel is None else skel
        s = sv.analyse(skel, cfg).summary
        row = dict(
            frequency_hz=f,
            friction=mu,
            armrests=arm,
            backrest=back,
            balanced=s["balanced"],
            unbalanced_force_N=s["root_unbalanced_force_N_max"],
            unbalanced_moment_Nm=s["root_unbalanced_moment_Nm_max"],
            lumbar_compression_max_N=s["lumbar_compression_N"]["max"],
            activity_max_pct=s["activity_envelope_pct"]["muscles_max"],
        )
        rows.append(row)
        print(
            f"{f:6.2f} {mu:4.2f} {str(arm):>8} {str(back):>8} {str(s['balanced']):>8} "
            f"{row['unbalanced_force_N']:11.1f} {row['unbalanced_moment_Nm']:13.1f} "
            f"{row['lumbar_compression_max_N']:12.0f} {row['activity_max_pct']:11.0f}",
            flush=True,
        )
    print(f"\n{len(rows)} set-ups in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
