"""GPU checks that the main benchmark does not make: float32 accuracy on the device, MJX at
the largest batch, and how the unrolled engine's materialisation points (``_stage``) matter
on a GPU.

1. Accuracy: human44, 4,096 random states; tau from the level and unrolled engines in float32
   on the default device against float64 on the same device and against MuJoCo C (float64,
   CPU); max |difference| / max |tau| per engine.
2. Throughput of the unrolled engine (float32, tau and reactions) at the given batch sizes
   with ``JAXBIO_UNROLLED_STAGE`` = all (the default), wrench (only the inward pass staged)
   and none (XLA decides every fusion), each in a subprocess under its own time limit, next
   to ``mjx.inverse`` at the same batch.

    python benchmarks/gpu_checks.py --bench ../shared/bench --batches 100000 1000000
"""

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def accuracy(args):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import mujoco
    from inverse_dynamics import random_states

    import jaxbio

    path = os.path.join(args.bench, "human44.xml")
    m = mujoco.MjModel.from_xml_path(path)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    m.dof_armature[:] = 0
    m.dof_damping[:] = 0
    rng = np.random.default_rng(0)
    n = 4096
    q, qd, qdd = random_states(m, n, rng)
    d = mujoco.MjData(m)
    ref = np.zeros((n, m.nv))
    for i in range(n):
        d.qpos[:], d.qvel[:], d.qacc[:] = q[i], qd[i], qdd[i]
        mujoco.mj_inverse(m, d)
        ref[i] = d.qfrc_inverse
    skel64 = jaxbio.load_mjcf(path, warn=False)
    out = {"device": str(jax.devices()[0]), "states": n}
    for method in ("levels", "unrolled"):
        for dt in (jnp.float64, jnp.float32):
            sk = jax.tree_util.tree_map(
                lambda x: x.astype(dt) if hasattr(x, "dtype") and x.dtype.kind == "f" else x, skel64
            )
            f = jax.jit(
                jax.vmap(
                    lambda a, b, c, s=sk, mm=method: (
                        jaxbio.inverse_dynamics(s, a, b, c, method=mm).tau
                    )
                )
            )
            tau = np.asarray(
                f(jnp.asarray(q, dt), jnp.asarray(qd, dt), jnp.asarray(qdd, dt)), dtype=np.float64
            )
            key = f"{method}_{jnp.dtype(dt).name}"
            out[key + "_vs_mujoco_c"] = float(np.abs(tau - ref).max() / np.abs(ref).max())
            out[key + "_tau"] = tau
        out[f"{method}_float32_vs_float64_same_device"] = float(
            np.abs(out[f"{method}_float32_tau"] - out[f"{method}_float64_tau"]).max()
            / np.abs(out[f"{method}_float64_tau"]).max()
        )
    for k in [k for k in out if k.endswith("_tau")]:
        del out[k]
    print(json.dumps(out, indent=1), flush=True)
    return out


def throughput(args):
    import jax
    import jax.numpy as jnp
    import mujoco
    from inverse_dynamics import random_states, timeit

    import jaxbio

    path = os.path.join(args.bench, "human44.xml")
    m = mujoco.MjModel.from_xml_path(path)
    skel = jaxbio.load_mjcf(path, warn=False)
    skel = jax.tree_util.tree_map(
        lambda x: x.astype(jnp.float32) if hasattr(x, "dtype") and x.dtype.kind == "f" else x, skel
    )
    q, qd, qdd = (
        jnp.asarray(a, jnp.float32) for a in random_states(m, args.batch, np.random.default_rng(1))
    )
    if args.engine == "mjx":
        from mujoco import mjx

        mx = mjx.put_model(m)

        def one(a, b, c):
            dd = mjx.make_data(mx).replace(qpos=a, qvel=b, qacc=c)
            return mjx.inverse(mx, dd).qfrc_inverse

        f = jax.jit(jax.vmap(one))
    else:
        f = jax.jit(
            jax.vmap(lambda a, b, c: jaxbio.inverse_dynamics(skel, a, b, c, method="unrolled"))
        )
    t = time.perf_counter()
    jax.block_until_ready(f(q, qd, qdd))
    comp = time.perf_counter() - t
    call = timeit(lambda: jax.block_until_ready(f(q, qd, qdd)), args.repeats)
    row = {
        "engine": args.engine,
        "stage": "-" if args.engine == "mjx" else os.environ.get("JAXBIO_UNROLLED_STAGE", "all"),
        "batch": args.batch,
        "compile_s": comp,
        "call_ms": call * 1e3,
        "frames_per_s": args.batch / call,
    }
    print("ROW " + json.dumps(row), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bench", default=os.path.join(HERE, "..", "..", "shared", "bench"))
    ap.add_argument("--batches", nargs="+", type=int, default=[100000, 1000000])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--limit", type=float, default=150.0, help="seconds per subprocess")
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--worker", choices=("accuracy", "throughput"), help=argparse.SUPPRESS)
    ap.add_argument("--engine", default="unrolled", help=argparse.SUPPRESS)
    ap.add_argument("--batch", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker == "accuracy":
        return accuracy(args)
    if args.worker == "throughput":
        return throughput(args)
    if not args.skip_accuracy:
        subprocess.run(
            [sys.executable, __file__, "--worker", "accuracy", "--bench", args.bench],
            timeout=args.limit,
            check=False,
        )
    rows = []
    for batch in args.batches:
        for engine, stage in (
            ("mjx", "all"),
            ("unrolled", "all"),
            ("unrolled", "wrench"),
            ("unrolled", "none"),
        ):
            env = dict(os.environ, JAXBIO_UNROLLED_STAGE=stage)
            cmd = [
                sys.executable,
                __file__,
                "--worker",
                "throughput",
                "--bench",
                args.bench,
                "--engine",
                engine,
                "--batch",
                str(batch),
                "--repeats",
                str(args.repeats),
            ]
            try:
                p = subprocess.run(cmd, env=env, timeout=args.limit, capture_output=True, text=True)
                got = [json.loads(ln[4:]) for ln in p.stdout.splitlines() if ln.startswith("ROW ")]
                if not got:
                    print(f"{engine}/{stage}/{batch}: failed\n{p.stderr[-1500:]}", flush=True)
                rows += got
            except subprocess.TimeoutExpired:
                print(f"{engine}/{stage}/{batch}: over {args.limit} s (compilation)", flush=True)
                rows.append(
                    {
                        "engine": engine,
                        "stage": stage,
                        "batch": batch,
                        "compile_s": float("nan"),
                        "call_ms": float("nan"),
                        "frames_per_s": float("nan"),
                    }
                )
            if rows:
                r = rows[-1]
                print(
                    f"| {r['engine']} | {r['stage']} | {r['batch']} | {r['compile_s']:.1f} | "
                    f"{r['call_ms']:.3f} | {r['frames_per_s']:.3g} |",
                    flush=True,
                )
    print("\n| engine | staging | batch | compile [s] | call [ms] | frames/s |")
    print("|---|---|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['engine']} | {r['stage']} | {r['batch']} | {r['compile_s']:.1f} | "
            f"{r['call_ms']:.3f} | {r['frames_per_s']:.3g} |"
        )


if __name__ == "__main__":
    main()
