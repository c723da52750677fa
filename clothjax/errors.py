"""The project's one family of expected failures.

Every failure that a user's input can cause (a file, a configuration key, an array, an output
folder, a checkpoint) raises an :class:`InputError` whose message names the file or key, what
was found and what was expected. Command-line entry points catch the family at their top level,
print ``error: <message>`` and exit 2 (:func:`cli_errors`); anything else is a bug and keeps its
traceback. ``InputError`` is a ``ValueError``, so callers that caught ``ValueError`` still do.
"""

from __future__ import annotations

import sys
from collections.abc import Callable


class InputError(ValueError):
    """Bad input: the message names the file, key or array, what was found and what was expected."""


class MissingInput(InputError, FileNotFoundError):
    """An input file or folder that does not exist (also a ``FileNotFoundError``)."""


def require_file(path, what: str) -> None:
    """Raise :class:`MissingInput` unless ``path`` is a file (``what``: its kind, for the message)."""
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise MissingInput(f"{path}: {what} not found" if not path.exists() else
                           f"{path}: is a folder, expected the file {what}")


class FileFormatError(InputError):
    """A file that cannot be read as what it should be (truncated, foreign, wrong keys or shapes)."""


class CheckpointMismatch(InputError):
    """A checkpoint or cached result written for another configuration or other inputs; names what differs."""


class OutputError(InputError):
    """An output folder that cannot be used: not creatable or writable, or locked by another run."""


EXIT_INPUT = 2


def cli_errors(main: Callable[[list[str] | None], int], argv: list[str] | None = None, *,
               debug: bool | None = None) -> int:
    """Run ``main(argv)``; an :class:`InputError` becomes ``error: …`` on stderr and exit 2.

    ``--debug`` in ``argv`` (or ``debug=True``) re-raises it with its traceback instead."""
    args = sys.argv[1:] if argv is None else list(argv)
    if debug is None:
        debug = "--debug" in args
    try:
        return main(argv)
    except InputError as exc:
        if debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_INPUT
