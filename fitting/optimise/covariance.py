"""Standard errors of fitted constants from the Gauss–Newton approximation at the optimum.

With whitened residuals r(θ) (N components, p free parameters) and J = ∂r/∂θ at θ̂, the
covariance of θ̂ is s²(JᵀJ)⁻¹, with the noise scale s² = ‖r‖²/(N − p) estimated from the
residuals (so a misjudged ``noise_mm`` rescales the errors rather than biasing them). For a
constant fitted in log space, SE(log c) is its relative standard error and the 95 % interval
is c·exp(±1.96 SE). The information matrix of the constants alone (the initial-position
correction, if fitted, profiled out) is decomposed as Σ λ_i e_i e_iᵀ: the eigenvector of the
smallest eigenvalue is the combination of (log) constants the data determine worst.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from fitting.optimise.solvers import residuals_and_jacobian
from fitting.model.parameters import FreeParameters
from fitting.model.problem import Problem

WELL, WEAK = 0.1, 1.0
"""Relative standard errors below WELL are "well determined", above WEAK "not determined"."""


def describe_combination(names, vec, log) -> str:
    """An eigenvector as a readable combination, largest components first."""
    order = np.argsort(-np.abs(vec))
    parts = []
    for i in order:
        if abs(vec[i]) < 0.1 and parts:
            break
        label = f"log {names[i]}" if log[i] else names[i]
        parts.append(f"{'+' if vec[i] >= 0 else '−'}{abs(vec[i]):.2f}·{label}")
    return " ".join(parts).lstrip("+")


def verdict(rel_se: float) -> str:
    if not math.isfinite(rel_se):
        return "not determined"
    return "well determined" if rel_se < WELL else ("weakly determined" if rel_se < WEAK else "not determined")


def _at_bound(t: float, lo: float, hi: float) -> str | None:
    """"lower" or "upper" where θ sits on that bound of the box (the Gauss–Newton interval
    then ignores the bound and the data may want the constant further out), else None."""
    if np.isfinite(lo) and t <= lo + 1e-9 * (1.0 + abs(lo)):
        return "lower"
    if np.isfinite(hi) and t >= hi - 1e-9 * (1.0 + abs(hi)):
        return "upper"
    return None


def pinv_or_nan(A: np.ndarray, **pinv_kw) -> np.ndarray:
    """The pseudo-inverse of a symmetric ``A (p, p)`` (numpy's, ``pinv_kw`` passed on), such as
    JᵀJ, whose pseudo-inverse is θ's Laplace covariance with the noise scale known; all NaN
    where ``A`` is not finite (a Jacobian whose derivative solve failed), where numpy raises."""
    if not np.all(np.isfinite(A)):
        return np.full(A.shape, np.nan)
    return np.linalg.pinv(A, hermitian=True, **pinv_kw)


def noise_scale(rss: float, n: int, p: int) -> tuple[float | None, str | None]:
    """s² = ‖r‖²/(N − p) and None, or None and why not: with fewer than one degree of freedom
    per fitted parameter (N − p < p) the residuals cannot say how large the noise is, so
    no noise scale is reported and the standard errors take each term's ``noise_mm`` as the
    noise (s² = 1)."""
    dof = n - p
    if p and dof < p:
        return None, (f"{n} residuals for {p} fitted parameters leave {dof} degree(s) of freedom, fewer than one "
                      f"per parameter: no noise scale is estimated, and the standard errors take each term's "
                      f"noise_mm as the noise (s² = 1)")
    if not math.isfinite(rss):
        return None, "the residuals are not finite: no noise scale, standard errors with s² = 1"
    return rss / max(dof, 1), None


def gauss_newton(problem: Problem, free: FreeParameters, theta, *, r=None, J=None) -> dict:
    """The uncertainty summary at θ (JSON-able): per-constant value, SE, relative SE, 95 %
    interval, verdict and ``at_bound`` ("lower", "upper" or None); the correlation matrix; the eigen-decomposition of the constants'
    information matrix; N, p, s² (None with ``noise_scale_note`` saying why, :func:`noise_scale`),
    the s² the errors used, and the condition number; and ``cov_theta`` (p, p), the
    constants' Laplace covariance in θ (an array, not written to ``fit.json``). ``r`` and ``J``
    at θ over the whole window are computed if not given."""
    theta = jnp.asarray(theta)
    if r is None or J is None:
        r, J = residuals_and_jacobian(problem, theta, jnp.asarray(problem.frame_index.shape[0]))
    r, J = np.asarray(r), np.asarray(J)
    active = (r != 0) | np.any(J != 0, axis=1)
    N, p = int(active.sum()), J.shape[1]
    s2, dof_note = noise_scale(float(r @ r), N, p)
    s2_used = 1.0 if s2 is None else s2
    JtJ = J.T @ J
    cov = s2_used * pinv_or_nan(JtJ, rcond=1e-14) if p else np.zeros((0, 0))
    nc = len(free.names)
    cov_c = cov[:nc, :nc]
    se = np.sqrt(np.clip(np.diag(cov_c), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_c / np.outer(se, se)
    info = pinv_or_nan(cov_c / s2_used) if nc else np.zeros((0, 0))
    lam, vec = np.linalg.eigh(info) if nc and np.all(np.isfinite(info)) else (np.full(nc, np.nan), np.full((nc, nc), np.nan))
    th, (b_lo, b_hi) = np.asarray(theta), free.theta_bounds()
    values, se_nat, rel = free.values(th), free.natural_se(th, se), free.relative_se(th, se)
    lo, hi = free.interval(th, se)
    constants = {}
    for i, name in enumerate(free.names):
        constants[name] = {"value": float(values[i]), "se": float(se_nat[i]),
                           "se_log": float(se[i]) if free.log[i] else None,
                           "relative_se": float(rel[i]), "interval_95": [float(lo[i]), float(hi[i])],
                           "verdict": verdict(float(rel[i])), "at_bound": _at_bound(th[i], b_lo[i], b_hi[i])}
    eig = [{"eigenvalue": float(lam[k]), "vector": vec[:, k].tolist(),
            "combination": describe_combination(free.names, vec[:, k], free.log)} for k in range(nc)]
    return {"constants": constants, "names": list(free.names),
            "correlation": np.nan_to_num(corr).tolist(), "information_eigen": eig,
            "weakest_combination": eig[0]["combination"] if eig else None,
            "n_residuals": N, "n_parameters": p, "noise_scale_squared": s2, "noise_scale_used": s2_used,
            "noise_scale_note": dof_note, "cov_theta": cov_c,
            "condition_number": float(lam[-1] / lam[0]) if nc and lam[0] > 0 else math.inf}
