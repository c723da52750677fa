"""Modified preconditioned conjugate gradients (B&W 1998 §5.3, Ascher & Boxerman 2003).

B&W solve A Δv = b while forcing Δv into the constrained subspace: each vertex has a
filter S_i (I: free; I − nnᵀ: plane constraint; ddᵀ: line constraint; 0: fixed) and
a prescribed change z in its constrained directions, (I − S_i) Δv_i = z_i.

Ascher & Boxerman showed that B&W's loop is only right for z = 0, and that the
correct method is PCG on the projected system

    Δv = z + y,     (S A S) y = S (b − A z),      y ∈ range(S),

with the stopping test relative to the *filtered* right-hand side
δ₀ = cᵀP⁻¹c, c = S(b − Az) (their corrected δ₀). We run exactly that PCG on the SPD
operator Â = SAS + (I − S), which equals SAS on range(S) and the identity on its
complement, so (I − S)y = 0 holds automatically. The preconditioner is
block-diagonal, P⁻¹_i = (S_i A_ii S_i + I − S_i)⁻¹ (Ascher & Boxerman's improvement
over B&W's diagonal of A), plus, when a coarse space is given (``SolverConfig``'s default),
a coarse correction on vertex aggregates (:mod:`clothjax.coarse`), which cuts the iterations
3–5× on stiff cloth while keeping P⁻¹ SPD on range(S). The filtered operator and the
preconditioner are built once per step and shared by the forward solve and its derivative
solves. The iteration starts from a guess (the previous step's
Δv, filtered); the stopping test stays relative to δ₀, as in B&W.

Differentiation is implicit: a ``jax.custom_jvp`` gives the tangent
dΔv = dz + Â⁻¹ S (db − A dz − dA Δv) (S is piecewise constant), solved by PCG inside
``lax.custom_linear_solve``, which JAX can transpose for reverse mode. The
derivative solves start from 0; along a rollout that threads ``derivative_carry``, the
cotangent solves of reverse mode start from the later steps' solutions (see
``_solve_jvp``). These derivative solves have their own tolerance (``derivative_tol``),
tighter than the forward's: their errors accumulate over a rollout, and at the forward's
ε = 0.01 a 100-step gradient can have the wrong sign (see
:class:`clothjax.step.SolverConfig`). One that stops short of its tolerance at ``max_iter``
returns NaN, so a derivative is never silently wrong. In float64 they can run their CG
iterations in float32 inside float64 iterative refinement (``derivative_precision="mixed"``,
:func:`refined_pcg`), which meets the same float64 tolerance at about half the memory
traffic. The caller may pass A also as a matrix-free product in differentiable arguments
(``product=``); dA·Δv is then that product's tangent at fixed Δv, and the assembled blocks are
constants of the solve: in reverse mode only the O(m) product per element is transposed, not
the O(m²) block assembly. CG iterations are never unrolled or differentiated.
Right-hand sides are normalised by their largest entry first, so tiny tangents or
cotangents cannot underflow δ₀ to 0/0 (the JAX issue where preconditioned
``jax.scipy.sparse.linalg.cg`` returns NaN in float32).

Vectors here are ``(3, n_vert)`` component rows; 3×3 fields are ``(3, 3, n_vert)``.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.ad_checkpoint import checkpoint_name

from . import vec3
from .coarse import CoarseSpace, coarse_correction, coarse_factor, coarse_inverse
from .custom_transpose import is_symbolic_zero as _is_zero, partial_jvp
from .sparse import diagonal_blocks, matvec_banded, matvec_cols, shifted, unfold_symmetric


SOLUTION_NAME = "mpcg_solution"

DERIVATIVE_PRECISIONS = ("double", "mixed")


class CGInfo(NamedTuple):
    """Statistics of one solve: iterations, final relative residual, converged flag."""

    iterations: jax.Array
    residual: jax.Array
    converged: jax.Array


def to_rows(M):
    """``(n, 3, 3)`` -> ``(3, 3, n)``."""
    return jnp.moveaxis(M, 0, -1)


def pcg(op, rhs, precond, y0, *, tol: float, max_iter: int, guard_guess: bool = False):
    """PCG for an SPD operator from ``y0``; returns ``(y, CGInfo)``.

    Stops when rᵀP⁻¹r ≤ tol²·δ₀ with δ₀ = rhsᵀP⁻¹rhs (B&W's ε²δ₀ test, relative to the
    right-hand side, not to the initial residual), or after ``max_iter`` iterations.
    ``guard_guess``: start from 0 instead where ``y0``'s residual is no smaller than the
    right-hand side's (rᵀP⁻¹r ≥ δ₀) or not finite; costs nothing, as δ₀ is P⁻¹rhs's.
    """
    b, safe, delta0, y, r, c, delta = _start(op, rhs, precond, y0, guard_guess)

    def cond(st):
        _, _, _, delta, it = st
        return (delta > tol**2 * delta0) & (it < max_iter)

    def body(st):
        y, r, c, delta, it = st
        q = op(c)
        cq = jnp.sum(c * q)
        alpha = jnp.where(cq > 0, delta / jnp.where(cq > 0, cq, 1.0), 0.0)
        y = y + alpha * c
        r = r - alpha * q
        s = precond(r)
        delta_new = jnp.sum(r * s)
        beta = jnp.where(delta > 0, delta_new / jnp.where(delta > 0, delta, 1.0), 0.0)
        return y, r, s + beta * c, delta_new, it + 1

    y, r, _, delta, it = lax.while_loop(cond, body, (y, r, c, delta, jnp.zeros((), jnp.int32)))
    return _unscale(y, _relative(delta, delta0), delta0, safe, it, tol)


def _start(op, rhs, precond, y0, guard_guess):
    """PCG's start: the right-hand side scaled by its largest entry (so that tiny tangents or
    cotangents cannot underflow δ₀), δ₀, and the scaled guess with its residual r, P⁻¹r and
    rᵀP⁻¹r. ``guard_guess``: start from 0 instead where the guess is no better than 0."""
    scale = jnp.max(jnp.abs(rhs))
    safe = jnp.where(scale > 0, scale, 1.0)
    b = rhs / safe
    pb = precond(b)
    delta0 = jnp.sum(b * pb)
    y = y0 / safe
    r = b - op(y)
    c = precond(r)
    delta = jnp.sum(r * c)
    if guard_guess:
        better = delta < delta0   # False for NaN
        y = jnp.where(better, y, 0.0)
        r = jnp.where(better, r, b)
        c = jnp.where(better, c, pb)
        delta = jnp.where(better, delta, delta0)
    return b, safe, delta0, y, r, c, delta


def _relative(delta, delta0):
    """The relative residual √(rᵀP⁻¹r / δ₀)."""
    return jnp.sqrt(jnp.abs(delta) / jnp.where(delta0 > 0, delta0, 1.0))


def _unscale(y, rel, delta0, safe, iterations, tol):
    """Undo the right-hand side's scaling. A zero right-hand side has the solution 0; a
    non-finite one (δ₀ NaN) gives a NaN residual, so the solve is not converged."""
    rel = jnp.where(delta0 > 0, rel, jnp.where(delta0 == 0, 0.0, jnp.nan))
    y = jnp.where(delta0 == 0, 0.0, y) * safe
    return y, CGInfo(iterations=iterations, residual=rel, converged=rel <= tol)


INNER_TOL = 1e-3
"""Each refinement round's float32 PCG tolerance in :func:`refined_pcg` (or what is left)."""

