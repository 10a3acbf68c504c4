"""Greedy incumbents and best-first branch and bound over components sharing one stage oracle.

Nodes are expanded best-first, their stage values computed in batches by the jitted stage
oracle (:mod:`..stage`).  With the perspective bound (:mod:`..perspective`), a popped node
gets its perspective bound first (one batch for all popped nodes) and goes back on the heap
with it; a node reached by excluding is expanded along an *exclusion chain*
(:meth:`.component.Component.expand`) so that the bounds of a long chain are computed in
batches rather than one level at a time.  The time limit is kept by the oracle's deadline
(:class:`..stage.DeadlineReached`): popped nodes go back on the heap, so the bound stays
proven wherever the search stops.
"""

from __future__ import annotations

import heapq
import itertools
import math
from typing import List, NamedTuple, Optional

from ..result import StopReason
from ..stage import DeadlineReached
from .clock import now
from .component import Component
from .node import Node
from .settings import CHAIN_MAX
from .variables import ones

__all__ = ["Tree", "Totals"]


class Totals(NamedTuple):
    """The best schedule's total cost and the proven lower bound on the optimal total."""

    upper: float
    lower: float


class _Popped(NamedTuple):
    comp: Component
    node: Node


class _Flip(NamedTuple):
    """A single flip of a component's greedy state: the variable, the masks before and
    after, and the stage values it needs."""

    comp: Component
    var: int
    before: tuple
    after: list
    needs: list


class _Tightening(NamedTuple):
    """A popped node waiting for its perspective bound, with its keys and stage values."""

    comp: Component
    node: Node
    keys: list
    fI: List[float]
    fU: List[float]


