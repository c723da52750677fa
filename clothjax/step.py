"""One implicit step: assemble, constrain, MPCG-solve, update (B&W 1998 §5–6)."""

from __future__ import annotations

import dataclasses
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from .colliders import hard_colliders, nearest_contact, smooth_colliders
from .forces import (JACOBIANS, bend_blocks, element_product, element_terms, projected_product, stiffness_product,
                     triangle_blocks, vertex_masses)
from .integrators import INTEGRATORS, U_IS_C_TIMES_V, coefficients, stage
from .model import ClothModel, Control, State
from .mpcg import DERIVATIVE_PRECISIONS, CGInfo, filtered_solve, filtered_system
from .newton import newton_solve
from .smooth_contact import contact_matrix, contact_product, contact_stiffness_product, contact_terms
from . import layout as lay
from .sparse import assemble, matvec_cols
from .stretch_shear import stretch_magnitudes


PRECONDITIONERS = ("two_level", "block_jacobi")


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Static solver options (hashable; changing one recompiles). Guide and figures:
    clothjax/README.md, "Solver".

    integrator: ``"backward_euler"`` (default, B&W eq. 16; order 1), ``"bdf2"`` or
        ``"midpoint"`` (order 2 with ``jacobian="exact"``): :mod:`clothjax.integrators`.
    cg_tol: MPCG's relative tolerance ε, in the preconditioner's norm (thesis Table 3.1:
        0.01). Derivatives are those of the trajectory these solves computed, so the gradients
        of weakly identified constants (the bend ones) need a tight ``cg_tol`` (1e-4), not only
        a tight ``derivative_cg_tol``.
    cg_max_iter: MPCG's iteration cap. A forward solve that reaches it is reported in
        ``StepStats.cg_converged``; a derivative solve that reaches it gives NaN derivatives.
    method: ``"mpcg"`` or ``"dense"`` (a direct solve, for tiny meshes).
    jacobian: ``"exact"`` (default, B&W's full ∂f/∂x, indefinite for compressed or very stiff
        cloth, where MPCG can break down: ``SOLVE_FAILED``) or ``"projected"`` (its positive
        semi-definite part, :mod:`clothjax.forces`: the system is SPD for any state, and
        cheaper). The forces are the same.
    guess_extrapolation: w in MPCG's starting guess Δvₖ₋₁ + w (Δvₖ₋₁ − Δvₖ₋₂), in [0, 1]; 0 is
        B&W's warm start. It changes where CG starts, not what it converges to.
    derivative_cg_tol: tolerance of the tangent (forward-mode) and cotangent (reverse-mode)
        solves, which run at ``min(cg_tol, derivative_cg_tol)``. Their errors add up over a
        rollout, so they need a tighter tolerance than the forward solves.
    derivative_warm_start: in a rollout, start each cotangent solve from the extrapolation
        2λₖ₊₁ − λₖ₊₂ of the two later steps' solutions, where that residual is smaller than
        the right-hand side's; otherwise, and for tangent solves, from 0. Only the iteration
        count changes.
    derivative_precision: ``"mixed"`` (default): in float64, the derivative solves' CG
        iterations run in float32 inside float64 iterative refinement
        (:func:`clothjax.mpcg.refined_pcg`), meeting the same ``derivative_cg_tol``;
        ``"double"``: the working precision throughout. No effect in float32.
    preconditioner: ``"two_level"`` (default: block Jacobi plus a coarse correction on vertex
        aggregates, :mod:`clothjax.coarse`, where the model has aggregates) or
        ``"block_jacobi"`` (B&W's, on Ascher & Boxerman's filtered blocks).
    damping_curvature: also put B&W §5.2's symmetric part of the damping forces' ∂d/∂x,
        −k_d Σᵢ Ċᵢ ∂²Cᵢ/∂x², in the solve's ∂f/∂x; a run of the thesis author's simulator
        (Freecloth) is matched only with it (:mod:`clothjax.forces`). Default ``False``: less
        numerical damping.
    implicit_drag: drag's velocity Jacobian in the solve (default ``True``); ``False``: drag is
        an explicit force, as in Freecloth (:mod:`clothjax.air_drag`).
    newton_iterations: at most this many Newton corrections per step, from the step's starting
        guess, which converge it to the exact implicit scheme's root (:mod:`clothjax.newton`),
        so that each integrator has its own order (BDF2 and midpoint second) and dissipation
        (undamped midpoint near-conservative) with either ``jacobian``. Each correction is one
        force evaluation, one assembly and one MPCG solve with the matrix at the current
        iterate (the projected one stays SPD); they converge linearly, faster at smaller
        steps, and not at all where the exact Jacobian is indefinite (strongly compressed stiff
        cloth). The converged step takes every force at its evaluation point, so
        ``damping_curvature`` and ``implicit_drag`` then change nothing. Derivatives are the
        exact implicit step's (implicit function theorem). Default 0: the linearised step.
    newton_tol: the corrections stop when the nonlinear residual, in the preconditioner's norm
        (as ``cg_tol``), is below ``newton_tol`` times the larger of the linearised system's
        right-hand side and the step's gravity impulse (which keeps a cloth at rest, whose
        right-hand side vanishes, measurable). ``None`` (default): 1e-6 in float64, 1e-4 in
        lower precision (roundoff bounds the residual at about 1e-11 and 1e-5). A step that
        does not get there is a failure, ``NEWTON_FAILED``; ``StepStats`` reports the
        corrections and the residual.

    Raises ``ValueError`` naming the field for a value outside these.
    """

    integrator: str = "backward_euler"
    cg_tol: float = 1e-2
    cg_max_iter: int = 1500
    method: str = "mpcg"
    jacobian: str = "exact"
    guess_extrapolation: float = 0.5
    derivative_cg_tol: float = 1e-6
    preconditioner: str = "two_level"
    derivative_warm_start: bool = True
    derivative_precision: str = "mixed"
    damping_curvature: bool = False
    implicit_drag: bool = True
    newton_iterations: int = 0
    newton_tol: float | None = None

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"SolverConfig.integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        if not (0 < self.cg_tol < 1):
            raise ValueError(f"SolverConfig.cg_tol must be in (0, 1), got {self.cg_tol!r}")
        if int(self.cg_max_iter) != self.cg_max_iter or self.cg_max_iter < 1:
            raise ValueError(f"SolverConfig.cg_max_iter must be a positive integer, got {self.cg_max_iter!r}")
        if not (0 < self.derivative_cg_tol < 1):
            raise ValueError("SolverConfig.derivative_cg_tol must be in (0, 1), "
                             f"got {self.derivative_cg_tol!r}")
        if self.method not in ("mpcg", "dense"):
            raise ValueError(f"SolverConfig.method must be 'mpcg' or 'dense', got {self.method!r}")
        if not (0.0 <= self.guess_extrapolation <= 1.0):
            raise ValueError("SolverConfig.guess_extrapolation must be in [0, 1], "
                             f"got {self.guess_extrapolation!r}")
        if not isinstance(self.derivative_warm_start, bool):
            raise ValueError("SolverConfig.derivative_warm_start must be True or False, "
                             f"got {self.derivative_warm_start!r}")
        if self.derivative_precision not in DERIVATIVE_PRECISIONS:
            raise ValueError(f"SolverConfig.derivative_precision must be one of {DERIVATIVE_PRECISIONS}, "
                             f"got {self.derivative_precision!r}")
        if self.preconditioner not in PRECONDITIONERS:
            raise ValueError(f"SolverConfig.preconditioner must be one of {PRECONDITIONERS}, "
                             f"got {self.preconditioner!r}")
        if self.jacobian not in JACOBIANS:
            raise ValueError(f"SolverConfig.jacobian must be one of {JACOBIANS}, got {self.jacobian!r}")
        for name in ("damping_curvature", "implicit_drag"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"SolverConfig.{name} must be True or False, got {getattr(self, name)!r}")
        if (isinstance(self.newton_iterations, bool) or int(self.newton_iterations) != self.newton_iterations
                or self.newton_iterations < 0):
            raise ValueError("SolverConfig.newton_iterations must be a non-negative integer, "
                             f"got {self.newton_iterations!r}")
        if self.newton_tol is not None and not (0 < self.newton_tol < 1):
            raise ValueError(f"SolverConfig.newton_tol must be None or in (0, 1), got {self.newton_tol!r}")


class StepStats(eqx.Module):
    """Statistics of one step (scalars; stacked to ``(n_steps,)`` by a rollout).

    Energies (J) are those of the state at the *start* of the step, time ``t``. The CG
    figures are over the step's solves (with Newton corrections: iterations summed, the
    largest final relative residual, all converged). ``newton_iterations``: corrections
    applied; ``newton_residual``: the final relative nonlinear residual (NaN: not measured,
    without Newton corrections); ``newton_converged``: it met ``SolverConfig.newton_tol``
    (``True`` without Newton corrections).
    """

    t: Float[Array, ""]
    e_stretch: Float[Array, ""]
    e_shear: Float[Array, ""]
    e_bend: Float[Array, ""]
    e_kinetic: Float[Array, ""]
    e_gravity: Float[Array, ""]
    cg_iterations: Int[Array, ""]
    cg_residual: Float[Array, ""]
    cg_converged: Bool[Array, ""]
    n_contacts: Int[Array, ""]
    max_stretch_change: Float[Array, ""]
    forces_finite: Bool[Array, ""]
    newton_iterations: Int[Array, ""]
    newton_residual: Float[Array, ""]
    newton_converged: Bool[Array, ""]

    @property
    def e_total(self):
        return self.e_stretch + self.e_shear + self.e_bend + self.e_kinetic + self.e_gravity


def _constraints(model: ClothModel, control: Control, state: State, lin, h):
    """Filter S, prescribed changes z and the contact set for this step."""
    x, v = state.x, state.v
    eye = jnp.eye(3, dtype=x.dtype)
    S = model.filter_S.astype(x.dtype)
    v_target = jnp.zeros_like(v)   # constrained directions of pins/planes/lines: at rest
    free = jnp.all(jnp.abs(S - eye) < 1e-12, axis=(1, 2))

    # Scripted handles land exactly on their trajectory: x_base + c v' = p(t + h).
    hv = control.vertices
    if hv.shape[0]:
        p = control.position(state.t + h).astype(x.dtype)
        S = S.at[hv].set(0.0)
        v_target = v_target.at[hv].set((p - lin.x_base[hv]) / lin.c)
        free = free.at[hv].set(False)

    contact = jnp.zeros(x.shape[0], bool)
    normal = jnp.zeros_like(x)
    mu = jnp.zeros(x.shape[0], x.dtype)
    hard = hard_colliders(model.colliders)
    if hard:
        phi, normal, mu = nearest_contact(hard, x)
        vn = jnp.sum(v * normal, axis=1)
        J_prev = state.contact_impulse
        contact = (free & (phi < model.contact_thickness)
                   & ((vn < 0) | (J_prev > 0)) & ~(J_prev < 0))
        # Normal speed that returns the vertex to the skin φ = thickness in one step.
        gap = model.contact_thickness - phi - jnp.sum((lin.x_base - x) * normal, axis=1)
        vn_target = jnp.maximum(gap, 0.0) / lin.c
        nn = normal[:, :, None] * normal[:, None, :]
        S = jnp.where(contact[:, None, None], eye - nn, S)
        v_target = jnp.where(contact[:, None], vn_target[:, None] * normal, v_target)
    z = jnp.einsum("nab,nb->na", eye - S, v_target - v)
    return S, z, contact, normal, mu


def _system_product(jacobian, args, u):
    """A u = M u + Σ_e (β h² (−∂f/∂x) + α h (−∂f/∂v))_e u_e, matrix-free (the assembled A)."""
    layouts, m, tf, bf, params, k_weight, d_weight = args
    return m[:, None] * u + element_product(layouts, tf, bf, params, u, k_weight=k_weight,
                                            d_weight=d_weight, jacobian=jacobian)


def _projected_system_product(args, u):
    """:func:`_system_product` of the projected Jacobian, through :func:`clothjax.forces.projected_product`."""
    model, m, params, k_weight, d_weight, x, tf, bf = args
    return m[:, None] * u + projected_product(model, params, k_weight, d_weight, x, tf, bf, u)


def _with_contact(product_fn, args, u):
    """``product_fn``'s A u plus the smooth colliders' per-vertex blocks
    (:func:`clothjax.smooth_contact.contact_product`); ``args = (product_fn's, the contact's)``."""
    system_args, contact_args = args
    return product_fn(system_args, u) + contact_product(contact_args, u)


@partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _apply_system(offsets, product_fn, cols, blocks, product_args, u):
    """A u for component rows ``u (3, n)`` from the assembled blocks (one block product); its
    derivatives come from the matrix-free ``product_fn`` (the blocks' own tangent is never
    formed or transposed)."""
    return matvec_cols(cols, offsets, blocks, u)


@_apply_system.defjvp
def _apply_system_jvp(offsets, product_fn, primals, tangents):
    cols, blocks, args, u = primals
    _, _, d_args, du = tangents
    y = _apply_system(offsets, product_fn, cols, blocks, args, u)
    return y, jax.jvp(product_fn, (args, u.T), (d_args, du.T))[1].T


def _contact_args(model, smooth, x, v, b, a):
    """The smooth colliders' arguments of :func:`clothjax.smooth_contact.contact_matrix` at ``(x, v)``."""
    return (smooth, model.mesh.vertex_area.astype(x.dtype), model.contact_thickness.astype(x.dtype), x, v, b, a)