MAX_ROUNDS = 8
"""Refinement rounds before :func:`refined_pcg` hands over to PCG in the working precision."""


def refined_pcg(op, precond, op_lo, precond_lo, rhs, y0, *, tol: float, max_iter: int,
                guard_guess: bool = False):
    """:func:`pcg` to ``tol`` in ``rhs``'s precision (float64), with the CG iterations in float32.

    Iterative refinement (defect correction): each round computes the residual r = b − Â y and
    its P-norm in float64, solves Ã d = r by PCG in float32 (``op_lo``, ``precond_lo``: Â and
    P⁻¹ with their stored blocks rounded to float32) to ``INNER_TOL``, and adds d to y in
    float64. The new residual is r − Â d = (r − Ã d) + (Ã − Â) d, so a round shrinks it by
    about max(INNER_TOL, ε₃₂·κ(Â)) (ε₃₂ = 6e-8). The stopping test is :func:`pcg`'s,
    rᵀP⁻¹r ≤ tol²·δ₀ in float64, so the solution meets ``tol`` as a float64 PCG's does; the
    last round asks only for what is left (with a factor 2 in hand). If the rounds stall
    (ε₃₂·κ ≳ 1), ``MAX_ROUNDS`` pass or they use up half of ``max_iter``, float64 PCG
    finishes from the last iterate with the rest, so the result is never less accurate,
    only slower. Why: CG here is bound by memory traffic, which float32 halves
    (benchmarks/RESULTS.md, "derivative_precision"). The float32 operators are built for
    many iterations (:func:`_operators`): Â unfolded into every offset
    (:func:`clothjax.sparse.unfold_symmetric`), and the coarse correction as one product with an
    explicit E⁻¹ (:func:`clothjax.coarse.coarse_inverse`) instead of two triangular solves.
    Returns ``(y, CGInfo)``, whose iterations count both precisions'.
    """
    lo = jnp.float32
    b, safe, delta0, y, r, _, delta = _start(op, rhs, precond, y0, guard_guess)
    target = tol**2 * delta0
    lo_budget = max_iter // 2   # float32 iterations at most, so that float64 can still finish

    def cond(st):
        _, _, delta, it, k = st
        return (delta > target) & (it < lo_budget) & (k < MAX_ROUNDS)

    def body(st):
        y, r, delta, it, k = st
        r_scale = jnp.max(jnp.abs(r))
        r_scale = jnp.where(r_scale > 0, r_scale, 1.0)
        # The reduction still needed, ‖r‖/‖r_target‖ in the P-norm, with a factor 2 in hand.
        left = 0.5 * jnp.sqrt(target / jnp.where(delta > 0, delta, 1.0))
        d, info = pcg(op_lo, (r / r_scale).astype(lo), precond_lo, jnp.zeros(r.shape, lo),
                      tol=jnp.maximum(INNER_TOL, left).astype(lo), max_iter=lo_budget - it)
        y_new = y + d.astype(y.dtype) * r_scale
        r_new = b - op(y_new)
        delta_new = jnp.sum(r_new * precond(r_new))
        # A round that did not shrink the residual (stalled, or NaN) is undone, and ends
        # the refinement.
        gained = delta_new < delta
        return (jnp.where(gained, y_new, y), jnp.where(gained, r_new, r),
                jnp.where(gained, delta_new, delta), it + info.iterations,
                jnp.where(gained, k + 1, MAX_ROUNDS))

    zero = jnp.zeros((), jnp.int32)
    y, _, delta, it, _ = lax.while_loop(cond, body, (y, r, delta, zero, zero))

    def finish(y):
        # b's largest entry is 1, so pcg's δ₀ is this δ₀ and its residual is relative to it.
        y, info = pcg(op, b, precond, y, tol=tol, max_iter=max_iter - it)
        return y, info.iterations, info.residual

    def done(y):
        return y, zero, _relative(delta, delta0)

    y, more, rel = lax.cond(delta > target, finish, done, y)
    return _unscale(y, rel, delta0, safe, it + more, tol)


