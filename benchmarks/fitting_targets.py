"""The fitter's targets (fitting issue, targets 1–6), each a part of this benchmark.

``python -m benchmarks.fitting_targets --parts 1,2,3,4,5,6 [--out results/bench/fitting]``

1. noise-free features from a rollout with the fit's own dt and integrator, every constant
   started 3× off: each of the seven within 1 %;
2. σ = 1 mm features, 20 seeds: RMS over seeds of (error / reported SE) per constant, target
   0.8–1.25;
3. the whole pipeline (rendered capture → ``capture.run`` → fit on features + dense map) with the truth at a 4×
   finer dt: stiffness within 5 %, k_bend within 20 %, damping with intervals;
4. (u,v) (features + dense) against geometry-only on the same capture: SE and error;
5. transfer: constants fitted on the corner lift predict the swing, against Table 3.1's;
6. speed: 7-constant LM, 20 frames, 24×24 patches, ≤ 5 min; s/iteration and the
   Jacobian's cost in rollouts;
7. part 3's capture fitted with the implicit midpoint rule instead of backward Euler.

Each part prints its table and writes ``<out>/target<k>.json``. The fabric is not Table 3.1
(:data:`FABRIC`), so Table 3.1 is a fair "default" to compare with in part 5. Truth data are
generated once under ``<out>/data`` and reused.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

SEVEN = ("k_stretch", "k_shear", "k_bend", "d_stretch", "d_shear", "d_bend", "k_drag")
FABRIC = dict(k_stretch=250.0, k_shear=25.0, k_bend=4e-5, d_stretch=10.0, d_shear=1.0, d_bend=4e-6, k_drag=0.2)
"""The measured fabric of these benchmarks (stiffer than Table 3.1, less damped)."""
TABLE_3_1 = dict(k_stretch=100.0, k_shear=10.0, k_bend=1e-5, d_stretch=20.0, d_shear=2.0, d_bend=2e-6, k_drag=0.1)
SIZE = (0.63, 0.67)


def _scene(kind: str) -> dict:
    """``scene`` and ``placement`` of the swing (released from 60°) or the corner lift."""
    pins = [{"name": "top-left", "uv": [0.0, 0.0], "fixed": True},
            {"name": "top-right", "uv": [SIZE[0], 0.0], "fixed": True}]
    if kind == "swing":
        return {"scene": {"gravity": [0, 9.81, 0], "handles": pins},
                "placement": {"origin": [-0.315, -0.29, 1.35], "u_axis": [1, 0, 0], "v_axis": [0, 0.5, 0.8660254]}}
    string = {"name": "string", "uv": [0.0, SIZE[1]],
              "trajectory": [[0.0, 0, 0, 0], [0.2, 0.03, -0.06, -0.03], [1.0, 0.22, -0.32, -0.15],
                             [2.0, 0.22, -0.32, -0.15]]}
    return {"scene": {"gravity": [0, 9.81, 0], "handles": pins + [string]},
            "placement": {"origin": [-0.315, -0.335, 1.5], "u_axis": [1, 0, 0], "v_axis": [0, 1, 0]},
            "settle": 0.5}


def truth_config(kind, *, patches, frames, fps, dt, constants=FABRIC, noise_mm=0.0, per_frame=400, seed=0,
                 render=None):
    from fitting.synthetic.truth import TruthConfig

    d = {"name": f"{kind}", "cloth": {"size": list(SIZE), "patches": list(patches)}, **_scene(kind),
         "constants": dict(constants), "simulation": {"dt": dt, "cg_tol": 1e-9},
         "frames": {"count": frames, "fps": fps},
         "features": {"per_frame": per_frame, "noise_mm": noise_mm, "seed": seed}, "render": render}
    return TruthConfig.model_validate(d)


def synth(folder: Path, truth) -> Path:
    from fitting.synthetic.truth import write_synthetic

    if not (folder / "truth.json").is_file():
        write_synthetic(truth, folder, progress=False)
    return folder


def fabric_config(kind, capture: Path, out: Path, *, patches, dt, init=None, loss=None, optimiser=None,
                  cg_tol=1e-7, integrator="backward_euler", jacobian="projected"):
    from fitting.config import FitConfig

    handles = _scene(kind)["scene"]["handles"]
    handles = [{k: v for k, v in h.items() if k != "trajectory"} | ({"follow": "capture"} if "trajectory" in h else {})
               for h in handles]
    init = init or {k: v * (3.0 if i % 2 == 0 else 1 / 3) for i, (k, v) in enumerate(FABRIC.items())}
    d = {"name": f"{kind}-fit", "output": str(out), "capture": {"path": str(capture / "capture_out")},
         "cloth": {"size": list(SIZE), "patches": list(patches)},
         "scene": {"gravity": [0, 9.81, 0], "handles": handles},
         "initial_state": {"velocity": "finite_difference" if kind == "corner" else "zero"},
         "simulation": {"dt": dt, "cg_tol": cg_tol, "derivative_cg_tol": min(cg_tol, 1e-7), "integrator": integrator,
                        "jacobian": jacobian},
         "fit": {"parameters": {k: {"init": float(v), "bounds": [float(v) * 1e-3, float(v) * 1e3]}
                                for k, v in init.items()},
                 "loss": loss or {"features": {"noise_mm": 1.0}}, "optimiser": optimiser or {}}}
    return FitConfig.model_validate(d)


def fit(cfg, truth=FABRIC) -> dict:
    from fitting.pipeline import fit as run_fit

    t = time.time()
    doc = run_fit(cfg, progress=False, write=False).doc
    row = {"seconds": time.time() - t, "converged": doc["converged"], "reason": doc["stop_reason"],
           "steps": sum(s["steps"] for s in doc["optimiser"]["starts"][0]["stages"]),
           "residual_mm": {k: v["rms_mm"] for k, v in doc["residuals"].items()}, "constants": {}}
    for k, c in doc["constants"].items():
        row["constants"][k] = {"value": c["value"], "se_log": c["se_log"], "relative_se": c["relative_se"],
                               "interval_95": c["interval_95"], "error": c["value"] / truth[k] - 1}
    return row


def _table(rows: dict[str, dict], keys=SEVEN) -> str:
    head = "| constant | " + " | ".join(rows) + " |\n|---|" + "---|" * len(rows)
    lines = [head]
    for k in keys:
        cells = []
        for r in rows.values():
            c = r["constants"].get(k)
            cells.append("—" if c is None else f"{c['value']:.4g} ({c['error']:+.1%}, SE {c['relative_se']:.1%})")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def target1(out: Path) -> dict:
    truth = truth_config("swing", patches=(8, 8), frames=41, fps=20, dt=0.005)
    cap = synth(out / "data" / "t1_swing", truth)
    row = fit(fabric_config("swing", cap, out / "t1", patches=(8, 8), dt=0.005, cg_tol=1e-9))
    worst = max(abs(c["error"]) for c in row["constants"].values())
    print(_table({"3x off, noise-free": row}))
    print(f"worst relative error {worst:.2e} (target 1e-2); {row['steps']} steps, {row['seconds']:.0f} s")
    return {"row": row, "worst_relative_error": worst, "met": worst < 0.01}


def target2(out: Path, seeds: int = 20) -> dict:
    z, rows = [], []
    for s in range(seeds):
        truth = truth_config("swing", patches=(8, 8), frames=41, fps=20, dt=0.005, noise_mm=1.0, seed=s)
        cap = synth(out / "data" / f"t2_swing_{s}", truth)
        row = fit(fabric_config("swing", cap, out / "t2", patches=(8, 8), dt=0.005, init=FABRIC,
                                optimiser={"windows": "all"}))
        rows.append(row)
        z.append([math.log1p(row["constants"][k]["error"]) / row["constants"][k]["se_log"] for k in SEVEN])
        print(f"seed {s}: {row['steps']} steps, {row['seconds']:.0f} s, z = {np.round(z[-1], 2).tolist()}")
    z = np.asarray(z)
    rms = np.sqrt(np.mean(z ** 2, axis=0))
    cover = np.mean(np.abs(z) < 1.96, axis=0)
    for k, r, c in zip(SEVEN, rms, cover):
        print(f"  {k:10s} RMS(error/SE) {r:.2f}   95 % coverage {c:.0%}")
    print(f"all: RMS {np.sqrt(np.mean(z ** 2)):.2f} (target 0.8–1.25)")
    return {"z": z.tolist(), "rms_per_constant": dict(zip(SEVEN, rms.tolist())),
            "coverage95": dict(zip(SEVEN, cover.tolist())), "rms_all": float(np.sqrt(np.mean(z ** 2))),
            "rows": rows, "met": bool(np.all((rms > 0.8) & (rms < 1.25)))}


def _pipeline_capture(out: Path, size=(1024, 768)) -> Path:
    from capture.run import main as capture_main

    truth = truth_config("swing", patches=(8, 8), frames=41, fps=20, dt=0.00125,
                         render={"size": list(size), "cameras": 2, "noise": 2.0, "seed": 0})
    cap = synth(out / "data" / "t3_swing_rendered", truth)
    if not (cap / "capture_out" / "capture.npz").is_file():
        t = time.time()
        capture_main([str(cap), "--no-diagnostics"])
        print(f"capture.run: {time.time() - t:.0f} s")
    return cap


UV_LOSS = {"features": {"noise_mm": 2.0}, "dense": {"weight": 1.0, "noise_mm": 3.0, "spacing_mm": 20},
           "robust": {"kind": "huber", "scale_mm": 6.0}}
"""Target 3's loss and target 4's (u,v) one: verified features and the dense map."""
GEOMETRY_LOSS = {"features": {"weight": 0.0}, "geometry": {"weight": 1.0, "noise_mm": 3.0, "spacing_mm": 20},
                 "robust": {"kind": "huber", "scale_mm": 9.0}}


def target3(out: Path) -> dict:
    cap = _pipeline_capture(out)
    row = fit(fabric_config("swing", cap, out / "t3", patches=(8, 8), dt=0.005, loss=UV_LOSS))
    print(_table({"pipeline, truth dt/4": row}))
    stiff = max(abs(row["constants"][k]["error"]) for k in ("k_stretch", "k_shear"))
    bend = abs(row["constants"]["k_bend"]["error"])
    print(f"stiffness worst {stiff:.1%} (target 5 %), k_bend {bend:.1%} (target 20 %)")
    return {"row": row, "stiffness_worst": stiff, "k_bend_error": bend, "met": stiff < 0.05 and bend < 0.2}


def target4(out: Path) -> dict:
    """Geometry-only against target 3's (u,v) fit of the same capture (run first if absent)."""
    t3 = out / "target3.json"
    uv = json.loads(t3.read_text())["row"] if t3.is_file() else target3(out)["row"]
    cap = _pipeline_capture(out)
    rows = {"features + dense (u,v)": uv,
            "geometry only": fit(fabric_config("swing", cap, out / "t4geo", patches=(8, 8), dt=0.005,
                                               loss=GEOMETRY_LOSS))}
    print(_table(rows))
    return {"rows": rows}


