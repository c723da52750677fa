"""MPCG's two-level preconditioner (clothjax/coarse.py): aggregates, the coarse matrix, and
what it does to the solve."""

import jax.numpy as jnp
import numpy as np
import pytest

import clothjax as cj
from clothjax import coarse, sparse
from clothjax.mpcg import filtered_blocks, filtered_solve, to_rows

from .helpers import perturbed_grid
from .test_solver import _constraints, _system


def _dense_filter(S):
    n = S.shape[0]
    out = np.zeros((3 * n, 3 * n))
    for i in range(n):
        out[3 * i:3 * i + 3, 3 * i:3 * i + 3] = S[i]
    return out


def _basis(space, n):
    agg = np.asarray(space.aggregate)
    Z = np.zeros((3 * n, 3 * space.n_agg))
    for i in range(n):
        Z[3 * i:3 * i + 3, 3 * agg[i]:3 * agg[i] + 3] = np.eye(3)
    return Z


def test_aggregates_are_tiles_of_a_grid_and_uv_squares_otherwise():
    mesh = cj.grid_mesh(12, 8, 1.2, 0.8)
    agg, tiles = coarse.aggregate_by_uv(np.asarray(mesh.uv), 6)
    assert tiles == (9, 13, 5, 5)   # 9 rows of 13 vertices, 5×5 tiles: 2 × 3 = 6
    assert sorted(np.bincount(agg)) == sorted([25, 25, 15, 20, 20, 12])
    # The same vertices in another order: no raster, squares of (u,v) instead.
    perm = np.random.default_rng(0).permutation(mesh.n_vertices)
    agg2, tiles2 = coarse.aggregate_by_uv(np.asarray(mesh.uv)[perm], 6)
    assert tiles2 is None and agg2.max() + 1 == 6 and np.all(np.bincount(agg2) > 0)
    # Each (u,v) square is compact: its vertices span at most a third of the width.
    uv = np.asarray(mesh.uv)[perm]
    for a in range(6):
        assert np.ptp(uv[agg2 == a, 0]) <= 1.2 / 3 + 1e-12
    with pytest.raises(ValueError, match="coarse_aggregates"):
        cj.make_model(mesh, coarse_aggregates=-1)
    # The default: none on a small mesh, about one per 49 vertices (at most 81) on a large one.
    assert cj.make_model(mesh).coarse is None and cj.make_model(mesh, coarse_aggregates=0).coarse is None
    assert coarse.default_aggregates(4489) == 81 and coarse.default_aggregates(2450) == 50


@pytest.mark.parametrize("permute", [False, True])
def test_coarse_matrix_is_the_galerkin_product(permute):
    """E = (SZ)ᵀ Â (SZ) on every aggregate without constraints, for banded (tiles) and general
    (scatter) storage alike, plus the regulariser only where a vertex is constrained."""
    model, blocks, _ = _system(permute, nx=5)
    n = model.n_vertices
    S, _ = _constraints(n, None)
    S9 = to_rows(jnp.asarray(S))
    st, space = model.structure, model.coarse
    assert (space.tiles is None) == permute
    B = filtered_blocks(st.cols, st.offsets, st.diag_k, blocks, S9)
    L, ok = coarse.coarse_factor(space, B, S9)
    assert bool(ok)
    E = np.asarray(L) @ np.asarray(L).T
    Sd = _dense_filter(S)
    Ahat = sparse.to_dense(st, B)
    SZ = Sd @ _basis(space, n)
    ref = SZ.T @ Ahat @ SZ
    np.testing.assert_allclose(E, E.T, atol=1e-12 * np.abs(E).max())
    agg = np.asarray(space.aggregate)
    constrained = {agg[i] for i in (0, 3, 5)}
    free = np.concatenate([3 * a + np.arange(3) for a in range(space.n_agg) if a not in constrained])
    np.testing.assert_allclose(E[np.ix_(free, free)], ref[np.ix_(free, free)], rtol=1e-10,
                               atol=1e-12 * np.abs(ref).max())
    # Off the diagonal blocks, the regulariser never enters.
    off = ~np.kron(np.eye(space.n_agg, dtype=bool), np.ones((3, 3), bool))
    np.testing.assert_allclose(E[off], ref[off], atol=1e-12 * np.abs(ref).max())
    # Told where S differs from I (a vertex listed twice), the factor is the same.
    L_at, ok_at = coarse.coarse_factor(space, B, S9, jnp.asarray([0, 3, 5, 3]))
    assert bool(ok_at)
    np.testing.assert_allclose(np.asarray(L_at), np.asarray(L), rtol=1e-13, atol=1e-15 * np.abs(L).max())


