"""Stereo front end on real data: Middlebury 2014 "Motorcycle" as shipped by scikit-image.

``skimage.data.stereo_motorcycle()`` returns a rectified (left, right) colour pair and the left
ground-truth disparity (+inf where unknown). scikit-image ships it at 741x500 px (the Middlebury
original is 2964x2000; disparities here are 1/4 of the original's), so the disparity range is
about 0..60 px and no further downsampling is needed; the benchmark runs at the shipped size.

For SAD (cv2.StereoBM, 7x7, the thesis' matcher) and SGBM (cv2.StereoSGBM, 7x7), both quantised to
whole pixels as the thesis' system was, it reports:

* raw: the matcher's output, holes (NaN) counted as errors;
* filled: after ``capture.hole_fill.fill_holes`` over the whole image (thesis §4.1);
* filled + subpixel: then ``capture.subpixel.subpixel_refine`` with delta = 1 px (thesis §4.2);
* rejected + filled + subpixel: ``capture.subpixel.reject_outliers`` first (not in the thesis; the
  capture pipeline's ``--reject-outliers``);
* for reference SGBM with OpenCV's own 1/16-px estimate, raw and filled.

Metrics over pixels with known ground truth: bad-2.0 and bad-0.5 (fraction with |d - gt| above
the threshold, unknown d counted as bad), the fraction of pixels with an estimate, and the mean
absolute error where both are known. Writes ``<out>/stereo_motorcycle.png``.

    python -m benchmarks.stereo_motorcycle [--out results/benchmarks]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from clothjax.atomic import write_figure
from capture.hole_fill import fill_holes
from capture.stereo import compute_disparity
from capture.subpixel import reject_outliers, subpixel_refine


def load_motorcycle():
    """(left, right) (H, W) uint8 grey, gt (H, W) float64 with NaN where unknown."""
    from skimage import data

    try:
        left, right, gt = data.stereo_motorcycle()
    except Exception as exc:  # pooch download needed and not possible offline
        raise FileNotFoundError(
            f"skimage.data.stereo_motorcycle() is not available offline in this install ({exc}); "
            "install scikit-image's data files (the motorcycle_*.png / motorcycle_disp.npz files)"
        ) from exc
    grey = [cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2GRAY) for im in (left, right)]
    gt = np.where(np.isfinite(gt), gt, np.nan).astype(np.float64)
    return grey[0], grey[1], gt


def metrics(d, gt):
    known = np.isfinite(gt)
    err = np.abs(d[known] - gt[known])  # NaN where d is a hole
    has = np.isfinite(err)
    return {
        "bad2": float(np.mean(~(err <= 2.0))),
        "bad05": float(np.mean(~(err <= 0.5))),
        "density": float(np.mean(has)),
        "mae": float(np.mean(err[has])) if has.any() else float("nan"),
    }


def plot(path, left, gt, panels):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(panels) + 2
    cols = 4
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows))
    axes = axes.ravel()
    axes[0].imshow(left, cmap="gray")
    axes[0].set_title("left (reference)")
    vmin, vmax = np.nanpercentile(gt, 1), np.nanpercentile(gt, 99)
    axes[1].imshow(gt, cmap="viridis", vmin=vmin, vmax=vmax)
    axes[1].set_title("ground truth")
    for a, (title, d) in zip(axes[2:], panels):
        a.imshow(d, cmap="viridis", vmin=vmin, vmax=vmax)
        a.set_title(title, fontsize=9)
    for a in axes:
        a.axis("off")
    fig.tight_layout()
    write_figure(path, fig, dpi=90)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/benchmarks")
    ap.add_argument("--num-disparities", type=int, default=64)
    args = ap.parse_args(argv)

    left, right, gt = load_motorcycle()
    print(f"Motorcycle (scikit-image): {left.shape[1]}x{left.shape[0]} px, gt known on {np.isfinite(gt).mean():.1%}, "
          f"gt range {np.nanmin(gt):.1f}..{np.nanmax(gt):.1f} px")
    region = np.ones(left.shape, bool)
    rows, panels = [], []

    def record(name, d, seconds):
        m = metrics(d, gt)
        rows.append((name, m, seconds))
        print(f"{name:34s} bad-2.0 {m['bad2']:6.1%}  bad-0.5 {m['bad05']:6.1%}  density {m['density']:6.1%}  "
              f"MAE {m['mae']:.3f} px  ({seconds:.2f} s)", flush=True)

    for method, integer in (("sad", True), ("sgbm", True), ("sgbm", False)):
        label = f"{method.upper()} 7x7" + ("" if integer else " 1/16px")
        t0 = time.perf_counter()
        d = compute_disparity(left, right, method=method, block_size=7, num_disparities=args.num_disparities,
                              integer=integer)
        record(f"{label} raw", d, time.perf_counter() - t0)
        t0 = time.perf_counter()
        filled = fill_holes(d, region)
        record(f"{label} filled", filled, time.perf_counter() - t0)
        panels.append((f"{label} raw", d))
        if integer:
            t0 = time.perf_counter()
            refined = subpixel_refine(filled, region, delta=1.0)
            record(f"{label} filled + subpixel", refined, time.perf_counter() - t0)
            panels.append((f"{label} filled + subpixel", refined))
            t0 = time.perf_counter()
            refined = subpixel_refine(fill_holes(reject_outliers(d, region), region), region, delta=1.0)
            record(f"{label} rejected + filled + subpixel", refined, time.perf_counter() - t0)
        else:
            panels.append((f"{label} filled", filled))
    path = f"{args.out}/stereo_motorcycle.png"
    plot(path, left, gt, panels)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
