"""The window dual and the dual tree, wired to the stage oracle (docs/bounded.md).

Where observations stay private over several stages, a Lagrangian split of each
observation's price over the stages of its window gives a proven lower bound
(:mod:`..lagrangian`): each stage is minimised alone, by a one-stage search
(:func:`stage_solver`) over the priced slots with the rest of the stage shared free.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from ...errors import ProblemError
from .. import cutting_plane as cp
from .. import lagrangian as lag
from ..result import StopReason
from ..stage import DeadlineReached
from .clock import passed
from .component import Component, single_stage, stage_order
from .restart import Covers, restart
from .settings import DUAL_STAGE_NODES
from .setup import Setup
from .tree import Tree
from .variables import Variable, ones

__all__ = ["StageSolution", "stage_solver", "run_dual", "relaxation_value", "run_branch", "own_time_choices", "split_dict",
           "given_split", "WindowDual"]


class StageSolution(NamedTuple):
    """A one-stage minimisation: its proven lower bound, the best value found, the best
    set's bits (free slots included) and whether the search closed."""

    lower: float
    best: float
    bits: int
    closed: bool


class _Search(NamedTuple):
    """One stage search (:func:`stage_solver`): its tree and component, base slots, variables'
    slot bits in branching order, why it stopped and :attr:`.restart.Cover.fresh`."""

    tree: Tree
    comp: Component
    base: int
    order: List[int]
    stopped: StopReason
    fresh: int


def _exact_stage(s: Setup, h: int, base: int, deadline) -> StageSolution:
    """Stage h with no variable: its value at ``base`` (no bound where the deadline passes first)."""
    try:
        s.oracle.ensure([(h, base)], deadline)
    except DeadlineReached:
        return StageSolution(-math.inf, math.inf, base, False)
    return StageSolution(s.oracle.get(h, base), s.oracle.get(h, base), base, True)


def _stage_tree(s: Setup, persp, batch_nodes: int, h: int, prices, pos, base: int, ordered: bool, deadline):
    """The tree of a one-stage search of stage h over the slots ``pos`` (ordered here by
    :func:`.component.stage_order` where ``ordered``, else in this order; unpriced ones at
    price 0) with ``base`` shared, on the reduced problem's view, and that view (may raise
    DeadlineReached).  The component's ``option`` is the slots in branching order."""
    view = s.oracle.view({h: (base, sum(1 << b for b in pos))})
    pos = stage_order(view, h, base, pos, deadline) if ordered else list(pos)
    c = single_stage(h, pos, [prices.get(b, 0.0) for b in pos], pos, base)
    pv = None if persp is None else persp.restricted(
        [(h, s.oracle.reduced_record(h, base, sum(1 << b for b in pos), deadline))])
    return Tree([c], view, 0.0, s.tol, batch_nodes, pv), view


