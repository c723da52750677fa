"""The optimisers' compiled init and step, and the rollout's residuals and Jacobian.

The optimisers are the libraries' own solvers, stepped from Python by :mod:`fitting.optimise.stages`:

* ``levenberg_marquardt``: :class:`optimistix.LevenbergMarquardt` on r(θ). The residual
  function hands optimistix its Jacobian already materialised by one ``jax.jacfwd``
  through the rollout per step (forward mode: one tangent per free constant), written as
  r(θ₀) + J(θ₀)(θ − θ₀) at θ₀ = θ, so the trust-region solver's matrix products are dense
  ones rather than further passes through the simulator.
* ``bfgs``: :class:`optimistix.BFGS` on ½‖r‖², gradients by reverse mode.
* ``lbfgsb``: :class:`jaxopt.LBFGSB` on ½‖r‖² with the box bounds.

Bounds on the other two are kept by projecting each trial point onto the box. A step returns
the loss at the point it evaluated (accepted or not) as one of its outputs.
"""

from __future__ import annotations

import contextvars
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from fitting.config import OptimiserConfig
from fitting.model.problem import Problem


_TRIAL_SINK: contextvars.ContextVar[list | None] = contextvars.ContextVar("trial_loss", default=None)
"""Where :func:`_keep_trial` puts the trial loss while :func:`_step` is being traced."""


def _keep_trial(loss_this_step=None, **_):
    # optimistix's ``verbose`` hook, called once while a step is traced: hand the loss at the
    # point this step evaluated (a value of that trace) to _step, which returns it.
    sink = _TRIAL_SINK.get()
    if sink is not None and loss_this_step is not None:
        sink.append(loss_this_step[1])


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
    """One step: (y, state, loss at y, solver ok, done, the point evaluated, the loss there,
    accepted count)."""
    lo, hi = bounds
    if method == "lbfgsb":
        trial = y
        y, state = solver.update(y, state, bounds, problem, window)
        return (y, state, state.value, jnp.asarray(True), state.error <= solver.tol, trial, state.value,
                state.iter_num)
    fn = _fn_of(method)
    trial = state.y_eval
    sink = []
    token = _TRIAL_SINK.set(sink)
    try:
        y, state, _ = solver.step(fn, y, (problem, window), {}, state, frozenset())
    finally:
        _TRIAL_SINK.reset(token)
    state = eqx.tree_at(lambda s: s.y_eval, state, jnp.clip(state.y_eval, lo, hi))
    done, result = solver.terminate(fn, y, (problem, window), {}, state, frozenset())
    loss = loss_of(state)
    if method == "levenberg_marquardt":
        decrement = gauss_newton_decrement(state.aux[0], state.f_info.residual, y, lo, hi)
        done = done | ((decrement <= solver.rtol * loss + solver.atol ** 2) & (state.num_accepted_steps > 1))
    return y, state, loss, result == optx.RESULTS.successful, done, trial, sink[-1], state.num_accepted_steps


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


class Stepper:
    """The compiled init and step of one method on a ``Problem`` passed as a traced argument."""

    def __init__(self, method: str, cfg: OptimiserConfig, n_resid: int, lo: np.ndarray, hi: np.ndarray):
        self.method, self.n_resid = method, n_resid
        self.bounds = (jnp.asarray(lo), jnp.asarray(hi))
        self.solver = _solver(method, float(cfg.rtol), float(cfg.atol), int(cfg.max_steps))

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
def residuals_and_rollout(problem: Problem, theta, window):
    return problem.residuals_and_rollout(theta, window)


@eqx.filter_jit
def rollout_at(problem: Problem, theta, window):
    """The rollout at θ over the first ``window`` fitted frames."""
    return problem.rollout(theta, window)


def loss_of(state) -> jax.Array:
    f = state.f_info
    if hasattr(f, "residual"):
        return 0.5 * jnp.sum(f.residual ** 2)
    return f.f
