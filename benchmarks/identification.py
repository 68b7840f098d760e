"""Identification step rate vs batch size (trials x frames) on the human44 model (nv = 43).

One "step" is what ``jaxbio.identification.fit`` runs per iteration, jitted over the whole
batch: for ``adam`` the objective (CoM trajectory + root residuals + smoothness + priors), its
gradient by reverse mode and an optax Adam update; for ``lm`` the residuals, the block Jacobian
by forward mode, the Schur-complement solve of the damped normal equations and the trial
objective, as ``fit`` runs them: ``lm_split`` as two programs, the Jacobians (shared with the
uncertainty and the smoothing evidence) and the update, ``fit``'s default on a CPU;
``lm_fused`` as one program, its default elsewhere. Free parameters: 18 masses (total
fixed), 54 CoM offsets, and per trial the initial CoM state and cubic-spline medial-lateral
forces of two contacts (knots every 40 ms).

    python benchmarks/identification.py                      # default sweep, both steps
    python benchmarks/identification.py --trials 64 --frames 1000 --dtype float32 --step adam

Prints one row per configuration: device, dtype, trials, frames, parameters, compile time and
steps/s (median of ``--repeat`` timed runs of ``--steps`` steps).
"""

import argparse
import time
from pathlib import Path

import jax
import numpy as np


def _data(skel, ntrial, nframe, rate, rng):
    """Smooth random motion (consistent q, qd, qdd) and loads; enough for timing."""
    t = np.arange(nframe) / rate
    nj = skel.nq - 7
    trials = []
    for _ in range(ntrial):
        A = 0.3 * rng.standard_normal((2, nj))
        f = rng.uniform(0.5, 2.0, (2, nj))
        arg = 2 * np.pi * f[None] * t[:, None, None]
        qj = (A * np.sin(arg)).sum(1)
        qdj = (A * 2 * np.pi * f * np.cos(arg)).sum(1)
        qddj = (-A * (2 * np.pi * f) ** 2 * np.sin(arg)).sum(1)
        p = np.stack([0.5 * t, 0.02 * np.sin(3 * t), 0.95 + 0.03 * np.sin(5 * t)], 1)
        q = np.concatenate([p, np.tile([1.0, 0, 0, 0], (nframe, 1)), qj], 1)
        qd = np.concatenate([np.gradient(p, t, axis=0), np.zeros((nframe, 3)), qdj], 1)
        qdd = np.concatenate([np.gradient(qd[:, :3], t, axis=0), np.zeros((nframe, 3)), qddj], 1)
        F = np.zeros((nframe, 2, 3))
        F[..., 2] = 370.0 + 20 * rng.standard_normal((nframe, 2))
        cop = np.zeros((nframe, 2, 3))
        cop[:, 0, 1], cop[:, 1, 1] = -0.1, 0.1
        trials.append(
            {
                "time": t,
                "q": q,
                "qd": qd,
                "qdd": qdd,
                "force": F,
                "cop": cop,
                "moment": np.zeros((nframe, 2, 3)),
                "contact": np.ones((nframe, 2)),
            }
        )
    return trials


def _bench(fn, args, steps, repeat):
    t0 = time.perf_counter()
    out = fn(*args)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    rates = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(steps):
            out = fn(*args)
        jax.block_until_ready(out)
        rates.append(steps / (time.perf_counter() - t0))
    return compile_s, float(np.median(rates))


def run(ntrial, nframe, dtype, step, steps, repeat, model):
    import jax.numpy as jnp
    import optax

    import jaxbio
    from jaxbio.identification import losses as L
    from jaxbio.identification import params as PM
    from jaxbio.identification.fit import (
        Problem,
        _jacobians,
        _lm_step,
        _lm_update,
        make_flat,
        program,
    )

    skel = jaxbio.load_mjcf(str(model), warn=False)
    skel = skel.astype(jnp.float32) if dtype == "float32" else skel
    rng = np.random.default_rng(0)
    trials = _data(skel, ntrial, nframe, 250.0, rng)
    batch = L.make_batch(
        trials, skel, contact_bodies=("r_foot", "l_foot"), knot_spacing=0.04, estimate_ml=True
    )
    pm = PM.param_map(skel, ntrial=ntrial, ncontact=2, nbasis=batch.nbasis)
    loss = L.default_loss(sigma_com=2e-3, sigma_force=20.0, sigma_moment=5.0)
    theta = pm.init(skel)
    flat = make_flat(theta, ntrial)
    prob = Problem(pm, loss, skel, batch, flat)
    g, t = flat.split(theta)
    nparam = flat.n_g + ntrial * flat.n_t
    rows = []
    if step in ("adam", "both"):
        opt = optax.adam(1e-3)
        params = {"g": g, "t": t}
        state = opt.init(params)

        @jax.jit
        def adam_step(prob, params, state):
            value, grad = jax.value_and_grad(lambda p: prob.objective(p["g"], p["t"]))(params)
            upd, state = opt.update(grad, state, params)
            return optax.apply_updates(params, upd), state, value

        c, r = _bench(adam_step, (prob, params, state), steps, repeat)
        rows.append(("adam", c, r))
    if step in ("lm", "both"):
        jac, update = program(_jacobians), program(_lm_update)

        def lm(prob, g, t, lam, nu):
            return update(prob, g, t, lam, nu, *jac(prob, g, t))

        lam = jnp.asarray(1e-4, g.dtype)
        nu = jnp.asarray(2.0, g.dtype)
        c, r = _bench(lm, (prob, g, t, lam, nu), max(1, steps // 10), repeat)
        rows.append(("lm_split", c, r))
        c, r = _bench(jax.jit(_lm_step), (prob, g, t, lam, nu), max(1, steps // 10), repeat)
        rows.append(("lm_fused", c, r))
    return nparam, rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, nargs="*", default=None)
    ap.add_argument("--frames", type=int, nargs="*", default=None)
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    ap.add_argument("--step", choices=("adam", "lm", "both"), default="both")
    ap.add_argument("--steps", type=int, default=20, help="steps per timed run (lm: /10)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--model",
        default=str(Path(__file__).resolve().parents[2] / "shared" / "bench" / "human44.xml"),
    )
    args = ap.parse_args(argv)
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    trials = args.trials or [1, 8, 64]
    frames = args.frames or [250, 1000]
    dev = jax.devices()[0]
    print(
        f"device: {dev.device_kind} ({dev.platform}), dtype {args.dtype}, model {Path(args.model).name}"
    )
    print(f"{'step':>8} {'trials':>6} {'frames':>6} {'params':>7} {'compile_s':>9} {'steps/s':>9}")
    for nt in trials:
        for nf in frames:
            nparam, rows = run(nt, nf, args.dtype, args.step, args.steps, args.repeat, args.model)
            for name, c, r in rows:
                print(f"{name:>8} {nt:>6} {nf:>6} {nparam:>7} {c:>9.2f} {r:>9.2f}", flush=True)


if __name__ == "__main__":
    main()
