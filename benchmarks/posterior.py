"""Benchmark: a posterior over the seven constants on a 12 × 12 proxy, emcee against NUTS.

    python -m benchmarks.posterior [--patches 12] [--walkers 16] [--budget-s 1800]
                                   [--nuts-warmup 100] [--nuts-samples 100] [--no-nuts]
                                   [--coords log,linear] [--moves stretch,de] [--devices N]
                                   [--json out.json]

The proxy: the swinging cloth of ``examples/swing`` (0.63 × 0.67 m held at its two top
corners, released 60° from the vertical) on ``--patches``² patches, simulated by backward
Euler at 1.25 ms, observed through 100 feature points per frame with 1 mm noise over 12
fitted frames at 20 fps, and fitted by backward Euler at 5 ms (120 steps per rollout). After a
fit from the truth:

Walkers are shared over ``--devices`` host devices (default one per core:
:mod:`clothjax.runtime`).

1. the ensemble's one compiled call: half the walkers evaluated as ``jax.lax.map`` (a loop)
   against ``jax.vmap``, the median seconds of three calls after the compile;
2. emcee in ``log`` and in ``linear`` coordinates, with each of ``--moves``, each run to the stopping rule (N > 50 τ,
   τ changed by < 1 %) or until its share of ``--budget-s`` is spent: τ per coordinate, the
   steps, whether the rule was met, and the wall time to 50 τ (measured, or extrapolated
   from the seconds per step where the budget ran out);
3. NUTS (one chain, ``--nuts-warmup`` + ``--nuts-samples``): gradient evaluations per
   transition and effective samples per second, side by side with emcee's.
"""

from __future__ import annotations

import argparse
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


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--patches", type=int, default=12)
    ap.add_argument("--walkers", type=int, default=16)
    ap.add_argument("--budget-s", type=float, default=1800.0, help="wall seconds for each emcee run at most")
    ap.add_argument("--nuts-warmup", type=int, default=100)
    ap.add_argument("--nuts-samples", type=int, default=100)
    ap.add_argument("--devices", type=int, default=None,
                    help="host devices the walkers are shared over (default: one per core; 1: one device)")
    ap.add_argument("--coords", default="log,linear", help="emcee's parameterisations to run, comma-separated")
    ap.add_argument("--moves", default="stretch", help="emcee's proposals to run (stretch, de), comma-separated")
    ap.add_argument("--no-nuts", action="store_true", help="leave NUTS out")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)

    from clothjax.runtime import setup_jax

    setup_jax(split=True, n=a.devices)

    from fitting.config import NutsConfig, PosteriorConfig
    from fitting.optimise import best_run, run_fit
    from fitting.posterior.sampling import analyse, sample_posterior
    from fitting.posterior.density import build_density, ensemble_log_prob, laplace_in_coordinates, with_coordinates
    from fitting.optimise import pinv_or_nan

    out = {"patches": a.patches, "walkers": a.walkers, "budget_s": a.budget_s, "device": jax.default_backend(),
           "devices": jax.local_device_count()}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        cfg, (_, scene, free, problem, windows) = proxy(tmp, a.patches)
        runs = run_fit(problem, free, cfg.fit.optimiser, windows, progress=False)
        best = best_run(runs)
        r, J, _ = best.final_eval
        J = np.asarray(J)
        theta = np.asarray(best.final.theta)
        cov = pinv_or_nan(J.T @ J)
        out["fit_seconds"] = time.perf_counter() - t0
        out["fit"] = dict(zip(free.names, free.values(theta).tolist()))
        out["n_residuals"] = int(problem.n_residuals)
        print(f"fit: {out['fit_seconds']:.0f} s, {out['fit']}", flush=True)

        post = PosteriorConfig(walkers=a.walkers, runs=1, max_steps=10 ** 6)
        density = build_density(post, free, problem)
        z_mean, z_cov = laplace_in_coordinates(density, theta, cov)
        zb = z_mean + 0.1 * np.random.default_rng(0).normal(size=(a.walkers // 2, len(z_mean))) @ np.linalg.cholesky(
            z_cov).T
        timing = {}
        for mode in ("map", "vmap"):
            t0 = time.perf_counter()
            ensemble_log_prob(density, problem, zb, mode)
            first = time.perf_counter() - t0
            ts = []
            for _ in range(3):
                t0 = time.perf_counter()
                ensemble_log_prob(density, problem, zb, mode)
                ts.append(time.perf_counter() - t0)
            timing[mode] = {"compile_and_first_s": first, "median_s": float(np.median(ts)),
                            "per_walker_ms": 1e3 * float(np.median(ts)) / len(zb)}
            print(f"ensemble of {len(zb)} as {mode}: {timing[mode]}", flush=True)
        out["ensemble"] = timing
        mode = min(timing, key=lambda m: timing[m]["median_s"])
        step_s = 2 * timing[mode]["median_s"]
        out["ensemble_choice"] = mode

        runs = [(c, m) for c in a.coords.split(",") for m in a.moves.split(",")]
        for coords, moves in runs:
            dens = with_coordinates(density, coords)
            steps = int(a.budget_s / len(runs) / step_s)
            pc = PosteriorConfig(walkers=a.walkers, runs=1, max_steps=max(200, steps), parameterisation=coords,
                                 moves=moves, ensemble=mode, init_scale=0.5)
            key = f"emcee_{coords}" + ("" if moves == "stretch" else f"_{moves}")
            t0 = time.perf_counter()
            res = sample_posterior(dens, problem, theta, cov, pc, path=tmp / f"{key}.h5", progress=True)
            wall = time.perf_counter() - t0
            run = res["emcee"][0]
            doc = analyse(res, dens, free, theta, cov)["emcee"]
            per_step = run.seconds / run.iterations
            out[key] = {"steps": run.iterations, "converged": run.converged, "reason": run.reason,
                        "tau": dict(zip(dens.coordinate_names, run.tau.tolist())),
                        "tau_max": float(np.max(run.tau)), "seconds": run.seconds, "wall_s": wall,
                        "seconds_per_step": per_step,
                        "seconds_to_50_tau": run.seconds if run.converged else
                        50 * float(np.max(run.tau)) * per_step,
                        "min_ess_bulk": doc["min_ess_bulk"], "ess_per_second": doc["ess_per_second"],
                        "acceptance": doc["runs"][0]["acceptance"]}
            print(f"{key}: {out[key]}", flush=True)

        if not a.no_nuts:
            pc = PosteriorConfig(sampler="nuts", nuts=NutsConfig(chains=1, warmup=a.nuts_warmup,
                                                                 samples=a.nuts_samples))
            res = sample_posterior(density, problem, theta, cov, pc, path=tmp / "nuts.h5", progress=True)
            doc = analyse(res, density, free, theta, cov)["nuts"]
            out["nuts"] = {k: doc[k] for k in ("samples", "acceptance", "gradient_evaluations_per_transition",
                                               "divergent", "min_ess_bulk", "seconds", "compile_seconds",
                                               "ess_per_second")}
            print(f"nuts: {out['nuts']}", flush=True)
    if a.json:
        from clothjax import atomic  # the package is imported after JAX is set up
        atomic.write_json(a.json, out, indent=2)
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
