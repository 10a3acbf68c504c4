"""jcco_jax: exact joint communication-control strategy optimisation (JCCO) for multi-agent LQG.

The calls a user makes are listed in ``__all__``; everything else stays importable from its
module (the layers are in docs/architecture.md):

* problems: :func:`load_problem`, :func:`make_problem`, :func:`time_invariant_problem`,
  :func:`from_matrices`, :func:`from_statespace`, :func:`save_problem`,
  :func:`check_conditions`, :func:`compile_structure`;
* answers: :func:`solve` (conditions, optimal schedule, policy), the searches
  :func:`exhaustive_search`, :func:`decomposition_search`, :func:`bounded_search`,
  :func:`frontier` (the communication-control trade-off);
* the pure core: :func:`control_cost` (jit/vmap/grad), :func:`relaxed_total_cost`;
* strategies: :func:`optimal_policy`, :func:`policy_recursion`, :func:`policy_gains`,
  :func:`monte_carlo`;
* beyond one open-loop schedule: :func:`relax_search`, :func:`closed_loop_solve`,
  :func:`solve_stationary`, :func:`run_experiment`.

Nothing is changed at import (64-bit mode is enabled by the calls that take a Problem);
:func:`enable_compilation_cache` opts in to JAX's persistent compilation cache.
"""

from .cache import enable_compilation_cache
from .closed_loop import closed_loop_solve
from .errors import ProblemError
from .experiment import run_experiment
from .policy import optimal_policy, policy_gains, policy_recursion
from .construct import from_matrices, from_statespace
from .problem import Params, Problem, load_problem, make_problem, save_problem, time_invariant_problem
from .relaxation import relax_search, relaxed_total_cost
from .schedule import control_cost
from .search import bounded_search, decomposition_search, exhaustive_search
from .search.frontier import frontier
from .simulate import monte_carlo
from .solve import Solution, solve
from .stationary import solve_stationary
from .structure import check_conditions, compile_structure

__version__ = "0.1.0"

__all__ = [
    "ProblemError",
    "Problem", "Params", "load_problem", "make_problem", "time_invariant_problem",
    "save_problem", "from_matrices", "from_statespace", "policy_gains",
    "check_conditions", "compile_structure",
    "solve", "Solution", "exhaustive_search", "decomposition_search", "bounded_search", "frontier",
    "control_cost", "relaxed_total_cost",
    "optimal_policy", "policy_recursion", "monte_carlo",
    "relax_search", "closed_loop_solve", "solve_stationary", "run_experiment",
    "enable_compilation_cache",
]
