"""One component's search state: its branching order, price splits, heap and incumbent.

Within a component, a node fixes the first d variables of the branching order (I shared,
O not shared) and leaves F free.  With the price alpha_j of each free variable split over
the stages of its window (lambda_{j,h} >= 0, sum_h lambda_{j,h} = alpha_j), every schedule
S = I + T, T in F, of the node costs at least

    alpha(I) + sum_h b_h,   b_h = f_h(I_h)                                    if F_h = {},
                            b_h = min(f_h(I_h), f_h(I_h + F_h) + min_{j in F_h} lambda_{j,h})  otherwise

(stage h either gets no free variable, and then costs f_h(I_h) exactly, or at least one,
and then costs at least f_h(I_h + F_h) by monotonicity and pays at least the cheapest price
share).  Two splits are used, the whole price at the own time and equal shares; the bound
is the larger (docs/bounded.md).

A node may also hold variables past its depth *fixed in* (their bits in ``chosen`` and their
slots in I): a restarted search's node that a bound pruned as "every schedule sharing v_r"
(:mod:`.restart`).  Such a variable is never branched on, and a schedule's rest leaves it out.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .node import Child, Masks, Node
from .settings import COVER_NODES
from .variables import ones

__all__ = ["Component"]


class Component:
    """A component: its stages (global, 0-based; local 0..S-1), its variables in branching
    order (``touch[d]``: the (local stage, slot bit) pairs of the d-th variable, ``price[d]``,
    ``option[d]``: its index among the search's variables), and ``base``: slot bits shared at
    every node (the own-time relaxation's free slots).  ``heap`` holds the open
    :class:`~.node.Node` s, ``best`` / ``best_set`` the incumbent's cost (less the constant)
    and chosen bits."""

    def __init__(self, stages, touch, price, option, base=None):
        self.stages = list(stages)
        self.touch, self.price, self.option = touch, price, option
        self.K = len(touch)
        self.base = tuple(base) if base is not None else (0,) * len(self.stages)
        self.full = self.masks((1 << self.K) - 1)
        self.minlam: List[np.ndarray] = []                        # per split: (S, K + 1) suffix minima
        self.shares: List[Dict[Tuple[int, int], float]] = []      # per split: (stage, bit) -> share
        self.add_split([[p if r == 0 else 0.0 for r in range(len(tl))] for tl, p in zip(touch, price)])
        if any(len(tl) > 1 for tl in touch):
            self.add_split([[p / len(tl)] * len(tl) for tl, p in zip(touch, price)])
        self.heap: List[Node] = []
        self.best = math.inf
        self.best_set = 0                       # bit d: the d-th variable shared
        self.closed = False
        self.cover: Optional[List[Node]] = None  # a list: the nodes the tree drops are kept (:meth:`drop`)

    def drop(self, node: Node) -> None:
        """A node the search leaves for good (pruned by its bound, or a leaf: its bound is its
        schedule's cost); kept where :attr:`cover` is a list (with the heap, the kept nodes
        contain every schedule of the component, :mod:`.restart`).  Past :data:`COVER_NODES`
        the list is dropped (None: no cover)."""
        if self.cover is not None:
            self.cover.append(node)
            if len(self.cover) > COVER_NODES:
                self.cover = None

    def add_split(self, shares: Sequence[Sequence[float]]) -> None:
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

    def persp_keys(self, I: Masks, U: Masks) -> list:
        """Per split, per local stage: the perspective oracle's key for the stage's free
        slots at their price shares (None where no slot is free or every share is 0)."""
        out = []
        for share_of in self.shares:
            row = []
            for s, h in enumerate(self.stages):
                free = U[s] & ~I[s]
                prices = tuple((b, share_of[(s, 1 << b)]) for b in ones(free))
                row.append((h, I[s], free, prices) if free and any(p > 0 for _, p in prices) else None)
            out.append(row)
        return out

    def masks(self, chosen: int) -> Masks:
        """The stage masks of the schedule sharing the variables ``chosen`` (bits)."""
        I = list(self.base)
        for d in ones(chosen):
            for s, bit in self.touch[d]:
                I[s] |= bit
        return tuple(I)

    def stage_bound(self, k: int, d: int, s: int, fI: float, fU: float, I: Masks, U: Masks) -> float:
        """b_h of stage s at depth d under split k (the monotonicity bound)."""
        return fI if I[s] == U[s] else min(fI, fU + self.minlam[k][s, d])

    def bound(self, d: int, fI, fU, I: Masks, U: Masks, alphaI: float, persp=None) -> float:
        """The node bound: per split, alpha(I) plus per stage the monotonicity bound b_h,
        or the perspective bound of the stage where ``persp`` (per split, per stage; -inf
        where none) has a larger one; the largest over the splits."""
        lb = -math.inf
        for k, tab in enumerate(self.minlam):          # the hot loop of the search: kept inline
            col = tab[:, d]
            tot = alphaI
            for s in range(len(fI)):
                if I[s] == U[s]:
                    tot += fI[s]
                else:
                    v = min(fI[s], fU[s] + col[s])
                    tot += v if persp is None else max(v, persp[k][s])
            lb = max(lb, tot)
        return lb

    def expand(self, node: Node, chain: int = 1, out=frozenset()) -> List[Child]:
        """The children of ``node``: for r = d .. d + width - 1, the node sharing v_r and none
        of v_d..v_{r-1}; then the node sharing none of v_d..v_{d+width-1}.  Their schedule
        sets partition the node's (width 1: the binary tree's two children; every child is a
        node of the binary tree).  The last child, the exclusion chain's, has width
        min(2 width, chain), the others 1.  ``out``: free variables (r >= d) none of whose
        schedules needs a look (each is pruned by a bound, docs/bounded.md "Bounds for the
        children"): every child leaves them out of its U, and none shares them."""
        d, I, U, width = node.depth, node.shared, node.upper, max(1, node.width)
        U = self._without(U, out)
        kids = []
        for r in range(d, min(d + width, self.K)):
            if r in out or node.chosen >> r & 1 or not all(U[s] & bit for s, bit in self.touch[r]):
                continue                         # left out here or by an ancestor (no child shares it), or fixed in
            I_in = list(I)
            for s, bit in self.touch[r]:
                I_in[s] |= bit
            kids.append(Child(r + 1, tuple(I_in), U, node.price + self.price[r], node.chosen | (1 << r), 1))
            U = self._without(U, (r,))
        kids.append(Child(min(d + width, self.K), I, U, node.price, node.chosen, min(2 * width, chain)))
        return kids

    def _without(self, U: Masks, rs) -> Masks:
        """U with the slots of the variables ``rs`` cleared."""
        U = list(U)
        for r in rs:
            for s, bit in self.touch[r]:
                U[s] &= ~bit
        return tuple(U)

    def rest(self, depth: int, U: Masks, chosen: int = 0) -> Tuple[int, float]:
        """(bits, price) of the variables from ``depth`` on that U still holds, less those
        ``chosen`` fixes in already (the schedule sharing every one of them is U's)."""
        bits, price = 0, 0.0
        for r in range(depth, self.K):
            if not chosen >> r & 1 and all(U[s] & bit for s, bit in self.touch[r]):
                bits |= 1 << r
                price += self.price[r]
        return bits, price

    def lower(self, tol: float = 0.0) -> float:
        """A proven lower bound on the component's least cost: nodes with a bound within
        ``tol`` of the best were pruned, so a component with variables is only known to be
        at least its best less ``tol`` (docs/certificates.md)."""
        floor = self.best - tol if self.K else self.best
        if self.closed or not self.heap:
            return floor
        return min(floor, self.heap[0].bound)

    def offer(self, value: float, chosen: int) -> None:
        """A schedule's exact cost (less the constant): the incumbent if it is lower."""
        if value < self.best:
            self.best, self.best_set = value, chosen

    def chosen_of(self, shared) -> int:
        """The bits of this component's variables that are in ``shared`` (variable indices)."""
        return sum(1 << d for d, j in enumerate(self.option) if j in shared)

    def root(self) -> Node:
        """The root node with an unknown bound (its bound is set by the tree)."""
        return Node(-math.inf, 0, 0, self.base, self.full, 0.0, 0)


def single_stage(h: int, bits: Sequence[int], prices: Sequence[float], option, base: int) -> Component:
    """A component of the one stage h whose variables are the slots ``bits`` at ``prices``,
    every slot of ``base`` shared at every node."""
    return Component([h], [[(0, 1 << b)] for b in bits], list(prices), option, base=[base])


def stage_order(oracle, h: int, base: int, bits: Sequence[int], deadline=None) -> List[int]:
    """The slots ``bits`` of a one-stage search at stage h (the slots ``base`` shared at every
    node) in branching order: the largest f(base) - f(base + b) + f(U - b) - f(U) first, U
    = base + every slot of ``bits`` (what sharing b alone gains plus what withholding b
    alone loses; ties by bit).  2 |bits| + 2 stage values (may raise DeadlineReached).  Any
    order is a valid search (docs/bounded.md, "Stage values of one-stage searches")."""
    U = base
    for b in bits:
        U |= 1 << b
    items = [(h, base), (h, U)] + [(h, base | 1 << b) for b in bits] + [(h, U & ~(1 << b)) for b in bits]
    oracle.ensure(items, deadline)
    f0, fU = oracle.get(h, base), oracle.get(h, U)
    score = {b: f0 - oracle.get(h, base | 1 << b) + oracle.get(h, U & ~(1 << b)) - fU for b in bits}
    return sorted(bits, key=lambda b: (-score[b], b))
