"""Benchmark: the reference scene ``hanging66`` (issue 2) and gradient/vmap costs.

    python -m benchmarks.hanging66 [--repeats 3] [--steps 200] [--jacobian exact|projected]
                                   [--parts forward,grad,jacfwd,vmap] [--json out.json]
                                   [--cpu-cores 1] [--derivative-cg-tol 1e-6] [--checkpoint-every 2]
                                   [--preconditioner two_level|block_jacobi] [--coarse-aggregates 81]
                                   [--derivative-warm-start 1|0] [--derivative-precision mixed|double]
                                   [--checkpoint-solutions 1|0]

Scene: 1 m × 1 m cloth, 66×66 patches (4,489 vertices, 8,712 triangles), flat in
z = 0 with (u,v) = (x,y), pinned at (0,1,0) and (1,1,0); gravity (0,0,−9.81);
Table 3.1 parameters with density 0.1 kg/m²; backward Euler, h = 5 ms, MPCG
tolerance 1e-2 (max 1,500); 200 steps from rest; float64 on the CPU. ``--jacobian``
picks the implicit system's Jacobian (``SolverConfig.jacobian``; default exact).
``--cpu-cores`` is how many cores XLA may use (:func:`clothjax.cpu.use_cpu_cores`; default 1,
which is faster than 2 on the 2-vCPU development machine; ``0`` keeps them all).
``--derivative-cg-tol`` is ``SolverConfig.derivative_cg_tol`` for the grad and jacfwd parts
(default: the SolverConfig default), and ``--checkpoint-every`` the loss rollout's
``checkpoint_every`` in frames of 10 steps (default 2; ``0``: each step rematerialised, no chunks);
``--checkpoint-solutions 0`` keeps only the chunks' states, not each step's Δv (``simulate``'s
``checkpoint_solutions``; default 1).
``--preconditioner`` is ``SolverConfig.preconditioner`` and ``--coarse-aggregates`` the model's
``coarse_aggregates`` (:mod:`clothjax.coarse`), for every part (defaults: the library's; the
vmap part's 16² cloth then gets no coarse space, hanging66 81). ``--derivative-warm-start 0``
starts every derivative solve from 0 (``SolverConfig.derivative_warm_start``; default 1), and
``--derivative-precision double`` runs their CG in float64 rather than float32 inside float64
refinement (``SolverConfig.derivative_precision``; default: the SolverConfig default, mixed).

Each part runs in a fresh subprocess so its compile time and peak memory (max RSS)
are its own. Parts:
  forward  — first-call (compile + run) time, median ms/step, CG iterations/step
  grad     — reverse-mode gradient of a 100-step rollout loss w.r.t. all parameters
  jacfwd   — forward-mode Jacobian of the same loss w.r.t. all parameters
  vmap     — 32 vmapped 16×16 rollouts against a Python loop over them
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np


def _scene(n=66, coarse_aggregates=None):
    import clothjax as cj

    mesh = cj.grid_mesh(n, n, 1.0, 1.0)
    model = cj.make_model(mesh, pins=[n * (n + 1), (n + 1) * (n + 1) - 1],
                          coarse_aggregates=coarse_aggregates)
    return cj, mesh, model


def _n_aggregates(model):
    """The coarse space's aggregate count (0: block Jacobi only)."""
    return model.coarse.n_agg if model.coarse is not None else 0


