"""The numerical core: pure, jittable kernels every engine builds on.

* :mod:`.filter` -- the CIB Kalman filter on the fixed-shape layout (Lemma 3);
* :mod:`.riccati` -- the Theorem 4 backward recursion and its stage cost;
* :mod:`.lqr` -- the centralized Riccati recursion (P_h, Lambda_h, K_h);
* :mod:`.team` -- the static team problem of one stage, f_h(sigma), and the slot tables;
* :mod:`.dp` -- the shortest path over per-time slot states;
* :mod:`.budget` -- the same shortest path with total and per-step communication budgets;
* :mod:`.digits` -- the mixed-radix numbering of schedules.

Layering: the core imports only :mod:`jcco_jax.problem`, :mod:`jcco_jax.structure`,
:mod:`jcco_jax.errors`, :mod:`jcco_jax._numerics` and :mod:`jcco_jax.types` (docs/architecture.md).
"""

from .digits import digits, digits_to_bits, radix_tables
from .budget import (AddableSlots, addable_slots, budget_dp_bytes, budget_segments, budget_shortest_path,
                     budget_shortest_path_segmented,
                     budget_transition, reconstruct_budget_schedules, slot_weights)
from .dp import costs_from_tables, reconstruct_schedule, shortest_path
from .filter import (FilterResult, Stages, channel_gain, cib_filter, filter_step, measured, reference_variances,
                     stage_arrays)
from .lqr import centralized_riccati, lqr_step
from .riccati import RiccatiResult, riccati, riccati_step, stage_cost, stage_cost_constants, stage_matrices
from .team import (MAX_SLOTS, DecompositionTables, active_entries, decomposition_tables, max_slots, no_sharing_basis,
                   restricted_indices, stage_index, stage_value, stage_value_tables,
                   stage_values_lattice)

__all__ = [
    "digits", "digits_to_bits", "radix_tables",
    "AddableSlots", "addable_slots", "budget_dp_bytes", "budget_segments", "budget_shortest_path",
    "budget_shortest_path_segmented",
    "budget_transition", "reconstruct_budget_schedules", "slot_weights",
    "costs_from_tables", "reconstruct_schedule", "shortest_path",
    "FilterResult", "Stages", "channel_gain", "cib_filter", "filter_step", "measured", "reference_variances",
    "stage_arrays",
    "centralized_riccati", "lqr_step",
    "RiccatiResult", "riccati", "riccati_step", "stage_cost", "stage_cost_constants", "stage_matrices",
    "MAX_SLOTS", "DecompositionTables", "active_entries", "decomposition_tables", "max_slots", "no_sharing_basis",
    "restricted_indices", "stage_index", "stage_value", "stage_value_tables",
    "stage_values_lattice",
]
