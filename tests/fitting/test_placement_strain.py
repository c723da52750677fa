"""Strain-aware placement: smooth (u,v) error along the surface strains the thin plate's placed
cloth but not the one that weighs the rest triangles' stretch and shear (fitting/placement.py),
and ``initial_state.strain_weight`` is validated by name."""

from __future__ import annotations

import numpy as np
import pytest

import clothjax as cj
from fitting.config import ConfigError, load_config
from fitting.model.placement import place_frame

from .synthetic_scenes import fabric, write_fabric

SIZE, RADIUS, PATCHES = 0.4, 0.5, 8
SMOOTHING = 0.01
"""Light enough that the thin plate follows the bend (at 1 it flattens the border by ~7 mm)."""


def _cylinder(q):
    """The sheet bent round a cylinder of radius RADIUS about the v axis: an isometry of (u,v)."""
    a = q[:, 0] / RADIUS
    return np.column_stack([RADIUS * np.sin(a), q[:, 1], RADIUS * (1 - np.cos(a))])


def _edges(faces):
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def _strain(x, x_ref, e):
    length = lambda y: np.linalg.norm(y[e[:, 0]] - y[e[:, 1]], axis=1)
    return float(np.sqrt(np.mean((length(x) / length(x_ref) - 1) ** 2)))


@pytest.fixture(scope="module")
def distorted():
    """The bent sheet's samples at their true (u,v), reported at (u,v) + δ: δ smooth, along the
    surface, up to 3 mm (about 2 % strain if taken for stretch)."""
    rng = np.random.default_rng(0)
    q = rng.uniform(0.0, SIZE, (6000, 2))
    delta = 3e-3 * np.column_stack([np.sin(2 * np.pi * q[:, 0] / SIZE) * np.cos(np.pi * q[:, 1] / SIZE),
                                    np.sin(np.pi * q[:, 1] / SIZE) * np.cos(np.pi * q[:, 0] / SIZE)])
    mesh = cj.grid_mesh(PATCHES, PATCHES, SIZE, SIZE)
    uv, faces = np.asarray(mesh.uv), np.asarray(mesh.faces)
    return uv, faces, np.clip(q + delta, 0.0, SIZE), _cylinder(q)


def test_without_distortion_both_placements_lie_on_the_sheet(distorted):
    uv, faces, _, _ = distorted
    q = np.random.default_rng(1).uniform(0.0, SIZE, (6000, 2))
    for w in (0.0, 100.0):
        x, _ = place_frame(uv, faces, (PATCHES, PATCHES), q, _cylinder(q), smoothing=SMOOTHING, strain_weight=w)
        assert np.abs(x - _cylinder(uv)).max() < 1e-3
        assert _strain(x, _cylinder(uv), _edges(faces)) < 1e-3  # chords of the bend: ~3e-4


def test_tangential_uv_error_strains_the_thin_plate_but_not_the_strain_aware_placement(distorted):
    uv, faces, reported, xyz = distorted
    e, truth = _edges(faces), _cylinder(uv)
    thin, _ = place_frame(uv, faces, (PATCHES, PATCHES), reported, xyz, smoothing=SMOOTHING)
    aware, _ = place_frame(uv, faces, (PATCHES, PATCHES), reported, xyz, smoothing=SMOOTHING, strain_weight=100.0)
    s_thin, s_aware = _strain(thin, truth, e), _strain(aware, truth, e)
    assert s_thin > 1e-2                                         # the distortion, taken for stretch
    assert s_aware < 0.05 * s_thin
    off_surface = lambda x: np.abs(np.hypot(x[:, 0], x[:, 2] - RADIUS) - RADIUS)
    assert off_surface(aware).max() < 2e-3                       # still on the bent sheet
    assert np.sqrt(np.mean(np.sum((aware - truth) ** 2, axis=1))) < np.sqrt(np.mean(np.sum((thin - truth) ** 2, axis=1)))


def test_a_larger_strain_weight_strains_less(distorted):
    uv, faces, reported, xyz = distorted
    e, truth = _edges(faces), _cylinder(uv)
    strains = [_strain(place_frame(uv, faces, (PATCHES, PATCHES), reported, xyz, smoothing=SMOOTHING,
                                   strain_weight=w)[0], truth, e) for w in (0.1, 1.0, 10.0)]
    assert strains[0] > strains[1] > strains[2]


@pytest.mark.parametrize("value", [-1.0, "stiff"])
def test_bad_strain_weight_is_named(tmp_path, value):
    d = fabric(tmp_path)
    d["initial_state"] = {"strain_weight": value}
    with pytest.raises(ConfigError, match=r"initial_state\.strain_weight"):
        load_config(write_fabric(tmp_path / "fabric.yaml", d))