def test_preconditioner_is_symmetric_positive_definite_on_the_filtered_space():
    model, blocks, b = _system(nx=4, jacobian="projected")   # SPD, as CG needs
    n = model.n_vertices
    S, _ = _constraints(n, None)
    assert model.coarse.tiles == (5, 5, 3, 3)
    S[[18, 19, 23, 24]] = 0.0   # the whole 2×2 corner tile pinned: a singular E there
    S9 = to_rows(jnp.asarray(S))
    st, space = model.structure, model.coarse
    B = filtered_blocks(st.cols, st.offsets, st.diag_k, blocks, S9)
    L, ok = coarse.coarse_factor(space, B, S9)
    assert bool(ok) and np.all(np.isfinite(np.asarray(L)))
    Sd = _dense_filter(S)
    w, V = np.linalg.eigh(Sd)
    Q = V[:, w > 0.5]                            # orthonormal basis of range(S)
    cols = [np.asarray(coarse.coarse_correction(space, L, ok, S9, jnp.asarray(q.reshape(n, 3).T))).T.ravel()
            for q in Q.T]
    C = Q.T @ np.stack(cols, axis=1)
    np.testing.assert_allclose(C, C.T, atol=1e-10 * np.abs(C).max())
    # The explicit inverse (the float32 derivative solves') and S applied at the constrained
    # vertices only give the same correction.
    inv = coarse.coarse_inverse(L, jnp.float64)
    constrained = jnp.asarray([0, 3, 5, 18, 19, 23, 24, 19])   # S ≠ I there (19 twice)
    for q in Q.T[:5]:
        r = jnp.asarray(q.reshape(n, 3).T)
        ref = np.asarray(coarse.coarse_correction(space, L, ok, S9, r))
        for kw in ({"inverse": inv}, {"at": constrained}, {"inverse": inv, "at": constrained}):
            np.testing.assert_allclose(np.asarray(coarse.coarse_correction(space, L, ok, S9, r, **kw)), ref,
                                       atol=1e-10 * np.abs(ref).max())
    assert np.min(np.linalg.eigvalsh(0.5 * (C + C.T))) > -1e-10 * np.abs(C).max()
    # Its output stays in range(S): the constrained directions get nothing.
    out = np.stack(cols, axis=1)
    np.testing.assert_allclose((np.eye(3 * n) - Sd) @ out, 0.0, atol=1e-14 * np.abs(out).max())
    # And the whole solve still matches the dense one, pinned tile included.
    z = np.zeros((n, 3))
    dv, info = filtered_solve(st, blocks, jnp.asarray(b), jnp.asarray(S), jnp.asarray(z), tol=1e-12,
                              max_iter=500, coarse=space)
    A = sparse.to_dense(st, blocks)
    Ahat = Sd @ A @ Sd + np.eye(3 * n) - Sd
    ref = np.linalg.solve(Ahat, Sd @ b.ravel())
    assert bool(info.converged)
    np.testing.assert_allclose(np.asarray(dv).ravel(), ref, atol=1e-10 * np.abs(ref).max())


def test_indefinite_coarse_matrix_switches_the_correction_off():
    model, blocks, _ = _system(nx=4)
    n = model.n_vertices
    S9 = to_rows(jnp.tile(jnp.eye(3), (n, 1, 1)))
    st, space = model.structure, model.coarse
    B = filtered_blocks(st.cols, st.offsets, st.diag_k, -blocks, S9)
    L, ok = coarse.coarse_factor(space, B, S9)
    assert not bool(ok)
    r = jnp.asarray(np.random.default_rng(0).standard_normal((3, n)))
    out = coarse.coarse_correction(space, L, ok, S9, r)
    assert np.all(np.asarray(out) == 0.0)


def test_two_level_cuts_the_iterations_of_a_stiff_hanging_cloth():
    """A 12×12 cloth hanging from two corners, solved to 1e-6 (the derivative solves'
    tolerance): the coarse correction must take far fewer CG iterations."""
    n = 12
    mesh = cj.grid_mesh(n, n, 1.0, 1.0)
    model = cj.make_model(mesh, pins=[n * (n + 1), (n + 1) * (n + 1) - 1], coarse_aggregates=9)
    counts = {}
    for pc in ("block_jacobi", "two_level"):
        cfg = cj.SolverConfig(jacobian="projected", preconditioner=pc, cg_tol=1e-6)
        out = cj.simulate(model, cj.ClothParams(), cj.initial_state(model), dt=5e-3, n_frames=12,
                          substeps=1, solver=cfg)
        assert bool(np.all(np.asarray(out.stats.cg_converged)))
        counts[pc] = np.asarray(out.stats.cg_iterations)[4:].mean()
    assert counts["two_level"] < 0.6 * counts["block_jacobi"], counts


def test_preconditioner_is_validated():
    with pytest.raises(ValueError, match="SolverConfig.preconditioner"):
        cj.SolverConfig(preconditioner="ilu")


def test_derivatives_of_the_two_level_solve():
    """Reverse and forward mode of a solve preconditioned with the coarse correction: the
    gradient of cᵀΔv(b) is A⁻¹c (A symmetric), from a loose forward solve and tight
    derivative solves, with a pinned vertex."""
    import jax

    model, blocks, b = _system(nx=4, jacobian="projected")
    n = model.n_vertices
    S = np.tile(np.eye(3), (n, 1, 1))
    S[0] = 0.0
    S = jnp.asarray(S)
    c = jnp.asarray(np.random.default_rng(3).standard_normal((n, 3)))

    def f(bb):
        dv, _ = filtered_solve(model.structure, blocks, bb, S, jnp.zeros((n, 3)), tol=0.3,
                               derivative_tol=1e-12, max_iter=500, coarse=model.coarse)
        return jnp.sum(dv * c)

    Sd = _dense_filter(np.asarray(S))
    A = sparse.to_dense(model.structure, blocks)
    Ahat = Sd @ A @ Sd + np.eye(3 * n) - Sd
    exact = (Sd @ np.linalg.solve(Ahat, Sd @ np.asarray(c).ravel())).reshape(n, 3)
    g = np.asarray(jax.grad(f)(jnp.asarray(b)))
    np.testing.assert_allclose(g, exact, rtol=1e-8, atol=1e-10 * np.abs(exact).max())
    t = float(jax.jvp(f, (jnp.asarray(b),), (c,))[1])
    np.testing.assert_allclose(t, float(np.sum(exact * np.asarray(c))), rtol=1e-8)
