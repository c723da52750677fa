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
(2015). The gradient is ``A A (I + x)`` (A is symmetric; ``A^T A`` is a 13-point biharmonic-like
stencil) with Lipschitz constant ``L <= (2 max a_i)^2 = 64``; projection onto the box is a clip.
Low-frequency error is what first-order methods remove slowly, so the solve is warm-started
hierarchically (the thesis also found "a hierarchical version performs much better"): the box is
restricted to 2x2 blocks recursively, the coarse smooth surface is interpolated bilinearly to the
finer grid and clipped into the box there. Implementation choices, each measured on the shared
2-core machine (``python -m benchmarks.subpixel --frame``: frame 0 of the 1024x768 synthetic
corner-lift capture, 299k cloth pixels; tight reference = the same solver at tol 1e-9/1e-10, whose
objective agrees with a 60,000-iteration float64 run to 1e-9):

* Coarse bounds are the intersection of the children's boxes, [max lo, min hi] (their mean where
  that is empty). The earlier block-mean coarse problem lost the fine constraints (a block with one
  -1 px pixel got the box around its mean, not the pin at the mid-level), its warm start was 24x
  the optimal objective at the finest level and that level hit the 3000-iteration cap; with the
  intersection the finest level needs 400-750 iterations for the same accuracy.
