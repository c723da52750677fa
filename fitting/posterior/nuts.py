"""NUTS (blackjax) on the same log-density as emcee, with the simulator's gradients.

Each chain is one compiled call: Stan's window adaptation of the step size and a dense
inverse mass matrix (``blackjax.window_adaptation``, seeded with the Laplace covariance and
started at a draw from it), then ``samples`` NUTS transitions in a ``lax.scan``. The gradient
of log p is reverse mode through the rollout (the simulator's implicit adjoints). The chain
function is compiled ahead of time once (its compile time reported apart) and run for every
chain. The samples are written to the HDF5 file beside emcee's (group ``nuts``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import blackjax
import equinox as eqx
import h5py
import jax
import jax.numpy as jnp
import numpy as np

from fitting.config import NutsConfig
from fitting.posterior.density import LogDensity
from fitting.model.problem import Problem


@dataclass
class NutsResult:
    """``draws`` (chains, samples, D); per transition ``acceptance``, ``steps`` (leapfrog
    steps, i.e. gradient evaluations) and ``divergent`` (chains, samples); the adapted
    ``step_size`` (chains,); ``seconds`` of sampling (warm-up included, compilation not) and
    ``compile_seconds``."""

    draws: np.ndarray
    acceptance: np.ndarray
    steps: np.ndarray
    divergent: np.ndarray
    step_size: np.ndarray
    seconds: float
    compile_seconds: float

    def samples(self) -> np.ndarray:
        return self.draws.reshape(-1, self.draws.shape[-1])


def _chain(density: LogDensity, problem: Problem, key, z0, imm0, step0, n_warmup: int, n_samples: int,
           max_depth: int, target: float):
    logdensity = lambda z: density(problem, z)  # noqa: E731
    adapt = blackjax.window_adaptation(blackjax.nuts, logdensity, is_mass_matrix_diagonal=False,
                                       initial_inverse_mass_matrix=imm0, initial_step_size=step0,
                                       target_acceptance_rate=target, max_num_doublings=max_depth,
                                       adaptation_info_fn=lambda *a: None)
    k_warm, k_sample = jax.random.split(key)
    (state, params), _ = adapt.run(k_warm, z0, n_warmup)
    kernel = blackjax.nuts.build_kernel()

    def one(state, k):
        state, info = kernel(k, state, logdensity, params["step_size"], params["inverse_mass_matrix"],
                             max_num_doublings=max_depth)
        return state, (state.position, info.acceptance_rate, info.num_integration_steps, info.is_divergent)

    _, out = jax.lax.scan(one, state, jax.random.split(k_sample, n_samples))
    return out, params["step_size"]


def run_nuts(density: LogDensity, problem: Problem | None, z_mean: np.ndarray, z_cov: np.ndarray, cfg: NutsConfig, *,
             seed: int = 0, path: Path | None = None, progress: bool = True) -> NutsResult:
    """``cfg.chains`` chains started at draws from N(z_mean, z_cov) inside the support.
    ``density`` is any equinox Module called as ``density(problem, z)`` with an
    ``in_support(z)`` method (:class:`~fitting.posterior.density.LogDensity`)."""
    rng = np.random.default_rng(seed)
    D = len(z_mean)
    L = np.linalg.cholesky(z_cov + 1e-12 * np.eye(D) * np.trace(z_cov) / D)
    starts = []
    while len(starts) < cfg.chains:
        z = z_mean + L @ rng.normal(size=D)
        if bool(density.in_support(jnp.asarray(z))):
            starts.append(z)
    imm0 = jnp.asarray(z_cov)
    step0 = jnp.asarray(0.5)
    f = eqx.filter_jit(_chain)
    t0 = time.perf_counter()
    compiled = f.lower(density, problem, jax.random.PRNGKey(0), jnp.asarray(starts[0]), imm0, step0, cfg.warmup,
                       cfg.samples, cfg.max_depth, cfg.target_accept).compile()
    compile_s = time.perf_counter() - t0
    outs, sizes, seconds = [], [], 0.0
    for c, z0 in enumerate(starts):
        if progress:
            print(f"nuts chain {c + 1}/{cfg.chains}: {cfg.warmup} warm-up + {cfg.samples} transitions", flush=True)
        t0 = time.perf_counter()
        out, size = compiled(density, problem, jax.random.PRNGKey(seed * 1000 + c), jnp.asarray(z0), imm0, step0,
                             cfg.warmup, cfg.samples, cfg.max_depth, cfg.target_accept)
        out = jax.tree_util.tree_map(np.asarray, out)
        seconds += time.perf_counter() - t0
        outs.append(out)
        sizes.append(float(size))
    res = NutsResult(draws=np.stack([o[0] for o in outs]), acceptance=np.stack([o[1] for o in outs]),
                     steps=np.stack([o[2] for o in outs]), divergent=np.stack([o[3] for o in outs]),
                     step_size=np.asarray(sizes), seconds=seconds, compile_seconds=compile_s)
    if path is not None:
        from fitting.posterior.emcee import usable_store

        usable_store(Path(path), resume=False)      # the draws are written afresh
        with h5py.File(path, "a") as h:
            if "nuts" in h:
                del h["nuts"]
            g = h.create_group("nuts")
            for k in ("draws", "acceptance", "steps", "divergent", "step_size"):
                g[k] = getattr(res, k)
            g.attrs["seconds"], g.attrs["compile_seconds"] = res.seconds, res.compile_seconds
    return res
