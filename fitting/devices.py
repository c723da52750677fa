"""One JAX device per CPU core, so that a posterior's walkers run on every core.

A batch of walkers evaluated in one compiled call runs as one program, and XLA:CPU spreads one
program's kernels over its cores poorly (short kernels wait on each other's thread hand-offs;
:mod:`clothjax.cpu`). Split into one host device per core (XLA's
``--xla_force_host_platform_device_count``), :func:`fitting.posterior_density.ensemble_log_prob`
gives each device an equal slice of the walkers and the cores work side by side.

The flag is read when JAX starts its backend, so :func:`split_cpu_into_cores` must run before
the first computation or device query; the command-line entry points call it first. It changes
nothing on an accelerator (the flag is the host platform's) and nothing a fit computes: every
other program runs on the first device, as before.
"""

from __future__ import annotations

import os

FLAG = "--xla_force_host_platform_device_count"


def split_cpu_into_cores(n: int | None = None) -> int:
    """Ask XLA for ``n`` host devices (default: the cores this process may run on), unless
    ``XLA_FLAGS`` already names a count or JAX's backend has started (then it changes nothing).
    Returns the count asked for, or 0 where nothing was changed."""
    from clothjax.jax_private import PRIVATE

    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG in flags or (PRIVATE is not None and PRIVATE.backends_are_initialized()):
        return 0
    n = len(os.sched_getaffinity(0)) if n is None else int(n)
    if n < 2:
        return 0
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}={n}".strip()
    return n
