"""Past the decomposition's reach: Lagrangian prices on the bounded search (docs/frontier.md,
section 4).  The bounded search at changed prices is an oracle with a certified lower bound
L; weak duality turns those bounds into bounds on the frontier's points, on J*(lambda), and
on the optimum under a total budget.  (Not :mod:`jcco_jax.search.lagrangian`, the window
dual inside the bounded search.)"""

from __future__ import annotations

import math
import time
from typing import Callable, List, Optional, Tuple

import numpy as np

from ... import certificate as cert
from ...prepared import Compiled, reprice
from ..envelope import Line, certified_envelope, dual_bounds, pareto_points
from ..result import Method, SearchResult
from .preamble import Setup
from .result import Frontier, FrontierPoint, finish

__all__ = ["MAX_PRICES", "bounded_limit", "bounded_call", "frontier_bounded", "budget_bounded"]

#: Prices a bounded budget search tries at most (bisection: float64 has no more to resolve)
MAX_PRICES = 64


def bounded_limit(time_limit: Optional[float]) -> float:
    """The time limit in seconds (the bounded search's default where None)."""
    from ..bounded import DEFAULT_TIME_LIMIT
    from ..bounded.clock import Clock
    if time_limit is None:
        return DEFAULT_TIME_LIMIT
    Clock.started(time_limit)                   # refuses a limit that is not seconds >= 0
    return float(time_limit)


def bounded_call(problem: Compiled, alpha, time_limit, progress) -> Tuple[SearchResult, float]:
    """The bounded search at prices ``alpha``: its result and a proven lower bound on its optimum."""
    from ..bounded import bounded_search
    res, _ = bounded_search(reprice(problem, alpha), time_limit=time_limit, check=False, progress=progress)
    lower = res.best_total if res.lower_bound is None else min(res.lower_bound, res.best_total)
    return res, lower


# ----------------------------------------------------------------------------- the frontier


def frontier_bounded(problem: Compiled, setup: Setup, time_limit, progress) -> Frontier:
    """Past the decomposition: Lagrangian lines from the bounded search (docs/frontier.md).

    Points: :func:`_bounded_points`.  Envelope: the certified parametric search
    (:func:`~..envelope.certified_envelope`) at prices lambda alpha_i; its right end
    (:func:`_right_end`).  Both run until the time limit: what is not proven then is said
    so (``exact`` false), never closed silently."""
    info, E, t0 = setup.info, setup.max_elements, setup.t0
    limit = bounded_limit(time_limit)
    deadline = t0 + limit
    per = max(0.5, limit / (2 * max(4, min(24, 2 * E + 1))))     # one search's share of the limit
    memo: dict = {}

    def search(alpha):
        key = tuple(float(a) for a in alpha)
        if key not in memo:
            memo[key] = bounded_call(problem, key, max(0.2, min(per, deadline - time.perf_counter())), progress)
        return memo[key]

    res0, _ = search([0.0] * info.agents)
    no_share, full = res0.no_sharing_control, res0.full_sharing_control
    half = t0 + 0.5 * limit
    points, complete = _bounded_points(search, setup, no_share, full, lambda: time.perf_counter() >= half)

    def env_oracle(lam):
        res, lower = search([a * lam for a in problem.problem.alpha])
        return Line(res.best_control, float(res.best_bits @ setup.cost), res.best_bits, lower, lam)

    right = _right_end(search, problem, setup, no_share, full)
    pieces, _ = certified_envelope(env_oracle, right, lambda: time.perf_counter() >= deadline)
    return finish(points, pieces, method="bounded", no_share=no_share, full=full, E=E, evaluations=len(memo),
                  t0=t0, complete=complete)


def _right_end(search, problem: Compiled, setup: Setup, no_share: float, full: float) -> Line:
    """The envelope for large lambda: the least control among schedules of no communication
    cost, with a proven bound.  Without free agents that is no sharing; with them, a bounded
    search in which every priced element costs more than all sharing can save."""
    info = setup.info
    right = Line(no_share, 0.0, np.zeros(info.n_options, dtype=int), no_share, math.inf)
    free = [a == 0 for a in problem.problem.alpha]
    if any(free[i - 1] for (i, t) in info.choice_obs) and no_share > full:
        M = 2.0 * (no_share - full)
        res, lower = search([0.0 if f else M for f in free])
        if float(res.best_bits @ setup.cost) == 0:
            return Line(res.best_control, 0.0, res.best_bits, lower, math.inf)
        return right._replace(lower=lower)
    return right


