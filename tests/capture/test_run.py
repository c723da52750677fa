"""capture.run end to end on a tiny synthetic capture: outputs, scores, bad frames, restart."""

import csv
import json
import shutil

import cv2
import numpy as np
import pytest
import yaml

import capture.run as run_mod
from capture.evaluate import evaluate
from capture.outputs import read_capture
from capture.run import RunOptions, main as run_main, run_capture
from capture.tables import TIMING_GROUPS
from capture.synth.scene import make_synthetic_capture


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Frames 0, 1: cloth; frame 2: no cloth (background images); frame 3: cam1 image of wrong size."""
    root = make_synthetic_capture(tmp_path_factory.mktemp("run") / "cap", motion="fold", frames=4, progress=False)
    for cam in ("cam0", "cam1"):
        shutil.copy(root / "background" / f"{cam}.png", root / "frames" / cam / "002.png")
    cv2.imwrite(str(root / "frames" / "cam1" / "003.png"), np.zeros((200, 300), np.uint8))
    return root


@pytest.fixture(scope="module")
def result(folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    report = run_capture(folder, out, RunOptions(), progress=False)
    return out, report


def test_outputs_written(result):
    out, report = result
    assert report["frames"] == [0, 1]
    data = read_capture(out)
    assert data["points"].shape == (2, 240, 320, 3) and data["uv"].shape == (2, 240, 320, 2)
    assert data["frame_numbers"].tolist() == [0, 1]
    np.testing.assert_allclose(data["frame_times"], [0.0, 0.1])
    assert len(data["feat_pixel"]) == data["count_verified"].sum() > 20
    for n in (0, 1):
        assert (out / "frames" / f"{n:03d}.npz").is_file()
        for kind in ("disparity", "checker", "density"):
            img = cv2.imread(str(out / "diagnostics" / f"{n:03d}_{kind}.png"))
            assert img is not None and img.size > 0
    counts = (out / "tables" / "counts.csv").read_text().splitlines()
    assert counts[0].startswith("Frame,Visible area,Initial features") and counts[-1].startswith("Average")
    timing = list(csv.reader((out / "tables" / "timing.csv").read_text().splitlines()))
    assert timing[0] == ["Frame"] + list(TIMING_GROUPS) + ["Total"]
    assert [r[0] for r in timing[1:]] == ["0", "1", "Average"]
    total = float(timing[1][-1])
    assert total == pytest.approx(sum(float(x) for x in timing[1][1:-1]), abs=0.02)
    saved = json.loads((out / "tables" / "run_report.json").read_text())
    assert set(saved["stage_seconds"]) == set(run_mod.STAGES)


def test_bad_frames_reported_and_skipped(folder, result):
    out, report = result
    failed = report["failed_frames"]
    assert set(failed) == {2, 3}
    assert "no cloth" in failed[2] and "frames/cam0/002.png" in failed[2]
    assert "frames/cam1/003.png" in failed[3] and "wrong image size" in failed[3]
    data = read_capture(out)
    assert data["failed_frames"].tolist() == [2, 3]


def test_scores_against_ground_truth(folder, result):
    out, _ = result
    s = evaluate(out, folder)["summary"]
    # 320x240: one reference pixel is 2 mm, so the 2 mm precision test is about one pixel
    assert s["precision"] > 0.6
    assert s["feature_uv_median_mm"] < 2.0
    assert s["dense_uv_rms_mm"] < 5.0
    assert s["points_rms_mm"] < 20.0
    assert s["parameterised_fraction"] > 0.3
    assert s["mask_precision"] > 0.95
    assert s["disparity_repaired_rms_px"] < 1.0


def test_interrupted_run_keeps_finished_frames(folder, tmp_path, monkeypatch):
    real = run_mod.subpixel_refine
    calls = []

    def interrupt_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:                      # Ctrl-C while frame 1 is being processed
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(run_mod, "subpixel_refine", interrupt_second)
    with pytest.raises(KeyboardInterrupt):
        run_capture(folder, tmp_path, progress=False, diagnostics=False)
    staging = tmp_path.parent / f".{tmp_path.name}.staging"     # the unfinished set waits beside the folder
    done = staging / "frames" / "000.npz"
    assert done.is_file() and not (staging / "frames" / "001.npz").exists()
    assert not (tmp_path / "capture.npz").exists()
    stamp = done.stat().st_mtime_ns

    calls.clear()
    monkeypatch.setattr(run_mod, "subpixel_refine", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
    report = run_capture(folder, tmp_path, progress=False, diagnostics=False)
    assert len(calls) == 1                       # only frame 1 was processed again
    assert report["resumed_frames"] == [0] and report["frames"] == [0, 1]
    assert (tmp_path / "frames" / "000.npz").stat().st_mtime_ns == stamp and not staging.exists()
    assert set(report["failed_frames"]) == {2, 3}


def test_cli_errors_name_the_file(tmp_path, capsys):
    assert run_main([str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err


def test_cli_singular_rig_names_file(folder, tmp_path, capsys):
    bad = tmp_path / "cap"
    shutil.copytree(folder, bad)
    data = yaml.safe_load((bad / "rig.yaml").read_text())
    data["cameras"][1]["K"][1][1] = 0.0
    (bad / "rig.yaml").write_text(yaml.safe_dump(data))
    assert run_main([str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "rig.yaml" in err and "singular intrinsics" in err


def test_bad_run_options_are_rejected(folder, tmp_path):
    with pytest.raises(ValueError, match="subpixel"):
        run_capture(folder, tmp_path / "o", RunOptions(subpixel="magic"), diagnostics=False, progress=False)
    with pytest.raises(ValueError, match="cameras=3 needs a third rig camera"):
        run_capture(folder, tmp_path / "o", RunOptions(cameras=3), diagnostics=False, progress=False)
    with pytest.raises(ValueError, match="needs method 'sad'"):
        run_capture(folder, tmp_path / "o", RunOptions(cameras=3, method="sgbm"), diagnostics=False,
                    progress=False)


def test_three_cameras_and_temporal_end_to_end(tmp_path):
    root = make_synthetic_capture(tmp_path / "cap3", motion="fold", frames=2, cameras=3, progress=False)
    report = run_capture(root, tmp_path / "out", RunOptions(cameras=3, temporal=True), progress=False,
                         diagnostics=False)
    assert report["frames"] == [0, 1] and report["warnings"] == []
    data = read_capture(tmp_path / "out")
    tracked = np.intersect1d(data["feat_ref_index"][data["feat_frame"] == 0],
                             data["feat_ref_index"][data["feat_frame"] == 1])
    assert len(tracked) > 0.5 * np.sum(data["feat_frame"] == 1)       # frame 1 continues frame 0's tracks
    s = evaluate(tmp_path / "out", root)["summary"]
    # 320x240: one reference pixel is 2 mm (see test_scores_against_ground_truth)
    assert s["precision"] > 0.8 and s["feature_uv_median_mm"] < 1.0 and s["dense_uv_rms_mm"] < 3.0
