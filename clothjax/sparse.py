"""Block-sparse 3×3 matrices over mesh vertices (never a dense global matrix).

The implicit system couples vertex i with every vertex sharing a triangle or a bend
quad with it. We store it row by row in a padded block-ELL layout: row i keeps
``K = max row length`` blocks ``A[i, k]`` (3×3) against columns ``cols[i, k]``; unused
slots hold zero blocks. Element matrices (9×9 per triangle, 12×12 per bend quad) are
added into their slots with one segment sum. The index maps are computed once, in
numpy, when the model is built.

When every row's column offsets ``cols[i, k] − i`` are the same for all rows (a
regular grid), the matrix is also usable in a banded ("DIA") form: the product is a
sum of K shifted, contiguous slices, with no gather. :func:`matvec` picks that path
automatically.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int


class BlockStructure(eqx.Module):
    """Sparsity pattern and element-to-slot maps of the implicit system.

    cols: ``(n_vert, K)`` column vertex of each slot (padding repeats the row).
    diag_slot: ``(n_vert,)`` flat slot index of each diagonal block.
    tri_slots: ``(n_tri, 3, 3)`` flat slot (row·K + k) of block (i, j) of each triangle.
    bend_slots: ``(n_edge, 4, 4)`` the same for bend quads.
    offsets: the K column offsets when the pattern is banded, else ``None`` (static).
    """

    cols: Int[Array, "n_vert K"]
    diag_slot: Int[Array, " n_vert"]
    tri_slots: Int[Array, "n_tri 3 3"]
    bend_slots: Int[Array, "n_edge 4 4"]
    offsets: tuple[int, ...] | None = eqx.field(static=True)

    @property
    def width(self) -> int:
        return self.cols.shape[1]


def build_structure(faces: np.ndarray, bend_quads: np.ndarray, n_vert: int) -> BlockStructure:
    """Block-ELL pattern of all vertex pairs coupled by a triangle or a bend quad."""
    faces = np.asarray(faces)
    quads = np.asarray(bend_quads).reshape(-1, 4)
    pairs = [np.stack(np.broadcast_arrays(faces[:, :, None], faces[:, None, :]), -1).reshape(-1, 2)]
    if len(quads):
        pairs.append(np.stack(np.broadcast_arrays(quads[:, :, None], quads[:, None, :]), -1)
                     .reshape(-1, 2))
    diag = np.stack([np.arange(n_vert)] * 2, axis=1)
    pairs = np.unique(np.concatenate(pairs + [diag]), axis=0)  # sorted by (row, col)

    rows, cnt = np.unique(pairs[:, 0], return_counts=True)
    offs = pairs[:, 1] - pairs[:, 0]
    uniq_offs = np.unique(offs)
    start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    if len(uniq_offs) <= 32 and len(uniq_offs) * n_vert <= 4 * len(pairs):
        # Banded: slot k of every row is the fixed offset uniq_offs[k].
        K = len(uniq_offs)
        slot_of_off = {int(o): k for k, o in enumerate(uniq_offs)}
        cols = np.arange(n_vert)[:, None] + uniq_offs[None, :]
        cols = np.where((cols >= 0) & (cols < n_vert), cols, np.arange(n_vert)[:, None])
        slot = pairs[:, 0] * K + np.array([slot_of_off[int(o)] for o in offs])
        offsets = tuple(int(o) for o in uniq_offs)
    else:
        K = int(cnt.max())
        within = np.arange(len(pairs)) - np.repeat(start, cnt)
        cols = np.repeat(np.arange(n_vert)[:, None], K, axis=1)
        cols[pairs[:, 0], within] = pairs[:, 1]
        slot = pairs[:, 0] * K + within
        offsets = None
    lookup = {(int(a), int(b)): int(s) for (a, b), s in zip(pairs, slot)}

    def slots_of(elems):
        m = elems.shape[1]
        out = np.empty((len(elems), m, m), dtype=np.int32)
        for i in range(m):
            for j in range(m):
                out[:, i, j] = [lookup[(int(a), int(b))] for a, b in zip(elems[:, i], elems[:, j])]
        return out

    return BlockStructure(
        cols=jnp.asarray(cols, dtype=jnp.int32),
        diag_slot=jnp.asarray(np.arange(n_vert) * K + np.array(
            [lookup[(i, i)] - i * K for i in range(n_vert)]), dtype=jnp.int32),
        tri_slots=jnp.asarray(slots_of(faces)),
        bend_slots=jnp.asarray(slots_of(quads) if len(quads) else np.zeros((0, 4, 4), np.int32)),
        offsets=offsets,
    )


def _element_blocks(E: Float[Array, "n m3 m3"], m: int) -> Float[Array, "nmm 3 3"]:
    """(n, 3m, 3m) element matrices -> (n·m·m, 3, 3) vertex blocks in (i, j) order."""
    n = E.shape[0]
    return E.reshape(n, m, 3, m, 3).transpose(0, 1, 3, 2, 4).reshape(n * m * m, 3, 3)


def assemble(structure: BlockStructure, diag: Float[Array, "n_vert 3 3"],
             tri_mats: Float[Array, "n_tri 9 9"],
             bend_mats: Float[Array, "n_edge 12 12"]) -> Float[Array, "n_vert K 3 3"]:
    """Sum per-vertex diagonal blocks and element matrices into block-ELL storage."""
    n, K = structure.cols.shape
    vals = jnp.concatenate([_element_blocks(tri_mats, 3), _element_blocks(bend_mats, 4), diag])
    idx = jnp.concatenate([structure.tri_slots.reshape(-1), structure.bend_slots.reshape(-1),
                           structure.diag_slot])
    return jnp.zeros((n * K, 3, 3), vals.dtype).at[idx].add(vals).reshape(n, K, 3, 3)


def matvec(structure: BlockStructure, blocks: Float[Array, "n_vert K 3 3"],
           x: Float[Array, "n_vert 3"]) -> Float[Array, "n_vert 3"]:
    """y_i = Σ_k A[i, k] x[cols[i, k]]."""
    if structure.offsets is None:
        return jnp.einsum("nkab,nkb->na", blocks, x[structure.cols])
    n = x.shape[0]
    lo, hi = -min(structure.offsets + (0,)), max(structure.offsets + (0,))
    xp = jnp.pad(x, ((lo, hi), (0, 0)))
    y = jnp.zeros_like(x)
    for k, o in enumerate(structure.offsets):
        # Out-of-range neighbours have zero blocks, so the padding values never matter.
        y = y + jnp.einsum("nab,nb->na", blocks[:, k], xp[lo + o: lo + o + n])
    return y


def element_matvec(faces, quads, tri_mats, bend_mats, x) -> Float[Array, "n_vert 3"]:
    """Σ_e scatter(E_e · x_e): an element-level product, without assembly."""
    n = x.shape[0]
    yt = jnp.einsum("tpq,tq->tp", tri_mats, x[faces].reshape(-1, 9))
    yb = jnp.einsum("tpq,tq->tp", bend_mats, x[quads].reshape(-1, 12))
    y = jnp.zeros_like(x).at[faces.reshape(-1)].add(yt.reshape(-1, 3))
    return y.at[quads.reshape(-1)].add(yb.reshape(-1, 3))


def to_dense(structure: BlockStructure, blocks) -> np.ndarray:
    """The ``(3n, 3n)`` dense matrix (for tests and tiny meshes only)."""
    blocks = np.asarray(blocks)
    cols = np.asarray(structure.cols)
    n, K = cols.shape
    A = np.zeros((3 * n, 3 * n))
    for i in range(n):
        for k in range(K):
            A[3 * i:3 * i + 3, 3 * cols[i, k]:3 * cols[i, k] + 3] += blocks[i, k]
    return A
