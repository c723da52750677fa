"""What a finished fit writes: ``fit.json``, ``report.md`` with its figures, the fitted rollout
(``rollout.npz`` and OBJ frames with ``vt``). Every file is written atomically."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from clothjax.atomic import write_text
from clothjax.export import export_frames

from . import figures
from .config import FitConfig, dump_config
from .optimise import FitRun
from .problem import FreeParameters, Problem
from .scene import Scene


def residual_table(problem: Problem, scene: Scene, xs: np.ndarray) -> dict:
    """Per term: RMS error (mm) over all fitted frames and per fitted frame, and the count."""
    import jax.numpy as jnp

    errs = {k: np.asarray(v) for k, v in problem.errors(jnp.asarray(xs)).items()}
    numbers = [f.number for f in scene.fitted_frames]
    out = {}
    for term, e in errs.items():
        if term == "geometry":
            valid = np.asarray(problem.geometry.valid) > 0
            per = [e[k][valid[k]] for k in range(len(numbers))]
        else:
            ordinal = np.asarray(getattr(problem, term).ordinal)
            per = [e[ordinal == k] for k in range(len(numbers))]
        d = [np.linalg.norm(p, axis=1) * 1e3 for p in per]
        allv = np.concatenate(d) if d else np.zeros(0)
        out[term] = {"rms_mm": float(np.sqrt(np.mean(allv ** 2))) if allv.size else math.nan,
                     "count": int(allv.size),
                     "per_frame_rms_mm": [float(np.sqrt(np.mean(x ** 2))) if x.size else math.nan for x in d],
                     "frames": numbers}
    return out


def fit_json(cfg: FitConfig, scene: Scene, free: FreeParameters, runs: list[FitRun], best: FitRun,
             uncertainty: dict, residuals: dict, rollout_ok: bool) -> dict:
    """The ``fit.json`` document."""
    final = best.final
    converged = all(s.converged for s in best.stages[-1:])
    return {
        "name": cfg.name,
        "configuration": dump_config(cfg),
        "capture": {"path": str(scene.capture.path), "frames": scene.capture.numbers,
                    "skipped_frames": {str(k): v for k, v in scene.capture.skipped.items()}},
        "converged": converged,
        "result": final.code,
        "stop_reason": final.reason,
        "rollout_ok": rollout_ok,
        "constants": uncertainty["constants"],
        "fixed": {k: s.fixed for k, s in cfg.parameter_specs().items() if s.fixed is not None},
        "correlation": {"names": uncertainty["names"], "matrix": uncertainty["correlation"]},
        "information_eigen": uncertainty["information_eigen"],
        "weakest_combination": uncertainty["weakest_combination"],
        "noise_scale_squared": uncertainty["noise_scale_squared"],
        "n_residuals": uncertainty["n_residuals"],
        "condition_number": uncertainty["condition_number"],
        "residuals": residuals,
        "optimiser": {"method": cfg.fit.optimiser.method, "best_start": best.start,
                      "starts": [{"start": r.start, "theta0": r.theta0,
                                  "final_loss": r.final.loss if r.stages else None,
                                  "stages": [s.__dict__ for s in r.stages]} for r in runs],
                      "history": best.history},
        "initial_correction_mm": (np.asarray(final.theta[len(free.names):]).reshape(-1, 3).tolist()
                                  if free.n_correction else None),
    }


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
    lines += ["", "Standard errors are Gauss–Newton's, s²(JᵀJ)⁻¹ at the optimum, with the noise scale s² = "
              f"{doc['noise_scale_squared']:.4g} (in units of each term's noise_mm²) estimated from the "
              f"{doc['n_residuals']} residuals. Intervals are for the model as simulated (this dt and integrator): "
              "damping constants absorb the integrator's numerical damping."]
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


def write_rollout(out: Path, rollout, scene: Scene) -> None:
    """``rollout.npz`` and ``frames/frame_NNNN.obj`` (with the rest (u,v) as ``vt``)."""
    rollout.save(out / "rollout.npz")
    x = np.concatenate([np.asarray(scene.state0.x)[None], np.asarray(rollout.x)])
    export_frames(out / "frames", x, np.asarray(scene.mesh.faces), uv=np.asarray(scene.mesh.uv))


def write_json(path: Path, doc: dict) -> None:
    write_text(path, json.dumps(doc, indent=1, default=_json_default, allow_nan=True))


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o)}")
