"""capture.npz: the result of ``capture.run`` (keys documented in capture/README.md).

Per-frame dense maps live on the rectified reference-camera grid (H, W).  Sparse verified
features of all frames are stored flat with a ``feat_frame`` index.  Per-frame partial results
(one frame, same per-frame keys without the leading F axis) are written by capture.run to
``<out>/frames/NNN.npz`` and assembled by :func:`assemble`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clothjax import atomic

# dense per-frame maps: key -> (trailing shape builder, dtype)
DENSE = {
    "points": (lambda H, W: (H, W, 3), np.float32),      # metres, world frame, NaN where no cloth
    "uv": (lambda H, W: (H, W, 2), np.float32),          # metres on the flat cloth, NaN unknown
    "mask": (lambda H, W: (H, W), np.bool_),             # cloth mask
    "disparity_raw": (lambda H, W: (H, W), np.float32),  # stereo output, pixels, NaN invalid
    "disparity": (lambda H, W: (H, W), np.float32),      # after hole filling + sub-pixel, NaN off cloth
}
# sparse verified features: key -> (trailing shape, dtype)
SPARSE = {
    "pixel": ((2,), np.float64),     # (x, y) rectified-grid pixels
    "uv": ((2,), np.float64),        # metres
    "xyz": ((3,), np.float64),       # world metres
    "seed_group": ((), np.int64),
    "ref_index": ((), np.int64),     # matched reference feature: equal in two frames = one cloth point
}
COUNTS = ("visible_area", "initial", "matched", "verified")
FRAME_KEYS = tuple(DENSE) + tuple(f"feat_{k}" for k in SPARSE) + tuple(f"count_{k}" for k in COUNTS)


def frame_record(*, points, uv, mask, disparity_raw, disparity, feat_pixel, feat_uv, feat_xyz, feat_seed_group,
                 feat_ref_index, counts: dict, timings: dict, frame_number: int, frame_time: float) -> dict:
    """Validated arrays of one processed frame (what ``frames/NNN.npz`` holds).

    timings: stage name -> seconds (stored as ``time_<stage>``).
    """
    H, W = np.shape(mask)
    dense = {"points": points, "uv": uv, "mask": mask, "disparity_raw": disparity_raw, "disparity": disparity}
    sparse = {"pixel": feat_pixel, "uv": feat_uv, "xyz": feat_xyz, "seed_group": feat_seed_group,
              "ref_index": feat_ref_index}
    rec = {}
    for key, (shape, dtype) in DENSE.items():
        arr = np.asarray(dense[key])
        if arr.shape != shape(H, W):
            raise ValueError(f"frame {frame_number}: {key} has shape {arr.shape}, expected {shape(H, W)}")
        rec[key] = arr.astype(dtype)
    n = len(feat_pixel)
    for key, (shape, dtype) in SPARSE.items():
        arr = np.asarray(sparse[key], dtype=dtype).reshape((n,) + shape)
        rec[f"feat_{key}"] = arr
    for key in COUNTS:
        rec[f"count_{key}"] = np.int64(counts[key])
    for stage, sec in timings.items():
        rec[f"time_{stage}"] = np.float64(sec)
    rec["frame_number"] = np.int64(frame_number)
    rec["frame_time"] = np.float64(frame_time)
    return rec


def write_frame(path, record: dict) -> None:
    atomic.savez(path, **record)


def read_frame(path) -> dict:
    """Load a per-frame npz written by :func:`write_frame`; ValueError naming the file if damaged."""
    try:
        with np.load(path, allow_pickle=False) as z:
            rec = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{path}: unreadable per-frame result ({exc})") from exc
    missing = [k for k in FRAME_KEYS + ("frame_number", "frame_time") if k not in rec]
    if missing:
        raise ValueError(f"{path}: per-frame result lacks keys {missing}")
    return rec


def rig_arrays(rig, rect=None) -> dict:
    """The rig (and rectification, if given) as plain arrays for capture.npz."""
    out = {
        "rig_names": np.array([c.name for c in rig.cameras]),
        "rig_K": np.stack([c.K for c in rig.cameras]),
        "rig_dist": np.stack([c.dist for c in rig.cameras]),
        "rig_R": np.stack([c.R for c in rig.cameras]),
        "rig_t": np.stack([c.t for c in rig.cameras]),
        "rig_image_size": np.array([c.image_size for c in rig.cameras], np.int64),
    }
    if rect is not None:
        out.update(rect_R_ref=rect.R_ref, rect_P_ref=rect.P_ref, rect_P_other=rect.P_other, rect_Q=rect.Q,
                   rect_size=np.array(rect.size, np.int64))
    return out


def assemble(records: list[dict], *, rig, rect, metres_per_pixel: float, failed: dict[int, str]) -> dict:
    """Stack per-frame records (sorted by frame number) into the capture.npz dictionary.

    failed: frame number -> reason, for frames that were reported and skipped.
    """
    records = sorted(records, key=lambda r: int(r["frame_number"]))
    H, W = rect.shape
    out = {}
    for key, (shape, dtype) in DENSE.items():
        out[key] = (np.stack([r[key] for r in records]) if records
                    else np.zeros((0,) + shape(H, W), dtype))
    for key, (shape, dtype) in SPARSE.items():
        parts = [r[f"feat_{key}"] for r in records]
        out[f"feat_{key}"] = np.concatenate(parts) if parts else np.zeros((0,) + shape, dtype)
    out["feat_frame"] = np.concatenate([np.full(len(r["feat_pixel"]), i, np.int64) for i, r in enumerate(records)]
                                       ) if records else np.zeros(0, np.int64)
    for key in COUNTS:
        out[f"count_{key}"] = np.array([int(r[f"count_{key}"]) for r in records], np.int64)
    stages = sorted({k[5:] for r in records for k in r if k.startswith("time_")})
    out["stage_names"] = np.array(stages, dtype=str)
    out["stage_seconds"] = np.array([[float(r.get(f"time_{s}", np.nan)) for s in stages] for r in records],
                                    np.float64).reshape(len(records), len(stages))
    out["frame_numbers"] = np.array([int(r["frame_number"]) for r in records], np.int64)
    out["frame_times"] = np.array([float(r["frame_time"]) for r in records], np.float64)
    out["failed_frames"] = np.array(sorted(failed), np.int64)
    out["failed_reasons"] = np.array([failed[k] for k in sorted(failed)], dtype=str)
    out["metres_per_pixel"] = np.float64(metres_per_pixel)
    out.update(rig_arrays(rig, rect))
    return out


def write_capture(path, data: dict) -> None:
    """Write capture.npz atomically."""
    atomic.savez(path, **data)


REQUIRED = ("points", "uv", "mask", "feat_pixel", "feat_uv", "feat_xyz", "feat_seed_group", "feat_frame",
            "frame_numbers", "frame_times", "metres_per_pixel", "rig_K", "rig_R", "rig_t")


def load_npz(path, default_name: str, required, *, hint: str = "") -> tuple[Path, dict]:
    """Load ``path`` (or ``path/default_name`` for a folder) into a dict of arrays, checking
    ``required`` keys; FileNotFoundError / ValueError naming the file."""
    path = Path(path)
    if path.is_dir():
        path = path / default_name
    if not path.is_file():
        raise FileNotFoundError(f"{default_name.removesuffix('.npz').replace('_', ' ')} not found: {path}{hint}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{path}: unreadable {default_name} ({exc})") from exc
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path}: not a {default_name}, lacks keys {missing}")
    return path, data


def read_capture(path) -> dict:
    """Load capture.npz into a dict of arrays; FileNotFoundError / ValueError naming the file."""
    path, data = load_npz(path, "capture.npz", REQUIRED)
    F = len(data["frame_numbers"])
    for key in ("points", "uv", "mask"):
        if data[key].shape[0] != F:
            raise ValueError(f"{path}: {key} has {data[key].shape[0]} frames, frame_numbers has {F}")
    return data


def frame_features(data: dict, k: int) -> dict:
    """Verified features of the k-th stored frame: pixel (M, 2), uv (M, 2), xyz (M, 3), seed_group (M,),
    ref_index (M,) (where the file has it)."""
    sel = data["feat_frame"] == k
    return {key: data[f"feat_{key}"][sel] for key in SPARSE if f"feat_{key}" in data}
