"""Seed-and-grow matching (thesis §5.2) against exact synthetic (u, v)."""

import cv2
import numpy as np
import pytest

from capture.features import Features, detect_capture_features, detect_reference_features
from capture.geodesic import sample_points
from capture.seed_and_grow import reference_index, ring_radii, scale_tiers, seed_and_grow
from tests.capture.match_fixtures import make_frame


@pytest.fixture(scope="module")
def fold():
    frame = make_frame("fold", tilt_deg=30.0, seed=0)
    ref = detect_reference_features(frame.reference)
    cap = detect_capture_features(frame.image, frame.mask)
    matches = seed_and_grow(cap, ref, frame.points, frame.mask,
                            metres_per_pixel=frame.metres_per_pixel)
    return frame, ref, cap, matches


def _errors_mm(frame, matches):
    return np.linalg.norm(frame.uv_at(matches.cap_xy) - matches.uv, axis=1) * 1000.0


def test_precision_against_exact_uv(fold):
    frame, ref, cap, m = fold
    err = _errors_mm(frame, m)
    assert len(m) > 0.4 * len(cap)
    assert (err < 2.0).mean() >= 0.95


def test_matches_are_one_to_one_and_consistent(fold):
    frame, ref, cap, m = fold
    assert len(np.unique(m.cap_index)) == len(m)
    assert len(np.unique(m.ref_index)) == len(m)
    np.testing.assert_array_equal(m.cap_xy, cap.xy[m.cap_index])
    np.testing.assert_allclose(m.uv, ref.xy[m.ref_index] * frame.metres_per_pixel)
    np.testing.assert_allclose(m.xyz, sample_points(frame.points, m.cap_xy))
    assert np.isfinite(m.xyz).all()
    sizes = np.bincount(m.seed_group)
    assert (sizes[sizes > 0] >= 3).all()


def test_beats_plain_feature_space_matching(fold):
    # The stretch/compression constraints find more correct matches than Lowe's ratio test
    # alone (the brute-force matching the thesis wants to avoid relying on).
    frame, ref, cap, m = fold
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(cap.desc, ref.desc, k=2)
    pairs = np.array([(a.queryIdx, a.trainIdx) for a, b in knn if a.distance < 0.8 * b.distance])
    err_plain = np.linalg.norm(frame.uv_at(cap.xy[pairs[:, 0]])
                               - ref.xy[pairs[:, 1]] * frame.metres_per_pixel, axis=1) * 1000
    assert (_errors_mm(frame, m) < 2.0).sum() > 1.1 * (err_plain < 2.0).sum()


def test_oblique_views_add_matches_on_tilted_surface():
    frame = make_frame("flat", tilt_deg=60.0, seed=1)
    cap = detect_capture_features(frame.image, frame.mask)
    counts = {}
    for oblique in (False, True):
        ref = detect_reference_features(frame.reference, oblique=oblique)
        m = seed_and_grow(cap, ref, frame.points, frame.mask,
                          metres_per_pixel=frame.metres_per_pixel)
        good = _errors_mm(frame, m) < 2.0
        counts[oblique] = good.sum()
        if oblique:
            assert good.mean() > 0.9
            assert (ref.view[m.ref_index[good]] > 0).mean() > 0.5
    assert counts[True] > 2 * counts[False]


def test_ring_radii_follow_eq_5_3():
    g = np.array([0.02, 0.02])
    inner, outer = ring_radii(g, np.array([False, True]), metres_per_pixel=0.001, k_s=0.1,
                              position_tol=0.0, occluded_outer_factor=3.0)
    np.testing.assert_allclose(inner, 20.0 / 1.1)
    np.testing.assert_allclose(outer[0], 20.0 / 0.9)
    # Across an occlusion only the stretch constraint bounds the ring.
    np.testing.assert_allclose(outer[1], 60.0)


