"""Fits of the tiny swinging cloth: the loss's gradient, recovery from 3x off, error bars,
resume, and the written outputs."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting.config import load_config
from fitting.optimise import Checkpoint, FitRun, StageResult, best_run, residuals_and_jacobian, run_fit
from fitting.model.parameters import FreeParameters
from fitting.optimise.stages import _run_stage
from fitting.model.problem import FAILED_RESIDUAL, _robust
from fitting.pipeline import fit, prepare
from fitting.run import main
from fitting.optimise import gauss_newton

from .synthetic_scenes import SEVEN, fabric, make_capture, off_by_three, truth_values, write_fabric


def _prepared(tmp_path, capture, name="fabric.yaml", **fit_section):
    cfg = load_config(write_fabric(tmp_path / name, fabric(capture, **fit_section)))
    return cfg, prepare(cfg)


def test_loss_gradient_matches_central_differences(tmp_path, swing_capture):
    # every term on, with a robust loss: the residuals' forward-mode Jacobian (what
    # Levenberg–Marquardt uses) and the loss's reverse-mode gradient (BFGS, L-BFGS-B) against
    # central differences in log space at three step sizes
    loss_cfg = {"dense": {"weight": 0.5, "noise_mm": 2.0, "spacing_mm": 60},
                "geometry": {"weight": 0.3, "noise_mm": 2.0, "spacing_mm": 60},
                "robust": {"kind": "huber", "scale_mm": 0.5}}
    cfg, (_, scene, free, problem, _) = _prepared(tmp_path, swing_capture, parameters=off_by_three(), loss=loss_cfg)
    window = jnp.asarray(6)
    theta = jnp.asarray(free.theta0())
    r, J = residuals_and_jacobian(problem, theta, window)
    g_fwd = np.asarray(J.T @ r)
    half_sq = jax.jit(lambda t: 0.5 * jnp.sum(problem.residuals(t, window) ** 2))
    g_rev = np.asarray(jax.jit(jax.grad(half_sq))(theta))
    assert np.allclose(g_rev, g_fwd, rtol=1e-6, atol=1e-9 * np.abs(g_fwd).max())
    loss = lambda t: float(half_sq(t))

    for eps in (1e-3, 1e-4, 1e-5):
        fd = np.array([(loss(theta.at[i].add(eps)) - loss(theta.at[i].add(-eps))) / (2 * eps)
                       for i in range(len(theta))])
        assert np.allclose(fd, g_fwd, rtol=2e-3, atol=1e-6 * np.abs(g_fwd).max()), (eps, fd, g_fwd)
    assert np.abs(g_fwd).min() > 0


def test_robust_rescaling_gives_rho():
    r = jnp.asarray([[0.1, 0.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    s = np.array([0.1, 5.0, 0.0])
    for kind, rho in (("huber", np.where(s <= 1.0, 0.5 * s ** 2, 1.0 * (s - 0.5))),
                      ("cauchy", 0.5 * np.log1p(s ** 2))):
        rt = np.asarray(_robust(r, kind, 1.0))
        assert np.allclose(0.5 * np.sum(rt ** 2, axis=1), rho)


def test_all_constants_fixed_is_a_no_op(tmp_path, swing_capture):
    params = {k: {"fixed": float(v)} for k, v in zip(SEVEN, truth_values())}
    cfg = load_config(write_fabric(tmp_path / "fixed.yaml", fabric(swing_capture, parameters=params)))
    doc = fit(cfg, progress=False, write=False).doc
    assert doc["constants"] == {} and doc["converged"]
    stages = doc["optimiser"]["starts"][0]["stages"]
    assert stages[0]["steps"] == 0 and doc["optimiser"]["history"] == []
    assert doc["residuals"]["features"]["rms_mm"] < 1e-3


def _stage_of_one_step(method, loss, ok, state, n=12):
    """The stage that ``_run_stage`` makes of one step of a fake ``method`` stepper that
    reports ``loss``, ``ok`` and done, with solver ``state``, for ``n`` residuals."""
    from types import SimpleNamespace

    class Stepper:
        def step(self, y, state_, problem, w):
            return y, state, loss, ok, True, y, loss, 0

    Stepper.method = method
    free = SimpleNamespace(names=["k_stretch"], values=lambda th: np.exp(th))
    cfg = SimpleNamespace(max_steps=5, stall_steps=3)
    run = FitRun(start=0, theta0=[0.0])
    stage = StageResult(window=3, steps=0, accepted=0, theta=[0.0], loss=float("nan"), converged=False,
                        reason="running")
    run.stages.append(stage)
    _run_stage(Stepper(), SimpleNamespace(n_residuals=n), free, cfg, run, stage, 0, jnp.zeros(1), state,
               jnp.asarray(3), Checkpoint(None, ""), [run], progress=False, on_step=None, label="")
    return stage


def test_a_fit_whose_simulation_fails_says_so_and_not_converged():
    """A start where every rollout fails has residuals FAILED_RESIDUAL and no gradient, so the
    optimiser's test is met at once; the stage must report the failure instead."""
    stage = _stage_of_one_step("bfgs", 0.5 * 12 * FAILED_RESIDUAL ** 2, True, None)
    assert stage.code == "simulation_failed" and not stage.converged and "simulation fails" in stage.reason


