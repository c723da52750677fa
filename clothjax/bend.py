"""Bend condition of one pair of adjacent triangles (thesis §3.1, B&W 1998 §4.4).

For the quad ``(e0, e1, p0, p1)`` (shared edge e0→e1; triangle (e0, e1, p0) and
triangle (e1, e0, p1), both counter-clockwise in (u,v)), with edge e = x_e1 − x_e0 and
unnormalised normals

    n_0 = e × (x_p0 − x_e0),     n_1 = (x_p1 − x_e0) × e,

the dihedral angle is θ = atan2(sin θ, cos θ) with sin θ = (n̂_0 × n̂_1)·ê and
cos θ = n̂_0·n̂_1 (B&W §4.4). Since atan2 is unchanged by a common positive scale,
θ = atan2((n_0 × n_1)·e, ‖e‖·n_0·n_1), which avoids normalising the normals and
is smooth wherever the triangles are not degenerate. C = θ is independent of area
(B&W's argument, kept by the thesis); E = k_b/2·θ². The rest angle is 0 (flat).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def dihedral_angle(x_quad: Float[Array, "4 3"]) -> Float[Array, ""]:
    """Signed dihedral angle θ (radians) across the shared edge of a bend quad."""
    x_e0, x_e1, x_p0, x_p1 = x_quad
    e = x_e1 - x_e0
    n0 = jnp.cross(e, x_p0 - x_e0)
    n1 = jnp.cross(x_p1 - x_e0, e)
    sin_term = jnp.dot(jnp.cross(n0, n1), e)
    cos_term = jnp.linalg.norm(e) * jnp.dot(n0, n1)
    return jnp.arctan2(sin_term, cos_term)


def bend_condition(x_quad: Float[Array, "4 3"]) -> Float[Array, "1"]:
    """``(1,)`` bend condition C = θ (radians)."""
    return dihedral_angle(x_quad)[None]
