"""Benchmark: a posterior over the seven constants, the cost of NUTS's transition and a race
of samplers on the same posterior.

    python -m benchmarks.posterior [--patches 12] [--cost] [--samplers stretch,de,nuts]
                                   [--budget-s 600] [--walkers 16] [--chains 4] [--warmup 150]
                                   [--adapt-metric] [--gradient reverse] [--devices N] [--json out.json]

The proxy: the swinging cloth of ``examples/swing`` (0.63 × 0.67 m held at its two top
corners, released 60° from the vertical) on ``--patches``² patches, simulated by backward
Euler at 1.25 ms, observed through 100 feature points per frame with 1 mm noise over 12
fitted frames at 20 fps (3,600 residuals), and fitted by backward Euler at 5 ms (120 steps
per rollout); log-uniform priors over [c/100, 100 c] around the truth, σ fixed at 1 mm, the
samplers in log coordinates. After a fit from the truth:

1. ``--cost``: on one device, the median seconds (of 3, after the compile) of log p alone
   (one forward rollout) and of log p with its gradient, by reverse mode, by forward mode
   (seven tangents), and by reverse mode with the other Jacobian (exact or projected) in the solves,
   with each gradient's relative difference from reverse mode's;
2. each of ``--samplers`` for ``--budget-s`` wall seconds or to its stopping rule: emcee's
   stretch move (``stretch``) and differential evolution (``de``), ``--walkers`` walkers, one
   ensemble (R̂ over its walkers; stopping rule N > 50 τ); NUTS (``nuts``), ``--chains``
   chains over the host devices, ``--warmup`` transitions of warm-up, then until R̂ ≤ 1.01 and
   minimum bulk ESS ≥ 400 or the budget (warm-up included). Per sampler: the minimum bulk ESS
   over the seven constants, R̂, ESS per second (sampling seconds, warm-up and burn-in
   included, compilation not), divergences (NUTS), and the seconds to ESS 400 extrapolated
   at the measured rate.

Walkers and chains are shared over ``--devices`` host devices (default one per core:
:mod:`clothjax.runtime`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

SEVEN = ("k_stretch", "k_shear", "k_bend", "d_stretch", "d_shear", "d_bend", "k_drag")


def proxy(folder: Path, patches: int):
    from clothjax.params import TABLE_3_1
    from fitting.config import parse_config
    from fitting.pipeline import prepare
    from fitting.synthetic.truth import TruthConfig, write_synthetic

    size = [0.63, 0.67]
    scene = {"gravity": [0, 9.81, 0], "handles": [{"uv": [0, 0], "radius": 0.01, "fixed": True},
                                                  {"uv": [0.63, 0], "radius": 0.01, "fixed": True}]}
    cloth = {"size": size, "patches": [patches, patches]}
    write_synthetic(TruthConfig.model_validate({
        "name": "proxy", "cloth": cloth, "scene": scene,
        "placement": {"origin": [-0.315, -0.29, 1.35], "u_axis": [1, 0, 0], "v_axis": [0, 0.5, 0.8660254]},
        "simulation": {"dt": 0.00125, "cg_tol": 1e-8}, "frames": {"count": 13, "fps": 20},
        "features": {"per_frame": 100, "noise_mm": 1.0, "seed": 0}, "dense": {"grid": [24, 24]}}),
        folder, progress=False)
    t = {k: TABLE_3_1[k] for k in SEVEN}
    cfg = parse_config({"name": "proxy", "capture": {"path": str(folder / "capture_out")}, "cloth": cloth,
                        "scene": scene, "simulation": {"dt": 0.005, "cg_tol": 1e-8},
                        "fit": {"parameters": {k: {"init": v, "bounds": [v / 100, v * 100]} for k, v in t.items()},
                                "optimiser": {"windows": "all", "max_steps": 30}}},
                       source=folder / "fabric.yaml")
    return cfg, prepare(cfg)


def _median_time(fn, n: int = 3) -> tuple[float, float]:
    """(seconds of the first call, median seconds of ``n`` more) of ``fn()``, which blocks."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts))


