"""The log-posterior of a fit's free constants, in the coordinates a sampler moves in.

Coordinates z (D,): per free constant c, ``log c`` (``parameterisation="log"``) or c itself
(``"linear"``), then ``log s`` when the noise scale s is sampled. The density is

    log p(z) = log prior(z) + log L(θ(z)),

* prior: log-uniform (p(c) ∝ 1/c) or uniform on each constant's bounds [lo, hi], times the
  Jacobian |dc/dz| of the coordinates; −inf outside the box (such proposals are rejected);
  s log-uniform on ``noise_bounds``;
* likelihood: with the whitened residuals r(θ) of :class:`~fitting.model.problem.Problem` (whose
  ½‖r‖² is the fit's loss, Gaussian or robust), log L = −½‖r‖²/s² − Σ_obs log Z(s), where each
  observation is a 3-vector with density ∝ exp(−ρ(|e|/σ)) in its error e. Gaussian:
  Z ∝ s³. Huber with threshold c (σ units): ρ is homogeneous, ρ_{c/s}(x/s) = ρ_c(x)/s², so
  Z(s) = s³·Z₃(c/s) with Z₃(c) = 4π[√(π/2)·erf(c/√2) + e^{−c²/2}(2/c + 2/c³)] (the 3-D
  integral of exp(−ρ_c(|y|))). Noise ``fixed`` (s = 1: σ as configured) or ``estimated``
  (s² the fit's ‖r‖²/(N − p)) drop the constant terms. Cauchy with a sampled s is refused:
  its 3-D normaliser is infinite for c ≤ √3.
* a failed rollout has log p = −inf.

:class:`LogDensity` is an equinox Module (bounds and counts are array leaves, the choices
static), so it and the ``Problem`` are both arguments of the compiled functions here and
one compilation serves every density of the same structure. :func:`ensemble_log_prob`
evaluates a batch of walkers in one compiled call, as ``jax.vmap`` over them or as a loop
(``jax.lax.map``).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import clothjax as cj

from fitting.config import ConfigError, PosteriorConfig
from fitting.model.parameters import FreeParameters
from fitting.model.problem import Problem


def log_z3_huber(c):
    """log of ∫_{R³} exp(−ρ_c(|y|)) d³y for Huber's ρ with threshold c (σ units)."""
    c = jnp.asarray(c)
    inner = jnp.sqrt(jnp.pi / 2) * jax.scipy.special.erf(c / jnp.sqrt(2.0)) + jnp.exp(-0.5 * c * c) * (
        2.0 / c + 2.0 / c ** 3)
    return jnp.log(4.0 * jnp.pi) + jnp.log(inner)


