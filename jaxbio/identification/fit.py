"""``fit``: identify Skeleton and per-trial parameters by minimising a :class:`Loss`.

One entry function (optimistix style) with keyword options and a :class:`Solution` carrying a
status flag. Two families of solvers share it:

- :class:`LevenbergMarquardt` (default): a damped Gauss-Newton step on the residual vector.
  The Jacobian is formed by forward-mode autodiff in two blocks, the shared (body) parameters
  and each trial's own parameters, and the normal equations are solved through the Schur
  complement of the block-diagonal per-trial part (cost linear in the number of trials). Step
  control after Nielsen (1999): gain ratio, ``lambda *= max(1/10, 1 - (2 rho - 1)^3)`` (a
  faster decrease than Nielsen's 1/3, for the weakly determined directions of identification
  problems).
- any ``optax.GradientTransformation`` (e.g. ``optax.adam(1e-2)``), or :class:`AdamLBFGS`:
  Adam warm-up then ``optax.lbfgs`` with its zoom line search, reusing the line search's value
  and gradient through ``optax.value_and_grad_from_state``.

Every step (residuals, derivatives and update) is jitted over the whole batch (trials and
frames are vmapped): one program, or on the CPU two for the Levenberg-Marquardt step (its
Jacobians and its update; see :class:`LevenbergMarquardt`). The programs are shared by every
fit of the same structure (:func:`program`). The host loop checks convergence, detects non-finite
values (status ``"diverged"``: the last finite iterate is kept, NaN is never returned as an
estimate), writes checkpoints atomically and resumes from them.
"""

import collections
import functools
import os
import sys
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from .._xla import full_precision
from ..skeleton import Skeleton
from .losses import Loss, TrialBatch
from .params import ParamMap, TrialParams

RESULTS = ("converged", "max_steps", "diverged")

# XLA CPU options that compile large unrolled programs (kinematic trees under nested
# forward-mode derivatives) several times faster, at little cost in run time for them
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def _full_precision(fun):
    """``fun`` traced inside :func:`jaxbio._xla.full_precision` (no TF32 on GPUs)."""

    @functools.wraps(fun)
    def inner(*args, **kwargs):
        with full_precision():
            return fun(*args, **kwargs)

    return inner


def jit(fun, *, fast_compile: bool = False, static_argnums=()):
    """``jax.jit`` of ``fun``, optionally compiled with :data:`FAST_COMPILE`.

    Every product is traced at full precision (:func:`jaxbio._xla.full_precision`). Falls
    back to XLA's defaults where a compiler option is unknown to this XLA build.
    """
    fun = _full_precision(fun)
    if not fast_compile:
        return jax.jit(fun, static_argnums=static_argnums)
    fast = jax.jit(fun, static_argnums=static_argnums, compiler_options=FAST_COMPILE)
    plain = jax.jit(fun, static_argnums=static_argnums)
    state = {"ok": True}

    def call(*args):
        if state["ok"]:
            try:
                return fast(*args)
            except Exception as err:  # noqa: BLE001 - XLA's own error type
                if "option" not in str(err).lower():
                    raise
                state["ok"] = False
        return plain(*args)

    return call


# compiled programs of this many (function, argument structure) pairs are kept, least
# recently used first out: enough for the stages of `jaxbio identify` to reuse theirs, few
# enough that a session of many different fits (a test suite) does not keep every program
PROGRAM_SLOTS = 12
_PROGRAMS: collections.OrderedDict = collections.OrderedDict()
_PROGRAMS_LOCK = threading.Lock()


