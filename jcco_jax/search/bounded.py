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
the incumbent.  In components of one stage with many variables the stage term is also
bounded by the perspective relaxation of the stage's team problem (:mod:`.perspective`,
computed when a node is popped; the larger bound is used).  Nodes are expanded best-first, their stage values computed in batches by
the jitted stage oracle (:mod:`.stage`); with the perspective bound, a node reached by
excluding is expanded along an *exclusion chain* (:meth:`_Component.expand`: the children
sharing one of its next w variables and the node sharing none, w doubling), so the bounds
of a long chain are computed in batches rather than one level at a time; until every node is pruned (proven optimal), a
time limit, or a node limit; the answer then carries the lower bound and its gap.  The
lower bound is returned raw (never clamped to the incumbent), and the time limit is kept by
the oracle's deadline (:class:`.stage.DeadlineReached`; popped nodes go back on the heap).
Where windows overlap, the window dual (:mod:`.lagrangian`) gives a floor under the bound,
raised by the dual tree (:func:`.lagrangian.branch`: branching on the observations its
stages' minimisers disagree on, at the dual's split) until the time limit.
:func:`node_bounds` lists every node's bound for the tests.
"""

from __future__ import annotations

import heapq
import itertools
import math
import sys
import time
from typing import Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from ..programs import entry
from .. import certificate as cert
from .._numerics import x64
from ..errors import ProblemError
from ..problem import Problem
from ..schedule import schedule_count
from ..structure import InfoStructure, compile_structure, require_conditions
from ..core.team import max_slots
from .result import Method, SearchResult, StopReason
from .stage import DeadlineReached, StageOracle, stage_data
from . import lagrangian as lag

__all__ = ["BoundedStats", "bounded_search", "node_bounds", "NodeBound", "DEFAULT_TIME_LIMIT", "MAX_NODES",
           "WindowDual", "window_dual"]

#: Seconds a bounded search runs by default when it cannot prove optimality sooner.
DEFAULT_TIME_LIMIT = 60.0
#: Open nodes held at most (about 0.5 kB each); past it the search stops with its bound.
MAX_NODES = 2_000_000
#: Where the perspective bound is used, an exclusion child is expanded into up to twice its
#: parent's chain (1, 2, 4, ... up to this): the children that share one of the next
#: variables, and the node that shares none of them (docs/bounded.md, "The search").
CHAIN_MAX = 32


class BoundedStats(NamedTuple):
    """What a bounded search did: nodes expanded, stage values computed, components
    (closed = proven), why it stopped, the own-time relaxation's proven bound on the
    total (-inf where no window overlaps; its optimum when it was solved to proof), the
    number of perspective bounds computed (0 where they were not used), and the window
    dual's proven bound and its subgradient iterations, and the dual tree's nodes and
    proven bound (-inf and 0 where they did not run; docs/bounded.md)."""

    nodes: int
    stage_evaluations: int
    components: int
    closed_components: int
    stopped: str
    relaxation_bound: float = -math.inf
    perspective_bounds: int = 0
    window_bound: float = -math.inf
    dual_iterations: int = 0
    dual_tree_nodes: int = 0
    dual_tree_bound: float = -math.inf


class _Var(NamedTuple):
    option: int                 # own-time option index (bit of the schedule)
    price: float
    stages: Tuple[int, ...]     # 0-based stages of its window
    bits: Tuple[int, ...]       # its slot bit in each of those stages


def _variables(info: InfoStructure, alpha) -> List[_Var]:
    index = {(o.agent, o.label_time, o.share_time): k for k, o in enumerate(info.options)}
    pos = [{s: b for b, s in enumerate(info.slots[h])} for h in range(info.horizon + 2)]
    out = []
    for (i, t) in info.choice_obs:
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
    """One component's search state: stages (global, 0-based) local 0..S-1, its variables in
    branching order (``touch[d]``: the (local stage, slot bit) pairs of the d-th), and
    ``base``: slot bits shared at every node (the own-time relaxation's free slots)."""

    def __init__(self, stages, touch, price, option, base=None):
        self.stages = list(stages)
        self.touch, self.price, self.option = touch, price, option
        self.K = len(touch)
        S = len(self.stages)
        self.base = tuple(base) if base is not None else (0,) * S
        full = list(self.base)
        for tl in touch:
            for s, bit in tl:
                full[s] |= bit
        self.full = tuple(full)
        # suffix minima of the price shares per stage, one table per split: (S, K + 1)
        self.minlam = []
        self.shares: List[Dict[Tuple[int, int], float]] = []      # per split: (stage, bit) -> share
        self.add_split([[p if r == 0 else 0.0 for r in range(len(tl))] for tl, p in zip(touch, price)])
        if any(len(tl) > 1 for tl in touch):
            self.add_split([[p / len(tl)] * len(tl) for tl, p in zip(touch, price)])
        self.heap: List[tuple] = []
        self.best = math.inf
        self.best_set = 0                       # bit d: the d-th variable shared
        self.closed = False

    def add_split(self, shares):
        """Another price split: shares[d][r] >= 0 the part of the d-th variable's price put on
        the stage of touch[d][r], summing to at most its price (any such split gives a valid
        bound); negative shares are set to 0 and a sum above the price is scaled down to it."""
        tab = np.full((len(self.stages), self.K + 1), np.inf)
        share_of: Dict[Tuple[int, int], float] = {}
        for d in range(self.K - 1, -1, -1):
            tab[:, d] = tab[:, d + 1]
            sh = np.maximum(np.asarray(shares[d], np.float64), 0.0)
            tot = float(sh.sum())
            if tot > self.price[d]:
                sh = sh * (self.price[d] / tot) * (1.0 - 1e-15)
            for (s, bit), share in zip(self.touch[d], sh):
                tab[s, d] = min(tab[s, d], float(share))
                share_of[(s, bit)] = float(share)
        self.minlam.append(tab)
        self.shares.append(share_of)

    def persp_keys(self, I, U):
        """Per split, per local stage: the perspective oracle's key for the stage's free
        slots at their price shares (None where no slot is free or every share is 0)."""
        out = []
        for share_of in self.shares:
            row = []
            for s, h in enumerate(self.stages):
                free = U[s] & ~I[s]
                prices = tuple((b, share_of[(s, 1 << b)]) for b in _ones(free))
                row.append((h, I[s], free, prices) if free and any(p > 0 for _, p in prices) else None)
            out.append(row)
        return out

    def masks(self, chosen: int):
        I = list(self.base)
        for d in _ones(chosen):
            for s, bit in self.touch[d]:
                I[s] |= bit
        return I

    def bound(self, d, fI, fU, I, U, alphaI, persp=None):
        """The node bound: per split, alpha(I) plus per stage the monotonicity bound b_h,
        or the perspective bound of the stage where ``persp`` (per split, per stage; -inf
        where none) has a larger one; the largest over the splits."""
        lb = -math.inf
        for k, tab in enumerate(self.minlam):
            tot = alphaI
            col = tab[:, d]
            for s in range(len(fI)):
                if I[s] == U[s]:
                    tot += fI[s]
                else:
                    v = min(fI[s], fU[s] + col[s])
                    if persp is not None:
                        v = max(v, persp[k][s])
                    tot += v
            lb = max(lb, tot)
        return lb

    def expand(self, d, I, U, aI, chosen, width=1, chain=1):
        """The children of the node at depth d (masks I, U, price alpha(I) = aI, bits
        ``chosen``): for r = d .. d + width - 1, the node sharing v_r and none of v_d..v_{r-1};
        then the node sharing none of v_d..v_{d+width-1}.  Their schedule sets partition
        the node's (width 1: the binary tree's two children; every child is a node of the
        binary tree).  Returns (depth, I, U, alpha(I), chosen, width) per child; the last,
        the exclusion chain's, has width min(2 width, chain), the others 1."""
        kids = []
        for r in range(d, min(d + max(1, width), self.K)):
            I_in, U_out = list(I), list(U)
            for s, bit in self.touch[r]:
                I_in[s] |= bit
                U_out[s] &= ~bit
            kids.append((r + 1, tuple(I_in), U, aI + self.price[r], chosen | (1 << r), 1))
            U = tuple(U_out)
        kids.append((min(d + max(1, width), self.K), I, U, aI, chosen, min(2 * max(1, width), chain)))
        return kids

    def lower(self, tol: float = 0.0):
        """A proven lower bound on the component's least cost: nodes with a bound within
        ``tol`` of the best were pruned, so a component with variables is only known to be
        at least its best less ``tol`` (docs/certificates.md)."""
        floor = self.best - tol if self.K else self.best
        if self.closed or not self.heap:
            return floor
        return min(floor, self.heap[0][0])

    def offer(self, value, chosen):
        if value < self.best:
            self.best, self.best_set = value, chosen


def _ones(x: int):
    while x:
        low = x & -x
        yield low.bit_length() - 1
        x ^= low


class _Engine:
    """Greedy incumbents and best-first branch and bound over a list of components that
    share one stage oracle; ``const`` is added to every total."""

    def __init__(self, comps, oracle, const, tol, batch_nodes, persp=None, chain=None):
        self.comps, self.oracle, self.const, self.tol, self.batch = comps, oracle, const, tol, batch_nodes
        self.persp = persp                       # a PerspectiveOracle, or None (monotonicity only)
        # the longest exclusion chain expanded at once (1: the binary tree)
        self.chain = max(1, int(chain if chain is not None else (CHAIN_MAX if persp is not None else 1)))
        self.nodes = 0
        self.costed = 0
        self.seq = itertools.count()
        for c in comps:
            if not c.K:
                c.best = sum(oracle.get(h, b) for h, b in zip(c.stages, c.base))
                c.closed = True

    def value(self, c, chosen: int, deadline=None) -> float:
        """J - const of the component's schedule ``chosen`` (may raise DeadlineReached)."""
        I = c.masks(chosen)
        self.oracle.ensure(list(zip(c.stages, I)), deadline)
        return sum(c.price[d] for d in _ones(chosen)) + sum(self.oracle.get(h, m) for h, m in zip(c.stages, I))

    def offer_schedule(self, shared, deadline=None) -> None:
        """Offer each component its part of the schedule sharing the variables ``shared``
        (indices into the variables), costed exactly, until the deadline."""
        for c in self.comps:
            if c.K:
                chosen = sum(1 << d for d, j in enumerate(c.option) if j in shared)
                try:
                    c.offer(self.value(c, chosen, deadline), chosen)
                except DeadlineReached:
                    return

    def totals(self):
        ub = self.const + sum(c.best for c in self.comps)
        lo = self.const + sum(c.lower(self.tol) for c in self.comps)
        return ub, lo

    def greedy(self, deadline):
        """Steepest single flips (add or drop) from no sharing, all components at once;
        flips whose windows are disjoint are taken in the same round (their changes add)."""
        state = {id(c): 0 for c in self.comps}
        active = [c for c in self.comps if c.K]
        eps = 1e-2 * self.tol                  # a flip improves by more than rounding (scale-free)
        while active and (deadline is None or time.perf_counter() < deadline):
            req, moves = [], []
            for c in active:
                I = c.masks(state[id(c)])
                for d in range(c.K):
                    newI = list(I)
                    for s, bit in c.touch[d]:
                        newI[s] ^= bit
                    req += [(c.stages[s], newI[s]) for s, _ in c.touch[d]] + [(c.stages[s], I[s]) for s, _ in c.touch[d]]
                    moves.append((c, d, I, newI))
            try:
                self.oracle.ensure(req, deadline)
            except DeadlineReached:
                break
            self.costed += len(moves)
            improving = {}
            for c, d, I, newI in moves:
                sgn = -1.0 if state[id(c)] >> d & 1 else 1.0
                delta = sgn * c.price[d] + sum(self.oracle.get(c.stages[s], newI[s])
                                               - self.oracle.get(c.stages[s], I[s]) for s, _ in c.touch[d])
                if delta < -eps:
                    improving.setdefault(id(c), []).append((delta, d))
            still = []
            for c in active:
                cand = sorted(improving.get(id(c), []))
                if not cand:
                    continue
                used = set()
                for _, d in cand:
                    st = {s for s, _ in c.touch[d]}
                    if not st & used:
                        used |= st
                        state[id(c)] ^= 1 << d
                still.append(c)
            active = still
        for c in self.comps:
            if c.K and self.oracle.known(zip(c.stages, c.masks(state[id(c)]))):
                c.offer(self.value(c, state[id(c)]), state[id(c)])

    def roots(self, deadline=None):
        """Push each open component's root node (two values per stage, computed even past
        the deadline, in sizes already compiled), with its two schedules as incumbents."""
        oracle = self.oracle
        starts = [(c, c.base, c.full) for c in self.comps if c.K and not c.heap and not c.closed]
        oracle.ensure([it for c, I0, U0 in starts for it in zip(c.stages + c.stages, I0 + U0)], deadline, strict=False)
        for c, I0, U0 in starts:
            fI = [oracle.get(h, m) for h, m in zip(c.stages, I0)]
            fU = [oracle.get(h, m) for h, m in zip(c.stages, U0)]
            c.offer(sum(fI), 0)
            c.offer(sum(c.price) + sum(fU), (1 << c.K) - 1)
            heapq.heappush(c.heap, (c.bound(0, fI, fU, I0, U0, 0.0), next(self.seq), 0, I0, U0, 0.0, 0, False, None, 1))

    def _stage_values(self, c, I, U):
        return ([self.oracle.get(h, m) for h, m in zip(c.stages, I)],
                [self.oracle.get(h, m) for h, m in zip(c.stages, U)])

    def persp_bound(self, c, node, keys=None, fI=None, fU=None):
        """The node's bound with the perspective values (all in the oracle's memo); keys and
        the stage values may be passed where the caller has them."""
        _, _, d, I, U, aI = node[:6]
        keys = c.persp_keys(I, U) if keys is None else keys
        if fI is None:
            fI, fU = self._stage_values(c, I, U)
        vals = [[-math.inf if k is None else self.persp.get(k) for k in row] for row in keys]
        return max(node[0], c.bound(d, fI, fU, I, U, aI, vals))

    def tighten(self, popped, deadline):
        """Lazy perspective bounds: popped nodes not yet tightened get theirs (one batch);
        each goes back on its heap with the larger bound, or is pruned.  Returns the popped
        nodes that were already tight (to expand now).  May raise DeadlineReached."""
        if self.persp is None:
            return popped
        need, ready = [], []
        for c, nd in popped:
            (ready if nd[7] or nd[2] >= c.K or nd[3] == nd[4] else need).append((c, nd))
        if not need:
            return popped
        keys, goals, parents, work = [], {}, {}, []
        for c, nd in need:
            _, _, d, I, U, aI, _, _, pkeys, _ = nd
            fI, fU = self._stage_values(c, I, U)
            nkeys = c.persp_keys(I, U)
            work.append((c, nd, nkeys, fI, fU))
            for k, row in enumerate(nkeys):
                mono = [fI[s] if I[s] == U[s] else min(fI[s], fU[s] + c.minlam[k][s, d]) for s in range(len(I))]
                for s, key in enumerate(row):
                    if key is None:
                        continue
                    # the stage's value that prunes the node with the others' monotone values
                    target = c.best - self.tol - aI - (sum(mono) - mono[s])
                    # one stage alone: below this the node cannot be pruned, stop there
                    floor = target if len(c.stages) == 1 else -math.inf
                    keys.append(key)
                    goals[key] = (target, floor)
                    if pkeys is not None and pkeys[k][s] is not None:
                        parents[key] = pkeys[k][s]
        self.persp.ensure(keys, deadline, goals, parents)
        for c, nd, nkeys, fI, fU in work:
            lb = self.persp_bound(c, nd, nkeys, fI, fU)
            if lb < c.best - self.tol:
                heapq.heappush(c.heap, (lb,) + nd[1:7] + (True,) + nd[8:])
        return ready

    def search(self, deadline, gap, max_nodes, bar=None, floor=-math.inf, floor_slack=0.0):
        """Best first until every component is closed ('proven'), the gap (with ``floor``,
        another proven lower bound on the total, ``floor_slack`` below what its own
        tolerances allow) is at most ``gap``, the deadline, or the node limit; returns why
        it stopped."""
        oracle, tol = self.oracle, self.tol
        self.roots(deadline)
        last_bar = 0.0
        while True:
            open_comps = []
            for c in self.comps:
                while c.heap and c.heap[0][0] >= c.best - tol:
                    heapq.heappop(c.heap)
                if not c.heap:
                    c.closed = True
                if not c.closed:
                    open_comps.append(c)
            ub, lo = self.totals()
            lo = max(lo, floor)
            now = time.perf_counter()
            if bar is not None and now - last_bar > 0.2:
                bar.set_postfix_str(f"gap {(ub - lo) / abs(ub):.2e}, {self.nodes:,} nodes")
                bar.update(0)
                last_bar = now
            if not open_comps:
                return "proven"
            if ub - lo <= self.tol * len(self.comps) or ub - floor <= self.tol * len(self.comps) + floor_slack:
                return "proven"
            if gap > 0 and (ub - lo) <= gap * abs(ub):
                return "gap"
            if deadline is not None and now > deadline:
                return "time limit"
            if sum(len(c.heap) for c in self.comps) > max_nodes:
                return "node limit"
            open_comps.sort(key=lambda c: c.lower(tol) - c.best)    # widest gap first
            per = max(1, self.batch // len(open_comps))
            popped = []
            for c in open_comps:
                for _ in range(per):
                    if not c.heap:
                        break
                    node = heapq.heappop(c.heap)
                    if node[0] < c.best - tol:
                        popped.append((c, node))
                if len(popped) >= self.batch:
                    break
            try:
                popped = self.tighten(popped, deadline)
            except DeadlineReached:                    # the popped nodes go back: the bound stays proven
                for c, node in popped:
                    heapq.heappush(c.heap, node)
                return "time limit"
            children, req = [], []
            for c, node in popped:
                plb, _, d, I, U, aI, chosen = node[:7]
                width = node[9]
                pk = c.persp_keys(I, U) if self.persp is not None else None
                self.nodes += 1
                for kid in c.expand(d, I, U, aI, chosen, width, self.chain):
                    children.append((c,) + kid[:5] + (plb, pk, kid[5]))
                    req += [(c.stages[s], m) for s in range(len(c.stages)) for m in (kid[1][s], kid[2][s])
                            if m != I[s] and m != U[s]]
            try:
                oracle.ensure(req, deadline)
            except DeadlineReached:                    # the popped nodes go back: the bound stays proven
                for c, node in popped:
                    heapq.heappush(c.heap, node)
                self.nodes -= len(popped)
                return "time limit"
            self.costed += 2 * len(children)
            for c, d, I, U, aI, chosen, plb, pk, width in children:
                fI = [oracle.get(h, m) for h, m in zip(c.stages, I)]
                c.offer(aI + sum(fI), chosen)
                if d == c.K or I == U:
                    continue
                fU = [oracle.get(h, m) for h, m in zip(c.stages, U)]
                rest = ((1 << c.K) - 1) ^ ((1 << d) - 1)
                c.offer(aI + sum(c.price[d:]) + sum(fU), chosen | rest)
                lb = max(c.bound(d, fI, fU, I, U, aI), plb)       # a child's schedules are its parent's
                if lb < c.best - tol:
                    heapq.heappush(c.heap, (lb, next(self.seq), d, I, U, aI, chosen, False, pk, width))


def _setup(problem, info, deadline=None):
    """Stage oracle, variables and components (in branching order) of a problem.  The
    single-share gains that order the branching are computed until ``deadline``; variables
    left without one come last, in option order."""
    H = info.horizon
    const, data = stage_data(problem, info)
    oracle = StageOracle(data, max_slots(info))
    variables = _variables(info, problem.alpha)
    full_h = [(1 << len(info.slots[h + 1])) - 1 for h in range(H)]

    # root values (always: the bound needs them), then single-share gains (the branching order)
    oracle.ensure([(h, 0) for h in range(H)] + [(h, full_h[h]) for h in range(H)])
    singles = [(v.stages[0], 1 << v.bits[0]) for v in variables]
    try:
        oracle.ensure(sorted(set(singles)), deadline)
    except DeadlineReached:
        pass
    gain = [oracle.get(h, 0) - oracle.get(h, m) if oracle.known([(h, m)]) else -math.inf for h, m in singles]
    no_share = const + sum(oracle.get(h, 0) for h in range(H))
    full_share = const + sum(oracle.get(h, full_h[h]) for h in range(H))

    def order(vids):
        return sorted(vids, key=lambda j: (variables[j].stages[0], -gain[j], variables[j].option))

    comps = []
    for stages, vids in _components(H, variables):
        loc = {h: s for s, h in enumerate(stages)}
        vids = order(vids)
        comps.append(_Component(stages, [[(loc[h], 1 << b) for h, b in zip(variables[j].stages, variables[j].bits)]
                                         for j in vids], [variables[j].price for j in vids], vids))
    return const, oracle, variables, full_h, comps, order, no_share, full_share, _tolerance(no_share, full_share,
                                                                                            len(comps) + 2 * H + 1), data


def _tolerance(no_share: float, full_share: float, terms: int) -> float:
    """The prune tolerance: PRUNE_RTOL of the no-sharing cost (the problem's scale), and
    small enough that ``terms`` of them (one per component and per dual stage, each pruned
    within it) stay inside half the certificate's gap at any total (every total is at least
    the full-sharing control cost), so that a search that closes is proven by the rule."""
    return min(cert.prune_tolerance(no_share), 0.5 * cert.GAP_RTOL * cert.magnitude(full_share) / terms)


#: ``auto`` leaves the perspective bound out where one iteration's products (du n (du + n)
#: multiply-adds, du controls, n = n_Z) exceed this (about 170 agents under one-step delay:
#: a first batch there could outlast a time limit before it is ever timed).
PERSPECTIVE_MAX_WORK = 1e7
#: Components of one stage with more free variables than this use the perspective bound by
#: default (where windows overlap it did not raise the bound in 60 s, docs/bounded.md).
PERSPECTIVE_MIN_VARIABLES = 12


def _perspective_oracle(data, info, comps, perspective):
    """The perspective bounds' oracle (None: monotonicity only); ``perspective`` None means
    on where some component of one stage has more than :data:`PERSPECTIVE_MIN_VARIABLES`
    variables."""
    from .perspective import PerspectiveOracle, perspective_data
    if perspective is None:
        du, n = data.Lam.shape[-1], data.Sigma.shape[-1]
        perspective = du * n * (du + n) <= PERSPECTIVE_MAX_WORK and any(
            len(c.stages) == 1 and c.K > PERSPECTIVE_MIN_VARIABLES for c in comps)
    if not perspective:
        return None
    return PerspectiveOracle(perspective_data(data), max_slots(info))


#: bounded_search stops the window dual (and its support's growth) once its last k = 8
#: iterations raised the bound by less than 10 % of the best schedule's cost less the bound
#: 8 iterations before, and gives the time to the dual tree (docs/bounded.md, "The dual tree").
DUAL_PROGRESS = (8, 0.1)
#: The window dual runs until this share of bounded_search's time limit at most, the dual
#: tree until :data:`DUAL_TREE_SHARE`, the tree search the rest.
DUAL_SHARE = 0.8
DUAL_TREE_SHARE = 0.95
#: Open nodes a window-dual stage search holds at most; past it its proven bound is used
#: (read at each call).
DUAL_STAGE_NODES = 20_000


def _stage_solver(oracle, full_h, tol, batch_nodes, counter):
    """The window dual's stage minimisation (:func:`.lagrangian.dual_value`, and the dual
    tree's, :func:`.lagrangian.branch`): a one-stage
    search over the priced slots with the rest of the stage shared free, started from the
    warm set; returns (proven lower bound, best value, best set's bits with the free slots,
    closed).  ``tol`` is the prune tolerance; the lower bound returned is the search's less
    ``tol`` (a node within it of the best was pruned); ``counter[0]`` counts the nodes
    expanded.  ``exclude``: slot bits never shared (the dual tree's excluded observations)."""

    def solve(h, prices, warm, deadline, exclude=0):
        if deadline is not None and time.perf_counter() > deadline:
            return -math.inf, math.inf, 0, False
        pos = sorted(prices)
        base = full_h[h] & ~exclude
        for b in pos:
            base &= ~(1 << b)
        if not pos:                                      # no variable: exact (with exclusions, maybe new)
            try:
                oracle.ensure([(h, base)], deadline)
            except DeadlineReached:
                return -math.inf, math.inf, base, False
            return oracle.get(h, base), oracle.get(h, base), base, True
        c = _Component([h], [[(0, 1 << b)] for b in pos], [prices[b] for b in pos], pos, base=[base])
        eng = _Engine([c], oracle, 0.0, tol, batch_nodes)
        w = sum(1 << d for d, b in enumerate(pos) if warm >> b & 1)
        try:
            c.offer(eng.value(c, w, deadline), w)
            stopped = eng.search(deadline, 0.0, DUAL_STAGE_NODES)
        except DeadlineReached:
            return -math.inf, math.inf, base, False
        finally:
            counter[0] += eng.nodes
        # the component's lower bound is its best less the prune tolerance where it closed
        # (nodes within it of the best were pruned, so the minimum may be that lower)
        return eng.totals()[1], c.best, base | sum(1 << pos[d] for d in _ones(c.best_set)), stopped == "proven"

    return solve


def _marginal(oracle, full_h):
    """marginal(h, b): the rise of f_h when slot b alone is withheld from full sharing."""
    return lambda h, b: oracle.get(h, full_h[h] & ~(1 << b)) - oracle.get(h, full_h[h])


def _windows(variables, oracle, full_h, size, deadline=None):
    """The window dual's variables (:class:`.lagrangian.Window`), their supports chosen by
    each slot's marginal value at full sharing (one stage value per later slot; may raise
    DeadlineReached)."""
    later = [(h, full_h[h] & ~(1 << b)) for v in variables for h, b in zip(v.stages[1:], v.bits[1:])]
    oracle.ensure(sorted(set(later)), deadline)
    sup = lag.support([v.stages for v in variables], [v.bits for v in variables], _marginal(oracle, full_h), size)
    return [lag.Window(v.price, v.stages, v.bits, m) for v, m in zip(variables, sup)]


def _run_dual(variables, oracle, full_h, H, const, tol, batch_nodes, upper, deadline, target, *, split=None,
              support_size=lag.SUPPORT_SIZE, max_iterations=lag.MAX_ITERATIONS, on_sets=None, progress=None):
    """The window dual (docs/bounded.md): the ascent from ``split`` (default: the own-time
    one), and each time it stops short of ``upper() - target``, the support grown where the
    relaxation is inconsistent and the ascent resumed from the best split, while the
    iterations (at most ``max_iterations`` in all) and the deadline last, and until the
    ascent stalls by ``progress`` (:func:`.lagrangian.ascend`; then the dual tree gets the
    time).  Returns
    (:class:`.lagrangian.DualResult` with the iterations summed, nodes expanded); raises
    DeadlineReached if the supports' stage values do not fit before the deadline."""
    counter = [0]
    solver = _stage_solver(oracle, full_h, tol, batch_nodes, counter)
    windows = _windows(variables, oracle, full_h, support_size, deadline)
    if split is not None:
        windows = [w._replace(support=w.support | (x > 0)) for w, x in zip(windows, split)]
    dual = lag.DualResult(-math.inf, split, 0, 0)
    while dual.iterations < max_iterations:
        got = lag.ascend(windows, H, const, solver, upper, deadline, target, max_iterations - dual.iterations,
                         on_sets, split=dual.split, progress=progress)
        dual = (got if got.bound > dual.bound else dual)._replace(iterations=dual.iterations + got.iterations,
                                                                  stalled=got.stalled)
        if (got.sets is None or got.stalled or dual.bound >= upper() - target
                or (deadline is not None and time.perf_counter() > deadline)):
            break
        wider = lag.grow(windows, got.sets, _marginal(oracle, full_h), lag.GROW_SIZE)
        if all((a.support == b.support).all() for a, b in zip(wider, windows)):
            break
        windows = wider
    return dual, counter[0]


def _own_time_choices(variables, sets):
    """The variables (indices) whose own-time slot the stages' minimisers ``sets`` share."""
    return {j for j, v in enumerate(variables) if sets[v.stages[0]] >> v.bits[0] & 1}


def _run_branch(variables, oracle, full_h, H, const, tol, batch_nodes, upper, deadline, target, dual, on_schedule):
    """The dual tree (:func:`.lagrangian.branch`) at the window dual's best split; each node's
    own-time choices (with its shared observations) go to ``on_schedule``.  Returns
    (:class:`.lagrangian.BranchResult`, stage-search nodes expanded)."""
    counter = [0]
    solver = _stage_solver(oracle, full_h, tol, batch_nodes, counter)
    windows = [lag.Window(v.price, v.stages, v.bits, (np.asarray(x) > 0) | (np.arange(len(x)) == 0))
               for v, x in zip(variables, dual.split)]

    def on_node(IN, OUT, sets, bound):
        on_schedule(set(IN) | (_own_time_choices(variables, sets) - OUT))

    def values(items):
        try:
            oracle.ensure(items, deadline)
        except DeadlineReached:
            return None
        return [oracle.get(h, m) for h, m in items]

    got = lag.branch(windows, dual.split, H, const, solver, upper, values, deadline, target, on_node, root=dual.terms)
    return got, counter[0]


class WindowDual(NamedTuple):
    """The window dual's answer (:func:`window_dual`): its proven lower bound on the optimal
    total cost, the split reached ({(own-time option, 0-based stage): share}, shares > 0
    only), the subgradient iterations and the stage searches that stopped before proof at
    that split."""

    bound: float
    split: Dict[Tuple[int, int], float]
    iterations: int
    open_stages: int


def _split_dict(variables, split):
    return {(v.option, h): float(x) for v, lam in zip(variables, split) for h, x in zip(v.stages, lam) if x > 0}


def _given_split(variables, split):
    """Per variable, the shares over its window from {(option, stage): share}; raises
    ProblemError naming the first bad entry.  Shares summing above the price (by at most
    1e-9 relative) are scaled down to it (a sum at most the price keeps the bound valid)."""
    where = {(v.option, h): (j, r) for j, v in enumerate(variables) for r, h in enumerate(v.stages)}
    out = [np.zeros(len(v.stages)) for v in variables]
    for key, x in split.items():
        if key not in where:
            raise ProblemError(f"window_dual: split key {key!r} is not (own-time option, stage of its window)")
        if isinstance(x, bool) or not (isinstance(x, (int, float, np.floating, np.integer))
                                       and x >= 0 and math.isfinite(x)):
            raise ProblemError(f"window_dual: split share {key!r} = {x!r} is not a finite number >= 0")
        j, r = where[key]
        out[j][r] = float(x)
    for j, v in enumerate(variables):
        tot = float(out[j].sum())
        if abs(tot - v.price) > 1e-9 * max(v.price, 1e-300):
            raise ProblemError(f"window_dual: the shares of option {v.option} sum to {tot!r}, not its price {v.price!r}")
        if tot > v.price:
            out[j] *= v.price / tot
    return out


@entry
@x64
def window_dual(problem: Problem, info: Optional[InfoStructure] = None, *,
                split: Optional[Dict[Tuple[int, int], float]] = None, iterations: int = lag.MAX_ITERATIONS,
                support_size: int = lag.SUPPORT_SIZE, time_limit: Optional[float] = None,
                check: bool = True) -> WindowDual:
    """The window dual's lower bound on the optimal total cost, as :func:`bounded_search`
    computes it (docs/bounded.md).

    With ``split`` ({(own-time option, 0-based stage of its window): share >= 0}, each
    option's shares summing to its price; missing entries are 0) and ``iterations=1``, the
    bound L(split) itself; otherwise the ascent from ``split`` (default: every price at its
    own time, the own-time relaxation), its target the greedy schedule's cost, with the
    support (own time and the ``support_size`` slots per stage that matter most, and the
    given shares) grown each time it stops.  ``time_limit``: seconds for the ascent (the
    setup's stage values are computed first).

    Host-side (a search over stage values computed by the jitted stage oracle): not for use
    under ``jit``, ``grad`` or ``vmap``.

    Raises:
        ProblemError: a share negative or not finite, outside the option's window, or shares
            not summing to the option's price (relative 1e-9); with ``check``, the paper's
            conditions (as :func:`bounded_search`).
    """
    if check:
        require_conditions(problem)
    info = info or compile_structure(problem)
    const, oracle, variables, full_h, comps, order, no_share, full_share, tol, data = _setup(problem, info)
    start = None if split is None else _given_split(variables, split)
    deadline = None if time_limit is None else time.perf_counter() + time_limit
    engine = _Engine(comps, oracle, const, tol, 64)
    if iterations > 1:
        engine.greedy(deadline)
    res, _ = _run_dual(variables, oracle, full_h, info.horizon, const, tol, 64, lambda: engine.totals()[0],
                       deadline, tol * (1 + info.horizon), split=start, support_size=support_size,
                       max_iterations=iterations)
    return WindowDual(res.bound, _split_dict(variables, res.split), res.iterations, res.open_stages)


class NodeBound(NamedTuple):
    """One node of a component's search tree (:func:`node_bounds`): its component's stages
    (0-based), the own-time options it fixes shared and not shared, those left free, and
    its lower bound on alpha(shared options) + sum over those stages of f_h (const and the
    other components left out)."""

    stages: Tuple[int, ...]
    shared: Tuple[int, ...]
    unshared: Tuple[int, ...]
    free: Tuple[int, ...]
    bound: float


@entry
def node_bounds(problem: Problem, info: Optional[InfoStructure] = None, max_nodes: int = 4096,
                perspective: bool = False) -> List[NodeBound]:
    """Every node of the bounded search's trees, breadth first up to ``max_nodes`` per
    component, with the bound the search uses there (for tests against enumeration); with
    ``perspective``, the bound once the perspective values are in (what the search prunes
    with when it pops the node), without the parent's bound carried down."""
    info = info or compile_structure(problem)
    const, oracle, variables, full_h, comps, order, no_share, full_share, tol, data = _setup(problem, info)
    persp = _perspective_oracle(data, info, comps, True) if perspective else None
    engine = _Engine(comps, oracle, const, tol, 1, persp)
    engine.roots()
    out = []
    for c in comps:
        if not c.heap:
            continue
        level = [c.heap[0]]
        count = 0
        while level and count < max_nodes:
            oracle.ensure([(h, m) for node in level for h, m in zip(c.stages + c.stages, node[3] + node[4])])
            nxt = []
            for node in level:
                _, _, d, I, U, aI, chosen = node[:7]
                fI = [oracle.get(h, m) for h, m in zip(c.stages, I)]
                fU = [oracle.get(h, m) for h, m in zip(c.stages, U)]
                lb = c.bound(d, fI, fU, I, U, aI)
                if persp is not None and d < c.K and I != U:
                    persp.ensure([k for row in c.persp_keys(I, U) for k in row if k is not None])
                    lb = engine.persp_bound(c, (lb,) + tuple(node[1:7]))
                opt = [variables[j].option for j in c.option]
                out.append(NodeBound(tuple(c.stages), tuple(opt[k] for k in range(d) if chosen >> k & 1),
                                     tuple(opt[k] for k in range(d) if not chosen >> k & 1), tuple(opt[d:]), lb))
                count += 1
                if d == c.K:
                    continue
                nxt += [(None, None) + kid[:5] for kid in c.expand(d, I, U, aI, chosen)]
            level = nxt
    return out


@entry
@x64
def bounded_search(problem: Problem, *, time_limit: Optional[float] = DEFAULT_TIME_LIMIT, gap: float = 0.0,
                   info: Optional[InfoStructure] = None, check: bool = True, progress: Optional[bool] = None,
                   max_nodes: Optional[int] = None, batch_nodes: int = 64,
                   perspective: Optional[bool] = None) -> Tuple[SearchResult, BoundedStats]:
    """Best-first branch and bound over own-time schedules with certified bounds.

    Where observations stay private over several stages, the own-time relaxation is solved
    first and then raised by the window dual (docs/bounded.md): a Lagrangian split of each
    observation's price over the stages of its window, whose value is a proven lower bound
    (measured: within 1e-4 on single controller n = 4, delay 9 and turn-based n = 8, H = 24,
    where the tree alone stays near 1e-3), its iterations' schedules candidates, until 80 %
    of the limit or until its rise slows (:data:`DUAL_PROGRESS`); then the dual tree (branching on the observations the dual's stages
    disagree on, :func:`.lagrangian.branch`) until 95 %, and the tree search the rest.  Stops when
    optimality is proven (``proven_optimal``), when the relative gap (total - lower) / total is at most ``gap``,
    after ``time_limit`` seconds (None: no limit), or when ``max_nodes`` nodes are open
    (default: :data:`MAX_NODES`, fewer where a quarter of the memory budget holds fewer);
    the result always carries the best schedule found and a proven lower bound on the
    optimal total cost.

    Args:
        problem: a validated problem (any size: stage costs are computed a batch at a time).
        time_limit: seconds (compilation included), or None.
        gap: stop once the certified relative gap is at most this.
        info: the compiled structure, if the caller has it.
        check: check the paper's conditions first.
        progress: show a bar with the gap (default: on a terminal).
        max_nodes: the most open nodes (memory).
        batch_nodes: nodes whose stage costs are computed in one batch.
        perspective: use the perspective bound at every node (docs/bounded.md); None: in
            components of one stage with more than :data:`PERSPECTIVE_MIN_VARIABLES`
            variables, up to :data:`PERSPECTIVE_MAX_WORK`; False: never.

    Returns:
        (:class:`~jcco_jax.search.SearchResult` with ``lower_bound`` (the search's own,
        unclamped) and ``proven_optimal``, :class:`BoundedStats` with the node counts).

    Example:
        >>> import jcco_jax
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> r, stats = jcco_jax.bounded_search(p, time_limit=60)
        >>> r.proven_optimal, [int(b) for b in r.best_bits], round(r.best_total, 3)
        (True, [1, 0, 0, 1], 46.347)
    """
    from ..limits import memory_budget
    t0 = time.perf_counter()
    deadline = None if time_limit is None else t0 + time_limit
    if check:
        require_conditions(problem)
    info = info or compile_structure(problem)
    H = info.horizon
    # the branching order's gains take at most a quarter of the limit (at n = 300 they are
    # 600 stage values, about 8 s on this 2-core machine)
    const, oracle, variables, full_h, comps, order, no_share, full_share, tol, data = _setup(
        problem, info, None if deadline is None else t0 + 0.25 * time_limit)
    persp = _perspective_oracle(data, info, comps, perspective)
    S_max = max(len(c.stages) for c in comps)
    K_max = max(c.K for c in comps)
    per_node = 200 + 2 * (S_max * 40 + 56) + K_max / 8
    if max_nodes is None:
        max_nodes = int(min(MAX_NODES, memory_budget() / 4 / per_node))
    engine = _Engine(comps, oracle, const, tol, batch_nodes, persp)
    bar = _progress_bar(progress)

    floor, relax_nodes = -math.inf, 0
    overlap = any(len(v.stages) > 1 for v in variables)
    if overlap:
        # the own-time relaxation: stage h alone, its own-time observations as the variables,
        # the older slots shared free (docs/bounded.md); a proven lower bound and a candidate
        rcomps = []
        for h in range(H):
            vids = order([j for j, v in enumerate(variables) if v.stages[0] == h])
            own = 0
            for j in vids:
                own |= 1 << variables[j].bits[0]
            rcomps.append(_Component([h], [[(0, 1 << variables[j].bits[0])] for j in vids],
                                     [variables[j].price for j in vids], vids, base=[full_h[h] & ~own]))
        relax = _Engine(rcomps, oracle, const, tol, batch_nodes, persp)
        rdeadline = None if deadline is None else t0 + 0.25 * time_limit
        relax.greedy(rdeadline)
        relax.search(rdeadline, 0.0, max_nodes, bar)
        floor = relax.totals()[1]
        relax_nodes = relax.nodes
        # the relaxation's schedule, costed exactly
        engine.offer_schedule({j for c in rcomps for d, j in enumerate(c.option) if c.best_set >> d & 1}, deadline)
    # the greedy takes at most 30 % of what is left: the search's nodes tighten the bound
    engine.greedy(None if deadline is None else time.perf_counter() + 0.3 * max(0.0, deadline - time.perf_counter()))
    relax_floor, dual, dual_nodes = floor, lag.DualResult(-math.inf, [], 0, 0), 0
    branch_nodes, branch_bound = 0, -math.inf
    if overlap:
        # the window dual (docs/bounded.md) raises the floor, until DUAL_SHARE of the limit
        ddeadline = None if deadline is None else t0 + DUAL_SHARE * time_limit
        target = max(gap * abs(engine.totals()[0]), tol * (len(comps) + H))

        def show(label, lower):
            if bar is not None:
                ub = engine.totals()[0]
                bar.set_postfix_str(f"{label}, gap {(ub - lower) / abs(ub):.2e}")
                bar.update(0)

        if floor < engine.totals()[0] - target:
            def offer(sets, best):                        # each iteration's own-time choices, costed
                engine.offer_schedule(_own_time_choices(variables, sets), ddeadline)
                show("window dual", max(floor, best))
            try:
                dual, dual_nodes = _run_dual(variables, oracle, full_h, H, const, tol, batch_nodes,
                                             lambda: engine.totals()[0], ddeadline, target, on_sets=offer,
                                             progress=DUAL_PROGRESS)
            except DeadlineReached:
                pass
            floor = max(floor, dual.bound)
        if dual.iterations and floor < engine.totals()[0] - target:
            # the dual tree at the dual's split raises the floor until DUAL_TREE_SHARE of the
            # limit (the tree search gets the rest) or its node limit
            tdeadline = None if deadline is None else t0 + DUAL_TREE_SHARE * time_limit

            def offer_branch(shared):
                engine.offer_schedule(shared, tdeadline)
                show("dual tree", floor)
            # (every deadline inside is caught there: the tree returns its proven bound)
            tree, tree_nodes = _run_branch(variables, oracle, full_h, H, const, tol, batch_nodes,
                                           lambda: engine.totals()[0], tdeadline, target, dual, offer_branch)
            dual_nodes += tree_nodes
            branch_nodes, branch_bound = tree.nodes, tree.bound
            floor = max(floor, tree.bound)
    # the dual's stage values are each less their prune tolerance: H tol below the others
    stopped = engine.search(deadline, gap, max_nodes, bar, floor=floor, floor_slack=tol * H if dual.iterations else 0.0)
    if bar is not None:
        bar.close()

    ub, lo = engine.totals()
    lo = max(lo, floor)                   # raw: never clamped to ub (a bound above it would be a bug)
    # proven where its guaranteed bound meets the cost (docs/certificates.md): the one rule, as
    # the answers print it, whatever stopped the search
    proven = cert.proven(lo, ub)
    bits = np.zeros(info.n_options, dtype=int)
    for c in comps:
        for d in _ones(c.best_set):
            bits[variables[c.option[d]].option] = 1
    comm = float(bits @ info.layout.option_cost)
    control = ub - comm
    if not all(np.isfinite(v) for v in (ub, lo, no_share, full_share)):
        raise ProblemError("numerical failure: a stage cost is not finite (check the problem's scaling)")
    evaluated = schedule_count(info) if proven else engine.costed
    res = SearchResult(best_bits=bits, best_total=ub, best_control=control, no_sharing_control=no_share,
                       evaluated=evaluated, method=Method.BOUNDED, stopped=StopReason(stopped), control_costs=None, total_costs=None,
                       seconds=time.perf_counter() - t0, lower_bound=lo, proven_optimal=proven,
                       full_sharing_control=full_share)
    stats = BoundedStats(nodes=engine.nodes + relax_nodes + dual_nodes, stage_evaluations=oracle.evaluations,
                         components=len(comps), closed_components=sum(c.closed for c in comps), stopped=stopped,
                         relaxation_bound=relax_floor, perspective_bounds=0 if persp is None else persp.evaluations,
                         window_bound=dual.bound, dual_iterations=dual.iterations,
                         dual_tree_nodes=branch_nodes, dual_tree_bound=branch_bound)
    return res, stats


def _progress_bar(progress):
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return None
    from tqdm import tqdm
    return tqdm(total=None, desc="bounded search", file=sys.stderr, leave=False, bar_format="{desc}: {postfix} [{elapsed}]")
