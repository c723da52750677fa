# %% [markdown]
# # Timestep (thesis §3.2.2, Fig. 3.3)
#
# The tablecloth drape with fixed timesteps h = 1, 2, 5, 10, 20 and 40 ms, first with
# Baraff–Witkin's backward Euler, then with the low-dissipation implicit midpoint rule.
# We show the pose at a common mid-swing time and the energy graphs, and quantify the
# numerical damping by (a) the kinetic-energy peak of the swing, (b) the time integral of
# the kinetic energy, and (c) the corner overshoot (how far the mean corner height swings
# below its final height) — all against h.
#
# Steps are fixed (no step rejection): a run that fails or diverges is reported as such.
# The sweep uses 33 × 33 patches (not 66 × 66) so that twelve runs, 1.6 s each, fit the
# ten-minute budget; the corners still hang free and swing.
#
# Run: `python -m experiments.timestep [--quick] [--out DIR]`.

# %%
from __future__ import annotations

import matplotlib.pyplot as plt

import clothjax as cj
from experiments import _common as C

STUDY = "timestep"
FULL = {"n": 33, "hs_ms": [1, 2, 5, 10, 20, 40], "duration": 1.6, "chunk": 5,
        "integrators": ["backward_euler", "midpoint"]}
QUICK = {"n": 6, "hs_ms": [5, 20], "duration": 0.2, "chunk": 10,
         "integrators": ["backward_euler", "midpoint"]}


# %%
def main(argv=None) -> dict:
    args = C.parse_args(argv, __doc__ or STUDY)
    cfg = QUICK if args.quick else FULL
    out = C.out_dir(STUDY, args)
    params = cj.ClothParams()
    sc = C.tablecloth(cfg["n"])
    runs = {}
    for integ in cfg["integrators"]:
        solver = cj.SolverConfig(integrator=integ)
        for h in cfg["hs_ms"]:
            runs[integ, h] = C.run(sc, params, dt=h * 1e-3, duration=cfg["duration"], chunk=cfg["chunk"],
                                   solver=solver, desc=f"{integ} h={h}ms", halvings=0)

    # %% figures
    ref = runs[cfg["integrators"][0], min(cfg["hs_ms"])]
    t_mid = C.mid_swing_time(ref)
    for integ in cfg["integrators"]:
        imgs = []
        for h in cfg["hs_ms"]:
            p = out / f"mid_swing_{integ}_{h}ms.png"
            C.render_drape(p, sc, C.frame_at(runs[integ, h], t_mid), f"h = {h} ms")
            imgs.append(p)
        C.montage(out / f"mid_swing_{integ}.png", imgs, [f"h = {h} ms" for h in cfg["hs_ms"]], cols=3,
                  title=f"{integ}: pose at t = {t_mid:.2f} s", remove=True)
        C.plot_sweep(out / f"energies_{integ}.png", {f"{h} ms": runs[integ, h] for h in cfg["hs_ms"]},
                     title=f"{integ}: energies vs timestep")

    per = {integ: {str(h): {"run": runs[integ, h].summary(), **C.kinetic_decay(runs[integ, h]),
                            **C.corner_swing(runs[integ, h], sc.n)} for h in cfg["hs_ms"]}
           for integ in cfg["integrators"]}
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for integ in cfg["integrators"]:
        ok = [h for h in cfg["hs_ms"] if per[integ][str(h)]["run"]["ok"]]
        for ax, key in zip(axes, ("ke_peak", "ke_integral", "corner_overshoot")):
            ax.semilogx(ok, [per[integ][str(h)][key] for h in ok], "o-", label=integ)
            ax.set_title(key.replace("_", " "))
            ax.set_xlabel("h (ms)")
            ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("J")
    axes[1].set_ylabel("J·s")
    axes[2].set_ylabel("m")
    axes[0].legend()
    fig.suptitle("numerical damping vs timestep")
    fig.tight_layout()
    C.savefig(fig, out / "damping_vs_h.png")

    # %% numbers
    res = {"config": cfg, "t_mid_swing": t_mid, "runs": per}
    return C.finish(out, res, args, observations)


