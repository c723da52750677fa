"""Test configuration: every test runs in float64 (developers' guide, style rule 8)."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The tests compile many programs and run each briefly, so compile time is what they cost:
# LLVM's optimisation passes cost more than they save at run time. Read when JAX starts its
# backend; test subprocesses inherit it.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
# The command-line runs' XLA:CPU settings (clothjax.runtime): the classic emitters, which
# compile a rollout in about half the time, and two host devices, so that the posterior's
# walkers are shared over devices as they are there; every other program runs on the first.
from clothjax.runtime import configure_cpu  # noqa: E402

configure_cpu(n=2)

# No on-disk compilation cache for the fitting CLI's runs in the tests: writing each program
# to it doubled a rollout test's compile time (92 s against 43 s).
os.environ.setdefault("CLOTHJAX_JAX_CACHE", "off")

import jax

jax.config.update("jax_enable_x64", True)
