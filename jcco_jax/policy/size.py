"""Sizes before allocating: the dense forms' peak bytes and the recursive form's."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..structure import InfoStructure

__all__ = ['dense_policy_bytes', 'recursion_bytes', 'dense_policy_fits', 'require_dense_policy_fits',
           'PolicyCounts', 'policy_term_counts', 'policy_json_bytes', 'term_counts']


#: Bytes per term of the spec's policy list: growth of the peak RSS of optimal_policy +
#: policy_terms + json.dumps per term, measured on CPython 3.12 (one-step delay, n = 2,
#: H = 100 and 200: 199 and 491 MB for 59,934 and 239,868 terms, so 1.62 kB per term; dict,
#: lists, float, JSON text, allocator slack); a d x e gain adds about 64 bytes per entry.
_TERM_BYTES = 1560
_ENTRY_BYTES = 64


def _term_counts(info: InfoStructure, bits=None):
    """(terms, gain entries) of the spec's ``policy`` list, counted in O(n H) without building
    it: exact for ``bits``; without, the largest over schedules (every observation that has a
    sharing option shared at its own time)."""
    H, n = info.horizon, info.agents
    dys = np.asarray(info.obs_dims, np.int64)
    dus = np.asarray(info.control_dims, np.int64)
    INF = H + 1
    C = np.array([[INF if r is None else r for r in row] for row in info.release], np.int64)   # (n, H)
    if bits is None:
        for (i, t) in info.choice_obs:
            C[i - 1, t - 1] = t
    else:
        for b, o in zip(np.asarray(bits), info.options):
            if b:
                C[o.agent - 1, o.label_time - 1] = min(C[o.agent - 1, o.label_time - 1], o.share_time)
    t = np.arange(1, H + 1)
    start = np.maximum(C, t[None, :])                                    # common to everyone from h = start
    hist = np.zeros((n, H + 2), np.int64)
    np.add.at(hist, (np.repeat(np.arange(n), H), np.minimum(start, INF).ravel()), 1)
    common_h = np.cumsum(hist.sum(axis=0))[1:H + 1]                      # #common observations at h
    common_el = np.cumsum((hist * dys[:, None]).sum(axis=0))[1:H + 1]
    # agent i's own observations still private at h: t <= h < start
    own = np.zeros((n, H + 2), np.int64)
    np.add.at(own, (np.repeat(np.arange(n), H), np.tile(t, n)), 1)
    np.add.at(own, (np.repeat(np.arange(n), H), np.minimum(start, INF).ravel()), -1)
    own_h = np.cumsum(own, axis=1)[:, 1:H + 1]                          # (n, H)
    useful = np.array([[info.action_common_time(j, s) is not None for j in range(1, n + 1)]
                       for s in range(1, H + 1)], bool)                 # (H, n): U_{j,s} common from s + 1
    act_h = np.concatenate([[0], np.cumsum(useful.sum(axis=1))])[:H]     # actions common at h
    act_el = np.concatenate([[0], np.cumsum((useful * dus[None, :]).sum(axis=1))])[:H]
    obs_terms = n * common_h + own_h.sum(axis=0)                         # per h, summed over agents
    terms = int(np.sum(2 * obs_terms + n * act_h))
    obs_el = common_el[None, :] + own_h * dys[:, None]                   # (n, H) observation elements
    entries = int(np.sum(dus[:, None] * (2 * obs_el + act_el[None, :])))
    return terms, entries


class PolicyCounts(NamedTuple):
    """The size of the spec's ``policy`` list: its terms (both forms, every agent and time) and
    the entries of their gain matrices."""

    terms: int
    entries: int


#: JSON bytes per term, per gain entry and per (agent, time) entry of the ``policy`` list as
#: ``jcco solve --json`` writes it (``answers.dumps``: a term on one line): fitted on the
#: paper example, examples/two_agents.json, a problem with 2 x 2 gains and two platoons
#: (within 7 % on each)
_TERM_JSON_BYTES = 57
_ENTRY_JSON_BYTES = 25
_AGENT_TIME_JSON_BYTES = 40


def policy_term_counts(info: InfoStructure, bits) -> PolicyCounts:
    """The exact size of schedule ``bits``' ``policy`` list, counted in O(n H) without building it."""
    terms, entries = _term_counts(info, bits)
    return PolicyCounts(terms=terms, entries=entries)


