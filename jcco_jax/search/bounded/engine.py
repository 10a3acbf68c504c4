"""The bounded search's engine: it prepares the context, runs the phases from their table
with the clock, and turns the state into the answer (docs/bounded.md)."""

from __future__ import annotations

import math
from typing import List, NamedTuple, Optional, Tuple

import numpy as np

from ... import certificate as cert
from ..._numerics import x64
from ...errors import ProblemError
from ...prepared import Compiled, prepared
from ...problem import Problem
from ...programs import entry
from ...schedule import schedule_count
from ...structure import InfoStructure
from ..result import Method, SearchResult, StopReason
from .clock import Clock
from .phases import PHASES, Context, Phase, State
from .progress import Progress
from .settings import DEFAULT_TIME_LIMIT, MAX_NODES, Settings
from .setup import Setup, perspective_oracle, setup, stage_perspective_oracle
from .tree import Tree
from .variables import ones

__all__ = ["BoundedStats", "bounded_search", "run_phases"]


class BoundedStats(NamedTuple):
    """What a bounded search did: nodes expanded, stage values computed, components
    (closed = proven), why it stopped (:class:`~jcco_jax.search.result.StopReason`), the
    own-time relaxation's proven bound on the total (-inf where no window overlaps; its
    optimum when it was solved to proof), the number of perspective bounds computed (0 where
    they were not used), and the window dual's proven bound and its subgradient iterations,
    and the dual tree's nodes and proven bound (-inf and 0 where they did not run;
    docs/bounded.md)."""

    nodes: int
    stage_evaluations: int
    components: int
    closed_components: int
    stopped: StopReason
    relaxation_bound: float = -math.inf
    perspective_bounds: int = 0
    window_bound: float = -math.inf
    dual_iterations: int = 0
    dual_tree_nodes: int = 0
    dual_tree_bound: float = -math.inf


def run_phases(ctx: Context, clock: Clock, phases: List[Phase] = PHASES) -> State:
    """Run each phase that applies, in order, each with its share of the clock; returns the
    final state (the floors by phase name)."""
    for phase in phases:
        if not phase.applies(ctx):
            continue
        share = None if phase.share is None else getattr(ctx.settings, phase.share)
        pclock = clock if share is None else (clock.rest(share) if phase.of_rest else clock.share(share))
        ctx = ctx._replace(state=ctx.state.add(phase.name, phase.run(ctx, pclock)))
    return ctx.state


def _max_nodes(comps, max_nodes: Optional[int]) -> int:
    """The node limit: ``max_nodes``, or what a quarter of the memory budget holds."""
    from ...limits import memory_budget
    if max_nodes is not None:
        return max_nodes
    per_node = 200 + 2 * (max(len(c.stages) for c in comps) * 40 + 56) + max(c.K for c in comps) / 8
    return int(min(MAX_NODES, memory_budget() / 4 / per_node))


def _bits(s: Setup, n_options: int) -> np.ndarray:
    """The incumbent as a schedule (one bit per sharing option)."""
    bits = np.zeros(n_options, dtype=int)
    for c in s.comps:
        for d in ones(c.best_set):
            bits[s.variables[c.option[d]].option] = 1
    return bits


def _answer(c: Compiled, s: Setup, ctx: Context, state: State, clock: Clock) -> Tuple[SearchResult, BoundedStats]:
    ub, lo = ctx.tree.totals()
    lo = max(lo, state.floor)             # raw: never clamped to ub (a bound above it would be a bug)
    if not all(np.isfinite(v) for v in (ub, lo, s.no_share, s.full_share)):
        raise ProblemError("numerical failure: a stage cost is not finite (check the problem's scaling)")
    # proven where its guaranteed bound meets the cost (docs/certificates.md): the one rule, as
    # the answers print it, whatever stopped the search
    proven = cert.proven(lo, ub)
    bits = _bits(s, c.info.n_options)
    stopped = state.floors["tree search"].detail
    res = SearchResult(best_bits=bits, best_total=ub, best_control=ub - float(bits @ c.info.layout.option_cost),
                       no_sharing_control=s.no_share, evaluated=schedule_count(c.info) if proven else ctx.tree.costed,
                       method=Method.BOUNDED, control_costs=None, total_costs=None, seconds=clock.elapsed(),
                       lower_bound=lo, proven_optimal=proven, full_sharing_control=s.full_share, stopped=stopped)
    return res, _stats(s, ctx, state, stopped)


