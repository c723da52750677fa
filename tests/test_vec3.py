"""vec3's broadcasting helpers give the plain operations' values and derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clothjax import vec3

rng = np.random.default_rng(3)
S = jnp.asarray(rng.uniform(0.5, 2.0, (2, 7)))          # per-element scalars (G, n)
V = jnp.asarray(rng.standard_normal((4, 3, 2, 7)))      # per-element vectors (m, 3, G, n)
C = jnp.asarray(rng.standard_normal((3, 1, 2, 7)))      # broadcast on the second axis


CASES = [
    ("mul scalar·vector", lambda s, v: vec3.mul(s, v), lambda s, v: s * v),
    ("mul vector·scalar", lambda s, v: vec3.mul(v, s), lambda s, v: v * s),
    ("mul outer", lambda s, v: vec3.mul(C * s, v[:3, None, 0]), lambda s, v: C * s * v[:3, None, 0]),
    ("div vector/scalar", lambda s, v: vec3.div(v, s), lambda s, v: v / s),
    ("spread", lambda s, v: vec3.spread(v[0] * s, 3), lambda s, v: jnp.broadcast_to((v[0] * s)[None], (3, 3, 2, 7))),
]


@pytest.mark.parametrize("name,f,g", CASES, ids=[c[0] for c in CASES])
def test_values_and_derivatives_match_the_plain_operation(name, f, g):
    np.testing.assert_array_equal(np.asarray(jax.jit(f)(S, V)), np.asarray(g(S, V)))
    loss = lambda h: (lambda s, v: jnp.sum(jnp.sin(h(s, v))))
    for argnums in ((0,), (1,), (0, 1)):
        got = jax.grad(loss(f), argnums=argnums)(S, V)
        want = jax.grad(loss(g), argnums=argnums)(S, V)
        for a, b in zip(got, want):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-15)
    tangents = (jnp.asarray(rng.standard_normal(S.shape)), jnp.asarray(rng.standard_normal(V.shape)))
    np.testing.assert_allclose(np.asarray(jax.jvp(f, (S, V), tangents)[1]),
                               np.asarray(jax.jvp(g, (S, V), tangents)[1]), rtol=1e-13, atol=1e-15)
    # One operand constant (a symbolic-zero tangent), and batched.
    np.testing.assert_allclose(np.asarray(jax.jvp(lambda v: f(S, v), (V,), (tangents[1],))[1]),
                               np.asarray(jax.jvp(lambda v: g(S, v), (V,), (tangents[1],))[1]), rtol=1e-13,
                               atol=1e-15)
    batched = jax.vmap(jax.grad(lambda s, v: loss(f)(s, v)), in_axes=(0, None))(jnp.stack([S, 2 * S]), V)
    np.testing.assert_allclose(np.asarray(batched[1]), np.asarray(jax.grad(loss(g))(2 * S, V)), rtol=1e-13)
