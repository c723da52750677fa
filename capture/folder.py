"""Reading and validating a capture folder (layout documented in capture/README.md).

Default layout (every name can be changed by an optional ``capture.yaml``)::

    <folder>/
      rig.yaml                 # our rig YAML or OpenCV FileStorage YAML (capture.rig)
      reference.png            # flat scan of the printed cloth
      reference.yaml           # metres_per_pixel: <float>
      frames/<camera name>/NNN.png   # one image per camera per frame, NNN = frame number
      background/<camera name>.png   # optional, cloth-free image per camera (mask)
      frame_times.txt          # optional, one time in seconds per frame (else fps, else 1 Hz)
      capture.yaml             # optional, overrides the names above

``capture.yaml`` keys (all optional, paths relative to the file's folder)::

    rig: rig.yaml                # or a list merged key by key: [intrinsics.yml, extrinsics.yml]
    reference: reference.png
    metres_per_pixel: 0.000635   # or reference_yaml: reference.yaml
    frames: frames               # folder holding one sub-folder per camera
    background: background       # folder holding <camera name>.png
    frame_times: frame_times.txt # or fps: 10
    stereo:                      # optional disparity search range for capture.run
      min_disparity: 48
      num_disparities: 96        # multiple of 16
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from clothjax.errors import FileFormatError, InputError, MissingInput

from capture.rig import Rig, load_rig

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm")
_NUMBER = re.compile(r"^(\d+)$")


@dataclass(frozen=True)
class CaptureFolder:
    """A validated capture folder.

    frame_numbers: (F,) int frame numbers found (sorted).  frame_paths[camera name][k] is the
    image of frame ``frame_numbers[k]``.  frame_times: (F,) seconds.  background: camera name ->
    path (only cameras that have one).  reference: (Hr, Wr) uint8.
    """

    root: Path
    rig: Rig
    rig_paths: tuple[Path, ...]
    reference_path: Path
    reference: np.ndarray
    metres_per_pixel: float
    frame_numbers: np.ndarray
    frame_paths: dict
    frame_times: np.ndarray
    background: dict
    stereo: dict

    @property
    def n_frames(self) -> int:
        return len(self.frame_numbers)


def read_grey(path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image file as (H, W) uint8 greyscale (colour converted); check (width, height) if given.

    The one reader of the capture's images. Raises :class:`MissingInput` (no such file, or a
    folder) and :class:`FileFormatError` (empty, not decodable, wrong size) naming the file."""
    path = Path(path)
    if not path.is_file():
        raise MissingInput(f"image not found: {path}" if not path.exists() else f"{path}: is a folder, expected an image")
    if path.stat().st_size == 0:
        raise FileFormatError(f"{path}: empty file (0 bytes), expected an image")
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None or img.size == 0:
        raise FileFormatError(f"{path}: unreadable image file (OpenCV could not decode it; truncated or "
                              f"not one of {', '.join(IMAGE_SUFFIXES)}?)")
    if img.dtype != np.uint8:
        raise FileFormatError(f"{path}: {img.dtype} pixels, expected 8-bit greyscale or colour")
    if expected_size is not None and (img.shape[1], img.shape[0]) != tuple(expected_size):
        raise FileFormatError(f"{path}: wrong image size {img.shape[1]}x{img.shape[0]}, the rig says "
                              f"{expected_size[0]}x{expected_size[1]} (width x height)")
    return img


def _yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read YAML ({exc})") from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a YAML mapping")
    return data