def cost_table(density, problem, z) -> dict:
    """Seconds of log p and of its gradient (reverse, forward, reverse with the projected
    Jacobian) at ``z`` on one device; see the module docstring."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from fitting.posterior.nuts import log_density_fn

    z = jnp.asarray(z)
    value = eqx.filter_jit(lambda d, p, z: d(p, z))
    vg = {g: eqx.filter_jit(lambda d, p, z, g=g: jax.value_and_grad(log_density_fn(d, p, g))(z))
          for g in ("reverse", "forward")}
    jac = problem.solver.jacobian
    alt = "exact" if jac == "projected" else "projected"
    other = dataclasses.replace(problem, solver=dataclasses.replace(problem.solver, jacobian=alt))
    runs = {f"log p (one forward rollout; {jac} Jacobian)": (value, problem, None),
            "log p and gradient, reverse mode": (vg["reverse"], problem, "reverse"),
            "log p and gradient, forward mode (7 tangents)": (vg["forward"], problem, "forward"),
            f"log p and gradient, reverse mode, {alt} Jacobian": (vg["reverse"], other, alt)}
    out, ref = {}, None
    for label, (f, prob, kind) in runs.items():
        res = {}
        first, med = _median_time(lambda: jax.block_until_ready(f(density, prob, z)))
        val = f(density, prob, z)
        res.update(compile_and_first_s=first, median_s=med)
        if kind is not None:
            g = np.asarray(val[1])
            if kind == "reverse":
                ref = g
            res["gradient_rel_diff"] = float(np.linalg.norm(g - ref) / np.linalg.norm(ref)) if ref is not None else None
            res["log_p"] = float(val[0])
        else:
            res["log_p"] = float(val)
        out[label] = res
        print(f"{label}: {res}", flush=True)
    base = out[f"log p (one forward rollout; {jac} Jacobian)"]["median_s"]
    for r in out.values():
        r["rollouts"] = r["median_s"] / base
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--patches", type=int, default=12)
    ap.add_argument("--cost", action="store_true", help="the cost table of log p and its gradient")
    ap.add_argument("--samplers", default="stretch,de,nuts", help="stretch, de, nuts, comma-separated ('' for none)")
    ap.add_argument("--budget-s", type=float, default=600.0, help="wall seconds for each sampler at most")
    ap.add_argument("--walkers", type=int, default=16)
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=150)
    ap.add_argument("--check-every", type=int, default=25)
    ap.add_argument("--adapt-metric", action="store_true", help="NUTS: Stan's windows for the metric")
    ap.add_argument("--gradient", default="reverse", choices=("reverse", "forward"))
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--devices", type=int, default=None,
                    help="host devices the walkers are shared over (default: one per core; 1: one device)")
    ap.add_argument("--no-fit", action="store_true",
                    help="no fit: the cost table at the truth (only with --samplers '')")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.no_fit and a.samplers:
        ap.error("--no-fit needs --samplers '' (the samplers start at the fit)")

    from clothjax.runtime import setup_jax

    setup_jax(split=True, n=a.devices)
    import jax

    from fitting.config import NutsConfig, PosteriorConfig
    from fitting.optimise import best_run, pinv_or_nan, run_fit
    from fitting.posterior.density import build_density, ensemble_log_prob, ensemble_mode, laplace_in_coordinates
    from fitting.posterior.sampling import _inside, analyse, sample_posterior

    out = {"patches": a.patches, "budget_s": a.budget_s, "device": jax.default_backend(),
           "devices": jax.local_device_count()}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        cfg, (_, scene, free, problem, windows) = proxy(tmp, a.patches)
        if a.no_fit:
            from clothjax.params import TABLE_3_1

            theta = np.log([TABLE_3_1[k] for k in free.names])
            cov = 0.01 * np.eye(len(theta))
        else:
            runs = run_fit(problem, free, cfg.fit.optimiser, windows, progress=False)
            best = best_run(runs)
            J = np.asarray(best.final_eval[1])
            theta = np.asarray(best.final.theta)
            cov = pinv_or_nan(J.T @ J)
        out["fit_seconds"] = time.perf_counter() - t0
        out["fit"] = dict(zip(free.names, free.values(theta).tolist()))
        out["n_residuals"] = int(problem.n_residuals)
        print(f"fit: {out['fit_seconds']:.0f} s, {out['fit']}", flush=True)

        density = build_density(PosteriorConfig(), free, problem)
        z_mean, z_cov = laplace_in_coordinates(density, theta, cov)
        if a.cost:              # at the fit moved inside the prior's box (as the samplers start)
            out["cost"] = cost_table(density, problem, _inside(density, z_mean, z_cov)[0])

        for name in [s for s in a.samplers.split(",") if s]:
            if name == "nuts":
                nc = NutsConfig(chains=a.chains, warmup=a.warmup, check_every=a.check_every, max_samples=10 ** 6,
                                adapt_metric=a.adapt_metric, gradient=a.gradient, max_depth=a.max_depth,
                                max_seconds=a.budget_s)
                pc = PosteriorConfig(sampler="nuts", nuts=nc)
            else:
                mode = ensemble_mode("auto", problem.x0.shape[0])
                zb = z_mean + 0.1 * np.random.default_rng(0).normal(size=(a.walkers // 2, 7)) @ np.linalg.cholesky(
                    z_cov).T
                _, half = _median_time(lambda: ensemble_log_prob(density, problem, zb, mode), n=2)
                steps = max(100, int(a.budget_s / (2 * half)))
                pc = PosteriorConfig(walkers=a.walkers, runs=1, max_steps=steps, moves=name, ensemble=mode,
                                     init_scale=0.5)
            t0 = time.perf_counter()
            res = sample_posterior(density, problem, theta, cov, pc, path=tmp / f"{name}.h5", progress=True)
            wall = time.perf_counter() - t0
            doc = analyse(res, density, free, theta, cov)
            d = doc["nuts" if name == "nuts" else "emcee"]
            row = {"wall_s": wall, "min_ess_bulk": d["min_ess_bulk"], "ess_per_second": d["ess_per_second"],
                   "seconds": d["seconds"], "max_rhat": max(d["rhat"].values()), "rhat": d["rhat"],
                   "ess_bulk": d["ess_bulk"]}
            if name == "nuts":
                row.update({k: d[k] for k in ("chains", "warmup", "samples", "acceptance", "divergent",
                                              "divergent_fraction", "divergent_warmup",
                                              "gradient_evaluations_per_transition",
                                              "gradient_evaluations_per_transition_warmup", "tree_depth_mean",
                                              "tree_depth_max", "at_max_depth_fraction", "step_size",
                                              "warmup_seconds", "sampling_seconds", "compile_seconds",
                                              "converged", "reason", "min_ess_tail", "history")})
                n_trans = d["chains"] * (d["warmup"] + d["samples"])
                # chains share the devices and run one after another on each
                row["seconds_per_transition_per_chain"] = d["seconds"] * min(jax.local_device_count(),
                                                                            d["chains"]) / max(n_trans, 1)
            else:
                run = res["emcee"][0]
                row.update(steps=run.iterations, converged=run.converged, reason=run.reason,
                           tau=run.tau.tolist(), tau_max=float(np.max(run.tau)),
                           acceptance=d["runs"][0]["acceptance"], seconds_per_step=run.seconds / run.iterations,
                           seconds_to_50_tau=run.seconds if run.converged else
                           50 * float(np.max(run.tau)) * run.seconds / run.iterations)
            rate = row["ess_per_second"]
            row["seconds_to_ess_400"] = 400.0 / rate if rate else None
            out[name] = row
            print(f"{name}: {json.dumps({k: v for k, v in row.items() if k != 'history'})}", flush=True)
    if a.json:
        from clothjax import atomic  # the package is imported after JAX is set up
        atomic.write_json(a.json, out, indent=2)
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