def test_a_fit_whose_jacobian_is_not_finite_says_so_and_not_converged():
    """Levenberg–Marquardt at a point where the rollout runs but a derivative solve failed (NaN
    Jacobian): the solver stops with a failed linear solve; the stage must name the Jacobian."""
    from types import SimpleNamespace

    state = SimpleNamespace(aux=(np.full((12, 1), np.nan), None), f_info=SimpleNamespace(residual=np.ones(12)))
    stage = _stage_of_one_step("levenberg_marquardt", float("nan"), False, state)
    assert stage.code == "derivative_failed" and not stage.converged and "Jacobian is not finite" in stage.reason


def test_recovers_seven_constants_from_three_times_off(tmp_path, swing_capture):
    # target 1 on a small setting: noise-free features from a rollout with the same dt and
    # integrator; every constant starts 3x off
    cfg, (_, scene, free, problem, windows) = _prepared(tmp_path, swing_capture, parameters=off_by_three())
    runs = run_fit(problem, free, cfg.fit.optimiser, windows, progress=False)
    best = best_run(runs)
    assert best.final.converged, best.final.reason
    err = free.values(np.asarray(best.final.theta)) / truth_values() - 1
    assert np.abs(err).max() < 0.01, dict(zip(free.names, err))


def test_resume_gives_the_same_result(tmp_path, swing_capture):
    cfg, (_, scene, free, problem, windows) = _prepared(tmp_path, swing_capture, parameters=off_by_three(),
                                                        optimiser={"max_steps": 25})
    whole = best_run(run_fit(problem, free, cfg.fit.optimiser, windows, progress=False))

    class Killed(Exception):
        pass

    def kill_at(n):
        def on_step(rec):
            if rec["step"] == n and rec["stage"] == 1:
                raise Killed
        return on_step

    ck = Checkpoint(tmp_path / "ck", "same")
    with pytest.raises(Killed):
        run_fit(problem, free, cfg.fit.optimiser, windows, checkpoint=ck, progress=False, on_step=kill_at(3))
    resumed = best_run(run_fit(problem, free, cfg.fit.optimiser, windows, checkpoint=ck, resume=True,
                               progress=False))
    assert resumed.final.theta == whole.final.theta
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in whole.history]
    with pytest.raises(ValueError, match="different configuration"):
        run_fit(problem, free, cfg.fit.optimiser, windows, checkpoint=Checkpoint(tmp_path / "ck", "other"),
                resume=True, progress=False)


def test_error_bars_cover_the_truth_under_noise(tmp_path):
    # target 2 on a small setting: noisy features (σ = 0.1 mm, where this tiny scene is in the
    # linear regime), several seeds, fits started at the truth; the error of each log-constant
    # over its Gauss–Newton standard error has an RMS near 1
    z = []
    for seed in range(8):
        cap = make_capture(tmp_path / f"s{seed}", features={"per_frame": 60, "noise_mm": 0.1, "seed": seed})
        cfg, (_, scene, free, problem, windows) = _prepared(
            tmp_path, cap, name=f"f{seed}.yaml", parameters={k: {"init": float(v)} for k, v in
                                                             zip(SEVEN, truth_values())},
            loss={"features": {"noise_mm": 0.1}}, optimiser={"windows": "all"})
        best = best_run(run_fit(problem, free, cfg.fit.optimiser, windows, progress=False))
        assert best.final.converged, best.final.reason
        r, J, _ = best.final_eval
        unc = gauss_newton(problem, free, best.final.theta, r=r, J=J)
        se = np.array([unc["constants"][n]["se_log"] for n in free.names])
        z.append((np.asarray(best.final.theta) - np.log(truth_values())) / se)
        assert 0.6 < unc["noise_scale_squared"] < 1.5
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.7 < rms < 1.4, rms


