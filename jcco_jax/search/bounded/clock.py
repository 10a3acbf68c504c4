"""The bounded search's clock: the one place its package reads the time.

A :class:`Clock` holds the search's start, its limit and the deadline of the phase that
holds it; the engine hands each phase a clock whose deadline is that phase's share of the
limit (``share(x)``: the start plus x times the limit) or a share of the time left
(``rest(x)``).  Deadlines are ``time.perf_counter()`` values, as the stage oracle
(:mod:`..stage`) and the window dual (:mod:`..lagrangian`) read them; tests replace this
module's ``time`` to run a search on a fake clock.
"""

from __future__ import annotations

import numbers
import time
from typing import NamedTuple, Optional

from ...errors import ProblemError

__all__ = ["Clock", "now", "passed"]


def now() -> float:
    """The time, as every deadline of the search counts it."""
    return time.perf_counter()


def passed(deadline: Optional[float]) -> bool:
    """Whether ``deadline`` (None: never) has passed."""
    return deadline is not None and now() > deadline


class Clock(NamedTuple):
    """start: the search's start; limit: its seconds (None: no limit, every deadline None);
    deadline: the deadline of the phase that holds this clock (None: none)."""

    start: float
    limit: Optional[float]
    deadline: Optional[float]

    @classmethod
    def started(cls, limit: Optional[float]) -> "Clock":
        """A clock started now, its deadline the end of the limit.

        Raises:
            ProblemError: ``limit`` neither None nor a number of seconds >= 0.
        """
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, numbers.Real)
                                  or not limit >= 0):
            raise ProblemError(f"time_limit={limit!r}: expected seconds >= 0 (0: the setup's bound at once), "
                               "or None for no limit")
        t0 = now()
        return cls(t0, limit, None if limit is None else t0 + limit)

    @property
    def end(self) -> Optional[float]:
        """The end of the whole limit (None: no limit)."""
        return self.at(1.0)

    def at(self, share: float) -> Optional[float]:
        """The start plus ``share`` of the limit (None: no limit)."""
        return None if self.limit is None else self.start + share * self.limit

    def share(self, share: float) -> "Clock":
        """This clock with the deadline the start plus ``share`` of the limit."""
        return self._replace(deadline=self.at(share))

    def rest(self, share: float) -> "Clock":
        """This clock with the deadline now plus ``share`` of the time left before the end."""
        if self.limit is None:
            return self._replace(deadline=None)
        t = now()
        return self._replace(deadline=t + share * max(0.0, self.end - t))

    def passed(self) -> bool:
        """Whether this clock's deadline has passed."""
        return passed(self.deadline)

    def elapsed(self) -> float:
        return now() - self.start
