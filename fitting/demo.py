"""``python -m fitting.demo``: the main job end to end on a synthetic capture with known constants.

1. ``fitting.synthetic`` simulates ``examples/swing/truth.yaml`` (Table 3.1's constants at
   dt = 1.25 ms) and renders it for two cameras;
2. ``capture.run`` captures it (stereo, SIFT, (u,v));
3. ``fitting.run`` fits the seven constants with ``examples/swing/fabric.yaml`` (dt = 2.5 ms,
   every constant started 3× off);
4. the recovered constants are printed next to the truth.

Everything goes under ``--out`` (default ``results/demo``); the synthetic capture and the
captured frames are reused when they are already there.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from clothjax.atomic import read_json
from clothjax.errors import cli_errors

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "swing"


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fitting.demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/demo", help="output folder (default results/demo)")
    ap.add_argument("--example", default=str(EXAMPLE), help="folder with truth.yaml and fabric.yaml")
    ap.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    a = ap.parse_args(argv)

    from clothjax.output_folder import ResultSet, check_output_folder
    from clothjax.runtime import setup_jax

    setup_jax()                             # before JAX's backend starts
    from capture.run import main as capture_main

    from fitting.config import load_config
    from fitting.pipeline import FIT_FILES, fit
    from fitting.report.summary import print_summary
    from fitting.synthetic import load_truth, write_synthetic

    out, example = Path(a.out), Path(a.example)
    check_output_folder(out / "fit")
    data = out / "data"
    if not (data / "truth.json").is_file():
        print(f"[1/3] synthetic capture of {example / 'truth.yaml'} -> {data}")
        write_synthetic(load_truth(example / "truth.yaml"), data)
    else:
        print(f"[1/3] reusing the synthetic capture in {data}")
    print(f"[2/3] python -m capture.run {data}")
    rc = capture_main([str(data), "--no-diagnostics"])
    if rc not in (0, None):
        print(f"capture.run failed with exit code {rc}", file=sys.stderr)
        return 1
    cfg = load_config(example / "fabric.yaml")
    cfg = cfg.model_copy(update={"capture": cfg.capture.model_copy(update={"path": (data / "capture_out").resolve()}),
                                 "output": (out / "fit").resolve()})
    print(f"[3/3] python -m fitting.run {example / 'fabric.yaml'} (capture and output under {out})")
    with ResultSet(cfg.output_dir, owned=FIT_FILES, what="python -m fitting.demo") as rs:
        doc = fit(cfg, out=rs.stage).doc
        rs.commit()
    print_summary(doc, cfg.output_dir)
    truth = read_json(data / "truth.json", what="truth.json", required=("constants", "dt"))
    print(f"\nrecovered (fit at dt = {cfg.simulation.dt} s) against the truth (simulated at dt = {truth['dt']} s):")
    print(f"  {'constant':10s} {'truth':>10s} {'fitted':>10s} {'± SE':>9s} {'error':>8s}  truth in 95 % interval; verdict")
    missed = []
    for name, c in doc["constants"].items():
        t = truth["constants"][name]
        lo, hi = (math.nan if v is None else v for v in c["interval_95"])
        inside = lo <= t <= hi
        missed += [] if inside else [name]
        print(f"  {name:10s} {t:10.4g} {c['value']:10.4g} {c['se']:9.2g} {c['value'] / t - 1:+8.1%}  "
              f"{'yes' if inside else 'NO '}; {c['verdict']}")
    undetermined = [n for n, c in doc["constants"].items() if c["verdict"] == "not determined"]
    print(f"not determined by this capture: {', '.join(undetermined) or 'none'}; "
          f"truth outside its 95 % interval: {', '.join(missed) or 'none'}")
    print("Damping constants absorb backward Euler's numerical damping at the fit's dt (about k·h each), "
          "so they need not match a truth simulated at a finer dt: the column \"change at h/2\" of report.md "
          "says which constants depend on the timestep more than the data pin them. The capture's scale "
          "error is fitted with the constants (fit.capture_calibration); what is left of the capture's "
          "errors (its (u,v) pre-strain the placed initial state) is not in the intervals. See "
          "fitting/README.md, \"What limits a fit\".")
    return 0


def main(argv=None) -> int:
    """The command line; an input error is ``error: …`` and exit 2 (``--debug``: its traceback)."""
    return cli_errors(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
