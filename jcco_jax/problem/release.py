"""The named sharing protocols (baseline structures) and their release tables."""

from __future__ import annotations

import difflib
from typing import Optional

from ..errors import ProblemError

__all__ = ["STRUCTURES", "release_table", "structure_hint", "turn_based_controller"]

STRUCTURES = (
    "one_step_delay",
    "one_direction_one_step_delay",
    "single_controller",
    "turn_based",
)


def release_table(structure: str, horizon: int, agents: int, delay: Optional[int] = None):
    """Release table (n lists of H entries, 1-based times or None) of a named protocol."""
    H, n = horizon, agents

    def within(h):
        return h if h <= H else None

    if structure == "one_step_delay":
        return tuple(tuple(within(t + 1) for t in range(1, H + 1)) for _ in range(n))
    if structure == "one_direction_one_step_delay":
        return tuple(
            tuple(t if i == 0 else within(t + 1) for t in range(1, H + 1)) for i in range(n)
        )
    if structure == "single_controller":
        return tuple(
            tuple(t if i == 0 else within(t + delay) for t in range(1, H + 1)) for i in range(n)
        )
    if structure == "turn_based":
        rows = []
        for i in range(1, n + 1):
            row = []
            for t in range(1, H + 1):
                # first own control time tau >= t (agent i controls when (tau-1) % n + 1 == i)
                tau = t + ((i - 1 - (t - 1)) % n)
                row.append(within(tau + 1))
            rows.append(tuple(row))
        return tuple(rows)
    raise ProblemError(f"baseline.structure: {structure_hint(structure)}")


def structure_hint(name) -> str:
    """``unknown structure 'x'; did you mean 'y'? (expected one of ...)`` for a bad name."""
    close = difflib.get_close_matches(name, STRUCTURES, n=1, cutoff=0.6) if isinstance(name, str) else []
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"unknown structure {name!r}{hint} (expected one of {', '.join(STRUCTURES)}, or a release table)"


def turn_based_controller(h: int, agents: int) -> int:
    """1-based agent that controls at 1-based time h in the turn-based protocol."""
    return (h - 1) % agents + 1
