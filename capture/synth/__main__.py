"""python -m capture.synth <out_folder> [--frames N --size 320x240 --blur --motion corner --cameras 2
                                        --lighting front]"""

from __future__ import annotations

import argparse
import sys

from clothjax.errors import cli_errors
from clothjax.output_folder import check_output_folder

from capture.synth.scene import make_synthetic_capture
from capture.synth.surfaces import MOTIONS


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size: expected WIDTHxHEIGHT such as 320x240, got {text!r}") from None
    if w < 64 or h < 48:
        raise argparse.ArgumentTypeError(f"--size: at least 64x48, got {text!r}")
    return w, h


def _main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m capture.synth", description="Write a synthetic cloth capture "
                                "folder (capture/README.md format) with ground_truth.npz.")
    p.add_argument("out", help="output folder (created)")
    p.add_argument("--frames", type=int, default=3)
    p.add_argument("--size", type=parse_size, default=(320, 240), help="WIDTHxHEIGHT (default 320x240)")
    p.add_argument("--motion", choices=sorted(MOTIONS), default="corner",
                   help="corner: corner drawn up; fold: travelling fold; fall: fast fall about a fixed corner; "
                        "folds: deep vertical folds drifting sideways")
    p.add_argument("--lighting", choices=("front", "side"), default="front",
                   help="front: mild shading; side: light from one side, shading floor 0.1")
    p.add_argument("--cameras", type=int, choices=(2, 3), default=2)
    p.add_argument("--blur", action="store_true", help="motion blur (8 sub-frame renders per frame)")
    p.add_argument("--noise", type=float, default=2.0, help="sensor noise std, grey levels")
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    a = p.parse_args(argv)
    if a.frames < 1:
        p.error("--frames must be >= 1")
    check_output_folder(a.out)
    out = make_synthetic_capture(a.out, motion=a.motion, frames=a.frames, size=a.size, cameras=a.cameras,
                                 blur=a.blur, seed=a.seed, noise=a.noise, fps=a.fps,
                                 lighting=a.lighting)
    print(f"wrote synthetic capture to {out}")
    return 0


def main(argv=None) -> int:
    """The command line; an input error is ``error: …`` and exit 2 (``--debug``: its traceback)."""
    return cli_errors(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
