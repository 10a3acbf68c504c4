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

Nothing is changed at import, and nothing is imported until it is used (``import jcco_jax``
loads no JAX; each name loads its module on first use); 64-bit mode is enabled by the calls
that take a Problem; :func:`enable_compilation_cache` opts in to JAX's persistent
compilation cache.
"""

# (private names: a submodule's import binds its own name here, as jcco_jax.types does)
import importlib as _importlib
import sys as _sys
from types import ModuleType as _ModuleType

#: every name of ``__all__`` -> the module that defines it, imported on first use (PEP 562):
#: ``import jcco_jax`` imports no JAX, so ``jcco`` starts its clock and its messages before
#: JAX is loaded (docs/cli.md, "Time limits")
_HOMES = {
    "enable_compilation_cache": ".cache", "closed_loop_solve": ".closed_loop", "ProblemError": ".errors",
    "run_experiment": ".experiment", "optimal_policy": ".policy", "policy_gains": ".policy",
    "policy_recursion": ".policy", "from_matrices": ".construct", "from_statespace": ".construct",
    "Params": ".problem", "Problem": ".problem", "load_problem": ".problem", "make_problem": ".problem",
    "save_problem": ".problem", "time_invariant_problem": ".problem", "relax_search": ".relaxation",
    "relaxed_total_cost": ".relaxation", "control_cost": ".schedule", "bounded_search": ".search",
    "decomposition_search": ".search", "exhaustive_search": ".search", "frontier": ".search.frontier",
    "monte_carlo": ".simulate", "Solution": ".solve", "solve": ".solve", "solve_stationary": ".stationary",
    "check_conditions": ".structure", "compile_structure": ".structure",
}


def __getattr__(name):
    """A name of ``__all__`` from its module, or a submodule (``jcco_jax.schedule``), on first use."""
    if name in _HOMES:
        value = getattr(_importlib.import_module(_HOMES[name], __name__), name)
        globals()[name] = value
        return value
    try:
        return _importlib.import_module(f".{name}", __name__)
    except ModuleNotFoundError as e:
        if e.name != f"{__name__}.{name}":
            raise
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


def __dir__():
    return sorted(set(globals()) | set(_HOMES))


class _Package(_ModuleType):
    """The package's module: a submodule named like one of its names (``jcco_jax.solve``, the
    module of :func:`solve`) never replaces that name when it is imported."""

    def __setattr__(self, name, value):
        if name in _HOMES and isinstance(value, _ModuleType) and value.__name__ == f"{__name__}.{name}":
            value = getattr(value, name)
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package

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