def _filter_rhs(S9, y, at=None):
    """S y for a right-hand side. With ``at`` (the vertices outside which S = I) only those
    columns change: a gather and a scatter of a few columns. Otherwise as a batched dot:
    XLA:CPU then computes y once into a buffer. As an element-wise product (``vec3.matvec``)
    it fuses y into the filter and re-evaluates each of y's components (block products, the
    caller's right-hand side and its transposes) once per output component.
    (``lax.optimization_barrier`` does not stop it: XLA:CPU removes barriers before fusion.)
    The dot in turn reads y transposed; the ``at`` path needs neither."""
    if at is not None:
        return vec3.matvec_at(S9, y, at)
    return jnp.einsum("abn,bn->an", S9, y)


def _dense_solve(op, rhs):
    shape = rhs.shape
    M = jax.jacfwd(lambda y: op(y.reshape(shape)).reshape(-1))(jnp.zeros(rhs.size, rhs.dtype))
    y = jnp.linalg.solve(M, rhs.reshape(-1)).reshape(shape)
    return y, CGInfo(jnp.zeros((), jnp.int32), jnp.zeros((), rhs.dtype), jnp.ones((), bool))


def filtered_blocks(cols, offsets, diag_k, blocks, S):
    """Blocks of Â = S A S + (I − S): block (i, k) becomes S_i A_ik S_cols[k,i]."""
    n = S.shape[-1]
    S_col = shifted(cols, offsets, S)
    eye = jnp.eye(3, dtype=S.dtype)[:, :, None]
    out = jnp.stack([vec3.matmul(vec3.matmul(S, blocks[k]), S_col(k)) for k in range(cols.shape[0])])
    return out.at[diag_k, :, :, jnp.arange(n)].add(jnp.moveaxis(eye - S, -1, 0))


