"""A one-stage search restarted from the last one's cover, at new prices (docs/bounded.md,
"Restarts of the stage searches").

The window dual and the dual tree search each stage again and again, at new prices over
the same slots.  A search that stops leaves a *cover*: the nodes it dropped (pruned by their
bound, or leaves, whose bound is their schedule's cost) and those still open; every schedule
of the stage lies in one of them.  A node's bound b bounds f(T) + p(T) over its schedules
T = I + T_F (I its fixed-in variables, T_F within its free ones F) at that search's prices p;
at prices p' over the same variables,

    f(T) + p'(T) = f(T) + p(T) + (p' - p)(I) + (p' - p)(T_F)
                >= b + (p' - p)(I) + sum over d in F of min(0, p'_d - p_d),

so the moved bounds are proven at p'.  The restart offers the leaves' costs (exact) as
incumbents, keeps the nodes its incumbent still prunes in its own cover, and pushes the
others on the heap, where their perspective bounds are computed afresh when popped.  Where
more nodes would reopen than :data:`RESTART_SHARE` times the nodes the last search from the
root expanded, or than half the search's node limit, the search starts from its root
instead (a cover reopened nearly whole costs more than the search it replaces; a heap filled
past the limit stops the search at once, with a weak bound).
"""

from __future__ import annotations

import heapq
import math
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .component import Component
from .node import Node
from .settings import COVER_NODES

__all__ = ["Cover", "Covers", "RESTART_SHARE", "restart"]

#: A restart reopens at most this multiple of the nodes its stage's last search from the
#: root expanded (a reopened node costs one perspective bound, an expanded one about two:
#: itself and its children); past it the search starts from its root (docs/bounded.md).
RESTART_SHARE = 2.0


class Cover(NamedTuple):
    """A one-stage search's cover: the base slots shared at every node, the slots excluded,
    the variables' slot bits in branching order, their prices (K,), the nodes (bounds
    proven at those prices) and the nodes expanded by the stage's last search from the root
    (restarts inherit it)."""

    base: int
    exclude: int
    order: Tuple[int, ...]
    prices: np.ndarray
    nodes: List[Node]
    fresh: int


class Covers:
    """The last cover of each stage's search, within :data:`COVER_NODES` nodes in all."""

    def __init__(self, limit: int = COVER_NODES):
        self.limit, self.by_stage, self.size = limit, {}, 0

    def fitting(self, h: int, prices: Dict[int, float], exclude: int) -> Optional[Cover]:
        """Stage h's cover where a search over ``prices`` ({slot bit: price}) with ``exclude``
        can restart from it: the same slots excluded and every priced slot among its
        variables (those now unpriced stay variables at price 0: a slot priced 0 and a slot
        shared free give the same minimum, docs/bounded.md "The window dual"); else None.
        (A slot of its base priced now could be appended to the order, free in every node,
        but the search would branch on it last: on turn-based n = 16, H = 48 the dual's
        second stage searches from the relaxation's covers took up to 5 times as long.)"""
        got = self.by_stage.get(h)
        if got is None or got.exclude != exclude or not set(prices) <= set(got.order):
            return None
        return got

    def keep(self, h: int, c: Component, base: int, exclude: int, order: Sequence[int], fresh: int) -> None:
        """Keep the cover of stage h's search ``c`` (its dropped nodes and its heap; ``fresh``:
        :attr:`Cover.fresh`), the oldest stages' covers dropped while the nodes pass the limit."""
        old = self.by_stage.pop(h, None)
        self.size -= 0 if old is None else len(old.nodes)
        if c.cover is None:                          # not kept whole: no cover
            return
        nodes = c.cover + list(c.heap)
        if len(nodes) > self.limit:
            return
        while self.by_stage and self.size + len(nodes) > self.limit:
            self.size -= len(self.by_stage.pop(next(iter(self.by_stage))).nodes)
        self.by_stage[h] = Cover(base, exclude, tuple(order), np.asarray(c.price, np.float64), nodes, fresh)
        self.size += len(nodes)


def _bits(values: Sequence[int], width: int) -> np.ndarray:
    """(len(values), width) bool: bit j of each non-negative integer."""
    nbytes = max(1, (width + 7) // 8)
    raw = np.frombuffer(b"".join(int(v).to_bytes(nbytes, "little") for v in values), np.uint8)
    return np.unpackbits(raw.reshape(len(values), nbytes), axis=1, bitorder="little")[:, :width].astype(bool)


def _moved(cover: Cover, prices: np.ndarray):
    """Per node of the cover: its bound moved to ``prices`` (K,) (above), the price of its
    fixed-in variables there, and whether it is a leaf costed exactly (:attr:`.node.Node.exact`:
    its moved bound is its schedule's cost)."""
    nodes, K = cover.nodes, len(cover.order)
    var = sum(1 << b for b in cover.order)                      # the base's slots may lie above
    fixed = _bits([nd.chosen for nd in nodes], K)
    upper = _bits([nd.upper[0] & var for nd in nodes], max(cover.order) + 1)[:, list(cover.order)]
    delta = prices - cover.prices
    bound = np.array([nd.bound for nd in nodes]) + fixed @ delta + (upper & ~fixed) @ np.minimum(delta, 0.0)
    leaf = np.array([nd.exact for nd in nodes], bool)      # not every node with I = U: a bound's prune may be one
    return bound, fixed @ prices, leaf


def restart(cover: Cover, c: Component, tol: float, seq, share: float = RESTART_SHARE, most: float = math.inf) -> bool:
    """Start the one-stage search ``c`` (over ``cover.order`` at its own prices, ``c.cover`` a
    list) from ``cover``: the leaves' costs offered as incumbents, the nodes then pruned (a
    bound at least ``c.best - tol``) kept in ``c.cover``, the others pushed on ``c.heap`` with
    their moved bounds (``seq``: the tree's counter); with none pushed the search is closed.
    Where more than ``share`` x ``cover.fresh`` nodes, or more than ``most`` (the search's
    room for open nodes), would reopen, only the leaves are offered and False is returned
    (the search then starts from its root)."""
    if not cover.nodes:
        return False
    bound, price, leaf = _moved(cover, np.asarray(c.price, np.float64))
    for i in np.flatnonzero(leaf):
        c.offer(float(bound[i]), cover.nodes[i].chosen)
    cut = c.best - tol
    if int(np.count_nonzero(~leaf & (bound < cut))) > min(share * cover.fresh, most):
        return False
    for nd, lb, p, is_leaf in zip(cover.nodes, bound.tolist(), price.tolist(), leaf.tolist()):
        moved = nd._replace(bound=lb, price=p, tight=False, persp_keys=None)
        if is_leaf or lb >= cut:
            c.cover.append(moved)
        else:
            heapq.heappush(c.heap, moved._replace(seq=next(seq)))
    c.closed = not c.heap
    return True
