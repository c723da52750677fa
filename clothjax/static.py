"""Static equilibrium of a cloth with held vertices, and its derivative by the implicit function theorem.

A static drape is a stationary point of the potential energy (B&W's conditions, thesis §3.1)

    Π(x; θ) = Σ_tri k_st/2 (C_u² + C_v²) + k_sh/2 C_s²  +  Σ_edge k_b/2 θ_e²  −  Σ_i m_i g·x_i,

with lumped masses m_i = ρ·a_i (:func:`clothjax.forces.vertex_masses`), so that f = −∂Π/∂x is the
simulator's elastic force plus gravity at zero velocity (``tests/test_static.py`` checks it against
:func:`clothjax.forces.element_terms`). The energy is the project's own
(:func:`clothjax.forces.element_energies` and the condition functions under it).

:func:`solve_static` finds x* with f(x*) = 0 at the model's free vertices by Newton on the exact
Hessian K = ∂²Π/∂x², assembled on the host from per-element Hessians (autodiff of one element's
energy), factorised by scipy's sparse LU, with a backtracking (Armijo) line search on Π. Far from
the equilibrium the step is shifted (Levenberg, (K + μ·diag|K|) d = −g) until it descends and stays
within a trust radius; near it μ = 0 and the step is Newton's. Should no shift descend, the step
uses the projected Hessian (each element's with its negative eigenvalues clamped to zero). A
converged saddle (negative lowest eigenvalue) is left along its unstable mode. The fold pattern of
a drape is a bifurcation: the equilibrium found is the one whose basin holds the start.

:func:`equilibrium_jacobian` is the implicit function theorem at x*: ∂f/∂x dx* + ∂f/∂θ dθ = 0, so

    dx*/dθ = −K⁻¹ ∂f/∂θ = −K⁻¹ ∂²Π/∂x∂θ  (one LU factorisation, one solve per constant).

Only full position constraints (pins) are supported; a model with plane or line constraints, or
colliders, raises :class:`~clothjax.errors.InputError`. Float64 is expected (the Newton test
tolerances are below float32's resolution).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .bend import dihedral_angle
from .errors import InputError
from .forces import vertex_masses
from .params import PARAM_FIELDS, ClothParams
from .stretch_shear import conditions

__all__ = ["StaticResult", "static_energy", "static_forces", "solve_static", "equilibrium_jacobian"]


class StaticResult(NamedTuple):
    """What :func:`solve_static` found.

    x: ``(n_vert, 3)`` positions, m (held vertices as given).
    converged: whether the largest free force fell below ``force_tol`` × the mean vertex weight.
    iterations: Newton iterations taken.
    force_residual: the largest free-vertex force at ``x``, N.
    weight: the mean vertex weight m̄·|g|, N (the residual's scale).
    energy: Π(x), J.
    projected_steps: iterations that used the projected Hessian (no shift of the exact one gave a
        descent direction).
    shifted_steps: iterations whose exact Hessian carried a Levenberg shift μ·diag|K| > 0.
    saddle_escapes: times a converged saddle was left along its unstable mode.
    min_eigenvalue: smallest eigenvalue of the exact free-DOF Hessian at ``x``, N/m (> 0: a stable
        equilibrium, a local minimum of Π; ≤ 0: a saddle, or a lost convergence); NaN if not computed.
    reason: ``"converged"``, ``"max_iter"`` or ``"line_search_failed"``.
    history: ``(iterations + 1,)`` the largest free force at each iterate, N.
    """

    x: np.ndarray
    converged: bool
    iterations: int
    force_residual: float
    weight: float
    energy: float
    projected_steps: int
    shifted_steps: int
    saddle_escapes: int
    min_eigenvalue: float
    reason: str
    history: np.ndarray


def _check_model(model) -> np.ndarray:
    """The free vertices of ``model`` (bool ``(n_vert,)``), or InputError for unsupported models."""
    S = np.asarray(model.filter_S)
    pinned = np.all(np.abs(S) < 1e-12, axis=(1, 2))
    free = np.all(np.abs(S - np.eye(3)) < 1e-12, axis=(1, 2))
    if not np.all(pinned | free):
        raise InputError("solve_static: only pins are supported, the model has plane or line constraints")
    if model.colliders:
        raise InputError("solve_static: colliders are not supported; hold the support's vertices as pins")
    if not pinned.any():
        raise InputError("solve_static: the model holds no vertex, so a static drape has no equilibrium")
    return free


def _tri_energy(X, duv_inv, area, params, area_scaling):
    C_u, C_v, C_s = conditions(X, duv_inv, area, params.b_u, params.b_v, area_scaling)
    return 0.5 * params.k_stretch * (C_u**2 + C_v**2) + 0.5 * params.k_shear * C_s**2


def _bend_energy(X, params):
    return 0.5 * params.k_bend * dihedral_angle(X) ** 2


def static_energy(model, params: ClothParams, x) -> jax.Array:
    """Π(x) of the module docstring, J, for positions ``x (n_vert, 3)`` (m)."""
    mesh = model.mesh
    Xt = jnp.moveaxis(x[mesh.faces], (1, 2), (0, 1))
    Xb = jnp.moveaxis(x[mesh.bend_quads], (1, 2), (0, 1))
    e = jnp.sum(_tri_energy(Xt, mesh.tri_duv_inv, mesh.tri_area, params, model.area_scaling))
    e = e + jnp.sum(_bend_energy(Xb, params))
    return e - jnp.sum(vertex_masses(mesh, params)[:, None] * model.gravity * x)


def static_forces(model, params: ClothParams, x) -> jax.Array:
    """f = −∂Π/∂x, ``(n_vert, 3)`` N: elastic forces plus gravity at rest (held vertices included)."""
    return -jax.grad(static_energy, argnums=2)(model, params, x)


@eqx.filter_jit
def _energy_and_gradient(model, params, x):
    return jax.value_and_grad(static_energy, argnums=2)(model, params, x)


@eqx.filter_jit
def _element_hessians(model, params, x, project):
    """Per-element Hessians of Π: ``(n_tri, 9, 9)`` and ``(n_edge, 12, 12)``; with ``project``,
    each with its negative eigenvalues set to zero (positive semi-definite)."""
    mesh = model.mesh
    ht = jax.vmap(jax.hessian(lambda X, D, a: _tri_energy(X, D, a, params, model.area_scaling)))(
        x[mesh.faces], mesh.tri_duv_inv, mesh.tri_area).reshape(-1, 9, 9)
    hb = jax.vmap(jax.hessian(lambda X: _bend_energy(X, params)))(x[mesh.bend_quads]).reshape(-1, 12, 12)

    def psd(h):
        h = 0.5 * (h + jnp.swapaxes(h, -1, -2))
        w, V = jnp.linalg.eigh(h)
        return jnp.einsum("...ik,...k,...jk->...ij", V, jnp.maximum(w, 0.0), V)

    return (psd(ht), psd(hb)) if project else (ht, hb)


@eqx.filter_jit
def _gradient_parameter_jacobian(model, params, x):
    """∂(∂Π/∂x)/∂θ for every field of ``params``: a ClothParams of ``(n_vert, 3)`` arrays."""
    grad = lambda p: jax.grad(static_energy, argnums=2)(model, p, x)
    return jax.jacfwd(grad)(params)


class _Assembly:
    """COO indices of the element Hessians in the free-DOF matrix (built once per model)."""

    def __init__(self, model, free):
        mesh = model.mesh
        n = model.n_vertices
        dof = np.full(3 * n, -1)
        free_dofs = np.flatnonzero(np.repeat(free, 3))
        dof[free_dofs] = np.arange(free_dofs.size)
        self.n_free = free_dofs.size
        self.free_dofs = free_dofs
        self.parts = []
        for el in (np.asarray(mesh.faces), np.asarray(mesh.bend_quads)):
            g = (3 * el[:, :, None] + np.arange(3)).reshape(len(el), -1)  # (E, 3m) global dofs
            r = np.broadcast_to(dof[g][:, :, None], (len(el), g.shape[1], g.shape[1]))
            c = np.swapaxes(r, 1, 2)
            keep = (r >= 0) & (c >= 0)
            self.parts.append((keep, r[keep], c[keep]))

        rows = np.concatenate([p[1] for p in self.parts])
        cols = np.concatenate([p[2] for p in self.parts])
        key = cols.astype(np.int64) * self.n_free + rows
        uniq, self.slot = np.unique(key, return_inverse=True)
        self.indices = (uniq % self.n_free).astype(np.int32)
        self.indptr = np.searchsorted(uniq // self.n_free, np.arange(self.n_free + 1)).astype(np.int32)

    def matrix(self, hessians) -> sp.csc_matrix:
        data = np.concatenate([np.asarray(h)[keep] for h, (keep, _, _) in zip(hessians, self.parts)])
        K = sp.csc_matrix((np.bincount(self.slot, weights=data, minlength=len(self.indices)),
                           self.indices, self.indptr), shape=(self.n_free, self.n_free))
        return 0.5 * (K + K.T)


def _factor(K):
    try:
        return spla.splu(K, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                         options=dict(SymmetricMode=True))
    except RuntimeError:  # exactly singular
        return None


def _lowest_mode(K):
    """The smallest of the three eigenvalues of symmetric ``K`` nearest zero, and its eigenvector
    (shift-invert Lanczos about a small negative shift, so a singular K still factorises);
    ``(nan, None)`` where ARPACK fails. A negative eigenvalue far from zero would be missed, but
    the unstable modes of a converged drape are its soft fold modes, near zero."""
    try:
        sigma = -1e-9 * abs(K.diagonal()).max()
        w, V = spla.eigsh(K, k=min(3, K.shape[0] - 1), sigma=sigma, which="LM", tol=1e-8)
        j = int(np.argmin(w))
        return float(w[j]), V[:, j]
    except Exception:  # ARPACK may fail to converge
        return float("nan"), None


def _line_search(evaluate, x, e, g, d, fd, fmax):
    """Backtracking from a full step: Armijo on Π; near the solution Π's change is at roundoff, so
    a step that reduces the largest force is accepted as well. ``(step, accepted)``."""
    step = 1.0
    for _ in range(40):
        xt = x.copy()
        xt.reshape(-1)[fd] += step * d
        et, gt = evaluate(xt)
        if np.isfinite(et) and (et <= e + 1e-4 * step * (g @ d)
                                or (et <= e + 1e-14 * abs(e) and np.abs(gt).max() < fmax)):
            return step, True
        step *= 0.5
    return step, False


def solve_static(model, params: ClothParams, x0, *, force_tol: float = 1e-8, max_iter: int = 100,
                 max_step: float = 0.02, stability: bool = True, max_escapes: int = 5,
                 escape_step: float = 2e-3) -> StaticResult:
    """Newton with a line search from ``x0 (n_vert, 3)`` (m) to f(x*) = 0 at the free vertices.

    Args:
        model: a :class:`~clothjax.model.ClothModel` with pins (the held vertices stay at ``x0``).
        params: constants; only k_stretch, k_shear, k_bend, density, b_u, b_v matter.
        force_tol: convergence when max |f_i| < force_tol × the mean vertex weight.
        max_iter: Newton iterations at most.
        max_step: the largest vertex displacement of one step before the line search, m.
        stability: at a converged point, compute the smallest eigenvalue of the exact Hessian
            (``min_eigenvalue``); where it is negative (a saddle, not a rest state) step
            ``escape_step`` m along its mode to the lower-energy side and go on, at most
            ``max_escapes`` times. A reported negative ``min_eigenvalue`` is a saddle left as is.

    Returns a :class:`StaticResult`; a start or an iterate with non-finite energy raises
    :class:`~clothjax.errors.InputError`. Not converging is reported, not raised.
    """
    free = _check_model(model)
    asm = _Assembly(model, free)
    x = np.array(x0, dtype=np.float64)
    if x.shape != (model.n_vertices, 3) or not np.all(np.isfinite(x)):
        raise InputError(f"solve_static: x0 must be finite with shape ({model.n_vertices}, 3), got {x.shape}")
    weight = float(np.mean(np.asarray(vertex_masses(model.mesh, params))) * np.linalg.norm(np.asarray(model.gravity)))
    fd = asm.free_dofs

    def evaluate(x):
        e, g = _energy_and_gradient(model, params, jnp.asarray(x))
        return float(e), np.asarray(g).reshape(-1)[fd]

    e, g = evaluate(x)
    if not np.isfinite(e):
        raise InputError("solve_static: the energy is not finite at the start x0 (a degenerate triangle?)")
    history = [np.abs(g).max()]
    projected, shifted, escapes, reason, it, lam = 0, 0, 0, "max_iter", 0, float("nan")
    mu = 0.0
    while it < max_iter:
        if history[-1] < force_tol * weight:
            if not stability:
                reason = "converged"
                break
            K = asm.matrix(_element_hessians(model, params, jnp.asarray(x), False))
            lam, mode = _lowest_mode(K)
            scale = abs(K.diagonal()).max()
            if not (lam < -1e-9 * scale and mode is not None and escapes < max_escapes):
                reason = "converged"
                break
            # A saddle: step along its unstable mode, to the lower side, and go on descending.
            escapes += 1
            mode = mode * (escape_step / np.abs(mode).max())
            x_best = None
            for _ in range(20):  # the largest step along the mode, halved, that lowers Π
                for sign in (1.0, -1.0):
                    xt = x.copy()
                    xt.reshape(-1)[fd] += sign * mode
                    if evaluate(xt)[0] < e - 1e-14 * abs(e):
                        x_best = xt
                        break
                if x_best is not None:
                    break
                mode = 0.5 * mode
            if x_best is None:
                reason = "converged"
                break
            x = x_best
            e, g = evaluate(x)
            history.append(np.abs(g).max())
            continue
        it += 1
        # Shifted Newton (Levenberg): (K + μ D) d = −g with D = diag|K|, μ raised until d
        # descends and moves no vertex more than max_step (a trust region that damps the soft
        # bending modes and not the stiff stretch ones), lowered after full steps, raised after
        # short ones; μ = 0 near a minimum, where the step is Newton's.
        K = asm.matrix(_element_hessians(model, params, jnp.asarray(x), False))
        D = sp.diags(np.abs(K.diagonal()) + 1e-300, format="csc")
        d = None
        for tries in range(12):
            lu = _factor(K + mu * D if mu > 0 else K)
            if lu is not None:
                d = -lu.solve(g)
                descent = np.all(np.isfinite(d)) and g @ d < -1e-12 * np.linalg.norm(g) * np.linalg.norm(d)
                if descent and np.abs(d).max() <= max_step:
                    break
                if descent and tries == 11:
                    break
            d = None if tries < 11 else d
            mu = max(4.0 * mu, 1e-8)
        if d is None:
            projected += 1
            Kp = asm.matrix(_element_hessians(model, params, jnp.asarray(x), True))
            d = -_factor(Kp + 1e-10 * abs(Kp.diagonal()).max() * sp.identity(Kp.shape[0], format="csc")).solve(g)
        if mu > 0:
            shifted += 1
        dmax = np.abs(d).max()
        if dmax > max_step:
            d *= max_step / dmax
        step, accepted = _line_search(evaluate, x, e, g, d, fd, history[-1])
        if not accepted:  # a direction spoilt by roundoff: the Jacobi-scaled gradient descends
            d = -g / (np.abs(K.diagonal()) + 1e-300)
            d *= min(1.0, max_step / np.abs(d).max())
            step, accepted = _line_search(evaluate, x, e, g, d, fd, history[-1])
            mu = max(4.0 * mu, 1e-6)
        if accepted:
            xt = x.copy()
            xt.reshape(-1)[fd] += step * d
            et, gt = evaluate(xt)
        if not accepted:
            reason = "line_search_failed"
            break
        mu = (0.0 if mu < 1e-10 else mu / 4.0) if step == 1.0 else (max(4.0 * mu, 1e-6) if step < 0.25 else mu)
        x, e, g = xt, et, gt
        history.append(np.abs(g).max())
    if reason == "max_iter" and history[-1] < force_tol * weight:
        reason = "converged"
    return StaticResult(x=x, converged=reason == "converged", iterations=it, force_residual=float(history[-1]),
                        weight=weight, energy=e, projected_steps=projected, shifted_steps=shifted, saddle_escapes=escapes,
                        min_eigenvalue=lam,
                        reason=reason, history=np.asarray(history))


def equilibrium_jacobian(model, params: ClothParams, x_star, wrt=("k_stretch", "k_shear", "k_bend", "density")):
    """dx*/dθ by the implicit function theorem, ``(n_vert, 3, len(wrt))`` m per unit of each field.

    dx*/dθ = −K⁻¹ ∂²Π/∂x∂θ at the free vertices (zero at the held ones), K the exact Hessian at
    ``x_star``, which must be an equilibrium (:func:`solve_static`). Raises
    :class:`~clothjax.errors.InputError` for an unknown field or a singular K (not an isolated
    equilibrium).
    """
    unknown = [w for w in wrt if w not in PARAM_FIELDS]
    if unknown:
        raise InputError(f"equilibrium_jacobian: unknown field(s) {unknown}; fields are {list(PARAM_FIELDS)}")
    free = _check_model(model)
    asm = _Assembly(model, free)
    x_star = jnp.asarray(x_star, dtype=jnp.float64)
    lu = _factor(asm.matrix(_element_hessians(model, params, x_star, False)))
    if lu is None:
        raise InputError("equilibrium_jacobian: the Hessian at x_star is singular (not an isolated equilibrium)")
    dg = _gradient_parameter_jacobian(model, params, x_star)
    rhs = np.stack([np.asarray(getattr(dg, w)).reshape(-1)[asm.free_dofs] for w in wrt], axis=1)
    out = np.zeros((3 * model.n_vertices, len(wrt)))
    out[asm.free_dofs] = -lu.solve(rhs)
    return out.reshape(model.n_vertices, 3, len(wrt))
