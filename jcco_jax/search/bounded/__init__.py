"""Branch and bound over own-time schedules, with a certified lower bound (docs/bounded.md).

By dominance (docs/decomposition.md) some optimal schedule shares every observation at its
own time or never, so a schedule is a set S of observations (i, t), and

    J(S) = const + sum_h f_h(S_h) + alpha(S),      S_h = S restricted to the slots of h,

with every f_h non-increasing in S_h (more common information never raises the team's
optimal cost).  The package, in the order data flows:

* :mod:`.variables`: the own-time options and the components their windows link;
* :mod:`.setup`: the stage oracle, the branching order, the reference costs and the prune
  tolerance (:class:`~.setup.Setup`, what every phase starts from);
* :mod:`.node`, :mod:`.component`: a search node (named fields) and one component's
  bound, children and incumbent;
* :mod:`.tree`: greedy incumbents and best-first branch and bound over the components;
* :mod:`.dual`: the window dual and the dual tree, wired to the stage oracle;
* :mod:`.phases`: each phase as ``(context, clock) -> Floor`` and the table
  :data:`~.phases.PHASES` (name, function, when it applies, its time share);
* :mod:`.settings`, :mod:`.clock`, :mod:`.progress`: the time shares and limits in one
  place, the one clock, the progress line;
* :mod:`.engine`: :func:`bounded_search` (prepare, run the table, answer);
* :mod:`.probes`: :func:`window_dual` and :func:`node_bounds` on their own.
"""

from .dual import WindowDual
from .engine import BoundedStats, bounded_search
from .probes import NodeBound, node_bounds, window_dual
from .settings import (CHAIN_MAX, DEFAULT_TIME_LIMIT, DUAL_PROGRESS, DUAL_STAGE_NODES, MAX_NODES,
                       PERSPECTIVE_MAX_WORK, PERSPECTIVE_MIN_VARIABLES, Settings)

__all__ = ["BoundedStats", "bounded_search", "node_bounds", "NodeBound", "DEFAULT_TIME_LIMIT", "MAX_NODES",
           "WindowDual", "window_dual", "Settings", "CHAIN_MAX", "DUAL_PROGRESS", "DUAL_STAGE_NODES",
           "PERSPECTIVE_MAX_WORK", "PERSPECTIVE_MIN_VARIABLES"]
