"""Vectorised z-buffer triangle rasteriser (numpy), with perspective-correct barycentrics.

Pixel (x, y) = (column, row) with the top-left pixel centre at (0, 0); a pixel belongs to a
triangle when its centre lies inside or on the triangle's projected edges.  Triangles are
processed in chunks: every (triangle, pixel-in-bounding-box) candidate is tested at once, the
nearest candidate per pixel wins within the chunk (lexsort on pixel, then depth), and chunks are
merged against the running depth buffer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_CHUNK = 3_000_000  # candidate (triangle, pixel) pairs per chunk: bounds memory to ~0.3 GB


@dataclass(frozen=True)
class Raster:
    """depth: (H, W) float64, camera depth (third homogeneous coordinate of P @ X), NaN = background.
    tri_id: (H, W) int64 triangle index, -1 = background.
    bary: (H, W, 3) float64 perspective-correct barycentric weights of the triangle's vertices
    (sum to 1), NaN = background."""

    depth: np.ndarray
    tri_id: np.ndarray
    bary: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        """(H, W) bool, pixels showing a triangle."""
        return self.tri_id >= 0


def project(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points X (N, 3) with P (3, 4): returns pixels (N, 2) and depths w (N,)."""
    h = X @ P[:, :3].T + P[:, 3]
    w = h[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[:, :2] / w[:, None], w


def rasterise(P: np.ndarray, size: tuple[int, int], vertices: np.ndarray, faces: np.ndarray,
              *, near: float = 1e-6) -> Raster:
    """Rasterise a triangle mesh seen by the pinhole projection P.

    P: (3, 4) projection whose third row gives depth (e.g. K [R | t]).  size: (width, height).
    vertices: (N, 3) world metres.  faces: (T, 3) int.  Triangles with a vertex at depth <= near
    are dropped (no clipping).
    """
    W, H = int(size[0]), int(size[1])
    faces = np.asarray(faces, dtype=np.int64)
    xy, w = project(np.asarray(P, float), np.asarray(vertices, float))
    zbuf = np.full(H * W, np.inf)
    tbuf = np.full(H * W, -1, dtype=np.int64)
    bbuf = np.full((H * W, 3), np.nan)

    fx, fy, fw = xy[faces, 0], xy[faces, 1], w[faces]          # (T, 3) each
    x0, y0, x1, y1, x2, y2 = fx[:, 0], fy[:, 0], fx[:, 1], fy[:, 1], fx[:, 2], fy[:, 2]
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)       # twice the signed area
    with np.errstate(invalid="ignore"):
        xmin = np.clip(np.ceil(fx.min(1)), 0, W)
        xmax = np.clip(np.floor(fx.max(1)), -1, W - 1)
        ymin = np.clip(np.ceil(fy.min(1)), 0, H)
        ymax = np.clip(np.floor(fy.max(1)), -1, H - 1)
    ok = (np.all(fw > near, axis=1) & np.isfinite(area) & (np.abs(area) > 1e-12)
          & (xmax >= xmin) & (ymax >= ymin))
    ids = np.flatnonzero(ok)
    bw = (xmax[ids] - xmin[ids] + 1).astype(np.int64)
    counts = bw * (ymax[ids] - ymin[ids] + 1).astype(np.int64)

    # chunk boundaries so that each chunk has at most ~_CHUNK candidates (a single huge
    # triangle is still one chunk)
    csum = np.cumsum(counts)
    bounds = [0]
    while bounds[-1] < len(ids):
        start_total = csum[bounds[-1] - 1] if bounds[-1] > 0 else 0
        nxt = int(np.searchsorted(csum, start_total + _CHUNK, side="right"))
        bounds.append(max(nxt, bounds[-1] + 1))
    for a, b in zip(bounds[:-1], bounds[1:]):
        _chunk(ids[a:b], bw[a:b], counts[a:b], xmin, ymin, fx, fy, fw, area, W, zbuf, tbuf, bbuf)

    depth = np.where(tbuf >= 0, zbuf, np.nan).reshape(H, W)
    return Raster(depth=depth, tri_id=tbuf.reshape(H, W), bary=bbuf.reshape(H, W, 3))


def _chunk(ids, bw, counts, xmin, ymin, fx, fy, fw, area, W, zbuf, tbuf, bbuf) -> None:
    total = int(counts.sum())
    if total == 0:
        return
    k = np.repeat(np.arange(len(ids)), counts)                 # candidate -> local triangle
    off = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    tri = ids[k]
    px = xmin[tri] + off % bw[k]
    py = ymin[tri] + off // bw[k]
    X, Y = fx[tri], fy[tri]
    # screen-space barycentrics from edge functions: l_i = area of the sub-triangle opposite
    # vertex i over the whole triangle's area
    inv_a = 1.0 / area[tri]
    l0 = ((X[:, 1] - px) * (Y[:, 2] - py) - (X[:, 2] - px) * (Y[:, 1] - py)) * inv_a
    l1 = ((X[:, 2] - px) * (Y[:, 0] - py) - (X[:, 0] - px) * (Y[:, 2] - py)) * inv_a
    l2 = 1.0 - l0 - l1
    eps = -1e-9
    inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
    if not inside.any():
        return
    tri, px, py = tri[inside], px[inside], py[inside]
    lam = np.stack([l0[inside], l1[inside], l2[inside]], axis=1)
    # perspective correction: 1/w is affine in screen space, so weights l_i / w_i renormalised
    # give the barycentrics of the 3D point, and 1 / sum(l_i / w_i) its depth
    lw = lam / fw[tri]
    inv_w = lw.sum(1)
    depth = 1.0 / inv_w
    bary = lw / inv_w[:, None]
    pix = (py * W + px).astype(np.int64)
    order = np.lexsort((depth, pix))
    ps = pix[order]
    first = np.ones(len(ps), bool)
    first[1:] = ps[1:] != ps[:-1]
    sel = order[first]
    p = pix[sel]
    better = depth[sel] < zbuf[p]
    sel, p = sel[better], p[better]
    zbuf[p] = depth[sel]
    tbuf[p] = tri[sel]
    bbuf[p] = bary[sel]


def interpolate(raster: Raster, faces: np.ndarray, attr: np.ndarray) -> np.ndarray:
    """Interpolate a per-vertex attribute (N, C) over the raster: (H, W, C), NaN on background."""
    faces = np.asarray(faces, dtype=np.int64)
    H, W = raster.tri_id.shape
    out = np.full((H, W, attr.shape[1]), np.nan)
    cov = raster.covered
    f = faces[raster.tri_id[cov]]                              # (n, 3)
    out[cov] = np.einsum("nk,nkc->nc", raster.bary[cov], attr[f])
    return out
