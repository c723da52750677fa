"""MCMC over a fit's constants: the walkers' start, the samplers, the analysis of the chains.

:func:`sample_posterior` samples the posterior of the free constants
(:mod:`fitting.posterior.density`) around a fit's θ̂ and Laplace covariance:

* emcee (:mod:`fitting.posterior.emcee`): ``runs`` independent ensembles of ``walkers``,
  started in a small ball (``init_scale`` × the Laplace covariance) around the fit, each
  run to the τ stopping rule in its own group of ``posterior.h5`` (``--resume`` continues
  a killed run);
* NUTS (:mod:`fitting.posterior.nuts`) on the same density, with gradients through the
  simulator;

and :func:`analyse` gives the ``posterior.json`` numbers: per constant mean, sd, 5/50/95 %, τ,
ESS (arviz), R̂ over the independent runs, effective samples per second of each sampler, and
the Laplace approximation against the MCMC marginals. The whole job is
:func:`fitting.pipeline.posterior`.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from fitting.config import ConfigError, PosteriorConfig


def check_config(cfg) -> None:
    """The posterior section's demands on the rest of the configuration, checked before any
    fitting: bounds on every free constant (the prior's support), no initial-position
    correction, no Cauchy loss with a sampled noise scale, and at least twice as many
    walkers as sampled coordinates. Raises :class:`ConfigError` naming the key."""
    post = cfg.posterior or PosteriorConfig()
    free = [k for k, s in cfg.parameter_specs().items() if s.fixed is None]
    if not free:
        raise ConfigError("posterior: no free constants to sample (fit.parameters fixes every one)")
    for k in free:
        if cfg.parameter_specs()[k].bounds is None:
            raise ConfigError(f"fit.parameters.{k}.bounds: a posterior's prior needs finite positive bounds "
                              f"[lo, hi] for every free constant; {k} has none")
    if cfg.fit.capture_calibration:
        raise ConfigError("posterior: the capture-calibration nuisances (fit.capture_calibration) are not "
                          "sampled; set it to false or remove the posterior section")
    if cfg.initial_state.correction is not None:
        raise ConfigError("posterior: the initial-position correction (initial_state.correction) is not "
                          "sampled; remove it or the posterior section")
    if post.noise == "sampled" and cfg.fit.loss.robust.kind == "cauchy":
        raise ConfigError("posterior.noise: 'sampled' needs fit.loss.robust.kind none or huber (the Cauchy "
                          "likelihood's normaliser in three dimensions is infinite for small thresholds)")
    dim = len(free) + int(post.noise == "sampled")
    if post.sampler != "nuts" and post.walkers < 2 * dim:
        raise ConfigError(f"posterior.walkers: emcee needs at least twice the {dim} sampled coordinates, "
                          f"got {post.walkers}")


def laplace_start(se_theta: np.ndarray, corr: np.ndarray) -> np.ndarray:
    """The Laplace covariance (p, p) of the constants in θ from their SEs in θ and their
    correlation matrix; a constant without a finite positive SE gets a wide one (1 in θ), and
    undefined correlations are 0, so that the starting ball is still defined."""
    se = np.array([v if v is not None and math.isfinite(v) and v > 0 else 1.0 for v in se_theta], float)
    corr = np.nan_to_num(np.asarray(corr, float))
    np.fill_diagonal(corr, 1.0)
    return corr * np.outer(se, se)


def laplace_from_fit(doc: dict, free) -> tuple[np.ndarray, np.ndarray, float]:
    """θ̂ (the best start's final θ), the Laplace covariance s²(JᵀJ)⁻¹ of the constants in
    θ (:func:`laplace_start`), and s², from a ``fit.json`` document."""
    best = doc["optimiser"]["best_start"]
    start = next(s for s in doc["optimiser"]["starts"] if s["start"] == best)
    theta = np.asarray(start["stages"][-1]["theta"], float)[:len(free.names)]
    se = [doc["constants"][name]["se_log" if lg else "se"] for name, lg in zip(free.names, free.log)]
    s2 = doc["noise_scale_squared"]
    if s2 is None:               # not estimated (too few degrees of freedom): the errors used s² = 1
        s2 = doc.get("noise_scale_used")
    return theta, laplace_start(se, doc["correlation"]["matrix"]), math.nan if s2 is None else float(s2)


def _inside(density, z_mean, z_cov):
    """The Laplace mean moved 1 % of the prior box's width inside it, and its covariance with
    each sd at most a tenth of that width (correlations kept): a fit that ended on a bound, or
    a constant the data do not determine, still gets a start inside the support."""
    lo = np.asarray(density.lower, float)
    hi = np.asarray(density.upper, float)
    if density.log_coords:
        lo, hi = np.log(lo), np.log(hi)
    if density.sample_noise:
        lo = np.append(lo, np.log(float(density.noise_lower)))
        hi = np.append(hi, np.log(float(density.noise_upper)))
    w = hi - lo
    mean = np.clip(z_mean, lo + 0.01 * w, hi - 0.01 * w)
    sd = np.sqrt(np.clip(np.diag(z_cov), 1e-300, None))
    f = np.minimum(1.0, 0.1 * w / sd)
    return mean, z_cov * np.outer(f, f)


def _start_ball(density, problem, z_mean, z_cov, walkers: int, scale: float, rng, mode: str):
    """``walkers`` points z_mean + scale·L·ξ inside the support with finite log p; the log p
    of the first batch (the call that compiles) and its seconds."""
    from fitting.posterior.density import ensemble_log_prob

    D = len(z_mean)
    L = np.linalg.cholesky(z_cov + 1e-12 * np.eye(D) * max(np.trace(z_cov) / D, 1e-300))
    good, compile_s = [], None
    for _ in range(50):
        z = z_mean + scale * rng.normal(size=(walkers // 2, D)) @ L.T
        t0 = time.perf_counter()
        lp = ensemble_log_prob(density, problem, z, mode)
        if compile_s is None:
            compile_s = time.perf_counter() - t0
        good.extend(z[np.isfinite(lp)])
        if len(good) >= walkers:
            return np.asarray(good[:walkers]), compile_s
    raise RuntimeError("posterior: could not place the walkers where the log-density is finite (the rollout "
                       "fails or the prior excludes the fit's neighbourhood); check the bounds and init_scale")


DEFAULT_SAMPLER_WHY = (
    "emcee stays the default sampler: in the race on the 6 × 6 swing (benchmarks/RESULTS.md, posterior; "
    "300 s each) emcee's differential-evolution moves (moves: de) gave 0.28 effective samples per second, "
    "its stretch move 0.12 and NUTS 0.05 with its warm-up (0.27 after it), and 5 % of NUTS's transitions "
    "diverged; NUTS (sampler: nuts) mixed best (R̂ 1.04 against 1.13 and 1.37), so prefer it, or moves: de, "
    "for long runs to the stopping rule")
"""Why :class:`~fitting.config.PosteriorConfig`'s default ``sampler`` is what it is (the race of
``benchmarks/posterior.py``); the report quotes it."""


def sampler_why(sampler: str) -> str:
    """The report's sentence on why ``sampler`` ran: the default and its measurement, or the
    configuration's choice."""
    default = PosteriorConfig.model_fields["sampler"].default
    if sampler == default:
        return f"{DEFAULT_SAMPLER_WHY}."
    return f"{sampler} was configured (posterior.sampler). {DEFAULT_SAMPLER_WHY}."


def sample_posterior(density, problem, theta_hat, cov_theta, post: PosteriorConfig, *, path: Path,
                     fingerprint: str = "", resume: bool = False, progress: bool = True, s2: float = 1.0,
                     n_residuals: int | None = None, on_step=None) -> dict:
    """Run the samplers of ``post`` on ``density``; returns ``emcee`` (a list of
    :class:`~fitting.posterior.emcee.EmceeResult`, one per run), ``nuts`` (or None), the
    Laplace mean and covariance in the density's coordinates (``z_mean``, ``z_cov``) and the
    ensemble call's ``compile_seconds``. ``cov_theta`` is the Laplace covariance of the
    constants in the fit's θ for noise scale s² = ``s2``."""
    from fitting.posterior.density import ensemble_log_prob, laplace_in_coordinates
    from fitting.posterior.emcee import run_emcee

    z_mean, z_cov = laplace_in_coordinates(density, theta_hat, cov_theta)
    if density.sample_noise:
        n = n_residuals or problem.n_residuals
        z_mean = np.concatenate([z_mean, [0.5 * math.log(s2)]])
        z_cov = np.block([[z_cov, np.zeros((len(z_cov), 1))], [np.zeros((1, len(z_cov))), [[0.5 / n]]]])
    if density.dim * 2 > post.walkers and post.sampler != "nuts":
        raise ConfigError(f"posterior.walkers: emcee needs at least twice the {density.dim} sampled coordinates, "
                          f"got {post.walkers}")
    out = {"emcee": [], "nuts": None, "z_mean": z_mean, "z_cov": z_cov, "compile_seconds": None,
           "sampler": {"used": post.sampler, "why": sampler_why(post.sampler)}}
    z_mean, z_cov = _inside(density, z_mean, z_cov)
    if post.sampler in ("emcee", "both"):
        for k in range(post.runs):
            rng = np.random.default_rng([post.seed, k])
            p0, compile_s = _start_ball(density, problem, z_mean, z_cov, post.walkers, post.init_scale, rng,
                                        post.ensemble)
            out["compile_seconds"] = out["compile_seconds"] or compile_s
            res = run_emcee(lambda z: ensemble_log_prob(density, problem, z, post.ensemble), p0, path,
                            f"emcee_run{k}", max_steps=post.max_steps, check_every=post.check_every,
                            tau_factor=post.tau_factor, tau_rtol=post.tau_rtol, moves=post.moves,
                            seed=post.seed * 7919 + k,
                            fingerprint=fingerprint, resume=resume, progress=progress, on_step=on_step,
                            label=f"emcee run {k + 1}/{post.runs}")
            out["emcee"].append(res)
    if post.sampler in ("nuts", "both"):
        from fitting.posterior.nuts import run_nuts

        out["nuts"] = run_nuts(density, problem, z_mean, z_cov, post.nuts, seed=post.seed,
                               init_scale=post.init_scale, path=path, fingerprint=fingerprint, resume=resume,
                               progress=progress)
    return out


def nuts_doc(nuts, names) -> dict:
    """The ``posterior.json`` numbers of a :class:`~fitting.posterior.nuts.NutsResult` over the
    coordinates ``names``: after warm-up, acceptance, gradient evaluations (leapfrog steps) and
    tree depth per transition, divergences (count and fraction), arviz's ESS and R̂ per
    coordinate, the stopping rule's outcome, and ESS per second of warm-up plus sampling."""
    from fitting.posterior.diagnostics import arviz_diagnostics

    d = arviz_diagnostics(nuts.draws, names)
    ess = {n: d[n]["ess_bulk"] for n in names}
    n_after = int(nuts.draws.shape[0] * nuts.draws.shape[1])
    div = int(nuts.after_warmup("divergent").sum())
    depth = nuts.after_warmup("depth")
    secs = nuts.warmup_seconds + nuts.seconds
    return {"chains": int(nuts.draws.shape[0]), "samples": int(nuts.draws.shape[1]), "warmup": int(nuts.warmup),
            "acceptance": float(nuts.after_warmup("acceptance").mean()),
            "gradient_evaluations_per_transition": float(nuts.after_warmup("steps").mean()),
            "gradient_evaluations_per_transition_warmup": float(nuts.steps[:, :nuts.warmup].mean())
            if nuts.warmup else None,
            "tree_depth_mean": float(depth.mean()), "tree_depth_max": int(depth.max()),
            "at_max_depth_fraction": float(np.mean(depth >= nuts.max_depth)),
            "divergent": div, "divergent_fraction": div / n_after if n_after else None,
            "divergent_warmup": int(nuts.divergent[:, :nuts.warmup].sum()),
            "step_size": nuts.final_step.tolist(), "arviz": d, "ess_bulk": ess,
            "min_ess_bulk": float(min(ess.values())),
            "min_ess_tail": float(min(d[n]["ess_tail"] for n in names)),
            "rhat": {n: d[n]["rhat"] for n in names}, "converged": bool(nuts.converged), "reason": nuts.reason,
            "history": nuts.history, "warmup_seconds": nuts.warmup_seconds, "sampling_seconds": nuts.seconds,
            "seconds": secs, "compile_seconds": nuts.compile_seconds,
            "ess_per_second": float(min(ess.values()) / secs) if secs > 0 else None}


def analyse(results: dict, density, free, theta_hat, cov_theta) -> dict:
    """The ``posterior.json`` numbers of :func:`sample_posterior`'s results."""
    from fitting.posterior.diagnostics import arviz_diagnostics, laplace_comparison, summary

    names = list(density.coordinate_names)
    p = len(free.names)
    sd_theta = np.sqrt(np.clip(np.diag(cov_theta)[:p], 0, None))
    doc = {"coordinates": names, "constants": list(free.names)}
    if results.get("sampler"):
        doc["sampler"] = results["sampler"]

    def values(z):
        v = np.exp(z[:, :p]) if density.log_coords else z[:, :p]
        return np.concatenate([v, np.exp(z[:, p:])], axis=1) if density.sample_noise else v

    all_names = list(free.names) + (["noise_scale"] if density.sample_noise else [])
    runs = results["emcee"]
    if runs:
        samples = np.concatenate([r.samples() for r in runs])
        per_run = []
        for r in runs:
            d = arviz_diagnostics(r.walker_draws(), names)
            W, N = r.chain.shape[1], r.chain.shape[0]
            per_run.append({"iterations": N, "walkers": W, "converged": r.converged, "reason": r.reason,
                            "burn_in": r.burn, "thin": r.thin, "acceptance": float(np.mean(r.acceptance)),
                            "tau": dict(zip(names, map(float, r.tau))),
                            "ess_from_tau": dict(zip(names, [float(W * (N - r.burn) / t) for t in r.tau])),
                            "arviz": d, "seconds": r.seconds, "tau_history": r.tau_history})
        ess = {n: sum(pr["arviz"][n]["ess_bulk"] for pr in per_run) for n in names}
        secs = sum(r.seconds for r in runs)
        if len(runs) > 1:
            m = min(len(r.samples()) for r in runs)
            rhat = arviz_diagnostics(np.stack([r.samples()[:m] for r in runs]), names)
            rhat_over = f"{len(runs)} independent runs"
        else:
            rhat = per_run[0]["arviz"]
            rhat_over = "the walkers of one run (correlated: a weaker check)"
        doc["emcee"] = {"runs": per_run, "summary": summary(values(samples), all_names),
                        "ess_bulk": ess, "min_ess_bulk": float(min(ess.values())), "seconds": secs,
                        "ess_per_second": float(min(ess.values()) / secs) if secs > 0 else None,
                        "rhat": {n: rhat[n]["rhat"] for n in names}, "rhat_over": rhat_over,
                        "converged": all(r.converged for r in runs),
                        "compile_seconds": results["compile_seconds"],
                        "laplace": laplace_comparison(values(samples)[:, :p], free.names, theta_hat, sd_theta,
                                                      free.log)}
    nuts = results["nuts"]
    if nuts is not None:
        doc["nuts"] = nuts_doc(nuts, names)
        vals = values(nuts.samples())
        doc["nuts"]["summary"] = summary(vals, all_names)
        doc["nuts"]["laplace"] = laplace_comparison(vals[:, :p], free.names, theta_hat, sd_theta, free.log)
    doc["laplace"] = {"theta_hat": list(map(float, theta_hat)), "sd_theta": sd_theta.tolist(),
                      "covariance_theta": np.asarray(cov_theta).tolist()}
    return doc