def target7(out: Path) -> dict:
    """Part 3's capture fitted with the implicit midpoint rule (exact Jacobian: second order,
    little numerical damping) instead of backward Euler, at the same 5 ms: how much of part 3's error is the
    integrator's damping."""
    cap = _pipeline_capture(out)
    row = fit(fabric_config("swing", cap, out / "t7", patches=(8, 8), dt=0.005, loss=UV_LOSS,
                         integrator="midpoint", jacobian="exact"))
    print(_table({"pipeline, midpoint at 5 ms": row}))
    stiff = max(abs(row["constants"][k]["error"]) for k in ("k_stretch", "k_shear"))
    return {"row": row, "stiffness_worst": stiff, "k_bend_error": abs(row["constants"]["k_bend"]["error"])}


def _trajectory_rms(truth_cfg, constants: dict, dt: float) -> float:
    """RMS (mm) over frames and vertices of the swing simulated with ``constants`` at ``dt``
    against the truth."""
    from fitting.synthetic.truth import simulate_truth

    ref = simulate_truth(truth_cfg)
    sim_cfg = truth_cfg.model_copy(update={"constants": dict(constants),
                                           "simulation": truth_cfg.simulation.model_copy(update={"dt": dt})})
    sim = simulate_truth(sim_cfg)
    return float(np.sqrt(np.mean(np.sum((sim["x"] - ref["x"]) ** 2, axis=-1))) * 1e3)


