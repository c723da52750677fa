"""capture.subpixel: bounded Laplacian sub-pixel estimation (thesis §4.2)."""

import numpy as np
import pytest

from capture.subpixel import laplacian_matrix, objective, subpixel_refine


def smooth_surface(n):
    y, x = np.mgrid[0:n, 0:n].astype(np.float64)
    return 20 + 0.03 * x + 0.02 * y + 4 * np.sin(2 * np.pi * x / 180 + 0.3) * np.cos(2 * np.pi * y / 150)


def rms(a):
    return float(np.sqrt(np.mean(np.square(a))))


def test_laplacian_matrix_adjusts_neighbour_counts():
    valid = np.array([[1, 1, 0], [1, 1, 1], [0, 1, 1]], bool)
    A = laplacian_matrix(valid).toarray()
    # Row-major numbering of valid pixels: (0,0)=0 (0,1)=1 (1,0)=2 (1,1)=3 (1,2)=4 (2,1)=5 (2,2)=6
    np.testing.assert_array_equal(np.diag(A), [-2, -2, -2, -4, -2, -2, -2])
    np.testing.assert_array_equal(A.sum(axis=1), 0)  # Fig. 4.5: rows sum to zero
    np.testing.assert_array_equal(A, A.T)
    assert A[3, 1] == A[3, 2] == A[3, 4] == A[3, 5] == 1 and A[0, 4] == 0


def test_refinement_of_quantised_surface_reduces_error_within_bound():
    n = 96
    truth = smooth_surface(n)
    q = np.round(truth)
    region = np.ones((n, n), bool)
    out = subpixel_refine(q, region)
    assert out.shape == (n, n) and out.dtype == np.float64
    assert np.all(np.abs(out - q) <= 0.5 + 1e-12)
    before, after = rms(q - truth), rms(out - truth)
    assert before > 0.25
    assert after < 0.3 * before
    assert rms((out - truth)[6:-6, 6:-6]) < 0.05
    assert objective(out, region) < 0.2 * objective(q, region)


def test_invalid_and_out_of_region_pixels_are_excluded():
    n = 64
    truth = smooth_surface(n)
    q = np.round(truth)
    q[20:30, 20:30] = np.nan
    region = np.ones((n, n), bool)
    region[:, 50:] = False
    out = subpixel_refine(q, region)
    assert np.isnan(out[20:30, 20:30]).all() and np.isnan(out[:, 50:]).all()
    ok = region & np.isfinite(q)
    assert np.isfinite(out[ok]).all()
    # The out-of-region data must not influence the result.
    q2 = q.copy()
    q2[:, 50:] = 1000.0
    np.testing.assert_allclose(subpixel_refine(q2, region), out, atol=1e-12, equal_nan=True)


def test_fista_matches_lsq_linear_on_tiny_problem():
    n = 20
    truth = smooth_surface(60)[::3, ::3][:n, :n]  # steeper, more level-set boundaries
    q = np.round(truth)
    region = np.ones((n, n), bool)
    region[:4, :5] = False
    fista = subpixel_refine(q, region, tol=1e-9, max_iter=20000)
    ref = subpixel_refine(q, region, method="lsq_linear")
    f_fista, f_ref = objective(fista, region), objective(ref, region)
    assert f_ref < 0.5 * objective(q, region)
    assert abs(f_fista - f_ref) <= 1e-6 * f_ref + 1e-10
    np.testing.assert_allclose(fista[region], ref[region], atol=1e-3)


def test_delta_scales_the_problem():
    n = 48
    q = np.round(smooth_surface(n))
    region = np.ones((n, n), bool)
    a = subpixel_refine(q, region, tol=1e-8)
    b = subpixel_refine(2.0 * q, region, delta=2.0, tol=1e-8)
    np.testing.assert_allclose(b, 2.0 * a, atol=1e-4)
    assert np.all(np.abs(b - 2.0 * q) <= 1.0 + 1e-12)


