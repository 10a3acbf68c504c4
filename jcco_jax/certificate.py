"""The one rule for certificates: when a lower bound proves a cost optimal (docs/certificates.md).

Every engine, answer and command decides "proven", "exact" and the printed gap here and
nowhere else.  The rule is stated the way MIP solvers state theirs, with every tolerance
relative to a magnitude of the problem itself, never to the number 1: a problem whose costs
are stated in another unit (every cost times s > 0) gets the same schedule, the same proof
status, and bounds and costs times s.

* A **lower bound** is a value the mathematics guarantees: an exact method's least computed
  cost, or a search's closed components at their best value less the tolerance within which
  nodes were pruned, or a dual value whose every stage term is less its own tolerance.
* A cost is **proven optimal** when ``cost - lower <= GAP_RTOL * |cost|`` (:func:`proven`),
  the printed bound and the printed cost being the two numbers compared.
* A search prunes a node whose bound is at least ``best - prune_tolerance(magnitude)``, the
  magnitude being one of the problem's own costs (the search's no-sharing cost); a search
  that prunes so keeps its lower bound that tolerance below its best (:func:`prune_tolerance`).
* A frontier or envelope is **exact** only where every point and every piece is proven.

Pure arithmetic on floats: no JAX, no problem types.
"""

from __future__ import annotations

import math

__all__ = ["GAP_RTOL", "PRUNE_RTOL", "TIE_RTOL", "AGREE_RTOL", "proven", "relative_gap", "prune_tolerance",
           "tie_tolerance", "magnitude", "agree"]

#: relative optimality tolerance: a cost is proven optimal when cost - lower <= GAP_RTOL |cost|
GAP_RTOL = 1e-9
#: relative prune tolerance of the branch and bound searches (of the no-sharing cost)
PRUNE_RTOL = 1e-12
#: two costs closer than this (relative to the larger magnitude) are one value (ties, Pareto steps)
TIE_RTOL = 1e-11
#: two computations of one cost that differ by more than this (relative) are a numerical failure
AGREE_RTOL = 1e-9


def magnitude(*values: float) -> float:
    """The largest finite absolute value among ``values`` (0.0 if none): the problem's own scale."""
    finite = [abs(float(v)) for v in values if v is not None and math.isfinite(float(v))]
    return max(finite) if finite else 0.0


def proven(lower: float, cost: float, rtol: float = GAP_RTOL) -> bool:
    """Whether ``lower`` proves ``cost`` optimal: cost - lower <= rtol |cost| (both finite).

    Scale-free: proven(s lower, s cost) == proven(lower, cost) for every s > 0.  A cost of 0
    is proven only by a lower bound of at least 0.
    """
    lower, cost = float(lower), float(cost)
    if not (math.isfinite(lower) and math.isfinite(cost)):
        return False
    return cost - lower <= rtol * abs(cost)


def relative_gap(lower: float, cost: float) -> float:
    """(cost - lower) / |cost|, at least 0; 0 where both are 0, inf where only the cost is 0
    or the bound is not finite."""
    lower, cost = float(lower), float(cost)
    if not math.isfinite(lower) or not math.isfinite(cost):
        return math.inf
    diff = max(cost - lower, 0.0)
    if cost == 0.0:
        return 0.0 if diff == 0.0 else math.inf
    return diff / abs(cost)


def prune_tolerance(scale: float, rtol: float = PRUNE_RTOL) -> float:
    """The prune tolerance of a search whose costs have magnitude ``scale`` (rtol |scale|)."""
    return rtol * magnitude(scale)


def tie_tolerance(*values: float, rtol: float = TIE_RTOL) -> float:
    """Two values closer than this are one value: rtol times their largest magnitude."""
    return rtol * magnitude(*values)


def agree(x: float, y: float, rtol: float = AGREE_RTOL) -> bool:
    """Whether two computations of one cost agree: both finite and |x - y| <= rtol of their
    magnitude (a disagreement is a "numerical failure" refusal, never a printed number)."""
    x, y = float(x), float(y)
    return math.isfinite(x) and math.isfinite(y) and abs(x - y) <= rtol * magnitude(x, y)
