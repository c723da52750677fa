"""Benchmark: Newton-converged implicit steps (``SolverConfig(newton_iterations=, newton_tol=)``).

    python -m benchmarks.newton_orders [--parts orders,energy,cost] [--cpu-cores 1]
                                       [--cost-n 24] [--cost-steps 200] [--cost-dt 1e-3,5e-3]
                                       [--newton-iterations 30] [--json out.json]

Parts:
  orders — the measured order of each integrator, linearised and converged, with both
           Jacobians, on the undamped swing of ``tests/test_newton.py`` (3×3 cells, 16 vertices,
           pinned at a corner, k_stretch 2, k_shear 1, k_bend 1e-4, no damping or drag, from
           rest): the largest position error at T = 0.2 s after 16, 32, 64 and 128 steps against
           converged midpoint at 1,024 steps (MPCG to 1e-12, ``newton_tol`` 1e-10); the orders
           are log₂ of successive error ratios.
  energy — the same swing over 200 steps of 5 ms with midpoint: max |E(t) − E(0)| (J) of the
           total energy (elastic, kinetic, gravitational), linearised and converged.
  cost   — an n×n hanging cloth (:mod:`benchmarks.hanging66`'s scene at ``--cost-n``, Table 3.1
           constants; the default preconditioner, block Jacobi alone below 2,000 vertices) for
           ``--cost-steps`` steps from rest, projected Jacobian, default
           ``cg_tol`` and ``newton_tol``, each integrator linearised and with
           ``--newton-iterations``: median ms/step of 3 runs after the compiling one, CG
           iterations and Newton corrections per step, and the result code (with the failing
           step and its time where a step did not converge).

Prints one JSON object (also written to ``--json``).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

INTEGRATORS = ("backward_euler", "bdf2", "midpoint")


def _swing(cj):
    params = cj.ClothParams(k_stretch=2.0, k_shear=1.0, k_bend=1e-4, d_stretch=0.0, d_shear=0.0,
                            d_bend=0.0, k_drag=0.0)
    model = cj.make_model(cj.grid_mesh(3, 3, 0.3, 0.3), pins=[12])
    return model, params, cj.initial_state(model)


def _swing_solver(cj, integrator, jacobian, newton):
    return cj.SolverConfig(integrator=integrator, jacobian=jacobian, cg_tol=1e-12, cg_max_iter=300,
                           newton_iterations=30 if newton else 0, newton_tol=1e-10 if newton else None)


# Every swing rollout has this many frames, the active ones traced: one compilation per solver.
N_SWING = 1024


def _swing_run(cj, solver, dt, steps):
    model, params, s0 = _swing(cj)
    return cj.simulate(model, params, s0, dt=dt, n_frames=N_SWING, active_frames=steps, solver=solver, throw=False)


def orders(cj):
    T, steps, n_ref = 0.2, (16, 32, 64, 128), N_SWING
    ref = np.asarray(_swing_run(cj, _swing_solver(cj, "midpoint", "projected", True), T / n_ref, n_ref).final_state.x)
    rows = []
    for jacobian in ("projected", "exact"):
        for integrator in INTEGRATORS:
            for newton in (False, True):
                solver = _swing_solver(cj, integrator, jacobian, newton)
                errs, corrections, results = [], [], []
                for n in steps:
                    out = _swing_run(cj, solver, T / n, n)
                    errs.append(float(np.max(np.abs(np.asarray(out.final_state.x) - ref))))
                    corrections.append(float(np.mean(np.asarray(out.stats.newton_iterations)[:n])))
                    results.append(int(out.result))
                errs = np.array(errs)
                rows.append({"jacobian": jacobian, "integrator": integrator, "newton": newton,
                             "steps": list(steps), "results": results, "errors_m": errs.tolist(),
                             "orders": np.round(np.log2(errs[:-1] / errs[1:]), 2).tolist(),
                             "newton_corrections_per_step": np.round(corrections, 2).tolist()})
    return {"T_s": T, "reference_steps": n_ref, "rows": rows}


def energy(cj):
    steps, dt = 200, 5e-3
    rows = []
    for jacobian in ("projected", "exact"):
        for newton in (False, True):
            out = _swing_run(cj, _swing_solver(cj, "midpoint", jacobian, newton), dt, steps)
            e = np.asarray(out.stats.e_total)[:steps]
            rows.append({"jacobian": jacobian, "newton": newton, "result": int(out.result),
                         "max_energy_drift_J": float(np.max(np.abs(e - e[0]))),
                         "max_kinetic_J": float(np.max(np.asarray(out.stats.e_kinetic)[:steps])),
                         "newton_corrections_per_step":
                             float(np.mean(np.asarray(out.stats.newton_iterations)[:steps]))})
    return {"dt_s": dt, "steps": steps, "rows": rows}


def cost(cj, jax, *, n, steps, dts, newton_iterations):
    from .hanging66 import _scene

    _, _, model = _scene(n)
    params = cj.ClothParams()
    s0 = cj.initial_state(model)
    rows = []
    for dt in dts:
        for integrator in INTEGRATORS:
            for newton in (0, newton_iterations):
                solver = cj.SolverConfig(integrator=integrator, jacobian="projected", newton_iterations=newton)
                run = lambda: jax.block_until_ready(cj.simulate(model, params, s0, dt=dt, n_frames=steps,
                                                                solver=solver, throw=False))
                out = run()
                times = []
                for _ in range(3):
                    t = time.perf_counter()
                    run()
                    times.append(time.perf_counter() - t)
                done = int(out.failed_step) if int(out.failed_step) >= 0 else steps
                stats = out.stats
                rows.append({"dt_s": dt, "integrator": integrator, "newton_iterations": newton,
                             "result": int(out.result), "failed_step": int(out.failed_step),
                             "failed_t_s": done * dt if done < steps else None,
                             "ms_per_step": 1e3 * float(np.median(times)) / steps,
                             "cg_iterations_per_step": float(np.mean(np.asarray(stats.cg_iterations)[:done])),
                             "newton_corrections_per_step":
                                 float(np.mean(np.asarray(stats.newton_iterations)[:done])) if done else None})
    return {"n": n, "vertices": model.n_vertices, "steps": steps, "rows": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default="orders,energy,cost")
    ap.add_argument("--cpu-cores", type=int, default=1, help="cores for XLA (0: all)")
    ap.add_argument("--cost-n", type=int, default=24)
    ap.add_argument("--cost-steps", type=int, default=200)
    ap.add_argument("--cost-dt", default="1e-3,5e-3", help="comma-separated steps, s")
    ap.add_argument("--newton-iterations", type=int, default=30)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    parts = args.parts.split(",")
    unknown = set(parts) - {"orders", "energy", "cost"}
    if unknown:
        ap.error(f"--parts: unknown part(s) {sorted(unknown)}; expected orders, energy, cost")
    if args.newton_iterations < 1:
        ap.error(f"--newton-iterations must be at least 1, got {args.newton_iterations}")

    import jax

    from clothjax.cpu import use_cpu_cores

    cores = use_cpu_cores(args.cpu_cores or None)
    jax.config.update("jax_enable_x64", True)
    import clothjax as cj

    result = {"cpu_cores": len(cores)}
    if "orders" in parts:
        result["orders"] = orders(cj)
    if "energy" in parts:
        result["energy"] = energy(cj)
    if "cost" in parts:
        result["cost"] = cost(cj, jax, n=args.cost_n, steps=args.cost_steps,
                              dts=[float(s) for s in args.cost_dt.split(",")],
                              newton_iterations=args.newton_iterations)
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        from clothjax import atomic  # the package is imported after JAX is set up
        atomic.write_json(args.json, result)


if __name__ == "__main__":
    main()
