"""Fitting the constants: window stages, the optimisers, the checkpoint, the covariance.

* :mod:`~fitting.optimise.stages`: :func:`run_fit`, every start over the window stages;
* :mod:`~fitting.optimise.solvers`: the compiled optimiser steps, r(θ) and J(θ);
* :mod:`~fitting.optimise.results`: :class:`ResultCode`, :class:`StageResult`, :class:`FitRun`;
* :mod:`~fitting.optimise.checkpoint`: :class:`Checkpoint`, what ``--resume`` reads;
* :mod:`~fitting.optimise.covariance`: the Gauss–Newton standard errors and verdicts.
"""

from fitting.optimise.checkpoint import Checkpoint
from fitting.optimise.covariance import gauss_newton, pinv_or_nan
from fitting.optimise.results import FitRun, ResultCode, StageResult, best_run
from fitting.optimise.solvers import gauss_newton_decrement, residuals_and_jacobian, rollout_at
from fitting.optimise.stages import run_fit, starts

__all__ = ["Checkpoint", "gauss_newton", "pinv_or_nan", "FitRun", "ResultCode", "StageResult", "best_run",
           "gauss_newton_decrement", "residuals_and_jacobian", "rollout_at", "run_fit", "starts"]
