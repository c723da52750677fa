"""Dense (u, v) for every capture pixel from the verified features (thesis §5.4).

The verified features give sparse, irregular (u, v) samples; the disparity map gives dense,
regular geometry.  We interpolate (u, v) over the capture-space Delaunay triangulation of the
features.  Plain barycentric interpolation in capture space distorts the parameterisation where
the surface is tilted or curved (Figs. 5.6-5.7), so (§5.4) each triangle is recursively split
1-to-4, inserting the new vertex of each edge c1 -> c2 at its GEODESIC midpoint v
(g~(c1, v) = g~(v, c2), Eq. 5.4; capture/geodesic.py) rather than at the capture-space
midpoint, with (u, v) there the mean of the endpoints'.  The recursion stops when a triangle
encloses at most one disparity sample (pixel centre); that sample's (u, v) is then the
barycentric interpolation of the (now small, treated as flat) triangle's vertices.

Vectorisation: each pixel tracks the triangle containing it.  A level splits every triangle
still holding two or more pixels, all at once; a pixel's child is found from its barycentric
coordinates in the child formed by the three midpoints (the midpoints lie on the straight
capture-space edges, so the four children tile the parent exactly).

``method="capture_space"`` is the plain barycentric interpolation of the Fig. 5.7 comparison.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay, QhullError

from capture.geodesic import DEFAULT_JUMP_FACTOR, geodesic_midpoint, grid_shape, prepare_surface

METHODS = ("geodesic", "capture_space")


def _barycentric(tri: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Barycentric coords (N, 3) of points q (N, 2) in triangles tri (N, 3, 2).

    Degenerate (zero-area) triangles give (1/3, 1/3, 1/3).
    """
    x0, y0 = tri[:, 0, 0], tri[:, 0, 1]
    ax, ay = tri[:, 1, 0] - x0, tri[:, 1, 1] - y0
    bx, by = tri[:, 2, 0] - x0, tri[:, 2, 1] - y0
    qx, qy = q[:, 0] - x0, q[:, 1] - y0
    det = ax * by - bx * ay
    ok = np.abs(det) > 1e-300
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    lam = np.empty((len(q), 3))
    lam[:, 1] = (qx * by - bx * qy) * inv
    lam[:, 2] = (ax * qy - qx * ay) * inv
    lam[:, 0] = 1.0 - lam[:, 1] - lam[:, 2]
    lam[~ok] = 1.0 / 3.0
    return lam


