"""The library's one exception type."""

from __future__ import annotations

__all__ = ["ProblemError"]


class ProblemError(ValueError):
    """A problem the library cannot or will not solve.

    The message is one line naming the offending key or the condition that fails
    (a shape mismatch, a non-PSD matrix, an information structure that is not
    partially nested, ...).  The command line prints exactly this line.
    """
