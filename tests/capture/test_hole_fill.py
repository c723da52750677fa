"""capture.hole_fill: Laplace hole filling (thesis §4.1)."""

import numpy as np
import pytest

from capture.hole_fill import fill_holes

H, W = 120, 160


def grid():
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    return x, y


def test_harmonic_function_is_reproduced_in_interior_hole():
    x, y = grid()
    # x^2 - y^2 and linear terms have zero 5-point Laplacian: the discrete solution is exact.
    f = 0.002 * (x**2 - y**2) + 0.3 * x - 0.1 * y + 20.0
    d = f.copy()
    hole = (x - 80) ** 2 / 40**2 + (y - 60) ** 2 / 25**2 < 1
    d[hole] = np.nan
    region = np.zeros((H, W), bool)
    region[5:115, 10:150] = True
    d[0, 0] = 99.0  # a known value outside the region must not survive or leak in
    out = fill_holes(d, region)
    np.testing.assert_allclose(out[region], f[region], atol=1e-9)
    assert np.isnan(out[~region]).all()
    np.testing.assert_array_equal(out[region & ~hole], d[region & ~hole])


def test_hole_on_region_edge_uses_zero_flux_boundary():
    # A band of cloth; the hole spans its full height, so its top and bottom sides are the cloth
    # edge (neighbours dropped, Neumann). A function linear in x satisfies both conditions exactly.
    x, y = grid()
    f = 0.25 * x + 3.0
    region = (y >= 20) & (y < 80)
    d = f.copy()
    d[:, 60:110] = np.nan
    out = fill_holes(d, region)
    np.testing.assert_allclose(out[region], f[region], atol=1e-9)


def test_matches_thesis_explicit_diffusion():
    # Thesis §4.1 integrates dI/dt = lap(I) explicitly; its fixed point is our direct solve.
    rng = np.random.default_rng(0)
    n = 40
    region = np.ones((n, n), bool)
    region[:, :3] = False
    d = rng.normal(10, 2, (n, n))
    hole = np.zeros((n, n), bool)
    hole[8:30, 6:25] = True
    hole[20:34, 20:38] = True
    d[hole] = np.nan
    out = fill_holes(d, region)
    known = region & ~hole
    u = np.where(known, d, np.nanmean(d))
    pad_region = np.pad(region, 1)
    for _ in range(6000):
        p = np.pad(u, 1)
        nb_sum = np.zeros_like(u)
        nb_cnt = np.zeros_like(u)
        for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            sl = (slice(1 + dy, n + 1 + dy), slice(1 + dx, n + 1 + dx))
            nb_sum += np.where(pad_region[sl], p[sl], 0.0)
            nb_cnt += pad_region[sl]
        u = np.where(hole, nb_sum / np.maximum(nb_cnt, 1), u)  # Jacobi sweep of the same stencil
    np.testing.assert_allclose(out[hole], u[hole], atol=1e-6)
    assert np.isnan(out[~region]).all()


def test_hole_without_known_boundary_stays_nan():
    x, _ = grid()
    d = x.copy()
    region = np.zeros((H, W), bool)
    region[10:50, 10:60] = True  # has known pixels and a hole
    region[70:100, 90:140] = True  # separate island, no known pixel at all
    d[20:30, 20:40] = np.nan
    d[70:100, 90:140] = np.nan
    out = fill_holes(d, region)
    assert np.isnan(out[70:100, 90:140]).all()
    np.testing.assert_allclose(out[20:30, 20:40], x[20:30, 20:40], atol=1e-9)
    # No holes: known values returned as they are, NaN outside the region.
    same = fill_holes(x, region)
    np.testing.assert_array_equal(same[region], x[region])
    assert np.isnan(same[~region]).all()


def test_bad_inputs_raise_clear_errors():
    d = np.zeros((H, W))
    with pytest.raises(ValueError, match="region: expected shape"):
        fill_holes(d, np.ones((H, W + 1), bool))
    with pytest.raises(ValueError, match="region: expected a bool"):
        fill_holes(d, np.ones((H, W)))
    with pytest.raises(ValueError, match="disparity"):
        fill_holes(np.zeros((H, W, 2)), np.ones((H, W), bool))
