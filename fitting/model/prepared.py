"""A configuration made ready to fit: capture → scene → free parameters → problem → windows.

:func:`prepare` is the one place a configuration meets its capture; the fit, the posterior
and the calibration all start from its :class:`Prepared`, so none of them builds it twice.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import NamedTuple

from clothjax.estimate import RolloutCost, check_fits, rollout_cost

from fitting.config import ConfigError, FitConfig, dump_config
from fitting.model.capture_data import CaptureData, load_capture_data
from fitting.model.parameters import FreeParameters
from fitting.model.problem import Problem, build_problem
from fitting.model.scene import Scene, build_scene


class Prepared(NamedTuple):
    """The capture, the scene, the free parameters θ, the least-squares problem, and the window
    sizes (fitted frames) of the fit's stages; unpacks as that 5-tuple."""

    capture: CaptureData
    scene: Scene
    free: FreeParameters
    problem: Problem
    windows: list[int]


def prepare(cfg: FitConfig) -> Prepared:
    """Load the capture and build everything a fit of ``cfg`` needs; raises
    :class:`~fitting.config.ConfigError` naming the key where the capture and the
    configuration do not fit together (no observation on the cloth, bad windows), and
    :class:`~clothjax.errors.InputError` naming ``cloth.patches`` when the rollout would not fit
    in the free memory (:func:`rollout_estimate`)."""
    from fitting.model.windows import windows_for

    capture = load_capture_data(cfg.capture, cfg.capture_path)
    check_fits(rollout_estimate(cfg, capture), where="cloth.patches")
    scene = build_scene(cfg, capture)
    n_corr = 0 if scene.correction_basis is None else 3 * scene.correction_basis.shape[1]
    free = FreeParameters.from_specs(cfg.parameter_specs(), n_correction=n_corr,
                                     n_calibration=4 if cfg.fit.capture_calibration else 0)
    problem = build_problem(cfg, scene, free, seed=cfg.fit.optimiser.seed)
    if problem.n_residuals == 0:
        raise ConfigError("fit.loss: no observation of any used term lies on the cloth in the fitted frames "
                          "(check cloth.size and uv_origin against the capture's (u,v))")
    try:
        windows = windows_for(cfg.fit.optimiser.windows, len(scene.fitted_frames))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return Prepared(capture, scene, free, problem, windows)


def rollout_estimate(cfg: FitConfig, capture: CaptureData) -> RolloutCost:
    """The fit's rollout cost (clothjax.estimate) from ``cloth.patches``, ``simulation.dt`` and the
    fitted frames' time span, with one forward-mode tangent per free constant (the Jacobian of
    Levenberg–Marquardt), before the mesh or scene is built."""
    nu, nv = cfg.cloth.patches
    span = float(capture.times[-1] - capture.times[0]) if capture.frames else 0.0
    n_free = sum(1 for s in cfg.parameter_specs().values() if s.fixed is None)
    return rollout_cost((nu + 1) * (nv + 1), max(1, int(round(span / cfg.simulation.dt))), len(capture.frames),
                        tangents=n_free)


def fingerprint(cfg: FitConfig, capture_file: Path) -> str:
    """SHA-1 of the configuration and the capture file's bytes: what a checkpoint belongs to."""
    h = hashlib.sha1(json.dumps(dump_config(cfg), sort_keys=True, default=str).encode())
    with open(capture_file, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()
