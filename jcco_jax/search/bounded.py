"""Branch and bound over own-time schedules, with a certified lower bound (docs/bounded.md).

By dominance (docs/decomposition.md) some optimal schedule shares every observation at its
own time or never, so a schedule is a set S of observations (i, t), and

    J(S) = const + sum_h f_h(S_h) + alpha(S),      S_h = S restricted to the slots of h,

with every f_h non-increasing in S_h (more common information never raises the team's
optimal cost, docs/bounded.md).  The stages split into *components*: stages linked by an
observation whose window (the times it may be private) covers both.  Under one-step delay
every stage is a component of its own; under a long delay the whole horizon is one.

Within a component, a node fixes the first d observations of a branching order (I shared,
O not shared) and leaves F free.  With the price alpha_j of each free observation split
over the stages of its window (lambda_{j,h} >= 0, sum_h lambda_{j,h} = alpha_j), every
schedule S = I + T, T in F, of the node costs at least

    alpha(I) + sum_h b_h,   b_h = f_h(I_h)                                    if F_h = {},
                            b_h = min(f_h(I_h), f_h(I_h + F_h) + min_{j in F_h} lambda_{j,h})  otherwise

(stage h either gets no free observation, and then costs f_h(I_h) exactly, or at least one,
and then costs at least f_h(I_h + F_h) by monotonicity and pays at least the cheapest price
share).  Two splits are used, equal shares and the whole price at the own time; the bound
is the larger.  Every node also gives two schedules' exact costs (S = I and S = I + F) for
the incumbent.  Nodes are expanded best-first, their stage values computed in batches by
the jitted stage oracle (:mod:`.stage`), until every node is pruned (proven optimal), a
time limit, or a node limit; the answer then carries the lower bound and its gap.
"""

from __future__ import annotations

import heapq
import itertools
import math
import sys
import time
from typing import Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from .._numerics import x64
from ..errors import ProblemError
from ..problem import Problem
from ..schedule import schedule_count
from ..structure import InfoStructure, compile_structure, require_conditions
from .decomposition import max_slots
from .exhaustive import SearchResult
from .stage import StageOracle, stage_data

__all__ = ["BoundedStats", "bounded_search", "DEFAULT_TIME_LIMIT", "MAX_NODES"]

#: Seconds a bounded search runs by default when it cannot prove optimality sooner.
DEFAULT_TIME_LIMIT = 60.0
#: Open nodes held at most (about 0.5 kB each); past it the search stops with its bound.
MAX_NODES = 2_000_000
_PRUNE_RTOL = 1e-12


class BoundedStats(NamedTuple):
    """What a bounded search did: nodes expanded, stage values computed, components
    (closed = proven), and why it stopped."""

    nodes: int
    stage_evaluations: int
    components: int
    closed_components: int
    stopped: str


class _Var(NamedTuple):
    option: int                 # own-time option index (bit of the schedule)
    price: float
    stages: Tuple[int, ...]     # 0-based stages of its window
    bits: Tuple[int, ...]       # its slot bit in each of those stages


def _variables(info: InfoStructure, alpha) -> List[_Var]:
    index = {(o.agent, o.label_time, o.share_time): k for k, o in enumerate(info.options)}
    pos = [{s: b for b, s in enumerate(info.slots[h])} for h in range(info.horizon + 2)]
    out = []
    for (i, t), opts in zip(info.choice_obs, info.choice_options):
        k = index.get((i, t, t))
        if k is None:
            continue
        st, bt = [], []
        for h in range(t, info.horizon + 1):
            b = pos[h].get((i, t))
            if b is None:
                break
            st.append(h - 1)
            bt.append(b)
        out.append(_Var(k, float(alpha[i - 1] * info.obs_dims[i - 1]), tuple(st), tuple(bt)))
    return out


