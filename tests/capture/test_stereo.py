"""capture.stereo: rectification, disparity of a rendered textured plane, world points."""

import cv2
import numpy as np
import pytest

from capture.rig import Camera, Rig
from capture.stereo import (
    compute_disparity,
    disparity_to_points,
    rectify,
    rectify_images,
    rectify_points_to_pixels,
)

W, H = 320, 240
K = np.array([[300.0, 0.0, 161.0], [0.0, 302.0, 118.0], [0.0, 0.0, 1.0]])

# Textured plane n . X = c in world coordinates (metres), spanned by e1, e2 from O.
PLANE_O = np.array([0.05, 0.0, 1.2])
PLANE_E1 = np.array([np.cos(0.35), 0.0, np.sin(0.35)])  # tilted about the y axis: disparity varies along x
PLANE_E2 = np.array([0.0, np.cos(0.2), np.sin(0.2)])
PLANE_N = np.cross(PLANE_E1, PLANE_E2) / np.linalg.norm(np.cross(PLANE_E1, PLANE_E2))
PLANE_C = PLANE_N @ PLANE_O
TEXEL = 0.003  # metres per texture pixel


def rot(rx, ry, rz):
    return cv2.Rodrigues(np.array([rx, ry, rz], dtype=np.float64))[0]


def make_rig(baseline=0.1):
    """Camera 0 near the origin, camera 1 displaced by ``baseline`` along world x (negative: to the
    left), both slightly rotated and distorted so rectification is not the identity."""
    R0 = rot(0.02, -0.03, 0.01)
    c0 = np.array([0.0, 0.01, 0.0])
    R1 = rot(-0.01, 0.04 * np.sign(baseline), -0.015)
    c1 = np.array([baseline, 0.0, 0.005])
    cam0 = Camera("cam0", K.copy(), np.array([-0.04, 0.01, 0.0, 0.0, 0.0]), R0, -R0 @ c0, (W, H))
    cam1 = Camera("cam1", K * [[1.01], [1.01], [1]], np.array([0.03, 0.0, 0.0, 0.0, 0.0]), R1, -R1 @ c1, (W, H))
    return Rig((cam0, cam1))


def render_plane(cam, texture):
    """Render the textured plane into ``cam`` (with its lens distortion), uint8 (H, W)."""
    th, tw = texture.shape
    S = np.array([[TEXEL, 0, -TEXEL * tw / 2], [0, TEXEL, -TEXEL * th / 2], [0, 0, 1.0]])
    Hm = cam.K @ np.column_stack([cam.R @ PLANE_E1, cam.R @ PLANE_E2, cam.R @ PLANE_O + cam.t]) @ S
    ideal = cv2.warpPerspective(texture, Hm, (W, H), flags=cv2.INTER_LINEAR)
    # Distorted image: pixel p_d shows the ideal pixel undistort(p_d).
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1)[:, None, :]
    und = cv2.undistortPoints(pts, cam.K, cam.dist, P=cam.K).reshape(H, W, 2).astype(np.float32)
    return cv2.remap(ideal, und[..., 0], und[..., 1], cv2.INTER_LINEAR)


