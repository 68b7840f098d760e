"""Benchmark: batched inverse dynamics, jaxbio vs MuJoCo C (mj_inverse) vs MJX (mjx.inverse).

Prints one markdown table row per (model, dtype, batch, engine): compile time, median time per
call, time per frame, frames per second, and the ratio of its time to MuJoCo C's and to MJX's
measured in the same run (below 1: faster). Engines: ``jaxbio`` (level-vectorised recursions,
``method="levels"``), ``jaxbio-unrolled`` (``method="unrolled"``), with ``--grad`` also
``jax.grad`` of sum(tau) with respect to q (``--grad-unrolled``: also through the unrolled
engine). Each dtype runs in its own subprocess (float64 needs jax_enable_x64; MJX in float32
must not have it).

    python benchmarks/inverse_dynamics.py                       # CPU defaults
    python benchmarks/inverse_dynamics.py --batches 1 1000 10000 100000 1000000   # GPU
"""

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.join(HERE, "..", "..", "shared", "bench")


def random_states(m, n, rng):
    import mujoco

    q = np.tile(m.qpos0, (n, 1))
    for j in range(m.njnt):
        adr, t = m.jnt_qposadr[j], m.jnt_type[j]
        if t == mujoco.mjtJoint.mjJNT_FREE:
            q[:, adr : adr + 3] = rng.normal(0, 0.5, (n, 3))
            v = rng.normal(size=(n, 4))
            q[:, adr + 3 : adr + 7] = v / np.linalg.norm(v, axis=1, keepdims=True)
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            v = rng.normal(size=(n, 4))
            q[:, adr : adr + 4] = v / np.linalg.norm(v, axis=1, keepdims=True)
        else:
            q[:, adr] = rng.uniform(-1.2, 1.2, n)
    return q, rng.normal(0, 2.0, (n, m.nv)), rng.normal(0, 10.0, (n, m.nv))


