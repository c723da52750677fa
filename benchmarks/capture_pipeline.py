"""Thesis-like capture benchmark: synthetic capture -> capture.run -> capture.evaluate.

python -m benchmarks.capture_pipeline [--frames 20] [--size 1024x768] [--fall-frames 8] [--folds-frames 6]
                                      [--skip corner,fall,folds] [--cameras 2|3] [--temporal]
                                      [--method sad] [--interp geodesic] [--subpixel thesis] [--reject-outliers]
                                      [--reuse] [--out results/capture_pipeline]

Sequence "corner" (thesis ch. 6 main dataset): the 63 x 67 cm cloth, ~240k pixels of a 1024 x 768
view, one corner drawn up over ``--frames`` frames.  "fall" (Fig 6.3): the cloth falls pivoting
about a fixed corner, rendered with motion blur, ``--fall-frames`` frames at 10 Hz from release.
"folds": deep vertical folds lit from one side (shading floor 0.1, valleys at about a tenth of
full brightness) over the dark backdrop, ``--folds-frames`` frames.  Every sequence is rendered
with three cameras (the Digiclops L) and run with all three (capture.run's default for such a
rig); ``--cameras 2`` leaves the third unused.  ``--reuse`` keeps
synthetic folders already written under --out.  Prints the per-frame tables of capture.run, the
scores of capture.evaluate, and each sequence's targets.  Counts scale with image area, so at a
reduced ``--size`` the feature-count target is scaled by (W H) / (1024 768) as well.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from clothjax import atomic
from capture.evaluate import evaluate, format_summary
from capture.run import RunOptions, run_capture
from capture.synth.__main__ import parse_size
from capture.synth.scene import make_synthetic_capture

THESIS_AREA = 1024 * 768
SEQUENCES = ("corner", "fall", "folds")


def targets(name: str, summary: dict, report: dict, size, cameras: int) -> list[tuple[str, str, float, bool]]:
    scale = size[0] * size[1] / THESIS_AREA
    per_frame = float(np.median(report["seconds_per_frame"])) if report["seconds_per_frame"] else float("nan")
    limit = 5.0 if cameras == 2 else 7.0
    g = summary.get
    rows = [(f"time per frame, s (median)", f"<= {limit:g}", per_frame, per_frame <= limit)]
    if name == "corner":
        need = 2600 * scale
        rows += [
            ("verified features / frame", f">= 2600{'' if scale == 1 else f' x {scale:.2f} = {need:.0f}'}",
             g("verified", np.nan), g("verified", 0) >= need),
            ("verified / detected", ">= 55%", g("verified_share_of_detected", np.nan),
             g("verified_share_of_detected", 0) >= 0.55),
            ("verified precision (< 2 mm)", ">= 99%", g("precision", np.nan), g("precision", 0) >= 0.99),
            ("visible cloth parameterised", ">= 90%", g("parameterised_fraction", np.nan),
             g("parameterised_fraction", 0) >= 0.9),
        ]
    if name == "fall":
        rows += [
            ("verified / detected, worst frame", ">= 50%", g("verified_share_of_detected_worst_frame", np.nan),
             g("verified_share_of_detected_worst_frame", 0) >= 0.5),
            ("precision, worst frame", ">= 99%", g("precision_worst_frame", np.nan),
             g("precision_worst_frame", 0) >= 0.99),
        ]
    if name == "folds":
        rows += [("mask recall, worst frame", ">= 98%", g("mask_recall_worst_frame", np.nan),
                  g("mask_recall_worst_frame", 0) >= 0.98)]
    rows.append(("dense (u,v) RMS, mm", "<= 3", g("dense_uv_rms_mm", np.nan), g("dense_uv_rms_mm", np.inf) <= 3))
    return rows


def format_targets(title: str, rows) -> str:
    lines = [title, f"  {'metric':<34} {'target':<20} {'measured':>10}  result"]
    for name, target, value, ok in rows:
        shown = f"{value:.1%}" if "%" in target else f"{value:.2f}"
        lines.append(f"  {name:<34} {target:<20} {shown:>10}  {'PASS' if ok else 'FAIL'}")
    return "\n".join(lines)


SCENES = {   # name -> make_synthetic_capture arguments (frames and t0 filled in by main)
    "corner": {"motion": "corner", "blur": False, "lighting": "front"},
    "fall": {"motion": "fall", "blur": True, "lighting": "front"},
    "folds": {"motion": "folds", "blur": False, "lighting": "side"},
}


def synthesise(name: str, out: Path, *, frames: int, size, reuse: bool) -> tuple[Path, float]:
    """The 3-camera synthetic folder of sequence ``name`` under ``out`` (and seconds spent)."""
    folder = out / f"{name}_capture"
    if reuse and (folder / "ground_truth.npz").is_file():
        return folder, 0.0
    t0 = time.perf_counter()
    make_synthetic_capture(folder, frames=frames, size=size, cameras=3, **SCENES[name])
    return folder, time.perf_counter() - t0


def sequence(name: str, out: Path, *, frames: int, size, options: RunOptions, reuse: bool = False,
             label: str = "") -> dict:
    folder, synth_s = synthesise(name, out, frames=frames, size=size, reuse=reuse)
    run_out = out / f"{name}_out{label}"
    for old in (run_out / "frames").glob("*.npz"):      # a benchmark measures fresh runs
        old.unlink()
    t0 = time.perf_counter()
    report = run_capture(folder, run_out, options)
    run_s = time.perf_counter() - t0
    result = evaluate(run_out, folder)
    print(format_summary(result))
    rows = targets(name, result["summary"], report, size, options.cameras)
    text = format_targets(f"{name}: {frames} frames, {size[0]}x{size[1]}, cameras={options.cameras}, "
                          f"temporal={options.temporal} (synth {synth_s:.1f} s, capture.run {run_s:.1f} s)", rows)
    print(text)
    return {"name": name, "frames": frames, "size": list(size), "options": json.loads(options.signature()),
            "synth_seconds": synth_s, "run_seconds": run_s, "summary": result["summary"],
            "per_frame": result["frames"], "seconds_per_frame": report["seconds_per_frame"],
            "failed_frames": report["failed_frames"], "warnings": report["warnings"],
            "targets": [{"metric": n, "target": t, "value": v, "pass": bool(ok)} for n, t, v, ok in rows],
            "targets_text": text}


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=20, help="corner-lift frames")
    p.add_argument("--fall-frames", type=int, default=8)
    p.add_argument("--folds-frames", type=int, default=6)
    p.add_argument("--size", type=parse_size, default=(1024, 768))
    p.add_argument("--skip", default="", help="comma-separated sequences to leave out: corner,fall,folds")
    p.add_argument("--reuse", action="store_true", help="keep synthetic folders already under --out")


def frames_of(a, name: str) -> int:
    return {"corner": a.frames, "fall": a.fall_frames, "folds": a.folds_frames}[name]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.capture_pipeline")
    add_run_arguments(p)
    p.add_argument("--cameras", type=int, choices=(2, 3), default=3)
    p.add_argument("--temporal", action="store_true")
    p.add_argument("--method", choices=("sad", "sgbm"), default="sad")
    p.add_argument("--interp", choices=("geodesic", "capture_space"), default="geodesic")
    p.add_argument("--subpixel", choices=("thesis", "opencv"), default="thesis")
    p.add_argument("--reject-outliers", action="store_true")
    p.add_argument("--out", default="results/capture_pipeline")
    a = p.parse_args(argv)
    out = Path(a.out)
    opts = RunOptions(method=a.method, interp=a.interp, subpixel=a.subpixel, reject_outliers=a.reject_outliers,
                      cameras=a.cameras, temporal=a.temporal)
    skip = {s for s in a.skip.split(",") if s}
    results = [sequence(name, out, frames=frames_of(a, name), size=a.size, options=opts, reuse=a.reuse)
               for name in SEQUENCES if name not in skip]
    print("\n" + "\n\n".join(r["targets_text"] for r in results))
    atomic.write_json(out / "benchmark.json", results, indent=2)
    print(f"wrote {out / 'benchmark.json'}")


if __name__ == "__main__":
    main()
