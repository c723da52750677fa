"""Drive a fit: growing time windows, one optimiser step at a time, checkpointed.

The optimisers (:mod:`fitting.optimise.solvers`) are stepped from Python so that every
iteration is recorded, shown and checkpointed. A fit runs
in stages over growing windows of fitted frames (``fit.optimiser.windows``): over a short
window the motion depends on the constants almost linearly, so the first stage is nearly
convex, and the later ones refine its answer (``../shared/notes/fitting-measurements.md``).
One compiled step serves every stage (the window is a traced argument of the rollout).

A stage stops when the solver's own test is met (converged), after ``max_steps`` steps, or
after ``stall_steps`` steps without an accepted one; the reason is recorded, and a fit
whose last stage did not converge says so.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from fitting.config import OptimiserConfig
from fitting.model.parameters import FreeParameters
from fitting.model.problem import FAILED_RESIDUAL, Problem
from fitting.optimise.checkpoint import Checkpoint
from fitting.optimise.results import FitRun, ResultCode, StageResult
from fitting.optimise.solvers import Stepper, residuals_and_rollout


def starts(free: FreeParameters, cfg: OptimiserConfig) -> list[np.ndarray]:
    """θ₀ of every start: the configured init, then ``restarts`` log-uniform draws within the
    bounds (within 10× of init for a constant without bounds)."""
    th0 = free.theta0()
    out = [th0]
    rng = np.random.default_rng(cfg.seed)
    lo, hi = free.theta_bounds()
    for _ in range(cfg.restarts):
        t = th0.copy()
        for i in range(len(free.names)):
            a = lo[i] if np.isfinite(lo[i]) else th0[i] - (math.log(10) if free.log[i] else abs(th0[i]))
            b = hi[i] if np.isfinite(hi[i]) else th0[i] + (math.log(10) if free.log[i] else abs(th0[i]))
            t[i] = rng.uniform(a, b)
        out.append(t)
    return out


def run_fit(problem: Problem, free: FreeParameters, cfg: OptimiserConfig, windows: list[int], *,
            checkpoint: Checkpoint | None = None, resume: bool = False, progress: bool = True,
            on_step: Callable[[dict], None] | None = None) -> list[FitRun]:
    """Fit every start over the window stages; returns the runs (best: :func:`best_run`).

    With ``resume``, finished stages and starts are read back from ``checkpoint`` and the
    running stage continues from its saved solver state, giving the same result as a run
    that was not interrupted.
    """
    checkpoint = checkpoint or Checkpoint(None, "")
    if free.size == 0:
        r, rollout = residuals_and_rollout(problem, jnp.zeros(0), jnp.asarray(windows[-1]))
        r = np.asarray(r)
        return [FitRun(start=0, theta0=[], stages=[StageResult(
            window=windows[-1], steps=0, accepted=0, theta=[], loss=float(0.5 * r @ r), converged=True,
            reason="no free parameters: nothing to fit", code=ResultCode.nothing_to_fit)], final_eval=(r, np.zeros((r.size, 0)), rollout))]
    thetas = starts(free, cfg)
    runs = (checkpoint.load() if resume else None) or []
    lo, hi = free.theta_bounds()
    stepper = Stepper(cfg.method, cfg, problem.n_residuals, lo, hi)
    for s, th0 in enumerate(thetas):
        if s >= len(runs):
            runs.append(FitRun(start=s, theta0=[float(t) for t in th0]))
        run = runs[s]
        y = jnp.asarray(th0)
        for g, window in enumerate(windows):
            w = jnp.asarray(window)
            if g < len(run.stages) and run.stages[g].code != ResultCode.running:
                y = jnp.asarray(run.stages[g].theta)
                continue
            y = jnp.clip(y, lo, hi)
            state = stepper.init(y, problem, w)
            if g < len(run.stages):                      # resuming the stage that was running
                stage = run.stages[g]
                y, state = checkpoint.load_state(y, state)
            else:
                stage = StageResult(window=window, steps=0, accepted=0, theta=[float(t) for t in y],
                                    loss=math.nan, converged=False, reason="running")
                run.stages.append(stage)
            y = _run_stage(stepper, problem, free, cfg, run, stage, g, y, state, w, checkpoint, runs,
                           progress=progress, on_step=on_step, label=f"start {s} window {window}/{windows[-1]}")
    return runs


def _run_stage(stepper, problem, free, cfg, run, stage, g, y, state, w, checkpoint, runs, *, progress, on_step,
               label):
    since = 0
    bar = tqdm(total=cfg.max_steps, initial=stage.steps, disable=not progress, desc=label, dynamic_ncols=True)
    while stage.code == ResultCode.running:
        y, state, loss, ok, done, trial, trial_loss, n_acc = stepper.step(y, state, problem, w)
        stage.steps += 1
        acc = int(n_acc) > stage.accepted
        stage.accepted = int(n_acc)
        since = 0 if acc else since + 1
        stage.loss = float(loss)
        stage.theta = [float(t) for t in np.asarray(y)]
        rec = {"start": run.start, "stage": g, "window": stage.window, "step": stage.steps,
               "theta": [float(t) for t in np.asarray(trial)], "loss": float(trial_loss),
               "accepted": acc, "best_loss": stage.loss}
        run.history.append(rec)
        if bool(done):
            stage.reason = {"levenberg_marquardt": "converged (Gauss–Newton decrement ≤ rtol·loss, or optimistix's "
                                                   "Cauchy test on θ and the residuals)",
                            "bfgs": "converged (optimistix's Cauchy test on θ and the loss)",
                            "lbfgsb": "converged (projected-gradient error ≤ atol)"}[stepper.method]
            stage.code = ResultCode.converged
            if not bool(ok):
                stage.reason = "solver error: the linear solve or line search failed: not converged"
                stage.code = ResultCode.solver_error
        elif stage.steps >= cfg.max_steps:
            stage.reason = f"max_steps ({cfg.max_steps}) reached: not converged"
            stage.code = ResultCode.max_steps
        elif since >= cfg.stall_steps:
            stage.reason = f"no accepted step in {cfg.stall_steps} tries: not converged"
            stage.code = ResultCode.stalled
        if stage.code != ResultCode.running and _simulation_failed(problem, stage.loss):
            stage.reason = ("the simulation fails at these constants (every residual is FAILED_RESIDUAL, so the "
                            "optimiser has no gradient): a solve broke down or, with newton_iterations, a step did not "
                            "converge; try a smaller dt, more newton_iterations or another start: not converged")
            stage.code = ResultCode.simulation_failed
        if stage.code != ResultCode.running and stepper.method == "levenberg_marquardt":
            J, rollout = state.aux
            run.final_eval = (np.asarray(state.f_info.residual), np.asarray(J), rollout)
            if stage.code != ResultCode.simulation_failed and not np.all(np.isfinite(run.final_eval[1])):
                stage.reason = ("the Jacobian is not finite at these constants although the simulation runs: a "
                                "derivative solve did not converge (the tangent MPCG to simulation.derivative_cg_tol "
                                "or, with newton_iterations, the derivative iteration within its cap); try a "
                                "smaller dt, a looser derivative_cg_tol or more newton_iterations: not converged")
                stage.code = ResultCode.derivative_failed
        stage.converged = stage.code == ResultCode.converged
        checkpoint.save(runs, y, state)
        if on_step:
            on_step(rec)
        bar.set_postfix_str(f"loss {stage.loss:.4g} " + " ".join(
            f"{n}={v:.3g}" for n, v in zip(free.names, free.values(np.asarray(y)))))
        bar.update(1)
    bar.close()
    return y


def _simulation_failed(problem: Problem, loss: float) -> bool:
    """Whether ``loss`` is a failed rollout's: ½·N·FAILED_RESIDUAL² (:mod:`fitting.model.problem`)."""
    return loss >= 0.5 * problem.n_residuals * FAILED_RESIDUAL ** 2 * (1 - 1e-9)


