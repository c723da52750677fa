"""Tests for clothjax.viz: shaded renders, the Fig. 3.1 energy encoding and energy plots."""

import matplotlib.image as mpimg
import numpy as np
import pytest

from clothjax.viz import (
    LIGHT_DIR,
    _lambert,
    energy_map_colors,
    plot_energies,
    render_cloth,
    render_energy_map,
    render_flat_energy_map,
)

TOP = (90.0, -90.0)  # looking down -z with +x to the right and +y up in the image


def grid_mesh(m=10, size=0.5):
    """m x m vertex flat sheet at z=0: x (m*m, 3) metres, faces (2(m-1)^2, 3), uv (m*m, 2)."""
    u, v = np.meshgrid(np.linspace(0, size, m), np.linspace(0, size, m), indexing="ij")
    uv = np.stack([u, v], -1).reshape(-1, 2)
    x = np.column_stack([uv, np.zeros(m * m)])
    i = np.arange(m * m).reshape(m, m)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return x, faces, uv


def load_rgb(path):
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    return img[..., :3]


def centroid(mask):
    rows, cols = np.nonzero(mask)
    return rows.mean(), cols.mean()


def test_render_cloth_places_cloth_and_orients_axes(tmp_path):
    x, f, _ = grid_mesh()
    centre_x = x[f].mean(axis=1)[:, 0]
    colors = np.where(centre_x[:, None] < 0.25, [1.0, 0.1, 0.1], [0.1, 0.1, 1.0])
    p = tmp_path / "sub" / "cloth.png"
    render_cloth(p, x, f, colors=colors, view=TOP, size=(3, 3), dpi=80, title="flat sheet")
    img = load_rgb(p)
    assert img.shape[:2] == (240, 240)
    assert img.reshape(-1, 3).std(axis=0).max() > 0.05  # not one flat colour
    red = (img[..., 0] - img[..., 2]) > 0.3
    blue = (img[..., 2] - img[..., 0]) > 0.3
    assert red.sum() > 500 and blue.sum() > 500
    # Seen from above, the x < 0.25 (red) half is left of the blue half, both halves
    # meet near the picture's centre, and the figure corners are empty background.
    (rr, rc), (br, bc) = centroid(red), centroid(blue)
    assert rc < 120 < bc
    assert abs(rr - br) < 10
    cloth = red | blue
    cr, cc = centroid(cloth)
    assert abs(cr - 120) < 30 and abs(cc - 120) < 30
    for corner in (img[:5, :5], img[:5, -5:], img[-5:, :5], img[-5:, -5:]):
        assert corner.min() > 0.9
    assert [q.name for q in p.parent.iterdir()] == ["cloth.png"]  # no temporary files left


def test_lambert_shading_two_sided():
    # Build one triangle whose normal is LIGHT_DIR, one edge-on to it, one flipped, one degenerate.
    t1 = np.cross(LIGHT_DIR, [1.0, 0, 0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(LIGHT_DIR, t1)
    xs = np.array([[0, 0, 0], t1, t2, LIGHT_DIR, [0, 0, 0], 2 * t1])
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 1], [0, 1, 5]])
    b = _lambert(xs, f, LIGHT_DIR)
    np.testing.assert_allclose(b[0], 1.0)
    np.testing.assert_allclose(b[2], 1.0)  # back face lit the same (|n . l|)
    np.testing.assert_allclose(b[1], 0.25, atol=1e-12)  # edge-on: ambient only
    np.testing.assert_allclose(b[3], 0.25)  # zero area: ambient only


def test_render_cloth_shading_darkens_tilted_cloth(tmp_path):
    x, f, _ = grid_mesh()
    render_cloth(tmp_path / "flat.png", x, f, view=TOP, size=(3, 3), dpi=60)
    # Rotate the sheet to stand vertically in the x-z plane and look at it face-on
    # from -y: its normal is then perpendicular to the light's dominant +z direction.
    xv = x[:, [0, 2, 1]]
    render_cloth(tmp_path / "tilted.png", xv, f, view=(0.0, -90.0), size=(3, 3), dpi=60)

    def cloth_brightness(path):
        img = load_rgb(path)
        mask = (img[..., 2] - img[..., 0]) > 0.1
        assert mask.sum() > 200
        return img[mask].mean()

    assert cloth_brightness(tmp_path / "tilted.png") < cloth_brightness(tmp_path / "flat.png") - 0.05


