"""Implicit time integrators: one linearised (MPCG) solve per step, optionally converged by
Newton iterations.

Each scheme linearises the forces about the current state, f(x+Δx, v+Δv) ≈
f₀ + K Δx + D Δv (K = ∂f/∂x, D = ∂f/∂v), and reduces the step to

    (M − α h D − β h² K) Δv = M m + γ f₀ + γ K u,       x' = x_base + c v',

with v' = v + Δv. The coefficients per scheme:

* ``backward_euler`` — B&W 1998 eq. (16): α = β = 1, m = 0, γ = h, u = h v,
  x_base = x, c = h. First order, strongly dissipative (numerical damping ∝ h).
* ``bdf2`` — Choi & Ko 2002: x' = (4x − x₋)/3 + (2h/3) v',
  M(v' − (4v − v₋)/3) = (2h/3) f(x', v'). Linearising about (x, v) gives
  α = 2/3, β = 4/9, m = (v − v₋)/3, γ = 2h/3, u = (x − x₋)/3 + (2h/3) v,
  x_base = (4x − x₋)/3, c = 2h/3. Second order, less dissipative. Its first step
  (no history yet) is a backward Euler step.
* ``midpoint`` — implicit midpoint: x' = x + h(v + v')/2,
  M Δv = h f((x + x')/2, (v + v')/2). With Δx_mid = h(2v + Δv)/4, Δv_mid = Δv/2:
  α = 1/2, β = 1/4, m = 0, γ = h, u = (h/2) v, x_base = x + (h/2) v, c = h/2.
  Second order, symplectic, and for linear undamped forces exactly energy conserving;
  the low-dissipation scheme for the timestep–damping study.

In every scheme the implicit equation is R(Δv) = M(Δv − m) − γ f(x_s, v_s) = 0 with the force
taken at the point :func:`stage` gives, x_s = x + u + (βh²/γ) Δv and v_s = v + (αh/γ) Δv, and
the system above is that equation with f linearised about (x, v).
With the exact Jacobian that single step keeps each scheme's order (a Rosenbrock-type
method); with the projected one (:mod:`clothjax.forces`) it is a W-method, and BDF2 and
midpoint drop to first order. ``SolverConfig(newton_iterations=...)`` converges R(Δv) = 0
(:mod:`clothjax.newton`), so that each scheme has its own order and dissipation whatever the
matrix. ``tests/test_physics.py`` measures the orders, ``tests/test_newton.py`` the converged ones.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

INTEGRATORS = ("backward_euler", "bdf2", "midpoint")
ORDER = {"backward_euler": 1, "bdf2": 2, "midpoint": 2}


class Linearised(NamedTuple):
    alpha: jnp.ndarray
    beta: jnp.ndarray
    m_term: jnp.ndarray   # (n,3) m, multiplied by M in the right-hand side
    gamma: jnp.ndarray
    u: jnp.ndarray        # (n,3) vector K is applied to in the right-hand side
    x_base: jnp.ndarray   # (n,3)
    c: jnp.ndarray


# Schemes whose u is c·v with c = Linearised.c (backward Euler: h, midpoint: h/2); BDF2's u
# also depends on the history.
U_IS_C_TIMES_V = ("backward_euler", "midpoint")


def _backward_euler(x, v, h):
    one = jnp.ones((), x.dtype)
    c = h * one
    return Linearised(one, one, jnp.zeros_like(v), h * one, c * v, x, c)


def coefficients(integrator: str, state, h) -> Linearised:
    """The coefficients of the linear system for ``integrator`` at ``state``."""
    x, v = state.x, state.v
    if integrator == "backward_euler":
        return _backward_euler(x, v, h)
    if integrator == "midpoint":
        half = 0.5 * jnp.ones((), x.dtype)
        c = half * h
        return Linearised(half, 0.25 * jnp.ones((), x.dtype), jnp.zeros_like(v), h * jnp.ones((), x.dtype),
                          c * v, x + c * v, c)
    if integrator == "bdf2":
        xp, vp = state.x_prev, state.v_prev
        bdf = Linearised(jnp.asarray(2.0 / 3.0, x.dtype), jnp.asarray(4.0 / 9.0, x.dtype),
                         (v - vp) / 3.0, 2.0 * h / 3.0 * jnp.ones((), x.dtype),
                         (x - xp) / 3.0 + 2.0 * h / 3.0 * v, (4.0 * x - xp) / 3.0,
                         2.0 * h / 3.0 * jnp.ones((), x.dtype))
        be = _backward_euler(x, v, h)
        return Linearised(*(jnp.where(state.has_prev, a, b) for a, b in zip(bdf, be)))
    raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")


def stage(lin: Linearised, x, v, dv, h):
    """The point ``(x_s, v_s)`` ``(n, 3)`` each at which the scheme takes the force for a velocity
    change ``dv`` (the step's end for backward Euler and BDF2, its midpoint for midpoint):
    x + u + (βh²/γ) Δv and v + (αh/γ) Δv."""
    return x + lin.u + (lin.beta * h * h / lin.gamma) * dv, v + (lin.alpha * h / lin.gamma) * dv
