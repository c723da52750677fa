"""Posteriors: the stopping rule, resume after a kill, the prior's support and Jacobians,
the sampled-noise normaliser, the posterior section's errors, and the CLI on the tiny swing."""

from __future__ import annotations

import json
import math

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting.config import ConfigError, dump_config, load_config
from fitting.posterior.density import (VMAP_MAX_VERTICES, LogDensity, _ensemble, build_density, ensemble_devices,
                                       ensemble_log_prob, ensemble_mode, log_z3_huber, with_coordinates)
from fitting.posterior.emcee import burn_thin, run_emcee, stop_rule

from .synthetic_scenes import SEVEN, fabric, make_capture, truth_values, write_fabric

COV = np.array([[1.0, 0.8], [0.8, 1.0]])
PREC = np.linalg.inv(COV)


def gaussian(z):
    z = np.asarray(z)
    return -0.5 * np.einsum("bi,ij,bj->b", z, PREC, z)


def _p0(w=16, d=2, seed=0):
    return np.random.default_rng(seed).normal(size=(w, d)) * 0.1


def test_stop_rule():
    tau = np.array([10.0, 20.0])
    assert stop_rule(1001, tau, tau * 1.005, factor=50, rtol=0.01)
    assert not stop_rule(999, tau, tau, factor=50, rtol=0.01)           # N ≤ 50 τ for the slow coordinate
    assert not stop_rule(5000, tau, tau * 1.02, factor=50, rtol=0.01)     # τ still moving by 2 %
    assert not stop_rule(5000, tau, None, factor=50, rtol=0.01)           # no previous estimate yet
    assert not stop_rule(5000, np.array([10.0, np.nan]), tau, factor=50, rtol=0.01)
    assert burn_thin([10.0, 20.0]) == (40, 5)


def test_emcee_stops_by_the_rule_and_samples_the_target(tmp_path):
    res = run_emcee(gaussian, _p0(), tmp_path / "g.h5", "run", max_steps=20000, check_every=100, progress=False)
    assert res.converged and "converged" in res.reason
    n, (t_prev, t_last) = res.iterations, (res.tau_history[-2][1], res.tau_history[-1][1])
    assert n % 100 == 0 and n > 50 * max(t_last) and n < 20000
    assert np.all(np.abs(np.subtract(t_prev, t_last)) < 0.01 * np.asarray(t_last))
    # the check before the last did not stop: either too short or τ still moving
    n_prev = res.tau_history[-2][0]
    assert not stop_rule(n_prev, res.tau_history[-2][1], res.tau_history[-3][1], factor=50, rtol=0.01)
    cov = np.cov(res.samples().T)
    assert np.allclose(cov, COV, atol=0.15), cov
    capped = run_emcee(gaussian, _p0(), tmp_path / "g.h5", "capped", max_steps=300, check_every=100, progress=False)
    assert not capped.converged and capped.iterations == 300 and "max_steps" in capped.reason


def test_differential_evolution_moves_sample_the_target(tmp_path):
    res = run_emcee(gaussian, _p0(), tmp_path / "de.h5", "run", max_steps=20000, check_every=100, moves="de",
                    progress=False)
    assert res.converged
    z = res.samples()
    assert np.allclose(np.cov(z.T), COV, atol=0.15) and np.allclose(z.mean(0), 0.0, atol=0.15)
    with pytest.raises(ValueError, match="moves must be one of"):
        run_emcee(gaussian, _p0(), tmp_path / "bad.h5", "run", max_steps=10, moves="walk", progress=False)


