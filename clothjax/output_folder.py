"""One run's output folder: checked before the work, locked for the run, replaced as one set.

A run writes every output into a staging folder beside its target and swaps it in at the end::

    with ResultSet(out, owned=("capture.npz", "frames", "tables"), seed=("frames",)) as rs:
        ...                        # write everything under rs.stage
        rs.commit()                # out now holds this run's complete set

Names, for a target ``<parent>/<name>``:

* ``<parent>/.<name>.lock`` (a ``filelock`` lock, held for the run; the kernel drops it when the
  process dies, kill -9 included) and ``.<name>.lock.json`` (the holder's pid and command line),
  so that a second run on the folder fails with :class:`OutputError` naming the holder;
* ``<parent>/.<name>.staging/``: the run in progress. It is kept when a run fails or is killed,
  so a restart resumes from what it holds (checkpoints, per-frame results); a fresh staging
  folder starts with hard links to the ``seed`` entries of the current set;
* ``<parent>/.<name>.ready/``: a complete set on its way in, each set marked by
  ``.result_set.json`` (its id and the id of the set it replaces).

The swap is one ``renameat2(RENAME_EXCHANGE)`` on Linux: at every moment ``out`` is either the
previous complete set or the new one. Where the call is missing (another OS, a filesystem
without it) it is two renames, and a kill in the microseconds between them leaves no ``out``
but the new set complete under ``.<name>.ready``; the next run on the folder puts it in place
(:func:`recover`). Entries of the previous set that this kind of run does not write (not in
``owned``; e.g. an ``evaluation.json`` written there by another tool) are moved into the new set.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import secrets
import shutil
import sys
import time
from pathlib import Path

import filelock

from clothjax import atomic
from clothjax.errors import OutputError

__all__ = ["ResultSet", "check_output_folder", "recover", "MARKER"]

MARKER = ".result_set.json"


def _names(out: Path) -> dict[str, Path]:
    p, n = out.parent, out.name
    return {"lock": p / f".{n}.lock", "holder": p / f".{n}.lock.json", "stage": p / f".{n}.staging",
            "ready": p / f".{n}.ready"}


def _resolve(out) -> Path:
    out = Path(os.path.abspath(os.fspath(out)))
    if out.parent == out:
        raise OutputError(f"{out}: the filesystem root cannot be an output folder")
    return out


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _mkdir(path: Path, out: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        blocker = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), path)
        raise OutputError(f"output folder {out}: cannot create {path}: {blocker} is a file; expected a "
                          f"folder there") from exc
    except OSError as exc:
        raise OutputError(f"output folder {out}: cannot create {path} ({_why(exc)})") from exc


def _test_write(folder: Path, out: Path) -> None:
    probe = folder / f".write-test.{os.getpid()}.{secrets.token_hex(4)}"
    try:
        probe.write_bytes(b"clothjax")
        probe.unlink()
    except OSError as exc:
        raise OutputError(f"output folder {out}: cannot write in {folder} ({_why(exc)}); expected a "
                          f"writable folder") from exc


def _read_json(path: Path) -> dict | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


def _holder_text(holder: Path) -> str:
    doc = _read_json(holder) or {}
    if "pid" not in doc:
        return "another run"
    return f"run pid {doc['pid']} ({doc.get('command', '?')})"


def check_output_folder(out) -> Path:
    """The checks a run makes before any work, without writing results (``--dry-run``).

    ``out`` must be a folder or not exist yet; its parent is created and test-written (the lock
    and the swap live there); an existing ``out`` is test-written too. Raises :class:`OutputError`
    naming the folder when any of this fails or another run holds the folder's lock."""
    out = _resolve(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"output folder {out}: is a file; expected a folder or a path that does not exist")
    cwd = Path.cwd().resolve()
    if out.resolve() == cwd or out.resolve() in cwd.parents:
        raise OutputError(f"output folder {out}: holds the current folder {cwd}, and a run replaces its output "
                          f"folder as a whole; expected a folder of its own (such as {out / 'results'})")
    _mkdir(out.parent, out)
    _test_write(out.parent, out)
    if out.is_dir():
        _test_write(out, out)
    n = _names(out)
    lock = filelock.FileLock(n["lock"], timeout=0)
    try:
        lock.acquire()
    except filelock.Timeout:
        raise OutputError(f"output folder {out}: in use by {_holder_text(n['holder'])} (lock {n['lock']}); "
                          f"wait for it to finish or stop it") from None
    except OSError as exc:
        raise OutputError(f"output folder {out}: cannot create its lock {n['lock']} ({_why(exc)})") from exc
    lock.release()
    return out


