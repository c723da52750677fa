"""Stereo front end of the capture pipeline (thesis ch. 4 and §6).

Rectify the reference camera (``rig.cameras[0]``) with its stereo partner (``rig.cameras[1]``),
compute a disparity map on the rectified reference grid and turn disparities into world points
(the cloth mask is ``capture.mask``).

Conventions (see capture/README.md):

* Disparity is reported in rectified pixels and is **positive**: ``d = |x_ref - x_other|`` for a
  point seen at rectified column ``x_ref`` in the reference image and ``x_other`` in the other one
  (rows agree after rectification). Whether the reference camera is the left or the right one of the
  rectified pair is recorded by :attr:`Rectification.ref_is_left`; :func:`disparity_to_points`
  applies the sign.
* NaN marks an invalid / unknown disparity or point.
* World units are metres; camera extrinsics map world -> camera, ``X_cam = R @ X_world + t``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:  # capture.rig is imported only for type hints; any object with the fields works
    from capture.rig import Camera, Rig

__all__ = [
    "Rectification",
    "rectify",
    "rectify_images",
    "compute_disparity",
    "disparity_to_points",
    "rectify_points_to_pixels",
]


@dataclass(frozen=True)
class Rectification:
    """Rectifying transforms of the reference/partner camera pair.

    size: (width, height) of the rectified images, pixels.
    map_ref, map_other: ``cv2.remap`` maps (two (H, W) float32 arrays each) from rectified pixels
        to original image pixels of camera 0 and camera 1.
    R_ref: (3, 3) rotation from the unrectified camera-0 frame to the rectified frame (R1 of
        ``cv2.stereoRectify``).
    P_ref, P_other: (3, 4) projections of rectified-frame points (metres) to rectified pixels.
    Q: (4, 4) disparity-to-depth matrix of ``cv2.stereoRectify`` (signed disparity x_ref - x_other).
    cam_ref: the original camera 0, for the rectified -> world transform.
    """

    size: tuple[int, int]
    map_ref: tuple[np.ndarray, np.ndarray]
    map_other: tuple[np.ndarray, np.ndarray]
    R_ref: np.ndarray
    P_ref: np.ndarray
    P_other: np.ndarray
    Q: np.ndarray
    cam_ref: "Camera"

    @property
    def ref_is_left(self) -> bool:
        """True if the reference camera is the left one of the rectified pair.

        ``P_other[0, 3] = f * Tx`` with ``Tx`` the partner's x offset expressed as in OpenCV
        (``Tx < 0`` when the partner sits to the right, i.e. the reference is the left camera).
        """
        return bool(self.P_other[0, 3] < 0)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the rectified grid."""
        return (int(self.size[1]), int(self.size[0]))


# ----------------------------------------------------------------------------------------------
# rectification
# ----------------------------------------------------------------------------------------------


def _camera_arrays(cam, which: str):
    """Validated float64 (K, dist, R, t, (w, h)) of one camera; ValueError naming ``which``."""
    K = np.asarray(cam.K, dtype=np.float64)
    dist = np.asarray(cam.dist, dtype=np.float64).ravel()
    R = np.asarray(cam.R, dtype=np.float64)
    t = np.asarray(cam.t, dtype=np.float64).ravel()
    if K.shape != (3, 3):
        raise ValueError(f"rig camera {which}: K must be (3, 3), got {K.shape}")
    if dist.size not in (4, 5, 8, 12, 14):
        raise ValueError(f"rig camera {which}: dist must have 4, 5, 8, 12 or 14 OpenCV coefficients, got {dist.size}")
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"rig camera {which}: R must be a (3, 3) rotation matrix, got {R.tolist()}")
    if t.shape != (3,):
        raise ValueError(f"rig camera {which}: t must have 3 entries, got shape {t.shape}")
    size = tuple(int(s) for s in cam.image_size)
    if len(size) != 2 or min(size) <= 0:
        raise ValueError(f"rig camera {which}: image_size must be (width, height) > 0, got {cam.image_size}")
    return K, dist, R, t, size


