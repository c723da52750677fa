"""Benchmark: what limits the demo's fit, the timestep or the capture's initial state.

    python -m benchmarks.fit_limits [--data results/demo/data] [--json out.json]
                                    [--settings backward_euler_2.5ms,...] [--strain-weight 100]

On the demo's synthetic capture (``examples/swing``: Table 3.1's constants simulated at
1.25 ms, 13 frames rendered for two cameras and captured by ``capture.run``; made by
``python -m fitting.demo`` or here when ``--data`` lacks it), with ``examples/swing/fabric.yaml``:

1. the placed initial state against the truth's (the flat cloth of ``truth.yaml``'s
   placement), RMS and largest distance and the RMS edge strain, for the thin plate alone
   (``initial_state.strain_weight`` 0) at ``initial_state.smoothing`` from 0.01 to 1000, and
   at smoothing 1 with ``strain_weight`` from 1 to 1e4;
2. fits (every constant 3× off) with backward Euler at 5 and 2.5 ms and the implicit
   midpoint rule at 5 ms (``--settings``: a subset), each from the thin plate's placed initial
   state, from the strain-aware one (``--strain-weight``, default the configuration's) and
   from the truth's: the recovered constants' errors, and the loss at the truth's constants
   against the loss at the fitted ones (truth worse than fit: the model at this dt cannot
   reproduce the motion with the true constants).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "swing"
SETTINGS = {"backward_euler_5ms": {}, "backward_euler_2.5ms": {"dt": 0.0025},
            "midpoint_5ms": {"integrator": "midpoint"}}


def _truth_x0(uv, truth_yaml):
    p = truth_yaml.placement
    return (np.asarray(p.origin)[None] + uv[:, :1] * np.asarray(p.u_axis)[None]
            + uv[:, 1:2] * np.asarray(p.v_axis)[None])


def _edge_strain(mesh, x, x_ref):
    f = np.asarray(mesh.faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    length = lambda y: np.linalg.norm(y[e[:, 0]] - y[e[:, 1]], axis=1)
    return float(np.sqrt(np.mean((length(x) / length(x_ref) - 1) ** 2)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.fit_limits", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="results/demo/data", help="the demo's synthetic capture folder")
    ap.add_argument("--json", default="results/bench/fit_limits.json")
    ap.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated, of " + ", ".join(SETTINGS))
    ap.add_argument("--strain-weight", type=float, default=None,
                    help="the strain-aware start's initial_state.strain_weight (default: the configuration's)")
    a = ap.parse_args(argv)
    settings = a.settings.split(",")
    if unknown := sorted(set(settings) - set(SETTINGS)):
        ap.error(f"--settings: unknown {unknown}; expected some of {list(SETTINGS)}")

    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import clothjax as cj
    from capture.run import main as capture_main
    from fitting.config import load_config
    from fitting.optimise import best_run, run_fit
    from fitting.model.problem import build_problem
    from fitting.pipeline import prepare
    from fitting.synthetic.truth import load_truth, write_synthetic

    data = Path(a.data)
    truth_cfg = load_truth(EXAMPLE / "truth.yaml")
    if not (data / "truth.json").is_file():
        write_synthetic(truth_cfg, data)
    if not (data / "capture_out" / "capture.npz").is_file():
        capture_main([str(data), "--no-diagnostics"])
    truth = json.loads((data / "truth.json").read_text())["constants"]
    base = load_config(EXAMPLE / "fabric.yaml")
    base = base.model_copy(update={"capture": base.capture.model_copy(update={"path": (data / "capture_out").resolve()}),
                                   "simulation": base.simulation.model_copy(update={"dt": 0.005})})
    strain = base.initial_state.strain_weight if a.strain_weight is None else a.strain_weight
    at = lambda cfg, **kw: cfg.model_copy(update={"initial_state": cfg.initial_state.model_copy(update=kw)})
    out = {"data": str(data), "strain_weight": strain, "placement": [], "fits": {}}
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)

    for s, w in [(s, 0.0) for s in (0.01, 0.1, 1.0, 10.0, 100.0, 1000.0)] + [(1.0, w) for w in (1.0, 10.0, 100.0, 1e3, 1e4)]:
        t = time.time()
        _, scene, *_ = prepare(at(base, smoothing=s, strain_weight=w))
        xt = _truth_x0(np.asarray(scene.mesh.uv), truth_cfg)
        d = np.linalg.norm(scene.x0 - xt, axis=1) * 1e3
        row = {"smoothing": s, "strain_weight": w, "x0_rms_mm": float(np.sqrt(np.mean(d ** 2))),
               "x0_max_mm": float(d.max()), "edge_strain_rms": _edge_strain(scene.mesh, scene.x0, xt),
               "prepare_seconds": time.time() - t}
        out["placement"].append(row)
        print(row, flush=True)

    for label in settings:
        cfg = base.model_copy(update={"simulation": base.simulation.model_copy(update=SETTINGS[label])})
        _, scene, free, problem, windows = prepare(at(cfg, strain_weight=0.0))
        xt = _truth_x0(np.asarray(scene.mesh.uv), truth_cfg)
        true_start = dataclasses.replace(scene, x0=xt, state0=cj.initial_state(
            scene.model, x=jnp.asarray(xt), v=jnp.zeros_like(jnp.asarray(xt)), t=scene.t0))
        strain_start = prepare(at(cfg, strain_weight=strain))[1]
        theta_truth = jnp.asarray(free.to_theta(np.array([truth[n] for n in free.names])))
        for start, sc in (("placed", scene), ("placed_strain", strain_start), ("truth_x0", true_start)):
            prob = problem if start == "placed" else build_problem(cfg, sc, free, seed=cfg.fit.optimiser.seed)
            t = time.time()
            best = best_run(run_fit(prob, free, cfg.fit.optimiser, windows, progress=False))
            loss = jax.jit(lambda th: 0.5 * jnp.sum(prob.residuals(th, jnp.asarray(windows[-1])) ** 2))
            vals = free.values(np.asarray(best.final.theta))
            row = {"seconds": time.time() - t, "converged": bool(best.final.converged), "reason": best.final.reason,
                   "errors": {n: float(v / truth[n] - 1) for n, v in zip(free.names, vals)},
                   "loss_at_truth": float(loss(theta_truth)), "loss_at_fit": float(loss(jnp.asarray(best.final.theta)))}
            out["fits"][f"{label}/{start}"] = row
            print(label, start, json.dumps(row), flush=True)
            from clothjax import atomic  # the package is imported after JAX is set up
            atomic.write_json(a.json, out)
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
