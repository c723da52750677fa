"""Dense (u, v) by recursive geodesic-midpoint subdivision (thesis §5.4, Fig. 5.7)."""

import numpy as np
import pytest

from capture.parameterise import parameterise
from tests.capture.match_fixtures import make_frame


def _exact_features(frame, n, seed):
    """n features at random cloth positions with their exact (u, v)."""
    rng = np.random.default_rng(seed)
    ys, xs = np.nonzero(frame.mask)
    sel = rng.choice(len(xs), n, replace=False)
    xy = np.stack([xs[sel], ys[sel]], 1) + rng.uniform(-0.5, 0.5, (n, 2))
    uv = frame.uv_at(xy)
    ok = np.isfinite(uv).all(axis=1)
    return xy[ok], uv[ok]


def _rms_mm(uv_map, truth):
    d = np.linalg.norm(uv_map - truth, axis=2)
    return 1000.0 * np.sqrt(np.nanmean(d ** 2))


@pytest.fixture(scope="module")
def tilted_cylinder():
    return make_frame("cylinder", tilt_deg=40.0, seed=5)


def test_geodesic_beats_capture_space_on_tilted_curved_patch(tilted_cylinder):
    f = tilted_cylinder
    xy, uv = _exact_features(f, 120, seed=0)
    geo = parameterise(xy, uv, f.points, f.mask, method="geodesic")
    cap = parameterise(xy, uv, f.points, f.mask, method="capture_space")
    both = np.isfinite(geo[..., 0]) & np.isfinite(cap[..., 0])
    assert both.sum() > 0.8 * f.mask.sum()
    np.testing.assert_array_equal(np.isfinite(geo[..., 0]), np.isfinite(cap[..., 0]))
    rms_geo, rms_cap = _rms_mm(geo, f.uv), _rms_mm(cap, f.uv)
    assert rms_geo < 1.0
    assert rms_geo < 0.5 * rms_cap


def test_fronto_parallel_plane_is_reproduced_by_both_methods():
    # On a fronto-parallel plane (u, v) is affine in capture space and geodesic midpoints are
    # capture midpoints, so both methods are exact.
    f = make_frame("flat", tilt_deg=0.0, seed=6)
    xy, uv = _exact_features(f, 60, seed=1)
    for method in ("geodesic", "capture_space"):
        out = parameterise(xy, uv, f.points, f.mask, method=method)
        assert _rms_mm(out, f.uv) < 1e-3


def test_feature_values_are_kept_and_outside_is_nan(tilted_cylinder):
    f = tilted_cylinder
    xy, _ = _exact_features(f, 80, seed=2)
    xy = np.unique(np.round(xy), axis=0)   # on pixel centres: their own (u, v) must come back
    uv = f.uv_at(xy)
    assert np.isfinite(uv).all()
    out = parameterise(xy, uv, f.points, f.mask)
    got = out[xy[:, 1].astype(int), xy[:, 0].astype(int)]
    np.testing.assert_allclose(got, uv, atol=1e-9)
    assert np.isnan(out[~f.mask]).all()


def test_bad_inputs(tilted_cylinder):
    f = tilted_cylinder
    xy, uv = _exact_features(f, 20, seed=3)
    with pytest.raises(ValueError, match="uv"):
        parameterise(xy, uv[:-1], f.points, f.mask)
    with pytest.raises(ValueError, match="mask"):
        parameterise(xy, uv, f.points, f.mask[:, :-1])
    with pytest.raises(ValueError, match="points"):
        parameterise(xy, uv, f.points[..., :2], f.mask)
    with pytest.raises(ValueError, match="method"):
        parameterise(xy, uv, f.points, f.mask, method="nearest")
    with pytest.raises(ValueError, match="at least 3"):
        parameterise(xy[:2], uv[:2], f.points, f.mask)
    with pytest.raises(ValueError, match="collinear"):
        line = np.stack([np.arange(5.0) + 100, np.arange(5.0) + 100], 1)
        parameterise(line, np.zeros((5, 2)), f.points, f.mask)
