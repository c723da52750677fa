"""The observation map: a captured point's fixed place on the fabric, seen on the simulated cloth.

A point with rest coordinates (u,v) lies in one rest triangle (i, j, k) with barycentric
weights (w_i, w_j, w_k) ≥ 0, Σ w = 1, computed once from the rest (u,v) layout. Its
simulated position in every frame is Σ w_a x_a: exact for any affine deformation of the
triangle, so the residual against a captured xyz is a plain difference of positions
(thesis §2.2: with (u,v), in-plane deformation is visible). Points on edges and corners get
the weights of one of the triangles sharing them; points off the cloth by more than
``tolerance`` metres in (u,v) are dropped, nearer ones are moved onto the border.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int
from matplotlib.tri import Triangulation


@dataclass(frozen=True)
class Barycentric:
    """``vertices`` (M, 3) the corners of each kept point's rest triangle, ``weights`` (M, 3)
    its barycentric weights, ``kept`` (P,) bool over the input points."""

    vertices: np.ndarray
    weights: np.ndarray
    kept: np.ndarray


def _weights(uv_tri: np.ndarray, p: np.ndarray) -> np.ndarray:
    a, b, c = uv_tri[:, 0], uv_tri[:, 1], uv_tri[:, 2]
    T = np.stack([b - a, c - a], axis=-1)                      # (M, 2, 2)
    lam = np.linalg.solve(T, (p - a)[..., None])[..., 0]       # (M, 2)
    return np.column_stack([1.0 - lam.sum(axis=1), lam])


def _closest_on_segment(p, a, b):
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-300), 0.0, 1.0)
    return a + t[..., None] * ab


def _closest_on_triangles(p: np.ndarray, uv_tri: np.ndarray) -> np.ndarray:
    """(P, T, 2) closest points of every triangle (T, 3, 2) to every point (P, 2)."""
    pp = p[:, None, :]
    w = _weights(np.broadcast_to(uv_tri, (len(p),) + uv_tri.shape).reshape(-1, 3, 2),
                 np.repeat(p, len(uv_tri), axis=0)).reshape(len(p), len(uv_tri), 3)
    inside = np.all(w >= 0, axis=-1)
    edges = [_closest_on_segment(pp, uv_tri[None, :, i], uv_tri[None, :, (i + 1) % 3]) for i in range(3)]
    d = np.stack([np.sum((pp - e) ** 2, axis=-1) for e in edges], axis=-1)
    best = np.take_along_axis(np.stack(edges, axis=2), np.argmin(d, axis=-1)[..., None, None], axis=2)[:, :, 0]
    return np.where(inside[..., None], pp, best)


def barycentric(uv: np.ndarray, faces: np.ndarray, points_uv: np.ndarray, *, tolerance: float = 2e-3,
                finder=None) -> Barycentric:
    """Locate ``points_uv`` (P, 2) m in the rest mesh (``uv`` (n, 2), ``faces`` (T, 3)).

    ``finder``: a reusable ``matplotlib.tri`` trifinder of the same mesh (built if None).
    """
    uv = np.asarray(uv, float)
    faces = np.asarray(faces)
    p = np.asarray(points_uv, float).reshape(-1, 2)
    if finder is None:
        finder = Triangulation(uv[:, 0], uv[:, 1], faces).get_trifinder()
    tri = np.asarray(finder(p[:, 0], p[:, 1]), dtype=np.int64)
    outside = np.flatnonzero(tri < 0)
    if outside.size:
        # Off the mesh: snap onto the nearest border point if within the tolerance.
        cand = _border_triangles(faces, len(uv))
        q = _closest_on_triangles(p[outside], uv[faces[cand]])
        d2 = np.sum((q - p[outside, None, :]) ** 2, axis=-1)
        j = np.argmin(d2, axis=1)
        near = d2[np.arange(len(outside)), j] <= tolerance ** 2
        tri[outside[near]] = cand[j[near]]
        p = p.copy()
        p[outside[near]] = q[np.arange(len(outside)), j][near]
    kept = tri >= 0
    tri_k = tri[kept]
    w = _weights(uv[faces[tri_k]], p[kept])
    w = np.clip(w, 0.0, 1.0)
    w /= w.sum(axis=1, keepdims=True)
    return Barycentric(vertices=faces[tri_k], weights=w, kept=kept)


def _border_triangles(faces: np.ndarray, n: int) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    border_edge = cnt[inv.ravel()] == 1
    return np.unique(np.tile(np.arange(len(faces)), 3)[border_edge])


def observe(x: Float[Array, "n_vert 3"], vertices: Int[Array, "m 3"],
            weights: Float[Array, "m 3"]) -> Float[Array, "m 3"]:
    """Simulated positions Σ w_a x_a of observed points, m."""
    return jnp.einsum("ma,mak->mk", weights, x[vertices])
