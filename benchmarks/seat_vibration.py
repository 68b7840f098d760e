"""Whole-body vibration study (configs/seat_vibration.toml): time of one set-up's analysis.

Times `jaxbio.studies.seat_vibration.analyse` (inverse dynamics, moment arms and support
Jacobians in one compiled program, recruitment of 124 actuators on 41 coordinates, joint
forces) for the polynomial (p = 3) and the min/max criteria: the first call (with
compilation) and the median of later calls, per frame. Prints a table.

    python benchmarks/seat_vibration.py [--rates 50 100] [--repeats 3]
"""

import argparse
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxbio.config import load_study_config  # noqa: E402
from jaxbio.studies import seat_vibration as sv  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "seat_vibration.toml"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("--rates", type=float, nargs="+", default=[50.0, 100.0])
    ap.add_argument("--criteria", nargs="+", default=["polynomial", "minmax"])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"# {platform.processor() or platform.machine()}, jax {jax.__version__}, "
          f"{jax.devices()[0].platform}, float64")  # fmt: skip
    print(f"{'criterion':>10} {'frames':>6} {'first call [s]':>14} {'later [s]':>9} "
          f"{'per frame [ms]':>14}")  # fmt: skip
    for crit in args.criteria:
        for rate in args.rates:
            cfg = load_study_config(
                args.config,
                overrides=[f"vibration.rate_hz={rate}", f'recruitment.criterion="{crit}"'],
            ).data
            skel = sv.build_model(cfg)
            t0 = time.perf_counter()
            res = sv.analyse(skel, cfg)
            first = time.perf_counter() - t0
            ts = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                sv.analyse(skel, cfg)
                ts.append(time.perf_counter() - t0)
            later = float(np.median(ts))
            T = len(res.time)
            print(f"{crit:>10} {T:6d} {first:14.1f} {later:9.2f} {1e3 * later / T:14.1f}",
                  flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
