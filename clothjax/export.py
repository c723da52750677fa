"""Writing simulation results to disk: NPZ archives and triangle meshes (OBJ, PLY).

Every writer is atomic: it writes a temporary file in the destination folder and
then ``os.replace``-s it onto the final name, so a crash never leaves a half-written
file under the real name. Parent folders are created as needed.

Conventions (shared with the simulator):

* ``x``: (n, 3) float vertex positions, metres.
* ``faces``: (F, 3) integer triangle vertex indices, 0-based.
* ``uv``: (n, 2) float per-vertex surface coordinates (one (u, v) per vertex, so a
  texture seam must be represented by distinct vertices).

Inputs may be numpy or jax arrays; they are converted with ``np.asarray``.

OBJ is written and read here rather than through meshio because meshio neither
writes ``f a/a b/b c/c`` texture references nor reports seams when reading;
PLY is written through meshio.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .atomic import atomic_output
from .errors import FileFormatError, MissingInput

log = logging.getLogger(__name__)

__all__ = [
    "atomic_output",
    "save_npz",
    "write_obj",
    "write_ply",
    "export_frames",
    "read_obj",
]


def _positions(x, name: str = "x") -> np.ndarray:
    """(n, 3) finite float64 array from ``x``, or ValueError naming ``name``."""
    a = np.asarray(x)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(f"{name}: expected shape (n, 3) with n >= 1 vertex positions in metres, got {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
        raise ValueError(f"{name}: expected real numbers, got dtype {a.dtype}")
    a = a.astype(np.float64)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise ValueError(f"{name}: {int(bad.sum())} vertex positions are not finite (first at row {int(np.argmax(bad))})")
    return a


def _faces(faces, n: int, name: str = "faces") -> np.ndarray:
    """(F, 3) int64 triangle indices in [0, n), or ValueError naming ``name``."""
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (F, 3) of 0-based vertex indices, got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name}: expected an integer array, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= n):
        raise ValueError(f"{name}: indices must lie in [0, {n}) for {n} vertices, got range [{f.min()}, {f.max()}]")
    return f


def _uv(uv, n: int, name: str = "uv") -> np.ndarray:
    """(n, 2) finite float64 per-vertex surface coordinates, or ValueError naming ``name``."""
    a = np.asarray(uv)
    if a.shape != (n, 2):
        raise ValueError(f"{name}: expected shape ({n}, 2) (one (u, v) per vertex), got {a.shape}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains non-finite values")
    return a


def _vertex_colors(c, n: int) -> np.ndarray:
    """(n, 3) uint8 RGB from uint8 input or floats in [0, 1]."""
    a = np.asarray(c)
    if a.shape != (n, 3):
        raise ValueError(f"vertex_colors: expected shape ({n}, 3) RGB per vertex, got {a.shape}")
    if a.dtype == np.uint8:
        return a
    a = a.astype(np.float64)
    if not np.isfinite(a).all() or a.min() < 0.0 or a.max() > 1.0:
        raise ValueError("vertex_colors: float colours must be finite and lie in [0, 1] (or pass uint8 0..255)")
    return np.round(a * 255.0).astype(np.uint8)


def save_npz(path: str | os.PathLike, **arrays) -> Path:
    """Write ``arrays`` (name -> array) to an uncompressed ``.npz`` archive atomically.

    Object arrays are refused (they would need pickle to load). Returns the path.
    """
    if not arrays:
        raise ValueError(f"save_npz({path}): no arrays given")
    data = {}
    for key, value in arrays.items():
        a = np.asarray(value)
        if a.dtype == object:
            raise ValueError(f"save_npz({path}): array {key!r} has dtype object; pass numeric or string arrays")
        data[key] = a
    path = Path(path)
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh:  # a file object stops np.savez from appending ".npz"
            np.savez(fh, **data)
    return path


def write_obj(path: str | os.PathLike, x, faces, *, uv=None) -> Path:
    """Write a triangle mesh as Wavefront OBJ, atomically.

    x: (n, 3) float, metres. faces: (F, 3) int, 0-based. uv: optional (n, 2) float
    per-vertex texture coordinates, written as ``vt`` lines in vertex order with
    faces ``f a/a b/b c/c``. Coordinates use 17 significant digits, so
    ``read_obj`` returns exactly the float64 values written.
    """
    x = _positions(x)
    n = x.shape[0]
    f = _faces(faces, n)
    uvs = None if uv is None else _uv(uv, n)
    path = Path(path)
    lines = [f"# clothjax mesh: {n} vertices, {f.shape[0]} triangles, metres"]
    lines += [f"v {a!r} {b!r} {c!r}" for a, b, c in x.tolist()]
    f1 = (f + 1).tolist()  # OBJ indices are 1-based
    if uvs is None:
        lines += [f"f {a} {b} {c}" for a, b, c in f1]
    else:
        lines += [f"vt {a!r} {b!r}" for a, b in uvs.tolist()]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in f1]
    with atomic_output(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path


def write_ply(path: str | os.PathLike, x, faces, *, vertex_colors=None) -> Path:
    """Write a triangle mesh as ASCII PLY (via meshio), atomically.

    x: (n, 3) float, metres. faces: (F, 3) int, 0-based. vertex_colors: optional
    (n, 3) RGB, uint8 0..255 or float in [0, 1], written as uchar ``red green blue``
    vertex properties.
    """
    import meshio

    x = _positions(x)
    n = x.shape[0]
    f = _faces(faces, n).astype(np.int32)  # PLY has no 64-bit integer list type
    point_data = {}
    if vertex_colors is not None:
        c = _vertex_colors(vertex_colors, n)
        point_data = {"red": c[:, 0].copy(), "green": c[:, 1].copy(), "blue": c[:, 2].copy()}
    mesh = meshio.Mesh(points=x, cells=[("triangle", f)], point_data=point_data)
    path = Path(path)
    with atomic_output(path) as tmp:
        meshio.write(tmp, mesh, file_format="ply", binary=False)
    return path


def export_frames(
    out_dir: str | os.PathLike,
    frames_x,
    faces,
    *,
    uv=None,
    fmt: str = "obj",
    stem: str = "frame",
) -> list[Path]:
    """Write one mesh file per frame: ``out_dir/{stem}_0000.{fmt}``, ...

    frames_x: (T, n, 3) float, metres. faces: (F, 3) int, 0-based (shared by all
    frames). uv: optional (n, 2), only for ``fmt="obj"``. fmt: "obj" or "ply".
    Frame numbers are zero-padded to at least 4 digits. Returns the paths in order.
    """
    if fmt not in ("obj", "ply"):
        raise ValueError(f"fmt: expected 'obj' or 'ply', got {fmt!r}")
    if fmt == "ply" and uv is not None:
        raise ValueError("uv: texture coordinates are only written for fmt='obj'")
    frames = np.asarray(frames_x)
    if frames.ndim != 3 or frames.shape[2] != 3:
        raise ValueError(f"frames_x: expected shape (T, n, 3) positions in metres, got {frames.shape}")
    n_frames = frames.shape[0]
    digits = max(4, len(str(n_frames - 1)))
    writer = write_obj if fmt == "obj" else write_ply
    kwargs = {"uv": uv} if fmt == "obj" else {}
    out_dir = Path(out_dir)
    paths = []
    for i in range(n_frames):
        p = out_dir / f"{stem}_{i:0{digits}d}.{fmt}"
        try:
            writer(p, frames[i], faces, **kwargs)
        except ValueError as err:
            raise ValueError(f"frames_x[{i}]: {err}") from err
        paths.append(p)
        if (i + 1) % 100 == 0 or i + 1 == n_frames:
            log.info("export_frames: wrote %d/%d frames to %s", i + 1, n_frames, out_dir)
    return paths


def _obj_index(token: str, count: int, kind: str, where: str) -> int:
    """0-based index from an OBJ 1-based (or negative, relative) index token."""
    try:
        i = int(token)
    except ValueError:
        raise FileFormatError(f"{where}: {kind} index {token!r} is not an integer") from None
    if i > 0:
        i -= 1
    elif i < 0:
        i += count
    else:
        raise FileFormatError(f"{where}: {kind} index 0 is invalid (OBJ indices start at 1)")
    if not 0 <= i < count:
        raise FileFormatError(f"{where}: {kind} index {token} refers past the {count} {kind}s defined so far")
    return i


def read_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a triangle mesh from a Wavefront OBJ file.

    Returns ``(x, faces, uv)``: x (n, 3) float64 metres; faces (F, 3) int64 0-based;
    uv (n, 2) float64 per-vertex texture coordinates, or None when no face refers
    to a ``vt``. Faces may be ``a``, ``a/t``, ``a/t/n`` or ``a//n``; polygons with
    more than three corners are split into a triangle fan (a quad becomes two
    triangles). Normals, groups, materials and other statements are ignored.
    Vertices referenced by no textured face get NaN uv.

    Raises :class:`~clothjax.errors.MissingInput` (a FileNotFoundError) for a missing file
    and :class:`~clothjax.errors.FileFormatError` (a ValueError, naming file and line) for
    malformed lines, out-of-range indices, faces mixing textured and
    untextured corners, or a vertex given different ``vt`` values by different
    faces (a texture seam: per-vertex uv needs seams split into distinct vertices).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInput(f"{path}: OBJ file not found" if not path.exists() else f"{path}: is a folder, expected an OBJ file")
    verts: list[list[float]] = []
    texcoords: list[list[float]] = []
    tris: list[tuple[int, int, int]] = []
    uv_of: dict[int, tuple[float, float]] = {}
    uv_line: dict[int, int] = {}
    textured: bool | None = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            where = f"{path}:{lineno}"
            parts = raw.split("#", 1)[0].split()
            if not parts:
                continue
            key, args = parts[0], parts[1:]
            if key in ("v", "vt"):
                need = 3 if key == "v" else 2
                if len(args) < need:
                    raise FileFormatError(f"{where}: '{key}' needs at least {need} numbers, got {len(args)}")
                try:
                    vals = [float(a) for a in args[:need]]
                except ValueError:
                    raise FileFormatError(f"{where}: '{key}' has a non-numeric coordinate in {args[:need]}") from None
                if not all(np.isfinite(vals)):
                    raise FileFormatError(f"{where}: '{key}' has a non-finite coordinate {vals}")
                (verts if key == "v" else texcoords).append(vals)
            elif key == "f":
                if len(args) < 3:
                    raise FileFormatError(f"{where}: face needs at least 3 corners, got {len(args)}")
                corners = []
                for corner in args:
                    fields = corner.split("/")
                    if len(fields) > 3 or fields[0] == "":
                        raise FileFormatError(f"{where}: malformed face corner {corner!r}")
                    vi = _obj_index(fields[0], len(verts), "vertex", where)
                    has_vt = len(fields) >= 2 and fields[1] != ""
                    if textured is None:
                        textured = has_vt
                    elif has_vt != textured:
                        raise FileFormatError(
                            f"{where}: face corner {corner!r} {'has' if has_vt else 'lacks'} a texture "
                            f"index unlike earlier faces; all faces must have vt or none"
                        )
                    if has_vt:
                        ti = _obj_index(fields[1], len(texcoords), "texture coordinate", where)
                        t = tuple(texcoords[ti])
                        prev = uv_of.setdefault(vi, t)
                        if prev != t:
                            raise FileFormatError(
                                f"{where}: vertex {vi + 1} has texture coordinate {t} here but {prev} "
                                f"at line {uv_line[vi]}; per-vertex uv is required (seams must be split "
                                f"into distinct vertices)"
                            )
                        uv_line.setdefault(vi, lineno)
                    corners.append(vi)
                for k in range(1, len(corners) - 1):  # triangle fan; a quad gives two triangles
                    tris.append((corners[0], corners[k], corners[k + 1]))
    if not verts:
        raise FileFormatError(f"{path}: no vertices ('v' lines) found")
    x = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    uv = None
    if textured:
        uv = np.full((x.shape[0], 2), np.nan)
        for vi, t in uv_of.items():
            uv[vi] = t
    return x, faces, uv
