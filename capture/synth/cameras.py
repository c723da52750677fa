"""A synthetic 2- or 3-camera rig looking at the hanging cloth (thesis ch. 6: a trinocular
Digiclops, 1024 x 768 images; the 63 x 67 cm cloth filled about 240k pixels)."""

from __future__ import annotations

import numpy as np

from capture.rig import Rig, make_camera
from capture.synth.surfaces import CLOTH_HEIGHT, CLOTH_WIDTH

# pixels of cloth wanted in a 1024 x 768 image (thesis Table 6.1: 190k-271k visible pixels)
_THESIS_CLOTH_PIXELS = 240_000


def _look_at(centre, target, roll_deg):
    # camera axes as rows of R: z towards the target, x = y_world_down x z, y = z x x;
    # then a small roll about the optical axis so the pair is not already rectified
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    c, s = np.cos(np.deg2rad(roll_deg)), np.sin(np.deg2rad(roll_deg))
    R = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) @ R
    return R, -R @ centre


def synthetic_rig(n_cameras: int = 2, size: tuple[int, int] = (1024, 768), *, distance: float = 1.5,
                  baseline: float = 0.12, k1: float = -0.02, cloth_pixels: float | None = None) -> Rig:
    """Rig of ``n_cameras`` (2 or 3) cameras at z = 0 converging on the cloth centre at z = distance.

    cam0 (reference) is on the left, cam1 ``baseline`` metres to its right (horizontal stereo),
    cam2 (if any) ``baseline`` above cam0 (the Digiclops L layout).  The focal length makes the
    flat cloth cover ``cloth_pixels`` pixels (default: 240k scaled by image area / 1024x768).
    Each camera has slightly different intrinsics, a small roll and radial distortion k1.
    """
    if n_cameras not in (2, 3):
        raise ValueError(f"n_cameras: expected 2 or 3, got {n_cameras}")
    W, H = size
    if cloth_pixels is None:
        cloth_pixels = _THESIS_CLOTH_PIXELS * (W * H) / (1024 * 768)
    f = distance * np.sqrt(cloth_pixels / (CLOTH_WIDTH * CLOTH_HEIGHT))
    target = np.array([0.0, 0.0, distance])
    centres = [np.array([-baseline / 2, 0, 0]), np.array([baseline / 2, 0, 0]),
               np.array([-baseline / 2, -baseline, 0])][:n_cameras]
    rolls, fscale, offs = (0.4, -0.3, 0.2), (1.0, 1.004, 0.997), ((1.5, -1.0), (-2.0, 1.5), (0.5, 2.0))
    cams = []
    for i, C in enumerate(centres):
        R, t = _look_at(C, target, rolls[i])
        K = np.array([[f * fscale[i], 0, (W - 1) / 2 + offs[i][0] * W / 1024],
                      [0, f * fscale[i], (H - 1) / 2 + offs[i][1] * H / 768], [0, 0, 1]])
        cams.append(make_camera(f"cam{i}", K, [k1, 0, 0, 0, 0], R, t, (W, H), f"synthetic cam{i}"))
    return Rig(tuple(cams))
