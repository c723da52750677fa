# %% [markdown]
# # Timestep and damping: what a fit's damping constants mean (thesis ch. 7)
#
# The thesis ends on this: with Baraff–Witkin's backward Euler "large timesteps [cause] a
# strong damping effect", so recovered damping constants depend on a timestep the real
# cloth does not have. To first order in ωh, backward Euler on m ẍ = −k x − d ẋ behaves like
# the exact system with damping d + k·h. Each of B&W's stretch, shear and bend terms has
# its stiffness matrix and its damping matrix built on the same condition gradients
# (∂C/∂x ∂C/∂xᵀ), so a fit at step h should recover d − k·h for each: at Table 3.1's
# d/k = 0.2 s, 2.5 % low at 5 ms and 10 % at 20 ms. Air drag has no stiffness of its own; the
# slow swing of the whole cloth, whose stiffness is gravity's (ω² ≈ 3g/2L for a sheet
# hanging from its top edge), gets numerical damping h·ω² per unit mass, which the fit can
# only put into k_drag.
#
# 1. Truth: a swinging cloth and a corner lift, simulated with known constants by the
#    implicit midpoint rule converged by Newton iterations (second order, little dissipation)
#    at a fine step; the fitter sees them only through sampled feature points with 1 mm noise.
# 2. Fits of the seven constants with backward Euler at h = 1…40 ms (from the truth, so that
#    each fit finds the optimum at its h), against the first-order prediction.
# 3. The ridge: the posteriors at several h (Laplace at every h, emcee at some), and the
#    measured slope ∂d/∂h next to −k.
# 4. The same fits with BDF2 and midpoint, each step converged by Newton iterations.
# 5. Transfer: constants fitted at h1 simulated at h2, trajectory RMS against the truth; then
#    the remedy d + k·h1 − k·h2, and the low-dissipation integrator.
# 6. Calibration: simulation-based calibration of the Laplace intervals and of emcee on a
#    tiny problem (:mod:`fitting.posterior.sbc`), with the fitter's own initial state placed from frame
#    0's data and with the truth's (frame 0's noisy features left out).
#
# The fits, transfers, posteriors and calibration replicates are independent jobs run
# through dask.distributed (:mod:`fitting.jobs`; a LocalCluster here, ``--scheduler`` for a
# cluster). Each writes its own file under the work folder, so an interrupted run
# continues where it stopped.
#
# Run: `python -m experiments.timestep_damping [--quick] [--out DIR] [--scheduler ADDR] [--workers N]`.

# %%
from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from experiments import _common as C

STUDY = "timestep_damping"
SEVEN = ("k_stretch", "k_shear", "k_bend", "d_stretch", "d_shear", "d_bend", "k_drag")
PAIRS = (("d_stretch", "k_stretch"), ("d_shear", "k_shear"), ("d_bend", "k_bend"))
WORK = Path(__file__).resolve().parent.parent / "results" / STUDY   # git-ignored job files
FULL = {"scenes": ["swing", "corner_lift"], "size": 0.4, "patches": 8, "frames": 21, "fps": 25.0,
        "hs_ms": [1, 2, 5, 10, 20, 40], "integrators": ["backward_euler", "bdf2", "midpoint"],
        "truth_dt": 5e-4, "truth_solver": {"jacobian": "projected", "cg_tol": 1e-10, "newton_iterations": 20,
                                           "newton_tol": 1e-8},
        "newton_iterations": 60, "features_per_frame": 100, "noise_mm": 1.0, "max_steps": 60,
        "posterior_hs_ms": [20, 40], "posterior": {"walkers": 16, "max_steps": 1000, "check_every": 100,
                                                   "tau_factor": 50.0, "tau_rtol": 0.01},
        "sbc": {"replicates": 20, "starts": ["placed", "exact"]}}
QUICK = {"scenes": ["swing"], "size": 0.4, "patches": 3, "frames": 5, "fps": 25.0, "hs_ms": [20, 40],
         "integrators": ["backward_euler"], "truth_dt": 5e-3,
         # the linearised truth: the quick mode checks that the study runs, not the truth's order
         "truth_solver": {"jacobian": "exact", "cg_tol": 1e-10}, "newton_iterations": 20, "features_per_frame": 30, "noise_mm": 1.0,
         "max_steps": 8, "posterior_hs_ms": [40],
         "posterior": {"walkers": 16, "max_steps": 60, "check_every": 20, "tau_factor": 50.0, "tau_rtol": 0.01},
         # the replicates' problem has the sweep's shapes and solver settings, so they share its compilations
         "sbc": {"replicates": 1, "starts": ["placed", "exact"], "patches": [3, 3], "frames": 5, "fps": 25.0, "dt": 0.02, "features_per_frame": 30,
                 "optimiser": {"windows": "all", "max_steps": 8}, "one_step_frames": 8,
                 "emcee": {"max_steps": 40, "check_every": 20}}}


