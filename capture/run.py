"""python -m capture.run <folder or capture.yaml> [--out DIR] [--method sad|sgbm] [--interp geodesic|capture_space]
                         [--cameras 2|3] [--temporal] [--no-shading-compensation]

Per frame (thesis ch. 4-5): read -> rectify -> disparity -> mask -> hole fill -> sub-pixel ->
points -> features -> seed_and_grow -> verify -> parameterise.  Results:

* ``DIR/frames/NNN.npz``: each finished frame, written atomically as soon as it is done; on a
  restart, frames already there are kept and not recomputed when they were made with the same
  options from the same input files (size and modification time of the frame's images, the rig,
  the reference and the backgrounds); otherwise the frame is recomputed and the run says why;
* ``DIR/capture.npz``: all finished frames assembled (capture.outputs, keys in capture/README.md);
* ``DIR/diagnostics/NNN_{disparity,checker,density}.png``;
* ``DIR/tables/``: per-frame counts (Table 6.1) and per-stage timings (Table 6.2) as txt/CSV,
  and ``run_report.json`` with both plus the failed frames.

A frame that fails (unreadable or wrong-size image, no cloth, too few features, an error in a
stage) is reported with its file and reason, skipped, and listed in capture.npz
``failed_frames``/``failed_reasons``; the run goes on.

DIR is written as one set (clothjax.output_folder): the run works in ``.DIR.staging`` beside it
(a killed run's finished frames wait there for the next run) and swaps the complete set in at
the end, holding a lock on DIR meanwhile. Bad input (a folder, a rig key, an image that every
frame needs, DIR itself) is ``error: …`` and exit 2; ``--debug`` shows its traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from capture import outputs
from capture.diagnostics import write_frame_diagnostics
from capture.features import compensate_shading, detect_capture_features, detect_reference_features
from capture.folder import CaptureFolder, load_capture, read_background, read_frame
from capture.geodesic import prepare_surface, sample_points
from capture.hole_fill import fill_holes
from capture.mask import cloth_mask
from capture.multibaseline import multibaseline_disparity, third_camera
from capture.parameterise import parameterise
from capture.seed_and_grow import reference_index, seed_and_grow
from capture.stereo import compute_disparity, disparity_to_points, rectify, rectify_images
from capture.subpixel import reject_outliers, subpixel_refine
from capture.tables import write_tables
from capture.temporal import Tracks, advance, blend_static, filter_tracks, static_region, temporal_seeds
from capture.verification import verify
from clothjax.errors import InputError, cli_errors
from clothjax.output_folder import ResultSet

STAGES = ("read", "rectify", "disparity", "mask", "hole_fill", "subpixel", "points", "features", "matching",
          "verification", "parameterisation")
MIN_VERIFIED = 3   # a Delaunay triangulation (parameterisation) needs three features


class FrameError(Exception):
    """A frame that cannot be processed; the message names the file and the reason."""


@dataclass(frozen=True)
class RunOptions:
    """method: stereo "sad" | "sgbm".  interp: "geodesic" | "capture_space" (§5.4, Fig 5.7).
    min_disparity / num_disparities / block_size: stereo search (None: capture.yaml ``stereo``, else
    0 / a sixth of the image width rounded up to 16 / 7).  min_cloth_pixels: fewer mask pixels
    means "no cloth" (None: 0.2 % of the image).
    subpixel: "thesis" (default) rounds to whole pixels, fills holes (§4.1) and runs the §4.2
    optimisation (min ‖∇²(I+ΔI)‖², |ΔI| ≤ ½); "opencv" keeps the matcher's own 1/16-px
    disparities and only fills holes. On 1024×768 synthetic captures the §4.2 step raised the
    disparity RMS from 0.22 to 0.32 px (SAD's ±1 px outliers break its "correctly rounded"
    premise; see reject_outliers); on 320×240 captures "opencv" lost frames in matching. Neither
    is uniformly better yet, so the thesis method stays the default.
    reject_outliers: with subpixel "thesis", first treat integer disparities that differ from their
    15×15 median by a whole pixel as holes (capture.subpixel.reject_outliers, an addition to the
    thesis). Off by default, so that the default is the thesis' pipeline. Measured with
    ``python -m benchmarks.capture_pipeline --frames 20 --skip-fall`` (1024×768 corner lift):
    without it 4.51 s/frame, repaired disparity RMS 0.316 px, dense (u,v) RMS 0.88 mm, 59.0 %
    of detected features verified; with it 5.78 s/frame, 0.275 px, 0.62 mm, 63.7 %. On the
    Middlebury Motorcycle pair it makes bad-0.5 worse (benchmarks.stereo_motorcycle).
    cameras: 2 (cameras 0 and 1, ``method``) or 3: multi-baseline SAD summed over the (0, 1) and
    (0, 2) baselines (capture.multibaseline; method must be "sad"; the rig needs a camera 2).
    None (default): 3 where the rig has a third camera and method is "sad", else 2 -- on the
    synthetic sequences of benchmarks.capture_options the third camera lowered the disparity
    RMS, the holes and the (u,v) RMS and raised the verified count of every sequence.
    temporal: seed each frame's matching from the previous frame's verified features and filter
    the feature tracks (capture.temporal); recognition seeds still run for the rest.
    compensate_shading: brighten shaded parts of the image before SIFT
    (capture.features.compensate_shading)."""

    method: str = "sad"
    interp: str = "geodesic"
    subpixel: str = "thesis"
    min_disparity: int | None = None
    num_disparities: int | None = None
    block_size: int | None = None
    min_cloth_pixels: int | None = None
    reject_outliers: bool = False
    cameras: int | None = None
    temporal: bool = False
    compensate_shading: bool = True

    def signature(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


class _Timer:
    """Times named stages and advances a per-frame stage progress bar."""

    def __init__(self, bar):
        self.seconds: dict[str, float] = {}
        self.bar = bar
        self.stage = ""

    def __call__(self, stage, fn, *args, **kwargs):
        self.stage = stage
        self.bar.set_postfix_str(stage)
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t0
            self.bar.update(1)


class CaptureRun:
    """Everything shared by the frames of one run: folder, rectification, reference features."""

    def __init__(self, capture: CaptureFolder, options: RunOptions):
        self.capture, self.options = capture, options
        self.rect = rectify(capture.rig)
        W, H = self.rect.size
        st = capture.stereo
        self.stereo_kwargs = {
            "method": options.method,
            "min_disparity": options.min_disparity if options.min_disparity is not None else st.get("min_disparity", 0),
            "num_disparities": (options.num_disparities if options.num_disparities is not None
                                else st.get("num_disparities", 16 * int(np.ceil(W / 6 / 16)))),
            "block_size": options.block_size if options.block_size is not None else st.get("block_size", 7),
            "ref_is_left": self.rect.ref_is_left,
        }
        self.min_cloth = options.min_cloth_pixels if options.min_cloth_pixels is not None else int(0.002 * W * H)
        bg = read_background(capture, 0)
        self.rect_background = (None if bg is None else
                                cv2.remap(bg, self.rect.map_ref[0], self.rect.map_ref[1], cv2.INTER_LINEAR))
        self.third = None
        if options.cameras == 3 or (options.cameras is None and options.method == "sad"
                                    and len(capture.rig.cameras) >= 3):
            if len(capture.rig.cameras) < 3:
                raise InputError(f"{' + '.join(map(str, capture.rig_paths))}: cameras=3 needs a third rig "
                                 f"camera; the rig has {len(capture.rig.cameras)}")
            self.third = third_camera(self.rect, capture.rig.cameras[2])
        self.reference_features = detect_reference_features(capture.reference)
        self.reference_index = reference_index(self.reference_features)
        self.tracks: Tracks | None = None     # verified features of frame index tracks_k
        self.tracks_k = -2
        self.maps: dict | None = None         # its (u, v) and disparity maps

    def remember(self, k: int, rec: dict) -> None:
        """Keep frame k's verified features as the tracks that seed frame k + 1 (temporal)."""
        prev = self.tracks if self.tracks_k == k - 1 else None
        self.tracks = advance(prev, rec["feat_ref_index"], rec["feat_pixel"])
        self.maps = {"uv": rec["uv"], "disparity": rec["disparity"]}
        self.tracks_k = k

    def process(self, k: int, tm: _Timer) -> tuple[dict, dict]:
        """Run every stage on the k-th frame; returns (per-frame record, diagnostics inputs)."""
        cap, mpp = self.capture, self.capture.metres_per_pixel
        number = int(cap.frame_numbers[k])
        ref_file = cap.frame_paths[cap.rig.cameras[0].name][k]
        try:
            images = tm("read", read_frame, cap, k)
        except (OSError, ValueError) as exc:
            raise FrameError(str(exc)) from exc
        rect_ref, rect_other = tm("rectify", rectify_images, self.rect, images[0], images[1])
        thesis = self.options.subpixel == "thesis"
        if self.third is None:
            raw = tm("disparity", compute_disparity, rect_ref, rect_other, integer=thesis, **self.stereo_kwargs)
        else:
            kw = {k: v for k, v in self.stereo_kwargs.items() if k != "method"}
            raw = tm("disparity", multibaseline_disparity, rect_ref, rect_other, images[2], self.third,
                     integer=thesis, **kw)
        mask = tm("mask", cloth_mask, rect_ref, raw, rect_background=self.rect_background)
        if mask.sum() < self.min_cloth:
            raise FrameError(f"{ref_file}: no cloth found (cloth mask has {int(mask.sum())} pixels, "
                             f"fewer than {self.min_cloth})")
        filled = tm("hole_fill", lambda: fill_holes(  # outlier rejection is timed with the fill
            reject_outliers(raw, mask) if thesis and self.options.reject_outliers else raw, mask))
        disp = tm("subpixel", subpixel_refine, filled, mask) if thesis else filled
        points, surface = tm("points", _points_and_surface, disp, self.rect)
        seen = tm("features", compensate_shading, rect_ref) if self.options.compensate_shading else rect_ref
        feats = tm("features", detect_capture_features, seen, mask)
        tracks = self.tracks if self.options.temporal and self.tracks_k == k - 1 else None
        prior = (tm("matching", temporal_seeds, feats, self.reference_features, tracks)[:2]
                 if tracks is not None and len(feats) else None)
        matches = tm("matching", seed_and_grow, feats, self.reference_features, surface, mask, metres_per_pixel=mpp,
                     index=self.reference_index, prior=prior)
        keep = tm("verification", verify, matches, surface, metres_per_pixel=mpp) if len(matches) else np.zeros(0, bool)
        good = matches.subset(keep)
        if tracks is not None:
            ok, pix = tm("verification", filter_tracks, tracks, good.ref_index, good.cap_xy)
            good = replace(good.subset(ok), cap_xy=pix[ok], xyz=sample_points(surface, pix[ok]))
        if len(good) < MIN_VERIFIED:
            raise FrameError(f"{ref_file}: only {len(good)} verified features ({len(feats)} detected, "
                             f"{len(matches)} matched); cannot parameterise")
        uv = tm("parameterisation", parameterise, good.cap_xy, good.uv, surface, mask, method=self.options.interp)
        if tracks is not None:
            uv, disp, points = tm("points", self._blend_static, tracks, good, mask, uv, disp)
        counts = {"visible_area": int(mask.sum()), "initial": len(feats), "matched": len(matches),
                  "verified": len(good)}
        rec = outputs.frame_record(
            points=points, uv=uv, mask=mask, disparity_raw=raw, disparity=disp, feat_pixel=good.cap_xy,
            feat_uv=good.uv, feat_xyz=good.xyz, feat_seed_group=good.seed_group, feat_ref_index=good.ref_index,
            counts=counts,
            timings=tm.seconds, frame_number=number, frame_time=float(cap.frame_times[k]))
        rec["options"] = np.array(self.options.signature())
        diag = {"image": rect_ref, "raw_disparity": raw, "disparity": disp, "mask": mask, "uv": uv,
                "matched_uv": matches.uv, "verified_uv": good.uv}
        return rec, diag


    def _blend_static(self, tracks, good, mask, uv, disp):
        """Temporal option: exponential averaging of (u, v) and disparity over still cloth."""
        static = static_region(mask.shape, tracks, good.ref_index, good.cap_xy) & mask
        uv = blend_static(uv, self.maps["uv"], static, max_change=0.002)
        disp = blend_static(disp, self.maps["disparity"], static, max_change=0.5)
        return uv, disp, disparity_to_points(disp, self.rect)


