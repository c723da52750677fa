"""``python -m fitting.run fabric.yaml``: fit a fabric's constants to a capture.

Reads the configuration (:mod:`fitting.config`), the capture (:mod:`fitting.capture_data`),
builds the scene and the least-squares problem, fits (:mod:`fitting.optimise`), and writes
``fit.json``, ``report.md`` with figures, ``rollout.npz`` and OBJ frames into the output
folder (:mod:`fitting.report`). Every step is checkpointed under ``<output>/checkpoint``;
``--resume`` continues an interrupted fit. ``--dry-run`` prints the resolved configuration
and the scene and fits nothing.

Exit codes: 0 done (the report says whether the fit converged), 2 bad input.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import yaml


def enable_compilation_cache() -> None:
    """Keep compiled XLA programs on disk (``$CLOTHJAX_JAX_CACHE``, default
    ``~/.cache/clothjax/jax``; ``off`` disables it), so a second fit of a scene of the same
    size starts without recompiling the rollout and its derivatives."""
    import os

    import jax

    where = os.environ.get("CLOTHJAX_JAX_CACHE", str(Path.home() / ".cache" / "clothjax" / "jax"))
    if where.lower() in ("off", "0", "none", ""):
        return
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _fingerprint(cfg, capture_file: Path) -> str:
    from .config import dump_config

    h = hashlib.sha1(json.dumps(dump_config(cfg), sort_keys=True, default=str).encode())
    with open(capture_file, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def prepare(cfg):
    """Capture, scene, free parameters, problem and windows of a configuration."""
    from .capture_data import load_capture_data
    from .optimise import windows_for
    from .problem import FreeParameters, build_problem
    from .scene import build_scene
    from .config import ConfigError

    capture = load_capture_data(cfg.capture, cfg.capture_path)
    scene = build_scene(cfg, capture)
    n_corr = 0 if scene.correction_basis is None else 3 * scene.correction_basis.shape[1]
    free = FreeParameters.from_specs(cfg.parameter_specs(), n_correction=n_corr)
    problem = build_problem(cfg, scene, free, seed=cfg.fit.optimiser.seed)
    if problem.n_residuals == 0:
        raise ConfigError("fit.loss: no observation of any used term lies on the cloth in the fitted frames "
                          "(check cloth.size and uv_origin against the capture's (u,v))")
    try:
        windows = windows_for(cfg.fit.optimiser.windows, len(scene.fitted_frames))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return capture, scene, free, problem, windows


def fit(cfg, *, resume: bool = False, progress: bool = True, write: bool = True) -> dict:
    """Run the whole job for a loaded configuration; returns the ``fit.json`` document."""
    import jax.numpy as jnp
    import numpy as np

    from . import report
    from .optimise import Checkpoint, best_run, rollout_at, run_fit
    from .uncertainty import gauss_newton

    t_start = time.time()
    capture, scene, free, problem, windows = prepare(cfg)
    out = cfg.output_dir
    ck = Checkpoint(out / "checkpoint" if write else None, _fingerprint(cfg, capture.path))
    runs = run_fit(problem, free, cfg.fit.optimiser, windows, checkpoint=ck, resume=resume, progress=progress)
    best = best_run(runs)
    theta = jnp.asarray(best.final.theta)
    if best.final_eval is not None:
        r, J, rollout = best.final_eval
    else:
        r = J = None
        rollout = rollout_at(problem, theta, jnp.asarray(windows[-1]))
    xs = np.asarray(rollout.x)
    unc = gauss_newton(problem, free, theta, r=r, J=J)
    residuals = report.residual_table(problem, scene, xs)
    doc = report.fit_json(cfg, scene, free, runs, best, unc, residuals, bool(int(rollout.result) == 0))
    doc["seconds"] = time.time() - t_start
    if write:
        out.mkdir(parents=True, exist_ok=True)
        report.write_rollout(out, rollout, scene)
        report.write_report(out, doc, scene, problem, free, best, xs)
        report.write_json(out / "fit.json", doc)
    return doc


def print_summary(doc: dict, out: Path | None) -> None:
    print(("converged" if doc["converged"] else "WARNING: NOT CONVERGED") + f": {doc['stop_reason']}")
    for name, c in doc["constants"].items():
        lo, hi = c["interval_95"]
        bound = f"; AT ITS {c['at_bound'].upper()} BOUND" if c.get("at_bound") else ""
        print(f"  {name:10s} {c['value']:.5g} ± {c['se']:.3g}  (95 %: {lo:.4g} .. {hi:.4g}; {c['verdict']}{bound})")
    for t, v in doc["residuals"].items():
        print(f"  residual {t}: {v['rms_mm']:.3f} mm RMS over {v['count']} observations")
    if doc["weakest_combination"]:
        print(f"  weakest-determined combination: {doc['weakest_combination']}")
    if out is not None:
        print(f"wrote {out}/fit.json, report.md, rollout.npz, frames/")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fitting.run", description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="fabric.yaml")
    ap.add_argument("--dry-run", action="store_true", help="print the resolved configuration and scene, fit nothing")
    ap.add_argument("--resume", action="store_true", help="continue an interrupted fit from its checkpoint")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    enable_compilation_cache()
    from .config import ConfigError, dump_config, load_config

    try:
        cfg = load_config(a.config)
        if cfg.posterior is not None:
            from .posterior import check_config

            check_config(cfg)
        from .devices import configure_cpu

        configure_cpu(split=cfg.posterior is not None)   # before JAX's backend starts
        if a.dry_run:
            _, scene, free, problem, windows = prepare(cfg)
            print(yaml.safe_dump(dump_config(cfg), sort_keys=False), end="")
            print("--- scene ---")
            print(scene.describe())
            print(f"free: {list(free.names)}" + (f" + {free.n_correction} correction coefficients"
                                                 if free.n_correction else ""))
            print(f"residuals: {problem.n_residuals}; windows (fitted frames): {windows}")
            print(f"output: {cfg.output_dir}")
            return 0
        doc = fit(cfg, resume=a.resume, progress=not a.quiet)
        print_summary(doc, cfg.output_dir)
        if cfg.posterior is not None:           # a posterior section: sample after the fit
            from . import posterior

            posterior.print_summary(posterior.posterior(cfg, resume=a.resume, progress=not a.quiet, fit_doc=doc),
                                    cfg.output_dir)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