def rectify(rig: "Rig", *, alpha: float = 0.0) -> Rectification:
    """Rectify ``rig.cameras[0]`` (reference) with ``rig.cameras[1]`` (its stereo partner).

    Uses ``cv2.stereoRectify`` with ``CALIB_ZERO_DISPARITY`` (equal principal points, so the
    disparity of a point at infinity is 0) and ``cv2.initUndistortRectifyMap`` for the remap
    tables. ``alpha`` is OpenCV's free-scaling parameter: 0 keeps only valid pixels (no black
    border), 1 keeps every source pixel. The rectified images have the cameras' image size.

    Raises ValueError if the rig has fewer than two cameras, the two image sizes differ, a camera
    is malformed, or the baseline is mainly vertical (rectified epipolar lines would be columns).
    """
    cams = tuple(getattr(rig, "cameras", ()))
    if len(cams) < 2:
        raise ValueError(f"rig: need at least 2 cameras (reference + stereo partner), got {len(cams)}")
    K0, d0, R0, t0, size0 = _camera_arrays(cams[0], f"0 ({cams[0].name!r})")
    K1, d1, R1, t1, size1 = _camera_arrays(cams[1], f"1 ({cams[1].name!r})")
    if size0 != size1:
        raise ValueError(f"rig: cameras 0 and 1 must share image_size for rectification, got {size0} and {size1}")
    # Relative pose camera 0 -> camera 1: X1 = R1 X_w + t1 = R1 R0^T (X0 - t0) + t1.
    R_rel = R1 @ R0.T
    T_rel = t1 - R_rel @ t0
    if np.linalg.norm(T_rel) == 0:
        raise ValueError("rig: cameras 0 and 1 have the same optical centre (zero baseline)")
    R1r, R2r, P1, P2, Q, _, _ = cv2.stereoRectify(
        K0, d0, K1, d1, size0, R_rel, T_rel.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=float(alpha)
    )
    if abs(P2[1, 3]) > abs(P2[0, 3]):
        raise ValueError(
            "rig: the baseline between cameras 0 and 1 is mainly vertical; only horizontal stereo "
            "(epipolar lines along rows) is supported"
        )
    map_ref = cv2.initUndistortRectifyMap(K0, d0, R1r, P1, size0, cv2.CV_32FC1)
    map_other = cv2.initUndistortRectifyMap(K1, d1, R2r, P2, size0, cv2.CV_32FC1)
    return Rectification(
        size=size0,
        map_ref=(map_ref[0], map_ref[1]),
        map_other=(map_other[0], map_other[1]),
        R_ref=np.asarray(R1r, dtype=np.float64),
        P_ref=np.asarray(P1, dtype=np.float64),
        P_other=np.asarray(P2, dtype=np.float64),
        Q=np.asarray(Q, dtype=np.float64),
        cam_ref=cams[0],
    )


def _check_grey(img, name: str, shape=None) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"{name}: expected a (H, W) uint8 greyscale image, got shape {img.shape} dtype {img.dtype}")
    if shape is not None and img.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {img.shape}")
    return img


