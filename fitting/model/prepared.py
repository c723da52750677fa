"""A configuration made ready to fit: capture → scene → free parameters → problem → windows.

:func:`prepare` is the one place a configuration meets its capture; the fit, the posterior
and the calibration all start from its :class:`Prepared`, so none of them builds it twice.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import NamedTuple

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
    configuration do not fit together (no observation on the cloth, bad windows)."""
    from fitting.model.windows import windows_for

    capture = load_capture_data(cfg.capture, cfg.capture_path)
    scene = build_scene(cfg, capture)
    n_corr = 0 if scene.correction_basis is None else 3 * scene.correction_basis.shape[1]
    free = FreeParameters.from_specs(cfg.parameter_specs(), n_correction=n_corr)
    problem = build_problem(cfg, scene, free, seed=cfg.fit.optimiser.seed)
    if problem.n_residuals == 0:
        raise ConfigError("fit.loss: no observation of any used term lies on the cloth in the fitted frames "
                          "(check cloth.size and uv_origin against the capture's (u,v))")
    try:
        windows = windows_for(cfg.fit.optimiser.windows, len(scene.fitted_frames))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return Prepared(capture, scene, free, problem, windows)


def fingerprint(cfg: FitConfig, capture_file: Path) -> str:
    """SHA-1 of the configuration and the capture file's bytes: what a checkpoint belongs to."""
    h = hashlib.sha1(json.dumps(dump_config(cfg), sort_keys=True, default=str).encode())
    with open(capture_file, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()
