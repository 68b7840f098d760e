"""XLA compiler options shared by the tests, benchmarks and compile-heavy entry points."""

import functools

import jax

# Fast-compile option sets, tried in order (an XLA build may lack an option): XLA's CPU back end
# at LLVM optimisation level 0 with the classic (non-MLIR) fusion emitters compiles large
# programs several times faster than the defaults (about three times for the whole-trial
# inverse dynamics program), with the same numbers to rounding.
FAST_COMPILE_CANDIDATES = (
    {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False},
    {"xla_backend_optimization_level": 0},
)


def full_precision():
    """Context in which traced products (``dot``, ``einsum``, ``@``) ask for full precision.

    On GPUs XLA's default for float32 products is TF32 (a 10-bit mantissa), ~1e-3 relative:
    enough to move segment CoMs by a millimetre or an IK solution off its normal equations.
    The core engine never forms such products; the IK solver and the identification do and
    are traced inside this context. No effect on CPUs or in float64.
    """
    return jax.default_matmul_precision("highest")


@functools.cache
def fast_compile_options() -> dict:
    """XLA CPU options that make compilation several times cheaper.

    LLVM at optimisation level 0 with the classic fusion emitters: this lowers code-generation
    effort only, not IEEE results. Each candidate is probed with a tiny program and the first
    one the installed XLA build accepts is returned ({} when it knows none of them).
    """
    for opts in FAST_COMPILE_CANDIDATES:
        try:
            jax.jit(lambda x: x + 1, compiler_options=opts).lower(1.0).compile()
            return dict(opts)
        except Exception:  # an XLA build without the option
            continue
    return {}


def compile_first_accepted(lowered, option_sets=FAST_COMPILE_CANDIDATES):
    """Compile ``lowered`` (a ``jax.stages.Lowered``) with the first option set XLA accepts.

    Unlike :func:`fast_compile_options` this needs no probe program: each set is tried on the
    program itself, a set with an option this XLA build does not know is skipped, any other
    compilation error is raised, and XLA's default options come last.
    """
    for opts in option_sets:
        try:
            return lowered.compile(opts)
        except Exception as err:  # noqa: BLE001 - XLA raises its own runtime error type
            if "compile option" not in str(err):
                raise
    return lowered.compile()


# XLA CPU's classic (non-MLIR) fusion emitters, at full LLVM optimisation: the IK solver's
# program compiles in 3.9-4.4 s instead of 5.4-6.0 s (the Hamner model) and runs as fast.
CLASSIC_EMITTERS = {"xla_cpu_use_fusion_emitters": False}


@functools.cache
def classic_emitter_options() -> dict:
    """The classic-emitter options where they apply, else ``{}``.

    :data:`CLASSIC_EMITTERS` where the default back end is the CPU and XLA knows the option;
    ``{}`` otherwise (GPU programs keep XLA's defaults).
    """
    if jax.default_backend() != "cpu":
        return {}
    try:
        jax.jit(lambda x: x + 1, compiler_options=CLASSIC_EMITTERS).lower(1.0).compile()
        return dict(CLASSIC_EMITTERS)
    except Exception:  # an XLA build without the option
        return {}


def _inside_trace() -> bool:
    """Whether a JAX trace (``jit``, ``grad``, ``vmap``...) is in progress, where known."""
    try:
        from jax._src import core as _core

        return not _core.trace_state_clean()
    except Exception:  # noqa: BLE001 - internal API of another JAX version: try and see
        return False


def filter_jit_with_options(fn, options):
    """``equinox.filter_jit`` with XLA compiler options.

    Arrays are traced, everything else is static (hashed), and each static configuration
    compiles once with ``options()``.

    ``options`` is called at the first compilation (so that probing the back end waits until
    it is needed).
    """
    import equinox as eqx

    cache: dict = {}

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        dyn, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(static)
        # inside a trace (an outer jit, grad or vmap) the call is a nested jit, which takes no
        # compiler options: the outermost jit's apply
        nested = _inside_trace() or any(
            isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(dyn)
        )

        def get(nest):
            key = (treedef, tuple(leaves), nest)
            f = cache.get(key)
            if f is None:

                def inner(d):
                    a, kw = eqx.combine(d, static)
                    return fn(*a, **kw)

                inner.__name__ = getattr(fn, "__name__", "inner")
                f = jax.jit(inner, compiler_options=None if nest else (options() or None))
                cache[key] = f
            return f

        if nested:
            return get(True)(dyn)
        try:
            return get(False)(dyn)
        except ValueError as err:  # a trace this JAX version's check did not see
            if "top-level" not in str(err):
                raise
            return get(True)(dyn)

    return wrapped


def compiler_options() -> dict:
    """XLA compiler options that jaxbio's own programs use, for your ``jax.jit`` calls.

    On the CPU: XLA's classic fusion emitters at full LLVM optimisation. They compile the level
    engine and its gradients faster and run them faster (BENCHMARKS.md, human44 batched, float32,
    1e4 frames: inverse dynamics 46 -> 37 us/frame, its gradient 147 -> 121 us/frame, both
    compiled in 13.2 s instead of 16.7 s) and the IK solver's program compiles in 4 s instead of
    6. Not for the unrolled engine (``method="unrolled"``), which ran slower with them at 1e4
    frames and more. On other back ends, or an XLA build without the option, ``{}``. A ``jit``
    of yours decides the options of everything inside it, jaxbio's calls included::

        f = jax.jit(jax.vmap(id_fn), compiler_options=jaxbio.compiler_options())
        # or: jax.jit(...).lower(*args).compile(jaxbio.compiler_options())
    """
    return dict(classic_emitter_options())
