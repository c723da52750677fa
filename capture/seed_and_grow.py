"""Seed-and-grow matching of captured features to reference features (thesis §5.2).

Seeding (§5.2.1): captured features are taken in tiers of decreasing SIFT scale (largest
first); each tier's still-unknown features are matched against the whole reference set by
approximate nearest-neighbour search in feature space (FLANN randomised k-d trees, the
best-bin-first search of Beis & Lowe), kept if they pass Lowe's ratio test, sorted by feature
distance and grown from best to worst.

Growing (§5.2.2): a priority queue, keyed by capture-space distance from the seed, holds
matched features on the edge of the growth region.  For a source c_s with match r_s, every
unknown captured feature c_n within r_c of c_s (capture pixels) is a neighbour.  With
Delta d_c = g~(c_s, c_n) (Eq. 5.4, capture/geodesic.py) and Delta d_r = alpha_r |p(r_s) - p(r_n)|
(Eq. 5.2, alpha_r = metres_per_pixel), the stretch and compression constraints (Eq. 5.3)

    Delta d_r (1 - k_s) < Delta d_c < Delta d_r (1 + k_s)

put the candidate r_n in a reference-space ring around r_s (Fig. 5.4):

    g~ / (alpha_r (1 + k_s))  <  |p(r_n) - p(r_s)|  <  g~ / (alpha_r (1 - k_s)).

Where the capture line crosses a depth discontinuity, g~ underestimates g and only the stretch
constraint (the inner radius) applies (§5.2); the ring's outer radius is then capped at
``occluded_outer_factor`` times g~/alpha_r (an engineering bound on how much cloth a fold may
hide, so the search stays local).  Both radii are widened by ``position_tol`` metres for the
localisation error of the features themselves.  Candidates come from a k-d tree on reference
positions; the one closest in feature space is accepted if that distance is below
``max_distance``.  A seed whose group stays smaller than ``min_group_size`` "fails to grow": it
is rejected and its few grown features return to unknown.

Matches are one-to-one: a reference feature is used at most once.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from itertools import chain

import cv2
import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from capture.features import Features
from capture.geodesic import geodesic_distance, prepare_surface, sample_points

UNKNOWN, MATCHED, REJECTED = 0, 1, 2


@dataclass(frozen=True)
class Matches:
    """Matched captured/reference feature pairs.

    cap_index:  (M,) int index into the capture Features.
    ref_index:  (M,) int index into the reference Features.
    cap_xy:     (M, 2) capture-grid pixel coords.
    uv:         (M, 2) metres on the flat cloth (reference pixel coords * metres_per_pixel).
    xyz:        (M, 3) world metres (points map at cap_xy, bilinear).
    seed_group: (M,) int, id of the seed whose growth produced the match.
    """

    cap_index: np.ndarray
    ref_index: np.ndarray
    cap_xy: np.ndarray
    uv: np.ndarray
    xyz: np.ndarray
    seed_group: np.ndarray

    def __len__(self) -> int:
        return int(self.cap_index.shape[0])

    def subset(self, keep: np.ndarray) -> "Matches":
        """The matches selected by a (M,) bool mask or an index array."""
        return Matches(*(a[keep] for a in (self.cap_index, self.ref_index, self.cap_xy, self.uv,
                                           self.xyz, self.seed_group)))


def _check_features(f, name: str) -> None:
    if not isinstance(f, Features):
        raise ValueError(f"{name}: expected a capture.features.Features, got {type(f).__name__}")
    if len(f) == 0:
        raise ValueError(f"{name}: no features (empty Features); nothing to match")
    if f.desc.shape != (len(f), 128):
        raise ValueError(f"{name}.desc: expected shape ({len(f)}, 128), got {f.desc.shape}")


def check_frame(points, mask) -> tuple[np.ndarray, np.ndarray]:
    """Validate a points map (H, W, 3) and mask (H, W) bool of the same grid."""
    points = np.asarray(points, dtype=np.float64)
    mask = np.asarray(mask)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points: expected a (H, W, 3) points map, got shape {points.shape}")
    if mask.shape != points.shape[:2]:
        raise ValueError(f"mask: expected shape {points.shape[:2]} (the points map grid), "
                         f"got {mask.shape}")
    if mask.dtype != bool:
        raise ValueError(f"mask: expected a bool array, got dtype {mask.dtype}")
    return points, mask


def ring_radii(g, occluded, *, metres_per_pixel, k_s, position_tol, occluded_outer_factor):
    """Reference-space ring (inner, outer) radii in reference pixels for capture distance g (m).

    From Eqs. 5.2-5.3: inner = g / (alpha_r (1 + k_s)) (stretch), outer = g / (alpha_r (1 - k_s))
    (compression); across an occlusion only the stretch constraint holds and the outer radius is
    the cap ``occluded_outer_factor * g / alpha_r``.  Both widened by ``position_tol`` metres.
    """
    inner = np.maximum(g / (1.0 + k_s) - position_tol, 0.0) / metres_per_pixel
    outer_c = g / (1.0 - k_s) + position_tol
    outer_o = occluded_outer_factor * g + position_tol
    outer = np.where(occluded, np.maximum(outer_o, outer_c), outer_c) / metres_per_pixel
    return inner, outer


class _Matcher:
    def __init__(self, cap, ref, points, mask, metres_per_pixel, k_s, r_c, ratio, max_distance,
                 position_tol, occluded_outer_factor, min_group_size, flann_checks):
        self.cap, self.ref = cap, ref
        self.surf = prepare_surface(points)
        self.mpp, self.k_s, self.r_c = metres_per_pixel, k_s, r_c
        self.ratio, self.max_distance = ratio, max_distance
        self.occ_factor, self.min_group = occluded_outer_factor, min_group_size
        self.tol = (max(metres_per_pixel, self.surf.footprint) if position_tol is None
                    else position_tol)
        xyz = sample_points(self.surf, cap.xy)
        ix = np.clip(np.round(cap.xy).astype(int), 0, [mask.shape[1] - 1, mask.shape[0] - 1])
        self.usable = np.isfinite(xyz).all(axis=1) & mask[ix[:, 1], ix[:, 0]]
        self.state = np.where(self.usable, UNKNOWN, REJECTED)
        self.match = np.full(len(cap), -1)
        self.group = np.full(len(cap), -1)
        self.ref_used = np.zeros(len(ref), bool)
        self.cap_tree = cKDTree(cap.xy)
        self.ref_tree = cKDTree(ref.xy)
        self.flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": flann_checks})
        self.flann.add([np.ascontiguousarray(ref.desc)])
        self.flann.train()
        self.order: list[int] = []

    # -- seeding (§5.2.1) -------------------------------------------------------------------
    def seed_candidates(self, idx: np.ndarray) -> list[tuple[float, int, int]]:
        """(feature distance, cap index, ref index) of tier seeds passing the ratio test.

        The second-nearest neighbour of the ratio test is the nearest one at a different
        reference position (> 2 px away): the oblique views hold near-copies of the same
        physical feature, which must not count as a rival.
        """
        if len(idx) == 0:
            return []
        knn = self.flann.knnMatch(np.ascontiguousarray(self.cap.desc[idx]), k=6)
        out = []
        for c, nn in zip(idx, knn):
            if not nn:
                continue
            best = nn[0]
            p0 = self.ref.xy[best.trainIdx]
            rival = next((m for m in nn[1:]
                          if np.hypot(*(self.ref.xy[m.trainIdx] - p0)) > 2.0), None)
            if rival is not None and best.distance >= self.ratio * rival.distance:
                continue
            if best.distance > self.max_distance:
                continue
            out.append((best.distance, int(c), int(best.trainIdx)))
        out.sort()
        return out

    # -- growing (§5.2.2) -------------------------------------------------------------------
    def _accept(self, c: int, r: int, gid: int) -> None:
        self.state[c] = MATCHED
        self.match[c] = r
        self.group[c] = gid
        self.ref_used[r] = True
        self.order.append(c)

    def grow(self, seed: int, r_seed: int, gid: int) -> bool:
        """Grow seed group ``gid`` from the seed match (seed, r_seed); False if it failed."""
        cap, ref = self.cap, self.ref
        self._accept(seed, r_seed, gid)
        members = [seed]
        heap = [(0.0, seed)]
        while heap:
            _, cs = heapq.heappop(heap)
            nb = np.array(self.cap_tree.query_ball_point(cap.xy[cs], self.r_c), dtype=np.intp)
            nb = nb[self.state[nb] == UNKNOWN]
            if nb.size == 0:
                continue
            g, occ = geodesic_distance(self.surf, np.repeat(cap.xy[cs][None], nb.size, 0),
                                       cap.xy[nb])
            ok = np.isfinite(g)
            nb, g, occ = nb[ok], g[ok], occ[ok]
            if nb.size == 0:
                continue
            inner, outer = ring_radii(g, occ, metres_per_pixel=self.mpp, k_s=self.k_s,
                                      position_tol=self.tol,
                                      occluded_outer_factor=self.occ_factor)
            rs = self.match[cs]
            cand = self.ref_tree.query_ball_point(np.repeat(ref.xy[rs][None], nb.size, 0), outer)
            counts = np.fromiter((len(c) for c in cand), np.intp, nb.size)
            if counts.sum() == 0:
                continue
            owner = np.repeat(np.arange(nb.size), counts)
            rc = np.fromiter(chain.from_iterable(cand), np.intp, int(counts.sum()))
            rad = np.linalg.norm(ref.xy[rc] - ref.xy[rs], axis=1)
            keep = (rad > inner[owner]) & ~self.ref_used[rc]
            owner, rc = owner[keep], rc[keep]
            if owner.size == 0:
                continue
            dist = np.linalg.norm(cap.desc[nb[owner]] - ref.desc[rc], axis=1)
            # Best candidate per neighbour: sort by (owner, distance), take the first of each.
            o = np.lexsort((dist, owner))
            owner, rc, dist = owner[o], rc[o], dist[o]
            first = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
            best_owner, best_r, best_d = owner[first], rc[first], dist[first]
            good = best_d < self.max_distance
            order = np.argsort(best_d)
            for k in order[good[order]]:
                c, r = int(nb[best_owner[k]]), int(best_r[k])
                if self.ref_used[r] or self.state[c] != UNKNOWN:
                    continue
                self._accept(c, r, gid)
                members.append(c)
                heapq.heappush(heap, (float(np.hypot(*(cap.xy[c] - cap.xy[seed]))), c))
        if len(members) < self.min_group:
            # The seed failed to grow (§5.2.1): reject it, release what it grew.
            for c in members:
                self.ref_used[self.match[c]] = False
                self.state[c] = UNKNOWN
                self.match[c] = -1
                self.group[c] = -1
                self.order.remove(c)
            self.state[seed] = REJECTED
            return False
        return True


def scale_tiers(scale: np.ndarray, *, min_seed_scale: float, tier_ratio: float) -> list[np.ndarray]:
    """Capture feature indices grouped in tiers of decreasing SIFT scale (§5.2.1).

    Tier k holds the features with scale in (s_max / tier_ratio^(k+1), s_max / tier_ratio^k];
    tiers stop at ``min_seed_scale`` (smaller features are never seeds, only grown).
    """
    tiers = []
    hi = float(scale.max()) * (1 + 1e-9)
    while hi > min_seed_scale:
        lo = max(hi / tier_ratio, min_seed_scale)
        sel = np.flatnonzero((scale <= hi) & (scale > lo))
        if sel.size:
            tiers.append(sel[np.argsort(-scale[sel])])
        hi = lo
    return tiers


def seed_and_grow(cap: Features, ref: Features, points, mask, *, metres_per_pixel: float,
                  k_s: float = 0.10, r_c: float = 20.0, ratio: float = 0.8,
                  max_distance: float = 250.0, position_tol: float | None = None,
                  occluded_outer_factor: float = 3.0, min_group_size: int = 3,
                  min_seed_scale: float = 3.0, tier_ratio: float = 1.5, flann_checks: int = 64,
                  progress: bool = False) -> Matches:
    """Match captured features to reference features by seed-and-grow (thesis §5.2).

    cap:    Features of the captured image (capture-grid pixel coords).
    ref:    Features of the reference scan (reference pixel coords, oblique views merged).
    points: (H, W, 3) world metres on the capture grid, NaN where unknown.
    mask:   (H, W) bool cloth mask.
    metres_per_pixel: alpha_r of Eq. 5.2, metres per reference pixel.
    k_s:    maximum allowed stretch/compression (thesis: 10%).
    r_c:    capture-space neighbourhood radius N(c_s), capture pixels.
    ratio:  Lowe's ratio test for seeds.
    max_distance: feature-space (SIFT descriptor L2) acceptance threshold when growing and seeding.
    position_tol: metres added to both ring radii for feature localisation error
                  (default: max(metres_per_pixel, capture pixel footprint)).
    occluded_outer_factor: across an occlusion the ring's outer radius is this times g~/alpha_r.
    min_group_size: a seed group smaller than this counts as "failed to grow".
    min_seed_scale, tier_ratio: seed tiers (see ``scale_tiers``), SIFT size in capture pixels.
    flann_checks: leaves searched by the best-bin-first k-d tree search.
    progress: show a tqdm bar over the captured features classified.
    Returns Matches in acceptance order.
    """
    _check_features(cap, "cap")
    _check_features(ref, "ref")
    points, mask = check_frame(points, mask)
    if metres_per_pixel <= 0:
        raise ValueError(f"metres_per_pixel: expected > 0, got {metres_per_pixel}")
    if not 0 < k_s < 1:
        raise ValueError(f"k_s: expected 0 < k_s < 1, got {k_s}")
    if r_c <= 0:
        raise ValueError(f"r_c: expected > 0 capture pixels, got {r_c}")
    if min_group_size < 1:
        raise ValueError(f"min_group_size: expected >= 1, got {min_group_size}")
    m = _Matcher(cap, ref, points, mask, metres_per_pixel, k_s, r_c, ratio, max_distance,
                 position_tol, occluded_outer_factor, min_group_size, flann_checks)
    gid = 0
    with tqdm(total=len(cap), desc="seed-and-grow", unit="feat", disable=not progress) as bar:
        bar.update(int((m.state == REJECTED).sum()))
        for tier in scale_tiers(cap.scale, min_seed_scale=min_seed_scale, tier_ratio=tier_ratio):
            seeds = m.seed_candidates(tier[m.state[tier] == UNKNOWN])
            for _, c, r in seeds:
                if m.state[c] != UNKNOWN or m.ref_used[r]:
                    continue
                before = int((m.state != UNKNOWN).sum())
                if m.grow(c, r, gid):
                    gid += 1
                bar.update(int((m.state != UNKNOWN).sum()) - before)
    ci = np.array(m.order, dtype=np.intp)
    ri = m.match[ci]
    return Matches(cap_index=ci, ref_index=ri, cap_xy=cap.xy[ci].copy(),
                   uv=ref.xy[ri] * metres_per_pixel, xyz=sample_points(m.surf, cap.xy[ci]),
                   seed_group=m.group[ci])
