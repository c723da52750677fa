"""The observation map (barycentric on the rest mesh), placement from the dense map, and the
closest-point offsets of the geometry-only term."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import clothjax as cj
from fitting.model.geometry import surface_offsets
from fitting.model.observe import barycentric, observe
from fitting.model.placement import place_frame


def _affine(uv, seed=0):
    rng = np.random.default_rng(seed)
    A, b = rng.normal(size=(3, 2)), rng.normal(size=3)
    return uv @ A.T + b, (lambda p: p @ A.T + b)


def test_barycentric_is_exact_on_affine_deformations_including_edges_and_corners():
    mesh = cj.grid_mesh(5, 3, 0.5, 0.3)
    uv, faces = np.asarray(mesh.uv), np.asarray(mesh.faces)
    x, f = _affine(uv)
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform([0, 0], [0.5, 0.3], (200, 2)),
                          [[0, 0], [0.5, 0], [0, 0.3], [0.5, 0.3]],          # corners
                          [[0.25, 0], [0.5, 0.17], [0.1, 0.3], [0, 0.05]],    # on the border
                          [[0.2, 0.1], [0.3, 0.2]]])                          # interior vertices
    b = barycentric(uv, faces, pts)
    assert b.kept.all()
    assert np.all(b.weights >= 0) and np.allclose(b.weights.sum(1), 1)
    sim = np.asarray(observe(jnp.asarray(x), jnp.asarray(b.vertices), jnp.asarray(b.weights)))
    assert np.abs(sim - f(pts)).max() < 1e-12


def test_points_just_off_the_cloth_snap_and_far_ones_are_dropped():
    mesh = cj.grid_mesh(4, 4, 0.4, 0.4)
    uv, faces = np.asarray(mesh.uv), np.asarray(mesh.faces)
    x, f = _affine(uv, 2)
    pts = np.array([[-0.001, 0.2], [0.4005, 0.4005], [0.45, 0.2], [0.2, -0.05]])
    b = barycentric(uv, faces, pts, tolerance=2e-3)
    assert b.kept.tolist() == [True, True, False, False]
    sim = np.asarray(observe(jnp.asarray(x), jnp.asarray(b.vertices), jnp.asarray(b.weights)))
    assert np.abs(sim - f(np.array([[0.0, 0.2], [0.4, 0.4]]))).max() < 1e-12


def test_placement_is_exact_on_an_affine_map_with_holes_and_a_short_border():
    mesh = cj.grid_mesh(8, 8, 0.4, 0.4)
    uv, faces = np.asarray(mesh.uv), np.asarray(mesh.faces)
    rng = np.random.default_rng(3)
    samples = rng.uniform(0.11, 0.4, (6000, 2))                    # nothing within 11 cm of u = 0, v = 0
    samples = samples[np.linalg.norm(samples - 0.2, axis=1) > 0.09]  # and an occluded disc
    xyz, f = _affine(samples, 4)
    x, seen = place_frame(uv, faces, (8, 8), samples, xyz)
    assert (~seen).sum() >= 10
    assert np.abs(x - f(uv)).max() < 1e-8                          # the thin plate extends it exactly


def test_placement_ignores_wrong_matches_and_averages_noise():
    mesh = cj.grid_mesh(6, 6, 0.3, 0.3)
    uv, faces = np.asarray(mesh.uv), np.asarray(mesh.faces)
    rng = np.random.default_rng(5)
    samples = rng.uniform(0, 0.3, (8000, 2))
    curved = lambda p: np.column_stack([p[:, 0], p[:, 1], 0.3 * (p[:, 0] - 0.15) ** 2])
    xyz = curved(samples) + rng.normal(0, 1e-3, (len(samples), 3))
    bad = rng.random(len(samples)) < 0.05                            # 5 % wrong (u,v): 5-10 cm off
    xyz[bad] += rng.uniform(0.05, 0.1, (bad.sum(), 3))
    x, _ = place_frame(uv, faces, (6, 6), samples, xyz)
    assert np.sqrt(np.mean(np.sum((x - curved(uv)) ** 2, axis=1))) < 1e-3


def test_placement_needs_data_on_the_cloth():
    mesh = cj.grid_mesh(2, 2)
    with pytest.raises(ValueError, match="only 1 of 2 samples"):
        place_frame(np.asarray(mesh.uv), np.asarray(mesh.faces), (2, 2), np.array([[0.5, 0.5], [3.0, 3.0]]),
                    np.zeros((2, 3)))


def test_surface_offsets_are_point_to_surface_vectors():
    mesh = cj.grid_mesh(4, 4, 0.4, 0.4)
    x = np.concatenate([np.asarray(mesh.uv), np.zeros((25, 1))], axis=1)
    pts = np.array([[0.13, 0.21, 0.05], [0.3, 0.1, -0.02], [0.5, 0.2, 0.0], [-0.1, -0.1, 0.1]])
    d = np.asarray(surface_offsets(jnp.asarray(pts), jnp.asarray(x), jnp.asarray(mesh.faces)))
    want = pts - np.column_stack([np.clip(pts[:, 0], 0, 0.4), np.clip(pts[:, 1], 0, 0.4), np.zeros(4)])
    assert np.abs(d - want).max() < 1e-12