def _bounded_points(search, setup: Setup, no_share: float, full: float,
                    expired: Callable[[], bool]) -> Tuple[List[FrontierPoint], bool]:
    """The Pareto points from the bounded searches at uniform prices mu per element, and
    whether they are complete (every element count between two points proven).

    At price mu the bounded search gives a schedule and a proven L(mu) <= min_S c(S) + mu el(S),
    so each element count e has c_e >= L(mu) - mu e (:func:`~..envelope.dual_bounds`); the
    prices are chosen by the parametric search over mu.  A point is proven where its bound
    meets its cost."""
    info, el, E = setup.info, setup.elements, setup.max_elements
    zero = np.zeros(info.n_options, dtype=int)
    found: List[Tuple[np.ndarray, float]] = [(zero, no_share)]
    duals: List[Tuple[float, float]] = []       # (mu, L(mu))

    def oracle(mu):
        res, lower = search([mu] * info.agents)
        found.append((np.asarray(res.best_bits), res.best_control))
        duals.append((mu, lower))
        return Line(res.best_control, float(res.best_bits @ el), res.best_bits, lower, mu)

    # no element shared: no sharing, exactly (its cost is computed, not bounded)
    certified_envelope(oracle, Line(no_share, 0.0, zero, no_share, math.inf), expired)
    bits = np.array([b for b, _ in found])
    ctrl = np.array([c for _, c in found])
    elems = bits @ el
    lb = dual_bounds(duals, E, full, no_share)
    keep = pareto_points(elems, ctrl)
    points, complete = [], True
    for q, j in enumerate(keep):
        k = int(elems[j])
        nxt = int(elems[keep[q + 1]]) if q + 1 < len(keep) else E + 1
        points.append(FrontierPoint(elements=k, control_cost=float(ctrl[j]), bits=bits[j], lower=float(lb[k]),
                                    proven_optimal=cert.proven(lb[k], ctrl[j])))
        complete &= all(cert.proven(lb[x], ctrl[j]) for x in range(k, nxt))
    return points, bool(complete)


# ----------------------------------------------------------------------------- a total budget


def budget_bounded(problem: Compiled, setup: Setup, K: int, time_limit, progress, tag: str,
                   found: Optional[list] = None) -> SearchResult:
    """Lagrangian: for mu >= 0, min_{el(S) <= K} J(S) >= min_S J(S) + mu (el(S) - K) >= L(mu) - mu K,
    L(mu) the bounded search's certified lower bound at prices alpha_i + mu.  mu is bisected
    on the elements of the schedules found; the best feasible one is the answer.  ``found``:
    where given, every price's best schedule is appended to it."""
    deadline = setup.t0 + bounded_limit(time_limit)
    el, cost = setup.elements, setup.cost
    best_bits = np.zeros(setup.info.n_options, dtype=int)
    best_total, lower, no_share, full = math.inf, -math.inf, None, None
    evaluated = 0
    lo_mu, hi_mu = 0.0, None
    for s in range(MAX_PRICES):
        # the first price gets a third of the time (its slice includes the compilation), each
        # later one a quarter of what is left
        left = max(0.2, (deadline - time.perf_counter()) / (3 if s == 0 else 4))
        mu = lo_mu if s == 0 else 0.5 * (lo_mu + hi_mu)
        res, L = bounded_call(problem, [a + mu for a in problem.problem.alpha], left, progress)
        evaluated += res.evaluated
        if found is not None:
            found.append(np.asarray(res.best_bits, dtype=np.int64))
        if no_share is None:
            no_share, full = res.no_sharing_control, res.full_sharing_control
            best_total = no_share            # no sharing is always within budget
            # past this price per element no schedule shares anything (no element saves more)
            hi_mu = 2.0 * max(no_share - full, 0.0)
        lower = max(lower, L - mu * K)
        if int(res.best_bits @ el) <= K:
            tot = res.best_control + float(res.best_bits @ cost)
            if tot < best_total:
                best_total, best_bits = tot, res.best_bits
            hi_mu = mu
        else:
            lo_mu = mu
        if cert.proven(min(lower, best_total), best_total) or time.perf_counter() > deadline \
                or hi_mu - lo_mu <= cert.TIE_RTOL * hi_mu:
            break
    lower = min(lower, best_total)
    comm = float(best_bits @ cost)
    return SearchResult(best_bits=best_bits, best_total=best_total, best_control=best_total - comm,
                        no_sharing_control=no_share, evaluated=evaluated, method=Method.BOUNDED,
                        detail=f"({tag}, Lagrangian)", control_costs=None, total_costs=None,
                        seconds=time.perf_counter() - setup.t0, lower_bound=lower,
                        proven_optimal=bool(cert.proven(lower, best_total)), full_sharing_control=full)
