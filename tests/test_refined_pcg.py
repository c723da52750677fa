"""Mixed-precision derivative solves (``SolverConfig.derivative_precision="mixed"``): float32
CG inside float64 iterative refinement (``clothjax.mpcg.refined_pcg``) meets the float64
tolerance, finishes in float64 where float32 cannot help, and gives the derivatives of
float64 solves in both modes."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import clothjax as cj
from clothjax.mpcg import pcg, refined_pcg
from clothjax.params import PARAM_FIELDS


def _spd(eigenvalues, seed=0):
    rng = np.random.default_rng(seed)
    n = len(eigenvalues)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return (Q * np.asarray(eigenvalues, float)) @ Q.T


def _solvers(M):
    """Â and a Jacobi P⁻¹ on (3, n/3) component rows, in float64 and float32."""
    shape = (3, M.shape[0] // 3)
    Ms = {np.float64: jnp.asarray(M), np.float32: jnp.asarray(M, jnp.float32)}
    d = {k: 1.0 / jnp.diagonal(v) for k, v in Ms.items()}
    op = {k: (lambda y, v=v: (v @ y.reshape(-1)).reshape(shape)) for k, v in Ms.items()}
    pre = {k: (lambda r, v=v: (v * r.reshape(-1)).reshape(shape)) for k, v in d.items()}
    return op, pre, shape


def _rel_residual(M, y, b):
    r = b.reshape(-1) - M @ np.asarray(y).reshape(-1)
    d = 1.0 / np.diagonal(M)
    return np.sqrt(r @ (d * r) / (b.reshape(-1) @ (d * b.reshape(-1))))


@pytest.mark.parametrize("tol", [1e-6, 1e-11])
def test_refinement_meets_the_float64_tolerance(tol):
    # κ = 1e4: float32 CG alone stalls near ε₃₂·κ ≈ 1e-3, so 1e-11 needs several rounds.
    M = _spd(np.geomspace(1.0, 1e4, 60))
    op, pre, shape = _solvers(M)
    b = jnp.asarray(np.random.default_rng(1).standard_normal(shape))
    y, info = jax.jit(lambda b: refined_pcg(op[np.float64], pre[np.float64], op[np.float32],
                                            pre[np.float32], b, jnp.zeros_like(b), tol=tol,
                                            max_iter=2000))(b)
    assert y.dtype == jnp.float64 and bool(info.converged)
    assert _rel_residual(M, y, b) <= tol
    assert abs(float(info.residual) - _rel_residual(M, y, b)) <= 1e-2 * tol
    y64, _ = pcg(op[np.float64], b, pre[np.float64], jnp.zeros_like(b), tol=1e-13, max_iter=2000)
    assert np.linalg.norm(y - y64) <= 1e4 * tol * np.linalg.norm(y64)


def test_refinement_that_stalls_is_finished_in_float64():
    # Two eigenvalue clusters, 1 and 1e8: float64 CG converges in a few iterations, but
    # rounding Â to float32 perturbs the small cluster by ~ε₃₂·1e8 ≈ 6, so refinement cannot
    # shrink the residual and the float64 PCG has to finish.
    M = _spd(np.r_[np.ones(30), np.full(30, 1e8)], seed=2)
    op, pre, shape = _solvers(M)
    b = jnp.asarray(np.random.default_rng(3).standard_normal(shape))
    # Identity preconditioner, so the eigenvalue clusters stay clusters.
    ident = lambda r: r
    y, info = refined_pcg(op[np.float64], ident, op[np.float32], ident, b, jnp.zeros_like(b),
                          tol=1e-10, max_iter=500)
    assert bool(info.converged) and int(info.iterations) < 500
    # Float32 alone gets nowhere near: its solution of Ã is off by O(1).
    y32, _ = pcg(op[np.float32], b.astype(jnp.float32), ident, jnp.zeros(shape, jnp.float32),
                 tol=1e-6, max_iter=250)
    exact = np.linalg.solve(M, np.asarray(b).reshape(-1))
    err = lambda y: np.linalg.norm(np.asarray(y, float).reshape(-1) - exact) / np.linalg.norm(exact)
    assert err(y) <= 1e-8 < 1e-2 <= err(y32), (err(y), err(y32))


def test_a_nan_right_hand_side_is_not_converged_and_a_zero_one_is():
    M = _spd(np.linspace(1.0, 10.0, 6))
    op, pre, shape = _solvers(M)
    b = jnp.full(shape, jnp.nan)
    _, info = refined_pcg(op[np.float64], pre[np.float64], op[np.float32], pre[np.float32], b,
                          jnp.zeros(shape), tol=1e-6, max_iter=50)
    assert not bool(info.converged)
    # So is a plain PCG's (it used to return its guess as converged).
    _, info = pcg(op[np.float64], b, pre[np.float64], jnp.zeros(shape), tol=1e-6, max_iter=50)
    assert not bool(info.converged)
    _, info = pcg(op[np.float64], jnp.zeros(shape), pre[np.float64], jnp.zeros(shape), tol=1e-6, max_iter=50)
    assert bool(info.converged) and float(info.residual) == 0.0


_MESH = cj.grid_mesh(8, 8, 0.3, 0.3)
_uv = np.asarray(_MESH.uv)
_top = np.flatnonzero(np.isclose(_uv[:, 1], _uv[:, 1].max()))
# A coarse space, so the float32 copy of the coarse factor is exercised too.
MODEL = cj.make_model(_MESH, pins=[_top[0], _top[-1]], coarse_aggregates=4)
P0 = cj.ClothParams()
DOUBLE = cj.SolverConfig(jacobian="projected", cg_tol=1e-10, derivative_cg_tol=1e-11,
                         derivative_precision="double")
MIXED = dataclasses.replace(DOUBLE, derivative_precision="mixed")


def _loss(params, solver):
    # 2 % stretched, off the projected Jacobian's kink at C = 0 (tests/test_gradients.py), so
    # that reverse and forward mode differentiate the same smooth branch.
    x0 = jnp.asarray(_MESH.x_rest) * jnp.array([1.02, 1.02, 1.0])
    out = cj.simulate(MODEL, params, cj.initial_state(MODEL, x=x0), dt=5e-3, n_frames=4, substeps=5,
                      solver=solver)
    return jnp.mean(out.x[:, :, 2] ** 2) + 1e-2 * jnp.mean(out.v[-1] ** 2)


def test_mixed_precision_derivatives_equal_double_precision_ones():
    assert MODEL.coarse is not None
    g_mixed, g_double = (jax.grad(_loss)(P0, s) for s in (MIXED, DOUBLE))
    for name in PARAM_FIELDS:
        a, b = float(getattr(g_mixed, name)), float(getattr(g_double, name))
        assert np.isfinite(a) and abs(a - b) <= 1e-7 * max(abs(b), 1e-12), (name, a, b)
    # Forward mode's mixed tangent solves: the JVP equals ⟨∇L, direction⟩ of double ones.
    direction = jax.tree_util.tree_map(lambda a: 0.1 * a, P0)
    t_mixed = float(jax.jvp(lambda p: _loss(p, MIXED), (P0,), (direction,))[1])
    dot = sum(float(getattr(g_double, k)) * float(getattr(direction, k)) for k in PARAM_FIELDS)
    assert abs(dot - t_mixed) <= 1e-7 * abs(dot), (dot, t_mixed)


def test_derivative_precision_is_validated():
    with pytest.raises(ValueError, match="derivative_precision"):
        cj.SolverConfig(derivative_precision="single")
