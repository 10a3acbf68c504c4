"""The answer of every schedule search (exhaustive, decomposition, bounded)."""

from __future__ import annotations

from typing import NamedTuple, Optional

from ..types import Arr, Float, Int

__all__ = ["SearchResult"]


class SearchResult(NamedTuple):
    """Result of a schedule search.

    best_bits: (k,) int; best_total, best_control: floats; evaluated: schedules costed;
    no_sharing_control: control cost of the all-zero schedule; method: str;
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
