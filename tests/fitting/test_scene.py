"""Handles that follow the capture: the simulated handle lands on the captured track."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from fitting.config import load_config
from fitting.optimise import rollout_at
from fitting.pipeline import prepare

from .synthetic_scenes import SIZE, fabric, make_capture, write_fabric

STRING = {"uv": [0.0, SIZE], "trajectory": [[0.0, 0, 0, 0], [0.2, 0.05, -0.08, -0.04]]}


def test_capture_following_handle_reproduces_the_track(tmp_path):
    scene_cfg = {"gravity": [0, 9.81, 0],
                 "handles": [{"uv": [0, 0], "fixed": True}, {"uv": [SIZE, 0], "fixed": True}, STRING]}
    # dense data up to the corner: the track is placed from the samples around the handle
    cap = make_capture(tmp_path / "corner", scene=scene_cfg, frames={"count": 6, "fps": 40},
                       features={"per_frame": 400, "noise_mm": 0.0, "seed": 0}, dense={"grid": [40, 40]},
                       placement={"origin": [-0.2, -0.2, 1.5], "u_axis": [1, 0, 0], "v_axis": [0, 1, 0]})
    d = fabric(cap)
    d["scene"]["handles"] = [{"uv": [0, 0], "fixed": True}, {"uv": [SIZE, 0], "fixed": True},
                             {"name": "string", "uv": [0.0, SIZE], "follow": "capture"}]
    cfg = load_config(write_fabric(tmp_path / "fabric.yaml", d))
    _, scene, free, problem, windows = prepare(cfg)
    handle = [h for h in scene.handles if h.name == "string"][0]
    assert handle.hold == "capture" and handle.vertices.tolist() == [20]
    truth = np.load(cap / "truth_rollout.npz")["x"][:, 20]
    keys = np.asarray(scene.control.key_positions)[:, -1]
    # placed from noise-free samples with the handle's smoothing (1e-4: 0.4 mm; the initial
    # state's 1 would leave the pulled corner ~65 mm off: fitting/placement.py)
    assert np.linalg.norm(keys - truth, axis=1).max() < 2e-3
    rollout = rollout_at(problem, jnp.asarray(free.theta0()), jnp.asarray(windows[-1]))
    x = np.asarray(rollout.x)[:, 20]
    assert np.abs(x - keys[1:]).max() < 1e-10                        # lands on the track at the frame times
    assert np.linalg.norm(x[-1] - x[0]) > 0.05
