"""Verification of seed-and-grow matches by Delaunay voting (thesis §5.3).

We operate on the capture-space Delaunay triangulation of the matched features.  Every edge
(c_i, c_j) casts one vote: it passes when its endpoints' matches satisfy the stretch and
compression constraints of Eq. 5.3 with Delta d_c = g~(c_i, c_j) (Eq. 5.4) and
Delta d_r = |uv_i - uv_j| (uv is already alpha_r times the reference position, Eq. 5.2):

    Delta d_r (1 - k_s) < Delta d_c < Delta d_r (1 + k_s),

with only the stretch (upper) bound where the capture line crosses a depth discontinuity
(§5.2), and both bounds widened by ``position_tol`` metres for feature localisation error.

A feature's mean vote is over all its incident edges; a seed group's mean vote is over every
edge joining one of its features to a different seed group.  The items with the poorest mean
vote are rejected and the triangulation and votes are recomputed, until every remaining item's
mean vote reaches ``threshold`` (for features, each round rejects every failing feature that is
the poorest among its failing Delaunay neighbours, so distant bad features go in one batch).
Three stages (§5.3):

1. feature errors within each seed group (triangulating that group alone);
2. seed errors between seed groups (one group rejected per round; ties -> smaller group);
3. feature errors again over all remaining features (cleans up seed-group borders).

Only rejection happens here; matches are never changed.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay, QhullError

from capture.geodesic import DEFAULT_JUMP_FACTOR, geodesic_distance, prepare_surface
from capture.seed_and_grow import Matches


class EdgeVotes:
    """Cached pass/fail votes of capture-space edges over one match set.

    ``votes(i, j)`` for (E,) int arrays with i < j (indices into the matches) returns (E,)
    float: 1 = the edge passes the constraints, 0 = it fails, NaN = no vote (unknown geodesic).
    points: (H, W, 3) metres or a SurfaceMap; position_tol: metres.
    """

    def __init__(self, matches, points, k_s, position_tol, jump_factor=DEFAULT_JUMP_FACTOR):
        self.m, self.surf = matches, prepare_surface(points)
        self.k_s, self.tol, self.jump = k_s, position_tol, jump_factor
        self.n = len(matches)
        self.keys = np.zeros(0, np.int64)
        self.vals = np.zeros(0, np.float64)   # 1 pass, 0 fail, NaN no vote

    def _compute(self, i, j):
        g, occ = geodesic_distance(self.surf, self.m.cap_xy[i], self.m.cap_xy[j],
                                   jump_factor=self.jump)
        dr = np.linalg.norm(self.m.uv[i] - self.m.uv[j], axis=1)
        stretch_ok = g < dr * (1 + self.k_s) + self.tol
        compress_ok = g > dr * (1 - self.k_s) - self.tol
        vote = (stretch_ok & (occ | compress_ok)).astype(float)
        vote[~np.isfinite(g)] = np.nan
        return vote

    def __call__(self, i, j):
        keys = i.astype(np.int64) * self.n + j
        if len(self.keys):
            pos = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
            known = self.keys[pos] == keys
        else:
            pos = np.zeros(len(keys), np.intp)
            known = np.zeros(len(keys), bool)
        out = np.empty(len(keys))
        out[known] = self.vals[pos[known]]
        new = ~known
        if new.any():
            out[new] = self._compute(i[new], j[new])
            allk = np.concatenate([self.keys, keys[new]])
            allv = np.concatenate([self.vals, out[new]])
            o = np.argsort(allk, kind="stable")
            self.keys, self.vals = allk[o], allv[o]
        return out


def delaunay_edges(xy: np.ndarray) -> np.ndarray:
    """Unique edges (E, 2) int, i < j, of the Delaunay triangulation of (N, 2) points.

    Returns an empty (0, 2) array when fewer than 3 points or all are collinear.
    """
    if len(xy) < 3:
        return np.zeros((0, 2), np.intp)
    try:
        tri = Delaunay(xy)
    except QhullError:
        return np.zeros((0, 2), np.intp)
    s = tri.simplices
    e = np.concatenate([s[:, [0, 1]], s[:, [1, 2]], s[:, [2, 0]]])
    if len(tri.coplanar):
        # Points Qhull left out (SIFT often reports several orientations at one position):
        # each gets an edge to its coincident vertex and copies of that vertex's edges, so
        # every feature is voted on.
        extra = [e]
        for p, _, q in tri.coplanar:
            nb = np.concatenate([e[e[:, 0] == q, 1], e[e[:, 1] == q, 0], [q]])
            extra.append(np.stack([np.full(len(nb), p), nb], axis=1))
        e = np.concatenate(extra)
    e.sort(axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)


def reject_feature_errors(items: np.ndarray, votes: EdgeVotes, threshold: float) -> np.ndarray:
    """Stage 1/3 of §5.3: reject features with the poorest mean vote until all pass.

    Rejecting a feature only changes the votes of its Delaunay neighbours, so each round
    rejects, in one batch, every failing feature whose mean vote is no better than that of any
    failing neighbour (the poorest in its neighbourhood); the triangulation is then rebuilt.
    items: (K,) sorted int indices into the match set.  Returns the surviving indices.
    """
    alive = items.copy()
    while len(alive) >= 3:
        e = delaunay_edges(votes.m.cap_xy[alive])
        if len(e) == 0:
            break
        gi, gj = alive[e[:, 0]], alive[e[:, 1]]
        v = votes(gi, gj)
        has = np.isfinite(v)
        ends = np.concatenate([e[has, 0], e[has, 1]])
        vv = np.concatenate([v[has], v[has]])
        n = np.bincount(ends, minlength=len(alive))
        s = np.bincount(ends, weights=vv, minlength=len(alive))
        mean = np.where(n > 0, s / np.maximum(n, 1), 1.0)
        failing = mean < threshold
        if not failing.any():
            break
        a, b = e[has, 0], e[has, 1]
        rival = np.full(len(alive), np.inf)
        np.minimum.at(rival, a, np.where(failing[b], mean[b], np.inf))
        np.minimum.at(rival, b, np.where(failing[a], mean[a], np.inf))
        alive = alive[~(failing & (mean <= rival))]
    return alive


def reject_seed_errors(items: np.ndarray, votes: EdgeVotes, threshold: float) -> np.ndarray:
    """Stage 2 of §5.3: reject whole seed groups with the poorest mean vote on their
    inter-group Delaunay edges (one group per round; ties -> the smaller group) until all pass.

    items: (K,) sorted int indices into the match set.  Returns the surviving indices.
    """
    alive = items.copy()
    groups = votes.m.seed_group
    while True:
        e = delaunay_edges(votes.m.cap_xy[alive])
        if len(e) == 0:
            break
        gi, gj = alive[e[:, 0]], alive[e[:, 1]]
        cross = groups[gi] != groups[gj]
        if not cross.any():
            break
        gi, gj = gi[cross], gj[cross]
        v = votes(gi, gj)
        has = np.isfinite(v)
        ids, inv = np.unique(np.concatenate([groups[gi[has]], groups[gj[has]]]),
                             return_inverse=True)
        if len(ids) == 0:
            break
        vv = np.concatenate([v[has], v[has]])
        mean = np.bincount(inv, weights=vv) / np.bincount(inv)
        worst = mean.min()
        if worst >= threshold:
            break
        tied = ids[mean <= worst + 1e-9]
        sizes = np.array([(groups[alive] == g).sum() for g in tied])
        drop = tied[np.argmin(sizes)]
        alive = alive[groups[alive] != drop]
    return alive


def verify(matches: Matches, points, *, metres_per_pixel: float, k_s: float = 0.10,
           threshold: float = 0.7, position_tol: float | None = None,
           jump_factor: float = DEFAULT_JUMP_FACTOR) -> np.ndarray:
    """Three-stage Delaunay-voting verification of matches (thesis §5.3).

    matches: Matches from ``seed_and_grow`` (cap_xy, uv, seed_group are used).
    points:  (H, W, 3) world metres on the capture grid, NaN where unknown.
    metres_per_pixel: metres per reference pixel (sets the default ``position_tol``).
    k_s:     maximum stretch/compression of Eq. 5.3.
    threshold: minimum mean vote (fraction of passing edges) an item must reach.
    position_tol: metres of slack on both constraint bounds (default
                  max(metres_per_pixel, capture pixel footprint)).
    Returns (M,) bool, True for matches kept.
    """
    if not isinstance(matches, Matches):
        raise ValueError(f"matches: expected capture.seed_and_grow.Matches, "
                         f"got {type(matches).__name__}")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points: expected a (H, W, 3) points map, got shape {points.shape}")
    if metres_per_pixel <= 0:
        raise ValueError(f"metres_per_pixel: expected > 0, got {metres_per_pixel}")
    if not 0 <= threshold <= 1:
        raise ValueError(f"threshold: expected a mean vote in [0, 1], got {threshold}")
    M = len(matches)
    keep = np.zeros(M, bool)
    if M == 0:
        return keep
    surf = prepare_surface(points)
    tol = max(metres_per_pixel, surf.footprint) if position_tol is None else position_tol
    votes = EdgeVotes(matches, surf, k_s, tol, jump_factor)
    # Stage 1: feature errors within each seed group.
    survivors = [reject_feature_errors(np.flatnonzero(matches.seed_group == g), votes, threshold)
                 for g in np.unique(matches.seed_group)]
    alive = np.sort(np.concatenate(survivors))
    # Stage 2: seed errors between seed groups.
    alive = reject_seed_errors(alive, votes, threshold)
    # Stage 3: feature errors over all remaining features.
    alive = reject_feature_errors(alive, votes, threshold)
    keep[alive] = True
    return keep
