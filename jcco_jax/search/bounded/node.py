"""A node of a component's search tree, and a child before its bound is known.

A node fixes the first ``depth`` variables of its component's branching order (``chosen``:
bit d set where the d-th is shared) and leaves the rest free.  ``shared`` and ``upper`` are
its per-stage slot masks with no free variable shared and with every free variable shared
(I and U of docs/bounded.md); ``price`` is alpha(I).  Nodes sit on a heap ordered by
(bound, seq): ``seq`` is unique, so the comparison never reaches the other fields.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

__all__ = ["Masks", "Node", "Child"]

#: One slot mask per stage of a component (bit b: slot b of the stage is common).
Masks = Tuple[int, ...]


class Node(NamedTuple):
    """bound: its proven lower bound; seq: heap order among equal bounds; depth, chosen,
    shared, upper, price: the node (above); tight: its perspective bound is in; persp_keys:
    its parent's perspective keys (warm starts), or None; width: its exclusion chain;
    exact: a leaf costed exactly (its bound is its one schedule's cost; a search's cover,
    :mod:`.restart`, keeps such nodes)."""

    bound: float
    seq: int
    depth: int
    shared: Masks
    upper: Masks
    price: float
    chosen: int
    tight: bool = False
    persp_keys: Optional[list] = None
    width: int = 1
    exact: bool = False


class Child(NamedTuple):
    """A child of an expanded node, before its bound is computed (fields as :class:`Node`)."""

    depth: int
    shared: Masks
    upper: Masks
    price: float
    chosen: int
    width: int
