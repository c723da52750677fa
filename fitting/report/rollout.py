"""The fitted rollout on disk: ``rollout.npz`` and OBJ frames with the rest (u,v) as ``vt``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clothjax.export import export_frames

from fitting.model.scene import Scene


def write_rollout(out: Path, rollout, scene: Scene) -> None:
    """``rollout.npz`` and ``frames/frame_NNNN.obj`` (with the rest (u,v) as ``vt``)."""
    rollout.save(out / "rollout.npz")
    x = np.concatenate([np.asarray(scene.state0.x)[None], np.asarray(rollout.x)])
    export_frames(out / "frames", x, np.asarray(scene.mesh.faces), uv=np.asarray(scene.mesh.uv))
