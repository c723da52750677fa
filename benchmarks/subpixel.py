"""Sub-pixel disparity benchmark (thesis §4.2): accuracy and solver speed.

A smooth disparity surface (20 px + gentle slope + a 4 px sinusoidal bulge) is quantised to whole
pixels and refined with ``capture.subpixel.subpixel_refine``. Reports, per size:

* RMS error vs the true smooth surface before/after refinement, over the whole grid and over the
  interior (8 px border excluded: the free edge of the Laplacian is the weak spot),
* the objective (4.3) reached and the wall and CPU time (medians of ``--repeats`` runs) for
  ``fista`` and ``lsq_linear``.

Writes ``<out>/subpixel.png`` (error maps and a cross-section in the style of thesis Fig. 4.4).

``--frame`` instead times the pipeline's repair stages on one synthetic 1024x768 frame of the
corner-lift sequence (capture.synth, made once under ``<out>/subpixel_frame``): hole fill (§4.1)
and sub-pixel (§4.2), without and with ``capture.subpixel.reject_outliers`` first, medians of
``--repeats`` runs after one warm-up run (jit compilation), the disparity RMS vs the ground truth
before and after, and the objective gap to a tight solve (tol 1e-9).

    python -m benchmarks.subpixel [--sizes 128 256] [--repeats 5] [--lsq-repeats 3] [--lsq-repeats-large 1]
                                [--out results/benchmarks]
    python -m benchmarks.subpixel --frame [--repeats 5] [--out results/benchmarks]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from clothjax.atomic import write_figure
from capture.hole_fill import fill_holes
from capture.subpixel import objective, reject_outliers, subpixel_refine


def smooth_surface(n: int) -> np.ndarray:
    """(n, n) true disparity, pixels."""
    y, x = np.mgrid[0:n, 0:n].astype(np.float64)
    return 20 + 0.03 * x + 0.02 * y + 4 * np.sin(2 * np.pi * x / 180 + 0.3) * np.cos(2 * np.pi * y / 150)


def rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def timed(fn, repeats: int):
    """Run ``fn`` ``repeats`` times; (last result, median wall s, median CPU s, wall times).

    CPU (process) time is reported beside wall time because the benchmark machine may be shared;
    the solvers are single-threaded, so on an idle machine the two agree."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return out, float(np.median(walls)), float(np.median(cpus)), walls


def plot(path, truth, q, refined):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2))
    lim = 0.5
    for a, img, title in ((ax[0], q - truth, "quantised - true"), (ax[1], refined - truth, "refined - true")):
        im = a.imshow(img, cmap="RdBu_r", vmin=-lim, vmax=lim)
        a.set_title(f"{title} (RMS {rms(img):.3f} px)")
        fig.colorbar(im, ax=a, shrink=0.8, label="px")
    row = truth.shape[0] // 2
    ax[2].plot(truth[row], "k-", label="true")
    ax[2].step(np.arange(q.shape[1]), q[row], "b-", where="mid", lw=0.8, label="quantised")
    ax[2].plot(refined[row], "r-", lw=1, label="refined (fista)")
    ax[2].set_xlabel("x, px")
    ax[2].set_ylabel("disparity, px")
    ax[2].set_title(f"row {row} (cf. thesis Fig. 4.4)")
    ax[2].legend()
    fig.tight_layout()
    write_figure(path, fig, dpi=110)


def synthetic_frame(out: Path):
    """(raw integer disparity, cloth mask, true disparity) of frame 0 of a 1024x768 corner-lift capture."""
    from capture.evaluate import read_ground_truth
    from capture.folder import load_capture, read_frame
    from capture.run import CaptureRun, RunOptions
    from capture.mask import cloth_mask
    from capture.stereo import compute_disparity, rectify_images
    from capture.synth.scene import make_synthetic_capture

    folder = out / "subpixel_frame"
    if not (folder / "ground_truth.npz").is_file():
        make_synthetic_capture(folder, motion="corner", frames=1, size=(1024, 768), progress=False)
    cap = load_capture(folder)
    run = CaptureRun(cap, RunOptions())
    ref, other = rectify_images(run.rect, *read_frame(cap, 0)[:2])
    raw = compute_disparity(ref, other, integer=True, **run.stereo_kwargs).astype(np.float64)
    mask = cloth_mask(ref, raw, rect_background=run.rect_background)
    return raw, mask, read_ground_truth(folder)["disparity"][0].astype(np.float64)


