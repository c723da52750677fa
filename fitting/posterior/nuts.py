"""NUTS (blackjax) on the posterior's log-density, run to a stopping rule and resumable.

Set up as Stan does, with the fit's own curvature: every chain starts at the fit (θ̂ plus a
jitter of ``init_scale`` Laplace sds, so that R̂ compares chains that began apart), its inverse
mass matrix is the dense Laplace (Gauss–Newton) covariance, and its step size is adapted by
Nesterov dual averaging (Hoffman & Gelman: t₀ 10, γ 0.05, κ 0.75, μ = log 10ε) towards
``target_accept`` over ``warmup`` transitions. With ``adapt_metric`` the warm-up has Stan's
three windows instead: 15 % step size only, 60 % collecting draws whose covariance, shrunk
towards the Laplace one (n·S + 5·Σ)/(n + 5), becomes the metric, then 25 % step size again
from a restarted dual averaging.

The chains run in lockstep blocks of ``check_every`` transitions: one compiled call per
block, the chains shared over the host devices (``shard_map``; on a device its chains are a
``lax.map`` loop, since a vmapped NUTS would wait for the longest trajectory). After every
block the draws and each chain's position, random key and adaptation state are written to
the HDF5 group ``nuts``, so a killed run continues from its last block with ``resume`` and
gives the draws an uninterrupted run would (up to the solver's roundoff). After warm-up the
run stops (:func:`stop_rule`) when R̂ ≤ ``max_rhat`` and the minimum bulk ESS over the
coordinates ≥ ``min_ess`` (arviz, over the chains' draws after warm-up), or at
``max_samples`` draws per chain, which is reported as the rule not met.

With ``transform: logit`` NUTS moves in unbounded coordinates u = logit((z − a)/(b − a)) of the
prior's box [a, b] (:class:`LogitDensity`), as Stan does for bounded parameters, and the
Laplace covariance is carried into u; the draws are stored and reported in z.

The gradient of log p is reverse mode through the rollout (the simulator's implicit adjoints;
``gradient: reverse``) or forward mode with one tangent per coordinate (``forward``: the
fitter's Jacobian, Jᵀ·∂log p/∂r), whichever is cheaper for the problem's size
(``benchmarks/RESULTS.md``, posterior). A failed rollout or a point outside the prior's box
has log p = −inf, which NUTS rejects as a divergence.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import blackjax
import equinox as eqx
import h5py
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from clothjax.errors import CheckpointMismatch
from fitting.config import NutsConfig
from fitting.model.problem import Problem
from fitting.posterior.density import LogDensity, ensemble_devices

GROUP = "nuts"
DA_T0, DA_GAMMA, DA_KAPPA = 10.0, 0.05, 0.75
"""Dual averaging's constants (Hoffman & Gelman 2014; Stan's defaults)."""
METRIC_SHRINK = 5.0
"""Pseudo-draws of the Laplace covariance in the window-adapted metric (Stan shrinks towards
10⁻³·I with the same weight; the Laplace covariance is the better prior guess here)."""
U_PRIOR_SD = math.pi / math.sqrt(3.0)
"""The sd of logit coordinates under a uniform prior on the box (a standard logistic)."""
_RECORDS = ("position", "logdensity", "acceptance", "steps", "depth", "divergent", "step_size")


def log_density_fn(density: LogDensity, problem: Problem | None, gradient: str = "reverse") -> Callable:
    """z (D,) → log p(z), differentiable by ``jax.grad`` in the way ``gradient`` names:
    ``reverse`` (plain reverse mode) or ``forward`` (a custom VJP whose forward pass computes
    the gradient as D forward-mode tangents, vmapped, so the primal rollout runs once)."""
    f = lambda z: density(problem, z)  # noqa: E731
    if gradient == "reverse":
        return f
    if gradient != "forward":
        raise ValueError(f"gradient must be 'reverse' or 'forward', got {gradient!r}")

    def value_and_grad(z):
        tangents = jnp.eye(z.shape[0], dtype=z.dtype)
        v, g = jax.vmap(lambda t: jax.jvp(f, (z,), (t,)), out_axes=(None, 0))(tangents)
        return v, g

    @jax.custom_vjp
    def g(z):
        return f(z)

    def fwd(z):
        v, grad = value_and_grad(z)
        return v, grad

    def bwd(grad, ct):
        return (jnp.where(jnp.isfinite(ct * grad), ct * grad, 0.0),)

    g.defvjp(fwd, bwd)
    return g


class LogitDensity(eqx.Module):
    """``density`` in unbounded coordinates u (D,): z = a + (b − a)·σ(u) per coordinate, with
    [a, b] the prior's box in z (the bounds, in log for log coordinates), and log p(u) =
    log p(z(u)) + Σ log|dz/du|. The box's walls, where log p jumps to −inf and a trajectory
    diverges, move to u = ±∞: a constant the data leave against a bound has a smooth tail."""

    density: eqx.Module
    lo: jax.Array
    hi: jax.Array

    def z(self, u):
        w = self.hi - self.lo
        return jnp.clip(self.lo + w * jax.nn.sigmoid(u), self.lo + 1e-12 * w, self.hi - 1e-12 * w)

    def __call__(self, problem, u):
        logjac = jnp.sum(jnp.log(self.hi - self.lo) + jax.nn.log_sigmoid(u) + jax.nn.log_sigmoid(-u))
        return self.density(problem, self.z(u)) + logjac

    def in_support(self, u):
        return jnp.asarray(True)


def prior_box(density) -> tuple[np.ndarray, np.ndarray] | None:
    """The prior's box [a, b] (D,) in the density's coordinates z, or None for a density
    without bounds."""
    if not hasattr(density, "lower"):
        return None
    lo, hi = np.asarray(density.lower, float), np.asarray(density.upper, float)
    if density.log_coords:
        lo, hi = np.log(lo), np.log(hi)
    if density.sample_noise:
        lo = np.append(lo, np.log(float(density.noise_lower)))
        hi = np.append(hi, np.log(float(density.noise_upper)))
    return lo, hi


def to_unbounded(z: np.ndarray, box) -> np.ndarray:
    """u = logit((z − a)/(b − a)) for z (..., D) strictly inside the box."""
    lo, hi = box
    f = np.clip((z - lo) / (hi - lo), 1e-12, 1 - 1e-12)
    return np.log(f) - np.log1p(-f)


def from_unbounded(u: np.ndarray, box) -> np.ndarray:
    lo, hi = box
    return lo + (hi - lo) / (1.0 + np.exp(-u))


def da_init(step: jax.Array) -> jax.Array:
    """Dual averaging's state (5,) [log ε, log ε̄, t, H̄, μ] started at step size ``step``."""
    return jnp.stack([jnp.log(step), jnp.zeros_like(step), jnp.zeros_like(step), jnp.zeros_like(step),
                      jnp.log(10.0 * step)])


