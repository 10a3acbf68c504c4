"""jcco_jax: exact joint communication-control strategy optimisation (JCCO) for multi-agent LQG.

The functional core (pure, jittable, float64):

* :func:`stage_arrays`, :func:`cib_filter`, :func:`riccati` -- the CIB Kalman filter
  (Lemma 3) and the Riccati recursion of Theorem 4 on a fixed-shape layout;
* :func:`control_cost`, :func:`total_cost` -- the cost of a schedule given as 0/1 weights;
* :func:`simulate_costs` -- Monte Carlo of a linear strategy.

The user level: :func:`load_problem`, :func:`check_conditions`, :func:`exhaustive_search`,
:func:`optimal_policy`, :func:`solve`, :func:`monte_carlo`; the relaxation:
:func:`relaxed_total_cost` (differentiable J(w) + alpha-cost) and :func:`relax_search`.
"""

from .closed_loop import (ClosedLoopResult, MonteCarloRule, TwoPhaseBeliefs, ValueFunctions, closed_loop_solve, continuation,
                          simulate_closed_loop, two_phase_beliefs, value_functions)
from .search import BoundedStats, SearchResult, bounded_search, decomposition_costs, decomposition_search, exhaustive_search
from .errors import ProblemError
from .filter import FilterResult, Stages, cib_filter, reference_variances, stage_arrays
from .policy import (Policy, PolicyRecursion, dense_policy_bytes, optimal_policy, policy_recursion,
                     policy_recursion_json, policy_terms, recursion_monte_carlo)
from .problem import (Params, Problem, load_problem, make_problem, problem_from_dict, problem_to_dict, release_table,
                      time_invariant_problem)
from .relaxation import (RelaxedProblem, RelaxedTables, RelaxResult, default_optimizer, local_search,
                         optimize_logits, relax_search, relax_search_batch, relaxed_control_cost,
                         relaxed_control_cost_decomposition, relaxed_objective, relaxed_objective_decomposition,
                         relaxed_problem, relaxed_tables, relaxed_total_cost, round_weights)
from .riccati import RiccatiResult, riccati
from .schedule import (bits_to_index, control_cost, index_to_bits,
                       schedule_costs, total_cost)
from .stationary import (StationaryPlan, StationaryResult, periodic_params, simulate_stationary, solve_stationary,
                         stationary_cost, stationary_json, stationary_plan, stationary_report)
from .simulate import MonteCarlo, monte_carlo, simulate_costs
from .solve import Solution, solution_json, solution_report, solve
from .structure import (Condition, InfoStructure, Layout, SharingOption, check_conditions, compile_structure,
                        require_conditions, schedule_mask)

__version__ = "0.1.0"

__all__ = [
    "ProblemError",
    "Params", "Problem", "load_problem", "make_problem", "problem_from_dict", "problem_to_dict", "release_table",
    "time_invariant_problem",
    "SharingOption", "InfoStructure", "Layout", "Condition", "compile_structure", "check_conditions",
    "require_conditions", "schedule_mask",
    "Stages", "FilterResult", "stage_arrays", "cib_filter", "reference_variances",
    "RiccatiResult", "riccati",
    "control_cost", "total_cost", "schedule_costs", "exhaustive_search", "SearchResult", "index_to_bits",
    "bits_to_index",
    "Policy", "optimal_policy", "policy_terms", "PolicyRecursion", "policy_recursion", "policy_recursion_json",
    "dense_policy_bytes", "recursion_monte_carlo",
    "MonteCarlo", "monte_carlo", "simulate_costs",
    "decomposition_search", "decomposition_costs", "bounded_search", "BoundedStats",
    "RelaxedProblem", "RelaxedTables", "RelaxResult", "relaxed_problem", "relaxed_tables", "relaxed_control_cost",
    "relaxed_objective", "relaxed_control_cost_decomposition", "relaxed_objective_decomposition",
    "relaxed_total_cost", "round_weights", "local_search", "default_optimizer", "optimize_logits", "relax_search",
    "relax_search_batch",
    "Solution", "solve", "solution_json", "solution_report",
    "ClosedLoopResult", "MonteCarloRule", "closed_loop_solve", "simulate_closed_loop",
    "TwoPhaseBeliefs", "two_phase_beliefs", "ValueFunctions", "value_functions", "continuation",
    "StationaryResult", "StationaryPlan", "solve_stationary", "stationary_cost", "stationary_plan", "periodic_params",
    "stationary_json", "stationary_report", "simulate_stationary",
]
