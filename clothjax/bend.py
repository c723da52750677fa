"""Bend condition of pairs of adjacent triangles (thesis §3.1, B&W 1998 §4.4).

For the quad ``(e0, e1, p0, p1)`` (shared edge e0→e1; triangle (e0, e1, p0) and
triangle (e1, e0, p1), both counter-clockwise in (u,v)), with edge e = x_e1 − x_e0 and
unnormalised normals

    n_0 = e × (x_p0 − x_e0),     n_1 = (x_p1 − x_e0) × e,

the dihedral angle is θ = atan2(sin θ, cos θ) with sin θ = (n̂_0 × n̂_1)·ê and
cos θ = n̂_0·n̂_1 (B&W §4.4). Since atan2 is unchanged by a common positive scale,
θ = atan2((n_0 × n_1)·e, ‖e‖·n_0·n_1), which avoids normalising the normals and
is smooth wherever the triangles are not degenerate. C = θ is independent of area
(B&W's argument, kept by the thesis); E = k_b/2·θ². The rest angle is 0 (flat).

Positions are ``(4 vertices, 3, *batch)`` arrays; everything is element-wise.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import vec3


def dihedral_angle(X):
    """Signed dihedral angle θ (radians) across the shared edge of each bend quad."""
    X0, X1, X2, X3 = vec3.parts(X)
    e = X1 - X0
    n0 = vec3.cross(e, X2 - X0)
    n1 = vec3.cross(X3 - X0, e)
    return jnp.arctan2(vec3.dot(vec3.cross(n0, n1), e), vec3.norm(e) * vec3.dot(n0, n1))
