"""``python -m fitting.run fabric.yaml``: fit a fabric's constants to a capture.

The command line only: it reads the configuration (:mod:`fitting.config`), runs the pipeline
(:func:`fitting.pipeline.fit`, then :func:`fitting.pipeline.posterior` when the file has a
``posterior:`` section) and prints the summary. The fit writes ``fit.json``, ``report.md``
with figures, ``rollout.npz`` and OBJ frames into the output folder; every step is
checkpointed under ``<output>/checkpoint`` and ``--resume`` continues an interrupted fit.
The folder is checked and locked before any work and written as one set: the run works in
``.<output>.staging`` beside it (where ``--resume`` finds a killed run's checkpoint) and swaps
the complete set in at the end (:mod:`clothjax.output_folder`).
``--dry-run`` prints the resolved configuration and the scene and fits nothing; without the
capture it prints the configuration and the command that makes the capture.

Exit codes: 0 done (the report says whether the fit converged), 2 bad input.
"""

from __future__ import annotations

import argparse
import sys

import yaml

from clothjax.errors import cli_errors


def _capture_missing(cfg) -> str | None:
    """Where a missing capture would be and the commands that make it, or None if it exists."""
    path = cfg.capture_path
    if path.is_file() or (path / "capture.npz").is_file():
        return None
    folder = path.parent if path.name in ("capture_out", "capture.npz") else path
    steps = [f"python -m capture.run {folder}"]
    truth = cfg.base_dir / "truth.yaml"
    if cfg.source is not None and truth.is_file() and not (folder / "rig.yaml").is_file():
        steps.insert(0, f"python -m fitting.synthetic {truth} {folder}")
    return f"capture: not found at {path}; make it with: " + " && ".join(steps)


def _output_set(cfg, *, resume: bool, what: str):
    """The run's output folder as one locked result set (clothjax.output_folder): checked and
    test-written now, written through a staging folder beside it that ``--resume`` continues
    (seeded with the current set's checkpoint and posterior store), swapped in whole at the end."""
    from clothjax.output_folder import ResultSet

    from fitting.pipeline import FIT_FILES
    from fitting.posterior.report import POSTERIOR_FILES

    return ResultSet(cfg.output_dir, owned=FIT_FILES + POSTERIOR_FILES, resume=resume, what=what,
                     seed=("checkpoint",) if resume else (), seed_copy=("posterior.h5",) if resume else ())


def _dry_run(cfg) -> int:
    from clothjax.output_folder import check_output_folder

    from fitting.config import dump_config
    from fitting.model.capture_data import load_capture_data
    from fitting.model.prepared import rollout_estimate
    from fitting.pipeline import prepare

    print(yaml.safe_dump(dump_config(cfg), sort_keys=False), end="")
    check_output_folder(cfg.output_dir)
    missing = _capture_missing(cfg)
    if missing is not None:
        print(f"--- {missing}")
        print(f"output: {cfg.output_dir} (writable, not in use)")
        return 0
    capture = load_capture_data(cfg.capture, cfg.capture_path)
    for note in capture.notes:
        print(f"warning: {note}")
    print(f"--- estimate: {rollout_estimate(cfg, capture).describe()}", flush=True)
    _, scene, free, problem, windows = prepare(cfg)
    print("--- scene ---")
    print(scene.describe())
    print(f"free: {list(free.names)}" + (f" + {free.n_correction} correction coefficients"
                                         if free.n_correction else ""))
    print(f"residuals: {problem.n_residuals}; windows (fitted frames): {windows}")
    print(f"output: {cfg.output_dir} (writable, not in use)")
    return 0


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fitting.run", description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="fabric.yaml")
    ap.add_argument("--dry-run", action="store_true", help="print the resolved configuration and scene, fit nothing")
    ap.add_argument("--resume", action="store_true", help="continue an interrupted fit from its checkpoint")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    a = ap.parse_args(argv)

    from fitting.config import load_config

    cfg = load_config(a.config)
    if cfg.posterior is not None:
        from fitting.posterior.sampling import check_config

        check_config(cfg)
    from clothjax.runtime import setup_jax

    setup_jax(split=cfg.posterior is not None)   # before JAX's backend starts
    if a.dry_run:
        return _dry_run(cfg)
    from fitting.pipeline import fit, posterior, prepare
    from fitting.report.summary import print_summary

    with _output_set(cfg, resume=a.resume, what="python -m fitting.run " + " ".join(argv or sys.argv[1:])) as rs:
        if rs.recovered:
            print(f"note: {rs.recovered}")
        prepared = prepare(cfg)
        fitted = fit(cfg, prepared=prepared, resume=a.resume, progress=not a.quiet, out=rs.stage)
        res = None
        if cfg.posterior is not None:           # a posterior section: sample after the fit
            res = posterior(cfg, prepared=prepared, fit_result=fitted, resume=a.resume, progress=not a.quiet,
                            out=rs.stage)
        rs.commit()
    print_summary(fitted.doc, cfg.output_dir)
    if res is not None:
        from fitting.posterior.report import print_summary as print_posterior

        print_posterior(res.doc, cfg.output_dir)
    return 0


def main(argv=None) -> int:
    from fitting.drape.run import is_drape_config, main as drape_main

    if is_drape_config(argv):                  # a drape capture (top-level drape:): fitting/drape
        return cli_errors(drape_main, argv)
    return cli_errors(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
