"""``fit.gif``: the fitted rollout over the captured points, frame by frame, residuals in colour.

What a user looks at first: for every fitted frame, the simulated cloth (a wireframe surface)
and the captured feature points, each coloured by its distance to the simulated point of the
same (u,v), with the frame's RMS residual in the title. Written with matplotlib's Pillow writer
(an animated GIF), atomically.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

from clothjax.atomic import atomic_output  # noqa: E402


def write_animation(path: Path, frames: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]],
                    faces: np.ndarray, *, fps: float = 4.0, max_points: int = 800) -> None:
    """``frames`` = [(frame number, simulated x (n, 3) m, captured points (m, 3) m, their residual
    (m,) mm or empty), ...] in time order; ``faces`` (F, 3). One GIF frame per fitted frame."""
    allp = np.concatenate([np.concatenate([x, p]) if len(p) else x for _, x, p, _ in frames])
    c, r = allp.mean(axis=0), 0.55 * np.ptp(allp, axis=0).max()
    emax = max([float(np.percentile(e, 95)) for *_, e in frames if len(e)] or [1.0])
    fig = plt.figure(figsize=(5.6, 5.0))
    ax = fig.add_subplot(projection="3d")
    sm = plt.cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(0, emax))
    fig.colorbar(sm, ax=ax, shrink=0.6, label="residual (mm)")

    def draw(i):
        num, x, pts, err = frames[i]
        ax.clear()
        ax.plot_trisurf(x[:, 0], x[:, 1], x[:, 2], triangles=faces, color=(0.6, 0.7, 0.9, 0.3),
                        edgecolor=(0.2, 0.3, 0.6, 0.45), linewidth=0.2)
        step = max(1, len(pts) // max_points)
        if len(pts):
            col = sm.to_rgba(err[::step]) if len(err) == len(pts) else "C3"
            ax.scatter(pts[::step, 0], pts[::step, 1], pts[::step, 2], s=3, c=col, depthshade=False)
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        rms = f"RMS {np.sqrt(np.mean(err ** 2)):.2f} mm" if len(err) else "no features"
        ax.set_title(f"frame {num}: fitted cloth and captured points ({rms})")
        return []

    anim = FuncAnimation(fig, draw, frames=len(frames), blit=False)
    with atomic_output(path) as tmp:
        anim.save(tmp, writer=PillowWriter(fps=fps), dpi=80)
    plt.close(fig)