def test_scale_tiers_are_disjoint_and_decreasing():
    scale = np.array([30.0, 2.0, 12.0, 5.0, 29.0, 3.5, 8.0])
    tiers = scale_tiers(scale, min_seed_scale=3.0, tier_ratio=2.0)
    flat = np.concatenate(tiers)
    assert len(np.unique(flat)) == len(flat)
    assert 1 not in flat                       # below the minimum seed scale
    assert flat[0] == 0 and set(tiers[0]) == {0, 4}
    assert all(scale[a].min() >= scale[b].max() for a, b in zip(tiers, tiers[1:]))


def test_progress_bar(fold, capsys):
    frame, ref, cap, _ = fold
    seed_and_grow(cap, ref, frame.points, frame.mask, metres_per_pixel=frame.metres_per_pixel,
                  progress=True)
    assert "seed-and-grow" in capsys.readouterr().err


def test_bad_inputs(fold):
    frame, ref, cap, _ = fold
    empty = Features(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 128), np.float32),
                     np.zeros(0, int))
    kw = dict(metres_per_pixel=frame.metres_per_pixel)
    with pytest.raises(ValueError, match="cap: no features"):
        seed_and_grow(empty, ref, frame.points, frame.mask, **kw)
    with pytest.raises(ValueError, match="ref: no features"):
        seed_and_grow(cap, empty, frame.points, frame.mask, **kw)
    with pytest.raises(ValueError, match="mask"):
        seed_and_grow(cap, ref, frame.points, frame.mask[:-1], **kw)
    with pytest.raises(ValueError, match="points"):
        seed_and_grow(cap, ref, frame.points[..., :2], frame.mask, **kw)
    with pytest.raises(ValueError, match="metres_per_pixel"):
        seed_and_grow(cap, ref, frame.points, frame.mask, metres_per_pixel=0.0)
    with pytest.raises(ValueError, match="k_s"):
        seed_and_grow(cap, ref, frame.points, frame.mask, k_s=1.5, **kw)


def test_growth_crosses_an_occluding_fold_with_stretch_constraint_only():
    # A Z-fold hides a band of cloth: across the fold g~ underestimates g, so the compression
    # constraint must be dropped there (§5.2).  Then one seed grows over both visible panels;
    # keeping the compression bound (outer factor 1) stops the correct growth at the fold (a
    # few wrong matches may still hop across; verification removes those).
    frame = make_frame("overhang", tilt_deg=0.0, seed=0)
    ref = detect_reference_features(frame.reference)
    cap = detect_capture_features(frame.image, frame.mask)
    U = (frame.reference.shape[1] - 1) * frame.metres_per_pixel
    spans = {}
    for factor in (3.0, 1.0):
        m = seed_and_grow(cap, ref, frame.points, frame.mask,
                          metres_per_pixel=frame.metres_per_pixel, occluded_outer_factor=factor)
        good = _errors_mm(frame, m) < 2.0
        assert good.mean() >= 0.95
        u = m.uv[:, 0] / U
        spans[factor] = max(np.ptp(u[good & (m.seed_group == g)])
                            for g in np.unique(m.seed_group[good]))
    assert spans[3.0] > 0.9
    assert spans[1.0] < 0.5


def test_prebuilt_reference_index_gives_the_same_matches(fold):
    frame, ref, cap, m = fold
    kw = dict(metres_per_pixel=frame.metres_per_pixel)
    b = seed_and_grow(cap, ref, frame.points, frame.mask, index=reference_index(ref), **kw)
    np.testing.assert_array_equal(b.cap_index, m.cap_index)
    np.testing.assert_array_equal(b.ref_index, m.ref_index)
    half = Features(*(getattr(ref, k)[: len(ref) // 2] for k in ("xy", "scale", "angle", "desc", "view")))
    with pytest.raises(ValueError, match="index: expected reference_index"):
        seed_and_grow(cap, ref, frame.points, frame.mask, index=reference_index(half), **kw)
