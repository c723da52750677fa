"""SIFT features on the reference (with §5.1 oblique views and scaled views) and on captured images."""

import cv2
import numpy as np
import pytest

from capture.features import (
    Features, detect_capture_features, detect_reference_features, oblique_transform,
)
from tests.capture.match_fixtures import line_art, make_frame


@pytest.fixture(scope="module")
def reference():
    return line_art(480, 400, seed=3)


def _ratio_matches(a: Features, b: Features, ratio=0.7):
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.desc, b.desc, k=2)
    pairs = [(m.queryIdx, m.trainIdx) for m, n in knn if m.distance < ratio * n.distance]
    return np.array(pairs, dtype=int).reshape(-1, 2)


def test_oblique_transform_compresses_along_axis():
    for axis in (0.0, 90.0, 45.0, -45.0):
        T = oblique_transform(axis)
        d = np.array([np.cos(np.deg2rad(axis)), np.sin(np.deg2rad(axis))])
        n = np.array([-d[1], d[0]])
        np.testing.assert_allclose(T @ d, 0.5 * d, atol=1e-12)
        np.testing.assert_allclose(T @ n, n, atol=1e-12)


def test_features_on_rotated_scaled_copy_are_at_mapped_positions(reference):
    h, w = reference.shape
    A = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), 30.0, 0.8)
    img = cv2.warpAffine(reference, A, (w, h), flags=cv2.INTER_AREA, borderValue=225)
    mask = cv2.warpAffine(np.full_like(reference, 255), A, (w, h), flags=cv2.INTER_NEAREST) > 0
    cap = detect_capture_features(img, mask)
    ref = detect_reference_features(reference, oblique=False)
    pairs = _ratio_matches(cap, ref)
    assert len(pairs) > 200
    predicted = ref.xy[pairs[:, 1]] @ A[:, :2].T + A[:, 2]
    err = np.linalg.norm(predicted - cap.xy[pairs[:, 0]], axis=1)
    good = err < 1.5
    assert good.mean() > 0.9
    # getRotationMatrix2D(+30) turns image content by -30 degrees in (x right, y down) coords;
    # SIFT angles follow, and sizes scale by 0.8.
    dang = (cap.angle[pairs[good, 0]] - ref.angle[pairs[good, 1]] + 180) % 360 - 180
    assert abs(np.median(dang) + 30.0) < 2.0
    assert abs(np.median(cap.scale[pairs[good, 0]] / ref.scale[pairs[good, 1]]) - 0.8) < 0.05


def test_oblique_features_map_back_to_true_reference_positions():
    # A flat sheet tilted 60 degrees: foreshortened ~1/2 horizontally, like oblique view 1.
    frame = make_frame("flat", tilt_deg=60.0, seed=1)
    cap = detect_capture_features(frame.image, frame.mask)
    ref = detect_reference_features(frame.reference)
    pairs = _ratio_matches(cap, ref)
    truth = frame.uv_at(cap.xy[pairs[:, 0]]) / frame.metres_per_pixel
    err = np.linalg.norm(ref.xy[pairs[:, 1]] - truth, axis=1)
    good = err < 3.0
    views = ref.view[pairs[good, 1]]
    # Most correct matches come from the oblique views, and they land where the truth says.
    assert good.sum() > 50
    assert (views > 0).mean() > 0.5
    straight = detect_reference_features(frame.reference, oblique=False)
    pairs0 = _ratio_matches(cap, straight)
    err0 = np.linalg.norm(straight.xy[pairs0[:, 1]]
                          - frame.uv_at(cap.xy[pairs0[:, 0]]) / frame.metres_per_pixel, axis=1)
    assert good.sum() > 2 * (err0 < 3.0).sum()


