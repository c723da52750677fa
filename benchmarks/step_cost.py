"""Benchmark: what one hanging66 step costs inside and outside its CG loop.

    python -m benchmarks.step_cost [--cpu-cores 1] [--calls 30] [--jacobian projected]
                                   [--preconditioner two_level] [--cap 20]

Runs hanging66 (see :mod:`benchmarks.hanging66`) for 100 steps, then times the jitted step
alone at that state with MPCG capped at 1 and ``--cap`` iterations and uncapped, ``--calls``
times each. The slope between the capped runs is the cost of one CG iteration; the
1-iteration run is (nearly) everything outside the loop. Prints the median and minimum per
cap, then the per-iteration and outside-loop estimates from the minima.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cpu-cores", type=int, default=1, help="cores for XLA (0: all)")
    ap.add_argument("--calls", type=int, default=30)
    ap.add_argument("--jacobian", choices=["exact", "projected"], default="projected")
    ap.add_argument("--preconditioner", choices=["two_level", "block_jacobi"], default="two_level")
    ap.add_argument("--cap", type=int, default=20, help="the second iteration cap (below the uncapped count)")
    args = ap.parse_args(argv)
    if args.cap < 2:
        ap.error(f"--cap must be at least 2, got {args.cap}")
    if args.calls < 2:
        ap.error(f"--calls must be at least 2, got {args.calls}")

    import jax

    from clothjax.cpu import use_cpu_cores

    cores = use_cpu_cores(args.cpu_cores or None)
    jax.config.update("jax_enable_x64", True)
    from clothjax.model import no_control
    from clothjax.step import step

    from .hanging66 import _scene

    cj, _, model = _scene()
    params = cj.ClothParams()
    state = cj.simulate(model, params, cj.initial_state(model), dt=5e-3, n_frames=100,
                        solver=cj.SolverConfig(jacobian=args.jacobian,
                                               preconditioner=args.preconditioner)).final_state
    rows = {}
    for cap in (1, args.cap, 1500):
        cfg = cj.SolverConfig(jacobian=args.jacobian, cg_max_iter=cap, preconditioner=args.preconditioner)
        f = jax.jit(lambda s, cfg=cfg: step(model, params, s, no_control(), 5e-3, cfg))
        _, stats = jax.block_until_ready(f(state))
        times = []
        for _ in range(args.calls):
            t = time.perf_counter()
            jax.block_until_ready(f(state))
            times.append(time.perf_counter() - t)
        rows[cap] = {"cg_iterations": int(stats.cg_iterations), "median_ms": 1e3 * float(np.median(times)),
                     "min_ms": 1e3 * float(np.min(times))}
    per_it = ((rows[args.cap]["min_ms"] - rows[1]["min_ms"])
              / max(rows[args.cap]["cg_iterations"] - rows[1]["cg_iterations"], 1))
    print(json.dumps({"cpu_cores": len(cores), "jacobian": args.jacobian,
                      "preconditioner": args.preconditioner, "by_cap": rows,
                      "ms_per_cg_iteration": per_it, "ms_outside_cg": rows[1]["min_ms"] - per_it}))


if __name__ == "__main__":
    main()