class _Program:
    """A module-level function run as a jitted program shared by every call of one structure.

    The program is keyed by the function and the structure of its arguments (pytree
    structure with static fields, leaf shapes and dtypes), so a reweighted refit, the ML
    force's re-estimates and the uncertainty at the optimum run the program that the first
    fit of that structure compiled.
    """

    def __init__(self, fun, fast_compile: bool):
        self.fun, self.fast_compile = fun, fast_compile

    def __call__(self, *args):
        leaves, treedef = jax.tree_util.tree_flatten(args)
        key = (
            self.fun,
            self.fast_compile,
            treedef,
            tuple((np.shape(x), x.dtype if hasattr(x, "dtype") else type(x)) for x in leaves),
        )
        with _PROGRAMS_LOCK:  # fits may run from several threads; the call runs unlocked
            prog = _PROGRAMS.get(key)
            if prog is None:
                prog = _PROGRAMS[key] = jit(self.fun, fast_compile=self.fast_compile)
                while len(_PROGRAMS) > PROGRAM_SLOTS:
                    _PROGRAMS.popitem(last=False)
            else:
                _PROGRAMS.move_to_end(key)
        return prog(*args)

    def structures(self) -> int:
        """How many argument structures of this function have a program kept."""
        with _PROGRAMS_LOCK:
            return sum(k[0] is self.fun and k[1] == self.fast_compile for k in _PROGRAMS)


@functools.cache
def program(fun, fast_compile: bool = False) -> _Program:
    """The shared jitted program of a module-level function ``fun`` (see :class:`_Program`).

    Only for functions defined once (not lambdas or closures, which would never match).
    """
    return _Program(fun, fast_compile)


def clear_programs() -> None:
    """Drop every kept program (their compiled code is freed with them)."""
    with _PROGRAMS_LOCK:
        _PROGRAMS.clear()


@dataclass(frozen=True)
class LevenbergMarquardt:
    """Levenberg-Marquardt settings.

    Attributes:
        lam0: initial damping relative to diag(J^T J).
        lam_max: damping above which the solver stops (no step reduces the loss).
        split: run a step as two programs, the Jacobians and the update (True), or as one
            (False); None: split on the CPU, one program elsewhere. Split, the Jacobian
            program is the one the uncertainty and the smoothing evidence run (compiled
            once) and a rejected step reuses its Jacobians; on a CPU, where compilation
            dominates, that is faster end to end. One program runs a step 8-15 % faster on
            a GPU (BENCHMARKS.md).
    """

    lam0: float = 1e-4
    lam_max: float = 1e12
    split: bool | None = None


@dataclass(frozen=True)
class AdamLBFGS:
    """Adam for ``adam_steps`` steps, then L-BFGS with zoom line search.

    Attributes:
        adam_steps: number of Adam steps.
        learning_rate: Adam learning rate (in the units of ``theta``).
        memory: L-BFGS memory size.
    """

    adam_steps: int = 100
    learning_rate: float = 1e-2
    memory: int = 20


class Solution(eqx.Module):
    """Result of :func:`fit`.

    Attributes:
        theta: parameters at the returned iterate (the last finite one).
        skeleton: the identified skeleton.
        trial_params: per-trial parameters (initial CoM state, ML force coefficients).
        loss_history: objective after each step (step 0 = start), numpy (nstep + 1,).
        status: one of ``"converged"``, ``"max_steps"``, ``"diverged"``.
        steps: number of steps taken.
        message: human-readable reason for stopping.
        uncertainty: :class:`jaxbio.identification.uncertainty.Uncertainty` or None.
        wall_time: seconds spent in the optimisation loop.
    """

    theta: dict
    skeleton: Skeleton
    trial_params: TrialParams
    loss_history: np.ndarray
    status: str = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    message: str = eqx.field(static=True)
    uncertainty: object = None
    wall_time: float = eqx.field(static=True, default=0.0)

    @property
    def ok(self) -> bool:
        """Whether the solver converged."""
        return self.status == "converged"