def test_killed_run_resumes_where_it_stopped(tmp_path):
    kw = dict(max_steps=400, check_every=100, progress=False, fingerprint="a")
    whole = run_emcee(gaussian, _p0(), tmp_path / "whole.h5", "run", **kw)

    class Killed(Exception):
        pass

    def kill(it):
        if it == 250:
            raise Killed

    with pytest.raises(Killed):
        run_emcee(gaussian, _p0(), tmp_path / "k.h5", "run", on_step=kill, **kw)
    import emcee

    assert emcee.backends.HDFBackend(str(tmp_path / "k.h5"), name="run", read_only=True).iteration == 250
    resumed = run_emcee(gaussian, _p0(seed=99), tmp_path / "k.h5", "run", resume=True, **kw)
    assert resumed.iterations == 400
    assert np.array_equal(resumed.chain, whole.chain)          # the same random stream, continued
    assert [h[0] for h in resumed.tau_history] == [100, 200, 300, 400]
    again = run_emcee(gaussian, _p0(), tmp_path / "k.h5", "run", resume=True, **kw)   # finished: read back
    assert np.array_equal(again.chain, whole.chain)
    with pytest.raises(ValueError, match="different configuration"):
        run_emcee(gaussian, _p0(), tmp_path / "k.h5", "run", resume=True, **{**kw, "fingerprint": "b"})


def test_huber_normaliser_matches_quadrature():
    from scipy.integrate import quad

    for c in (0.5, 1.5, 3.0, 20.0):
        rho = lambda y: 0.5 * y * y if y <= c else c * (y - 0.5 * c)  # noqa: E731
        f = lambda y: 4 * math.pi * y * y * math.exp(-rho(y))  # noqa: E731
        z = quad(f, 0, c)[0] + quad(f, c, np.inf)[0]
        assert float(log_z3_huber(c)) == pytest.approx(math.log(z), rel=1e-9)
    assert float(log_z3_huber(50.0)) == pytest.approx(1.5 * math.log(2 * math.pi), rel=1e-12)


def _density(**kw) -> LogDensity:
    base = dict(lower=jnp.array([1.0, 0.1]), upper=jnp.array([100.0, 10.0]), noise_lower=jnp.asarray(0.1),
                noise_upper=jnp.asarray(10.0), counts=jnp.array([10.0, 0.0, 0.0]),
                robust_c=jnp.array([2.0, 2.0, 2.0]), s2=jnp.asarray(1.0), names=("a", "b"), fit_log=(True, True),
                log_coords=True, log_uniform=True, sample_noise=False, robust="none")
    return LogDensity(**{**base, **kw})


def test_prior_support_and_jacobians():
    d = _density()
    inside, outside = jnp.log(jnp.array([10.0, 1.0])), jnp.log(jnp.array([200.0, 1.0]))
    assert float(d.log_prior(inside)) == 0.0 and float(d.log_prior(outside)) == -np.inf
    # log-uniform in linear coordinates: p(c) ∝ 1/c; uniform in log coordinates: p(log c) ∝ c
    lin = _density(log_coords=False)
    assert float(lin.log_prior(jnp.array([10.0, 2.0]))) == pytest.approx(-math.log(20.0))
    assert float(lin.log_prior(jnp.array([10.0, 20.0]))) == -np.inf
    uni = _density(log_uniform=False)
    assert float(uni.log_prior(inside)) == pytest.approx(math.log(10.0))
    # a sampled noise scale: Gaussian normaliser −3 n log s; its prior box is enforced too
    sn = _density(sample_noise=True)
    z = jnp.concatenate([inside, jnp.log(jnp.array([2.0]))])
    assert float(sn.log_likelihood(8.0, z)) == pytest.approx(-8.0 / 4 - 30 * math.log(2.0))
    assert float(sn.log_prior(jnp.concatenate([inside, jnp.log(jnp.array([20.0]))]))) == -np.inf
    hub = _density(sample_noise=True, robust="huber")
    expect = -2.0 - 30 * math.log(2.0) - 10 * (float(log_z3_huber(1.0)) - float(log_z3_huber(2.0)))
    assert float(hub.log_likelihood(8.0, z)) == pytest.approx(expect)


