"""Write a synthetic capture in exactly the capture-folder format (capture/README.md), plus
``ground_truth.npz`` on the rectified reference grid.

Ground truth is rendered straight into the rectified reference camera: a world point X maps to
rectified pixels by P_ref [R_ref (R0 X + t0); 1] (the composition cv2.stereoRectify defines), so
rasterising with that 3x4 matrix gives exact per-pixel (u, v), points, triangle id and depth on
the grid capture.run works on.  Disparity = |x_ref - x_other| with x_other from P_other.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml
from tqdm import tqdm

from clothjax import atomic
from capture.rig import Rig, save_rig
from capture.stereo import rectify
from capture.synth.raster import interpolate, project, rasterise
from capture.synth.render import render_camera, texture_pyramid, to_uint8
from capture.synth.surfaces import MeshSequence


def rectified_projection(rect) -> tuple[np.ndarray, np.ndarray]:
    """(3, 4) world -> rectified-pixel projections of the reference and partner cameras."""
    cam = rect.cam_ref
    ext = np.hstack([rect.R_ref @ cam.R, (rect.R_ref @ cam.t)[:, None]])   # world -> rectified frame
    ext = np.vstack([ext, [0, 0, 0, 1]])
    return rect.P_ref @ ext, rect.P_other @ ext


def ground_truth_frame(rect, vertices, faces, uv) -> dict:
    """Per-pixel truth on the rectified reference grid for one mesh pose.

    Returns uv (H, W, 2) m, points (H, W, 3) m, disparity (H, W) px, tri_id (H, W) int
    (-1 background); NaN where no cloth.
    """
    P_ref, P_other = rectified_projection(rect)
    r = rasterise(P_ref, rect.size, vertices, faces)
    pts = interpolate(r, faces, vertices)
    H, W = r.tri_id.shape
    x_other, _ = project(P_other, pts.reshape(-1, 3))
    xs = np.broadcast_to(np.arange(W, dtype=float), (H, W))
    disp = np.abs(xs - x_other[:, 0].reshape(H, W))
    return {"uv": interpolate(r, faces, uv), "points": pts, "disparity": disp, "tri_id": r.tri_id}


def _exposure_times(seq: MeshSequence, k: int, samples: int, exposure: float) -> np.ndarray:
    if samples <= 1:
        return np.array([seq.times[k]])
    dt = float(np.median(np.diff(seq.times))) if seq.n_frames > 1 else 0.1
    # sub-frame instants spread over ``exposure`` of a frame interval, centred on the frame time
    return seq.times[k] + (np.linspace(0, 1, samples) - 0.5) * exposure * dt


def write_synthetic_capture(out, seq: MeshSequence, rig: Rig, reference: np.ndarray, metres_per_pixel: float,
                            *, blur_samples: int = 1, exposure: float = 0.2, noise: float = 2.0,
                            backdrop: float = 0.05, lighting: str = "front", seed: int = 0,
                            progress: bool = True) -> Path:
    """Render ``seq`` through every camera of ``rig`` and write a capture folder at ``out``.

    reference: (Hr, Wr) uint8 texture printed on the cloth, = reference.png; (u, v) = texel
    coords * metres_per_pixel.  blur_samples > 1 renders motion blur as the average of that many
    sub-frame renders over ``exposure`` of the frame interval (default 0.2: a 20 ms shutter at
    10 Hz), centred on the frame time (mesh from
    ``seq.exact`` if it has one, else linearly interpolated); the ground truth is the pose at the
    frame time.
    noise: sensor noise, grey levels (std).  lighting: a ``render.LIGHTING`` name ("front";
    "side" = light from one side with a 0.1 shading floor).  Writes rig.yaml, reference.png, reference.yaml,
    frames/<cam>/NNN.png, background/<cam>.png, frame_times.txt, capture.yaml (stereo search
    range from the true disparities with 16 px margins) and ground_truth.npz.  Returns ``out``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    save_rig(rig, out / "rig.yaml")
    atomic.write_png(out / "reference.png", reference)
    atomic.write_text(out / "reference.yaml", yaml.safe_dump({"metres_per_pixel": float(metres_per_pixel)}))
    pyr = texture_pyramid(reference)
    rect = rectify(rig)
    digits = max(3, len(str(seq.n_frames - 1)))
    gt = {k: [] for k in ("uv", "points", "disparity", "tri_id")}
    for k in tqdm(range(seq.n_frames), desc="synth frames", disable=not progress):
        verts = [seq.at(t) for t in _exposure_times(seq, k, blur_samples, exposure)]
        for cam in rig.cameras:
            img = render_camera(cam, verts, seq.faces, seq.uv, pyr, metres_per_pixel, backdrop=backdrop,
                                lighting=lighting)
            atomic.write_png(out / "frames" / cam.name / f"{k:0{digits}d}.png", to_uint8(img, rng, noise))
        for key, val in ground_truth_frame(rect, seq.vertices[k], seq.faces, seq.uv).items():
            gt[key].append(val)
    for cam in rig.cameras:
        bg = np.full(cam.image_size[::-1], backdrop)
        atomic.write_png(out / "background" / f"{cam.name}.png", to_uint8(bg, rng, noise))
    atomic.write_text(out / "frame_times.txt", "".join(f"{t:.6f}\n" for t in seq.times))

    disp = np.asarray(gt["disparity"])
    finite = disp[np.isfinite(disp)]
    lo = int(max(0, 16 * np.floor((finite.min() - 16) / 16))) if finite.size else 0
    hi = int(16 * np.ceil((finite.max() + 16) / 16)) if finite.size else 64
    atomic.write_text(out / "capture.yaml", yaml.safe_dump(
        {"rig": "rig.yaml", "reference": "reference.png", "reference_yaml": "reference.yaml",
         "frames": "frames", "background": "background", "frame_times": "frame_times.txt",
         "stereo": {"min_disparity": lo, "num_disparities": max(16, hi - lo)}}, sort_keys=False))
    atomic.savez(out / "ground_truth.npz", compressed=True,
                 uv=np.asarray(gt["uv"], np.float32), points=np.asarray(gt["points"], np.float32),
                 disparity=disp.astype(np.float32), tri_id=np.asarray(gt["tri_id"], np.int32),
                 metres_per_pixel=np.float64(metres_per_pixel), frame_numbers=np.arange(seq.n_frames),
                 frame_times=seq.times, vertices=seq.vertices.astype(np.float32), faces=seq.faces,
                 mesh_uv=seq.uv, blur_samples=np.int64(blur_samples))
    return out