def da_update(s: jax.Array, error: jax.Array) -> jax.Array:
    """One dual-averaging update with ``error`` = target − acceptance of the last transition."""
    log_e, log_avg, t, h, mu = s[0], s[1], s[2] + 1.0, s[3], s[4]
    eta = 1.0 / (t + DA_T0)
    h = (1.0 - eta) * h + eta * error
    log_e = mu - jnp.sqrt(t) / DA_GAMMA * h
    w = t ** (-DA_KAPPA)
    log_avg = w * log_e + (1.0 - w) * log_avg
    return jnp.stack([log_e, log_avg, t, h, mu])


def _chain_block(logdensity, block: int, max_depth: int, target, key, position, da, imm, step, n_active, adapt):
    """``n_active`` (≤ ``block``) NUTS transitions of one chain from ``position``; with
    ``adapt`` the step size is dual averaging's current one and is updated after each
    transition, else ``step``. Returns the key, position, dual-averaging state, the start's
    log p, and per transition (block,) its records (garbage past ``n_active``)."""
    kernel = blackjax.nuts.build_kernel()
    state = blackjax.nuts.init(position, logdensity)
    lp0 = state.logdensity

    def body(carry, i):
        def run(carry):
            key, state, da = carry
            key, k = jax.random.split(key)
            eps = jnp.where(adapt, jnp.exp(da[0]), step)
            new, info = kernel(k, state, logdensity, eps, imm, max_num_doublings=max_depth)
            acc = jnp.where(jnp.isfinite(info.acceptance_rate), info.acceptance_rate, 0.0)
            da = jnp.where(adapt, da_update(da, target - acc), da)
            rec = (new.position, new.logdensity, acc, info.num_integration_steps.astype(jnp.int32),
                   info.num_trajectory_expansions.astype(jnp.int32), info.is_divergent, eps)
            return (key, new, da), rec

        def skip(carry):
            s = carry[1]
            return carry, (s.position, s.logdensity, jnp.zeros(()), jnp.int32(0), jnp.int32(0),
                           jnp.asarray(False), jnp.zeros(()))

        return jax.lax.cond(i < n_active, run, skip, carry)

    (key, state, da), recs = jax.lax.scan(body, (key, state, da), jnp.arange(block))
    return key, state.position, da, lp0, recs


