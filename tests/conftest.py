"""Test configuration: every test runs in float64 (developers' guide, style rule 8)."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The tests compile many programs and run each briefly, so compile time is what they cost:
# LLVM's optimisation passes cost more than they save at run time, and XLA:CPU's fusion
# emitters (MLIR) take about twice as long to compile a rollout as its classic ones
# (benchmarks/RESULTS.md, "Test suite"). Read when JAX starts its backend; test subprocesses
# inherit them.
# Two host devices, so that the posterior's walkers are shared over devices in the tests as
# they are in the command-line runs (fitting.devices); every other program runs on the first.
for _flag in ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false",
              "--xla_force_host_platform_device_count=2"):
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

# No on-disk compilation cache for the fitting CLI's runs in the tests: writing each program
# to it doubled a rollout test's compile time (92 s against 43 s).
os.environ.setdefault("CLOTHJAX_JAX_CACHE", "off")

import jax

jax.config.update("jax_enable_x64", True)
