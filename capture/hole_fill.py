"""Disparity hole filling by Laplace interpolation (thesis §4.1).

The thesis fills holes by isotropic diffusion, i.e. it solves Laplace's equation (4.1)
``lap(I) = 0`` inside each hole with the known disparities around it held fixed (Dirichlet
conditions), integrating ``dI/dt = lap(I)`` explicitly and hierarchically. Here the same discrete
problem is solved directly: the 5-point Laplacian (4.4) written over the hole pixels only gives a
sparse symmetric linear system which is factorised once (``scipy.sparse.linalg.splu``), which is
exact and faster than explicit diffusion.

Neighbour handling follows §4.2 ("we adjust the central count a_i to include only the number of
valid neighbour samples ... the boundary values surrounding the hole are included in b but excluded
from A"): a neighbour outside the cloth region (or the image) is dropped from the stencil, which is a
zero-flux (Neumann) condition on the cloth edge; a known neighbour inside the region moves to the
right-hand side. A hole component that touches no known pixel has no Dirichlet data, its system is
singular, and it stays NaN.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.linalg import splu

__all__ = ["fill_holes"]

# 4-neighbour offsets (dy, dx) of the 5-point Laplacian, equation (4.4).
_OFFSETS = ((-1, 0), (1, 0), (0, -1), (0, 1))


def _shifted(a: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    """out[y, x] = a[y + dy, x + dx], ``fill`` where that falls outside the image."""
    out = np.full_like(a, fill)
    h, w = a.shape
    ys, yd = slice(max(dy, 0), h + min(dy, 0)), slice(max(-dy, 0), h + min(-dy, 0))
    xs, xd = slice(max(dx, 0), w + min(dx, 0)), slice(max(-dx, 0), w + min(-dx, 0))
    out[yd, xd] = a[ys, xs]
    return out


def check_disparity_region(disparity, region) -> tuple[np.ndarray, np.ndarray]:
    """Validate a ``(H, W)`` disparity map and its bool ``region``; returns them as arrays."""
    d = np.asarray(disparity, dtype=np.float64)
    reg = np.asarray(region)
    if d.ndim != 2:
        raise ValueError(f"disparity: expected a (H, W) array, got shape {d.shape}")
    if reg.shape != d.shape:
        raise ValueError(f"region: expected shape {d.shape} (same as disparity), got {reg.shape}")
    if reg.dtype != bool:
        raise ValueError(f"region: expected a bool mask, got dtype {reg.dtype}")
    return d, reg


def fill_holes(disparity, region) -> np.ndarray:
    """Fill NaN holes of a disparity map inside the cloth region by solving Laplace's equation.

    disparity: (H, W) float disparity, pixels, NaN in the holes.
    region: (H, W) bool, where the result must be defined (the cloth mask).
    Returns (H, W) float64: known values kept, holes in the region filled with the discrete
    harmonic interpolant of their known neighbours, NaN outside the region and in hole
    components that touch no known pixel of the region.
    """
    d, reg = check_disparity_region(disparity, region)
    known = reg & np.isfinite(d)
    holes = reg & ~known
    out = np.where(known, d, np.nan)
    if not holes.any():
        return out

    # Keep only hole components (4-connected, as the stencil couples) with Dirichlet data.
    labels, n = ndimage.label(holes)
    touches = np.zeros(holes.shape, dtype=bool)
    for dy, dx in _OFFSETS:
        touches |= holes & _shifted(known, dy, dx, False)
    good = np.zeros(n + 1, dtype=bool)
    good[np.unique(labels[touches])] = True
    good[0] = False
    unknown = good[labels]
    if not unknown.any():
        return out

    # Row i (hole pixel p):  sum_{q in N(p), q in region} (I_q - I_p) = 0, i.e.
    #   a_p I_p - sum_{q unknown} I_q = sum_{q known} I_q,   a_p = #neighbours in region.
    # This is -lap written with the neighbour count adjusted (Fig. 4.5), symmetric positive definite
    # for every component that has at least one known neighbour.
    index = np.full(d.shape, -1, dtype=np.int64)
    index[unknown] = np.arange(int(unknown.sum()))
    m = int(unknown.sum())
    diag = np.zeros(m)
    rhs = np.zeros(m)
    rows, cols = [], []
    d0 = np.where(known, d, 0.0)
    for dy, dx in _OFFSETS:
        nb_region = _shifted(reg, dy, dx, False)[unknown]
        nb_index = _shifted(index, dy, dx, -1)[unknown]
        nb_known = _shifted(known, dy, dx, False)[unknown]
        diag += nb_region
        rhs += np.where(nb_known, _shifted(d0, dy, dx, 0.0)[unknown], 0.0)
        coupled = nb_index >= 0
        rows.append(np.flatnonzero(coupled))
        cols.append(nb_index[coupled])
    rows = np.concatenate(rows)
    cols = np.concatenate(cols)
    A = sp.csr_matrix((np.full(rows.size, -1.0), (rows, cols)), shape=(m, m)) + sp.diags(diag)
    # Minimum-degree ordering on A + A^T suits this symmetric 5-point system (about 1.5x faster
    # than the default COLAMD on a 512x512 hole).
    out[unknown] = splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A").solve(rhs)
    return out