# %%
def observations(r: dict) -> str:
    f3, hs = C.fmt, r["config"]["hs_ms"]

    def cell(p, key):  # damping measures only for completed runs (failed ones are diverging)
        return f3(p[key]) if p["run"]["ok"] else "—"

    lines, ok_h = [], {}
    for integ, per in r["runs"].items():
        ok_h[integ] = [h for h in hs if per[str(h)]["run"]["ok"]]
        rows = "\n".join(
            f"| {h} | {p['run']['ok']} | {f3(p['run']['failed_t'])} {p['run']['failed_term'] or ''} | "
            f"{cell(p, 'ke_peak')} | {cell(p, 'ke_integral')} | {cell(p, 'corner_overshoot')} | "
            f"{p['run']['cg_nonconverged_steps']} | {f3(p['run']['wall_s'])} |"
            for h, p in ((h, per[str(h)]) for h in hs))
        lines.append(f"**{integ}**\n\n| h (ms) | ok | failed at (s), term | KE peak (J) | ∫KE dt (J·s) | "
                     f"corner overshoot (m) | CG non-conv. steps | wall (s) |\n"
                     f"|---|---|---|---|---|---|---|---|\n{rows}\n")
    be = r["runs"]["backward_euler"]
    h0, h1 = str(hs[0]), str(max(ok_h["backward_euler"]))
    bullets = [f"* Fixed steps fail (\"diverged\": finite but kinetic energy past 1e3 J, or non-finite) for "
               f"h ≥ {min(set(hs) - set(ok_h[i]), default='none')} ms with {i}; completed: h = "
               f"{', '.join(map(str, ok_h[i]))} ms." for i in r["runs"]]
    bullets.append(
        f"* Backward Euler's numerical damping, over the completed runs: the swing's kinetic-energy "
        f"peak falls from {f3(be[h0]['ke_peak'])} J at h = {h0} ms to {f3(be[h1]['ke_peak'])} J at "
        f"h = {h1} ms ({f3(100 * (1 - be[h1]['ke_peak'] / be[h0]['ke_peak']))} % less), and ∫KE dt from "
        f"{f3(be[h0]['ke_integral'])} to {f3(be[h1]['ke_integral'])} J·s "
        f"({f3(100 * (1 - be[h1]['ke_integral'] / be[h0]['ke_integral']))} % less).")
    mp = r["runs"].get("midpoint")
    if mp is not None and mp[h0]["run"]["ok"]:
        bullets.append(
            f"* Midpoint at h = {h0} ms: ∫KE dt = {f3(mp[h0]['ke_integral'])} J·s vs backward Euler's "
            f"{f3(be[h0]['ke_integral'])} J·s, corner overshoot {f3(mp[h0]['corner_overshoot'])} m vs "
            f"{f3(be[h0]['corner_overshoot'])} m: less dissipation, so the corners swing further. "
            + " ".join(f"At h = {h} ms midpoint's KE peak is {f3(mp[str(h)]['ke_peak'])} J against "
                       f"{f3(mp[h0]['ke_peak'])} J at {h0} ms (energy gained, not lost)."
                       for h in ok_h["midpoint"][1:] if mp[str(h)]["ke_peak"] > 1.2 * mp[h0]["ke_peak"]))
    return f"""# Timestep — observations

**Thesis (§3.2.2, Fig. 3.3):** "Large timesteps are known to introduce numerical damping,
as demonstrated here. … the damping impact can be seen in the mid-swing pose of the cloth
… and also in the energy graph."

**Ours** (33 × 33 patches, Table 3.1, {f3(r['config']['duration'])} s per run, strictly fixed
steps; poses at t = {f3(r['t_mid_swing'])} s, the kinetic-energy peak of the finest
backward-Euler run; damping measures are left blank (—) for runs that failed):

{chr(10).join(lines)}
{chr(10).join(bullets)}
"""


if __name__ == "__main__":
    main()