@eqx.filter_jit
def _blocks(density: LogDensity, problem, keys, positions, das, imms, steps, n_active, adapt, target,
            block: int, max_depth: int, gradient: str, devices: int):
    """:func:`_chain_block` for every chain (leading axis C), the chains shared over
    ``devices`` host devices, each device looping over its own."""
    logdensity = log_density_fn(density, problem, gradient)

    def local(keys, positions, das, imms, steps):
        return jax.lax.map(lambda a: _chain_block(logdensity, block, max_depth, target, *a, n_active, adapt),
                           (keys, positions, das, imms, steps))

    if devices == 1:
        return local(keys, positions, das, imms, steps)
    mesh = jax.sharding.Mesh(np.array(jax.local_devices()[:devices]), ("chains",))
    spec = jax.sharding.PartitionSpec("chains")
    return jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(
        keys, positions, das, imms, steps)


def warmup_windows(n_warmup: int, adapt_metric: bool) -> list[tuple[int, int, str]]:
    """The warm-up's windows [(start, stop, kind)], kind ``step`` (step size only) or
    ``metric`` (step size, and the draws collected for the metric at its end)."""
    if not adapt_metric or n_warmup < 20:
        return [(0, n_warmup, "step")]
    a = max(1, int(round(0.15 * n_warmup)))
    b = a + int(round(0.60 * n_warmup))
    return [(0, a, "step"), (a, b, "metric"), (b, n_warmup, "step")]


def stop_rule(draws: np.ndarray, names, *, min_ess: float, max_rhat: float) -> tuple[bool, dict]:
    """Whether draws (chains, N, D) meet R̂ ≤ ``max_rhat`` and bulk ESS ≥ ``min_ess`` for
    every coordinate, and the arviz diagnostics it read (a NaN R̂ never meets it)."""
    from fitting.posterior.diagnostics import arviz_diagnostics

    if draws.shape[1] < 4:
        return False, {}
    d = arviz_diagnostics(draws, names)
    ok = all(v["ess_bulk"] >= min_ess and math.isfinite(v["rhat"]) and v["rhat"] <= max_rhat for v in d.values())
    return ok, d


def shrunk_metric(draws: np.ndarray, laplace: np.ndarray) -> np.ndarray:
    """(n·S + w·Σ)/(n + w) for draws (n, D) with sample covariance S, Laplace Σ, w =
    :data:`METRIC_SHRINK`; Σ itself when the result is not positive definite."""
    n = draws.shape[0]
    if n < 3:
        return laplace
    s = np.cov(draws.T).reshape(laplace.shape)
    m = (n * s + METRIC_SHRINK * laplace) / (n + METRIC_SHRINK)
    try:
        np.linalg.cholesky(m)
    except np.linalg.LinAlgError:
        return laplace
    return m


@dataclass
class NutsResult:
    """Every transition, warm-up included, per chain: ``position`` (C, T, D), ``logdensity``,
    ``acceptance``, ``steps`` (leapfrog steps = gradient evaluations), ``depth`` (tree
    doublings), ``divergent``, ``step_size`` (C, T); the first ``warmup`` are warm-up. The
    adapted ``final_step`` (C,) and metric ``inverse_mass_matrix`` (C, D, D); ``converged``
    (the stopping rule met, not the cap), ``reason``; ``warmup_seconds`` and ``seconds`` of
    sampling after it (compilation apart: ``compile_seconds``); ``history``
    [(draws per chain, min bulk ESS, max R̂)] at every check."""

    position: np.ndarray
    logdensity: np.ndarray
    acceptance: np.ndarray
    steps: np.ndarray
    depth: np.ndarray
    divergent: np.ndarray
    step_size: np.ndarray
    warmup: int
    final_step: np.ndarray
    inverse_mass_matrix: np.ndarray
    converged: bool
    reason: str
    warmup_seconds: float
    seconds: float
    compile_seconds: float
    max_depth: int
    history: list = field(default_factory=list)

    @property
    def draws(self) -> np.ndarray:
        """Draws after warm-up, (C, N, D)."""
        return self.position[:, self.warmup:]

    def samples(self) -> np.ndarray:
        """The draws after warm-up flattened over chains, (C·N, D)."""
        return self.draws.reshape(-1, self.draws.shape[-1])

    def after_warmup(self, name: str) -> np.ndarray:
        return getattr(self, name)[:, self.warmup:]