def _points_and_surface(disparity, rect):
    """The points map and its SurfaceMap, prepared once for the three geodesic stages."""
    points = disparity_to_points(disparity, rect)
    return points, prepare_surface(points)


def frame_path(out: Path, number: int) -> Path:
    return out / "frames" / f"{number:03d}.npz"


def _stat(path: Path) -> list:
    st = path.stat()
    return [str(path), st.st_size, st.st_mtime_ns]


def shared_inputs(capture: CaptureFolder) -> dict:
    """What every frame's result depends on besides its own images: the rig and reference files
    (size and modification time), the background images, metres_per_pixel and the stereo keys."""
    return {"rig": [_stat(p) for p in capture.rig_paths], "reference": _stat(capture.reference_path),
            "background": {name: _stat(Path(p)) for name, p in sorted(capture.background.items())},
            "metres_per_pixel": capture.metres_per_pixel, "stereo": capture.stereo}


def frame_inputs(capture: CaptureFolder, k: int, shared: dict) -> str:
    """The key of frame k's inputs (JSON): its images' size and modification time, its time, and
    :func:`shared_inputs`. A stored result is reused only when this key and the options match."""
    images = [_stat(Path(capture.frame_paths[cam.name][k])) for cam in capture.rig.cameras]
    return json.dumps({"images": images, "time": float(capture.frame_times[k]), **shared}, sort_keys=True)