def _perspective_bounds(ctx: Context) -> int:
    """The perspective bounds computed: the main tree's oracle's and the one-stage searches'
    (counted once where they are one oracle)."""
    main, stage = ctx.persp, ctx.stage_persp
    return sum(p.evaluations for p in ([main] if main is not None else [])
               + ([stage] if stage is not None and stage is not main else []))


def _stats(s: Setup, ctx: Context, state: State, stopped: StopReason) -> BoundedStats:
    f = state.floors
    dual = f["window dual"].detail if "window dual" in f else None
    tree = f["dual tree"].detail if "dual tree" in f else None
    return BoundedStats(
        nodes=sum(x.nodes for x in f.values()), stage_evaluations=s.oracle.evaluations, components=len(s.comps),
        closed_components=sum(c.closed for c in s.comps), stopped=stopped,
        relaxation_bound=f["relaxation"].bound if "relaxation" in f else -math.inf,
        perspective_bounds=_perspective_bounds(ctx),
        window_bound=-math.inf if dual is None else dual.bound, dual_iterations=0 if dual is None else dual.iterations,
        dual_tree_nodes=0 if tree is None else tree.nodes, dual_tree_bound=-math.inf if tree is None else tree.bound)


@entry
@x64
def bounded_search(problem: Problem, *, time_limit: Optional[float] = DEFAULT_TIME_LIMIT, gap: float = 0.0,
                   info: Optional[InfoStructure] = None, check: bool = True, progress: Optional[bool] = None,
                   max_nodes: Optional[int] = None, batch_nodes: int = 64,
                   perspective: Optional[bool] = None,
                   settings: Settings = Settings()) -> Tuple[SearchResult, BoundedStats]:
    """Best-first branch and bound over own-time schedules with certified bounds.

    The phases (:data:`.phases.PHASES`, docs/bounded.md): where observations stay private
    over several stages, the own-time relaxation is solved first, then the greedy incumbent,
    then the window dual (a Lagrangian split of each observation's price over the stages of
    its window, whose value is a proven lower bound; its iterations' schedules candidates)
    until :attr:`Settings.dual_share` of the limit or until its rise slows
    (:data:`.settings.DUAL_PROGRESS`), then the dual tree (branching on the observations the
    dual's stages disagree on) until :attr:`Settings.dual_tree_share`, and the tree search
    the rest.  Stops when optimality is proven (``proven_optimal``), when the relative gap
    (total - lower) / total is at most ``gap``, after ``time_limit`` seconds (None: no
    limit), or when ``max_nodes`` nodes are open (default: :data:`.settings.MAX_NODES`,
    fewer where a quarter of the memory budget holds fewer); the result always carries the
    best schedule found and a proven lower bound on the optimal total cost.

    Args:
        problem: a validated problem, or one :func:`~jcco_jax.prepared.prepare` d (any size:
            stage costs are computed a batch at a time).
        time_limit: seconds (compilation included, not a wait for another thread's call), or None.
        gap: stop once the certified relative gap is at most this.
        info: the compiled structure, if the caller has it.
        check: check the paper's conditions first.
        progress: show a line with the gap (default: on a terminal).
        max_nodes: the most open nodes (memory).
        batch_nodes: nodes whose stage costs are computed in one batch.
        perspective: the perspective bound at every node (docs/bounded.md); None: in components
            of one stage with more than :data:`.settings.PERSPECTIVE_MIN_VARIABLES` variables and
            in the one-stage searches where a stage has more own-time observations than that
            (windows overlap), up to :data:`.settings.PERSPECTIVE_MAX_WORK`; False: never.
        settings: the phases' time shares and limits (:class:`.settings.Settings`, checked).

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
    clock, settings = Clock.started(time_limit), settings.checked()
    c = prepared(problem, check=check, info=info)
    s = setup(c, deadline=clock.at(settings.setup_share))
    persp = perspective_oracle(s.data, c.info, s.comps, perspective, s.structured)
    tree = Tree(s.comps, s.oracle, s.const, s.tol, batch_nodes, persp, settings.chain)
    bar = Progress(progress)
    ctx = Context(s, tree, persp, settings, gap, _max_nodes(s.comps, max_nodes), batch_nodes, bar, State(),
                  stage_perspective_oracle(s, c.info, perspective, persp))
    try:
        state = run_phases(ctx, clock)
    finally:
        bar.close()
    return _answer(c, s, ctx, state, clock)
