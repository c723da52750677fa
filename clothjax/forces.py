"""Per-element forces, energies and Jacobian blocks of the cloth model.

Every internal force follows B&W 1998 eq. (7)/(11) from a condition function C:

    E   = k/2 · CᵀC                                 (thesis eq. 3.1)
    f   = −∂E/∂x = −k (∂C/∂x)ᵀ C
    ∂f/∂x = −k [ (∂C/∂x)ᵀ(∂C/∂x) + Σ_i C_i ∂²C_i/∂x² ]   (exact, symmetric)
    d   = −k_d (∂C/∂x)ᵀ Ċ,   Ċ = Σ_m (∂C/∂x_m)ᵀ ẋ_m     (thesis §3.1 corrected Ċ)
    ∂d/∂v = −k_d (∂C/∂x)ᵀ(∂C/∂x)

B&W §5.2 drop the non-symmetric ∂d/∂x = −k_d Σ_i Ċ_i ∂²C_i/∂x² from the implicit
solve; so do we (it is returned by nothing and enters no solve). The condition
Jacobians and Hessians are exact, taken by forward-mode autodiff of the condition
functions in :mod:`clothjax.stretch_shear` and :mod:`clothjax.bend`.

Air drag (B&W §4.5 style, as in the thesis' simulator): each triangle feels
f = −k_a·a·(n̂ᵀv̄)n̂ with v̄ the mean of its vertex velocities, shared equally by its
three vertices; its velocity Jacobian −k_a·a/9·n̂n̂ᵀ couples every vertex pair. The
dependence of n̂ on x is not linearised (as B&W). Gravity is f = m g with lumped
masses m = ρ·Σa/3.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .bend import bend_condition
from .stretch_shear import shear_condition, stretch_condition

# Force terms, in the order of ``ElementTerms.finite`` (used to name an exploding term).
FORCE_TERMS = ("stretch", "shear", "bend", "damping", "drag", "gravity")


class ElementTerms(NamedTuple):
    """Forces and Jacobian blocks at one state.

    f: ``(n_vert, 3)`` total force (elastic + damping + drag + gravity), N.
    K_tri: ``(n_tri, 9, 9)`` ∂f/∂x of stretch + shear, N/m.
    D_tri: ``(n_tri, 9, 9)`` ∂f/∂v of stretch/shear damping and drag, N·s/m.
    K_bend, D_bend: ``(n_edge, 12, 12)`` the same for bending.
    e_stretch, e_shear: ``(n_tri,)`` element energies, J.   e_bend: ``(n_edge,)``, J.
    finite: ``(len(FORCE_TERMS),)`` bool, whether each force term is finite everywhere.
    """

    f: Float[Array, "n_vert 3"]
    K_tri: Float[Array, "n_tri 9 9"]
    D_tri: Float[Array, "n_tri 9 9"]
    K_bend: Float[Array, "n_edge 12 12"]
    D_bend: Float[Array, "n_edge 12 12"]
    e_stretch: Float[Array, " n_tri"]
    e_shear: Float[Array, " n_tri"]
    e_bend: Float[Array, " n_edge"]
    finite: Bool[Array, " 6"]


def _condition_derivatives(cond, xf):
    """C, ∂C/∂x and ∂²C/∂x² of a small vector condition function at ``xf``."""
    C = cond(xf)
    J = jax.jacfwd(cond)(xf)
    H = jax.jacfwd(jax.jacfwd(cond))(xf)
    return C, J, H


def _triangle(x_e, v_e, duv_inv, area, params, area_scaling):
    xf, vf = x_e.reshape(9), v_e.reshape(9)

    def cond(y):
        y = y.reshape(3, 3)
        return jnp.concatenate([
            stretch_condition(y, duv_inv, area, params.b_u, params.b_v, area_scaling),
            shear_condition(y, duv_inv, area, area_scaling)])

    C, J, H = _condition_derivatives(cond, xf)
    k = jnp.stack([params.k_stretch, params.k_stretch, params.k_shear])
    kd = jnp.stack([params.d_stretch, params.d_stretch, params.d_shear])
    f_stretch = -J[:2].T @ (k[:2] * C[:2])
    f_shear = -J[2] * (k[2] * C[2])
    K = -(J.T @ (k[:, None] * J) + jnp.einsum("i,ipq->pq", k * C, H))
    Cdot = J @ vf
    f_damp = -J.T @ (kd * Cdot)
    D = -(J.T @ (kd[:, None] * J))

    # Air drag on the triangle's rest area a along its current unit normal.
    n = jnp.cross(x_e[1] - x_e[0], x_e[2] - x_e[0])
    n_hat = n / jnp.linalg.norm(n)
    v_mean = jnp.mean(v_e, axis=0)
    f_drag = jnp.tile(-params.k_drag * area * jnp.dot(n_hat, v_mean) * n_hat / 3.0, 3)
    D_drag = jnp.kron(jnp.ones((3, 3)), -params.k_drag * area / 9.0 * jnp.outer(n_hat, n_hat))

    e_st = 0.5 * params.k_stretch * (C[0] ** 2 + C[1] ** 2)
    e_sh = 0.5 * params.k_shear * C[2] ** 2
    return (f_stretch, f_shear, f_damp, f_drag, K, D + D_drag, e_st, e_sh)


def _bend(x_q, v_q, params):
    xf, vf = x_q.reshape(12), v_q.reshape(12)
    cond = lambda y: bend_condition(y.reshape(4, 3))
    C, J, H = _condition_derivatives(cond, xf)
    f_el = -params.k_bend * C[0] * J[0]
    K = -params.k_bend * (jnp.outer(J[0], J[0]) + C[0] * H[0])
    f_damp = -params.d_bend * (J[0] @ vf) * J[0]
    D = -params.d_bend * jnp.outer(J[0], J[0])
    return f_el, f_damp, K, D, 0.5 * params.k_bend * C[0] ** 2


def vertex_masses(mesh, params) -> Float[Array, " n_vert"]:
    """Lumped masses m_i = ρ·Σ_t a_t/3 over the triangles incident on i, kg."""
    return params.density * mesh.vertex_area


def _scatter(n, idx, vals):
    return jnp.zeros((n, 3), vals.dtype).at[idx.reshape(-1)].add(vals.reshape(-1, 3))


def element_terms(mesh, params, x, v, gravity, area_scaling: str = "sqrt") -> ElementTerms:
    """All forces, element Jacobian blocks and element energies at ``(x, v)``.

    Args:
        mesh: the :class:`~clothjax.mesh.Mesh`.
        params: :class:`~clothjax.params.ClothParams`.
        x, v: ``(n_vert, 3)`` positions (m) and velocities (m/s).
        gravity: ``(3,)`` acceleration, m/s².
        area_scaling: ``"sqrt"`` (thesis §3.1) or ``"baraff_witkin"``.
    """
    n = x.shape[0]
    faces, quads = mesh.faces, mesh.bend_quads
    tri = jax.vmap(_triangle, in_axes=(0, 0, 0, 0, None, None))(
        x[faces], v[faces], mesh.tri_duv_inv, mesh.tri_area, params, area_scaling)
    f_st, f_sh, f_dt, f_dr, K_tri, D_tri, e_st, e_sh = tri
    bnd = jax.vmap(_bend, in_axes=(0, 0, None))(x[quads], v[quads], params)
    f_b, f_db, K_b, D_b, e_b = bnd
    f_g = vertex_masses(mesh, params)[:, None] * gravity
    f = (_scatter(n, faces, f_st + f_sh + f_dt + f_dr) + _scatter(n, quads, f_b + f_db) + f_g)
    allf = lambda a: jnp.all(jnp.isfinite(a))
    finite = jnp.stack([allf(f_st), allf(f_sh), allf(f_b), allf(f_dt) & allf(f_db),
                        allf(f_dr), allf(f_g)])
    return ElementTerms(f=f, K_tri=K_tri, D_tri=D_tri, K_bend=K_b, D_bend=D_b,
                        e_stretch=e_st, e_shear=e_sh, e_bend=e_b, finite=finite)


def energies(mesh, params, x, area_scaling: str = "sqrt"):
    """Total stretch, shear and bend energies (J) at positions ``x``: a dict of scalars."""
    faces, quads = mesh.faces, mesh.bend_quads

    def tri_e(x_e, duv_inv, area):
        cs = stretch_condition(x_e, duv_inv, area, params.b_u, params.b_v, area_scaling)
        ch = shear_condition(x_e, duv_inv, area, area_scaling)
        return 0.5 * params.k_stretch * jnp.sum(cs**2), 0.5 * params.k_shear * jnp.sum(ch**2)

    e_st, e_sh = jax.vmap(tri_e)(x[faces], mesh.tri_duv_inv, mesh.tri_area)
    e_b = jax.vmap(lambda q: 0.5 * params.k_bend * bend_condition(q)[0] ** 2)(x[quads])
    return {"stretch": jnp.sum(e_st), "shear": jnp.sum(e_sh), "bend": jnp.sum(e_b)}
