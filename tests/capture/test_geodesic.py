"""Approximate geodesic distance g~ (Eq. 5.4), occlusion detection and geodesic midpoints."""

import numpy as np
import pytest

from capture.geodesic import (
    geodesic_distance, geodesic_midpoint, pixel_footprint, sample_points,
)
from tests.capture.match_fixtures import make_frame


def _rays(H, W, f):
    """Normalised image coordinates (x/z, y/z) of every pixel centre of a pinhole camera."""
    gx, gy = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    return (gx - (W - 1) / 2) / f, (gy - (H - 1) / 2) / f


def tilted_plane(H=240, W=320, f=800.0, tilt_deg=60.0, depth=1.0):
    """Plane through (0, 0, depth) with normal tilted by tilt_deg about y; (H, W, 3) points."""
    dx, dy = _rays(H, W, f)
    a = np.deg2rad(tilt_deg)
    n = np.array([np.sin(a), 0.0, -np.cos(a)])
    d = np.stack([dx, dy, np.ones_like(dx)], axis=2)
    t = (depth * n[2]) / (d @ n)
    return t[..., None] * d


def step_surface(H=240, W=320, f=300.0):
    """Fronto-parallel plane at z = 1 m left of the middle column, z = 1.2 m right of it."""
    dx, dy = _rays(H, W, f)
    z = np.where(np.arange(W)[None, :] < W // 2, 1.0, 1.2) * np.ones((H, 1))
    return np.stack([dx * z, dy * z, z], axis=2)


@pytest.fixture(scope="module")
def cylinder():
    return make_frame("cylinder", tilt_deg=0.0, seed=4)


def test_cylinder_geodesic_within_few_percent(cylinder):
    f = cylinder
    rng = np.random.default_rng(0)
    ys, xs = np.nonzero(f.mask)
    # Keep away from the silhouette, where the surface is seen edge-on.
    inner = (xs > xs.min() + 40) & (xs < xs.max() - 40) & (ys > ys.min() + 10) & (ys < ys.max() - 10)
    xs, ys = xs[inner], ys[inner]
    # Pairs mostly across the bend (along x), where the cylinder's curvature matters.
    i = rng.choice(len(xs), 400)
    c1 = np.stack([xs[i], ys[i]], 1).astype(float)
    c2 = c1 + np.stack([rng.choice([-1, 1], 400) * rng.uniform(50, 120, 400),
                        rng.uniform(-30, 30, 400)], 1)
    ok = (c2[:, 0] > xs.min()) & (c2[:, 0] < xs.max()) & (c2[:, 1] > ys.min()) & (c2[:, 1] < ys.max())
    c1, c2 = c1[ok], c2[ok]
    assert len(c1) > 100
    g, occ = geodesic_distance(f.points, c1, c2)
    # The sheet is developable (an isometry of the flat cloth): true geodesic = |uv1 - uv2|.
    true = np.linalg.norm(f.uv_at(c1) - f.uv_at(c2), axis=1)
    rel = (g - true) / true
    assert not occ.any()
    assert np.abs(rel).max() < 0.03
    assert rel.min() > -0.005          # g~ is not shorter than the geodesic
    chord = np.linalg.norm(sample_points(f.points, c1) - sample_points(f.points, c2), axis=1)
    # The 3D chord is measurably short of the geodesic; g~ is far closer.
    deficit = np.median((true - chord) / true)
    assert deficit > 0.002
    assert np.median(np.abs(rel)) < 0.25 * deficit


def test_flat_plane_distance_is_exact_and_unoccluded_even_when_steep():
    P = tilted_plane(tilt_deg=65.0)
    c1 = np.array([[20.0, 30.0], [100.5, 200.0], [300.0, 10.0]])
    c2 = np.array([[300.0, 200.0], [101.0, 20.0], [10.0, 230.0]])
    g, occ = geodesic_distance(P, c1, c2)
    exact = np.linalg.norm(sample_points(P, c1) - sample_points(P, c2), axis=1)
    np.testing.assert_allclose(g, exact, rtol=1e-6)
    assert not occ.any()


def test_step_is_detected_as_occlusion():
    P = step_surface()
    W = P.shape[1]
    across = geodesic_distance(P, np.array([[100.0, 50.0]]), np.array([[220.0, 60.0]]))
    left = geodesic_distance(P, np.array([[10.0, 50.0]]), np.array([[W // 2 - 2.0, 200.0]]))
    right = geodesic_distance(P, np.array([[W // 2 + 1.0, 5.0]]), np.array([[W - 1.0, 230.0]]))
    assert across[1][0] and not left[1][0] and not right[1][0]


def test_unknown_surface_marks_occlusion_and_unknown_endpoint_gives_nan():
    P = tilted_plane(tilt_deg=20.0)
    P[100:110, :] = np.nan
    g, occ = geodesic_distance(P, np.array([[50.0, 50.0], [50.0, 50.0], [50.0, 105.0]]),
                               np.array([[60.0, 200.0], [60.0, 90.0], [60.0, 20.0]]))
    assert occ[0] and not occ[1]
    assert np.isfinite(g[:2]).all() and np.isnan(g[2])


def test_geodesic_midpoint_on_tilted_plane_is_3d_midpoint():
    P = tilted_plane(tilt_deg=65.0)
    c1 = np.array([[10.0, 120.0], [40.0, 20.0]])
    c2 = np.array([[310.0, 120.0], [290.0, 220.0]])
    v = geodesic_midpoint(P, c1, c2, samples_per_pixel=2.0)
    X1, X2, Xv = sample_points(P, c1), sample_points(P, c2), sample_points(P, v)
    footprint = pixel_footprint(P)
    assert np.linalg.norm(Xv - 0.5 * (X1 + X2), axis=1).max() < 0.2 * footprint
    # ... and it is far from the capture-space midpoint on such a steep plane.
    assert np.linalg.norm(v - 0.5 * (c1 + c2), axis=1).min() > 10.0
    g1, _ = geodesic_distance(P, c1, v)
    g2, _ = geodesic_distance(P, v, c2)
    np.testing.assert_allclose(g1, g2, rtol=2e-3)


def test_vectorised_equals_one_pair_at_a_time(cylinder):
    rng = np.random.default_rng(1)
    c1 = rng.uniform([60, 40], [340, 260], (20, 2))
    c2 = rng.uniform([60, 40], [340, 260], (20, 2))
    g, occ = geodesic_distance(cylinder.points, c1, c2)
    mid = geodesic_midpoint(cylinder.points, c1, c2)
    for k in range(20):
        gk, ok = geodesic_distance(cylinder.points, c1[k:k + 1], c2[k:k + 1])
        mk = geodesic_midpoint(cylinder.points, c1[k:k + 1], c2[k:k + 1])
        np.testing.assert_allclose(gk, g[k:k + 1], equal_nan=True)
        assert ok[0] == occ[k]
        np.testing.assert_allclose(mk, mid[k:k + 1])


def test_bad_inputs():
    P = tilted_plane()
    with pytest.raises(ValueError, match="points"):
        geodesic_distance(P[..., :2], np.zeros((1, 2)), np.ones((1, 2)))
    with pytest.raises(ValueError, match="c1, c2"):
        geodesic_distance(P, np.zeros((2, 2)), np.ones((3, 2)))
    with pytest.raises(ValueError, match="samples_per_pixel"):
        geodesic_midpoint(P, np.zeros((1, 2)), np.ones((1, 2)), samples_per_pixel=0)
    with pytest.raises(ValueError, match="all NaN"):
        pixel_footprint(np.full((5, 5, 3), np.nan))


def test_chunked_integration_matches_one_pass(monkeypatch):
    # geodesic_distance integrates the lines in chunks of samples; chunk boundaries must not
    # change any distance or occlusion flag (step surface: some lines cross the jump).
    import capture.geodesic as geo

    pts = step_surface()
    rng = np.random.default_rng(3)
    c1 = rng.uniform([0, 0], [319, 239], (400, 2))
    c2 = np.clip(c1 + rng.uniform(-40, 40, (400, 2)), 0, [319, 239])
    d_one, occ_one = geodesic_distance(pts, c1, c2)
    monkeypatch.setattr(geo, "_CHUNK_SAMPLES", 97)
    d_chunk, occ_chunk = geodesic_distance(pts, c1, c2)
    np.testing.assert_allclose(d_chunk, d_one, rtol=1e-12)
    np.testing.assert_array_equal(occ_chunk, occ_one)
    assert occ_one.any() and not occ_one.all()
