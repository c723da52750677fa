"""The cloth's vertex positions in one captured frame, from its (u,v) → xyz samples.

The positions X (n, 3) of the grid mesh minimise

    Σ_s ρ(|Σ_a w_sa X_a − p_s| / σ)  +  λ² Σ_rows |D X|²,

where each sample s (a dense-map pixel or a verified feature) with rest coordinates (u,v)
observes the barycentric combination Σ_a w_sa X_a of its rest triangle (the fit's own
observation map, :mod:`fitting.model.observe`), and D holds the grid's second differences along u,
along v and across (the discrete thin plate, which vanishes on any affine placement). It is a
sparse linear least-squares problem; ρ is Huber's, by iteratively reweighted least squares
with σ from the residuals' median absolute deviation, never below ``noise`` (the data's stated
noise: on noise-free data the MAD is the mesh's own misfit, and a σ that small would discard
the samples where the cloth bends most, at a pulled corner), so wrong (u,v) matches do not
pull the cloth. Where the data have holes or stop short of the cloth's border, the thin plate
extends the surface smoothly (linearly at the border). ``smoothing`` scales λ² to the data's
weight per vertex (λ² = smoothing·m/n for m samples and n vertices), so that it means the same
on sparse features and on a dense map. Larger averages noise more; smaller follows the data
where the cloth bends: 1 places the initial state (``initial_state.smoothing``), 1e-4 the
handles that follow the capture, whose kink at a pulled corner a stronger thin plate smooths
away (the choice is measured in ``benchmarks/RESULTS.md``, "fitting, tried").

A cloth is nearly inextensible, and the capture's (u,v) errors are mostly smooth and along the
surface, which a thin plate cannot tell from stretch. With ``strain_weight`` μ > 0 the
positions then minimise, from the linear placement, by Gauss–Newton (sparse, with a
backtracking line search, the IRLS Huber weights ω_s updated between solves),

    Σ_s ω_s |Σ_a w_sa X_a − p_s|²  +  λ² Σ_rows |D X|²  +  μ m Σ_t a_t (C_u² + C_v² + C_s²),

for m samples, with Baraff–Witkin's conditions of each rest triangle t (area a_t, m²):
C_u = |w_u| − 1, C_v = |w_v| − 1 (stretch) and C_s = w_u·w_v (shear), w_u, w_v the
deformation's derivatives along u and v (Baraff & Witkin 1998, §4.2–4.3). The strain term is resolution-independent: at μ = 1
a uniform strain ε costs as much as a misfit of ε·√area at every sample (the cloth's rest area).
Down-weighting the data's component along the surface did not place the demo's capture better
(``benchmarks/RESULTS.md``, "fit_limits").
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from clothjax.stretch_shear import uv_weights

from fitting.model.observe import barycentric

HUBER = 2.0
"""Huber threshold, in units of the residuals' robust σ."""


def thin_plate_rows(nu: int, nv: int) -> sp.csr_matrix:
    """Second differences of a (nv+1) × (nu+1) vertex grid (vertex j·(nu+1) + i): along u,
    along v and the mixed one; each row vanishes on an affine placement."""
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nv + 1, nu + 1)
    rows, cols, vals = [], [], []

    def add(cs, ws):
        r = len(rows) and rows[-1] + 1
        for c, w in zip(cs, ws):
            rows.append(r)
            cols.append(c)
            vals.append(w)

    for j in range(nv + 1):
        for i in range(1, nu):
            add((idx[j, i - 1], idx[j, i], idx[j, i + 1]), (1.0, -2.0, 1.0))
    for j in range(1, nv):
        for i in range(nu + 1):
            add((idx[j - 1, i], idx[j, i], idx[j + 1, i]), (1.0, -2.0, 1.0))
    for j in range(nv):
        for i in range(nu):
            add((idx[j, i], idx[j, i + 1], idx[j + 1, i], idx[j + 1, i + 1]), (1.0, -1.0, -1.0, 1.0))
    if not rows:
        return sp.csr_matrix((0, idx.size))
    return sp.csr_matrix((vals, (rows, cols)), shape=(rows[-1] + 1, idx.size))


