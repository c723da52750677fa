"""capture.npz: the result of ``capture.run`` (keys documented in capture/README.md).

Per-frame dense maps live on the rectified reference-camera grid (H, W).  Sparse verified
features of all frames are stored flat with a ``feat_frame`` index.  Per-frame partial results
(one frame, same per-frame keys without the leading F axis) are written by capture.run to
``<out>/frames/NNN.npz`` and assembled by :func:`assemble`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clothjax import atomic, npz_check
from clothjax.errors import FileFormatError, MissingInput
from clothjax.npz_check import Spec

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


def frame_schema() -> dict[str, Spec]:
    """What ``frames/NNN.npz`` holds: the per-frame keys without the leading F axis."""
    schema = {k: Spec(shape("H", "W"), "b" if dtype is np.bool_ else "f") for k, (shape, dtype) in DENSE.items()}
    schema.update({f"feat_{k}": Spec(("M",) + shape, "f" if dtype is np.float64 else "iu")
                   for k, (shape, dtype) in SPARSE.items()})
    schema.update({f"count_{k}": Spec((), "iu") for k in COUNTS})
    schema.update(frame_number=Spec((), "iu"), frame_time=Spec((), "fiu"))
    return schema


def read_frame(path) -> dict:
    """Load a per-frame npz written by :func:`write_frame`, checked against :func:`frame_schema`;
    :class:`~clothjax.errors.FileFormatError` naming the file and array if damaged or foreign."""
    rec = npz_check.load_npz(path, what="per-frame result")
    npz_check.check_arrays(path, rec, frame_schema(), what="per-frame result")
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


def capture_schema() -> dict[str, Spec]:
    """The arrays of capture.npz (capture/README.md's table) and which must be there."""
    f, i, txt = "f", "iu", "US"
    s = {"points": Spec(("F", "H", "W", 3), f), "uv": Spec(("F", "H", "W", 2), f), "mask": Spec(("F", "H", "W"), "b"),
         "disparity_raw": Spec(("F", "H", "W"), f, False), "disparity": Spec(("F", "H", "W"), f, False),
         "feat_pixel": Spec(("M", 2), f), "feat_uv": Spec(("M", 2), f), "feat_xyz": Spec(("M", 3), f),
         "feat_seed_group": Spec(("M",), i), "feat_ref_index": Spec(("M",), i, False), "feat_frame": Spec(("M",), i),
         "frame_numbers": Spec(("F",), i), "frame_times": Spec(("F",), "fiu")}
    s.update({f"count_{k}": Spec(("F",), i, False) for k in COUNTS})
    s.update(stage_names=Spec(("S",), txt, False), stage_seconds=Spec(("F", "S"), f, False),
             failed_frames=Spec(("K",), i, False), failed_reasons=Spec(("K",), txt, False),
             metres_per_pixel=Spec((), "fiu"), rig_names=Spec(("C",), txt, False), rig_K=Spec(("C", 3, 3), f),
             rig_dist=Spec(("C", 5), f, False), rig_R=Spec(("C", 3, 3), f), rig_t=Spec(("C", 3), f),
             rig_image_size=Spec(("C", 2), i, False), rect_R_ref=Spec((3, 3), f, False),
             rect_P_ref=Spec((3, 4), f, False), rect_P_other=Spec((3, 4), f, False), rect_Q=Spec((4, 4), f, False),
             rect_size=Spec((2,), i, False))
    return s


REQUIRED = tuple(k for k, spec in capture_schema().items() if spec.required)


def load_npz(path, default_name: str, required, *, hint: str = "") -> tuple[Path, dict]:
    """Load ``path`` (or ``path/default_name`` for a folder) into a dict of arrays, checking
    ``required`` keys; :class:`~clothjax.errors.MissingInput` / :class:`~clothjax.errors.FileFormatError`
    naming the file."""
    path = Path(path)
    if path.is_dir():
        path = path / default_name
    if not path.is_file():
        raise MissingInput(f"{default_name.removesuffix('.npz').replace('_', ' ')} not found: {path}{hint}")
    data = npz_check.load_npz(path, what=default_name)
    missing = [k for k in required if k not in data]
    if missing:
        raise FileFormatError(f"{path}: not a {default_name}, lacks keys {missing}")
    return path, data


def read_capture(path) -> dict:
    """Load capture.npz (a file, or the folder holding it) into a dict of arrays, checked.

    Keys, dtypes and shapes follow :func:`capture_schema` (one F, H, W, M, C throughout);
    ``frame_numbers`` are distinct, ``feat_frame`` indexes the stored frames, the frame times,
    ``metres_per_pixel`` and the rig are finite. Anything else raises
    :class:`~clothjax.errors.FileFormatError` (or ``MissingInput``) naming the file and the
    array. Verified features with a coordinate that is not finite are dropped and ±infinity in
    the dense maps becomes NaN ("unknown"); each such drop is counted in words in the list
    ``data["load_notes"]`` (empty when nothing was dropped), for the caller to print and report.
    """
    path, data = load_npz(path, "capture.npz", ())
    sizes = npz_check.check_arrays(path, data, capture_schema(), what="capture.npz")
    F, M = sizes["F"], sizes["M"]
    numbers = data["frame_numbers"]
    if len(np.unique(numbers)) != F:
        dup = sorted({int(n) for n in numbers if np.sum(numbers == n) > 1})
        raise FileFormatError(f"{path}: frame_numbers repeats frame(s) {dup}; expected each frame once")
    ff = data["feat_frame"]
    if M and (ff.min() < 0 or ff.max() >= F):
        bad = sorted({int(v) for v in ff if not 0 <= v < F})[:10]
        raise FileFormatError(f"{path}: feat_frame has {bad}, expected indices 0..{F - 1} of the {F} stored frames")
    _refuse_nonfinite(path, data, ("frame_times", "metres_per_pixel", "rig_K", "rig_R", "rig_t", "rig_dist",
                                   "rect_R_ref", "rect_P_ref", "rect_P_other", "rect_Q"), numbers)
    if not float(data["metres_per_pixel"]) > 0:
        raise FileFormatError(f"{path}: metres_per_pixel is {float(data['metres_per_pixel'])}, expected > 0")
    notes = []
    bad_rows = ~np.ones(M, bool)
    for key in ("feat_pixel", "feat_uv", "feat_xyz"):
        bad_rows |= ~np.all(np.isfinite(data[key]), axis=1)
    if bad_rows.any():
        frames = sorted({int(numbers[k]) for k in ff[bad_rows]})
        notes.append(f"{path}: dropped {int(bad_rows.sum())} of {M} verified features whose feat_pixel, feat_uv "
                     f"or feat_xyz is not finite (NaN or infinity), in frame(s) {frames[:10]}"
                     + (" ..." if len(frames) > 10 else ""))
        for key in [k for k in data if k.startswith("feat_")]:
            data[key] = data[key][~bad_rows]
    for key in ("points", "uv", "disparity_raw", "disparity"):
        if key in data and np.isinf(data[key]).any():
            inf = np.isinf(data[key])
            notes.append(f"{path}: {key} has {int(inf.sum())} infinite values, read as NaN (unknown)")
            data[key] = np.where(inf, np.nan, data[key]).astype(data[key].dtype)
    data["load_notes"] = notes
    return data


def _refuse_nonfinite(path, data: dict, keys, numbers) -> None:
    for key in keys:
        if key in data and not np.all(np.isfinite(data[key])):
            arr = np.atleast_1d(data[key])
            where = np.argwhere(~np.isfinite(arr))[0].tolist()
            at = (f" (frame {int(numbers[where[0]])})" if key == "frame_times" else f" at index {where}")
            raise FileFormatError(f"{path}: {key} has a value that is not finite{at}: "
                                  f"{arr[tuple(where)]}; expected finite numbers")


def frame_features(data: dict, k: int) -> dict:
    """Verified features of the k-th stored frame: pixel (M, 2), uv (M, 2), xyz (M, 3), seed_group (M,),
    ref_index (M,) (where the file has it)."""
    sel = data["feat_frame"] == k
    return {key: data[f"feat_{key}"][sel] for key in SPARSE if f"feat_{key}" in data}
