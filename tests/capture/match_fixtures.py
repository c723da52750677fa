"""Synthetic frames for the MATCH tests: line-art cloth on an analytic developable surface.

The cloth is a sheet whose (u, v) (metres) are exact: it is an extruded planar curve
parametrised by arc length, (u, v) -> local (x(u), v, z(u)), with curvature kappa(u) chosen per
scene (flat, cylinder, gentle fold).  Such a surface is an isometry of the flat sheet, so the
true geodesic distance between two surface points is |uv1 - uv2| (when the straight uv line
stays on the sheet).  The sheet is rotated (tilt, roll) and placed in front of a pinhole camera
at the origin looking down +z (world = camera frame).

Rendering is exact ray casting: every ray through the camera centre projects, in the (x, z)
plane of the curve, to a ray from one common 2D origin, so a hit is where the curve's polar
angle about that origin equals the ray's; we invert the angle on each monotone run of the curve
and keep the nearest hit with v on the sheet (this handles self-occlusion).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def line_art(width: int, height: int, seed: int, n_strokes: int | None = None) -> np.ndarray:
    """A non-repeating line-art texture (dark strokes on light paper), (height, width) uint8."""
    rng = np.random.default_rng(seed)
    img = np.full((height, width), 225, np.uint8)
    if n_strokes is None:
        n_strokes = int(width * height / 900)
    for _ in range(n_strokes):
        kind = rng.integers(0, 4)
        col = int(rng.integers(0, 90))
        th = int(rng.integers(1, 4))
        p = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        if kind == 0:
            q = (p[0] + int(rng.integers(-40, 41)), p[1] + int(rng.integers(-40, 41)))
            cv2.line(img, p, q, col, th, cv2.LINE_AA)
        elif kind == 1:
            axes = (int(rng.integers(4, 25)), int(rng.integers(4, 25)))
            a0 = int(rng.integers(0, 360))
            cv2.ellipse(img, p, axes, int(rng.integers(0, 180)), a0, a0 + int(rng.integers(90, 360)),
                        col, th, cv2.LINE_AA)
        elif kind == 2:
            txt = "".join(chr(int(c)) for c in rng.integers(65, 91, size=int(rng.integers(1, 4))))
            cv2.putText(img, txt, p, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.4, 1.0)), col,
                        th, cv2.LINE_AA)
        else:
            pts = np.cumsum(rng.integers(-15, 16, size=(5, 2)), axis=0) + np.array(p)
            cv2.polylines(img, [pts.astype(np.int32)], False, col, th, cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 0.7)


def _rot_y(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _rot_z(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@dataclass
class Surface:
    """Extruded arc-length curve sheet, u in [0, U], v in [0, V] metres, posed by (R, offset)."""

    s: np.ndarray        # (n,) arc-length samples of the curve
    cx: np.ndarray       # (n,) local x(s)
    cz: np.ndarray       # (n,) local z(s)
    V: float
    R: np.ndarray        # (3, 3) local -> world rotation
    offset: np.ndarray   # (3,) world position of the local origin

    def world(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) uv -> (N, 3) world points."""
        local = np.stack([np.interp(uv[:, 0], self.s, self.cx), uv[:, 1],
                          np.interp(uv[:, 0], self.s, self.cz)], axis=1)
        return local @ self.R.T + self.offset

    def cast(self, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays X = t * dirs from the origin.  Returns uv (N, 2) and t (N,), NaN on a miss."""
        o = -self.offset @ self.R            # camera centre in local coords
        d = dirs @ self.R                    # ray directions in local coords
        o2 = np.array([o[0], o[2]])
        d2 = d[:, [0, 2]]
        q = np.stack([self.cx, self.cz], axis=1) - o2
        ref = d2.mean(axis=0)
        ref /= np.linalg.norm(ref)

        def polar(vec):
            return np.arctan2(ref[0] * vec[..., 1] - ref[1] * vec[..., 0], vec @ ref)

        psi_c = polar(q)
        psi_r = polar(d2)
        best_t = np.full(len(dirs), np.inf)
        best_uv = np.full((len(dirs), 2), np.nan)
        dpsi = np.diff(psi_c)
        sgn = np.sign(dpsi)
        breaks = np.flatnonzero(sgn[1:] != sgn[:-1]) + 1
        bounds = np.concatenate([[0], breaks, [len(dpsi)]])
        for a, b in zip(bounds[:-1], bounds[1:]):
            seg = slice(a, b + 1)
            ps, ss = psi_c[seg], self.s[seg]
            if ps[-1] < ps[0]:
                ps, ss = ps[::-1], ss[::-1]
            hit = (psi_r >= ps[0]) & (psi_r <= ps[-1])
            u = np.interp(psi_r[hit], ps, ss)
            Q = np.stack([np.interp(u, self.s, self.cx), np.interp(u, self.s, self.cz)], 1) - o2
            dh = d2[hit]
            t = np.einsum("ij,ij->i", Q, dh) / np.einsum("ij,ij->i", dh, dh)
            v = o[1] + t * d[hit, 1]
            ok = (t > 0) & (v >= 0) & (v <= self.V)
            idx = np.flatnonzero(hit)[ok]
            closer = t[ok] < best_t[idx]
            idx, u, v, t = idx[closer], u[ok][closer], v[ok][closer], t[ok][closer]
            best_t[idx] = t
            best_uv[idx] = np.stack([u, v], 1)
        best_t[~np.isfinite(best_t)] = np.nan
        return best_uv, best_t


@dataclass
class Frame:
    """One synthetic capture: everything on the capture grid plus the flat reference."""

    image: np.ndarray       # (H, W) uint8 captured image
    points: np.ndarray      # (H, W, 3) world metres, NaN off cloth
    mask: np.ndarray        # (H, W) bool cloth mask
    uv: np.ndarray          # (H, W, 2) exact (u, v) metres per pixel centre, NaN off cloth
    reference: np.ndarray   # (Hr, Wr) uint8 flat reference scan
    metres_per_pixel: float
    K: np.ndarray           # (3, 3) intrinsics
    surface: Surface

    def uv_at(self, xy: np.ndarray) -> np.ndarray:
        """Exact (N, 2) uv at sub-pixel capture positions (NaN where no cloth)."""
        return self.surface.cast(self._dirs(xy))[0]

    def _dirs(self, xy):
        xy = np.asarray(xy, float).reshape(-1, 2)
        return np.stack([(xy[:, 0] - self.K[0, 2]) / self.K[0, 0],
                         (xy[:, 1] - self.K[1, 2]) / self.K[1, 1], np.ones(len(xy))], axis=1)


def _curvature(kind: str, s: np.ndarray, U: float) -> np.ndarray:
    if kind == "flat":
        return np.zeros_like(s)
    if kind == "cylinder":
        return np.full_like(s, 1.0 / 0.35)
    if kind == "fold":
        # A gentle S-shaped fold: two opposite smooth bends.
        w = 0.05 * U / 0.4
        return 7.0 * (np.exp(-((s - 0.35 * U) / w) ** 2) - np.exp(-((s - 0.65 * U) / w) ** 2))
    if kind == "overhang":
        # A Z-fold: two opposite ~150 degree bends, so the middle strip runs back under the
        # first part and a band of cloth is hidden from the camera (self-occlusion).
        w = 0.02
        a = np.deg2rad(150.0) / (w * np.sqrt(np.pi))
        return a * (np.exp(-((s - 0.4 * U) / w) ** 2) - np.exp(-((s - 0.6 * U) / w) ** 2))
    raise ValueError(f"unknown surface kind {kind!r}")


def make_frame(kind: str = "fold", *, tilt_deg: float = 0.0, roll_deg: float = 0.0,
               size: tuple[int, int] = (400, 300), ref_size: tuple[int, int] = (480, 400),
               metres_per_pixel: float = 0.001, depth: float = 1.0, focal: float = 640.0,
               noise: float = 1.5, seed: int = 0) -> Frame:
    """Render one synthetic frame.  size/ref_size are (width, height) pixels."""
    W, H = size
    Wr, Hr = ref_size
    reference = line_art(Wr, Hr, seed)
    U, V = (Wr - 1) * metres_per_pixel, (Hr - 1) * metres_per_pixel
    s = np.linspace(0.0, U, 4001)
    kappa = _curvature(kind, s, U)
    ds = s[1] - s[0]
    phi = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    cx = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(phi[1:]) + np.cos(phi[:-1])) * ds)])
    cz = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(phi[1:]) + np.sin(phi[:-1])) * ds)])
    R = _rot_y(tilt_deg) @ _rot_z(roll_deg)
    centre = np.array([0.5 * (cx.min() + cx.max()), V / 2, 0.5 * (cz.min() + cz.max())])
    offset = np.array([0.0, 0.0, depth]) - R @ centre
    surface = Surface(s, cx, cz, V, R, offset)
    K = np.array([[focal, 0, (W - 1) / 2], [0, focal, (H - 1) / 2], [0, 0, 1.0]])

    frame = Frame(np.zeros((H, W), np.uint8), None, None, None, reference, metres_per_pixel, K,
                  surface)
    gx, gy = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    xy = np.stack([gx.ravel(), gy.ravel()], 1)
    dirs = frame._dirs(xy)
    uv, t = surface.cast(dirs)
    points = (t[:, None] * dirs).reshape(H, W, 3)
    mask = np.isfinite(t).reshape(H, W)
    # Intensity: 3x3 supersampling of the reference (bilinear) to avoid aliasing.
    acc = np.zeros(H * W)
    offs = (-1 / 3, 0.0, 1 / 3)
    for ox in offs:
        for oy in offs:
            uvs, _ = surface.cast(frame._dirs(xy + [ox, oy]))
            mx = (uvs[:, 0] / metres_per_pixel).astype(np.float32)
            my = (uvs[:, 1] / metres_per_pixel).astype(np.float32)
            mx[~np.isfinite(mx)] = -10
            my[~np.isfinite(my)] = -10
            val = cv2.remap(reference, mx.reshape(H, W), my.reshape(H, W), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=40)
            acc += val.ravel()
    img = acc / 9 + np.random.default_rng(seed + 1).normal(0, noise, H * W)
    frame.image = np.clip(np.round(img), 0, 255).astype(np.uint8).reshape(H, W)
    frame.points = points
    frame.mask = mask
    frame.uv = uv.reshape(H, W, 2)
    return frame
