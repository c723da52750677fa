"""Thesis-like capture benchmark: synthetic capture -> capture.run -> capture.evaluate.

python -m benchmarks.capture_pipeline [--frames 20] [--size 1024x768] [--fall-frames 8] [--skip-fall] [--skip-corner]
                                      [--method sad] [--interp geodesic] [--subpixel thesis] [--reject-outliers]
                                      [--out results/capture_pipeline]

Sequence 1 (thesis ch. 6 main dataset): the 63 x 67 cm cloth, ~240k pixels of a 1024 x 768 view,
one corner drawn up over ``--frames`` frames.  Sequence 2 (Fig 6.3): the cloth falls pivoting about a
fixed corner, rendered with motion blur, ``--fall-frames`` frames at 10 Hz ending 0.5 s after release.  Prints the per-frame tables of capture.run, the scores
of capture.evaluate, and a table of the thesis-derived targets.  Counts scale with image area, so
at a reduced ``--size`` the feature-count target is scaled by (W H) / (1024 768) as well (both shown).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from capture import atomic
from capture.evaluate import evaluate, format_summary
from capture.run import RunOptions, run_capture
from capture.synth.__main__ import parse_size
from capture.synth.scene import make_synthetic_capture

THESIS_AREA = 1024 * 768


def targets(summary: dict, report: dict, size) -> list[tuple[str, str, float, bool]]:
    scale = size[0] * size[1] / THESIS_AREA
    per_frame = float(np.median(report["seconds_per_frame"])) if report["seconds_per_frame"] else float("nan")
    need = 2600 * scale
    rows = [
        ("time per frame, s (median)", "<= 5", per_frame, per_frame <= 5),
        (f"verified features / frame", f">= 2600{'' if scale == 1 else f' x {scale:.2f} = {need:.0f}'}",
         summary.get("verified", float("nan")), summary.get("verified", 0) >= need),
        ("verified / detected", ">= 55%", summary.get("verified_share_of_detected", float("nan")),
         summary.get("verified_share_of_detected", 0) >= 0.55),
        ("verified precision (< 2 mm)", ">= 99%", summary["precision"], summary["precision"] >= 0.99),
        ("dense (u,v) RMS, mm", "<= 3", summary["dense_uv_rms_mm"], summary["dense_uv_rms_mm"] <= 3),
        ("visible cloth parameterised", ">= 90%", summary["parameterised_fraction"],
         summary["parameterised_fraction"] >= 0.9),
    ]
    return rows


def format_targets(title: str, rows) -> str:
    lines = [title, f"  {'metric':<30} {'target':<20} {'measured':>10}  result"]
    for name, target, value, ok in rows:
        shown = f"{value:.1%}" if "%" in target else f"{value:.2f}"
        lines.append(f"  {name:<30} {target:<20} {shown:>10}  {'PASS' if ok else 'FAIL'}")
    return "\n".join(lines)


def sequence(name: str, out: Path, *, motion: str, frames: int, size, blur: bool, options: RunOptions,
             start: float = 0.0) -> dict:
    t0 = time.perf_counter()
    folder = make_synthetic_capture(out / f"{name}_capture", motion=motion, frames=frames, size=size, blur=blur,
                                    t0=start)
    synth_s = time.perf_counter() - t0
    run_out = out / f"{name}_out"
    for old in (run_out / "frames").glob("*.npz"):      # a benchmark measures fresh runs
        old.unlink()
    t0 = time.perf_counter()
    report = run_capture(folder, run_out, options)
    run_s = time.perf_counter() - t0
    result = evaluate(run_out, folder)
    print(format_summary(result))
    rows = targets(result["summary"], report, size)
    text = format_targets(f"{name}: {motion} motion, {frames} frames, {size[0]}x{size[1]}, blur={blur} "
                          f"(synth {synth_s:.1f} s, capture.run {run_s:.1f} s)", rows)
    print(text)
    return {"name": name, "motion": motion, "frames": frames, "size": list(size), "blur": blur,
            "synth_seconds": synth_s, "run_seconds": run_s, "summary": result["summary"],
            "seconds_per_frame": report["seconds_per_frame"], "failed_frames": report["failed_frames"],
            "targets": [{"metric": n, "target": t, "value": v, "pass": bool(ok)} for n, t, v, ok in rows],
            "targets_text": text}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.capture_pipeline")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--size", type=parse_size, default=(1024, 768))
    p.add_argument("--fall-frames", type=int, default=8)
    p.add_argument("--skip-fall", action="store_true")
    p.add_argument("--skip-corner", action="store_true")
    p.add_argument("--method", choices=("sad", "sgbm"), default="sad")
    p.add_argument("--interp", choices=("geodesic", "capture_space"), default="geodesic")
    p.add_argument("--subpixel", choices=("thesis", "opencv"), default="thesis")
    p.add_argument("--reject-outliers", action="store_true")
    p.add_argument("--out", default="results/capture_pipeline")
    a = p.parse_args(argv)
    out = Path(a.out)
    opts = RunOptions(method=a.method, interp=a.interp, subpixel=a.subpixel,
                      reject_outliers=a.reject_outliers)
    results = []
    if not a.skip_corner:
        results.append(sequence("corner", out, motion="corner", frames=a.frames, size=a.size, blur=False,
                                options=opts))
    if not a.skip_fall:
        # early in the fall (thesis Fig 6.3): the last frame at 0.5 s, free corner at about 1.1 m/s
        # (2 cm of blur in a 20 ms exposure), the side by the fixed corner nearly still
        results.append(sequence("fall", out, motion="fall", frames=a.fall_frames, size=a.size, blur=True,
                                options=opts, start=max(0.0, 0.5 - (a.fall_frames - 1) / 10.0)))
    print("\n" + "\n\n".join(r["targets_text"] for r in results))
    atomic.write_text(out / "benchmark.json", json.dumps(results, indent=2, default=float))
    print(f"wrote {out / 'benchmark.json'}")


if __name__ == "__main__":
    main()
