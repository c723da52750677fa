"""NUTS (fitting.posterior.nuts): the stopping rule, the cap, the adaptation, checkpoints and
resume, and the forward-mode gradient, on correlated Gaussians with the LogDensity interface."""

from __future__ import annotations

import equinox as eqx
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clothjax.errors import CheckpointMismatch
from fitting.config import NutsConfig
from fitting.posterior.nuts import (da_init, da_update, log_density_fn, run_nuts, shrunk_metric, stop_rule,
                                    warmup_windows)
from fitting.posterior.sampling import nuts_doc

COV = np.array([[1.0, 0.9, 0.0], [0.9, 1.0, 0.3], [0.0, 0.3, 0.5]]) * 0.01
PREC = np.linalg.inv(COV)
NAMES = ["a", "b", "c"]


class _Gaussian(eqx.Module):
    """log p(z) = −½ zᵀPz, the support |z| < 1 (a box, as the prior's)."""

    precision: jax.Array

    def __call__(self, problem, z):
        return jnp.where(self.in_support(z), -0.5 * z @ self.precision @ z, -jnp.inf)

    def in_support(self, z):
        return jnp.all(jnp.abs(z) < 1.0)


def _cfg(**kw):
    base = dict(chains=4, warmup=60, check_every=20, max_samples=400, min_ess=300, max_depth=5)
    return NutsConfig(**{**base, **kw})


def test_stops_at_the_rule_and_samples_the_target(tmp_path):
    res = run_nuts(_Gaussian(jnp.asarray(PREC)), None, np.full(3, 0.05), COV, _cfg(), path=tmp_path / "p.h5",
                   progress=False)
    assert res.converged and res.reason.startswith("converged")
    n = res.draws.shape[1]
    assert res.draws.shape == (4, n, 3) and n % 20 == 0 and n < 400
    ok, d = stop_rule(res.draws, NAMES, min_ess=300, max_rhat=1.01)
    assert ok and min(v["ess_bulk"] for v in d.values()) >= 300
    # one block fewer had not met it (the run stops at the first check that does)
    assert not stop_rule(res.draws[:, :n - 20], NAMES, min_ess=300, max_rhat=1.01)[0]
    np.testing.assert_allclose(np.cov(res.samples().T), COV, atol=0.15 * 0.01)
    doc = nuts_doc(res, NAMES)
    assert doc["divergent"] == 0 and doc["divergent_fraction"] == 0 and doc["converged"]
    assert 0.6 < doc["acceptance"] < 0.97 and doc["tree_depth_max"] <= 5 and doc["gradient_evaluations_per_transition"] > 1
    assert doc["ess_per_second"] > 0 and doc["history"][-1][1] >= 300
    with h5py.File(tmp_path / "p.h5", "r") as h:
        assert h["nuts"]["position"].shape == (4, 60 + n, 3) and h["nuts"].attrs["converged"]


def test_cap_is_reported_as_the_rule_not_met():
    res = run_nuts(_Gaussian(jnp.asarray(PREC)), None, np.zeros(3), COV, _cfg(max_samples=40, min_ess=1e6),
                   progress=False)
    assert not res.converged and "not met" in res.reason and res.draws.shape[1] == 40


def test_dual_averaging_finds_the_step_of_a_far_off_start():
    # a Laplace covariance 100× too small in every direction: the step must grow ~10×
    res = run_nuts(_Gaussian(jnp.asarray(PREC)), None, np.zeros(3), COV / 100, _cfg(warmup=100, max_samples=40,
                   initial_step=0.05), progress=False)
    assert np.all(res.final_step > 1.0)
    assert 0.55 < res.after_warmup("acceptance").mean() < 0.97
    s = da_init(jnp.asarray(0.5))
    for _ in range(200):                     # acceptance always 1: the step keeps growing
        s = da_update(s, 0.8 - 1.0)
    assert float(jnp.exp(s[1])) > 5.0


def test_window_adaptation_learns_the_metric():
    assert warmup_windows(100, False) == [(0, 100, "step")]
    assert warmup_windows(100, True) == [(0, 15, "step"), (15, 75, "metric"), (75, 100, "step")]
    wrong = np.diag(np.diag(COV))            # the correlation (0.9) left out
    res = run_nuts(_Gaussian(jnp.asarray(PREC)), None, np.zeros(3), wrong,
                   _cfg(warmup=200, adapt_metric=True, max_samples=20), progress=False)
    m = res.inverse_mass_matrix[0]
    assert m[0, 1] / np.sqrt(m[0, 0] * m[1, 1]) > 0.6
    draws = np.random.default_rng(0).multivariate_normal(np.zeros(3), COV, size=500)
    assert np.allclose(shrunk_metric(draws, wrong), COV, atol=0.2 * 0.01)
    assert np.array_equal(shrunk_metric(draws[:2], wrong), wrong)


