"""The project's one atomic writer, and strict JSON.

Every file the project writes goes through :func:`atomic_output`: a temporary file beside the
target, then ``os.replace``, so a reader (or a restarted run) never sees a half-written file
under the real name. The other writers here are thin wrappers over it.

JSON is written strictly (RFC 8259): a value that is not finite becomes ``null`` and a sibling
key ``<key>_reason`` says what it was (:func:`strict_json`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import secrets
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from clothjax.errors import FileFormatError, require_file

__all__ = ["atomic_output", "write_bytes", "write_text", "write_json", "strict_json", "savez", "write_png",
           "write_figure", "read_json", "restore_nonfinite"]


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success move it onto ``path``.

    The temporary file lives in the same folder (so ``os.replace`` is atomic) and keeps the
    destination's suffix (so suffix-sniffing writers pick the right format). On an exception the
    temporary file is removed and ``path`` is left untouched. Parent folders are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A fresh unique name rather than tempfile.mkstemp, whose 0600 mode would be kept
    # by os.replace; the writer creates the file with the usual umask permissions.
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(6)}.tmp{path.suffix}"
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path, data: bytes) -> None:
    with atomic_output(path) as tmp:
        Path(tmp).write_bytes(data)


def write_text(path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def _describe(v: float) -> str:
    return "NaN (not a number)" if math.isnan(v) else ("+infinity" if v > 0 else "-infinity")


def strict_json(obj):
    """``obj`` with numpy scalars and arrays as plain Python, and every non-finite float as ``None``.

    In a dict, a key whose value is (or contains) a non-finite number gets a sibling
    ``<key>_reason`` naming what was there ("+infinity at [1]"), unless the caller already set one.
    """
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out[k] = strict_json(v)
            if f"{k}_reason" not in obj:
                bad = _nonfinite(v)
                if bad:
                    out[f"{k}_reason"] = bad
        return out
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _nonfinite(v) -> str | None:
    """What is not finite in a float or a (nested) list of floats, in words ("+infinity at [1]",
    "NaN (not a number) at [0][2]"); None when all is finite or ``v`` holds other things."""
    if isinstance(v, (float, np.floating)) and not math.isfinite(float(v)):
        return _describe(float(v))
    if isinstance(v, np.ndarray) and v.dtype.kind == "f":
        v = v.tolist()
    if not isinstance(v, (list, tuple)) or not v:
        return None
    bad: list[str] = []

    def walk(x, at: str) -> bool:
        if isinstance(x, (list, tuple)):
            return all(walk(y, f"{at}[{i}]") for i, y in enumerate(x))
        if isinstance(x, (float, np.floating)):
            if not math.isfinite(float(x)):
                bad.append(f"{_describe(float(x))} at {at}")
            return True
        return x is None or isinstance(x, (int, np.integer))

    return "; ".join(bad) or None if walk(v, "") else None


_REASON = re.compile(r"(NaN \(not a number\)|\+infinity|-infinity)(?: at ((?:\[\d+\])+))?")
_VALUES = {"NaN (not a number)": math.nan, "+infinity": math.inf, "-infinity": -math.inf}


def restore_nonfinite(obj):
    """The inverse of :func:`strict_json` for what it marked: in a dict, a ``<key>_reason``
    written for a null (or nulls in a list) puts the NaN or infinity back and is removed.
    Reasons that name no non-finite number (a caller's own) are kept."""
    if isinstance(obj, list):
        return [restore_nonfinite(v) for v in obj]
    if not isinstance(obj, dict):
        return obj
    out = {k: restore_nonfinite(v) for k, v in obj.items()}
    for key in [k for k in obj if not k.endswith("_reason")]:
        reason = obj.get(f"{key}_reason")
        if not isinstance(reason, str):
            continue
        hits = [m for part in reason.split("; ") if (m := _REASON.fullmatch(part))]
        if not hits or len(hits) != len(reason.split("; ")):
            continue
        value = out[key]
        for m in hits:
            idx = [int(i) for i in re.findall(r"\d+", m.group(2) or "")]
            if not idx:
                value = _VALUES[m.group(1)]
                continue
            node = value
            for i in idx[:-1]:
                node = node[i]
            node[idx[-1]] = _VALUES[m.group(1)]
        out[key] = value
        del out[f"{key}_reason"]
    return out


def write_json(path, doc, *, indent: int | None = 1) -> None:
    """``doc`` as strict JSON (:func:`strict_json`), written atomically."""
    write_text(path, json.dumps(strict_json(doc), indent=indent, allow_nan=False) + "\n")


def savez(path, *, compressed: bool = False, **arrays) -> None:
    """np.savez (or savez_compressed) to ``path`` atomically; no pickled objects."""
    with atomic_output(path) as tmp:
        (np.savez_compressed if compressed else np.savez)(tmp, **arrays)


def write_png(path, image: np.ndarray) -> None:
    """image: (H, W) or (H, W, 3) uint8 (BGR for colour), encoded by OpenCV."""
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode the image as PNG")
    write_bytes(path, buf.tobytes())


def write_figure(path, fig, *, dpi: int = 100) -> None:
    """Save a matplotlib figure as PNG to ``path`` atomically, then close it."""
    import matplotlib.pyplot as plt

    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    plt.close(fig)


def read_json(path, *, what: str | None = None, required=(), restore: bool = False) -> dict:
    """A JSON object from ``path``, parsed strictly (``NaN`` and ``Infinity`` refused, as RFC 8259
    does), with ``required`` top-level keys; ``restore``: the non-finite numbers that
    :func:`write_json` wrote as null put back (:func:`restore_nonfinite`). Raises ``MissingInput`` or ``FileFormatError``
    (clothjax.errors) naming the file, and the line and column of a syntax error."""
    path = Path(path)
    what = what or path.name
    require_file(path, what)

    def refuse(name):
        raise ValueError(f"{name} is not JSON (RFC 8259 has no non-finite numbers)")

    try:
        doc = json.loads(path.read_text(encoding="utf-8"), parse_constant=refuse)
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"{path}: not valid JSON at line {exc.lineno} column {exc.colno} ({exc.msg}); "
                              f"truncated or not {what}?") from None
    except (ValueError, UnicodeDecodeError, OSError) as exc:
        raise FileFormatError(f"{path}: cannot read it as {what}: {exc}") from None
    if not isinstance(doc, dict):
        raise FileFormatError(f"{path}: holds a JSON {type(doc).__name__}, expected {what} (a JSON object)")
    missing = [k for k in required if k not in doc]
    if missing:
        raise FileFormatError(f"{path}: not a {what}, lacks keys {missing}")
    return restore_nonfinite(doc) if restore else doc
