"""Bad input and faults at the fitting command lines: each case exits 2 with ``error: …`` naming
the file or key, what was found and what was expected, and no traceback; what is dropped is
said; a kill -9 of ``fitting.run`` leaves one complete result set and ``--resume`` finishes it."""

import json
import os
import signal
import time
import warnings

import numpy as np
import pytest

import fitting.pipeline
import fitting.run as run_cli
from clothjax import atomic
from clothjax.errors import InputError
from clothjax.output_folder import MARKER, ResultSet
from fitting.jobs import _run_one, load_results
from fitting.optimise.covariance import noise_scale
from fitting.posterior.__main__ import main as posterior_main
from fitting.posterior.emcee import run_emcee
from fitting.synthetic.__main__ import main as synthetic_main

from .synthetic_scenes import SWING_TRUTH, fabric, write_fabric


def _capture(swing_capture, tmp_path, **change):
    """A copy of the swing's capture.npz with ``change`` applied (a function of the old array)."""
    with np.load(swing_capture / "capture_out" / "capture.npz") as z:
        data = {k: z[k] for k in z.files}
    for k, f in change.items():
        data[k] = f(data[k])
    path = tmp_path / "capture.npz"
    np.savez(path, **data)
    return path


def _fabric(swing_capture, tmp_path, capture=None, **top):
    d = fabric(swing_capture)
    d["output"] = str(tmp_path / "out")
    if capture is not None:
        d["capture"]["path"] = str(capture)
    d.update(top)
    return write_fabric(tmp_path / "fabric.yaml", d)


def c_npz_truncated(cap, t):
    path = _capture(cap, t)
    path.write_bytes(path.read_bytes()[:5000])
    return run_cli.main, [str(_fabric(cap, t, path)), "--dry-run"]


def c_feat_xyz_int(cap, t):
    return run_cli.main, [str(_fabric(cap, t, _capture(cap, t, feat_xyz=lambda a: a.astype(np.int64)))), "--dry-run"]


def c_feat_uv_short(cap, t):
    return run_cli.main, [str(_fabric(cap, t, _capture(cap, t, feat_uv=lambda a: a[:-3]))), "--dry-run"]


def c_frame_times_inf(cap, t):
    def spoil(a):
        a = a.copy()
        a[2] = np.inf
        return a
    return run_cli.main, [str(_fabric(cap, t, _capture(cap, t, frame_times=spoil))), "--dry-run"]


def c_output_under_a_file(cap, t):
    (t / "afile").write_text("x")
    return run_cli.main, [str(_fabric(cap, t, output=str(t / "afile" / "out"))), "--dry-run"]


def c_output_is_a_file(cap, t):
    (t / "out").write_text("x")
    return run_cli.main, [str(_fabric(cap, t)), "--dry-run"]


def c_huge_cloth(cap, t):
    return run_cli.main, [str(_fabric(cap, t, cloth={"size": [0.4, 0.4], "patches": [2000, 2000]})), "--dry-run"]


def c_fit_json_truncated(cap, t):
    path = _fabric(cap, t)
    (t / "out").mkdir()
    (t / "out" / "fit.json").write_text('{"configuration": {"name": "tiny"')
    return posterior_main, [str(path)]


def c_fit_json_nan(cap, t):
    path = _fabric(cap, t)
    (t / "out").mkdir()
    (t / "out" / "fit.json").write_text('{"configuration": {}, "noise_scale_squared": NaN}')
    return posterior_main, [str(path)]


def c_synthetic_out_is_a_file(cap, t):
    (t / "afile").write_text("x")
    truth = t / "truth.yaml"
    truth.write_text(json.dumps(SWING_TRUTH))
    return synthetic_main, [str(truth), str(t / "afile")]


def c_synthetic_huge(cap, t):
    truth = t / "truth.yaml"
    truth.write_text(json.dumps({**SWING_TRUTH, "cloth": {"size": [0.4, 0.4], "patches": [3000, 3000]}}))
    return synthetic_main, [str(truth), str(t / "out")]


