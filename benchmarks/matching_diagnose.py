"""Ground-truth diagnosis of the §5.2 matching losses on frames cached by benchmarks.matching_frames.

For every detected capture feature c the exact (u, v) at its pixel gives its true reference
position p* = uv / alpha_r.  c is *matchable* when a reference feature lies within ``--radius``
(metres) of p* with descriptor distance below the seed-and-grow threshold; the best such feature
is c's true partner r*.  For the matchable features that seed-and-grow left unmatched the reason
is classified from the final matching:

* unreached: no correctly matched feature within r_c of c (growth never came near);
* ring: for every correctly matched source within r_c, r* lies outside the stretch/compression
  ring of Eq. 5.3 (g~ error);
* taken: r* is already matched to another capture feature;
* rival: inside a ring, but another ring candidate has a smaller descriptor distance (c would
  have been matched wrongly - then a later rejection freed it);
* rejected: c was classified REJECTED (a seed that failed to grow, or unusable);
* other: reachable, r* in a ring and free, yet unmatched (growth order: the source was popped
  before r* was free / c was still unknown then).

    python -m benchmarks.matching_diagnose [--seq corner] [--frames 0] [--points thesis|opencv]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from benchmarks.matching_frames import load_frame, load_reference
from capture.evaluate import sample_truth
from capture.features import detect_capture_features
from capture.geodesic import geodesic_distance, prepare_surface
from capture.seed_and_grow import ring_radii, seed_and_grow
from capture.verification import verify


def diagnose(f, ref, mpp, radius=0.002, r_c=15.0, max_distance=300.0, k_s=0.10, sg_kwargs=None):
    cap = detect_capture_features(f["image"], f["mask"])
    truth = sample_truth(f["uv_gt"], cap.xy)
    on = np.isfinite(truth).all(axis=1)
    pstar = truth / mpp
    rtree = cKDTree(ref.xy)
    near = rtree.query_ball_point(np.where(on[:, None], pstar, -1e6), radius / mpp)
    best_r = np.full(len(cap), -1)
    best_d = np.full(len(cap), np.inf)
    for i, S in enumerate(near):
        if S:
            d = np.linalg.norm(ref.desc[S] - cap.desc[i], axis=1)
            best_r[i], best_d[i] = S[int(np.argmin(d))], d.min()
    matchable = best_d < max_distance
    m = seed_and_grow(cap, ref, f["points"], f["mask"], metres_per_pixel=mpp, **(sg_kwargs or {}))
    keep = verify(m, f["points"], metres_per_pixel=mpp)
    err = np.linalg.norm(m.uv - sample_truth(f["uv_gt"], m.cap_xy), axis=1)
    matched = np.zeros(len(cap), bool)
    matched[m.cap_index] = True
    correct = np.zeros(len(cap), bool)
    correct[m.cap_index[err < 0.002]] = True
    verified = np.zeros(len(cap), bool)
    verified[m.cap_index[keep]] = True
    match_of = np.full(len(cap), -1)
    match_of[m.cap_index] = m.ref_index
    ref_owner = np.full(len(ref), -1)
    ref_owner[m.ref_index] = m.cap_index
    surf = prepare_surface(f["points"])
    tol = max(mpp, surf.footprint)
    ctree = cKDTree(cap.xy)
    reason = {}
    for c in np.flatnonzero(matchable & ~matched):
        srcs = [s for s in ctree.query_ball_point(cap.xy[c], r_c) if correct[s] and s != c]
        if not srcs:
            reason[c] = "unreached"
            continue
        srcs = np.array(srcs)
        g, occ = geodesic_distance(surf, cap.xy[srcs], np.repeat(cap.xy[c][None], len(srcs), 0))
        inner, outer = ring_radii(g, occ, metres_per_pixel=mpp, k_s=k_s, position_tol=tol,
                                  occluded_outer_factor=3.0)
        rad = np.linalg.norm(ref.xy[best_r[c]] - ref.xy[match_of[srcs]], axis=1)
        inring = (rad > inner) & (rad < outer)
        if ref_owner[best_r[c]] >= 0:
            reason[c] = "taken"
        elif not inring.any():
            reason[c] = "ring"
        else:
            s = srcs[np.argmax(inring)]
            cand = rtree.query_ball_point(ref.xy[match_of[s]], outer[np.argmax(inring)])
            cand = np.array([r for r in cand
                             if np.linalg.norm(ref.xy[r] - ref.xy[match_of[s]]) > inner[np.argmax(inring)]])
            d = np.linalg.norm(ref.desc[cand] - cap.desc[c], axis=1)
            reason[c] = "rival" if d.min() < best_d[c] - 1e-3 else "other"
    return dict(cap=cap, on=on, matchable=matchable, best_d=best_d, best_r=best_r, m=m,
                keep=keep, err=err, matched=matched, correct=correct, verified=verified,
                reason=reason)


def report(name, d):
    cap, n = d["cap"], len(d["cap"])
    mt = d["matchable"]
    print(f"{name}: detected {n} (on cloth {d['on'].sum()}), matchable {mt.sum()} ({mt.mean():.1%}), "
          f"matched {d['matched'].sum()} (correct {d['correct'].sum()}), verified {d['verified'].sum()}")
    print(f"  matchable & matched {np.sum(mt & d['matched'])}, matchable & unmatched "
          f"{np.sum(mt & ~d['matched'])}, unmatchable & matched {np.sum(~mt & d['matched'])}")
    reasons = np.array(list(d["reason"].values()))
    for r in ("unreached", "ring", "taken", "rival", "rejected", "other"):
        print(f"    {r:10s} {np.sum(reasons == r)}")
    # By scale.
    bins = [0, 2.5, 3.5, 5, 8, 16, 1e9]
    s = cap.scale
    print("  scale bin   n   matchable  matched  verified  median(best_d)")
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (s >= lo) & (s < hi)
        if sel.any():
            print(f"  {lo:4.1f}-{hi:<6.1f} {sel.sum():5d} {mt[sel].mean():8.1%} "
                  f"{d['matched'][sel].mean():8.1%} {d['verified'][sel].mean():8.1%} "
                  f"{np.median(d['best_d'][sel][np.isfinite(d['best_d'][sel])]):8.0f}")
    m, keep, err = d["m"], d["keep"], d["err"]
    wrong = keep & (err >= 0.002)
    print(f"  verified wrong: {wrong.sum()}, err mm: {np.round(np.sort(err[wrong]) * 1e3, 1)[:40]}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.matching_diagnose")
    p.add_argument("--out", default="results/matching_frames")
    p.add_argument("--seq", default="corner")
    p.add_argument("--frames", type=int, nargs="+", default=[0])
    p.add_argument("--points", default="thesis", choices=("thesis", "opencv"))
    a = p.parse_args(argv)
    out = Path(a.out)
    ref, mpp = load_reference(out, a.seq)
    for k in a.frames:
        f = load_frame(out / f"{a.seq}_{k:03d}.npz", a.points)
        report(f"{a.seq} {k} ({a.points} points)", diagnose(f, ref, mpp))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
