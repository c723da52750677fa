"""The internal forces' reverse-mode derivative, written out by hand.

:func:`clothjax.forces.element_terms` takes the elastic forces f_e(x) (stretch, shear, bend) and
the damping forces f_d(x, v) (their damping, drag) from one function. Reverse mode needs, for
cotangents λ of f_e and ν of f_d, the gradient of the scalar

    L = λ·f_e + ν·f_d

with respect to x, v and the parameters. JAX's own transpose of the element code writes and
re-reads a stacked cotangent for every intermediate factor: on hanging66 it took ~2.2 ms over
the ~0.9 ms forward for the triangles and ~2.4 over ~1.1 ms for the bend quads. Here the gradient
is formed per element from a handful of reduced vectors: 1.6 and 2.2 ms with the forward
(benchmarks/RESULTS.md, "2026-12-16 (eighth session)").

Every internal force comes from a condition C (B&W 1998 eq. 7 and 11, thesis §3.1) as
f_e = −k C ∇C and f_d = −d Ċ ∇C, with Ċ = ∇C·v. Write Λ = ∇C·λ and N = ∇C·ν. Then
L = −Σ_C (k C Λ + d Ċ N) and, with H = ∇²C,

    ∂L/∂x = −Σ_C [ k Λ ∇C + H (k C λ + d N v + d Ċ ν) ]
    ∂L/∂v = −Σ_C d N ∇C
    ∂L/∂k = −Σ C Λ,    ∂L/∂d = −Σ Ċ N.

**Stretch and shear** (the closed forms of :mod:`clothjax.forces`). With w_u = Σ_i cu_i x_i,
w_v = Σ_i cv_i x_i and the reductions ā_u = Σ_i cu_i a_i, ā_v = Σ_i cv_i a_i of any vertex
field a, the Hessian products are

    (H_u W)_i = s cu_i (I − ŵ_uŵ_uᵀ) W̄_u / ‖w_u‖,     (H_s W)_i = s (cu_i W̄_v + cv_i W̄_u),

so the whole triangle gradient is ∂L/∂x_i = −(cu_i A_u + cv_i A_v) and
∂L/∂v_i = −(cu_i B_u + cv_i B_v) with per-triangle 3-vectors

    A_u = s [k_st Λ_u ŵ_u + (I − ŵ_uŵ_uᵀ) W_uu/‖w_u‖ + k_sh Λ_s w_v + W_sv],
    W_uu = k_st C_u λ̄_u + d_st N_u w̄'_u + d_st Ċ_u ν̄_u,  W_sv = k_sh C_s λ̄_v + d_sh N_s w̄'_v + d_sh Ċ_s ν̄_v,
    B_u = s [d_st N_u ŵ_u + d_sh N_s w_v]

(w̄' the reduced velocities; A_v, B_v with u and v swapped). The rest stretches enter as
∂C_u/∂b_u = −s, so ∂L/∂b_u = k_st s Σ Λ_u.

**Drag** f_i = −k_a a (n̂·v̄) n̂/3 at each vertex (part of f_d): with Σν = Σ_i ν_i,
∂L/∂v_j = −k_a a (n̂·Σν) n̂/9, ∂L/∂n̂ = −k_a a [(n̂·Σν) v̄ + (n̂·v̄) Σν]/3, carried to x through
n̂ = n/‖n‖ and n = (x_1 − x_0) × (x_2 − x_0).

**Bend** (C = θ): H_θ w is the closed-form derivative of ∇θ along w (:func:`bend_force_vjp`),
one per quad.

Values read by several output entries are kept in memory (:mod:`clothjax.materialise`):
without that, XLA evaluated the whole expression once per entry, and the hand version was no
faster than autodiff. ``tests/test_forces_vjp.py`` compares every output with JAX's reverse mode
of the force code and with forward mode (⟨λ, J t⟩ = ⟨Jᵀλ, t⟩).
"""

from __future__ import annotations

import jax.numpy as jnp

from . import layout as lay
from .materialise import keep, runtime_one
from . import vec3
from .stretch_shear import area_factor, uv_weights


def _reduce(c, A):
    """Σ_i c_i A_i for weights ``c (m, *batch)`` and vertex vectors ``A (m, 3, *batch)``."""
    return sum(ci * Ai for ci, Ai in zip(vec3.parts(c), vec3.parts(A)))


def _masked(a, valid):
    return a if valid is None else jnp.where(valid, a, 0.0)


