"""The memory budget and the one-line refusal of an allocation that would not fit it.

The budget is 75% of the memory the operating system reports available (``MemAvailable``,
or the container's limit), or ``JCCO_MEMORY_LIMIT`` (bytes, or with a K/M/G/T suffix)
where set.
"""

from __future__ import annotations

import os

from ._numerics import available_memory_bytes
from .errors import ProblemError

__all__ = ["memory_budget", "fmt_bytes", "require_memory"]

_SUFFIX = {"K": 2 ** 10, "M": 2 ** 20, "G": 2 ** 30, "T": 2 ** 40}


def memory_budget() -> float:
    """Bytes a computation may use: JCCO_MEMORY_LIMIT, else 75% of what this process can
    still allocate (MemAvailable, or the container's limit where smaller)."""
    env = os.environ.get("JCCO_MEMORY_LIMIT", "").strip().upper()
    if env:
        try:
            return float(env[:-1]) * _SUFFIX[env[-1]] if env[-1] in _SUFFIX else float(env)
        except ValueError:
            raise ProblemError(f"JCCO_MEMORY_LIMIT: expected bytes such as 4G, got {env!r}") from None
    avail = available_memory_bytes()
    avail = 8 * 2 ** 30 if avail is None else avail
    return 0.75 * avail


def fmt_bytes(b: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if b >= size:
            return f"{b / size:.1f} {unit}"
    return f"{b / 1e3:.0f} kB"


def require_memory(what: str, nbytes: float, hint: str) -> None:
    """Refuse, in one line, an allocation estimated above the budget."""
    budget = memory_budget()
    if nbytes > budget:
        raise ProblemError(f"{what} needs about {fmt_bytes(nbytes)}, more than the {fmt_bytes(budget)} "
                           f"available; {hint}")
