"""Muscle recruitment on the MyoSuite leg (80 muscles, 14 driven coordinates): time per frame.

Random leg poses (coupled knee joints set from their polynomials), quasi-static torques from
jaxbio, moment arms from MuJoCo C (`MuscleModel.moment_arms`, one `mj_fwdPosition` per frame)
and the interior-point recruitment (`jaxbio.muscles.recruit`, quadratic criterion, 40
iterations), median of repeats after compilation. Prints a table.

    python benchmarks/recruitment.py [--frames 100 1000] [--dtypes float64 float32]
"""

import argparse
import platform
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxbio  # noqa: E402
from jaxbio.muscles import MuscleModel, recruit  # noqa: E402

MYOLEG = (
    Path(__file__).resolve().parents[2]
    / "shared/data/myosuite_myo_sim_myolegs/myo_sim/leg/myolegs.xml"
)
LEG = ("hip_flexion", "hip_adduction", "hip_rotation", "knee_angle", "ankle_angle")


def poses(mm, n, rng):
    m = mm.model
    q = np.tile(m.qpos0, (n, 1))
    for side in ("r", "l"):
        for j in LEG:
            jid = m.joint(f"{j}_{side}").id
            lo, hi = m.jnt_range[jid]
            q[:, m.jnt_qposadr[jid]] = rng.uniform(lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo), n)
    return mm.coupled_qpos(q)


def med(f, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(MYOLEG))
    ap.add_argument("--frames", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        skel = jaxbio.load_mjcf(args.model)
    mm = MuscleModel.from_mjcf(args.model)
    qs_fn = jax.jit(jax.vmap(lambda q: jaxbio.quasi_static(skel, q).tau))
    rng = np.random.default_rng(0)
    print(f"# {platform.processor() or platform.machine()}, jax {jax.__version__}, "
          f"{jax.devices()[0].platform}; {len(mm.names)} muscles, {len(mm.driven)} coordinates")  # fmt: skip
    print("| frames | dtype | moment arms (MuJoCo C) [us/frame] | recruitment [us/frame] "
          "| compile [s] | max KKT residual | max reserve [N m] |")  # fmt: skip
    print("|---:|---|---:|---:|---:|---:|---:|")
    for n in args.frames:
        q = poses(mm, n, rng)
        tau = np.asarray(qs_fn(jnp.asarray(q)))
        t_arm = med(lambda q=q: mm.moment_arms(q), args.repeats)
        Rd, td = mm.driven_problem(q, tau)
        for dt in args.dtypes:
            R_ = jnp.asarray(Rd, dt)
            t_ = jnp.asarray(td, dt)
            N_ = jnp.asarray(mm.strength, dt)
            t0 = time.perf_counter()
            res = recruit(R_, t_, N_, power=2.0)
            res.force.block_until_ready()
            comp = time.perf_counter() - t0
            t_rec = med(
                lambda R_=R_, t_=t_, N_=N_: recruit(
                    R_, t_, N_, power=2.0
                ).force.block_until_ready(),
                args.repeats,
            )
            print(f"| {n} | {dt} | {1e6 * t_arm / n:.1f} | {1e6 * t_rec / n:.1f} | "
                  f"{max(comp - t_rec, 0):.1f} | {float(np.max(res.kkt)):.1e} | "
                  f"{float(np.max(np.abs(res.reserve))):.3f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