def filtered_blocks_at(cols, offsets, blocks, S, at):
    """:func:`filtered_blocks` for banded (symmetric) storage when S_i = I at every vertex
    not in ``at`` ``(m,)``: only the blocks of rows in ``at`` and of columns in ``at`` change,
    (2K − 1)·m blocks, so they are filtered alone and written into a copy of A's."""
    K = cols.shape[0]
    o = jnp.asarray(offsets, dtype=at.dtype)[:, None]
    rows = jnp.broadcast_to(at[None, :], (K, at.shape[0]))
    # Row c − o_k's slot k has column c; where c − o_k < 0 there is no such row, and the
    # entry repeats row c's own (same value, written twice).
    mirror = jnp.where(rows - o >= 0, rows - o, rows)
    kk = jnp.tile(jnp.broadcast_to(jnp.arange(K)[:, None], rows.shape), (2, 1)).reshape(-1)
    ii = jnp.concatenate([rows, mirror]).reshape(-1)
    Si, Sj = S[:, :, ii], S[:, :, cols[kk, ii]]
    val = vec3.matmul(vec3.matmul(Si, jnp.moveaxis(blocks[kk, :, :, ii], 0, -1)), Sj)
    eye = jnp.eye(3, dtype=S.dtype)[:, :, None]
    val = val + jnp.where(kk == 0, eye - Si, 0.0)   # slot 0 is the diagonal
    return blocks.at[kk, :, :, ii].set(jnp.moveaxis(val, -1, 0))


