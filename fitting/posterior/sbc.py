"""Simulation-based calibration of the fit's error bars and of the MCMC posterior.

One replicate (:func:`replicate`, an independent job for :func:`fitting.jobs.run_jobs`):

1. draw true constants θ* from the prior (log-uniform on the box ``[c/f, c·f]`` around
   Table 3.1, f = ``prior_factor``);
2. simulate the tiny scene with θ* by the fitter's own model (same mesh, dt and integrator:
   the calibration is of the inference, not of the discretisation) and sample ``features``
   per frame with Gaussian noise ``noise_mm`` (:mod:`fitting.synthetic`);
3. fit from Table 3.1 (:func:`fitting.optimise.run_fit`), take the Laplace approximation
   (Gauss–Newton at the optimum, noise σ known), and run emcee on the posterior with the
   same prior (:mod:`fitting.posterior`);
4. record, per constant, whether θ* lies in the central 50 % and 90 % intervals of each, and
   its rank fraction.

Over many replicates a calibrated method covers θ* at the nominal rates
(:func:`coverage`), and the rank fractions are uniform (Talts et al. 2018).
"""

from __future__ import annotations

import copy
import math
import tempfile
import time
from pathlib import Path

import numpy as np

SEVEN = ("k_stretch", "k_shear", "k_bend", "d_stretch", "d_shear", "d_bend", "k_drag")

DEFAULT = {
    "size": 0.4, "patches": [6, 6], "frames": 21, "fps": 50.0, "dt": 0.02, "integrator": "backward_euler",
    "features_per_frame": 40, "noise_mm": 1.0, "prior_factor": 2.0, "seed": 0,
    "emcee": {"walkers": 16, "max_steps": 600, "check_every": 100, "tau_factor": 20.0, "tau_rtol": 0.05,
              "init_scale": 0.5},
    "optimiser": {}, "one_step_frames": None, "start": "placed",
}
"""The tiny problem: a 6 × 6 cloth swinging from two pinned corners, 20 fitted frames.
``optimiser``: :class:`~fitting.config.OptimiserConfig` keys of the fits; ``one_step_frames``:
if given, the problem is rewritten with one step per frame and that many frames
(:func:`~fitting.posterior.steps.one_step_per_frame`), to share a compilation with a sweep's.
``start``: ``placed`` (the fitter places the initial state from frame 0's noise-free dense
map and its noisy features, as on a real capture: the intervals then leave out the initial
state's error) or ``exact`` (frame 0's features are dropped, so the placement from the
noise-free map of the flat first frame is the truth's initial state, and the calibration is
of the constants' inference alone)."""


def settings(**changes) -> dict:
    """:data:`DEFAULT` with ``changes`` (nested dicts merged)."""
    d = copy.deepcopy(DEFAULT)
    for k, v in changes.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            d[k].update(v)
        else:
            d[k] = v
    return d


def _truth_and_fabric(s: dict, constants: dict, folder: Path) -> tuple[dict, dict]:
    size = s["size"]
    scene = {"gravity": [0, 9.81, 0], "handles": [{"uv": [0, 0], "fixed": True}, {"uv": [size, 0], "fixed": True}]}
    sim = {"dt": s["dt"], "integrator": s["integrator"], "cg_tol": 1e-10}
    truth = {"name": "sbc", "cloth": {"size": [size, size], "patches": s["patches"]}, "scene": scene,
             "placement": {"origin": [-size / 2, -size / 2, 1.5], "u_axis": [1, 0, 0],
                           "v_axis": [0, 0.5, 0.8660254]},
             "constants": constants, "simulation": sim, "frames": {"count": s["frames"], "fps": s["fps"]},
             "features": {"per_frame": s["features_per_frame"], "noise_mm": s["noise_mm"], "seed": 0},
             "dense": {"grid": [12, 12], "noise_mm": 0.0}}
    return truth, {"name": "sbc", "capture": {"path": str(folder / "capture_out")},
                   "cloth": {"size": [size, size], "patches": s["patches"]}, "scene": scene,
                   "simulation": {**sim, "derivative_cg_tol": 1e-10}}


def prior_box(s: dict) -> dict[str, tuple[float, float]]:
    from clothjax.params import TABLE_3_1

    f = s["prior_factor"]
    return {k: (TABLE_3_1[k] / f, TABLE_3_1[k] * f) for k in SEVEN}


def draw_truth(s: dict, index: int) -> dict[str, float]:
    """θ* of replicate ``index``: log-uniform on the prior box."""
    rng = np.random.default_rng([s["seed"], index])
    return {k: float(math.exp(rng.uniform(math.log(lo), math.log(hi)))) for k, (lo, hi) in prior_box(s).items()}


