"""Atomic file writes for capture outputs: write to a temporary file in the target folder,
then ``os.replace``, so a reader (or a restarted run) never sees a half-written file.

Thin wrappers over :func:`clothjax.export.atomic_output`, the project's one atomic writer.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from clothjax.export import atomic_output


def write_bytes(path, data: bytes) -> None:
    with atomic_output(path) as tmp:
        Path(tmp).write_bytes(data)


def write_text(path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_png(path, image: np.ndarray) -> None:
    """image: (H, W) or (H, W, 3) uint8 (BGR for colour)."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode the image as PNG")
    write_bytes(path, buf.tobytes())


def savez(path, *, compressed: bool = False, **arrays) -> None:
    """np.savez (or savez_compressed) to ``path`` atomically; no pickled objects."""
    with atomic_output(path) as tmp:
        (np.savez_compressed if compressed else np.savez)(tmp, **arrays)


def write_figure(path, fig, *, dpi: int = 100) -> None:
    """Save a matplotlib figure as PNG to ``path`` atomically, then close it."""
    import matplotlib.pyplot as plt

    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    plt.close(fig)
