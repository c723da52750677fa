"""Standard errors of fitted constants at the optimum: Gauss–Newton's, and a frame-block sandwich.

With whitened residuals r(θ) (N components, p free parameters) and J = ∂r/∂θ at θ̂, the
Gauss–Newton covariance of θ̂ is s²(JᵀJ)⁻¹, with the noise scale s² = ‖r‖²/(N − p) estimated
from the residuals (so a misjudged ``noise_mm`` rescales the errors rather than biasing them);
s² is the reduced χ². It assumes independent residuals. A capture's errors are not: one frame's
stereo depth and (u,v) map err together. The frame-block sandwich (cluster-robust) covariance

    A·(K/(K−1)·Σ_k g_k g_kᵀ)·A,   A = (JᵀJ)⁻¹,   g_k = J_kᵀ r_k (the rows of fitted frame k),

is consistent for any correlation within a frame (White 1980; Liang & Zeger 1986), and needs
K − 1 ≥ p frames. ``intervals="sandwich"`` gives intervals from it where it is defined (else
Gauss–Newton's, and says so); both SEs are reported. For a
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

DETERMINED_RATIO = 2.0
"""A constant whose 95 % interval spans more than this factor (hi/lo) is "not determined"."""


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


def verdict(rel_se: float, lo: float | None = None, hi: float | None = None, at_bound: str | None = None) -> str:
    """"well", "weakly" or "not determined" from the relative SE; "not determined" wherever
    the 95 % interval [lo, hi] spans more than :data:`DETERMINED_RATIO` (or reaches 0) or the
    constant sits on a bound."""
    if not math.isfinite(rel_se) or at_bound is not None:
        return "not determined"
    if lo is not None and hi is not None and (not lo > 0 or not math.isfinite(hi) or hi / lo > DETERMINED_RATIO):
        return "not determined"
    return "well determined" if rel_se < WELL else ("weakly determined" if rel_se < WEAK else "not determined")


def unidentified(J: np.ndarray, *, rtol: float = 1e-10) -> np.ndarray:
    """(p,) bool: the entries of θ that the residuals do not determine at all, a column of J
    (N, p) that is zero (≤ 1e-8 of the largest) or a large component (> 0.1) of a null direction
    of the column-equilibrated JᵀJ (eigenvalue ≤ ``rtol`` of the largest). The pseudo-inverse
    gives such directions zero variance; their SEs are infinite instead."""
    p = J.shape[1]
    if not p or not np.all(np.isfinite(J)):
        return np.zeros(p, bool)
    d = np.linalg.norm(J, axis=0)
    dead = d <= 1e-8 * d.max() if d.max() > 0 else np.ones(p, bool)
    live = ~dead
    out = dead.copy()
    if live.sum() > 1:
        Jl = J[:, live] / d[live]
        lam, vec = np.linalg.eigh(Jl.T @ Jl)
        null = vec[:, lam <= rtol * lam.max()]
        out[np.flatnonzero(live)[np.any(np.abs(null) > 0.1, axis=1)]] = True
    return out


def _infinite_where(cov: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``cov`` with the variance of every ``mask``-ed entry infinite and its covariances zero."""
    if not mask.any():
        return cov
    cov = cov.copy()
    cov[mask, :] = 0.0
    cov[:, mask] = 0.0
    cov[mask, mask] = np.inf
    return cov


def block_sandwich(J: np.ndarray, r: np.ndarray, blocks: np.ndarray) -> np.ndarray | None:
    """The frame-block sandwich covariance (p, p) of θ̂ (module docstring) from J (N, p), r (N,)
    and ``blocks`` (N,) the fitted frame of each residual; None with fewer than p + 1 blocks
    that hold residuals, or where J is not finite."""
    if not np.all(np.isfinite(J)):
        return None
    active = (r != 0) | np.any(J != 0, axis=1)
    ids = np.unique(blocks[active])
    K, p = len(ids), J.shape[1]
    if K - 1 < p:
        return None
    g = np.stack([J[blocks == k].T @ r[blocks == k] for k in ids])        # (K, p) per-frame scores
    A = pinv_or_nan(J.T @ J, rcond=1e-14)
    return A @ ((K / (K - 1)) * (g.T @ g)) @ A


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


