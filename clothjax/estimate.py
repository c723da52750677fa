"""A rollout's memory and time, estimated from the mesh and the step count before anything is built.

The model is coarse (within a factor of about two): a fixed cost of the runtime and the compiled
program, plus per vertex a working set for one implicit step and the stored frames, times one
plus the number of forward-mode tangents (a Jacobian by forward mode carries one per constant).
Its constants were measured on CPU in float64 (``cj.simulate`` of a pinned square sheet, 289 to
16,641 vertices, 100 steps; 2 shared cores): peak memory about 0.8 GB + 17 kB per vertex, and
about 5 ms + 25 µs per vertex for each step once compiled. :func:`check_fits` refuses what
cannot fit in the memory the machine has free.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from clothjax.errors import InputError

__all__ = ["RolloutCost", "rollout_cost", "available_memory", "check_fits"]

FIXED_BYTES = 0.8e9           # the runtime and the compiled programs
STEP_BYTES_PER_VERTEX = 17e3  # one implicit step's working set (matrix blocks, CG vectors, temporaries)
FRAME_BYTES_PER_VERTEX = 48   # positions and velocities of one stored frame, float64
STEP_SECONDS = 5e-3
STEP_SECONDS_PER_VERTEX = 25e-6


@dataclass(frozen=True)
class RolloutCost:
    """bytes: peak memory; seconds: one rollout once compiled; with the inputs it came from."""

    n_vertices: int
    n_steps: int
    n_frames: int
    tangents: int
    bytes: float
    seconds: float

    def describe(self) -> str:
        return (f"{self.n_vertices:,} vertices, {self.n_steps:,} steps, {self.n_frames:,} frames"
                + (f", {self.tangents} tangents" if self.tangents else "")
                + f": about {self.bytes / 1e9:.1f} GB of memory and {_duration(self.seconds)} per rollout")


def _duration(s: float) -> str:
    return f"{s:.1f} s" if s < 120 else (f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h")


def rollout_cost(n_vertices: int, n_steps: int, n_frames: int, *, tangents: int = 0) -> RolloutCost:
    """The estimate for a mesh of ``n_vertices`` stepped ``n_steps`` times, storing ``n_frames``,
    with ``tangents`` forward-mode tangents (0 for a plain rollout)."""
    per_vertex = STEP_BYTES_PER_VERTEX + FRAME_BYTES_PER_VERTEX * n_frames
    mem = FIXED_BYTES + n_vertices * per_vertex * (1 + tangents)
    sec = n_steps * (STEP_SECONDS + STEP_SECONDS_PER_VERTEX * n_vertices) * (1 + tangents)
    return RolloutCost(int(n_vertices), int(n_steps), int(n_frames), int(tangents), float(mem), float(sec))


def available_memory() -> float | None:
    """Bytes of memory free for a new process (``MemAvailable`` of /proc/meminfo); None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_fits(cost: RolloutCost, *, where: str, available: float | None = None) -> None:
    """Raise :class:`InputError` naming ``where`` (the key that sets the size) when ``cost`` needs
    more memory than is free (``available``, default :func:`available_memory`)."""
    free = available_memory() if available is None else available
    if free is not None and cost.bytes > free:
        raise InputError(f"{where}: the rollout would need about {cost.bytes / 1e9:.1f} GB of memory "
                         f"({cost.describe()}), more than the {free / 1e9:.1f} GB free; expected a "
                         f"coarser mesh or fewer steps")
