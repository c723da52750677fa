"""The drape fit's report: ``fit.json`` (strict JSON) and ``report.md`` with a profile figure."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from clothjax.atomic import write_figure, write_json, write_text


def spread(per_specimen: dict, name: str) -> dict:
    """Mean and sd across specimens of k/ρ for constant ``name`` (``{specimen: {name: k/ρ}}``)."""
    vals = [v[name] for v in per_specimen.values()]
    return dict(mean=float(np.mean(vals)), sd=float(np.std(vals, ddof=1)) if len(vals) > 1 else float("nan"),
                values=vals)


def _constants_table(fit: dict) -> list[str]:
    lines = ["| constant | fitted | k/ρ | 95 % interval of k/ρ | k at ρ | sd log10 (prior) | determined |",
             "|---|---|---|---|---|---|---|"]
    for k, c in fit["constants"].items():
        lo, hi = c["interval95_per_density"]
        lines.append(f"| {k} | {'yes' if c['fitted'] else 'held'} | {c['per_density']:.4g} | "
                     f"{lo:.4g} – {hi:.4g} | {c['at_density']:.4g} | {c['sd_log10']:.3g} ({c['prior_sd_log10']:.3g}) | "
                     f"{'yes' if c['determined'] else 'no'} |")
    return lines


def _drops_table(fit: dict) -> list[str]:
    lines = ["| drop | DC measured | DC fitted | nodes measured (mesh / silhouette) | nodes fitted | "
             "same branch | rms to mesh, mm | profile rms, px | ψ, deg | Newton |", "|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda v, fmt: "—" if v is None else format(v, fmt)
    for d in fit["per_drop"]:
        s = d["solver"]
        lines.append(
            f"| {d['name']} | {f(d.get('dc_measured'), '.3f')} | {d['dc_fitted']:.3f} | "
            f"{d.get('nodes_measured', '—')} / {d.get('nodes_silhouette', '—')} | {d['nodes_fitted']} | "
            f"{'yes' if d['same_branch'] else '**no**'} | {f(None if 'rms_to_measured_m' not in d else 1e3 * d['rms_to_measured_m'], '.1f')} | "
            f"{f(d.get('profile_rms_px'), '.2f')} | {d['psi_deg']:.1f} | {s.get('reason')}, {s.get('iterations')} it, "
            f"λmin {s.get('min_eigenvalue', float('nan')):.2g} |")
    return lines


def profile_figure(path, drops, camera):
    """Measured and fitted silhouette profiles ρ(φ) of up to six drops."""
    import jax.numpy as jnp
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .silhouette import bin_angles, simulated_profile

    shown = [d for d in drops if d.profile is not None][:6]
    if not shown:
        return False
    fig, axes = plt.subplots(len(shown), 1, figsize=(7, 1.8 * len(shown)), squeeze=False)
    for ax, d in zip(axes[:, 0], shown):
        phi = bin_angles(len(d.profile))
        ax.plot(np.degrees(phi), d.profile, "k-", lw=1, label="silhouette")
        ax.plot(np.degrees(phi), np.asarray(simulated_profile(jnp.asarray(d.x), d.hem, camera, jnp.asarray(phi) - d.psi)),
                "r-", lw=1, label="equilibrium")
        ax.set_ylabel("ρ, px")
        ax.set_title(d.name, fontsize=8)
    axes[0, 0].legend(fontsize=7)
    axes[-1, 0].set_xlabel("φ, deg")
    fig.tight_layout()
    write_figure(path, fig)
    plt.close(fig)
    return True


def write_report(out: Path, doc: dict) -> None:
    """``fit.json`` and ``report.md`` under ``out``."""
    write_json(out / "fit.json", doc)
    L = [f"# Drape fit: {doc['name']}", "",
         f"Density ρ = {doc['density']} kg/m² (given: a static drape fixes k/ρ, not k). "
         f"{doc['n_drops']} drops of {doc['n_specimens']} specimens; support disc radius {doc['disc_radius']} m held.",
         "", "k_bend is per interior edge of this mesh (N·m; E = k/2·θ²), stretch and shear per unit area (N/m).",
         "Intervals: Laplace, s²(JᵀJ)⁻¹ with s² the residuals' own scale; the residuals of one drape are",
         "correlated (a fold moves as a whole), so they are optimistic: the spread across specimens is the",
         "honest figure. *determined*: the 95 % interval spans less than a factor of 2.", ""]
    for fit in doc["fits"]:
        L += [f"## {fit['mode']} fit (all drops jointly)", "",
              f"Residual scale {fit['residual_scale']:.3g} {fit['residual_scale_units']}; {len(fit['cost_history']) - 1} "
              f"iterations, {fit['seconds']:.0f} s.", ""]
        L += _constants_table(fit) + [""] + _drops_table(fit) + [""]
    if doc.get("per_specimen"):
        L += ["## Spread across specimens", "",
              "Each specimen alone, linearised: one Gauss–Newton step from the joint geometry fit on that",
              "specimen's residuals and the prior.", "",
              "| constant | mean k/ρ | sd | per specimen |", "|---|---|---|---|"]
        for k, s in doc["spread"].items():
            L.append(f"| {k} | {s['mean']:.4g} | {s['sd']:.3g} | " + ", ".join(f"{v:.4g}" for v in s["values"]) + " |")
        L.append("")
    if doc.get("figure"):
        L += [f"![profiles]({doc['figure']})", ""]
    write_text(out / "report.md", "\n".join(L))
