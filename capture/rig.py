"""Camera rig: intrinsics, distortion and extrinsics of two or three calibrated cameras.

Two file formats are read by :func:`load_rig`:

1. **Our YAML** (written by :func:`save_rig`)::

       cameras:
         - name: cam0               # cameras[0] is the reference camera
           image_size: [1024, 768]  # (width, height) pixels
           K: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
           dist: [k1, k2, p1, p2, k3]   # OpenCV order; 4 values allowed (k3 = 0)
           R: [[...], [...], [...]]     # world -> camera rotation
           t: [tx, ty, tz]              # world -> camera translation, metres
         - name: cam1               # cameras[1] is its stereo partner
           ...

2. **OpenCV FileStorage YAML** as written by ``cv2.FileStorage`` after
   ``cv2.stereoCalibrate`` (first line ``%YAML:1.0``).  Accepted keys:

   * ``K1``/``M1``/``cameraMatrix1``, ``D1``/``distCoeffs1`` -- camera 0 (the world frame);
   * ``K2``/``M2``/``cameraMatrix2``, ``D2``/``distCoeffs2`` -- camera 1;
   * ``R``, ``T`` -- camera 0 -> camera 1 (``X1 = R @ X0 + T``, metres), as stereoCalibrate returns;
   * optional third camera: ``K3``/``M3``, ``D3``, ``R3``, ``T3`` (camera 0 -> camera 2);
   * image size: ``image_size``/``imageSize``/``size`` (``[width, height]``), or
     ``image_width`` + ``image_height``, or ``width`` + ``height``;
   * optional ``names`` is not read; cameras are called ``cam0``, ``cam1``, ``cam2``.

   The entries may be split over several files, merged key by key (OpenCV's stereo calibration
   sample writes ``intrinsics.yml`` with M1, D1, M2, D2 and ``extrinsics.yml`` with R, T, R1,
   ...); a key (or two aliases of one quantity, e.g. K1 and M1) given in two files must have
   the same value there.  Without an image size in any file, ``load_rig``'s ``image_size``
   is used (capture.folder passes the size of the frames).

   Distortion vectors may hold 4, 5, 8, 12 or 14 coefficients; beyond the first five they
   must be zero (this rig model keeps ``k1, k2, p1, p2, k3``).

Every problem (missing key, wrong shape, singular intrinsics, non-rotation ``R``) raises
``ValueError`` naming the file and the key.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from clothjax.errors import FileFormatError, InputError, MissingInput


@dataclass(frozen=True)
class Camera:
    """One calibrated pinhole camera with OpenCV distortion.

    K: (3, 3) intrinsics, pixels.  dist: (5,) (k1, k2, p1, p2, k3).
    R: (3, 3) world -> camera rotation.  t: (3,) world -> camera translation, metres
    (``X_cam = R @ X_world + t``).  image_size: (width, height) pixels.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_size: tuple[int, int]

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera centre in world coordinates, metres."""
        return -self.R.T @ self.t

    def projection(self) -> np.ndarray:
        """(3, 4) pinhole projection matrix K [R | t] (distortion not included)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])


@dataclass(frozen=True)
class Rig:
    """cameras[0] is the reference camera, cameras[1] its stereo partner, cameras[2] optional."""

    cameras: tuple[Camera, ...]

    def camera(self, name: str) -> Camera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"rig has no camera named {name!r}; it has {[c.name for c in self.cameras]}")


# --------------------------------------------------------------------------- validation


