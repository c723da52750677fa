"""What a posterior run writes beside the fit: ``posterior.json``, ``posterior.md`` and the
figures ``corner.png`` (MCMC samples, with the Laplace approximation's in another colour),
``marginals.png`` (each constant's MCMC marginals against the Laplace density),
``trace.png`` (walkers of the first emcee run, burn-in marked) and ``tau.png`` (the τ
estimates at every check against N/``tau_factor``). Files are written atomically."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from clothjax.atomic import write_figure, write_json, write_text  # noqa: E402

RESULT_FILES = ("posterior.h5", "posterior.json", "posterior.md")
POSTERIOR_FILES = RESULT_FILES + ("corner.png", "marginals.png", "trace.png", "tau.png")
"""What a posterior writes into its output folder (top-level names)."""


def _save(fig, path: Path) -> None:
    write_figure(path, fig, dpi=90)


def _log10_constants(z: np.ndarray, density) -> np.ndarray:
    p = len(density.names)
    v = np.exp(z[:, :p]) if density.log_coords else z[:, :p]
    return np.log10(np.clip(v, 1e-300, None))


def _laplace_log10(doc: dict, density, n: int = 20000) -> np.ndarray:
    th = np.asarray(doc["laplace"]["theta_hat"])
    cov = np.asarray(doc["laplace"]["covariance_theta"])
    draws = np.random.default_rng(0).multivariate_normal(th, cov, size=n, check_valid="ignore")
    cols = [draws[:, i] / np.log(10) if lg else np.log10(np.clip(draws[:, i], 1e-300, None))
            for i, lg in enumerate(density.fit_log)]
    return np.stack(cols, axis=1)


def figures(out: Path, doc: dict, results: dict, density) -> list[str]:
    """Write the figures; returns the names written."""
    import corner

    names = [f"log10 {n}" for n in density.names]
    mc = []
    if results["emcee"]:
        mc.append(("emcee", np.concatenate([r.samples() for r in results["emcee"]]), "C0"))
    if results["nuts"] is not None:
        mc.append(("NUTS", results["nuts"].samples(), "C2"))
    lap = _laplace_log10(doc, density)
    written = []
    if mc:
        label, z, colour = mc[0]
        x = _log10_constants(z, density)
        lo, hi = np.log10(np.asarray(density.lower)), np.log10(np.asarray(density.upper))
        span = [(max(min(a.min(), b[0]), l), min(max(a.max(), b[1]), h)) for a, b, l, h in
                zip(x.T, np.quantile(lap, [0.001, 0.999], axis=0).T, lo, hi)]   # within the prior box
        fig = corner.corner(x, labels=names, color=colour, range=span, plot_datapoints=False,
                            levels=(0.39, 0.86), smooth=1.0, bins=30, hist_kwargs={"density": True})
        corner.corner(lap, fig=fig, color="C3", range=span, plot_datapoints=False, plot_density=False,
                      levels=(0.39, 0.86), smooth=1.0, bins=30, hist_kwargs={"linestyle": "--", "density": True})
        fig.suptitle(f"{label} posterior (blue) and the fit's Laplace approximation (red, dashed): "
                     "1σ and 2σ contours", fontsize=10)
        _save(fig, out / "corner.png")
        written.append("corner.png")

        p = len(density.names)
        fig, axes = plt.subplots(1, p, figsize=(2.6 * p, 2.6), squeeze=False)
        for i, ax in enumerate(axes[0]):
            for lab, zz, col in mc:
                ax.hist(_log10_constants(zz, density)[:, i], bins=40, density=True, histtype="step", color=col,
                        label=lab)
            th, sd = doc["laplace"]["theta_hat"][i], doc["laplace"]["sd_theta"][i]
            grid = np.linspace(*np.quantile(lap[:, i], [0.0005, 0.9995]), 200)
            if density.fit_log[i]:
                pdf = np.exp(-0.5 * ((grid * np.log(10) - th) / sd) ** 2) / (sd * np.sqrt(2 * np.pi)) * np.log(10)
            else:
                c = 10 ** grid
                pdf = np.exp(-0.5 * ((c - th) / sd) ** 2) / (sd * np.sqrt(2 * np.pi)) * c * np.log(10)
            ax.plot(grid, pdf, "C3--", label="Laplace")
            ax.set_xlabel(names[i], fontsize=8)
            ax.tick_params(labelsize=7)
        axes[0, 0].legend(fontsize=7)
        fig.tight_layout()
        _save(fig, out / "marginals.png")
        written.append("marginals.png")
    if results["emcee"]:
        r = results["emcee"][0]
        D = r.chain.shape[2]
        fig, axes = plt.subplots(D, 1, figsize=(8, 1.4 * D), sharex=True, squeeze=False)
        for i, ax in enumerate(axes[:, 0]):
            ax.plot(r.chain[:, :8, i], lw=0.5, alpha=0.7)
            ax.axvline(r.burn, color="k", ls=":", lw=1)
            ax.set_ylabel(density.coordinate_names[i], fontsize=7, rotation=0, ha="right")
            ax.tick_params(labelsize=7)
        axes[-1, 0].set_xlabel("step (dotted: end of burn-in)")
        fig.tight_layout()
        _save(fig, out / "trace.png")
        written.append("trace.png")

        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        factor = doc["posterior"]["tau_factor"]
        for k, run in enumerate(results["emcee"]):
            h = run.tau_history
            if not h:
                continue
            n = np.array([a for a, _ in h])
            tau = np.array([b for _, b in h])
            for i in range(tau.shape[1]):
                ax.plot(n, tau[:, i], color=f"C{i}", lw=1, ls="-" if k == 0 else "--",
                        label=density.coordinate_names[i] if k == 0 else None)
            ax.plot(n, n / factor, "k:", lw=1, label=f"N/{factor:g}" if k == 0 else None)
        ax.set_xlabel("steps N")
        ax.set_ylabel("τ estimate (steps)")
        ax.legend(fontsize=6, ncol=2)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        _save(fig, out / "tau.png")
        written.append("tau.png")
    return written


def _g(v) -> str:
    return "n/a" if v is None else f"{v:.4g}"


def markdown(doc: dict, written: list[str]) -> str:
    """``posterior.md``."""
    lines = [f"# Posterior: {doc['name']}", ""]
    post = doc["posterior"]
    lines.append(f"Prior {post['prior'].replace('_', '-')} within the bounds; noise scale {post['noise']}; "
                 f"emcee coordinates: {post['parameterisation']}; {doc['n_residuals']} residuals.")
    lines.append("")
    if "sampler" in doc:
        lines.append(f"**Sampler: {doc['sampler']['used']}.** {doc['sampler']['why']}")
        lines.append("")
    for sampler in ("emcee", "nuts"):
        if sampler not in doc:
            continue
        s = doc[sampler]
        lines.append(f"## {sampler}")
        lines.append("")
        if sampler == "emcee":
            for k, r in enumerate(s["runs"]):
                lines.append(f"* run {k + 1}: {r['iterations']} steps × {r['walkers']} walkers, acceptance "
                             f"{r['acceptance']:.2f}, burn-in {r['burn_in']}, thin {r['thin']}, {r['seconds']:.0f} s; "
                             f"{r['reason']}")
            lines.append(f"* R̂ over {s['rhat_over']}.")
        else:
            lines.append(f"* {s['chains']} chains × {s['warmup']} warm-up + {s['samples']} transitions, acceptance "
                         f"{s['acceptance']:.2f}, {s['gradient_evaluations_per_transition']:.1f} gradient evaluations "
                         f"per transition, tree depth {s['tree_depth_mean']:.1f} (max {s['tree_depth_max']}), "
                         f"{s['divergent']} divergent after warm-up ({100 * (s['divergent_fraction'] or 0):.2g} %; "
                         f"{s['divergent_warmup']} in warm-up), step size "
                         f"{' / '.join(f'{v:.3g}' for v in s['step_size'])}; {s['warmup_seconds']:.0f} + "
                         f"{s['sampling_seconds']:.0f} s (+ {s['compile_seconds']:.0f} s compiling)")
            lines.append(f"* {s['reason']}")
        lines.append(f"* min bulk ESS {s['min_ess_bulk']:.0f}, **{_g(s['ess_per_second'])} effective samples/s**")
        lines.append("")
        lines.append("| constant | mean | sd | 5 % | 50 % | 95 % | Laplace 5 / 50 / 95 % | sd ratio MCMC/Laplace |")
        lines.append("|---|---|---|---|---|---|---|---|")
        for n, q in s["summary"].items():
            lap = s["laplace"].get(n)
            lq = " / ".join(_g(v) for v in lap["laplace_q05_q50_q95"]) if lap else "—"
            ratio = _g(lap["sd_ratio_mcmc_over_laplace"]) if lap else "—"
            lines.append(f"| {n} | {_g(q['mean'])} | {_g(q['sd'])} | {_g(q['q05'])} | {_g(q['q50'])} | "
                         f"{_g(q['q95'])} | {lq} | {ratio} |")
        lines.append("")
        lines += [f"* note: {t}" for q in s["summary"].values() for t in q.get("notes", [])]
        lines.append("| coordinate | " + ("τ (run 1) | " if sampler == "emcee" else "") + "bulk ESS | tail ESS | R̂ |")
        lines.append("|---|" + ("---|" if sampler == "emcee" else "") + "---|---|---|")
        for c in doc["coordinates"]:
            a = s["runs"][0]["arviz"][c] if sampler == "emcee" else s["arviz"][c]
            tau = f"{s['runs'][0]['tau'][c]:.3g} | " if sampler == "emcee" else ""
            lines.append(f"| {c} | {tau}{s['ess_bulk'][c]:.0f} | {a['ess_tail']:.0f} | {s['rhat'][c]:.4f} |")
        lines.append("")
    if "emcee" in doc and "nuts" in doc:
        lines.append(f"**Effective samples per second:** emcee {_g(doc['emcee']['ess_per_second'])}, "
                     f"NUTS {_g(doc['nuts']['ess_per_second'])} (minimum bulk ESS over coordinates, sampling time "
                     "with burn-in / warm-up, compilation excluded).")
        lines.append("")
    for f in written:
        lines.append(f"![{f}]({f})")
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, doc: dict, results: dict, density, free) -> None:
    written = figures(out, doc, results, density)
    doc["figures"] = written
    write_json(out / "posterior.json", doc, indent=2)
    write_text(out / "posterior.md", markdown(doc, written))


def print_summary(doc: dict, out: Path) -> None:
    """Print the sampler used and why, each sampler's stopping-rule outcome, ESS per second and
    90 % intervals."""
    if "sampler" in doc:
        print(f"sampler: {doc['sampler']['used']}. {doc['sampler']['why']}")
    for sampler in ("emcee", "nuts"):
        if sampler not in doc:
            continue
        s = doc[sampler]
        state = (" (stopping rule met)" if s["converged"] else
                 " (WARNING: stopping rule NOT met" + (")" if sampler == "nuts" else " in every run)"))
        print(f"{sampler}{state}: min bulk ESS {s['min_ess_bulk']:.0f} in {s['seconds']:.0f} s "
              f"({s['ess_per_second']:.3g} /s)")
        for name, q in s["summary"].items():
            print(f"  {name:12s} {q['q50']:.5g}  (90 %: {q['q05']:.4g} .. {q['q95']:.4g})")
    print(f"wrote {out}/" + ", ".join(RESULT_FILES) + ", figures")