# ---- flat views ---------------------------------------------------------------------------
class _Unravel:
    """``ravel_pytree``'s unravel for one pytree structure, hashable by that structure.

    ``ravel_pytree``'s unravel is a new closure per call, and as a static field of
    :class:`Flat` it made every :class:`Problem` a new static key: each ``fit`` traced and
    compiled its programs again, even for a problem of the same structure (the reweighted
    refit, the ML force's re-estimates). This wraps that closure; two of these compare equal
    when the tree structure, leaf shapes and dtypes do, so the compiled programs are reused.
    """

    __slots__ = ("_key", "_unravel", "size")

    def __init__(self, tree):
        flat, self._unravel = ravel_pytree(tree)
        self.size = int(flat.size)
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        self._key = (
            treedef,
            tuple(tuple(np.shape(x)) for x in leaves),
            tuple(np.dtype(jnp.result_type(x)) for x in leaves),
        )

    def __eq__(self, other):
        return isinstance(other, _Unravel) and self._key == other._key

    def __hash__(self):
        return hash(self._key)

    def __call__(self, v):
        if v.shape != (self.size,):
            raise ValueError(f"expected a flat vector of {self.size} values, got {v.shape}")
        return self._unravel(v)


class Flat(eqx.Module):
    """Flattening of ``theta`` into (shared vector g, per-trial matrix t) and back."""

    unravel_g: _Unravel = eqx.field(static=True)
    unravel_t: _Unravel | None = eqx.field(static=True)
    n_g: int = eqx.field(static=True)
    n_t: int = eqx.field(static=True)
    ntrial: int = eqx.field(static=True)

    def split(self, theta):
        """(g (n_g,), t (B, n_t))."""
        g = ravel_pytree(theta["body"])[0]
        if self.n_t:
            t = jax.vmap(lambda x: ravel_pytree(x)[0])(theta["trial"])
        else:
            t = jnp.zeros((self.ntrial, 0), g.dtype)
        return g, t

    def join(self, g, t):
        """Theta from (g, t)."""
        body = self.unravel_g(g)
        trial = jax.vmap(self.unravel_t)(t) if self.n_t else {}
        return {"body": body, "trial": trial}


def make_flat(theta, ntrial: int) -> Flat:
    """The :class:`Flat` view of ``theta``'s structure."""
    ug = _Unravel(theta["body"])
    if theta["trial"]:
        ut = _Unravel(jax.tree_util.tree_map(lambda x: x[0], theta["trial"]))
        n_t = ut.size
    else:
        ut, n_t = None, 0
    return Flat(ug, ut, ug.size, n_t, int(ntrial))


def _batch_slice(batch, k):
    return jax.tree_util.tree_map(lambda x: x[k], batch)


class Problem(eqx.Module):
    """A loss bound to its parameter map, base skeleton and data, in flat coordinates."""

    param_map: ParamMap
    loss: Loss
    skel: Skeleton
    batch: TrialBatch
    flat: Flat

    def trial_fn(self, g, tk, bk):
        """Residual vector of one trial from (g, t_k)."""
        body = self.flat.unravel_g(g)
        tt = self.flat.unravel_t(tk) if self.flat.n_t else {}
        d = self.loss.trial_residuals(self.param_map, self.skel, body, tt, bk)
        return (
            jnp.concatenate([v.reshape(-1) for v in d.values()]) if d else jnp.zeros((0,), g.dtype)
        )

    def global_fn(self, g):
        """Residual vector of the global terms from g."""
        theta = {"body": self.flat.unravel_g(g), "trial": {}}
        d = self.loss.global_residuals(self.param_map, self.skel, theta)
        return (
            jnp.concatenate([v.reshape(-1) for v in d.values()]) if d else jnp.zeros((0,), g.dtype)
        )

    def residuals(self, g, t):
        """(B, m_t) trial residuals and (m_g,) global residuals."""
        rt = jax.vmap(self.trial_fn, in_axes=(None, 0, 0))(g, t, self.batch)
        return rt, self.global_fn(g)

    def objective(self, g, t):
        """0.5 |r|^2."""
        rt, rg = self.residuals(g, t)
        return 0.5 * (jnp.sum(rt * rt) + jnp.sum(rg * rg))

    def jacobians(self, g, t):
        """Residuals and Jacobian blocks.

        Returns rt (B, m_t), rg (m_g,), Jtg (B, m_t, n_g), Jtt (B, m_t, n_t), Jg (m_g, n_g).
        """

        def per_trial(tk, bk):
            r = self.trial_fn(g, tk, bk)
            # two passes: in the per-trial pass the shared parameters carry symbolic-zero
            # tangents, so everything that depends on them only (body kinematics, inertial
            # sums) is not differentiated again; the residuals are affine in the per-trial
            # parameters, so that pass is cheap
            Jg_ = jax.jacfwd(self.trial_fn, argnums=0)(g, tk, bk)
            Jt_ = jax.jacfwd(self.trial_fn, argnums=1)(g, tk, bk)
            return r, Jg_, Jt_

        rt, Jtg, Jtt = jax.vmap(per_trial)(t, self.batch)
        rg = self.global_fn(g)
        Jg = jax.jacfwd(self.global_fn)(g)
        return rt, rg, Jtg, Jtt, Jg