def _array(value, shape, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: expected numbers of shape {shape}, got {value!r}") from exc
    if arr.shape != shape:
        if arr.size == int(np.prod(shape)):
            arr = arr.reshape(shape)
        else:
            raise InputError(f"{where}: expected shape {shape}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: contains NaN or infinity")
    return arr


def _dist(value, where: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).ravel()
    if arr.size not in (4, 5, 8, 12, 14):
        raise InputError(f"{where}: expected 4, 5, 8, 12 or 14 distortion coefficients, got {arr.size}")
    if arr.size > 5 and np.any(arr[5:] != 0):
        raise InputError(f"{where}: only (k1, k2, p1, p2, k3) are supported; coefficients beyond the "
                         f"fifth must be zero, got {arr[5:].tolist()}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: contains NaN or infinity")
    out = np.zeros(5)
    out[: min(5, arr.size)] = arr[:5]
    return out


def _check_K(K: np.ndarray, where: str) -> None:
    # A usable pinhole intrinsic matrix is upper triangular with positive focal lengths and
    # last row (0, 0, 1); a zero focal length makes it singular (no inverse projection).
    if abs(np.linalg.det(K)) < 1e-12 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{where}: singular intrinsics (need fx > 0, fy > 0, det K != 0), got {K.tolist()}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0 or K[2, 0] != 0:
        raise InputError(f"{where}: intrinsics must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]], "
                         f"got {K.tolist()}")


def _check_R(R: np.ndarray, where: str) -> None:
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise InputError(f"{where}: not a rotation matrix (need R R^T = I, det R = +1)")


def _size(value, where: str) -> tuple[int, int]:
    arr = np.asarray(value).ravel()
    if arr.size != 2 or not np.all(arr > 0) or not np.all(arr == np.round(arr)):
        raise InputError(f"{where}: expected [width, height] positive integers, got {value!r}")
    return int(arr[0]), int(arr[1])


def make_camera(name, K, dist, R, t, image_size, where: str = "camera") -> Camera:
    """Build a validated :class:`Camera`; ``where`` prefixes error messages (file and key)."""
    K = _array(K, (3, 3), f"{where}.K")
    _check_K(K, f"{where}.K")
    R = _array(R, (3, 3), f"{where}.R")
    _check_R(R, f"{where}.R")
    return Camera(name=str(name), K=K, dist=_dist(dist, f"{where}.dist"), R=R,
                  t=_array(t, (3,), f"{where}.t"), image_size=_size(image_size, f"{where}.image_size"))


# --------------------------------------------------------------------------- our YAML


def _rig_from_ours(where: str, data) -> Rig:
    if not isinstance(data, dict) or "cameras" not in data:
        raise InputError(f"{where}: expected a mapping with key 'cameras' (our rig YAML) or an OpenCV "
                         f"FileStorage file starting with '%YAML:1.0'")
    entries = data["cameras"]
    if not isinstance(entries, list) or len(entries) < 2:
        raise InputError(f"{where}: key 'cameras' must list at least two cameras (reference and partner)")
    cams = []
    for i, entry in enumerate(entries):
        at = f"{where}: cameras[{i}]"
        if not isinstance(entry, dict):
            raise InputError(f"{at}: expected a mapping")
        for key in ("K", "R", "t", "image_size"):
            if key not in entry:
                raise InputError(f"{at}: missing key '{key}'")
        cams.append(make_camera(entry.get("name", f"cam{i}"), entry["K"], entry.get("dist", [0] * 5),
                                entry["R"], entry["t"], entry["image_size"], at))
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        raise InputError(f"{where}: camera names must be unique, got {names}")
    return Rig(tuple(cams))


def save_rig(rig: Rig, path) -> None:
    """Write ``rig`` as our YAML (atomically)."""
    data = {"cameras": [{"name": c.name, "image_size": list(c.image_size), "K": c.K.tolist(),
                         "dist": c.dist.tolist(), "R": c.R.tolist(), "t": c.t.tolist()}
                        for c in rig.cameras]}
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        yaml.safe_dump(data, fh, sort_keys=False)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- OpenCV FileStorage


_UNREADABLE = object()   # a FileStorage entry that is neither a number, a sequence nor a matrix


def _read_opencv(path: Path) -> dict:
    """Top-level entries of a FileStorage file: key -> float ndarray (number, sequence, matrix),
    str, or _UNREADABLE (other maps); ValueError naming the file if OpenCV cannot parse it."""
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise FileFormatError(f"{path}: OpenCV could not parse this FileStorage file ({exc})") from exc
    if not fs.isOpened():
        raise FileFormatError(f"{path}: OpenCV could not open this FileStorage file")
    out = {}
    try:
        for name in fs.root().keys():
            node = fs.getNode(name)
            if node.isString():
                out[name] = node.string()
            elif node.isSeq():
                out[name] = np.array([node.at(i).real() for i in range(node.size())])
            elif node.isReal() or node.isInt():
                out[name] = np.array(node.real())
            else:
                mat = node.mat() if node.isMap() else None
                out[name] = _UNREADABLE if mat is None else np.asarray(mat, dtype=np.float64)
    finally:
        fs.release()
    return out


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        return a.shape == b.shape and bool(np.all(a == b))
    return type(a) is type(b) and a == b


class _Entries:
    """Merged top-level entries of one or more rig files, remembering which file gave each key."""

    def __init__(self, parts: list[tuple[Path, dict]]):
        self.files = [p for p, _ in parts]
        self.values: dict = {}
        self.source: dict = {}
        for path, entries in parts:
            for key, val in entries.items():
                if key in self.values and not _same(self.values[key], val):
                    raise InputError(f"{path}: key '{key}' conflicts with the '{key}' of "
                                     f"{self.source[key]} (rig files are merged key by key; a key "
                                     f"given twice must have the same value)")
                self.values.setdefault(key, val)
                self.source.setdefault(key, path)

    @property
    def label(self) -> str:
        return str(self.files[0]) if len(self.files) == 1 else " + ".join(map(str, self.files))

    def get(self, names: tuple[str, ...], required: bool = True):
        """(key, float array) of the present alias among ``names``, or (None, None)."""
        present = sorted((n for n in names if n in self.values),
                         key=lambda n: self.files.index(self.source[n]))
        for other in present[1:]:
            if not _same(self.values[present[0]], self.values[other]):
                raise InputError(f"{self.source[other]}: key '{other}' conflicts with '{present[0]}' "
                                 f"of {self.source[present[0]]} (both give the same quantity)")
        if not present:
            if required:
                raise InputError(f"{self.label}: missing key {' / '.join(repr(n) for n in names)}")
            return None, None
        name, val = present[0], self.values[present[0]]
        if not isinstance(val, np.ndarray):
            raise InputError(f"{self.source[name]}: key '{name}' is not a matrix or number")
        return name, val

    def where(self, key) -> str:
        return str(self.source.get(key, self.label))


def _rig_from_opencv(e: _Entries, image_size) -> Rig:
    key, size = e.get(("image_size", "imageSize", "size"), required=False)
    if size is None:
        for wk, hk in (("image_width", "image_height"), ("width", "height")):
            _, w = e.get((wk,), required=False)
            _, h = e.get((hk,), required=False)
            if w is not None and h is not None:
                size, key = [float(w), float(h)], wk
                break
    if size is not None:
        image_size = _size(size, f"{e.where(key)}: key '{key}'")
    elif image_size is None:
        raise InputError(f"{e.label}: missing image size (key 'image_size' = [width, height], or "
                         f"'image_width' and 'image_height')")
    else:
        image_size = _size(image_size, "image_size (from the frames)")
    cams = []
    for i, suffix in enumerate(("1", "2", "3")):
        kname, K = e.get((f"K{suffix}", f"M{suffix}", f"cameraMatrix{suffix}"), required=i < 2)
        if K is None:
            break
        dname, D = e.get((f"D{suffix}", f"distCoeffs{suffix}"), required=False)
        if i == 0:
            R, t = np.eye(3), np.zeros(3)
            rname = tname = "(identity: camera 0 is the world frame)"
        else:
            rname, R = e.get(("R",) if i == 1 else ("R3", "R13"))
            tname, t = e.get(("T",) if i == 1 else ("T3", "T13"))
        where = f"{e.where(kname)}: camera {i} (keys {kname}, {dname}, {rname}, {tname})"
        cams.append(make_camera(f"cam{i}", K, np.zeros(5) if D is None else D, R, t, image_size, where))
    return Rig(tuple(cams))


def _is_opencv(path: Path, text: str) -> bool:
    return text.lstrip().startswith("%YAML") or "!!opencv-matrix" in text or path.suffix.lower() == ".xml"


def _read_entries(path: Path) -> tuple[str, dict]:
    if not path.is_file():
        raise MissingInput(f"rig file not found: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{path}: cannot read rig file as text ({exc})") from exc
    if _is_opencv(path, text):
        return "opencv", _read_opencv(path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise FileFormatError(f"{path}: not valid YAML ({exc})") from exc
    return "ours", data


def load_rig(path, *, image_size=None) -> Rig:
    """Read a rig: one file, or a list of files merged key by key (see module doc).

    path: our YAML or an OpenCV FileStorage file, or a sequence of FileStorage files (e.g. the
    ``intrinsics.yml`` + ``extrinsics.yml`` of OpenCV's stereo calibration sample); a key in two
    files must have the same value there.  image_size: (width, height) used when OpenCV files
    give none (capture.folder passes the frames' size); our YAML always gives its own.
    Raises FileNotFoundError if a file is missing, ValueError naming the file and key for bad
    content or conflicting keys.
    """
    paths = [Path(path)] if isinstance(path, (str, os.PathLike)) else [Path(p) for p in path]
    if not paths:
        raise InputError("rig: expected a rig file or a non-empty list of rig files")
    parts = [(p, *_read_entries(p)) for p in paths]
    ours = [p for p, kind, _ in parts if kind == "ours"]
    if ours:
        if len(parts) > 1:
            raise InputError(f"{ours[0]}: our rig YAML holds a whole rig and cannot be merged with "
                             f"other files; list only OpenCV FileStorage files")
        return _rig_from_ours(str(ours[0]), parts[0][2])
    return _rig_from_opencv(_Entries([(p, d) for p, _, d in parts]), image_size)
