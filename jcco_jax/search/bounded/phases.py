"""The phases of a bounded search, and the table the engine runs them from.

A phase is a function ``(context, clock) -> Floor``: it may improve the incumbent (the
context's tree) and returns a proven lower bound on the optimal total with what it did.
The engine (:mod:`.engine`) runs :data:`PHASES` in order; each entry names the phase, when
it applies, and the time share (a :class:`~.settings.Settings` field) by which it stops.
To add a phase, write its function (here or in a module of its own) and add a row.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Dict, List, NamedTuple, Optional

from .. import lagrangian as lag
from ..stage import DeadlineReached
from .clock import Clock
from .component import single_stage, stage_order
from .dual import own_time_choices, relaxation_value, run_branch, run_dual
from .settings import Settings
from .setup import Setup, branching_order
from .tree import Tree

__all__ = ["Floor", "State", "Context", "Phase", "PHASES", "target"]


class Floor(NamedTuple):
    """What a phase proved: a lower bound on the optimal total (-inf: none), the nodes it
    expanded, how far below its own prune tolerances the bound may sit (``slack``: the
    window dual's stage values are each less their tolerance) and the phase's own answer
    (``detail``: a :class:`.lagrangian.DualResult`, a :class:`.lagrangian.BranchResult`, the
    tree search's :class:`~..result.StopReason`, or None) and its one-stage searches' covers
    for a later phase's searches to restart from (:class:`.restart.Covers`, or None)."""

    bound: float = -math.inf
    nodes: int = 0
    slack: float = 0.0
    detail: Any = None
    covers: Any = None


class State(NamedTuple):
    """The engine's state between phases: the best proven floor, its slack, and each phase's
    :class:`Floor` by name (phases that did not run are absent)."""

    floor: float = -math.inf
    slack: float = 0.0
    floors: Dict[str, Floor] = {}

    def add(self, name: str, f: Floor) -> "State":
        return State(max(self.floor, f.bound), max(self.slack, f.slack), {**self.floors, name: f})


class Context(NamedTuple):
    """What every phase reads: the setup, the main tree (its incumbent and nodes), the
    perspective oracle (or None), the settings, the requested gap, the node limit, the nodes
    per batch, the progress line, the engine's state and the one-stage searches' perspective
    oracle (the own-time relaxation's, the window dual's and the dual tree's; or None)."""

    setup: Setup
    tree: Tree
    persp: Any
    settings: Settings
    gap: float
    max_nodes: int
    batch_nodes: int
    progress: Any
    state: State
    stage_persp: Any = None

    @property
    def upper(self) -> float:
        """The incumbent's total."""
        return self.tree.totals().upper

    @property
    def overlap(self) -> bool:
        """Whether some observation may stay private over several stages."""
        return any(len(v.stages) > 1 for v in self.setup.variables)


def target(ctx: Context) -> float:
    """How close below the incumbent a floor must come to stop the dual phases."""
    return max(ctx.gap * abs(ctx.upper), ctx.setup.tol * (len(ctx.setup.comps) + len(ctx.setup.full_h)))


def relaxation(ctx: Context, clock: Clock) -> Floor:
    """The own-time relaxation (where windows overlap): stage h alone, its own-time
    observations the variables, the older slots shared free (docs/bounded.md); its bound is
    proven and its schedule, costed exactly, a candidate."""
    s = ctx.setup
    H = len(s.full_h)
    own_vars = [branching_order(s.variables, s.gain, [j for j, v in enumerate(s.variables) if v.stages[0] == h])
                for h in range(H)]
    reduced = {}
    for h in range(H):
        own = sum(1 << s.variables[j].bits[0] for j in own_vars[h])
        reduced[h] = (s.full_h[h] & ~own, own)
    view = s.oracle.view(reduced)
    try:                                  # each stage's own order (docs/bounded.md): 2 K_h + 2 values a stage
        view.ensure([it for h in range(H) for it in _order_items(h, *reduced[h])], clock.deadline)
        for h in range(H):
            var_of = {s.variables[j].bits[0]: j for j in own_vars[h]}
            own_vars[h] = [var_of[b] for b in stage_order(view, h, reduced[h][0], list(var_of))]
    except DeadlineReached:
        pass                              # the setup's order (by the single-share gains)
    rcomps = [single_stage(h, [s.variables[j].bits[0] for j in own_vars[h]], [s.variables[j].price for j in own_vars[h]],
                           own_vars[h], reduced[h][0]) for h in range(H)]
    persp = ctx.stage_persp
    if persp is not None:
        try:
            persp = persp.restricted([(h, s.oracle.reduced_record(h, *reduced[h], clock.deadline)) for h in range(H)])
        except DeadlineReached:
            pass
    relax = Tree(rcomps, view, s.const, s.tol, ctx.batch_nodes, persp)
    relax.greedy(clock.deadline)
    relax.search(clock.deadline, 0.0, ctx.max_nodes, ctx.progress.search)
    ctx.tree.offer_schedule(relax.shared_variables(), clock.end)
    return Floor(relax.totals().lower, relax.nodes, detail=relaxation_value(s, rcomps, s.tol))


def _order_items(h: int, base: int, var: int) -> list:
    """The stage values :func:`.component.stage_order` reads for stage h's search."""
    U = base | var
    bits = [b for b in range(var.bit_length()) if var >> b & 1]
    return [(h, base), (h, U)] + [(h, base | 1 << b) for b in bits] + [(h, U & ~(1 << b)) for b in bits]


def greedy(ctx: Context, clock: Clock) -> Floor:
    """Steepest single flips from the incumbent (the own-time relaxation's schedule, where it
    ran; else from no sharing): an incumbent for the bounds to prune with."""
    ctx.tree.greedy(clock.deadline, from_best=True)
    return Floor()


def window_dual(ctx: Context, clock: Clock) -> Floor:
    """The window dual (docs/bounded.md) raises the floor; each iteration's own-time choices
    are costed as candidates.  An iteration started within its share may run into the dual
    tree's (the phases' table, docs/bounded.md)."""
    s, progress, floor, st = ctx.setup, ctx.progress, ctx.state.floor, ctx.settings
    finish = clock.at(max(st.dual_share, st.dual_tree_share))        # None: no limit

    def offer(sets, best):              # an iteration run past the dual's share is costed too
        ctx.tree.offer_schedule(own_time_choices(s.variables, sets), finish)
        progress.phase("window dual", ctx.upper, max(floor, best))

    relax = ctx.state.floors.get("relaxation")
    try:
        run = run_dual(s, lambda: ctx.upper, clock.deadline, target(ctx), batch_nodes=ctx.batch_nodes,
                       support_size=st.support_size, max_iterations=st.dual_iterations,
                       stage_nodes=st.dual_stage_nodes, on_sets=offer, progress=st.dual_progress,
                       first=None if relax is None else relax.detail, persp=ctx.stage_persp,
                       bundle=st.dual_bundle, stall_grow=st.stall_grow, finish=finish)
    except DeadlineReached:
        return Floor(detail=lag.DualResult(-math.inf, [], 0, 0))
    slack = s.tol * len(s.full_h) if run.dual.iterations else 0.0
    return Floor(run.dual.bound, run.nodes, slack, run.dual, run.covers)


def dual_tree(ctx: Context, clock: Clock) -> Floor:
    """The dual tree at the window dual's split (:func:`.lagrangian.branch`): branching on the
    observations the dual's stages disagree on raises the floor; each node's schedule is a
    candidate.  Its stage values, like the dual's, are each less their prune tolerance."""
    s, floor = ctx.setup, ctx.state.floor

    def offer(shared):
        ctx.tree.offer_schedule(shared, clock.deadline)
        ctx.progress.phase("dual tree", ctx.upper, floor)

    dual = ctx.state.floors["window dual"]
    run = run_branch(s, lambda: ctx.upper, clock.deadline, target(ctx), dual.detail,
                     offer, batch_nodes=ctx.batch_nodes, stage_nodes=ctx.settings.dual_stage_nodes,
                     max_nodes=ctx.settings.dual_tree_nodes, persp=ctx.stage_persp, covers=dual.covers)
    return Floor(run.tree.bound, run.nodes, s.tol * len(s.full_h), run.tree)


def tree_search(ctx: Context, clock: Clock) -> Floor:
    """Best-first branch and bound over the components, pruned with the floor so far; its
    detail is why it stopped."""
    stopped = ctx.tree.search(clock.deadline, ctx.gap, ctx.max_nodes, ctx.progress.search,
                              floor=ctx.state.floor, floor_slack=ctx.state.slack)
    return Floor(ctx.tree.totals().lower, ctx.tree.nodes, detail=stopped)


def _open(ctx: Context) -> bool:
    """The floor is still below the incumbent by more than the dual's target."""
    return ctx.state.floor < ctx.upper - target(ctx)


class Phase(NamedTuple):
    """A row of the table: the phase's name, its function, when it applies, the
    :class:`~.settings.Settings` field of its time share, and whether that share is of the
    time left (else of the limit, from the start)."""

    name: str
    run: Callable[[Context, Clock], Floor]
    applies: Callable[[Context], bool]
    share: Optional[str]
    of_rest: bool = False


#: The phases in the order the engine runs them (docs/bounded.md, "The phases").
PHASES: List[Phase] = [
    Phase("relaxation", relaxation, lambda ctx: ctx.overlap, "relaxation_share"),
    Phase("greedy", greedy, lambda ctx: True, "greedy_share", of_rest=True),
    Phase("window dual", window_dual, lambda ctx: ctx.overlap and _open(ctx), "dual_share"),
    Phase("dual tree", dual_tree,
          lambda ctx: "window dual" in ctx.state.floors and ctx.state.floors["window dual"].detail.iterations > 0
          and _open(ctx), "dual_tree_share"),
    Phase("tree search", tree_search, lambda ctx: True, None),
]