def _assemble(model, params, m, tri, bend, contact_args, b, a, jacobian):
    """A = M − a D − b K in :mod:`clothjax.sparse` storage from the vertex masses ``m (n,)``, the
    element factors ``tri``, ``bend`` (:func:`clothjax.forces.element_terms`) and, with smooth
    colliders, their PSD blocks on the diagonal (``contact_args`` from :func:`_contact_args`, or
    ``None``)."""
    diag = jnp.eye(3, dtype=m.dtype)[:, :, None] * m
    if contact_args is not None:
        diag = diag + jnp.moveaxis(contact_matrix(*contact_args), 0, -1)
    return assemble(model.structure, diag, triangle_blocks(tri, params, b, a, jacobian=jacobian),
                    bend_blocks(bend, params, b, a, jacobian=jacobian), model.tri_layout, model.bend_layout)


def _newton_residual(cfg, dv, args, consts):
    """The implicit scheme's residual R(Δv) = M(Δv − m) − γ f(x_s, v_s) ``(3, n)`` (N·s) for
    ``dv (3, n)``, every force (smooth contact's too) at the scheme's point (x_s, v_s)
    (:func:`clothjax.integrators.stage`); ``args = (model, params, x, v, Linearised, h)``,
    ``consts`` as :func:`_newton_matrix`'s."""
    model, params, x, v, lin, h = args
    x_s, v_s = stage(lin, x, v, dv.T, h)
    f = element_terms(model, params, x_s, v_s, bend_hessian=False).f
    smooth = smooth_colliders(model.colliders)
    if smooth:
        f = f + contact_terms(*_contact_args(model, smooth, x_s, v_s, None, None)[:5]).f
    m = vertex_masses(model.mesh, params).astype(x.dtype)
    return (m[:, None] * (dv.T - lin.m_term) - lin.gamma * f).T


