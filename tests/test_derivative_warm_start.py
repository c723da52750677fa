"""Warm-started derivative solves (``SolverConfig.derivative_warm_start``): the same
derivatives as cold-started ones, in both modes and batched, from fewer CG iterations."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import clothjax as cj
import clothjax.mpcg as mpcg
from clothjax.params import PARAM_FIELDS

from .helpers import perturbed_grid

_MESH = perturbed_grid(5, 5, permute=True)[0]
_uv = np.asarray(_MESH.uv)
_top = np.flatnonzero(np.isclose(_uv[:, 1], _uv[:, 1].max()))
MODEL = cj.make_model(_MESH, pins=[_top[np.argmin(_uv[_top, 0])], _top[np.argmax(_uv[_top, 0])]])
P0 = cj.ClothParams()
# Converged forward solves too: at the default cg_tol 0.01, a different compiled program
# (forward mode, a recomputed chunk) can move where a forward solve stops, and with it the
# derivatives (benchmarks/RESULTS.md).
# Double-precision derivative solves, so that each is one pcg call whose iterations the test
# can count (mixed-precision ones are tests/test_refined_pcg.py's).
WARM = cj.SolverConfig(jacobian="projected", cg_tol=1e-10, derivative_cg_tol=1e-11,
                       derivative_precision="double")
COLD = dataclasses.replace(WARM, derivative_warm_start=False)


def _loss(params, solver):
    out = cj.simulate(MODEL, params, cj.initial_state(MODEL), dt=5e-3, n_frames=6, substeps=5,
                      solver=solver)
    return jnp.mean(out.x[:, :, 2] ** 2) + 1e-2 * jnp.mean(out.v[-1] ** 2)


def _close(a, b, rtol):
    for name in PARAM_FIELDS:
        x, y = float(getattr(a, name)), float(getattr(b, name))
        assert abs(x - y) <= rtol * max(abs(y), 1e-12), (name, x, y)


def test_warm_started_cotangent_solves_give_the_same_gradient_from_fewer_iterations(monkeypatch):
    # Record each derivative solve (the only pcg calls that guard their guess): its
    # iterations and whether it started from a nonzero guess. The patched pcg is traced
    # because no other test compiles these solver configurations. (Warm-started tangent
    # solves are checked by tests/test_gradients.py, whose jacfwd uses them by default and
    # must match reverse mode to 1e-8 and central differences.)
    seen = {True: [], False: [], None: []}
    original = mpcg.pcg

    def recording_pcg(op, rhs, precond, y0, *, tol, max_iter, guard_guess=False):
        y, info = original(op, rhs, precond, y0, tol=tol, max_iter=max_iter, guard_guess=guard_guess)
        if guard_guess:
            jax.debug.callback(lambda it, g: seen[key].append((int(it), bool(g))),
                               info.iterations, jnp.any(y0 != 0))
        return y, info

    monkeypatch.setattr(mpcg, "pcg", recording_pcg)
    grads = {}
    for key in (True, False):
        grads[key] = jax.grad(_loss)(P0, WARM if key else COLD)
    _close(grads[True], grads[False], 1e-7)
    warm, cold = np.asarray(seen[True]), np.asarray(seen[False])
    assert warm.shape == cold.shape == (30, 2)
    assert not cold[:, 1].any()
    # The last step's solve has no later one to start from; the second-last starts from it.
    assert warm[1:, 1].all() and not warm[0, 1]
    assert warm[:, 0].sum() < 0.97 * cold[:, 0].sum(), (warm[:, 0].sum(), cold[:, 0].sum())

    # Batched over walkers (each carries its own warm starts), against one walker at a time.
    key = None
    params = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), P0).replace(
        k_stretch=jnp.array([float(P0.k_stretch), 150.0]))
    batched = jax.vmap(lambda p: jax.grad(_loss)(p, WARM))(params)
    _close(jax.tree_util.tree_map(lambda a: a[0], batched), grads[True], 1e-7)
    _close(jax.tree_util.tree_map(lambda a: a[1], batched), jax.grad(_loss)(P0.replace(k_stretch=150.0), WARM),
           1e-7)


def test_derivative_warm_start_is_validated():
    with pytest.raises(ValueError, match="derivative_warm_start"):
        cj.SolverConfig(derivative_warm_start=1)
