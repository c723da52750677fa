"""Small-vector algebra on arrays whose *leading* axes are the small ones.

XLA on CPU runs long element-wise loops far faster than batched tiny matrix
products or reductions over short axes, so the force and CG code keeps vectors as
``(3, *batch)`` arrays and 3×3 matrices as ``(3, 3, *batch)``, and writes every
contraction over a length-3 axis as an explicit sum of slices.
"""

from __future__ import annotations

import jax.numpy as jnp


def dot(a, b):
    """a·b over the leading axis of ``(3, *batch)`` arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def norm(a):
    return jnp.sqrt(dot(a, a))


def skew(r):
    """``(3, 3, *batch)`` cross-product matrix [r]× with [r]× y = r × y."""
    z = jnp.zeros_like(r[0])
    return jnp.stack([jnp.stack([z, -r[2], r[1]]), jnp.stack([r[2], z, -r[0]]),
                      jnp.stack([-r[1], r[0], z])])


def matmul(X, Y):
    """Per-batch 3×3 products of ``(3, 3, *batch)`` matrices (explicit 3-term sum)."""
    return sum(X[:, c][:, None] * Y[c][None] for c in range(3))


def matvec(M, y):
    """``(3, 3, *batch)`` times ``(3, *batch)``."""
    return M[:, 0] * y[0] + M[:, 1] * y[1] + M[:, 2] * y[2]


def eye_like(a):
    """The identity as ``(3, 3, *batch)`` broadcastable against ``a`` (3, *batch)."""
    shape = (3, 3) + (1,) * (a.ndim - 1)
    return jnp.eye(3, dtype=a.dtype).reshape(shape)


def inv(M):
    """Inverse of ``(3, 3, *batch)`` matrices by the adjugate, adj(M)/det(M).

    Element-wise, so XLA runs it as one loop (a batched LU is ~20× slower on CPU).
    Callers guarantee non-singular M (SPD blocks)."""
    c0 = cross(M[:, 1], M[:, 2])   # columns of M: M[:, k] is column k as (3, *batch)
    c1 = cross(M[:, 2], M[:, 0])
    c2 = cross(M[:, 0], M[:, 1])
    det = dot(M[:, 0], c0)
    # Row k of M⁻¹ is (col_{k+1} × col_{k+2}) / det.
    return jnp.stack([c0, c1, c2]) / det
