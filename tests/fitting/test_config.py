"""fabric.yaml validation: every bad input names the file, the key and what was expected."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.model.capture_data import load_capture_data
from fitting.config import ConfigError, load_config
from fitting.pipeline import prepare
from fitting.run import main

from .synthetic_scenes import fabric, write_fabric


def _error(tmp_path, data, name="fabric.yaml") -> str:
    path = write_fabric(tmp_path / name, data)
    with pytest.raises(ConfigError) as exc:
        prepare(load_config(path))
    return str(exc.value)


def test_unknown_key_is_named_with_its_path(tmp_path, swing_capture):
    d = fabric(swing_capture)
    d["cloth"]["colour"] = "red"
    msg = _error(tmp_path, d)
    assert "fabric.yaml" in msg and "cloth.colour" in msg and "Extra inputs" in msg


def test_wrong_type_and_negative_density(tmp_path, swing_capture):
    d = fabric(swing_capture)
    d["cloth"]["patches"] = ["four", 4]
    d["cloth"]["density"] = -0.1
    msg = _error(tmp_path, d)
    assert "cloth.patches.0" in msg and "integer" in msg
    assert "cloth.density" in msg and "greater than 0" in msg


def test_bad_parameter_entries(tmp_path, swing_capture):
    d = fabric(swing_capture, parameters={"k_strech": {"init": 1.0}})
    assert "fit.parameters" in _error(tmp_path, d) and "k_strech" in _error(tmp_path, d)
    d = fabric(swing_capture, parameters={"k_bend": {"init": 1e-5, "bounds": [1e-4, 1e-3]}})
    assert "fit.parameters.k_bend" in _error(tmp_path, d) and "outside bounds" in _error(tmp_path, d)
    d = fabric(swing_capture, parameters={"k_bend": {"init": -1.0}})
    assert "fit.parameters.k_bend.init" in _error(tmp_path, d)


def test_frame_the_capture_lacks(tmp_path, swing_capture):
    d = fabric(swing_capture)
    d["capture"]["frames"] = [0, 1, 2, 40]
    msg = _error(tmp_path, d)
    assert "capture.frames" in msg and "[40]" in msg and "0..8" in msg


def test_handle_off_the_cloth(tmp_path, swing_capture):
    d = fabric(swing_capture)
    d["scene"]["handles"].append({"uv": [0.9, 0.1], "fixed": True})
    msg = _error(tmp_path, d)
    assert "scene.handles[2].uv" in msg and "off the cloth" in msg


def test_handle_needs_one_way_of_holding(tmp_path, swing_capture):
    d = fabric(swing_capture)
    d["scene"]["handles"] = [{"uv": [0, 0], "fixed": True, "follow": "capture"}]
    msg = _error(tmp_path, d)
    assert "scene.handles.0" in msg and "exactly one of 'fixed: true'" in msg


def test_capture_missing_or_lacking_keys(tmp_path, swing_capture):
    d = fabric(swing_capture)
    d["capture"]["path"] = str(tmp_path / "nowhere")
    assert "capture.path" in _error(tmp_path, d) and "not found" in _error(tmp_path, d)
    with np.load(swing_capture / "capture_out" / "capture.npz") as z:
        data = {k: z[k] for k in z.files if k != "feat_xyz"}
    np.savez(tmp_path / "capture.npz", **data)
    d["capture"]["path"] = str(tmp_path / "capture.npz")
    msg = _error(tmp_path, d)
    assert "capture.npz" in msg and "feat_xyz" in msg


def test_frame_off_the_time_grid(tmp_path, swing_capture):
    d = fabric(swing_capture)
    d["simulation"]["dt"] = 0.004
    msg = _error(tmp_path, d)
    assert "simulation.dt" in msg and "whole number" in msg


def test_newton_keys_reach_the_solver_and_bad_ones_are_named(tmp_path, swing_capture):
    d = fabric(swing_capture)
    d["simulation"].update(integrator="midpoint", newton_iterations=5, newton_tol=1e-9)
    sim = load_config(write_fabric(tmp_path / "fabric.yaml", d)).simulation
    solver = sim.solver()
    assert (solver.integrator, solver.newton_iterations, solver.newton_tol) == ("midpoint", 5, 1e-9)
    for key, bad in (("newton_iterations", -1), ("newton_iterations", 1.5), ("newton_tol", 2.0)):
        d = fabric(swing_capture)
        d["simulation"][key] = bad
        assert f"simulation.{key}" in _error(tmp_path, d)


def test_skipped_frames_are_left_out_and_listed(tmp_path, swing_capture):
    with np.load(swing_capture / "capture_out" / "capture.npz") as z:
        data = {k: z[k] for k in z.files}
    keep = np.array([0, 1, 2, 4, 5, 6, 7, 8])            # frame 3 was skipped by capture.run
    for key in ("points", "uv", "mask", "disparity_raw", "disparity", "frame_numbers", "frame_times",
                "count_visible_area", "count_initial", "count_matched", "count_verified"):
        data[key] = data[key][keep]
    sel = data["feat_frame"] != 3
    for key in ("feat_pixel", "feat_uv", "feat_xyz", "feat_seed_group"):
        data[key] = data[key][sel]
    ff = data["feat_frame"][sel]
    data["feat_frame"] = ff - (ff > 3)
    data["failed_frames"] = np.array([3])
    data["failed_reasons"] = np.array(["frames/cam0/003.png: LinAlgError in stage 'verification'"])
    np.savez(tmp_path / "capture.npz", **data)
    d = fabric(swing_capture)
    d["capture"] = {"path": str(tmp_path / "capture.npz"), "frames": "all"}
    cfg = load_config(write_fabric(tmp_path / "fabric.yaml", d))
    cap = load_capture_data(cfg.capture, cfg.capture_path)
    assert cap.numbers == [0, 1, 2, 4, 5, 6, 7, 8] and list(cap.skipped) == [3]
    _, scene, _, problem, _ = prepare(cfg)
    # the rollout still steps through frame 3's time; its residuals are simply absent
    assert scene.frame_index.tolist() == [0, 1, 3, 4, 5, 6, 7] and scene.n_frames == 8
    assert int(np.asarray(problem.features.frame).max()) == 7


def test_cli_reports_bad_input_without_traceback(tmp_path, swing_capture, capsys):
    d = fabric(swing_capture)
    d["simulation"]["integrator"] = "rk4"
    path = write_fabric(tmp_path / "bad.yaml", d)
    assert main([str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "simulation.integrator" in err and "Traceback" not in err
    assert main([str(tmp_path / "missing.yaml")]) == 2
    assert "not found" in capsys.readouterr().err


def test_dry_run_prints_the_scene(tmp_path, swing_capture, capsys):
    path = write_fabric(tmp_path / "fabric.yaml", fabric(swing_capture))
    assert main([str(path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "--- scene ---" in out and "25 vertices" in out and "k_drag" in out


def test_colliders_and_the_initial_correction_reach_the_scene(tmp_path, swing_capture):
    d = fabric(swing_capture)
    d["scene"]["colliders"] = [{"type": "sphere", "center": [0, 0.3, 1.5], "radius": 0.1, "friction": 0.2,
                                "contact": "smooth", "smoothing": 0.004},
                               {"type": "plane", "point": [0, 0.5, 0], "normal": [0, -1, 0]}]
    d["initial_state"] = {"correction": {"grid": [2, 3]}}
    cfg = load_config(write_fabric(tmp_path / "fabric.yaml", d))
    _, scene, free, problem, _ = prepare(cfg)
    sphere, plane = scene.model.colliders
    assert sphere.contact == "smooth" and float(sphere.smoothing) == 0.004 and float(sphere.friction) == 0.2
    assert plane.contact == "hard"
    assert free.n_correction == 18 and free.size == 25
    theta = free.theta0()
    theta[7:] = np.arange(18.0)                                        # correction coefficients in mm
    x = np.asarray(problem.initial_state(theta).x)
    want = scene.x0 + scene.correction_basis @ (np.arange(18.0).reshape(6, 3) * 1e-3)
    assert np.allclose(x, want) and np.allclose(scene.correction_basis.sum(axis=1), 1.0)
    d["scene"]["colliders"][0]["smoothing"] = -1.0
    assert "scene.colliders.0.sphere.smoothing" in _error(tmp_path, d)
