"""Adaptive timestepping with the thesis' stretch limit (Table 3.1: 5e-5).

Freecloth (the thesis' simulator) rejected a step when some triangle's stretch
‖w_u‖ or ‖w_v‖ changed by more than the stretch limit in that step; the timestep
was then halved, and doubled again after a run of accepted steps. This module keeps
that scheme for forward runs. It is a host-side loop over one jitted step (the step
size is a traced argument, so changing it never recompiles) and is not meant to be
differentiated: fixed steps (:func:`clothjax.simulate`) are the differentiable path.
"""

from __future__ import annotations

import logging

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from .model import ClothModel, Control, State, no_control
from .results import SimulationError
from .step import SolverConfig, step

log = logging.getLogger(__name__)

_step = eqx.filter_jit(step)


class AdaptiveResult(eqx.Module):
    """Accepted steps of an adaptive run.

    times: ``(n_accepted + 1,)`` s, starting with the initial time.
    x, v: ``(n_accepted + 1, n_vert, 3)`` positions and velocities at those times.
    dt: ``(n_accepted,)`` the size of each accepted step, s.
    n_rejected: how many steps were rejected and retried.
    final_state: the state at the last time.
    """

    times: np.ndarray
    x: np.ndarray
    v: np.ndarray
    dt: np.ndarray
    n_rejected: int
    final_state: State


def simulate_adaptive(model: ClothModel, params, state0: State, control: Control | None = None, *,
                      t_end: float, dt_init: float = 5e-3, dt_max: float = 2e-2, dt_min: float = 1e-6,
                      stretch_limit: float = 5e-5, grow_after: int = 10,
                      solver: SolverConfig = SolverConfig(), progress: bool = True) -> AdaptiveResult:
    """Integrate to ``t_end`` (s) with stretch-limited adaptive steps.

    A step is rejected (and retried at half the size) when any triangle's stretch
    changes by more than ``stretch_limit``, when the result is non-finite, or when
    MPCG (or, with ``solver.newton_iterations``, Newton) did not converge; after ``grow_after`` accepted steps in a row the step
    doubles, up to ``dt_max``. Raises :class:`SimulationError` below ``dt_min``.
    """
    for name, val in (("t_end", t_end), ("dt_init", dt_init), ("dt_max", dt_max), ("dt_min", dt_min),
                      ("stretch_limit", stretch_limit)):
        if not np.isfinite(val) or val <= 0:
            raise ValueError(f"simulate_adaptive: {name} must be positive and finite, got {val!r}")
    if dt_min > dt_init or dt_init > dt_max:
        raise ValueError("simulate_adaptive: need dt_min <= dt_init <= dt_max")
    control = no_control() if control is None else control
    state, dt, streak, rejected = state0, float(dt_init), 0, 0
    t0 = float(state0.t)
    times, xs, vs, dts = [t0], [np.asarray(state0.x)], [np.asarray(state0.v)], []
    bar = tqdm(total=t_end - t0, unit="s", disable=not progress, desc="adaptive")
    while float(state.t) < t_end - 1e-12:
        h = min(dt, t_end - float(state.t))
        new, stats = _step(model, params, state, control, jnp.asarray(h, state.x.dtype), solver)
        ok = (bool(np.all(np.isfinite(np.asarray(new.x)))) and bool(stats.cg_converged)
              and bool(stats.newton_converged)
              and float(stats.max_stretch_change) <= stretch_limit)
        if not ok:
            rejected += 1
            streak = 0
            dt = h / 2.0
            if dt < dt_min:
                raise SimulationError(
                    f"adaptive step fell below dt_min = {dt_min:g} s at t = {float(state.t):.6g} s "
                    f"(stretch change {float(stats.max_stretch_change):.3g}, limit {stretch_limit:g})")
            continue
        state = new
        times.append(float(state.t))
        xs.append(np.asarray(state.x))
        vs.append(np.asarray(state.v))
        dts.append(h)
        bar.update(h)
        streak += 1
        if streak >= grow_after:
            dt, streak = min(2.0 * dt, dt_max), 0
    bar.close()
    log.info("adaptive run: %d steps accepted, %d rejected", len(dts), rejected)
    return AdaptiveResult(times=np.asarray(times), x=np.stack(xs), v=np.stack(vs), dt=np.asarray(dts),
                          n_rejected=rejected, final_state=state)
