"""A drape's top-view silhouette: the camera, the measured outline, and the simulated one.

The camera (the dataset's README): a pinhole ``height`` m above the disc centre looking straight
down, focal length ``focal`` px, principal point (c, c) at the image centre, column growing with
x and row with −y:

    col = c + focal·x/(height − z),   row = c − focal·y/(height − z).

A view straight down keeps angles about the axis, so the outline is compared as a radial profile:
ρ(φ), the image radius (px) of the outermost drape pixel along the ray at angle φ from the
principal point. Measured, from the mask (the last dark sample along each ray, bilinear, 0.25 px
steps); simulated, as the hem's projection: the largest radius at which the ray crosses the
projected hem polygon, linear in angle between hem vertices (:func:`polygon_radius`, jax, so its
gradient reaches the positions). The rotation ψ of the silhouette about the vertical relative to
the drape is unknown: ρ_meas(φ) = ρ_sim(φ − ψ), estimated by circular cross-correlation
(:func:`estimate_rotation`) and then fitted.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from clothjax.errors import FileFormatError


class Camera(NamedTuple):
    """The top-view pinhole camera: ``height`` m, ``focal`` px, image ``size`` px (square)."""

    height: float = 0.70
    focal: float = 538.0
    size: int = 256

    @property
    def centre(self) -> float:
        return (self.size - 1) / 2.0

    def project(self, x):
        """``(n, 2)`` (col, row) px of points ``x (n, 3)`` m."""
        x = np.asarray(x)
        s = self.focal / (self.height - x[:, 2])
        return np.stack([self.centre + s * x[:, 0], self.centre - s * x[:, 1]], axis=1)


def bin_angles(n_bins: int) -> np.ndarray:
    """The ``n_bins`` profile angles, rad, bin centres in (−π, π)."""
    return 2 * np.pi * (np.arange(n_bins) + 0.5) / n_bins - np.pi


def load_silhouette(path, camera: Camera) -> np.ndarray:
    """The drape's mask, ``(size, size)`` bool (dark pixels), from an image file (any format PIL
    reads). Raises FileFormatError for an unreadable file or one of another size."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            g = np.asarray(im.convert("L"), dtype=float) / 255.0
    except (OSError, UnidentifiedImageError) as exc:
        raise FileFormatError(f"{path}: cannot be read as an image ({exc})") from None
    if g.shape != (camera.size, camera.size):
        raise FileFormatError(f"{path}: silhouette is {g.shape[1]}×{g.shape[0]} px, the camera's is "
                              f"{camera.size}×{camera.size}")
    mask = g < 0.5
    if not mask.any() or mask.all():
        raise FileFormatError(f"{path}: the silhouette has no drape (dark) pixels, or no background")
    return mask


def measured_profile(mask, camera: Camera, n_bins: int = 360, step: float = 0.25) -> np.ndarray:
    """ρ(φ) of a mask, ``(n_bins,)`` px: the outermost radius along each ray where the bilinearly
    interpolated mask is above 1/2."""
    from scipy.ndimage import map_coordinates

    phi = bin_angles(n_bins)
    rad = np.arange(0.0, camera.size / 2 * 1.5, step)
    col = camera.centre + rad[None, :] * np.cos(phi)[:, None]
    row = camera.centre - rad[None, :] * np.sin(phi)[:, None]
    val = map_coordinates(np.asarray(mask, float), [row.ravel(), col.ravel()], order=1, cval=0.0)
    inside = val.reshape(len(phi), len(rad)) > 0.5
    last = len(rad) - 1 - np.argmax(inside[:, ::-1], axis=1)
    return np.where(inside.any(axis=1), rad[last], 0.0)


def polygon_radius(phi_v, r_v, phi):
    """The largest radius at which rays at angles ``phi (m,)`` cross the closed polygon whose
    vertices are at angles ``phi_v (n,)`` and radii ``r_v (n,)`` (linear in angle along each
    edge; edges spanning more than π are skipped), ``(m,)``; 0 where no edge crosses. jax."""
    a, b = phi_v, jnp.roll(phi_v, -1)
    ra, rb = r_v, jnp.roll(r_v, -1)
    span = jnp.angle(jnp.exp(1j * (b - a)))                        # (−π, π]
    rel = jnp.angle(jnp.exp(1j * (phi[:, None] - a[None, :])))      # query relative to a
    t = jnp.where(jnp.abs(span) > 1e-12, rel / jnp.where(jnp.abs(span) > 1e-12, span, 1.0), -1.0)
    hit = (t >= 0) & (t <= 1)
    rr = ra[None, :] + t * (rb - ra)[None, :]
    return jnp.max(jnp.where(hit, rr, 0.0), axis=1)


def simulated_profile(x, hem, camera: Camera, phi):
    """ρ(φ) of the hem's projection, ``(len(phi),)`` px, for positions ``x (n_vert, 3)`` m (jax)."""
    p = x[hem]
    s = camera.focal / (camera.height - p[:, 2])
    return polygon_radius(jnp.arctan2(p[:, 1], p[:, 0]), s * jnp.hypot(p[:, 0], p[:, 1]), phi)


def rotate_profile(profile, psi):
    """ρ(φ − ψ) from a periodic profile sampled at :func:`bin_angles`, linear between samples (jax)."""
    n = profile.shape[0]
    pos = (-psi / (2 * np.pi) * n) % n
    i0 = jnp.floor(pos).astype(int)
    w = pos - i0
    idx = (jnp.arange(n) - i0) % n
    return (1 - w) * jnp.roll(profile, 0)[idx] + w * profile[(idx - 1) % n]


def estimate_rotation(sim_profile, meas_profile) -> float:
    """ψ, rad, maximising the circular correlation of ρ_sim(φ − ψ) with ρ_meas(φ) (bin resolution)."""
    a = np.asarray(sim_profile) - np.mean(sim_profile)
    b = np.asarray(meas_profile) - np.mean(meas_profile)
    c = np.real(np.fft.ifft(np.conj(np.fft.fft(a)) * np.fft.fft(b)))
    k = int(np.argmax(c))
    n = len(a)
    return float(2 * np.pi * (k if k <= n // 2 else k - n) / n)


def render_mask(x, faces, camera: Camera) -> np.ndarray:
    """The drape's projection through the camera, ``(size, size)`` bool (pixel centres inside a
    projected triangle)."""
    P = camera.project(x)[np.asarray(faces)]
    n = camera.size
    mask = np.zeros((n, n), bool)
    lo = np.clip(np.floor(P.min(axis=1)).astype(int), 0, n - 1)
    hi = np.clip(np.ceil(P.max(axis=1)).astype(int) + 1, 0, n)
    for t in range(len(P)):
        (x0, y0), (x1, y1), (x2, y2) = P[t]
        det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
        if abs(det) < 1e-12:
            continue
        gc, gr = np.meshgrid(np.arange(lo[t, 0], hi[t, 0]), np.arange(lo[t, 1], hi[t, 1]), indexing="xy")
        l0 = ((y1 - y2) * (gc - x2) + (x2 - x1) * (gr - y2)) / det
        l1 = ((y2 - y0) * (gc - x2) + (x0 - x2) * (gr - y2)) / det
        mask[lo[t, 1]:hi[t, 1], lo[t, 0]:hi[t, 0]] |= (l0 >= 0) & (l1 >= 0) & (l0 + l1 <= 1)
    return mask


def iou(a, b) -> float:
    """Intersection over union of two boolean masks."""
    return float(np.sum(a & b) / max(np.sum(a | b), 1))