def _operators(pattern, blocks, B, S9, pre, dtype=None):
    """The products of a solve: A, the filter S, Â and P⁻¹. With ``dtype`` (the inner solves
    of :func:`refined_pcg`), Â and P⁻¹ use S, Â's blocks, the block-Jacobi inverses and E⁻¹
    in it, formed once for the solve's many iterations: Â's banded blocks unfolded into
    every offset (:func:`clothjax.sparse.unfold_symmetric`; the folded product recomputes
    the transposed half inside its kernel) and E⁻¹ explicit (:func:`clothjax.coarse.coarse_inverse`)."""
    cols, offsets, diag_k = pattern
    inverse = None
    op = lambda y: matvec_cols(cols, offsets, B, y)
    if dtype is not None:
        P9, coarse, factor, ok, at = pre
        B, S9 = B.astype(dtype), S9.astype(dtype)
        pre = (P9.astype(dtype), coarse, None, ok, at)
        if factor is not None:
            inverse = coarse_inverse(factor, dtype)
        if offsets is not None:
            # The inner solves apply Â ~40 times per refinement round: unfolded storage.
            full_offsets, B_full = unfold_symmetric(offsets, B)
            op = lambda y: matvec_banded(full_offsets, B_full, y)
    A = lambda y: matvec_cols(cols, offsets, blocks, y)
    filt = lambda y: vec3.matvec(S9, y)
    P9, coarse, factor, ok, at = pre
    if coarse is None:
        precond = lambda r: vec3.matvec(P9, r)
    else:
        precond = lambda r: vec3.matvec(P9, r) + coarse_correction(coarse, factor, ok, S9, r,
                                                                    inverse=inverse, at=at)
    return A, filt, op, precond


@partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _solve(offsets, options, product_fn, cols, diag_k, blocks, B, b, z, S9, pre, guess, product_args,
           carry, shift):
    tol, max_iter, method, _, _ = options
    A, filt, op, precond = _operators((cols, offsets, diag_k), blocks, B, S9, pre)
    rhs = _filter_rhs(S9, b - A(z if shift is None else z + shift), pre[4])
    if method == "dense":
        y, info = _dense_solve(op, rhs)
    else:
        y, info = pcg(op, rhs, precond, filt(guess - z), tol=tol, max_iter=max_iter)
    return z + y, info, carry


def _dense(t, like):
    """A symbolic zero tangent as zeros of ``like``'s shape (``None`` stays ``None``)."""
    return jnp.zeros_like(like) if _is_zero(t) and like is not None else t


def _product_tangent(product_fn, args, d_args, u):
    """dA·u, the tangent of ``product_fn(args, u)`` along ``d_args`` over the leaves that have a
    tangent (:func:`clothjax.custom_transpose.partial_jvp`), so that a product with its own
    derivative rule sees the others as symbolic zeros (:func:`clothjax.forces.projected_product`)."""
    du = partial_jvp(lambda a: product_fn(a, u.T).T, (args,), (d_args,))
    return jnp.zeros_like(u) if du is None else du


