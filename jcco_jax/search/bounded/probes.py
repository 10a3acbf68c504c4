"""Parts of the bounded search called on their own: the window dual's bound and the trees'
node bounds (for users who want the bound alone, and for the tests)."""

from __future__ import annotations

from typing import Dict, List, NamedTuple, Optional, Tuple

from ..._numerics import x64
from ...prepared import prepared
from ...problem import Problem
from ...programs import entry
from ...structure import InfoStructure
from .. import lagrangian as lag
from .clock import Clock
from .dual import WindowDual, given_split, run_dual, split_dict
from .settings import Settings
from .setup import perspective_oracle, setup, stage_perspective_oracle
from .tree import Tree

__all__ = ["window_dual", "NodeBound", "node_bounds"]


@entry
@x64
def window_dual(problem: Problem, info: Optional[InfoStructure] = None, *,
                split: Optional[Dict[Tuple[int, int], float]] = None, iterations: int = lag.MAX_ITERATIONS,
                support_size: int = lag.SUPPORT_SIZE, time_limit: Optional[float] = None,
                check: bool = True, settings: Settings = Settings(),
                perspective: Optional[bool] = None) -> WindowDual:
    """The window dual's lower bound on the optimal total cost, as
    :func:`~jcco_jax.search.bounded.bounded_search` computes it (docs/bounded.md).

    With ``split`` ({(own-time option, 0-based stage of its window): share >= 0}, each
    option's shares summing to its price; missing entries are 0) and ``iterations=1``, the
    bound L(split) itself; otherwise the ascent from ``split`` (default: every price at its
    own time, the own-time relaxation), its target the greedy schedule's cost, with the
    support (own time and the ``support_size`` slots per stage that matter most, and the
    given shares) grown each time it stops.  ``time_limit``: seconds for the ascent (the
    setup's stage values are computed first); ``settings.dual_stage_nodes``: the stage
    searches' node limit, ``settings.dual_bundle`` its step; ``perspective``:
    the stage searches' perspective bound (None: by
    :func:`~jcco_jax.search.bounded.bounded_search`'s rule, True: on, False: off).

    Host-side (a search over stage values computed by the jitted stage oracle): not for use
    under ``jit``, ``grad`` or ``vmap``.

    Raises:
        ProblemError: a share negative or not finite, outside the option's window, or shares
            not summing to the option's price (relative 1e-9); with ``check``, the paper's
            conditions (as :func:`~jcco_jax.search.bounded.bounded_search`); a
            :class:`Settings` field out of its range (named).
    """
    settings = settings.checked()
    c = prepared(problem, check=check, info=info)
    s = setup(c)
    start = None if split is None else given_split(s.variables, split)
    deadline = Clock.started(time_limit).deadline
    tree = Tree(s.comps, s.oracle, s.const, s.tol, 64)
    if iterations > 1:
        tree.greedy(deadline)
    run = run_dual(s, lambda: tree.totals().upper, deadline, s.tol * (1 + c.info.horizon), split=start,
                   support_size=support_size, max_iterations=iterations, stage_nodes=settings.dual_stage_nodes,
                   persp=stage_perspective_oracle(s, c.info, perspective), bundle=settings.dual_bundle)
    return WindowDual(run.dual.bound, split_dict(s.variables, run.dual.split), run.dual.iterations,
                      run.dual.open_stages)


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
    c = prepared(problem, check=False, info=info)
    s = setup(c)
    persp = perspective_oracle(s.data, c.info, s.comps, True, s.structured) if perspective else None
    tree = Tree(s.comps, s.oracle, s.const, s.tol, 1, persp)
    tree.roots()
    out = []
    for comp in s.comps:
        if comp.heap:
            out += _component_nodes(tree, s.variables, comp, max_nodes)
    return out


def _component_nodes(tree: Tree, variables, comp, max_nodes: int) -> List[NodeBound]:
    """One component's nodes, breadth first from its root, with their bounds."""
    oracle, persp = tree.oracle, tree.persp
    opt = [variables[j].option for j in comp.option]
    level, out = [comp.heap[0]], []
    while level and len(out) < max_nodes:
        oracle.ensure([(h, m) for node in level for h, m in zip(comp.stages + comp.stages, node.shared + node.upper)])
        nxt = []
        for node in level:
            d, I, U = node.depth, node.shared, node.upper
            fI, fU = tree.stage_values(comp, I), tree.stage_values(comp, U)
            lb = comp.bound(d, fI, fU, I, U, node.price)
            if persp is not None and d < comp.K and I != U:
                persp.ensure([k for row in comp.persp_keys(I, U) for k in row if k is not None])
                lb = tree.persp_bound(comp, node._replace(bound=lb))
            out.append(NodeBound(tuple(comp.stages), tuple(opt[k] for k in range(d) if node.chosen >> k & 1),
                                 tuple(opt[k] for k in range(d) if not node.chosen >> k & 1), tuple(opt[d:]), lb))
            if d < comp.K:
                nxt += [node._replace(depth=k.depth, shared=k.shared, upper=k.upper, price=k.price, chosen=k.chosen,
                                      width=1) for k in comp.expand(node._replace(width=1))]
        level = nxt
    return out
