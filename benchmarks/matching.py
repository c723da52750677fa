"""Benchmark of the §5 matching pipeline on a synthetic frame with exact (u, v).

Stages timed (median of --repeats runs): reference SIFT (with oblique and scaled views), capture SIFT,
seed-and-grow, verification, parameterisation (geodesic and capture-space).  Counts:
detected / matched / verified features (cf. thesis Table 6.1) and precision (fraction of
matches within 2 mm of the exact (u, v)); dense (u, v) RMS error of both interpolations.
Writes matching.png (features, error maps, checkerboards) and fig5_7.png (sparse features on a
tilted cylinder, capture-space vs geodesic interpolation) to --out.

    python -m benchmarks.matching [--size 1024x768] [--repeats 3] [--out results/matching]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from capture.features import detect_capture_features, detect_reference_features  # noqa: E402
from capture.parameterise import parameterise  # noqa: E402
from capture.seed_and_grow import seed_and_grow  # noqa: E402
from capture.verification import verify  # noqa: E402
from tests.capture.match_fixtures import make_frame  # noqa: E402


def _timed(fn):
    """(result, (wall seconds, CPU seconds of this process))."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, (time.perf_counter() - t, time.process_time() - c)


def run_once(frame):
    f = frame
    times = {}
    ref, times["reference SIFT (7 views)"] = _timed(lambda: detect_reference_features(f.reference))
    cap, times["capture SIFT"] = _timed(lambda: detect_capture_features(f.image, f.mask))
    m, times["seed-and-grow"] = _timed(lambda: seed_and_grow(
        cap, ref, f.points, f.mask, metres_per_pixel=f.metres_per_pixel))
    keep, times["verification"] = _timed(lambda: verify(
        m, f.points, metres_per_pixel=f.metres_per_pixel))
    v = m.subset(keep)
    geo, times["parameterise geodesic"] = _timed(lambda: parameterise(
        v.cap_xy, v.uv, f.points, f.mask, method="geodesic"))
    capsp, times["parameterise capture-space"] = _timed(lambda: parameterise(
        v.cap_xy, v.uv, f.points, f.mask, method="capture_space"))
    return times, dict(ref=ref, cap=cap, matches=m, keep=keep, geo=geo, capsp=capsp)


def _save_png(fig, path):
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=os.path.dirname(path))
    os.close(fd)
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def _checker(uv: np.ndarray, square_m: float = 0.02) -> np.ndarray:
    """(H, W) checkerboard of the parameterisation, NaN where uv is unknown."""
    k = np.floor(uv / square_m)
    c = ((k[..., 0] + k[..., 1]) % 2).astype(float)
    c[~np.isfinite(uv[..., 0])] = np.nan
    return c


def figure(frame, r, path):
    """Top: features and |uv error| maps; bottom: checkerboard textures (cf. Fig. 5.7)."""
    f = frame
    m, keep = r["matches"], r["keep"]
    fig, ax = plt.subplots(2, 3, figsize=(16, 9))
    ax[0, 0].imshow(f.image, cmap="gray")
    ax[0, 0].scatter(r["cap"].xy[:, 0], r["cap"].xy[:, 1], s=2, c="0.6", label="detected")
    ax[0, 0].scatter(m.cap_xy[~keep, 0], m.cap_xy[~keep, 1], s=6, c="r", label="rejected")
    ax[0, 0].scatter(m.cap_xy[keep, 0], m.cap_xy[keep, 1], s=3, c="lime", label="verified")
    ax[0, 0].legend(loc="lower right", fontsize=7, markerscale=3)
    ax[0, 0].set_title(f"{len(r['cap'])} detected, {len(m)} matched, {keep.sum()} verified")
    truth = _checker(f.uv)
    ax[1, 0].imshow(truth, cmap="gray", interpolation="nearest")
    ax[1, 0].set_title("exact (u, v), 2 cm checkerboard")
    for col, key, name in ((1, "capsp", "capture-space"), (2, "geo", "geodesic (§5.4)")):
        e = np.linalg.norm(r[key] - f.uv, axis=2) * 1000
        im = ax[0, col].imshow(e, vmin=0, vmax=3.0, cmap="magma")
        ax[0, col].set_title(f"|uv error| mm, {name}: RMS {np.sqrt(np.nanmean(e ** 2)):.2f}")
        fig.colorbar(im, ax=ax[0, col], fraction=0.035)
        ax[1, col].imshow(_checker(r[key]), cmap="gray", interpolation="nearest")
        ax[1, col].set_title(f"{name} interpolation, checkerboard")
    for a in ax.ravel():
        a.set_axis_off()
    fig.tight_layout()
    _save_png(fig, path)
    plt.close(fig)


