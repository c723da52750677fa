"""Fixed-step rollouts: a ``lax.scan`` over steps, differentiable in both modes."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name
from jaxtyping import Array, Float, Int

from .forces import FORCE_TERMS, force_terms_finite
from .model import ClothModel, Control, State, no_control
from .mpcg import SOLUTION_NAME
from .params import ClothParams
from .results import (FAILURE_TERMS, NEWTON_FAILED, NONFINITE, SOLVE_FAILED, SUCCESS, SimulationError,
                      describe_failure)
from .step import SolverConfig, StepStats, step_carrying


class Rollout(eqx.Module):
    """What :func:`simulate` returns.

    times: ``(n_frames,)`` s, the frame times t₀ + (k+1)·substeps·dt.
    x, v: ``(n_frames, n_vert, 3)`` positions (m) and velocities (m/s) at the frames.
    stats: :class:`~clothjax.step.StepStats` with ``(n_steps,)`` leaves.
    final_state: the :class:`~clothjax.model.State` after the last step.
    result: ``SUCCESS`` (0), ``NONFINITE`` (1), ``SOLVE_FAILED`` (2: an MPCG solve broke
        down — its final relative residual exceeded 1, i.e. the system was not positive
        definite — and its result was discarded) or ``NEWTON_FAILED`` (3: with
        ``SolverConfig.newton_iterations``, a step did not converge; its result was discarded).
    failed_step: first step whose result was non-finite (−1 if none); the state is
        frozen at the last finite one from then on.
    failed_term: index into :data:`~clothjax.results.FAILURE_TERMS` (−1 if none).
    """

    times: Float[Array, " n_frames"]
    x: Float[Array, "n_frames n_vert 3"]
    v: Float[Array, "n_frames n_vert 3"]
    stats: StepStats
    final_state: State
    result: Int[Array, ""]
    failed_step: Int[Array, ""]
    failed_term: Int[Array, ""]

    def save(self, path) -> None:
        """Write frames, times, step statistics and result to an ``.npz`` (atomic)."""
        from .export import save_npz

        stats = {f"stats_{k}": np.asarray(getattr(self.stats, k))
                 for k in StepStats.__dataclass_fields__}
        save_npz(path, times=np.asarray(self.times), x=np.asarray(self.x), v=np.asarray(self.v),
                 result=np.asarray(self.result), failed_step=np.asarray(self.failed_step),
                 failed_term=np.asarray(self.failed_term), **stats)


class _Carry(eqx.Module):
    state: State
    failed_step: Int[Array, ""]
    failed_term: Int[Array, ""]
    result: Int[Array, ""]
    n_done: Int[Array, ""]
    derivative_carry: Float[Array, "2 3 n_vert"] | None = None


STEP_OK_NAME = "rollout_step_ok"
"""Name of each step's "accepted" flag, which chunked checkpointing keeps with its Δv."""


def _guarded_step(model, params, control, dt, cfg, carry: _Carry):
    new, stats, d_carry = step_carrying(model, params, carry.state, control, dt, cfg,
                                        carry.derivative_carry)
    # A solve whose residual ends above its starting value (relative residual > 1) has broken
    # down (an indefinite system); its result is discarded like a non-finite one.
    solved = stats.cg_residual <= 1.0
    forces_ok = stats.forces_finite
    converged = stats.newton_converged
    # new.v = v + Δv (v finite), so a non-finite solve shows in new.v.
    ok = checkpoint_name(jnp.all(jnp.isfinite(new.x)) & jnp.all(jnp.isfinite(new.v)) & forces_ok & solved
                         & converged, STEP_OK_NAME)
    already = carry.failed_step >= 0
    # Which force term exploded is worked out once, after the rollout (_name_failed_term).
    term = jnp.where(forces_ok, FAILURE_TERMS.index("linear solve"), _FORCE_TERM_PENDING)
    code = jnp.where(forces_ok & ~solved, SOLVE_FAILED,
                     jnp.where(forces_ok & ~converged, NEWTON_FAILED, NONFINITE))
    newly = ~ok & ~already
    keep = ~ok | already
    state = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), carry.state, new)
    return _Carry(state=state,
                  failed_step=jnp.where(newly, carry.n_done, carry.failed_step),
                  failed_term=jnp.where(newly, term, carry.failed_term),
                  result=jnp.where(newly, code, carry.result),
                  n_done=carry.n_done + 1, derivative_carry=d_carry), stats


_FORCE_TERM_PENDING = -2


def _name_failed_term(model, params, carry: _Carry) -> _Carry:
    """Resolve a failure in the forces to the first non-finite term of FAILURE_TERMS. The
    state is frozen at the start of the failing step, where the forces were evaluated."""
    pending = carry.failed_term == _FORCE_TERM_PENDING
    flags = jax.lax.cond(pending, lambda: force_terms_finite(model, params, carry.state.x, carry.state.v),
                         lambda: jnp.ones(len(FORCE_TERMS), bool))
    named = jnp.where(jnp.all(flags), FAILURE_TERMS.index("linear solve"), jnp.argmin(flags))
    return eqx.tree_at(lambda c: c.failed_term, carry, jnp.where(pending, named, carry.failed_term))