@partial(_solve.defjvp, symbolic_zeros=True)
def _solve_jvp(offsets, options, product_fn, primals, tangents):
    cols, diag_k, blocks, B, b, z, S9, pre, guess, product_args, carry, shift = primals
    _, _, d_blocks, _, db, dz, _, _, _, d_product_args, d_carry, d_shift = tangents
    db, dz, d_shift, d_carry = _dense(db, b), _dense(dz, z), _dense(d_shift, shift), _dense(d_carry, carry)
    dv, info, carry = _solve(offsets, options, product_fn, *primals)
    # Named so that a rematerialising caller can keep Δv instead of re-running the CG.
    dv = checkpoint_name(dv, SOLUTION_NAME)
    _, max_iter, method, derivative_tol, precision = options
    A, filt, op, precond = _operators((cols, offsets, diag_k), blocks, B, S9, pre)
    mixed = method == "mpcg" and precision == "mixed" and jnp.dtype(B.dtype) == jnp.float64
    if mixed:
        _, _, op_lo, precond_lo = _operators((cols, offsets, diag_k), blocks, B, S9, pre, jnp.float32)
    # A Δv = b − A s differentiates to A dΔv = db − A ds − dA (Δv + s): one product of dA
    # for both terms (with the shift s formed outside the solve, b − A s would need its own).
    u, du = (dv, dz) if shift is None else (dv + shift, dz + d_shift)
    if product_fn is None:
        dA_dv = matvec_cols(cols, offsets, _dense(d_blocks, blocks), u)
    else:
        # dA·Δv from the matrix-free product's own tangent: cheaper than the tangent of the
        # assembled blocks, and its transpose never touches the block assembly.
        dA_dv = _product_tangent(product_fn, product_args, d_product_args, u)
    t_rhs = _filter_rhs(S9, db - A(du) - dA_dv, pre[4])

    def run(o, r, start):
        if method == "dense":
            return _dense_solve(o, r)[0]
        if mixed:
            y, d_info = refined_pcg(o, precond, op_lo, precond_lo, r, start, tol=derivative_tol,
                                    max_iter=max_iter, guard_guess=True)
        else:
            y, d_info = pcg(o, r, precond, start, tol=derivative_tol, max_iter=max_iter,
                            guard_guess=True)
        return jnp.where(d_info.converged, y, jnp.nan)

    # Warm-started cotangent solves. The carry is a (2, 3, n) zero threaded from each step's
    # solve to the next one's; in reverse mode its cotangent carries the two later steps'
    # cotangent solutions λ = Â⁻¹ȳ back, and this step's cotangent solve starts from their
    # linear extrapolation 2c₀ − c₁. The solve is declared as a linear map of (r, c) with
    # "matrix" (y, c) ↦ (Ây, c): forward, (r, c) ↦ (Â⁻¹r, c), started from 0; transposed,
    # (ȳ, c) ↦ (Â⁻¹ȳ, [Â⁻¹ȳ, c₀]), started from 2c₀ − c₁. JAX's transpose of
    # custom_linear_solve calls the transposed one on the cotangents. Only where CG starts
    # depends on c, so each solution is Â⁻¹r to derivative_tol whatever c holds, and c's own
    # output feeds nothing but the next solves' starts. Without a carry, c is a zero that
    # goes nowhere, so both solves start from 0. (The 0·t_rhs keeps c a linear, not a
    # constant, input when it enters as a zero: transposition needs that.) Tangent solves of
    # forward mode start from 0: the same start from the earlier steps' tangents saved few
    # iterations and no time (benchmarks/RESULTS.md, "derivative_warm_start").
    c_in = jnp.zeros((2,) + t_rhs.shape, t_rhs.dtype) if carry is None else d_carry
    c_in = c_in + 0.0 * t_rhs[None]

    def tangent_solve(_, rc):
        r, c = rc
        return run(op, r, jnp.zeros_like(r)), c

    def cotangent_solve(_, rc):
        r, c = rc
        y = run(op, r, 2.0 * c[0] - c[1])
        return y, jnp.stack([y, c[0]])

    dy, c_out = lax.custom_linear_solve(lambda yc: (op(yc[0]), yc[1]), (t_rhs, c_in),
                                        tangent_solve, cotangent_solve)
    zero_info = CGInfo(np.zeros((), jax.dtypes.float0), jnp.zeros_like(info.residual),
                       np.zeros((), jax.dtypes.float0))
    return (dv, info, carry), (dz + dy, zero_info, None if carry is None else c_out)


