"""The least-squares problem of a fit: free constants θ → whitened residuals r(θ).

θ holds the free ``ClothParams`` fields (their logs, by default) and, optionally, the capture's
calibration nuisances (scale error and offset, :meth:`Problem.to_sim_frame`) and the
coefficients (mm) of the smooth initial-position correction (:mod:`fitting.model.parameters`).
``residuals(θ, window)`` runs
the rollout (:func:`clothjax.simulate`) over the first ``window`` fitted frames and returns,
per term and observation, the error divided by that term's noise scale σ and scaled by
√weight:

* features: Σ_a w_a x_a(t_k) − xyz, the simulated position of each verified feature's
  (u,v) (:mod:`fitting.model.observe`) minus its captured position;
* dense: the same for pixels of the dense (u,v)/points maps, sampled on a (u,v) lattice;
* geometry: p − q(p), the offset of each sampled captured point from the simulated surface,
  with no use of (u,v) (:mod:`fitting.model.geometry`).

A robust loss ρ (Huber or Cauchy) rescales each observation's 3-vector r to
r·√(2ρ(|r|))/|r|, so ½‖r‖² = ρ(|r|) (the square-rooted form Gauss–Newton methods use).
Observations of frames outside the window are zero, and so cost nothing; a rollout that
fails (non-finite, or a broken-down solve) returns :data:`FAILED_RESIDUAL` everywhere,
so an optimiser rejects the step that led there.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

import clothjax as cj

from fitting.config import FitConfig
from fitting.model.geometry import surface_offsets
from fitting.model.observe import barycentric, observe
from fitting.model.parameters import FreeParameters
from fitting.model.scene import Scene

FAILED_RESIDUAL = 1e4
"""Residual (in σ units) of every observation when the rollout fails."""

TERMS = ("features", "dense", "geometry")


class Observations(eqx.Module):
    """A flat list of point observations over frames: ``frame`` (m,) rollout frame,
    ``ordinal`` (m,) 0-based fitted frame, ``vertices``/``weights`` (m, 3) barycentric,
    ``target`` (m, 3) captured xyz, m, and ``uv`` (m, 2) their (u,v), m."""

    frame: Int[Array, " m"]
    ordinal: Int[Array, " m"]
    vertices: Int[Array, "m 3"]
    weights: Float[Array, "m 3"]
    target: Float[Array, "m 3"]
    uv: Float[Array, "m 2"]


class PointSets(eqx.Module):
    """Per fitted frame, padded: ``points`` (K, P, 3) captured xyz, m, and ``valid`` (K, P)."""

    points: Float[Array, "K P 3"]
    valid: Float[Array, "K P"]


class Problem(eqx.Module):
    """Arrays and static structure of ``residuals``; see the module docstring."""

    model: cj.ClothModel
    params: cj.ClothParams
    x0: Float[Array, "n 3"]
    v0: Float[Array, "n 3"]
    t0: Float[Array, ""]
    control: cj.Control | None
    dt: Float[Array, ""]
    frame_index: Int[Array, " K"]
    features: Observations
    dense: Observations
    geometry: PointSets
    term_scale: Float[Array, " 3"]
    robust_scale: Float[Array, " 3"]
    correction_basis: Float[Array, "n B"] | None
    calibration_centre: Float[Array, " 3"]
    recalibrated: Float[Array, " n"]
    names: tuple[str, ...] = eqx.field(static=True)
    log: tuple[bool, ...] = eqx.field(static=True)
    n_frames: int = eqx.field(static=True)
    substeps: int = eqx.field(static=True)
    solver: cj.SolverConfig = eqx.field(static=True)
    robust: str = eqx.field(static=True)
    use: tuple[bool, bool, bool] = eqx.field(static=True)
    n_calibration: int = eqx.field(static=True, default=0)

    @property
    def n_residuals(self) -> int:
        """Length of r(θ)."""
        n = 0
        if self.use[0]:
            n += 3 * self.features.frame.shape[0]
        if self.use[1]:
            n += 3 * self.dense.frame.shape[0]
        if self.use[2]:
            n += 3 * self.geometry.valid.size
        return n

    def residual_frames(self) -> np.ndarray:
        """(N,) the fitted-frame ordinal of every component of r(θ), in r's order: the blocks
        within which capture errors are correlated (one frame's stereo and (u,v) map)."""
        parts = []
        for i, term in enumerate(TERMS):
            if not self.use[i]:
                continue
            if term == "geometry":
                K, P = self.geometry.valid.shape
                parts.append(np.repeat(np.arange(K), P * 3))
            else:
                parts.append(np.repeat(np.asarray(getattr(self, term).ordinal), 3))
        return np.concatenate(parts) if parts else np.zeros(0, int)

    def cloth_params(self, theta) -> cj.ClothParams:
        vals = {n: (jnp.exp(theta[i]) if lg else theta[i]) for i, (n, lg) in enumerate(zip(self.names, self.log))}
        return self.params.replace(**vals) if vals else self.params

    def to_sim_frame(self, points, theta):
        """Captured points (…, 3) m mapped into the simulation's frame by the capture-calibration
        nuisances of θ: (p − c − t)/(1 + ε) + c, with ε = θ_s·10⁻³ the capture's scale error,
        t = θ_t·10⁻³ m its offset, and c (3,) a fixed centre (the placed cloth's centroid), so
        that a capture shrunk by ε is not read as stiffness. The identity without nuisances."""
        if not self.n_calibration:
            return points
        k = len(self.names)
        eps, t = theta[k] * 1e-3, theta[k + 1:k + 4] * 1e-3
        return (points - self.calibration_centre - t) / (1.0 + eps) + self.calibration_centre

    def initial_state(self, theta) -> cj.State:
        x0 = self.x0
        if self.n_calibration:                   # the placed state is a capture too (not the handles it follows)
            w = self.recalibrated[:, None]
            x0 = w * self.to_sim_frame(x0, theta) + (1.0 - w) * x0
        if self.correction_basis is not None:
            c = theta[len(self.names) + self.n_calibration:].reshape(-1, 3) * 1e-3
            x0 = x0 + self.correction_basis @ c
        return cj.initial_state(self.model, x=x0, v=self.v0, t=self.t0)

    def rollout(self, theta, window=None) -> cj.Rollout:
        """The rollout at θ over the first ``window`` fitted frames (all if None)."""
        active = None if window is None else self.frame_index[jnp.clip(window, 1, self.frame_index.shape[0]) - 1] + 1
        return cj.simulate(self.model, self.cloth_params(theta), self.initial_state(theta), self.control,
                           dt=self.dt, n_frames=self.n_frames, substeps=self.substeps, solver=self.solver,
                           active_frames=active, throw=False)

    def errors(self, xs: Float[Array, "F n 3"], theta=None) -> dict[str, Float[Array, "m 3"]]:
        """Unweighted error vectors (m) of the used terms' observations for rollout frames ``xs``
        (geometry: (K, P, 3), padded), the captured points taken into the simulation's frame by
        θ's calibration nuisances (:meth:`to_sim_frame`; none if ``theta`` is None)."""
        out = {}
        cal = (lambda p: p) if theta is None else (lambda p: self.to_sim_frame(p, theta))
        for term, obs, used in (("features", self.features, self.use[0]), ("dense", self.dense, self.use[1])):
            if used:
                sim = observe(xs.reshape(-1, 3), obs.frame[:, None] * xs.shape[1] + obs.vertices, obs.weights)
                out[term] = sim - cal(obs.target)
        if self.use[2]:
            frames = xs[self.frame_index]
            faces = self.model.mesh.faces
            out["geometry"] = jax.lax.map(lambda a: surface_offsets(a[0], a[1], faces),
                                          (cal(self.geometry.points), frames))
        return out

    def residuals(self, theta, window=None) -> Float[Array, " N"]:
        """Whitened residuals r(θ) (see the module docstring), observations of frames outside
        the window zero."""
        return self.residuals_and_rollout(theta, window)[0]

    def residuals_and_rollout(self, theta, window=None) -> tuple[Float[Array, " N"], cj.Rollout]:
        """r(θ) and the rollout it came from."""
        out = self.rollout(theta, window)
        errs = self.errors(out.x, theta)
        w = self.frame_index.shape[0] if window is None else window
        parts = []
        for i, term in enumerate(TERMS):
            if not self.use[i]:
                continue
            r = errs[term] * 1e3 * self.term_scale[i]                      # σ units × √weight
            if term == "geometry":
                mask = self.geometry.valid * (jnp.arange(self.geometry.valid.shape[0])[:, None] < w)
                r = (r * mask[..., None]).reshape(-1, 3)
            else:
                obs = getattr(self, term)
                r = r * (obs.ordinal < w)[:, None]
            parts.append(_robust(r, self.robust, self.robust_scale[i]).reshape(-1))
        r = jnp.concatenate(parts)
        ok = out.result == cj.SUCCESS
        return jnp.where(ok, r, FAILED_RESIDUAL), out


def _robust(r, kind: str, c):
    """Rescale each row (a point's 3-vector, σ units) so that ½|r̃|² = ρ(|r|)."""
    if kind == "none":
        return r
    s2 = jnp.sum(r * r, axis=-1)
    small = s2 < 1e-12 * c * c
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    if kind == "huber":
        rho = jnp.where(s <= c, 0.5 * s * s, c * (s - 0.5 * c))
    else:
        rho = 0.5 * c * c * jnp.log1p(s * s / (c * c))
    f = jnp.where(small, 1.0, jnp.sqrt(2.0 * rho) / s)
    return r * f[:, None]


def _lattice_sample(uv: np.ndarray, spacing: float, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most one sample per ``spacing`` cell of (u,v), at most ``max_points``."""
    if len(uv) == 0:
        return np.zeros(0, int)
    cell = np.floor(uv / spacing).astype(np.int64)
    order = rng.permutation(len(uv))
    _, first = np.unique(cell[order], axis=0, return_index=True)
    idx = order[first]
    if len(idx) > max_points:
        idx = rng.choice(idx, max_points, replace=False)
    return np.sort(idx)


def build_problem(cfg: FitConfig, scene: Scene, free: FreeParameters, *, seed: int = 0) -> Problem:
    """The problem of ``cfg`` on ``scene`` for the free parameters ``free``."""
    loss = cfg.fit.loss
    mesh = scene.mesh
    uv, faces = np.asarray(mesh.uv), np.asarray(mesh.faces)
    from matplotlib.tri import Triangulation

    finder = Triangulation(uv[:, 0], uv[:, 1], faces).get_trifinder()
    rng = np.random.default_rng(seed)
    frames = scene.fitted_frames

    def observations(kind: str) -> Observations:
        rows = {k: [] for k in ("frame", "ordinal", "vertices", "weights", "target", "uv")}
        for k, f in enumerate(frames):
            if kind == "features":
                puv, pxyz = f.feat_uv, f.feat_xyz
            else:
                sel = _lattice_sample(f.dense_uv, loss.dense.spacing_mm * 1e-3, loss.dense.max_points, rng)
                puv, pxyz = f.dense_uv[sel], f.dense_xyz[sel]
            b = barycentric(uv, faces, puv, finder=finder)
            m = int(b.kept.sum())
            rows["frame"].append(np.full(m, scene.frame_index[k]))
            rows["ordinal"].append(np.full(m, k))
            rows["vertices"].append(b.vertices)
            rows["weights"].append(b.weights)
            rows["target"].append(pxyz[b.kept])
            rows["uv"].append(puv[b.kept])
        cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in rows.items()}
        return Observations(frame=jnp.asarray(cat["frame"], jnp.int32), ordinal=jnp.asarray(cat["ordinal"], jnp.int32),
                            vertices=jnp.asarray(cat["vertices"].reshape(-1, 3), jnp.int32),
                            weights=jnp.asarray(cat["weights"].reshape(-1, 3)),
                            target=jnp.asarray(cat["target"].reshape(-1, 3)),
                            uv=jnp.asarray(cat["uv"].reshape(-1, 2)))

    use = (loss.features.weight > 0, loss.dense.weight > 0, loss.geometry.weight > 0)
    feats = observations("features") if use[0] else _empty_observations()
    dense = observations("dense") if use[1] else _empty_observations()
    if use[2]:
        sets = []
        for f in frames:
            sel = _lattice_sample(f.dense_uv, loss.geometry.spacing_mm * 1e-3, loss.geometry.max_points, rng)
            sets.append(f.dense_xyz[sel])
        P = max(1, max(len(s) for s in sets))
        pts = np.zeros((len(sets), P, 3))
        valid = np.zeros((len(sets), P))
        for k, s in enumerate(sets):
            pts[k, :len(s)], valid[k, :len(s)] = s, 1.0
            pts[k, len(s):] = s.mean(axis=0) if len(s) else 0.0
        geometry = PointSets(points=jnp.asarray(pts), valid=jnp.asarray(valid))
    else:
        geometry = PointSets(points=jnp.zeros((len(frames), 1, 3)), valid=jnp.zeros((len(frames), 1)))

    terms = (loss.features, loss.dense, loss.geometry)
    term_scale = jnp.asarray([np.sqrt(t.weight) / t.noise_mm for t in terms])
    robust_scale = jnp.asarray([loss.robust.scale_mm / t.noise_mm for t in terms])
    specs = cfg.parameter_specs()
    base = cj.ClothParams(**{k: (s.fixed if s.fixed is not None else s.init) for k, s in specs.items()})
    basis = scene.correction_basis
    recalibrated = np.ones(len(scene.x0))
    if scene.control is not None:
        recalibrated[np.asarray(scene.control.vertices)] = 0.0
    if basis is not None and scene.control is not None:
        basis = basis.copy()
        basis[np.asarray(scene.control.vertices)] = 0.0
    return Problem(model=scene.model, params=base, x0=jnp.asarray(scene.x0), v0=jnp.asarray(scene.v0),
                   t0=jnp.asarray(scene.t0), control=scene.control, dt=jnp.asarray(scene.dt),
                   frame_index=jnp.asarray(scene.frame_index, jnp.int32), features=feats, dense=dense,
                   geometry=geometry, term_scale=term_scale, robust_scale=robust_scale,
                   correction_basis=None if basis is None else jnp.asarray(basis),
                   calibration_centre=jnp.asarray(np.asarray(scene.x0).mean(axis=0)),
                   recalibrated=jnp.asarray(recalibrated),
                   names=free.names, log=free.log, n_frames=scene.n_frames, substeps=scene.substeps,
                   solver=scene.solver, robust=loss.robust.kind, use=use, n_calibration=free.n_calibration)


def _empty_observations() -> Observations:
    return Observations(frame=jnp.zeros(0, jnp.int32), ordinal=jnp.zeros(0, jnp.int32),
                        vertices=jnp.zeros((0, 3), jnp.int32), weights=jnp.zeros((0, 3)), target=jnp.zeros((0, 3)),
                        uv=jnp.zeros((0, 2)))
