"""Rasteriser speed: one 1024x768 view of a ~10k-triangle cloth (target <= 2 s per view).

python -m benchmarks.rasterise [--repeats 5] [--size 1024x768] [--motion corner]
Prints the median over repeats of: rasterise only, and a full shaded camera render
(rasterise + texture + shading + lens distortion).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from capture.synth.__main__ import parse_size
from capture.synth.cameras import synthetic_rig
from capture.synth.raster import rasterise
from capture.synth.render import render_camera, texture_pyramid
from capture.synth.scene import reference_pattern
from capture.synth.surfaces import analytic_sequence


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.rasterise")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--size", type=parse_size, default=(1024, 768))
    p.add_argument("--motion", default="corner")
    a = p.parse_args(argv)
    rig = synthetic_rig(2, a.size)
    seq = analytic_sequence(a.motion, 10)
    verts = seq.vertices[-1]
    ref, mpp = reference_pattern(a.size[0])
    pyr = texture_pyramid(ref)
    cam = rig.cameras[0]
    P = cam.projection()
    t_r, t_full = [], []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        r = rasterise(P, cam.image_size, verts, seq.faces)
        t_r.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        render_camera(cam, [verts], seq.faces, seq.uv, pyr, mpp)
        t_full.append(time.perf_counter() - t0)
    print(f"mesh: {len(seq.faces)} triangles, {len(seq.uv)} vertices; view {a.size[0]}x{a.size[1]}, "
          f"{int(r.covered.sum())} cloth pixels")
    print(f"rasterise (z-buffer, uv/depth/triangle id): median {np.median(t_r):.3f} s over {a.repeats} "
          f"(min {min(t_r):.3f}, max {max(t_r):.3f}); target <= 2 s")
    print(f"full shaded render (+texture, shading, distortion): median {np.median(t_full):.3f} s")


if __name__ == "__main__":
    main()
