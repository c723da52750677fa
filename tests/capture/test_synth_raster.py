"""capture.synth.raster against analytic ground truth."""

import numpy as np

from capture.synth.raster import interpolate, rasterise
from capture.synth.surfaces import cloth_grid

W, H = 80, 60
K = np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]])
P0 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])


def plane(depth, half=0.5, n=4):
    uv, faces = cloth_grid(n, n, 2 * half, 2 * half)
    verts = np.column_stack([uv - half, np.full(len(uv), depth)])
    return verts, faces, uv


def pixel_rays():
    ys, xs = np.mgrid[0:H, 0:W].astype(float)
    return (xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1]


def test_fronto_parallel_plane_exact_depth_and_uv():
    verts, faces, uv = plane(2.0)
    r = rasterise(P0, (W, H), verts, faces)
    rx, ry = pixel_rays()
    inside = (np.abs(rx * 2.0) < 0.5 - 1e-9) & (np.abs(ry * 2.0) < 0.5 - 1e-9)
    assert np.array_equal(r.covered[inside], np.ones(inside.sum(), bool))   # no cracks on shared edges
    assert not r.covered[(np.abs(rx * 2) > 0.5 + 1e-9) | (np.abs(ry * 2) > 0.5 + 1e-9)].any()
    np.testing.assert_allclose(r.depth[r.covered], 2.0, atol=1e-12)
    got = interpolate(r, faces, uv)
    np.testing.assert_allclose(got[r.covered][:, 0], (rx * 2.0 + 0.5)[r.covered], atol=1e-12)
    np.testing.assert_allclose(got[r.covered][:, 1], (ry * 2.0 + 0.5)[r.covered], atol=1e-12)
    np.testing.assert_allclose(r.bary[r.covered].sum(1), 1.0, atol=1e-12)


def test_tilted_plane_perspective_correct():
    # plane z = 2 + 0.8 x (tilted about the y axis); ray (rx, ry, 1) hits it at z = 2 / (1 - 0.8 rx)
    verts, faces, uv = plane(0.0, half=0.4, n=3)
    verts[:, 2] = 2.0 + 0.8 * verts[:, 0]
    r = rasterise(P0, (W, H), verts, faces)
    rx, ry = pixel_rays()
    z = 2.0 / (1 - 0.8 * rx)
    cov = r.covered
    assert cov.sum() > 500
    np.testing.assert_allclose(r.depth[cov], z[cov], rtol=1e-10)
    pts = interpolate(r, faces, verts)
    np.testing.assert_allclose(pts[cov][:, 0], (rx * z)[cov], atol=1e-10)
    np.testing.assert_allclose(pts[cov][:, 1], (ry * z)[cov], atol=1e-10)
    got = interpolate(r, faces, uv)
    np.testing.assert_allclose(got[cov][:, 0], (rx * z + 0.4)[cov], atol=1e-10)


def test_z_buffer_keeps_nearest_surface():
    far, f_far, _ = plane(3.0, half=1.0)
    near, f_near, _ = plane(1.5, half=0.2)
    verts = np.vstack([far, near])
    faces = np.vstack([f_far, f_near + len(far)])
    for order in (faces, faces[::-1]):      # result independent of triangle order
        r = rasterise(P0, (W, H), verts, order)
        rx, ry = pixel_rays()
        in_near = (np.abs(rx * 1.5) < 0.2 - 1e-9) & (np.abs(ry * 1.5) < 0.2 - 1e-9)
        np.testing.assert_allclose(r.depth[in_near], 1.5)
        rest = r.covered & ~in_near & ((np.abs(rx * 1.5) > 0.2 + 1e-9) | (np.abs(ry * 1.5) > 0.2 + 1e-9))
        np.testing.assert_allclose(r.depth[rest], 3.0)
        tri_near = order[r.tri_id[in_near]]
        assert (tri_near >= len(far)).all()


def test_background_and_behind_camera():
    verts, faces, _ = plane(-1.0)
    r = rasterise(P0, (W, H), verts, faces)
    assert not r.covered.any() and np.isnan(r.depth).all() and (r.tri_id == -1).all()