def _drop_first_frame_features(path: Path) -> None:
    """Rewrite the sampled ``capture.npz`` at ``path`` without frame 0's features."""
    from capture.outputs import write_capture

    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    keep = data["feat_frame"] != 0
    for k in [k for k in data if k.startswith("feat_")]:
        data[k] = data[k][keep]
    for k in ("count_initial", "count_matched", "count_verified"):
        data[k] = data[k].copy()
        data[k][0] = 0
    write_capture(path, data)


def replicate(index: int, s: dict) -> dict:
    """One calibration replicate (see the module docstring); a JSON-able dict."""
    from clothjax.runtime import setup_jax

    setup_jax(cache=False)                  # a worker process's JAX
    import jax.numpy as jnp

    from clothjax.params import TABLE_3_1

    from fitting.config import OptimiserConfig, PosteriorConfig, parse_config
    from fitting.optimise import best_run, run_fit
    from fitting.posterior.sampling import sample_posterior
    from fitting.posterior.density import build_density
    from fitting.posterior.diagnostics import interval_hits, normal_interval_hits
    from fitting.posterior.steps import one_step_per_frame
    from fitting.model.prepared import prepare
    from fitting.synthetic.truth import TruthConfig, write_synthetic
    from fitting.optimise import pinv_or_nan

    start = s.get("start", "placed")
    if start not in ("placed", "exact"):
        raise ValueError(f"sbc settings: start must be 'placed' or 'exact', got {start!r}")
    t0 = time.time()
    truth = draw_truth(s, index)
    box = prior_box(s)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        truth_cfg, fabric = _truth_and_fabric(s, truth, tmp)
        truth_cfg["features"]["seed"] = 1000 + index
        write_synthetic(TruthConfig.model_validate(truth_cfg), tmp, progress=False)
        if start == "exact":
            _drop_first_frame_features(tmp / "capture_out" / "capture.npz")
        fabric["fit"] = {"parameters": {k: {"init": TABLE_3_1[k], "bounds": list(box[k])} for k in SEVEN},
                         "loss": {"features": {"noise_mm": s["noise_mm"]}}}
        cfg = parse_config(fabric, source=tmp / "fabric.yaml")
        _, scene, free, problem, windows = prepare(cfg)
        if s.get("one_step_frames"):
            problem = one_step_per_frame(problem, s["one_step_frames"])
        runs = run_fit(problem, free, OptimiserConfig(**s.get("optimiser", {})), windows, progress=False)
    best = best_run(runs)
    theta = np.asarray(best.final.theta)
    if best.final_eval is not None:
        r, J, _ = best.final_eval
    else:
        from fitting.optimise import residuals_and_jacobian

        r, J = residuals_and_jacobian(problem, jnp.asarray(theta), jnp.asarray(windows[-1]))
    J = np.asarray(J)
    cov = pinv_or_nan(J.T @ J)                          # σ known: s = 1
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    log_truth = np.log([truth[k] for k in free.names])
    e = s["emcee"]
    post = PosteriorConfig(walkers=e["walkers"], max_steps=e["max_steps"], check_every=e["check_every"],
                           tau_factor=e["tau_factor"], tau_rtol=e["tau_rtol"], init_scale=e["init_scale"], runs=1,
                           seed=index)
    density = build_density(post, free, problem)
    with tempfile.TemporaryDirectory() as tmp:
        res = sample_posterior(density, problem, theta, cov, post, path=Path(tmp) / "chain.h5", progress=False)
    run = res["emcee"][0]
    z = run.samples()
    return {"index": index, "truth": truth, "fit": dict(zip(free.names, np.exp(theta).tolist())),
            "fit_converged": bool(best.final.converged), "laplace_sd_log": sd.tolist(),
            "laplace": normal_interval_hits(log_truth, theta, sd),
            "mcmc": interval_hits(log_truth, z), "mcmc_sd_log": z.std(axis=0).tolist(),
            "tau": run.tau.tolist(), "iterations": run.iterations, "emcee_converged": run.converged,
            "seconds": time.time() - t0}


def coverage(results: list[dict], names=SEVEN) -> dict:
    """Coverage (fraction of θ* inside) of the 50 % and 90 % intervals, per method, over all
    constants and per constant, with the binomial standard error of the pooled figure."""
    out = {}
    for method in ("laplace", "mcmc"):
        m = {}
        for lv in ("50", "90"):
            hits = np.array([r[method][lv] for r in results], float)       # (R, p)
            n = hits.size
            pooled = float(hits.mean()) if n else math.nan
            m[lv] = {"pooled": pooled, "se": math.sqrt(pooled * (1 - pooled) / n) if n else math.nan,
                     "trials": int(n), "per_constant": dict(zip(names, hits.mean(axis=0).tolist()))}
        m["rank_fraction"] = [r[method]["rank_fraction"] for r in results]
        out[method] = m
    return out
