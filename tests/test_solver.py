"""MPCG against a dense solve, and every constraint type."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import clothjax as cj
from clothjax import forces, mpcg, sparse
from clothjax.mpcg import filtered_solve

from .helpers import perturbed_grid


def _system(permute=False, nx=3, coarse_aggregates=4, jacobian="exact"):
    mesh, x = perturbed_grid(nx, nx, permute=permute)
    model = cj.make_model(mesh, coarse_aggregates=coarse_aggregates)
    p = cj.ClothParams()
    terms = forces.element_terms(model, p, jnp.asarray(x), jnp.zeros_like(x))
    h = 5e-3
    m = cj.vertex_masses(mesh, p)
    blocks = sparse.assemble(model.structure, jnp.eye(3)[:, :, None] * m,
                             forces.triangle_blocks(terms.tri, p, h * h, h, jacobian=jacobian),
                             forces.bend_blocks(terms.bend, p, h * h, h, jacobian=jacobian),
                             model.tri_layout, model.bend_layout)
    b = h * np.asarray(terms.f)
    return model, blocks, b


def _constraints(n, rng):
    S = np.tile(np.eye(3), (n, 1, 1))
    z = np.zeros((n, 3))
    S[0] = 0.0                                          # fixed
    z[0] = [0.01, -0.02, 0.03]
    nrm = np.array([0.0, 0.6, 0.8])                     # plane constraint
    S[3] = np.eye(3) - np.outer(nrm, nrm)
    z[3] = 0.05 * nrm
    d = np.array([1.0, 0.0, 0.0])                       # line constraint
    S[5] = np.outer(d, d)
    z[5] = np.array([0.0, 0.02, -0.01])
    return S, z


# The constrained vertices of _constraints, one of them twice (a pinned handle appears in
# both of the lists step() joins).
CONSTRAINED = np.array([0, 3, 5, 3])


@pytest.mark.parametrize("filtered_at", [None, CONSTRAINED])
@pytest.mark.parametrize("two_level", [False, True])
@pytest.mark.parametrize("permute", [False, True])
def test_mpcg_matches_dense_constrained_solve(permute, two_level, filtered_at):
    model, blocks, b = _system(permute)
    n = model.n_vertices
    S, z = _constraints(n, np.random.default_rng(0))
    A = sparse.to_dense(model.structure, blocks)
    np.testing.assert_allclose(A, A.T, atol=1e-12 * np.abs(A).max())
    dv, info = filtered_solve(model.structure, blocks, jnp.asarray(b), jnp.asarray(S), jnp.asarray(z),
                              tol=1e-12, max_iter=500, coarse=model.coarse if two_level else None,
                              filtered_at=filtered_at)
    dv = np.asarray(dv)
    assert bool(info.converged) and int(info.iterations) > 0
    # Reference: y = Δv − z in range(S) solving S A S y = S(b − A z).
    Sb = np.zeros((3 * n, 3 * n))
    for i in range(n):
        Sb[3 * i:3 * i + 3, 3 * i:3 * i + 3] = S[i]
    Ahat = Sb @ A @ Sb + np.eye(3 * n) - Sb
    y = np.linalg.solve(Ahat, Sb @ (b.ravel() - A @ z.ravel()))
    np.testing.assert_allclose(dv.ravel(), y + z.ravel(), atol=1e-10 * np.abs(dv).max())
    # Every constraint is honoured exactly.
    np.testing.assert_allclose(dv[0], z[0], atol=1e-14)
    np.testing.assert_allclose(dv[3] @ np.array([0.0, 0.6, 0.8]), 0.05, atol=1e-14)
    np.testing.assert_allclose(dv[5][1:], z[5][1:], atol=1e-14)
    # The free vertices satisfy the unconstrained equations.
    r = (A @ dv.ravel() - b.ravel()).reshape(n, 3)
    free = [i for i in range(n) if i not in (0, 3, 5)]
    np.testing.assert_allclose(r[free], 0.0, atol=1e-9 * np.abs(b).max())


@pytest.mark.parametrize("permute", [False, True])
def test_filtering_at_the_constrained_vertices_only_changes_nothing(permute):
    """Â and S(b − Az) computed at the vertices where S ≠ I only (banded storage: a copy of A
    with those rows and columns filtered) equal the full filtering, and so do the solve's
    derivatives (the sparse right-hand-side filter is transposed in reverse mode). The
    projected Jacobian: the exact one is indefinite on the unpermuted 4×4 grid, where the
    solves break down and both derivatives came out all NaN (which compared equal)."""
    model, blocks, b = _system(permute, nx=4, jacobian="projected")
    st, n = model.structure, model.n_vertices
    S, z = _constraints(n, None)
    S9 = mpcg.to_rows(jnp.asarray(S))
    if st.offsets is not None:
        full = mpcg.filtered_blocks(st.cols, st.offsets, st.diag_k, blocks, S9)
        part = mpcg.filtered_blocks_at(st.cols, st.offsets, blocks, S9, jnp.asarray(CONSTRAINED))
        np.testing.assert_array_equal(np.asarray(part), np.asarray(full))
    c = jnp.asarray(np.random.default_rng(3).standard_normal((n, 3)))

    def loss(bb, at):
        dv, _ = filtered_solve(st, blocks, bb, jnp.asarray(S), jnp.asarray(z), tol=1e-12,
                               max_iter=500, coarse=model.coarse, filtered_at=at)
        return jnp.sum(dv * c)

    bb = jnp.asarray(b)
    np.testing.assert_allclose(float(loss(bb, CONSTRAINED)), float(loss(bb, None)), rtol=1e-10)
    g_part, g_full = jax.grad(loss)(bb, CONSTRAINED), jax.grad(loss)(bb, None)
    assert np.all(np.isfinite(np.asarray(g_full)))
    np.testing.assert_allclose(np.asarray(g_part), np.asarray(g_full), rtol=1e-8,
                               atol=1e-10 * np.abs(np.asarray(g_full)).max())
    t_part = jax.jvp(lambda y: loss(y, CONSTRAINED), (bb,), (c,))[1]
    assert np.isfinite(float(t_part))
    np.testing.assert_allclose(float(t_part), float(jax.jvp(lambda y: loss(y, None), (bb,), (c,))[1]),
                               rtol=1e-8)


def test_dense_method_agrees_with_mpcg():
    model, blocks, b = _system()
    n = model.n_vertices
    S, z = _constraints(n, None)
    args = (model.structure, blocks, jnp.asarray(b), jnp.asarray(S), jnp.asarray(z))
    a, _ = filtered_solve(*args, tol=1e-12, max_iter=500)
    d, _ = filtered_solve(*args, method="dense")
    np.testing.assert_allclose(np.asarray(a), np.asarray(d), atol=1e-11)


def test_non_convergence_is_reported():
    model, blocks, b = _system()
    n = model.n_vertices
    S = np.tile(np.eye(3), (n, 1, 1))
    dv, info = filtered_solve(model.structure, blocks, jnp.asarray(b), jnp.asarray(S),
                              jnp.zeros((n, 3)), tol=1e-12, max_iter=2)
    assert int(info.iterations) == 2 and not bool(info.converged) and float(info.residual) > 1e-12


def _solve_dot(b, c, derivative_tol, max_iter, structure, blocks, S):
    n = b.shape[0]
    dv, _ = filtered_solve(structure, blocks, b, S, jnp.zeros((n, 3)), tol=0.5,
                           derivative_tol=derivative_tol, max_iter=max_iter)
    return jnp.sum(dv * c)


def test_derivative_solves_use_their_own_tolerance_and_flag_non_convergence():
    model, blocks, b = _system()
    n = model.n_vertices
    S = jnp.tile(jnp.eye(3), (n, 1, 1))
    A = sparse.to_dense(model.structure, blocks)
    c = jnp.asarray(np.random.default_rng(2).standard_normal((n, 3)))
    args = (model.structure, blocks, S)
    # cᵀΔv(b) with Δv = A⁻¹b: its gradient is A⁻ᵀc = A⁻¹c. The forward solve is loose (0.5);
    # the derivative solves run at their own tolerance.
    exact = np.linalg.solve(A, np.asarray(c).ravel()).reshape(n, 3)
    g = jax.grad(_solve_dot)(jnp.asarray(b), c, 1e-12, 500, *args)
    np.testing.assert_allclose(np.asarray(g), exact, rtol=1e-8, atol=1e-10 * np.abs(exact).max())
    jvp = jax.jvp(lambda bb: _solve_dot(bb, c, 1e-12, 500, *args), (jnp.asarray(b),), (c,))[1]
    np.testing.assert_allclose(float(jvp), float(np.sum(exact * np.asarray(c))), rtol=1e-8)
    loose = jax.grad(_solve_dot)(jnp.asarray(b), c, 0.5, 500, *args)
    assert np.max(np.abs(np.asarray(loose) - exact)) > 1e-3 * np.abs(exact).max()
    # A derivative solve stopped by max_iter before its tolerance gives NaN, not a wrong number.
    short = jax.grad(_solve_dot)(jnp.asarray(b), c, 1e-12, 2, *args)
    assert np.all(np.isnan(np.asarray(short)))
    with pytest.raises(ValueError, match="derivative_tol"):
        filtered_solve(model.structure, blocks, jnp.asarray(b), S, jnp.zeros((n, 3)), derivative_tol=0.0)


def test_shift_solves_b_minus_A_s_with_its_derivatives():
    # filtered_solve(b, shift=s) is A Δv = b − A s (step() passes the −A(w v) of the
    # right-hand side this way); its derivatives, taken through one dA·(Δv + s), equal those
    # of solving b − A s formed outside, in every argument and in both modes. (The projected
    # Jacobian: the exact one is indefinite on this perturbed grid, where CG breaks down.)
    model, blocks, b = _system(nx=4, coarse_aggregates=4, jacobian="projected")
    n = model.n_vertices
    S, z = (jnp.asarray(a) for a in _constraints(n, None))
    rng = np.random.default_rng(5)
    s, c = (jnp.asarray(rng.standard_normal((n, 3))) for _ in range(2))
    st = model.structure
    kw = dict(tol=1e-12, derivative_tol=1e-12, max_iter=500, coarse=model.coarse)

    def shifted(bb, blk, ss):
        return filtered_solve(st, blk, bb, S, z, shift=ss, **kw)[0]

    def outside(bb, blk, ss):
        return filtered_solve(st, blk, bb - sparse.matvec(st, blk, ss.T).T, S, z, **kw)[0]

    args = (jnp.asarray(b), blocks, 0.01 * s)
    np.testing.assert_allclose(np.asarray(shifted(*args)), np.asarray(outside(*args)),
                               rtol=1e-9, atol=1e-12)
    loss = lambda f: jax.jit(jax.grad(lambda *a: jnp.sum(f(*a) * c), argnums=(0, 1, 2)))
    for g, ref in zip(loss(shifted)(*args), loss(outside)(*args)):
        assert np.all(np.isfinite(np.asarray(g)))
        np.testing.assert_allclose(np.asarray(g), np.asarray(ref), rtol=1e-7,
                                   atol=1e-9 * np.abs(np.asarray(ref)).max())
    tangents = (c, 1e-2 * blocks, s)
    t = [jax.jvp(lambda *a: jnp.sum(f(*a) * c), args, tangents)[1] for f in (shifted, outside)]
    np.testing.assert_allclose(float(t[0]), float(t[1]), rtol=1e-8)
    with pytest.raises(ValueError, match="shift must have"):
        shifted(args[0], blocks, s[:-1])


def test_zero_rhs_gives_zero_without_nan():
    model, blocks, b = _system()
    n = model.n_vertices
    S = jnp.tile(jnp.eye(3), (n, 1, 1))
    dv, info = filtered_solve(model.structure, blocks, jnp.zeros((n, 3)), S, jnp.zeros((n, 3)))
    assert np.all(np.asarray(dv) == 0.0) and bool(info.converged)


@pytest.mark.parametrize("permute", [False, True])
@pytest.mark.parametrize("jacobian", ["exact", "projected"])
def test_damping_forces_are_the_velocity_jacobian_times_v(permute, jacobian):
    """f_damp = D v exactly (damping and drag are linear in v), so the step's right-hand side
    K u = c (M v − a f_damp − A v)/b from the assembled A equals the element product."""
    mesh, x = perturbed_grid(3, 3, permute=permute)
    model = cj.make_model(mesh)
    p = cj.ClothParams(k_drag=0.7)
    v = jnp.asarray(np.random.default_rng(1).standard_normal(x.shape))
    terms = forces.element_terms(model, p, jnp.asarray(x), v, bend_hessian=jacobian == "exact")
    m = cj.vertex_masses(mesh, p)
    a, b = 5e-3, 2.5e-5
    blocks = sparse.assemble(model.structure, jnp.eye(3)[:, :, None] * m,
                             forces.triangle_blocks(terms.tri, p, b, a, jacobian=jacobian),
                             forces.bend_blocks(terms.bend, p, b, a, jacobian=jacobian),
                             model.tri_layout, model.bend_layout)
    Av = sparse.matvec(model.structure, blocks, v.T).T
    Ku = (m[:, None] * v - a * terms.f_damp - Av) / b
    ref = -forces.stiffness_product(model, terms, p, v, jacobian=jacobian)
    np.testing.assert_allclose(np.asarray(Ku), np.asarray(ref), rtol=0, atol=1e-9 * np.abs(ref).max())
    # And D v alone, from the element product with the damping weight only.
    Dv = -forces.element_product((model.tri_layout, model.bend_layout), terms.tri, terms.bend, p, v,
                                 k_weight=0.0, d_weight=1.0, jacobian=jacobian)
    np.testing.assert_allclose(np.asarray(terms.f_damp), np.asarray(Dv), atol=1e-12 * np.abs(Dv).max())


@pytest.mark.parametrize("jacobian", ["exact", "projected"])
def test_banded_storage_keeps_the_upper_half(jacobian):
    """On a grid only the slots of offsets ≥ 0 are stored; the stencil assembly and the
    general scatter assembly (which drops the blocks below the diagonal) fill them alike,
    the matrix they stand for is symmetric, and the product agrees with it."""
    from clothjax.layout import build_layout

    mesh, x = perturbed_grid(4, 3)
    model = cj.make_model(mesh)
    st = model.structure
    assert st.offsets is not None and st.offsets[0] == 0 and all(o > 0 for o in st.offsets[1:])
    assert st.width == 7     # of the 13 offsets a grid with bending couples
    p = cj.ClothParams()
    m = cj.vertex_masses(mesh, p)

    def assembled(model, tri_layout, bend_layout):
        terms = forces.element_terms(model, p, jnp.asarray(x), jnp.zeros_like(jnp.asarray(x)))
        return sparse.assemble(model.structure, jnp.eye(3)[:, :, None] * m,
                               forces.triangle_blocks(terms.tri, p, 2.5e-5, 5e-3, jacobian=jacobian),
                               forces.bend_blocks(terms.bend, p, 2.5e-5, 5e-3, jacobian=jacobian),
                               tri_layout, bend_layout)

    stencil = assembled(model, model.tri_layout, model.bend_layout)
    assert model.tri_layout.is_stencil
    # The same banded structure with index (gather/scatter) element layouts.
    x_flat = np.zeros((mesh.n_vertices, 3))
    TL = build_layout(np.asarray(mesh.faces), mesh.n_vertices, x_flat, banded=False)
    BL = build_layout(np.asarray(mesh.bend_quads), mesh.n_vertices, x_flat, banded=False)
    indexed = eqx.tree_at(lambda md: (md.tri_layout, md.bend_layout, md.tri_duv_inv, md.tri_area), model,
                          (TL, BL, mesh.tri_duv_inv, mesh.tri_area))
    assert not indexed.tri_layout.is_stencil and indexed.structure.offsets is not None
    scatter = assembled(indexed, TL, BL)
    np.testing.assert_allclose(np.asarray(scatter), np.asarray(stencil), atol=1e-14)
    A = sparse.to_dense(st, stencil)
    np.testing.assert_allclose(A, A.T, rtol=0, atol=1e-15 * np.abs(A).max())
    u = np.random.default_rng(2).standard_normal((3, mesh.n_vertices))
    np.testing.assert_allclose(np.asarray(sparse.matvec(st, stencil, jnp.asarray(u))).T.ravel(),
                               A @ u.T.ravel(), atol=1e-13 * np.abs(A).max())
    # Unfolded into all 13 offsets (the derivative solves' float32 storage): the same product.
    offsets, full = sparse.unfold_symmetric(st.offsets, stencil)
    assert offsets == tuple(sorted({o for o in st.offsets} | {-o for o in st.offsets}))
    np.testing.assert_allclose(np.asarray(sparse.matvec_banded(offsets, full, jnp.asarray(u))).T.ravel(),
                               A @ u.T.ravel(), atol=1e-13 * np.abs(A).max())
