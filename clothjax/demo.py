"""Simulator demo: a tablecloth dropped over a round table (thesis §3.2 scene).

    python -m clothjax.demo --out results/demo [--patches 40] [--seconds 1.5]

Writes a shaded PNG of the drape, the thesis Fig. 3.1 energy map, an
energy-versus-time plot, OBJ frames with (u,v), and the rollout as ``rollout.npz``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import clothjax as cj  # noqa: E402
from clothjax import atomic, export, forces, viz  # noqa: E402
from clothjax.errors import cli_errors  # noqa: E402
from clothjax.estimate import check_fits, rollout_cost  # noqa: E402
from clothjax.output_folder import check_output_folder  # noqa: E402

log = logging.getLogger("clothjax.demo")


def table_scene(patches: int, *, side=1.4, table_radius=0.45, table_height=0.75, drop=0.02):
    """A ``side`` m square cloth centred above a round table of ``table_radius`` m."""
    mesh = cj.grid_mesh(patches, patches, side, side)
    x0 = np.asarray(mesh.x_rest) + np.array([-side / 2, -side / 2, table_height + drop])
    table = cj.RoundTable(center=(0.0, 0.0, table_height), radius=table_radius, friction=0.3)
    model = cj.make_model(mesh, colliders=[table, cj.Plane(friction=0.3)])
    return mesh, model, x0


def _main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/demo"))
    ap.add_argument("--patches", type=int, default=40)
    ap.add_argument("--seconds", type=float, default=1.5)
    ap.add_argument("--dt", type=float, default=5e-3)
    ap.add_argument("--frames", type=int, default=15)
    ap.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.patches < 2 or args.seconds <= 0 or args.dt <= 0 or args.frames < 1:
        ap.error("--patches must be >= 2 and --seconds, --dt, --frames positive")
    check_output_folder(args.out)
    substeps = max(1, int(round(args.seconds / args.dt / args.frames)))
    cost = rollout_cost((args.patches + 1) ** 2, args.frames * substeps, args.frames)
    check_fits(cost, where="--patches")
    log.info("estimate: %s", cost.describe())
    mesh, model, x0 = table_scene(args.patches)
    params = cj.ClothParams()
    log.info("tablecloth: %dx%d patches, %d frames x %d steps of %g s (compiling first)...",
             args.patches, args.patches, args.frames, substeps, args.dt)
    t0 = time.perf_counter()
    # The projected Jacobian keeps the implicit system SPD while the cloth folds over the table
    # edge (compression); with the exact one MPCG can break down there (benchmarks/RESULTS.md).
    out = cj.simulate(model, params, cj.initial_state(model, x=x0), dt=args.dt, n_frames=args.frames,
                      substeps=substeps, solver=cj.SolverConfig(jacobian="projected"))
    wall = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    out.save(args.out / "rollout.npz")
    colliders = [c.describe() for c in model.colliders[:1]]
    x_end = np.asarray(out.x[-1])
    viz.render_cloth(args.out / "drape.png", x_end, mesh.faces, colliders=colliders,
                     title=f"t = {float(out.times[-1]):.2f} s")
    e_st, e_sh, e_b = forces.element_energies(mesh, params, out.x[-1])
    viz.render_energy_map(args.out / "energy_map.png", x_end, mesh.faces, e_st, e_sh,
                          forces.bend_energy_per_triangle(mesh, e_b), colliders=colliders)
    s = out.stats
    viz.plot_energies(args.out / "energies.png", np.asarray(s.t),
                      {"stretch": s.e_stretch, "shear": s.e_shear, "bend": s.e_bend, "kinetic": s.e_kinetic},
                      title="tablecloth energies")
    paths = export.export_frames(args.out / "frames", out.x, mesh.faces, uv=mesh.uv)
    summary = {"patches": args.patches, "steps": int(s.t.shape[0]), "dt": args.dt,
               "wall_seconds_including_compile": wall,
               "mean_cg_iterations": float(np.mean(np.asarray(s.cg_iterations))),
               "all_cg_converged": bool(np.all(np.asarray(s.cg_converged))),
               "final_min_z": float(x_end[:, 2].min()), "frames": len(paths)}
    atomic.write_json(args.out / "summary.json", summary, indent=2)
    log.info(json.dumps(atomic.strict_json(summary), indent=2))
    log.info("wrote %s", args.out)
    return 0


def main(argv=None) -> int:
    """The command line; an input error is ``error: …`` and exit 2 (``--debug``: its traceback)."""
    return cli_errors(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
