"""Diagnostic PNGs of one processed frame (thesis Fig 4.2, Fig 6.2).

* disparity before / after hole filling and sub-pixel refinement (Fig 4.2);
* the cloth re-rendered with a checkered (u, v) texture (Fig 6.2 middle row);
* densities of matched and verified features in reference space R (Fig 6.2 bottom row).
"""

from __future__ import annotations

import cv2
import numpy as np

from clothjax import atomic

_NAN_COLOUR = (40, 40, 40)


def colourise(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W) float -> (H, W, 3) uint8 BGR with the turbo colour map; NaN drawn dark grey."""
    finite = np.isfinite(values)
    scaled = np.zeros(values.shape, np.uint8)
    if hi > lo:
        scaled[finite] = np.clip((values[finite] - lo) / (hi - lo) * 255, 0, 255).astype(np.uint8)
    out = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    out[~finite] = _NAN_COLOUR
    return out


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    scale = max(0.4, img.shape[1] / 900)
    cv2.putText(img, text, (6, int(22 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 2, cv2.LINE_AA)
    cv2.putText(img, text, (6, int(22 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def disparity_image(raw: np.ndarray, repaired: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Side-by-side BGR image: raw disparity (cloth region) | after hole filling + sub-pixel."""
    vals = np.concatenate([raw[mask & np.isfinite(raw)], repaired[np.isfinite(repaired)]])
    lo, hi = (np.percentile(vals, [1, 99]) if vals.size else (0.0, 1.0))
    left = colourise(np.where(mask, raw, np.nan), lo, hi)
    right = colourise(repaired, lo, hi)
    return np.hstack([_label(left, f"raw disparity {lo:.1f}-{hi:.1f} px"), _label(right, "hole-filled + sub-pixel")])


def checker_image(image: np.ndarray, uv: np.ndarray, mask: np.ndarray, *, square: float = 0.03) -> np.ndarray:
    """BGR: the rectified image with parameterised cloth painted in a (u, v) checkerboard of
    ``square`` metres, shaded by the image; cloth pixels without (u, v) are tinted red."""
    grey = image.astype(np.float32) / 255.0
    out = np.repeat(image[..., None], 3, axis=2).astype(np.float32)
    known = mask & np.all(np.isfinite(uv), axis=-1)
    with np.errstate(invalid="ignore"):
        parity = (np.floor(uv[..., 0] / square) + np.floor(uv[..., 1] / square)) % 2
    shade = 0.35 + 0.65 * np.clip(grey / max(float(np.percentile(grey[mask], 95)) if mask.any() else 1.0, 1e-3), 0, 1)
    a, b = np.array([60, 170, 250], np.float32), np.array([230, 120, 40], np.float32)   # BGR
    col = np.where((parity == 0)[..., None], a, b) * shade[..., None]
    out[known] = col[known]
    unknown = mask & ~known
    out[unknown] = 0.5 * out[unknown] + 0.5 * np.array([0, 0, 255], np.float32)
    return _label(np.clip(out, 0, 255).astype(np.uint8), "(u,v) checker")


def density_image(matched_uv: np.ndarray, verified_uv: np.ndarray, reference: np.ndarray, metres_per_pixel: float,
                  *, bin_px: int | None = None) -> np.ndarray:
    """Side-by-side BGR maps over the reference image: features per bin of ``bin_px`` reference
    pixels (default: 1/62 of its width, 16 px for the thesis' 992 px scan), matched | verified
    (same colour scale), on a faint copy of the reference."""
    Hr, Wr = reference.shape
    bin_px = bin_px or max(4, round(Wr / 62))
    nb = (int(np.ceil(Hr / bin_px)), int(np.ceil(Wr / bin_px)))

    def hist(uv):
        h = np.zeros(nb)
        if len(uv):
            px = np.asarray(uv) / metres_per_pixel
            ix = np.clip((px[:, 0] // bin_px).astype(int), 0, nb[1] - 1)
            iy = np.clip((px[:, 1] // bin_px).astype(int), 0, nb[0] - 1)
            np.add.at(h, (iy, ix), 1)
        return h

    hm, hv = hist(matched_uv), hist(verified_uv)
    top = max(1.0, float(hm.max()))
    faint = np.repeat((reference // 3)[..., None], 3, axis=2)

    def panel(h, text):
        up = np.kron(h, np.ones((bin_px, bin_px)))[:Hr, :Wr]       # bin value at every reference pixel
        c = colourise(up, 0.0, top)
        img = np.where((up > 0)[..., None], (0.75 * c + 0.25 * faint).astype(np.uint8), faint)
        return _label(img, text)

    return np.hstack([panel(hm, f"matched {len(matched_uv)}"), panel(hv, f"verified {len(verified_uv)}")])


def write_frame_diagnostics(folder, stem: str, *, image, raw_disparity, disparity, mask, uv, matched_uv,
                            verified_uv, reference, metres_per_pixel) -> list:
    """Write ``<stem>_disparity.png``, ``<stem>_checker.png``, ``<stem>_density.png``; returns the paths."""
    paths = [folder / f"{stem}_disparity.png", folder / f"{stem}_checker.png", folder / f"{stem}_density.png"]
    atomic.write_png(paths[0], disparity_image(raw_disparity, disparity, mask))
    atomic.write_png(paths[1], checker_image(image, uv, mask))
    atomic.write_png(paths[2], density_image(matched_uv, verified_uv, reference, metres_per_pixel))
    return paths
