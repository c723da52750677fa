"""Approximate geodesic distance on the captured surface (thesis §5.2, Eq. 5.4; used in §5.3, §5.4).

The disparity map gives a discretised map from capture space C to world space W; as in §5.1 we
make it continuous by (bi)linear interpolation of the points map.  The approximate geodesic
distance g~(c1, c2) of Eq. 5.4 is the 3D arc length of the straight capture-space line c1 -> c2
projected onto the surface: we sample that line, look the samples up in the points map and sum
the 3D chord lengths between consecutive samples.

Occlusion (§5.2): scanning the same line for discontinuities in depth.  A step between two
consecutive samples whose 3D length is far larger than the 3D footprint of the capture-space
step (``jump_factor`` times ``footprint`` per pixel) is a depth discontinuity; a line that
leaves the known surface (NaN in the points map) is treated the same way, since the surface
between the endpoints is not seen.  In both cases g~ is likely an underestimate and callers
apply only the stretch constraint.

Everything is vectorised over many pairs: the lines are sampled as one ragged array.

Shapes/units: points (H, W, 3) float metres, NaN where unknown; pixel coords (x, y) = (column,
row) with the origin at the top-left pixel centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_JUMP_FACTOR = 6.0
_CHUNK_SAMPLES = 1 << 17


@dataclass(frozen=True)
class SurfaceMap:
    """A points map prepared for repeated line integration (build with ``prepare_surface``).

    shape:     (H, W) of the capture grid.
    filled:    (H*W, 3) float64 world metres, NaN replaced by 0.
    valid:     (H*W,) bool, True where the points map is known.
    footprint: typical 3D size of one pixel, metres (``pixel_footprint``).
    """

    shape: tuple[int, int]
    filled: np.ndarray
    valid: np.ndarray
    footprint: float


def _check_map(points) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points: expected a (H, W, 3) points map, got shape {points.shape}")
    return points


def grid_shape(points) -> tuple[int, int]:
    """(H, W) of a (H, W, 3) points map (validated) or of a SurfaceMap."""
    if isinstance(points, SurfaceMap):
        return points.shape
    return _check_map(points).shape[:2]


def _check_points(points) -> np.ndarray:
    points = _check_map(points)
    if points.shape[0] < 2 or points.shape[1] < 2:
        raise ValueError(f"points: map {points.shape} is too small (need at least 2x2)")
    return points


def prepare_surface(points) -> SurfaceMap:
    """Prepare a (H, W, 3) points map (metres, NaN unknown) for the functions of this module.

    Every function here accepts either the raw points map or a SurfaceMap; pass a SurfaceMap
    when calling repeatedly on one frame (it saves the NaN scan and the footprint median).
    """
    if isinstance(points, SurfaceMap):
        return points
    points = _check_points(points)
    flat = points.reshape(-1, 3)
    valid = np.isfinite(flat).all(axis=1)
    filled = np.where(valid[:, None], flat, 0.0)
    return SurfaceMap(points.shape[:2], filled, valid, pixel_footprint(points))


def _check_pairs(c1, c2) -> tuple[np.ndarray, np.ndarray]:
    c1 = np.asarray(c1, dtype=np.float64)
    c2 = np.asarray(c2, dtype=np.float64)
    if c1.ndim != 2 or c1.shape[1] != 2 or c1.shape != c2.shape:
        raise ValueError(
            f"c1, c2: expected two (P, 2) arrays of pixel coords of equal shape, "
            f"got {c1.shape} and {c2.shape}"
        )
    return c1, c2


def sample_points(points, xy) -> np.ndarray:
    """Bilinear lookup of the points map at sub-pixel positions.

    points: (H, W, 3) metres, NaN where unknown (or a SurfaceMap).  xy: (N, 2) pixel coords.
    Returns (N, 3) metres; NaN outside the image or where a corner with non-zero weight is NaN.
    """
    surf = prepare_surface(points)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return _bilinear(surf, xy)


def _bilinear(surf: SurfaceMap, xy: np.ndarray) -> np.ndarray:
    h, w = surf.shape
    x, y = xy[:, 0], xy[:, 1]
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    x0 = np.clip(np.floor(x), 0, w - 2).astype(np.intp)
    y0 = np.clip(np.floor(y), 0, h - 2).astype(np.intp)
    fx = np.clip(x - x0, 0.0, 1.0)
    fy = np.clip(y - y0, 0.0, 1.0)
    i00 = y0 * w + x0
    out = np.zeros((xy.shape[0], 3))
    bad = ~inside
    for idx, wt in ((i00, (1 - fx) * (1 - fy)), (i00 + 1, fx * (1 - fy)),
                    (i00 + w, (1 - fx) * fy), (i00 + w + 1, fx * fy)):
        out += wt[:, None] * surf.filled[idx]
        # An unknown corner only poisons the result when it actually carries weight.
        bad |= (wt > 0) & ~surf.valid[idx]
    out[bad] = np.nan
    return out


def pixel_footprint(points) -> float:
    """Typical 3D size of one capture pixel on the surface, metres.

    The median 3D distance between horizontally and vertically adjacent known pixels; used as
    the scale for depth-discontinuity detection.
    """
    points = _check_points(points)
    dx = np.linalg.norm(points[:, 1:] - points[:, :-1], axis=2).ravel()
    dy = np.linalg.norm(points[1:] - points[:-1], axis=2).ravel()
    d = np.concatenate([dx, dy])
    d = d[np.isfinite(d)]
    if d.size == 0:
        raise ValueError("points: no two adjacent pixels are known (all NaN?)")
    return float(np.median(d))


class _Lines:
    """The sampled capture-space lines c1[k] -> c2[k] as one ragged array.

    Sample j belongs to line seg[j]; line k owns samples start[k] .. start[k] + n[k].
    step_len[j] is the 3D chord from sample j to j+1 (0 across line boundaries and where a
    sample is unknown); step_bad[j] marks a discontinuity on that chord.
    """

    def __init__(self, points, c1, c2, samples_per_pixel, footprint, jump_factor):
        length_px = np.linalg.norm(c2 - c1, axis=1)
        self.n = np.maximum(np.ceil(length_px * samples_per_pixel).astype(np.intp), 1)
        counts = self.n + 1
        self.start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        total = int(counts.sum())
        self.seg = np.repeat(np.arange(len(c1)), counts)
        self.local = np.arange(total) - self.start[self.seg]
        t = self.local / self.n[self.seg]
        xy = c1[self.seg] + t[:, None] * (c2 - c1)[self.seg]
        P = _bilinear(points, xy)
        chord = np.linalg.norm(P[1:] - P[:-1], axis=1)
        same = self.seg[1:] == self.seg[:-1]
        known = np.isfinite(chord)
        step_px = (length_px / self.n)[self.seg[:-1]]
        with np.errstate(invalid="ignore"):
            jump = chord > jump_factor * footprint * np.maximum(step_px, 1e-12)
        self.step_bad = same & (~known | jump)
        self.step_unknown = same & ~known
        self.step_len = np.where(same & known, chord, 0.0)
        self.endpoint_known = np.isfinite(P[self.start, 0]) & np.isfinite(P[self.start + self.n, 0])
        self.c1, self.c2 = c1, c2


def geodesic_distance(points, c1, c2, *, samples_per_pixel: float = 1.0,
                      footprint: float | None = None,
                      jump_factor: float = DEFAULT_JUMP_FACTOR) -> tuple[np.ndarray, np.ndarray]:
    """Approximate geodesic distance g~(c1, c2) of Eq. 5.4 and an occlusion flag, per pair.

    points: (H, W, 3) metres, NaN where unknown, or a SurfaceMap of it.
    c1, c2: (P, 2) capture-grid pixel coords of the line endpoints.
    samples_per_pixel: line samples per capture pixel of line length.
    footprint: 3D size of one pixel, metres (default: ``pixel_footprint(points)``).
    jump_factor: a chord longer than jump_factor * footprint per pixel stepped is a depth
                 discontinuity.
    Returns (distance (P,) metres, NaN where an endpoint is unknown;
             occluded (P,) bool, True where the line crosses a discontinuity or unknown surface;
             the distance then sums only the seen parts and underestimates g).
    """
    surf = prepare_surface(points)
    c1, c2 = _check_pairs(c1, c2)
    if samples_per_pixel <= 0:
        raise ValueError(f"samples_per_pixel: expected > 0, got {samples_per_pixel}")
    fp = surf.footprint if footprint is None else footprint
    dist = np.full(len(c1), np.nan)
    occluded = np.zeros(len(c1), bool)
    # Chunks of about _CHUNK_SAMPLES samples keep the ragged arrays in cache (2-4x faster
    # than one huge array for the ~10^6 samples of all seed-and-grow neighbour pairs).
    n = np.ceil(np.linalg.norm(c2 - c1, axis=1) * samples_per_pixel) + 1
    bounds = np.searchsorted(np.cumsum(n), np.arange(1, int(n.sum() // _CHUNK_SAMPLES) + 1)
                             * _CHUNK_SAMPLES)
    for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(c1)]):
        if hi <= lo:
            continue
        L = _Lines(surf, c1[lo:hi], c2[lo:hi], samples_per_pixel, fp, jump_factor)
        P = hi - lo
        d = np.bincount(L.seg[:-1], weights=L.step_len, minlength=P)
        occluded[lo:hi] = np.bincount(L.seg[:-1], weights=L.step_bad, minlength=P) > 0
        dist[lo:hi] = np.where(L.endpoint_known, d, np.nan)
    return dist, occluded


def geodesic_midpoint(points, c1, c2, *, samples_per_pixel: float = 1.0,
                      footprint: float | None = None,
                      jump_factor: float = DEFAULT_JUMP_FACTOR) -> np.ndarray:
    """Geodesic midpoint v of each capture-space segment c1 -> c2 (§5.4).

    v lies on the straight capture-space line with g~(c1, v) = g~(v, c2), found by inverting the
    cumulative 3D arc length along the sampled line (linear within a sample step).  Where the
    line crosses unknown surface (NaN in the points map) the arc length is not known, and v is
    the capture-space midpoint; a depth discontinuity counts with its 3D jump.
    Returns (P, 2) capture-grid pixel coords.
    """
    surf = prepare_surface(points)
    c1, c2 = _check_pairs(c1, c2)
    if samples_per_pixel <= 0:
        raise ValueError(f"samples_per_pixel: expected > 0, got {samples_per_pixel}")
    out = 0.5 * (c1 + c2)
    # A line sampled in a single step is one straight 3D chord: its midpoint is at t = 1/2.
    long = np.ceil(np.linalg.norm(c2 - c1, axis=1) * samples_per_pixel) > 1
    if long.any():
        L = _Lines(surf, c1[long], c2[long], samples_per_pixel,
                   surf.footprint if footprint is None else footprint, jump_factor)
        out[long] = _arc_midpoint(L)
    return out


def _arc_midpoint(L: _Lines) -> np.ndarray:
    P = len(L.n)
    # A[j] = arc length from the start of the ragged array to sample j (monotone).
    A = np.concatenate([[0.0], np.cumsum(L.step_len)])
    a0 = A[L.start]
    total = A[L.start + L.n] - a0
    target = a0 + 0.5 * total
    j = np.searchsorted(A, target, side="left")
    j = np.clip(j, L.start + 1, L.start + L.n)
    dA = A[j] - A[j - 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(dA > 0, (target - A[j - 1]) / dA, 0.5)
    t = (L.local[j - 1] + frac) / L.n
    unknown = np.bincount(L.seg[:-1], weights=L.step_unknown, minlength=P) > 0
    t = np.where((total > 0) & ~unknown, t, 0.5)
    return L.c1 + t[:, None] * (L.c2 - L.c1)
