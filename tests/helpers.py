"""Shared small scenes and numerical helpers for the simulator tests."""

from __future__ import annotations

import numpy as np

import clothjax as cj


def perturbed_grid(nx=3, ny=3, scale=0.02, seed=0, permute=False):
    """A small grid mesh and a smoothly perturbed, non-degenerate 3D placement.

    ``permute=True`` shuffles the vertex numbering, so the mesh is no longer banded
    and the simulator takes its general (index/scatter) code path.
    """
    mesh = cj.grid_mesh(nx, ny, 0.3, 0.3)
    uv = np.asarray(mesh.uv)
    faces = np.asarray(mesh.faces)
    if permute:
        rng = np.random.default_rng(seed + 100)
        perm = rng.permutation(len(uv))
        inv = np.argsort(perm)
        uv = uv[perm]
        faces = inv[faces]
        mesh = cj.mesh_from_arrays(uv, faces)
    rng = np.random.default_rng(seed)
    x = np.concatenate([uv, np.zeros((len(uv), 1))], axis=1)
    x = x * np.array([1.03, 0.97, 1.0])
    x[:, 2] = 0.05 * np.sin(7 * uv[:, 0]) * np.cos(5 * uv[:, 1])
    x = x + scale * 0.1 * rng.standard_normal(x.shape)
    return mesh, x


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def central_diff(f, x, eps=1e-6):
    """Central finite-difference Jacobian of ``f`` at ``x`` (flattened)."""
    x = np.asarray(x, float)
    f0 = np.asarray(f(x)).ravel()
    J = np.zeros((f0.size, x.size))
    for k in range(x.size):
        d = np.zeros(x.size)
        d[k] = eps
        J[:, k] = (np.asarray(f((x.ravel() + d).reshape(x.shape))).ravel()
                   - np.asarray(f((x.ravel() - d).reshape(x.shape))).ravel()) / (2 * eps)
    return J
