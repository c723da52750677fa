"""The fitted part of a capture: frames, their times, verified features and dense samples.

Reads a ``capture.run`` output (``capture.npz``, keys in ``capture/README.md``) and selects
the frames a fit uses. Frames that ``capture.run`` reported and skipped are left out and
listed; a frame the capture never had is an error.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capture.outputs import read_capture

from fitting.config import CaptureConfig, ConfigError, FrameRange


@dataclass(frozen=True)
class FrameData:
    """One captured frame: ``number`` (file number), ``time`` (s), verified features
    ``feat_uv`` (M, 2) m and ``feat_xyz`` (M, 3) m, and the dense map's valid pixels,
    ``dense_uv`` (P, 2) m and ``dense_xyz`` (P, 3) m (pixels with both (u,v) and a point)."""

    number: int
    time: float
    feat_uv: np.ndarray
    feat_xyz: np.ndarray
    dense_uv: np.ndarray
    dense_xyz: np.ndarray


@dataclass(frozen=True)
class CaptureData:
    """The selected frames in time order, the frames left out with why, the file, and ``notes``:
    what reading it dropped (non-finite rows, :func:`capture.outputs.read_capture`), in words."""

    path: Path
    frames: tuple[FrameData, ...]
    skipped: dict[int, str] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def times(self) -> np.ndarray:
        return np.array([f.time for f in self.frames])

    @property
    def numbers(self) -> list[int]:
        return [f.number for f in self.frames]


def _finite_pairs(uv: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ok = np.all(np.isfinite(uv), axis=-1) & np.all(np.isfinite(xyz), axis=-1)
    return uv[ok].astype(np.float64), xyz[ok].astype(np.float64)


def load_capture_data(cfg: CaptureConfig, path: Path) -> CaptureData:
    """Load ``path`` (a folder holding ``capture.npz``, or the file) and select ``cfg.frames``.

    Raises :class:`~fitting.config.ConfigError` naming the file and key for a missing file,
    missing keys, a frame the capture lacks, or fewer than two usable frames."""
    try:
        data = read_capture(path)
    except (FileNotFoundError, ValueError) as exc:
        raise ConfigError(f"capture.path: {exc}") from None
    file = path / "capture.npz" if Path(path).is_dir() else Path(path)
    numbers = [int(n) for n in data["frame_numbers"]]
    failed = {int(n): str(r) for n, r in zip(data.get("failed_frames", []), data.get("failed_reasons", []))}
    if cfg.frames == "all":
        wanted = sorted(set(numbers) | set(failed))
    else:
        wanted = cfg.frames.numbers() if isinstance(cfg.frames, FrameRange) else list(cfg.frames)
    lacking = [n for n in wanted if n not in numbers and n not in failed]
    if lacking:
        raise ConfigError(f"capture.frames: {file} has no frame(s) {lacking}; it holds frames "
                          f"{_ranges(numbers)}" + (f" (skipped by capture.run: {sorted(failed)})" if failed else ""))
    skipped = {n: failed[n] for n in wanted if n in failed and n not in numbers}
    times = np.asarray(data["frame_times"], float) + cfg.time_offset
    frames = []
    for n in wanted:
        if n in skipped:
            continue
        k = numbers.index(n)
        sel = data["feat_frame"] == k
        fuv, fxyz = _finite_pairs(np.asarray(data["feat_uv"])[sel], np.asarray(data["feat_xyz"])[sel])
        duv, dxyz = _finite_pairs(np.asarray(data["uv"][k]).reshape(-1, 2),
                                  np.asarray(data["points"][k]).reshape(-1, 3))
        frames.append(FrameData(number=n, time=float(times[k]), feat_uv=fuv, feat_xyz=fxyz,
                                dense_uv=duv, dense_xyz=dxyz))
    frames.sort(key=lambda f: f.time)
    if len(frames) < 2:
        raise ConfigError(f"capture.frames: a fit needs at least two usable frames of {file}, got "
                          f"{[f.number for f in frames]}" + (f"; skipped: {sorted(skipped)}" if skipped else ""))
    if frames[0].dense_uv.shape[0] == 0:
        raise ConfigError(f"capture.frames: frame {frames[0].number} of {file} (the first fitted frame, which "
                          "places the initial state) has no pixel with both (u,v) and a 3D point")
    return CaptureData(path=file, frames=tuple(frames), skipped=skipped, notes=tuple(data["load_notes"]))


def _ranges(numbers: list[int]) -> str:
    if not numbers:
        return "none"
    if numbers == list(range(numbers[0], numbers[-1] + 1)):
        return f"{numbers[0]}..{numbers[-1]}"
    return str(numbers)
