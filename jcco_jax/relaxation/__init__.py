"""Relaxed communication weights: a differentiable schedule cost J(w) and gradient search.

The relaxation (docs/relaxation.md).  Option o = (i, t, s) with weight w_o in [0, 1] sends
every component c of Y_{i,t} at time s through a Gaussian channel: the common information
receives sqrt(w_o) Y_c + sqrt(1 - w_o) V_c, with V_c ~ N(0, S_c) independent of everything
and S_c the unconditional variance of Y_c under zero control.  The relaxed problem is again a
partially nested LQG team, now with a Gaussian common measurement, so its optimal control
cost J(w) comes from the same CIB filter and Theorem 4 recursion as the exact schedules; the
communication cost is ``w @ option_cost`` (alpha_i d_y^i per unit weight).  J is continuous
on [0, 1]^k, equals the exact schedule cost at every 0/1 vertex, and is smooth on [0, 1)^k.

The package, in the manner of optax's folders:

* :mod:`.riccati_engine`: J(w) by the Theorem 4 path; state :class:`RelaxedProblem`
  (:func:`relaxed_problem`);
* :mod:`.decomposition_engine`: J(w) by the per-time decomposition; state
  :class:`RelaxedTables` (:func:`relaxed_tables`);
* :mod:`.objective`: :func:`relaxed_total_cost` on either state;
* :mod:`.rounding`: :func:`round_weights` and the exact :func:`local_search`;
* :mod:`.search`: the optax loop, restarts, instances: :func:`relax_search`,
  :func:`relax_search_batch`.

The cost engines are pure functions of their state, which is built once, outside any
trace, and passed explicitly; nothing in the package keeps data between calls.
"""

from .decomposition_engine import (RelaxedTables, relaxed_control_cost_decomposition, relaxed_objective_decomposition,
                                   relaxed_tables)
from .objective import RelaxedState, relaxed_total_cost
from .riccati_engine import RelaxedProblem, relaxed_control_cost, relaxed_objective, relaxed_problem
from .rounding import local_search, round_weights
from .search import ENGINES, RelaxResult, default_optimizer, optimize_logits, relax_search, relax_search_batch

__all__ = [
    "RelaxedProblem", "RelaxedTables", "relaxed_problem", "relaxed_tables", "relaxed_control_cost",
    "relaxed_objective", "relaxed_control_cost_decomposition", "relaxed_objective_decomposition",
    "relaxed_total_cost", "round_weights", "local_search", "default_optimizer", "optimize_logits",
    "RelaxResult", "relax_search", "relax_search_batch", "ENGINES", "RelaxedState",
]
