"""Many instances of one structure: their exact frontiers in one vmapped call (used by
:func:`~jcco_jax.experiment.run_experiment` with ``frontier=True``)."""

from __future__ import annotations

from typing import List, NamedTuple

import jax.numpy as jnp
import numpy as np

from ...core.budget import (addable_slots, budget_segments, budget_shortest_path_segmented,
                            reconstruct_budget_schedules, slot_weights)
from ...core.dp import costs_from_tables
from ...core.team import decomposition_tables
from ... import certificate as cert
from ...errors import ProblemError
from ...structure import InfoStructure
from ..envelope import pareto_points
from .exact import jnp_add, require_dp_memory
from .preamble import max_elements, option_elements

__all__ = ["BatchFrontier", "frontier_batch"]


class BatchFrontier(NamedTuple):
    """One instance's Pareto points from :func:`frontier_batch`: elements (p,) int,
    control (p,), bits (p, k) int (each attains its point)."""

    elements: np.ndarray
    control: np.ndarray
    bits: np.ndarray


def frontier_batch(info: InfoStructure, const, f) -> List[BatchFrontier]:
    """Exact Pareto frontiers of S instances of one structure in one vmapped call.

    const: (S,), f: (S, H, 2^m) the instances' stage tables (e.g. vmapped
    :func:`~jcco_jax.core.team.stage_value_tables` over stacked Params).  The budgeted DP
    (:func:`~jcco_jax.core.budget.budget_shortest_path_segmented`, price 0 on share-at-once slots)
    runs vmapped over the instances; time O(S H m 2^m E), memory O(S H 2^m E).
    """
    import jax
    tab = decomposition_tables(info, (1.0,) * info.agents, prune=True)
    H, m = tab.real.shape
    E = max_elements(info)
    w = slot_weights(info, tab)
    add = addable_slots(tab, w, np.zeros((H, m)))
    seg = budget_segments(add.weight, E)
    require_dp_memory(info, m, E, 1, "frontier of the instances", m_a=info.agents, copies=len(np.atleast_1d(const)),
                      segments=seg)
    per = jnp_add(add._replace(weight=np.zeros_like(add.weight)))
    run = jax.vmap(lambda fs: budget_shortest_path_segmented(fs, jnp.asarray(tab.nxt), jnp.asarray(tab.real), per,
                                                                 jnp.asarray(add.weight), jnp.zeros(H, jnp.int64),
                                                                 m=m, E=E, segments=seg, A=1))
    W1, best = run(jnp.asarray(f))
    c = np.asarray(const)[:, None] + np.asarray(W1)
    best = [np.asarray(b) for b in best]
    el = option_elements(info)
    contrib = jnp.asarray(tab.contrib)
    out = []
    for s in range(c.shape[0]):
        keep = pareto_points(np.arange(E + 1), c[s])
        bits = reconstruct_budget_schedules(info, tab, add, tuple(b[s] for b in best), add.weight, keep)
        ctrl = np.asarray(costs_from_tables(const[s], jnp.asarray(f[s]), contrib, jnp.asarray(bits, jnp.int64)))
        if not all(cert.agree(a, b) for a, b in zip(ctrl, c[s][keep])):
            raise ProblemError("numerical failure: the frontier's dynamic program and its schedule disagree "
                               "(check the problem's scaling)")
        out.append(BatchFrontier(elements=bits @ el, control=ctrl, bits=bits))
    return out
