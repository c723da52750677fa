"""The fit's intervals: the frame-block sandwich under correlated errors, and what data cannot pin."""

from types import SimpleNamespace

import numpy as np

from fitting.model.parameters import FreeParameters
from fitting.optimise.covariance import gauss_newton, unidentified


def _linear(names=("a", "b")) -> FreeParameters:
    n = len(names)
    return FreeParameters(names=tuple(names), log=(False,) * n, init=np.ones(n), lower=np.full(n, -np.inf),
                          upper=np.full(n, np.inf))


def test_sandwich_intervals_cover_under_frame_correlated_errors_where_gauss_newton_does_not():
    """y = a + b·x_k + e with a shared error per frame k (as a frame's stereo errs together) and a
    regressor that is constant within a frame: the residuals are far from independent. Over 300
    replicates the frame-block sandwich's 95 % intervals on b cover about 95 % of the time (the
    finite-K correction leaves it a little under), Gauss–Newton's far less."""
    rng = np.random.default_rng(0)
    K, m = 40, 30
    blocks = np.repeat(np.arange(K), m)
    problem = SimpleNamespace(residual_frames=lambda: blocks)
    hits = {"sandwich": 0, "gauss_newton": 0}
    for _ in range(300):
        xk = rng.normal(size=K)
        X = np.stack([np.ones(K * m), xk[blocks]], axis=1)
        e = rng.normal(size=K)[blocks] + 0.3 * rng.normal(size=K * m)
        y = X @ np.array([1.0, 2.0]) + e
        beta = np.linalg.lstsq(X, y, rcond=None)[0]
        r, J = X @ beta - y, X
        for how in hits:
            c = gauss_newton(problem, _linear(), beta, r=r, J=J, intervals=how)["constants"]["b"]
            lo, hi = c["interval_95"]
            hits[how] += lo <= 2.0 <= hi
    assert 0.88 <= hits["sandwich"] / 300 <= 0.99, hits
    assert hits["gauss_newton"] / 300 < 0.5, hits


def test_a_parameter_the_residuals_ignore_is_not_determined_not_exact():
    """A column of J that is zero (an offset the scene is invariant to) or a pair of columns that
    only their sum enters: the pseudo-inverse would give them zero variance; they get infinite
    SEs and the verdict "not determined", and the determined one keeps its SE."""
    rng = np.random.default_rng(1)
    J = rng.normal(size=(60, 3))
    J[:, 1] = 0.0
    assert unidentified(J).tolist() == [False, True, False]
    J2 = rng.normal(size=(60, 3))
    J2[:, 2] = J2[:, 1]
    assert unidentified(J2).tolist() == [False, True, True]
    unc = gauss_newton(None, _linear(("a", "b", "c")), np.full(3, 10.0), r=rng.normal(size=60), J=J)
    assert np.isinf(unc["constants"]["b"]["se"]) and unc["constants"]["b"]["verdict"] == "not determined"
    assert np.isfinite(unc["constants"]["a"]["se"]) and unc["constants"]["a"]["verdict"] != "not determined"