def timeit(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def worker(args):
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import mujoco

    import jaxbio

    dt = jnp.float64 if args.dtype == "float64" else jnp.float32
    rows = []
    rng = np.random.default_rng(0)
    for name in args.models:
        path = os.path.join(args.bench, f"{name}.xml")
        m = mujoco.MjModel.from_xml_path(path)
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        skel = jaxbio.load_mjcf(m, warn=False).astype(dt)
        f = jax.jit(
            jax.vmap(lambda q, qd, qdd: jaxbio.inverse_dynamics(skel, q, qd, qdd, method="levels"))
        )
        f_unrolled = jax.jit(
            jax.vmap(
                lambda q, qd, qdd: jaxbio.inverse_dynamics(skel, q, qd, qdd, method="unrolled")
            )
        )

        # generalised forces only: what mj_inverse and mjx.inverse return (XLA then drops the
        # joint reactions, which the full result also writes out)
        f_unrolled_tau = jax.jit(
            jax.vmap(
                lambda q, qd, qdd: jaxbio.inverse_dynamics(skel, q, qd, qdd, method="unrolled").tau
            )
        )

        def tau_sum(q, qd, qdd, method):
            return jaxbio.inverse_dynamics(skel, q, qd, qdd, method=method).tau.sum()

        grads = {
            mth: jax.jit(jax.vmap(jax.grad(lambda q, qd, qdd, mth=mth: tau_sum(q, qd, qdd, mth))))
            for mth in ("levels", "unrolled")
        }
        mjx_f = None
        if not args.skip_mjx:
            from mujoco import mjx

            mx = mjx.put_model(m)
            dx0 = mjx.make_data(mx)

            def one(q, qd, qdd):
                d = dx0.replace(qpos=q, qvel=qd, qacc=qdd)
                return mjx.inverse(mx, d).qfrc_inverse

            mjx_f = jax.jit(jax.vmap(one))
        for n in args.batches:
            q, qd, qdd = random_states(m, n, rng)
            xs = [jnp.asarray(x, dt) for x in (q, qd, qdd)]
            engines = [("jaxbio", f), ("jaxbio-unrolled", f_unrolled)]
            if args.fast_compile:
                engines.append(("jaxbio-O0", f))
                engines.append(("jaxbio-unrolled-O0", f_unrolled))
            if args.tau_only:
                engines.append(("jaxbio-unrolled-tau", f_unrolled_tau))
            if args.classic:
                engines.append(("jaxbio-classic", f))
                engines.append(("jaxbio-unrolled-classic", f_unrolled))
            if args.grad:
                engines.append(("jaxbio-grad", grads["levels"]))
                if args.fast_compile:
                    engines.append(("jaxbio-grad-O0", grads["levels"]))
                if args.classic:
                    engines.append(("jaxbio-grad-classic", grads["levels"]))
                if args.grad_unrolled:
                    engines.append(("jaxbio-unrolled-grad", grads["unrolled"]))
            if (
                mjx_f is not None
                and n <= args.mjx_max_batch
                and (not args.mjx_batches or n in args.mjx_batches)
            ):
                engines.append(("mjx", mjx_f))
            for eng, fn in engines:
                t0 = time.perf_counter()
                if eng.endswith("-O0"):
                    # XLA CPU at LLVM -O0 with the classic fusion emitters: compiles ~3x faster
                    opts = {
                        "xla_backend_optimization_level": 0,
                        "xla_cpu_use_fusion_emitters": False,
                    }
                    try:
                        comp = fn.lower(*xs).compile(opts)
                    except Exception:  # noqa: BLE001 - option unknown to this XLA build
                        continue
                elif eng.endswith("-classic"):
                    # jaxbio.compiler_options(): XLA CPU's classic fusion emitters at full
                    # LLVM optimisation ({} on GPUs: then the row repeats the default one)
                    opts = jaxbio.compiler_options()
                    if not opts:
                        continue
                    comp = fn.lower(*xs).compile(opts)
                else:
                    comp = fn.lower(*xs).compile()
                t_compile = time.perf_counter() - t0
                jax.block_until_ready(comp(*xs))
                t = timeit(lambda comp=comp: jax.block_until_ready(comp(*xs)), args.repeats)
                rows.append(
                    dict(
                        model=name,
                        dtype=args.dtype,
                        batch=n,
                        engine=eng,
                        compile_s=t_compile,
                        call_s=t,
                    )
                )
            if args.dtype == "float64" and not args.skip_c:
                d = mujoco.MjData(m)
                k = min(n, args.c_max_calls)

                def loop():
                    for i in range(k):
                        d.qpos[:], d.qvel[:], d.qacc[:] = q[i], qd[i], qdd[i]
                        mujoco.mj_inverse(m, d)

                t = timeit(loop, max(1, args.repeats // 2)) * n / k
                rows.append(
                    dict(
                        model=name,
                        dtype="float64",
                        batch=n,
                        engine="mujoco-c",
                        compile_s=0.0,
                        call_s=t,
                    )
                )
    print("ROWS " + json.dumps(rows), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["human44", "planar8"])
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 1000, 10000, 100000])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--bench", default=BENCH)
    ap.add_argument("--skip-mjx", action="store_true")
    ap.add_argument("--skip-c", action="store_true")
    ap.add_argument(
        "--fast-compile",
        action="store_true",
        help="also time jaxbio compiled with XLA CPU fast-compile options (CPU only)",
    )
    ap.add_argument(
        "--classic",
        action="store_true",
        help="also time jaxbio compiled with jaxbio.compiler_options() (XLA CPU's classic "
        "fusion emitters; CPU only)",
    )
    ap.add_argument(
        "--tau-only",
        action="store_true",
        help="also time the unrolled engine returning tau only (like mj_inverse / mjx.inverse; "
        "the default rows also write the joint reactions)",
    )
    ap.add_argument(
        "--grad",
        action="store_true",
        help="also time jax.grad of sum(tau) with respect to q (level engine)",
    )
    ap.add_argument(
        "--grad-unrolled",
        action="store_true",
        help="with --grad, also through the unrolled engine (its compilation takes very long)",
    )
    ap.add_argument("--mjx-max-batch", type=int, default=10**7)
    ap.add_argument(
        "--mjx-batches",
        nargs="*",
        type=int,
        default=[],
        help="run MJX only at these batch sizes (default: all)",
    )
    ap.add_argument("--c-max-calls", type=int, default=20000)
    ap.add_argument("--dtype", help=argparse.SUPPRESS)
    ap.add_argument("--json-out", help="also write the rows as JSON to this file")
    args = ap.parse_args()
    if args.dtype:
        return worker(args)
    rows = []
    for dt in args.dtypes:
        cmd = [
            sys.executable,
            __file__,
            "--dtype",
            dt,
            "--models",
            *args.models,
            "--batches",
            *map(str, args.batches),
            "--repeats",
            str(args.repeats),
            "--bench",
            args.bench,
            "--mjx-max-batch",
            str(args.mjx_max_batch),
            "--c-max-calls",
            str(args.c_max_calls),
            "--mjx-batches",
            *map(str, args.mjx_batches),
        ]
        cmd += ["--skip-mjx"] * args.skip_mjx + ["--skip-c"] * args.skip_c
        cmd += ["--fast-compile"] * args.fast_compile + ["--grad"] * args.grad
        cmd += ["--classic"] * args.classic + ["--tau-only"] * args.tau_only
        cmd += ["--grad-unrolled"] * args.grad_unrolled
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(out.stdout[-3000:], out.stderr[-3000:], file=sys.stderr)
            raise SystemExit(f"worker for {dt} failed")
        line = [ln for ln in out.stdout.splitlines() if ln.startswith("ROWS ")][-1]
        rows += json.loads(line[5:])
    import jax

    dev = jax.devices()[0]
    print(
        f"\ndevice: {dev.platform} {getattr(dev, 'device_kind', '')}; cpu cores: {os.cpu_count()}"
    )
    print(
        "| model | dtype | batch | engine | compile [s] | call [ms] | per frame [us] | frames/s "
        "| time / MuJoCo C | time / MJX |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")

    def peer(r, engine, same_dtype):
        for x in rows:
            if (
                x["engine"] == engine
                and x["model"] == r["model"]
                and x["batch"] == r["batch"]
                and (x["dtype"] == r["dtype"] or not same_dtype)
            ):
                return x["call_s"]
        return float("nan")

    for r in rows:
        # MuJoCo C runs in float64 only: every dtype is compared with it
        c_ratio = r["call_s"] / peer(r, "mujoco-c", same_dtype=False)
        mjx_ratio = r["call_s"] / peer(r, "mjx", same_dtype=True)
        print(
            f"| {r['model']} | {r['dtype']} | {r['batch']} | {r['engine']} | "
            f"{r['compile_s']:.1f} | {r['call_s'] * 1e3:.3f} | {r['call_s'] / r['batch'] * 1e6:.3f} "
            f"| {r['batch'] / r['call_s']:.3g} | {c_ratio:.3g} | {mjx_ratio:.3g} |"
        )
    if args.json_out:
        with open(args.json_out + ".tmp", "w") as fh:
            json.dump(rows, fh, indent=1)
        os.replace(args.json_out + ".tmp", args.json_out)


if __name__ == "__main__":
    main()
