"""The capture-calibration nuisances: a capture whose size is off is not read as stiffness."""

import shutil

import numpy as np

from fitting.config import load_config
from fitting.pipeline import fit

from .synthetic_scenes import SEVEN, fabric, truth_values, write_fabric


def _scaled_capture(src, dst, scale: float, offset_m):
    """A copy of the capture folder ``src`` whose features and dense points are scaled by
    ``scale`` about their centroid and shifted by ``offset_m``, as a miscalibrated rig gives."""
    shutil.copytree(src, dst)
    path = dst / "capture_out" / "capture.npz"
    d = dict(np.load(path))
    c = d["feat_xyz"].mean(axis=0)
    d["feat_xyz"] = c + scale * (d["feat_xyz"] - c) + offset_m
    d["points"] = (c + scale * (d["points"] - c) + offset_m).astype(d["points"].dtype)
    np.savez(path, **d)
    return dst


def test_a_capture_scaled_by_3_per_mille_is_recalibrated_not_read_as_stiffness(tmp_path, swing_capture):
    """The truth's constants held, the four nuisances fitted: the scale comes back to 1 % of its
    3000 ppm and the residual vanishes (noise-free capture), where without the nuisances the same
    constants leave a residual of millimetres."""
    cap = _scaled_capture(swing_capture, tmp_path / "scaled", 1.003, np.array([1e-3, -2e-3, 0.5e-3]))
    params = {k: {"fixed": float(v)} for k, v in zip(SEVEN, truth_values())}
    base = fabric(cap, parameters=params, optimiser={"windows": "all"})
    plain = fit(load_config(write_fabric(tmp_path / "plain.yaml", base)), progress=False, write=False).doc
    cal = fit(load_config(write_fabric(tmp_path / "cal.yaml", {**base, "fit": {**base["fit"],
                                                                              "capture_calibration": True}})),
              progress=False, write=False).doc
    got = cal["capture_calibration"]
    assert abs(got["scale_ppm"] - 3000.0) < 30.0, got
    assert cal["residuals"]["features"]["rms_mm"] < 0.05 < plain["residuals"]["features"]["rms_mm"]
    assert got["scale_ppm_se"] > 0
