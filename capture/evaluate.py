"""python -m capture.evaluate <capture_out_dir> <synthetic_folder> [--json PATH]

Scores a capture.run result against the synthetic ground truth (``<synthetic_folder>/ground_truth.npz``):

* counts per frame (visible area, initial, matched, verified features);
* verified-match precision: share of verified features whose (u, v) is within 2 mm of the truth
  at their pixel;
* dense (u, v) RMS error (mm) over pixels where both the run and the truth have (u, v);
* 3D RMS error (mm) of the points map over pixels where both have a point;
* fraction of truly visible cloth pixels (truth tri_id >= 0) that the run parameterised;
* disparity error before repair (raw stereo, where valid) and after hole filling + sub-pixel
  (over the run's cloth mask; also on the raw-valid pixels only, and on the filled holes only):
  RMS and mean absolute, pixels; the share of the mask the raw map covers (the rest are holes);
* cloth-mask recall (share of the truly visible cloth pixels in the mask) and precision;
* (u, v) jitter between consecutive frames: over pixels where the true (u, v) changes by less
  than ``SLOW_UV`` (static or slow cloth), the RMS error of the run's frame-to-frame change;
* the worst frame's precision, verified share of detected features and mask recall.

Writes ``<capture_out_dir>/evaluation.json`` (or --json) and prints a summary.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from clothjax import atomic, npz_check
from clothjax.errors import FileFormatError, OutputError, cli_errors
from clothjax.npz_check import Spec
from clothjax.output_folder import check_output_folder
from capture.outputs import load_npz, read_capture

PRECISION_TOL = 0.002   # metres: a verified feature is correct if its (u, v) is this close to the truth
SLOW_UV = 0.0005        # metres per frame: pixels whose true (u, v) changes less count for the jitter


GROUND_TRUTH = {"uv": Spec(("G", "H", "W", 2), "f"), "points": Spec(("G", "H", "W", 3), "f"),
                "disparity": Spec(("G", "H", "W"), "f"), "tri_id": Spec(("G", "H", "W"), "iu"),
                "frame_numbers": Spec(("G",), "iu")}


def read_ground_truth(folder) -> dict:
    """``<folder>/ground_truth.npz`` (capture.synth), checked: G frames of (H, W) truth maps."""
    path, gt = load_npz(folder, "ground_truth.npz", (), hint=" (write it with python -m capture.synth)")
    npz_check.check_arrays(path, gt, GROUND_TRUTH, what="ground_truth.npz")
    return gt


def sample_truth(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear sample of a (H, W, C) truth map at pixels xy (N, 2); where a bilinear corner is
    NaN (cloth edge) the nearest pixel is used; NaN if that is off the cloth too."""
    H, W = field.shape[:2]
    x = np.clip(xy[:, 0], 0, W - 1)
    y = np.clip(xy[:, 1], 0, H - 1)
    x0 = np.clip(np.floor(x).astype(int), 0, W - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, H - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    bil = ((1 - fx) * (1 - fy) * field[y0, x0] + fx * (1 - fy) * field[y0, x0 + 1]
           + (1 - fx) * fy * field[y0 + 1, x0] + fx * fy * field[y0 + 1, x0 + 1])
    near = field[np.round(y).astype(int), np.round(x).astype(int)]
    return np.where(np.isfinite(bil), bil, near)


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan")


def feature_uv_errors(uv_gt: np.ndarray, xy: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,) metres: |uv - truth| of features at capture pixels xy (N, 2); NaN off the cloth."""
    truth = sample_truth(uv_gt, xy) if len(xy) else np.zeros((0, 2))
    return np.linalg.norm(uv - truth, axis=1)


def dense_uv_errors(uv: np.ndarray, uv_gt: np.ndarray) -> np.ndarray:
    """Metres: |uv - truth| over the pixels where both (H, W, 2) maps are known."""
    both = np.all(np.isfinite(uv), -1) & np.all(np.isfinite(uv_gt), -1)
    return np.linalg.norm(uv[both] - uv_gt[both], axis=1)


def parameterised_fraction(uv: np.ndarray, visible: np.ndarray) -> float:
    """Share of the truly visible cloth pixels that have a (u, v)."""
    return float(np.mean(np.all(np.isfinite(uv[visible]), -1))) if visible.any() else float("nan")


def evaluate_frame(run: dict, k: int, gt: dict, g: int) -> dict:
    """Scores of stored run frame k against truth frame g (see module doc)."""
    tri = gt["tri_id"][g]
    visible = tri >= 0
    uv_gt, pts_gt, d_gt = gt["uv"][g].astype(np.float64), gt["points"][g].astype(np.float64), gt["disparity"][g]
    uv, pts, mask = run["uv"][k].astype(np.float64), run["points"][k].astype(np.float64), run["mask"][k]
    out = {"frame": int(run["frame_numbers"][k]), "visible_pixels_truth": int(visible.sum()),
           "mask_pixels": int(mask.sum())}
    for key in ("visible_area", "initial", "matched", "verified"):
        if f"count_{key}" in run:
            out[key] = int(run[f"count_{key}"][k])

    sel = run["feat_frame"] == k
    fxy, fuv = run["feat_pixel"][sel], run["feat_uv"][sel]
    err = feature_uv_errors(uv_gt, fxy, fuv)
    known = np.isfinite(err)
    out["verified_on_cloth"] = int(known.sum())
    out["precision"] = float(np.mean(err[known] < PRECISION_TOL)) if known.any() else float("nan")
    out["feature_uv_median_mm"] = float(np.median(err[known]) * 1e3) if known.any() else float("nan")

    e_uv = dense_uv_errors(uv, uv_gt)
    out["dense_uv_rms_mm"] = _rms(e_uv) * 1e3
    out["dense_uv_p95_mm"] = float(np.percentile(e_uv, 95) * 1e3) if e_uv.size else float("nan")
    both3 = np.all(np.isfinite(pts), -1) & np.all(np.isfinite(pts_gt), -1)
    out["points_rms_mm"] = _rms(np.linalg.norm(pts[both3] - pts_gt[both3], axis=1)) * 1e3
    out["parameterised_fraction"] = parameterised_fraction(uv, visible)
    out["mask_precision"] = float(np.mean(visible[mask])) if mask.any() else float("nan")
    out["mask_recall"] = float(np.mean(mask[visible])) if visible.any() else float("nan")
    if out.get("initial"):
        out["verified_share_of_detected"] = out["verified"] / out["initial"]

    for name, key, region in (("raw", "disparity_raw", None), ("repaired", "disparity", mask)):
        if key not in run:
            continue
        d = run[key][k].astype(np.float64)
        ok = np.isfinite(d) & np.isfinite(d_gt) & (mask if region is None else region)
        e = d[ok] - d_gt[ok]
        out[f"disparity_{name}_rms_px"] = _rms(e)
        out[f"disparity_{name}_mae_px"] = float(np.mean(np.abs(e))) if e.size else float("nan")
        out[f"disparity_{name}_coverage"] = float(ok.sum() / max(1, int((mask & np.isfinite(d_gt)).sum())))
    if "disparity_raw" in run and "disparity" in run:
        # the repaired map on exactly the pixels where the raw map was valid: before/after on equal footing
        raw, rep = run["disparity_raw"][k].astype(np.float64), run["disparity"][k].astype(np.float64)
        ok = np.isfinite(raw) & np.isfinite(rep) & np.isfinite(d_gt) & mask
        out["disparity_repaired_on_raw_valid_rms_px"] = _rms(rep[ok] - d_gt[ok])
        holes = ~np.isfinite(raw) & np.isfinite(rep) & np.isfinite(d_gt) & mask
        out["disparity_filled_holes_rms_px"] = _rms(rep[holes] - d_gt[holes])
    return out


def uv_jitter(run: dict, k: int, gt: dict, g: int) -> tuple[float, int]:
    """(RMS mm, pixel count): error of the run's (u, v) change from stored frame k - 1 to k,
    over pixels where the true change (truth frames g - 1 to g) is below ``SLOW_UV``."""
    t0, t1 = gt["uv"][g - 1].astype(np.float64), gt["uv"][g].astype(np.float64)
    r0, r1 = run["uv"][k - 1].astype(np.float64), run["uv"][k].astype(np.float64)
    dt, dr = t1 - t0, r1 - r0
    ok = np.all(np.isfinite(dt), -1) & np.all(np.isfinite(dr), -1)
    ok &= np.linalg.norm(np.where(np.isfinite(dt), dt, np.inf), axis=-1) < SLOW_UV
    e = np.linalg.norm(dr[ok] - dt[ok], axis=1)
    return _rms(e) * 1e3, int(ok.sum())


def _mean(rows, key):
    vals = [r[key] for r in rows if key in r and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else float("nan")


def evaluate(capture_out, synthetic_folder) -> dict:
    """Per-frame and overall scores (dict, JSON-ready)."""
    run = read_capture(capture_out)
    gt = read_ground_truth(synthetic_folder)
    gt_index = {int(n): i for i, n in enumerate(gt["frame_numbers"])}
    if run["uv"].shape[1:3] != gt["uv"].shape[1:3]:
        raise FileFormatError(f"{capture_out}: capture grid {run['uv'].shape[1:3]} differs from ground truth grid "
                         f"{gt['uv'].shape[1:3]} of {synthetic_folder}")
    rows = []
    for k, n in enumerate(run["frame_numbers"]):
        if int(n) not in gt_index:
            raise FileFormatError(f"{synthetic_folder}: ground truth has no frame {int(n)}")
        rows.append(evaluate_frame(run, k, gt, gt_index[int(n)]))
        if k > 0 and int(run["frame_numbers"][k - 1]) == int(n) - 1 and int(n) - 1 in gt_index:
            rows[-1]["uv_jitter_mm"], rows[-1]["uv_jitter_pixels"] = uv_jitter(run, k, gt, gt_index[int(n)])
    # precision over all verified features pooled (frames weighted by their feature counts)
    all_err = []
    for k in range(len(run["frame_numbers"])):
        sel = run["feat_frame"] == k
        t = sample_truth(gt["uv"][gt_index[int(run["frame_numbers"][k])]].astype(np.float64), run["feat_pixel"][sel])
        all_err.append(np.linalg.norm(run["feat_uv"][sel] - t, axis=1))
    err = np.concatenate(all_err) if all_err else np.zeros(0)
    err = err[np.isfinite(err)]
    keys = sorted({k for r in rows for k in r if k != "frame"})
    summary = {key: _mean(rows, key) for key in keys}
    for key in ("precision", "verified_share_of_detected", "mask_recall"):
        vals = [r[key] for r in rows if np.isfinite(r.get(key, np.nan))]
        summary[f"{key}_worst_frame"] = float(min(vals)) if vals else float("nan")
    summary["precision"] = float(np.mean(err < PRECISION_TOL)) if err.size else float("nan")
    summary["frames_evaluated"] = len(rows)
    summary["frames_failed"] = [int(x) for x in run.get("failed_frames", [])]
    if "initial" in summary and summary.get("initial"):
        summary["verified_share_of_detected"] = summary["verified"] / summary["initial"]
    return {"summary": summary, "frames": rows, "precision_tolerance_m": PRECISION_TOL,
            "notes": list(run["load_notes"])}


def format_summary(result: dict) -> str:
    s = result["summary"]
    lines = [f"frames evaluated: {s['frames_evaluated']}  failed: {s['frames_failed']}"]
    for key, label, fmt in (
        ("initial", "detected features / frame", "{:.0f}"), ("matched", "matched features / frame", "{:.0f}"),
        ("verified", "verified features / frame", "{:.0f}"),
        ("verified_share_of_detected", "verified / detected", "{:.1%}"),
        ("precision", "verified precision (< 2 mm)", "{:.2%}"),
        ("feature_uv_median_mm", "verified (u,v) median error, mm", "{:.2f}"),
        ("dense_uv_rms_mm", "dense (u,v) RMS, mm", "{:.2f}"), ("points_rms_mm", "3D RMS, mm", "{:.2f}"),
        ("parameterised_fraction", "visible cloth parameterised", "{:.1%}"),
        ("mask_recall_worst_frame", "mask recall, worst frame", "{:.2%}"),
        ("precision_worst_frame", "precision, worst frame", "{:.2%}"),
        ("verified_share_of_detected_worst_frame", "verified / detected, worst frame", "{:.1%}"),
        ("uv_jitter_mm", "(u,v) jitter of slow cloth, mm", "{:.3f}"),
        ("disparity_raw_rms_px", "disparity RMS before repair, px", "{:.3f}"),
        ("disparity_raw_coverage", "raw disparity coverage of mask", "{:.1%}"),
        ("disparity_repaired_on_raw_valid_rms_px", "  after repair, same pixels, px", "{:.3f}"),
        ("disparity_filled_holes_rms_px", "  after repair, filled holes, px", "{:.3f}"),
        ("disparity_repaired_rms_px", "disparity RMS after repair (mask), px", "{:.3f}")):
        if key in s:
            lines.append(f"  {label:<40} {fmt.format(s[key])}")
    return "\n".join(lines)


def _main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m capture.evaluate", description="Score a capture.run output "
                                "against a synthetic capture's ground truth.")
    p.add_argument("capture_out", help="capture.run output folder (with capture.npz)")
    p.add_argument("synthetic_folder", help="synthetic capture folder (with ground_truth.npz)")
    p.add_argument("--json", help="where to write the scores (default <capture_out>/evaluation.json)")
    p.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    a = p.parse_args(argv)
    out = Path(a.json) if a.json else Path(a.capture_out) / "evaluation.json"
    if out.is_dir():
        raise OutputError(f"--json {out}: is a folder, expected a file name")
    check_output_folder(out.parent)
    result = evaluate(a.capture_out, a.synthetic_folder)
    for note in result["notes"]:
        print(f"warning: {note}")
    try:
        atomic.write_json(out, result, indent=2)
    except OSError as exc:
        raise OutputError(f"{out}: cannot write the scores ({exc.strerror or exc})") from exc
    print(format_summary(result))
    print(f"wrote {out}")
    return 0


def main(argv=None) -> int:
    """The command line; an input error is ``error: …`` and exit 2 (``--debug``: its traceback)."""
    return cli_errors(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
