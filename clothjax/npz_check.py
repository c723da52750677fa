"""Reading an ``.npz`` archive and checking its arrays against a schema, with errors that name them.

A schema maps each key to a :class:`Spec`: its shape as a tuple of sizes, where a string is a
named size shared by every key that uses it (``("F", "H", "W", 3)``), the kinds of dtype it may
have (numpy ``dtype.kind`` letters: ``"f"`` float, ``"iu"`` integers, ``"b"`` bool, ``"US"``
text) and whether it must be present. :func:`check_arrays` binds each named size at its first
use (in the schema's order) and names the file, the key, what was found and what was expected.
Finiteness is the caller's decision (refuse or drop and count), so it is not checked here.
"""

from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clothjax.errors import FileFormatError, require_file

__all__ = ["Spec", "load_npz", "check_arrays"]

_KIND_WORDS = {"f": "float", "i": "integer", "u": "unsigned integer", "b": "bool", "U": "text", "S": "bytes",
               "c": "complex", "O": "object", "M": "datetime", "m": "timedelta", "V": "void"}


@dataclass(frozen=True)
class Spec:
    """shape: sizes (int) or named sizes (str); ``...`` as the last item allows any trailing axes.
    kinds: allowed ``dtype.kind`` letters. required: the key must be present."""

    shape: tuple
    kinds: str
    required: bool = True


def load_npz(path, *, what: str | None = None) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` file ``path`` as a dict, read in full; no pickled objects.

    what: the file's kind for messages ("capture.npz"; default the file name). Raises
    :class:`MissingInput` when it does not exist and :class:`FileFormatError` naming the file
    when it is truncated, not an npz archive, holds pickled objects or cannot be decompressed."""
    path = Path(path)
    what = what or path.name
    require_file(path, what)
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise FileFormatError(f"{path}: holds a single .npy array, expected {what} (an .npz archive)")
        with z:
            return {k: z[k] for k in z.files}
    except FileFormatError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError, RuntimeError) as exc:
        reason = str(exc) or type(exc).__name__
        if "pickle" in reason:
            reason = "it holds Python objects (pickled) or is not an npz archive"
        raise FileFormatError(f"{path}: cannot read it as {what}: {reason} (truncated or not an npz "
                              f"archive?)") from None


def _shape_text(shape: tuple) -> str:
    return "(" + ", ".join("..." if s is Ellipsis else str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def check_arrays(path, data: dict, schema: dict[str, Spec], *, what: str | None = None,
                 sizes: dict[str, int] | None = None) -> dict[str, int]:
    """Check ``data``'s keys, dtypes and shapes against ``schema``; return the named sizes bound.

    sizes: named sizes already known (e.g. ``{"C": 3}``). Raises :class:`FileFormatError`
    naming ``path``, the key, the shape or dtype found and the one expected."""
    what = what or Path(path).name
    missing = [k for k, s in schema.items() if s.required and k not in data]
    if missing:
        raise FileFormatError(f"{path}: not a {what}, lacks keys {missing} "
                              f"(it has {sorted(data) or 'no arrays'})")
    bound: dict[str, int] = dict(sizes or {})
    origin: dict[str, str] = {k: "given" for k in bound}
    for key, spec in schema.items():
        if key not in data:
            continue
        arr = data[key]
        if arr.dtype.kind not in spec.kinds:
            want = " or ".join(_KIND_WORDS.get(c, c) for c in spec.kinds)
            raise FileFormatError(f"{path}: {key} has dtype {arr.dtype} ({_KIND_WORDS.get(arr.dtype.kind, '?')}), "
                                  f"expected {want}")
        shape = spec.shape
        fixed = shape[:-1] if shape and shape[-1] is Ellipsis else shape
        if (len(arr.shape) != len(fixed)) if fixed is shape else (len(arr.shape) < len(fixed)):
            raise FileFormatError(f"{path}: {key} has shape {arr.shape} ({arr.ndim} axes), expected "
                                  f"{_shape_text(shape)}")
        for axis, (want, got) in enumerate(zip(fixed, arr.shape)):
            if isinstance(want, str):
                if want not in bound:
                    bound[want], origin[want] = got, key
                elif bound[want] != got:
                    raise FileFormatError(
                        f"{path}: {key} has shape {arr.shape}, expected {_shape_text(shape)} with {want} = "
                        f"{bound[want]} (from {origin[want]}); axis {axis} has {got}")
            elif want != got:
                raise FileFormatError(f"{path}: {key} has shape {arr.shape}, expected {_shape_text(shape)}")
    return bound
