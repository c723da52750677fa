"""Stretch and shear condition functions of triangles (thesis §3.1, B&W 1998 §4.2–4.3).

With the world positions x_0, x_1, x_2 and rest (u,v) edge vectors, B&W eq. (9) gives

    [Δx_1  Δx_2] = [w_u  w_v] [[Δu_1, Δu_2], [Δv_1, Δv_2]]

so ``[w_u w_v] = [Δx_1 Δx_2] · D⁻¹`` with D the (u,v) edge matrix (``Mesh.tri_duv_inv``),
i.e. w_u = Σ_i cu_i x_i and w_v = Σ_i cv_i x_i with the per-vertex weights of
:func:`uv_weights`.

Thesis §3.1 replaces B&W's area factor ``a`` by ``√a`` so that E = k/2·CᵀC is
proportional to area and the parameters do not depend on the tessellation:

    C_stretch = √a · (‖w_u‖ − b_u, ‖w_v‖ − b_v)
    C_shear   = √a · w_uᵀ w_v

``area_scaling="baraff_witkin"`` keeps the original factor ``a`` for comparison.

Positions are ``(3 vertices, 3, *batch)`` arrays; everything is element-wise.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import vec3

AREA_SCALINGS = ("sqrt", "baraff_witkin")


def area_factor(area, area_scaling: str):
    """The factor multiplying the stretch/shear conditions: √a (thesis) or a (B&W)."""
    if area_scaling == "sqrt":
        return jnp.sqrt(area)
    if area_scaling == "baraff_witkin":
        return area
    raise ValueError(f"area_scaling must be one of {AREA_SCALINGS}, got {area_scaling!r}")


def uv_weights(duv_inv):
    """``(cu, cv)``, each ``(3, *batch)``: w_u = Σ cu_i x_i, w_v = Σ cv_i x_i."""
    i00, i01, i10, i11 = (duv_inv[..., 0, 0], duv_inv[..., 0, 1], duv_inv[..., 1, 0],
                          duv_inv[..., 1, 1])
    return jnp.stack([-(i00 + i10), i00, i10]), jnp.stack([-(i01 + i11), i01, i11])


def deformation(X, duv_inv):
    """``(w_u, w_v)``, each ``(3, *batch)``, from positions ``X (3, 3, *batch)``."""
    cu, cv = (vec3.parts(c) for c in uv_weights(duv_inv))
    X0, X1, X2 = vec3.parts(X)
    return (cu[0] * X0 + cu[1] * X1 + cu[2] * X2, cv[0] * X0 + cv[1] * X1 + cv[2] * X2)


def conditions(X, duv_inv, area, b_u, b_v, area_scaling: str = "sqrt"):
    """``(C_u, C_v, C_shear)``: the two stretch conditions and the shear condition."""
    w_u, w_v = deformation(X, duv_inv)
    s = area_factor(area, area_scaling)
    return (s * (vec3.norm(w_u) - b_u), s * (vec3.norm(w_v) - b_v), s * vec3.dot(w_u, w_v))


def stretch_magnitudes(X, duv_inv):
    """``(2, *batch)`` ‖w_u‖, ‖w_v‖: the stretch along u and v (1 = rest length)."""
    w_u, w_v = deformation(X, duv_inv)
    return jnp.stack([vec3.norm(w_u), vec3.norm(w_v)])
