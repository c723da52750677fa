"""The fit's summary on the terminal: each constant with its SE, interval and verdict."""

from __future__ import annotations

from pathlib import Path


def print_summary(doc: dict, out: Path | None) -> None:
    """Print a ``fit.json`` document's outcome, constants, residuals and weakest combination."""
    print(("converged" if doc["converged"] else "WARNING: NOT CONVERGED") + f": {doc['stop_reason']}")
    for name, c in doc["constants"].items():
        lo, hi = c["interval_95"]
        bound = f"; AT ITS {c['at_bound'].upper()} BOUND" if c.get("at_bound") else ""
        lo, hi = (float("nan") if v is None else v for v in (lo, hi))
        h2 = c.get("change_at_h2")
        h = f"; change at h/2 {h2:+.1%}" if h2 is not None else ""
        h += "; NOT CONVERGED IN h" if c.get("h_verdict") == "not converged in h" else ""
        print(f"  {name:10s} {c['value']:.5g} ± {c['se']:.3g}  (95 %: {lo:.4g} .. {hi:.4g}; {c['verdict']}{bound}{h})")
    cal = doc.get("capture_calibration")
    if cal:
        print(f"  capture scale error {cal['scale_ppm']:+.0f} ± {cal['scale_ppm_se']:.0f} ppm, offset "
              + ", ".join(f"{v:+.2f}" for v in cal["offset_mm"]) + " mm")
    for t, v in doc["residuals"].items():
        print(f"  residual {t}: {v['rms_mm']:.3f} mm RMS over {v['count']} observations")
    if doc["weakest_combination"]:
        print(f"  weakest-determined combination: {doc['weakest_combination']}")
    if doc.get("noise_scale_squared_reason"):
        print(f"warning: {doc['noise_scale_squared_reason']}")
    for note in doc.get("capture", {}).get("notes", []):
        print(f"warning: {note}")
    if out is not None:
        print(f"wrote {out}/fit.json, report.md, rollout.npz, frames/")