def test_killed_run_resumes_where_it_stopped(tmp_path):
    dens, cfg = _Gaussian(jnp.asarray(PREC)), _cfg(max_samples=60, min_ess=1e6)
    full = run_nuts(dens, None, np.zeros(3), COV, cfg, path=tmp_path / "full.h5", progress=False, fingerprint="x")

    def kill(T):
        if T == 80:                         # warm-up (60) and one block of sampling written
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_nuts(dens, None, np.zeros(3), COV, cfg, path=tmp_path / "p.h5", progress=False, fingerprint="x",
                 on_block=kill)
    with h5py.File(tmp_path / "p.h5", "r") as h:
        assert h["nuts"].attrs["iteration"] == 80 and not h["nuts"].attrs["done"]
    with pytest.raises(CheckpointMismatch):
        run_nuts(dens, None, np.zeros(3), COV, cfg, path=tmp_path / "p.h5", progress=False, fingerprint="y",
                 resume=True)
    res = run_nuts(dens, None, np.zeros(3), COV, cfg, path=tmp_path / "p.h5", progress=False, fingerprint="x",
                   resume=True)
    np.testing.assert_allclose(res.position, full.position, rtol=1e-12, atol=1e-14)
    assert res.reason == full.reason and np.array_equal(res.final_step, full.final_step)
    again = run_nuts(dens, None, np.zeros(3), COV, cfg, path=tmp_path / "p.h5", progress=False, fingerprint="x",
                     resume=True)                   # finished: only read
    assert np.array_equal(again.position, res.position)


def test_forward_mode_gradient_is_the_reverse_one():
    dens = _Gaussian(jnp.asarray(PREC))
    z = jnp.asarray([0.1, -0.2, 0.05])
    rev = jax.value_and_grad(log_density_fn(dens, None, "reverse"))(z)
    fwd = jax.value_and_grad(log_density_fn(dens, None, "forward"))(z)
    np.testing.assert_allclose(fwd[0], rev[0], rtol=1e-14)
    np.testing.assert_allclose(fwd[1], rev[1], rtol=1e-12)
    np.testing.assert_allclose(rev[1], -PREC @ np.asarray(z), rtol=1e-12)


class _Truncated(eqx.Module):
    """N(0, 0.1²) in z (log coordinates) truncated to the box z ∈ [0, 1] (the mode on a wall)."""

    lower: jax.Array
    upper: jax.Array
    log_coords: bool = eqx.field(static=True, default=True)
    sample_noise: bool = eqx.field(static=True, default=False)

    def in_support(self, z):
        c = jnp.exp(z)
        return jnp.all((c >= self.lower) & (c <= self.upper))

    def __call__(self, problem, z):
        return jnp.where(self.in_support(z), -0.5 * jnp.sum(z * z) / 0.01, -jnp.inf)


def test_logit_coordinates_take_the_wall_away():
    from scipy.stats import halfnorm

    dens = _Truncated(lower=jnp.ones(2), upper=jnp.full(2, np.e))
    cfg = _cfg(chains=2, warmup=100, max_samples=300, min_ess=1e6)
    box = np.zeros(2), np.ones(2)
    res = run_nuts(dens, None, np.full(2, 0.05), 0.01 * np.eye(2), cfg, progress=False)
    assert res.after_warmup("divergent").sum() == 0
    z = res.samples()
    assert np.all((z > 0) & (z < 1))                      # stored in z, inside the box
    assert abs(np.mean(z) - halfnorm.mean(scale=0.1)) < 0.02 and abs(np.std(z) - halfnorm.std(scale=0.1)) < 0.02
    wall = run_nuts(dens, None, np.full(2, 0.05), 0.01 * np.eye(2), _cfg(chains=2, warmup=100, max_samples=300,
                    min_ess=1e6, transform="none"), progress=False)
    assert wall.after_warmup("divergent").sum() > 10      # in z the trajectories hit the wall
    from fitting.posterior.nuts import from_unbounded, to_unbounded
    np.testing.assert_allclose(from_unbounded(to_unbounded(z[:5], box), box), z[:5], rtol=1e-9)