def truth_solver_text(solver: dict) -> str:
    """How the truth was simulated, in words."""
    kind = "Newton-converged" if solver.get("newton_iterations") else "linearised"
    return f"{kind} implicit midpoint, {solver['jacobian']} Jacobian, MPCG tolerance {solver['cg_tol']:g}"


# %% scenes
def scene_dicts(name: str, cfg: dict, constants: dict) -> tuple[dict, dict]:
    """(truth.yaml mapping, fabric.yaml mapping without ``capture``/``simulation``/``fit``) of
    a scene: ``swing`` (held at its two top corners, released 60° from the vertical) or
    ``corner_lift`` (flat and horizontal, one corner pinned, the next lifted 15 cm over 0.4 s)."""
    s = cfg["size"]
    cloth = {"size": [s, s], "patches": [cfg["patches"], cfg["patches"]]}
    if name == "swing":
        handles = [{"uv": [0, 0], "fixed": True}, {"uv": [s, 0], "fixed": True}]
        placement = {"origin": [-s / 2, -s / 2, 1.5], "u_axis": [1, 0, 0], "v_axis": [0, 0.5, 0.8660254]}
    elif name == "corner_lift":
        origin = [-s / 2, 0.0, 1.5]
        lifted = [origin[0] + s, origin[1], origin[2]]
        handles = [{"uv": [0, 0], "fixed": True},
                   {"uv": [s, 0], "trajectory": [[0.0, *lifted], [0.4, lifted[0], lifted[1] - 0.15, lifted[2]],
                                                 [10.0, lifted[0], lifted[1] - 0.15, lifted[2]]]}]
        placement = {"origin": origin, "u_axis": [1, 0, 0], "v_axis": [0, 0, 1]}
    else:
        raise ValueError(f"scene must be 'swing' or 'corner_lift', got {name!r}")
    scene = {"gravity": [0, 9.81, 0], "handles": handles}
    truth = {"name": name, "cloth": cloth, "scene": scene, "placement": placement, "constants": constants,
             "simulation": {"dt": cfg["truth_dt"], "integrator": "midpoint", **cfg["truth_solver"]},
             "frames": {"count": cfg["frames"], "fps": cfg["fps"]},
             "features": {"per_frame": cfg["features_per_frame"], "noise_mm": cfg["noise_mm"], "seed": 0},
             "dense": {"grid": [16, 16], "noise_mm": 0.0}}
    return truth, {"name": name, "cloth": cloth, "scene": scene}


def fabric(base: dict, folder: Path, h: float, integrator: str, truth: dict, cfg: dict) -> dict:
    """fabric.yaml mapping: the seven constants free from the truth within 100× of it."""
    return {**base, "capture": {"path": str(folder / "capture_out")},
            "simulation": {"dt": h, "integrator": integrator, "jacobian": "projected", "cg_tol": 1e-10,
                           "derivative_cg_tol": 1e-10,
                           # BDF2 and midpoint converged, so that each shows its own dissipation
                           "newton_iterations": 0 if integrator == "backward_euler" else cfg["newton_iterations"]},
            "fit": {"parameters": {k: {"init": truth[k], "bounds": [truth[k] / 100, truth[k] * 100]} for k in SEVEN},
                    "loss": {"features": {"noise_mm": cfg["noise_mm"]}},
                    "optimiser": {"windows": "all", "max_steps": cfg["max_steps"]}}}


def _problem(folder: Path, base: dict, h: float, integrator: str, truth: dict, cfg: dict, n_steps: int):
    from fitting.config import parse_config
    from fitting.posterior.steps import one_step_per_frame
    from fitting.pipeline import prepare

    fc = parse_config(fabric(base, folder, h, integrator, truth, cfg), source=folder / "fabric.yaml")
    _, scene, free, problem, windows = prepare(fc)
    return fc, free, one_step_per_frame(problem, n_steps), windows


def n_steps_for(cfg: dict) -> int:
    return int(round((cfg["frames"] - 1) / cfg["fps"] / (min(cfg["hs_ms"]) * 1e-3)))