def test_bad_inputs_raise_clear_errors():
    d = np.zeros((10, 10))
    region = np.ones((10, 10), bool)
    with pytest.raises(ValueError, match="region: expected shape"):
        subpixel_refine(d, region[:, :-1])
    with pytest.raises(ValueError, match="region: expected a bool"):
        subpixel_refine(d, region.astype(int))
    with pytest.raises(ValueError, match="delta"):
        subpixel_refine(d, region, delta=0)
    with pytest.raises(ValueError, match="method"):
        subpixel_refine(d, region, method="newton")
    with pytest.raises(ValueError, match="disparity"):
        subpixel_refine(np.zeros(10), np.ones(10, bool))


def test_stats_report_levels_and_tol_controls_accuracy():
    n = 64
    q = np.round(smooth_surface(n))
    region = np.ones((n, n), bool)
    loose, tight = [], []
    a = subpixel_refine(q, region, tol=1e-2, stats=loose)
    b = subpixel_refine(q, region, tol=1e-9, max_iter=20000, stats=tight)
    assert [s["pixels"] for s in loose] == [256, 1024, 4096]  # coarsest first, 2x2 blocks
    assert all(s["iterations"] <= 3000 for s in loose)
    assert sum(s["iterations"] for s in tight) > sum(s["iterations"] for s in loose)
    assert objective(b, region) < objective(a, region)


def test_coarse_bounds_intersect_children_boxes():
    from capture.subpixel import _coarsen_bounds

    valid = np.ones((2, 4), bool)
    valid[1, 3] = False
    d = np.array([[10.0, 10.0, 10.0, 12.0], [9.0, 10.0, 10.0, 0.0]])
    lo_c, hi_c, vc = _coarsen_bounds(d - 0.5, d + 0.5, valid)
    assert vc.tolist() == [[True, True]]
    # left block: one pixel a step lower pins the block to the mid-level 9.5
    assert lo_c[0, 0] == hi_c[0, 0] == 9.5
    # right block: a two-step jump leaves no common value; the mean box is used (invalid pixel ignored)
    np.testing.assert_allclose([lo_c[0, 1], hi_c[0, 1]], [32 / 3 - 0.5, 32 / 3 + 0.5])


def test_reject_outliers_marks_whole_step_errors_only():
    from capture.subpixel import reject_outliers

    h, w = 60, 80
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.round(30.05 + 0.3 * x + 0.2 * y)  # a sloped, correctly rounded surface (no ties): nothing to reject
    region = np.ones((h, w), bool)
    region[:, 70:] = False
    d[20, 25] = np.nan
    inner = np.zeros((h, w), bool)
    inner[8:-8, 8:62] = True  # the median's flat edge extension loses slope pixels near the edges
    np.testing.assert_array_equal(np.isnan(reject_outliers(d, region))[inner], np.isnan(d)[inner])
    assert np.isnan(reject_outliers(d, region)[~region]).all()
    # A flat surface (as frame 0 of the synthetic corner lift) with whole-step errors: exactly those go.
    bad = np.where(region, 40.0, np.nan)
    bad[30, 40] += 1.0  # isolated +1
    bad[10:13, 20:23] -= 1.0  # a 3x3 patch of -1
    bad[50, 60] += 3.0
    bad[2, 3] -= 1.0  # at the image corner
    out = reject_outliers(bad, region)
    wrong = np.zeros((h, w), bool)
    wrong[30, 40] = wrong[50, 60] = wrong[2, 3] = True
    wrong[10:13, 20:23] = True
    np.testing.assert_array_equal(np.isnan(out), wrong | ~region)
    np.testing.assert_array_equal(out[~np.isnan(out)], bad[~np.isnan(out)])
    # a 3x3 window cannot outvote a 3x3 patch
    assert np.isfinite(reject_outliers(bad, region, size=3)[11, 21])
    # non-integer input takes the generic median path and gives the same answer here
    np.testing.assert_array_equal(np.isnan(reject_outliers(bad + 0.25, region)), np.isnan(out))
    with pytest.raises(ValueError, match="size"):
        reject_outliers(bad, region, size=4)
