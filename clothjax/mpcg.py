"""Modified preconditioned conjugate gradients (B&W 1998 §5.3, Ascher & Boxerman 2003).

B&W solve A Δv = b while forcing Δv into the constrained subspace: each vertex has a
filter S_i (I: free; I − nnᵀ: plane constraint; ddᵀ: line constraint; 0: fixed) and
a prescribed change z_i in its constrained directions, (I − S_i) Δv_i = z_i.

Ascher & Boxerman showed that B&W's original loop solves the right system only when
z = 0, and that the correct formulation is the PCG on the projected system

    Δv = z + y,     (S A S) y = S (b − A z),      y ∈ range(S),

started from y = 0 with the filtered residual in the stopping test (their corrected
δ_0 uses the filtered right-hand side S(b − Az), not b). We run exactly that PCG on
the SPD operator Â = S A S + (I − S), which equals SAS on range(S) and the identity on
its complement, so its solution automatically satisfies (I − S)y = 0. The
preconditioner is block-diagonal, P⁻¹_i = (S_i A_ii S_i + I − S_i)⁻¹ (Ascher &
Boxerman's improvement over B&W's diagonal of A).

The solve is wrapped in ``lax.custom_linear_solve(symmetric=True)``, so reverse and
forward mode differentiate it implicitly (another solve with Â), never by unrolling
CG. Before iterating, the right-hand side is normalised by its largest entry, so tiny
tangents or cotangents (e.g. float32 cotangents of 1e-30) cannot underflow δ_0 to
0/0 — the JAX issue where preconditioned ``jax.scipy.sparse.linalg.cg`` returns NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax


class CGInfo(NamedTuple):
    """Statistics of one solve: iterations, final relative residual, converged flag."""

    iterations: jax.Array
    residual: jax.Array
    converged: jax.Array


def _bdot(a, b):
    return jnp.sum(a * b)


def pcg(matvec, b, precond, *, tol: float, max_iter: int):
    """Plain PCG for an SPD operator; returns ``(x, CGInfo)``.

    Stops when the preconditioned residual ``rᵀP⁻¹r`` falls below ``tol²`` times its
    initial value (B&W's ε² δ_0 test), or after ``max_iter`` iterations.
    """
    scale = jnp.max(jnp.abs(b))
    safe = jnp.where(scale > 0, scale, 1.0)
    bs = b / safe
    r0 = bs
    c0 = precond(r0)
    delta0 = _bdot(r0, c0)
    x0 = jnp.zeros_like(b)

    def cond(st):
        _, _, _, delta, it = st
        return (delta > tol**2 * delta0) & (it < max_iter) & (delta0 > 0)

    def body(st):
        x, r, c, delta, it = st
        q = matvec(c)
        cq = _bdot(c, q)
        alpha = jnp.where(cq != 0, delta / jnp.where(cq != 0, cq, 1.0), 0.0)
        x = x + alpha * c
        r = r - alpha * q
        s = precond(r)
        delta_new = _bdot(r, s)
        beta = jnp.where(delta != 0, delta_new / jnp.where(delta != 0, delta, 1.0), 0.0)
        return x, r, s + beta * c, delta_new, it + 1

    x, r, _, delta, it = lax.while_loop(cond, body, (x0, r0, c0, delta0, jnp.array(0)))
    rel = jnp.where(delta0 > 0, jnp.sqrt(jnp.abs(delta) / jnp.where(delta0 > 0, delta0, 1.0)), 0.0)
    info = CGInfo(iterations=it, residual=rel, converged=(rel <= tol) | (delta0 == 0))
    return x * safe, info


def filtered_solve(A_matvec, A_diag, b, S, z, *, tol: float = 1e-2, max_iter: int = 1500,
                   method: str = "mpcg"):
    """Solve A Δv = b with the constraints (I − S)Δv = z, differentiably.

    Args:
        A_matvec: ``(n,3) -> (n,3)`` product with the SPD system matrix A.
        A_diag: ``(n,3,3)`` diagonal blocks of A (for the preconditioner).
        b: ``(n,3)`` right-hand side.
        S: ``(n,3,3)`` constraint filters. z: ``(n,3)`` prescribed changes, with S z = 0.
        tol, max_iter: the MPCG tolerance (relative, B&W's ε) and iteration cap.
        method: ``"mpcg"`` or ``"dense"`` (direct solve; tiny meshes and tests only).

    Returns:
        ``(Δv, CGInfo)``.
    """
    eye = jnp.eye(3)
    filt = lambda y: jnp.einsum("nab,nb->na", S, y)
    op = lambda y: filt(A_matvec(filt(y))) + y - filt(y)
    rhs = filt(b - A_matvec(z))
    P = jnp.linalg.inv(jnp.einsum("nab,nbc,ncd->nad", S, A_diag, S) + eye - S)
    precond = lambda r: jnp.einsum("nab,nb->na", P, r)

    if method == "dense":
        def solve(mv, r):
            n = r.shape[0]
            M = jax.jacfwd(lambda y: mv(y.reshape(n, 3)).reshape(-1))(jnp.zeros(3 * n, r.dtype))
            y = jnp.linalg.solve(M, r.reshape(-1)).reshape(n, 3)
            z0 = jnp.zeros((), jnp.int32)
            return y, CGInfo(z0, jnp.zeros((), r.dtype), jnp.ones((), bool))
    elif method == "mpcg":
        def solve(mv, r):
            return pcg(mv, r, precond, tol=tol, max_iter=max_iter)
    else:
        raise ValueError(f"solver method must be 'mpcg' or 'dense', got {method!r}")

    y, info = lax.custom_linear_solve(op, rhs, solve, symmetric=True, has_aux=True)
    return z + y, info