class FilteredSystem(eqx.Module):
    """One step's filtered operator Â = S A S + (I − S) and its preconditioner, built once
    (:func:`filtered_system`) for every solve with that matrix: :func:`filtered_solve`'s, and
    the Newton corrections and derivative iterations of :mod:`clothjax.newton`. Vectors are
    ``(3, n_vert)`` component rows. Â and P⁻¹ are constants of differentiation; ``blocks``
    (A) is whatever the caller passed.

    cols, diag_k, offsets: A's pattern (:class:`clothjax.sparse.BlockStructure`).
    blocks: A's blocks. B: Â's. S9: the filters ``(3, 3, n_vert)``.
    pre: the preconditioner's parts (block-Jacobi inverses, coarse space, its factor, whether
        the factor is finite, the vertices ``at`` outside which S = I or ``None``).
    method: ``"mpcg"`` or ``"dense"``.
    """

    cols: jax.Array
    diag_k: jax.Array
    blocks: jax.Array
    B: jax.Array
    S9: jax.Array
    pre: tuple
    offsets: tuple | None = eqx.field(static=True)
    method: str = eqx.field(static=True)

    def _ops(self):
        return _operators((self.cols, self.offsets, self.diag_k), self.blocks, self.B, self.S9, self.pre)

    def apply(self, y):
        """A y (unfiltered)."""
        return self._ops()[0](y)

    def filter(self, y):
        """S y, for right-hand sides."""
        return _filter_rhs(self.S9, y, self.pre[4])

    def norm2(self, r):
        """rᵀP⁻¹r, the preconditioner's norm squared (the quantity MPCG's tolerance bounds)."""
        return jnp.sum(r * self._ops()[3](r))

    def solve(self, r, *, tol: float, max_iter: int, guess=None):
        """y ∈ range(S) with Â y = r for ``r`` in range(S), by PCG from S·``guess`` (default 0)
        or a direct solve; returns ``(y, CGInfo)``. Not differentiable: its inputs must be
        constants."""
        _, filt, op, precond = self._ops()
        if self.method == "dense":
            return _dense_solve(op, r)
        y0 = jnp.zeros_like(r) if guess is None else filt(guess)
        return pcg(op, r, precond, y0, tol=tol, max_iter=max_iter)


def filtered_system(structure, blocks, S, *, coarse: CoarseSpace | None = None, filtered_at=None,
                    method: str = "mpcg") -> FilteredSystem:
    """Â and its preconditioner for A in :mod:`clothjax.sparse` storage and the filters
    ``S (n, 3, 3)``; ``coarse``, ``filtered_at``, ``method`` as in :func:`filtered_solve`."""
    S = lax.stop_gradient(S)
    eye = jnp.eye(3, dtype=blocks.dtype)
    A_diag = to_rows(diagonal_blocks(structure, blocks))
    S9 = to_rows(S)
    P9 = vec3.inv(vec3.matmul(vec3.matmul(S9, A_diag), S9) + eye[:, :, None] - S9)
    # The filtered operator and the preconditioner are constants of the solve: its derivative
    # comes from dA·Δv, never from them.
    at = None if filtered_at is None else jnp.asarray(filtered_at)
    if at is not None and structure.offsets is not None:
        B = filtered_blocks_at(structure.cols, structure.offsets, blocks, S9, at)
    else:
        B = filtered_blocks(structure.cols, structure.offsets, structure.diag_k, blocks, S9)
    B = lax.stop_gradient(B)
    if coarse is None or method == "dense":
        pre = (lax.stop_gradient(P9), None, None, None, at)
    else:
        factor, ok = coarse_factor(coarse, B, S9, at)
        pre = (lax.stop_gradient(P9), coarse, lax.stop_gradient(factor), ok, at)
    return FilteredSystem(cols=structure.cols, diag_k=structure.diag_k, blocks=blocks, B=B, S9=S9, pre=pre,
                          offsets=structure.offsets, method=method)