CASES = [  # (case, words the message must contain)
    (c_npz_truncated, ["capture.path", "capture.npz: cannot read it as capture.npz"]),
    (c_feat_xyz_int, ["capture.path", "feat_xyz has dtype int64", "expected float"]),
    (c_feat_uv_short, ["feat_uv has shape (537, 2)", "with M = 540 (from feat_pixel)"]),
    (c_frame_times_inf, ["frame_times has a value that is not finite (frame 2)"]),
    (c_output_under_a_file, ["afile is a file; expected a folder"]),
    (c_output_is_a_file, ["out: is a file; expected a folder"]),
    (c_huge_cloth, ["cloth.patches: the rollout would need about", "GB free", "4,004,001 vertices"]),
    (c_fit_json_truncated, ["fit.json: not valid JSON at line 1", "remove it to fit again"]),
    (c_fit_json_nan, ["fit.json", "NaN is not JSON"]),
    (c_synthetic_out_is_a_file, ["afile: is a file; expected a folder"]),
    (c_synthetic_huge, ["truth.yaml: cloth.patches: the rollout would need about"]),
]


@pytest.mark.parametrize("case, words", CASES, ids=[c.__name__[2:] for c, _ in CASES])
def test_bad_input_is_one_clear_error(case, words, swing_capture, tmp_path, capsys):
    main, argv = case(swing_capture, tmp_path)
    t0 = time.perf_counter()
    assert main(argv) == 2
    assert time.perf_counter() - t0 < 20                        # found before any rollout
    out, err = capsys.readouterr()
    assert err.startswith("error: ") and "Traceback" not in out + err
    for w in words:
        assert w in err, f"{w!r} not in {err!r}"


def test_debug_shows_the_traceback(swing_capture, tmp_path):
    main, argv = c_output_is_a_file(swing_capture, tmp_path)
    with pytest.raises(InputError, match="is a file"):
        main(argv + ["--debug"])


def test_second_run_on_a_folder_is_refused(swing_capture, tmp_path, capsys):
    path = _fabric(swing_capture, tmp_path)
    with ResultSet(tmp_path / "out", owned=fitting.pipeline.FIT_FILES, what="python -m fitting.run first"):
        assert run_cli.main([str(path), "--dry-run"]) == 2
        assert posterior_main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("in use by run pid") == 2 and "python -m fitting.run first" in err