def test_posterior_section_errors(tmp_path, swing_capture):
    d = fabric(swing_capture)
    d["posterior"] = {"walkers": 15}
    with pytest.raises(ConfigError, match="posterior.walkers"):
        load_config(write_fabric(tmp_path / "a.yaml", d))
    d["posterior"] = {"stopping": 3}
    with pytest.raises(ConfigError, match="posterior.stopping"):
        load_config(write_fabric(tmp_path / "b.yaml", d))
    d["posterior"] = {"noise_bounds": [2, 3]}
    with pytest.raises(ConfigError, match="noise_bounds"):
        load_config(write_fabric(tmp_path / "c.yaml", d))
    from fitting.pipeline import prepare

    d["posterior"] = {}
    cfg = load_config(write_fabric(tmp_path / "d.yaml", d))            # the default constants have no bounds
    _, _, free, problem, _ = prepare(cfg)
    with pytest.raises(ConfigError, match=r"fit\.parameters\.k_stretch\.bounds"):
        build_density(cfg.posterior, free, problem)


def _bounded(capture, **post):
    params = {k: {"init": float(v), "bounds": [float(v) / 10, float(v) * 10]} for k, v in zip(SEVEN, truth_values())}
    d = fabric(capture, parameters=params, optimiser={"windows": "all"}, loss={"features": {"noise_mm": 1.0}})
    d["posterior"] = post
    return d


def test_cli_samples_the_tiny_swing_and_writes_every_output(tmp_path):
    from fitting.posterior.__main__ import main
    from fitting.pipeline import prepare

    cap = make_capture(tmp_path / "cap", features={"per_frame": 60, "noise_mm": 1.0, "seed": 3})
    d = _bounded(cap, walkers=16, max_steps=40, check_every=20, runs=2)
    d["output"] = str(tmp_path / "out")
    path = write_fabric(tmp_path / "fabric.yaml", d)
    # priors outside the bounds are rejected: −inf there, finite inside, in one compiled call
    cfg = load_config(path)
    _, _, free, problem, _ = prepare(cfg)
    dens = build_density(cfg.posterior, free, problem)
    lin = with_coordinates(dens, "linear")
    assert dens.log_coords and not lin.log_coords and with_coordinates(lin, "log").log_coords
    z = np.tile(np.log(truth_values()), (8, 1))
    z[3:] += np.random.default_rng(0).normal(0, 0.02, (5, 7))
    z[1, 0] += math.log(20.0)                       # k_stretch 20x the truth: 2x past its upper bound
    z[2, 6] -= math.log(11.0)                       # k_drag below its lower bound
    lp = ensemble_log_prob(dens, problem, z, "map")
    assert np.isfinite(lp[[0, 3, 4, 5, 6, 7]]).all() and lp[1] == -np.inf and lp[2] == -np.inf
    # the walkers were shared over the two host devices (conftest); one device gives the same
    # (to the solver's roundoff: it is another compiled program)
    assert ensemble_devices(len(z)) == 2 and ensemble_devices(7) == 1
    np.testing.assert_allclose(np.asarray(_ensemble(dens, problem, jnp.asarray(z), "map", 1)), lp, rtol=1e-9)

    # a fit.json for this configuration is reused (the truth, 10 % standard errors, uncorrelated)
    out = tmp_path / "out"
    out.mkdir()
    fit_doc = {"configuration": dump_config(cfg), "converged": True, "noise_scale_squared": 1.0,
               "optimiser": {"best_start": 0, "starts": [{"start": 0, "stages": [{"theta": list(z[0])}]}]},
               "constants": {n: {"value": float(v), "se_log": 0.1, "se": 0.1 * float(v)}
                             for n, v in zip(SEVEN, truth_values())},
               "correlation": {"names": list(SEVEN), "matrix": np.eye(7).tolist()}}
    (out / "fit.json").write_text(json.dumps(fit_doc))
    assert main([str(path), "--quiet"]) == 0
    assert json.loads((out / "fit.json").read_text()) == fit_doc          # not refitted
    for name in ("posterior.h5", "posterior.json", "posterior.md", "corner.png", "marginals.png",
                 "trace.png", "tau.png"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "posterior.json").read_text())
    em = doc["emcee"]
    assert len(em["runs"]) == 2 and all(r["iterations"] == 40 for r in em["runs"])
    assert not em["converged"] and "max_steps" in em["runs"][0]["reason"]     # 40 steps are far from 50 τ
    assert set(em["rhat"]) == {f"log {n}" for n in SEVEN} and em["rhat_over"].startswith("2 independent")
    assert em["ess_per_second"] > 0 and "nuts" not in doc
    for n in SEVEN:
        q = em["summary"][n]
        assert q["q05"] < q["q50"] < q["q95"]
        lo, hi = free.lower[free.names.index(n)], free.upper[free.names.index(n)]
        assert lo <= q["q05"] and q["q95"] <= hi
        assert em["laplace"][n]["laplace_sd"] > 0
    # the well-determined drag constant lies inside its 90 % interval
    assert em["summary"]["k_drag"]["q05"] < 0.1 < em["summary"]["k_drag"]["q95"]
    with h5py.File(out / "posterior.h5", "r") as h:
        assert set(h) == {"emcee_run0", "emcee_run1"} and h["emcee_run0"]["chain"].shape == (40, 16, 7)
    md = (out / "posterior.md").read_text()
    assert "effective samples/s" in md and "![corner.png](corner.png)" in md
    assert doc["sampler"]["used"] == "emcee" and "**Sampler: emcee.** emcee stays the default" in md


