"""What a fit returns: its result codes, each window stage's result, each start's run.

:class:`ResultCode` is the fit's failure-as-a-value, in the spirit of diffrax's ``RESULTS``: a
stage ends with one code, serialised by name (``"converged"``, ``"max_steps"``, …) in
``fit.json`` and the checkpoint.
"""

from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass, field


class ResultCode(enum.StrEnum):
    """How a stage ended. ``running``: not yet; ``converged``: the solver's test was met;
    ``max_steps``: the step cap; ``stalled``: no accepted step in ``stall_steps`` tries;
    ``solver_error``: a linear solve or line search failed; ``simulation_failed``: every
    rollout at the constants fails; ``derivative_failed``: the rollout runs but its Jacobian
    is not finite; ``nothing_to_fit``: no free parameter."""

    running = "running"
    converged = "converged"
    max_steps = "max_steps"
    stalled = "stalled"
    solver_error = "solver_error"
    simulation_failed = "simulation_failed"
    derivative_failed = "derivative_failed"
    nothing_to_fit = "nothing_to_fit"


@dataclass
class StageResult:
    """One window stage: ``window`` (fitted frames), steps taken and accepted, final θ and loss
    (½‖r‖²), whether the solver's test was met, its result ``code`` (:class:`ResultCode`)
    and why it stopped, in words."""

    window: int
    steps: int
    accepted: int
    theta: list
    loss: float
    converged: bool
    reason: str
    code: ResultCode = ResultCode.running


@dataclass
class FitRun:
    """One start of a fit: its θ₀, the stages, and the history of every step (dicts of
    ``stage``, ``window``, ``step``, ``theta`` (the point evaluated), ``loss`` there,
    ``accepted``, ``best_loss``)."""

    start: int
    theta0: list
    stages: list[StageResult] = field(default_factory=list)
    history: list[dict] = field(default_factory=list)
    final_eval: tuple | None = field(default=None, repr=False, compare=False)
    """(r, J, rollout) at the final θ over the whole window, when the optimiser kept them
    (Levenberg–Marquardt); not checkpointed."""

    @property
    def done(self) -> bool:
        return bool(self.stages) and self.stages[-1].code != ResultCode.running

    @property
    def final(self) -> StageResult:
        return self.stages[-1]


def to_jsonable(run: FitRun) -> dict:
    return {"start": run.start, "theta0": run.theta0, "stages": [asdict(s) for s in run.stages],
            "history": run.history}


def from_jsonable(d: dict) -> FitRun:
    """The inverse of :func:`to_jsonable`, after strict JSON (a ``null`` loss is NaN again;
    the ``*_reason`` notes are dropped)."""
    def stage(s: dict) -> StageResult:
        kw = {k: v for k, v in s.items() if k in StageResult.__dataclass_fields__}
        kw["loss"] = math.nan if kw["loss"] is None else kw["loss"]
        return StageResult(**{**kw, "code": ResultCode[kw["code"]]})

    history = [{k: (math.nan if (k == "loss" and v is None) else v) for k, v in h.items() if not k.endswith("_reason")}
               for h in d["history"]]
    return FitRun(start=d["start"], theta0=d["theta0"], stages=[stage(s) for s in d["stages"]], history=history)


def best_run(runs: list[FitRun]) -> FitRun:
    """The start with the lowest final loss (a non-finite loss never wins)."""
    return min(runs, key=lambda r: r.final.loss if math.isfinite(r.final.loss) else math.inf)