def _starts(density, z_mean, z_cov, chains: int, init_scale: float, rng) -> np.ndarray:
    D = len(z_mean)
    L = np.linalg.cholesky(z_cov + 1e-12 * np.eye(D) * max(np.trace(z_cov) / D, 1e-300))
    out = []
    for _ in range(100 * chains):
        z = z_mean + init_scale * (L @ rng.normal(size=D))
        if bool(density.in_support(jnp.asarray(z))):
            out.append(z)
            if len(out) == chains:
                return np.asarray(out)
    raise RuntimeError("posterior.nuts: could not start the chains inside the prior's support around the fit")


class _Store:
    """The HDF5 group of a NUTS run: records (C, T, …) growing along T, the chains' state
    (key, position, dual averaging, metric, step), and attributes; ``iteration`` is written
    last, so a run killed mid-write resumes from the block before."""

    def __init__(self, path: Path):
        self.path = Path(path)

    def exists(self) -> bool:
        if not self.path.is_file():
            return False
        with h5py.File(self.path, "r") as h:
            return GROUP in h and "iteration" in h[GROUP].attrs

    def create(self, C: int, D: int, attrs: dict) -> None:
        with h5py.File(self.path, "a") as h:
            if GROUP in h:
                del h[GROUP]
            g = h.create_group(GROUP)
            for name, shape, dt in (("position", (C, 0, D), "f8"), ("logdensity", (C, 0), "f8"),
                                    ("acceptance", (C, 0), "f8"), ("steps", (C, 0), "i4"), ("depth", (C, 0), "i4"),
                                    ("divergent", (C, 0), "bool"), ("step_size", (C, 0), "f8")):
                g.create_dataset(name, shape=shape, maxshape=(C, None) + shape[2:], dtype=dt,
                                 chunks=(C, 64) + shape[2:])
            for k, v in attrs.items():
                g.attrs[k] = v

    def attrs(self) -> dict:
        with h5py.File(self.path, "r") as h:
            return dict(h[GROUP].attrs)

    def append(self, T: int, recs: dict, state: dict, attrs: dict) -> None:
        """Write records of transitions [T, T + n) and the state after them."""
        with h5py.File(self.path, "a") as h:
            g = h[GROUP]
            n = recs["logdensity"].shape[1]
            for k in _RECORDS:
                d = g[k]
                d.resize(T + n, axis=1)
                d[:, T:T + n] = recs[k]
            for k, v in state.items():
                if k in g:
                    del g[k]
                g[k] = v
            for k, v in attrs.items():
                g.attrs[k] = v
            g.attrs["iteration"] = T + n

    def read(self) -> tuple[dict, dict, dict]:
        with h5py.File(self.path, "r") as h:
            g = h[GROUP]
            T = int(g.attrs["iteration"])
            recs = {k: np.asarray(g[k][:, :T]) for k in _RECORDS}
            state = {k: np.asarray(g[k]) for k in ("key", "state_position", "da", "imm", "step") if k in g}
            return recs, state, dict(g.attrs)


