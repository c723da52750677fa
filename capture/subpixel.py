"""Sub-pixel disparity by bounded Laplacian smoothing (thesis §4.2).

Problem (4.3)-(4.5): with I the quantised disparity (step ``delta``) find dI minimising

    sum_{x,y in region} [lap(I + dI)]^2      subject to  -delta/2 <= dI <= delta/2,

where lap is the 5-point Laplacian (4.4) with the central count a_i reduced to the number of valid
neighbours (Fig. 4.5; "invalid samples are excluded from both the A and b matrix"). Flattening dI
row by row gives ``min ||A x - b||^2, |x_i| <= delta/2`` with A the sparse row-sum-zero Laplacian
of the valid pixels and b = -A I.

Solvers
-------
``method="fista"`` (default): accelerated projected gradient (FISTA, Beck & Teboulle 2009) on
``f(x) = 1/2 ||A (I + x)||^2`` with the gradient-based adaptive restart of O'Donoghue & Candès
(2015). The gradient is ``H (I + x)`` with ``H = A^T A`` (a 13-point biharmonic-like stencil) and its
Lipschitz constant is bounded by Gershgorin, ``L <= max_i sum_j |H_ij| <= 64``. Projection onto the
box is a clip. Low-frequency error is what first-order methods remove slowly, so the solve is
warm-started hierarchically (the thesis also found "a hierarchical version performs much better"):
the problem is restricted to 2x2 block means recursively, the coarse smooth surface I + dI is
interpolated bilinearly to the finer grid and clipped into the box there.

``method="lsq_linear"``: ``scipy.optimize.lsq_linear`` (bounded trust-region reflective, the
Coleman-Li method the thesis used through Matlab). Exact reference, but slow; use on small inputs.

Why FISTA: measured with ``python -m benchmarks.subpixel`` (quantised smooth surface, RMS
quantisation error 0.28 px) on the shared 2-core development machine:

* 128x128, single runs while the machine was lightly loaded: fista (tol 1e-5) 0.4 s,
  lsq_linear 29 s, objectives equal to 4e-5 relative.
* 128x128, heavily loaded machine (load ~6 on 2 cores; medians of 5 / 3 runs): fista 2.1 s wall
  (1.4 s CPU), lsq_linear 417 s wall (262 s CPU). Objective 1.0794 vs 1.0791 (+2.8e-4 relative),
  largest pixel difference 0.018 px; RMS error vs the true surface 0.0495 px for both.
* 256x256, same loaded machine: fista 17 s wall (11 s CPU; 1-3 s in single runs at load ~2),
  RMS error 0.049 px; lsq_linear did not finish within 15 minutes. Against a fista solve run to
  tol = 1e-9 the default tol = 1e-4 is +1.4e-4 from the optimal objective, 0.02 px at most.
* tol trades accuracy for time: at 256x256, tol 1e-3 / 3e-4 / 1e-4 / 3e-5 give objective errors
  2.6e-2 / 1.5e-3 / 1.4e-4 / 1.1e-5 and worst pixel errors 0.20 / 0.06 / 0.02 / 0.005 px; the
  iteration count grows as tol falls (finest 256x256 level: ~1200 iterations at 1e-4, ~2500 at 1e-5).
* Large real frames converge more slowly: the 741x500 Motorcycle map (benchmarks.stereo_motorcycle)
  hits the 3000-iteration cap at the finest level (200-290 s on the loaded machine).

Limitation (inherent to §4.2): the box |dI| <= delta/2 assumes every input value is the true
disparity correctly rounded. Matching errors of a whole step violate it: where a nearly constant
surface carries both -1 and +1 outlier patches the minimiser must pass through both bounds and the
smooth result swings across the full box (seen on SYNTH's 1024x768 frames: RMS 0.19 px before,
0.32 px after). Remove such outliers (or pass 1/16-px disparities and skip this step) first.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from capture.hole_fill import check_disparity_region

__all__ = ["subpixel_refine", "laplacian_matrix", "objective"]

_OFFSETS = ((-1, 0), (1, 0), (0, -1), (0, 1))


def laplacian_matrix(valid: np.ndarray) -> sp.csr_matrix:
    """5-point Laplacian over the valid pixels, neighbour counts adjusted (thesis Fig. 4.5).

    valid: (H, W) bool. Returns (n, n) CSR, n = valid.sum(), pixels in row-major order; row i is
    ``sum_{j valid neighbour of i} x_j - a_i x_i`` with a_i the number of valid neighbours.
    """
    h, w = valid.shape
    index = np.full((h + 2, w + 2), -1, dtype=np.int64)
    index[1:-1, 1:-1][valid] = np.arange(int(valid.sum()))
    centre = index[1:-1, 1:-1][valid]
    rows, cols = [], []
    for dy, dx in _OFFSETS:
        nb = index[1 + dy : h + 1 + dy, 1 + dx : w + 1 + dx][valid]
        ok = nb >= 0
        rows.append(centre[ok])
        cols.append(nb[ok])
    rows = np.concatenate(rows)
    cols = np.concatenate(cols)
    n = centre.size
    off = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    count = np.asarray(off.sum(axis=1)).ravel()
    return (off - sp.diags(count)).tocsr()


def objective(disparity, region) -> float:
    """Thesis objective (4.3), ``sum [lap(I)]^2`` over the finite pixels of ``region``, px^2."""
    d, valid = _prepare(disparity, region)
    A = laplacian_matrix(valid)
    r = A @ d[valid]
    return float(r @ r)


def _prepare(disparity, region):
    d, reg = check_disparity_region(disparity, region)
    return d, reg & np.isfinite(d)


def _fista(H, c, x0, half, lipschitz, max_iter, tol):
    """min 1/2 x'Hx + c'x over |x| <= half, FISTA with gradient restart; returns (x, iterations)."""
    step = 1.0 / lipschitz
    x = np.clip(x0, -half, half)
    y = x.copy()
    x_new = np.empty_like(x)
    move = np.empty_like(x)
    t = 1.0
    stop = tol * 2.0 * half
    for k in range(1, max_iter + 1):
        # x_new = clip(y - step * grad f(y)), grad f = H y + c; written in place (memory-bound loop).
        g = H @ y
        g += c
        np.multiply(g, -step, out=x_new)
        x_new += y
        np.clip(x_new, -half, half, out=x_new)
        np.subtract(x_new, x, out=move)
        # Restart when the momentum points uphill, (y - x_new) . (x_new - x) > 0 (O'Donoghue & Candès).
        if np.dot(y, move) > np.dot(x_new, move):
            t = 1.0
            y[:] = x_new
        else:
            t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            np.multiply(move, (t - 1.0) / t_new, out=y)
            y += x_new
            t = t_new
        x, x_new = x_new, x
        if np.max(np.abs(move), initial=0.0) <= stop:
            return x, k
    return x, max_iter


def _coarsen(d: np.ndarray, valid: np.ndarray):
    """2x2 block means of the valid samples (odd edges padded); block valid if any sample is."""
    h, w = d.shape
    H2, W2 = (h + 1) // 2, (w + 1) // 2
    vals = np.zeros((2 * H2, 2 * W2))
    cnt = np.zeros((2 * H2, 2 * W2))
    vals[:h, :w] = np.where(valid, d, 0.0)
    cnt[:h, :w] = valid
    s = vals.reshape(H2, 2, W2, 2).sum(axis=(1, 3))
    n = cnt.reshape(H2, 2, W2, 2).sum(axis=(1, 3))
    vc = n > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        dc = np.where(vc, s / n, np.nan)
    return dc, vc


def _prolong(surface_c: np.ndarray, valid_c: np.ndarray, shape) -> np.ndarray:
    """Bilinear interpolation of a coarse surface to the fine grid (invalid coarse cells take the
    nearest valid value first so that they do not pull the interpolant)."""
    if not valid_c.all():
        idx = ndimage.distance_transform_edt(~valid_c, return_distances=False, return_indices=True)
        surface_c = surface_c[idx[0], idx[1]]
    h, w = shape
    H2, W2 = surface_c.shape
    up = cv2.resize(surface_c.astype(np.float64), (2 * W2, 2 * H2), interpolation=cv2.INTER_LINEAR)
    return up[:h, :w]


def _solve_fista(d, valid, half, max_iter, tol, min_size):
    """Hierarchical FISTA; returns the refined surface I + dI on ``valid`` (NaN elsewhere)."""
    x0 = np.zeros(int(valid.sum()))
    if min(d.shape) >= 2 * min_size and valid.sum() >= min_size * min_size:
        dc, vc = _coarsen(d, valid)
        surface_c = _solve_fista(dc, vc, half, max_iter, tol, min_size)
        up = _prolong(np.where(vc, surface_c, 0.0), vc, d.shape)
        x0 = np.clip(up[valid] - d[valid], -half, half)
    A = laplacian_matrix(valid)
    H = (A.T @ A).tocsr()
    I = d[valid]
    c = H @ I
    lipschitz = max(float(np.asarray(abs(H).sum(axis=1)).max()), 1.0)
    x, _ = _fista(H, c, x0, half, lipschitz, max_iter, tol)
    out = np.full(d.shape, np.nan)
    out[valid] = I + x
    return out


def _solve_lsq_linear(d, valid, half, max_iter, tol):
    from scipy.optimize import lsq_linear

    A = laplacian_matrix(valid)
    I = d[valid]
    res = lsq_linear(A, -(A @ I), bounds=(-half, half), method="trf", tol=tol, max_iter=max_iter, lsmr_tol="auto")
    out = np.full(d.shape, np.nan)
    out[valid] = I + np.clip(res.x, -half, half)
    return out


def subpixel_refine(
    disparity,
    region,
    *,
    delta: float = 1.0,
    method: str = "fista",
    max_iter: int | None = None,
    tol: float | None = None,
    min_size: int = 16,
) -> np.ndarray:
    """Smooth a quantised disparity map within its quantisation bounds (thesis §4.2).

    disparity: (H, W) float disparity, pixels, quantised to multiples of ``delta``; NaN = invalid.
    region: (H, W) bool, pixels to refine (the cloth mask). Invalid or out-of-region pixels are
        excluded from the Laplacian and its neighbour counts.
    delta: quantisation step, pixels; the correction obeys |dI| <= delta / 2.
    method: "fista" (hierarchical accelerated projected gradient, default) or "lsq_linear"
        (scipy's bounded least squares; slow, for reference on small inputs).
    max_iter: iteration cap per level (fista, default 3000) or for lsq_linear (default 1000).
    tol: fista stops when no pixel moves more than ``tol * delta`` in an iteration (default 1e-4);
        lsq_linear's relative cost tolerance (default 1e-10).
    min_size: fista's coarsest grid side, pixels.

    Returns (H, W) float64 refined disparity ``I + dI`` on the valid region pixels, NaN elsewhere.
    """
    d, valid = _prepare(disparity, region)
    if not delta > 0:
        raise ValueError(f"delta: expected a positive quantisation step, got {delta}")
    half = 0.5 * float(delta)
    if not valid.any():
        return np.full(d.shape, np.nan)
    if method == "fista":
        return _solve_fista(
            d, valid, half, 3000 if max_iter is None else max_iter, 1e-4 if tol is None else tol, min_size
        )
    if method == "lsq_linear":
        return _solve_lsq_linear(d, valid, half, 1000 if max_iter is None else max_iter, 1e-10 if tol is None else tol)
    raise ValueError(f"method: expected 'fista' or 'lsq_linear', got {method!r}")