# %% jobs (run in dask workers)
def fit_job(folder: str, scene: str, h_ms: float, integrator: str, cfg: dict) -> dict:
    """Fit the seven constants at step h with ``integrator``: values, standard errors (σ
    known), loss, converged, and the Laplace covariance of θ = log c."""
    from clothjax.runtime import setup_jax

    setup_jax(cache=False)                  # a worker process's JAX
    from fitting.optimise import best_run, run_fit
    from fitting.optimise import pinv_or_nan

    truth = _truth(folder)
    _, base = scene_dicts(scene, cfg, truth)
    fc, free, problem, windows = _problem(Path(folder), base, h_ms * 1e-3, integrator, truth, cfg, n_steps_for(cfg))
    best = best_run(run_fit(problem, free, fc.fit.optimiser, windows, progress=False))
    r, J, rollout = best.final_eval
    J = np.asarray(J)
    # a Jacobian with NaN (a tangent solve that failed where the rollout did not) has no
    # Laplace covariance: its standard errors are NaN and the fit is left out of the slopes
    jac_ok = bool(np.all(np.isfinite(J)))
    cov = pinv_or_nan(J.T @ J)
    vals = free.values(np.asarray(best.final.theta))
    return {"scene": scene, "h_ms": h_ms, "integrator": integrator, "values": dict(zip(free.names, vals.tolist())),
            "se_log": dict(zip(free.names, np.sqrt(np.diag(cov)).tolist())), "cov_log": cov.tolist(),
            "theta": list(map(float, best.final.theta)), "loss": float(best.final.loss),
            "n_residuals": int(problem.n_residuals), "converged": bool(best.final.converged),
            "reason": best.final.reason, "rollout_ok": bool(int(rollout.result) == 0), "jacobian_finite": jac_ok}


def transfer_job(folder: str, scene: str, integrator: str, sets: dict, cfg: dict) -> dict:
    """Trajectory RMS (mm, every vertex and frame) against the truth of each constant set
    (name → {"h1_ms", "values"}) simulated at every h2 with ``integrator``."""
    from clothjax.runtime import setup_jax

    setup_jax(cache=False)                  # a worker process's JAX
    import jax.numpy as jnp

    from fitting.optimise import rollout_at

    truth = _truth(folder)
    _, base = scene_dicts(scene, cfg, truth)
    tr = np.load(Path(folder) / "truth_rollout.npz")
    out = {}
    for h2 in cfg["hs_ms"]:
        fc, free, problem, windows = _problem(Path(folder), base, h2 * 1e-3, integrator, truth, cfg, n_steps_for(cfg))
        frames = np.asarray(problem.frame_index)
        for name, s in sets.items():
            theta = jnp.asarray(free.to_theta([s["values"][k] for k in free.names]))
            ro = rollout_at(problem, theta, jnp.asarray(windows[-1]))
            x = np.asarray(ro.x)[frames]                 # fitted frames 1, 2, ... of the capture
            ref = tr["x"][1:1 + len(x)]
            rms = float(np.sqrt(np.mean(np.sum((x - ref) ** 2, axis=-1)))) * 1e3 if int(ro.result) == 0 else None
            out.setdefault(name, {})[str(h2)] = rms
    return out


