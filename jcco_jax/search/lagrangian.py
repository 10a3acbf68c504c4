"""The window dual's Lagrangian ascent: a lower bound where observations stay private over
several stages (docs/bounded.md, "The window dual"; run by :func:`.bounded.window_dual` and
:func:`.bounded.bounded_search`).

An own-time schedule S pays alpha_j once for observation j, but j is a slot of every stage
of its window W_j.  Split the price over a *support* Sigma_j in W_j (always holding the own
time): lambda_{j,h} >= 0, sum_{h in Sigma_j} lambda_{j,h} = alpha_j.  With P_h the slots
priced above 0 at stage h and G_h the other slots of h (shared free),

    J(S) >= L(lambda) = const + sum_h min over T in P_h of [ f_h(T + G_h) + lambda_h(T) ]

(monotonicity adds G_h; each stage then minimises alone).  The own-time relaxation is
L at lambda_{j,t} = alpha_j.  Here L is raised by projected subgradient ascent: a stage's
minimiser T_h is a supergradient of its term (1 on the slots in T_h), projected on the
split's constraints per observation, with Polyak steps toward the best schedule's cost
(or, opt-in, the bundle step of :mod:`.cutting_plane`).
Each stage's minimisation is a small search of its own, done by the caller (``solve``);
where it stops early its proven lower bound is used, so every L reported is a proof.

Host-side (numpy, a few hundred variables): nothing here is traced.  Shapes: per variable
j, arrays over the r = 0 .. |W_j| - 1 stages of its window (r = 0 the own time).
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from typing import Callable, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from . import cutting_plane as cp

__all__ = ["Window", "DualResult", "BranchResult", "NodeValue", "support", "grow", "project_split", "dual_value",
           "ascend", "node_value", "branch", "SUPPORT_SIZE", "GROW_SIZE", "STALL_GROW_SIZE",
           "MAX_ITERATIONS", "BRANCH_CANDIDATES"]

#: Slots of a stage, besides its own-time ones, that get a share of their price there: the
#: ones whose sharing matters most at that stage (pricing every slot makes the one-stage
#: searches hard; docs/bounded.md, "The window dual").
SUPPORT_SIZE = 16
#: Slots per stage added to the support each time the ascent stops (:func:`grow`; each one
#: added is another priced slot in that stage's search).
GROW_SIZE = 2
#: Slots per stage added where the ascent stalls (its progress rule, ``ascend``'s
#: ``progress``) before the dual gives up its time: there the support is what limits the
#: bound (docs/bounded.md, "Growing at a stall").
STALL_GROW_SIZE = 16
#: Subgradient steps at most.
MAX_ITERATIONS = 200
#: Polyak steps are deflected by the last step's direction where the two point apart
#: (:func:`_deflect`; 0: plain supergradient steps).
DEFLECTION = 1.5
#: Inconsistent observations whose two children are computed before the dual tree branches
#: (strong branching; the one whose children's rises have the largest product is taken).
#: One: the observation with the best estimate, at a third of the node's stage searches
#: (docs/bounded.md, "The dual tree": 8 of 9 scale instances closer at 60 s than with 3).
BRANCH_CANDIDATES = 1
#: Nodes the dual tree expands at most (its open nodes are at most one more).
BRANCH_NODES = 2_000


class Window(NamedTuple):
    """One variable's window: its price, the (0-based) stages and slot bits of its window,
    own time first, and the support (bool per stage of the window; entry 0 is True)."""

    price: float
    stages: Tuple[int, ...]
    bits: Tuple[int, ...]
    support: np.ndarray


class DualResult(NamedTuple):
    """The best bound found (const included; -inf if no iteration was complete), its split
    (per variable, shares over the window), the iterations run, the stage searches that
    stopped before proof at the best split (their bounds were used), the last
    iteration's stage minimisers (bits per stage, free slots included; None if none ran),
    the best split's (per-stage proven terms, per-stage minimisers), whether the ascent
    stopped by its ``progress`` rule, and the seconds of its last iteration solved (0: none;
    :func:`ascend`'s ``last``)."""

    bound: float
    split: List[np.ndarray]
    iterations: int
    open_stages: int
    sets: Optional[List[int]] = None
    terms: Optional[Tuple[List[float], List[int]]] = None
    stalled: bool = False
    seconds: float = 0.0


def _top_per_stage(candidates: Dict[int, List[Tuple[float, int, int]]], size: int, sup: List[np.ndarray]):
    """Per stage, support the ``size`` candidates (marginal, variable, window position) with
    the largest positive marginal (ties: lower variable first); ``sup`` is changed."""
    for items in candidates.values():
        items.sort(key=lambda x: (-x[0], x[1]))
        for gain, j, r in items[:size]:
            if gain > 0:
                sup[j][r] = True
    return sup


def support(stages: Sequence[Tuple[int, ...]], bits: Sequence[Tuple[int, ...]], marginal: Callable[[int, int], float],
            size: int = SUPPORT_SIZE) -> List[np.ndarray]:
    """Per variable, the stages of its window that get a share: its own time, and every later
    stage h where its slot is among the ``size`` with the largest positive ``marginal(h, bit)``
    (the rise of f_h when that slot alone is withheld from full sharing)."""
    candidates: Dict[int, List[Tuple[float, int, int]]] = {}
    for j, (st, bt) in enumerate(zip(stages, bits)):
        for r in range(1, len(st)):
            candidates.setdefault(st[r], []).append((marginal(st[r], bt[r]), j, r))
    return _top_per_stage(candidates, size, [np.eye(1, len(st), dtype=bool)[0] for st in stages])


def grow(windows: Sequence[Window], sets: Sequence[int], marginal: Callable[[int, int], float],
         size: int) -> List[Window]:
    """Windows with up to ``size`` more supported stages per stage: where the relaxation is
    not consistent (the observation is not shared at its own time by that stage's minimiser,
    yet shared free at a later stage off the support), the ones with the largest positive
    ``marginal(h, bit)`` first."""
    candidates: Dict[int, List[Tuple[float, int, int]]] = {}
    for j, w in enumerate(windows):
        if sets[w.stages[0]] >> w.bits[0] & 1:
            continue
        for r in range(1, len(w.stages)):
            if not w.support[r]:
                candidates.setdefault(w.stages[r], []).append((marginal(w.stages[r], w.bits[r]), j, r))
    sup = _top_per_stage(candidates, size, [w.support.copy() for w in windows])
    return [w._replace(support=m) for w, m in zip(windows, sup)]


def project_split(x: np.ndarray, price: float, mask: np.ndarray) -> np.ndarray:
    """The Euclidean projection of x (on the mask) onto {y >= 0, sum y = price}; 0 off it."""
    y = np.zeros(len(x))
    v = np.asarray(x, np.float64)[mask]
    u = np.sort(v)[::-1]
    css = np.cumsum(u) - price
    ok = np.nonzero(u - css / np.arange(1, len(u) + 1) > 0)[0]
    if not len(ok):                          # a price below the rounding of x: all of it on the largest
        out = np.zeros(len(v))
        out[int(np.argmax(v))] = price
        y[mask] = out
        return y
    k = ok[-1]
    y[mask] = np.maximum(v - css[k] / (k + 1), 0.0)
    s = y.sum()
    if s > price:                            # rounding: a split summing above the price is not a bound
        y *= price / s
    return y


#: ``solve(h, prices, warm_bits, deadline, exclude=0)``: (proven lower bound, best value, the
#: best set's bits (the free slots G_h included), closed) of min over T in P_h of
#: f_h(T + G_h) + lambda_h(T), where P_h are the slots in ``prices`` and G_h every other slot
#: of stage h not in the bit mask ``exclude`` (never shared).
StageSolve = Callable[..., Tuple[float, float, int, bool]]


class NodeValue(NamedTuple):
    """A node's bound (:func:`node_value`, :func:`dual_value`): the bound (const included),
    the per-stage terms (proven lower bounds), the per-stage minimisers (bits, free slots
    included), the number of stages whose search stopped before proof, and the per-stage
    best values found (f_h at the minimiser plus its priced slots' shares; None where not
    recorded): the cuts of the bundle step (:mod:`.cutting_plane`)."""

    bound: float
    terms: List[float]
    sets: List[int]
    open_stages: int
    best: Optional[List[float]] = None


def _past(deadline: Optional[float]) -> bool:
    """Whether the deadline (a time.perf_counter() value, or None: none) has passed."""
    return deadline is not None and time.perf_counter() > deadline


def dual_value(windows, split, H, const, solve: StageSolve, warm=None, deadline=None) -> Optional[NodeValue]:
    """L(split) and the stages' minimisers: :func:`node_value` at the root (nothing fixed).
    Returns a :class:`NodeValue` (L, per-stage lower bounds, per-stage minimisers, stages
    whose search stopped before proof), or None where the deadline passed before every
    stage was solved."""
    return node_value(windows, split, H, const, solve, warm=warm, deadline=deadline)


class _Ascent(NamedTuple):
    """The ascent's record so far: the best bound, its split (per variable), its stages
    stopped before proof and its (per-stage terms, per-stage minimisers); the step's scale
    and the iterations since the bound last rose (reset at each halving)."""

    best: float
    split: List[np.ndarray]
    open_stages: int
    terms: Optional[Tuple[List[float], List[int]]]
    scale: float
    stall: int


def _record(state: _Ascent, got: NodeValue, lam: List[np.ndarray]) -> _Ascent:
    """The record after an iteration at split ``lam`` that reached ``got``: a better bound is
    kept (with a copy of its split); three iterations without one halve the step."""
    L = got.bound
    if L > state.best + 1e-15 * abs(L):
        return _Ascent(L, [x.copy() for x in lam], got.open_stages, (got.terms, got.sets), state.scale, 0)
    if state.stall + 1 >= 3:
        return state._replace(scale=state.scale / 2, stall=0)
    return state._replace(stall=state.stall + 1)


def _supergradient(windows: Sequence[Window], lam: List[np.ndarray], sets: List[int]):
    """Per variable, the supergradient of L (1 where the stage's minimiser shares the slot
    among the priced ones, or would share it free: slots on the support priced 0 are
    shared free, 1 too) projected on its split's constraint (sum 0 over the support), as
    an array over its window; and the squared norm of them all."""
    dirs, norm = [], 0.0
    for w, x in zip(windows, lam):
        g = np.zeros(len(w.stages))
        for r, (h, b) in enumerate(zip(w.stages, w.bits)):
            if w.support[r]:
                g[r] = 1.0 if (x[r] <= 0 or sets[h] >> b & 1) else 0.0
        m = w.support
        d = np.where(m, g - g[m].mean(), 0.0)
        dirs.append(d)
        norm += float(d @ d)
    return dirs, norm


def _deflect(dirs: List[np.ndarray], norm: float, prev: Optional[List[np.ndarray]]):
    """The supergradient ``dirs`` (squared norm ``norm``) deflected by the last step's
    direction ``prev`` where they point apart (Camerini, Fratta and Maffioli's modified
    gradient): (d + beta prev, its squared norm) with beta = DEFLECTION x max(0, -<d, prev>)
    / ||prev||^2; (``dirs``, ``norm``) where prev is None, they do not point apart, or the
    combination is 0 (at DEFLECTION = 1, d = -prev).  Each variable's direction sums to 0
    over its support, so the sum does too."""
    if prev is None or DEFLECTION <= 0.0:
        return dirs, norm
    dot = sum(float(d @ p) for d, p in zip(dirs, prev))
    pn = sum(float(p @ p) for p in prev)
    if dot >= 0.0 or pn == 0.0:
        return dirs, norm
    bent = [d + (-DEFLECTION * dot / pn) * p for d, p in zip(dirs, prev)]
    bent_norm = sum(float(d @ d) for d in bent)
    return (bent, bent_norm) if bent_norm > 0.0 else (dirs, norm)


def _polyak_step(windows: Sequence[Window], lam: List[np.ndarray], sets: List[int], scale: float, L: float,
                 ub: float, target: float, prev: Optional[List[np.ndarray]] = None):
    """The next split and the step's direction: a step toward the best schedule's cost
    ``ub`` (Polyak's, times ``scale``) along the supergradient at ``lam`` (where L was
    reached), deflected by the last direction ``prev`` (:func:`_deflect`), projected per
    variable; (None, None) at a zero supergradient (no step can raise L)."""
    dirs, norm = _supergradient(windows, lam, sets)
    if norm == 0.0:
        return None, None
    dirs, norm = _deflect(dirs, norm, prev)
    room = ub - L if math.isfinite(ub) else 1e-3 * abs(L)
    step = scale * max(room, target, 1e-12 * abs(L)) / norm
    return [project_split(x + step * d, w.price, w.support) if d.any() else x
            for w, x, d in zip(windows, lam, dirs)], dirs


class _Step(NamedTuple):
    """The bundle step's record (:func:`_bundle_step`): the bound at the box's centre when
    the split was proposed, the model's value at that split, and whether the ascent has
    converged (the model's maximum over every split is within the convergence tolerance of
    the best L: the model lies above L, so no split beats the best by more)."""

    center: float
    model: float
    converged: bool


def _bundle_record(state: _Ascent, got: NodeValue, lam: List[np.ndarray], step: Optional[_Step]) -> _Ascent:
    """The record after an iteration of the bundle step (``step``: the proposal's record, None
    at the first iteration): a better bound is kept and moves the box's centre (a rise of at
    least :data:`.cutting_plane.GROWTH` of the predicted one doubles the box, up to the whole
    price); one that does not shrinks the box (:data:`.cutting_plane.SHRINK`)."""
    if got.bound > state.best + 1e-15 * abs(got.bound):
        radius = state.scale
        if step is not None and got.bound - step.center >= cp.GROWTH * (step.model - step.center):
            radius = min(1.0, 2 * radius)
        return _Ascent(got.bound, [x.copy() for x in lam], got.open_stages, (got.terms, got.sets), radius, 0)
    return state._replace(scale=state.scale * cp.SHRINK)


def _bundle_step(planes: "cp.Planes", windows, state: _Ascent, ub: float, target: float):
    """The bundle step from the best split (the box's centre): the model's maximiser within
    the box (:meth:`.cutting_plane.Planes.propose`), projected per variable, and its
    :class:`_Step`; None where the LP gave no split (the Polyak step is taken instead)."""
    def projected(raw):
        return [project_split(x, w.price, w.support) for x, w in zip(raw, windows)]

    raw = planes.propose(state.split, state.scale)
    if raw is None:
        return None
    lam = projected(raw)
    model = planes.value(lam)
    tol = max(target, cp.CONVERGED * (ub - state.best) if math.isfinite(ub) else 1e-9 * abs(state.best))
    top = model
    if model - state.best <= tol and state.scale < 1.0:     # the box's rise is small: is the model's maximum?
        whole = planes.propose(state.split, None)
        top = math.inf if whole is None else planes.value(projected(whole))
    return lam, _Step(state.best, model, top - state.best <= tol)


def _slowed(history: List[float], progress: Optional[Tuple[int, float]], ub: float) -> bool:
    """The ``progress`` = (k, fraction) rule of :func:`ascend` on the best bounds so far
    (``history``, one per iteration): the last k iterations raised the bound by less than
    that fraction of ``ub`` less the bound k iterations ago (never where ``ub`` is not
    finite)."""
    if progress is None or len(history) <= progress[0] or not math.isfinite(ub):
        return False
    then = history[-1 - progress[0]]
    return history[-1] - then < progress[1] * (ub - then)


def _timed_iteration(windows, lam, H, const, solve: StageSolve, sets, deadline, finish, last: float):
    """One iteration of :func:`ascend`, L at ``lam`` (:func:`dual_value`, warm from the last
    minimisers ``sets``), and its seconds: (None, ``last``) where it is cut or not started.
    An iteration cut short gives no bound, so its time would be lost: with ``finish`` (a
    finish before ``deadline`` counts as ``deadline``), it starts only while the time left
    before ``deadline`` is at least half the last iteration's seconds (``last``, carried
    across ascents) and the time left before the finish at least the whole of them, and
    once started it may run until the finish."""
    hard = deadline if finish is None or deadline is None else max(deadline, finish)
    t0 = time.perf_counter()
    if finish is not None and deadline is not None and (t0 + 0.5 * last > deadline or t0 + last > hard):
        return None, last
    got = dual_value(windows, lam, H, const, solve, sets, hard)
    return got, (last if got is None else time.perf_counter() - t0)


def ascend(windows: Sequence[Window], H: int, const: float, solve: StageSolve, upper: Callable[[], float],
           deadline: Optional[float] = None, target: float = 0.0, max_iterations: int = MAX_ITERATIONS,
           on_sets: Optional[Callable[[List[int], float], None]] = None, split=None,
           progress: Optional[Tuple[int, float]] = None, first: Optional[NodeValue] = None,
           planes: Optional["cp.Planes"] = None, finish: Optional[float] = None, last: float = 0.0) -> DualResult:
    """Projected subgradient ascent on L from ``split`` (default: each price at its own time,
    the own-time relaxation).  ``upper()`` is the best schedule's cost (the Polyak target);
    stops once L >= upper() - target, when the steps have shrunk 1000-fold without a better
    L, at a zero supergradient (no step can raise L), after ``max_iterations`` or at the
    deadline.  ``on_sets(sets, best)`` gets each iteration's stage minimisers (for candidate
    schedules) and the best bound so far.  ``progress`` = (k, fraction): also stop once the
    last k iterations raised the bound by less than that fraction of the best schedule's
    cost (now) less the bound k iterations ago (``stalled`` in the result: the bound's rise
    has slowed; never while there is no finite schedule cost).  ``first``: L at the starting
    split where the caller has it (a :class:`NodeValue` whose terms are proven lower bounds
    of the stages' minima there, e.g. the own-time relaxation's searches): the first
    iteration takes it instead of solving the stages again.  ``planes``: a cutting-plane
    model over these windows (:class:`.cutting_plane.Planes`, kept by the caller across
    supports): each iteration's minimisers become its cuts and the next split is the bundle
    step's (:func:`_bundle_step`; the Polyak step where its LP gives none), the box's radius
    in ``scale``; the ascent also stops where it has converged on this support (the model's
    maximum over every split within the convergence tolerance of the best L).  Without it,
    Polyak steps.  ``finish``, ``last``: when an iteration starts, :func:`_timed_iteration`."""
    lam = [np.asarray(s, np.float64).copy() for s in split] if split is not None else \
        [np.eye(1, len(w.stages))[0] * w.price for w in windows]
    state = _Ascent(-math.inf, [x.copy() for x in lam], 0, None, 1.0 if planes is None else cp.RADIUS, 0)
    it, sets, history, stalled = 0, None, [], False
    step, prev = None, None           # the bundle's last step (_Step), the last Polyak step's direction
    while it < max_iterations:
        if it == 0 and first is not None:
            got = first
        else:
            got, last = _timed_iteration(windows, lam, H, const, solve, sets, deadline, finish, last)
        if got is None:
            break
        it += 1
        sets = got.sets
        if planes is not None and got.best is not None:
            planes.add(lam, got.sets, got.best)
        state = _record(state, got, lam) if planes is None else _bundle_record(state, got, lam, step)
        if on_sets is not None:
            on_sets(sets, state.best)
        ub = upper()
        history.append(state.best)
        if state.best >= ub - target or state.scale < 1e-3 or max_iterations <= it:
            break
        if _slowed(history, progress, ub):
            stalled = True
            break
        proposal = None if planes is None else _bundle_step(planes, windows, state, ub, target)
        if proposal is not None and proposal[1].converged:
            break
        if proposal is not None:
            (lam, step), prev = proposal, None
        else:
            lam, prev = _polyak_step(windows, lam, sets, state.scale, got.bound, ub, target, prev)
            step = None
        if lam is None:
            break
    return DualResult(state.best, state.split, it, state.open_stages, sets, state.terms, stalled, last)


class BranchResult(NamedTuple):
    """The dual tree's answer (:func:`branch`): its proven lower bound on the total (const
    included; the least bound of the nodes open or pruned), the nodes expanded, the nodes
    left open, and whether every node was pruned (then the bound is within ``target`` of
    the best schedule's cost)."""

    bound: float
    nodes: int
    open: int
    closed: bool


def _stage_terms(windows, split, H):
    """Per stage {bit: (variable, share)} over the whole window (shares 0 included)."""
    at: List[Dict[int, Tuple[int, float]]] = [dict() for _ in range(H)]
    for j, (w, lam) in enumerate(zip(windows, split)):
        for r, (h, b) in enumerate(zip(w.stages, w.bits)):
            at[h][b] = (j, float(lam[r]))
    return at


def _node_prices(at_h, IN, OUT):
    """Stage h at the node (IN shared, OUT never shared): ({slot bit: share} of the free
    observations priced above 0, the bits of OUT's slots)."""
    prices, exclude = {}, 0
    for b, (j, x) in at_h.items():
        if j in OUT:
            exclude |= 1 << b
        elif j not in IN and x > 0:
            prices[b] = x
    return prices, exclude


def _node_stage(at_h, h, IN, OUT, solve, warm, deadline):
    """Stage h's term at the node (IN shared, OUT never shared): the free observations'
    slots priced at their shares, IN's and unpriced ones shared free, OUT's excluded.
    Returns ``solve``'s (lower bound, best value, minimiser's bits, closed)."""
    prices, exclude = _node_prices(at_h, IN, OUT)
    return solve(h, prices, warm, deadline, exclude=exclude)


def node_value(windows, split, H, const, solve: StageSolve, IN=frozenset(), OUT=frozenset(), warm=None,
               deadline=None) -> Optional[NodeValue]:
    """The dual tree's bound at the node sharing the observations IN and never OUT (indices
    into ``windows``), computed stage by stage: const + alpha(IN) + sum_h min over T in P_h
    of f_h(T + G_h) + lambda_h(T), P_h the free observations' priced slots, G_h IN's slots
    and the free ones priced 0, OUT's slots excluded (docs/bounded.md, "The dual tree").
    Returns a :class:`NodeValue` (bound, per-stage terms, per-stage minimisers, stages whose
    search stopped before proof; their proven bounds are the terms), or None past the
    deadline."""
    at = _stage_terms(windows, split, H)
    vals, sets, bests, open_ = [], [], [], 0
    for h in range(H):
        if _past(deadline):
            return None
        lo, best, chosen, closed = _node_stage(at[h], h, IN, OUT, solve, 0 if warm is None else warm[h], deadline)
        if not math.isfinite(lo):
            return None
        vals.append(lo)
        sets.append(chosen)
        bests.append(best)
        open_ += not closed
    return NodeValue(const + sum(windows[j].price for j in IN) + sum(vals), vals, sets, open_, bests)


def _inconsistent(windows, split, IN, OUT, sets, values, cap, at=None):
    """Free observations whose slot the stages' minimisers share at some stage of the window
    and not at another, scored by the product of their children's estimated rises (each at
    most ``cap``): a child's stage term is at most the parent's minimiser with the slot
    flipped, so the "share" child rises at most sum over the stages not sharing it of
    lambda + f(S + b) - f(S), the "never" child at most sum over those sharing it of
    f(S - b) - f(S) - lambda.  ``values(items, stages)`` gives f_h at (h, bits) pairs (None:
    the deadline); ``stages`` ({h: (excluded bits, priced bits, minimiser S_h)} at the node,
    from ``at``, the split's :func:`_stage_terms`; None without it) says which sets the
    node's stage searches range over, and which set the items are single flips of.
    Returns [(score, j)], best first, or None."""
    cand, items = [], []
    for j, (w, lam) in enumerate(zip(windows, split)):
        if j in IN or j in OUT:
            continue
        inside = [sets[h] >> b & 1 for h, b in zip(w.stages, w.bits)]
        if 0 < sum(inside) < len(inside):
            cand.append((j, inside))
            items += [(h, sets[h]) for h in w.stages] + [(h, sets[h] ^ (1 << b)) for h, b in zip(w.stages, w.bits)]
    if not cand:
        return []
    stages = None
    if at is not None:
        stages = {}
        for h, _ in items:
            if h not in stages:
                prices, exclude = _node_prices(at[h], IN, OUT)
                stages[h] = (exclude, sum(1 << b for b in prices), sets[h])
    got = values(items, stages)
    if got is None:
        return None
    f = dict(zip(items, got))
    out = []
    for j, inside in cand:
        w, lam = windows[j], split[j]
        up_in = up_out = 0.0
        for r, (h, b) in enumerate(zip(w.stages, w.bits)):
            flip = f[(h, sets[h] ^ (1 << b))] - f[(h, sets[h])]
            if inside[r]:
                up_out += flip - max(float(lam[r]), 0.0)
            else:
                up_in += max(float(lam[r]), 0.0) + flip
        out.append((max(min(up_in, cap), 0.0) * max(min(up_out, cap), 0.0), j))
    out.sort(key=lambda x: (-x[0], x[1]))
    return out


class _Node(NamedTuple):
    """A dual tree node, ordered by its bound (then by creation, ``seq``): the bound, the
    observations shared (IN) and never shared (OUT), alpha(IN), and the per-stage terms
    and minimisers (bits) at the node."""

    bound: float
    seq: int
    IN: frozenset
    OUT: frozenset
    alpha_in: float
    terms: List[float]
    sets: List[int]


class _Tree(NamedTuple):
    """What every node of one dual tree shares: the windows, the split, its per-stage
    {bit: (variable, share)} (:func:`_stage_terms`), const, the stage solver, the deadline
    and the counter of nodes created."""

    windows: Sequence[Window]
    split: Sequence[np.ndarray]
    at: List[Dict[int, Tuple[int, float]]]
    const: float
    solve: StageSolve
    deadline: Optional[float]
    seq: Iterator[int]


def _root(tree: _Tree, H: int, root) -> Optional[_Node]:
    """The root node from ``root`` = (per-stage terms, per-stage minimisers), computed
    (:func:`node_value`) where None; None past the deadline."""
    if root is None:
        got = node_value(tree.windows, tree.split, H, tree.const, tree.solve, deadline=tree.deadline)
        if got is None:
            return None
        root = (got.terms, got.sets)
    terms, sets = root
    return _Node(tree.const + sum(terms), next(tree.seq), frozenset(), frozenset(), 0.0, list(terms), list(sets))


def _child(tree: _Tree, node: _Node, j: int, share: bool) -> Optional[_Node]:
    """The child of ``node`` sharing observation j (``share``) or never sharing it; only the
    stages of j's window where the parent's minimiser disagrees with the child are solved
    again (:func:`branch`).  None past the deadline."""
    w = tree.windows[j]
    IN2, OUT2 = (node.IN | {j}, node.OUT) if share else (node.IN, node.OUT | {j})
    vals2, sets2 = list(node.terms), list(node.sets)
    for r, (h, b) in enumerate(zip(w.stages, w.bits)):
        if _past(tree.deadline):
            return None
        inside = node.sets[h] >> b & 1
        if share and inside:          # the parent's minimiser is the child's, less the share
            vals2[h] = node.terms[h] - max(float(tree.split[j][r]), 0.0)
            continue
        if not share and not inside:  # the parent's minimiser is feasible and optimal
            continue
        warm = node.sets[h] | (1 << b) if share else node.sets[h] & ~(1 << b)
        lo, _, chosen, _ = _node_stage(tree.at[h], h, IN2, OUT2, tree.solve, warm, tree.deadline)
        if not math.isfinite(lo):
            return None
        vals2[h], sets2[h] = lo, chosen
    aI2 = node.alpha_in + (w.price if share else 0.0)
    return _Node(tree.const + aI2 + sum(vals2), next(tree.seq), IN2, OUT2, aI2, vals2, sets2)


def _strong_branch(tree: _Tree, node: _Node, cands: List[Tuple[float, int]], cap: float):
    """Of the candidate observations (score, j), both children of each, and the pair whose
    rises over the node's bound have the largest product (a pruned child's rise counted up
    to ``cap``, the prune level); None past the deadline."""
    best, L = None, node.bound
    for _, j in cands:
        kids = (_child(tree, node, j, True), _child(tree, node, j, False))
        if kids[0] is None or kids[1] is None:
            return None
        rise = [max(min(k.bound, cap) - L, 1e-6 * max(cap - L, 1e-300)) for k in kids]
        score = rise[0] * rise[1]
        if best is None or score > best[0]:
            best = (score, kids)
    return best[1]


def _expand(tree: _Tree, node: _Node, upper, target, values, on_node, candidates: int, ub: float):
    """The node's two children (:func:`_strong_branch`) and the prune level ``upper() -
    target`` they were chosen at; ((), None) where the node closes at its bound (its
    schedule, or another, was the better one, or it is a leaf); None past the deadline.
    ``ub``: upper() when the node was popped."""
    L = node.bound
    if on_node is not None:
        on_node(node.IN, node.OUT, node.sets, L)
        if L >= upper() - target:     # its schedule (or another) was the better one
            return (), None
    cands = _inconsistent(tree.windows, tree.split, node.IN, node.OUT, node.sets, values, max(ub - target - L, 0.0),
                          tree.at)
    if cands is None:
        return None
    if not cands:                     # consistent (or every observation fixed): branch on a free one
        cands = [(0.0, j) for j in range(len(tree.windows)) if j not in node.IN and j not in node.OUT]
        if not cands:                 # a leaf: its one schedule costs at least L
            return (), None
    cap = upper() - target
    kids = _strong_branch(tree, node, cands[:max(1, candidates)], cap)
    return None if kids is None else (kids, cap)


def branch(windows: Sequence[Window], split, H: int, const: float, solve: StageSolve, upper: Callable[[], float],
           values: Callable[..., Optional[List[float]]],
           deadline: Optional[float] = None, target: float = 0.0,
           on_node: Optional[Callable[[frozenset, frozenset, List[int], float], None]] = None,
           candidates: int = BRANCH_CANDIDATES, root=None, max_nodes: Optional[int] = None) -> BranchResult:
    """Best-first branch and bound on the dual at a fixed split (docs/bounded.md, "The dual
    tree").  A node shares the observations IN and never OUT; its bound is
    :func:`node_value`.  The node is split on an observation its stages' minimisers treat
    inconsistently (``values(items, stages)``: the stage values f_h at (h, bits), None past
    the deadline; ``stages``: {h: (excluded bits, priced bits, the node's minimiser)} at the
    node, a hint for how to compute them): of the first ``candidates`` by the product of their children's estimated
    rises (:func:`_inconsistent`), both children are computed and the one whose children's
    rises have the largest product is taken, a pruned child's rise counted up to the prune
    level (strong branching).  A child re-solves only the stages of the observation's
    window where the parent's minimiser disagrees with it: at a stage whose minimiser
    shares the slot, the "share" child's term is the parent's less the slot's share (any
    stage's is at least that); at one whose minimiser does not, the "never" child's term
    is the parent's (its minimum is over fewer sets).  Nodes whose bound is at least
    ``upper() - target`` are pruned; ``on_node(IN, OUT, sets, bound)`` gets each node
    expanded (for candidate schedules).  ``root``: the root's (per-stage terms, per-stage
    minimisers) at this split, where known (:attr:`DualResult.terms`).  Stops when every
    node is pruned, at the deadline or after ``max_nodes`` nodes (default
    :data:`BRANCH_NODES`, read at each call); the bound is a proof in every case."""
    tree = _Tree(windows, split, _stage_terms(windows, split, H), const, solve, deadline, itertools.count())
    start = _root(tree, H, root)
    if start is None:
        return BranchResult(-math.inf, 0, 0, False)
    heap, pruned, nodes = [start], math.inf, 0
    max_nodes = BRANCH_NODES if max_nodes is None else max_nodes
    while heap:
        ub = upper()
        while heap and heap[0].bound >= ub - target:
            pruned = min(pruned, heapq.heappop(heap).bound)
        if not heap or nodes >= max_nodes or _past(deadline):
            break
        node = heapq.heappop(heap)
        got = _expand(tree, node, upper, target, values, on_node, candidates, ub)
        if got is None:                   # the deadline: the node goes back, the bound stays proven
            heapq.heappush(heap, node)
            break
        kids, cap = got
        if not kids:                      # closed at its bound
            pruned = min(pruned, node.bound)
            continue
        nodes += 1
        for kid in kids:
            # a child's schedules are its parent's: its bound is at least the parent's
            kid = kid._replace(bound=max(kid.bound, node.bound))
            if kid.bound >= cap:
                pruned = min(pruned, kid.bound)
            else:
                heapq.heappush(heap, kid)
    bound = min([pruned] + ([heap[0].bound] if heap else []))
    return BranchResult(bound, nodes, len(heap), not heap)