def target5(out: Path) -> dict:
    corner = truth_config("corner", patches=(8, 8), frames=41, fps=20, dt=0.00125, noise_mm=1.0)
    cap = synth(out / "data" / "t5_corner", corner)
    row = fit(fabric_config("corner", cap, out / "t5", patches=(8, 8), dt=0.005))
    fitted = {k: c["value"] for k, c in row["constants"].items()}
    swing = truth_config("swing", patches=(8, 8), frames=41, fps=20, dt=0.00125)
    res = {"fitted on the corner lift": _trajectory_rms(swing, fitted, 0.005),
           "Table 3.1": _trajectory_rms(swing, TABLE_3_1, 0.005),
           "the truth itself at the fit's dt": _trajectory_rms(swing, FABRIC, 0.005)}
    print(_table({"corner-lift fit": row}))
    for k, v in res.items():
        print(f"swing trajectory RMS against the truth, {k}: {v:.2f} mm")
    return {"row": row, "swing_rms_mm": res}


def target6(out: Path) -> dict:
    import jax
    import jax.numpy as jnp

    from fitting.optimise import residuals_and_jacobian, rollout_at
    from fitting.pipeline import prepare

    truth = truth_config("swing", patches=(24, 24), frames=21, fps=40, dt=0.005, noise_mm=0.5, per_frame=1500)
    cap = synth(out / "data" / "t6_swing24", truth)
    cfg = fabric_config("swing", cap, out / "t6", patches=(24, 24), dt=0.005, cg_tol=1e-6)
    row = fit(cfg)
    _, scene, free, problem, windows = prepare(cfg)
    th = jnp.asarray(free.theta0())
    w = jnp.asarray(windows[-1])
    jax.block_until_ready(rollout_at(problem, th, w).x)
    jax.block_until_ready(residuals_and_jacobian(problem, th, w))
    tr, tj = [], []
    for _ in range(3):
        t = time.time()
        jax.block_until_ready(rollout_at(problem, th, w).x)
        tr.append(time.time() - t)
        t = time.time()
        jax.block_until_ready(residuals_and_jacobian(problem, th, w))
        tj.append(time.time() - t)
    ratio = float(np.median(tj) / np.median(tr))
    print(_table({"24x24, 20 frames": row}))
    print(f"total {row['seconds']:.0f} s for {row['steps']} steps (target 300 s); full-window rollout "
          f"{np.median(tr):.2f} s, Jacobian {np.median(tj):.2f} s = {ratio:.1f} rollouts")
    return {"row": row, "rollout_s": float(np.median(tr)), "jacobian_s": float(np.median(tj)),
            "jacobian_over_rollout": ratio, "met": row["seconds"] <= 300}


PARTS = {1: target1, 2: target2, 3: target3, 4: target4, 5: target5, 6: target6, 7: target7}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", default="1,2,3,4,5,6")
    ap.add_argument("--out", default="results/bench/fitting")
    a = ap.parse_args(argv)
    from clothjax.runtime import setup_jax

    setup_jax()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for p in [int(x) for x in a.parts.split(",")]:
        print(f"=== target {p} ===", flush=True)
        t = time.time()
        res = PARTS[p](out)
        res["wall_seconds"] = time.time() - t
        from clothjax import atomic  # the package is imported after JAX is set up
        atomic.write_json(out / f"target{p}.json", res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
