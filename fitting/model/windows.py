"""The window stages of a fit: how many fitted frames each stage's rollout covers."""

from __future__ import annotations


def windows_for(spec, n_fitted: int) -> list[int]:
    """Window sizes (fitted frames) of the stages: ``auto`` doubles from 4, ``all`` is one
    stage, a list is used as given (it must increase and end at ``n_fitted``)."""
    if spec == "all" or n_fitted <= 4:
        return [n_fitted]
    if spec == "auto":
        out, w = [], 4
        while w < n_fitted:
            out.append(w)
            w *= 2
        return out + [n_fitted]
    ws = list(spec)
    if any(b <= a for a, b in zip(ws, ws[1:])) or ws[-1] != n_fitted:
        raise ValueError(f"fit.optimiser.windows: expected increasing frame counts ending at the {n_fitted} "
                         f"fitted frames, got {ws}")
    return ws