def figure_5_7(path, n_features: int = 60) -> tuple[float, float]:
    """Sparse exact features on a tilted cylinder: capture-space vs geodesic interpolation.

    Returns the dense uv RMS errors (mm) of (capture-space, geodesic) and writes the figure.
    """
    f = make_frame("cylinder", tilt_deg=40.0, seed=5)
    rng = np.random.default_rng(0)
    ys, xs = np.nonzero(f.mask)
    sel = rng.choice(len(xs), n_features, replace=False)
    xy = np.stack([xs[sel], ys[sel]], 1) + rng.uniform(-0.5, 0.5, (n_features, 2))
    uv = f.uv_at(xy)
    ok = np.isfinite(uv).all(axis=1)
    xy, uv = xy[ok], uv[ok]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.4))
    ax[0].imshow(f.image, cmap="gray")
    ax[0].scatter(xy[:, 0], xy[:, 1], s=10, c="r")
    ax[0].set_title(f"tilted cylinder, {len(xy)} exact features")
    rms = []
    for a, method in zip(ax[1:], ("capture_space", "geodesic")):
        out = parameterise(xy, uv, f.points, f.mask, method=method)
        e = np.linalg.norm(out - f.uv, axis=2) * 1000
        rms.append(float(np.sqrt(np.nanmean(e ** 2))))
        a.imshow(_checker(out, 0.02), cmap="gray", interpolation="nearest")
        a.set_title(f"{method}: uv RMS error {rms[-1]:.2f} mm")
    for a in ax:
        a.set_axis_off()
    fig.tight_layout()
    _save_png(fig, path)
    plt.close(fig)
    return rms[0], rms[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="1024x768", help="capture size WxH (default 1024x768)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scene", default="fold", choices=["flat", "fold", "cylinder", "overhang"])
    p.add_argument("--tilt", type=float, default=35.0, help="sheet tilt, degrees")
    p.add_argument("--out", default="results/matching")
    a = p.parse_args(argv)
    W, H = (int(x) for x in a.size.lower().split("x"))
    s = W / 1024.0
    print(f"rendering synthetic {a.scene} frame {W}x{H}, tilt {a.tilt} deg ...", flush=True)
    frame = make_frame(a.scene, tilt_deg=a.tilt, roll_deg=10.0, size=(W, H),
                       ref_size=(1000, 800), metres_per_pixel=0.0006, focal=1400.0 * s,
                       seed=11)
    all_times = []
    for k in range(a.repeats):
        times, r = run_once(frame)
        all_times.append(times)
        print(f"  run {k + 1}/{a.repeats}: "
              + ", ".join(f"{n} {t[0]:.2f}s" for n, t in times.items()), flush=True)
    m, keep = r["matches"], r["keep"]
    err_m = np.linalg.norm(frame.uv_at(m.cap_xy) - m.uv, axis=1) * 1000
    print(f"\nframe {W}x{H}, cloth pixels {frame.mask.sum()}, reference {frame.reference.shape[1]}x"
          f"{frame.reference.shape[0]}")
    print(f"{'stage':32s} {'wall s':>8s} {'cpu s':>8s}   (medians of {a.repeats} runs)")
    for name in all_times[0]:
        wall = statistics.median(t[name][0] for t in all_times)
        cpu = statistics.median(t[name][1] for t in all_times)
        print(f"{name:32s} {wall:8.3f} {cpu:8.3f}")
    print(f"\nreference features: {len(r['ref'])} (straight view {(r['ref'].view == 0).sum()})")
    print(f"detected (capture): {len(r['cap'])}")
    print(f"matched:            {len(m)} ({len(m) / len(r['cap']):.0%} of detected), "
          f"precision {np.mean(err_m < 2):.3f} within 2 mm, from oblique views "
          f"{np.mean((r['ref'].view[m.ref_index] >= 1) & (r['ref'].view[m.ref_index] <= 4)):.0%}, "
          f"from scaled views {np.mean(r['ref'].view[m.ref_index] >= 5):.0%}, seed groups "
          f"{len(np.unique(m.seed_group))}")
    print(f"verified:           {keep.sum()} ({keep.sum() / len(r['cap']):.0%} of detected), "
          f"precision {np.mean(err_m[keep] < 2):.3f}; rejected {np.sum(~keep)} of which "
          f"{np.sum(~keep & (err_m >= 2))} were > 2 mm wrong")
    for key, name in (("capsp", "capture-space"), ("geo", "geodesic")):
        e = np.linalg.norm(r[key] - frame.uv, axis=2) * 1000
        print(f"dense uv RMS error, {name:14s}: {np.sqrt(np.nanmean(e ** 2)):.3f} mm "
              f"over {np.isfinite(e).sum()} px")
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "matching.png")
    figure(frame, r, path)
    path57 = os.path.join(a.out, "fig5_7.png")
    rms_c, rms_g = figure_5_7(path57)
    print(f"\nFig 5.7 check (tilted cylinder, 60 sparse exact features): dense uv RMS "
          f"capture-space {rms_c:.2f} mm, geodesic {rms_g:.2f} mm")
    print(f"wrote {path} and {path57}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
