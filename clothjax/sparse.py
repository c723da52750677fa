"""Block-sparse 3×3 matrices over mesh vertices (never a dense global matrix).

The implicit system couples vertex i with every vertex sharing a triangle or a bend
quad with it. Row i keeps ``K`` blocks ``A[i, k]`` (3×3) against columns
``cols[k, i]``; unused slots hold zero blocks. Storage is element-wise ("structure of
arrays"): ``blocks[k, a, b, i]`` is entry (a, b) of block k of row i, so the
product is a sum of long element-wise multiply-adds, which XLA runs fast on CPU.

When every row's column offsets ``cols[k, i] − i`` are the same for all rows (a
regular grid), the pattern is *banded*: each slot is a contiguous shifted slice of x
and the product needs no gather. Otherwise a padded ELL layout gathers per slot.

Banded storage is *symmetric*: the implicit matrix A = M − αhD − βh²K is symmetric
(every element matrix is), so only the slots of offsets o ≥ 0 are stored, the
diagonal first, and A[i, i − o] = A[i − o, i]ᵀ is read from slot o at row i − o. That
halves (13 → 7 slots on a grid with bending) the assembly, the filtered copy MPCG
makes and the storage the solve streams through.

Assembly adds element matrices into their slots: with stencil element layouts
(:mod:`clothjax.layout`) on a banded pattern, block (i, j) of group g with
δ_j ≥ δ_i lands in the slot of offset δ_j − δ_i, shifted by δ_i rows (its mirror block
(j, i) = (i, j)ᵀ is not stored). Each slot entry is then a sum of shifted element entries,
and the element entries come in unstacked, as expressions of the element factors: XLA
computes them inside the one kernel that sums them, so the element blocks are never
written to memory (with the factors kept by :mod:`clothjax.materialise`). In general, one
scatter-add per step, with index maps computed once in numpy.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from . import layout as lay
from .materialise import keep, runtime_one


class BlockStructure(eqx.Module):
    """Sparsity pattern and element-to-slot maps of the implicit system.

    cols: ``(K, n_vert)`` column vertex of each slot (padding repeats the row).
    diag_k: ``(n_vert,)`` slot of the diagonal block of each row.
    scatter_index: flat slot (row·K + k) of every element block, in the order
        triangles (i, j) blocks, then bend quads (i, j), then the diagonal; blocks that
        symmetric storage does not keep point one past the end (``n_vert·K``).
    offsets: when the pattern is banded, the K stored column offsets ``(0, o_1, …)``, all
        ≥ 0 (symmetric storage, module docstring), else ``None`` (static).
    """

    cols: Int[Array, "K n_vert"]
    diag_k: Int[Array, " n_vert"]
    scatter_index: Int[Array, " n_contrib"]
    offsets: tuple[int, ...] | None = eqx.field(static=True)

    @property
    def width(self) -> int:
        return self.cols.shape[0]


def build_structure(faces: np.ndarray, bend_quads: np.ndarray, n_vert: int) -> BlockStructure:
    """Block pattern of all vertex pairs coupled by a triangle or a bend quad."""
    faces = np.asarray(faces, dtype=np.int64)
    quads = np.asarray(bend_quads, dtype=np.int64).reshape(-1, 4)

    def element_pairs(el):
        m = el.shape[1]
        return [(el[:, i], el[:, j]) for i in range(m) for j in range(m)]

    pair_list = element_pairs(faces) + (element_pairs(quads) if len(quads) else [])
    diag = np.arange(n_vert)
    rows = np.concatenate([r for r, _ in pair_list] + [diag])
    cols_all = np.concatenate([c for _, c in pair_list] + [diag])
    uniq, inverse = np.unique(rows * n_vert + cols_all, return_inverse=True)
    urow, ucol = uniq // n_vert, uniq % n_vert
    offs = ucol - urow
    uniq_offs = np.unique(offs)
    counts = np.bincount(urow, minlength=n_vert)
    if len(uniq_offs) <= 32 and len(uniq_offs) * n_vert <= 4 * len(uniq):
        # The pattern is symmetric (pairs come from whole element matrices), so the
        # offsets are too: keep o ≥ 0 only; blocks below the diagonal are dropped.
        half = uniq_offs[uniq_offs >= 0]
        K = len(half)
        k_of = np.where(offs >= 0, np.searchsorted(half, offs), -1)
        cols = diag[None, :] + half[:, None]
        cols = np.where(cols < n_vert, cols, diag[None, :])
        offsets = tuple(int(o) for o in half)
    else:
        K = int(counts.max())
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        k_of = np.arange(len(uniq)) - start[urow]
        cols = np.repeat(diag[None, :], K, axis=0)
        cols[k_of, urow] = ucol
        offsets = None
    slot = np.where(k_of >= 0, urow * K + k_of, n_vert * K)
    diag_k = k_of[np.searchsorted(uniq, diag * n_vert + diag)]
    return BlockStructure(cols=jnp.asarray(cols, dtype=jnp.int32),
                          diag_k=jnp.asarray(diag_k, dtype=jnp.int32),
                          scatter_index=jnp.asarray(slot[inverse.reshape(-1)], dtype=jnp.int32),
                          offsets=offsets)


def assemble(structure: BlockStructure, diag, tri_mat, bend_mat, tri_layout, bend_layout
             ) -> Float[Array, "K 3 3 n_vert"]:
    """Sum diagonal blocks and element matrices into element-wise block storage.

    Args:
        diag: ``(3, 3, n_vert)`` per-vertex diagonal blocks.
        tri_mat, bend_mat: element matrices as nested lists ``M[i][j][a][b]`` of ``(*batch)``
            arrays (:func:`clothjax.forces.triangle_blocks`), laid out as ``tri_layout`` /
            ``bend_layout`` say. In a stencil layout they must be zero at the invalid slots
            (they are when built from :func:`clothjax.forces.element_terms`' factors).
    """
    if structure.offsets is not None and tri_layout.is_stencil and bend_layout.is_stencil:
        return _assemble_stencil(structure, diag, ((tri_mat, tri_layout), (bend_mat, bend_layout)))
    n, K = diag.shape[-1], structure.width
    parts = []
    for M, L in ((tri_mat, tri_layout), (bend_mat, bend_layout)):
        for i in range(L.m):
            for j in range(L.m):
                parts.append(lay.to_elements(L, stack_block(M[i][j])).reshape(9, -1).T)
    parts.append(diag.reshape(9, n).T)
    vals = jnp.concatenate(parts)
    # One spare row receives the blocks symmetric storage does not keep.
    flat = jnp.zeros((n * K + 1, 9), vals.dtype).at[structure.scatter_index].add(vals)
    return flat[:-1].reshape(n, K, 3, 3).transpose(1, 2, 3, 0)


def stack_block(E) -> Float[Array, "3 3 *batch"]:
    """One 3×3 block of an element matrix, nested lists ``E[a][b]`` of ``(*batch)`` arrays, as
    an array."""
    return jnp.stack([jnp.stack(row) for row in E])


def _assemble_stencil(structure, diag, families):
    n = diag.shape[-1]
    k_of = {o: k for k, o in enumerate(structure.offsets)}
    terms = [[[[] for b in range(3)] for a in range(3)] for _ in structure.offsets]
    for a in range(3):
        for b in range(3):
            terms[k_of[0]][a][b].append(diag[a, b])
    for M, L in families:
        # Each entry's groups unstacked once (reverse mode transposes an unstack into one
        # stack, but an index into a zero-padded copy of the entry per group).
        M = [[[[jnp.unstack(e) for e in row] for row in Mij] for Mij in Mi] for Mi in M]
        for g, d in enumerate(L.deltas):
            for i in range(L.m):
                for j in range(L.m):
                    if d[j] < d[i]:
                        continue  # below the diagonal: the stored mirror is block (j, i)
                    for a in range(3):
                        for b in range(3):
                            terms[k_of[d[j] - d[i]]][a][b].append(_shift(M[i][j][a][b][g], d[i], n))
    # One kernel computes the element entries and sums them into the slots; the result is
    # kept in memory for its readers (the filtered copy, the products).
    blocks = jnp.stack([jnp.stack([jnp.stack([sum(t) for t in row]) for row in T]) for T in terms])
    return keep(blocks, runtime_one(diag))


def _shift(a, s, n):
    """``a`` moved by s rows along its last axis: out[..., t] = a[..., t − s], zero outside."""
    # One lax.pad with negative padding on the far side: no nested jit to trace per call.
    return jax.lax.pad(a, jnp.zeros((), a.dtype), [(0, 0, 0)] * (a.ndim - 1) + [(s, -s, 0)])


def matvec(structure: BlockStructure, blocks: Float[Array, "K 3 3 n_vert"],
           x: Float[Array, "3 n_vert"]) -> Float[Array, "3 n_vert"]:
    """y = A x, with x and y as ``(3, n_vert)`` component rows."""
    return matvec_cols(structure.cols, structure.offsets, blocks, x)


def shifted(cols, offsets, x):
    """``k -> x[..., cols[k]]``: the column values of slot k (contiguous when banded)."""
    n = x.shape[-1]
    if offsets is None:
        return lambda k: x[..., cols[k]]
    pad = [(0, 0)] * (x.ndim - 1) + [(0, max(offsets))]
    xp = jnp.pad(x, pad)
    # Out-of-range neighbours have zero blocks, so padding values never matter.
    return lambda k: xp[..., offsets[k]: offsets[k] + n]


def matvec_cols(cols, offsets, blocks, x):
    """:func:`matvec` from the raw pattern: ``cols (K, n)`` and the banded ``offsets``.

    Padded ELL: y_i = Σ_k A[i, k] x[cols[k, i]]. Banded (symmetric storage):
    y_i = Σ_k B_k,i x_{i+o_k} + Σ_{o_k > 0} B_k,i−o_kᵀ x_{i−o_k}, B_k = ``blocks[k]``.
    """
    col = shifted(cols, offsets, x)
    y = jnp.zeros_like(x)
    n = x.shape[-1]
    for k in range(cols.shape[0]):
        B = blocks[k]
        xk = col(k)
        y = y + B[:, 0] * xk[0] + B[:, 1] * xk[1] + B[:, 2] * xk[2]
        if offsets is not None and offsets[k] > 0:
            o = offsets[k]
            t = B[0] * x[0] + B[1] * x[1] + B[2] * x[2]  # (B_k,r)ᵀ x_r, lands on row r + o
            y = y + _shift(t, o, n)
    return y


def unfold_symmetric(offsets: tuple[int, ...], blocks: Float[Array, "K 3 3 n_vert"]):
    """Symmetric banded storage (module docstring) unfolded into every offset: returns the
    2K − 1 offsets ``(−o_{K−1}, …, 0, …, o_{K−1})`` and their blocks, block (i, i − o) being
    ``blocks[k, :, :, i − o]ᵀ`` for slot k of offset o (zero where i − o < 0).

    For solves that apply A many times (:func:`matvec_banded`): the unfolded product is
    faster although it streams twice the blocks, because the folded product computes the
    transposed contributions of each output row from shifted rows inside one kernel. Building
    the unfolded copy costs one pass over the blocks, worth it for tens of products."""
    n = blocks.shape[-1]
    full = sorted(set(offsets) | {-o for o in offsets})
    out = [blocks[offsets.index(o)] if o >= 0 else
           _shift(jnp.swapaxes(blocks[offsets.index(-o)], 0, 1), -o, n) for o in full]
    return tuple(full), jnp.stack(out)


def matvec_banded(offsets: tuple[int, ...], blocks: Float[Array, "K 3 3 n_vert"],
                  x: Float[Array, "3 n_vert"]) -> Float[Array, "3 n_vert"]:
    """y_i = Σ_k B_k,i x_{i+o_k} for a banded matrix stored at every offset o_k (positive or
    negative, as :func:`unfold_symmetric` returns it); out-of-range columns have zero blocks."""
    n = x.shape[-1]
    lo, hi = max(0, -min(offsets)), max(0, max(offsets))
    xp = jnp.pad(x, ((0, 0), (lo, hi)))
    y = jnp.zeros_like(x)
    for k, o in enumerate(offsets):
        B, xk = blocks[k], xp[:, lo + o: lo + o + n]
        y = y + B[:, 0] * xk[0] + B[:, 1] * xk[1] + B[:, 2] * xk[2]
    return y


def diagonal_blocks(structure: BlockStructure, blocks) -> Float[Array, "n_vert 3 3"]:
    """The diagonal 3×3 block of every row, as ``(n_vert, 3, 3)``."""
    n = blocks.shape[-1]
    return jnp.moveaxis(blocks, -1, 1)[structure.diag_k, jnp.arange(n)]


def to_dense(structure: BlockStructure, blocks) -> np.ndarray:
    """The ``(3n, 3n)`` dense matrix (for tests and tiny meshes only)."""
    blocks = np.asarray(blocks)
    cols = np.asarray(structure.cols)
    K, n = cols.shape
    A = np.zeros((3 * n, 3 * n))
    for i in range(n):
        for k in range(K):
            j = cols[k, i]
            A[3 * i:3 * i + 3, 3 * j:3 * j + 3] += blocks[k, :, :, i]
            if structure.offsets is not None and structure.offsets[k] > 0 and j != i:
                A[3 * j:3 * j + 3, 3 * i:3 * i + 3] += blocks[k, :, :, i].T
    return A
