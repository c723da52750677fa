"""Newton iterations that converge an implicit step, differentiated implicitly.

The linearised step (:mod:`clothjax.integrators`) is one linear solve. The implicit scheme
itself asks for the root Δv* of its nonlinear residual (momentum, N·s)

    R(Δv) = M (Δv − m) − γ f(x + u + (βh²/γ) Δv,  v + (αh/γ) Δv)

(the force at the step's end for backward Euler and BDF2, at its midpoint for the midpoint
rule), whose Jacobian J = ∂R/∂Δv = M − βh² ∂f/∂x − αh ∂f/∂v is the step's matrix A taken at
the evaluation point with every term of ∂f. :func:`newton_solve` starts from the step's
guess Δv₀ and applies Newton corrections with the step's own kind of matrix, re-assembled at
each iterate (Hairer & Wanner, *Solving ODEs II*, §IV.8)

    Âₖ δ = −S R(Δvₖ),   Δvₖ₊₁ = Δvₖ + δ,     (I − S) δ = 0,

Âₖ the filtered matrix (:class:`clothjax.mpcg.FilteredSystem`) of A at the scheme's point of
Δvₖ, with the exact or the projected Jacobian (and the damping curvature and drag's velocity
Jacobian whatever the linearised step takes), each solved by MPCG to ``cg_tol``: an inexact,
quasi-Newton iteration. R is exact, so its fixed point is the exact implicit step whatever the
matrix; the matrix sets only the rate, the spectral radius of I − Â⁻¹Ĵ (Ĵ = S J S + I − S at
the solution) plus about ``cg_tol``, and with the projected Jacobian every correction is an
SPD solve. The rate is good when βh² times what Â leaves out of Ĵ (the curvature terms the
projection drops) is small against A; it degrades as h² grows, and the iteration diverges
where Ĵ is far from Â or indefinite (strongly compressed stiff cloth, where the exact linear
solve breaks down too). The iteration stops when ‖S R‖ ≤ tol·√ref in the first matrix's
preconditioner norm (the norm of MPCG's tolerance), √ref the largest of the caller's scales in
that norm, or after
``max_iter`` corrections, or at a non-finite residual; :class:`NewtonInfo` says which. R is a
difference of nearly cancelling momenta, so ``tol`` has a floor of roundoff: about 1e-11 in
float64, 1e-5 in float32 (more for stiff cloth at small steps).

**Derivatives** are those of the exact implicit step, by the implicit function theorem, never
of the iterations: from S R(Δv*(θ), θ) = 0 and (I − S) Δv* = z(θ),

    dΔv = dz + y,    Ĵ y = −S (∂R/∂θ·dθ + J dz).

J is not symmetric (the damping forces' and drag's dependence on x) and need not be
definite, so MPCG cannot solve this alone; it is solved by the same preconditioned iteration
as the forward corrections, y ← y + Â⁻¹ (r − Ĵ y) (Richardson's iteration with the SPD Â
at the solution as preconditioner, MPCG at ``cg_tol`` inside, in the working precision), which converges at
the forward iteration's rate. Reverse mode solves Ĵᵀ λ = ȳ by the same iteration (Â is
symmetric, and Â⁻¹Ĵᵀ has Â⁻¹Ĵ's spectrum) as the transpose of ``lax.custom_linear_solve``.
J's products are the linearisation of R, so they use the forces' own derivative rules
(:mod:`clothjax.forces`, :mod:`clothjax.forces_vjp`), transposed by JAX in reverse mode. A
derivative iteration that does not reach its tolerance within its cap (:func:`derivative_cap`)
gives NaN, so a derivative is never silently wrong. The
converged Δv* is named :data:`clothjax.mpcg.SOLUTION_NAME`, so that a rematerialising rollout
keeps it instead of iterating again.

Vectors are ``(3, n_vert)`` component rows, as in :mod:`clothjax.mpcg`.
"""

from __future__ import annotations

import functools
import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.ad_checkpoint import checkpoint_name

from . import vec3
from .custom_transpose import is_symbolic_zero as _is_zero, partial_jvp
from .mpcg import SOLUTION_NAME, FilteredSystem

