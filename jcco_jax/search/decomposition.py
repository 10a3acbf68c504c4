"""Exact schedule search in polynomial time: the per-time decomposition of the optimal cost.

With P_h the centralized Riccati solution, Lambda_h = Q2_h + B_h' P_{h+1} B_h and
K_h = Lambda_h^+ B_h' P_{h+1} A_h, completing the square gives for every strategy

    J = tr(P_1 Sigma_1) + sum_h tr(P_{h+1} Sigma_{0,h}) + sum_h E||U_h + K_h X_h||^2_{Lambda_h}.

Every useful action is common one step later (partial nestedness + Assumption 3), so the
common part of U_h can cancel K_h E[X_h | C_h] whatever happened before, and the last sum
splits into independent static team problems, one per time (docs/decomposition.md):

    f_h(sigma_h) = min_F E||K_h e_x + F e_p||^2_{Lambda_h},    e = Z_h - E[Z_h | C_h],

F block diagonal (agent i's rows on agent i's private slots), where sigma_h is the set of
slots of Z_h (observations that may still be private at h) that the schedule has shared
by h.  Cov(e) is the no-sharing CIB covariance conditioned on the shared slots, so every
f_h(sigma) comes from one filter run.  The best schedule is a shortest path over
sigma_1, ..., sigma_H: a slot once shared stays shared until the baseline releases it, and
adding slot b at time h costs alpha_i d_y^i.

Work: H x 2^m stage problems, m = max_h |slots(h)|, instead of 2^k schedules.
"""

from __future__ import annotations

import time
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..programs import CompileWatch, entry
from .. import certificate as cert
from .._numerics import to_device, x64
from ..core.dp import costs_from_tables, reconstruct_schedule, shortest_path
from ..core.lqr import centralized_riccati
from ..core.team import (decomposition_tables, no_sharing_basis_given, stage_index, stage_value_run,
                         stage_value_tables_given)
from ..errors import ProblemError
from ..problem import Problem
from ..structure import InfoStructure
from ..limits import note_decomposition
from ..prepared import Compiled, prepared
from ..schedule import schedule_count
from .result import Method, SearchResult
from .stage import DeadlineReached

#: a decomposition with a deadline computes its stage tables in this many runs of times
TABLE_RUNS = 8


class StageTables(NamedTuple):
    """The decomposition's tables of a problem: ``tab`` (:func:`~jcco_jax.core.team.decomposition_tables`),
    ``const`` () and ``f`` (H, 2^m) (:func:`~jcco_jax.core.team.stage_value_tables`)."""

    tab: object
    const: object
    f: object


def stage_tables(c: Compiled, prune: bool = False, deadline: Optional[float] = None) -> StageTables:
    """The decomposition's tables of a prepared problem: the slot tables, the centralized
    Riccati pass and every stage's team value f_h(sigma); with a ``deadline``
    (``time.perf_counter()``), f in :data:`TABLE_RUNS` runs of times (:func:`tables_in_runs`)."""
    tab = decomposition_tables(c.info, c.problem.alpha, prune)
    riccati = centralized_riccati(c.params)
    index = stage_index(c.info, tab, *riccati[1:])
    if deadline is None:
        const, f = stage_value_tables_given(c.params, c.layout, index, riccati)
    else:
        const, f = tables_in_runs(c, index, riccati, deadline)
    return StageTables(tab, const, f)