def triangle_force_vjp(layout, duv_inv, area, area_scaling, params, x, v, lam, nu):
    """∂L/∂x, ∂L/∂v ``(n, 3)`` and the parameter gradients (a dict) of the stretch, shear,
    their damping and drag forces, for the cotangents ``lam`` = λ of the elastic and ``nu`` = ν
    of the damping forces ``(n, 3)`` (module docstring)."""
    n = x.shape[0]
    X, V, La, Nu = (lay.gather(layout, a) for a in (x, v, lam, nu))
    cu, cv = uv_weights(duv_inv)
    s = area_factor(area, area_scaling)
    w_u, w_v = _reduce(cu, X), _reduce(cv, X)
    wd_u, wd_v = _reduce(cu, V), _reduce(cv, V)
    lb_u, lb_v = _reduce(cu, La), _reduce(cv, La)
    nb_u, nb_v = _reduce(cu, Nu), _reduce(cv, Nu)
    one = runtime_one(x)
    w_u, w_v, wd_u, wd_v, lb_u, lb_v, nb_u, nb_v = (keep(a, one) for a in (w_u, w_v, wd_u, wd_v, lb_u, lb_v,
                                                                         nb_u, nb_v))
    l_u, l_v = vec3.norm(w_u), vec3.norm(w_v)
    h_u, h_v = keep(w_u / l_u, one), keep(w_v / l_v, one)
    dot = vec3.dot
    C_u, C_v, C_s = s * (l_u - params.b_u), s * (l_v - params.b_v), s * dot(w_u, w_v)
    Cd_u, Cd_v, Cd_s = s * dot(h_u, wd_u), s * dot(h_v, wd_v), s * (dot(w_v, wd_u) + dot(w_u, wd_v))
    L_u, L_v, L_s = s * dot(h_u, lb_u), s * dot(h_v, lb_v), s * (dot(w_v, lb_u) + dot(w_u, lb_v))
    N_u, N_v, N_s = s * dot(h_u, nb_u), s * dot(h_v, nb_v), s * (dot(w_v, nb_u) + dot(w_u, nb_v))
    C_u, C_v, C_s, Cd_u, Cd_v, Cd_s, L_u, L_v, L_s, N_u, N_v, N_s = (
        keep(a, one) for a in (C_u, C_v, C_s, Cd_u, Cd_v, Cd_s, L_u, L_v, L_s, N_u, N_v, N_s))
    kst, dst, ksh, dsh = params.k_stretch, params.d_stretch, params.k_shear, params.d_shear

    def proj(h, W, l):
        return (W - h * dot(h, W)) / l

    W_uu = kst * C_u * lb_u + dst * N_u * wd_u + dst * Cd_u * nb_u
    W_vv = kst * C_v * lb_v + dst * N_v * wd_v + dst * Cd_v * nb_v
    W_su = ksh * C_s * lb_u + dsh * N_s * wd_u + dsh * Cd_s * nb_u
    W_sv = ksh * C_s * lb_v + dsh * N_s * wd_v + dsh * Cd_s * nb_v
    A_u = s * (kst * L_u * h_u + proj(h_u, W_uu, l_u) + ksh * L_s * w_v + W_sv)
    A_v = s * (kst * L_v * h_v + proj(h_v, W_vv, l_v) + ksh * L_s * w_u + W_su)
    B_u = s * (dst * N_u * h_u + dsh * N_s * w_v)
    B_v = s * (dst * N_v * h_v + dsh * N_s * w_u)

    # Drag, through n̂ = n/‖n‖.
    X0, X1, X2 = vec3.parts(X)
    e1, e2 = X1 - X0, X2 - X0
    nrm = vec3.cross(e1, e2)
    ln = vec3.norm(nrm)
    nh = nrm / ln
    vbar = sum(vec3.parts(V)) / 3.0
    nsum = sum(vec3.parts(Nu))
    c = params.k_drag * area / 3.0
    pv, pn = dot(nh, vbar), dot(nh, nsum)
    g_v = -(c * pn / 3.0) * nh
    g_nh = -c * (pn * vbar + pv * nsum)
    g_n = (g_nh - nh * dot(nh, g_nh)) / ln
    xd1, xd2 = vec3.cross(e2, g_n), vec3.cross(g_n, e1)
    xd = (-(xd1 + xd2), xd1, xd2)
    # Each of these is read by several of the 18 output entries per triangle: kept in memory,
    # not re-evaluated inside each entry's kernel (:mod:`clothjax.materialise`).
    A_u, A_v, B_u, B_v, g_v, xd1, xd2 = (keep(a, one) for a in (A_u, A_v, B_u, B_v, g_v, xd1, xd2))
    xd = (-(xd1 + xd2), xd1, xd2)

    cus, cvs = vec3.parts(cu), vec3.parts(cv)
    valid = layout.valid if layout.is_stencil else None
    rows = [_masked(jnp.concatenate([xd[i] - cus[i] * A_u - cvs[i] * A_v, g_v - cus[i] * B_u - cvs[i] * B_v]),
                    valid) for i in range(3)]
    g = lay.scatter_rows(layout, rows, n)
    tot = lambda a: jnp.sum(_masked(a, valid))
    grads = dict(k_stretch=-tot(C_u * L_u + C_v * L_v), d_stretch=-tot(Cd_u * N_u + Cd_v * N_v),
                 k_shear=-tot(C_s * L_s), d_shear=-tot(Cd_s * N_s), k_drag=-tot(area / 3.0 * pv * pn),
                 b_u=kst * tot(s * L_u), b_v=kst * tot(s * L_v))
    return g[:, :3], g[:, 3:], grads


