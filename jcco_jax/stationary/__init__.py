"""Stationary JCCO: the optimal steady-state communication schedule and controller of a
time-invariant or periodic system (docs/stationary.md).

* :func:`solve_stationary` -- one call: period detection, existence checks, the minimum mean
  cycle over window states, costs, the stationary controller (a :class:`StationaryResult`);
* :func:`stationary_cost` -- the pure, jittable, differentiable average cost per stage of a
  fixed periodic schedule (:func:`stationary_plan`, :func:`periodic_params`);
* :func:`stationary_json` / :func:`stationary_report` -- the ``jcco-stationary/1`` answer
  and the readable report; :func:`simulate_stationary` -- Monte Carlo on the true system.
"""

from .periodic import PeriodicModel, detect_period, periodic_model, unroll
from .riccati import PeriodicRiccati, fixed_point, periodic_riccati
from .filter import StationaryPlan, stationary_filter
from .search import CycleResult, howard, karp
from .solve import (Averages, StationaryResult, check_stationary, periodic_params, solve_stationary,
                    stationary_cost, stationary_plan)
from .simulate import StationaryMonteCarlo, simulate_stationary

__all__ = [
    "PeriodicModel", "detect_period", "periodic_model", "unroll",
    "PeriodicRiccati", "fixed_point", "periodic_riccati",
    "StationaryPlan", "stationary_filter",
    "CycleResult", "howard", "karp",
    "Averages", "StationaryResult", "check_stationary", "periodic_params", "solve_stationary",
    "stationary_cost", "stationary_plan",
    "StationaryMonteCarlo", "simulate_stationary",
]
