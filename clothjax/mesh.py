"""Triangle meshes with a (u,v) rest layout, and the per-mesh precomputation.

The rest state of the cloth is its (u,v) layout, as in Baraff & Witkin (1998) §4.1:
each triangle carries the 2x2 matrix of its (u,v) edge vectors, whose inverse maps
world-space edge vectors to the deformation gradient columns w_u, w_v.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int


class Mesh(eqx.Module):
    """Topology and rest geometry of a cloth mesh (constant during a rollout).

    Attributes:
        faces: ``(n_tri, 3)`` int vertex indices, counter-clockwise in (u,v).
        uv: ``(n_vert, 2)`` rest (u,v) coordinates, metres on the flat cloth.
        x_rest: ``(n_vert, 3)`` a reference 3D placement, metres (used as the default
            initial state; for a grid it is the flat sheet in z = 0).
        tri_area: ``(n_tri,)`` rest (u,v) area a of each triangle, m².
        tri_duv_inv: ``(n_tri, 2, 2)`` inverse of ``[[du1, du2], [dv1, dv2]]``, 1/m.
        vertex_area: ``(n_vert,)`` lumped area, Σ a/3 over incident triangles, m².
        bend_quads: ``(n_edge, 4)`` int ``(e0, e1, p0, p1)``: the shared interior edge
            (e0, e1) and the opposite vertices p0 (of the triangle where e0→e1 is
            counter-clockwise) and p1.
        bend_tris: ``(n_edge, 2)`` int, the two triangles of each bend quad.
    """

    faces: Int[Array, "n_tri 3"]
    uv: Float[Array, "n_vert 2"]
    x_rest: Float[Array, "n_vert 3"]
    tri_area: Float[Array, " n_tri"]
    tri_duv_inv: Float[Array, "n_tri 2 2"]
    vertex_area: Float[Array, " n_vert"]
    bend_quads: Int[Array, "n_edge 4"]
    bend_tris: Int[Array, "n_edge 2"]

    @property
    def n_vertices(self) -> int:
        return self.uv.shape[0]

    @property
    def n_triangles(self) -> int:
        return self.faces.shape[0]


def _bend_topology(faces: np.ndarray, n_vert: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Adjacent-triangle pairs across interior edges; rejects non-manifold edges."""
    owners: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for t, (a, b, c) in enumerate(faces):
        for (i, j, k) in ((a, b, c), (b, c, a), (c, a, b)):
            key = (min(i, j), max(i, j))
            owners.setdefault(key, []).append((t, k))
    quads, tris = [], []
    for (i, j), own in owners.items():
        if len(own) > 2:
            raise ValueError(
                f"{name}: non-manifold edge ({i}, {j}) is shared by triangles "
                f"{[t for t, _ in own]}; every edge may belong to at most two triangles")
        if len(own) == 2:
            (t0, k0), (t1, k1) = own
            # Orient so that e0 -> e1 runs counter-clockwise in triangle t0.
            f0 = list(faces[t0])
            pos = f0.index(i)
            e0, e1 = (i, j) if f0[(pos + 1) % 3] == j else (j, i)
            quads.append((e0, e1, k0, k1))
            tris.append((t0, t1))
    quads_a = np.asarray(quads, dtype=np.int32).reshape(-1, 4)
    tris_a = np.asarray(tris, dtype=np.int32).reshape(-1, 2)
    return quads_a, tris_a


def mesh_from_arrays(uv, faces, *, x_rest=None, name: str = "mesh") -> Mesh:
    """Build a :class:`Mesh` from per-vertex (u,v) and triangles.

    Args:
        uv: ``(n_vert, 2)`` rest coordinates, metres.
        faces: ``(n_tri, 3)`` vertex indices.
        x_rest: optional ``(n_vert, 3)`` placement, metres; defaults to ``(u, v, 0)``.
        name: used in error messages (e.g. the OBJ file name).

    Raises:
        ValueError: bad shapes, out-of-range indices, a degenerate triangle (zero
            (u,v) area, with its index), or a non-manifold edge.
    """
    uv = np.asarray(uv, dtype=np.float64)
    faces = np.asarray(faces)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"{name}: uv must have shape (n_vertices, 2), got {uv.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise ValueError(f"{name}: faces must have shape (n_triangles, 3), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{name}: faces must be integer vertex indices, got dtype {faces.dtype}")
    if not np.all(np.isfinite(uv)):
        raise ValueError(f"{name}: uv contains non-finite values")
    n = uv.shape[0]
    if faces.min() < 0 or faces.max() >= n:
        raise ValueError(f"{name}: faces index vertices outside [0, {n})")
    if x_rest is None:
        x_rest = np.concatenate([uv, np.zeros((n, 1))], axis=1)
    x_rest = np.asarray(x_rest, dtype=np.float64)
    if x_rest.shape != (n, 3):
        raise ValueError(f"{name}: x_rest must have shape ({n}, 3), got {x_rest.shape}")

    # D = [[du1, du2], [dv1, dv2]] with du_k = u_k - u_0 (B&W §4.1).
    d1 = uv[faces[:, 1]] - uv[faces[:, 0]]
    d2 = uv[faces[:, 2]] - uv[faces[:, 0]]
    D = np.stack([d1, d2], axis=-1)  # (T, 2 rows (u,v), 2 cols (edge1, edge2))
    det = D[:, 0, 0] * D[:, 1, 1] - D[:, 0, 1] * D[:, 1, 0]
    scale = np.maximum(np.max(np.abs(uv)), 1.0)
    bad = np.flatnonzero(np.abs(det) <= 1e-14 * scale**2)
    if bad.size:
        raise ValueError(
            f"{name}: triangle {int(bad[0])} (vertices {faces[bad[0]].tolist()}) is degenerate: "
            f"zero (u,v) area ({bad.size} degenerate triangle(s) in total)")
    # Orient every triangle counter-clockwise in (u,v) so areas and normals agree.
    flip = det < 0
    if np.any(flip):
        faces = faces.copy()
        faces[flip] = faces[flip][:, [0, 2, 1]]
        d1 = uv[faces[:, 1]] - uv[faces[:, 0]]
        d2 = uv[faces[:, 2]] - uv[faces[:, 0]]
        D = np.stack([d1, d2], axis=-1)
        det = np.abs(det)
    area = 0.5 * det
    Dinv = np.linalg.inv(D)
    vertex_area = np.zeros(n)
    np.add.at(vertex_area, faces.reshape(-1), np.repeat(area / 3.0, 3))
    if np.any(vertex_area <= 0):
        raise ValueError(f"{name}: vertex {int(np.flatnonzero(vertex_area <= 0)[0])} "
                         "belongs to no triangle")
    quads, tris = _bend_topology(faces, n, name)
    return Mesh(
        faces=jnp.asarray(faces, dtype=jnp.int32),
        uv=jnp.asarray(uv),
        x_rest=jnp.asarray(x_rest),
        tri_area=jnp.asarray(area),
        tri_duv_inv=jnp.asarray(Dinv),
        vertex_area=jnp.asarray(vertex_area),
        bend_quads=jnp.asarray(quads),
        bend_tris=jnp.asarray(tris),
    )


