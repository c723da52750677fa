"""The discretisation check: the constants one Gauss–Newton step moves to at h/2."""

import numpy as np

from fitting.config import load_config
from fitting.optimise.discretisation import half_step_check
from fitting.pipeline import prepare

from .synthetic_scenes import SEVEN, fabric, truth_values, write_fabric


def test_half_step_moves_constants_that_depend_on_the_timestep(tmp_path, swing_capture):
    """The tiny swing was simulated by backward Euler at h = 5 ms, whose numerical damping the
    constants absorb; at h/2 the integrator damps less, so the truth's constants no longer fit
    and the step moves them: the drag, which carries the swing's damping, by percents, far
    beyond an SE of 10⁻⁴ ("not converged in h"), while a constant with an SE of 10 in log units
    is "converged in h" whatever its change; a constant held (not determined) has no change."""
    d = fabric(swing_capture, parameters={k: {"init": float(v)} for k, v in zip(SEVEN, truth_values())})
    d["simulation"] = {**d["simulation"], "dt": 0.0025}
    prepared = prepare(load_config(write_fabric(tmp_path / "half.yaml", d)))
    theta = prepared.free.theta0()
    se = np.full(len(SEVEN), 1e-4)
    se[SEVEN.index("k_bend")] = 10.0
    out = half_step_check(prepared.problem, prepared.free, theta, se)
    assert out["ok"] and out["loss_at_h2"] > 0 and set(out["constants"]) == set(SEVEN)
    drag = out["constants"]["k_drag"]
    assert abs(drag["change_at_h2"]) > 0.01 and drag["verdict"] == "not converged in h", drag
    assert np.isclose(drag["value_at_h2"], 0.1 * (1 + drag["change_at_h2"]))
    assert out["constants"]["k_bend"]["verdict"] == "converged in h"
    held = half_step_check(prepared.problem, prepared.free, theta, se, held=np.array([n == "d_bend" for n in SEVEN]))
    assert held["constants"]["d_bend"]["change_at_h2"] is None
    assert held["constants"]["d_bend"]["verdict"] == "held (not determined)"