def frame_benchmark(out: Path, repeats: int) -> None:
    raw, mask, truth = synthetic_frame(out)
    known = mask & np.isfinite(truth)
    print(f"1024x768 corner-lift frame 0: {int(mask.sum())} cloth pixels, raw coverage "
          f"{np.isfinite(raw[mask]).mean():.1%}, raw RMS {rms((raw - truth)[known & np.isfinite(raw)]):.4f} px")
    print("repair            fill_s  subpixel_s (medians)  RMS filled  RMS after  (raw-valid after)  objective gap  "
          "fine-level iterations")
    for name, first in (("fill", lambda: raw), ("reject+fill", lambda: reject_outliers(raw, mask))):
        subpixel_refine(fill_holes(first(), mask), mask)        # warm-up: jit compilation
        fill_t, sub_t = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            filled = fill_holes(first(), mask)
            t1 = time.perf_counter()
            stats = []
            refined = subpixel_refine(filled, mask, stats=stats)
            fill_t.append(t1 - t0)
            sub_t.append(time.perf_counter() - t1)
        tight = subpixel_refine(filled, mask, tol=1e-9, max_iter=30000)
        f, f_tight = objective(refined, mask), objective(tight, mask)
        print(f"{name:16s}  {np.median(fill_t):6.3f}  {np.median(sub_t):10.3f}            "
              f"{rms((filled - truth)[known]):10.4f}  {rms((refined - truth)[known]):9.4f}  "
              f"{rms((refined - truth)[known & np.isfinite(raw)]):17.4f}  {(f - f_tight) / f_tight:+13.2e}  "
              f"{stats[-1]['iterations']}   (subpixel runs: {', '.join(f'{t:.2f}' for t in sub_t)})", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--repeats", type=int, default=5, help="fista runs per size (median reported)")
    ap.add_argument("--lsq-repeats", type=int, default=3, help="lsq_linear runs for sizes <= 128; 0 skips it")
    ap.add_argument("--lsq-repeats-large", type=int, default=1, help="lsq_linear runs for sizes > 128 (minutes each)")
    ap.add_argument("--out", default="results/benchmarks")
    ap.add_argument("--frame", action="store_true", help="time hole fill + sub-pixel on a synthetic 1024x768 frame")
    args = ap.parse_args(argv)
    if args.frame:
        frame_benchmark(Path(args.out), args.repeats)
        return

    print("size  method      wall_s  cpu_s (medians)  runs  objective     RMS_all  RMS_interior  max|dI|")
    png = f"{args.out}/subpixel.png"
    for n in args.sizes:
        truth = smooth_surface(n)
        q = np.round(truth)
        region = np.ones((n, n), bool)
        inner = (slice(8, -8), slice(8, -8))
        print(f"{n:4d}  quantised   {'':23s}  {'':4s}  {objective(q, region):10.4f}  "
              f"{rms(q - truth):.4f}   {rms((q - truth)[inner]):.4f}")
        results = {}
        lsq_reps = args.lsq_repeats if n <= 128 else args.lsq_repeats_large
        for method, reps in (("fista", args.repeats), ("lsq_linear", lsq_reps)):
            if reps <= 0:
                continue
            out, wall, cpu, times = timed(lambda m=method: subpixel_refine(q, region, method=m), reps)
            results[method] = out
            print(
                f"{n:4d}  {method:10s}  {wall:7.3f} {cpu:7.3f}          {reps:4d}  {objective(out, region):10.4f}  "
                f"{rms(out - truth):.4f}   {rms((out - truth)[inner]):.4f}        {np.max(np.abs(out - q)):.3f}"
                f"   (runs: {', '.join(f'{t:.2f}' for t in times)})",
                flush=True,
            )
            if method == "fista":  # plot now: lsq_linear may take many minutes
                plot(png, truth, q, out)
                print(f"wrote {png} ({n}x{n}, fista)", flush=True)
        if "lsq_linear" in results:
            f_f, f_l = objective(results["fista"], region), objective(results["lsq_linear"], region)
            diff = np.max(np.abs(results["fista"] - results["lsq_linear"]))
            print(f"{n:4d}  fista vs lsq_linear: objective rel. diff {(f_f - f_l) / f_l:+.2e}, max |diff| {diff:.2e} px",
                  flush=True)


if __name__ == "__main__":
    main()
