# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Fitting a fabric's constants, step by step
#
# What `python -m fitting.run fabric.yaml` does, one piece at a time, on a synthetic capture
# whose constants we know: a cloth held at its two top corners, released from 60° and
# swinging (`examples/swing/`).
#
# 1. simulate the truth and capture it (`fitting.synthetic`, `capture.run`);
# 2. read `fabric.yaml` and build the scene: mesh, initial state, handles, frame grid;
# 3. the observation model and the residuals at the starting guess;
# 4. fit over growing time windows with Levenberg–Marquardt;
# 5. standard errors, the weakest-determined combination, and the truth.
#
# Set `WALKTHROUGH_QUICK=1` for a tiny version (features sampled straight from the rollout,
# no images), which is what CI runs.

# %%
import json
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fitting.config import load_config  # noqa: E402
from fitting.optimise import best_run, residuals_and_jacobian, run_fit  # noqa: E402
from fitting.pipeline import prepare  # noqa: E402
from fitting.synthetic.truth import load_truth, write_synthetic  # noqa: E402
from fitting.optimise import gauss_newton  # noqa: E402

QUICK = os.environ.get("WALKTHROUGH_QUICK", "") not in ("", "0")
HERE = Path("examples/swing") if Path("examples/swing").is_dir() else Path(__file__).parent / "swing"
WORK = Path(os.environ.get("WALKTHROUGH_OUT", "results/walkthrough"))
WORK.mkdir(parents=True, exist_ok=True)

# %% [markdown]
# ## 1. The truth and its capture
# The truth file fixes the scene, the constants (Table 3.1 here) and a fine `dt`; without a
# `render:` section `fitting.synthetic` samples features straight from the rollout instead
# of rendering images for `capture.run`.

# %%
truth_cfg = load_truth(HERE / "truth.yaml")
if QUICK:
    truth_cfg = truth_cfg.model_copy(update={
        "cloth": truth_cfg.cloth.model_copy(update={"patches": (4, 4)}),
        "frames": truth_cfg.frames.model_copy(update={"count": 7}),
        "simulation": truth_cfg.simulation.model_copy(update={"dt": 0.005}),
        "features": truth_cfg.features.model_copy(update={"per_frame": 80, "noise_mm": 0.5}),
        "render": None})
data = WORK / "data"
t = time.time()
write_synthetic(truth_cfg, data, progress=False)
truth = json.loads((data / "truth.json").read_text())
print(f"simulated and captured in {time.time() - t:.0f} s; true constants:",
      {k: truth["constants"][k] for k in ("k_stretch", "k_shear", "k_bend", "k_drag")})

# %%
if truth_cfg.render is not None:
    from capture.run import main as capture_run

    capture_run([str(data), "--no-diagnostics"])
    print((data / "capture_out" / "tables" / "counts.txt").read_text())

# %% [markdown]
# ## 2. The fit's configuration and scene
# `fabric.yaml` is validated into frozen config objects; the scene places the initial state
# from the first frame (a thin-plate-regularised least-squares fit of the frame's samples),
# pins the two held corners, and checks that the capture's frame times lie on the
# simulation's grid of `dt × substeps`.

# %%
cfg = load_config(HERE / "fabric.yaml")
cfg = cfg.model_copy(update={
    "capture": cfg.capture.model_copy(update={"path": (data / "capture_out").resolve()}),
    "output": (WORK / "fit").resolve(),
    "cloth": cfg.cloth.model_copy(update={"patches": truth_cfg.cloth.patches}),
    # features sampled straight from the truth have no scale error to calibrate away
    "fit": cfg.fit.model_copy(update={"capture_calibration": False})})
if QUICK:
    cfg = cfg.model_copy(update={"simulation": cfg.simulation.model_copy(update={"cg_tol": 1e-8, "dt": 0.005})})
capture, scene, free, problem, windows = prepare(cfg)
print(scene.describe())
print("free constants:", free.names, "\nwindows (fitted frames):", windows)

# %% [markdown]
# ## 3. Residuals and the Jacobian at the starting guess
# Every feature has a fixed (u,v) on the fabric, so its simulated position is a barycentric
# combination of its rest triangle's vertices, and the residual is a plain difference of
# positions (in units of `noise_mm`). The Jacobian comes from forward mode through the
# simulator: one tangent per constant.

# %%
theta0 = jnp.asarray(free.theta0())
r, J = residuals_and_jacobian(problem, theta0, jnp.asarray(windows[-1]))
print(f"{r.shape[0]} residuals; RMS at the start {float(jnp.sqrt(jnp.mean(r ** 2))):.2f} σ")
print("singular values of J (per log-unit):", np.round(np.linalg.svd(np.asarray(J), compute_uv=False), 2))

# %% [markdown]
# ## 4. The fit
# Each window stage starts where the last one ended; over a short window the motion is
# almost linear in the constants, so the first stage gets near the answer and the later
# ones refine it.

# %%
t = time.time()
runs = run_fit(problem, free, cfg.fit.optimiser, windows, progress=not QUICK)
best = best_run(runs)
for s in best.stages:
    print(f"window {s.window:3d}: {s.steps:3d} steps, loss {s.loss:.4g} — {s.reason}")
print(f"{time.time() - t:.0f} s")

# %% [markdown]
# ## 5. What the data determine
# Gauss–Newton's covariance at the optimum, with the noise scale estimated from the
# residuals. The truth was simulated at a finer `dt` than the fit uses, so the damping
# constants carry backward Euler's extra numerical damping.

# %%
r, J, _ = best.final_eval
unc = gauss_newton(problem, free, best.final.theta, r=r, J=J)
print(f"{'constant':10s} {'truth':>10s} {'fitted':>10s} {'rel. SE':>8s}  verdict")
for name, c in unc["constants"].items():
    print(f"{name:10s} {truth['constants'][name]:10.4g} {c['value']:10.4g} {c['relative_se']:8.1%}  {c['verdict']}")
print("weakest-determined combination:", unc["weakest_combination"])
