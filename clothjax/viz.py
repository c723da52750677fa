"""PNG pictures of cloth: shaded 3D renders, energy maps (thesis Fig. 3.1) and energy plots.

Uses matplotlib's object-oriented API on the Agg canvas (no pyplot, no windows), so it
works headless and leaves global matplotlib state alone. Every PNG is written
atomically (temporary file beside the target, then ``os.replace``).

Conventions: ``x`` (n, 3) float vertex positions in metres; ``faces`` (F, 3) int
0-based triangles; ``uv`` (n, 2) float per-vertex surface coordinates; per-triangle
arrays have shape (F,). Inputs may be jax arrays (converted with ``np.asarray``).

Energy-map encoding (thesis section 3.2, Fig. 3.1): the logarithm of the stretch,
shear and bend energy densities of each triangle become its red, green and blue
channels. Each channel is ``clip((log10 e - floor) / (ceil - floor), 0, 1)``, with
zero energy mapped to 0 (black in that channel). Bend energy lives on edges in the
simulator; callers pass it already distributed to triangles (``e_bend_tri``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from clothjax.atomic import atomic_output
from clothjax.export import _faces, _positions, _uv

__all__ = [
    "LIGHT_DIR",
    "render_cloth",
    "energy_map_colors",
    "render_energy_map",
    "plot_energies",
    "render_flat_energy_map",
]

# Fixed world-space light direction (towards the light): from above (+z), a little
# from -x and -y, so a horizontal sheet is bright and folds show up.
LIGHT_DIR = np.array([-0.3, -0.5, 1.0]) / np.linalg.norm([-0.3, -0.5, 1.0])
_AMBIENT = 0.25  # fraction of brightness a triangle keeps when edge-on to the light
_CLOTH_RGB = (0.55, 0.70, 0.92)
_COLLIDER_RGBA = (0.5, 0.5, 0.5, 0.25)


def _save(fig: Figure, path: str | os.PathLike, dpi: int) -> None:
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)


def _face_colors(colors, n_faces: int) -> np.ndarray:
    if colors is None:
        return np.tile(_CLOTH_RGB, (n_faces, 1))
    c = np.asarray(colors, dtype=np.float64)
    if c.shape != (n_faces, 3):
        raise ValueError(f"colors: expected shape ({n_faces}, 3) RGB per face, got {c.shape}")
    if not np.isfinite(c).all() or c.min() < 0.0 or c.max() > 1.0:
        raise ValueError("colors: RGB values must be finite and lie in [0, 1]")
    return c


def _lambert(x: np.ndarray, f: np.ndarray, light: np.ndarray) -> np.ndarray:
    """(F,) brightness in [_AMBIENT, 1]: ambient + (1 - ambient) |n . l|.

    Two-sided Lambertian shading with the unit face normal n = (x1-x0) x (x2-x0) / |.|;
    degenerate (zero-area) triangles get the ambient level only.
    """
    tri = x[f]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(nrm, axis=1)
    cos = np.abs(nrm @ light) / np.where(length > 0, length, 1.0)
    cos[length == 0] = 0.0
    return _AMBIENT + (1.0 - _AMBIENT) * cos


def _vec(d: Mapping, key: str, i: int, size: int = 3) -> np.ndarray:
    if key not in d:
        raise ValueError(f"colliders[{i}] ({d.get('kind')!r}): missing key {key!r}")
    v = np.asarray(d[key], dtype=np.float64).reshape(-1)
    if v.shape != (size,) or not np.isfinite(v).all():
        raise ValueError(f"colliders[{i}]: {key!r} must be {size} finite number(s), got {d[key]!r}")
    return v


def _radius(d: Mapping, i: int) -> float:
    r = float(_vec(d, "radius", i, size=1)[0])
    if r <= 0:
        raise ValueError(f"colliders[{i}]: 'radius' must be positive (metres), got {r}")
    return r


def _collider_polys(colliders: Sequence[Mapping], lo: np.ndarray, hi: np.ndarray) -> tuple[list, list]:
    """Polygon groups ((P, k, 3) arrays, k corners each) for the colliders, and points bounding them.

    Each group has one polygon size because matplotlib pads ragged polygon lists
    with uninitialised values that corrupt projection and autoscaling.

    sphere: {"kind": "sphere", "center": (3,), "radius": r}, a 24x12 lat-long mesh.
    table: {"kind": "table", "center": (3,) top centre, "radius": r}, a horizontal
    disc (z-up) with a skirt of depth r/2 below it.
    plane: {"kind": "plane", "point": (3,), "normal": (3,)}, a square of the plane,
    centred on the point of the plane nearest the cloth's bounding-box centre (that
    point enters the axis limits) and as wide as the cloth's bounding box.
    """
    polys, bounds = [], []
    for i, d in enumerate(colliders):
        if not isinstance(d, Mapping) or "kind" not in d:
            raise ValueError(f"colliders[{i}]: expected a dict with a 'kind' key, got {d!r}")
        kind = d["kind"]
        if kind == "sphere":
            c, r = _vec(d, "center", i), _radius(d, i)
            th = np.linspace(0, 2 * np.pi, 25)
            ph = np.linspace(0, np.pi, 13)
            p = c + r * np.stack(
                [np.outer(np.sin(ph), np.cos(th)), np.outer(np.sin(ph), np.sin(th)), np.outer(np.cos(ph), np.ones_like(th))],
                axis=-1,
            )
            polys.append(np.stack([p[:-1, :-1], p[:-1, 1:], p[1:, 1:], p[1:, :-1]], axis=2).reshape(-1, 4, 3))
            bounds += [c - r, c + r]
        elif kind == "table":
            c, r = _vec(d, "center", i), _radius(d, i)
            th = np.linspace(0, 2 * np.pi, 49)
            rim = c + r * np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=1)
            polys.append(rim[None, :-1])
            low = rim - np.array([0.0, 0.0, 0.5 * r])
            polys.append(np.stack([rim[:-1], rim[1:], low[1:], low[:-1]], axis=1))
            bounds += [c - np.array([r, r, 0.5 * r]), c + np.array([r, r, 0.0])]
        elif kind == "plane":
            p0, nrm = _vec(d, "point", i), _vec(d, "normal", i)
            if np.linalg.norm(nrm) == 0:
                raise ValueError(f"colliders[{i}]: plane 'normal' must be non-zero")
            nrm = nrm / np.linalg.norm(nrm)
            t1 = np.cross(nrm, [1.0, 0.0, 0.0] if abs(nrm[0]) < 0.9 else [0.0, 1.0, 0.0])
            t1 /= np.linalg.norm(t1)
            t2 = np.cross(nrm, t1)
            mid = 0.5 * (lo + hi)
            mid = mid - ((mid - p0) @ nrm) * nrm
            h = 0.5 * max(float(np.max(hi - lo)), 1e-6)
            polys.append(np.array([[mid + h * (s * t1 + t * t2) for s, t in ((-1, -1), (1, -1), (1, 1), (-1, 1))]]))
            bounds.append(mid)
        else:
            raise ValueError(f"colliders[{i}]: unknown kind {kind!r}; expected 'sphere', 'table' or 'plane'")
    return polys, bounds


def _draw_cloth(
    ax, x: np.ndarray, f: np.ndarray, colors: np.ndarray, colliders: Sequence[Mapping], view: tuple[float, float]
) -> None:
    lo, hi = x.min(axis=0), x.max(axis=0)
    groups, bounds = _collider_polys(colliders, lo, hi)
    for polys in groups:
        # Colliders go behind the cloth (computed_zorder=False below): matplotlib sorts
        # whole collections, not individual polygons, so interleaving them is not possible.
        # autolim=False everywhere: the limits are set explicitly below.
        ax.add_collection3d(
            Poly3DCollection(polys, facecolors=_COLLIDER_RGBA, edgecolors=(0.4, 0.4, 0.4, 0.15), linewidths=0.3, zorder=1),
            autolim=False,
        )
    shaded = np.clip(colors * _lambert(x, f, LIGHT_DIR)[:, None], 0.0, 1.0)
    ax.add_collection3d(
        Poly3DCollection(x[f], facecolors=shaded, edgecolors=shaded, linewidths=0.2, zorder=2), autolim=False
    )
    # Equal aspect: a cube around everything drawn (metres on every axis).
    pts = np.vstack([lo, hi, *bounds])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    mid, half = 0.5 * (lo + hi), 0.5 * max(float(np.max(hi - lo)), 1e-6)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=view[0], azim=view[1])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def _figure_3d(size: tuple[float, float], dpi: int):
    fig = Figure(figsize=size, dpi=dpi)
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    return fig, ax


def render_cloth(
    path: str | os.PathLike,
    x,
    faces,
    *,
    colors=None,
    colliders: Sequence[Mapping] = (),
    title: str | None = None,
    view: tuple[float, float] = (25.0, -60.0),
    size: tuple[float, float] = (6.0, 6.0),
    dpi: int = 100,
) -> None:
    """Write a shaded PNG of the cloth mesh.

    x: (n, 3) float, metres. faces: (F, 3) int, 0-based. colors: optional (F, 3) RGB
    in [0, 1] per face (default light blue); every face is shaded two-sided
    Lambertian, brightness ``0.25 + 0.75 |n . LIGHT_DIR|``. colliders: dicts
    ``{"kind": "sphere", "center", "radius"}``, ``{"kind": "table", "center"
    (top centre), "radius"}`` or ``{"kind": "plane", "point", "normal"}``, drawn as
    faint grey behind the cloth. view: (elevation, azimuth) in degrees. size:
    inches; dpi: pixels per inch. Axes are equal-scaled, in metres.
    """
    x = _positions(x)
    f = _faces(faces, x.shape[0])
    c = _face_colors(colors, f.shape[0])
    fig, ax = _figure_3d(size, dpi)
    _draw_cloth(ax, x, f, c, colliders, view)
    if title:
        ax.set_title(title)
    _save(fig, path, dpi)


def _per_triangle(e, name: str, n_faces: int | None) -> np.ndarray:
    a = np.asarray(e, dtype=np.float64)
    if a.ndim != 1 or (n_faces is not None and a.shape[0] != n_faces):
        want = "(F,)" if n_faces is None else f"({n_faces},)"
        raise ValueError(f"{name}: expected shape {want} of per-triangle energy densities, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains non-finite energies")
    if (a < 0).any():
        raise ValueError(f"{name}: energies must be non-negative, got minimum {a.min()}")
    return a


def _limits(value, name: str) -> np.ndarray | None:
    """None, or (3,) log10 limits from a scalar (shared) or 3 per-channel values."""
    if value is None:
        return None
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.size not in (1, 3) or not np.isfinite(v).all():
        raise ValueError(f"{name}: expected a finite log10 value or 3 of them (R, G, B), got {value!r}")
    return np.broadcast_to(v, (3,)).copy()


def _energy_channels(e_stretch, e_shear, e_bend_tri, floor, ceil, n_faces=None):
    """(F, 3) colours in [0, 1] and the (3, 2) log10 range [floor, ceil] used per channel."""
    chans = [
        _per_triangle(e_stretch, "e_stretch", n_faces),
        _per_triangle(e_shear, "e_shear", n_faces),
        _per_triangle(e_bend_tri, "e_bend_tri", n_faces),
    ]
    if len({len(c) for c in chans}) != 1:
        raise ValueError(f"e_stretch, e_shear, e_bend_tri: lengths differ ({[len(c) for c in chans]})")
    lo_all, hi_all = _limits(floor, "floor"), _limits(ceil, "ceil")
    out = np.zeros((len(chans[0]), 3))
    ranges = np.full((3, 2), np.nan)
    for k, e in enumerate(chans):
        pos = e > 0
        if not pos.any():
            continue  # an all-zero channel stays 0; its range is undefined (NaN)
        loge = np.log10(e[pos])
        # Robust default range: 1st..99th percentile of the positive values' logs.
        lo = np.percentile(loge, 1.0) if lo_all is None else lo_all[k]
        hi = np.percentile(loge, 99.0) if hi_all is None else hi_all[k]
        if hi < lo:
            raise ValueError(f"floor/ceil: channel {'RGB'[k]} has floor {lo} above ceil {hi}")
        if hi > lo:
            out[pos, k] = np.clip((loge - lo) / (hi - lo), 0.0, 1.0)
        else:  # a single level: at or above it is full intensity
            out[pos, k] = (loge >= lo).astype(np.float64)
        ranges[k] = (lo, hi)
    return out, ranges


def energy_map_colors(e_stretch, e_shear, e_bend_tri, *, floor=None, ceil=None) -> np.ndarray:
    """Per-triangle RGB encoding of energy (thesis section 3.2, Fig. 3.1).

    e_stretch, e_shear, e_bend_tri: (F,) non-negative energy densities per triangle
    (J/m^2; bend energy already distributed from edges to triangles).
    floor, ceil: log10 energy limits, either one number shared by all channels or
    three (R, G, B); None picks each channel's 1st / 99th percentile of log10 of its
    positive values. Returns (F, 3) floats in [0, 1]:
    R = stretch, G = shear, B = bend, each ``clip((log10 e - floor)/(ceil - floor), 0, 1)``;
    zero energy gives 0. Each channel depends only on its own energy.
    """
    return _energy_channels(e_stretch, e_shear, e_bend_tri, floor, ceil)[0]


def _legend_text(ranges: np.ndarray) -> list[tuple[str, str]]:
    lines = []
    for k, (name, col) in enumerate((("stretch", "red"), ("shear", "green"), ("bend", "blue"))):
        lo, hi = ranges[k]
        span = "all zero" if np.isnan(lo) else f"log10 E in [{lo:.2f}, {hi:.2f}]"
        lines.append((f"{'RGB'[k]}: {name}  ({span})", col))
    return lines


def _add_legend(fig: Figure, ranges: np.ndarray) -> None:
    for row, (text, col) in enumerate(_legend_text(ranges)):
        fig.text(0.02, 0.98 - 0.03 * row, text, color=col, fontsize=8, family="monospace", va="top")


def render_energy_map(
    path: str | os.PathLike,
    x,
    faces,
    e_stretch,
    e_shear,
    e_bend_tri,
    *,
    floor=None,
    ceil=None,
    colliders: Sequence[Mapping] = (),
    title: str | None = None,
    view: tuple[float, float] = (25.0, -60.0),
    size: tuple[float, float] = (6.0, 6.0),
    dpi: int = 100,
) -> None:
    """Write a shaded PNG of the cloth coloured by ``energy_map_colors`` with an R/G/B legend.

    x: (n, 3) metres; faces: (F, 3); energies: (F,) densities per triangle. Other
    keywords as in ``energy_map_colors`` and ``render_cloth``.
    """
    x = _positions(x)
    f = _faces(faces, x.shape[0])
    colors, ranges = _energy_channels(e_stretch, e_shear, e_bend_tri, floor, ceil, n_faces=f.shape[0])
    fig, ax = _figure_3d(size, dpi)
    _draw_cloth(ax, x, f, colors, colliders, view)
    if title:
        ax.set_title(title)
    _add_legend(fig, ranges)
    _save(fig, path, dpi)


def render_flat_energy_map(
    path: str | os.PathLike,
    uv,
    faces,
    e_stretch,
    e_shear,
    e_bend_tri,
    *,
    floor=None,
    ceil=None,
    title: str | None = None,
    size: tuple[float, float] = (6.0, 6.0),
    dpi: int = 100,
) -> None:
    """Write a PNG of the energy map laid flat in (u, v) space (unshaded).

    uv: (n, 2) per-vertex surface coordinates (metres of rest cloth); faces: (F, 3);
    energies: (F,) densities per triangle. Flat maps of different mesh resolutions
    line up, which makes them easy to compare (thesis Fig. 3.2). Pass the same
    floor/ceil to compare several maps on one scale.
    """
    uva = np.asarray(uv)
    if uva.ndim != 2 or uva.shape[1] != 2:
        raise ValueError(f"uv: expected shape (n, 2) per-vertex surface coordinates, got {uva.shape}")
    uv = _uv(uva, uva.shape[0])
    f = _faces(faces, uv.shape[0])
    colors, ranges = _energy_channels(e_stretch, e_shear, e_bend_tri, floor, ceil, n_faces=f.shape[0])
    fig = Figure(figsize=size, dpi=dpi)
    ax = fig.add_axes((0.14, 0.12, 0.80, 0.70))  # the top 18% holds the legend and title
    # Aliased, edgeless polygons: antialiased edges would leave light seams between triangles.
    ax.add_collection(PolyCollection(uv[f], facecolors=colors, edgecolors="none", antialiaseds=False))
    ax.set_xlim(uv[:, 0].min(), uv[:, 0].max())
    ax.set_ylim(uv[:, 1].min(), uv[:, 1].max())
    ax.set_aspect("equal")
    ax.set_facecolor("white")
    ax.set_xlabel("u")
    ax.set_ylabel("v")
    if title:
        ax.set_title(title)
    _add_legend(fig, ranges)
    _save(fig, path, dpi)


def plot_energies(
    path: str | os.PathLike,
    t,
    energies: Mapping[str, object],
    *,
    logy: bool = True,
    title: str | None = None,
    size: tuple[float, float] = (7.0, 4.5),
    dpi: int = 100,
) -> None:
    """Write a PNG of energy against time, one line per entry of ``energies``.

    t: (T,) seconds. energies: name -> (T,) joules (e.g. stretch, shear, bend,
    kinetic, gravitational). With ``logy`` the y axis is logarithmic when every value
    is positive, and symmetric-log (linear near zero) otherwise, so negative or
    zero energies (e.g. gravitational potential) are still drawn.
    """
    tt = np.asarray(t, dtype=np.float64)
    if tt.ndim != 1 or tt.size == 0:
        raise ValueError(f"t: expected shape (T,) times in seconds with T >= 1, got {tt.shape}")
    if not np.isfinite(tt).all():
        raise ValueError("t: contains non-finite times")
    if not energies:
        raise ValueError("energies: no series given")
    series = {}
    for name, e in energies.items():
        a = np.asarray(e, dtype=np.float64)
        if a.shape != tt.shape:
            raise ValueError(f"energies[{name!r}]: expected shape {tt.shape} like t, got {a.shape}")
        bad = ~np.isfinite(a)
        if bad.any():
            raise ValueError(f"energies[{name!r}]: non-finite value at index {int(np.argmax(bad))}")
        series[name] = a
    fig = Figure(figsize=size, dpi=dpi)
    ax = fig.add_subplot()
    for name, a in series.items():
        ax.plot(tt, a, label=name, lw=1.5)
    if logy:
        allv = np.concatenate(list(series.values()))
        if (allv > 0).all():
            ax.set_yscale("log")
        else:
            nz = np.abs(allv[allv != 0])
            linthresh = max(float(nz.min()), 1e-9 * float(nz.max())) if nz.size else 1.0
            ax.set_yscale("symlog", linthresh=linthresh)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("energy (J)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    _save(fig, path, dpi)
