"""The answer of every schedule search (exhaustive, decomposition, bounded)."""

from __future__ import annotations

import enum
from typing import NamedTuple, Optional

from ..types import Arr, Float, Int

__all__ = ["Method", "StopReason", "SearchResult"]


class Method(str, enum.Enum):
    """The engine that found a search's answer (its value is the JSON answer's ``method``)."""

    EXHAUSTIVE = "exhaustive"
    DECOMPOSITION = "decomposition"
    BOUNDED = "bounded"

    def __str__(self) -> str:
        return self.value


class StopReason(str, enum.Enum):
    """Why a search stopped: every schedule costed or the optimum proven (``PROVEN``), the
    requested relative gap reached (``GAP``), the time limit (``TIME_LIMIT``) or the node
    limit (``NODE_LIMIT``).  Only ``PROVEN`` comes with a proof; the others carry a
    certified lower bound (docs/certificates.md)."""

    PROVEN = "proven"
    GAP = "gap"
    TIME_LIMIT = "time limit"
    NODE_LIMIT = "node limit"

    def __str__(self) -> str:
        return self.value


class SearchResult(NamedTuple):
    """Result of a schedule search.

    best_bits: (k,) int; best_total, best_control: floats; evaluated: schedules costed;
    no_sharing_control: control cost of the all-zero schedule; method: the engine
    (:class:`Method`); pruned: whether the search pruned dominated schedules; detail: what
    the engine adds to its name in the answers (e.g. the budget it kept), or "";
    control_costs, total_costs: (N,) arrays in schedule-index order, or None;
    seconds: wall time of the search (compilation included); lower_bound: a proven lower
    bound on the optimal total cost (None: the search is exact, lower = best_total);
    proven_optimal: whether best_total is the optimum; full_sharing_control: control cost
    of sharing every observation at its own time (None where the search did not compute it).
    """

    best_bits: Int[Arr, "k"]
    best_total: float
    best_control: float
    no_sharing_control: float
    evaluated: int
    method: str
    control_costs: Optional[Float[Arr, "N"]]
    total_costs: Optional[Float[Arr, "N"]]
    seconds: float
    lower_bound: Optional[float] = None
    proven_optimal: bool = True
    full_sharing_control: Optional[float] = None
    pruned: bool = False
    detail: str = ""
    stopped: StopReason = StopReason.PROVEN

    @property
    def method_text(self) -> str:
        """The method as the answers print it: ``"exhaustive (pruned)"``, ``"bounded"``, ..."""
        return self.method.value + (" (pruned)" if self.pruned else "") + (f" {self.detail}" if self.detail else "")