def _components(H: int, variables: List[_Var]) -> List[Tuple[List[int], List[int]]]:
    """(stages, variable indices) of each connected component, stages sorted."""
    parent = list(range(H))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for v in variables:
        for s in v.stages[1:]:
            ra, rb = find(v.stages[0]), find(s)
            if ra != rb:
                parent[rb] = ra
    groups: Dict[int, Tuple[List[int], List[int]]] = {}
    for h in range(H):
        groups.setdefault(find(h), ([], []))[0].append(h)
    for j, v in enumerate(variables):
        groups[find(v.stages[0])][1].append(j)
    return [g for g in groups.values()]


class _Component:
    """One component's search state (stages local 0..S-1, variables in branching order)."""

    def __init__(self, stages, var_ids, variables, order_key):
        self.stages = stages
        loc = {h: s for s, h in enumerate(stages)}
        self.vars = sorted(var_ids, key=order_key)
        self.K = len(self.vars)
        S = len(stages)
        # per variable (in order): [(local stage, bit)], price, option
        self.touch = [[(loc[h], 1 << b) for h, b in zip(variables[j].stages, variables[j].bits)] for j in self.vars]
        self.price = [variables[j].price for j in self.vars]
        self.option = [variables[j].option for j in self.vars]
        full = [0] * S
        for tl in self.touch:
            for s, bit in tl:
                full[s] |= bit
        self.full = tuple(full)
        # suffix minima of the price shares per stage, for both splits: (S, K + 1)
        self.minlam = []
        for split in ("equal", "own"):
            tab = np.full((S, self.K + 1), np.inf)
            for d in range(self.K - 1, -1, -1):
                tab[:, d] = tab[:, d + 1]
                tl = self.touch[d]
                for r, (s, _) in enumerate(tl):
                    share = self.price[d] / len(tl) if split == "equal" else (self.price[d] if r == 0 else 0.0)
                    tab[s, d] = min(tab[s, d], share)
            self.minlam.append(tab)
        self.heap: List[tuple] = []
        self.best = math.inf
        self.best_set: frozenset = frozenset()
        self.closed = False

    def bound(self, d, fI, fU, I, U, alphaI):
        lb = -math.inf
        for tab in self.minlam:
            tot = alphaI
            col = tab[:, d]
            for s in range(len(fI)):
                if I[s] == U[s]:
                    tot += fI[s]
                else:
                    tot += min(fI[s], fU[s] + col[s])
            lb = max(lb, tot)
        return lb

    def lower(self):
        if self.closed or not self.heap:
            return self.best
        return min(self.best, self.heap[0][0])