class LogDensity(eqx.Module):
    """log p(z) of the module docstring. ``lower``/``upper`` (p,) are the constants' bounds
    (natural units), ``noise_lower``/``noise_upper`` those of s, ``counts`` (3,) the number of
    observed 3-vectors per term, ``robust_c`` (3,) each term's robust threshold (σ units),
    ``s2`` the fixed noise scale s² (1 or the fit's estimate)."""

    lower: Float[Array, " p"]
    upper: Float[Array, " p"]
    noise_lower: Float[Array, ""]
    noise_upper: Float[Array, ""]
    counts: Float[Array, " 3"]
    robust_c: Float[Array, " 3"]
    s2: Float[Array, ""]
    names: tuple[str, ...] = eqx.field(static=True)
    fit_log: tuple[bool, ...] = eqx.field(static=True)
    log_coords: bool = eqx.field(static=True)
    log_uniform: bool = eqx.field(static=True)
    sample_noise: bool = eqx.field(static=True)
    robust: str = eqx.field(static=True)

    @property
    def dim(self) -> int:
        """D: the constants, plus log s when the noise is sampled."""
        return len(self.names) + int(self.sample_noise)

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        pre = "log " if self.log_coords else ""
        return tuple(pre + n for n in self.names) + (("log noise_scale",) if self.sample_noise else ())

    def values(self, z):
        """Natural values of the constants (p,) from z (..., D)."""
        zc = z[..., :len(self.names)]
        return jnp.exp(zc) if self.log_coords else zc

    def theta(self, z):
        """The problem's θ (its log flags) from z."""
        c = self.values(z)
        return jnp.stack([jnp.log(c[..., i]) if lg else c[..., i] for i, lg in enumerate(self.fit_log)], axis=-1)

    def to_z(self, values, noise_scale=None) -> np.ndarray:
        """z from natural values (and s, when sampled)."""
        v = np.asarray(values, float)
        z = np.log(v) if self.log_coords else v
        if self.sample_noise:
            z = np.concatenate([z, [np.log(1.0 if noise_scale is None else noise_scale)]])
        return z

    def in_support(self, z):
        c = self.values(z)
        ok = jnp.all((c >= self.lower) & (c <= self.upper), axis=-1)
        if self.sample_noise:
            s = jnp.exp(z[..., -1])
            ok = ok & (s >= self.noise_lower) & (s <= self.noise_upper)
        return ok

    def log_prior(self, z):
        """The prior's log-density in z (up to a constant), −inf outside the support."""
        c = self.values(z)
        lc = jnp.log(jnp.clip(c, 1e-300))
        # p(c) ∝ 1/c (log-uniform) or 1 (uniform), times |dc/dz| = c in log coordinates
        if self.log_coords:
            per = 0.0 * lc if self.log_uniform else lc
        else:
            per = -lc if self.log_uniform else 0.0 * lc
        lp = jnp.sum(per, axis=-1)
        return jnp.where(self.in_support(z), lp, -jnp.inf)

    def log_likelihood(self, loss, z):
        """log L from the loss ½‖r‖² at θ(z)."""
        if not self.sample_noise:
            return -loss / self.s2
        log_s = z[..., -1]
        s = jnp.exp(log_s)
        n = jnp.sum(self.counts)
        if self.robust == "huber":
            norm = 3.0 * n * log_s + jnp.sum(self.counts * jnp.where(
                self.counts > 0, log_z3_huber(self.robust_c / s) - log_z3_huber(self.robust_c), 0.0))
        else:
            norm = 3.0 * n * log_s
        return -loss / (s * s) - norm

    def __call__(self, problem: Problem, z):
        """log p(z) for one point z (D,)."""
        zs = jnp.where(self.in_support(z), z, self.clip(z))
        r, rollout = problem.residuals_and_rollout(self.theta(zs), problem.frame_index.shape[0])
        loss = 0.5 * jnp.sum(r * r)
        lp = self.log_prior(z) + self.log_likelihood(loss, zs)
        ok = (rollout.result == cj.SUCCESS) & jnp.isfinite(lp)
        return jnp.where(ok, lp, -jnp.inf)

    def clip(self, z):
        """z moved into the support (where the rollout of an out-of-support point is run)."""
        c = jnp.clip(self.values(z), self.lower, self.upper)
        zc = jnp.log(c) if self.log_coords else c
        if self.sample_noise:
            zs = jnp.clip(z[..., -1:], jnp.log(self.noise_lower), jnp.log(self.noise_upper))
            zc = jnp.concatenate([zc, zs], axis=-1)
        return zc


def build_density(post: PosteriorConfig, free: FreeParameters, problem: Problem, *,
                  fit_s2: float = 1.0) -> LogDensity:
    """The posterior of ``post`` over the fit's free constants; ``fit_s2`` is the fit's noise
    estimate ‖r‖²/(N − p) (used by ``noise: estimated``).

    Raises :class:`ConfigError` naming the key for a constant without bounds, a fitted
    initial-position correction (not sampled), or Cauchy with a sampled noise scale."""
    if free.n_correction:
        raise ConfigError("posterior: the initial-position correction (initial_state.correction) is not "
                          "sampled; remove it or the posterior section")
    if not free.names:
        raise ConfigError("posterior: no free constants to sample (fit.parameters fixes every one)")
    for i, name in enumerate(free.names):
        if not (np.isfinite(free.upper[i]) and free.lower[i] > 0):
            raise ConfigError(f"fit.parameters.{name}.bounds: a posterior's prior needs finite positive bounds "
                              f"[lo, hi] for every free constant; {name} has none")
    if post.noise == "sampled" and problem.robust == "cauchy":
        raise ConfigError("posterior.noise: 'sampled' needs fit.loss.robust.kind none or huber (the Cauchy "
                          "likelihood's normaliser in three dimensions is infinite for small thresholds)")
    counts = np.array([problem.features.frame.shape[0] if problem.use[0] else 0,
                       problem.dense.frame.shape[0] if problem.use[1] else 0,
                       float(np.asarray(problem.geometry.valid).sum()) if problem.use[2] else 0], float)
    rc = np.asarray(problem.robust_scale, float)
    s2 = {"fixed": 1.0, "estimated": float(fit_s2), "sampled": 1.0}[post.noise]
    return LogDensity(lower=jnp.asarray(free.lower), upper=jnp.asarray(free.upper),
                      noise_lower=jnp.asarray(post.noise_bounds[0], float),
                      noise_upper=jnp.asarray(post.noise_bounds[1], float), counts=jnp.asarray(counts),
                      robust_c=jnp.asarray(rc), s2=jnp.asarray(s2), names=tuple(free.names),
                      fit_log=tuple(free.log), log_coords=post.parameterisation == "log",
                      log_uniform=post.prior == "log_uniform", sample_noise=post.noise == "sampled",
                      robust=problem.robust)