# -- the swap ---------------------------------------------------------------------------------

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_renameat2 = None
if sys.platform.startswith("linux"):
    try:
        _renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
        _renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
        _renameat2.restype = ctypes.c_int
    except (AttributeError, OSError):
        _renameat2 = None


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step; False where the system cannot (then nothing moved)."""
    if _renameat2 is None:
        return False
    if _renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
        return False
    raise OSError(err, os.strerror(err), str(a))


def _retire(old: Path, new: Path, owned) -> None:
    """Move the entries of the retired set ``old`` that the run does not own into ``new``, then
    delete ``old``."""
    for entry in list(old.iterdir()):
        if entry.name == MARKER or (owned is not None and entry.name in owned) or (new / entry.name).exists():
            continue
        os.rename(entry, new / entry.name)
    shutil.rmtree(old, ignore_errors=True)


def _swap_in(ready: Path, out: Path, owned) -> None:
    """Put the complete set ``ready`` at ``out``; the previous set (if any) is retired."""
    if not out.exists():
        os.rename(ready, out)
        return
    if _exchange(ready, out):
        _retire(ready, out, owned)
        return
    old = out.parent / f".{out.name}.old-{secrets.token_hex(4)}"
    os.rename(out, old)
    os.rename(ready, out)            # between these two renames there is no `out`
    _retire(old, out, owned)


def recover(out, owned=None) -> str | None:
    """Finish or undo a swap that a killed run left half done; the caller holds the lock.

    owned: as for :class:`ResultSet` (None: every entry of a retired set counts as foreign and is
    kept).
    Returns what was done, in words, or None when there was nothing to do."""
    out = _resolve(out)
    n = _names(out)
    for old in out.parent.glob(f".{out.name}.old-*"):
        if out.is_dir():
            _retire(old, out, owned)
        else:   # killed between the fallback's two renames: the previous set is `old`
            os.rename(old, out)
    ready = n["ready"]
    if not ready.is_dir():
        return None
    mine = _read_json(ready / MARKER) or {}
    theirs = (_read_json(out / MARKER) if out.is_dir() else None) or {}
    if theirs.get("previous") is not None and theirs.get("previous") == mine.get("id"):
        _retire(ready, out, owned)               # the swap happened; `ready` is the retired set
        return f"{ready}: the set retired by the last run's swap, removed"
    _swap_in(ready, out, owned)                  # the swap did not happen: finish it
    return f"{out}: the complete set left in {ready.name} by a killed run put in place"


class ResultSet:
    """The output folder of one run, as described in this module's docstring.

    out: the target folder. owned: top-level names this kind of run writes; the previous set's
    other entries are moved into the new set, so pointing a run at a folder of other files
    loses none of them. seed: entries of the current set that a fresh staging
    folder starts with (hard links; only for files that are replaced, never changed in place);
    seed_copy: the same, copied (files a run changes in place, such as an HDF5 store).
    resume: keep a staging folder left by an earlier run (else it is cleared). what: the run's
    name for the lock holder's record. Entering checks, locks and prepares ``stage``; leaving
    releases the lock (staging kept unless committed). Every failure is an :class:`OutputError`.
    """

    def __init__(self, out, *, owned, seed=(), seed_copy=(), resume: bool = True, what: str | None = None):
        self.out = _resolve(out)
        self.owned = frozenset(owned)
        self.seed, self.seed_copy, self.resume = tuple(seed), tuple(seed_copy), resume
        self.what = what or " ".join([Path(sys.argv[0]).name] + sys.argv[1:])
        n = _names(self.out)
        self.stage, self.ready, self._holder = n["stage"], n["ready"], n["holder"]
        self._lock = filelock.FileLock(n["lock"], timeout=0)
        self.committed = False
        self.recovered: str | None = None
        self.resumed_staging = False

    def __enter__(self) -> "ResultSet":
        check_output_folder(self.out)
        try:
            self._lock.acquire()
        except filelock.Timeout:
            raise OutputError(f"output folder {self.out}: in use by {_holder_text(self._holder)} "
                              f"(lock {self._lock.lock_file}); wait for it to finish or stop it") from None
        try:
            atomic.write_json(self._holder, {"pid": os.getpid(), "command": self.what, "started": time.time()})
            self.recovered = recover(self.out, self.owned)
            self._prepare()
        except BaseException:
            self._lock.release()
            raise
        return self

    def _prepare(self) -> None:
        if self.stage.exists() and not self.resume:
            shutil.rmtree(self.stage)
        self.resumed_staging = self.stage.is_dir()
        if not self.resumed_staging:
            tmp = self.stage.with_name(self.stage.name + f".new-{secrets.token_hex(4)}")
            _mkdir(tmp, self.out)
            if self.out.is_dir():
                for name in self.seed:
                    _link_tree(self.out / name, tmp / name)
                for name in self.seed_copy:
                    _link_tree(self.out / name, tmp / name, copy=True)
            os.rename(tmp, self.stage)
        _test_write(self.stage, self.out)

    def commit(self) -> None:
        """Swap the staged set in as ``out`` (see the module docstring for what a kill leaves)."""
        previous = None
        if self.out.is_dir():
            previous = (_read_json(self.out / MARKER) or {}).get("id")
            if previous is None:     # a set written before markers, or a folder of other files
                previous = secrets.token_hex(8)
                atomic.write_json(self.out / MARKER, {"id": previous, "written_by": None})
        atomic.write_json(self.stage / MARKER, {
            "id": secrets.token_hex(8), "previous": previous, "written_by": self.what,
            "owned": sorted(self.owned), "completed": time.time()})
        if self.ready.exists():
            shutil.rmtree(self.ready)
        os.rename(self.stage, self.ready)
        _swap_in(self.ready, self.out, self.owned)
        self.committed = True

    def __exit__(self, *exc) -> None:
        for leftover in self.stage.parent.glob(f"{self.stage.name}.new-*"):
            shutil.rmtree(leftover, ignore_errors=True)
        with contextlib.suppress(OSError):
            self._holder.unlink()
        self._lock.release()


def _link_tree(src: Path, dst: Path, *, copy: bool = False) -> None:
    """Hard-link (``copy``: copy) the file or folder tree ``src`` to ``dst`` (a copy where links
    are refused)."""
    if src.is_dir():
        dst.mkdir(parents=True, exist_ok=True)
        for entry in src.iterdir():
            _link_tree(entry, dst / entry.name, copy=copy)
    elif src.is_file():
        try:
            if copy:
                raise OSError
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
