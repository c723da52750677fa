"""Bad input to the capture command lines: each case exits 2 with ``error: …`` naming what is
wrong, and no traceback; ``--debug`` shows it; dropped data is said, not silent."""

import json
import shutil

import numpy as np
import pytest

import capture.evaluate as evaluate_cli
import capture.run as run_cli
import capture.synth.__main__ as synth_cli
from capture.synth.scene import make_synthetic_capture
from clothjax.errors import InputError
from clothjax.output_folder import ResultSet
from tests.capture.fake_frames import fake_process


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 64x48 two-frame synthetic capture folder and a capture.run output of it (the per-frame
    pipeline stood in for by fake_process)."""
    root = make_synthetic_capture(tmp_path_factory.mktemp("bad") / "cap", motion="fold", frames=2,
                                  size=(64, 48), progress=False)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(run_cli.CaptureRun, "process", fake_process)
        run_cli.run_capture(root, root / "capture_out", diagnostics=False, progress=False)
    return root


def _copy(tiny, tmp_path):
    shutil.copytree(tiny, tmp_path / "cap", ignore=shutil.ignore_patterns(".*"))
    return tmp_path / "cap"


def _npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _capture_with(tiny, tmp_path, **change):
    """A copy of the capture output whose capture.npz has ``change`` applied (None: key removed)."""
    cap = _copy(tiny, tmp_path)
    data = _npz(cap / "capture_out" / "capture.npz")
    for k, v in change.items():
        if v is None:
            del data[k]
        else:
            data[k] = v(data[k]) if callable(v) else v
    np.savez(cap / "capture_out" / "capture.npz", **data)
    return cap


def _truncate(path, keep=0.5):
    b = path.read_bytes()
    path.write_bytes(b[: int(len(b) * keep)])


def _eval(cap):
    return evaluate_cli, [str(cap / "capture_out"), str(cap)]


def _run(cap, *extra):
    return run_cli, [str(cap), "--out", str(cap.parent / "out"), "--no-diagnostics", *extra]


def c_npz_missing(tiny, t):
    cap = _copy(tiny, t)
    (cap / "capture_out" / "capture.npz").unlink()
    return _eval(cap)


def c_npz_truncated(tiny, t):
    cap = _copy(tiny, t)
    _truncate(cap / "capture_out" / "capture.npz")
    return _eval(cap)


def c_npz_text(tiny, t):
    cap = _copy(tiny, t)
    (cap / "capture_out" / "capture.npz").write_text("points, uv\n1, 2\n")
    return _eval(cap)


def c_npz_is_npy(tiny, t):
    cap = _copy(tiny, t)
    with open(cap / "capture_out" / "capture.npz", "wb") as fh:
        np.save(fh, np.zeros(3))
    return _eval(cap)


def c_npz_pickled(tiny, t):
    return _eval(_capture_with(tiny, t, failed_reasons=np.array([{"a": 1}], dtype=object)))


def c_npz_lacks_key(tiny, t):
    return _eval(_capture_with(tiny, t, feat_xyz=None))


def c_points_int(tiny, t):
    return _eval(_capture_with(tiny, t, points=lambda a: a.astype(np.int32)))


def c_mask_float(tiny, t):
    return _eval(_capture_with(tiny, t, mask=lambda a: a.astype(np.float32)))


def c_feat_uv_length(tiny, t):
    return _eval(_capture_with(tiny, t, feat_uv=lambda a: a[:-1]))


def c_uv_frames(tiny, t):
    return _eval(_capture_with(tiny, t, uv=lambda a: a[:1]))


def c_feat_xyz_columns(tiny, t):
    return _eval(_capture_with(tiny, t, feat_xyz=lambda a: a[:, :2]))


def c_feat_frame_range(tiny, t):
    return _eval(_capture_with(tiny, t, feat_frame=lambda a: a + 5))


def c_frame_numbers_repeat(tiny, t):
    return _eval(_capture_with(tiny, t, frame_numbers=np.array([0, 0])))


def c_frame_times_nan(tiny, t):
    return _eval(_capture_with(tiny, t, frame_times=np.array([0.0, np.nan])))


def c_rig_inf(tiny, t):
    return _eval(_capture_with(tiny, t, rig_K=lambda a: np.where(np.eye(3) > 0, np.inf, a)))


def c_mpp_negative(tiny, t):
    return _eval(_capture_with(tiny, t, metres_per_pixel=np.float64(-1.0)))


def c_truth_truncated(tiny, t):
    cap = _copy(tiny, t)
    _truncate(cap / "ground_truth.npz")
    return _eval(cap)


def c_truth_wrong_dtype(tiny, t):
    cap = _copy(tiny, t)
    gt = _npz(cap / "ground_truth.npz")
    gt["tri_id"] = gt["tri_id"].astype(np.float32)
    np.savez(cap / "ground_truth.npz", **gt)
    return _eval(cap)


def c_json_under_a_file(tiny, t):
    cap = _copy(tiny, t)
    (t / "afile").write_text("x")
    mod, argv = _eval(cap)
    return mod, argv + ["--json", str(t / "afile" / "scores.json")]


def c_run_missing_folder(tiny, t):
    return _run(t / "nowhere")


def c_rig_not_yaml(tiny, t):
    cap = _copy(tiny, t)
    (cap / "rig.yaml").write_text("cameras: [unclosed\n")
    return _run(cap)


def c_rig_binary(tiny, t):
    cap = _copy(tiny, t)
    (cap / "rig.yaml").write_bytes(b"\xff\xfe\x00\x81binary")
    return _run(cap)


def c_reference_truncated(tiny, t):
    cap = _copy(tiny, t)
    _truncate(cap / "reference.png", 0.3)
    return _run(cap)


def c_reference_empty(tiny, t):
    cap = _copy(tiny, t)
    (cap / "reference.png").write_bytes(b"")
    return _run(cap)


def c_background_size(tiny, t):
    import cv2
    cap = _copy(tiny, t)
    cv2.imwrite(str(cap / "background" / "cam1.png"), np.zeros((10, 10), np.uint8))
    return _run(cap)


def c_frame_times_nan_txt(tiny, t):
    cap = _copy(tiny, t)
    (cap / "frame_times.txt").write_text("0.0\nnan\n")
    return _run(cap)


def c_frame_times_backwards(tiny, t):
    cap = _copy(tiny, t)
    (cap / "frame_times.txt").write_text("0.5\n0.1\n")
    return _run(cap)


def c_frame_times_empty(tiny, t):
    cap = _copy(tiny, t)
    (cap / "frame_times.txt").write_text("")
    return _run(cap)


def c_camera_lacks_frame(tiny, t):
    cap = _copy(tiny, t)
    (cap / "frames" / "cam1" / "001.png").unlink()
    return _run(cap)


def c_stereo_key(tiny, t):
    cap = _copy(tiny, t)
    (cap / "capture.yaml").write_text((cap / "capture.yaml").read_text() + "  speed: 3\n")
    return _run(cap)


def c_out_under_a_file(tiny, t):
    cap = _copy(tiny, t)
    (t / "afile").write_text("x")
    return run_cli, [str(cap), "--out", str(t / "afile" / "out")]


def c_out_is_a_file(tiny, t):
    cap = _copy(tiny, t)
    (t / "out").write_text("x")
    return _run(cap)


def c_three_cameras_on_two(tiny, t):
    return _run(_copy(tiny, t), "--cameras", "3")


def c_synth_out_is_a_file(tiny, t):
    (t / "afile").write_text("x")
    return synth_cli, [str(t / "afile"), "--frames", "1"]


CASES = [  # (case, words the message must contain)
    (c_npz_missing, ["capture.npz", "not found"]),
    (c_npz_truncated, ["capture.npz", "cannot read it as capture.npz"]),
    (c_npz_text, ["capture.npz", "cannot read it as capture.npz"]),
    (c_npz_is_npy, ["single .npy array", "npz archive"]),
    (c_npz_pickled, ["capture.npz", "pickled"]),
    (c_npz_lacks_key, ["capture.npz", "lacks keys ['feat_xyz']"]),
    (c_points_int, ["points has dtype int32", "expected float"]),
    (c_mask_float, ["mask has dtype float32", "expected bool"]),
    (c_feat_uv_length, ["feat_uv has shape (11, 2)", "M = 12 (from feat_pixel)"]),
    (c_uv_frames, ["uv has shape (1, 48, 64, 2)", "F = 2 (from points)"]),
    (c_feat_xyz_columns, ["feat_xyz has shape (12, 2)", "expected (M, 3)"]),
    (c_feat_frame_range, ["feat_frame has [5, 6]", "indices 0..1"]),
    (c_frame_numbers_repeat, ["frame_numbers repeats frame(s) [0]"]),
    (c_frame_times_nan, ["frame_times", "not finite (frame 1)"]),
    (c_rig_inf, ["rig_K", "not finite", "inf"]),
    (c_mpp_negative, ["metres_per_pixel is -1.0", "expected > 0"]),
    (c_truth_truncated, ["ground_truth.npz", "cannot read it as ground_truth.npz"]),
    (c_truth_wrong_dtype, ["ground_truth.npz: tri_id has dtype float32", "expected integer"]),
    (c_json_under_a_file, ["afile: is a file; expected a folder"]),
    (c_run_missing_folder, ["nowhere", "not found"]),
    (c_rig_not_yaml, ["rig.yaml", "not valid YAML"]),
    (c_rig_binary, ["rig.yaml"]),
    (c_reference_truncated, ["reference.png", "unreadable image file"]),
    (c_reference_empty, ["reference.png", "empty file (0 bytes)"]),
    (c_background_size, ["background/cam1.png", "wrong image size 10x10", "64x48"]),
    (c_frame_times_nan_txt, ["frame_times.txt", "line 2 (frame 1) is nan"]),
    (c_frame_times_backwards, ["frame_times.txt", "must increase", "frame 1 (0.1 s)"]),
    (c_frame_times_empty, ["frame_times.txt", "has 0 times but there are 2 frames"]),
    (c_camera_lacks_frame, ["frames/cam1/001.png", "camera 'cam1' lacks frame(s) [1]"]),
    (c_stereo_key, ["capture.yaml", "unknown key 'stereo.speed'"]),
    (c_out_under_a_file, ["afile is a file; expected a folder"]),
    (c_out_is_a_file, ["out: is a file"]),
    (c_three_cameras_on_two, ["rig.yaml", "cameras=3 needs a third rig camera"]),
    (c_synth_out_is_a_file, ["afile: is a file"]),
]


@pytest.mark.parametrize("case, words", CASES, ids=[c.__name__[2:] for c, _ in CASES])
def test_bad_input_is_one_clear_error(case, words, tiny, tmp_path, capsys):
    mod, argv = case(tiny, tmp_path)
    assert mod.main(argv) == 2
    out, err = capsys.readouterr()
    assert err.startswith("error: ") and "Traceback" not in out + err
    for w in words:
        assert w in err, f"{w!r} not in {err!r}"


def test_debug_shows_the_traceback(tiny, tmp_path):
    mod, argv = c_npz_truncated(tiny, tmp_path)
    with pytest.raises(InputError, match="cannot read it as capture.npz"):
        mod.main(argv + ["--debug"])


def test_second_run_on_a_folder_is_refused(tiny, tmp_path, capsys):
    cap = _copy(tiny, tmp_path)
    with ResultSet(tmp_path / "out", owned=run_cli.OWNED, what="python -m capture.run first"):
        assert run_cli.main(_run(cap)[1]) == 2
    err = capsys.readouterr().err
    assert "in use by run pid" in err and "python -m capture.run first" in err


def test_nonfinite_features_are_dropped_and_said(tiny, tmp_path, capsys):
    def spoil(a):
        a = a.copy()
        a[[0, 7]] = np.nan
        return a

    cap = _capture_with(tiny, tmp_path, feat_xyz=spoil, points=lambda a: np.where(a > 2.5, np.inf, a))
    assert evaluate_cli.main([str(cap / "capture_out"), str(cap)]) == 0
    out = capsys.readouterr().out
    assert "warning:" in out and "dropped 2 of 12 verified features" in out and "in frame(s) [0, 1]" in out
    assert "points has" in out and "infinite values, read as NaN" in out
    doc = json.loads((cap / "capture_out" / "evaluation.json").read_text())   # strict JSON, notes kept
    assert any("dropped 2 of 12" in n for n in doc["notes"])