def tables_in_runs(c: Compiled, index, riccati, deadline: float):
    """(const, f) as :func:`~jcco_jax.core.team.stage_value_tables_given` gives them, f
    computed in :data:`TABLE_RUNS` runs of times; before each run, the deadline: where the
    last run's time (less its compilation) would carry past it, :class:`DeadlineReached`."""
    P, Lam, K = riccati
    const, Sigma = no_sharing_basis_given(c.params, c.layout, P)
    H = int(Sigma.shape[0])
    L = -(-H // TABLE_RUNS)
    rows, run = [], 0.0
    for a in range(0, H, L):
        if time.perf_counter() + run > deadline:
            raise DeadlineReached(f"the decomposition's stage tables: {a} of {H} times done at the deadline")
        start, t0 = min(a, H - L), time.perf_counter()
        with CompileWatch() as w:
            f = np.asarray(stage_value_run(Sigma, index, Lam, K, start, L))
        run = max(0.0, time.perf_counter() - t0 - w.seconds)
        rows.append(f[a - start:])
    return const, to_device(np.concatenate(rows), np.float64)


__all__ = ["decomposition_search", "decomposition_costs", "StageTables", "stage_tables", "tables_in_runs",
           "TABLE_RUNS", "DeadlineReached"]


def _schedule_states(tab, bits) -> np.ndarray:
    """sigma_h of the schedule ``bits`` (k,): (1, H) int, the sum of its options' ``contrib``
    rows (exact integers; what :func:`~jcco_jax.core.dp.costs_from_tables` computes)."""
    return np.asarray(tab.contrib)[np.asarray(bits) != 0].sum(axis=0, dtype=np.int64)[None]


@jax.jit
def _extreme_values(f, full):
    """f_h of the empty and of the full state (``full``: (H,) int): two (H,) vectors."""
    return f[:, 0], f[jnp.arange(f.shape[0]), full]


@entry
@x64
def decomposition_search(problem: Problem, *, prune: bool = False, info: Optional[InfoStructure] = None,
                         check: bool = True, deadline: Optional[float] = None) -> SearchResult:
    """The exact optimal open-loop schedule by the per-time dynamic program.

    ``prune`` allows only sharing at the observation's own time (exact when prices do not
    depend on the share time, as in the problem format: docs/decomposition.md).

    Cost: H x 2^m stage problems (m = the most observations private at one time, at most
    :data:`jcco_jax.core.team.MAX_SLOTS`), three (H, 2^m) tables in memory.

    Args:
        problem: a validated problem.
        prune: only share-at-once-or-never schedules (the same optimum, fewer states).
        info: the compiled structure, if the caller has it.
        check: check the paper's conditions first.
        deadline: a ``time.perf_counter()`` value: the stage tables are computed in runs of
            times and the search stops between two runs that would carry past it
            (:func:`tables_in_runs`; ``solve``'s ``auto`` under a time limit).

    Returns:
        A :class:`jcco_jax.search.SearchResult`; ``evaluated`` counts the schedules the
        dynamic program covers implicitly.

    Raises:
        DeadlineReached: where ``deadline`` would pass before the tables are done.

    Example:
        >>> import jcco_jax
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> r = jcco_jax.decomposition_search(p)
        >>> [int(b) for b in r.best_bits], round(r.best_control, 3), round(r.best_total, 3)
        ([1, 0, 0, 1], 45.947, 46.347)
    """
    t0 = time.perf_counter()
    c = prepared(problem, check=check, info=info)
    info = c.info
    tab, const, f = stage_tables(c, prune, deadline)
    note_decomposition(info, deadline is not None)
    H, m = tab.real.shape
    best_rest, best, _ = shortest_path(f, to_device(tab.price, np.float64), to_device(tab.nxt, np.int64),
                                       to_device(tab.real, np.float64), m)
    bits = reconstruct_schedule(info, tab, np.asarray(best))
    total = float(const) + float(best_rest)
    full = np.array([(1 << len(info.slots[h])) - 1 for h in range(1, H + 1)])
    # the schedule as one option whose contrib is its states: the same sums as before, without
    # the (k, H) table's transfer; the sums below as the eager ones before (bit for bit)
    one = to_device(np.ones((1, 1)), np.int64)
    control = float(costs_from_tables(const, f, to_device(_schedule_states(tab, bits), np.int64), one)[0])
    no_share, full_share = (float(const) + float(jnp.sum(v)) for v in _extreme_values(f, to_device(full, np.int64)))
    comm = float(bits @ info.layout.option_cost)
    if not all(np.isfinite(v) for v in (total, control, no_share)):
        raise ProblemError("numerical failure: a stage cost is not finite (check the problem's scaling)")
    if not cert.agree(control + comm, total):
        raise ProblemError("numerical failure: the decomposition's path and its schedule disagree (check the problem's scaling)")
    return SearchResult(best_bits=bits, best_total=control + comm, best_control=control, no_sharing_control=no_share,
                        evaluated=schedule_count(info, prune), method=Method.DECOMPOSITION, pruned=bool(prune),
                        control_costs=None, total_costs=None, seconds=time.perf_counter() - t0,
                        full_sharing_control=full_share)


@entry
@x64
def decomposition_costs(problem: Problem, bits, info: Optional[InfoStructure] = None,
                        check: bool = True) -> np.ndarray:
    """Control cost of each schedule in ``bits`` (m, k) by the decomposition: (m,)."""
    c = prepared(problem, check=check, info=info)
    tab, const, f = stage_tables(c)
    b = jnp.asarray(np.asarray(bits, dtype=np.int64).reshape(-1, c.info.n_options))
    return np.asarray(costs_from_tables(const, f, jnp.asarray(tab.contrib), b))