def test_cli_writes_every_output(tmp_path, swing_capture):
    d = fabric(swing_capture, parameters=off_by_three())
    d["output"] = str(tmp_path / "out")
    path = write_fabric(tmp_path / "fabric.yaml", d)
    assert main([str(path), "--quiet"]) == 0
    out = tmp_path / "out"
    for name in ("fit.json", "report.md", "rollout.npz", "loss.png", "parameters.png", "residual_per_frame.png",
                 "overlay.png", "uv_residuals.png", "correlation.png", "frames/frame_0000.obj"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "fit.json").read_text())
    assert doc["converged"] and set(doc["constants"]) == set(SEVEN)
    assert doc["configuration"]["cloth"]["patches"] == [4, 4]
    assert len(doc["residuals"]["features"]["per_frame_rms_mm"]) == 8
    assert np.array(doc["correlation"]["matrix"]).shape == (7, 7)
    assert doc["weakest_combination"] and doc["optimiser"]["history"]
    assert "vt " in (out / "frames" / "frame_0000.obj").read_text()
    assert "Converged" in (out / "report.md").read_text()


def test_the_gauss_newton_decrement_ignores_constants_held_at_a_bound():
    # r = A y − b on a 2-parameter linear problem whose unconstrained optimum has y₁ < 0.
    from fitting.optimise import gauss_newton_decrement
    A = jnp.array([[1.0, 0.2], [0.1, 1.0], [0.3, 0.4]])
    b = jnp.array([1.0, -2.0, 0.5])
    lo, hi = jnp.array([-jnp.inf, 0.0]), jnp.array([jnp.inf, jnp.inf])
    y_free = jnp.linalg.lstsq(A[:, :1], b)[0]            # optimum of y₀ with y₁ held at 0
    y = jnp.array([y_free[0], 0.0])
    r = A @ y - b
    assert float((A.T @ r)[1]) > 0                          # the loss falls towards y₁ < 0
    assert float(gauss_newton_decrement(A, r, y, lo, hi)) < 1e-20
    # without the bound, or off it, the decrement is the full Gauss–Newton one, ½ gᵀ(AᵀA)⁻¹g
    for y_at, lo_at in ((y, jnp.full(2, -jnp.inf)), (y + jnp.array([0.0, 0.1]), lo)):
        r_at = A @ y_at - b
        g = A.T @ r_at
        np.testing.assert_allclose(float(gauss_newton_decrement(A, r_at, y_at, lo_at, hi)),
                                   float(0.5 * g @ jnp.linalg.solve(A.T @ A, g)), rtol=1e-10)


def test_a_constant_on_a_bound_is_marked():
    from fitting.optimise.covariance import _at_bound
    assert _at_bound(np.log(1e-8), np.log(1e-8), np.log(1e-2)) == "lower"
    assert _at_bound(np.log(1e-2), np.log(1e-8), np.log(1e-2)) == "upper"
    assert _at_bound(np.log(1e-5), np.log(1e-8), np.log(1e-2)) is None
    assert _at_bound(0.0, -np.inf, np.inf) is None


def test_uncertainty_of_a_non_finite_jacobian_is_nan_not_an_error():
    """A fit that ends as derivative_failed still gets its summary: NaN standard errors."""
    free = FreeParameters(names=("k_stretch", "k_bend"), log=(True, True), init=np.ones(2),
                          lower=np.full(2, np.exp(-10.0)), upper=np.full(2, np.exp(10.0)))
    J = np.ones((6, 2))
    J[0, 1] = np.nan
    unc = gauss_newton(None, free, np.zeros(2), r=np.ones(6), J=J)
    assert all(np.isnan(c["se_log"]) for c in unc["constants"].values())
    assert np.isnan(unc["information_eigen"][0]["eigenvalue"])
