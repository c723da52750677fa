"""``report.md`` and its figures: what a person reads first after a fit."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clothjax.atomic import write_text

from fitting.model.parameters import FreeParameters
from fitting.model.problem import Problem
from fitting.model.scene import Scene
from fitting.optimise.results import FitRun
from fitting.report import figures


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def write_report(out: Path, doc: dict, scene: Scene, problem: Problem, free: FreeParameters, best: FitRun,
                 xs: np.ndarray) -> None:
    """Figures and ``report.md`` into ``out``."""
    import jax.numpy as jnp

    figures.loss_curve(out / "loss.png", best.history)
    figures.parameter_paths(out / "parameters.png", best.history, free.names, free.values)
    res = doc["residuals"]
    figures.residual_per_frame(out / "residual_per_frame.png", [f.number for f in scene.fitted_frames],
                               {t: v["per_frame_rms_mm"] for t, v in res.items()})
    fitted = scene.fitted_frames
    picks = sorted({0, len(fitted) // 2, len(fitted) - 1})
    figures.overlay(out / "overlay.png",
                    [(fitted[k].number, xs[scene.frame_index[k]], fitted[k].feat_xyz[::max(1, len(fitted[k].feat_xyz) // 600)])
                     for k in picks], np.asarray(scene.mesh.faces))
    if problem.use[0]:
        e = np.asarray(problem.errors(jnp.asarray(xs))["features"])
        figures.uv_residuals(out / "uv_residuals.png", np.asarray(problem.features.uv),
                             np.linalg.norm(e, axis=1) * 1e3, scene.cfg.cloth.size, scene.cfg.cloth.uv_origin)
    figures.correlation(out / "correlation.png", doc["correlation"]["names"], doc["correlation"]["matrix"])

    lines = [f"# Fit: {doc['name']}", ""]
    if doc["converged"]:
        lines.append(f"**Converged**: {doc['stop_reason']}.")
    else:
        lines.append(f"**NOT CONVERGED**: {doc['stop_reason']}. The values below are where the optimiser stopped.")
    if not doc["rollout_ok"]:
        lines.append("**The fitted rollout failed** (non-finite or a broken-down solve): the values are not usable.")
    lines += ["", f"Capture `{doc['capture']['path']}`, frames {doc['capture']['frames']}"
              + (f"; skipped by capture.run: {doc['capture']['skipped_frames']}" if doc["capture"]["skipped_frames"] else "")
              + ".", "", "```", scene.describe(), "```", "",
              "## Constants", "",
              "| constant | value | standard error | relative SE | 95 % interval | verdict |",
              "|---|---|---|---|---|---|"]
    for name, c in doc["constants"].items():
        lo, hi = c["interval_95"]
        lines.append(f"| {name} | {_fmt(c['value'])} | {_fmt(c['se'])} | {c['relative_se']:.2%} | "
                     f"[{_fmt(lo)}, {_fmt(hi)}] | {c['verdict']}"
                     + (f"; **at its {c['at_bound']} bound**" if c.get("at_bound") else "") + " |")
    bounded = [n for n, c in doc["constants"].items() if c.get("at_bound")]
    if bounded:
        lines += ["", f"{', '.join(bounded)} stopped on a bound of `fit.parameters`: the data may want "
                  "them further out, and their intervals ignore the bound. Widen the bounds, or read the value "
                  "as a limit."]
    if doc["fixed"]:
        lines += ["", "Fixed: " + ", ".join(f"{k} = {_fmt(v)}" for k, v in doc["fixed"].items()) + "."]
    if doc["noise_scale_squared"] is None:
        noise = (f"with s² = 1 (each term's noise_mm taken as its noise): "
                 f"{doc.get('noise_scale_squared_reason', 'no noise scale was estimated')}.")
    else:
        noise = (f"with the noise scale s² = {doc['noise_scale_squared']:.4g} (in units of each term's noise_mm²) "
                 f"estimated from the {doc['n_residuals']} residuals.")
    lines += ["", "Standard errors are Gauss–Newton's, s²(JᵀJ)⁻¹ at the optimum, " + noise + " Intervals are for "
              "the model as simulated (this dt and integrator): damping constants absorb the integrator's "
              "numerical damping."]
    for note in doc.get("capture", {}).get("notes", []):
        lines += ["", f"**Capture:** {note}"]
    if doc["weakest_combination"]:
        eig = doc["information_eigen"]
        lines += ["", f"Weakest-determined combination (smallest eigenvalue {eig[0]['eigenvalue']:.3g} of the "
                  f"information matrix, condition number {doc['condition_number']:.3g}): "
                  f"`{doc['weakest_combination']}`."]
    lines += ["", "## Residuals", "", "| term | RMS (mm) | observations |", "|---|---|---|"]
    for t, v in res.items():
        lines.append(f"| {t} | {v['rms_mm']:.3f} | {v['count']} |")
    lines += ["", "![residual per frame](residual_per_frame.png)", "", "## Optimiser", "",
              f"{doc['optimiser']['method']}, best of {len(doc['optimiser']['starts'])} start(s) "
              f"(start {doc['optimiser']['best_start']}).", "",
              "| window (frames) | steps | accepted | loss | stopped because |", "|---|---|---|---|---|"]
    for s in best.stages:
        lines.append(f"| {s.window} | {s.steps} | {s.accepted} | {s.loss:.4g} | {s.reason} |")
    lines += ["", "![loss](loss.png)", "", "![parameter paths](parameters.png)", "",
              "## Fitted cloth and captured points", "", "![overlay](overlay.png)", ""]
    if problem.use[0]:
        lines += ["![feature residuals on the flat cloth](uv_residuals.png)", ""]
    if doc["constants"]:
        lines += ["## Correlation", "", "![correlation](correlation.png)", ""]
    write_text(out / "report.md", "\n".join(lines) + "\n")
