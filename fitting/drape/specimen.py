"""The Cusick drape test's geometry: a disc specimen on a smaller support disc, and its figures.

A specimen of radius R (0.15 m) lies centred on a support disc of radius R_d (0.09 m), which holds
the vertices whose rest (u,v) radius is at most R_d at z = 0, (x, y) = (u, v); the rest hangs.
Figures of a drape (BS 5058, ISO 9073-9):

* drape coefficient DC = (A − π R_d²) / (π R² − π R_d²), A the area of the drape's vertical
  projection (its shadow), measured here by rasterising the projected triangles;
* node count: the number of folds, the maxima of the hem's projected radius r(φ) around the
  disc that stand out of it by more than a prominence (a fraction of its range).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay

from clothjax.errors import InputError
from clothjax.mesh import Mesh, mesh_from_arrays

SPECIMEN_RADIUS = 0.15
DISC_RADIUS = 0.09


def disc_mesh(radius: float = SPECIMEN_RADIUS, rings: int = 10, name: str = "disc") -> Mesh:
    """A disc of ``radius`` m meshed on ``rings`` concentric rings of spacing h = radius/rings
    (ring k has max(6, round(2πk)) vertices), Delaunay-triangulated in (u,v), flat in z = 0.
    ``rings=10`` gives 346 vertices. Rings fall on every multiple of h, so a support radius that
    is one (0.09 = 6·0.015) is a ring."""
    if rings < 2:
        raise InputError(f"disc_mesh: rings must be at least 2, got {rings}")
    h = radius / rings
    pts = [np.zeros((1, 2))]
    for k in range(1, rings + 1):
        n = max(6, int(round(2 * np.pi * k)))
        a = 2 * np.pi * (np.arange(n) + 0.5 * (k % 2)) / n
        pts.append(k * h * np.stack([np.cos(a), np.sin(a)], axis=1))
    uv = np.concatenate(pts)
    return mesh_from_arrays(uv, Delaunay(uv).simplices.astype(np.int64), name=name)


def held_vertices(uv, disc_radius: float = DISC_RADIUS, tol: float = 1e-6) -> np.ndarray:
    """Indices of the vertices the support holds: rest radius ≤ ``disc_radius`` + ``tol`` (m)."""
    return np.flatnonzero(np.hypot(*np.asarray(uv).T) <= disc_radius + tol)


def boundary_loop(faces, n_vert: int) -> np.ndarray:
    """The vertices of a disc-topology mesh's one boundary loop, in order.

    Raises :class:`~clothjax.errors.InputError` when the boundary is not one closed loop
    (the mesh is not a disc: a hole, several pieces, or no boundary)."""
    faces = np.asarray(faces)
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    bnd = uniq[count == 1]
    if len(bnd) == 0:
        raise InputError("the mesh has no boundary: it is not a disc")
    nxt = {}
    for a, b in bnd:
        nxt.setdefault(a, []).append(b)
        nxt.setdefault(b, []).append(a)
    if any(len(v) != 2 for v in nxt.values()):
        raise InputError("the mesh's boundary is not a simple loop: it is not a disc")
    loop, prev = [bnd[0, 0]], -1
    while True:
        a = loop[-1]
        b = nxt[a][0] if nxt[a][0] != prev else nxt[a][1]
        if b == loop[0]:
            break
        loop.append(b)
        prev = a
    if len(loop) != len(bnd):
        raise InputError(f"the mesh's boundary has {len(bnd)} edges but its loop through vertex "
                         f"{bnd[0, 0]} only {len(loop)}: several loops, so it is not a disc")
    euler = n_vert - len(uniq) + len(faces)
    if euler != 1:
        raise InputError(f"the mesh's Euler characteristic is {euler}, a disc's is 1")
    return np.asarray(loop)


def fold_guess(uv, nodes: int, *, disc_radius: float = DISC_RADIUS, angle: float = 1.0,
               amplitude: float = 0.35, phase: float = 0.0) -> np.ndarray:
    """A start for a drape with ``nodes`` folds, ``(n_vert, 3)`` m: outside the disc each radial
    line of length s = r − R_d hangs straight at the angle β(φ) = angle + amplitude·cos(nodes(φ−phase))
    below the horizontal (radians); inside it is flat."""
    uv = np.asarray(uv, dtype=float)
    r = np.hypot(*uv.T)
    phi = np.arctan2(uv[:, 1], uv[:, 0])
    s = np.maximum(r - disc_radius, 0.0)
    beta = angle + amplitude * np.cos(nodes * (phi - phase))
    rad = np.minimum(r, disc_radius) + s * np.cos(beta)
    return np.stack([rad * np.cos(phi), rad * np.sin(phi), -s * np.sin(beta)], axis=1)


def projected_area(x, faces, *, pixel: float = 5e-4, extent: float = 0.16) -> float:
    """Area of the union of the triangles' vertical projections, m², on a grid of ``pixel`` m
    over [−extent, extent]² (pixel centres inside any projected triangle count)."""
    x, faces = np.asarray(x), np.asarray(faces)
    n = int(round(2 * extent / pixel))
    c = -extent + pixel * (np.arange(n) + 0.5)
    mask = np.zeros((n, n), bool)
    P = x[faces][:, :, :2]
    lo = np.clip(((P.min(axis=1) + extent) / pixel).astype(int), 0, n - 1)
    hi = np.clip(((P.max(axis=1) + extent) / pixel).astype(int) + 1, 0, n)
    for t in range(len(faces)):
        (x0, y0), (x1, y1), (x2, y2) = P[t]
        det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
        if abs(det) < 1e-18:
            continue
        gx, gy = np.meshgrid(c[lo[t, 0]:hi[t, 0]], c[lo[t, 1]:hi[t, 1]], indexing="ij")
        l0 = ((y1 - y2) * (gx - x2) + (x2 - x1) * (gy - y2)) / det
        l1 = ((y2 - y0) * (gx - x2) + (x0 - x2) * (gy - y2)) / det
        inside = (l0 >= 0) & (l1 >= 0) & (l0 + l1 <= 1)
        mask[lo[t, 0]:hi[t, 0], lo[t, 1]:hi[t, 1]] |= inside
    return float(mask.sum()) * pixel**2


def drape_coefficient_of_area(area: float, radius: float = SPECIMEN_RADIUS,
                              disc_radius: float = DISC_RADIUS) -> float:
    """DC = (A − π R_d²) / (π R² − π R_d²) for a shadow of ``area`` m²."""
    return (area - np.pi * disc_radius**2) / (np.pi * (radius**2 - disc_radius**2))


def drape_coefficient(x, faces, radius: float = SPECIMEN_RADIUS, disc_radius: float = DISC_RADIUS) -> float:
    """The drape coefficient of positions ``x (n_vert, 3)`` (m) of a mesh with ``faces``."""
    return drape_coefficient_of_area(projected_area(x, faces), radius, disc_radius)


def count_nodes(radius_of_angle, prominence: float = 0.15) -> int:
    """Folds in a periodic profile ``radius_of_angle (n,)`` sampled uniformly in angle: local
    maxima whose drop to the lower of the neighbouring minima on either side exceeds
    ``prominence`` × the profile's range (scipy.signal.find_peaks on the profile wrapped)."""
    from scipy.signal import find_peaks

    r = np.asarray(radius_of_angle, dtype=float)
    n = len(r)
    span = float(r.max() - r.min())
    if span <= 0:
        return 0
    peaks, _ = find_peaks(np.concatenate([r, r, r]), prominence=prominence * span)
    return int(np.sum((peaks >= n) & (peaks < 2 * n)))


def hem_profile(x, hem, n_bins: int = 360) -> np.ndarray:
    """The hem's horizontal radius as a function of angle, ``(n_bins,)`` m: the largest radius
    where each bin's ray crosses the hem polygon (the loop ``hem`` of vertex indices), linear
    between hem vertices."""
    from .silhouette import polygon_radius

    p = np.asarray(x)[np.asarray(hem)][:, :2]
    phi = 2 * np.pi * (np.arange(n_bins) + 0.5) / n_bins - np.pi
    return np.asarray(polygon_radius(np.arctan2(p[:, 1], p[:, 0]), np.hypot(*p.T), phi))