def _load_done(path: Path, signature: str, inputs: str) -> tuple[dict | None, str | None]:
    """(the stored record, None) if ``path`` can be reused, else (None, why not; None if absent)."""
    if not path.is_file():
        return None, None
    try:
        rec = outputs.read_frame(path)
    except InputError as exc:
        return None, f"{exc}; recomputing that frame"
    if str(rec.get("options", "")) != signature:
        return None, None                   # other options: recomputed as a matter of course
    if str(rec.get("inputs", "")) != inputs:
        return None, f"{path.name}: recomputed, its input files changed since it was made " \
                     f"({_changed(str(rec.get('inputs', '')), inputs)})"
    return rec, None


def _changed(old: str, new: str) -> str:
    try:
        a, b = json.loads(old), json.loads(new)
    except ValueError:
        return "no record of its inputs"
    keys = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    if "images" in keys:
        files = [n[0] for o, n in zip(a.get("images", []), b["images"]) if o != n]
        return "images " + ", ".join(files) if files else "images"
    return ", ".join(keys)


OWNED = ("capture.npz", "frames", "diagnostics", "tables")   # what a run writes into its folder


def run_capture(source, out=None, options: RunOptions = RunOptions(), *, diagnostics: bool = True,
                progress: bool = True) -> dict:
    """Process every frame of a capture folder (or capture.yaml) into ``out`` (default
    ``<folder>/capture_out``).  Returns the run report (also written to tables/run_report.json):
    counts and timings per frame, failed frames with reasons, notes, output paths.

    ``out`` is replaced as one set (clothjax.output_folder): the run works in
    ``.<out>.staging`` beside it, which a killed or failed run leaves for the next run to reuse,
    and holds a lock on it, so a second run on the same folder fails with OutputError."""
    for name, value, allowed in (("method", options.method, ("sad", "sgbm")),
                                 ("interp", options.interp, ("geodesic", "capture_space")),
                                 ("subpixel", options.subpixel, ("opencv", "thesis")),
                                 ("cameras", options.cameras, (None, 2, 3))):
        if value not in allowed:
            raise InputError(f"{name}: expected one of {allowed}, got {value!r}")
    if options.cameras == 3 and options.method != "sad":
        raise InputError(f"cameras=3 (multi-baseline SAD) needs method 'sad', got {options.method!r}")
    capture = load_capture(source)
    out = Path(out) if out is not None else capture.root / "capture_out"
    with ResultSet(out, owned=OWNED, seed=("frames", "diagnostics"), resume=True, what="capture.run") as rs:
        if rs.recovered:
            tqdm.write(f"note: {rs.recovered}")
        report = _run_in(rs.stage, capture, options, diagnostics=diagnostics, progress=progress, final=rs.out)
        rs.commit()
    return report


