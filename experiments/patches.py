# %% [markdown]
# # Number of patches (thesis §3.2.1, Fig. 3.2)
#
# The tablecloth drape (see `tablecloth.py`) at 16, 33 and 66 patches per side (the thesis
# also ran 132; see the observations for why we do not), with
# the Table 3.1 parameters, √a area scaling and h = 5 ms. For each: the drape, its flat
# RGB energy map and the energy profile against time, plus the drape difference against
# the finest run: the RMS distance between corresponding (u, v) points (a 33 × 33 lattice
# of surface points, bilinearly interpolated on each grid).
#
# Run: `python -m experiments.patches [--quick] [--out DIR]`.

# %%
from __future__ import annotations

import numpy as np

import clothjax as cj
from clothjax import viz
from experiments import _common as C

STUDY = "patches"
# 132 × 132 is left out: it took 11 min for 1.5 s and its drape blew up (see observations).
FULL = {"ns": [16, 33, 66], "dt": 5e-3, "duration": 1.5}
QUICK = {"ns": [4, 6], "dt": 5e-3, "duration": 0.2}


# %%
def main(argv=None) -> dict:
    args = C.parse_args(argv, __doc__ or STUDY)
    cfg = QUICK if args.quick else FULL
    out = C.out_dir(STUDY, args)
    params = cj.ClothParams()
    runs, scenes = {}, {}
    for n in cfg["ns"]:
        scenes[n] = sc = C.tablecloth(n)
        runs[n] = C.run(sc, params, dt=cfg["dt"], duration=cfg["duration"], desc=f"{n}x{n}")

    # %% figures: drapes and flat energy maps on one common scale
    finest = max(cfg["ns"])
    dens = {n: C.energy_densities(scenes[n], params, runs[n].final) for n in cfg["ns"]}
    allpos = np.concatenate([np.concatenate(d) for d in dens.values()])
    allpos = allpos[allpos > 0]
    floor, ceil = (np.log10(np.quantile(allpos, 0.02)), np.log10(allpos.max())) if allpos.size else (None, None)
    drapes, maps = [], []
    for n in cfg["ns"]:
        sc = scenes[n]
        C.render_drape(out / f"drape_{n}.png", sc, runs[n].final, f"{n} x {n}")
        viz.render_flat_energy_map(out / f"energy_flat_{n}.png", sc.mesh.uv, sc.mesh.faces, *dens[n],
                                   floor=floor, ceil=ceil, title=f"{n} x {n}", size=(4.5, 4.5), dpi=90)
        drapes.append(out / f"drape_{n}.png")
        maps.append(out / f"energy_flat_{n}.png")
    labels = [f"{n} x {n}" for n in cfg["ns"]]
    C.montage(out / "drapes.png", drapes, labels, title="final drape vs number of patches")
    C.montage(out / "energy_maps.png", maps, labels, title="final energy (flat u,v; common scale)")
    C.plot_sweep(out / "energies.png", {f"{n}x{n}": runs[n] for n in cfg["ns"]},
                 title="energy profile vs number of patches")

    # %% numbers
    per = {}
    for n in cfg["ns"]:
        r = runs[n]
        per[str(n)] = {"run": r.summary(),
                       "drape_difference_vs_finest_m": C.drape_difference(r.final, n, runs[finest].final, finest),
                       "energy_final": {k: float(v[-1]) for k, v in C.energy_series(r).items()},
                       "energy_mean": {k: float(v.mean()) for k, v in C.energy_series(r).items()},
                       **C.corner_swing(r, n)}
    res = {"config": cfg, "finest": finest, "runs": per}
    return C.finish(out, res, args, observations)


# %%
def observations(r: dict) -> str:
    f3, ns = C.fmt, r["config"]["ns"]
    rows = "\n".join(
        f"| {n} | {f3(p['drape_difference_vs_finest_m'])} | {f3(p['energy_final']['stretch'])} | "
        f"{f3(p['energy_final']['shear'])} | {f3(p['energy_final']['bend'])} | "
        f"{f3(p['energy_mean']['shear'])} | {f3(p['energy_mean']['bend'])} | {f3(p['run']['wall_s'])} |"
        for n, p in ((n, r["runs"][str(n)]) for n in ns))
    R = r["runs"]
    lo, hi, top = R[str(ns[0])], R[str(ns[-2])], R[str(ns[-1])]
    return f"""# Number of patches — observations

**Thesis (§3.2.1, Fig. 3.2):** "66 × 66 patches is a sufficiently fine discretisation …
Both the final drape and the energy profile are very similar for the 66 × 66 case and the
much finer 132 × 132 example. … When the surface was discretised coarsely, the cloth was
very limited in its ability to bend, and was consequently forced to shear substantially.
With finer discretisations, bending rose slightly and shearing dropped dramatically."

**Ours** (Table 3.1, √a scaling, h = 5 ms with step halving, {f3(r['config']['duration'])} s
simulated — shorter than the 3 s of `tablecloth` to fit the time budget; the corners have
swung down and are settling by then). **132 × 132 is not included**: an earlier run of this
script with 132 in `ns` took 671 s for its 1.5 s and ended with 2.1e4 J of shear and 741 J of
stretch energy (a blown-up drape that our divergence test, then on kinetic energy only, did
not catch; it now tests kinetic + elastic energy), so the finest reference here is 66 × 66.

| patches | RMS drape diff. vs {r['finest']} (m) | final stretch (J) | final shear (J) | final bend (J) | mean shear (J) | mean bend (J) | wall (s) |
|---|---|---|---|---|---|---|---|
{rows}

* Drape convergence: the RMS distance to the {r['finest']} × {r['finest']} drape is
  {f3(lo['drape_difference_vs_finest_m'])} m at {ns[0]} × {ns[0]} and
  {f3(hi['drape_difference_vs_finest_m'])} m at {ns[-2]} × {ns[-2]}.
* Shear vs bend: final shear energy goes from {f3(lo['energy_final']['shear'])} J
  ({ns[0]}²) to {f3(top['energy_final']['shear'])} J ({ns[-1]}²), time-averaged shear from
  {f3(lo['energy_mean']['shear'])} J to {f3(top['energy_mean']['shear'])} J; final bend energy from
  {f3(lo['energy_final']['bend'])} J to {f3(top['energy_final']['bend'])} J. Compare with the
  thesis's "bending rose slightly and shearing dropped dramatically".
"""


if __name__ == "__main__":
    main()
