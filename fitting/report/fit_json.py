"""The ``fit.json`` document of a finished fit: constants, uncertainty, residuals, optimiser record."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from clothjax.atomic import write_json as _write_json

from fitting.config import FitConfig, dump_config
from fitting.model.parameters import FreeParameters
from fitting.model.problem import Problem
from fitting.model.scene import Scene
from fitting.optimise.results import FitRun


def residual_table(problem: Problem, scene: Scene, xs: np.ndarray, theta=None) -> dict:
    """Per term: RMS error (mm) over all fitted frames and per fitted frame, and the count
    (captured points in the simulation's frame by θ's calibration nuisances, if any)."""
    import jax.numpy as jnp

    errs = {k: np.asarray(v) for k, v in problem.errors(jnp.asarray(xs), None if theta is None else jnp.asarray(theta)).items()}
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
                    "skipped_frames": {str(k): v for k, v in scene.capture.skipped.items()},
                    "notes": list(getattr(scene.capture, "notes", ()))},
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
        "reduced_chi2": uncertainty["reduced_chi2"],
        "intervals": uncertainty["intervals"],
        "intervals_note": uncertainty["intervals_note"],
        **({"noise_scale_squared_reason": uncertainty["noise_scale_note"]}
           if uncertainty.get("noise_scale_note") else {}),
        "noise_scale_used": uncertainty.get("noise_scale_used", uncertainty["noise_scale_squared"]),
        "n_residuals": uncertainty["n_residuals"],
        "condition_number": uncertainty["condition_number"],
        "residuals": residuals,
        "optimiser": {"method": cfg.fit.optimiser.method, "best_start": best.start,
                      "starts": [{"start": r.start, "theta0": r.theta0,
                                  "final_loss": r.final.loss if r.stages else None,
                                  "stages": [s.__dict__ for s in r.stages]} for r in runs],
                      "history": best.history},
        "initial_correction_mm": (np.asarray(final.theta[free.correction_slice]).reshape(-1, 3).tolist()
                                  if free.n_correction else None),
        "capture_calibration": uncertainty.get("capture_calibration"),
    }


def write_json(path: Path, doc: dict) -> None:
    """``doc`` as strict JSON (non-finite numbers as null, with a ``<key>_reason``), atomically."""
    _write_json(path, doc)


FIT_JSON_KEYS = ("configuration", "converged", "constants", "correlation", "noise_scale_squared", "optimiser")


def read_fit_json(path: Path) -> dict:
    """A ``fit.json`` document (strict JSON; its non-finite numbers put back), checked for the
    keys a posterior reads; raises :class:`~clothjax.errors.FileFormatError` naming the file
    and what is wrong."""
    from clothjax.atomic import read_json
    from clothjax.errors import FileFormatError

    try:
        return read_json(path, what="fit.json", required=FIT_JSON_KEYS, restore=True)
    except FileFormatError as exc:
        raise FileFormatError(f"{exc}; remove it to fit again") from None