@x64
def bounded_search(problem: Problem, *, time_limit: Optional[float] = DEFAULT_TIME_LIMIT, gap: float = 0.0,
                   info: Optional[InfoStructure] = None, check: bool = True, progress: Optional[bool] = None,
                   max_nodes: int = MAX_NODES, batch_nodes: int = 64) -> Tuple[SearchResult, BoundedStats]:
    """Best-first branch and bound over own-time schedules with certified bounds.

    Stops when optimality is proven (``proven_optimal``), when the relative gap
    (total - lower) / total is at most ``gap``, after ``time_limit`` seconds (None: no
    limit), or when ``max_nodes`` nodes are open; the result always carries the best
    schedule found and a proven lower bound on the optimal total cost.
    """
    t0 = time.perf_counter()
    if check:
        require_conditions(problem)
    info = info or compile_structure(problem)
    H = info.horizon
    const, data = stage_data(problem, info)
    oracle = StageOracle(data, max_slots(info))
    variables = _variables(info, problem.alpha)

    # root values and single-share gains (the branching order)
    empty = [(h, 0) for h in range(H)]
    oracle.ensure(empty + [(h, (1 << len(info.slots[h + 1])) - 1) for h in range(H)]
                  + [(v.stages[0], 1 << v.bits[0]) for v in variables])
    gain = [oracle.get(v.stages[0], 0) - oracle.get(v.stages[0], 1 << v.bits[0]) for v in variables]
    no_share = const + sum(oracle.get(h, 0) for h in range(H))
    full_share = const + sum(oracle.get(h, (1 << len(info.slots[h + 1])) - 1) for h in range(H))

    comps = []
    for stages, vids in _components(H, variables):
        comps.append(_Component(stages, vids, variables,
                                order_key=lambda j: (variables[j].stages[0], -gain[j], variables[j].option)))
    seq = itertools.count()
    nodes = 0

    def stage_vals(c, I, U):
        fI = [oracle.get(c.stages[s], I[s]) for s in range(len(I))]
        fU = [oracle.get(c.stages[s], U[s]) for s in range(len(U))]
        return fI, fU

    def offer(c, value, chosen):
        if value < c.best:
            c.best, c.best_set = value, chosen

    # --- incumbents: greedy forward selection, then single flips, all components at once
    state = {id(c): set() for c in comps}

    def set_masks(c, chosen):
        I = [0] * len(c.stages)
        for d in chosen:
            for s, bit in c.touch[d]:
                I[s] |= bit
        return I

    def value_of(c, chosen):
        I = set_masks(c, chosen)
        return sum(c.price[d] for d in chosen) + sum(oracle.get(c.stages[s], I[s]) for s in range(len(I)))

    active = [c for c in comps if c.K]
    costed = 0
    for c in comps:
        if not c.K:
            c.best = sum(oracle.get(h, 0) for h in c.stages)
            c.closed = True
    limit_hit = False
    rounds = 0
    while active:
        rounds += 1
        req, moves = [], []
        for c in active:
            chosen = state[id(c)]
            I = set_masks(c, chosen)
            for d in range(c.K):
                newI = list(I)
                for s, bit in c.touch[d]:
                    newI[s] = (newI[s] ^ bit)
                req += [(c.stages[s], newI[s]) for s, _ in c.touch[d]] + [(c.stages[s], I[s]) for s, _ in c.touch[d]]
                moves.append((c, d, I, newI))
        oracle.ensure(req)
        costed += len(moves)
        improving = {}
        for c, d, I, newI in moves:
            sgn = -1.0 if d in state[id(c)] else 1.0
            delta = sgn * c.price[d] + sum(oracle.get(c.stages[s], newI[s]) - oracle.get(c.stages[s], I[s])
                                           for s, _ in c.touch[d])
            if delta < -1e-14 * max(1.0, abs(no_share)):
                improving.setdefault(id(c), []).append((delta, d))
        # steepest first; further flips in the same round only where their windows are
        # disjoint from the ones taken (their changes then add up exactly)
        still = []
        for c in active:
            cand = sorted(improving.get(id(c), []))
            if not cand:
                continue
            used = set()
            for _, d in cand:
                st = {s for s, _ in c.touch[d]}
                if st & used:
                    continue
                used |= st
                state[id(c)] ^= {d}
            still.append(c)
        active = still
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            limit_hit = True
            break
    for c in comps:
        if c.K:
            offer(c, value_of(c, state[id(c)]), frozenset(state[id(c)]))

    # --- branch and bound
    for c in comps:
        if not c.K:
            continue
        I0, U0 = (0,) * len(c.stages), c.full
        fI, fU = stage_vals(c, I0, U0)
        lb = c.bound(0, fI, fU, I0, U0, 0.0)
        offer(c, sum(fI), frozenset())
        offer(c, sum(c.price) + sum(fU), frozenset(range(c.K)))
        heapq.heappush(c.heap, (lb, next(seq), 0, I0, U0, 0.0, frozenset()))

    scale = max(1.0, abs(no_share))
    tol = _PRUNE_RTOL * scale

    def totals():
        ub = const + sum(c.best for c in comps)
        lo = const + sum(c.lower() for c in comps)
        return ub, min(lo, ub)

    bar = _progress_bar(progress)
    stopped = "proven"
    last_bar = 0.0
    while True:
        open_comps = []
        for c in comps:
            while c.heap and c.heap[0][0] >= c.best - tol:
                heapq.heappop(c.heap)
            if not c.heap:
                c.closed = True
            if not c.closed:
                open_comps.append(c)
        ub, lo = totals()
        now = time.perf_counter()
        if bar is not None and now - last_bar > 0.2:
            bar.set_postfix_str(f"gap {(ub - lo) / abs(ub):.2e}, {nodes:,} nodes")
            bar.update(0)
            last_bar = now
        if not open_comps:
            break
        if gap > 0 and (ub - lo) <= gap * abs(ub):
            stopped = "gap"
            break
        if limit_hit or (time_limit is not None and now - t0 > time_limit):
            stopped = "time limit"
            break
        if sum(len(c.heap) for c in comps) > max_nodes:
            stopped = "node limit"
            break
        # pop a batch, widest-gap components first
        open_comps.sort(key=lambda c: c.lower() - c.best)
        per = max(1, batch_nodes // len(open_comps))
        popped = []
        for c in open_comps:
            for _ in range(per):
                if not c.heap:
                    break
                node = heapq.heappop(c.heap)
                if node[0] >= c.best - tol:
                    continue
                popped.append((c, node))
            if len(popped) >= batch_nodes:
                break
        children, req = [], []
        for c, (lb, _, d, I, U, aI, chosen) in popped:
            nodes += 1
            tl = c.touch[d]
            I_in, U_out = list(I), list(U)
            for s, bit in tl:
                I_in[s] |= bit
                U_out[s] &= ~bit
            I_in, U_out = tuple(I_in), tuple(U_out)
            children.append((c, d + 1, I_in, U, aI + c.price[d], chosen | {d}))
            children.append((c, d + 1, I, U_out, aI, chosen))
            req += [(c.stages[s], I_in[s]) for s, _ in tl] + [(c.stages[s], U_out[s]) for s, _ in tl]
        oracle.ensure(req)
        costed += 2 * len(children)
        for c, d, I, U, aI, chosen in children:
            fI, fU = stage_vals(c, I, U)
            vI = aI + sum(fI)
            offer(c, vI, chosen)
            if d == c.K or I == U:
                continue
            rest = frozenset(range(d, c.K))
            offer(c, aI + sum(c.price[e] for e in rest) + sum(fU), chosen | rest)
            lb = c.bound(d, fI, fU, I, U, aI)
            if lb < c.best - tol:
                heapq.heappush(c.heap, (lb, next(seq), d, I, U, aI, chosen))
    if bar is not None:
        bar.close()

    ub, lo = totals()
    proven = all(c.closed for c in comps)
    if proven:
        lo = ub
    bits = np.zeros(info.n_options, dtype=int)
    for c in comps:
        for d in c.best_set:
            bits[c.option[d]] = 1
    comm = float(bits @ info.layout.option_cost)
    control = ub - comm
    if not all(np.isfinite(v) for v in (ub, lo, no_share, full_share)):
        raise ProblemError("numerical failure: a stage cost is not finite (check the problem's scaling)")
    evaluated = schedule_count(info) if proven else costed
    res = SearchResult(best_bits=bits, best_total=ub, best_control=control, no_sharing_control=no_share,
                       evaluated=evaluated, method="bounded", control_costs=None, total_costs=None,
                       seconds=time.perf_counter() - t0, lower_bound=lo, proven_optimal=proven,
                       full_sharing_control=full_share)
    stats = BoundedStats(nodes=nodes, stage_evaluations=oracle.evaluations,
                         components=len(comps), closed_components=sum(c.closed for c in comps), stopped=stopped)
    return res, stats


def _progress_bar(progress):
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return None
    from tqdm import tqdm
    return tqdm(total=None, desc="bounded search", file=sys.stderr, leave=False, bar_format="{desc}: {postfix} [{elapsed}]")
