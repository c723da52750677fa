# %% [markdown]
# # Tablecloth drape (thesis §3.2, Fig. 3.1)
#
# A square cloth of 66 × 66 patches (regular split into triangles) dropped over a round
# table with the Table 3.1 parameters and h = 5 ms. Dimensions (ours; the thesis gives
# none): 1.4 m cloth, table radius 0.45 m, top at 0.75 m, cloth starting 2 cm above it,
# floor plane at z = 0. The edges overhang by 0.25 m and the corners by 0.54 m, so they
# hang free and swing. We record the drape at mid-swing (the kinetic-energy peak) and at
# rest, the RGB log-energy map (stretch, shear, bend → R, G, B as in Fig. 3.1) and the
# stretch, shear and bend energies against time.
#
# Run: `python -m experiments.tablecloth [--quick] [--out DIR]`.

# %%
from __future__ import annotations

import clothjax as cj
from clothjax import viz
from experiments import _common as C

STUDY = "tablecloth"
FULL = {"n": 66, "dt": 5e-3, "duration": 3.0, "fixed_duration": 0.5}
QUICK = {"n": 6, "dt": 5e-3, "duration": 0.2, "fixed_duration": 0.1}


# %%
def main(argv=None) -> dict:
    args = C.parse_args(argv, __doc__ or STUDY)
    cfg = QUICK if args.quick else FULL
    out = C.out_dir(STUDY, args)
    params = cj.ClothParams()
    sc = C.tablecloth(cfg["n"])
    r = C.run(sc, params, dt=cfg["dt"], duration=cfg["duration"], desc=f"tablecloth {cfg['n']}")
    # The same drape with strictly fixed steps (no step rejection), over its first moments.
    fixed = C.run(sc, params, dt=cfg["dt"], duration=cfg["fixed_duration"], halvings=0, desc="fixed h")

    # %% figures
    t_mid = C.mid_swing_time(r)
    x_mid, x_end = C.frame_at(r, t_mid), r.final
    C.render_drape(out / "drape_mid_swing.png", sc, x_mid, f"mid-swing, t = {t_mid:.2f} s")
    C.render_drape(out / "drape_rest.png", sc, x_end, f"at rest, t = {r.frame_t[-1]:.2f} s")
    C.render_energy(out / "energy_map_mid_swing.png", sc, params, x_mid, f"energy, t = {t_mid:.2f} s")
    C.render_energy(out / "energy_map_rest.png", sc, params, x_end, "energy at rest")
    e = C.energy_densities(sc, params, x_end)
    viz.render_flat_energy_map(out / "energy_map_flat_rest.png", sc.mesh.uv, sc.mesh.faces, *e,
                               title="energy at rest, flat (u, v)")
    viz.plot_energies(out / "energies.png", r.stats["t"], C.energy_series(r),
                      title="tablecloth: energies (Table 3.1, h = 5 ms)")

    # %% numbers
    s = r.stats
    last = s["t"] >= s["t"][-1] - 0.25
    res = {"config": {**cfg, "scene": C.SCENE.__dict__, "params": params.as_dict()},
           "run": r.summary(),
           "fixed_step_run": {**fixed.summary(), "ke_max": float(fixed.stats["e_kinetic"].max()),
                              "cg_residual_max": float(fixed.stats["cg_residual"].max())},
           "t_mid_swing": t_mid, **C.kinetic_decay(r), **C.corner_swing(r, sc.n),
           "energy_final": {k: float(v[-1]) for k, v in C.energy_series(r).items()},
           "energy_peak": {k: float(v.max()) for k, v in C.energy_series(r).items()},
           "kinetic_last_0.25s_mean": float(s["e_kinetic"][last].mean()),
           "contacts_final": int(s["n_contacts"][-1])}
    return C.finish(out, res, args, observations)


# %%
def observations(r: dict) -> str:
    f, p, f3 = r["energy_final"], r["energy_peak"], C.fmt
    fx = r["fixed_step_run"]
    dom = max(("stretch", "shear", "bend"), key=lambda k: f[k])
    return f"""# Tablecloth drape — observations

**Thesis (§3.2):** "The setup involved the draping of a tablecloth over a circular table.
The cloth was modelled as a square sheet of 66 × 66 square patches with a regular split
into triangles." Fig. 3.1 encodes log stretch, shear and bend energy as R, G, B.

**Ours** (66 × 66, Table 3.1, h = 5 ms, {f3(r['config']['duration'])} s, wall {f3(r['run']['wall_s'])} s):

* The run completed: ok = {r['run']['ok']}, {r['run']['cg_nonconverged_steps']} of
  {r['run']['n_steps']} steps hit the CG iteration cap (mean {f3(r['run']['cg_iterations_mean'])} iterations).
  With strictly fixed 5 ms steps (`fixed_step_run`, first {f3(r['config']['fixed_duration'])} s) the
  drape fails: ok = {fx['ok']}, {fx['failed_term']} at t = {f3(fx['failed_t'])} s, after
  {fx['cg_nonconverged_steps']} MPCG solve(s) stopped at the iteration cap (largest relative
  residual {f3(fx['cg_residual_max'])}; "diverged" = finite but kinetic + elastic energy past
  1e3 J).
  `run` therefore redoes such 10-step chunks with halved steps, as the thesis's
  adaptive stepping rejects steps: {r['run']['halved_chunks']} chunks were halved, hence
  {r['run']['n_steps']} steps instead of {int(round(r['config']['duration'] / r['config']['dt']))}.
* The corners fall and swing: kinetic energy peaks at {f3(r['ke_peak'])} J at
  t = {f3(r['t_ke_peak'])} s (our "mid-swing"); the mean corner height reaches a lowest
  {f3(r['corner_z_min'])} m and ends at {f3(r['corner_z_final'])} m (overshoot
  {f3(r['corner_overshoot'])} m, i.e. the corners swing past their rest height and back).
* Settling: KE falls below 1 % of its peak at t = {f3(r['t_ke_below_1pct'])} s (n/a: not within
  the run); mean KE over the last 0.25 s is {f3(r['kinetic_last_0.25s_mean'])} J
  ({f3(100 * r['kinetic_last_0.25s_mean'] / r['ke_peak'])} % of the peak): still swinging gently.
* Energies at the end (J): stretch {f3(f['stretch'])}, shear {f3(f['shear'])}, bend
  {f3(f['bend'])} (peaks {f3(p['stretch'])}, {f3(p['shear'])}, {f3(p['bend'])}): {dom}
  stores most of the elastic energy of the final drape; see `energy_map_rest.png` for where
  (R = stretch, G = shear, B = bend, log scale).
"""


if __name__ == "__main__":
    main()
