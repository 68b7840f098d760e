import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxbio  # noqa: E402
from jaxbio._xla import CLASSIC_EMITTERS, filter_jit_with_options  # noqa: E402


def test_compiler_options_are_accepted_by_jit():
    opts = jaxbio.compiler_options()
    assert opts in ({}, CLASSIC_EMITTERS)
    if jax.default_backend() == "cpu":
        assert opts == CLASSIC_EMITTERS  # this XLA build knows the option
    f = jax.jit(lambda x: jnp.sin(x) * 2.0, compiler_options=opts or None)
    np.testing.assert_allclose(f(jnp.arange(3.0)), 2 * np.sin(np.arange(3.0)), rtol=1e-15)


def test_filter_jit_with_options_static_arguments_nesting_and_gradients():
    calls = []

    def fn(x, power, *, scale=1.0):
        calls.append(power)  # traced once per static configuration
        return scale * x**power

    f = filter_jit_with_options(fn, options=jaxbio.compiler_options)
    x = jnp.asarray([1.0, 2.0, 3.0])
    np.testing.assert_allclose(f(x, 2), x**2)
    np.testing.assert_allclose(f(x, 2), x**2)
    np.testing.assert_allclose(f(x, 3, scale=2.0), 2 * x**3)
    assert calls == [2, 3]
    # inside a trace (grad, an outer jit with options) it is a plain nested jit
    g = jax.grad(lambda y: f(y, 3).sum())(x)
    np.testing.assert_allclose(g, 3 * x**2)
    outer = jax.jit(lambda y: f(y, 2) + 1.0, compiler_options=jaxbio.compiler_options() or None)
    np.testing.assert_allclose(outer(x), x**2 + 1.0)
    # inside a trace with only concrete arguments (a closed-over array)
    inner_const = jax.jit(lambda y: f(x, 2) + y)
    np.testing.assert_allclose(inner_const(jnp.ones(3)), x**2 + 1.0)
