"""Stretch and shear condition functions of one triangle (thesis §3.1, B&W 1998 §4.2–4.3).

With the world positions x_0, x_1, x_2 and rest (u,v) edge vectors, B&W eq. (9) gives

    [Δx_1  Δx_2] = [w_u  w_v] [[Δu_1, Δu_2], [Δv_1, Δv_2]]

so ``[w_u w_v] = [Δx_1 Δx_2] · D⁻¹`` with D the (u,v) edge matrix (``Mesh.tri_duv_inv``).

Thesis §3.1 replaces B&W's area factor ``a`` by ``√a`` so that E = k/2·CᵀC is
proportional to area and the parameters do not depend on the tessellation:

    C_stretch = √a · (‖w_u‖ − b_u, ‖w_v‖ − b_v)
    C_shear   = √a · w_uᵀ w_v

``area_scaling="baraff_witkin"`` keeps the original factor ``a`` for comparison.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

AREA_SCALINGS = ("sqrt", "baraff_witkin")


def area_factor(area: Float[Array, "..."], area_scaling: str) -> Float[Array, "..."]:
    """The factor multiplying the stretch/shear conditions: √a (thesis) or a (B&W)."""
    if area_scaling == "sqrt":
        return jnp.sqrt(area)
    if area_scaling == "baraff_witkin":
        return area
    raise ValueError(f"area_scaling must be one of {AREA_SCALINGS}, got {area_scaling!r}")


def deformation(x_tri: Float[Array, "3 3"], duv_inv: Float[Array, "2 2"]):
    """``(w_u, w_v)``, each ``(3,)``: the columns of [Δx_1 Δx_2]·D⁻¹ (dimensionless)."""
    dx = jnp.stack([x_tri[1] - x_tri[0], x_tri[2] - x_tri[0]], axis=-1)  # (3, 2)
    w = dx @ duv_inv
    return w[:, 0], w[:, 1]


def stretch_condition(x_tri, duv_inv, area, b_u, b_v, area_scaling: str = "sqrt"):
    """``(2,)`` stretch condition C = s(a)·(‖w_u‖ − b_u, ‖w_v‖ − b_v), units m (√a) or m²."""
    w_u, w_v = deformation(x_tri, duv_inv)
    s = area_factor(area, area_scaling)
    return s * jnp.stack([jnp.linalg.norm(w_u) - b_u, jnp.linalg.norm(w_v) - b_v])


def shear_condition(x_tri, duv_inv, area, area_scaling: str = "sqrt"):
    """``(1,)`` shear condition C = s(a)·w_uᵀw_v."""
    w_u, w_v = deformation(x_tri, duv_inv)
    return area_factor(area, area_scaling) * jnp.dot(w_u, w_v)[None]


def stretch_magnitudes(x_tri, duv_inv):
    """``(2,)`` ‖w_u‖, ‖w_v‖: the stretch along u and v (1 = rest length)."""
    w_u, w_v = deformation(x_tri, duv_inv)
    return jnp.stack([jnp.linalg.norm(w_u), jnp.linalg.norm(w_v)])