def _timed(f, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        import jax

        jax.block_until_ready(out)
        times.append(time.perf_counter() - t)
    return out, times


def part_forward(steps, repeats, solver, coarse_aggregates):
    import jax

    cj, mesh, model = _scene(coarse_aggregates=coarse_aggregates)
    params, s0 = cj.ClothParams(), cj.initial_state(model)
    cfg = cj.SolverConfig(**solver)
    run = lambda: cj.simulate(model, params, s0, dt=5e-3, n_frames=steps, substeps=1, solver=cfg)
    t = time.perf_counter()
    out = run()
    jax.block_until_ready(out.x)
    first = time.perf_counter() - t
    out, times = _timed(run, repeats)
    it = np.asarray(out.stats.cg_iterations)
    return {"first_call_s": first, "run_s": times, "ms_per_step_median": 1e3 * float(np.median(times)) / steps,
            "cg_iterations_per_step_mean": float(it.mean()), "cg_iterations_per_step_max": int(it.max()),
            "all_converged": bool(np.all(np.asarray(out.stats.cg_converged))),
            "stable": bool(int(out.result) == 0), "steps": steps,
            "coarse_aggregates": _n_aggregates(model)}


def _loss_fn(cj, model, steps, solver, checkpoint_every, checkpoint_solutions=True):
    import jax.numpy as jnp

    s0 = cj.initial_state(model)
    cfg = cj.SolverConfig(**solver)

    def loss(params):
        out = cj.simulate(model, params, s0, dt=5e-3, n_frames=steps // 10, substeps=10,
                          checkpoint_every=checkpoint_every or None,
                          checkpoint_solutions=checkpoint_solutions, solver=cfg)
        return jnp.mean(out.x[:, :, 2] ** 2)

    return loss


def part_grad(steps, repeats, mode, solver, coarse_aggregates, checkpoint_every, checkpoint_solutions):
    import jax

    from clothjax.params import PARAM_FIELDS

    cj, mesh, model = _scene(coarse_aggregates=coarse_aggregates)
    loss = _loss_fn(cj, model, steps, solver, checkpoint_every, checkpoint_solutions)
    params = cj.ClothParams()
    fwd = jax.jit(loss)
    der = jax.jit(jax.grad(loss) if mode == "grad" else jax.jacfwd(loss))
    fwd(params).block_until_ready()
    jax.block_until_ready(der(params))
    # Forward and derivative runs alternate, so that both see the same (shared, noisy) machine
    # load; the ratio is the median of the per-pair ratios.
    tf, tg = [], []
    for _ in range(repeats):
        tf += _timed(lambda: fwd(params), 1)[1]
        g, t = _timed(lambda: der(params), 1)
        tg += t
    gradient = {k: float(getattr(g, k)) for k in PARAM_FIELDS}
    return {"forward_s": tf, f"{mode}_s": tg, "forward_s_median": float(np.median(tf)),
            f"{mode}_s_median": float(np.median(tg)),
            "ratio": float(np.median(np.asarray(tg) / np.asarray(tf))),
            "all_finite": bool(np.all(np.isfinite(list(gradient.values())))), "steps": steps,
            "derivative_cg_tol": solver["derivative_cg_tol"], "checkpoint_every": checkpoint_every,
            "checkpoint_solutions": checkpoint_solutions,
            "derivative_warm_start": solver["derivative_warm_start"],
            "derivative_precision": solver["derivative_precision"],
            "coarse_aggregates": _n_aggregates(model),
            "gradient": gradient}


def part_vmap(repeats, solver, coarse_aggregates, batch=32, n=16, steps=100):
    import jax
    import jax.numpy as jnp

    cj, mesh, model = _scene(n, coarse_aggregates)
    s0 = cj.initial_state(model)
    ks = jnp.linspace(50.0, 200.0, batch)
    cfg = cj.SolverConfig(**solver)
    run = lambda k: cj.simulate(model, cj.ClothParams().replace(k_stretch=k), s0, dt=5e-3,
                                n_frames=steps // 10, substeps=10, throw=False, solver=cfg).x[-1]
    batched = jax.jit(jax.vmap(run))
    single = jax.jit(run)
    jax.block_until_ready(batched(ks))
    jax.block_until_ready(single(ks[0]))
    _, tb = _timed(lambda: batched(ks), repeats)
    _, tl = _timed(lambda: [single(k) for k in ks], repeats)
    return {"vmap_s_median": float(np.median(tb)), "loop_s_median": float(np.median(tl)),
            "speedup": float(np.median(tl) / np.median(tb)), "batch": batch, "mesh": f"{n}x{n}",
            "steps": steps, "coarse_aggregates": _n_aggregates(model)}


def _run_part(name, args):
    cmd = [sys.executable, "-m", "benchmarks.hanging66", "--part", name, "--repeats", str(args.repeats),
           "--steps", str(args.steps), "--grad-steps", str(args.grad_steps), "--jacobian", args.jacobian,
           "--cpu-cores", str(args.cpu_cores), "--derivative-cg-tol", str(args.derivative_cg_tol),
           "--checkpoint-every", str(args.checkpoint_every), "--preconditioner", args.preconditioner,
           "--checkpoint-solutions", str(args.checkpoint_solutions),
           "--derivative-warm-start", str(args.derivative_warm_start),
           "--derivative-precision", args.derivative_precision,
           *([] if args.coarse_aggregates is None else ["--coarse-aggregates", str(args.coarse_aggregates)])]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"benchmark part {name} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=["forward", "grad", "jacfwd", "vmap"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--grad-steps", type=int, default=100)
    ap.add_argument("--parts", default="forward,grad,jacfwd,vmap")
    ap.add_argument("--json", default=None)
    ap.add_argument("--jacobian", choices=["exact", "projected"], default="exact")
    ap.add_argument("--cpu-cores", type=int, default=1)
    ap.add_argument("--derivative-cg-tol", type=float, default=None)
    ap.add_argument("--checkpoint-every", type=int, default=2)
    ap.add_argument("--preconditioner", choices=["two_level", "block_jacobi"], default=None)
    ap.add_argument("--coarse-aggregates", type=int, default=None)
    ap.add_argument("--derivative-warm-start", type=int, choices=[0, 1], default=1)
    ap.add_argument("--checkpoint-solutions", type=int, choices=[0, 1], default=1)
    ap.add_argument("--derivative-precision", choices=["mixed", "double"], default=None)
    args = ap.parse_args(argv)
    from clothjax.step import SolverConfig

    if args.derivative_cg_tol is None:
        args.derivative_cg_tol = SolverConfig().derivative_cg_tol
    if args.preconditioner is None:
        args.preconditioner = SolverConfig().preconditioner
    if args.derivative_precision is None:
        args.derivative_precision = SolverConfig().derivative_precision
    if args.coarse_aggregates is not None and args.coarse_aggregates < 0:
        ap.error(f"--coarse-aggregates must be >= 0, got {args.coarse_aggregates}")
    if args.checkpoint_every < 0:
        ap.error(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    if args.part:
        import jax

        from clothjax.cpu import use_cpu_cores

        cores = use_cpu_cores(args.cpu_cores or None)
        jax.config.update("jax_enable_x64", True)
        solver = {"jacobian": args.jacobian, "preconditioner": args.preconditioner,
                  "derivative_cg_tol": args.derivative_cg_tol,
                  "derivative_warm_start": bool(args.derivative_warm_start),
                  "derivative_precision": args.derivative_precision}
        if args.part == "forward":
            out = part_forward(args.steps, args.repeats, solver, args.coarse_aggregates)
        elif args.part == "vmap":
            out = part_vmap(args.repeats, solver, args.coarse_aggregates)
        else:
            out = part_grad(args.grad_steps, args.repeats, args.part, solver, args.coarse_aggregates,
                            args.checkpoint_every, bool(args.checkpoint_solutions))
        out["jacobian"] = args.jacobian
        out["preconditioner"] = args.preconditioner
        out["cpu_cores"] = len(cores)
        out["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        print(json.dumps(out))
        return
    results = {}
    for name in args.parts.split(","):
        print(f"[hanging66] running {name} ...", flush=True)
        results[name] = _run_part(name, args)
        print(json.dumps(results[name], indent=2), flush=True)
    if args.json:
        from clothjax import atomic  # the package is imported after JAX is set up
        atomic.write_json(args.json, results, indent=2)


if __name__ == "__main__":
    main()
