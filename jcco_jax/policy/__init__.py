"""The optimal control strategy of a schedule, in the spec's forms.

=================  ==================================================================
module             concern
=================  ==================================================================
``dense``          the expanded and observation forms (:func:`optimal_policy`)
``terms``          their JSON form, the spec's ``policy`` list (:func:`policy_terms`)
``recursion``      the recursive form, O(H) memory (:func:`policy_recursion`)
``size``           sizes before allocating or writing (:func:`dense_policy_bytes`, ...)
``monte_carlo``    Monte Carlo of the recursive form on the true system
``gains``          the recursive form as a state-space controller (:func:`policy_gains`,
                   :func:`compact_controller`)
=================  ==================================================================
"""

from __future__ import annotations

from .dense import Policy, VariableMaps, optimal_policy, policy_matrices, variable_maps
from .gains import CompactController, ControllerGains, ControllerStep, compact_controller, policy_gains
from .monte_carlo import recursion_costs, recursion_monte_carlo
from .recursion import (PolicyRecursion, batch_controls, policy_recursion, recursion_arrays, recursion_controls,
                        recursion_gains, slot_index)
from .size import (PolicyCounts, dense_policy_bytes, dense_policy_fits, policy_json_bytes, policy_term_counts,
                   recursion_bytes, require_dense_policy_fits)
from .terms import policy_terms

__all__ = ["VariableMaps", "Policy", "variable_maps", "policy_matrices", "optimal_policy", "policy_terms",
           "PolicyRecursion", "recursion_arrays", "slot_index", "policy_recursion",
           "recursion_controls", "batch_controls", "recursion_gains", "recursion_monte_carlo", "dense_policy_bytes",
           "recursion_bytes", "require_dense_policy_fits", "ControllerGains", "policy_gains", "ControllerStep",
           "CompactController", "compact_controller", "PolicyCounts", "policy_term_counts", "policy_json_bytes"]
