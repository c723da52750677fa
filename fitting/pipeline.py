"""The main job as functions on typed values: prepare → fit → posterior.

:func:`prepare` (:mod:`fitting.model.prepared`) turns a configuration and its capture into a
:class:`~fitting.model.prepared.Prepared`; :func:`fit` fits it and returns a :class:`FitResult`
(the ``fit.json`` document, θ̂ and its Laplace covariance); :func:`posterior` samples from a
fit and returns a :class:`PosteriorResult`. Each takes the values the step before it made, so
nothing is built twice; the command lines (:mod:`fitting.run`, :mod:`fitting.posterior`) only
parse, call these and print.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fitting.config import FitConfig, PosteriorConfig, dump_config
from fitting.model.prepared import Prepared, fingerprint, prepare
from fitting.optimise.results import FitRun

__all__ = ["prepare", "Prepared", "fit", "FitResult", "posterior", "PosteriorResult", "matching_fit", "FIT_FILES"]


@dataclass(frozen=True)
class FitResult:
    """A finished fit: ``doc`` (the ``fit.json`` document), ``theta`` (n_theta,) θ̂ of the best
    start, ``cov_theta`` (p, p) the constants' Laplace covariance s²(JᵀJ)⁺ in θ, ``s2`` the
    noise scale s², the ``runs`` of every start, and the fitted ``rollout``."""

    doc: dict
    theta: np.ndarray
    cov_theta: np.ndarray
    s2: float
    runs: tuple[FitRun, ...]
    rollout: object


@dataclass(frozen=True)
class PosteriorResult:
    """A finished posterior: ``doc`` (the ``posterior.json`` document) and the samplers' raw
    ``results`` (:func:`fitting.posterior.sampling.sample_posterior`)."""

    doc: dict
    results: dict


FIT_FILES = ("fit.json", "report.md", "rollout.npz", "frames", "checkpoint", "loss.png", "parameters.png",
             "residual_per_frame.png", "overlay.png", "uv_residuals.png", "correlation.png", "fit.gif")
"""What a fit writes into its output folder (top-level names)."""


def fit(cfg: FitConfig, *, prepared: Prepared | None = None, resume: bool = False, progress: bool = True,
        write: bool = True, out=None) -> FitResult:
    """Fit ``cfg`` (prepared here unless ``prepared`` is given); with ``write``, checkpoint under
    ``<out>/checkpoint`` and write ``fit.json``, ``report.md``, figures and the rollout into
    ``out`` (default ``cfg.output_dir``; the command lines give their staging folder)."""
    import jax.numpy as jnp

    from fitting.optimise import Checkpoint, best_run, gauss_newton, rollout_at, run_fit
    from fitting.report import fit_json, markdown, rollout as rollout_files

    t_start = time.time()
    capture, scene, free, problem, windows = prepared if prepared is not None else prepare(cfg)
    out = cfg.output_dir if out is None else Path(out)
    inputs = {"configuration": dump_config(cfg), "capture": str(capture.path)}
    ck = Checkpoint(out / "checkpoint" if write else None, fingerprint(cfg, capture.path), inputs)
    runs = run_fit(problem, free, cfg.fit.optimiser, windows, checkpoint=ck, resume=resume, progress=progress)
    best = best_run(runs)
    theta = jnp.asarray(best.final.theta)
    if best.final_eval is not None:
        r, J, rollout = best.final_eval
    else:
        r = J = None
        rollout = rollout_at(problem, theta, jnp.asarray(windows[-1]))
    xs = np.asarray(rollout.x)
    unc = gauss_newton(problem, free, theta, r=r, J=J, intervals=cfg.fit.intervals)
    residuals = fit_json.residual_table(problem, scene, xs, theta)
    doc = fit_json.fit_json(cfg, scene, free, runs, best, unc, residuals, bool(int(rollout.result) == 0))
    if cfg.fit.discretisation_check and free.size:
        doc["discretisation_check"] = _half_step(cfg, free, theta, unc)
        for name, c in doc["discretisation_check"]["constants"].items():
            doc["constants"][name]["change_at_h2"] = c["change_at_h2"]
            doc["constants"][name]["h_verdict"] = c["verdict"]
    doc["seconds"] = time.time() - t_start
    if write:
        out.mkdir(parents=True, exist_ok=True)
        rollout_files.write_rollout(out, rollout, scene)
        markdown.write_report(out, doc, scene, problem, free, best, xs)
        fit_json.write_json(out / "fit.json", doc)
    return FitResult(doc=doc, theta=np.asarray(theta), cov_theta=np.asarray(unc["cov_theta"]),
                     s2=float(unc["noise_scale_used"]), runs=tuple(runs), rollout=rollout)


def matching_fit(cfg: FitConfig, folder) -> dict | None:
    """``<folder>/fit.json`` when it was written for ``cfg`` (the posterior section aside), else
    None; a damaged fit.json raises :class:`~clothjax.errors.FileFormatError` naming it."""
    from fitting.report.fit_json import read_fit_json

    path = Path(folder) / "fit.json"
    if not path.is_file():
        return None
    doc = read_fit_json(path)
    mine = {k: v for k, v in dump_config(cfg).items() if k != "posterior"}
    theirs = {k: v for k, v in doc.get("configuration", {}).items() if k != "posterior"}
    return doc if mine == theirs else None


def _half_step(cfg: FitConfig, free, theta, unc: dict) -> dict:
    """The fit's discretisation check (:func:`fitting.optimise.discretisation.half_step_check`):
    the same configuration at dt/2 (twice the substeps), one Gauss–Newton step from θ̂."""
    from fitting.optimise.discretisation import half_step_check

    sim = cfg.simulation
    half = sim.model_copy(update={"dt": sim.dt / 2,
                                  "substeps": sim.substeps if sim.substeps == "auto" else 2 * sim.substeps})
    problem_half = prepare(cfg.model_copy(update={"simulation": half})).problem
    se_theta = np.sqrt(np.clip(np.diag(np.asarray(unc["cov_theta"])), 0, None))
    held = np.array([unc["constants"][n]["verdict"] == "not determined" for n in free.names], bool)
    out = half_step_check(problem_half, free, np.asarray(theta), se_theta, held=held)
    out["dt"] = sim.dt / 2
    return out


def _fit_for_posterior(cfg: FitConfig, prepared: Prepared, out: Path, *, progress: bool):
    """θ̂, the Laplace covariance and s² of this configuration's fit: from ``fit.json`` in
    ``out`` when it was written for the same configuration, else fitted now (into ``out``)."""
    from fitting.posterior.sampling import laplace_from_fit

    doc = matching_fit(cfg, out)
    if doc is not None:
        return doc, laplace_from_fit(doc, prepared.free)
    if progress and (out / "fit.json").is_file():
        print(f"{out / 'fit.json'} was written for another configuration: fitting again", flush=True)
    return _laplace_of(fit(cfg, prepared=prepared, progress=progress, out=out), prepared)


def _laplace_of(result: FitResult, prepared: Prepared):
    from fitting.posterior.sampling import laplace_start

    p = len(prepared.free.names)
    se = np.sqrt(np.clip(np.diag(result.cov_theta), 0, None))
    corr = np.asarray(result.doc["correlation"]["matrix"], float)
    theta_hat = np.asarray(result.theta, float)[:p]
    return result.doc, (theta_hat, laplace_start(se, corr), result.s2)


def posterior(cfg: FitConfig, *, prepared: Prepared | None = None, fit_result: FitResult | None = None,
              resume: bool = False, progress: bool = True, out=None) -> PosteriorResult:
    """Sample the posterior of ``cfg``'s free constants around its fit (``fit_result``, else
    ``fit.json`` when it matches, else a fit now), analyse the chains, write ``posterior.h5``,
    ``posterior.json``, ``posterior.md`` and figures beside the fit's files in ``out``
    (default ``cfg.output_dir``)."""
    from fitting.posterior.density import build_density
    from fitting.posterior.report import write_outputs
    from fitting.posterior.sampling import analyse, check_config, sample_posterior

    post = cfg.posterior or PosteriorConfig()
    out = cfg.output_dir if out is None else Path(out)
    check_config(cfg)
    prepared = prepared if prepared is not None else prepare(cfg)
    capture, scene, free, problem, windows = prepared
    if fit_result is not None:
        doc_fit, (theta_hat, cov_fit, s2_fit) = _laplace_of(fit_result, prepared)
    else:
        doc_fit, (theta_hat, cov_fit, s2_fit) = _fit_for_posterior(cfg, prepared, out, progress=progress)
    density = build_density(post, free, problem, fit_s2=s2_fit)
    s2 = {"fixed": 1.0, "estimated": s2_fit, "sampled": s2_fit}[post.noise]
    cov_theta = cov_fit * (s2 / s2_fit)
    out.mkdir(parents=True, exist_ok=True)
    fp = hashlib.sha1((fingerprint(cfg, capture.path) + json.dumps(list(map(float, theta_hat)))).encode()).hexdigest()
    t0 = time.time()
    results = sample_posterior(density, problem, theta_hat, cov_theta, post, path=out / "posterior.h5",
                               fingerprint=fp, resume=resume, progress=progress, s2=s2)
    doc = {"name": cfg.name, "posterior": dump_config(cfg)["posterior"] or post.model_dump(mode="json"),
           **analyse(results, density, free, theta_hat, cov_theta),
           "fit": {"converged": doc_fit["converged"], "noise_scale_squared": s2_fit,
                   "values": {n: doc_fit["constants"][n]["value"] for n in free.names}},
           "n_residuals": int(problem.n_residuals), "seconds": time.time() - t0}
    write_outputs(out, doc, results, density, free)
    return PosteriorResult(doc=doc, results=results)
