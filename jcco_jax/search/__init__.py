"""Schedule search engines, one module each (arrows point one way: each engine uses the
schedule costing of :mod:`jcco_jax.schedule` and the layers below it, never the reverse).

* :mod:`.exhaustive` -- Theorem 4 on every schedule, chunked (shared prefixes);
* :mod:`.decomposition` -- the per-time decomposition and its exact dynamic program
  (docs/decomposition.md), for up to about 20 observations private at one time;
* :mod:`.stage` -- the decomposition's stage costs one (batch) at a time, any size;
* :mod:`.bounded` -- branch and bound on the stage costs with a certified lower bound
  (docs/bounded.md): exact where it proves optimality, else the best schedule and its gap;
  its bounds from :mod:`.perspective` (the stage's convex relaxation) and
  :mod:`.lagrangian` (the window dual: a Lagrangian split of prices where windows overlap).
"""

from ..core.team import MAX_SLOTS
from .decomposition import decomposition_costs, decomposition_search
from .exhaustive import default_chunk_size, exhaustive_search
from .result import Method, SearchResult, StopReason
from .bounded import BoundedStats, WindowDual, bounded_search, window_dual

__all__ = ["Method", "SearchResult", "StopReason", "exhaustive_search", "default_chunk_size", "decomposition_search", "decomposition_costs",
           "MAX_SLOTS", "bounded_search", "BoundedStats", "window_dual", "WindowDual"]
