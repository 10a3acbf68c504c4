"""Budgets: the best schedule with at most K shared elements in all and/or at most K_h added at
each time h (docs/frontier.md, sections 1, 3 and 4), one strategy per method: every schedule
enumerated (``exhaustive``), the budgeted dynamic program (``decomposition``, exact), and past
the decomposition the Lagrangian bound with, for per-step budgets, a repaired schedule
(``bounded``)."""

from __future__ import annotations

import time
from typing import Optional

import jax.numpy as jnp
import numpy as np

from ... import certificate as cert
from ..._numerics import x64
from ...errors import ProblemError
from ...problem import Problem
from ...programs import entry
from ...schedule import schedule_count
from ...structure import InfoStructure
from ..result import Method, SearchResult
from .exact import budget_optimum, end_costs
from .preamble import Setup, enumerate_schedules, preamble, recost, stage_tables
from .pricing import bounded_limit, budget_bounded

__all__ = ["budget_search"]


@entry
@x64
def budget_search(problem: Problem, *, budget: Optional[int] = None, budget_per_step=None, method: str = "auto",
                  time_limit: Optional[float] = None, info: Optional[InfoStructure] = None, check: bool = True,
                  progress: Optional[bool] = None) -> SearchResult:
    """The least total cost over schedules with at most ``budget`` shared elements in all and
    at most ``budget_per_step`` (K or (K_1..K_H)) added at each time (docs/frontier.md).

    ``decomposition`` (exact): the budgeted DP, time O(H m 2^m (K+1) A), memory
    O(H 2^m (K+1)) (A = max K_h + 1; per-step budgets search every share time: no pruning);
    ``exhaustive``: every schedule (up to :data:`MAX_BUDGET_EXHAUSTIVE`); ``bounded`` (total
    budget only): Lagrangian prices alpha_i + mu on the bounded search, the best feasible
    schedule found with a certified lower bound max_mu L(mu) - mu K.
    """
    if budget is None and budget_per_step is None:
        raise ProblemError("budget_search: give budget= (elements in all) or budget_per_step= (elements per "
                           "step), or both; without either, solve() or frontier() answers")
    setup = preamble(problem, method, info, check, budgets=True, budget=budget, budget_per_step=budget_per_step)
    problem = setup.compiled
    K, caps = setup.budget, setup.caps
    tag = ", ".join(x for x in (None if K is None else f"budget {K}",
                                None if caps is None else "per-step budget " + ",".join(map(str, caps))) if x)
    if setup.method == "exhaustive":
        return _budget_exhaustive(problem, setup, tag)
    if setup.method == "bounded":
        if caps is not None:
            return _per_step_bounded(problem, setup, time_limit, progress, tag)
        return budget_bounded(problem, setup, K, time_limit, progress, tag)
    return _budget_decomposition(problem, setup, tag)


def _feasible(setup: Setup, bits) -> np.ndarray:
    """(B,) bool: which of the schedules bits (B, k) keep every budget of ``setup``."""
    el, K, caps = setup.elements, setup.budget, setup.caps
    bits = np.atleast_2d(bits)
    ok = np.ones(len(bits), bool)
    if K is not None:
        ok &= bits @ el <= K
    if caps is not None:
        for h in range(1, setup.info.horizon + 1):
            ok &= bits @ (el * (setup.share_time == h)) <= caps[h - 1]
    return ok


def _budget_exhaustive(problem: Problem, setup: Setup, tag: str) -> SearchResult:
    """Every schedule enumerated (per-step budgets: every share time, no pruning)."""
    en = enumerate_schedules(problem, setup.caps is None, setup.what)
    tot = np.where(_feasible(setup, en.bits), en.control + en.bits @ setup.cost, np.inf)
    j = int(np.argmin(tot))
    return SearchResult(best_bits=en.bits[j], best_total=float(tot[j]), best_control=float(en.control[j]),
                        no_sharing_control=float(en.search.no_sharing_control), evaluated=len(en.control),
                        method=Method.EXHAUSTIVE, detail=f"({tag})", control_costs=None, total_costs=None,
                        seconds=time.perf_counter() - setup.t0)


def _budget_decomposition(problem: Problem, setup: Setup, tag: str) -> SearchResult:
    """The budgeted DP (exact), its schedule re-costed and checked against its value."""
    prune = setup.caps is None
    T = stage_tables(problem, prune)
    opt = budget_optimum(T, setup)
    control = float(recost(T, opt.bits)[0])
    comm = float(opt.bits @ setup.cost)
    if not _feasible(setup, opt.bits)[0] or not cert.agree(control + comm, opt.total):
        raise ProblemError("numerical failure: the budgeted dynamic program and its schedule disagree "
                           "(check the problem's scaling)")
    no_share, full = end_costs(T)
    return SearchResult(best_bits=opt.bits, best_total=control + comm, best_control=control,
                        no_sharing_control=no_share, evaluated=schedule_count(setup.info, prune),
                        method=Method.DECOMPOSITION, detail=f"({tag})", control_costs=None, total_costs=None,
                        seconds=time.perf_counter() - setup.t0, full_sharing_control=full)


# ----------------------------------------------------------------------------- per-step, bounded