def rectify_images(rect: Rectification, img_ref, img_other) -> tuple[np.ndarray, np.ndarray]:
    """Warp an original (reference, partner) image pair onto the rectified grids.

    img_ref, img_other: (h, w) uint8 greyscale images of cameras 0 and 1, (w, h) = image_size.
    Returns the two (H, W) uint8 rectified images (bilinear interpolation, black outside).
    """
    shape = rect.shape
    a = _check_grey(img_ref, "img_ref", shape)
    b = _check_grey(img_other, "img_other", shape)
    out_a = cv2.remap(a, rect.map_ref[0], rect.map_ref[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    out_b = cv2.remap(b, rect.map_other[0], rect.map_other[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return out_a, out_b


# ----------------------------------------------------------------------------------------------
# disparity
# ----------------------------------------------------------------------------------------------

# cv2.StereoBM writes a sub-pixel disparity as floor((256 D + delta + 15) / 16) sixteenths of a
# pixel (D the integer disparity, delta its equiangular-fit offset in 1/256 px): the next
# sixteenth up, on average 15/32 of a sixteenth above the estimate. compute_disparity subtracts
# that mean, BM_ROUNDING_BIAS = 15/512 px; left in, it made every "sad" disparity ~0.03 px too
# large, every depth ~0.05 % too short at 60 px of disparity, and the captured cloth as much
# smaller than the true one.
BM_ROUNDING_BIAS = 15.0 / 512.0


def compute_disparity(
    rect_ref_img,
    rect_other_img,
    *,
    method: str = "sad",
    block_size: int = 7,
    num_disparities: int = 64,
    min_disparity: int = 0,
    ref_is_left: bool = True,
    integer: bool = True,
    uniqueness_ratio: int = 15,
    texture_threshold: int = 10,
    speckle_window: int = 100,
    speckle_range: int = 2,
    pad_left: bool = True,
) -> np.ndarray:
    """Disparity map on the rectified reference grid.

    rect_ref_img, rect_other_img: (H, W) uint8 rectified images (reference, partner).
    method: "sad" = ``cv2.StereoBM`` (sum of absolute differences over a ``block_size`` square
        window of x-Sobel prefiltered images; the thesis used SAD with a 7x7 window, §6), or
        "sgbm" = ``cv2.StereoSGBM`` (semi-global matching, 3-way mode, P1 = 8 b^2, P2 = 32 b^2).
    num_disparities: search range, a positive multiple of 16; disparities searched are
        ``min_disparity .. min_disparity + num_disparities - 1``.
    ref_is_left: pass ``rect.ref_is_left``. When the reference is the right camera both images
        are mirrored so that OpenCV's left-image convention applies, then the result is mirrored back.
    integer: round to whole pixels as the thesis' SAD system did (§4: "most disparity maps are only
        computed to integer precision"); ``False`` keeps OpenCV's 1/16-pixel estimate ("sad":
        less ``BM_ROUNDING_BIAS``, the mean of StereoBM's rounding up to a sixteenth).
    uniqueness_ratio, texture_threshold, speckle_window, speckle_range: OpenCV validity filters
        ("conservative settings yielded a sparse but reliable disparity map", §6).
        ``texture_threshold`` only applies to "sad".
    pad_left: edge-pad the images on the left before matching so that the first
        ``min_disparity + num_disparities`` columns, which OpenCV leaves invalid, get estimates
        wherever their match lies inside the partner image.

    Returns (H, W) float32 positive disparity in pixels, NaN where invalid.
    """
    a = _check_grey(rect_ref_img, "rect_ref_img")
    b = _check_grey(rect_other_img, "rect_other_img", a.shape)
    if method not in ("sad", "sgbm"):
        raise ValueError(f"method: expected 'sad' or 'sgbm', got {method!r}")
    if num_disparities <= 0 or num_disparities % 16:
        raise ValueError(f"num_disparities: expected a positive multiple of 16, got {num_disparities}")
    if block_size % 2 == 0 or block_size < (5 if method == "sad" else 1) or block_size > 255:
        raise ValueError(f"block_size: expected an odd size >= {5 if method == 'sad' else 1}, got {block_size}")
    if not pad_left and a.shape[1] <= num_disparities + max(min_disparity, 0) + block_size:
        raise ValueError(
            f"rect_ref_img: width {a.shape[1]} too small for num_disparities={num_disparities}, "
            f"min_disparity={min_disparity}, block_size={block_size}"
        )
    if not ref_is_left:
        a, b = a[:, ::-1].copy(), b[:, ::-1].copy()
    # OpenCV leaves the first min_disparity + num_disparities columns invalid because the full
    # search range does not fit there. Padding both images on the left (edge-replicated) lets
    # those columns be matched against the part of the range that does fit; the pad is cropped.
    pad = max(min_disparity, 0) + num_disparities if pad_left else 0
    if pad:
        a = cv2.copyMakeBorder(a, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        b = cv2.copyMakeBorder(b, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    if method == "sad":
        matcher = cv2.StereoBM.create(numDisparities=num_disparities, blockSize=block_size)
        matcher.setTextureThreshold(int(texture_threshold))
    else:
        matcher = cv2.StereoSGBM.create(
            minDisparity=min_disparity,
            numDisparities=num_disparities,
            blockSize=block_size,
            P1=8 * block_size * block_size,
            P2=32 * block_size * block_size,
            disp12MaxDiff=1,
            mode=cv2.StereoSGBM_MODE_SGBM_3WAY,
        )
    matcher.setMinDisparity(int(min_disparity))
    matcher.setUniquenessRatio(int(uniqueness_ratio))
    matcher.setSpeckleWindowSize(int(speckle_window))
    matcher.setSpeckleRange(int(speckle_range))
    raw = matcher.compute(a, b)  # int16, 16 * disparity; invalid = 16 * (min_disparity - 1)
    disp = raw.astype(np.float32) / 16.0
    if method == "sad":
        disp -= np.float32(BM_ROUNDING_BIAS)
    disp[raw < 16 * min_disparity] = np.nan
    disp = disp[:, pad:]
    if integer:
        disp = np.round(disp)
    if not ref_is_left:
        disp = disp[:, ::-1].copy()
    return disp


# ----------------------------------------------------------------------------------------------
# 3D
# ----------------------------------------------------------------------------------------------


def disparity_to_points(disparity, rect: Rectification) -> np.ndarray:
    """World points of every pixel of the rectified reference grid.

    disparity: (H, W) float positive disparity, pixels, NaN where invalid.
    Returns (H, W, 3) float64 world coordinates, metres, NaN where disparity is NaN or <= 0.

    [X Y Z W]^T = Q [x y d_signed 1]^T gives the point in the rectified camera-0 frame
    (``d_signed = d`` when the reference is the left camera, ``-d`` otherwise); undo the
    rectifying rotation (X_cam = R_ref^T X_rect) and the extrinsics (X_world = R^T (X_cam - t)).
    """
    d = np.asarray(disparity, dtype=np.float64)
    if d.shape != rect.shape:
        raise ValueError(f"disparity: expected shape {rect.shape} (rectified grid H, W), got {d.shape}")
    h, w = d.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    sign = 1.0 if rect.ref_is_left else -1.0
    hom = np.stack([xs, ys, sign * d, np.ones_like(d)], axis=-1) @ rect.Q.T
    R = np.asarray(rect.cam_ref.R, dtype=np.float64)
    t = np.asarray(rect.cam_ref.t, dtype=np.float64).ravel()
    with np.errstate(invalid="ignore", divide="ignore"):
        bad = ~np.isfinite(d) | (d <= 0) | ~(hom[..., 3] > 0)
        x_rect = hom[..., :3] / hom[..., 3:4]
        # Row-vector form: X_cam = X_rect @ R_ref (= R_ref^T X_rect); X_world = (X_cam - t) @ R.
        x_world = (x_rect @ rect.R_ref - t) @ R
    x_world[bad] = np.nan
    return x_world


def rectify_points_to_pixels(rect: Rectification, X_world, *, camera: int = 0) -> np.ndarray:
    """Rectified pixel coordinates of world points.

    X_world: (N, 3) float world points, metres.
    camera: 0 for the reference rectified grid (P_ref), 1 for the partner's (P_other).
    Returns (N, 2) float64 (x, y) rectified pixels; NaN for points behind the camera.
    The disparity of a point is ``|x_ref - x_other|`` (rows agree).
    """
    X = np.asarray(X_world, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"X_world: expected (N, 3) world points, got shape {X.shape}")
    if camera not in (0, 1):
        raise ValueError(f"camera: expected 0 (reference) or 1 (partner), got {camera!r}")
    R = np.asarray(rect.cam_ref.R, dtype=np.float64)
    t = np.asarray(rect.cam_ref.t, dtype=np.float64).ravel()
    x_rect = (X @ R.T + t) @ rect.R_ref.T
    P = rect.P_ref if camera == 0 else rect.P_other
    hom = x_rect @ P[:, :3].T + P[:, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        px = hom[:, :2] / hom[:, 2:3]
    px[~(hom[:, 2] > 0)] = np.nan
    return px