def _newton_matrix(cfg, dv, args, consts):
    """The filtered matrix Â (:class:`clothjax.mpcg.FilteredSystem`) of A = M − a D − b K at the
    scheme's point of ``dv (3, n)``, with ``cfg.jacobian``; ``args`` as
    :func:`_newton_residual`'s, ``consts = (S (n, 3, 3), coarse space or None, filtered_at or
    None, a, b)``. It carries the damping curvature and the drag's velocity Jacobian whatever
    ``cfg`` says: it sets only the iteration's rate, so it takes all it can of ∂R/∂Δv."""
    model, params, x, v, lin, h = jax.tree_util.tree_map(lax.stop_gradient, args)
    S, coarse, filtered_at, a, b = consts
    x_s, v_s = stage(lin, x, v, lax.stop_gradient(dv).T, h)
    terms = element_terms(model, params, x_s, v_s, bend_hessian=cfg.jacobian == "exact", damping_curvature=True,
                          implicit_drag=True)
    smooth = smooth_colliders(model.colliders)
    contact_args = _contact_args(model, smooth, x_s, v_s, b, a) if smooth else None
    m = vertex_masses(model.mesh, params).astype(x.dtype)
    blocks = _assemble(model, params, m, terms.tri, terms.bend, contact_args, b, a, cfg.jacobian)
    return filtered_system(model.structure, blocks, S, coarse=coarse, filtered_at=filtered_at, method=cfg.method)