class Tree:
    """The components' search: ``const`` is added to every total, ``tol`` is the prune
    tolerance, ``batch`` the nodes expanded per oracle batch, ``persp`` a perspective oracle
    (None: the monotonicity bound only), ``chain`` the longest exclusion chain."""

    def __init__(self, comps: List[Component], oracle, const: float, tol: float, batch_nodes: int, persp=None,
                 chain: Optional[int] = None):
        self.comps, self.oracle, self.persp = comps, oracle, persp
        self.const, self.tol, self.batch = const, tol, batch_nodes
        self.chain = max(1, int(chain if chain is not None else (CHAIN_MAX if persp is not None else 1)))
        self.nodes = 0
        self.costed = 0
        self.seq = itertools.count()
        for c in comps:
            if not c.K:
                c.best = sum(oracle.get(h, b) for h, b in zip(c.stages, c.base))
                c.closed = True

    # ------------------------------------------------------------------ values and incumbents

    def stage_values(self, c: Component, masks) -> List[float]:
        """f_h of each of the component's stages at ``masks`` (all in the oracle's memo)."""
        return [self.oracle.get(h, m) for h, m in zip(c.stages, masks)]

    def value(self, c: Component, chosen: int, deadline=None) -> float:
        """J - const of the component's schedule ``chosen`` (may raise DeadlineReached)."""
        I = c.masks(chosen)
        self.oracle.ensure(list(zip(c.stages, I)), deadline)
        return sum(c.price[d] for d in ones(chosen)) + sum(self.stage_values(c, I))

    def offer_schedule(self, shared, deadline=None) -> None:
        """Offer each component its part of the schedule sharing the variables ``shared``
        (indices into the variables), costed exactly, until the deadline."""
        for c in self.comps:
            if c.K:
                chosen = c.chosen_of(shared)
                try:
                    c.offer(self.value(c, chosen, deadline), chosen)
                except DeadlineReached:
                    return
                self.costed += 1

    def totals(self) -> Totals:
        return Totals(self.const + sum(c.best for c in self.comps),
                      self.const + sum(c.lower(self.tol) for c in self.comps))

    def shared_variables(self) -> set:
        """The variables (indices) the incumbent shares."""
        return {c.option[d] for c in self.comps for d in ones(c.best_set)}

    # ------------------------------------------------------------------ the greedy incumbent

    def greedy(self, deadline, from_best: bool = False) -> None:
        """Steepest single flips (add or drop) from no sharing (``from_best``: from each
        component's incumbent, where it has one), all components at once; flips whose windows
        are disjoint are taken in the same round (their changes add)."""
        state = {id(c): c.best_set if from_best and math.isfinite(c.best) else 0 for c in self.comps}
        active = [c for c in self.comps if c.K]
        while active and (deadline is None or now() < deadline):
            moves = self._flips(active, state)
            centers = {h: I for m in moves for h, I in zip(m.comp.stages, m.before)}
            try:                                   # each flip's sets are near its stage's center
                self.oracle.ensure([it for m in moves for it in m.needs], deadline, near=centers)
            except DeadlineReached:
                break
            self.costed += len(moves)
            active = self._take_flips(active, state, moves)
        for c in self.comps:
            if c.K and self.oracle.known(zip(c.stages, c.masks(state[id(c)]))):
                c.offer(self.value(c, state[id(c)]), state[id(c)])

    def _flips(self, active, state):
        """Every single flip of every active component (:class:`_Flip`)."""
        moves = []
        for c in active:
            I = c.masks(state[id(c)])
            for d in range(c.K):
                newI = list(I)
                for s, bit in c.touch[d]:
                    newI[s] ^= bit
                touched = [(c.stages[s], newI[s]) for s, _ in c.touch[d]] + [(c.stages[s], I[s]) for s, _ in c.touch[d]]
                moves.append(_Flip(c, d, I, newI, touched))
        return moves

    def _take_flips(self, active, state, moves):
        """Apply each component's improving flips with disjoint windows, steepest first;
        returns the components that moved."""
        eps = 1e-2 * self.tol                  # a flip improves by more than rounding (scale-free)
        improving = {}
        for m in moves:
            c, d, I, newI = m.comp, m.var, m.before, m.after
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
        return still

    # ------------------------------------------------------------------ nodes and bounds

    def roots(self, deadline=None) -> None:
        """Push each open component's root node (two values per stage, computed even past
        the deadline, in sizes already compiled), with its two schedules as incumbents."""
        starts = [c for c in self.comps if c.K and not c.heap and not c.closed]
        self.oracle.ensure([it for c in starts for it in zip(c.stages + c.stages, c.base + c.full)], deadline,
                           strict=False)
        for c in starts:
            fI, fU = self.stage_values(c, c.base), self.stage_values(c, c.full)
            c.offer(sum(fI), 0)
            c.offer(sum(c.price) + sum(fU), (1 << c.K) - 1)
            self.costed += 2
            root = c.root()
            heapq.heappush(c.heap, root._replace(bound=c.bound(0, fI, fU, c.base, c.full, 0.0), seq=next(self.seq)))

    def persp_bound(self, c: Component, node: Node, keys=None, fI=None, fU=None) -> float:
        """The node's bound with the perspective values (all in the oracle's memo); keys and
        the stage values may be passed where the caller has them."""
        keys = c.persp_keys(node.shared, node.upper) if keys is None else keys
        if fI is None:
            fI, fU = self.stage_values(c, node.shared), self.stage_values(c, node.upper)
        vals = [[-math.inf if k is None else self.persp.get(k) for k in row] for row in keys]
        return max(node.bound, c.bound(node.depth, fI, fU, node.shared, node.upper, node.price, vals))

    def tighten(self, popped: List[_Popped], deadline) -> List[_Popped]:
        """Lazy perspective bounds: popped nodes not yet tightened get theirs (one batch);
        each goes back on its heap with the larger bound, or is pruned.  Returns the popped
        nodes that were already tight (to expand now).  May raise DeadlineReached."""
        if self.persp is None:
            return popped
        need, ready = [], []
        for p in popped:
            nd = p.node
            (ready if nd.tight or nd.depth >= p.comp.K or nd.shared == nd.upper else need).append(p)
        if not need:
            return popped
        keys, goals, parents, work = [], {}, {}, []
        for c, nd in need:
            fI, fU = self.stage_values(c, nd.shared), self.stage_values(c, nd.upper)
            nkeys = c.persp_keys(nd.shared, nd.upper)
            work.append(_Tightening(c, nd, nkeys, fI, fU))
            self._goals(c, nd, nkeys, fI, fU, keys, goals, parents)
        self.persp.ensure(keys, deadline, goals, parents)
        for w in work:
            lb = self.persp_bound(w.comp, w.node, w.keys, w.fI, w.fU)
            if lb < w.comp.best - self.tol:
                heapq.heappush(w.comp.heap, w.node._replace(bound=lb, tight=True))
            else:
                w.comp.drop(w.node._replace(bound=lb, tight=True))
        return ready

    def _goals(self, c, nd, nkeys, fI, fU, keys, goals, parents) -> None:
        """Each perspective key of a node, with its goal (the stage value that prunes the node
        given the others' monotone values; for one stage also the floor below which it cannot
        be pruned) and its parent's key (a warm start)."""
        for k, row in enumerate(nkeys):
            mono = [c.stage_bound(k, nd.depth, s, fI[s], fU[s], nd.shared, nd.upper) for s in range(len(fI))]
            for s, key in enumerate(row):
                if key is None:
                    continue
                target = c.best - self.tol - nd.price - (sum(mono) - mono[s])
                floor = target if len(c.stages) == 1 else -math.inf
                keys.append(key)
                goals[key] = (target, floor)
                if nd.persp_keys is not None and nd.persp_keys[k][s] is not None:
                    parents[key] = nd.persp_keys[k][s]

    # ------------------------------------------------------------------ the search

    def search(self, deadline, gap: float, max_nodes: int, show=None, floor: float = -math.inf,
               floor_slack: float = 0.0) -> StopReason:
        """Best first until every component is closed (``PROVEN``), the gap (with ``floor``,
        another proven lower bound on the total, ``floor_slack`` below what its own
        tolerances allow) is at most ``gap``, the deadline, or the node limit; returns why it
        stopped.  ``show(upper, lower, nodes)`` is called at most every 0.2 s."""
        self.roots(deadline)
        last_show = -math.inf
        while True:
            open_comps = self._close_pruned()
            ub, lo = self.totals()
            lo = max(lo, floor)
            t = now()
            if show is not None and t - last_show > 0.2:
                show(ub, lo, self.nodes)
                last_show = t
            stop = self._stop(open_comps, ub, lo, floor, floor_slack, gap, deadline, t, max_nodes)
            if stop is not None:
                return stop
            popped = self._pop(open_comps)
            try:
                popped = self.tighten(popped, deadline)
                self._expand(popped, deadline)
            except DeadlineReached:                    # the popped nodes go back: the bound stays proven
                for c, node in popped:
                    heapq.heappush(c.heap, node)
                return StopReason.TIME_LIMIT

    def _close_pruned(self) -> List[Component]:
        """Drop the nodes the incumbents prune; returns the components still open."""
        open_comps = []
        for c in self.comps:
            while c.heap and c.heap[0].bound >= c.best - self.tol:
                c.drop(heapq.heappop(c.heap))
            if not c.heap:
                c.closed = True
            if not c.closed:
                open_comps.append(c)
        return open_comps

    def _stop(self, open_comps, ub, lo, floor, floor_slack, gap, deadline, t, max_nodes) -> Optional[StopReason]:
        slack = self.tol * len(self.comps)
        if not open_comps or ub - lo <= slack or ub - floor <= slack + floor_slack:
            return StopReason.PROVEN
        if gap > 0 and (ub - lo) <= gap * abs(ub):
            return StopReason.GAP
        if deadline is not None and t > deadline:
            return StopReason.TIME_LIMIT
        if sum(len(c.heap) for c in self.comps) > max_nodes:
            return StopReason.NODE_LIMIT
        return None

    def _pop(self, open_comps: List[Component]) -> List[_Popped]:
        """Up to ``batch`` nodes, shared over the open components, widest gap first."""
        open_comps.sort(key=lambda c: c.lower(self.tol) - c.best)
        per = max(1, self.batch // len(open_comps))
        popped = []
        for c in open_comps:
            for _ in range(per):
                if not c.heap:
                    break
                node = heapq.heappop(c.heap)
                if node.bound < c.best - self.tol:
                    popped.append(_Popped(c, node))
                else:
                    c.drop(node)
            if len(popped) >= self.batch:
                break
        return popped

    def _shared_bounds(self, c: Component, node: Node, pk) -> dict:
        """{r: a proven lower bound on the node's schedules that share v_r} for the variables
        of one stage that the node leaves free, from the node's perspective bounds (their
        relaxation with v_r's s_b fixed to 1, docs/bounded.md "Bounds for the children"):
        per price split k, the node's total with stage s's term replaced by that bound, less
        v_r's price share there plus its whole price."""
        fI, fU = self.stage_values(c, node.shared), self.stage_values(c, node.upper)
        d, I, U = node.depth, node.shared, node.upper
        out = {}
        for k, row in enumerate(pk):
            terms = []
            for s in range(len(fI)):
                t = c.stage_bound(k, d, s, fI[s], fU[s], I, U)
                if row[s] is not None and I[s] != U[s]:
                    t = max(t, self.persp.get(row[s]))
                terms.append(t)
            total = node.price + sum(terms)
            for r in range(d, c.K):
                if len(c.touch[r]) != 1 or row[c.touch[r][0][0]] is None or node.chosen >> r & 1:
                    continue
                s, bit = c.touch[r][0]
                share = c.shares[k].get((s, bit), 0.0)
                v = total - terms[s] + self.persp.shared_bound(row[s], bit.bit_length() - 1) + c.price[r] - share
                if v == v:                                  # a NaN (inf - inf) is no bound
                    out[r] = max(out.get(r, -math.inf), v)
        return out

    def _expand(self, popped: List[_Popped], deadline) -> None:
        """Expand the popped nodes: their children's stage values in one batch (may raise
        DeadlineReached, with nothing changed), both schedules of each child offered as
        incumbents, and each child that may hold a better schedule pushed with its bound."""
        children, req, pruned = [], [], []
        for c, node in popped:
            pk = c.persp_keys(node.shared, node.upper) if self.persp is not None else None
            inb = self._shared_bounds(c, node, pk) if pk is not None and node.tight else {}
            out = frozenset(r for r, v in inb.items() if v >= c.best - self.tol)    # pruned, each
            pruned += [(c, node, r, max(node.bound, inb[r])) for r in sorted(out)] if c.cover is not None else []
            for kid in c.expand(node, self.chain, out):
                children.append((c, kid, max(node.bound, inb.get(kid.depth - 1, -math.inf)
                                             if kid.chosen != node.chosen else node.bound), pk))
                req += [(c.stages[s], m) for s in range(len(c.stages)) for m in (kid.shared[s], kid.upper[s])
                        if m != node.shared[s] and m != node.upper[s]]
        self.oracle.ensure(req, deadline)
        self.nodes += len(popped)
        self.costed += 2 * len(children)
        for c, node, r, lb in pruned:                  # every schedule of the node sharing v_r: v_r fixed in
            I = c.masks(1 << r)
            c.drop(Node(lb, next(self.seq), node.depth, tuple(a | b for a, b in zip(node.shared, I)), node.upper,
                        node.price + c.price[r], node.chosen | 1 << r, False, None, node.width))
        get, tol, seq = self.oracle.get, self.tol, self.seq     # the search's innermost loop: locals
        for c, kid, parent_bound, pk in children:
            I, U, depth = kid.shared, kid.upper, kid.depth
            fI = [get(h, m) for h, m in zip(c.stages, I)]
            c.offer(kid.price + sum(fI), kid.chosen)
            if depth == c.K or I == U:
                if c.cover is not None:                # a leaf: its bound is its schedule's cost
                    c.drop(Node(kid.price + sum(fI), next(seq), depth, I, I, kid.price, kid.chosen, exact=True))
                continue
            fU = [get(h, m) for h, m in zip(c.stages, U)]
            rest, rest_price = c.rest(depth, U, kid.chosen)
            c.offer(kid.price + rest_price + sum(fU), kid.chosen | rest)
            lb = max(c.bound(depth, fI, fU, I, U, kid.price), parent_bound)   # a child's schedules are its parent's
            if lb < c.best - tol:
                heapq.heappush(c.heap, Node(lb, next(seq), depth, I, U, kid.price, kid.chosen, False, pk, kid.width))
            elif c.cover is not None:
                c.drop(Node(lb, next(seq), depth, I, U, kid.price, kid.chosen, False, None, kid.width))
