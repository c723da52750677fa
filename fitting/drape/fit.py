"""Fit a fabric's constants to its drapes: shared constants, each drop its own equilibrium.

The unknowns are θ = ln(k/ρ) of the free constants (a static drape fixes stiffness relative to
weight only; ρ is the user's), and, for silhouette fits, each drop's rotation ψ about the vertical.
Each drop's state is its static equilibrium x*(θ) (:func:`clothjax.static.solve_static`, started
from the measured drape, or from a fold guess built from the silhouette, then from the previous
equilibrium moved by its first-order prediction; where that one's node count is not the measured
drape's, or it is further from it than ``sigma_geometry``, solved again from the measured drape and
the closer of the two kept). Residuals, stacked over drops:

* geometry: (x*_i − x_i^meas)/σ_g at every hanging vertex i (the drape's own (u,v) is the rest
  shape, so a vertex is its (u,v));
* silhouette: (ρ_sim(φ_k − ψ) − ρ_meas(φ_k))/σ_s over the profile bins (:mod:`.silhouette`), or,
  with ``silhouette_residual: sorted``, the two profiles' sorted values against each other (the
  distribution of radii, blind to where the folds are and to ψ);
* prior: (θ_j − θ_j⁰)/(ln 10 · sd_j) for every constant.

Their Jacobian is ∂r/∂x · dx*/dθ with dx*/dθ by the implicit function theorem
(:func:`clothjax.static.equilibrium_jacobian`): no rollout. Levenberg–Marquardt steps; the
Laplace covariance s²(JᵀJ)⁻¹ (s² = χ²/(n − p), the residuals' own scale) gives each constant's
interval, for the held constants too (the information the drapes hold on them, with their
prior): a constant is *determined* when its 95 % interval spans less than a factor of 2 (as
elsewhere in ``fitting``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

import clothjax as cj
from clothjax.errors import InputError
from clothjax.static import equilibrium_jacobian, solve_static

from .config import CONSTANTS, DrapeConfig
from .silhouette import Camera, bin_angles, estimate_rotation, measured_profile, simulated_profile
from .specimen import (boundary_loop, count_nodes, drape_coefficient, fold_guess, hem_profile,
                       held_vertices)


@dataclass
class Drop:
    """One drop: its model, measurements and current state (positions m, rotation rad)."""

    name: str
    specimen: str
    model: object
    faces: np.ndarray
    hem: np.ndarray
    free: np.ndarray                   # hanging vertices (bool)
    x_meas: np.ndarray | None          # (n_vert, 3) m, or None
    profile: np.ndarray | None         # (bins,) px, or None
    x: np.ndarray                      # current equilibrium (or start)
    psi: float = 0.0
    status: dict = field(default_factory=dict)
    nodes_measured: int | None = None  # of the measured mesh's hem, or of the silhouette


_MODELS: dict = {}


def _model(uv, faces, disc_radius):
    key = (uv.tobytes(), faces.tobytes(), disc_radius)
    if key not in _MODELS:
        mesh = cj.mesh_from_arrays(uv, faces, name="drape")
        held = held_vertices(uv, disc_radius)
        if len(held) == 0:
            raise InputError(f"no vertex lies within the support disc's radius {disc_radius} m")
        _MODELS[key] = (cj.make_model(mesh, pins=held, coarse_aggregates=0), held)
    return _MODELS[key]


def make_drop(name, specimen, uv, faces, cfg: DrapeConfig, camera: Camera, x_meas=None, mask=None) -> Drop:
    """A :class:`Drop` from a template ``(uv, faces)``, a measured drape and/or a silhouette mask."""
    model, held = _model(np.asarray(uv, float), np.asarray(faces), cfg.disc_radius)
    hem = boundary_loop(faces, len(uv))
    free = np.ones(len(uv), bool)
    free[held] = False
    profile = None if mask is None else measured_profile(mask, camera, cfg.fit.profile_bins)
    if x_meas is not None:
        x0 = np.array(x_meas, float)
    else:
        x0 = guess_from_profile(uv, profile, camera, cfg.disc_radius)
    x0[held, :2], x0[held, 2] = np.asarray(uv)[held], 0.0
    psi = 0.0
    if profile is not None and x_meas is not None:
        phi = jnp.asarray(bin_angles(len(profile)))
        psi = estimate_rotation(np.asarray(simulated_profile(jnp.asarray(x0), hem, camera, phi)), profile)
    nodes = count_nodes(hem_profile(x_meas, hem)) if x_meas is not None else count_nodes(profile)
    return Drop(name=name, specimen=specimen, model=model, faces=np.asarray(faces), hem=hem, free=free,
                x_meas=None if x_meas is None else np.asarray(x_meas, float), profile=profile, x=x0, psi=psi,
                nodes_measured=nodes)


def guess_from_profile(uv, profile, camera: Camera, disc_radius: float) -> np.ndarray:
    """A start shaped like a silhouette: each radial line of the hanging part, length L = R − R_d,
    straight from the disc's edge to the hem point whose projection meets the measured profile
    (horizontal reach e(φ), drop √(L² − e²), solved with the perspective by fixed point)."""
    uv = np.asarray(uv, float)
    r = np.hypot(*uv.T)
    L = r.max() - disc_radius
    phi = np.arctan2(uv[:, 1], uv[:, 0])
    bins = bin_angles(len(profile))
    rho = np.interp(phi, bins, profile, period=2 * np.pi)
    z = np.zeros_like(rho)
    for _ in range(5):
        reach = np.clip(rho * (camera.height - z) / camera.focal - disc_radius, 0.05 * L, 0.98 * L)
        z = -np.sqrt(L**2 - reach**2)
    s = np.clip(r - disc_radius, 0, None) / L
    rad = np.minimum(r, disc_radius) + s * reach
    return np.stack([rad * np.cos(phi), rad * np.sin(phi), s * z], axis=1)


def params_of(theta: dict, density: float) -> cj.ClothParams:
    """ClothParams at θ = {name: ln(k/ρ)} and density ρ (kg/m²)."""
    return cj.ClothParams(density=density, **{k: density * math.exp(v) for k, v in theta.items()})


def _silhouette_terms(drop: Drop, camera: Camera, sigma, sorted_=False):
    """Residual (bins,), ∂r/∂x (bins, n_vert·3) and ∂r/∂ψ (bins,) of a drop's silhouette; with
    ``sorted_``, of its sorted profile (the distribution of radii), where ψ has no part."""
    phi = jnp.asarray(bin_angles(len(drop.profile)))

    def r(x, psi):
        return (simulated_profile(x, drop.hem, camera, phi - psi) - drop.profile) / sigma

    if sorted_:
        target = jnp.sort(jnp.asarray(drop.profile))
        r = lambda x, psi: (jnp.sort(simulated_profile(x, drop.hem, camera, phi)) - target) / sigma
    x = jnp.asarray(drop.x)
    val = r(x, drop.psi)
    jx = jax.jacrev(r, argnums=0)(x, drop.psi).reshape(len(phi), -1)
    jpsi = jax.jacfwd(r, argnums=1)(x, jnp.asarray(drop.psi))
    return np.asarray(val), np.asarray(jx), np.asarray(jpsi)


def _evaluate(drops, theta, cfg: DrapeConfig, camera, mode, names, log=None):
    """Solve every drop at θ; residuals, Jacobian wrt [θ_free…, ψ_d…] and wrt every constant."""
    params = params_of(theta, cfg.density)
    sorted_ = cfg.fit.silhouette_residual == "sorted"
    rows, jac_all = [], []
    n_psi = sum(d.profile is not None for d in drops) if mode == "silhouette" and not sorted_ else 0
    ipsi = 0
    for d in drops:
        t0 = time.time()
        warm = bool(d.status)
        res = solve_static(d.model, params, d.x, max_iter=cfg_max_newton(d), stability=True)
        if warm and d.x_meas is not None and (count_nodes(hem_profile(res.x, d.hem)) != d.nodes_measured
                                              or _rms(res.x, d) > cfg.fit.sigma_geometry):
            # the warm start has left the measured fold pattern (another node count, or further from
            # the measurement than the drops' own spread): solve again from the measurement
            again = solve_static(d.model, params, _held_as_disc(d), max_iter=250, stability=True)
            if again.converged and _rms(again.x, d) < _rms(res.x, d):
                res = again
        if log is not None:
            log(f"    {d.name}: Newton {res.reason} in {res.iterations} iterations, "
                f"|f|max/weight {res.force_residual / res.weight:.2g}, λmin {res.min_eigenvalue:.2g}, "
                f"{time.time() - t0:.1f} s")
        d.x = res.x
        d.status = dict(converged=res.converged, reason=res.reason, iterations=res.iterations,
                        force_residual_over_weight=res.force_residual / res.weight,
                        min_eigenvalue=res.min_eigenvalue, saddle_escapes=res.saddle_escapes)
        dx = equilibrium_jacobian(d.model, params, res.x, wrt=CONSTANTS) * np.array(
            [float(getattr(params, k)) for k in CONSTANTS])  # per unit of ln k
        d.dx = dx
        if mode == "geometry":
            r = ((res.x - d.x_meas)[d.free] / cfg.fit.sigma_geometry).reshape(-1)
            J = (dx[d.free] / cfg.fit.sigma_geometry).reshape(-1, len(CONSTANTS))
            jpsi = np.zeros((len(r), n_psi))
        else:
            r, jx, jp = _silhouette_terms(d, camera, cfg.fit.sigma_silhouette, sorted_)
            J = jx @ dx.reshape(-1, len(CONSTANTS))
            jpsi = np.zeros((len(r), n_psi))
            if n_psi:
                jpsi[:, ipsi] = jp
                ipsi += 1
        rows.append(r)
        jac_all.append(np.concatenate([J, jpsi], axis=1))
    r = np.concatenate(rows)
    J = np.concatenate(jac_all)
    _row_counts[:] = [len(x) for x in rows]
    return r, J


_row_counts: list[int] = []   # residual rows per drop of the last evaluation


def _rms(x, d: Drop) -> float:
    return float(np.sqrt(np.mean(np.sum((x - d.x_meas)[d.free] ** 2, axis=1))))


def _held_as_disc(d: Drop) -> np.ndarray:
    """The measured drape with the held vertices exactly on the disc (the start of a first solve)."""
    x = d.x_meas.copy()
    x[~d.free] = d.x[~d.free]
    return x


def cfg_max_newton(drop) -> int:
    """Newton iterations for a drop: many from a measured start, fewer once warm."""
    return 250 if not drop.status else 120


def fit(drops: list[Drop], cfg: DrapeConfig, camera: Camera, mode: str, log=print, theta0: dict | None = None) -> dict:
    """Levenberg–Marquardt on θ (free constants) and, for ``mode="silhouette"``, each drop's ψ,
    from ``theta0`` (ln(k/ρ) by name; default the configuration's start).

    Returns the fit's record: constants (k/ρ and k at ρ, with 95 % intervals and a verdict),
    per-drop figures and solver status, iterations and timing."""
    t0 = time.time()
    names = list(cfg.fit.free)
    start = {k: math.log(cfg.fit.start[k] / cfg.density) for k in CONSTANTS}
    prior_sd = {k: cfg.fit.prior_sd_log10[k] * math.log(10) for k in CONSTANTS}
    theta = dict(start if theta0 is None else theta0)
    if mode == "silhouette":
        drops = [d for d in drops if d.profile is not None]
    else:
        drops = [d for d in drops if d.x_meas is not None]
    if not drops:
        raise InputError(f"drape fit '{mode}': no drop has the data it needs")
    free_idx = [CONSTANTS.index(k) for k in names]
    n_psi = len(drops) if mode == "silhouette" and cfg.fit.silhouette_residual == "profile" else 0

    def full(r, J, theta):
        pr = np.array([(theta[k] - start[k]) / prior_sd[k] for k in CONSTANTS])
        Jp = np.zeros((len(CONSTANTS), J.shape[1]))
        Jp[:, :len(CONSTANTS)] = np.diag([1 / prior_sd[k] for k in CONSTANTS])
        return np.concatenate([r, pr]), np.concatenate([J, Jp])

    r, J = full(*_evaluate(drops, theta, cfg, camera, mode, names, log), theta)
    cost = 0.5 * r @ r
    lam, history = 1e-3, [cost]
    cols = free_idx + list(range(len(CONSTANTS), len(CONSTANTS) + n_psi))
    for it in range(cfg.fit.max_iterations):
        Jf = J[:, cols]
        A = Jf.T @ Jf
        gvec = Jf.T @ r
        accepted = False
        for _ in range(6):
            delta = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), gvec)
            new = dict(theta)
            for j, k in enumerate(names):
                new[k] = theta[k] + float(np.clip(delta[j], -1.5, 1.5))
            saved = [(d.x.copy(), d.psi, d.status) for d in drops]
            for i, d in enumerate(drops):
                step = np.array([new[k] - theta[k] for k in CONSTANTS])
                d.x = d.x + d.dx @ step
                d.x[~d.free] = saved[i][0][~d.free]
                if n_psi:
                    d.psi = saved[i][1] + float(delta[len(names) + i])
            r_new, J_new = full(*_evaluate(drops, new, cfg, camera, mode, names, log), new)
            c_new = 0.5 * r_new @ r_new
            if c_new < cost:
                accepted = True
                theta, r, J, cost = new, r_new, J_new, c_new
                lam = max(lam / 3, 1e-6)
                break
            for d, (x, psi, st) in zip(drops, saved):
                d.x, d.psi, d.status = x, psi, st
            lam *= 4
        history.append(cost)
        log(f"  {mode} iteration {it + 1}: cost {cost:.6g}, "
            + ", ".join(f"{k}/rho={math.exp(theta[k]):.4g}" for k in names))
        if not accepted or abs(history[-2] - cost) < 1e-4 * max(cost, 1e-300):
            break
    # Laplace covariance over every constant (held ones conditioned on the rest) and the ψ's.
    n, p = len(r) - len(CONSTANTS), len(cols)
    s2 = max(2 * cost / max(n - p, 1), 1e-300)
    allcols = list(range(len(CONSTANTS))) + list(range(len(CONSTANTS), len(CONSTANTS) + n_psi))
    from scipy.linalg import pinvh
    cov = s2 * pinvh(J[:, allcols].T @ J[:, allcols])
    constants = {}
    for j, k in enumerate(CONSTANTS):
        sd = float(np.sqrt(max(cov[j, j], 0.0)))
        ratio = math.exp(theta[k])
        constants[k] = dict(
            fitted=k in names, per_density=ratio, at_density=ratio * cfg.density,
            interval95_per_density=[ratio * math.exp(-1.96 * sd), ratio * math.exp(1.96 * sd)],
            sd_log10=sd / math.log(10), prior_sd_log10=cfg.fit.prior_sd_log10[k],
            determined=bool(math.exp(2 * 1.96 * sd) < 2.0))
    per_drop = [drop_figures(d, camera, mode) for d in drops]
    # Each specimen alone, linearised: one Gauss–Newton step from the joint θ on that specimen's
    # residuals (and the prior), the free constants only.
    by_specimen, row = {}, 0
    for d, nr in zip(drops, _row_counts):
        by_specimen.setdefault(d.specimen, []).append((row, row + nr))
        row += nr
    specimen_fits = {}
    for s, spans in by_specimen.items():
        idx = np.concatenate([np.arange(a, b) for a, b in spans] + [np.arange(n, n + len(CONSTANTS))])
        Js, rs = J[idx][:, cols], r[idx]
        step = -np.linalg.lstsq(Js, rs, rcond=None)[0]
        specimen_fits[s] = {k: math.exp(theta[k] + float(step[j])) for j, k in enumerate(names)}
    return dict(mode=mode, drops=[d.name for d in drops], constants=constants, density=cfg.density,
                cost_history=history, residual_scale=math.sqrt(s2) * (
                    cfg.fit.sigma_geometry if mode == "geometry" else cfg.fit.sigma_silhouette),
                residual_scale_units="m" if mode == "geometry" else "px",
                per_drop=per_drop, per_specimen=specimen_fits, seconds=time.time() - t0)


def drop_figures(d: Drop, camera: Camera, mode: str) -> dict:
    """DC and node count of a drop, measured and fitted, and its solver status."""
    out = dict(name=d.name, specimen=d.specimen, solver=dict(d.status), psi_deg=math.degrees(d.psi))
    out["dc_fitted"] = drape_coefficient(d.x, d.faces)
    out["nodes_fitted"] = count_nodes(hem_profile(d.x, d.hem))
    if d.x_meas is not None:
        out["dc_measured"] = drape_coefficient(d.x_meas, d.faces)
        out["nodes_measured"] = count_nodes(hem_profile(d.x_meas, d.hem))
        out["rms_to_measured_m"] = float(np.sqrt(np.mean(np.sum((d.x - d.x_meas)[d.free] ** 2, axis=1))))
    if d.profile is not None:
        out["nodes_silhouette"] = count_nodes(d.profile)
        phi = jnp.asarray(bin_angles(len(d.profile)))
        sim = np.asarray(simulated_profile(jnp.asarray(d.x), d.hem, camera, phi - d.psi))
        out["profile_rms_px"] = float(np.sqrt(np.mean((sim - d.profile) ** 2)))
    meas_nodes = out.get("nodes_measured", out.get("nodes_silhouette"))
    out["same_branch"] = bool(out["nodes_fitted"] == meas_nodes)
    return out