def test_render_cloth_with_colliders(tmp_path):
    x, f, _ = grid_mesh()
    colliders = [
        {"kind": "sphere", "center": (0.25, 0.25, -0.2), "radius": 0.15},
        {"kind": "table", "center": (0.25, 0.25, -0.05), "radius": 0.2},
        {"kind": "plane", "point": (0, 0, -0.5), "normal": (0, 0, 1)},
    ]
    p = tmp_path / "coll.png"
    render_cloth(p, x, f, colliders=colliders, size=(3, 3), dpi=60)
    assert p.stat().st_size > 1000
    with pytest.raises(ValueError, match=r"colliders\[0\].*unknown kind 'cube'"):
        render_cloth(tmp_path / "bad.png", x, f, colliders=[{"kind": "cube"}])
    with pytest.raises(ValueError, match=r"colliders\[1\].*missing key 'radius'"):
        render_cloth(tmp_path / "bad.png", x, f, colliders=[colliders[0], {"kind": "sphere", "center": (0, 0, 0)}])
    with pytest.raises(ValueError, match=r"colliders\[0\].*'radius' must be positive"):
        render_cloth(tmp_path / "bad.png", x, f, colliders=[{"kind": "table", "center": (0, 0, 0), "radius": 0}])
    assert not (tmp_path / "bad.png").exists()


def test_render_cloth_bad_input(tmp_path):
    x, f, _ = grid_mesh(4)
    with pytest.raises(ValueError, match=r"colors: expected shape \(18, 3\)"):
        render_cloth(tmp_path / "a.png", x, f, colors=np.ones((5, 3)))
    with pytest.raises(ValueError, match=r"colors: .*\[0, 1\]"):
        render_cloth(tmp_path / "a.png", x, f, colors=np.full((18, 3), 1.5))
    with pytest.raises(ValueError, match=r"x: expected shape \(n, 3\)"):
        render_cloth(tmp_path / "a.png", x[:, :2], f)
    bad = x.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="x: 1 vertex positions are not finite"):
        render_cloth(tmp_path / "a.png", bad, f)
    assert list(tmp_path.iterdir()) == []


def test_energy_map_colors_encoding():
    e = np.logspace(-6, 0, 61)
    e[0] = 0.0
    zeros = np.zeros_like(e)
    c = energy_map_colors(e, zeros, zeros)
    assert c.shape == (61, 3)
    assert c[0, 0] == 0.0  # zero energy -> 0
    assert np.all(np.diff(c[:, 0]) >= 0)  # monotone in stretch
    assert c[-1, 0] == 1.0 and c[1, 0] == 0.0  # default range is the 1..99th percentile, clipped
    np.testing.assert_array_equal(c[:, 1:], 0.0)  # all-zero channels stay black
    # Explicit log10 limits: floor -> 0, ceil -> 1, geometric middle -> 0.5, outside clipped.
    e2 = np.array([1e-4, 1e-3, 1e-2, 1e-6, 1.0, 0.0])
    c2 = energy_map_colors(e2, e2, e2, floor=-4, ceil=-2)
    np.testing.assert_allclose(c2[:, 0], [0.0, 0.5, 1.0, 0.0, 1.0, 0.0])
    np.testing.assert_allclose(c2[:, 1], c2[:, 0])
    # Per-channel limits.
    c3 = energy_map_colors(e2, e2, e2, floor=(-4, -3, -6), ceil=(-2, -1, 0))
    np.testing.assert_allclose(c3[1], [0.5, 0.0, 0.5])


def test_energy_map_colors_channels_independent():
    rng = np.random.default_rng(0)
    es, esh, eb = (rng.lognormal(size=50) for _ in range(3))
    base = energy_map_colors(es, esh, eb)
    changed = energy_map_colors(es, esh, eb * rng.lognormal(size=50) ** 3)
    np.testing.assert_array_equal(changed[:, :2], base[:, :2])
    assert np.abs(changed[:, 2] - base[:, 2]).max() > 0.1
    changed_r = energy_map_colors(es * 10.0 ** rng.normal(size=50), esh, eb)
    np.testing.assert_array_equal(changed_r[:, 1:], base[:, 1:])
    assert np.abs(changed_r[:, 0] - base[:, 0]).max() > 0.1