def policy_json_bytes(info: InfoStructure, bits) -> int:
    """Estimated bytes of the ``policy`` list's JSON text (within about 10 %): 57 per term,
    25 per gain entry (:func:`policy_term_counts`) and 40 per agent and time."""
    c = policy_term_counts(info, bits)
    return (c.terms * _TERM_JSON_BYTES + c.entries * _ENTRY_JSON_BYTES
            + info.agents * info.horizon * _AGENT_TIME_JSON_BYTES)


def term_counts(info: InfoStructure, bits=None):
    """(terms, gain entries) of the spec's ``policy`` list (the JSON answer's), in O(n H):
    exact for ``bits``; without, the most over every schedule."""
    return _term_counts(info, bits)


def dense_policy_bytes(info: InfoStructure, bits=None) -> int:
    """Estimated peak bytes of the dense forms (the spec's ``policy``) before allocating them.

    Counts the variable maps and the expanded-form scan (float64, host and device copies),
    the observation-form solve, the information masks, and the Python term list with its
    JSON text (``_TERM_BYTES`` per term, ``_ENTRY_BYTES`` per gain entry).  ``bits`` gives
    the exact term count of that schedule; without it, an upper bound.  Grows as H^2
    (n H times up to n H terms each).
    """
    H, n = info.horizon, info.agents
    dy, du = sum(info.obs_dims), sum(info.control_dims)
    N = H * (dy + du)
    maps = (H + 1) * (info.n_V + info.n_Z + du) * N * 8
    scan = (H + 1) * (info.n_Z + 2 * du) * N * 8          # Psi, the two einsums
    dense = (H * du) * N * 8 * 2 + (H * du) ** 2 * 8 * 3 + (H * du) * (H * dy) * 8
    masks = 2 * n * H * N
    terms, entries = _term_counts(info, bits)
    return int(2 * maps + 2 * scan + dense + masks + terms * _TERM_BYTES + entries * _ENTRY_BYTES)


def recursion_bytes(info: InfoStructure) -> int:
    """Estimated bytes of :func:`policy_recursion` (the filter and Riccati stage arrays it
    computes from, and the result): O(H n_V^2)."""
    H, n_Z, n_V = info.horizon, info.n_Z, info.n_V
    du, dy = sum(info.control_dims), sum(info.obs_dims)
    per_stage = 8 * (6 * n_V * n_V + 4 * n_V * n_Z + 6 * n_Z * n_Z + 4 * du * n_Z + n_Z * (dy + n_Z))
    return int((H + 1) * per_stage)


def dense_policy_fits(info: InfoStructure, bits=None) -> bool:
    """Whether the dense tables' estimate (:func:`dense_policy_bytes`) is within half the
    memory budget (:func:`jcco_jax.limits.memory_budget`)."""
    from ..limits import memory_budget
    return dense_policy_bytes(info, bits) <= memory_budget() / 2


def require_dense_policy_fits(info: InfoStructure, bits=None) -> int:
    """Refuse (one-line :class:`ProblemError`) when the dense policy would not fit in half
    the memory budget; returns the estimate."""
    from ..limits import fmt_bytes, require_memory
    est = dense_policy_bytes(info, bits)
    require_memory("policy: the dense policy tables (the answer's policy field)", 2 * est,
                   f"solve with policy=False (the recursive form, jcco_jax.policy_recursion, needs about "
                   f"{fmt_bytes(recursion_bytes(info))})")
    return est
