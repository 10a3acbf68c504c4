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
split's constraints per observation, with Polyak steps toward the best schedule's cost.
Each stage's minimisation is a small search of its own, done by the caller (``solve``);
where it stops early its proven lower bound is used, so every L reported is a proof.

Host-side (numpy, a few hundred variables): nothing here is traced.  Shapes: per variable
j, arrays over the r = 0 .. |W_j| - 1 stages of its window (r = 0 the own time).
"""

from __future__ import annotations

import math
import time
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

__all__ = ["Window", "DualResult", "support", "grow", "project_split", "stage_prices", "dual_value", "ascend",
           "SUPPORT_SIZE", "GROW_SIZE", "MAX_ITERATIONS"]

#: Slots of a stage, besides its own-time ones, that get a share of their price there: the
#: ones whose sharing matters most at that stage (measured: 8 closed the gap of single
#: controller n = 4, delay 9, H = 24 to 1.4e-5 in 2 s; every slot priced, 3e-5 in 95 s).
SUPPORT_SIZE = 8
#: Slots per stage added to the support each time the ascent stops (:func:`grow`; 4 made the
#: stage searches of turn-based n = 8 slow: seed 3 gap 1.4e-4 at 60 s, 5.6e-5 with 2).
GROW_SIZE = 2
#: Subgradient steps at most.
MAX_ITERATIONS = 200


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
    stopped before proof at the best split (their bounds were used) and the last
    iteration's stage minimisers (bits per stage, free slots included; None if none ran)."""

    bound: float
    split: List[np.ndarray]
    iterations: int
    open_stages: int
    sets: Optional[List[int]] = None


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


def stage_prices(windows: Sequence[Window], split: Sequence[np.ndarray], H: int) -> List[Dict[int, float]]:
    """Per stage, the slots priced above 0 there: {bit: share}."""
    out: List[Dict[int, float]] = [dict() for _ in range(H)]
    for w, lam in zip(windows, split):
        for r, (h, b) in enumerate(zip(w.stages, w.bits)):
            if lam[r] > 0:
                out[h][b] = float(lam[r])
    return out


StageSolve = Callable[[int, Dict[int, float], int, Optional[float]], Tuple[float, float, int, bool]]


def dual_value(windows, split, H, const, solve: StageSolve, warm=None, deadline=None):
    """L(split) and the stages' minimisers: ``solve(h, prices, warm_bits, deadline)`` returns
    (proven lower bound, best value, the best set's bits (the free slots G_h may be included),
    closed) of min over T in P_h of f_h(T + G_h) + lambda_h(T).  Returns (L, sets, open stages), or None
    where the deadline passed before every stage was solved."""
    prices = stage_prices(windows, split, H)
    total, sets, open_ = const, [], 0
    for h in range(H):
        if deadline is not None and time.perf_counter() > deadline:
            return None
        lo, _, chosen, closed = solve(h, prices[h], 0 if warm is None else warm[h], deadline)
        if not math.isfinite(lo):
            return None
        total += lo
        sets.append(chosen)
        open_ += not closed
    return total, sets, open_


def ascend(windows: Sequence[Window], H: int, const: float, solve: StageSolve, upper: Callable[[], float],
           deadline: Optional[float] = None, target: float = 0.0, max_iterations: int = MAX_ITERATIONS,
           on_sets: Optional[Callable[[List[int], float], None]] = None, split=None) -> DualResult:
    """Projected subgradient ascent on L from ``split`` (default: each price at its own time,
    the own-time relaxation).  ``upper()`` is the best schedule's cost (the Polyak target);
    stops once L >= upper() - target, when the steps have shrunk 1000-fold without a better
    L, at a zero supergradient (no step can raise L), after ``max_iterations`` or at the
    deadline.  ``on_sets(sets, best)`` gets each iteration's stage minimisers (for candidate
    schedules) and the best bound so far."""
    lam = [np.asarray(s, np.float64).copy() for s in split] if split is not None else \
        [np.eye(1, len(w.stages))[0] * w.price for w in windows]
    best, best_lam, open_best = -math.inf, [x.copy() for x in lam], 0
    warm, scale, stall, it, sets = None, 1.0, 0, 0, None
    while it < max_iterations:
        got = dual_value(windows, lam, H, const, solve, warm, deadline)
        if got is None:
            break
        it += 1
        L, sets, open_ = got
        warm = sets
        if L > best + 1e-15 * abs(L):
            best, best_lam, open_best, stall = L, [x.copy() for x in lam], open_, 0
        else:
            stall += 1
            if stall >= 3:
                scale, stall = scale / 2, 0
        if on_sets is not None:
            on_sets(sets, best)
        ub = upper()
        if best >= ub - target or scale < 1e-3 or max_iterations <= it:
            break
        # the supergradient: 1 where the stage's minimiser shares the slot (priced slots) or
        # would share it free (slots on the support priced 0 are shared free: 1 too)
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
        if norm == 0.0:
            break
        room = ub - L if math.isfinite(ub) else 1e-3 * abs(L)
        step = scale * max(room, target, 1e-12 * abs(L)) / norm
        lam = [project_split(x + step * d, w.price, w.support) if d.any() else x
               for w, x, d in zip(windows, lam, dirs)]
    return DualResult(best, best_lam, it, open_best, sets)