def plane_points_on_grid(rect):
    """World point of the plane seen at every rectified reference pixel, (H, W, 3)."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    Kr = rect.P_ref[:, :3]
    rays_rect = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(Kr).T
    cam = rect.cam_ref
    centre = -cam.R.T @ cam.t
    dirs = rays_rect @ rect.R_ref @ cam.R  # rectified -> camera -> world directions (row vectors)
    lam = (PLANE_C - PLANE_N @ centre) / (dirs @ PLANE_N)
    return centre + lam[..., None] * dirs


@pytest.fixture(scope="module")
def texture():
    rng = np.random.default_rng(0)
    tex = rng.uniform(0, 255, size=(520, 700)).astype(np.float32)
    tex = cv2.GaussianBlur(tex, (0, 0), 0.8)
    tex = (tex - tex.min()) / (tex.max() - tex.min()) * 255
    return tex.astype(np.uint8)


def analytic_disparity(rect):
    X = plane_points_on_grid(rect).reshape(-1, 3)
    x0 = rectify_points_to_pixels(rect, X, camera=0)
    x1 = rectify_points_to_pixels(rect, X, camera=1)
    return np.abs(x0[:, 0] - x1[:, 0]).reshape(H, W), X.reshape(H, W, 3)


@pytest.mark.parametrize("baseline", [0.1, -0.1])
def test_rectification_puts_world_point_on_same_row(baseline):
    rig = make_rig(baseline)
    rect = rectify(rig)
    assert rect.size == (W, H)
    assert rect.ref_is_left == (baseline > 0)
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.2, 0.2, 50), rng.uniform(1.0, 1.6, 50)])
    q0 = rectify_points_to_pixels(rect, X, camera=0)
    q1 = rectify_points_to_pixels(rect, X, camera=1)
    np.testing.assert_allclose(q0[:, 1], q1[:, 1], atol=1e-8)
    assert np.all(np.sign(q0[:, 0] - q1[:, 0]) == np.sign(baseline))
    # The remap tables must send each rectified location back to where the (distorted) original
    # camera sees the point.
    for cam, q, maps in ((rig.cameras[0], q0, rect.map_ref), (rig.cameras[1], q1, rect.map_other)):
        p = cv2.projectPoints(X, cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)[0].reshape(-1, 2)
        inside = (q[:, 0] > 1) & (q[:, 0] < W - 2) & (q[:, 1] > 1) & (q[:, 1] < H - 2)
        assert inside.sum() > 20
        qi = q[inside].astype(np.float32)[None]
        mx = cv2.remap(maps[0], qi[..., 0], qi[..., 1], cv2.INTER_LINEAR)[0]
        my = cv2.remap(maps[1], qi[..., 0], qi[..., 1], cv2.INTER_LINEAR)[0]
        np.testing.assert_allclose(np.column_stack([mx, my]), p[inside], atol=0.05)


@pytest.mark.parametrize("method,baseline", [("sad", 0.1), ("sgbm", 0.1), ("sad", -0.1)])
def test_disparity_of_textured_plane_matches_analytic(texture, method, baseline):
    rig = make_rig(baseline)
    rect = rectify(rig)
    img0 = render_plane(rig.cameras[0], texture)
    img1 = render_plane(rig.cameras[1], texture)
    r0, r1 = rectify_images(rect, img0, img1)
    assert r0.shape == (H, W) and r0.dtype == np.uint8
    truth, _ = analytic_disparity(rect)
    assert 15 < truth.min() and truth.max() < 46  # inside the 0..47 search range
    d = compute_disparity(r0, r1, method=method, num_disparities=48, ref_is_left=rect.ref_is_left, integer=False)
    assert d.dtype == np.float32 and d.shape == (H, W)
    valid = np.isfinite(d)
    assert valid.mean() > 0.6
    err = np.abs(d[valid] - truth[valid])
    assert np.median(err) < 0.25
    assert np.mean(err < 1.0) > 0.97
    di = compute_disparity(r0, r1, method=method, num_disparities=48, ref_is_left=rect.ref_is_left)
    vi = np.isfinite(di)
    np.testing.assert_array_equal(di[vi], np.round(di[vi]))
    assert np.mean(np.abs(di[vi] - truth[vi]) <= 1.0) > 0.97
    # The 48 columns at the reference image's outer edge (left edge when it is the left camera):
    # OpenCV alone leaves them invalid; with the edge padding those whose match lies inside the
    # partner image (columns farther from the edge than their ~30-40 px disparity) get estimates.
    edge = slice(None, 48) if rect.ref_is_left else slice(W - 48, None)
    unpadded = compute_disparity(r0, r1, method=method, num_disparities=48, ref_is_left=rect.ref_is_left,
                                 pad_left=False, integer=False)
    assert np.isnan(unpadded[:, edge]).all()
    inner = slice(46, 48) if rect.ref_is_left else slice(W - 48, W - 46)
    assert valid[:, inner].mean() > 0.6
    assert np.median(np.abs(d[:, inner] - truth[:, inner])[valid[:, inner]]) < 0.25


def test_points_from_disparity_reproduce_plane(texture):
    rig = make_rig(0.1)
    rect = rectify(rig)
    truth, X_true = analytic_disparity(rect)
    P = disparity_to_points(truth, rect)
    assert P.shape == (H, W, 3) and P.dtype == np.float64
    np.testing.assert_allclose(P, X_true, atol=1e-9)
    # From measured (SAD, 1/16 px) disparities: on the plane to within a few millimetres.
    r0, r1 = rectify_images(rect, render_plane(rig.cameras[0], texture), render_plane(rig.cameras[1], texture))
    d = compute_disparity(r0, r1, num_disparities=48, integer=False)
    Pm = disparity_to_points(d, rect)
    assert np.array_equal(np.isnan(Pm[..., 0]), np.isnan(d))
    dist = np.abs(Pm[np.isfinite(d)] @ PLANE_N - PLANE_C)
    assert np.median(dist) < 0.006  # 0.1 px of disparity is ~4 mm of depth here
    # Round trip: the world points project back onto their own rectified pixels.
    ys, xs = np.mgrid[0:H, 0:W]
    px = rectify_points_to_pixels(rect, P.reshape(-1, 3))
    np.testing.assert_allclose(px, np.column_stack([xs.ravel(), ys.ravel()]), atol=1e-6)


def test_disparity_to_points_ref_on_right():
    rect = rectify(make_rig(-0.1))
    truth, X_true = analytic_disparity(rect)
    assert truth.min() > 0
    np.testing.assert_allclose(disparity_to_points(truth, rect), X_true, atol=1e-9)


def test_bad_inputs_raise_clear_errors():
    rig = make_rig(0.1)
    with pytest.raises(ValueError, match="at least 2 cameras"):
        rectify(Rig(rig.cameras[:1]))
    small = Camera("cam1", K, np.zeros(5), rig.cameras[1].R, rig.cameras[1].t, (160, 120))
    with pytest.raises(ValueError, match="image_size"):
        rectify(Rig((rig.cameras[0], small)))
    rect = rectify(rig)
    img = np.zeros((H, W), np.uint8)
    with pytest.raises(ValueError, match="img_other"):
        rectify_images(rect, img, np.zeros((H, W + 1), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        compute_disparity(img.astype(np.float32), img)
    with pytest.raises(ValueError, match="rect_other_img"):
        compute_disparity(img, img[:, :-1])
    with pytest.raises(ValueError, match="multiple of 16"):
        compute_disparity(img, img, num_disparities=50)
    with pytest.raises(ValueError, match="method"):
        compute_disparity(img, img, method="ncc")
    with pytest.raises(ValueError, match="disparity"):
        disparity_to_points(np.zeros((H, W - 1)), rect)
    with pytest.raises(ValueError, match="X_world"):
        rectify_points_to_pixels(rect, np.zeros((4, 2)))



def test_sad_disparity_is_unbiased(texture):
    """StereoBM rounds its sub-pixel disparity up to the next sixteenth (+0.029 px on average);
    compute_disparity takes that off, so the mean signed error on the plane is ~0, 1/16-pixel
    and whole-pixel alike (0.03 px shrinks every depth by 0.05 % at 60 px). Each orientation
    keeps a residual of about +-0.01 px of its own; their mean is within 0.005 px (0.027 px with
    the rounding left in)."""
    for integer in (False, True):
        means = []
        for baseline in (0.1, -0.1):
            rig = make_rig(baseline)
            rect = rectify(rig)
            r0, r1 = rectify_images(rect, render_plane(rig.cameras[0], texture),
                                    render_plane(rig.cameras[1], texture))
            truth, _ = analytic_disparity(rect)
            d = compute_disparity(r0, r1, num_disparities=48, ref_is_left=rect.ref_is_left,
                                  integer=integer).astype(np.float64)
            err = (d - truth)[np.isfinite(d)]
            means.append(np.mean(err[np.abs(err) < 1.5]))   # the few wrong matches decide no bias
        assert max(abs(m) for m in means) < 0.015, (integer, means)
        assert abs(np.mean(means)) < 0.005, (integer, means)
