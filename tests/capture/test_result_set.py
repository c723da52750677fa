"""capture.run's output folder as one result set: a kill -9 at any moment leaves the previous
complete set or the new one, a rerun gives the uninterrupted result, and stored frames are
reused only while their input files are unchanged."""

import json
import os
import shutil
import signal
import time
import warnings

import cv2
import numpy as np
import pytest

import capture.run as run_mod
from capture.outputs import read_capture
from capture.synth.scene import make_synthetic_capture
from clothjax.output_folder import MARKER
from tests.capture import fake_frames


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return make_synthetic_capture(tmp_path_factory.mktemp("rs") / "cap", motion="fold", frames=2,
                                  size=(64, 48), progress=False)


@pytest.fixture(autouse=True)
def fake(monkeypatch):
    monkeypatch.setattr(run_mod.CaptureRun, "process", fake_frames.fake_process)
    monkeypatch.setattr(fake_frames, "DELAY", 0.0)


def _run(src, out):
    return run_mod.run_capture(src, out, diagnostics=False, progress=False)


def _strict(path):
    def refuse(name):
        raise ValueError(f"{path}: {name} is not strict JSON")
    return json.loads(path.read_text(), parse_constant=refuse)


def _complete_set(out) -> np.ndarray:
    """The points of the complete set at ``out`` (asserting it is one)."""
    assert _strict(out / MARKER)["id"]
    report = _strict(out / "tables" / "run_report.json")
    data = read_capture(out)
    assert report["frames"] == data["frame_numbers"].tolist() == [0, 1]
    return data["points"]


def _change_image(folder):
    p = folder / "frames" / "cam0" / "001.png"
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    img[0, 0] ^= 0xFF
    cv2.imwrite(str(p), img)


def test_changed_image_is_recomputed_and_said(folder, tmp_path, capsys):
    src = tmp_path / "cap"
    shutil.copytree(folder, src)
    first = _run(src, tmp_path / "out")
    assert first["resumed_frames"] == [] and first["notes"] == []
    assert _run(src, tmp_path / "out")["resumed_frames"] == [0, 1]
    _change_image(src)
    again = _run(src, tmp_path / "out")
    assert again["resumed_frames"] == [0]
    assert "frame 1: 001.npz: recomputed, its input files changed" in again["notes"][0]
    assert "frames/cam0/001.png" in again["notes"][0]
    assert "frame 1: 001.npz: recomputed" in _strict(tmp_path / "out" / "tables" / "run_report.json")["notes"][0]


def test_kill_at_any_moment_leaves_one_complete_set(folder, tmp_path):
    src = tmp_path / "cap"
    shutil.copytree(folder, src)
    out = tmp_path / "out"
    _run(src, out)
    previous = _complete_set(out)
    _change_image(src)
    _run(src, tmp_path / "uninterrupted")
    new = _complete_set(tmp_path / "uninterrupted")
    assert not np.array_equal(previous, new)
    fake_frames.DELAY = 0.15
    seen = set()
    for delay in (0.05, 0.15, 0.25, 0.3, 0.35, 0.4, 0.5, 0.7):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")            # JAX's warning about fork and threads
            pid = os.fork()
        if pid == 0:
            try:
                _run(src, out)
            finally:
                os._exit(0)
        time.sleep(delay)
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        points = _complete_set(out)
        same = [np.array_equal(points, previous), np.array_equal(points, new)]
        assert any(same), f"killed after {delay} s: {out} holds neither complete set"
        seen.add(same.index(True))
    fake_frames.DELAY = 0.0
    report = _run(src, out)
    assert np.array_equal(_complete_set(out), new)
    assert 0 in seen                      # some kill landed before the swap
    assert report["frames"] == [0, 1]
