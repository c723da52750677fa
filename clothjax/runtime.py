"""How a command-line run sets JAX up: float64, the on-disk compilation cache, and XLA:CPU's
flags (faster compiles, one JAX device per core). Every entry point calls :func:`setup_jax` first.

* **Classic emitters** (``--xla_cpu_use_fusion_emitters=false``). A fit compiles a rollout,
  its forward-mode Jacobian and its gradient, and XLA:CPU's newer (MLIR) fusion emitters take
  about twice as long to compile them as its classic ones, for no faster run
  (``benchmarks/RESULTS.md``, "Test suite" and "posterior").
* **One host device per core** (``--xla_force_host_platform_device_count``). A batch of
  walkers evaluated in one compiled call runs as one program, and XLA:CPU spreads one
  program's kernels over its cores poorly (:mod:`clothjax.cpu`). Split into one device per
  core, :func:`fitting.posterior.density.ensemble_log_prob` gives each device an equal slice
  of the walkers, and the cores work side by side. Every other program runs on the first
  device, as before; on an accelerator the flag changes nothing (it is the host platform's).

Both are read when JAX starts its backend, so :func:`configure_cpu` must run before the first
computation or device query; :func:`setup_jax` does that first.
"""

from __future__ import annotations

import os
from pathlib import Path

CLASSIC_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
DEVICE_COUNT = "--xla_force_host_platform_device_count"


def configure_cpu(*, split: bool = True, n: int | None = None) -> list[str]:
    """Add the classic-emitter flag and (``split``) ``n`` host devices (default: the cores this
    process may run on) to ``XLA_FLAGS``. A flag ``XLA_FLAGS`` already names is left as it is,
    and nothing changes once JAX's backend has started. Returns the flags added."""
    from .jax_private import PRIVATE

    if PRIVATE is not None and PRIVATE.backends_are_initialized():
        return []
    flags = os.environ.get("XLA_FLAGS", "")
    added = []
    if CLASSIC_EMITTERS.split("=")[0] not in flags:
        added.append(CLASSIC_EMITTERS)
    n = len(os.sched_getaffinity(0)) if n is None else int(n)
    if split and n > 1 and DEVICE_COUNT not in flags:
        added.append(f"{DEVICE_COUNT}={n}")
    if added:
        os.environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()
    return added


def enable_compilation_cache() -> None:
    """Keep compiled XLA programs on disk (``$CLOTHJAX_JAX_CACHE``, default
    ``~/.cache/clothjax/jax``; ``off`` disables it), so a second fit of a scene of the same
    size starts without recompiling the rollout and its derivatives."""
    import jax

    where = os.environ.get("CLOTHJAX_JAX_CACHE", str(Path.home() / ".cache" / "clothjax" / "jax"))
    if where.lower() in ("off", "0", "none", ""):
        return
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def setup_jax(*, split: bool = False, n: int | None = None, cache: bool = True) -> None:
    """The one JAX set-up of an entry point: XLA:CPU's flags (:func:`configure_cpu`, with
    ``split`` into ``n`` host devices), float64, and (``cache``) the compilation cache. Call it
    before the first JAX computation; later calls change only what JAX still allows."""
    configure_cpu(split=split, n=n)
    import jax

    jax.config.update("jax_enable_x64", True)
    if cache:
        enable_compilation_cache()