def _run_in(stage: Path, capture: CaptureFolder, options: RunOptions, *, diagnostics: bool, progress: bool,
            final: Path) -> dict:
    (stage / "frames").mkdir(parents=True, exist_ok=True)
    setup_t0 = time.perf_counter()
    run = CaptureRun(capture, options)
    setup_seconds = time.perf_counter() - setup_t0
    signature = options.signature()
    shared = shared_inputs(capture)
    records, failed, resumed, notes = [], {}, [], []
    frames_bar = tqdm(range(capture.n_frames), desc="frames", unit="frame", disable=not progress)
    for k in frames_bar:
        number = int(capture.frame_numbers[k])
        path = frame_path(stage, number)
        inputs = frame_inputs(capture, k, shared)
        done, why = _load_done(path, signature, inputs)
        if why:
            notes.append(f"frame {number}: {why}")
            tqdm.write(f"note: frame {number}: {why}")
        if done is not None:
            records.append(done)
            resumed.append(number)
            run.remember(k, done)
            continue
        path.unlink(missing_ok=True)
        with tqdm(total=len(STAGES), desc=f"frame {number:03d}", leave=False, disable=not progress) as bar:
            tm = _Timer(bar)
            try:
                rec, diag = run.process(k, tm)
            except FrameError as exc:
                failed[number] = str(exc)
            except Exception as exc:   # any stage failure: report it and keep going with other frames
                failed[number] = f"frame {number} ({capture.frame_paths[capture.rig.cameras[0].name][k]}): " \
                                 f"{type(exc).__name__} in stage '{tm.stage}': {exc}"
            else:
                rec["inputs"] = np.array(inputs)
                outputs.write_frame(path, rec)
                records.append(rec)
                run.remember(k, rec)
                if diagnostics:
                    write_frame_diagnostics(stage / "diagnostics", f"{number:03d}", reference=capture.reference,
                                            metres_per_pixel=capture.metres_per_pixel, **diag)
        if number in failed:
            tqdm.write(f"SKIPPED frame {number}: {failed[number]}")
    _drop_stale(stage, {int(n) for n in capture.frame_numbers} - set(failed))
    data = outputs.assemble(records, rig=capture.rig, rect=run.rect, metres_per_pixel=capture.metres_per_pixel,
                            failed=failed)
    outputs.write_capture(stage / "capture.npz", data)
    report = write_tables(stage, data, setup_seconds=setup_seconds, resumed=resumed, notes=notes, final=final)
    print(report["counts_text"])
    print(report["timing_text"])
    for text in report["warnings"]:
        print(f"warning: {text}")
    if failed:
        print(f"{len(failed)} frame(s) skipped:")
        for n, why in sorted(failed.items()):
            print(f"  frame {n}: {why}")
    return report