def place_frame(uv: np.ndarray, faces: np.ndarray, patches: tuple[int, int], sample_uv: np.ndarray,
                sample_xyz: np.ndarray, *, smoothing: float = 1.0, noise: float = 0.0,
                iterations: int = 4, strain_weight: float = 0.0, finder=None) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 3) of the grid mesh (rest ``uv`` (n, 2), ``faces``, ``patches`` = (nu, nv))
    from samples (P, 2) → (P, 3), m, and the (n,) bool of vertices with a sample in an incident
    triangle; ``noise`` (m) is the floor of the Huber scale; ``strain_weight`` μ > 0 adds the
    rest triangles' strain (0: the linear thin-plate placement alone). Raises ``ValueError``
    when fewer than 3 samples lie on the cloth."""
    b = barycentric(uv, faces, sample_uv, finder=finder)
    p = np.asarray(sample_xyz, float)[b.kept]
    n = len(uv)
    if len(p) < 3:
        raise ValueError(f"only {len(p)} of {len(sample_uv)} samples lie on the cloth")
    m = len(p)
    W = sp.csr_matrix((b.weights.ravel(), (np.repeat(np.arange(m), 3), b.vertices.ravel())), shape=(m, n))
    D = thin_plate_rows(*patches)
    lam2 = smoothing * m / n
    weights = np.ones(m)
    for _ in range(iterations):
        Ww = sp.diags(weights) @ W
        A = (W.T @ Ww + lam2 * (D.T @ D) + 1e-12 * lam2 * sp.eye(n)).tocsc()
        X = spla.splu(A).solve(np.asarray(W.T @ (weights[:, None] * p)))
        weights = _huber_weights(W @ X - p, noise)
    if strain_weight > 0:
        X = _strain_aware(X, np.asarray(uv, float), np.asarray(faces), W, p, weights, lam2 * (D.T @ D),
                          strain_weight, noise=noise)
    seen = np.zeros(n, bool)
    seen[np.unique(b.vertices)] = True
    return X, seen


def _huber_weights(misfit: np.ndarray, noise: float) -> np.ndarray:
    """IRLS weights (m,) of Huber's ρ for the samples' misfits (m, 3), with σ their median
    absolute deviation, never below ``noise``."""
    res = np.linalg.norm(misfit, axis=1)
    sigma = max(1.4826 * np.median(res), noise) + 1e-9
    return np.minimum(1.0, HUBER * sigma / np.maximum(res, 1e-300))


def _conditions(uv: np.ndarray, faces: np.ndarray):
    """Rest areas (T,) m² and the weights cu, cv (T, 3) with w_u = Σ_k cu_k x_k, w_v = Σ_k cv_k x_k."""
    d1, d2 = uv[faces[:, 1]] - uv[faces[:, 0]], uv[faces[:, 2]] - uv[faces[:, 0]]
    M = np.stack([d1, d2], axis=-1)                            # (T, 2, 2): columns Δuv_1, Δuv_2
    inv = np.linalg.inv(M)                                     # [w_u w_v] = [Δx_1 Δx_2] M⁻¹
    cu, cv = (np.asarray(c).T for c in uv_weights(inv))
    return 0.5 * np.abs(np.linalg.det(M)), cu, cv


def _strain_residuals(X: np.ndarray, faces: np.ndarray, cu: np.ndarray, cv: np.ndarray, scale: np.ndarray,
                      *, jacobian: bool = True):
    """Scaled conditions (3T,) [C_u; C_v; C_s] and (``jacobian``) their Jacobian (3T, 3n)."""
    xt = X[faces]                                              # (T, 3, 3)
    wu, wv = np.einsum("tk,tkc->tc", cu, xt), np.einsum("tk,tkc->tc", cv, xt)
    nu_, nv_ = np.linalg.norm(wu, axis=1), np.linalg.norm(wv, axis=1)
    r = scale[None] * np.stack([nu_ - 1, nv_ - 1, np.sum(wu * wv, axis=1)])     # (3, T)
    if not jacobian:
        return r.ravel(), None
    hu, hv = wu / nu_[:, None], wv / nv_[:, None]
    blocks = np.stack([cu[:, :, None] * hu[:, None, :], cv[:, :, None] * hv[:, None, :],
                       cu[:, :, None] * wv[:, None, :] + cv[:, :, None] * wu[:, None, :]])   # (3, T, 3, 3)
    blocks *= scale[None, :, None, None]
    T = len(faces)
    rows = np.broadcast_to((np.arange(3)[:, None] * T + np.arange(T)[None])[:, :, None, None], blocks.shape)
    cols = np.broadcast_to((3 * faces[:, :, None] + np.arange(3))[None], blocks.shape)
    J = sp.csr_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * T, 3 * len(X)))
    return r.ravel(), J


def _strain_aware(X: np.ndarray, uv: np.ndarray, faces: np.ndarray, W: sp.csr_matrix, p: np.ndarray,
                  weights: np.ndarray, smooth: sp.spmatrix, strain_weight: float, *, noise: float,
                  outer: int = 2, steps: int = 20) -> np.ndarray:
    """Gauss–Newton from the linear placement ``X`` (n, 3) on the data, thin plate (``smooth`` =
    λ²DᵀD, n × n) and strain terms of the module docstring; the Huber ``weights`` (m,) are
    updated after each of ``outer`` solves."""
    n, m = len(X), len(p)
    area, cu, cv = _conditions(uv, faces)
    scale = np.sqrt(strain_weight * m * area)
    x = X.ravel().copy()
    for _ in range(outer):
        Q = W.T @ sp.diags(weights) @ W + smooth
        H = sp.kron(Q + 1e-12 * Q.diagonal().mean() * sp.eye(n), sp.eye(3), format="csr")
        b = np.asarray(W.T @ (weights[:, None] * p)).ravel()
        c = np.sum(weights[:, None] * p ** 2)

        def cost(y):
            r, _ = _strain_residuals(y.reshape(n, 3), faces, cu, cv, scale, jacobian=False)
            return y @ (H @ y) - 2 * b @ y + c + r @ r

        f = cost(x)
        for _ in range(steps):
            r, J = _strain_residuals(x.reshape(n, 3), faces, cu, cv, scale)
            A = (H + J.T @ J).tocsc()
            dx = -spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                            options={"SymmetricMode": True}).solve(H @ x - b + J.T @ r)
            t, f_new = 1.0, cost(x + dx)
            while f_new > f and t > 1e-4:
                t *= 0.5
                f_new = cost(x + t * dx)
            if f_new > f:
                break
            x, f_old, f = x + t * dx, f, f_new
            if f_old - f <= 1e-6 * f:
                break
        weights = _huber_weights(W @ x.reshape(n, 3) - p, noise)
    return x.reshape(n, 3)