* The iterations run as one ``jax.jit``-compiled ``lax.while_loop`` of dense 5-point stencils on
  the bounding box of the region (grids padded to multiples of 32 so compiled shapes recur;
  float32 unless jax x64 is enabled, the O(1) correction x is the unknown and ``A I`` is formed in
  float64). About 2-4 ms per 300k-pixel iteration against 24 ms for the former scipy CSR loop;
  first call per grid shape compiles (0.4-0.9 s each, ~4 s for a 1024x768 frame's 6 levels).
* Stopping rule: the objective is evaluated every 25 iterations and a level stops when it fell by
  no more than ``tol`` (relative, default 3e-5) over them. The former rule (no pixel moved more
  than 1e-4 px) drove 1300-3000 iterations per level. Objective gap / RMS vs the true surface on the
  quantised-surface benchmark, tol 1e-4 / 3e-5 / 1e-5: 128^2 8.2e-4 / 2.6e-4 / 7.3e-5 and
  0.0508 / 0.0497 / 0.0492 px; 256^2 5.3e-4 / 1.4e-4 / 6.5e-5 and 0.0508 / 0.0498 / 0.0493 px
  (tight solve 0.0495 px); hence 3e-5.
* Result: 1024x768 frame, sub-pixel 75 s -> 1.42 s (median of 5 at load ~1.3; 2.5 s at load ~4),
  gap +3.8e-4, 750 iterations at the finest level; Motorcycle (741x500) 200-290 s -> 2.8 s (SAD,
  first call, with compilation) and 0.34 s (SGBM). Hole fill (§4.1, capture.hole_fill) takes 0.06-0.1 s
  there and was left as it is.
* Not reached: after ``reject_outliers`` the same frame is a harder problem (a few whole-step
  errors remain): 1675 finest-level iterations, 2.8 s (load ~1.3), gap +3.1e-3 at the default tol
  (1.3e-3 at tol 1e-5, 8.7 s at load ~4). Removing that and reaching ~1 s needs fine-level coarse corrections (a
  V-cycle; a truncated Galerkin two-grid test converged by ~0.5 per cycle) rather than nested
  iteration only; not done.

``method="lsq_linear"``: ``scipy.optimize.lsq_linear`` (bounded trust-region reflective, the
Coleman-Li method the thesis used through Matlab). Exact reference, but slow; use on small inputs
(128x128: 30-400 s depending on load, against 0.1 s for fista; 256x256 did not finish in 15 min).

Limitation (inherent to §4.2) and an outlier pre-step (an addition to the thesis)
----------------------------------------------------------------------------------
The box |dI| <= delta/2 assumes every input value is the true disparity correctly rounded.
StereoBM's whole-step matching errors violate it: where a nearly constant surface carries -1 or +1
px patches the minimiser must pass through the bound at them and the smooth result swings across
the full box (frame 0 above, truth ~100.86 px everywhere, 2.2 % of the raw values wrong by one
step: RMS 0.196 px raw, 0.199 filled, 0.324 after the step). ``reject_outliers`` (not in the
thesis) sets pixels whose integer disparity differs from the median of a 15x15 window by a whole
step or more to NaN, so that the §4.1 Laplace fill replaces them before §4.2; capture.run does this
when asked (``RunOptions.reject_outliers``, ``--reject-outliers``; off by default). Measured (window 5 / 9 / 15 / 21 / 31 px): 1.1 / 1.6
/ 1.8 / 1.9 / 2.0 % rejected, RMS after §4.2 0.331 / 0.302 / 0.194 / 0.214 / 0.231 px on frame 0;
on frame 5 of a 6-frame corner lift (lifted corner) 0.376 px without, 0.366 px with the 15 px
window (0.310 -> 0.296 px on the raw-valid pixels). Giving the filled pixels a wider box did not
help (0.203 vs 0.204 px). The step still does not beat the raw map there: the outliers it keeps
(0.3 % on frame 0) still swing the surface; pass 1/16-px disparities and skip §4.2 where that
matters. It is no general cure: on the real Middlebury Motorcycle pair (benchmarks.stereo_motorcycle,
many depth edges and slopes, where a 15 px median is not the local surface) it makes bad-0.5
worse, SAD 25.8 -> 29.2 %, SGBM 24.6 -> 26.9 %. On a sloped surface a large patch of errors can
also shift the median of correct neighbours near a level boundary by a step.
"""

from __future__ import annotations

import cv2
import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from capture.hole_fill import check_disparity_region

__all__ = ["subpixel_refine", "reject_outliers", "laplacian_matrix", "objective"]

_OFFSETS = ((-1, 0), (1, 0), (0, -1), (0, 1))
_CHECK = 25     # fista: iterations between two objective evaluations of the stopping rule
FISTA_TOL = 3e-5    # default fista tolerance (see subpixel_refine)
OUTLIER_WINDOW = 15  # default median window of reject_outliers, pixels
_BUCKET = 32    # fista: level grids are padded to multiples of this so that jit-compiled shapes recur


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


# ------------------------------------------------------------------------------------------------
# fista: jit-compiled stencil iterations
# ------------------------------------------------------------------------------------------------

def _edge_weights(valid: np.ndarray) -> np.ndarray:
    """(4, H, W): 1 where the right / left / lower / upper neighbour is a valid pixel of a valid pixel."""
    v = valid.astype(np.float64)
    w = np.zeros((4,) + v.shape)
    w[0, :, :-1] = v[:, :-1] * v[:, 1:]
    w[1, :, 1:] = w[0, :, :-1]
    w[2, :-1, :] = v[:-1] * v[1:]
    w[3, 1:, :] = w[2, :-1, :]
    return w


def _lap(y, w, xp=np):
    """A y on the dense grid (0 at invalid pixels), ``w`` from :func:`_edge_weights`; ``xp`` is
    numpy (float64, outside the solver) or jax.numpy (inside the compiled iterations)."""
    p = xp.pad(y, 1)
    return (w[0] * (p[1:-1, 2:] - y) + w[1] * (p[1:-1, :-2] - y)
            + w[2] * (p[2:, 1:-1] - y) + w[3] * (p[:-2, 1:-1] - y))


_FISTA_LEVEL = None


def _fista_level_fn():
    """The jit-compiled level solver, built on first use (importing jax costs ~1 s)."""
    global _FISTA_LEVEL
    if _FISTA_LEVEL is not None:
        return _FISTA_LEVEL
    import jax
    import jax.numpy as jnp

    def lap(y, w):
        return _lap(y, w, jnp)

    @jax.jit
    def level(x0, r0, w, lo, hi, max_iter, tol):
        """min 1/2 ||r0 + A x||^2 over lo <= x <= hi: FISTA, step 1/64, gradient restart.
        Stops after max_iter iterations or when the objective fell by no more than tol * f over
        the last _CHECK iterations. Returns (x, iterations)."""

        def f(x):
            r = r0 + lap(x, w)
            return jnp.vdot(r, r)

        def body(s):
            k, x, y, t, f_old, _ = s
            g = lap(r0 + lap(y, w), w)                      # gradient A^T A (I + y), A symmetric
            xn = jnp.clip(y - g * (1.0 / 64.0), lo, hi)     # L <= (2 max a_i)^2 = 64
            mv = xn - x
            restart = jnp.vdot(y - xn, mv) > 0              # momentum uphill (O'Donoghue & Candès)
            tn = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
            y = jnp.where(restart, xn, xn + ((t - 1.0) / tn) * mv)
            t = jnp.where(restart, jnp.ones_like(t), tn)
            k = k + 1

            def check(_):
                fn = f(xn)
                return fn, f_old - fn <= tol * fn

            f_new, stop = jax.lax.cond(k % _CHECK == 0, check, lambda _: (f_old, jnp.asarray(False)), None)
            return k, xn, y, t, f_new, stop

        s0 = (jnp.asarray(0), x0, x0, jnp.asarray(1.0, x0.dtype), f(x0), jnp.asarray(False))
        k, x, _, _, _, _ = jax.lax.while_loop(lambda s: (s[0] < max_iter) & ~s[5], body, s0)
        return x, k

    _FISTA_LEVEL = level
    return level


def _coarsen_bounds(lo: np.ndarray, hi: np.ndarray, valid: np.ndarray):
    """Bounds of the next coarser level (2x2 blocks; a block is valid if any child is).

    The coarse bounds are the intersection of the children's, [max lo, min hi], so that a coarse
    value obeys every fine constraint of its block (a one-pixel step of the data pins the block to
    the mid-level, as the fine problem does); where the intersection is empty (a step of two or more
    levels inside the block) they are the children's mean bounds instead."""
    h, w = valid.shape
    H2, W2 = (h + 1) // 2, (w + 1) // 2

    def blocks(a, fill):
        b = np.full((2 * H2, 2 * W2), fill)
        b[:h, :w] = np.where(valid, a, fill)
        return b.reshape(H2, 2, W2, 2)

    n = blocks(np.ones(valid.shape), 0.0).sum(axis=(1, 3))
    vc = n > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        lo_max, hi_min = blocks(lo, -np.inf).max(axis=(1, 3)), blocks(hi, np.inf).min(axis=(1, 3))
        lo_mean, hi_mean = blocks(lo, 0.0).sum(axis=(1, 3)) / n, blocks(hi, 0.0).sum(axis=(1, 3)) / n
    ok = lo_max <= hi_min
    lo_c = np.where(vc, np.where(ok, lo_max, lo_mean), 0.0)
    hi_c = np.where(vc, np.where(ok, hi_min, hi_mean), 0.0)
    return lo_c, hi_c, vc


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


def _solve_fista(lo, hi, valid, max_iter, tol, min_size, stats):
    """Hierarchical FISTA for lo <= y <= hi (surfaces, 0 off ``valid``); returns y (0 off valid)."""
    mid = np.where(valid, 0.5 * (lo + hi), 0.0)
    half = np.where(valid, 0.5 * (hi - lo), 0.0)
    x0 = np.zeros(valid.shape)
    if min(valid.shape) >= 2 * min_size and valid.sum() >= min_size * min_size:
        lo_c, hi_c, vc = _coarsen_bounds(lo, hi, valid)
        y_c = _solve_fista(lo_c, hi_c, vc, max_iter, tol, min_size, stats)
        x0 = np.where(valid, np.clip(_prolong(y_c, vc, valid.shape) - mid, -half, half), 0.0)
    import jax
    import jax.numpy as jnp

    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    h, w = valid.shape
    shape = (-(-h // _BUCKET) * _BUCKET, -(-w // _BUCKET) * _BUCKET)

    def pad(a):
        return np.pad(a, [(0, 0)] * (a.ndim - 2) + [(0, shape[0] - h), (0, shape[1] - w)])

    wts = _edge_weights(valid)
    r0 = _lap(mid, wts)          # A (mid) in float64; the solver then works on the small correction x
    level = _fista_level_fn()
    x, k = level(*(jnp.asarray(pad(a), dtype) for a in (x0, r0, wts, -half, half)),
                 int(max_iter), jnp.asarray(tol, dtype))
    x = np.asarray(x, dtype=np.float64)[:h, :w]
    if stats is not None:
        stats.append({"pixels": int(valid.sum()), "iterations": int(k)})
    return np.where(valid, mid + np.clip(x, -half, half), 0.0)


def _solve_lsq_linear(d, valid, half, max_iter, tol):
    from scipy.optimize import lsq_linear

    A = laplacian_matrix(valid)
    I = d[valid]
    res = lsq_linear(A, -(A @ I), bounds=(-half, half), method="trf", tol=tol, max_iter=max_iter, lsmr_tol="auto")
    out = np.full(d.shape, np.nan)
    out[valid] = I + np.clip(res.x, -half, half)
    return out


def reject_outliers(disparity, region, *, delta: float = 1.0, size: int = OUTLIER_WINDOW) -> np.ndarray:
    """Mark isolated whole-step matching errors as holes (an addition to the thesis, see module doc).

    A finite region pixel whose value differs from the median of the ``size`` x ``size`` window
    around it by ``delta`` or more is set to NaN; NaN and out-of-region pixels take the nearest
    finite region value for the median. That extension is flat, so within ``size // 2`` of the
    region's or the image's edge a surface sloping by more than about ``2 delta / size`` per pixel
    loses some correct pixels too (the hole fill then replaces them from their neighbours).
    Returns the (H, W) float64 map.
    """
    d, valid = _prepare(disparity, region)
    if size < 3 or size % 2 == 0:
        raise ValueError(f"size: expected an odd window of at least 3 pixels, got {size}")
    if not valid.any():
        return np.where(valid, d, np.nan)
    idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    full = d[idx[0], idx[1]]
    levels = full / delta
    base = np.floor(levels.min())
    if np.array_equal(levels, np.round(levels)) and levels.max() - base <= 255:
        # whole steps in a 0..255 range: OpenCV's constant-time uint8 median, any window size
        med = (cv2.medianBlur((levels - base).astype(np.uint8), size).astype(np.float64) + base) * delta
    else:
        med = ndimage.median_filter(full, size=size, mode="nearest")
    out = np.where(valid, d, np.nan)
    out[valid & (np.abs(d - med) >= delta)] = np.nan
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
    stats: list | None = None,
) -> np.ndarray:
    """Smooth a quantised disparity map within its quantisation bounds (thesis §4.2).

    disparity: (H, W) float disparity, pixels, quantised to multiples of ``delta``; NaN = invalid.
    region: (H, W) bool, pixels to refine (the cloth mask). Invalid or out-of-region pixels are
        excluded from the Laplacian and its neighbour counts.
    delta: quantisation step, pixels; the correction obeys |dI| <= delta / 2.
    method: "fista" (hierarchical accelerated projected gradient, default) or "lsq_linear"
        (scipy's bounded least squares; slow, for reference on small inputs).
    max_iter: iteration cap per level (fista, default 3000) or for lsq_linear (default 1000).
    tol: fista stops a level when the objective fell by no more than ``tol`` (relative) over the
        last 25 iterations (default FISTA_TOL); lsq_linear's relative cost tolerance (default 1e-10).
    min_size: fista's coarsest grid side, pixels.
    stats: fista only; if a list, one dict per level (coarsest first) with its pixel and iteration
        counts is appended.

    Returns (H, W) float64 refined disparity ``I + dI`` on the valid region pixels, NaN elsewhere.
    """
    d, valid = _prepare(disparity, region)
    if not delta > 0:
        raise ValueError(f"delta: expected a positive quantisation step, got {delta}")
    if method not in ("fista", "lsq_linear"):
        raise ValueError(f"method: expected 'fista' or 'lsq_linear', got {method!r}")
    half = 0.5 * float(delta)
    out = np.full(d.shape, np.nan)
    if not valid.any():
        return out
    if method == "lsq_linear":
        return _solve_lsq_linear(d, valid, half, 1000 if max_iter is None else max_iter, 1e-10 if tol is None else tol)
    ys, xs = np.nonzero(valid)
    box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))   # solve on the bounding box
    v = valid[box]
    c = np.where(v, d[box], 0.0)
    y = _solve_fista(np.where(v, c - half, 0.0), np.where(v, c + half, 0.0), v,
                     3000 if max_iter is None else max_iter, FISTA_TOL if tol is None else tol, min_size, stats)
    out[box] = np.where(v, y, np.nan)
    return out
