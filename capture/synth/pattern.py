"""Procedural, non-repeating line-art pattern (the print on the cloth; thesis ch. 6: "line art
images printed on it in a distinct, non-repeating pattern" so SIFT finds many distinctive edges).

Every stroke is drawn at a random position, scale, orientation, thickness and ink darkness from a
seeded generator, so no two neighbourhoods look alike.  Strokes come in four families at scales
from a few percent to about a third of the image: straight segments, smooth cubic Bezier curves,
circular arcs / spirals, and glyph-like compound strokes (3-6 point polylines in a small box,
letter-like).  Drawing is anti-aliased, with cv2 sub-pixel coordinates (shift = 4 bits).
"""

from __future__ import annotations

import cv2
import numpy as np

_SHIFT = 4
_ONE = 1 << _SHIFT


def _poly(img, pts, thickness, ink):
    p = np.round(np.asarray(pts) * _ONE).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [p], False, int(ink), int(thickness), cv2.LINE_AA, _SHIFT)


def _bezier(rng, centre, size):
    ctrl = centre + rng.uniform(-size, size, (4, 2))
    s = np.linspace(0, 1, 48)[:, None]
    return ((1 - s) ** 3 * ctrl[0] + 3 * (1 - s) ** 2 * s * ctrl[1] + 3 * (1 - s) * s ** 2 * ctrl[2]
            + s ** 3 * ctrl[3])


def _arc(rng, centre, size):
    r0 = rng.uniform(0.3, 1.0) * size
    a0 = rng.uniform(0, 2 * np.pi)
    sweep = rng.uniform(0.8, 2.5) * np.pi * rng.choice([-1, 1])
    a = a0 + np.linspace(0, 1, 64) * sweep
    r = r0 * (1 + rng.uniform(-0.6, 0.6) * np.linspace(0, 1, 64))   # arcs and spirals
    return centre + np.stack([r * np.cos(a), r * np.sin(a)], 1)


def _glyph(rng, centre, size):
    n = rng.integers(3, 7)
    return [centre + rng.uniform(-size, size, (n, 2))] + (
        [centre + rng.uniform(-size, size, (2, 2))] if rng.random() < 0.5 else [])


def line_art(width: int, height: int, *, seed: int = 0, density: float = 1.5,
             background: int = 235) -> np.ndarray:
    """(height, width) uint8 line art: dark strokes on a light ground.

    density: multiplier of the stroke counts (per band, count ~ density * area / size, so large and
    small strokes both cover the image).  The default 1.5 gives about 14k SIFT features on a
    992 x 1055 pattern and about 6k on a 475 x 505 view of it (thesis ch. 6: 21k reference, 4.2k-6.4k
    captured features).
    """
    rng = np.random.default_rng(seed)
    img = np.full((height, width), background, np.uint8)
    area = width * height
    diag = float(np.hypot(width, height))
    # scale bands: stroke half-size as a fraction of the image diagonal, with count ~ 1/size
    for frac, per in ((0.1, 0.03), (0.045, 0.25), (0.022, 1.0), (0.011, 3.0)):
        size = frac * diag
        count = max(4, int(density * per * area / 4096))
        thick_max = max(2, int(round(size / 10)))
        # jittered-grid centres: strokes of every band cover the whole image evenly
        cols = max(1, int(round(np.sqrt(count * width / height))))
        rows = max(1, int(np.ceil(count / cols)))
        cells = rng.permutation(rows * cols)[:count]
        centres = np.stack([(cells % cols + rng.random(count)) * width / cols,
                            (cells // cols + rng.random(count)) * height / rows], 1)
        for centre in centres:
            s = size * rng.uniform(0.6, 1.4)
            thickness = int(rng.integers(max(2, thick_max // 3), thick_max + 1))
            ink = int(rng.integers(0, 110))
            kind = rng.integers(4)
            if kind == 0:
                _poly(img, centre + rng.uniform(-s, s, (2, 2)), thickness, ink)
            elif kind == 1:
                _poly(img, _bezier(rng, centre, s), thickness, ink)
            elif kind == 2:
                _poly(img, _arc(rng, centre, s), thickness, ink)
            else:
                for stroke in _glyph(rng, centre, s):
                    _poly(img, stroke, thickness, ink)
            if rng.random() < 0.08:   # occasional filled dot
                r = int(max(2, s * rng.uniform(0.05, 0.15)) * _ONE)
                cv2.circle(img, tuple(int(c * _ONE) for c in centre), r, ink, -1, cv2.LINE_AA, _SHIFT)
    return img