def _largest_divisor_at_most(n: int, k: int) -> int:
    for d in range(min(n, k), 0, -1):
        if n % d == 0:
            return d
    return 1


def _rollout(model, params, state0, control, dt, *, n_frames, substeps, cfg, checkpoint_every,
             checkpoint_solutions=True, active_frames=None):
    # Each step is rematerialised in reverse mode, except its solution Δv (MPCG's or Newton's),
    # which is saved: recomputing the step's residuals then costs element work, not another
    # solve. With Newton iterations its accepted flag is saved too (its recomputation would
    # re-run the iterations, whose statistics it depends on).
    saved = (SOLUTION_NAME, STEP_OK_NAME) if cfg.newton_iterations else (SOLUTION_NAME,)
    one_step = jax.checkpoint(
        lambda carry: _guarded_step(model, params, control, dt, cfg, carry),
        policy=jax.checkpoint_policies.save_only_these_names(*saved))

    def run_frame(carry):
        return jax.lax.scan(lambda c, __: one_step(c), carry, None, length=substeps)

    def frame(carry, k):
        if active_frames is None:
            carry, stats = run_frame(carry)
        else:
            # Frames from active_frames on hold the state and cost no step. The predicate is
            # not a tangent, so under jvp/vmap (jacfwd) this stays a branch, not a select.
            def hold(c):
                c_shapes, s_shapes = jax.eval_shape(run_frame, c)
                c = jax.tree_util.tree_map(lambda a, s: a.astype(s.dtype), c, c_shapes)
                return c, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), s_shapes)

            carry, stats = jax.lax.cond(k < active_frames, run_frame, hold, carry)
        return carry, (carry.state.x, carry.state.v, carry.state.t, stats)

    init_ok = jnp.all(jnp.isfinite(state0.x)) & jnp.all(jnp.isfinite(state0.v))
    carry = _Carry(state=state0, failed_step=jnp.where(init_ok, -1, 0),
                   failed_term=jnp.where(init_ok, -1, len(FAILURE_TERMS) - 1),
                   result=jnp.where(init_ok, SUCCESS, NONFINITE),
                   n_done=jnp.zeros((), jnp.int32),
                   derivative_carry=(jnp.zeros((2, 3, model.n_vertices), state0.x.dtype)
                                     if cfg.derivative_warm_start else None))
    frame_index = jnp.arange(n_frames)
    if checkpoint_every is None:
        carry, out = jax.lax.scan(frame, carry, frame_index)
    else:
        # Two-level checkpointing: chunk-boundary carries are kept for reverse mode, and
        # each chunk is recomputed (its steps are themselves checkpointed). With
        # checkpoint_solutions, each step's Δv and accepted flag are kept too: the recompute
        # then only re-adds x + h(v + Δv) and v + Δv, with no CG and no element code (the
        # forces, Jacobians and solve are rematerialised by the step's own checkpoint)
        # (benchmarks/RESULTS.md, "checkpoint_every and checkpoint_solutions").
        chunk = _largest_divisor_at_most(n_frames, checkpoint_every)
        policy = (jax.checkpoint_policies.save_only_these_names(SOLUTION_NAME, STEP_OK_NAME)
                  if checkpoint_solutions else None)

        def chunk_body(c, ks):
            return jax.lax.scan(frame, c, ks)

        chunk_body = jax.checkpoint(chunk_body, policy=policy)

        carry, out = jax.lax.scan(chunk_body, carry, frame_index.reshape(n_frames // chunk, chunk))
        out = jax.tree_util.tree_map(lambda a: a.reshape((n_frames,) + a.shape[2:]), out)
    carry = _name_failed_term(model, params, carry)
    xs, vs, ts, stats = out
    stats = jax.tree_util.tree_map(lambda a: a.reshape((n_frames * substeps,) + a.shape[2:]), stats)
    return Rollout(times=ts, x=xs, v=vs, stats=stats, final_state=carry.state, result=carry.result,
                   failed_step=carry.failed_step, failed_term=carry.failed_term)


_rollout_jit = eqx.filter_jit(_rollout)


def simulate(model: ClothModel, params: ClothParams, state0: State, control: Control | None = None,
             *, dt, n_frames: int, substeps: int = 1, solver: SolverConfig = SolverConfig(),
             checkpoint_every: int | None = None, checkpoint_solutions: bool = True,
             active_frames=None, throw: bool = True) -> Rollout:
    """Roll the cloth forward with fixed steps of ``dt`` seconds.

    Args:
        model, params, state0: the cloth (see :func:`~clothjax.model.make_model`,
            :class:`~clothjax.params.ClothParams`, :func:`~clothjax.model.initial_state`).
        control: scripted handles (:func:`~clothjax.model.make_control`), or None.
        dt: the step, s (an array is fine: it is traced, so sweeping it does not
            recompile, and it can be differentiated).
        n_frames: number of output frames.
        substeps: steps per frame; frames are at t₀ + (k+1)·substeps·dt, so several
            substeps can fall in each capture frame.
        solver: :class:`~clothjax.step.SolverConfig`.
        checkpoint_every: for reverse mode over long rollouts, keep only every
            ``checkpoint_every``-th frame's state and recompute the rest (memory
            O(n_frames/checkpoint_every + checkpoint_every·substeps) states, plus each
            step's Δv under ``checkpoint_solutions``). Each step is always rematerialised
            in reverse mode, without re-running its CG. ``None``: every step's state is kept.
        checkpoint_solutions: with ``checkpoint_every``, also keep every step's MPCG solution
            Δv (3·n_vertices floats per step, a sixth of a state), so that recomputing a
            chunk runs neither CG nor element code. ``False``: memory is the chunk states
            alone, and reverse mode runs every step once more.
        active_frames: simulate only the first ``active_frames`` frames (an integer, which
            may be traced: changing it does not recompile); later frames repeat the last
            simulated state, their step statistics are zero, and they cost nothing. A fit
            over a growing time window uses it to share one compiled rollout. ``None``: all.
        throw: raise :class:`~clothjax.results.SimulationError` on a failure (NaN/Inf, naming
            the step and force term; a broken-down solve; a step whose Newton iterations did
            not converge); with ``throw=False`` inspect ``Rollout.result``.

    Works under ``jax.grad``, ``jax.jvp``, ``jax.jacfwd`` and ``jax.vmap`` with
    respect to ``params``, ``state0`` and ``dt``.
    """
    if int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"simulate: n_frames must be a positive integer, got {n_frames!r}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"simulate: substeps must be a positive integer, got {substeps!r}")
    if checkpoint_every is not None and (int(checkpoint_every) != checkpoint_every or checkpoint_every < 1):
        raise ValueError(f"simulate: checkpoint_every must be a positive integer or None, got {checkpoint_every!r}")
    if not isinstance(checkpoint_solutions, bool):
        raise ValueError(f"simulate: checkpoint_solutions must be True or False, got {checkpoint_solutions!r}")
    if active_frames is not None and not isinstance(active_frames, jax.core.Tracer):
        a = np.asarray(active_frames)
        if a.shape != () or not np.issubdtype(a.dtype, np.integer) or not 0 <= int(a) <= n_frames:
            raise ValueError(f"simulate: active_frames must be an integer in [0, n_frames={n_frames}] "
                             f"or None, got {active_frames!r}")
    if not isinstance(solver, SolverConfig):
        raise ValueError("simulate: solver must be a clothjax.SolverConfig")
    if not isinstance(dt, jax.core.Tracer):
        dt_arr = np.asarray(dt, dtype=float)
        if dt_arr.shape != () or not np.isfinite(dt_arr) or dt_arr <= 0:
            raise ValueError(f"simulate: dt must be a positive finite time step in seconds, got {dt!r}")
    if state0.x.shape != (model.n_vertices, 3):
        raise ValueError(f"simulate: state0.x has shape {state0.x.shape}, the model has "
                         f"{model.n_vertices} vertices")
    control = no_control() if control is None else control
    dt = jnp.asarray(dt, dtype=state0.x.dtype)
    out = _rollout_jit(model, params, state0, control, dt, n_frames=int(n_frames),
                       substeps=int(substeps), cfg=solver,
                       checkpoint_every=None if checkpoint_every is None else int(checkpoint_every),
                       checkpoint_solutions=checkpoint_solutions,
                       active_frames=None if active_frames is None else jnp.asarray(active_frames, jnp.int32))
    if throw:
        out = _raise_on_failure(out)
    return out


def _raise_on_failure(out: Rollout) -> Rollout:
    try:
        failed_step = int(out.failed_step)
    except jax.errors.ConcretizationTypeError:
        # Inside a user's jit/grad: the step number is not known on the host here.
        later = " (run with throw=False outside jit to get the step)"
        msgs = ["simulation became non-finite: the " + t + " term exploded" + later for t in FAILURE_TERMS]
        msgs += ["simulation failed: an MPCG linear solve broke down" + later,
                 "simulation failed: the Newton iterations did not converge a step" + later]
        which = jnp.where(out.result == SOLVE_FAILED, len(FAILURE_TERMS),
                          jnp.where(out.result == NEWTON_FAILED, len(FAILURE_TERMS) + 1,
                                    jnp.maximum(out.failed_term, 0)))
        return eqx.branched_error_if(out, out.failed_step >= 0, which, msgs)
    if failed_step >= 0:
        t = float(out.stats.t[failed_step]) if failed_step < out.stats.t.shape[0] else 0.0
        raise SimulationError(describe_failure(failed_step, int(out.failed_term), t, int(out.result)))
    return out
