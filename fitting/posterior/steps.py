"""A fit's problem rewritten with one simulator step per rollout frame.

``Problem.substeps`` and ``n_frames`` are static, so problems of one scene at different
timesteps h (same frame interval, ``interval/h`` substeps) compile separately. Rewritten with
one step per rollout frame and a common number of frames N, they differ only in arrays (dt,
the observed frames) and share one compilation: fitted frame k at rollout frame f of s
substeps becomes rollout frame (f + 1)·s − 1. The rollout runs only up to the last fitted
frame of the window (``clothjax.simulate(active_frames=)``), so at a large h the frames past
it cost nothing. Used by the timestep sweeps and the calibration replicates.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx

from fitting.model.problem import Problem


def one_step_per_frame(problem: Problem, n_steps: int) -> Problem:
    """``problem`` with ``substeps = 1`` and ``n_frames = n_steps`` (≥ the last fitted frame's
    step); the residuals are unchanged. Raises ``ValueError`` if ``n_steps`` is too short."""
    s = problem.substeps
    remap = lambda f: (f + 1) * s - 1  # noqa: E731
    p = eqx.tree_at(lambda q: (q.frame_index, q.features.frame, q.dense.frame), problem,
                    (remap(problem.frame_index), remap(problem.features.frame), remap(problem.dense.frame)))
    need = int(p.frame_index[-1]) + 1
    if need > n_steps:
        raise ValueError(f"one_step_per_frame: the fitted frames need {need} steps, more than n_steps = {n_steps}")
    return dataclasses.replace(p, substeps=1, n_frames=n_steps)
