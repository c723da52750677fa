"""keep() changes where XLA computes a value, never the value or its derivatives."""

import jax
import jax.numpy as jnp
import numpy as np

from clothjax.materialise import keep, runtime_one


def test_runtime_one_is_exactly_one_even_for_non_finite_input():
    for x0 in (0.3, -1e300, np.inf, -np.inf, np.nan):
        one = jax.jit(runtime_one)(jnp.array([x0, 2.0]))
        assert float(one) == 1.0


def test_keep_is_the_identity_with_identity_derivatives():
    x = jnp.asarray(np.random.default_rng(0).standard_normal((3, 5)))
    f = lambda y: jnp.sum(jnp.sin(keep(y * y, runtime_one(y))) * y)
    g = lambda y: jnp.sum(jnp.sin(y * y) * y)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda y: keep(y, runtime_one(y)))(x)), np.asarray(x))
    np.testing.assert_allclose(np.asarray(jax.jit(jax.grad(f))(x)), np.asarray(jax.jit(jax.grad(g))(x)),
                               rtol=1e-14)
    t = jnp.ones_like(x)
    np.testing.assert_allclose(float(jax.jvp(f, (x,), (t,))[1]), float(jax.jvp(g, (x,), (t,))[1]), rtol=1e-14)