def _converged_step(model, params, state, lin, h, a, b, f, S, z, guess, coarse, filtered_at, cfg):
    """The implicit step's Δv by Newton iterations from the filtered ``guess``, each with A at the
    current iterate (:func:`clothjax.newton.newton_solve`); returns ``(Δv (n, 3), CGInfo over the
    corrections, NewtonInfo, the residual R(Δv) (n, 3) with hard colliders or None)``. ``f``: the
    force at the step's start, whose impulse (with the gravity impulse) scales the tolerance.
    Only the converged Δv is differentiated (implicitly)."""
    sg = lax.stop_gradient
    x = state.x
    dv0 = z + jnp.einsum("nab,nb->na", S, guess)
    m = vertex_masses(model.mesh, params).astype(x.dtype)
    scales = ((m[:, None] * lin.m_term + lin.gamma * f).T, (lin.gamma * m[:, None] * model.gravity.astype(x.dtype)).T)
    tol = cfg.newton_tol
    if tol is None:
        tol = 1e-6 if jnp.finfo(x.dtype).bits >= 64 else 1e-4
    args = (model, params, x, state.v, lin, h)
    consts = (sg(S), coarse, filtered_at, sg(a), sg(b))
    residual_fn, matrix = partial(_newton_residual, cfg), partial(_newton_matrix, cfg)
    dv, newton = newton_solve(residual_fn, matrix, dv0.T, z.T, args, consts, scales, tol=tol,
                              max_iter=cfg.newton_iterations, cg_tol=cfg.cg_tol, cg_max_iter=cfg.cg_max_iter,
                              derivative_tol=min(cfg.cg_tol, cfg.derivative_cg_tol))
    info = CGInfo(iterations=newton.cg_iterations, residual=newton.cg_residual, converged=newton.cg_converged)
    residual = residual_fn(dv, args, consts).T if hard_colliders(model.colliders) else None
    return dv.T, info, newton, residual


