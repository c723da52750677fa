"""Result codes of a rollout: failures are values inside jit (diffrax's RESULTS style).

``simulate(..., throw=True)`` turns a failure into :class:`SimulationError` naming the
step and the force term that became non-finite; ``throw=False`` returns the code, so
one exploding walker of a vmapped batch does not kill the batch.
"""

from __future__ import annotations

from .forces import FORCE_TERMS

SUCCESS = 0
NONFINITE = 1
SOLVE_FAILED = 2
NEWTON_FAILED = 3

# What became non-finite first: the force terms, then the linear solve itself.
FAILURE_TERMS = FORCE_TERMS + ("linear solve", "initial state")


class SimulationError(RuntimeError):
    """A rollout produced NaN or Inf."""


def describe_failure(step: int, term: int, t: float, code: int = NONFINITE) -> str:
    if code == SOLVE_FAILED:
        return (f"simulation failed at step {step} (t = {t:.6g} s): the MPCG linear solve broke down "
                "(final relative residual above 1: the implicit system is not positive definite, "
                "typically stiff cloth under strong compression). Use SolverConfig(jacobian=\"projected\"), "
                "whose system is positive definite for any state, or a smaller timestep.")
    if code == NEWTON_FAILED:
        return (f"simulation failed at step {step} (t = {t:.6g} s): the Newton iterations did not converge "
                "the implicit step within SolverConfig.newton_iterations (the step's StepStats give the "
                "iterations and the final residual). Allow more iterations, a larger newton_tol, or a "
                "smaller timestep.")
    name = FAILURE_TERMS[term] if 0 <= term < len(FAILURE_TERMS) else "unknown"
    return (f"simulation became non-finite at step {step} (t = {t:.6g} s): the {name} "
            f"{'force ' if term < len(FORCE_TERMS) else ''}term exploded. Try a smaller "
            "timestep, larger damping, or check the parameters and initial state.")
