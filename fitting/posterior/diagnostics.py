"""Diagnostics and summaries of posterior samples (arviz), and the Laplace comparison.

* :func:`arviz_diagnostics`: bulk and tail effective sample sizes and R̂ (rank-normalised,
  split; arviz) from draws arranged as chains × draws × coordinates;
* :func:`summary`: per constant, mean, sd and the 5/50/95 % quantiles in natural units, with
  the sd of log c;
* :func:`laplace_comparison`: the fit's Laplace approximation (normal in the fit's θ, so
  log-normal for log constants) against the MCMC marginals: the ratio of their sds of log c,
  the shift of the MCMC median in Laplace sds, and both 5/50/95 % quantiles.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.stats import norm

from clothjax.numeric_notes import numeric_notes

with warnings.catch_warnings():
    warnings.simplefilter("ignore", FutureWarning)
    import arviz as az


def arviz_diagnostics(draws: np.ndarray, names) -> dict:
    """ESS (bulk, tail) and R̂ per coordinate of ``draws`` (chains, draws, D). A coordinate
    that no chain ever moved (every transition rejected or divergent) has no effective
    samples: ESS 0 and R̂ NaN, where arviz would count each repeated draw as one."""
    data = az.convert_to_dataset({f"c{i}": draws[:, :, i] for i in range(draws.shape[-1])})
    ess_b = az.ess(data, method="bulk")
    ess_t = az.ess(data, method="tail")
    rhat = az.rhat(data)
    stuck = np.all(np.ptp(draws, axis=1) == 0, axis=0)
    out = {}
    for i, n in enumerate(names):
        out[n] = ({"ess_bulk": 0.0, "ess_tail": 0.0, "rhat": float("nan")} if stuck[i] else
                  {"ess_bulk": float(ess_b[f"c{i}"]), "ess_tail": float(ess_t[f"c{i}"]),
                   "rhat": float(rhat[f"c{i}"])})
    return out


def summary(values: np.ndarray, names) -> dict:
    """Per constant: mean, sd, q05, q50, q95 (natural units) and sd of log c; ``values``
    (M, p) natural values. numpy's warnings (a single draw has no sd) become the constant's
    ``notes``, in words, instead of a raw ``RuntimeWarning``."""
    out = {}
    for i, n in enumerate(names):
        v = values[:, i]
        notes: list[str] = []
        with numeric_notes(f"{n} over {len(v)} draw(s)", notes):
            q = np.quantile(v, [0.05, 0.5, 0.95]) if len(v) else np.full(3, np.nan)
            out[n] = {"mean": float(v.mean()), "sd": float(v.std(ddof=1)), "q05": float(q[0]),
                      "q50": float(q[1]), "q95": float(q[2]),
                      "sd_log": float(np.log(np.clip(v, 1e-300, None)).std(ddof=1))}
        if notes:
            out[n]["notes"] = notes
    return out


def laplace_quantiles(value: float, sd: float, log: bool, qs=(0.05, 0.5, 0.95)) -> list[float]:
    """Quantiles of the Laplace marginal: normal in log c (``log``) or in c, sd ``sd`` there."""
    z = norm.ppf(qs)
    return [float(value * np.exp(sd * zi)) if log else float(value + sd * zi) for zi in z]


def laplace_comparison(values: np.ndarray, names, theta_hat, sd_theta, log_flags) -> dict:
    """Laplace (mean θ̂, sd ``sd_theta`` in the fit's θ) against MCMC samples ``values`` (M, p)."""
    out = {}
    for i, n in enumerate(names):
        v = values[:, i]
        lg = bool(log_flags[i])
        centre = float(np.exp(theta_hat[i])) if lg else float(theta_hat[i])
        x = np.log(v) if lg else v
        c = theta_hat[i]
        sd_mc = float(x.std(ddof=1))
        out[n] = {"laplace_value": centre, "laplace_sd": float(sd_theta[i]), "mcmc_sd": sd_mc,
                  "scale": "log" if lg else "linear",
                  "sd_ratio_mcmc_over_laplace": sd_mc / float(sd_theta[i]) if sd_theta[i] > 0 else None,
                  "median_shift_in_laplace_sd": float((np.median(x) - c) / sd_theta[i]) if sd_theta[i] > 0 else None,
                  "laplace_q05_q50_q95": laplace_quantiles(centre, float(sd_theta[i]), lg),
                  "mcmc_q05_q50_q95": [float(q) for q in np.quantile(v, [0.05, 0.5, 0.95])]}
    return out


def interval_hits(truth: np.ndarray, samples: np.ndarray, levels=(0.5, 0.9)) -> dict:
    """For each central interval level: whether each truth (p,) lies in the samples' (M, p)
    central interval; plus each truth's rank fraction among the samples."""
    out = {}
    for lv in levels:
        lo, hi = np.quantile(samples, [(1 - lv) / 2, (1 + lv) / 2], axis=0)
        out[f"{int(round(100 * lv))}"] = ((truth >= lo) & (truth <= hi)).tolist()
    out["rank_fraction"] = np.mean(samples < truth[None], axis=0).tolist()
    return out


def normal_interval_hits(truth: np.ndarray, mean: np.ndarray, sd: np.ndarray, levels=(0.5, 0.9)) -> dict:
    """The same for a normal approximation N(mean, sd²) per coordinate."""
    out = {}
    for lv in levels:
        k = norm.ppf((1 + lv) / 2)
        out[f"{int(round(100 * lv))}"] = (np.abs(truth - mean) <= k * sd).tolist()
    out["rank_fraction"] = norm.cdf((truth - mean) / sd).tolist()
    return out
