"""``python -m fitting.posterior fabric.yaml``: MCMC over a fit's constants.

Reads the configuration and its ``posterior:`` section (defaults without one,
:class:`~fitting.config.PosteriorConfig`), reuses ``fit.json`` in the output folder when it was
written for the same configuration (else fits first), samples (:func:`fitting.pipeline.posterior`)
and writes ``posterior.json``, ``posterior.md`` and figures beside the fit's files.

Exit codes: 0 done (the report says whether each run met its stopping rule), 2 bad input.
"""

from __future__ import annotations

import argparse
import sys

from clothjax.errors import cli_errors


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fitting.posterior", description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="fabric.yaml")
    ap.add_argument("--resume", action="store_true", help="continue interrupted emcee runs from posterior.h5")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    a = ap.parse_args(argv)

    from clothjax.runtime import setup_jax

    setup_jax(split=True)                   # the walkers on every core (before JAX's backend starts)
    from fitting.config import load_config
    from fitting.pipeline import posterior
    from fitting.posterior.report import print_summary

    from clothjax.output_folder import ResultSet

    from fitting.pipeline import FIT_FILES, matching_fit
    from fitting.posterior.report import POSTERIOR_FILES

    cfg = load_config(a.config)
    # the fit's files go into the new set unchanged where they match the configuration
    reuse = cfg.output_dir.is_dir() and matching_fit(cfg, cfg.output_dir) is not None
    with ResultSet(cfg.output_dir, owned=POSTERIOR_FILES + (FIT_FILES if not reuse else ()), resume=a.resume,
                   seed=FIT_FILES if reuse else (), seed_copy=("posterior.h5",) if a.resume else (),
                   what="python -m fitting.posterior " + " ".join(argv or sys.argv[1:])) as rs:
        if rs.recovered:
            print(f"note: {rs.recovered}")
        res = posterior(cfg, resume=a.resume, progress=not a.quiet, out=rs.stage)
        rs.commit()
    print_summary(res.doc, cfg.output_dir)
    return 0


def main(argv=None) -> int:
    return cli_errors(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
