"""The fitted coordinates θ: which constants are free, in log or linear units, their bounds.

:class:`FreeParameters` is the one object that converts between θ and the constants' natural
values, for the optimiser (θ and its box), the covariance (standard errors and intervals in
natural units), the posterior (its sampled coordinates) and the report. θ holds the free
``ClothParams`` fields (their logs, by default), then the ``n_calibration`` capture-calibration
nuisances (0 or 4: the capture's scale error in per mille and its offset in mm,
:meth:`Problem.to_sim_frame <fitting.model.problem.Problem.to_sim_frame>`), then the
``n_correction`` coefficients (mm) of the smooth initial-position correction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fitting.config import ParameterConfig


@dataclass(frozen=True)
class FreeParameters:
    """The free part of θ: constant ``names``, whether each is fitted in ``log``, its
    ``init`` and ``lower``/``upper`` bounds (natural units; ±inf where unbounded), and the
    numbers of capture-calibration nuisances ``n_calibration`` and of correction coefficients
    ``n_correction`` (after the constants, in that order)."""

    names: tuple[str, ...]
    log: tuple[bool, ...]
    init: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    n_correction: int = 0
    n_calibration: int = 0

    @classmethod
    def from_specs(cls, specs: dict[str, ParameterConfig], n_correction: int = 0,
                   n_calibration: int = 0) -> "FreeParameters":
        free = [(k, s) for k, s in specs.items() if s.fixed is None]
        return cls(names=tuple(k for k, _ in free), log=tuple(s.log for _, s in free),
                   init=np.array([s.init for _, s in free], float),
                   lower=np.array([s.bounds[0] if s.bounds else 0.0 for _, s in free], float),
                   upper=np.array([s.bounds[1] if s.bounds else np.inf for _, s in free], float),
                   n_correction=n_correction, n_calibration=n_calibration)

    @property
    def size(self) -> int:
        return len(self.names) + self.n_calibration + self.n_correction

    @property
    def calibration_slice(self) -> slice:
        """Where the capture-calibration nuisances sit in θ."""
        return slice(len(self.names), len(self.names) + self.n_calibration)

    @property
    def correction_slice(self) -> slice:
        """Where the initial-position correction coefficients sit in θ."""
        return slice(len(self.names) + self.n_calibration, self.size)

    def _forward(self, values):
        return np.array([np.log(v) if lg else v for v, lg in zip(values, self.log)], float)

    def to_theta(self, values: np.ndarray, correction: np.ndarray | None = None) -> np.ndarray:
        """θ from natural values of the constants (and correction coefficients, mm); the
        calibration nuisances at 0 (no scale error, no offset)."""
        c = np.zeros(self.n_correction) if correction is None else np.ravel(correction)
        return np.concatenate([self._forward(np.asarray(values, float)), np.zeros(self.n_calibration), c])

    def values(self, theta) -> np.ndarray:
        """The constants' natural values from θ."""
        th = np.asarray(theta, float)[:len(self.names)]
        return np.array([np.exp(t) if lg else t for t, lg in zip(th, self.log)])

    def theta_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box bounds on θ (±inf where none; nuisances and correction coefficients are unbounded)."""
        with np.errstate(divide="ignore"):
            lo = self._forward(self.lower)
            hi = self._forward(self.upper)
        pad = np.full(self.n_calibration + self.n_correction, np.inf)
        return np.concatenate([lo, -pad]), np.concatenate([hi, pad])

    def theta0(self) -> np.ndarray:
        return self.to_theta(self.init)

    def natural_se(self, theta, se_theta) -> np.ndarray:
        """Standard errors in natural units from SEs in θ: c·SE(log c) for a log constant."""
        v = self.values(theta)
        se = np.asarray(se_theta, float)[:len(self.names)]
        return np.array([vi * si if lg else si for vi, si, lg in zip(v, se, self.log)])

    def relative_se(self, theta, se_theta) -> np.ndarray:
        """SE / |value| (for a log constant, SE(log c) itself); inf where the value is 0."""
        v = self.values(theta)
        se = np.asarray(se_theta, float)[:len(self.names)]
        return np.array([si if lg else (si / abs(vi) if vi != 0 else math.inf)
                         for vi, si, lg in zip(v, se, self.log)])

    def interval(self, theta, se_theta, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]:
        """θ̂ ± z·SE mapped to natural units: c·exp(±z·SE) for a log constant, c ± z·SE else
        (an SE so large that exp overflows gives an upper end of inf)."""
        v = self.values(theta)
        se = np.asarray(se_theta, float)[:len(self.names)]
        with np.errstate(over="ignore"):        # an undetermined constant's interval reaches 0 or inf
            lo = np.array([vi * np.exp(-z * si) if lg else vi - z * si for vi, si, lg in zip(v, se, self.log)])
            hi = np.array([vi * np.exp(z * si) if lg else vi + z * si for vi, si, lg in zip(v, se, self.log)])
        return lo, hi