def test_reference_feature_views_and_bounds(reference):
    f = detect_reference_features(reference)
    assert f.desc.shape == (len(f), 128) and f.desc.dtype == np.float32
    assert set(np.unique(f.view)) == {0, 1, 2, 3, 4, 5, 6}
    h, w = reference.shape
    assert (f.xy >= 0).all() and (f.xy[:, 0] <= w - 1).all() and (f.xy[:, 1] <= h - 1).all()
    assert ((f.angle >= 0) & (f.angle < 360)).all()
    limited = detect_reference_features(reference, oblique=False, scales=(), max_features=100)
    assert 90 <= len(limited) <= 110
    assert set(np.unique(detect_reference_features(reference, scales=()).view)) == {0, 1, 2, 3, 4}
    with pytest.raises(ValueError, match="scales"):
        detect_reference_features(reference, scales=(1.5,))


def test_scaled_view_features_map_back_to_reference_positions(reference):
    # A half-size copy of the reference: the 0.5 view's features, mapped back, sit where the
    # copy's own features (scaled up) are, and they match it better than the full-size view.
    h, w = reference.shape
    small = cv2.resize(reference, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    cap = detect_capture_features(small, np.ones(small.shape, bool))
    ref = detect_reference_features(reference, oblique=False, scales=(0.5,))
    pairs = _ratio_matches(cap, ref)
    truth = (cap.xy[pairs[:, 0]] + 0.5) * 2.0 - 0.5
    err = np.linalg.norm(ref.xy[pairs[:, 1]] - truth, axis=1)
    half = ref.view[pairs[:, 1]] == 5
    assert half.sum() > 100 and half.mean() > 0.6
    assert np.median(err[half]) < 0.3
    scale_ratio = ref.scale[pairs[half, 1]] / cap.scale[pairs[half, 0]]
    assert abs(np.median(scale_ratio) - 2.0) < 0.1


def test_keypoints_have_no_upscaling_bias():
    # A single dark disc at a known sub-pixel centre: its SIFT keypoint must be centred on it
    # (OpenCV's default upscaling would put it about +1/4 px off in x and y).
    yy, xx = np.mgrid[0:64, 0:64].astype(float)
    errs = []
    for cx, cy in ((31.3, 30.6), (30.0, 32.0), (32.7, 31.2)):
        img = np.where((xx - cx) ** 2 + (yy - cy) ** 2 < 3.0 ** 2, 40.0, 220.0)
        img = cv2.GaussianBlur(img, (0, 0), 1.0).astype(np.uint8)
        f = detect_capture_features(img, np.ones(img.shape, bool))
        k = np.argmin(np.linalg.norm(f.xy - [cx, cy], axis=1))
        errs.append(f.xy[k] - [cx, cy])
    assert np.abs(np.mean(errs, axis=0)).max() < 0.1


def test_capture_features_only_inside_mask():
    frame = make_frame("fold", tilt_deg=20.0, seed=2)
    mask = frame.mask.copy()
    mask[:, : mask.shape[1] // 2] = False
    f = detect_capture_features(frame.image, mask)
    assert len(f) > 50
    assert (f.xy[:, 0] >= mask.shape[1] // 2 - 1).all()
    assert (f.view == 0).all()
    empty = detect_capture_features(frame.image, np.zeros_like(mask))
    assert len(empty) == 0 and empty.desc.shape == (0, 128)


def test_bad_inputs_raise_clear_errors(reference):
    with pytest.raises(ValueError, match="reference"):
        detect_reference_features(reference.astype(np.float32))
    with pytest.raises(ValueError, match="no features"):
        detect_reference_features(np.full((64, 64), 128, np.uint8))
    with pytest.raises(ValueError, match="mask"):
        detect_capture_features(reference, np.ones((10, 10), bool))
    with pytest.raises(ValueError, match="mask"):
        detect_capture_features(reference, np.ones(reference.shape, np.uint8))
    with pytest.raises(ValueError, match="image"):
        detect_capture_features(np.zeros((30, 30, 3), np.uint8), np.ones((30, 30), bool))