def test_a_chain_that_never_moved_has_no_effective_samples():
    from fitting.posterior.diagnostics import arviz_diagnostics
    rng = np.random.default_rng(0)
    draws = np.stack([np.full((2, 40), 1.5), rng.standard_normal((2, 40))], axis=-1)  # (chains, draws, 2)
    d = arviz_diagnostics(draws, ["stuck", "moving"])
    assert d["stuck"]["ess_bulk"] == 0.0 and d["stuck"]["ess_tail"] == 0.0 and np.isnan(d["stuck"]["rhat"])
    assert d["moving"]["ess_bulk"] > 10


def test_auto_ensemble_batches_small_cloths_and_loops_over_large_ones_on_a_cpu():
    assert ensemble_mode("auto", VMAP_MAX_VERTICES, "cpu") == "vmap"
    assert ensemble_mode("auto", VMAP_MAX_VERTICES + 1, "cpu") == "map"
    assert ensemble_mode("auto", 10_000, "gpu") == "vmap"
    assert ensemble_mode("vmap", 10_000, "cpu") == "vmap" and ensemble_mode("map", 4, "gpu") == "map"


def test_cpu_configuration_changes_nothing_once_the_backend_started(monkeypatch):
    import os

    from clothjax.runtime import configure_cpu

    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")
    jax.devices()                                            # the backend has started
    assert configure_cpu() == [] and os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=0"


def test_cpu_configuration_adds_only_the_flags_not_named(monkeypatch):
    import os

    from clothjax.jax_private import PRIVATE
    from clothjax import runtime as devices

    if PRIVATE is not None:                                  # as before JAX's backend starts
        monkeypatch.setattr(PRIVATE, "backends_are_initialized", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3")
    assert devices.configure_cpu() == [devices.CLASSIC_EMITTERS]
    assert os.environ["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=3", devices.CLASSIC_EMITTERS]
    monkeypatch.setenv("XLA_FLAGS", "")
    assert devices.configure_cpu(n=4) == [devices.CLASSIC_EMITTERS, f"{devices.DEVICE_COUNT}=4"]
    assert devices.configure_cpu(n=4) == []                  # now named
    monkeypatch.setenv("XLA_FLAGS", "")
    assert devices.configure_cpu(split=False, n=4) == [devices.CLASSIC_EMITTERS]
