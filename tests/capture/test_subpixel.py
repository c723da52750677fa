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
