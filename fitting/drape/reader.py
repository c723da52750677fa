"""Read a drape: an OBJ of the draped specimen whose ``vt`` lines are its flat (u,v), in metres.

The dataset's form (its README): ``v`` lines are the drape's 3D positions (z up, the support
disc's top at z = 0), ``vt`` lines the flat specimen's coordinates, and ``f`` lines triangles.
Its files are off by one: the first ``vt`` line is a dummy ``0 0`` and vertex i's own (u,v) is
``vt[i + 1]`` (0-based), whatever the ``f`` lines say. ``vt_offset="auto"`` takes 1 when there is
one more ``vt`` than ``v`` line and the first is (0, 0), 0 when the counts are equal, and checks
the reading against the geometry: the median ratio of 3D to flat edge length of a drape is near 1
(0.99–1.00 on the dataset read right, 0.40 read the standard way).

Failures raise :class:`~clothjax.errors.FileFormatError` naming the file: no ``v``/``vt``/``f``
lines, counts that do not pair vertices with (u,v), a mesh that is not a disc (one boundary loop,
Euler characteristic 1, boundary at one (u,v) radius), or (u,v) inconsistent with the geometry.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from clothjax.errors import FileFormatError, InputError

from .specimen import boundary_loop


class Drape(NamedTuple):
    """One measured drape.

    name: the file's stem. x: ``(n_vert, 3)`` positions, m. uv: ``(n_vert, 2)`` flat (u,v), m.
    faces: ``(n_tri, 3)`` 0-based vertex indices. hem: the boundary loop's vertices, in order.
    radius: the specimen's (u,v) radius, m (the hem's mean). edge_ratio: median 3D/flat edge length.
    """

    name: str
    x: np.ndarray
    uv: np.ndarray
    faces: np.ndarray
    hem: np.ndarray
    radius: float
    edge_ratio: float


def _parse(path: Path):
    v, vt, f = [], [], []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{path}: cannot be read as a text OBJ ({exc})") from None
    for k, line in enumerate(text.splitlines(), 1):
        s = line.split()
        if not s:
            continue
        try:
            if s[0] == "v":
                v.append([float(a) for a in s[1:4]])
            elif s[0] == "vt":
                vt.append([float(a) for a in s[1:3]])
            elif s[0] == "f":
                if len(s) != 4:
                    raise FileFormatError(f"{path}:{k}: only triangles are supported, got a face of {len(s) - 1}")
                f.append([int(a.split("/")[0]) for a in s[1:4]])
        except ValueError:
            raise FileFormatError(f"{path}:{k}: cannot parse {line.strip()!r}") from None
    return np.asarray(v, float), np.asarray(vt, float), np.asarray(f, int)


def edge_ratio(x, uv, faces) -> float:
    """Median ratio of 3D to flat (u,v) edge length over the triangles' edges."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    l3 = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    l2 = np.linalg.norm(uv[e[:, 0]] - uv[e[:, 1]], axis=1)
    return float(np.median(l3 / np.maximum(l2, 1e-300)))


def read_drape(path, vt_offset="auto") -> Drape:
    """Read the drape OBJ at ``path`` (module docstring); ``vt_offset``: ``"auto"``, 0 or 1."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"{path}: no such drape file")
    v, vt, f = _parse(path)
    if len(v) == 0 or len(f) == 0:
        raise FileFormatError(f"{path}: no vertices (v) or no faces (f)")
    if len(vt) == 0:
        raise FileFormatError(f"{path}: no texture coordinates (vt): a drape needs the flat specimen's "
                              "(u,v) in metres as its rest shape")
    if v.shape[1] != 3 or vt.shape[1] != 2:
        raise FileFormatError(f"{path}: v lines need 3 numbers and vt lines 2")
    n = len(v)
    if vt_offset == "auto":
        if len(vt) == n + 1 and np.all(vt[0] == 0.0):
            off = 1
        elif len(vt) == n:
            off = 0
        else:
            raise FileFormatError(f"{path}: {len(vt)} vt lines for {n} vertices; expected {n} (one per "
                                  f"vertex) or {n + 1} (the dataset's leading dummy 0 0)")
    elif vt_offset in (0, 1):
        off = int(vt_offset)
        if len(vt) != n + off:
            raise FileFormatError(f"{path}: vt_offset {off} needs {n + off} vt lines for {n} vertices, got {len(vt)}")
    else:
        raise InputError(f"vt_offset must be 'auto', 0 or 1, got {vt_offset!r}")
    uv = vt[off:off + n]
    faces = f - 1
    if faces.min() < 0 or faces.max() >= n:
        raise FileFormatError(f"{path}: faces index vertices outside 1..{n}")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(uv))):
        raise FileFormatError(f"{path}: non-finite coordinates")
    try:
        hem = boundary_loop(faces, n)
    except InputError as exc:
        raise FileFormatError(f"{path}: {exc}") from None
    r_hem = np.hypot(*uv[hem].T)
    radius = float(r_hem.mean())
    if radius <= 0 or r_hem.std() > 0.02 * radius:
        raise FileFormatError(f"{path}: the boundary's (u,v) radius is {r_hem.min():.4g}..{r_hem.max():.4g} m; "
                              "a drape specimen is a disc with its boundary at one radius")
    ratio = edge_ratio(v, uv, faces)
    if not 0.8 < ratio < 1.25:
        raise FileFormatError(f"{path}: the median ratio of 3D to flat edge length is {ratio:.3f}, not near 1: "
                              f"the vt lines (read with offset {off}) are not this drape's (u,v)")
    return Drape(name=path.stem, x=v, uv=uv, faces=faces, hem=hem, radius=radius, edge_ratio=ratio)