def normal_equations(rt, rg, Jtg, Jtt, Jg):
    """Gradient and block Hessian approximation J^T J: (gg, gt, Hgg, Hgt, Htt)."""
    grad_g = jnp.einsum("bmi,bm->i", Jtg, rt) + Jg.T @ rg
    grad_t = jnp.einsum("bmi,bm->bi", Jtt, rt)
    Hgg = jnp.einsum("bmi,bmj->ij", Jtg, Jtg) + Jg.T @ Jg
    Hgt = jnp.einsum("bmi,bmj->bij", Jtg, Jtt)
    Htt = jnp.einsum("bmi,bmj->bij", Jtt, Jtt)
    return grad_g, grad_t, Hgg, Hgt, Htt


def _damped(H, lam):
    d = jnp.diagonal(H, axis1=-2, axis2=-1)
    if d.shape[-1] == 0:
        return H, d
    floor = 1e-9 * jnp.max(d, axis=-1, keepdims=True) + jnp.finfo(H.dtype).tiny
    d = jnp.maximum(d, floor)
    eye = jnp.eye(H.shape[-1], dtype=H.dtype)
    return H + lam * d[..., :, None] * eye, d


def schur_solve(grad_g, grad_t, Hgg, Hgt, Htt, lam):
    """Solve the damped normal equations (H + lam D) delta = -grad.

    The per-trial blocks are eliminated first (Schur complement). Returns (dg, dt, D_g, D_t).
    """
    A, Dt = _damped(Htt, lam)
    S, Dg = _damped(Hgg, lam)
    n_t = Htt.shape[-1]
    if n_t:
        # one factorisation for both right-hand sides. Two independent batched solves would
        # also let XLA CPU run their LAPACK kernels concurrently, and each of those splits its
        # batch over the same intra-op thread pool: on two cores both workers then wait for
        # tasks that no worker is left to run (a hang, seen at 0.02 s knots)
        n_g = Hgt.shape[1]
        sol = jnp.linalg.solve(A, jnp.concatenate([jnp.swapaxes(Hgt, 1, 2), grad_t[..., None]], -1))
        AiHtg, Aig = sol[..., :n_g], sol[..., n_g]  # (B, n_t, n_g), (B, n_t)
        S = S - jnp.einsum("bij,bjk->ik", Hgt, AiHtg)
        rhs = -grad_g + jnp.einsum("bij,bj->i", Hgt, Aig)
    else:
        rhs = -grad_g
    dg = jnp.linalg.solve(S, rhs) if S.shape[0] else rhs
    if n_t:
        dt = -Aig - jnp.einsum("bij,j->bi", AiHtg, dg)
    else:
        dt = jnp.zeros_like(grad_t)
    return dg, dt, Dg, Dt


def _objective(problem: Problem, g, t):
    return problem.objective(g, t)


def _jacobians(problem: Problem, g, t):
    return problem.jacobians(g, t)


def jacobians(problem: Problem, g, t, *, fast_compile: bool = False):
    """``problem.jacobians(g, t)`` by the program the Levenberg-Marquardt steps also run."""
    return program(_jacobians, fast_compile)(problem, g, t)


