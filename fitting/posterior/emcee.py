"""emcee's affine-invariant ensemble sampler, run to a stopping rule and resumable.

:func:`run_emcee` drives :class:`emcee.EnsembleSampler` (``vectorize=True``: each call
evaluates a batch of walkers; :data:`MOVES` names its proposals) with an :class:`emcee.backends.HDFBackend`, which
writes every step's positions, log-probabilities and random state to one HDF5 group: a
killed run continues from its last written step with ``resume=True`` and gives the chain an
uninterrupted run would have. Every ``check_every`` steps the integrated autocorrelation
time τ (per coordinate, emcee's estimator over the whole chain) is estimated and the run
stops (:func:`stop_rule`) when the chain is longer than ``tau_factor``·τ for every coordinate
and τ moved by less than ``tau_rtol`` (relative) since the last check, or at ``max_steps``.
Burn-in and thinning come from τ (:func:`burn_thin`: 2·max τ and ½·min τ). A tqdm bar shows
the acceptance fraction and the current τ.

The ensemble's batches are cut to half the walkers (emcee proposes for one half at a time),
so the log-probability is always called with one shape and compiles once.

Being affine-invariant, either move's efficiency does not change under any linear
change of coordinates: sampling (d, k) or (d + k·h, k) gives the same τ; only a nonlinear
one (log against linear values) can.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import emcee
import numpy as np
from tqdm.auto import tqdm

from clothjax.errors import CheckpointMismatch, FileFormatError
from clothjax.h5_check import open_h5

MOVES = ("stretch", "de")
"""emcee's proposals: ``stretch`` (Goodman & Weare's stretch move, emcee's default) or ``de``
(differential evolution, ter Braak & Vrugt: ``DEMove`` 80 % of steps and ``DESnookerMove``
20 %, as emcee's documentation suggests for posteriors that are not close to Gaussian)."""


def emcee_moves(name: str):
    """The ``moves`` argument of :class:`emcee.EnsembleSampler` for a :data:`MOVES` name."""
    if name == "stretch":
        return emcee.moves.StretchMove()
    if name == "de":
        return [(emcee.moves.DEMove(), 0.8), (emcee.moves.DESnookerMove(), 0.2)]
    raise ValueError(f"moves must be one of {MOVES}, got {name!r}")


def stop_rule(iteration: int, tau, tau_previous, *, factor: float, rtol: float) -> bool:
    """True when N = ``iteration`` > ``factor``·τ for every coordinate and each τ changed by
    less than ``rtol`` relative to the previous estimate (non-finite τ never stops)."""
    tau = np.asarray(tau, float)
    if tau_previous is None or not np.all(np.isfinite(tau)):
        return False
    prev = np.asarray(tau_previous, float)
    return bool(np.all(factor * tau < iteration) and np.all(np.abs(prev - tau) < rtol * tau))


def burn_thin(tau) -> tuple[int, int]:
    """(burn-in, thinning) from τ: 2·max τ steps discarded, every ½·min τ-th step kept."""
    tau = np.asarray(tau, float)
    tau = tau[np.isfinite(tau)]
    if tau.size == 0:
        return 0, 1
    return int(2 * np.max(tau)), max(1, int(0.5 * np.min(tau)))


@dataclass
class EmceeResult:
    """A finished (or capped) run: ``chain`` (N, W, D), ``log_prob`` (N, W), per-walker
    ``acceptance`` (W,), ``tau`` (D,) at the end, ``tau_history`` [(N, τ list)] at every check,
    ``converged`` (the stopping rule met, not the cap), ``reason``, ``burn``, ``thin`` and
    ``seconds`` of sampling (compilation excluded where it was timed apart)."""

    chain: np.ndarray
    log_prob: np.ndarray
    acceptance: np.ndarray
    tau: np.ndarray
    tau_history: list
    converged: bool
    reason: str
    burn: int
    thin: int
    seconds: float

    @property
    def iterations(self) -> int:
        return int(self.chain.shape[0])

    def samples(self) -> np.ndarray:
        """Burnt-in, thinned samples, flattened over walkers: (M, D)."""
        c = self.chain[self.burn::self.thin]
        return c.reshape(-1, c.shape[-1])

    def walker_draws(self) -> np.ndarray:
        """Burnt-in draws per walker, (W, N − burn, D) (arviz's chains × draws)."""
        return np.swapaxes(self.chain[self.burn:], 0, 1)


def batched(log_prob: Callable[[np.ndarray], np.ndarray], batch: int) -> Callable[[np.ndarray], np.ndarray]:
    """log_prob called on rows of its input in batches of exactly ``batch`` (the last one
    padded with copies of its first row), so a compiled log_prob sees one shape."""

    def f(z):
        z = np.atleast_2d(np.asarray(z, float))
        out = np.empty(len(z))
        for a in range(0, len(z), batch):
            part = z[a:a + batch]
            n = len(part)
            if n < batch:
                part = np.concatenate([part, np.repeat(part[:1], batch - n, axis=0)])
            out[a:a + n] = np.asarray(log_prob(part))[:n]
        return out

    return f


def _attrs(backend, **values):
    with backend.open("a") as f:
        g = f[backend.name]
        for k, v in values.items():
            g.attrs[k] = v


def _read_attrs(backend) -> dict:
    with backend.open("r") as f:
        return dict(f[backend.name].attrs)


def usable_store(path: Path, *, resume: bool) -> None:
    """Check that an existing sample store ``path`` opens as HDF5. A damaged or foreign one
    raises :class:`~clothjax.errors.FileFormatError` naming it with ``resume`` (its chains are
    what would be continued); without, it is removed, since a fresh run starts over anyway."""
    if not path.exists():
        return
    try:
        open_h5(path, what="a posterior sample store (posterior.h5)").close()
    except FileFormatError as exc:
        if resume:
            raise FileFormatError(f"{exc}; remove it or run without --resume") from None
        path.unlink()


def run_emcee(log_prob: Callable[[np.ndarray], np.ndarray], p0: np.ndarray, path: Path, group: str, *,
              max_steps: int, check_every: int = 100, tau_factor: float = 50.0, tau_rtol: float = 0.01,
              moves: str = "stretch", seed: int = 0, fingerprint: str = "", resume: bool = False,
              progress: bool = True,
              on_step: Callable[[int], None] | None = None, label: str = "emcee") -> EmceeResult:
    """Run (or resume) an ensemble from ``p0`` (W, D) in ``path``'s HDF5 group ``group``.

    ``log_prob`` maps (B, D) → (B,) (B = W/2 after :func:`batched`); ``moves`` is a
    :data:`MOVES` name. With ``resume``, a group
    of the same ``fingerprint`` continues from its last step (a finished one is only read);
    a different fingerprint raises ``ValueError``. Without it the group starts over.
    ``on_step(iteration)`` is called after every step (tests use it to kill a run)."""
    p0 = np.asarray(p0, float)
    W, D = p0.shape
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    usable_store(path, resume=resume)
    backend = emcee.backends.HDFBackend(str(path), name=group)
    fresh = True
    if resume and path.is_file() and backend.initialized:
        attrs = _read_attrs(backend)
        if attrs.get("fingerprint", "") != fingerprint:
            raise CheckpointMismatch(f"{path} [{group}]: the saved chain belongs to a different configuration; "
                             "remove it or run without --resume")
        fresh = backend.iteration == 0
    if fresh:
        backend.reset(W, D)
        _attrs(backend, fingerprint=fingerprint, tau_history="[]", seconds=0.0, done=False, reason="running")
    attrs = _read_attrs(backend)
    history = json.loads(attrs["tau_history"])
    seconds = float(attrs["seconds"])
    if bool(attrs["done"]):
        return _result(backend, history, bool(attrs["converged"]), str(attrs["reason"]), seconds)

    rng_state = np.random.RandomState(seed).get_state()
    sampler = emcee.EnsembleSampler(W, D, batched(log_prob, W // 2), vectorize=True, backend=backend,
                                    moves=emcee_moves(moves))
    if fresh:
        sampler.random_state = rng_state
        start = p0
    else:
        start = sampler.get_last_sample()          # positions, log p and the random state saved last
    it = backend.iteration
    bar = tqdm(total=max_steps, initial=it, disable=not progress, desc=label, dynamic_ncols=True)
    tau_now = np.asarray(history[-1][1]) if history else np.full(D, np.nan)
    t0 = time.perf_counter()
    converged, reason = False, ""
    for _ in sampler.sample(start, iterations=max(0, max_steps - it), store=True):
        it += 1
        if on_step:
            on_step(it)
        if it % check_every == 0:
            tau_prev = np.asarray(history[-1][1]) if history else None
            tau_now = backend.get_autocorr_time(tol=0)
            history.append([int(it), tau_now.tolist()])
            converged = stop_rule(it, tau_now, tau_prev, factor=tau_factor, rtol=tau_rtol)
            _attrs(backend, tau_history=json.dumps(history), seconds=seconds + time.perf_counter() - t0)
        if it % 10 == 0 or converged:
            acc = float(np.mean(backend.accepted / it))
            bar.set_postfix_str(f"acceptance {acc:.2f}, τ {np.nanmax(tau_now):.3g}, "
                                f"N/{tau_factor:g}τ {it / (tau_factor * np.nanmax(tau_now)):.2f}"
                                if np.any(np.isfinite(tau_now)) else f"acceptance {acc:.2f}")
        bar.update(1)
        if converged:
            reason = (f"converged: N = {it} > {tau_factor:g}·τ for every coordinate and τ changed by "
                      f"< {100 * tau_rtol:g} % since the last check")
            break
    bar.close()
    seconds += time.perf_counter() - t0
    if not converged:
        reason = f"max_steps ({max_steps}) reached: the stopping rule was not met"
    if not history or history[-1][0] != backend.iteration:
        history.append([int(backend.iteration), backend.get_autocorr_time(tol=0).tolist()])
    _attrs(backend, tau_history=json.dumps(history), seconds=seconds, done=True, converged=converged,
           reason=reason)
    return _result(backend, history, converged, reason, seconds)


def _result(backend, history, converged, reason, seconds) -> EmceeResult:
    chain = backend.get_chain()
    tau = np.asarray(history[-1][1]) if history else backend.get_autocorr_time(tol=0)
    burn, thin = burn_thin(tau)
    burn = min(burn, max(chain.shape[0] - 1, 0))
    return EmceeResult(chain=chain, log_prob=backend.get_log_prob(), acceptance=backend.accepted / max(
        backend.iteration, 1), tau=tau, tau_history=history, converged=converged, reason=reason, burn=burn,
        thin=thin, seconds=seconds)
