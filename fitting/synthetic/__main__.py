"""``python -m fitting.synthetic truth.yaml OUT``: simulate a scene with known constants and
write what a capture of it would give (:mod:`fitting.synthetic.truth`).

Exit codes: 0 written, 2 bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from clothjax.errors import cli_errors


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fitting.synthetic", description=__doc__.split("\n\n")[0])
    ap.add_argument("truth", help="truth.yaml")
    ap.add_argument("out", help="output folder")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    a = ap.parse_args(argv)

    from clothjax.runtime import setup_jax

    setup_jax()
    from clothjax.estimate import check_fits
    from clothjax.output_folder import check_output_folder

    from fitting.synthetic.truth import load_truth, truth_cost, write_synthetic

    cfg = load_truth(a.truth)
    check_output_folder(a.out)
    check_fits(truth_cost(cfg), where=f"{a.truth}: cloth.patches")
    write_synthetic(cfg, Path(a.out), progress=not a.quiet)
    print(f"wrote {a.out} (truth.json, truth_rollout.npz, "
          + ("capture folder for capture.run)" if cfg.render else "capture_out/capture.npz)"))
    return 0


def main(argv=None) -> int:
    return cli_errors(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