def stage_solver(s: Setup, batch_nodes: int, counter: List[int], max_nodes: int, persp=None, restarts: bool = True,
                 covers: Optional[Covers] = None):
    """The window dual's stage minimisation (:func:`.lagrangian.dual_value`, and the dual
    tree's, :func:`.lagrangian.branch`): ``solve(h, prices, warm, deadline, exclude=0)``
    searches stage h over the priced slots (``prices``: {slot bit: price}) with the rest of
    the stage shared free, started from the warm set, and returns a :class:`StageSolution`;
    its lower bound is the search's less the prune tolerance where it closed (a node within
    it of the best was pruned).  ``exclude``: slot bits never shared (the dual tree's
    excluded observations); ``counter[0]`` counts the nodes expanded; ``max_nodes``: open
    nodes at most (past it the search's proven bound is used); ``persp``: the perspective
    oracle the searches' nodes take their stage bounds from (None: monotonicity only);
    ``restarts``: a search whose priced slots are among its stage's last search's variables
    (the same slots excluded) starts from that search's cover, in its order, the slots no
    longer priced kept as variables at price 0 (:mod:`.restart`; False: every search from its
    root); ``covers``: the covers to start from and keep (default: new)."""
    tol = s.tol
    covers = Covers() if covers is None else covers

    def search(h, prices, warm, deadline, pos, base, last=None) -> Optional[_Search]:
        # stage h over the slots pos (in this order where ``last`` is given, else ordered
        # here) with ``base`` shared; from last's cover, or None where the restart is refused
        tree, view = _stage_tree(s, persp, batch_nodes, h, prices, pos, base, last is None, deadline)
        c, pos = tree.comps[0], tree.comps[0].option
        c.cover = [] if restarts else None
        w = sum(1 << d for d, b in enumerate(pos) if warm >> b & 1)
        c.offer(tree.value(c, w, deadline), w)
        if last is not None:
            if not restart(last, c, tol, tree.seq, most=max_nodes // 2):
                return None
            view.ensure([(h, m) for nd in c.heap for m in (nd.shared[0], nd.upper[0])], deadline)
        try:
            stopped = tree.search(deadline, 0.0, max_nodes)
        finally:
            counter[0] += tree.nodes
        return _Search(tree, c, base, pos, stopped, tree.nodes if last is None else last.fresh)

    def solve(h, prices, warm, deadline, exclude=0):
        if passed(deadline):
            return StageSolution(-math.inf, math.inf, 0, False)
        pos = sorted(prices)
        base = s.full_h[h] & ~exclude & ~sum(1 << b for b in pos)
        if not pos:                                      # no variable: exact (with exclusions, maybe new)
            return _exact_stage(s, h, base, deadline)
        last = covers.fitting(h, prices, exclude) if restarts else None
        try:
            got = None if last is None else search(h, prices, warm, deadline, list(last.order), last.base, last)
            got = search(h, prices, warm, deadline, pos, base) if got is None else got
        except DeadlineReached:
            return StageSolution(-math.inf, math.inf, base, False)
        c = got.comp
        if restarts:
            covers.keep(h, c, got.base, exclude, got.order, got.fresh)
        free = sum(1 << b for b in got.order if b not in prices)        # at price 0: shared free as well
        return StageSolution(got.tree.totals().lower, c.best, got.base | free | sum(1 << got.order[d] for d in ones(c.best_set)),
                             got.stopped is StopReason.PROVEN)

    return solve


def _marginal(s: Setup, deadline=None):
    """marginal(h, b): the rise of f_h when slot b alone is withheld from full sharing, for
    every later slot of every window (they rank the slots: the support, :func:`.lagrangian.
    support` and :func:`.lagrangian.grow`; no bound reads them).  Where Z_h is large they
    come from Sigma_h's precision (:meth:`..stage.StageOracle.estimates`, one small problem a
    slot), else one stage value a slot (may raise DeadlineReached)."""
    later: Dict[int, set] = {}
    for v in s.variables:
        for h, b in zip(v.stages[1:], v.bits[1:]):
            later.setdefault(h, set()).add(b)
    items = [(h, s.full_h[h] & ~(1 << b)) for h, bits in sorted(later.items()) for b in sorted(bits)]
    fast = s.oracle.estimates(items, deadline)
    s.oracle.ensure([it for it in items if it not in fast], deadline)

    def marginal(h, b):
        key = (h, s.full_h[h] & ~(1 << b))
        return (fast[key] if key in fast else s.oracle.get(*key)) - s.oracle.get(h, s.full_h[h])

    return marginal


def _windows(s: Setup, size: int, deadline=None):
    """The window dual's variables (:class:`.lagrangian.Window`), their supports chosen by
    each slot's marginal value at full sharing (:func:`_marginal`), and that marginal (may
    raise DeadlineReached)."""
    marginal = _marginal(s, deadline)
    sup = lag.support([v.stages for v in s.variables], [v.bits for v in s.variables], marginal, size)
    return [lag.Window(v.price, v.stages, v.bits, m) for v, m in zip(s.variables, sup)], marginal


class DualRun(NamedTuple):
    """The window dual's answer (:class:`.lagrangian.DualResult`, iterations summed), the
    stage-search nodes it expanded and its stage searches' last covers (:mod:`.restart`)."""

    dual: lag.DualResult
    nodes: int
    covers: Optional[Covers] = None


def run_dual(s: Setup, upper: Callable[[], float], deadline, target: float, *, batch_nodes: int = 64,
             split=None, support_size: int = lag.SUPPORT_SIZE, max_iterations: int = lag.MAX_ITERATIONS,
             stage_nodes: int = DUAL_STAGE_NODES, on_sets=None, progress=None,
             first: Optional[lag.NodeValue] = None, persp=None, bundle: bool = False,
             stall_grow: int = lag.STALL_GROW_SIZE, finish: Optional[float] = None) -> DualRun:
    """The window dual (docs/bounded.md): the ascent from ``split`` (default: the own-time
    one), and each time it stops short of ``upper() - target``, the support grown where the
    relaxation is inconsistent (by :data:`.lagrangian.GROW_SIZE` slots per stage, by
    ``stall_grow`` where the ascent stalled by ``progress``, :func:`.lagrangian.ascend`) and
    the ascent resumed from the best split, while the iterations (at most ``max_iterations``
    in all) and the deadline last, and until a growth adds no slot or, with ``stall_grow``
    0, the ascent stalls (then the dual tree gets the time).  ``first``: L at the own-time
    split (the own-time relaxation's per-stage proven bounds and minimisers,
    :func:`relaxation_value`), taken as the first iteration where
    ``split`` is None; ``persp``: the stage searches' perspective oracle (:func:`stage_solver`);
    ``bundle``: the bundle step (:mod:`..cutting_plane`, one model kept across supports; the
    support grows from the best split's minimisers), else Polyak steps (from the last
    iteration's); ``finish``: how long an iteration started before the deadline may run
    (:func:`.lagrangian.ascend`).  Raises DeadlineReached if the supports' stage values do
    not fit before the deadline."""
    counter = [0]
    covers = Covers()
    solver = stage_solver(s, batch_nodes, counter, stage_nodes, persp, covers=covers)
    windows, marginal = _windows(s, support_size, deadline)
    if split is not None:
        windows = [w._replace(support=w.support | (x > 0)) for w, x in zip(windows, split)]
    planes = cp.Planes(windows, len(s.full_h), s.const) if bundle else None
    dual = lag.DualResult(-math.inf, split, 0, 0)
    while dual.iterations < max_iterations:
        got = lag.ascend(windows, len(s.full_h), s.const, solver, upper, deadline, target,
                         max_iterations - dual.iterations, on_sets, split=dual.split, progress=progress,
                         first=first if split is None and not dual.iterations else None, planes=planes,
                         finish=finish, last=dual.seconds)
        dual = (got if got.bound > dual.bound else dual)._replace(iterations=dual.iterations + got.iterations,
                                                                  stalled=got.stalled, seconds=got.seconds)
        ended = got.stalled and not stall_grow
        if got.sets is None or ended or dual.bound >= upper() - target or passed(deadline):
            break
        sets = dual.terms[1] if bundle and dual.terms is not None else got.sets
        wider = lag.grow(windows, sets, marginal, stall_grow if got.stalled else lag.GROW_SIZE)
        if all((a.support == b.support).all() for a, b in zip(wider, windows)):
            break
        windows = wider
        if planes is not None:
            planes.widen(windows)
    return DualRun(dual, counter[0], covers)


def relaxation_value(s: Setup, comps, tol: float) -> lag.NodeValue:
    """The own-time relaxation's searches (``comps``: one single-stage component per stage,
    stage h's own-time observations its variables, the rest of stage h shared free) as the
    window dual's value at the own-time split: per stage, the search's proven lower bound
    (its incumbent less ``tol`` once closed), its best set's bits (free slots included) and
    its best value (the bundle step's cut).
    Each term bounds that stage's g_h there (docs/bounded.md, "The window dual": a slot
    priced 0 and a slot shared free give the same minimum)."""
    terms, sets, open_ = [], [], 0
    for h, c in enumerate(comps):
        assert c.stages == [h]
        terms.append(c.lower(tol))
        sets.append(c.masks(c.best_set)[0])
        open_ += not c.closed
    return lag.NodeValue(s.const + sum(terms), terms, sets, open_, [c.best for c in comps])


def own_time_choices(vs: List[Variable], sets) -> set:
    """The variables (indices) whose own-time slot the stages' minimisers ``sets`` share."""
    return {j for j, v in enumerate(vs) if sets[v.stages[0]] >> v.bits[0] & 1}


class BranchRun(NamedTuple):
    """The dual tree's answer (:class:`.lagrangian.BranchResult`) and the stage-search nodes
    it expanded."""

    tree: lag.BranchResult
    nodes: int


def run_branch(s: Setup, upper, deadline, target: float, dual: lag.DualResult, on_schedule, *,
               batch_nodes: int = 64, stage_nodes: int = DUAL_STAGE_NODES, max_nodes: Optional[int] = None,
               persp=None, covers: Optional[Covers] = None) -> BranchRun:
    """The dual tree (:func:`.lagrangian.branch`) at the window dual's best split; each node's
    own-time choices (with its shared observations) go to ``on_schedule``; ``persp``: the
    stage searches' perspective oracle (:func:`stage_solver`); ``covers``: stage searches'
    covers to restart from (the window dual's, :class:`DualRun`).  Every deadline inside is
    caught there: the tree returns its proven bound."""
    counter = [0]
    solver = stage_solver(s, batch_nodes, counter, stage_nodes, persp, covers=covers)
    windows = [lag.Window(v.price, v.stages, v.bits, (np.asarray(x) > 0) | (np.arange(len(x)) == 0))
               for v, x in zip(s.variables, dual.split)]

    def on_node(IN, OUT, sets, bound):
        on_schedule(set(IN) | (own_time_choices(s.variables, sets) - OUT))

    def values(items, stages=None):
        # only the branching estimates read these: the node's stage sets lie between its stage
        # searches' base and base + priced slots (reduced problems); a set off them that shares
        # nearly every slot is estimated from Sigma_h's precision (never a bound), and the
        # others are single flips of the node's minimisers (small problems near them)
        stages = stages or {}
        reduced = {h: (s.full_h[h] & ~ex & ~pr, pr) for h, (ex, pr, _) in stages.items()}
        inside = [(h, m) for h, m in items if h in reduced and m & reduced[h][0] == reduced[h][0]
                  and not m & ~(reduced[h][0] | reduced[h][1])]
        try:
            s.oracle.ensure(inside, deadline, reduced=reduced)
            rest = [it for it in items if it not in s.oracle.cache]
            est = s.oracle.estimates(rest, deadline)
            s.oracle.ensure([it for it in rest if it not in est], deadline,
                            near={h: center for h, (_, _, center) in stages.items()})
        except DeadlineReached:
            return None
        return [est[it] if it in est else s.oracle.get(*it) for it in items]

    extra = {} if max_nodes is None else {"max_nodes": max_nodes}
    got = lag.branch(windows, dual.split, len(s.full_h), s.const, solver, upper, values, deadline, target, on_node,
                     root=dual.terms, **extra)
    return BranchRun(got, counter[0])


class WindowDual(NamedTuple):
    """The window dual's answer (:func:`~jcco_jax.search.bounded.window_dual`): its proven
    lower bound on the optimal total cost, the split reached ({(own-time option, 0-based
    stage): share}, shares > 0 only), the subgradient iterations and the stage searches that
    stopped before proof at that split."""

    bound: float
    split: Dict[Tuple[int, int], float]
    iterations: int
    open_stages: int


def split_dict(vs: List[Variable], split) -> Dict[Tuple[int, int], float]:
    """A split (per variable, shares over its window) as {(option, stage): share > 0}."""
    return {(v.option, h): float(x) for v, lam in zip(vs, split) for h, x in zip(v.stages, lam) if x > 0}


def given_split(vs: List[Variable], split: Dict[Tuple[int, int], float]) -> List[np.ndarray]:
    """Per variable, the shares over its window from {(option, stage): share}; raises
    ProblemError naming the first bad entry.  Shares summing above the price (by at most
    1e-9 relative) are scaled down to it (a sum at most the price keeps the bound valid)."""
    where = {(v.option, h): (j, r) for j, v in enumerate(vs) for r, h in enumerate(v.stages)}
    out = [np.zeros(len(v.stages)) for v in vs]
    for key, x in split.items():
        if key not in where:
            raise ProblemError(f"window_dual: split key {key!r} is not (own-time option, stage of its window)")
        if isinstance(x, bool) or not (isinstance(x, (int, float, np.floating, np.integer))
                                       and x >= 0 and math.isfinite(x)):
            raise ProblemError(f"window_dual: split share {key!r} = {x!r} is not a finite number >= 0")
        j, r = where[key]
        out[j][r] = float(x)
    for j, v in enumerate(vs):
        tot = float(out[j].sum())
        if abs(tot - v.price) > 1e-9 * max(v.price, 1e-300):
            raise ProblemError(f"window_dual: the shares of option {v.option} sum to {tot!r}, not its price {v.price!r}")
        if tot > v.price:
            out[j] *= v.price / tot
    return out