def rasterise(T: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel centres of ``mask`` covered by the triangles T (n, 3, 2), capture pixel coords.

    Every triangle's bounding box is enumerated (one ragged array) and tested by barycentric
    coordinates; a pixel on a shared edge goes to the first triangle.  Returns (px, py, tri)
    int arrays: pixel column, row and the index of its triangle.
    """
    H, W = mask.shape
    lo = np.clip(np.ceil(T.min(axis=1) - 1e-9), 0, [W - 1, H - 1]).astype(np.intp)
    hi = np.clip(np.floor(T.max(axis=1) + 1e-9), 0, [W - 1, H - 1]).astype(np.intp)
    bw = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    bh = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    counts = bw * bh
    tri = np.repeat(np.arange(len(T)), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    px = lo[tri, 0] + local % bw[tri]
    py = lo[tri, 1] + local // bw[tri]
    keep = mask[py, px]
    tri, px, py = tri[keep], px[keep], py[keep]
    lam = _barycentric(T[tri], np.stack([px, py], axis=1).astype(np.float64))
    keep = lam.min(axis=1) >= -1e-9
    tri, px, py = tri[keep], px[keep], py[keep]
    _, first = np.unique(py * W + px, return_index=True)
    return px[first], py[first], tri[first]


def _check(cap_xy, uv, points, mask, method):
    cap_xy = np.asarray(cap_xy, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    if cap_xy.ndim != 2 or cap_xy.shape[1] != 2:
        raise ValueError(f"cap_xy: expected (N, 2) capture pixel coords, got shape {cap_xy.shape}")
    if uv.shape != cap_xy.shape:
        raise ValueError(f"uv: expected shape {cap_xy.shape} (one (u, v) per cap_xy), "
                         f"got {uv.shape}")
    if not (np.isfinite(cap_xy).all() and np.isfinite(uv).all()):
        raise ValueError("cap_xy, uv: must be finite")
    shape = grid_shape(points)
    mask = np.asarray(mask)
    if mask.shape != shape or mask.dtype != bool:
        raise ValueError(f"mask: expected a bool array of shape {shape}, "
                         f"got {mask.dtype} {mask.shape}")
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    # One (u, v) per capture position: SIFT may report one position several times.
    _, first = np.unique(cap_xy, axis=0, return_index=True)
    first = np.sort(first)
    cap_xy, uv = cap_xy[first], uv[first]
    if len(cap_xy) < 3:
        raise ValueError(f"cap_xy: need at least 3 distinct features to triangulate, "
                         f"got {len(cap_xy)}")
    return cap_xy, uv, points, mask


class _Mesh:
    """A growing triangle mesh in capture space: vertices (xy, uv) and faces (n, 3) int."""

    def __init__(self, xy: np.ndarray, uv: np.ndarray, faces: np.ndarray):
        self.xy, self.uv, self.faces = xy, uv, faces

    def split(self, which: np.ndarray, surf, spp, jump_factor, linear_below_px) -> np.ndarray:
        """1-to-4 split of the faces selected by ``which`` at geodesic edge midpoints.

        Each distinct edge gets one midpoint vertex (so neighbours share it); its xy is the
        geodesic midpoint and its uv the mean of the endpoints' uv (§5.4).  Edges no longer
        than ``linear_below_px`` capture pixels use the capture-space midpoint: over a pixel
        or two the surface is flat to within a tiny fraction of a pixel.  The new faces
        replace ``self.faces``: child k of the s-th split face is face 4s + k, with
        0 = (A, m_ab, m_ca), 1 = (m_ab, B, m_bc), 2 = (m_ca, m_bc, C), 3 = (m_ab, m_bc, m_ca).
        Returns the centre children (S, 3) as vertex indices.
        """
        F = self.faces[which]
        S, nv = len(F), len(self.xy)
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        lo, hi = e.min(axis=1).astype(np.int64), e.max(axis=1).astype(np.int64)
        keys, inv = np.unique(lo * nv + hi, return_inverse=True)
        a, b = keys // nv, keys % nv
        mid = 0.5 * (self.xy[a] + self.xy[b])
        long = np.linalg.norm(self.xy[b] - self.xy[a], axis=1) > linear_below_px
        mid[long] = geodesic_midpoint(surf, self.xy[a[long]], self.xy[b[long]],
                                      samples_per_pixel=spp, jump_factor=jump_factor)
        self.xy = np.concatenate([self.xy, mid])
        self.uv = np.concatenate([self.uv, 0.5 * (self.uv[a] + self.uv[b])])
        m_ab, m_bc, m_ca = (nv + inv).reshape(3, S)
        A, B, C = F[:, 0], F[:, 1], F[:, 2]
        kids = np.stack([np.stack([A, m_ab, m_ca], 1), np.stack([m_ab, B, m_bc], 1),
                         np.stack([m_ca, m_bc, C], 1), np.stack([m_ab, m_bc, m_ca], 1)], axis=1)
        self.faces = kids.reshape(4 * S, 3)
        return kids[:, 3]


def parameterise(cap_xy, uv, points, mask, *, method: str = "geodesic", max_depth: int = 16,
                 samples_per_pixel: float = 1.0, linear_below_px: float = 8.0,
                 jump_factor: float = DEFAULT_JUMP_FACTOR) -> np.ndarray:
    """Interpolate feature (u, v) to every cloth pixel of the capture grid (thesis §5.4).

    cap_xy: (N, 2) capture-grid pixel coords of verified features.
    uv:     (N, 2) their (u, v), metres.
    points: (H, W, 3) world metres, NaN where unknown, or its SurfaceMap (shapes the geodesic midpoints).
    mask:   (H, W) bool cloth mask; only these pixels get (u, v).
    method: "geodesic" (recursive split at geodesic midpoints) or "capture_space" (plain
            barycentric interpolation in capture space).
    max_depth: recursion limit (levels of 1-to-4 splitting).
    samples_per_pixel: line samples per capture pixel for the geodesic midpoints.
    linear_below_px: edges at most this long (capture pixels) are split at their capture-space
            midpoint; 1.0 = only edges sampled in a single step, where the two coincide exactly.
            Default 8: over 8 px the geodesic midpoint moves by a small fraction of a pixel
            from the capture-space one, less than the noise the points map puts into it.  On the
            1024x768 corner-lift frames of benchmarks.matching_frames (points from the §4.2
            sub-pixel step) 2 / 4 / 8 / 12 px gave dense uv RMS 0.614 / 0.610 / 0.594 /
            0.581 mm (frame 0) and 0.822 / 0.818 / 0.803 / 0.790 mm (frame 5), and 8 px took
            about half the CPU time of 2 px.
    Returns (H, W, 2) float64 metres, NaN outside the mask or outside the features' convex hull.
    """
    cap_xy, uv, points, mask = _check(cap_xy, uv, points, mask, method)
    H, W = mask.shape
    out = np.full((H, W, 2), np.nan)
    try:
        tri = Delaunay(cap_xy)
    except QhullError as exc:
        raise ValueError(f"cap_xy: features cannot be triangulated (collinear?): {exc}") from None
    T = cap_xy[tri.simplices]          # (T, 3, 2)
    TU = uv[tri.simplices]             # (T, 3, 2)
    px, py, owner = rasterise(T, mask)
    q = np.stack([px, py], axis=1).astype(np.float64)
    res = np.empty((len(q), 2))
    if method == "geodesic":
        surf = prepare_surface(points)
        mesh = _Mesh(cap_xy, uv, tri.simplices)
        todo = np.arange(len(q))
        for level in range(max_depth + 1):
            count = np.bincount(owner, minlength=len(mesh.faces))
            leaf = (count[owner] <= 1) | (level == max_depth)
            done, f_done = todo[leaf], mesh.faces[owner[leaf]]
            lam = _barycentric(mesh.xy[f_done], q[done])
            res[done] = np.einsum("nk,nkd->nd", lam, mesh.uv[f_done])
            todo, owner = todo[~leaf], owner[~leaf]
            if len(todo) == 0:
                break
            splits = count >= 2
            rank = (np.cumsum(splits) - 1)[owner]
            centre = mesh.split(splits, surf, samples_per_pixel, jump_factor, linear_below_px)
            # Child of each pixel: in the centre child, a negative coordinate opposite m_bc,
            # m_ca or m_ab puts the pixel in the corner child at A, B or C respectively.
            lam = _barycentric(mesh.xy[centre[rank]], q[todo])
            corner = np.array([2, 0, 1])[np.argmin(lam, axis=1)]
            child = np.where(lam.min(axis=1) >= 0, 3, corner)
            owner = 4 * rank + child
    else:
        lam = _barycentric(T[owner], q)
        res = np.einsum("nk,nkd->nd", lam, TU[owner])
    out[py, px] = res
    return out