def _lm_update(problem: Problem, g, t, lam, nu, rt, rg, Jtg, Jtt, Jg):
    """One damped Gauss-Newton step from the residuals and Jacobian blocks at (g, t)."""
    L = 0.5 * (jnp.sum(rt * rt) + jnp.sum(rg * rg))
    gg, gt, Hgg, Hgt, Htt = normal_equations(rt, rg, Jtg, Jtt, Jg)
    dg, dt, Dg, Dt = schur_solve(gg, gt, Hgg, Hgt, Htt, lam)
    # predicted decrease of the quadratic model: 0.5 d^T (lam D d - grad)
    pred = 0.5 * (jnp.sum(dg * (lam * Dg * dg - gg)) + jnp.sum(dt * (lam * Dt * dt - gt)))
    g2, t2 = g + dg, t + dt
    L2 = problem.objective(g2, t2)
    rho = (L - L2) / jnp.where(pred > 0, pred, jnp.finfo(L.dtype).tiny)
    ok = jnp.isfinite(L2) & (L2 < L) & (rho > 1e-4)
    lam_acc = lam * jnp.maximum(0.1, 1.0 - (2.0 * rho - 1.0) ** 3)
    new_lam = jnp.where(ok, lam_acc, lam * nu)
    new_nu = jnp.where(ok, 2.0, 2.0 * nu)
    gn = jnp.sqrt(jnp.sum(gg * gg) + jnp.sum(gt * gt))
    finite = jnp.isfinite(L) & jnp.isfinite(gn)
    return (
        jnp.where(ok, g2, g),
        jnp.where(ok, t2, t),
        new_lam,
        new_nu,
        L,
        jnp.where(ok, L2, L),
        ok,
        finite,
        gn,
        pred,
    )


def _lm_step(problem: Problem, g, t, lam, nu):
    """A Levenberg-Marquardt step as one function: the Jacobians, then :func:`_lm_update`.

    With ``LevenbergMarquardt(split=True)`` (the CPU default) ``fit`` runs the two parts as
    two programs, so that the Jacobian program is shared with the uncertainty and the
    smoothing evidence, and a rejected step reuses its Jacobians.
    """
    return _lm_update(problem, g, t, lam, nu, *problem.jacobians(g, t))