MAX_DERIVATIVE_ITERATIONS = 50
"""The least cap on the iterations of a tangent or cotangent solve (:func:`derivative_cap`)."""


def derivative_cap(tol: float, max_iter: int, derivative_tol: float) -> int:
    """Iterations a tangent or cotangent solve may take before its derivative is NaN.

    The derivative iteration contracts at the forward iteration's rate ρ. A forward solve that
    met ``tol`` within ``max_iter`` corrections from a start with relative residual ≤ 1 has
    ρ ≤ tol^(1/max_iter), so ``derivative_tol`` takes at most
    max_iter·log(derivative_tol)/log(tol) iterations from zero; the cap is that, and at least
    :data:`MAX_DERIVATIVE_ITERATIONS`."""
    ratio = math.log(derivative_tol) / math.log(tol) if 0 < tol < 1 and 0 < derivative_tol < 1 else 1.0
    return max(MAX_DERIVATIVE_ITERATIONS, math.ceil(max_iter * ratio))


class NewtonInfo(NamedTuple):
    """What :func:`newton_solve` did: Newton corrections applied, the final relative residual
    ‖S R‖/√ref (preconditioner's norm), whether it met ``tol``; the CG iterations of the
    corrections (summed), their largest final relative CG residual (0 with no correction),
    whether all of them converged."""

    iterations: jax.Array
    residual: jax.Array
    converged: jax.Array
    cg_iterations: jax.Array
    cg_residual: jax.Array
    cg_converged: jax.Array


def _relative(d, ref):
    """√(d/ref); 0/0 is 0, d/0 is inf; NaN stays NaN."""
    safe = jnp.where(ref > 0, ref, 1.0)
    return jnp.where(ref > 0, jnp.sqrt(d / safe), jnp.where(d == 0, 0.0, jnp.inf))


def newton_solve(residual, matrix, dv0, z, args, consts, scales, *, tol: float, max_iter: int,
                 cg_tol: float, cg_max_iter: int, derivative_tol: float):
    """Converge ``dv0 (3, n)`` to the root of S R(Δv); returns ``(Δv*, NewtonInfo)``.

    Args:
        residual: ``(Δv (3, n), args, consts) -> R (3, n)``, the unfiltered residual, smooth in
            Δv and ``args`` (static, hashable).
        matrix: ``(Δv, args, consts) -> FilteredSystem``: Â at Δv (static, hashable).
        dv0: the starting point, with (I − S) dv0 = z (a constant of differentiation).
        z: ``(3, n)`` the prescribed changes in the constrained directions; its tangent is dΔv's
            there.
        args: pytree of R's differentiable inputs (parameters, state, coefficients, the model).
        consts: pytree of constants of differentiation (the filters, the coarse space, …).
        scales: unfiltered ``(3, n)`` vectors (N·s); the largest of their filtered norms is the
            reference ``√ref`` that ``tol`` is relative to (a constant of differentiation).
        tol, max_iter: the stopping test ‖S R‖ ≤ tol·√ref and the cap on corrections.
        cg_tol, cg_max_iter: each MPCG solve's tolerance and iteration cap.
        derivative_tol: relative tolerance of the tangent and cotangent solves.
    """
    options = (float(tol), int(max_iter), float(cg_tol), int(cg_max_iter), float(derivative_tol),
               derivative_cap(float(tol), int(max_iter), float(derivative_tol)))
    sg = lax.stop_gradient
    return _newton(residual, matrix, options, sg(dv0), z, args, sg(consts), sg(scales))


@partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _newton(residual, matrix, options, dv0, z, args, consts, scales):
    tol, max_iter, cg_tol, cg_max_iter, *_ = options
    # Every residual is measured in the first matrix's preconditioner norm: one fixed norm.
    system0 = matrix(dv0, args, consts)
    ref = functools.reduce(jnp.maximum, [system0.norm2(system0.filter(s)) for s in scales])
    target = tol**2 * ref

    def cond(c):
        _, _, d, _, k, *_ = c
        return (k < max_iter) & (d > target) & jnp.isfinite(d)

    def body(c):
        dv, r, _, system, k, cg_it, cg_res, cg_ok = c
        delta, info = system.solve(-r, tol=cg_tol, max_iter=cg_max_iter)
        dv = dv + delta
        r = system0.filter(residual(dv, args, consts))
        return (dv, r, system0.norm2(r), matrix(dv, args, consts), k + 1, cg_it + info.iterations,
                jnp.maximum(cg_res, info.residual), cg_ok & info.converged)

    r0 = system0.filter(residual(dv0, args, consts))
    zero = jnp.zeros((), jnp.int32)
    dv, _, d, _, k, cg_it, cg_res, cg_ok = lax.while_loop(
        cond, body, (dv0, r0, system0.norm2(r0), system0, zero, zero, jnp.zeros((), r0.dtype), jnp.ones((), bool)))
    rel = _relative(d, ref)
    return dv, NewtonInfo(iterations=k, residual=rel, converged=rel <= tol, cg_iterations=cg_it,
                          cg_residual=cg_res, cg_converged=cg_ok)


def _richardson(system: FilteredSystem, op, b, *, tol, cg_tol, cg_max_iter, max_iter):
    """y with op(y) = b to ``tol`` relative to b in the preconditioner's norm, by
    y ← y + Â⁻¹(b − op(y)) from 0; NaN where it does not get there within ``max_iter``
    iterations. ``b`` is scaled by its largest entry first (tiny
    tangents cannot underflow the norms)."""
    scale = jnp.max(jnp.abs(b))
    safe = jnp.where(scale > 0, scale, 1.0)
    b = b / safe
    d0 = system.norm2(b)

    def cond(c):
        _, _, d, k = c
        return (k < max_iter) & (d > tol**2 * d0)

    def body(c):
        y, r, _, k = c
        s, _ = system.solve(r, tol=cg_tol, max_iter=cg_max_iter)
        y = y + s
        r = b - op(y)
        return y, r, system.norm2(r), k + 1

    y, _, d, _ = lax.while_loop(cond, body, (jnp.zeros_like(b), b, d0, jnp.zeros((), jnp.int32)))
    return jnp.where(d <= tol**2 * d0, y, jnp.nan) * safe


@partial(_newton.defjvp, symbolic_zeros=True)
def _newton_jvp(residual, matrix, options, primals, tangents):
    dv0, z, args, consts, scales = primals
    _, dz, d_args, _, _ = tangents
    dv, info = _newton(residual, matrix, options, *primals)
    # Named so that a rematerialising caller can keep Δv* instead of iterating again.
    dv = checkpoint_name(dv, SOLUTION_NAME)
    _, _, cg_tol, cg_max_iter, derivative_tol, derivative_max_iter = options
    # The statistics are piecewise constant: zero tangents (float0 for the integer and boolean ones).
    zero_info = NewtonInfo(*(jnp.zeros_like(a) if jnp.issubdtype(a.dtype, jnp.inexact)
                             else np.zeros(a.shape, jax.dtypes.float0) for a in info))
    # ∂R/∂Δv·dz + ∂R/∂θ·dθ in one tangent of R.
    dR = partial_jvp(lambda d, a: residual(d, a, consts), (dv, args), (dz, d_args))
    if dR is None:
        return (dv, info), (jnp.zeros_like(dv), zero_info)
    _, jac = jax.linearize(lambda d: residual(d, args, consts), dv)
    system = matrix(dv, args, consts)   # Â at the solution: the iteration's preconditioner

    def op(y):
        # Ĵ y = S J S y + (I − S) y.
        Sy = vec3.matvec(system.S9, y)
        return system.filter(jac(Sy)) + (y - Sy)

    solve = partial(_richardson, system, tol=derivative_tol, cg_tol=cg_tol, cg_max_iter=cg_max_iter,
                    max_iter=derivative_max_iter)
    y = lax.custom_linear_solve(op, -system.filter(dR), solve, solve)
    return (dv, info), (y if _is_zero(dz) else dz + y, zero_info)