def run_nuts(density: LogDensity, problem: Problem | None, z_mean: np.ndarray, z_cov: np.ndarray, cfg: NutsConfig, *,
             seed: int = 0, init_scale: float = 0.1, path: Path | None = None, fingerprint: str = "",
             resume: bool = False, progress: bool = True,
             on_block: Callable[[int], None] | None = None) -> NutsResult:
    """``cfg.chains`` NUTS chains on ``density`` (any equinox Module called as
    ``density(problem, z)`` with an ``in_support(z)`` method), started around the Laplace
    mean ``z_mean`` (D,) with ``z_cov`` (D, D) as the metric; see the module docstring.

    ``path`` is the HDF5 store (None: a temporary one is not kept; nothing resumes). With
    ``resume`` a run of the same ``fingerprint`` continues from its last block (a finished one
    is only read); another fingerprint raises :class:`~clothjax.errors.CheckpointMismatch`.
    ``on_block(T)`` is called after each written block (tests use it to kill a run)."""
    import tempfile

    from fitting.posterior.emcee import usable_store

    names = [f"z{i}" for i in range(len(z_mean))] if not hasattr(density, "coordinate_names") else list(
        density.coordinate_names)
    C, D = cfg.chains, len(z_mean)
    laplace_z = np.asarray(z_cov, float)
    box = prior_box(density) if cfg.transform == "logit" else None
    if box is not None:
        # the Laplace approximation carried into u by the linearised map du/dz = w/((z − a)(b − z))
        zc = np.clip(np.asarray(z_mean, float), box[0] + 1e-6 * (box[1] - box[0]), box[1] - 1e-6 * (box[1] - box[0]))
        g = (box[1] - box[0]) / ((zc - box[0]) * (box[1] - zc))
        laplace = laplace_z * np.outer(g, g)
        # no wider than the prior itself in u (a logistic, sd π/√3): near a bound the linearised
        # map overstates the spread of a constant the data leave against it
        sd = np.sqrt(np.diag(laplace))
        f = np.minimum(1.0, U_PRIOR_SD / sd)
        laplace = laplace * np.outer(f, f)
        sampled = LogitDensity(density, jnp.asarray(box[0]), jnp.asarray(box[1]))
        to_u, to_z = (lambda z: to_unbounded(z, box)), (lambda u: from_unbounded(u, box))
    else:
        laplace, sampled = laplace_z, density
        to_u = to_z = (lambda x: x)
    tmp = None
    if path is None:
        tmp = tempfile.TemporaryDirectory()
        path = Path(tmp.name) / "nuts.h5"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    usable_store(path, resume=resume)
    store = _Store(path)
    conf = json.dumps(cfg.model_dump(mode="json"), sort_keys=True)
    if resume and store.exists():
        a = store.attrs()
        if a.get("fingerprint", "") != fingerprint or a.get("config", "") != conf:
            raise CheckpointMismatch(f"{path} [{GROUP}]: the saved chains belong to a different configuration; "
                                     "remove it or run without --resume")
        recs, st, a = store.read()
        T = int(a["iteration"])
        keys, pos, das = st["key"], st["state_position"], st["da"]
        imms, steps = st["imm"], st["step"]
        history = json.loads(a["history"])
        warm_s, samp_s = float(a["warmup_seconds"]), float(a["seconds"])
        compile_s, done = float(a["compile_seconds"]), bool(a["done"])
        converged, reason = bool(a["converged"]), str(a["reason"])
    else:
        rng = np.random.default_rng([seed, 1])
        pos = to_u(_starts(density, np.asarray(z_mean, float), laplace_z, C, init_scale, rng))
        keys = np.asarray(jax.random.split(jax.random.PRNGKey(seed), C))
        step0 = cfg.initial_step
        das = np.stack([np.asarray(da_init(jnp.asarray(step0))) for _ in range(C)])
        imms = np.stack([laplace] * C)
        steps = np.full(C, step0)
        T, history, warm_s, samp_s, compile_s, done = 0, [], 0.0, 0.0, None, False
        converged, reason = False, ""
        recs = None
        store.create(C, D, {"fingerprint": fingerprint, "config": conf, "warmup": cfg.warmup,
                            "history": "[]", "warmup_seconds": 0.0, "seconds": 0.0, "done": False,
                            "converged": False, "reason": "running", "compile_seconds": float("nan")})

    W = cfg.warmup
    windows = warmup_windows(W, cfg.adapt_metric)
    bounds = sorted({b for w in windows for b in w[:2]} | {W})
    devices = ensemble_devices(C)
    block = cfg.check_every
    f = _blocks
    args_static = (block, cfg.max_depth, cfg.gradient, devices)
    compiled = None
    bar = tqdm(total=W + cfg.max_samples, initial=T, disable=not progress or done, desc="nuts", dynamic_ncols=True)

    def postfix():
        parts = [f"step {np.mean(steps if T >= W else np.exp(das[:, 0])):.3g}"]
        if recs is not None and recs["divergent"].shape[1]:
            parts.append(f"divergent {int(recs['divergent'][:, W:].sum())}")
        if history:
            parts.append(f"ESS {history[-1][1]:.0f}/{cfg.min_ess:g}, R̂ {history[-1][2]:.3f}")
        return ", ".join(parts)

    while not done:
        if T < W:
            n = min(block, min(b for b in bounds if b > T) - T)
            adapt = True
        else:
            n = min(block, W + cfg.max_samples - T)
            adapt = False
        call = (sampled, problem, jnp.asarray(keys), jnp.asarray(pos), jnp.asarray(das), jnp.asarray(imms),
                jnp.asarray(steps), jnp.asarray(n), jnp.asarray(adapt), jnp.asarray(cfg.target_accept, float))
        if compiled is None:
            t0 = time.perf_counter()
            compiled = f.lower(*call, *args_static).compile()
            if compile_s is None or not math.isfinite(compile_s):
                compile_s = time.perf_counter() - t0
            if progress:
                tqdm.write(f"nuts: one block ({block} transitions × {C} chains on {devices} device(s)) compiled in "
                           f"{time.perf_counter() - t0:.0f} s")
        t0 = time.perf_counter()
        keys, pos, das, lp0, out = compiled(*call, *args_static)
        keys, pos, das, lp0 = (np.asarray(x) for x in (keys, pos, das, lp0))
        new = {k: np.asarray(v)[:, :n] for k, v in zip(_RECORDS, out)}
        new["position"] = to_z(new["position"])           # the records are in the density's coordinates
        dt = time.perf_counter() - t0
        if T == 0 and not np.all(np.isfinite(lp0)):
            raise RuntimeError("posterior.nuts: log p is not finite at a chain's start (the rollout fails near the "
                               "fit); check the fit and the bounds")
        recs = new if recs is None else {k: np.concatenate([recs[k], new[k]], axis=1) for k in _RECORDS}
        T += n
        if adapt:
            warm_s += dt
        else:
            samp_s += dt
        for (a, b, kind) in windows:
            if T == b and kind == "metric":
                imms = np.stack([shrunk_metric(to_u(recs["position"][c, a:b]), laplace) for c in range(C)])
                das = np.stack([np.asarray(da_init(jnp.asarray(math.exp(das[c, 0])))) for c in range(C)])
        if T == W:
            steps = np.exp(das[:, 1])
        if T > W:
            ok, diag = stop_rule(recs["position"][:, W:], names, min_ess=cfg.min_ess, max_rhat=cfg.max_rhat)
            if diag:
                rh = [v["rhat"] for v in diag.values()]
                history.append([T - W, min(v["ess_bulk"] for v in diag.values()),
                                max(rh) if all(map(math.isfinite, rh)) else float("nan")])
            if ok:
                converged, done = True, True
                reason = (f"converged: R̂ ≤ {cfg.max_rhat:g} and minimum bulk ESS ≥ {cfg.min_ess:g} for every "
                          f"coordinate after {T - W} draws per chain")
            else:
                last = (f" (minimum bulk ESS {history[-1][1]:.0f}, maximum R̂ {history[-1][2]:.3f})"
                        if history else "")
                if T - W >= cfg.max_samples:
                    done = True
                    reason = f"max_samples ({cfg.max_samples}) reached: the stopping rule was not met{last}"
                elif cfg.max_seconds is not None and warm_s + samp_s >= cfg.max_seconds:
                    done = True
                    reason = (f"max_seconds ({cfg.max_seconds:g}) reached after {T - W} draws per chain: the "
                              f"stopping rule was not met{last}")
        store.append(T - n, new, {"key": keys, "state_position": pos, "da": das, "imm": imms, "step": steps},
                     {"history": json.dumps(history), "warmup_seconds": warm_s, "seconds": samp_s,
                      "compile_seconds": compile_s, "done": done, "converged": converged,
                      "reason": reason or "running"})
        bar.update(n)
        bar.set_postfix_str(postfix())
        if on_block:
            on_block(T)
    bar.close()
    if recs is None or recs["logdensity"].shape[1] != T:
        recs, _, _ = store.read()
    res = NutsResult(**recs, warmup=W, final_step=np.asarray(steps), inverse_mass_matrix=np.asarray(imms),
                     converged=converged, reason=reason, warmup_seconds=warm_s, seconds=samp_s,
                     compile_seconds=float(compile_s) if compile_s is not None else float("nan"),
                     max_depth=cfg.max_depth, history=history)
    if tmp is not None:
        tmp.cleanup()
    return res