def bend_force_vjp(layout, params, x, v, lam, nu):
    """:func:`triangle_force_vjp` for the bend force and its damping.

    With e = x_e1 − x_e0, d_k = x_pk − x_e0, n_0 = e × d_0, n_1 = d_1 × e, a_k = n_k/‖n_k‖²,
    ℓ = ‖e‖ and t_k = d_k·ê (:mod:`clothjax.forces`), ∇θ_v = α_v a_0 + β_v a_1 with
    α = (ℓ − t_0, t_0, −ℓ, 0), β = (ℓ − t_1, t_1, 0, −ℓ). Its derivative along W is

        d∇θ_v = dα_v a_0 + α_v da_0 + dβ_v a_1 + β_v da_1,
        da_k = (dn_k − 2 a_k (n_k·dn_k))/‖n_k‖²,  dn_0 = de × d_0 + e × dd_0,  dn_1 = dd_1 × e + d_1 × de,
        dℓ = ê·de,  dt_k = dd_k·ê + d_k·(de − ê dℓ)/ℓ,

    with de = W_e1 − W_e0 and dd_k = W_pk − W_e0: that is H_θ W, since H_θ is symmetric."""
    from .bend import dihedral_angle

    n = x.shape[0]
    X, V, La, Nu = (lay.gather(layout, a) for a in (x, v, lam, nu))
    valid = layout.valid if layout.is_stencil else None
    one = runtime_one(x)
    dot, cross = vec3.dot, vec3.cross
    X0, X1, X2, X3 = vec3.parts(X)
    e, d0, d1 = X1 - X0, X2 - X0, X3 - X0
    n0, n1 = cross(e, d0), cross(d1, e)
    q0, q1 = dot(n0, n0), dot(n1, n1)
    l = vec3.norm(e)
    eh = keep(e / l, one)
    a0, a1 = keep(n0 / q0, one), keep(n1 / q1, one)
    t0, t1 = keep(dot(d0, eh), one), keep(dot(d1, eh), one)
    l = keep(l, one)
    alpha, beta = (l - t0, t0, -l, None), (l - t1, t1, None, -l)

    def combine(al, be, A0, A1):
        rows = []
        for a_v, b_v in zip(al, be):
            r = (0.0 if a_v is None else a_v * A0) + (0.0 if b_v is None else b_v * A1)
            rows.append(r)
        return rows

    grad = [keep(r, one) for r in combine(alpha, beta, a0, a1)]
    theta = keep(dihedral_angle(X), one)
    contract = lambda rows, A: sum(dot(r, Ai) for r, Ai in zip(rows, vec3.parts(A)))
    L_b, N_b, thd = (keep(contract(grad, a), one) for a in (La, Nu, V))
    kb, db = params.k_bend, params.d_bend
    c_la, c_v, c_nu = kb * theta, db * N_b, db * thd
    W = [c_la * Li + c_v * Vi + c_nu * Ni for Li, Vi, Ni in zip(vec3.parts(La), vec3.parts(V), vec3.parts(Nu))]
    de, dd0, dd1 = keep(W[1] - W[0], one), keep(W[2] - W[0], one), keep(W[3] - W[0], one)
    dn0, dn1 = cross(de, d0) + cross(e, dd0), cross(dd1, e) + cross(d1, de)
    da0 = keep((dn0 - 2.0 * a0 * dot(n0, dn0)) / q0, one)
    da1 = keep((dn1 - 2.0 * a1 * dot(n1, dn1)) / q1, one)
    dl = keep(dot(eh, de), one)
    de_hat = (de - eh * dl) / l
    dt0, dt1 = keep(dot(dd0, eh) + dot(d0, de_hat), one), keep(dot(dd1, eh) + dot(d1, de_hat), one)
    dalpha, dbeta = (dl - dt0, dt0, -dl, None), (dl - dt1, dt1, None, -dl)
    HW = [p + q for p, q in zip(combine(dalpha, dbeta, a0, a1), combine(alpha, beta, da0, da1))]
    rows = [_masked(jnp.concatenate([-(kb * L_b) * g - hw, -(db * N_b) * g]), valid) for g, hw in zip(grad, HW)]
    g = lay.scatter_rows(layout, rows, n)
    tot = lambda a: jnp.sum(_masked(a, valid))
    return g[:, :3], g[:, 3:], dict(k_bend=-tot(theta * L_b), d_bend=-tot(thd * N_b))
