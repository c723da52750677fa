"""Opening an HDF5 file that a run reads back (a checkpoint, a sample store), with errors that name it.

h5py's own ``OSError`` ("unable to open file: bad object header version number") says neither
what the file should have been nor what to do; :func:`open_h5` says both. The datasets of an
open file can be checked with :func:`clothjax.npz_check.check_arrays`, which takes any mapping
of arrays with ``dtype`` and ``shape`` (an ``h5py.Group`` is one).
"""

from __future__ import annotations

from pathlib import Path

from clothjax.errors import FileFormatError, require_file

__all__ = ["open_h5"]


def open_h5(path, *, what: str | None = None, mode: str = "r"):
    """``h5py.File(path, mode)`` for an existing file ("r" or "r+"); :class:`MissingInput` when
    it does not exist, :class:`FileFormatError` naming the file when it is truncated, not HDF5
    or locked by another process."""
    import h5py

    path = Path(path)
    what = what or path.name
    require_file(path, what)
    try:
        return h5py.File(path, mode)
    except OSError as exc:
        text = str(exc)
        why = ("another process has it open (HDF5 file locking)" if "unable to lock" in text.lower() else
               "truncated, or not an HDF5 file")
        raise FileFormatError(f"{path}: cannot open it as {what}: {why} (h5py: {text})") from None