def test_nonfinite_capture_rows_are_dropped_and_said(swing_capture, tmp_path, capsys):
    def spoil(a):
        a = a.copy()
        a[[5, 300]] = np.nan
        return a

    path = _fabric(swing_capture, tmp_path, _capture(swing_capture, tmp_path, feat_xyz=spoil))
    assert run_cli.main([str(path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "warning:" in out and "dropped 2 of 540 verified features" in out
    assert "--- estimate: 25 vertices, 40 steps, 9 frames, 7 tangents: about" in out


def test_too_few_degrees_of_freedom_report_no_noise_scale():
    s2, note = noise_scale(rss=4.0, n=10, p=6)
    assert s2 is None and "4 degree(s) of freedom, fewer than one per parameter" in note
    assert noise_scale(rss=4.0, n=14, p=6) == (0.5, None)


def test_job_files_are_strict_json_and_read_back(tmp_path):
    _run_one(lambda: {"rms": float("nan"), "interval": [0.0, float("inf")]}, "a", {}, str(tmp_path))
    raw = atomic.read_json(tmp_path / "a.json")                          # strict: no NaN or Infinity literal
    assert raw["rms"] is None and raw["interval"] == [0.0, None] and raw["interval_reason"] == "+infinity at [1]"
    got = load_results(tmp_path, ["a"])["a"]
    assert np.isnan(got["rms"]) and got["interval"] == [0.0, float("inf")]


def test_damaged_sample_store_blocks_only_resume(tmp_path):
    store = tmp_path / "posterior.h5"
    store.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 40)             # a truncated HDF5 file
    p0 = np.random.default_rng(0).normal(size=(8, 2))
    kw = {"max_steps": 20, "check_every": 10}
    with pytest.raises(InputError, match=r"posterior.h5: cannot open it as a posterior sample store .*run "
                                         r"without --resume"):
        run_emcee(lambda z: -0.5 * np.sum(z ** 2, axis=1), p0, store, "run", resume=True, **kw)
    res = run_emcee(lambda z: -0.5 * np.sum(z ** 2, axis=1), p0, store, "run", resume=False, **kw)
    assert res.chain.shape == (20, 8, 2)


def test_a_posterior_summary_of_one_draw_says_why_it_has_no_sd():
    from fitting.posterior.diagnostics import summary

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)          # nothing raw reaches the terminal
        out = summary(np.array([[1.0, 2.0]]), ["k_bend", "k_drag"])
    assert np.isnan(out["k_bend"]["sd"]) and out["k_bend"]["q50"] == 1.0
    assert out["k_bend"]["notes"][0] == ("k_bend over 1 draw(s): a variance with no degrees of freedom left, "
                                         "giving NaN or infinity")


STEPS = 6


def _steps(cfg, out, store: str, resume: bool) -> None:
    """STEPS steps of 0.05 s, each saved to ``out/store``, continued from it with ``resume`` when
    it was saved for the same configuration (the fingerprint check)."""
    ck = out / store
    saved = json.loads(ck.read_text()) if resume and ck.is_file() else {}
    k = saved["k"] if saved.get("density") == cfg.cloth.density else 0
    while k < STEPS:
        time.sleep(0.05)
        k += 1
        atomic.write_json(ck, {"k": k, "density": cfg.cloth.density})


def _fake_fit(cfg, *, prepared=None, resume=False, progress=True, out=None, write=True):
    """A stand-in for fitting.pipeline.fit: its checkpoint, fit.json and report.md."""
    _steps(cfg, out, "checkpoint/progress.json", resume)
    atomic.write_json(out / "fit.json", {"name": cfg.name, "value": STEPS * 1.5, "stamp": cfg.cloth.density})
    atomic.write_text(out / "report.md", f"density {cfg.cloth.density}\n")
    return type("Fitted", (), {"doc": {}})()


def _fake_posterior(cfg, *, prepared=None, fit_result=None, resume=False, progress=True, out=None):
    """A stand-in for fitting.pipeline.posterior: its sample store, posterior.json and .md."""
    _steps(cfg, out, "posterior.h5", resume)
    atomic.write_json(out / "posterior.json", {"name": cfg.name, "stamp": cfg.cloth.density})
    atomic.write_text(out / "posterior.md", f"density {cfg.cloth.density}\n")
    return type("Sampled", (), {"doc": {}})()


@pytest.mark.parametrize("cli", ["fitting.run", "fitting.posterior"])
def test_kill_at_any_moment_leaves_one_complete_set_and_resume_finishes(cli, swing_capture, tmp_path, monkeypatch):
    monkeypatch.setattr(fitting.pipeline, "fit", _fake_fit)
    monkeypatch.setattr(fitting.pipeline, "posterior", _fake_posterior)
    monkeypatch.setattr(fitting.pipeline, "prepare", lambda cfg: None)
    monkeypatch.setattr("fitting.report.summary.print_summary", lambda doc, out: None)
    monkeypatch.setattr("fitting.posterior.report.print_summary", lambda doc, out: None)
    main, result, report = ((run_cli.main, "fit.json", "report.md") if cli == "fitting.run"
                            else (posterior_main, "posterior.json", "posterior.md"))
    out = tmp_path / "out"

    def fabric_with(density):
        return str(_fabric(swing_capture, tmp_path, cloth={"size": [0.4, 0.4], "patches": [4, 4], "density": density}))

    assert main([fabric_with(0.1), "--quiet"]) == 0
    previous = json.loads((out / result).read_text())
    new = dict(previous, stamp=0.2)
    seen = set()
    for delay in (0.05, 0.15, 0.25, 0.35, 0.5, 0.8):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")            # JAX's warning about fork and threads
            pid = os.fork()
        if pid == 0:
            try:
                main([fabric_with(0.2), "--quiet", "--resume"])
            finally:
                os._exit(0)
        time.sleep(delay)
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        doc = atomic.read_json(out / result)              # strict
        assert doc in (previous, new), f"killed after {delay} s: {out} holds a mix"
        assert (out / report).read_text() == f"density {doc['stamp']}\n" and (out / MARKER).is_file()
        seen.add(doc["stamp"])
        if doc == new:                                    # finished: start the next kill from the old set
            assert main([fabric_with(0.1), "--quiet"]) == 0
    assert 0.1 in seen
    assert main([fabric_with(0.2), "--quiet", "--resume"]) == 0
    assert json.loads((out / result).read_text()) == new