def _positive(value, where: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: expected a positive number, got {value!r}") from exc
    if not np.isfinite(out) or out <= 0:
        raise InputError(f"{where}: expected a positive number, got {value!r}")
    return out


def _numbered_images(folder: Path) -> dict[int, Path]:
    out: dict[int, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        m = _NUMBER.match(p.stem)
        if not m:
            continue
        n = int(m.group(1))
        if n in out:
            raise InputError(f"{folder}: frame {n} appears twice ({out[n].name} and {p.name})")
        out[n] = p
    return out


def load_capture(path) -> CaptureFolder:
    """Open and validate a capture folder or a ``capture.yaml`` inside one.

    Checks: rig readable; reference image readable; metres_per_pixel present and positive; a
    frames sub-folder for every rig camera; the same frame numbers for every camera; background
    images (if any) readable and of the rig's image size; frame times (if given) one per frame.
    Frame images themselves are checked when read (:func:`read_frame`), so one bad frame can be
    reported and skipped.
    """
    path = Path(path)
    if path.is_dir():
        root, cfg_path = path, path / "capture.yaml"
        cfg = _yaml(cfg_path) if cfg_path.is_file() else {}
    elif path.is_file():
        root, cfg_path, cfg = path.parent, path, _yaml(path)
    else:
        raise MissingInput(f"capture folder or capture.yaml not found: {path}")

    rig_paths = _rig_paths(cfg.get("rig", "rig.yaml"), root, cfg_path)
    frames_dir = root / cfg.get("frames", "frames")
    rig = load_rig(rig_paths, image_size=_first_image_size(frames_dir))

    ref_path = root / cfg.get("reference", "reference.png")
    reference = read_grey(ref_path)
    if "metres_per_pixel" in cfg:
        mpp = _positive(cfg["metres_per_pixel"], f"{cfg_path}: key 'metres_per_pixel'")
    else:
        ref_yaml = root / cfg.get("reference_yaml", "reference.yaml")
        if not ref_yaml.is_file():
            raise MissingInput(f"{ref_yaml}: missing; it must give 'metres_per_pixel' of {ref_path.name} "
                                    f"(or put metres_per_pixel in capture.yaml)")
        data = _yaml(ref_yaml)
        if "metres_per_pixel" not in data:
            raise InputError(f"{ref_yaml}: missing key 'metres_per_pixel'")
        mpp = _positive(data["metres_per_pixel"], f"{ref_yaml}: key 'metres_per_pixel'")

    if not frames_dir.is_dir():
        raise MissingInput(f"frames folder not found: {frames_dir}")
    per_cam: dict[str, dict[int, Path]] = {}
    for cam in rig.cameras:
        cam_dir = frames_dir / cam.name
        if not cam_dir.is_dir():
            raise MissingInput(f"{cam_dir}: missing frames folder for rig camera '{cam.name}' "
                                    f"(rig {' + '.join(p.name for p in rig_paths)} lists {[c.name for c in rig.cameras]})")
        per_cam[cam.name] = _numbered_images(cam_dir)
        if not per_cam[cam.name]:
            raise InputError(f"{cam_dir}: no numbered frame images (expected e.g. 000.png)")
    ref_name = rig.cameras[0].name
    numbers = sorted(per_cam[ref_name])
    for cam in rig.cameras[1:]:
        have = per_cam[cam.name]
        missing = [n for n in numbers if n not in have]
        extra = [n for n in have if n not in per_cam[ref_name]]
        if missing:
            ref_file = per_cam[ref_name][missing[0]]
            raise MissingInput(f"{frames_dir / cam.name / ref_file.name}: missing; camera '{cam.name}' lacks "
                                    f"frame(s) {missing[:10]} that camera '{ref_name}' has")
        if extra:
            raise InputError(f"{frames_dir / cam.name / have[extra[0]].name}: camera '{cam.name}' has frame(s) "
                             f"{extra[:10]} that reference camera '{ref_name}' lacks")
    frame_paths = {cam.name: [per_cam[cam.name][n] for n in numbers] for cam in rig.cameras}

    bg_dir = root / cfg.get("background", "background")
    background = {}
    if bg_dir.is_dir():
        for cam in rig.cameras:
            hits = [bg_dir / f"{cam.name}{s}" for s in IMAGE_SUFFIXES if (bg_dir / f"{cam.name}{s}").is_file()]
            if hits:
                read_grey(hits[0], cam.image_size)
                background[cam.name] = hits[0]
    elif "background" in cfg:
        raise MissingInput(f"{cfg_path}: background folder {bg_dir} not found")

    frame_times = _frame_times(root, cfg, cfg_path, numbers)
    stereo = _stereo_options(cfg.get("stereo", {}), cfg_path)
    return CaptureFolder(root=root, rig=rig, rig_paths=rig_paths, reference_path=ref_path, reference=reference,
                         metres_per_pixel=mpp, frame_numbers=np.asarray(numbers, dtype=np.int64),
                         frame_paths=frame_paths, frame_times=frame_times, background=background,
                         stereo=stereo)


def _rig_paths(value, root: Path, cfg_path: Path) -> tuple[Path, ...]:
    items = value if isinstance(value, list) else [value]
    if not items or not all(isinstance(v, str) and v for v in items):
        raise InputError(f"{cfg_path}: key 'rig' must be a file name or a non-empty list of file "
                         f"names, got {value!r}")
    return tuple(root / v for v in items)


def _first_image_size(frames_dir: Path) -> tuple[int, int] | None:
    """(width, height) of the first numbered image in the first camera folder under
    ``frames_dir`` (cam0 if there is one), for rig files that give no image size; None if none."""
    if not frames_dir.is_dir():
        return None
    folders = sorted(p for p in frames_dir.iterdir() if p.is_dir())
    folders.sort(key=lambda p: p.name != "cam0")
    for folder in folders:
        images = _numbered_images(folder)
        if images:
            img = cv2.imread(str(images[min(images)]), cv2.IMREAD_GRAYSCALE)
            return None if img is None else (img.shape[1], img.shape[0])
    return None


_STEREO_KEYS = ("min_disparity", "num_disparities", "block_size")


def _stereo_options(opts, cfg_path: Path) -> dict:
    if not isinstance(opts, dict):
        raise InputError(f"{cfg_path}: key 'stereo' must be a mapping of {_STEREO_KEYS}")
    out = {}
    for key, val in opts.items():
        if key not in _STEREO_KEYS:
            raise InputError(f"{cfg_path}: unknown key 'stereo.{key}' (expected one of {_STEREO_KEYS})")
        if not isinstance(val, int) or isinstance(val, bool):
            raise InputError(f"{cfg_path}: key 'stereo.{key}' must be an integer, got {val!r}")
        out[key] = val
    return out


def _frame_times(root: Path, cfg: dict, cfg_path: Path, numbers: list[int]) -> np.ndarray:
    times_path = root / cfg.get("frame_times", "frame_times.txt")
    if times_path.is_file():
        try:
            with warnings.catch_warnings():       # an empty file: numpy's "input contained no data"
                warnings.simplefilter("ignore", UserWarning)
                times = np.loadtxt(times_path, dtype=np.float64, ndmin=1)
        except (ValueError, UnicodeDecodeError) as exc:
            raise InputError(f"{times_path}: expected one number (seconds) per line ({exc})") from exc
        if times.shape != (len(numbers),):
            raise InputError(f"{times_path}: has {times.size} times but there are {len(numbers)} frames")
        if not np.all(np.isfinite(times)):
            k = int(np.argmin(np.isfinite(times)))
            raise InputError(f"{times_path}: line {k + 1} (frame {numbers[k]}) is {times[k]}, expected a finite time")
        if len(times) > 1 and not np.all(np.diff(times) > 0):
            k = int(np.argmin(np.diff(times) > 0))
            raise InputError(f"{times_path}: times must increase with the frame number; frame {numbers[k + 1]} "
                             f"({times[k + 1]} s) is not after frame {numbers[k]} ({times[k]} s)")
        return times
    if "frame_times" in cfg:
        raise MissingInput(f"{cfg_path}: frame_times file {times_path} not found")
    fps = _positive(cfg.get("fps", 1.0), f"{cfg_path}: key 'fps'")
    return np.asarray(numbers, dtype=np.float64) / fps


def read_frame(capture: CaptureFolder, k: int) -> list[np.ndarray]:
    """Images of the k-th frame (index into ``frame_numbers``), one (H, W) uint8 per rig camera.

    Raises :class:`FileFormatError` / :class:`MissingInput` naming the bad file (unreadable, wrong size).
    """
    return [read_grey(capture.frame_paths[cam.name][k], cam.image_size) for cam in capture.rig.cameras]


def read_background(capture: CaptureFolder, camera_index: int) -> np.ndarray | None:
    """(H, W) uint8 background image of that camera, or None if the folder has none."""
    cam = capture.rig.cameras[camera_index]
    p = capture.background.get(cam.name)
    return None if p is None else read_grey(p, cam.image_size)