def filtered_solve(structure, blocks, b, S, z, guess=None, *, tol: float = 1e-2,
                   derivative_tol: float | None = None, max_iter: int = 1500,
                   method: str = "mpcg", product=None, coarse: CoarseSpace | None = None,
                   filtered_at=None, derivative_carry=None, derivative_precision: str = "double",
                   shift=None):
    """Solve A Δv = b − A s with the constraints (I − S)Δv = z, differentiably.

    Args:
        structure, blocks: A in :mod:`clothjax.sparse` storage.
        b: ``(n, 3)`` right-hand side.
        S: ``(n, 3, 3)`` constraint filters. z: ``(n, 3)`` prescribed changes, S z = 0.
        guess: ``(n, 3)`` starting guess for Δv (default 0).
        tol, max_iter: the MPCG tolerance (relative, B&W's ε) and iteration cap.
        derivative_tol: the tolerance of the tangent and cotangent solves (default ``tol``);
            one that is not met within ``max_iter`` iterations makes the derivative NaN.
        method: ``"mpcg"`` or ``"dense"`` (direct solve; tiny meshes and tests only).
        product: optional ``(fn, args)`` with ``fn(args, u) = A u`` for ``u (n, 3)``, the same
            matrix as ``blocks`` written matrix-free in terms of the differentiable ``args``.
            When given, derivatives of A come from ``fn``'s tangent (``blocks`` is treated as
            a constant), which spares forward and reverse mode the element-block assembly.
        coarse: a :class:`~clothjax.coarse.CoarseSpace` adds its coarse correction to the
            block-Jacobi preconditioner (the two-level preconditioner of
            :mod:`clothjax.coarse`); ``None``: block Jacobi only.
        filtered_at: optional ``(m,)`` vertices outside which S is I: the right-hand sides
            are then filtered there only, and with banded storage (``structure.offsets``) Â
            is A with only their rows and columns filtered (:func:`filtered_blocks_at`).
            ``None``: S may differ from I anywhere.
        derivative_carry: optional ``(2, 3, n)`` zeros that warm-start the cotangent solves
            of reverse mode across a chain of solves: pass each solve the carry the previous
            one returned (see ``_solve_jvp``). ``None``: every derivative solve starts from 0.
        derivative_precision: ``"double"``: the derivative solves' PCG runs in the working
            precision; ``"mixed"``: in float64, their CG iterations run in float32 inside
            float64 iterative refinement (:func:`refined_pcg`), to the same tolerance.
        shift: optional ``(n, 3)`` s of the right-hand side b − A s (``None``: s = 0). Its
            derivative, −dA·s − A·ds, joins the solve's own −dA·Δv as one product
            −dA·(Δv + s): with ``product``, one matrix-free tangent (and, in reverse mode, one
            transposed one) per solve instead of two.

    Returns:
        ``(Δv (n, 3), CGInfo)``, and the next ``derivative_carry`` when one was given.
    """
    if method not in ("mpcg", "dense"):
        raise ValueError(f"solver method must be 'mpcg' or 'dense', got {method!r}")
    if derivative_precision not in DERIVATIVE_PRECISIONS:
        raise ValueError(f"filtered_solve: derivative_precision must be one of {DERIVATIVE_PRECISIONS}, "
                         f"got {derivative_precision!r}")
    n = b.shape[0]
    guess = jnp.zeros_like(b) if guess is None else lax.stop_gradient(guess)
    product_fn, product_args = (None, None) if product is None else product
    if product is not None:
        blocks = lax.stop_gradient(blocks)
    d_tol = float(tol if derivative_tol is None else derivative_tol)
    if not (0 < d_tol < 1):
        raise ValueError(f"filtered_solve: derivative_tol must be in (0, 1), got {derivative_tol!r}")
    system = filtered_system(structure, blocks, S, coarse=coarse, filtered_at=filtered_at, method=method)
    if shift is not None and shift.shape != b.shape:
        raise ValueError(f"filtered_solve: shift must have the right-hand side's shape {b.shape}, "
                         f"got {shift.shape}")
    if derivative_carry is not None and derivative_carry.shape != (2, 3, n):
        raise ValueError(f"filtered_solve: derivative_carry must have shape (2, 3, {n}), "
                         f"got {derivative_carry.shape}")
    dv, info, carry = _solve(structure.offsets, (float(tol), int(max_iter), method, d_tol, derivative_precision),
                             product_fn,
                             structure.cols, structure.diag_k, system.blocks, system.B, b.T, z.T, system.S9,
                             system.pre, guess.T, product_args, derivative_carry,
                             None if shift is None else shift.T)
    if derivative_carry is None:
        return dv.T.reshape(n, 3), info
    return dv.T.reshape(n, 3), info, carry
