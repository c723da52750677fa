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
from fitting.report.animation import write_animation


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def _animation_frames(scene: Scene, problem: Problem, xs: np.ndarray, err_mm: np.ndarray | None) -> list:
    """Per fitted frame: its number, the simulated x, the captured features (their residuals in
    mm where the features term is fitted, the frame's raw features otherwise)."""
    frames = []
    ordinal = np.asarray(problem.features.ordinal) if err_mm is not None else None
    for k, f in enumerate(scene.fitted_frames):
        if err_mm is not None:
            sel = ordinal == k
            frames.append((f.number, xs[scene.frame_index[k]], np.asarray(problem.features.target)[sel], err_mm[sel]))
        else:
            frames.append((f.number, xs[scene.frame_index[k]], f.feat_xyz, np.zeros(0)))
    return frames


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
    err_mm = None
    if problem.use[0]:
        e = np.asarray(problem.errors(jnp.asarray(xs), jnp.asarray(best.final.theta))["features"])
        err_mm = np.linalg.norm(e, axis=1) * 1e3
        figures.uv_residuals(out / "uv_residuals.png", np.asarray(problem.features.uv),
                             err_mm, scene.cfg.cloth.size, scene.cfg.cloth.uv_origin)
    write_animation(out / "fit.gif", _animation_frames(scene, problem, xs, err_mm), np.asarray(scene.mesh.faces))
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
              "| constant | value | standard error | relative SE | 95 % interval | verdict | change at h/2 |",
              "|---|---|---|---|---|---|---|"]
    for name, c in doc["constants"].items():
        lo, hi = c["interval_95"]
        h2 = c.get("change_at_h2")
        h2 = "" if "h_verdict" not in c else (c["h_verdict"] if h2 is None else
                                               f"{h2:+.2%}" + ("; **not converged in h**" if c["h_verdict"] ==
                                                               "not converged in h" else ""))
        lines.append(f"| {name} | {_fmt(c['value'])} | {_fmt(c['se'])} | {c['relative_se']:.2%} | "
                     f"[{_fmt(lo)}, {_fmt(hi)}] | {c['verdict']}"
                     + (f"; **at its {c['at_bound']} bound**" if c.get("at_bound") else "") + f" | {h2} |")
    if "discretisation_check" in doc:
        lines += ["", f"*Change at h/2*: one Gauss–Newton step from the fit with the simulator at dt = "
                  f"{doc['discretisation_check']['dt']:.4g} s (relative for log constants). Where it exceeds "
                  "the standard error the constant is *not converged in h*: its value depends on the timestep "
                  "more than the data pin it; refit at a smaller dt."]
    cal = doc.get("capture_calibration")
    if cal:
        lines += ["", f"Capture calibration (fitted with the constants, profiled out of their intervals): scale "
                  f"error {cal['scale_ppm']:+.0f} ± {cal['scale_ppm_se']:.0f} ppm, offset "
                  + ", ".join(f"{v:+.2f} ± {e:.2f}" for v, e in zip(cal["offset_mm"], cal["offset_mm_se"])) + " mm."]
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
    how = ("a frame-block sandwich (errors may be correlated within a frame; the Gauss–Newton SE, which "
           "assumes independent residuals, is in fit.json beside it)" if doc.get("intervals") == "sandwich" else
           "Gauss–Newton's, s²(JᵀJ)⁻¹, which assumes independent residuals")
    lines += ["", f"Standard errors and intervals are {how}, {noise} "
              + (f"{doc['intervals_note'][0].upper()}{doc['intervals_note'][1:]}. " if doc.get("intervals_note") else "")
              + "A constant is \"not determined\" where its 95 % interval spans more than a factor of 2 or it "
              "sits on a bound. Intervals are for the model as simulated (this dt and integrator): damping "
              "constants absorb the integrator's numerical damping, and a bias of the capture or of the placed "
              "initial state is not in them."]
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
    starts = doc["optimiser"]["starts"]
    if len(starts) > 1:
        lines += ["", "Every start's end (the basin kept is the lowest final loss):", "",
                  "| start | final loss | result | kept |", "|---|---|---|---|"]
        for st in sorted(starts, key=lambda st: (st["final_loss"] is None, st["final_loss"] or 0.0)):
            last = st["stages"][-1] if st["stages"] else {}
            loss = "—" if st["final_loss"] is None else f"{st['final_loss']:.6g}"
            lines.append(f"| {st['start']} | {loss} | {last.get('code', '—')} | "
                         f"{'**yes**' if st['start'] == doc['optimiser']['best_start'] else ''} |")
    lines += ["", "![loss](loss.png)", "", "![parameter paths](parameters.png)", "",
              "## Fitted cloth and captured points", "", "![fitted rollout over the captured points](fit.gif)", "",
              "![overlay](overlay.png)", ""]
    if problem.use[0]:
        lines += ["![feature residuals on the flat cloth](uv_residuals.png)", ""]
    if doc["constants"]:
        lines += ["## Correlation", "", "![correlation](correlation.png)", ""]
    write_text(out / "report.md", "\n".join(lines) + "\n")