def _drop_stale(stage: Path, keep: set[int]) -> None:
    """Remove per-frame results and diagnostics of frames that are not (or no longer) stored."""
    for folder, pattern in (("frames", "*.npz"), ("diagnostics", "*_*.png")):
        for p in (stage / folder).glob(pattern):
            head = p.stem.split("_")[0]
            if head.isdigit() and int(head) not in keep:
                p.unlink()


def _main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m capture.run", description=__doc__.split("\n\n")[0])
    p.add_argument("source", help="capture folder or its capture.yaml")
    p.add_argument("--out", help="output folder (default <folder>/capture_out)")
    p.add_argument("--method", choices=("sad", "sgbm"), default="sad", help="stereo matcher")
    p.add_argument("--interp", choices=("geodesic", "capture_space"), default="geodesic",
                   help="(u,v) interpolation (thesis §5.4)")
    p.add_argument("--subpixel", choices=("thesis", "opencv"), default="thesis",
                   help="disparity refinement: thesis §4.2 optimisation (default) or the matcher's 1/16 px")
    p.add_argument("--min-disparity", type=int)
    p.add_argument("--num-disparities", type=int, help="multiple of 16")
    p.add_argument("--block-size", type=int)
    p.add_argument("--reject-outliers", action="store_true",
                   help="before §4.2, refill whole-pixel disparity outliers (an addition to the thesis)")
    p.add_argument("--cameras", type=int, choices=(2, 3),
                   help="3: multi-baseline SAD with the rig's third camera (capture.multibaseline); "
                        "2: cameras 0 and 1 only (default: 3 where the rig has a third camera and --method sad)")
    p.add_argument("--temporal", action="store_true",
                   help="seed matching from the previous frame and filter feature tracks (capture.temporal)")
    p.add_argument("--no-shading-compensation", action="store_true",
                   help="run SIFT on the image as captured (default: shaded parts brightened first)")
    p.add_argument("--no-diagnostics", action="store_true", help="skip the PNGs")
    p.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    a = p.parse_args(argv)
    opts = RunOptions(method=a.method, interp=a.interp, subpixel=a.subpixel, min_disparity=a.min_disparity,
                      num_disparities=a.num_disparities, block_size=a.block_size,
                      reject_outliers=a.reject_outliers, cameras=a.cameras, temporal=a.temporal,
                      compensate_shading=not a.no_shading_compensation)
    report = run_capture(a.source, a.out, opts, diagnostics=not a.no_diagnostics)
    return 1 if not report["frames"] else 0


def main(argv=None) -> int:
    """The command line; an input error is ``error: …`` and exit 2 (``--debug``: its traceback)."""
    return cli_errors(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
