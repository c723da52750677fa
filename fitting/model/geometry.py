"""Closest points on a triangle mesh, for the geometry-only loss (no (u,v) used).

The residual of a captured point p is p − q(p), q(p) the closest point of the simulated
surface: its norm is the point-to-surface distance of Jojic's and Bhat et al.'s fits, and it
is continuous in the mesh positions. The candidate triangles are chosen without gradient
(the ``k`` nearest centroids); the closest point on each is exact (inside: the projection;
outside: the nearest point of its three edges).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int


def _closest_on_segment(p, a, b):
    ab = b - a
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-30), 0.0, 1.0)
    return a + t[..., None] * ab


def closest_on_triangles(p: Float[Array, "*b 3"], tri: Float[Array, "*b 3 3"]) -> Float[Array, "*b 3"]:
    """Closest point of each triangle ``tri`` (corners on axis −2) to ``p``, m."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    e1, e2 = b - a, c - a
    n = jnp.cross(e1, e2)
    nn = jnp.maximum(jnp.sum(n * n, -1), 1e-30)
    d = p - a
    # barycentric coordinates of the projection of p onto the triangle's plane
    beta = jnp.sum(jnp.cross(d, e2) * n, -1) / nn
    gamma = jnp.sum(jnp.cross(e1, d) * n, -1) / nn
    inside = (beta >= 0) & (gamma >= 0) & (beta + gamma <= 1)
    proj = a + beta[..., None] * e1 + gamma[..., None] * e2
    edges = jnp.stack([_closest_on_segment(p, a, b), _closest_on_segment(p, b, c),
                       _closest_on_segment(p, c, a)], axis=-2)
    k = jnp.argmin(jnp.sum((p[..., None, :] - edges) ** 2, -1), axis=-1)
    on_edge = jnp.take_along_axis(edges, k[..., None, None], axis=-2)[..., 0, :]
    return jnp.where(inside[..., None], proj, on_edge)


def surface_offsets(points: Float[Array, "p 3"], x: Float[Array, "n 3"], faces: Int[Array, "t 3"],
                    *, k: int = 4) -> Float[Array, "p 3"]:
    """p − q(p) for every point against the mesh (x, faces), m."""
    tri = x[faces]                                                    # (t, 3, 3)
    cen = jax.lax.stop_gradient(tri.mean(axis=1))
    pts = jax.lax.stop_gradient(points)
    d2 = jnp.sum(pts * pts, -1)[:, None] - 2 * pts @ cen.T + jnp.sum(cen * cen, -1)[None, :]
    _, cand = jax.lax.top_k(-d2, k)                                   # (p, k)
    q = closest_on_triangles(points[:, None, :], tri[cand])           # (p, k, 3)
    best = jnp.argmin(jax.lax.stop_gradient(jnp.sum((points[:, None, :] - q) ** 2, -1)), axis=1)
    return points - jnp.take_along_axis(q, best[:, None, None], axis=1)[:, 0, :]
