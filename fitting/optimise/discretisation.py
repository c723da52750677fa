"""Is the fit converged in its timestep? The constants one Gauss–Newton step would move to at h/2.

The fitted constants are those of the simulator at step h (an implicit integrator's numerical
damping trades off against the damping constants). The check rebuilds the problem at h/2 (the
same capture, scene and θ layout, twice the substeps), evaluates r and J there at the fit's θ̂,
and takes one Gauss–Newton step Δθ = −(JᵀJ)⁺Jᵀr over the entries of θ the fit determines (a
constant the data do not pin is held: along it the step means nothing): the first-order change
of the fit if it were redone at h/2. A constant whose change exceeds its standard error is "not converged in h": its
value depends on the step more than the data pin it, and it should be refitted at a smaller h.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from fitting.model.parameters import FreeParameters
from fitting.model.problem import Problem
from fitting.optimise.covariance import pinv_or_nan
from fitting.optimise.solvers import residuals_and_jacobian


def half_step_check(problem_half: Problem, free: FreeParameters, theta, se_theta, *, held=None) -> dict:
    """Per constant: ``value_at_h2`` (natural units), ``change_at_h2`` (relative for a log
    constant, absolute otherwise), ``change_over_se`` and ``verdict`` ("converged in h" or
    "not converged in h"); plus ``loss_at_h2`` at θ̂ and ``ok`` (False where the rollout or its
    Jacobian at h/2 is not finite, and then every change is None).

    ``problem_half``: the problem at h/2; ``theta`` (n_theta,) the fit's θ̂; ``se_theta`` (p,)
    the constants' SEs in θ; ``held`` (p,) bool, constants held at θ̂ (not determined), whose
    change is None and verdict "held (not determined)"."""
    theta = np.asarray(theta, float)
    r, J = residuals_and_jacobian(problem_half, jnp.asarray(theta), jnp.asarray(problem_half.frame_index.shape[0]))
    r, J = np.asarray(r), np.asarray(J)
    ok = bool(np.all(np.isfinite(r)) and np.all(np.isfinite(J)))
    out = {"loss_at_h2": float(0.5 * r @ r) if np.all(np.isfinite(r)) else None, "ok": ok, "constants": {}}
    p = len(free.names)
    held = np.zeros(p, bool) if held is None else np.asarray(held, bool)
    if ok:
        move = np.concatenate([~held, np.ones(len(theta) - p, bool)])
        step = np.zeros_like(theta)
        Jm = J[:, move]
        step[move] = -pinv_or_nan(Jm.T @ Jm, rcond=1e-14) @ (Jm.T @ r)
        new = theta + step
        lo, hi = free.theta_bounds()
        new[:p] = np.clip(new[:p], lo[:p], hi[:p])
        v0, v1 = free.values(theta), free.values(new)
    for i, name in enumerate(free.names):
        if ok and held[i]:
            out["constants"][name] = {"value_at_h2": None, "change_at_h2": None, "change_over_se": None,
                                      "verdict": "held (not determined)"}
            continue
        if not ok:
            out["constants"][name] = {"value_at_h2": None, "change_at_h2": None, "change_over_se": None,
                                      "verdict": "unknown (the rollout or its Jacobian at h/2 is not finite)"}
            continue
        d = float(new[i] - theta[i])
        change = (math.exp(d) - 1.0) if free.log[i] else float(v1[i] - v0[i])
        z = abs(d) / float(se_theta[i]) if float(se_theta[i]) > 0 and math.isfinite(float(se_theta[i])) else math.inf
        out["constants"][name] = {"value_at_h2": float(v1[i]), "change_at_h2": change, "change_over_se": z,
                                  "verdict": "converged in h" if z <= 1.0 else "not converged in h"}
    return out