def gauss_newton(problem: Problem, free: FreeParameters, theta, *, r=None, J=None,
                 intervals: str = "gauss_newton") -> dict:
    """The uncertainty summary at θ (JSON-able): per-constant value, SE, relative SE, 95 %
    interval, verdict and ``at_bound`` ("lower", "upper" or None), and the Gauss–Newton and
    frame-block sandwich SEs beside them; the correlation matrix; the eigen-decomposition of the
    constants' information matrix; N, p, s² (the reduced χ²; None, with ``noise_scale_note``
    saying why, where :func:`noise_scale` cannot estimate it, and ``noise_scale_used`` = 1) and
    the condition number; which
    covariance the intervals use; and ``cov_theta`` (p, p), that covariance of the constants in
    θ (an array, not written to ``fit.json``). ``intervals``: ``gauss_newton`` or ``sandwich``
    (Gauss–Newton's where the sandwich is not defined). ``r`` and ``J`` at θ over the whole
    window are computed if not given."""
    theta = jnp.asarray(theta)
    if r is None or J is None:
        r, J = residuals_and_jacobian(problem, theta, jnp.asarray(problem.frame_index.shape[0]))
    r, J = np.asarray(r), np.asarray(J)
    active = (r != 0) | np.any(J != 0, axis=1)
    N, p = int(active.sum()), J.shape[1]
    s2_est, s2_note = noise_scale(float(r @ r), N, p)
    s2 = 1.0 if s2_est is None else float(s2_est)
    JtJ = J.T @ J
    cov = s2 * pinv_or_nan(JtJ, rcond=1e-14) if p else np.zeros((0, 0))
    nc = len(free.names)
    sandwich = block_sandwich(J, r, problem.residual_frames()) if intervals == "sandwich" and p else None
    lost = unidentified(J)
    cov = _infinite_where(cov, lost)
    sandwich = None if sandwich is None else _infinite_where(sandwich, lost)
    used = "sandwich" if sandwich is not None else "gauss_newton"
    note = None
    if intervals == "sandwich" and sandwich is None and p:
        note = ("the frame-block sandwich needs more fitted frames than free parameters (or a finite "
                "Jacobian); the intervals are Gauss–Newton's, which assume independent residuals")
    se_gn = np.sqrt(np.clip(np.diag(cov[:nc, :nc]), 0, None))
    cov_c = (sandwich if sandwich is not None else cov)[:nc, :nc]
    se = np.sqrt(np.clip(np.diag(cov_c), 0, None))
    se_sw = np.sqrt(np.clip(np.diag(sandwich[:nc, :nc]), 0, None)) if sandwich is not None else None
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_c / np.outer(se, se)
    info = pinv_or_nan(np.where(np.isinf(cov[:nc, :nc]), 0.0, cov[:nc, :nc]) / s2) if nc else np.zeros((0, 0))
    lam, vec = np.linalg.eigh(info) if nc and np.all(np.isfinite(info)) else (np.full(nc, np.nan), np.full((nc, nc), np.nan))
    th, (b_lo, b_hi) = np.asarray(theta), free.theta_bounds()
    values, se_nat, rel = free.values(th), free.natural_se(th, se), free.relative_se(th, se)
    lo, hi = free.interval(th, se)
    constants = {}
    for i, name in enumerate(free.names):
        bound = _at_bound(th[i], b_lo[i], b_hi[i])
        constants[name] = {"value": float(values[i]), "se": float(se_nat[i]),
                           "se_log": float(se[i]) if free.log[i] else None,
                           "relative_se": float(rel[i]), "interval_95": [float(lo[i]), float(hi[i])],
                           "verdict": verdict(float(rel[i]), float(lo[i]), float(hi[i]), bound), "at_bound": bound,
                           "se_gauss_newton": float(free.natural_se(th, se_gn)[i]),
                           "se_sandwich": float(free.natural_se(th, se_sw)[i]) if se_sw is not None else None}
    calibration = None
    if free.n_calibration:
        sl = free.calibration_slice
        full = sandwich if sandwich is not None else cov
        se_cal = np.sqrt(np.clip(np.diag(full)[sl], 0, None))
        v = th[sl]
        calibration = {"scale_ppm": float(v[0] * 1e3), "scale_ppm_se": float(se_cal[0] * 1e3),
                       "offset_mm": [float(x) for x in v[1:4]], "offset_mm_se": [float(x) for x in se_cal[1:4]],
                       "meaning": "captured = (1 + scale)·(true − centre) + centre + offset; fitted with the "
                                  "constants, whose intervals include its uncertainty"}
    eig = [{"eigenvalue": float(lam[k]), "vector": vec[:, k].tolist(),
            "combination": describe_combination(free.names, vec[:, k], free.log)} for k in range(nc)]
    return {"constants": constants, "names": list(free.names),
            "correlation": np.nan_to_num(corr).tolist(), "information_eigen": eig,
            "weakest_combination": eig[0]["combination"] if eig else None,
            "n_residuals": N, "n_parameters": p, "noise_scale_squared": s2_est, "noise_scale_used": s2,
            "noise_scale_note": s2_note, "reduced_chi2": s2_est,
            "intervals": used, "intervals_note": note, "cov_theta": cov_c, "capture_calibration": calibration,
            "condition_number": float(lam[-1] / lam[0]) if nc and lam[0] > 0 else math.inf}