# ---- checkpoints --------------------------------------------------------------------------
def _atomic_serialise(path, tree, history):
    """Write the solver state and the loss history to one ``.npz`` file atomically.

    The state is any pytree of arrays (parameters, damping or optimiser state, step); the file
    is written to a temporary name in the same folder and moved into place (``os.replace``).
    """
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    leaves = jax.tree_util.tree_leaves(tree)
    arrays = {f"leaf_{i:04d}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["history"] = np.asarray(history)
    arrays["nleaves"] = np.asarray(len(leaves))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".ckpt-", suffix=".npz")
    os.close(fd)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _load_checkpoint(path, like):
    """(state shaped like ``like``, history) from a :func:`_atomic_serialise` checkpoint."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    try:
        with np.load(os.fspath(path)) as z:
            n = int(z["nleaves"])
            got = [z[f"leaf_{i:04d}"] for i in range(n)]
            history = np.array(z["history"])
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"`checkpoint_path` {path!s} is not a readable checkpoint: {e}") from e
    if n != len(leaves) or any(
        np.shape(x) != np.shape(y) for x, y in zip(got, leaves, strict=False)
    ):
        raise ValueError(
            f"`checkpoint_path` {path!s} holds a checkpoint of another problem ({n} arrays; "
            f"this problem and optimiser have {len(leaves)}, or their shapes differ)"
        )
    vals = [jnp.asarray(x, dtype=jnp.asarray(y).dtype) for x, y in zip(got, leaves, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, vals), history


def _history_from(h, max_steps):
    out = np.full(max(max_steps, h.size - 1) + 1, np.nan)
    out[: h.size] = h
    return out


class _Progress:
    def __init__(self, enabled: bool, total: int):
        self.enabled = enabled and total > 0
        self.total = total
        self.t0 = time.time()

    def update(self, step, loss, extra=""):
        if not self.enabled:
            return
        n = 28
        k = int(n * step / self.total)
        rate = step / max(time.time() - self.t0, 1e-9)
        sys.stderr.write(
            f"\r[{'#' * k}{'.' * (n - k)}] {step}/{self.total} loss {loss:.6e} "
            f"{rate:.1f} step/s {extra}   "
        )
        sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


# ---- entry point --------------------------------------------------------------------------
def fit(
    param_map: ParamMap,
    loss: Loss,
    trials: TrialBatch,
    optimiser=None,
    *,
    skeleton: Skeleton,
    theta0: dict | None = None,
    max_steps: int = 100,
    tol: float = 1e-10,
    checkpoint_every: int = 0,
    checkpoint_path: str | os.PathLike | None = None,
    resume: bool = True,
    throw: bool = True,
    progress: bool = True,
    uncertainty: bool = True,
    fast_compile: bool = False,
) -> Solution:
    """Identify the parameters of ``param_map`` by minimising ``loss`` on ``trials``.

    Args:
        param_map: which parameters are free and how they map into the Skeleton.
        loss: the weighted loss terms.
        trials: the data, batched over trials and frames.
        optimiser: None or :class:`LevenbergMarquardt` (default), :class:`AdamLBFGS`, or any
            ``optax.GradientTransformation``.
        skeleton: the base skeleton (prior / starting point) of ``param_map``.
        theta0: starting parameters (default ``param_map.init(skeleton)``).
        max_steps: maximum number of steps.
        tol: convergence tolerance: relative decrease of the objective in an accepted step
            (least squares), or over 10 steps (first-order optimisers).
        checkpoint_every: write a checkpoint every this many steps (0: never).
        checkpoint_path: checkpoint file (``.npz``: state leaves and loss history).
        resume: continue from ``checkpoint_path`` when it exists.
        throw: raise ``RuntimeError`` when the solver diverges (non-finite values).
        progress: print a progress bar on stderr.
        uncertainty: compute the Gauss-Newton uncertainty at the optimum.
        fast_compile: compile the step with :data:`FAST_COMPILE` (worth it for marker terms,
            whose programs are large; slower run time for the cheap dynamic terms).

    Returns:
        A :class:`Solution`.

    Raises:
        RuntimeError: ``throw`` and status ``"diverged"``.
        ValueError: inconsistent sizes, or a checkpoint of another problem.
    """
    if not isinstance(trials, TrialBatch):
        raise TypeError(
            f"`trials` must be a TrialBatch (see make_batch), got {type(trials).__name__}"
        )
    if param_map.ntrial not in (0, trials.ntrial):
        raise ValueError(
            f"`param_map` was built for ntrial={param_map.ntrial} trials, the batch has "
            f"{trials.ntrial}"
        )
    if param_map.nbasis and param_map.nbasis != trials.nbasis:
        raise ValueError(
            f"`param_map` has nbasis={param_map.nbasis}, the batch basis has {trials.nbasis}"
        )
    if param_map.ncontact and param_map.ncontact != trials.ncontact:
        raise ValueError(
            f"`param_map` has ncontact={param_map.ncontact}, the batch has {trials.ncontact}"
        )
    if checkpoint_every and checkpoint_path is None:
        raise ValueError("`checkpoint_every` > 0 needs a `checkpoint_path`")
    theta = param_map.init(skeleton) if theta0 is None else theta0
    flat = make_flat(theta, trials.ntrial)
    problem = Problem(param_map, loss, skeleton, trials, flat)
    g, t = flat.split(theta)
    if optimiser is None:
        optimiser = LevenbergMarquardt()
    t_start = time.time()
    if isinstance(optimiser, LevenbergMarquardt):
        out = _run_lm(
            problem,
            g,
            t,
            optimiser,
            max_steps,
            tol,
            checkpoint_every,
            checkpoint_path,
            resume,
            progress,
            fast_compile,
        )
    elif isinstance(optimiser, AdamLBFGS | optax.GradientTransformation):
        out = _run_first_order(
            problem,
            g,
            t,
            optimiser,
            max_steps,
            tol,
            checkpoint_every,
            checkpoint_path,
            resume,
            progress,
            fast_compile,
        )
    else:
        raise TypeError(
            "`optimiser` must be None, LevenbergMarquardt, AdamLBFGS or an "
            f"optax.GradientTransformation, got {type(optimiser).__name__}"
        )
    g, t, history, status, steps, message = out
    wall = time.time() - t_start
    theta = flat.join(g, t)
    skel = param_map.to_skeleton(theta, skeleton)
    tp = param_map.trial_params(theta)
    unc = None
    if status == "diverged":
        if throw:
            raise RuntimeError(f"fit diverged: {message}")
        warnings.warn(f"fit diverged: {message}", RuntimeWarning, stacklevel=2)
    elif uncertainty:
        from .uncertainty import gauss_newton

        unc = gauss_newton(
            param_map, loss, trials, theta, skeleton=skeleton, fast_compile=fast_compile
        )
    return Solution(theta, skel, tp, history, status, steps, message, unc, wall)


def _run_lm(problem, g, t, opt, max_steps, tol, every, path, resume, progress, fast):
    split = opt.split if opt.split is not None else jax.default_backend() == "cpu"
    jac_fn = program(_jacobians, fast)
    update_fn = program(_lm_update, fast)
    step_fn = program(_lm_step, fast)
    obj = program(_objective, fast)
    dtype = g.dtype
    state = {
        "g": g,
        "t": t,
        "lam": jnp.asarray(opt.lam0, dtype),
        "nu": jnp.asarray(2.0, dtype),
        "step": jnp.asarray(0, jnp.int32),
    }
    if path is not None and resume and os.path.exists(path):
        state, h = _load_checkpoint(path, state)
        hist = _history_from(h, max_steps)
    else:
        hist = _history_from(np.asarray([float(obj(problem, g, t))]), max_steps)
    step = int(state["step"])
    g, t, lam, nu = state["g"], state["t"], state["lam"], state["nu"]
    bar = _Progress(progress, max_steps)
    status, message = "max_steps", f"reached max_steps={max_steps}"
    if not np.isfinite(hist[0]):
        status, message = "diverged", "the objective at the starting point is not finite"
    jac = None
    while status == "max_steps" and step < max_steps:
        if split:
            if jac is None:  # a rejected step leaves (g, t), and so their Jacobians, as they were
                jac = jac_fn(problem, g, t)
            out = update_fn(problem, g, t, lam, nu, *jac)
        else:
            out = step_fn(problem, g, t, lam, nu)
        g2, t2, lam_used, nu, L, L2, ok, finite, gn, pred = out
        if bool(ok):
            jac = None
        lam_prev, lam = lam, lam_used
        if not bool(finite):
            status = "diverged"
            message = (
                f"non-finite objective or gradient at step {step} (kept the last finite iterate)"
            )
            break
        g, t = g2, t2
        step += 1
        L2f = float(L2)
        hist[step] = L2f
        bar.update(step, L2f, f"lam {float(lam):.1e}")
        scale = max(L2f, np.finfo(hist.dtype).tiny)
        if bool(ok) and (float(L) - L2f) <= tol * scale:
            status, message = "converged", f"relative decrease below tol={tol:g} at step {step}"
        elif float(lam_prev) <= 1.0 and 0 <= float(pred) <= tol * scale:
            # the (lightly damped) Gauss-Newton model predicts no further decrease
            status, message = "converged", f"predicted decrease below tol={tol:g} at step {step}"
        elif float(lam) > opt.lam_max:
            status = "converged"
            message = (
                f"no step reduces the objective (damping {float(lam):.1e}); at a minimum to "
                "working precision"
            )
        elif float(gn) == 0.0:
            status, message = "converged", "zero gradient"
        if every and (step % every == 0 or status != "max_steps"):
            _atomic_serialise(
                path,
                {
                    "g": g,
                    "t": t,
                    "lam": lam,
                    "nu": nu,
                    "step": jnp.asarray(step, jnp.int32),
                },
                hist[: step + 1],
            )
    bar.close()
    return g, t, hist[: step + 1], status, step, message


def _run_first_order(problem, g, t, opt, max_steps, tol, every, path, resume, progress, fast):
    params = {"g": g, "t": t}

    def f(p):
        return problem.objective(p["g"], p["t"])

    phases = []
    if isinstance(opt, AdamLBFGS):
        phases.append(("adam", optax.adam(opt.learning_rate), min(opt.adam_steps, max_steps)))
        phases.append(("lbfgs", optax.lbfgs(memory_size=opt.memory), max_steps))
    else:
        phases.append(("optax", opt, max_steps))
    states = [o.init(params) for _, o, _ in phases]

    def make_step(o, linesearch):
        vg = optax.value_and_grad_from_state(f) if linesearch else jax.value_and_grad(f)

        def step(params, ostate):
            if linesearch:
                value, grad = vg(params, state=ostate)
                updates, ostate = o.update(grad, ostate, params, value=value, grad=grad, value_fn=f)
            else:
                value, grad = vg(params)
                updates, ostate = o.update(grad, ostate, params)
            new = optax.apply_updates(params, updates)
            gn = optax.tree_utils.tree_norm(grad)
            return new, ostate, value, gn

        return jit(step, fast_compile=fast)

    steps_fn = [make_step(o, name == "lbfgs") for name, o, _ in phases]
    obj = jit(f, fast_compile=fast)
    state = {
        "params": params,
        "ostates": tuple(states),
        "step": jnp.asarray(0, jnp.int32),
    }
    if path is not None and resume and os.path.exists(path):
        state, h = _load_checkpoint(path, state)
        hist = _history_from(h, max_steps)
    else:
        hist = _history_from(np.asarray([float(obj(params))]), max_steps)
    params, ostates = state["params"], list(state["ostates"])
    step = int(state["step"])
    bar = _Progress(progress, max_steps)
    status, message = "max_steps", f"reached max_steps={max_steps}"
    if not np.isfinite(hist[0]):
        status, message = "diverged", "the objective at the starting point is not finite"
    last_good = params
    while status == "max_steps" and step < max_steps:
        ph = 0 if (len(phases) > 1 and step < phases[0][2]) else len(phases) - 1
        new, ostates[ph], value, gn = steps_fn[ph](params, ostates[ph])
        if not (np.isfinite(float(value)) and np.isfinite(float(gn))):
            status = "diverged"
            message = (
                f"non-finite objective or gradient at step {step} (kept the last finite iterate)"
            )
            params = last_good
            break
        last_good = params
        params = new
        step += 1
        Lnew = float(obj(params))
        if not np.isfinite(Lnew):
            status = "diverged"
            message = f"non-finite objective after step {step} (kept the last finite iterate)"
            params = last_good
            break
        hist[step] = Lnew
        bar.update(step, Lnew, phases[ph][0])
        if step >= 10 and hist[step - 10] - Lnew <= tol * max(abs(Lnew), 1e-300):
            if not (len(phases) > 1 and step < phases[0][2]):
                status, message = "converged", f"relative decrease over 10 steps below tol={tol:g}"
        if float(gn) == 0.0:
            status, message = "converged", "zero gradient"
        if every and (step % every == 0 or status != "max_steps"):
            _atomic_serialise(
                path,
                {
                    "params": params,
                    "ostates": tuple(ostates),
                    "step": jnp.asarray(step, jnp.int32),
                },
                hist[: step + 1],
            )
    bar.close()
    return params["g"], params["t"], hist[: step + 1], status, step, message
