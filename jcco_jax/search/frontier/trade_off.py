"""The trade-off curve: every Pareto point (elements, least control cost) and J*(lambda) with
its breakpoints (docs/frontier.md, sections 1 and 2), one strategy per method."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from ..._numerics import x64
from ...problem import Problem
from ...programs import entry
from ...schedule import full_sharing_bits
from ...structure import InfoStructure
from ..envelope import Line, certified_envelope, hull_envelope, pareto_points
from .exact import decomposition_oracle, end_costs, exact_points, frontier_costs
from .preamble import Setup, enumerate_schedules, preamble, stage_tables
from .pricing import frontier_bounded
from .result import Frontier, FrontierPoint, finish

__all__ = ["frontier"]


@entry
@x64
def frontier(problem: Problem, *, method: str = "auto", time_limit: Optional[float] = None,
             info: Optional[InfoStructure] = None, check: bool = True, progress: Optional[bool] = None) -> Frontier:
    """The Pareto frontier of (shared elements, control cost) and J*(lambda) (docs/frontier.md).

    ``decomposition`` (exact): the budgeted DP with price 0 gives the least control cost
    c_e for every element count e = 0..E at once (E the elements of sharing everything),
    per component of times linked by continuing slots, then a min-plus convolution over the
    components; time O(H m_a 2^m E_c) (m_a addable slots per time, E_c a component's
    elements), memory O(H 2^m E_c) codes of 1-2 bytes on top of the stage tables (one-step
    delay n = 10, H = 50: 50 components of E_c = 10; turn-based n = 5, H = 50: one of
    E = 250, 2^15 states, about 400 MB).  The envelope: with one price per element the lower
    hull of the Pareto points (no further DP); with per-agent prices 2p - 1 shortest paths
    (p pieces), O(H m 2^m) each.  ``exhaustive``: every schedule (up to
    :data:`MAX_BUDGET_EXHAUSTIVE`).  ``bounded``: Lagrangian prices on the bounded search,
    ``time_limit`` (default :data:`~jcco_jax.search.bounded.DEFAULT_TIME_LIMIT`) shared by
    its calls; points and pieces carry certified lower bounds.  The points use share-at-once
    schedules (exact by dominance).

    Args:
        problem: a validated problem.
        method: ``auto``, ``exhaustive``, ``decomposition`` or ``bounded``.
        time_limit: seconds for the bounded method.
        info: the compiled structure, if the caller has it.
        check: check the paper's conditions first.
        progress: show progress (default: on a terminal).

    Returns:
        :class:`Frontier`: ``points`` (ascending elements, strictly decreasing control cost,
        each with a schedule attaining it and its bound), ``envelope`` (the pieces of
        J*(lambda) in ascending lambda with the schedule optimal on each), ``exact``.

    Example:
        >>> import jcco_jax
        >>> f = jcco_jax.frontier(jcco_jax.load_problem("examples/paper_example.json"))
        >>> [(pt.elements, round(pt.control_cost, 3)) for pt in f.points]
        [(0, 46.41), (1, 46.164), (2, 45.947), (3, 45.851), (4, 45.788)]
        >>> [round(piece.lambda_from, 4) for piece in f.envelope]
        [0.0, 0.3116, 0.4845, 1.0804, 1.2341]
    """
    setup = preamble(problem, method, info, check)
    problem = setup.compiled
    if setup.method == "bounded":
        return frontier_bounded(problem, setup, time_limit, progress)
    if setup.method == "exhaustive":
        return _frontier_exhaustive(problem, setup)
    return _frontier_decomposition(problem, setup)


def _frontier_exhaustive(problem: Problem, setup: Setup) -> Frontier:
    """Every schedule enumerated: its Pareto set, and the envelope by the parametric search
    over the enumerated lines (an exact oracle)."""
    info = setup.info
    en = enumerate_schedules(problem, True, "frontier")
    bits, ctrl = en.bits, en.control
    elems = bits @ setup.elements
    points = [FrontierPoint(elements=int(elems[j]), control_cost=float(ctrl[j]), bits=bits[j], lower=float(ctrl[j]),
                            proven_optimal=True) for j in pareto_points(elems, ctrl)]
    comm = bits @ setup.cost

    def oracle(lam):
        j = int(np.argmin(ctrl + lam * comm))
        return Line(float(ctrl[j]), float(comm[j]), bits[j], float(ctrl[j] + lam * comm[j]), lam)

    j = int(np.argmin(np.where(comm <= 0, ctrl, np.inf)))
    right = Line(float(ctrl[j]), float(comm[j]), bits[j], float(ctrl[j]), math.inf)
    full = float(ctrl[int(np.flatnonzero((bits == full_sharing_bits(info)[None]).all(1))[0])])
    pieces, evals = certified_envelope(oracle, right)
    return finish(points, pieces, method=setup.method, no_share=float(en.search.no_sharing_control), full=full,
                  E=setup.max_elements, evaluations=evals, t0=setup.t0)


def _frontier_decomposition(problem: Problem, setup: Setup) -> Frontier:
    """The budgeted DP per component (exact points); the envelope the lower hull of the
    points where every element costs the same, else the parametric search with the
    decomposition's shortest path as its exact oracle."""
    info, E = setup.info, setup.max_elements
    T = stage_tables(problem, prune=True)
    fc = frontier_costs(T, E)             # refuses in one line where the DPs do not fit
    points = exact_points(T, setup, pareto_points(np.arange(E + 1), fc.costs), fc.costs, fc.rebuild)
    oracle, rightf = decomposition_oracle(T, setup.cost)
    no_share, full = end_costs(T)
    if len({problem.problem.alpha[i - 1] for (i, t) in info.choice_obs}) == 1:
        # one price per element: comm = alpha el, the Pareto points hold every envelope line
        pieces = hull_envelope([Line(q.control_cost, float(q.bits @ setup.cost), q.bits, q.control_cost, 0.0)
                                for q in points])
        evals = 0
    else:
        pieces, evals = certified_envelope(oracle, rightf())
    return finish(points, pieces, method=setup.method, no_share=no_share, full=full, E=E, evaluations=evals,
                  t0=setup.t0)
