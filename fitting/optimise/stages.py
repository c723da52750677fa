"""Drive a fit: growing time windows, one optimiser step at a time, checkpointed.

The optimisers are the libraries' own solvers, stepped from Python so that every iteration
is recorded, shown and checkpointed:

* ``levenberg_marquardt``: :class:`optimistix.LevenbergMarquardt` on r(θ). The residual
  function hands optimistix its Jacobian already materialised by one ``jax.jacfwd``
  through the rollout per step (forward mode: one tangent per free constant), written as
  r(θ₀) + J(θ₀)(θ − θ₀) at θ₀ = θ, so the trust-region solver's matrix products are dense
  ones rather than further passes through the simulator.
* ``bfgs``: :class:`optimistix.BFGS` on ½‖r‖², gradients by reverse mode.
* ``lbfgsb``: :class:`jaxopt.LBFGSB` on ½‖r‖² with the box bounds.

Bounds on the other two are kept by projecting each trial point onto the box. A fit runs
in stages over growing windows of fitted frames (``fit.optimiser.windows``): over a short
window the motion depends on the constants almost linearly, so the first stage is nearly
convex, and the later ones refine its answer (``../shared/notes/fitting-measurements.md``).
One compiled step serves every stage (the window is a traced argument of the rollout).

A stage stops when the solver's own test is met (converged), after ``max_steps`` steps, or
after ``stall_steps`` steps without an accepted one; the reason is recorded, and a fit
whose last stage did not converge says so.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from tqdm.auto import tqdm

from clothjax.atomic import atomic_output

from .config import OptimiserConfig
from .problem import FAILED_RESIDUAL, FreeParameters, Problem


def windows_for(spec, n_fitted: int) -> list[int]:
    """Window sizes (fitted frames) of the stages: ``auto`` doubles from 4, ``all`` is one
    stage, a list is used as given (it must increase and end at ``n_fitted``)."""
    if spec == "all" or n_fitted <= 4:
        return [n_fitted]
    if spec == "auto":
        out, w = [], 4
        while w < n_fitted:
            out.append(w)
            w *= 2
        return out + [n_fitted]
    ws = list(spec)
    if any(b <= a for a, b in zip(ws, ws[1:])) or ws[-1] != n_fitted:
        raise ValueError(f"fit.optimiser.windows: expected increasing frame counts ending at the {n_fitted} "
                         f"fitted frames, got {ws}")
    return ws


@dataclass
class StageResult:
    """One window stage: ``window`` (fitted frames), steps taken and accepted, final θ and loss
    (½‖r‖²), whether the solver's test was met, its result ``code`` (one of :data:`RESULT_CODES`)
    and why it stopped, in words."""

    window: int
    steps: int
    accepted: int
    theta: list
    loss: float
    converged: bool
    reason: str
    code: str = "running"


RESULT_CODES = ("running", "converged", "max_steps", "stalled", "solver_error", "simulation_failed",
                "derivative_failed", "nothing_to_fit")


@dataclass
class FitRun:
    """One start of a fit: its θ₀, the stages, and the history of every step (dicts of
    ``stage``, ``window``, ``step``, ``theta`` (the point evaluated), ``loss`` there,
    ``accepted``, ``best_loss``)."""

    start: int
    theta0: list
    stages: list[StageResult] = field(default_factory=list)
    history: list[dict] = field(default_factory=list)
    final_eval: tuple | None = field(default=None, repr=False, compare=False)
    """(r, J, rollout) at the final θ over the whole window, when the optimiser kept them
    (Levenberg–Marquardt); not checkpointed."""

    @property
    def done(self) -> bool:
        return bool(self.stages) and self.stages[-1].code != "running"

    @property
    def final(self) -> StageResult:
        return self.stages[-1]


def _to_jsonable(run: FitRun) -> dict:
    return {"start": run.start, "theta0": run.theta0, "stages": [asdict(s) for s in run.stages],
            "history": run.history}


def _from_jsonable(d: dict) -> FitRun:
    return FitRun(start=d["start"], theta0=d["theta0"], stages=[StageResult(**s) for s in d["stages"]],
                  history=d["history"])


_TRIAL_LOSS = [math.nan]
"""Loss at the point the last optimistix step evaluated (set by :func:`_keep_trial`)."""


def _keep_trial(loss_this_step=None, **_):
    # optimistix's ``verbose`` hook: record the trial point's loss, accepted or not.
    if loss_this_step is not None:
        jax.debug.callback(lambda v: _TRIAL_LOSS.__setitem__(0, float(v)), loss_this_step[1])


def _lm_fn(y, args):
    # r(θ₀) + J(θ₀)(θ − θ₀) at θ₀ = θ: the value is r(θ), the linearisation the dense J. The
    # aux (kept by optimistix for the accepted point) is J and the rollout, for the report.
    problem, window = args
    y0 = jax.lax.stop_gradient(y)
    r0, J, rollout = jax.lax.stop_gradient(_value_and_jacfwd(lambda t: problem.residuals_and_rollout(t, window),
                                                             y0, has_aux=True))
    return r0 + J @ (y - y0), (J, rollout)


def _loss_fn(y, args):
    problem, window = args
    r = problem.residuals(y, window)
    return 0.5 * jnp.sum(r * r), None


def _loss_and_grad(y, problem, window):
    return jax.value_and_grad(lambda t: _loss_fn(t, (problem, window))[0])(y)


@functools.lru_cache(maxsize=None)
def _solver(method: str, rtol: float, atol: float, max_steps: int):
    # One solver object per setting, so compiled steps are shared between fits.
    if method == "levenberg_marquardt":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol, verbose=_keep_trial)
    if method == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol, verbose=_keep_trial)
    import jaxopt

    return jaxopt.LBFGSB(fun=_loss_and_grad, value_and_grad=True, maxiter=max_steps, tol=atol, jit=False)


def _fn_of(method: str):
    return _lm_fn if method == "levenberg_marquardt" else _loss_fn


def _f_struct(method: str, n_resid: int):
    return jax.ShapeDtypeStruct((n_resid,) if method == "levenberg_marquardt" else (), jnp.float64)


@eqx.filter_jit
def _init(solver, method, n_resid, y, bounds, problem, window):
    if method == "lbfgsb":
        return solver.init_state(y, bounds, problem, window)
    fn = _fn_of(method)
    aux_struct = jax.eval_shape(lambda: fn(y, (problem, window))[1])
    return solver.init(fn, y, (problem, window), {}, _f_struct(method, n_resid), aux_struct, frozenset())


@eqx.filter_jit
def _step(solver, method, y, state, bounds, problem, window):
    """One step: (y, state, loss at y, solver ok, done, the point evaluated, accepted count)."""
    lo, hi = bounds
    if method == "lbfgsb":
        trial = y
        y, state = solver.update(y, state, bounds, problem, window)
        jax.debug.callback(lambda v: _TRIAL_LOSS.__setitem__(0, float(v)), state.value)
        return y, state, state.value, jnp.asarray(True), state.error <= solver.tol, trial, state.iter_num
    fn = _fn_of(method)
    trial = state.y_eval
    y, state, _ = solver.step(fn, y, (problem, window), {}, state, frozenset())
    state = eqx.tree_at(lambda s: s.y_eval, state, jnp.clip(state.y_eval, lo, hi))
    done, result = solver.terminate(fn, y, (problem, window), {}, state, frozenset())
    loss = _loss_of(state)
    if method == "levenberg_marquardt":
        decrement = gauss_newton_decrement(state.aux[0], state.f_info.residual, y, lo, hi)
        done = done | ((decrement <= solver.rtol * loss + solver.atol ** 2) & (state.num_accepted_steps > 1))
    return y, state, loss, result == optx.RESULTS.successful, done, trial, state.num_accepted_steps


def gauss_newton_decrement(J, r, y, lo, hi):
    """½ gᵀ(J_FᵀJ_F)⁺g_F (g = Jᵀr): the decrease of ½‖r‖² that an undamped Gauss–Newton step
    over the free constants F predicts, with J ``(n_resid, n_theta)``, r ``(n_resid,)``, and
    y, lo, hi ``(n_theta,)`` in the fitted (log) coordinates. Below rtol·loss a fit is done,
    even where undetermined directions keep θ moving (optimistix's Cauchy test also needs θ
    to stop). A constant held at a bound by a gradient pointing out of the box is not free:
    no step inside the bounds lowers the loss along it."""
    g = J.T @ r
    at_lo = (y <= lo + 1e-12 * (1.0 + jnp.abs(lo))) & (g > 0)
    at_hi = (y >= hi - 1e-12 * (1.0 + jnp.abs(hi))) & (g < 0)
    free = ~(at_lo | at_hi)
    Jf, gf = jnp.where(free[None, :], J, 0.0), jnp.where(free, g, 0.0)
    return 0.5 * gf @ jnp.linalg.lstsq(Jf.T @ Jf, gf, rcond=1e-12)[0]


class _Stepper:
    """The compiled init and step of one method on a ``Problem`` passed as a traced argument."""

    def __init__(self, method: str, cfg: OptimiserConfig, n_resid: int, lo: np.ndarray, hi: np.ndarray):
        self.method, self.n_resid = method, n_resid
        self.bounds = (jnp.asarray(lo), jnp.asarray(hi))
        self.solver = _solver(method, float(cfg.rtol), float(cfg.atol), int(cfg.max_steps))
        self.trial_loss = _TRIAL_LOSS

    def init(self, y, problem, window):
        return _init(self.solver, self.method, self.n_resid, jnp.asarray(y), self.bounds, problem, window)

    def step(self, y, state, problem, window):
        return _step(self.solver, self.method, y, state, self.bounds, problem, window)


def _value_and_jacfwd(f, y, *, has_aux=False):
    """f(y) and its Jacobian by forward mode, with the primal computed once (jax.linearize);
    with ``has_aux``, f returns (value, aux) and so does this, as (value, J, aux)."""
    out = jax.linearize(f, y, has_aux=has_aux)
    J = jax.vmap(out[1], out_axes=1)(jnp.eye(y.shape[0], dtype=y.dtype))
    return (out[0], J, out[2]) if has_aux else (out[0], J)


@eqx.filter_jit
def residuals_and_jacobian(problem: Problem, theta, window):
    """r(θ) and J = ∂r/∂θ (forward mode) over the first ``window`` fitted frames."""
    return _value_and_jacfwd(lambda t: problem.residuals(t, window), theta)


@eqx.filter_jit
def _residuals_and_rollout(problem: Problem, theta, window):
    return problem.residuals_and_rollout(theta, window)


@eqx.filter_jit
def rollout_at(problem: Problem, theta, window):
    """The rollout at θ over the first ``window`` fitted frames."""
    return problem.rollout(theta, window)


def _loss_of(state) -> jax.Array:
    f = state.f_info
    if hasattr(f, "residual"):
        return 0.5 * jnp.sum(f.residual ** 2)
    return f.f


class Checkpoint:
    """``<folder>/progress.json`` (every start's stages and history) plus the running stage's
    solver state (``solver_state.eqx``), both written atomically after every step."""

    def __init__(self, folder: Path | None, fingerprint: str):
        self.folder = folder
        self.fingerprint = fingerprint

    def save(self, runs: list[FitRun], y=None, state=None) -> None:
        if self.folder is None:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        if state is not None:
            with atomic_output(self.folder / "solver_state.eqx") as tmp:
                eqx.tree_serialise_leaves(tmp, (jnp.asarray(y), state))
        with atomic_output(self.folder / "progress.json") as tmp:
            Path(tmp).write_text(json.dumps({"fingerprint": self.fingerprint,
                                             "runs": [_to_jsonable(r) for r in runs]}))

    def load(self) -> list[FitRun] | None:
        if self.folder is None or not (self.folder / "progress.json").is_file():
            return None
        data = json.loads((self.folder / "progress.json").read_text())
        if data.get("fingerprint") != self.fingerprint:
            raise ValueError(f"{self.folder}: the checkpoint belongs to a different configuration or capture; "
                             "remove it or run without --resume")
        return [_from_jsonable(r) for r in data["runs"]]

    def load_state(self, template_y, template_state):
        return eqx.tree_deserialise_leaves(self.folder / "solver_state.eqx", (jnp.asarray(template_y), template_state))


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
        r, rollout = _residuals_and_rollout(problem, jnp.zeros(0), jnp.asarray(windows[-1]))
        r = np.asarray(r)
        return [FitRun(start=0, theta0=[], stages=[StageResult(
            window=windows[-1], steps=0, accepted=0, theta=[], loss=float(0.5 * r @ r), converged=True,
            reason="no free parameters: nothing to fit", code="nothing_to_fit")], final_eval=(r, np.zeros((r.size, 0)), rollout))]
    thetas = starts(free, cfg)
    runs = (checkpoint.load() if resume else None) or []
    lo, hi = free.theta_bounds()
    stepper = _Stepper(cfg.method, cfg, problem.n_residuals, lo, hi)
    for s, th0 in enumerate(thetas):
        if s >= len(runs):
            runs.append(FitRun(start=s, theta0=[float(t) for t in th0]))
        run = runs[s]
        y = jnp.asarray(th0)
        for g, window in enumerate(windows):
            w = jnp.asarray(window)
            if g < len(run.stages) and run.stages[g].code != "running":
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
    while stage.code == "running":
        y, state, loss, ok, done, trial, n_acc = stepper.step(y, state, problem, w)
        jax.effects_barrier()
        stage.steps += 1
        acc = int(n_acc) > stage.accepted
        stage.accepted = int(n_acc)
        since = 0 if acc else since + 1
        stage.loss = float(loss)
        stage.theta = [float(t) for t in np.asarray(y)]
        rec = {"start": run.start, "stage": g, "window": stage.window, "step": stage.steps,
               "theta": [float(t) for t in np.asarray(trial)], "loss": _TRIAL_LOSS[0],
               "accepted": acc, "best_loss": stage.loss}
        run.history.append(rec)
        if bool(done):
            stage.reason = {"levenberg_marquardt": "converged (Gauss–Newton decrement ≤ rtol·loss, or optimistix's "
                                                   "Cauchy test on θ and the residuals)",
                            "bfgs": "converged (optimistix's Cauchy test on θ and the loss)",
                            "lbfgsb": "converged (projected-gradient error ≤ atol)"}[stepper.method]
            stage.code = "converged"
            if not bool(ok):
                stage.reason = "solver error: the linear solve or line search failed: not converged"
                stage.code = "solver_error"
        elif stage.steps >= cfg.max_steps:
            stage.reason = f"max_steps ({cfg.max_steps}) reached: not converged"
            stage.code = "max_steps"
        elif since >= cfg.stall_steps:
            stage.reason = f"no accepted step in {cfg.stall_steps} tries: not converged"
            stage.code = "stalled"
        if stage.code != "running" and _simulation_failed(problem, stage.loss):
            stage.reason = ("the simulation fails at these constants (every residual is FAILED_RESIDUAL, so the "
                            "optimiser has no gradient): a solve broke down or, with newton_iterations, a step did not "
                            "converge; try a smaller dt, more newton_iterations or another start: not converged")
            stage.code = "simulation_failed"
        if stage.code != "running" and stepper.method == "levenberg_marquardt":
            J, rollout = state.aux
            run.final_eval = (np.asarray(state.f_info.residual), np.asarray(J), rollout)
            if stage.code != "simulation_failed" and not np.all(np.isfinite(run.final_eval[1])):
                stage.reason = ("the Jacobian is not finite at these constants although the simulation runs: a "
                                "derivative solve did not converge (the tangent MPCG to simulation.derivative_cg_tol "
                                "or, with newton_iterations, the derivative iteration within its cap); try a "
                                "smaller dt, a looser derivative_cg_tol or more newton_iterations: not converged")
                stage.code = "derivative_failed"
        stage.converged = stage.code == "converged"
        checkpoint.save(runs, y, state)
        if on_step:
            on_step(rec)
        bar.set_postfix_str(f"loss {stage.loss:.4g} " + " ".join(
            f"{n}={v:.3g}" for n, v in zip(free.names, free.values(np.asarray(y)))))
        bar.update(1)
    bar.close()
    return y


def _simulation_failed(problem: Problem, loss: float) -> bool:
    """Whether ``loss`` is a failed rollout's: ½·N·FAILED_RESIDUAL² (:mod:`fitting.problem`)."""
    return loss >= 0.5 * problem.n_residuals * FAILED_RESIDUAL ** 2 * (1 - 1e-9)


def best_run(runs: list[FitRun]) -> FitRun:
    """The start with the lowest final loss (a non-finite loss never wins)."""
    return min(runs, key=lambda r: r.final.loss if math.isfinite(r.final.loss) else math.inf)
