"""Small synthetic captures with known constants, shared by the fitting tests."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import yaml

from fitting.synthetic.truth import TruthConfig, write_synthetic

SIZE = 0.4
SEVEN = ("k_stretch", "k_shear", "k_bend", "d_stretch", "d_shear", "d_bend", "k_drag")

SWING_TRUTH = {
    "name": "tiny-swing",
    "cloth": {"size": [SIZE, SIZE], "patches": [4, 4]},
    "scene": {"gravity": [0, 9.81, 0], "handles": [{"uv": [0, 0], "fixed": True}, {"uv": [SIZE, 0], "fixed": True}]},
    # tilted 60° from the vertical, towards +z, and released
    "placement": {"origin": [-0.2, -0.2, 1.5], "u_axis": [1, 0, 0], "v_axis": [0, 0.5, 0.8660254]},
    "simulation": {"dt": 0.005, "cg_tol": 1e-10},
    "frames": {"count": 9, "fps": 40},
    "features": {"per_frame": 60, "noise_mm": 0.0, "seed": 0},
    "dense": {"grid": [12, 12], "noise_mm": 0.0},
}


def truth_config(**changes) -> TruthConfig:
    d = copy.deepcopy(SWING_TRUTH)
    for k, v in changes.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            d[k].update(v)
        else:
            d[k] = v
    return TruthConfig.model_validate(d)


def make_capture(folder: Path, **changes) -> Path:
    """Write the tiny swinging cloth's sampled capture into ``folder``; returns it."""
    write_synthetic(truth_config(**changes), folder, progress=False)
    return folder


def fabric(capture: Path, **fit) -> dict:
    """A fabric.yaml mapping for the tiny swing (fit section overrides in ``fit``; the
    discretisation check off unless ``fit`` turns it on)."""
    d = {"name": "tiny", "capture": {"path": str(capture / "capture_out")},
         "cloth": {"size": [SIZE, SIZE], "patches": [4, 4]},
         "scene": copy.deepcopy(SWING_TRUTH["scene"]),
         "simulation": {"dt": 0.005, "cg_tol": 1e-10}}
    d["fit"] = {"discretisation_check": False, **fit}   # one Jacobian at dt/2 more per fit: tested on its own
    return d


def write_fabric(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def off_by_three() -> dict:
    """Each of the seven constants 3x off the Table 3.1 truth, alternately up and down."""
    truth = {"k_stretch": 100.0, "k_shear": 10.0, "k_bend": 1e-5, "d_stretch": 20.0, "d_shear": 2.0,
             "d_bend": 2e-6, "k_drag": 0.1}
    return {k: {"init": float(v * (3.0 if i % 2 == 0 else 1 / 3))} for i, (k, v) in enumerate(truth.items())}


def truth_values() -> np.ndarray:
    return np.array([100.0, 10.0, 1e-5, 20.0, 2.0, 2e-6, 0.1])
