"""Newton-converged implicit steps (``SolverConfig(newton_iterations=, newton_tol=)``):
the default is today's linearised step, each integrator reaches its own order with the
projected Jacobian, implicit gradients in both modes, non-convergence is a result code, and
the converged midpoint rule keeps the energy of an undamped swing.

Every rollout runs through :func:`clothjax.simulate` with ``n_frames=N_MAX`` and a traced
``active_frames``, so that one compilation per solver serves every step count and step size.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import clothjax as cj

# An undamped swing: a 3×3-cell sheet (16 vertices) pinned at one corner, from rest.
SOFT = cj.ClothParams(k_stretch=2.0, k_shear=1.0, k_bend=1e-4, d_stretch=0.0, d_shear=0.0,
                      d_bend=0.0, k_drag=0.0)
DAMPED = cj.ClothParams(k_stretch=2.0, k_shear=1.0, k_bend=1e-4, d_stretch=0.01, d_shear=0.01,
                        d_bend=1e-6, k_drag=0.1)
SWING = cj.make_model(cj.grid_mesh(3, 3, 0.3, 0.3), pins=[12], coarse_aggregates=4)
N_MAX = 512
NEWTON = 20


def _solver(integrator, newton_iterations=0, newton_tol=None, preconditioner="block_jacobi"):
    return cj.SolverConfig(integrator=integrator, jacobian="projected", cg_tol=1e-12, cg_max_iter=300,
                           derivative_cg_tol=1e-10, preconditioner=preconditioner,
                           newton_iterations=newton_iterations,
                           newton_tol=1e-10 if newton_iterations and newton_tol is None else newton_tol)


def _converged(integrator):
    # The midpoint solver is also the reference's, the gradients' and the failure test's: it
    # takes the two-level preconditioner (the swing's 4 aggregates), so that the Newton
    # corrections and the derivative iterations run through the coarse correction too.
    return _solver(integrator, NEWTON, preconditioner="two_level" if integrator == "midpoint" else "block_jacobi")


def _run(solver, dt, steps, params=SOFT, throw=True):
    # Strongly typed constants, as the gradient test's are: a weakly typed leaf would compile again.
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), params)
    return cj.simulate(SWING, params, cj.initial_state(SWING), dt=dt, n_frames=N_MAX, active_frames=steps,
                       solver=solver, throw=throw)


def _stats(out, steps):
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:steps], out.stats)


def test_solver_config_checks_the_newton_fields():
    assert cj.SolverConfig().newton_iterations == 0 and cj.SolverConfig().newton_tol is None
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="newton_iterations"):
            cj.SolverConfig(newton_iterations=bad)
    for bad in (0.0, 1.0, -1e-6):
        with pytest.raises(ValueError, match="newton_tol"):
            cj.SolverConfig(newton_tol=bad)


def test_default_is_the_linearised_step():
    # newton_iterations=0 (the default) is the linearised midpoint step, (M − (h²/4) K) Δv =
    # h (f₀ + K (h/2) v) on the free vertices (undamped, no drag: D = 0), and reports no Newton
    # correction. At the rest shape, moving, every condition is 0, so the projected K is the
    # exact one, here ∂f/∂x by autodiff.
    rest = np.asarray(SWING.mesh.x_rest)
    v0 = 0.3 * np.random.default_rng(0).standard_normal(rest.shape)
    v0[12] = 0.0
    h = 0.01
    out = cj.simulate(SWING, jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), SOFT),
                      cj.initial_state(SWING, v=v0), dt=h, n_frames=N_MAX, active_frames=1, solver=_solver("midpoint"))
    s = _stats(out, 1)
    assert s.newton_iterations[0] == 0 and np.isnan(s.newton_residual[0]) and s.newton_converged[0]
    force = jax.jit(lambda x: cj.element_terms(SWING, SOFT, x.reshape(-1, 3), jnp.asarray(v0)).f.reshape(-1))
    K = np.asarray(jax.jit(jax.jacfwd(force))(jnp.asarray(rest).reshape(-1)))
    M = np.repeat(np.asarray(cj.vertex_masses(SWING.mesh, SOFT)), 3)
    free = np.ones(3 * SWING.n_vertices, bool)
    free[36:39] = False
    A = np.diag(M) - 0.25 * h * h * K
    rhs = h * (np.asarray(force(jnp.asarray(rest).reshape(-1))) + 0.5 * h * K @ v0.reshape(-1))
    dv = np.zeros(3 * SWING.n_vertices)
    dv[free] = np.linalg.solve(A[np.ix_(free, free)], rhs[free])
    np.testing.assert_allclose(np.asarray(out.v[0]).reshape(-1), v0.reshape(-1) + dv, rtol=0, atol=1e-12)


T_ORDER = 0.2
STEPS = (16, 32, 64)
STEPS_REFERENCE = 512


@functools.lru_cache(maxsize=None)
def _reference():
    return np.asarray(_run(_converged("midpoint"), T_ORDER / STEPS_REFERENCE, STEPS_REFERENCE).final_state.x)


@pytest.mark.parametrize("integrator, newton, order", [
    ("backward_euler", True, 1), ("bdf2", True, 2), ("midpoint", True, 2),
    # Without Newton corrections the projected step is a W-method, first order (BDF2's too:
    # benchmarks/newton_orders.py).
    ("midpoint", False, 1)])
def test_measured_order_with_the_projected_jacobian(integrator, newton, order):
    solver = _converged(integrator) if newton else _solver(integrator)
    errs = []
    for steps in STEPS:
        out = _run(solver, T_ORDER / steps, steps)
        assert bool(np.all(_stats(out, steps).newton_converged))
        errs.append(float(np.max(np.abs(np.asarray(out.final_state.x) - _reference()))))
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    if order == 2:
        assert np.all(rates > 1.8), (errs, rates)
    else:
        assert np.all(np.abs(rates - 1) < 0.3), (errs, rates)


def test_midpoint_energy_drift_converged_against_linearised():
    # Undamped, no drag: the converged implicit midpoint rule keeps the energy to O(h²);
    # the linearised step with the projected matrix gains energy steadily.
    steps, dt = 200, 5e-3
    drift = {}
    for name, solver in (("converged", _converged("midpoint")), ("linearised", _solver("midpoint"))):
        s = _stats(_run(solver, dt, steps), steps)
        e = s.e_stretch + s.e_shear + s.e_bend + s.e_kinetic + s.e_gravity
        drift[name] = float(np.max(np.abs(e - e[0])))
        ke_max = float(np.max(s.e_kinetic))
    assert drift["converged"] < 0.05 * drift["linearised"], drift
    assert drift["converged"] < 0.01 * ke_max, (drift, ke_max)


def test_unconverged_newton_is_a_result_code_and_throws():
    # At 50 ms steps the soft swing's Newton iterations do not converge within 20 corrections.
    out = _run(_converged("midpoint"), 0.05, 40, throw=False)
    assert int(out.result) == cj.NEWTON_FAILED
    k = int(out.failed_step)
    assert k >= 0
    s = _stats(out, 40)
    assert not s.newton_converged[k] and s.newton_iterations[k] == NEWTON
    assert np.all(s.newton_converged[:k])
    assert np.all(np.isfinite(np.asarray(out.x)))
    with pytest.raises(cj.SimulationError, match="Newton"):
        _run(_converged("midpoint"), 0.05, 40)


GRAD_NAMES = ("k_stretch", "d_stretch", "k_bend")
GRAD_STEPS, GRAD_DT = 8, 0.02


def _loss(log_theta):
    params = eqx.tree_at(lambda p: tuple(getattr(p, n) for n in GRAD_NAMES), DAMPED,
                         tuple(jnp.exp(log_theta[i]) for i in range(len(GRAD_NAMES))))
    x = _run(_converged("midpoint"), GRAD_DT, GRAD_STEPS, params=params).final_state.x
    return jnp.sum(x * x)


def _derivatives(log_theta):
    # Forward mode (the tangents of the three constants) and reverse mode (the transpose of the
    # same linearisation) in one compiled program.
    _, tangent = jax.linearize(_loss, log_theta)
    forward = jax.vmap(tangent)(jnp.eye(log_theta.shape[0], dtype=log_theta.dtype))
    (reverse,) = jax.linear_transpose(tangent, log_theta)(jnp.ones((), log_theta.dtype))
    return forward, reverse


def test_gradients_of_a_converged_rollout_match_central_differences():
    log_theta = jnp.log(jnp.array([getattr(DAMPED, n) for n in GRAD_NAMES]))
    forward, reverse = (np.asarray(d) for d in jax.jit(_derivatives)(log_theta))
    np.testing.assert_allclose(forward, reverse, rtol=1e-8)
    for i in range(len(GRAD_NAMES)):
        for eps in (1e-3, 1e-4, 1e-5):
            d = np.zeros(len(GRAD_NAMES))
            d[i] = eps
            fd = (float(_loss(log_theta + d)) - float(_loss(log_theta - d))) / (2 * eps)
            assert fd == pytest.approx(reverse[i], rel=1e-6), (GRAD_NAMES[i], eps, fd, reverse[i])


@pytest.mark.parametrize("tol, max_iter, derivative_tol", [(1e-6, 60, 1e-10), (1e-8, 20, 1e-12), (1e-6, 5, 1e-10),
                                                            (1e-3, 200, 1e-12)])
def test_derivative_cap_covers_the_forward_iterations_rate(tol, max_iter, derivative_tol):
    """Any rate at which the forward iteration meets ``tol`` within ``max_iter`` corrections
    (from a unit relative residual) takes the derivative iteration to ``derivative_tol``
    within its cap, and the cap never falls below MAX_DERIVATIVE_ITERATIONS."""
    from clothjax.newton import MAX_DERIVATIVE_ITERATIONS, derivative_cap

    cap = derivative_cap(tol, max_iter, derivative_tol)
    slowest = tol ** (1 / max_iter)
    assert slowest ** cap <= derivative_tol * (1 + 1e-9)
    assert cap >= MAX_DERIVATIVE_ITERATIONS and cap <= max(MAX_DERIVATIVE_ITERATIONS, 2 * max_iter * 12)
