"""The fit report's figures (PNG, written atomically): loss curve, parameter paths, residual
per frame, the fitted cloth over the captured points, feature residuals on the flat (u,v)
cloth, and the correlation matrix."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from clothjax.atomic import write_figure  # noqa: E402


def loss_curve(path: Path, history: list[dict]) -> None:
    """Loss (½‖r‖²) at every evaluated point and the best so far, per step; stage changes marked."""
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = np.arange(1, len(history) + 1)
    trial = np.array([h["loss"] for h in history], float)
    best = np.array([h["best_loss"] for h in history], float)
    acc = np.array([h["accepted"] for h in history], bool)
    ax.semilogy(steps, best, "-", color="C0", label="accepted")
    ax.semilogy(steps[~acc], trial[~acc], "x", color="C3", ms=4, label="rejected trial")
    for i in range(1, len(history)):
        if history[i]["stage"] != history[i - 1]["stage"] or history[i].get("start") != history[i - 1].get("start"):
            ax.axvline(i + 0.5, color="0.7", lw=0.8)
    ax.set_xlabel("optimiser step (grey lines: next window / start)")
    ax.set_ylabel("loss ½‖r‖²")
    ax.legend()
    ax.set_title("Loss")
    write_figure(path, fig)


def parameter_paths(path: Path, history: list[dict], names, values_of) -> None:
    """Each free constant along the evaluated points, relative to its final value."""
    if not names:
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    vals = np.array([values_of(np.asarray(h["theta"])) for h in history])
    acc = np.array([h["accepted"] for h in history], bool)
    final = vals[acc][-1] if acc.any() else vals[-1]
    for i, n in enumerate(names):
        ax.semilogy(np.arange(1, len(vals) + 1)[acc], np.abs(vals[acc, i] / final[i]), ".-", ms=3, label=n)
    ax.set_xlabel("optimiser step (accepted points)")
    ax.set_ylabel("value / final value")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Parameter paths")
    write_figure(path, fig)


def residual_per_frame(path: Path, frame_numbers, rms: dict[str, list[float]]) -> None:
    """RMS error (mm) per fitted frame for each term."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for term, vals in rms.items():
        ax.plot(frame_numbers, vals, "o-", ms=3, label=term)
    ax.set_xlabel("frame")
    ax.set_ylabel("RMS error (mm)")
    ax.legend()
    ax.set_title("Residual per frame")
    write_figure(path, fig)


def overlay(path: Path, frames: list[tuple[int, np.ndarray, np.ndarray]], faces: np.ndarray) -> None:
    """The fitted cloth (wireframe) over the captured points for a few frames:
    ``frames`` = [(frame number, simulated x (n, 3), captured points (m, 3)), ...]."""
    fig = plt.figure(figsize=(4.2 * len(frames), 4.2))
    for i, (num, x, pts) in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), i + 1, projection="3d")
        ax.plot_trisurf(x[:, 0], x[:, 1], x[:, 2], triangles=faces, color=(0.6, 0.7, 0.9, 0.35),
                        edgecolor=(0.2, 0.3, 0.6, 0.5), linewidth=0.2)
        if len(pts):
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1.5, c="C3", depthshade=False)
        allp = np.concatenate([x, pts]) if len(pts) else x
        c, r = allp.mean(axis=0), 0.55 * np.ptp(allp, axis=0).max()
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
        ax.set_title(f"frame {num}")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    fig.suptitle("Fitted cloth (blue) and captured points (red)")
    write_figure(path, fig)


def uv_residuals(path: Path, uv: np.ndarray, err_mm: np.ndarray, size, origin) -> None:
    """Feature residuals (mm, mean over frames per cell) painted on the flat (u,v) cloth."""
    fig, ax = plt.subplots(figsize=(5.5, 5))
    if len(uv):
        hb = ax.hexbin(uv[:, 0], uv[:, 1], C=err_mm, reduce_C_function=np.mean, gridsize=24, cmap="viridis",
                       extent=(origin[0], origin[0] + size[0], origin[1], origin[1] + size[1]))
        fig.colorbar(hb, ax=ax, label="mean |residual| (mm)")
    ax.set_aspect("equal")
    ax.invert_yaxis()
    ax.set_xlabel("u (m)")
    ax.set_ylabel("v (m)")
    ax.set_title("Feature residuals on the flat cloth")
    write_figure(path, fig)


def correlation(path: Path, names, corr) -> None:
    """The constants' correlation matrix as a heat map."""
    if not names:
        return
    corr = np.asarray(corr)
    fig, ax = plt.subplots(figsize=(1 + 0.75 * len(names), 0.8 + 0.7 * len(names)))
    im = ax.imshow(corr, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax.set_yticks(range(len(names)), names)
    for i in range(len(names)):
        for j in range(len(names)):
            ax.text(j, i, f"{corr[i, j]:.2f}", ha="center", va="center", fontsize=7,
                    color="w" if abs(corr[i, j]) > 0.6 else "k")
    fig.colorbar(im, ax=ax)
    ax.set_title("Correlation of the fitted constants")
    fig.tight_layout()
    write_figure(path, fig)
