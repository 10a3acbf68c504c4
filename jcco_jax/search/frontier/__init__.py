"""The communication-control trade-off: the exact Pareto frontier, J*(lambda), budgets
(docs/frontier.md).

* :func:`frontier` -- every Pareto point (elements, least control cost) over all open-loop
  schedules, each with a schedule attaining it, and the lower envelope
  J*(lambda) = min_S c(S) + lambda comm(S) with its exact breakpoints;
* :func:`budget_search` -- the best schedule with at most K shared elements in all and/or at
  most K_h added at each time h;
* :func:`frontier_batch` -- the frontiers of many instances of one structure in one call.

Methods: ``decomposition`` (exact: the budgeted dynamic program of :mod:`jcco_jax.core.budget`
on the decomposition's stage tables; J*(lambda) by the parametric (Eisner-Severance)
search, one shortest path per evaluation); ``exhaustive`` (every schedule enumerated, the
oracle for small problems); ``bounded`` (past the decomposition's reach: Lagrangian prices
on the bounded search, every point with a certified lower bound); ``auto`` picks the
decomposition where its tables fit.

One module per concern, imports pointing down this list:

* :mod:`.preamble` -- the one preamble of every entry: arguments parsed and checked
  (``budget=``, ``budget_per_step=``, ``method=``), conditions, structure, method chosen,
  per-option arrays (:class:`~.preamble.Setup`); the stage tables; the enumeration;
* :mod:`.result` -- the answer types (:class:`Frontier`, its points and pieces);
* :mod:`.exact` -- the exact dynamic programs on the stage tables (the frontier per
  component, the envelope's exact oracle, the budgeted optimum);
* :mod:`.pricing` -- Lagrangian prices on the bounded search (the frontier's points and
  envelope past the decomposition, the bound under a total budget);
* :mod:`.trade_off` -- :func:`frontier`, one strategy per method;
* :mod:`.budgets` -- :func:`budget_search`, one strategy per method (and the per-step repair);
* :mod:`.batch` -- :func:`frontier_batch`.

The envelope's geometry (Pareto steps, lower hull, the certified parametric search, min-plus
convolution, dual bounds) is :mod:`jcco_jax.search.envelope`.
"""

from ..envelope import hull_envelope, pareto_points
from .batch import BatchFrontier, frontier_batch
from .budgets import budget_search
from .preamble import (FRONTIER_METHODS, MAX_BUDGET_EXHAUSTIVE, Tables, check_budget, option_elements,
                       parse_budget_per_step, stage_tables)
from .result import EnvelopePiece, Frontier, FrontierPoint
from .trade_off import frontier

__all__ = ["FrontierPoint", "EnvelopePiece", "Frontier", "frontier", "budget_search", "parse_budget_per_step",
           "check_budget", "option_elements", "pareto_points", "hull_envelope", "FRONTIER_METHODS",
           "MAX_BUDGET_EXHAUSTIVE", "BatchFrontier", "frontier_batch", "Tables", "stage_tables"]