def grid_faces(nx: int, ny: int) -> np.ndarray:
    """Faces of an nx × ny grid of square patches, each split along the same diagonal."""
    idx = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
    a = idx[:-1, :-1].ravel()
    b = idx[:-1, 1:].ravel()
    c = idx[1:, 1:].ravel()
    d = idx[1:, :-1].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)


def grid_mesh(nx: int, ny: int, width: float = 1.0, height: float = 1.0) -> Mesh:
    """A flat ``width × height`` metre sheet of ``nx × ny`` square patches.

    Vertex ``j*(nx+1) + i`` sits at ``(u, v) = (i·width/nx, j·height/ny)`` and at
    ``x = (u, v, 0)``. Each patch is split into two triangles along the same diagonal.
    """
    for key, val in (("nx", nx), ("ny", ny)):
        if int(val) != val or val < 1:
            raise ValueError(f"grid_mesh: {key} must be a positive integer, got {val!r}")
    for key, val in (("width", width), ("height", height)):
        if not np.isfinite(val) or val <= 0:
            raise ValueError(f"grid_mesh: {key} must be a positive length in metres, got {val!r}")
    u, v = np.meshgrid(np.linspace(0.0, width, nx + 1), np.linspace(0.0, height, ny + 1))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    return mesh_from_arrays(uv, grid_faces(int(nx), int(ny)), name=f"grid_mesh({nx}, {ny})")


def refine_1to4(mesh: Mesh, x=None) -> tuple[Mesh, np.ndarray]:
    """Standard 1-to-4 split of every triangle at its edge midpoints.

    Returns the refined mesh and the refined positions of ``x`` (``(n_vert, 3)``,
    defaults to ``mesh.x_rest``), with midpoints placed at the average of their ends
    (so a uniformly deformed sheet stays uniformly deformed).
    """
    faces = np.asarray(mesh.faces)
    uv = np.asarray(mesh.uv)
    x = np.asarray(mesh.x_rest if x is None else x)
    n = uv.shape[0]
    mid: dict[tuple[int, int], int] = {}
    new_uv, new_x = [uv], [x]

    def midpoint(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in mid:
            mid[key] = n + len(mid)
            new_uv.append(0.5 * (uv[i] + uv[j])[None])
            new_x.append(0.5 * (x[i] + x[j])[None])
        return mid[key]

    out = []
    for a, b, c in faces:
        ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
        out += [(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)]
    uv2 = np.concatenate(new_uv)
    x2 = np.concatenate(new_x)
    return mesh_from_arrays(uv2, np.asarray(out), x_rest=x2, name="refine_1to4"), x2


def load_obj_mesh(path) -> Mesh:
    """Load a triangle mesh with per-vertex texture coordinates from an OBJ file.

    The ``vt`` coordinates (in metres) are the (u,v) rest layout; the ``v`` positions
    become ``x_rest``. Faces must reference one ``vt`` per vertex. Raises ``MissingInput`` or
    ``FileFormatError`` (clothjax.errors) naming the file, and its line where there is one.
    """
    from .errors import FileFormatError
    from .export import read_obj

    x, faces, uv = read_obj(path)
    if uv is None:
        raise FileFormatError(f"{path}: the OBJ has no texture coordinates (vt); clothjax needs "
                              "per-vertex (u,v) in metres as the rest state")
    if len(faces) == 0:
        raise FileFormatError(f"{path}: no faces ('f' lines); expected a triangle mesh")
    unused = np.flatnonzero(~np.all(np.isfinite(uv), axis=1))
    if unused.size:
        raise FileFormatError(f"{path}: vertex {int(unused[0]) + 1} ({unused.size} in all) is used by no face, "
                              f"so it has no (u,v); expected every 'v' in a face")
    try:
        return mesh_from_arrays(uv, faces, x_rest=x, name=str(path))
    except ValueError as exc:          # degenerate triangles and the like, named by mesh_from_arrays
        raise FileFormatError(str(exc)) from exc
