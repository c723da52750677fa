"""Benchmark: the strain and depth bias of a synthetic capture against its truth.

    python -m benchmarks.capture_strain [--data results/demo/data] [--capture DIR] [--json out.json]

On a synthetic capture made by ``fitting.synthetic`` with ``render:`` (``truth_rollout.npz``,
``ground_truth.npz``) and captured by ``capture.run`` (``DIR/capture.npz``, default
``--data``/capture_out), per frame:

* pair strain (ppm): over random pairs of verified features more than 10 cm apart in (u,v),
  mean(|x_i - x_j| / |X(uv_i) - X(uv_j)|) - 1, with x the captured points and X the true
  rollout at the captured (u,v) (barycentric on the rest mesh, as ``fitting.model.observe``). A
  negative value is a captured cloth smaller than the true one, which a fit reads as less
  strain (a stiffer k_stretch); gravity strains the demo's cloth by 0.5-0.7 %. Also with the
  true (u,v) at each feature's capture pixel (the 3D error alone) and with the true point
  there (the (u,v) error alone), and for the dense map (20,000 pixels a frame);
* depth bias (ppm): the mean of the features' error along the camera-0 ray over their
  distance, against the true point at their capture pixel;
* disparity bias (px): the mean of ``disparity`` and of ``disparity_raw`` minus the true
  disparity over the cloth mask; and, within ``EDGE`` px of the mask's edge, the least-squares
  slope of ``disparity`` minus the true disparity against the true disparity's slope towards
  the edge (px per px/px; 0 when the edge is unbiased, negative when the edge is flattened).

Pairs with a ratio more than 4 MADs from the median (wrong matches) are left out of the means.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

PAIRS, MIN_UV_DISTANCE, DENSE, EDGE = 30_000, 0.10, 20_000, 8


def _truth_at(rollout, k, uv):
    from fitting.model.observe import barycentric

    b = barycentric(rollout["uv"], rollout["faces"], uv, tolerance=2e-3)
    out = np.full((len(uv), 3), np.nan)
    out[b.kept] = np.einsum("ma,mak->mk", b.weights, rollout["x"][k][b.vertices])
    return out


def pair_strain(rollout, k, uv, xyz, rng) -> float:
    """Mean captured / true chord - 1 over random pairs (module docstring), ppm."""
    truth = _truth_at(rollout, k, uv)
    i, j = rng.integers(0, len(uv), (2, PAIRS))
    ok = ((np.linalg.norm(uv[i] - uv[j], axis=1) > MIN_UV_DISTANCE)
          & np.isfinite(truth[i, 0]) & np.isfinite(truth[j, 0]))
    i, j = i[ok], j[ok]
    r = np.linalg.norm(xyz[i] - xyz[j], axis=1) / np.linalg.norm(truth[i] - truth[j], axis=1) - 1
    med = np.median(r)
    return float(np.mean(r[np.abs(r - med) < 4 * 1.4826 * np.median(np.abs(r - med))]) * 1e6)


def edge_flattening(disparity, truth, mask) -> float:
    """Slope of the disparity error against the true outward disparity slope within EDGE px of
    the mask's edge (module docstring)."""
    from scipy import ndimage

    dist, (iy, ix) = ndimage.distance_transform_edt(mask, return_indices=True)
    ys, xs = np.mgrid[: mask.shape[0], : mask.shape[1]]
    oy, ox = iy - ys, ix - xs
    gy, gx = np.gradient(truth)
    outward = (gy * oy + gx * ox) / np.maximum(np.hypot(oy, ox), 1)
    s = mask & (dist <= EDGE) & np.isfinite(disparity) & np.isfinite(outward)
    return float(np.polyfit(outward[s], (disparity - truth)[s], 1)[0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.capture_strain", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="results/demo/data", help="the synthetic capture folder")
    ap.add_argument("--capture", help="capture.run's output folder (default DATA/capture_out)")
    ap.add_argument("--json", default="results/bench/capture_strain.json")
    a = ap.parse_args(argv)

    from capture.geodesic import sample_points
    from capture.rig import load_rig

    data = Path(a.data)
    cap = dict(np.load(Path(a.capture or data / "capture_out") / "capture.npz"))
    gt, rollout = np.load(data / "ground_truth.npz"), dict(np.load(data / "truth_rollout.npz"))
    centre = load_rig(data / "rig.yaml").cameras[0].centre
    rng = np.random.default_rng(0)
    rows = []
    print("frame  features  pair strain ppm (3D alone, uv alone)  dense ppm  depth ppm  disparity px (raw)  edge")
    for kk, k in enumerate(int(n) for n in cap["frame_numbers"]):
        sel = cap["feat_frame"] == kk
        pix, uv, xyz = cap["feat_pixel"][sel], cap["feat_uv"][sel].astype(float), cap["feat_xyz"][sel].astype(float)
        uv3 = np.concatenate([gt["uv"][k], np.zeros(gt["uv"][k].shape[:2] + (1,))], -1).astype(float)
        true_uv = sample_points(uv3, pix)[:, :2]
        true_xyz = sample_points(gt["points"][k].astype(float), pix)
        ok = np.isfinite(true_uv).all(1) & np.isfinite(true_xyz).all(1) & np.isfinite(xyz).all(1)
        pix, uv, xyz, true_uv, true_xyz = pix[ok], uv[ok], xyz[ok], true_uv[ok], true_xyz[ok]
        ray = true_xyz - centre
        dist = np.linalg.norm(ray, axis=1)
        depth = np.sum((xyz - true_xyz) * ray, axis=1) / dist ** 2
        duv, dxyz = cap["uv"][kk].reshape(-1, 2).astype(float), cap["points"][kk].reshape(-1, 3).astype(float)
        dense = np.flatnonzero(np.isfinite(duv).all(1) & np.isfinite(dxyz).all(1))
        dense = dense[rng.permutation(len(dense))[:DENSE]]
        g = gt["disparity"][k].astype(float)
        m = cap["mask"][kk] & np.isfinite(g)
        row = {"frame": k, "features": int(len(uv)),
               "pair_ppm": pair_strain(rollout, k, uv, xyz, rng),
               "pair_3d_alone_ppm": pair_strain(rollout, k, true_uv, xyz, rng),
               "pair_uv_alone_ppm": pair_strain(rollout, k, uv, true_xyz, rng),
               "dense_pair_ppm": pair_strain(rollout, k, duv[dense], dxyz[dense], rng),
               "depth_ppm": float(np.mean(depth) * 1e6),
               "disparity_px": float(np.nanmean((cap["disparity"][kk] - g)[m])),
               "disparity_raw_px": float(np.nanmean((cap["disparity_raw"][kk] - g)[m])),
               "edge_flattening": edge_flattening(cap["disparity"][kk].astype(float), g, m)}
        rows.append(row)
        print(f"{k:5d} {row['features']:9d}  {row['pair_ppm']:+7.0f} ({row['pair_3d_alone_ppm']:+6.0f}, "
              f"{row['pair_uv_alone_ppm']:+6.0f})  {row['dense_pair_ppm']:+12.0f}  {row['depth_ppm']:+9.0f}  "
              f"{row['disparity_px']:+.4f} ({row['disparity_raw_px']:+.4f})  {row['edge_flattening']:+.2f}")
    mean = {key: float(np.mean([r[key] for r in rows])) for key in rows[0] if key not in ("frame", "features")}
    print("mean " + ", ".join(f"{key} {v:+.4g}" for key, v in mean.items()))
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    from clothjax import atomic  # the package is imported after JAX is set up
    atomic.write_json(a.json, {"data": str(data), "frames": rows, "mean": mean})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
