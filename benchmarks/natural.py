"""Inverse dynamics in natural coordinates against the RNEA, same frames, same process.

Times `jaxbio.natural.inverse_dynamics` (Newton-Raphson positions from the composed pose,
constraint derivatives, multipliers by tree-ordered block solves) and
`jaxbio.inverse_dynamics` (the RNEA, its default engine) jitted and vmapped over random
frames of a model: compilation separately, then the median of repeats, per frame. Prints a
table with the ratio natural / RNEA.

    python benchmarks/natural.py [--model template|PATH.xml] [--batches 1 100 1000]
        [--iterations 2] [--dtype float64] [--repeats 5]
"""

import argparse
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxbio  # noqa: E402
from jaxbio import natural, templates  # noqa: E402
from jaxbio.inverse_kinematics import retract  # noqa: E402


def _timed(f, args, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="template", help="'template' or an MJCF file")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 100, 1000])
    ap.add_argument("--iterations", type=int, default=2, help="Newton steps per frame")
    ap.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if args.model == "template":
        skel = templates.whole_body_model(75.0, 1.75)
    else:
        skel = jaxbio.load_mjcf(args.model, warn=False)
    dtype = jnp.dtype(args.dtype)
    skel = skel.astype(dtype)
    print(f"# {platform.processor() or platform.machine()}, jax {jax.__version__}, "
          f"{jax.devices()[0].platform}, {args.dtype}, {args.model}: {skel.nbody} bodies, "
          f"nv {skel.nv}, {args.iterations} Newton steps")  # fmt: skip
    print(f"{'batch':>7} {'natural compile [s]':>19} {'natural [us/frame]':>18} "
          f"{'RNEA compile [s]':>16} {'RNEA [us/frame]':>15} {'ratio':>7} "
          f"{'max |d tau|/max|tau|':>20}")  # fmt: skip
    rng = np.random.default_rng(0)
    for n in args.batches:
        dv = jnp.asarray(rng.normal(size=(n, skel.nv)) * 0.5, dtype)
        q = jax.vmap(lambda v: retract(skel, skel.neutral_q(dtype), v))(dv)
        qd = jnp.asarray(rng.normal(size=(n, skel.nv)), dtype)
        qdd = jnp.asarray(rng.normal(size=(n, skel.nv)), dtype)
        nat = jax.jit(
            jax.vmap(
                lambda a, b, c: (
                    natural.inverse_dynamics(skel, a, b, c, iterations=args.iterations).tau
                )
            )
        )
        rnea = jax.jit(jax.vmap(lambda a, b, c: jaxbio.inverse_dynamics(skel, a, b, c).tau))
        c_nat, t_nat = _timed(nat, (q, qd, qdd), args.repeats)
        c_rnea, t_rnea = _timed(rnea, (q, qd, qdd), args.repeats)
        a, b = np.asarray(nat(q, qd, qdd)), np.asarray(rnea(q, qd, qdd))
        err = float(np.abs(a - b).max() / np.abs(b).max())
        print(f"{n:7d} {c_nat - t_nat:19.1f} {1e6 * t_nat / n:18.1f} {c_rnea - t_rnea:16.1f} "
              f"{1e6 * t_rnea / n:15.2f} {t_nat / t_rnea:7.0f} {err:20.1e}",
              flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
