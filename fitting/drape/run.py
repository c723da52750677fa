"""``python -m fitting.drape.run drape.yaml``: fit a fabric's constants to its Cusick drapes.

Reads the ``drape:`` configuration (:mod:`.config`), every drop's OBJ (:mod:`.reader`) and
silhouette (:mod:`.silhouette`), fits the geometry and the silhouettes (:mod:`.fit`), each
specimen alone for the spread, and writes ``fit.json`` and ``report.md`` into the output folder
(:mod:`.report`). ``--dry-run`` lists the drops and fits nothing. Exit codes: 0 done, 2 bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from clothjax.errors import InputError, cli_errors


def load_drops(cfg, root, log=print):
    """Every configured drop as a :class:`~.fit.Drop`."""
    import numpy as np

    from .fit import make_drop
    from .reader import read_drape
    from .silhouette import Camera, load_silhouette
    from .specimen import disc_mesh

    camera = Camera(**cfg.camera.model_dump())
    template = None
    drops = []
    from .config import resolve_drops
    for d in resolve_drops(cfg, root):
        mask = None if d["silhouette"] is None else load_silhouette(d["silhouette"], camera)
        if d["mesh"] is not None:
            dr = read_drape(d["mesh"], cfg.vt_offset)
            uv, faces, x = dr.uv, dr.faces, dr.x
        else:
            if template is None:
                template = disc_mesh(rings=cfg.template_rings)
            uv, faces, x = np.asarray(template.uv), np.asarray(template.faces), None
        drops.append(make_drop(d["name"], d["specimen"], uv, faces, cfg, camera, x_meas=x, mask=mask))
        log(f"  {d['name']}: specimen {d['specimen']}, mesh {'yes' if x is not None else 'no'}, "
            f"silhouette {'yes' if mask is not None else 'no'}, ψ₀ {np.degrees(drops[-1].psi):.1f}°")
    return drops, camera


def is_drape_config(argv) -> bool:
    """Whether the command line's first non-option argument is a YAML with a top-level ``drape:``
    key (``python -m fitting.run`` hands those to :func:`main`); False for anything unreadable."""
    import yaml

    args = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")]
    if not args:
        return False
    try:
        doc = yaml.safe_load(Path(args[0]).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return False
    return isinstance(doc, dict) and "drape" in doc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fitting.drape.run", description=__doc__.splitlines()[0])
    ap.add_argument("config", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: the config's output)")
    ap.add_argument("--dry-run", action="store_true")
    ap.add_argument("--debug", action="store_true", help="tracebacks for input errors")
    args = ap.parse_args(argv)

    from clothjax.runtime import setup_jax

    setup_jax()
    import math

    from .config import load_drape_config
    from .fit import fit
    from .report import profile_figure, spread, write_report

    cfg, root = load_drape_config(args.config)
    out = args.out or Path(cfg.output)
    print(f"drape fit {cfg.name}: reading drops under {root}")
    drops, camera = load_drops(cfg, root)
    if args.dry_run:
        return 0
    fits = []
    specimens = sorted({d.specimen for d in drops})
    theta0 = None
    for mode in cfg.fit.modes:
        if any((d.x_meas is not None) if mode == "geometry" else (d.profile is not None) for d in drops):
            print(f"{mode} fit over {len(drops)} drops")
            fits.append(fit(drops, cfg, camera, mode, theta0=theta0))
            # a later fit starts from this one's constants and equilibria
            theta0 = {k: math.log(c["per_density"]) for k, c in fits[-1]["constants"].items()}
    if not fits:
        raise InputError("drape: no fit has data (geometry needs meshes, silhouette needs silhouettes)")
    per_spec = fits[0]["per_specimen"] if len(specimens) > 1 else {}
    doc = dict(name=cfg.name, density=cfg.density, disc_radius=cfg.disc_radius, n_drops=len(drops),
               n_specimens=len(specimens), fits=fits, per_specimen=per_spec,
               spread={k: spread(per_spec, k) for k in cfg.fit.free} if per_spec else {})

    doc["figure"] = "profiles.png" if profile_figure(out / "profiles.png", drops, camera) else None
    write_report(out, doc)
    for f in fits:
        c = f["constants"]["k_bend"]
        print(f"{f['mode']}: k_bend/rho = {c['per_density']:.4g} (95% {c['interval95_per_density'][0]:.4g}"
              f"–{c['interval95_per_density'][1]:.4g}), k_bend = {c['at_density']:.4g} N·m at rho = {cfg.density}")
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(cli_errors(main))
