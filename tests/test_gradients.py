"""Reverse- and forward-mode gradients of a 20-step rollout against finite differences."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.ad_checkpoint import print_saved_residuals

import clothjax as cj
from clothjax.params import PARAM_FIELDS

from .helpers import perturbed_grid

N = 3
MESH = cj.grid_mesh(N, N, 0.3, 0.3)
MODEL = cj.make_model(MESH, pins=[N * (N + 1), (N + 1) * (N + 1) - 1])
SOLVER = cj.SolverConfig(cg_tol=1e-12, cg_max_iter=500)
P0 = cj.ClothParams(k_stretch=50.0, k_shear=5.0, k_bend=1e-3, d_stretch=5.0, d_shear=1.0,
                    d_bend=1e-4, k_drag=0.5, density=0.15, b_u=1.0, b_v=1.0)
TARGET = np.asarray(MESH.x_rest) + np.array([0.0, 0.0, -0.05])


def loss(params, x0, solver=SOLVER):
    out = cj.simulate(MODEL, params, cj.initial_state(MODEL, x=x0), dt=5e-3, n_frames=4,
                      substeps=5, solver=solver)
    return jnp.sum((out.x - TARGET) ** 2) + jnp.sum(out.v[-1] ** 2)


# Compiled once for this file's tests (the solver is static); derivatives with respect to both
# the constants and the initial positions, so that the initial-state test reuses them.
LOSS = jax.jit(loss, static_argnums=2)
GRAD = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
JACFWD = jax.jit(jax.jacfwd(loss, argnums=(0, 1)), static_argnums=2)


@pytest.mark.parametrize("jacobian", ["exact", "projected"])
def test_reverse_forward_and_finite_difference_gradients_agree(jacobian):
    x0 = jnp.asarray(MESH.x_rest)
    if jacobian == "projected":
        # The projected matrix clamps C to max(C, 0): the rollout is piecewise smooth, with
        # kinks where a stretch condition crosses 0. Start 2 % stretched, off the kink
        # (at rest every C is exactly 0), so central differences are meaningful.
        x0 = x0 * jnp.array([1.02, 1.02, 1.0])
    solver = dataclasses.replace(SOLVER, jacobian=jacobian)
    g_rev, g_fwd = GRAD(P0, x0, solver)[0], JACFWD(P0, x0, solver)[0]
    f = LOSS
    for name in PARAM_FIELDS:
        p = float(getattr(P0, name))
        eps = 1e-5 * max(abs(p), 1e-3)
        fd = (f(P0.replace(**{name: p + eps}), x0, solver)
              - f(P0.replace(**{name: p - eps}), x0, solver)) / (2 * eps)
        r, fw = float(getattr(g_rev, name)), float(getattr(g_fwd, name))
        scale = max(abs(float(fd)), 1e-8)
        assert abs(r - float(fd)) <= 1e-4 * scale + 1e-9, (name, r, float(fd))
        assert abs(fw - r) <= 1e-8 * scale + 1e-12, (name, fw, r)


def test_initial_state_gradient_matches_directional_difference():
    x0 = jnp.asarray(MESH.x_rest)
    d = jnp.asarray(np.random.default_rng(1).standard_normal(x0.shape)) * 1e-2
    g = GRAD(P0, x0, SOLVER)[1]
    jv = jnp.sum(JACFWD(P0, x0, SOLVER)[1] * d)
    f = lambda p, x: LOSS(p, x, SOLVER)
    eps = 1e-4
    fd = (f(P0, x0 + eps * d) - f(P0, x0 - eps * d)) / (2 * eps)
    np.testing.assert_allclose(float(jnp.sum(g * d)), float(fd), rtol=1e-5)
    np.testing.assert_allclose(float(jv), float(fd), rtol=1e-5)


def test_checkpointed_rollout_gives_the_same_gradient_and_keeps_the_solutions(capsys):
    x0 = jnp.asarray(MESH.x_rest)

    def loss_ck(params, **checkpointing):
        out = cj.simulate(MODEL, params, cj.initial_state(MODEL, x=x0), dt=5e-3, n_frames=4,
                          substeps=5, solver=SOLVER, checkpoint_every=2, **checkpointing)
        return jnp.sum((out.x - TARGET) ** 2) + jnp.sum(out.v[-1] ** 2)

    # (Without the kept solutions the gradient is computed as before they were kept, when
    # this test compared it; one compile fewer.)
    g1 = GRAD(P0, x0, SOLVER)[0]
    g2 = jax.grad(loss_ck)(P0)
    for name in PARAM_FIELDS:
        np.testing.assert_allclose(float(getattr(g2, name)), float(getattr(g1, name)), rtol=1e-10)
    # What reverse mode keeps: with checkpoint_solutions, every step's Δv (2 chunks × 2
    # frames × 5 substeps of (3, n_vertices)) and accepted flag, so that recomputing a chunk
    # runs no CG; without, only the chunks' states.
    saved = {}
    for keep in (True, False):
        print_saved_residuals(lambda p: loss_ck(p, checkpoint_solutions=keep), P0)
        saved[keep] = capsys.readouterr().out
    n = MODEL.n_vertices
    assert f"f64[2,2,5,3,{n}]" in saved[True] and "bool[2,2,5]" in saved[True]
    assert f"f64[2,2,5,3,{n}]" not in saved[False] and "bool[2,2,5]" not in saved[False]
    with pytest.raises(ValueError, match="checkpoint_solutions"):
        cj.simulate(MODEL, P0, cj.initial_state(MODEL), dt=5e-3, n_frames=1, checkpoint_solutions=1)


# A 5×5 cloth hanging from its top corners at the forward's default MPCG tolerance (0.01).
# Its vertices are shuffled: the general (index) layout compiles faster than the stencil one.
_HANG_MESH = perturbed_grid(5, 5, permute=True)[0]
_uv = np.asarray(_HANG_MESH.uv)
_top = np.flatnonzero(np.isclose(_uv[:, 1], _uv[:, 1].max()))
HANG_MODEL = cj.make_model(_HANG_MESH, pins=[_top[np.argmin(_uv[_top, 0])], _top[np.argmax(_uv[_top, 0])]])


def _hang_loss(params, solver):
    out = cj.simulate(HANG_MODEL, params, cj.initial_state(HANG_MODEL), dt=5e-3, n_frames=6,
                      substeps=5, solver=solver)
    return jnp.mean(out.x[:, :, 2] ** 2)


def test_rollout_gradient_at_the_default_tolerances_is_converged():
    # The derivative solves start cold and their errors add up over the 30 steps. Solved at
    # the forward's 0.01 (the behaviour before SolverConfig.derivative_cg_tol), this gradient
    # is 27 % off (its k_bend component, −0.00798 against −0.00626); at the default 1e-6 every
    # component is within 2e-5.
    P = cj.ClothParams()
    ref = jax.grad(_hang_loss)(P, cj.SolverConfig(jacobian="projected", derivative_cg_tol=1e-12))
    g = jax.grad(_hang_loss)(P, cj.SolverConfig(jacobian="projected"))
    for name in PARAM_FIELDS:
        r, a = float(getattr(ref, name)), float(getattr(g, name))
        assert abs(a - r) <= 1e-4 * abs(r), (name, a, r)


@pytest.mark.parametrize("bad", [0.0, 1.0, -1e-6, float("nan")])
def test_derivative_cg_tol_is_validated(bad):
    with pytest.raises(ValueError, match="derivative_cg_tol"):
        cj.SolverConfig(derivative_cg_tol=bad)