def _linear_system(model, params, terms, m, lin, x, v, a, b, f, f_damp, contact_args, cfg):
    """The linearised step's system about the step's start (:mod:`clothjax.integrators`):
    ``(blocks, product, rhs, shift)`` for :func:`clothjax.mpcg.filtered_solve`, A Δv = rhs − A·shift.
    ``terms``: the forces and factors at ``(x, v)``; ``f``, ``f_damp`` with the smooth
    contact's, whose arguments are ``contact_args`` (or ``None``); ``m (n,)`` the vertex masses."""
    jac = cfg.jacobian
    TL, BL = model.tri_layout, model.bend_layout
    blocks = _assemble(model, params, m, terms.tri, terms.bend, contact_args, b, a, jac)
    # The same A, matrix-free in differentiable arguments: derivatives of the solve take dA·Δv
    # from it instead of differentiating the block assembly.
    if jac == "projected":
        # With its own derivative rule: reverse mode by a hand-written gradient (clothjax.forces_vjp).
        product = (_projected_system_product, (model, m, params, b, a, x, terms.tri, terms.bend))
    else:
        product = (partial(_system_product, jac), ((TL, BL), m, terms.tri, terms.bend, params, b, a))
    if contact_args is not None:
        product = (partial(_with_contact, product[0]), (product[1], contact_args))
    if cfg.integrator in U_IS_C_TIMES_V:
        # u = c v. From A = M − a D − b K and D v = f_damp (every damping and drag force is
        # linear in v with exactly the solve's D): K u = c (M v − a f_damp − A v)/b, one
        # block product instead of the O(m)-per-element product (~10 % of a forward step).
        # The solve takes the −A (w v) part as its shift (filtered_solve), so that its
        # derivatives need one product of dA, for Δv + w v, not one for each.
        w = lin.gamma * lin.c / b
        rhs = m[:, None] * lin.m_term + lin.gamma * f + w * (m[:, None] * v - a * f_damp)
        shift = w * v
    else:
        Ku = -stiffness_product(model, terms, params, lin.u, jacobian=jac)
        if contact_args is not None:
            Ku = Ku - contact_stiffness_product(*contact_args[:5], lin.u)
        rhs = m[:, None] * lin.m_term + lin.gamma * (f + Ku)
        shift = None
    return blocks, product, rhs, shift