class _Repair:
    """Repairs a schedule to the per-step budgets (docs/frontier.md, section 4), costing its
    candidates exactly (Theorem 4, vmapped in batches of one shape); ``evaluated`` counts them."""

    _CHUNK = 32          # fixed chunk shapes: one compilation per problem

    def __init__(self, problem: Problem, setup: Setup, caps: np.ndarray, evaluated: int):
        self.info, self.setup, self.caps, self.evaluated = setup.info, setup, caps, evaluated
        self.params, self.layout = problem.params, problem.layout
        self.index = {(o.agent, o.label_time, o.share_time): k for k, o in enumerate(setup.info.options)}

    def costs(self, batch) -> np.ndarray:
        """Control costs (B,) of the schedules batch (B, k)."""
        from ...schedule import batched_control_cost
        n = self._CHUNK
        batch = np.asarray(batch, np.float64).reshape(-1, self.info.n_options)
        out = []
        for a in range(0, len(batch), n):
            chunk = batch[a:a + n]
            pad = np.concatenate([chunk, np.zeros((n - len(chunk), chunk.shape[1]))]) if len(chunk) < n else chunk
            out.append(np.asarray(batched_control_cost(self.params, self.layout, jnp.asarray(pad)))[:len(chunk)])
        return np.concatenate(out) if out else np.zeros(0)

    def loss_without(self, cur, on) -> np.ndarray:
        """(len(on),) control cost of cur without each share in ``on``, less that share's price."""
        drops = np.repeat(cur[None], len(on), axis=0)
        drops[np.arange(len(on)), on] = 0
        self.evaluated += len(on)
        return self.costs(drops) - self.setup.cost[on]

    def _used(self, cur, h: int) -> int:
        return int(self.setup.elements[(cur == 1) & (self.setup.share_time == h)].sum())

    def _move_later(self, cur, o: int, h: int) -> None:
        """Share o (just taken off time h) again at a later time with room, where an option
        exists there and the move lowers the total (the best such time)."""
        el, cost = self.setup.elements, self.setup.cost
        i, t = self.info.options[o].agent, self.info.options[o].label_time
        later = [self.index[(i, t, g)] for g in range(h + 1, self.info.horizon + 1) if (i, t, g) in self.index
                 and self._used(cur, g) + el[o] <= self.caps[g - 1]]
        if later:
            trial = np.repeat(cur[None], len(later) + 1, axis=0)
            trial[np.arange(1, len(later) + 1), later] = 1
            tot = self.costs(trial) + trial @ cost
            self.evaluated += len(trial)
            j = int(np.argmin(tot))
            if j > 0:
                cur[later[j - 1]] = 1

    def __call__(self, cur) -> np.ndarray:
        """cur within every step's budget, time by time (the least valuable shares first),
        then within the total budget (the least valuable share off while it is exceeded)."""
        K, el, stage = self.setup.budget, self.setup.elements, self.setup.share_time
        cur = cur.copy()
        for h in range(1, self.info.horizon + 1):
            on = np.flatnonzero((cur == 1) & (stage == h))
            if int(el[on].sum()) <= self.caps[h - 1]:
                continue
            for o in on[np.argsort(self.loss_without(cur, on))]:          # least valuable first
                if self._used(cur, h) <= self.caps[h - 1]:
                    break
                cur[o] = 0
                self._move_later(cur, o, h)
        while K is not None and int(cur @ el) > K:
            on = np.flatnonzero(cur == 1)
            cur[on[int(np.argmin(self.loss_without(cur, on)))]] = 0
        return cur


def _per_step_bounded(problem: Problem, setup: Setup, time_limit, progress, tag: str) -> SearchResult:
    """Per-step budgets past the decomposition (docs/frontier.md, section 4).

    Lower bound: moving every late share of a per-step-feasible S to its observation's own
    time keeps el(S) and comm(S) and does not raise c(S) (dominance), and the result has at
    most K' = min(K, sum_h min(K_h, E_h)) elements (E_h: the elements of the options of
    share time h): so the total-budget bound at K' (:func:`~.pricing.budget_bounded`, share
    at once) is a lower bound on the per-step optimum.  Schedule: every price's best schedule
    of that search repaired to the budgets (:class:`_Repair`), the least total kept.  The
    answer carries the certified gap between the two (proven only where they meet)."""
    limit = bounded_limit(time_limit)
    el, cost, K = setup.elements, setup.cost, setup.budget
    caps = np.asarray(setup.caps, np.int64)
    E_h = np.array([int(el[setup.share_time == h].sum()) for h in range(1, setup.info.horizon + 1)], np.int64)
    K_rel = int(np.minimum(caps, E_h).sum()) if K is None else min(int(K), int(np.minimum(caps, E_h).sum()))
    starts: list = []
    rel = budget_bounded(problem, setup, K_rel, 0.7 * limit, progress, f"budget {K_rel}", found=starts)
    repair = _Repair(problem, setup, caps, rel.evaluated)
    # repair the best schedule of every price the relaxation tried (the unconstrained optimum
    # among them), keep the least total: within the per-step budgets by construction
    deadline = setup.t0 + limit
    seen, best_control, cur = set(), None, None
    for cand in [np.asarray(rel.best_bits, dtype=np.int64)] + starts:
        key = cand.tobytes()
        if key in seen or (cur is not None and time.perf_counter() > deadline):
            continue
        seen.add(key)
        fixed = repair(cand)
        control = float(repair.costs(fixed[None])[0])
        if cur is None or control + float(fixed @ cost) < best_control + float(cur @ cost):
            best_control, cur = control, fixed
    total = best_control + float(cur @ cost)
    lower = min(float(rel.lower_bound), total)
    return SearchResult(best_bits=cur, best_total=total, best_control=best_control,
                        no_sharing_control=rel.no_sharing_control, evaluated=repair.evaluated, method=Method.BOUNDED,
                        detail=f"({tag}; bound: total budget {K_rel} at once, Lagrangian; schedule: repaired to the "
                               "per-step budget)", control_costs=None, total_costs=None,
                        seconds=time.perf_counter() - setup.t0, lower_bound=lower,
                        proven_optimal=bool(cert.proven(lower, total)), full_sharing_control=rel.full_sharing_control)