def posterior_job(folder: str, scene: str, h_ms: float, fit: dict, cfg: dict, h5: str) -> dict:
    """emcee on the posterior at step h (backward Euler), started from the fit's Laplace;
    the chain in ``h5`` (resumed if it is there)."""
    from clothjax.runtime import setup_jax

    setup_jax(cache=False)                  # a worker process's JAX
    from fitting.config import PosteriorConfig
    from fitting.posterior.sampling import sample_posterior
    from fitting.posterior.density import build_density

    truth = _truth(folder)
    _, base = scene_dicts(scene, cfg, truth)
    fc, free, problem, windows = _problem(Path(folder), base, h_ms * 1e-3, "backward_euler", truth, cfg,
                                          n_steps_for(cfg))
    post = PosteriorConfig(**cfg["posterior"], runs=1, init_scale=0.5)
    density = build_density(post, free, problem)
    res = sample_posterior(density, problem, np.asarray(fit["theta"]), np.asarray(fit["cov_log"]), post, path=Path(h5),
                           fingerprint=f"{scene}-{h_ms}", resume=True, progress=False)
    run = res["emcee"][0]
    z = run.samples()
    return {"h_ms": h_ms, "tau": run.tau.tolist(), "iterations": run.iterations, "converged": run.converged,
            "acceptance": float(run.acceptance.mean()), "seconds": run.seconds,
            "values": np.exp(z[::max(1, len(z) // 4000)]).tolist(), "names": list(free.names)}


def _truth(folder) -> dict:
    import json

    return json.loads((Path(folder) / "truth.json").read_text())["constants"]


# %%
def main(argv=None) -> dict:
    from clothjax.runtime import setup_jax

    setup_jax(cache=False)                  # a worker process's JAX
    from clothjax.params import TABLE_3_1
    from fitting.posterior import sbc
    from fitting.jobs import run_jobs
    from fitting.synthetic.truth import TruthConfig, write_synthetic

    p = argparse.ArgumentParser(description=__doc__ or STUDY)
    p.add_argument("--quick", action="store_true", help="tiny settings: checks the study runs")
    p.add_argument("--out", type=Path, default=None, help="output folder")
    p.add_argument("--scheduler", default=None, help="a dask scheduler address (default: a LocalCluster here)")
    p.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes")
    args = p.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    out = C.out_dir(STUDY, args)
    work = out / "_work" if args.quick else WORK
    work.mkdir(parents=True, exist_ok=True)
    jobs_kw = {"scheduler": args.scheduler, "workers": 1 if args.quick else args.workers,
               "processes": not args.quick}
    constants = {k: TABLE_3_1[k] for k in SEVEN}

    # 1. truth
    folders = {}
    for name in cfg["scenes"]:
        f = work / name
        if not (f / "truth.json").is_file():
            t, _ = scene_dicts(name, cfg, constants)
            write_synthetic(TruthConfig.model_validate(t), f, progress=False)
        folders[name] = f

    # 2 and 4. fits at every h and integrator
    jobs = {f"fit_{s}_{i}_{h}ms": {"folder": str(folders[s]), "scene": s, "h_ms": h, "integrator": i, "cfg": cfg}
            for s in cfg["scenes"] for i in cfg["integrators"] for h in cfg["hs_ms"]}
    fits = run_jobs(fit_job, jobs, work / "fits", groups={n: f"{k['scene']}_{k['integrator']}" for n, k in jobs.items()},
                    **jobs_kw)

    def fitted(s, i, h):
        """The fit at (scene, integrator, h), or None where it is missing, its simulation failed
        or its Jacobian was not finite (no fit and no error bars)."""
        f = fits.get(f"fit_{s}_{i}_{h}ms")
        return f if f is not None and f.get("rollout_ok", True) and f.get("jacobian_finite", True) else None

    slopes = {s: {i: slope_table(fits, s, i, cfg, constants) for i in cfg["integrators"]} for s in cfg["scenes"]}

    # 5. transfer: naive, first-order remedy, and the low-dissipation integrator
    tjobs = {}
    for s in cfg["scenes"]:
        for i in cfg["integrators"]:
            sets = {}
            for h1 in cfg["hs_ms"]:
                fr = fitted(s, i, h1)
                if fr is None:
                    continue
                sets[f"naive_{h1}"] = {"h1_ms": h1, "values": fr["values"]}
                if i == "backward_euler":
                    for h2 in cfg["hs_ms"]:
                        sets[f"remedy_{h1}_to_{h2}"] = {"h1_ms": h1, "values": remedied(fr["values"], h1, h2)}
            tjobs[f"transfer_{s}_{i}"] = {"folder": str(folders[s]), "scene": s, "integrator": i, "sets": sets,
                                          "cfg": cfg}
    transfers = run_jobs(transfer_job, tjobs, work / "transfers", **jobs_kw)
    matrices = {s: transfer_matrices(transfers, s, cfg) for s in cfg["scenes"]}

    # 3. posteriors at a few h (swing, backward Euler)
    s0 = cfg["scenes"][0]
    pjobs = {f"posterior_{s0}_{h}ms": {"folder": str(folders[s0]), "scene": s0, "h_ms": h,
                                       "fit": fitted(s0, "backward_euler", h), "cfg": cfg,
                                       "h5": str(work / "posteriors" / f"chain_{s0}_{h}ms.h5")}
             for h in cfg["posterior_hs_ms"] if fitted(s0, "backward_euler", h) is not None}
    posts = run_jobs(posterior_job, pjobs, work / "posteriors", **jobs_kw)

    # 6. calibration
    # (placed: the fitter's own initial state from frame 0's data; exact: the truth's)
    sb = sbc.settings(**{k: v for k, v in cfg["sbc"].items() if k not in ("replicates", "starts")})
    names = {st: [f"sbc_{'' if st == 'placed' else st + '_'}{k:03d}" for k in range(cfg["sbc"]["replicates"])]
             for st in cfg["sbc"]["starts"]}
    sjobs = {n: {"index": k, "s": {**sb, "start": st}} for st, ns in names.items() for k, n in enumerate(ns)}
    reps = run_jobs(sbc.replicate, sjobs, work / "sbc", **jobs_kw)
    by_start = {st: [reps[n] for n in ns if n in reps] for st, ns in names.items()}
    calib = {st: sbc.coverage(rs) for st, rs in by_start.items() if rs}

    # %% figures
    for s in cfg["scenes"]:
        plot_damping(out / f"damping_vs_h_{s}.png", fits, s, cfg, constants, slopes[s])
        plot_transfer(out / f"transfer_{s}.png", matrices[s], cfg, s)
    plot_ridge(out / "ridge.png", fits, posts, s0, cfg, constants, slopes[s0]["backward_euler"])
    for st, c in calib.items():
        plot_calibration(out / ("calibration.png" if st == "placed" else f"calibration_{st}.png"), c, by_start[st], st)

    # %% numbers
    res = {"config": cfg, "truth": constants,
           "truth_solver": truth_solver_text(cfg["truth_solver"]),
           "fits": {k: {kk: vv for kk, vv in v.items() if kk != "cov_log"} for k, v in fits.items()},
           "slopes": slopes, "transfer": matrices,
           "posteriors": {k: {kk: vv for kk, vv in v.items() if kk != "values"} | {"summary": post_summary(v)}
                          for k, v in posts.items()},
           "calibration": {st: {m: {lv: d for lv, d in c.items() if lv != "rank_fraction"} for m, c in cs.items()}
                           for st, cs in calib.items()},
           "calibration_settings": sb, "calibration_replicates": {st: len(rs) for st, rs in by_start.items()},
           "calibration_z": {st: sbc_z(rs) for st, rs in by_start.items() if rs},
           "simulation_failed": sorted(k for k, v in fits.items() if not v.get("rollout_ok", True)),
           "derivative_failed": sorted(k for k, v in fits.items()
                                       if v.get("rollout_ok", True) and not v.get("jacobian_finite", True)),
           "job_failures": sorted(p.name for p in work.rglob("*.error.txt"))}
    return C.finish(out, res, args, observations)


# %% analysis
def remedied(values: dict, h1_ms: float, h2_ms: float) -> dict:
    """Damping carried from step h1 to h2 as d + k·h1 − k·h2 (each B&W term's d and k)."""
    v = dict(values)
    for d, k in PAIRS:
        v[d] = max(values[d] + values[k] * (h1_ms - h2_ms) * 1e-3, 1e-3 * values[d])
    return v


def gravity_omega2(cfg: dict) -> float:
    """ω² of a uniform sheet swinging about its top edge: 3g/(2L)."""
    return 3 * 9.81 / (2 * cfg["size"])


def drag_share() -> float:
    """How many times k_drag·area one vertex's normal motion feels per unit of its lumped
    area: 3 with the per-vertex convention (each triangle's whole area at each vertex), 1
    with area-shared drag."""
    import clothjax as cj

    mesh = cj.grid_mesh(2, 2, 1.0, 1.0)
    return 3.0 if getattr(cj.make_model(mesh), "drag", "area_shared") == "per_vertex" else 1.0


def predicted(name: str, h_ms: float, truth: dict, cfg: dict) -> float:
    """First-order prediction of the constant a fit at step h recovers: d − k·h for the B&W
    terms; for k_drag, k_drag − ρ·ω²·h/q with ω² the gravity swing's (swing scene)."""
    h = h_ms * 1e-3
    for d, k in PAIRS:
        if name == d:
            return truth[d] - truth[k] * h
    if name == "k_drag":
        return truth["k_drag"] - 0.1 * gravity_omega2(cfg) * h / drag_share()
    return truth[name]


def slope_table(fits: dict, scene: str, integrator: str, cfg: dict, truth: dict) -> dict:
    """Per damping constant: the least-squares slope ∂c/∂h (per s) of the fitted values over
    h ≤ 10 ms (weighted by 1/SE²), its SE, the predicted slope (−k, or −ρω²/q for drag), and
    each fit's value against the prediction."""
    out = {}
    for name in ("d_stretch", "d_shear", "d_bend", "k_drag"):
        rows = [(h, f["values"][name], f["values"][name] * f["se_log"][name], f["se_log"][name], f["converged"])
                for h in cfg["hs_ms"]
                if (f := fits.get(f"fit_{scene}_{integrator}_{h}ms")) is not None and f.get("rollout_ok", True)
                and f.get("jacobian_finite", True)]
        pred_slope = (predicted(name, 1.0, truth, cfg) - truth[name]) / 1e-3
        entry = {"predicted_slope": pred_slope,
                 "points": [{"h_ms": h, "value": v, "se": se, "interval_95": [v * math.exp(-1.96 * sl),
                                                                              v * math.exp(1.96 * sl)],
                             "predicted": predicted(name, h, truth, cfg), "relative_bias": v / truth[name] - 1,
                             "predicted_relative_bias": predicted(name, h, truth, cfg) / truth[name] - 1,
                             "converged": conv}
                            for h, v, se, sl, conv in rows]}
        small = [(h * 1e-3, v, se) for h, v, se, _, conv in rows if h <= 10 and conv and math.isfinite(se)]
        if len(small) >= 2:
            hh, vv, ss = map(np.asarray, zip(*small))
            w = 1 / np.maximum(ss, 1e-30) ** 2
            A = np.stack([np.ones_like(hh), hh], 1)
            cov = np.linalg.inv(A.T @ (w[:, None] * A))
            a, b = cov @ A.T @ (w * vv)
            entry.update(slope=float(b), slope_se=float(np.sqrt(cov[1, 1])), intercept=float(a),
                         slope_over_predicted=float(b / pred_slope) if pred_slope else None)
        out[name] = entry
    return out


def transfer_matrices(transfers: dict, scene: str, cfg: dict) -> dict:
    """RMS (mm) matrices [h1][h2]: backward Euler naive and remedied, and each other
    integrator naive."""
    out = {}
    for key, t in transfers.items():
        if not key.startswith(f"transfer_{scene}_"):
            continue
        integ = key[len(f"transfer_{scene}_"):]
        out[f"{integ}"] = {str(h1): t.get(f"naive_{h1}", {}) for h1 in cfg["hs_ms"]}
        if integ == "backward_euler":
            out["backward_euler_remedy"] = {str(h1): {str(h2): t.get(f"remedy_{h1}_to_{h2}", {}).get(str(h2))
                                                      for h2 in cfg["hs_ms"]} for h1 in cfg["hs_ms"]}
    return out


def post_summary(p: dict) -> dict:
    v = np.asarray(p["values"])
    return {n: {"q05": float(np.quantile(v[:, i], 0.05)), "q50": float(np.median(v[:, i])),
                "q95": float(np.quantile(v[:, i], 0.95))} for i, n in enumerate(p["names"])}


# %% figures
DAMPING = ("d_stretch", "d_shear", "d_bend", "k_drag")
MARK = {"backward_euler": "o", "bdf2": "s", "midpoint": "^"}


def plot_damping(path, fits, scene, cfg, truth, slopes):
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    hs = np.array(cfg["hs_ms"], float)
    grid = np.geomspace(hs.min() / 1.5, hs.max() * 1.5, 100)
    for ax, name in zip(axes, DAMPING):
        ax.plot(grid, [predicted(name, h, truth, cfg) for h in grid], "k--", lw=1,
                label="first order: d − k·h" if name != "k_drag" else "k_drag − ρω²h/q")
        ax.axhline(truth[name], color="0.6", lw=0.8, label="truth")
        for integ, tab in slopes.items():
            pts = tab[name]["points"]
            if pts:
                v = np.array([q["value"] for q in pts])
                # intervals clipped to the fit's bounds (truth ×/÷ 100): an undetermined constant's
                # Laplace interval spans decades
                iv = np.clip(np.array([q["interval_95"] for q in pts], float), truth[name] / 100, truth[name] * 100)
                ax.errorbar([q["h_ms"] for q in pts], v, yerr=[v - iv[:, 0], iv[:, 1] - v],
                            fmt=MARK.get(integ, "o") + "-", ms=4, lw=1, capsize=2, label=integ)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("fit step h (ms)")
        ax.set_title(name)
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{scene}: recovered damping constants vs the fit's timestep (95 % error bars, clipped to the bounds)")
    fig.tight_layout()
    C.savefig(fig, path)


def plot_ridge(path, fits, posts, scene, cfg, truth, slopes):
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    for ax, name in zip(axes, DAMPING):
        pts = slopes[name]["points"]
        h = np.array([q["h_ms"] for q in pts])
        if len(h):
            v = np.array([q["value"] for q in pts])
            iv = np.clip(np.array([q["interval_95"] for q in pts], float), truth[name] / 100, truth[name] * 100)
            ax.errorbar(h, v, yerr=[v - iv[:, 0], iv[:, 1] - v], fmt="o", ms=3, capsize=2,
                        label="fit, 95 % Laplace interval (clipped to the bounds)")
        for p in posts.values():
            v = np.asarray(p["values"])[:, p["names"].index(name)]
            parts = ax.violinplot([v], positions=[p["h_ms"]], widths=0.25 * p["h_ms"], showextrema=False)
            for b in parts["bodies"]:
                b.set_alpha(0.4)
        grid = np.linspace(0, max(cfg["hs_ms"]), 50)
        ax.plot(grid, [predicted(name, g, truth, cfg) for g in grid], "k--", lw=1, label="slope −k (predicted)")
        if "slope" in slopes[name]:
            g10 = np.linspace(0, 10, 20)
            ax.plot(g10, slopes[name]["intercept"] + slopes[name]["slope"] * g10 * 1e-3, "C1-", lw=1,
                    label=f"measured slope (h ≤ 10 ms): {slopes[name]['slope']:.3g}/s")
        ax.set_xlabel("h (ms)")
        ax.set_title(f"{name} (predicted slope {slopes[name]['predicted_slope']:.3g}/s)", fontsize=9)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{scene}, backward Euler: the (damping, h) ridge — posteriors (violins: emcee) and fits")
    fig.tight_layout()
    C.savefig(fig, path)


def plot_transfer(path, mats, cfg, scene):
    keys = [k for k in ("backward_euler", "backward_euler_remedy", "bdf2", "midpoint") if k in mats]
    hs = [str(h) for h in cfg["hs_ms"]]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.8), squeeze=False)
    vals = [mats[k][a].get(b) for k in keys for a in hs for b in hs]
    vmax = max([v for v in vals if v is not None] or [1.0])
    for ax, k in zip(axes[0], keys):
        M = np.array([[np.nan if mats[k][a].get(b) is None else mats[k][a][b] for b in hs] for a in hs])
        ax.imshow(M, cmap="viridis", vmin=0, vmax=vmax)
        for i in range(len(hs)):
            for j in range(len(hs)):
                if np.isfinite(M[i, j]):
                    ax.text(j, i, f"{M[i, j]:.2g}", ha="center", va="center", fontsize=7,
                            color="w" if M[i, j] < 0.6 * vmax else "k")
        ax.set_xticks(range(len(hs)), hs)
        ax.set_yticks(range(len(hs)), hs)
        ax.set_xlabel("simulated at h2 (ms)")
        ax.set_ylabel("fitted at h1 (ms)")
        ax.set_title({"backward_euler": "backward Euler, d as fitted", "backward_euler_remedy":
                      "backward Euler, d + k·h1 − k·h2", "bdf2": "BDF2", "midpoint": "midpoint"}[k], fontsize=9)
    fig.suptitle(f"{scene}: trajectory RMS against the truth (mm)")
    fig.tight_layout()
    C.savefig(fig, path)


def sbc_z(reps: list[dict]) -> dict:
    """Per constant, the RMS over replicates of (fit − truth)/SE in log space (1 when the
    Laplace error bars are right)."""
    names = list(reps[0]["truth"])
    z = np.array([[(math.log(r["fit"][k]) - math.log(r["truth"][k])) / sd for k, sd in zip(names, r["laplace_sd_log"])]
                  for r in reps])
    return dict(zip(names, np.sqrt(np.mean(z ** 2, axis=0)).tolist()))


def plot_calibration(path, calib, reps, start="placed"):
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    ax = axes[0]
    for j, m in enumerate(("laplace", "mcmc")):
        for i, lv in enumerate(("50", "90")):
            c = calib[m][lv]
            ax.bar(i * 3 + j, 100 * c["pooled"], yerr=196 * c["se"], color=f"C{j}", capsize=3,
                   label={"laplace": "Laplace", "mcmc": "emcee"}[m] if i == 0 else None)
        ax.axhline(50, color="k", ls=":", lw=0.8)
        ax.axhline(90, color="k", ls=":", lw=0.8)
    ax.set_xticks([0.5, 3.5], ["50 % intervals", "90 % intervals"])
    ax.set_ylabel("coverage (%)")
    ax.legend(fontsize=8)
    ax.set_title(f"{len(reps)} replicates × 7 constants, {start} initial state")
    ax = axes[1]
    for j, m in enumerate(("laplace", "mcmc")):
        ranks = np.asarray(calib[m]["rank_fraction"]).ravel()
        ax.hist(ranks, bins=10, range=(0, 1), histtype="step", color=f"C{j}", lw=1.5,
                label={"laplace": "Laplace", "mcmc": "emcee"}[m])
    ax.axhline(len(np.asarray(calib["mcmc"]["rank_fraction"]).ravel()) / 10, color="k", ls=":", lw=0.8)
    ax.set_xlabel("rank of the truth in the posterior (fraction)")
    ax.set_title("SBC ranks (uniform when calibrated)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    C.savefig(fig, path)


# %% observations
def observations(r: dict) -> str:
    f3 = C.fmt
    cfg = r["config"]
    lines = []
    for s, per in r["slopes"].items():
        rows = []
        for integ, tab in per.items():
            for name in DAMPING:
                e = tab[name]
                pts = {q["h_ms"]: q for q in e["points"]}
                cells = " | ".join(f"{f3(100 * pts[h]['relative_bias'], 2)} ({f3(100 * pts[h]['predicted_relative_bias'], 2)})"
                                   + ("" if pts[h]["converged"] else "*") if h in pts else "—" for h in cfg["hs_ms"])
                rows.append(f"| {integ} | {name} | {cells} | {f3(e.get('slope'))} ± {f3(e.get('slope_se'))} | "
                            f"{f3(e['predicted_slope'])} | {f3(e.get('slope_over_predicted'))} |")
        head = " | ".join(f"{h} ms" for h in cfg["hs_ms"])
        lines.append(f"**{s}**: bias of the fitted constant, % (first-order prediction in brackets), and the slope "
                     f"∂c/∂h over h ≤ 10 ms\n\n| integrator | constant | {head} | slope (/s) | predicted | ratio |\n"
                     f"|---|---|{'---|' * len(cfg['hs_ms'])}---|---|---|\n" + "\n".join(rows) + "\n")
    tlines = []
    for s, mats in r["transfer"].items():
        for k, M in mats.items():
            diag = [M[str(h)].get(str(h)) for h in cfg["hs_ms"]]
            worst = max([v for a in M.values() for v in a.values() if v is not None] or [float("nan")])
            tlines.append(f"* {s}, {k}: RMS on the diagonal (fitted and simulated at the same h) "
                          f"{', '.join(f3(v) for v in diag)} mm; worst off-diagonal {f3(worst)} mm.")
    post = "\n".join(f"* {k}: {p['iterations']} steps, τ max {f3(max(p['tau']))}, stopping rule "
                     f"{'met' if p['converged'] else 'NOT met'}, acceptance {f3(p['acceptance'])}; medians "
                     + ", ".join(f"{n} {f3(q['q50'])}" for n, q in p["summary"].items() if n in DAMPING)
                     for k, p in r["posteriors"].items())
    start_words = {"placed": "the initial state placed by the fitter from frame 0's noise-free dense map and its "
                             "noisy features, as on a real capture",
                   "exact": "frame 0's features dropped, so that the placed initial state is the truth's"}
    cal_parts = []
    for st, cs in r["calibration"].items():
        rows = "\n".join(
            f"* {m}: 50 % intervals cover {f3(100 * c['50']['pooled'])} % ± {f3(100 * c['50']['se'])}, 90 % intervals "
            f"{f3(100 * c['90']['pooled'])} % ± {f3(100 * c['90']['se'])} (over {c['90']['trials']} constant-replicates)"
            for m, c in cs.items())
        z = r["calibration_z"][st]
        png = "calibration.png" if st == "placed" else f"calibration_{st}.png"
        cal_parts.append(f"**{st}** ({r['calibration_replicates'][st]} replicates; {start_words.get(st, st)}):\n\n{rows}\n"
                         f"* RMS of (fit − truth)/SE per constant (1 when the Laplace error bars are right): "
                         + ", ".join(f"{n} {f3(v)}" for n, v in z.items()) + f"\n\n![calibration, {st}]({png})\n")
    cal_txt = "\n".join(cal_parts) or "not run"
    return f"""# Timestep and damping — observations

**Thesis (ch. 7):** "cloth behaviour in Baraff and Witkin's simulator is highly dependent on the choice
of timestep, with large timesteps causing a strong damping effect on cloth motion. This makes the
recovery of damping parameters ill-posed, since a given set of recovered damping parameters cannot
necessarily be retargetted to yield similar motion."

**Setup.** {cfg['patches']} × {cfg['patches']} patches, {cfg['size']} m square, {cfg['frames']} frames at
{f3(cfg['fps'])} fps; truth: {r['truth_solver']} at {f3(1e3 * cfg['truth_dt'])} ms;
{cfg['features_per_frame']} feature points per frame with
{f3(cfg['noise_mm'])} mm noise; fits of the seven constants (projected Jacobian, MPCG tolerance 1e-10,
BDF2 and midpoint converged by up to {cfg['newton_iterations']} Newton corrections per step),
started at the truth, Levenberg–Marquardt over the whole window. First-order prediction d − k·h
for the three B&W terms; for k_drag, k_drag − ρω²h/q with ω² = 3g/(2L) = {f3(gravity_omega2(cfg))} s⁻²
(the gravity swing of the sheet) and q the drag convention's share.

## Recovered damping against h

{chr(10).join(lines)}
\\* the fit stopped at its step cap (max_steps {cfg['max_steps']}), not converged; left out of the slope.
— its simulation failed at the truth's constants (left out): {', '.join(r['simulation_failed']) or 'none'}; or
its Jacobian was not finite (a derivative solve failed, so no fit; left out): {', '.join(r.get('derivative_failed', [])) or 'none'}.

{chr(10).join(f"![{s}](damping_vs_h_{s}.png){chr(10)}" for s in r["slopes"])}
## The ridge

{post or 'no posterior run'}

![ridge](ridge.png)

## Transfer across timesteps

{chr(10).join(tlines)}

{chr(10).join(f"![transfer, {s}](transfer_{s}.png){chr(10)}" for s in r["transfer"])}
## Calibration ({r['calibration_settings']['patches']} patches, {r['calibration_settings']['frames'] - 1} fitted
frames, prior log-uniform within ×/÷{r['calibration_settings']['prior_factor']} of Table 3.1)

{cal_txt}

Failed jobs: {', '.join(r['job_failures']) or 'none'}.
"""


if __name__ == "__main__":
    main()