def step(model: ClothModel, params, state: State, control: Control, dt, cfg: SolverConfig):
    """Advance ``state`` by ``dt`` seconds; returns ``(new_state, StepStats)``."""
    new_state, stats, _ = step_carrying(model, params, state, control, dt, cfg, None)
    return new_state, stats


def step_carrying(model: ClothModel, params, state: State, control: Control, dt, cfg: SolverConfig,
                  derivative_carry):
    """:func:`step` that also threads MPCG's ``derivative_carry`` (``(2, 3, n_vert)`` zeros, or
    ``None``) from step to step, so that a rollout's cotangent solves start from the later
    steps' solutions (see ``SolverConfig.derivative_warm_start``); returns
    ``(new_state, StepStats, next_carry)``."""
    mesh = model.mesh
    x, v = state.x, state.v
    h = jnp.asarray(dt, x.dtype)
    jac = cfg.jacobian
    terms = element_terms(model, params, x, v, bend_hessian=jac == "exact",
                          damping_curvature=cfg.damping_curvature, implicit_drag=cfg.implicit_drag)
    m = vertex_masses(mesh, params).astype(x.dtype)
    lin = coefficients(cfg.integrator, state, h)

    # A = M − α h D − β h² K  (B&W eq. 16 and its BDF2/midpoint variants).
    a, b = lin.alpha * h, lin.beta * h * h
    TL = model.tri_layout
    hard, smooth = hard_colliders(model.colliders), smooth_colliders(model.colliders)
    f, f_damp = terms.f, terms.f_damp
    contact_args = None
    if smooth:
        # Smooth contact (clothjax.smooth_contact): a force, and PSD blocks on A's diagonal.
        contact_args = _contact_args(model, smooth, x, v, b, a)
        contact = contact_terms(*contact_args[:5])
        f, f_damp = f + contact.f, f_damp + contact.f_damp
    if not cfg.newton_iterations:
        blocks, product, rhs, shift = _linear_system(model, params, terms, m, lin, x, v, a, b, f, f_damp,
                                                     contact_args, cfg)

    S, z, in_contact, normal, mu = _constraints(model, control, state, lin, h)
    guess = state.dv + cfg.guess_extrapolation * (state.dv - state.dv_prev)
    coarse = model.coarse if cfg.preconditioner == "two_level" else None
    # Without hard colliders S differs from I only at the model's constrained vertices and the
    # handles.
    filtered_at = None if hard else jnp.concatenate([model.constrained,
                                                     control.vertices.astype(model.constrained.dtype)])
    newton = None
    if cfg.newton_iterations:
        dv, info, newton, residual = _converged_step(model, params, state, lin, h, a, b, f, S, z, guess, coarse,
                                                     filtered_at, cfg)
        carry = derivative_carry
    else:
        dv, info, *carry = filtered_solve(
            model.structure, blocks, rhs, S, z, guess, tol=cfg.cg_tol,
            derivative_tol=min(cfg.cg_tol, cfg.derivative_cg_tol), max_iter=cfg.cg_max_iter,
            method=cfg.method, product=product, coarse=coarse, filtered_at=filtered_at,
            derivative_carry=derivative_carry, derivative_precision=cfg.derivative_precision,
            shift=shift)
        carry = carry[0] if carry else None
    v_new = v + dv
    impulse = jnp.zeros_like(m)
    if hard:
        # Constraint impulse = the step's residual in the constrained directions (B&W §5.3), N·s:
        # of the unfiltered linear system, A(Δv + s) − rhs (the full right-hand side being
        # rhs − A·shift), or of the nonlinear one, R(Δv), when the step is converged.
        if newton is None:
            u = dv if shift is None else dv + shift
            st = model.structure
            residual = _apply_system(st.offsets, product[0], st.cols, lax.stop_gradient(blocks), product[1],
                                     u.T).T - rhs
        J_n = jnp.where(in_contact, jnp.sum(residual * normal, axis=1), 0.0)
        vn = jnp.sum(v_new * normal, axis=1, keepdims=True)
        vt = v_new - vn * normal
        vt_norm = jnp.sqrt(jnp.sum(vt * vt, axis=1) + 1e-30)
        keep = jnp.clip(1.0 - mu * jnp.maximum(J_n, 0.0) / (m * vt_norm), 0.0, 1.0)
        v_new = jnp.where(in_contact[:, None], vn * normal + keep[:, None] * vt, v_new)
        impulse = J_n
    x_new = lin.x_base + lin.c * v_new

    # ‖w_u‖, ‖w_v‖ at x are the triangle factors' lengths (same layout, same formula).
    stretch_now = jnp.stack([terms.tri.wu_len, terms.tri.wv_len])
    dstretch = jnp.max(jnp.abs(stretch_magnitudes(lay.gather(TL, x_new), model.tri_duv_inv) - stretch_now))
    stats = StepStats(
        t=state.t,
        e_stretch=jnp.sum(terms.e_stretch), e_shear=jnp.sum(terms.e_shear),
        e_bend=jnp.sum(terms.e_bend),
        e_kinetic=0.5 * jnp.sum(m[:, None] * v * v),
        e_gravity=-jnp.sum(m[:, None] * x * model.gravity.astype(x.dtype)),
        cg_iterations=info.iterations, cg_residual=info.residual,
        cg_converged=info.converged,
        n_contacts=jnp.sum(in_contact) + (contact.n_engaged if smooth else 0),
        max_stretch_change=dstretch,
        forces_finite=terms.finite,
        newton_iterations=jnp.zeros((), jnp.int32) if newton is None else newton.iterations,
        newton_residual=jnp.full((), jnp.nan, x.dtype) if newton is None else newton.residual,
        newton_converged=jnp.ones((), bool) if newton is None else newton.converged,
    )
    new_state = State(x=x_new, v=v_new, t=state.t + h, x_prev=x, v_prev=v,
                      has_prev=jnp.asarray(True), contact_impulse=impulse, dv=dv,
                      dv_prev=state.dv)
    return new_state, stats, carry
