"""numpy's floating-point warnings, caught where they mean something and said in words.

    notes = []
    with numeric_notes("the 95 % interval of k_bend", notes):
        hi = np.exp(log_hi)              # overflow -> one note, no raw RuntimeWarning
    # notes == ["the 95 % interval of k_bend: overflow (a value beyond the largest float, ...)"]

Only ``RuntimeWarning`` is caught (overflow, invalid value, division by zero); other warnings
pass through. Each distinct message gives one note.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator

__all__ = ["numeric_notes", "in_words"]

_WORDS = {
    "overflow": "overflow (a value beyond the largest float, taken as infinity)",
    "invalid value": "an invalid operation (such as 0/0 or infinity - infinity), giving NaN",
    "divide by zero": "a division by zero, giving infinity",
    "underflow": "underflow (a value below the smallest float, taken as zero)",
    "Mean of empty slice": "the mean of no values, giving NaN",
    "Degrees of freedom <= 0 for slice": "a variance with no degrees of freedom left, giving NaN or infinity",
}


def in_words(message: str) -> str:
    """numpy's warning text in words ("overflow encountered in exp" -> "overflow (…) in exp")."""
    for key, words in _WORDS.items():
        if message.startswith(key):
            rest = message[len(key):].replace("encountered", "").strip()
            return f"{words}{' ' + rest if rest else ''}"
    return message


@contextlib.contextmanager
def numeric_notes(where: str, notes: list[str]) -> Iterator[list[str]]:
    """Catch the ``RuntimeWarning``\\ s raised inside; append ``"<where>: <in words>"`` to ``notes``."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        yield notes
    seen = set()
    for w in caught:
        if not issubclass(w.category, RuntimeWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
            continue
        text = f"{where}: {in_words(str(w.message))}"
        if text not in seen:
            seen.add(text)
            notes.append(text)
