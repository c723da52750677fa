"""capture.diagnostics: the checker and density images show what they claim."""

import numpy as np

from capture.diagnostics import checker_image, density_image, disparity_image


def test_checker_follows_uv_and_marks_unknown():
    H, W = 40, 60
    ys, xs = np.mgrid[0:H, 0:W].astype(float)
    uv = np.stack([xs * 0.003, ys * 0.003], -1)          # 10 px per 3 cm square
    mask = np.ones((H, W), bool)
    uv[:, 50:] = np.nan                                   # cloth without (u, v)
    img = checker_image(np.full((H, W), 200, np.uint8), uv, mask, square=0.03)
    a, b = img[30, 5], img[30, 15]                        # neighbouring squares differ
    assert not np.array_equal(a, b)
    assert np.array_equal(img[30, 5], img[30, 25])        # same parity, same colour
    assert img[30, 55, 2] > 150 and img[30, 55, 0] < 150  # red tint where (u, v) is unknown


def test_density_counts_land_in_their_bins():
    ref = np.zeros((64, 64), np.uint8)
    mpp = 0.001
    matched = np.array([[0.004, 0.004]] * 5 + [[0.060, 0.004]])
    img = density_image(matched, matched[:1], ref, mpp, bin_px=16)
    assert img.shape == (64, 128, 3)
    left = img[:, :64]
    assert left[40:60, 4].sum() == 0                      # empty bin stays the faint reference (black here)
    assert left[8, 8].sum() > 0 and left[8, 56].sum() > 0
    assert not np.array_equal(left[8, 8], left[8, 56])     # 5 features vs 1 feature: different colours


def test_disparity_image_side_by_side():
    raw = np.full((60, 30), 10.0)
    raw[40:45, 5:10] = np.nan
    out = disparity_image(raw, np.full((60, 30), 10.0), np.ones((60, 30), bool))
    assert out.shape == (60, 60, 3)
    assert np.array_equal(out[42, 7], [40, 40, 40])        # hole drawn grey before filling (below the label)
    assert not np.array_equal(out[42, 37], [40, 40, 40])
