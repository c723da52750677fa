"""A fit's checkpoint: every start's stages and history, and the running stage's solver state."""

from __future__ import annotations

import json
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp

from clothjax.atomic import atomic_output, write_json
from clothjax.errors import CheckpointMismatch, FileFormatError

from fitting.optimise.results import FitRun, from_jsonable, to_jsonable


def _differences(mine, theirs, prefix: str = "") -> list[str]:
    """Dotted key paths where two JSON-like values differ."""
    if isinstance(mine, dict) and isinstance(theirs, dict):
        out = []
        for k in sorted(set(mine) | set(theirs), key=str):
            out += _differences(mine.get(k), theirs.get(k), f"{prefix}.{k}" if prefix else str(k))
        return out
    return [] if mine == theirs else [prefix or "(top level)"]


class Checkpoint:
    """``<folder>/progress.json`` (every start's stages and history) plus the running stage's
    solver state (``solver_state.eqx``), both written atomically after every step.

    ``fingerprint`` identifies what the checkpoint belongs to; ``inputs`` (JSON-able: the
    configuration and the capture's hash) is stored beside it, so that a mismatch raises
    :class:`~clothjax.errors.CheckpointMismatch` naming the keys that differ."""

    def __init__(self, folder: Path | None, fingerprint: str, inputs: dict | None = None):
        self.folder = folder
        self.fingerprint = fingerprint
        self.inputs = inputs

    def save(self, runs: list[FitRun], y=None, state=None) -> None:
        if self.folder is None:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        if state is not None:
            with atomic_output(self.folder / "solver_state.eqx") as tmp:
                eqx.tree_serialise_leaves(tmp, (jnp.asarray(y), state))
        write_json(self.folder / "progress.json", {"fingerprint": self.fingerprint, "inputs": self.inputs,
                                                   "runs": [to_jsonable(r) for r in runs]}, indent=None)

    def load(self) -> list[FitRun] | None:
        """The runs saved so far, or None where there is no checkpoint."""
        path = None if self.folder is None else self.folder / "progress.json"
        if path is None or not path.is_file():
            return None
        try:
            data = json.loads(path.read_text())
            fp, runs = data["fingerprint"], data["runs"]
        except (ValueError, KeyError, TypeError) as exc:
            raise FileFormatError(f"{path}: not a readable fit checkpoint ({type(exc).__name__}: {exc}); "
                                  "remove the checkpoint folder or run without --resume") from None
        if fp != self.fingerprint:
            keys = _differences(self.inputs, data.get("inputs")) if self.inputs and data.get("inputs") else []
            what = (f"these keys differ: {', '.join(keys[:8])}" + (" …" if len(keys) > 8 else "")) if keys else \
                "the configuration or the capture differs"
            raise CheckpointMismatch(f"{self.folder}: the checkpoint belongs to a different configuration or "
                                     f"capture ({what}); remove it or run without --resume")
        try:
            return [from_jsonable(r) for r in runs]
        except (KeyError, TypeError, ValueError) as exc:
            raise FileFormatError(f"{path}: a fit checkpoint with an unreadable run ({type(exc).__name__}: {exc}); "
                                  "remove the checkpoint folder or run without --resume") from None

    def load_state(self, template_y, template_state):
        """The running stage's (y, solver state), shaped like the templates."""
        path = self.folder / "solver_state.eqx"
        try:
            return eqx.tree_deserialise_leaves(path, (jnp.asarray(template_y), template_state))
        except Exception as exc:  # noqa: BLE001 - equinox raises whatever numpy's loader raises
            raise FileFormatError(f"{path}: the running stage's solver state cannot be read "
                                  f"({type(exc).__name__}: {exc}); remove the checkpoint folder or run "
                                  "without --resume") from None
