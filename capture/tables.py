"""Per-frame tables of a capture run: feature counts (thesis Table 6.1) and stage timings
(Table 6.2), as aligned text, CSV and a JSON run report."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from capture import outputs
from clothjax import atomic

# columns of the Table 6.2-like timing table -> stages summed into them
TIMING_GROUPS = {
    "Stereo": ("read", "rectify", "disparity", "mask"),
    "Hole filling, smoothing": ("hole_fill", "subpixel", "points"),
    "Feature detection": ("features",),
    "Matching": ("matching",),
    "Verification & parameterisation": ("verification", "parameterisation"),
}


def _text_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    line = lambda r: " | ".join(str(x).rjust(w) for x, w in zip(r, widths))   # noqa: E731
    sep = "-+-".join("-" * w for w in widths)
    return "\n".join([line(header), sep] + [line(r) for r in rows])


def _csv(header, rows) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows([header] + rows)
    return buf.getvalue()


MASK_AREA_CHANGE = 0.25   # relative change of the cloth-mask area between stored frames that warns


def mask_area_warnings(frame_numbers, areas, max_change: float = MASK_AREA_CHANGE) -> list[str]:
    """One message per stored frame whose cloth-mask area (pixels) differs from the previous
    stored frame's by more than ``max_change`` of the larger of the two (a mask that lost or
    gained a piece of cloth, or picked up the backdrop)."""
    out = []
    for k in range(1, len(areas)):
        a, b = int(areas[k - 1]), int(areas[k])
        if abs(b - a) > max_change * max(a, b, 1):
            out.append(f"frame {int(frame_numbers[k])}: cloth mask area {b} pixels, {a} in frame "
                       f"{int(frame_numbers[k - 1])} ({(b - a) / max(a, 1):+.0%}); check "
                       f"diagnostics/{int(frame_numbers[k]):03d}_checker.png")
    return out


def write_tables(out: Path, data: dict, *, setup_seconds: float = 0.0, resumed=(), notes=(),
                 final: Path | None = None) -> dict:
    """Table 6.1-like counts and Table 6.2-like timings from an assembled capture dict; written
    to ``out/tables/{counts,timing}.{txt,csv}`` and ``run_report.json`` (strict JSON, with
    ``warnings`` (see ``mask_area_warnings``) and ``notes``: stored frames not reused, and why).
    final: the folder ``out`` becomes when the run's set is swapped in (default ``out``).
    Returns the report."""
    frames = [int(n) for n in data["frame_numbers"]]
    cnt = {k: data[f"count_{k}"] for k in outputs.COUNTS}
    c_header = ["Frame", "Visible area", "Initial features", "Matched features", "Verified features"]
    c_rows = [[n, int(cnt["visible_area"][i]), int(cnt["initial"][i]), int(cnt["matched"][i]),
               int(cnt["verified"][i])] for i, n in enumerate(frames)]
    if frames:
        c_rows.append(["Average"] + [int(round(float(np.mean(cnt[k])))) for k in outputs.COUNTS])
    stage_names = [str(s) for s in data["stage_names"]]
    sec = data["stage_seconds"]
    t_header = ["Frame"] + list(TIMING_GROUPS) + ["Total"]

    def group_times(row):
        g = [sum(float(row[stage_names.index(s)]) for s in stages if s in stage_names)
             for stages in TIMING_GROUPS.values()]
        return g + [sum(g)]

    t_vals = [group_times(sec[i]) for i in range(len(frames))]
    t_rows = [[n] + [f"{v:.2f}" for v in vals] for n, vals in zip(frames, t_vals)]
    if frames:
        t_rows.append(["Average"] + [f"{v:.2f}" for v in np.mean(t_vals, axis=0)])
    tables = out / "tables"
    counts_text = "Per-frame feature counts (cf. thesis Table 6.1)\n" + _text_table(c_header, c_rows)
    timing_text = (f"Per-stage time per frame, seconds (cf. thesis Table 6.2); run setup (rectification, "
                   f"reference features) {setup_seconds:.2f} s\n" + _text_table(t_header, t_rows))
    atomic.write_text(tables / "counts.txt", counts_text + "\n")
    atomic.write_text(tables / "counts.csv", _csv(c_header, c_rows))
    atomic.write_text(tables / "timing.txt", timing_text + "\n")
    atomic.write_text(tables / "timing.csv", _csv(t_header, t_rows))
    report = {
        "frames": frames,
        "resumed_frames": list(resumed),
        "failed_frames": {int(n): str(r) for n, r in zip(data["failed_frames"], data["failed_reasons"])},
        "counts": {k: [int(x) for x in cnt[k]] for k in outputs.COUNTS},
        "stage_seconds": {s: [float(x) for x in sec[:, j]] for j, s in enumerate(stage_names)},
        "setup_seconds": setup_seconds,
        "seconds_per_frame": [v[-1] for v in t_vals],
        "warnings": mask_area_warnings(frames, cnt["visible_area"]),
        "notes": list(notes),
        "capture_npz": str((final or out) / "capture.npz"),
    }
    atomic.write_json(tables / "run_report.json", report, indent=2)
    report["counts_text"], report["timing_text"] = counts_text, timing_text
    return report