def test_energy_map_colors_bad_input():
    with pytest.raises(ValueError, match="e_shear: energies must be non-negative"):
        energy_map_colors(np.ones(3), -np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="e_bend_tri: contains non-finite"):
        energy_map_colors(np.ones(3), np.ones(3), np.array([1, np.nan, 1]))
    with pytest.raises(ValueError, match="lengths differ"):
        energy_map_colors(np.ones(3), np.ones(4), np.ones(3))
    with pytest.raises(ValueError, match="e_stretch: expected shape"):
        energy_map_colors(np.ones((3, 2)), np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="channel R has floor 0.0 above ceil -1.0"):
        energy_map_colors(np.ones(3), np.ones(3), np.ones(3), floor=0, ceil=-1)
    with pytest.raises(ValueError, match="ceil: expected a finite log10 value or 3"):
        energy_map_colors(np.ones(3), np.ones(3), np.ones(3), ceil=(1, 2))


def test_render_energy_map_colours_cloth_by_energy(tmp_path):
    x, f, _ = grid_mesh()
    n = len(f)
    p = tmp_path / "emap.png"
    # Stretch energy only: the cloth must come out red (legend text aside).
    render_energy_map(p, x, f, np.full(n, 1e-3), np.zeros(n), np.zeros(n), view=TOP, size=(3, 3), dpi=80)
    img = load_rgb(p)
    centre = img[100:140, 100:140]
    assert np.all(centre[..., 0] > centre[..., 1] + 0.2) and np.all(centre[..., 0] > centre[..., 2] + 0.2)
    with pytest.raises(ValueError, match=rf"e_bend_tri: expected shape \({n},\)"):
        render_energy_map(tmp_path / "b.png", x, f, np.ones(n), np.ones(n), np.ones(n - 1))


def test_render_flat_energy_map_layout(tmp_path):
    x, f, uv = grid_mesh(m=11, size=1.0)
    cu, cv = uv[f].mean(axis=1).T
    e_stretch = 10.0 ** (-3 + 2 * cu)  # rises with u: redder to the right
    e_bend = np.where(cv > 0.5, 1e-2, 0.0)  # only the upper (v > 0.5) half bends
    p = tmp_path / "flat.png"
    render_flat_energy_map(p, uv, f, e_stretch, np.zeros(len(f)), e_bend, floor=-3, ceil=-1, size=(4, 4), dpi=60)
    img = load_rgb(p)
    h, w = img.shape[:2]
    # The axes box (0.14, 0.12, 0.80, 0.70) of a 4x4 inch figure, shrunk to a centred
    # square by the equal aspect: u spans figure fraction 0.19..0.89, v 0.12..0.82.

    def pixel(u, v):
        r, c = int(round(h * (1 - (0.12 + 0.70 * v)))), int(round(w * (0.19 + 0.70 * u)))
        return np.median(img[r - 2 : r + 3, c - 2 : c + 3].reshape(-1, 3), axis=0)

    # Red = (log10 e_stretch + 3) / 2 = cu at triangle centres, within one triangle's step.
    for u in (0.2, 0.5, 0.8):
        assert abs(pixel(u, 0.25)[0] - u) < 0.1
    assert pixel(0.5, 0.25)[2] == 0.0  # no bend in the lower half
    assert abs(pixel(0.5, 0.75)[2] - 0.5) < 0.01  # log10 1e-2 is half way from -3 to -1
    square = np.array([pixel(u, v) for u in np.linspace(0.03, 0.97, 12) for v in np.linspace(0.03, 0.97, 12)])
    assert square[:, 1].max() == 0.0  # shear is all zero: no green anywhere on the map
    with pytest.raises(ValueError, match=r"uv: expected shape \(n, 2\)"):
        render_flat_energy_map(p, x, f, e_stretch, e_stretch, e_stretch)


def test_plot_energies(tmp_path):
    t = np.linspace(0, 1, 50)
    energies = {"stretch": 1e-3 * np.exp(-t), "kinetic": t**2 + 1e-6}
    p = tmp_path / "e.png"
    plot_energies(p, t, energies, title="drape")
    img = load_rgb(p)
    assert img.reshape(-1, 3).std(axis=0).max() > 0.05
    # Negative and zero values (gravitational potential) fall back to a symlog axis.
    plot_energies(tmp_path / "g.png", t, {**energies, "gravitational": -9.81 * t})
    plot_energies(tmp_path / "lin.png", t, energies, logy=False)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["e.png", "g.png", "lin.png"]
    with pytest.raises(ValueError, match=r"energies\['bend'\]: expected shape \(50,\)"):
        plot_energies(p, t, {"bend": np.ones(49)})
    with pytest.raises(ValueError, match=r"energies\['bend'\]: non-finite value at index 3"):
        plot_energies(p, t, {"bend": np.where(np.arange(50) == 3, np.nan, 1.0)})
    with pytest.raises(ValueError, match="energies: no series"):
        plot_energies(p, t, {})