def with_coordinates(density: LogDensity, parameterisation: str) -> LogDensity:
    """The same density in other coordinates (``log`` or ``linear``)."""
    # log_coords is static (hashable structure, not a leaf), so eqx.tree_at cannot replace it
    return dataclasses.replace(density, log_coords=parameterisation == "log")


VMAP_MAX_VERTICES = 100
"""Largest cloth (vertices) whose walkers ``auto`` batches with ``vmap`` on a CPU."""


def ensemble_mode(mode: str, n_vertices: int, backend: str | None = None) -> str:
    """How one compiled call evaluates the walkers: ``mode`` unless it is ``auto``, which picks
    ``vmap`` on an accelerator, and on a CPU ``vmap`` for a cloth of at most
    :data:`VMAP_MAX_VERTICES` vertices and ``map`` (a loop) above: a batched rollout's step
    is already compute-bound on one core at a few hundred vertices, where the loop's smaller
    working set wins (``benchmarks/RESULTS.md``, posterior)."""
    if mode != "auto":
        return mode
    if (backend or jax.default_backend()) != "cpu":
        return "vmap"
    return "vmap" if n_vertices <= VMAP_MAX_VERTICES else "map"


def ensemble_devices(batch: int) -> int:
    """How many of the default backend's local devices share a batch of ``batch`` walkers: the
    most that divide it evenly (1 on a single device)."""
    n = jax.local_device_count()
    return max(d for d in range(1, n + 1) if batch % d == 0)


@eqx.filter_jit
def _ensemble(density: LogDensity, problem: Problem, z, mode: str, devices: int):
    f = lambda zi: density(problem, zi)  # noqa: E731
    local = (lambda zs: jax.vmap(f)(zs)) if mode == "vmap" else (lambda zs: jax.lax.map(f, zs))  # noqa: E731
    if devices == 1:
        return local(z)
    # each device evaluates its slice of the walkers; the rollouts carry no collective, so the
    # replication check (which cannot see through the solver's loops) is off
    mesh = jax.sharding.Mesh(np.array(jax.local_devices()[:devices]), ("walkers",))
    spec = jax.sharding.PartitionSpec("walkers")
    return jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(z)


def ensemble_log_prob(density: LogDensity, problem: Problem, z, mode: str = "auto") -> np.ndarray:
    """log p at each row of z (B, D), in one compiled call: ``vmap`` or ``map`` over the
    walkers, each of :func:`ensemble_devices` local devices taking an equal slice (on a CPU,
    one device per core with :func:`clothjax.runtime.configure_cpu`)."""
    z = jnp.asarray(z)
    devices = ensemble_devices(z.shape[0])
    mode = ensemble_mode(mode, problem.x0.shape[0])
    return np.asarray(_ensemble(density, problem, z, mode, devices))


def laplace_in_coordinates(density: LogDensity, theta_hat, cov_theta) -> tuple[np.ndarray, np.ndarray]:
    """The Laplace approximation N(θ̂, Σ_θ) of the fit (its own coordinates θ) as a mean and
    covariance in the density's coordinates z (constants only; linearised)."""
    th = np.asarray(theta_hat, float)[:len(density.names)]
    c = np.array([np.exp(t) if lg else t for t, lg in zip(th, density.fit_log)])
    # dz/dθ per constant: log z & log θ: 1; log z & linear θ: 1/c; linear z & log θ: c; both linear: 1
    g = np.array([(1.0 if lg else 1.0 / ci) if density.log_coords else (ci if lg else 1.0)
                  for ci, lg in zip(c, density.fit_log)])
    z = np.log(c) if density.log_coords else c
    return z, np.asarray(cov_theta)[:len(c), :len(c)] * np.outer(g, g)
