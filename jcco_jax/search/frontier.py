"""The communication-control trade-off: the exact Pareto frontier, J*(lambda), budgets.

* :func:`frontier` -- every Pareto point (elements, least control cost) over all open-loop
  schedules, each with a schedule attaining it, and the lower envelope
  J*(lambda) = min_S c(S) + lambda comm(S) with its exact breakpoints (docs/frontier.md);
* :func:`budget_search` -- the best schedule with at most K shared elements in all and/or at
  most K_h added at each time h.

Methods: ``decomposition`` (exact: the budgeted dynamic program of :mod:`jcco_jax.core.budget`
on the decomposition's stage tables; J*(lambda) by the parametric (Eisner-Severance)
search, one shortest path per evaluation); ``exhaustive`` (every schedule enumerated, the
oracle for small problems); ``bounded`` (past the decomposition's reach: Lagrangian prices
on the bounded search, every point with a certified lower bound; per-step budgets are
refused there); ``auto`` picks the decomposition where its tables fit.
"""

from __future__ import annotations

import math
import time
from typing import List, NamedTuple, Optional, Sequence, Tuple

import jax.numpy as jnp
import numpy as np

from ..programs import entry
from .. import certificate as cert
from .._numerics import as_jax, x64
from ..core.budget import (AddableSlots, addable_slots, budget_dp_bytes, budget_segments,
                           budget_shortest_path_segmented, reconstruct_budget_schedules, slot_weights)
from ..core.dp import costs_from_tables, reconstruct_schedule, shortest_path
from ..core.lqr import centralized_riccati
from ..core.team import decomposition_tables, max_slots, stage_index, stage_value_tables
from ..errors import ProblemError
from ..problem import Problem
from ..schedule import full_sharing_bits, index_to_bits, schedule_count
from ..structure import InfoStructure, compile_structure, require_conditions
from .exhaustive import second_opinion
from .envelope import Line, Piece, certified_envelope, hull_envelope, pareto_points, piece_proven
from .result import Method, SearchResult, StopReason

__all__ = ["FrontierPoint", "EnvelopePiece", "Frontier", "frontier", "budget_search", "parse_budget_per_step",
           "check_budget", "option_elements", "pareto_points", "hull_envelope", "FRONTIER_METHODS",
           "MAX_BUDGET_EXHAUSTIVE"]

FRONTIER_METHODS = ("auto", "exhaustive", "decomposition", "bounded")
#: Schedules a budgeted or frontier enumeration (``--method exhaustive``) holds at most.
MAX_BUDGET_EXHAUSTIVE = 1 << 20
#: Prices a bounded budget search tries at most (bisection: float64 has no more to resolve)
_MAX_PRICES = 64


class FrontierPoint(NamedTuple):
    """One Pareto point: least control cost with at most ``elements`` shared elements.

    bits: (k,) a schedule attaining it (spec order); lower: a proven lower bound on the
    least control cost at this element count (= control_cost where proven)."""

    elements: int
    control_cost: float
    bits: np.ndarray
    lower: float
    proven_optimal: bool


class EnvelopePiece(NamedTuple):
    """J*(lambda) = control_cost + lambda communication_cost for lambda_from <= lambda <=
    lambda_to (inf for the last piece); bits: the schedule optimal there; lower: a proven
    lower bound on J* at ``lambda_eval`` (= lambda_from); lower_to: one at lambda_to (the
    last piece: on J*'s limit); proven_optimal: J* is this line over the whole piece (both
    ends proven, :func:`~jcco_jax.search.envelope.piece_proven`)."""

    lambda_from: float
    lambda_to: float
    control_cost: float
    communication_cost: float
    bits: np.ndarray
    lower: float
    lambda_eval: float
    proven_optimal: bool
    lower_to: float = -math.inf


class Frontier(NamedTuple):
    """points: Pareto set in ascending elements, strictly decreasing control cost;
    envelope: pieces of J*(lambda) in ascending lambda; method; exact (every point and piece
    proven, and the points complete); max_elements: elements of sharing every observation;
    evaluations: oracle calls (the bounded method: distinct bounded searches); seconds;
    points_complete: every element count between two points is proven to have the first's
    least control cost (no Pareto point missing)."""

    points: List[FrontierPoint]
    envelope: List[EnvelopePiece]
    method: str
    exact: bool
    no_sharing_control: float
    full_sharing_control: float
    max_elements: int
    evaluations: int
    seconds: float
    points_complete: bool = True


# ----------------------------------------------------------------------------- input


def check_budget(budget, what: str = "--budget") -> int:
    """A total budget: a non-negative integer (one-line ProblemError otherwise)."""
    if isinstance(budget, bool) or budget is None:
        raise ProblemError(f"{what}: expected a non-negative integer number of elements, got {budget!r}")
    try:
        v = float(budget)
    except (TypeError, ValueError):
        raise ProblemError(f"{what}: expected a non-negative integer number of elements, got {budget!r}") from None
    if not math.isfinite(v) or v != int(v) or v < 0:
        raise ProblemError(f"{what}: expected a non-negative integer number of elements, got {budget!r}")
    return int(v)


def parse_budget_per_step(spec, horizon: int) -> Tuple[int, ...]:
    """K (every step) or K_1,...,K_H (a string "3" / "1,0,2" or a number / sequence) -> H ints."""
    if isinstance(spec, str):
        parts = [p.strip() for p in spec.split(",")]
        vals = []
        for p in parts:
            try:
                vals.append(float(p))
            except ValueError:
                raise ProblemError(f"--budget-per-step: expected K or K_1,...,K_{horizon} (integers >= 0), "
                                   f"got {spec!r}") from None
    elif np.isscalar(spec) or isinstance(spec, (int, float)):
        vals = [spec]
    else:
        vals = list(spec)
    if len(vals) == 1:
        vals = vals * horizon
    if len(vals) != horizon:
        raise ProblemError(f"--budget-per-step: {len(vals)} values for a horizon of {horizon} "
                           f"(give one K or exactly {horizon})")
    return tuple(check_budget(v, "--budget-per-step") for v in vals)


def option_elements(info: InfoStructure) -> np.ndarray:
    """(k,) int: elements d_y^i of each option."""
    return np.array([info.obs_dims[o.agent - 1] for o in info.options], dtype=np.int64)


def _max_elements(info: InfoStructure) -> int:
    return int(sum(info.obs_dims[i - 1] for (i, t) in info.choice_obs))


# ----------------------------------------------------------------------------- exact: tables


class _Tables(NamedTuple):
    info: InfoStructure
    tab: object
    const: object
    f: object
    weight: np.ndarray
    m: int


def _tables(problem: Problem, info: InfoStructure, prune: bool) -> _Tables:
    tab = decomposition_tables(info, problem.alpha, prune)
    params, layout = as_jax(problem.params), as_jax(info.layout)
    _, Lam, K = centralized_riccati(params)
    const, f = stage_value_tables(params, layout, stage_index(info, tab, Lam, K))
    return _Tables(info, tab, const, f, slot_weights(info, tab), tab.real.shape[1])


def _control(T: _Tables, bits) -> np.ndarray:
    """Control costs (B,) of bits (B, k), re-costed from the stage tables in chunks of rows."""
    b = np.asarray(bits).reshape(-1, T.info.n_options)
    contrib = jnp.asarray(T.tab.contrib)
    step = max(1, min(len(b), (1 << 25) // max(1, b.shape[1])))       # at most 256 MiB of float64 bits a chunk
    return np.concatenate([np.asarray(costs_from_tables(T.const, T.f, contrib, jnp.asarray(b[a:a + step], jnp.int64)))
                           for a in range(0, len(b), step)]) if len(b) else np.zeros(0)


def _require_dp_memory(info: InfoStructure, m: int, E: int, A: int, what: str, m_a: int = 16, copies: int = 1,
                       segments=None) -> None:
    from ..limits import decomposition_estimate, require_memory
    require_memory(f"{what}: the budgeted dynamic program (H = {info.horizon}, 2^{m} states, {E + 1} budget "
                   f"levels, {A} per-step levels)", copies * budget_dp_bytes(info.horizon, m, E, A, m_a, segments)
                   + decomposition_estimate(info).bytes, "use a smaller budget or --method bounded")


def _jnp_add(add: AddableSlots) -> AddableSlots:
    return AddableSlots(*(jnp.asarray(x) for x in add))


def _components(tab) -> List[Tuple[int, int]]:
    """Maximal runs of times [a, b) linked by slots that continue (0-based): the frontier of
    the whole is the min-plus convolution of the runs' frontiers (they share no state)."""
    nxt, real = np.asarray(tab.nxt), np.asarray(tab.real)
    H = nxt.shape[0]
    out, a = [], 0
    for h in range(H):
        if not np.any((nxt[h] >= 0) & (real[h] > 0)):
            out.append((a, h + 1))
            a = h + 1
    if a < H:
        out.append((a, H))
    return out


def _frontier_components(T: _Tables, E: int):
    """c_e, e = 0..E, by the budgeted DP on each component (vmapped over components of one
    shape) and a min-plus convolution over the components; and ``rebuild(budgets)`` -> bits."""
    import jax
    H, m = T.tab.real.shape
    add = addable_slots(T.tab, T.weight, np.zeros((H, m)))
    zero_w = np.zeros_like(add.weight)
    comps = _components(T.tab)
    E_c = [int(add.weight[a:b].sum()) for a, b in comps]
    groups: dict = {}
    for j, (a, b) in enumerate(comps):
        groups.setdefault((b - a, E_c[j]), []).append(j)
    stack = lambda x, js: np.stack([np.asarray(x)[comps[j][0]:comps[j][1]] for j in js])     # noqa: E731
    # fewer budget levels where less is left to spend (the group's largest remaining budget)
    segs = {key: budget_segments(stack(add.weight, js), key[1]) for key, js in groups.items()}
    from ..limits import decomposition_estimate, require_memory
    need = sum(len(js) * budget_dp_bytes(L, m, Ec, 1, T.info.agents, segs[(L, Ec)]) for (L, Ec), js in groups.items())
    plural = "s" if len(comps) != 1 else ""
    require_memory(f"frontier: the budgeted dynamic program ({len(comps)} component{plural} of times, 2^{m} states, "
                   f"up to {max(E_c) + 1} budget levels)", need + decomposition_estimate(T.info).bytes,
                   "use --method bounded")
    W = [None] * len(comps)
    codes = [None] * len(comps)
    f = jnp.asarray(T.f)
    for (L, Ec), js in groups.items():
        sl = lambda x: jnp.asarray(stack(x, js))                                                 # noqa: E731
        run = jax.vmap(lambda f_, n_, r_, p_, pr_, tw_: budget_shortest_path_segmented(
            f_, n_, r_, AddableSlots(p_, pr_, jnp.zeros_like(p_)), tw_, jnp.zeros(L, jnp.int64), m=m, E=Ec,
            segments=segs[(L, Ec)], A=1))
        W1, code = run(sl(f), sl(T.tab.nxt), sl(T.tab.real), sl(add.pos), sl(add.price), sl(add.weight))
        W1, code = np.asarray(W1), [np.asarray(c) for c in code]
        for q, j in enumerate(js):
            W[j], codes[j] = W1[q], tuple(c[q] for c in code)
    # min-plus convolution over the components ("at most" functions stay "at most")
    G = np.zeros(1)
    args = []
    for j in range(len(comps)):
        n_new = min(E, len(G) - 1 + E_c[j]) + 1
        cand = np.full((n_new, E_c[j] + 1), np.inf)
        for x in range(E_c[j] + 1):
            e = np.arange(x, n_new)
            cand[x:, x] = G[np.minimum(e - x, len(G) - 1)] + W[j][x]
        arg = np.argmin(cand, axis=1)
        G = cand[np.arange(n_new), arg]
        args.append(arg)
    G = np.concatenate([G, np.full(E + 1 - len(G), G[-1])]) if len(G) < E + 1 else G[:E + 1]

    def rebuild(budgets):
        e = np.minimum(np.asarray(budgets, np.int64), [len(a) - 1 for a in args][-1] if args else 0)
        bits = np.zeros((len(e), T.info.n_options), dtype=np.int8)      # each component sets its own columns
        for j in range(len(comps) - 1, -1, -1):
            e = np.minimum(e, len(args[j]) - 1)
            x = args[j][e]
            reconstruct_budget_schedules(T.info, T.tab, add._replace(weight=zero_w), codes[j], add.weight,
                                         x, start=comps[j][0], out=bits)
            e = e - x
        return bits

    return T.const + G, rebuild


def _decomposition_oracle(T: _Tables, option_cost):
    nxt, real, price0 = jnp.asarray(T.tab.nxt), jnp.asarray(T.tab.real), jnp.asarray(T.tab.price)

    def checked(minimum: float, value: float) -> float:
        """The DP's minimum is the bound; its schedule must re-cost to it (else refused)."""
        if not cert.agree(value, minimum, 0.1 * cert.GAP_RTOL):
            raise ProblemError("numerical failure: the frontier's shortest path and its schedule disagree "
                               "(check the problem's scaling)")
        return minimum

    def oracle(lam: float) -> Line:
        rest, best, _ = shortest_path(T.f, price0 * lam, nxt, real, T.m)
        bits = reconstruct_schedule(T.info, T.tab, np.asarray(best))
        c = float(_control(T, bits)[0])
        q = float(bits @ option_cost)
        return Line(c, q, bits, checked(float(T.const + rest), c + lam * q), lam)

    def right() -> Line:
        p = np.where(np.asarray(T.tab.price) > 0, np.inf, T.tab.price)
        rest, best, _ = shortest_path(T.f, jnp.asarray(p), nxt, real, T.m)
        bits = reconstruct_schedule(T.info, T.tab, np.asarray(best))
        c = float(_control(T, bits)[0])
        return Line(c, float(bits @ option_cost), bits, checked(float(T.const + rest), c), math.inf)

    return oracle, right


def _full_no(T: _Tables) -> Tuple[float, float]:
    H = T.info.horizon
    full = np.array([(1 << len(T.info.slots[h])) - 1 for h in range(1, H + 1)])
    return (float(T.const + jnp.sum(T.f[:, 0])), float(T.const + jnp.sum(T.f[jnp.arange(H), jnp.asarray(full)])))


# ----------------------------------------------------------------------------- frontier


def _choose(info: InfoStructure, method: str, what: str) -> str:
    from ..limits import decomposition_estimate, require_decomposition, require_exhaustive
    if method not in FRONTIER_METHODS:
        raise ProblemError(f"method: expected one of {', '.join(FRONTIER_METHODS)}, got {method!r}")
    if method == "decomposition":
        require_decomposition(info)
    if method == "exhaustive":
        require_exhaustive(info, what=f"{what} with --method exhaustive")
    if method != "auto":
        return method
    return "decomposition" if decomposition_estimate(info).fits and max_slots(info) <= 22 else "bounded"


def _require_enumerable(info: InfoStructure, prune: bool, what: str) -> int:
    N = schedule_count(info, prune)
    if N > MAX_BUDGET_EXHAUSTIVE:
        raise ProblemError(f"{what} with --method exhaustive: {N:,} schedules, more than the "
                           f"{MAX_BUDGET_EXHAUSTIVE:,} a budgeted enumeration holds; use --method decomposition "
                           "(or auto)")
    return N


def _enumerate(problem: Problem, info: InfoStructure, prune: bool, what: str):
    """(bits (N, k), control (N,)) of every schedule by the exhaustive search."""
    from .exhaustive import exhaustive_search
    _require_enumerable(info, prune, what)
    ex = exhaustive_search(problem, keep_all=True, progress=False, info=info, prune=prune, check=False)
    bits = np.asarray(index_to_bits(info, np.arange(len(ex.control_costs)), prune=prune)).astype(int)
    second_opinion(problem, info, bits, np.asarray(ex.control_costs))
    return bits, np.asarray(ex.control_costs), ex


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
    ``time_limit`` (default 60 s) shared by its calls; points and pieces carry certified
    lower bounds.  The points use share-at-once schedules (exact by dominance).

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
    t0 = time.perf_counter()
    if check:
        require_conditions(problem)
    info = info or compile_structure(problem)
    method = _choose(info, method, "frontier")
    E = _max_elements(info)
    el = option_elements(info)
    cost = np.asarray(info.layout.option_cost)
    if method == "bounded":
        return _frontier_bounded(problem, info, time_limit, progress, t0)
    if method == "exhaustive":
        bits, ctrl, ex = _enumerate(problem, info, True, "frontier")
        elems = bits @ el
        keep = pareto_points(elems, ctrl)
        points = [FrontierPoint(int(elems[j]), float(ctrl[j]), bits[j], float(ctrl[j]), True) for j in keep]
        comm = bits @ cost

        def oracle(lam):
            j = int(np.argmin(ctrl + lam * comm))
            return Line(float(ctrl[j]), float(comm[j]), bits[j], float(ctrl[j] + lam * comm[j]), lam)

        zero = np.where(comm <= 0, ctrl, np.inf)
        j = int(np.argmin(zero))
        right = Line(float(ctrl[j]), float(comm[j]), bits[j], float(ctrl[j]), math.inf)
        no_share = float(ex.no_sharing_control)
        full = float(ctrl[int(np.flatnonzero((bits == full_sharing_bits(info)[None]).all(1))[0])])
    else:
        T = _tables(problem, info, prune=True)
        c, rebuild = _frontier_components(T, E)             # refuses in one line where the DPs do not fit
        keep = pareto_points(np.arange(E + 1), c)
        allbits = rebuild(keep)
        ctrl = _control(T, allbits)
        points = []
        for j, e in enumerate(keep):
            if not cert.agree(ctrl[j], c[e]) or int(allbits[j] @ el) > e:
                raise ProblemError("numerical failure: the frontier's dynamic program and its schedule disagree "
                                   "(check the problem's scaling)")
            points.append(FrontierPoint(int(allbits[j] @ el), float(ctrl[j]), allbits[j], float(ctrl[j]), True))
        oracle, rightf = _decomposition_oracle(T, cost)
        right = rightf()
        no_share, full = _full_no(T)
        unit = {problem.alpha[i - 1] for (i, t) in info.choice_obs}
        if len(unit) == 1:      # one price per element: comm = alpha el, the Pareto points hold every envelope line
            pieces = hull_envelope([Line(q.control_cost, float(q.bits @ cost), q.bits, q.control_cost, 0.0)
                                    for q in points])
            return _exact_frontier(points, pieces, method, no_share, full, E, 0, t0)
    pieces, evals = certified_envelope(oracle, right)
    return _exact_frontier(points, pieces, method, no_share, full, E, evals, t0)


def _exact_frontier(points, pieces, method, no_share, full, E, evals, t0) -> Frontier:
    env = _pieces(pieces)
    exact = all(p.proven_optimal for p in points) and all(p.proven_optimal for p in env)
    return Frontier(points=points, envelope=env, method=method, exact=exact, no_sharing_control=no_share,
                    full_sharing_control=full, max_elements=E, evaluations=evals, seconds=time.perf_counter() - t0)


def _pieces(pieces: Sequence[Piece]) -> List[EnvelopePiece]:
    return [EnvelopePiece(p.lo, p.hi, p.line.control, p.line.comm, p.line.bits, p.lower_lo, p.lo, piece_proven(p),
                          p.lower_hi) for p in pieces]


# ----------------------------------------------------------------------------- bounded (Lagrangian)


def _scaled(problem: Problem, alpha) -> Problem:
    return problem._replace(alpha=tuple(float(a) for a in alpha))


def _bounded_call(problem: Problem, alpha, time_limit, progress):
    from .bounded import bounded_search
    p = _scaled(problem, alpha)
    res, _ = bounded_search(p, time_limit=time_limit, check=False, progress=progress)
    lower = res.best_total if res.lower_bound is None else min(res.lower_bound, res.best_total)
    return res, lower


def _frontier_bounded(problem: Problem, info: InfoStructure, time_limit, progress, t0) -> Frontier:
    """Past the decomposition: Lagrangian lines from the bounded search (docs/frontier.md).

    Points: at a uniform price mu per element the bounded search gives a schedule and a
    proven L(mu) <= min_S c(S) + mu el(S), so every element count e has c_e >= L(mu) - mu e
    (weak duality), c_e >= the full-sharing control cost and c_e >= c_e' for e' > e; the
    prices are chosen by the parametric search over mu.  A point is proven where its bound
    meets its cost, and the points are complete where every e between two points is.
    Envelope: the certified parametric search (:func:`~.envelope.certified_envelope`) at
    prices lambda alpha_i; its right end is the least control among schedules of no
    communication cost, found and bounded by a bounded search in which every priced
    observation costs more than sharing can save.  Both run until the time limit: what is
    not proven then is said so (``exact`` false), never closed silently."""
    from .bounded import DEFAULT_TIME_LIMIT
    limit = DEFAULT_TIME_LIMIT if time_limit is None else float(time_limit)
    deadline = t0 + limit
    E = _max_elements(info)
    el = option_elements(info)
    cost = np.asarray(info.layout.option_cost)
    n = info.agents
    per = max(0.5, limit / (2 * max(4, min(24, 2 * E + 1))))     # one search's share of the limit
    memo: dict = {}

    def search(alpha):
        key = tuple(float(a) for a in alpha)
        if key not in memo:
            memo[key] = _bounded_call(problem, key, max(0.2, min(per, deadline - time.perf_counter())), progress)
        return memo[key]

    res0, _ = search([0.0] * n)
    no_share, full = res0.no_sharing_control, res0.full_sharing_control
    zero = np.zeros(info.n_options, dtype=int)
    half = t0 + 0.5 * limit
    points, complete = _bounded_points(search, info, no_share, full, E, el, lambda: time.perf_counter() >= half)

    def env_oracle(lam):
        res, lower = search([a * lam for a in problem.alpha])
        return Line(res.best_control, float(res.best_bits @ cost), res.best_bits, lower, lam)

    right = Line(no_share, 0.0, zero, no_share, math.inf)
    free = [a == 0 for a in problem.alpha]
    if any(free[i - 1] for (i, t) in info.choice_obs) and no_share > full:
        # every priced element costs more than all sharing can save: the optimum there is
        # the least control over the schedules of no communication cost, with a proven bound
        M = 2.0 * (no_share - full)
        res, lower = search([0.0 if f else M for f in free])
        if float(res.best_bits @ cost) == 0:
            right = Line(res.best_control, 0.0, res.best_bits, lower, math.inf)
        else:
            right = right._replace(lower=lower)
    pieces, _ = certified_envelope(env_oracle, right, lambda: time.perf_counter() >= deadline)
    env = _pieces(pieces)
    exact = complete and all(p.proven_optimal for p in points) and all(p.proven_optimal for p in env)
    return Frontier(points=points, envelope=env, method="bounded", exact=exact, no_sharing_control=no_share,
                    full_sharing_control=full, max_elements=E, evaluations=len(memo),
                    seconds=time.perf_counter() - t0, points_complete=complete)


def _bounded_points(search, info: InfoStructure, no_share: float, full: float, E: int, el, expired):
    """The Pareto points from the bounded searches at uniform prices per element, each with
    its weak-duality bound; and whether they are complete (every element count proven)."""
    n = info.agents
    zero = np.zeros(info.n_options, dtype=int)
    found: List[Tuple[np.ndarray, float]] = [(zero, no_share)]
    duals: List[Tuple[float, float]] = []       # (mu, L(mu))

    def oracle(mu):
        res, lower = search([mu] * n)
        found.append((np.asarray(res.best_bits), res.best_control))
        duals.append((mu, lower))
        return Line(res.best_control, float(res.best_bits @ el), res.best_bits, lower, mu)

    # no element shared: no sharing, exactly (its cost is computed, not bounded)
    certified_envelope(oracle, Line(no_share, 0.0, zero, no_share, math.inf), expired)
    bits = np.array([b for b, _ in found])
    ctrl = np.array([c for _, c in found])
    elems = bits @ el
    e = np.arange(E + 1)
    lb = np.full(E + 1, full, dtype=np.float64)            # c_e >= c_E = the full-sharing control
    for mu, L in duals:
        lb = np.maximum(lb, L - mu * e)
    lb[0] = max(lb[0], no_share)                            # c_0: no sharing, exact
    lb = np.maximum.accumulate(lb[::-1])[::-1]              # c_e >= c_e' for e' > e
    keep = pareto_points(elems, ctrl)
    points, complete = [], True
    for q, j in enumerate(keep):
        k = int(elems[j])
        nxt = int(elems[keep[q + 1]]) if q + 1 < len(keep) else E + 1
        points.append(FrontierPoint(k, float(ctrl[j]), bits[j], float(lb[k]), cert.proven(lb[k], ctrl[j])))
        complete &= all(cert.proven(lb[x], ctrl[j]) for x in range(k, nxt))
    return points, bool(complete)


# ----------------------------------------------------------------------------- budgets


def _budget_levels(K: int, E_total: int) -> int:
    """The DP's static budget size for a budget K: every level up to E_total where that is
    small (one compilation serves every K), else K rounded up to a power of two."""
    K = min(K, E_total)
    if E_total <= 256:
        return E_total
    return min(E_total, 1 << max(0, (K - 1).bit_length())) if K > 0 else 0


@entry
@x64
def budget_search(problem: Problem, *, budget: Optional[int] = None, budget_per_step=None, method: str = "auto",
                  time_limit: Optional[float] = None, info: Optional[InfoStructure] = None, check: bool = True,
                  progress: Optional[bool] = None) -> SearchResult:
    """The least total cost over schedules with at most ``budget`` shared elements in all and
    at most ``budget_per_step`` (K or (K_1..K_H)) added at each time (docs/frontier.md).

    ``decomposition`` (exact): the budgeted DP, time O(H m 2^m (K+1) A), memory
    O(H 2^m (K+1)) (A = max K_h + 1; per-step budgets search every share time: no pruning);
    ``exhaustive``: every schedule (up to :data:`MAX_BUDGET_EXHAUSTIVE`); ``bounded`` (total
    budget only): Lagrangian prices alpha_i + mu on the bounded search, the best feasible
    schedule found with a certified lower bound max_mu L(mu) - mu K.
    """
    t0 = time.perf_counter()
    if check:
        require_conditions(problem)
    info = info or compile_structure(problem)
    H = info.horizon
    K = None if budget is None else check_budget(budget)
    caps = None if budget_per_step is None else parse_budget_per_step(budget_per_step, H)
    what = "--budget" if caps is None else "--budget-per-step"
    method = _choose(info, method, what)
    el = option_elements(info)
    cost = np.asarray(info.layout.option_cost)
    stage_of = np.array([o.share_time for o in info.options], dtype=np.int64)

    def feasible(bits):
        bits = np.atleast_2d(bits)
        ok = np.ones(len(bits), bool)
        if K is not None:
            ok &= bits @ el <= K
        if caps is not None:
            for h in range(1, H + 1):
                ok &= bits @ (el * (stage_of == h)) <= caps[h - 1]
        return ok

    tag = ", ".join(x for x in (None if K is None else f"budget {K}",
                                None if caps is None else "per-step budget " + ",".join(map(str, caps))) if x)
    if method == "exhaustive":
        bits, ctrl, ex = _enumerate(problem, info, caps is None, what)
        tot = np.where(feasible(bits), ctrl + bits @ cost, np.inf)
        j = int(np.argmin(tot))
        return SearchResult(best_bits=bits[j], best_total=float(tot[j]), best_control=float(ctrl[j]),
                            no_sharing_control=float(ex.no_sharing_control), evaluated=len(ctrl),
                            method=Method.EXHAUSTIVE, detail=f"({tag})", control_costs=None, total_costs=None,
                            seconds=time.perf_counter() - t0)
    if method == "bounded":
        if caps is not None:
            return _per_step_bounded(problem, info, K, caps, time_limit, progress, t0, tag)
        return _budget_bounded(problem, info, K, time_limit, progress, t0, tag)
    prune = caps is None
    T = _tables(problem, info, prune)
    m = T.m
    E = 0 if K is None else _budget_levels(K, _max_elements(info))
    add = addable_slots(T.tab, T.weight)
    tw = add.weight if K is not None else np.zeros_like(add.weight)
    if caps is None:
        A, cap, sw = 1, np.zeros(H, np.int64), np.zeros_like(add.weight)
    else:
        sw = add.weight
        step_max = add.weight.sum(axis=1)
        cap = np.minimum(np.asarray(caps, np.int64), step_max)
        A = int(step_max.max()) + 1                  # static per structure: one compilation for every cap
    seg = budget_segments(tw, E)
    _require_dp_memory(info, m, E, A, what, m_a=add.pos.shape[1], segments=seg)
    W1, code = budget_shortest_path_segmented(T.f, jnp.asarray(T.tab.nxt), jnp.asarray(T.tab.real),
                                                  _jnp_add(add._replace(weight=sw)), jnp.asarray(tw),
                                                  jnp.asarray(cap), m=m, E=E, segments=seg, A=A)
    start = 0 if K is None else min(K, E)
    bits = reconstruct_budget_schedules(info, T.tab, add, code, tw, np.array([start]))[0]
    total = float(T.const + W1[start])
    control = float(_control(T, bits)[0])
    comm = float(bits @ cost)
    if not feasible(bits)[0] or not cert.agree(control + comm, total):
        raise ProblemError("numerical failure: the budgeted dynamic program and its schedule disagree "
                           "(check the problem's scaling)")
    no_share, full = _full_no(T)
    return SearchResult(best_bits=bits, best_total=control + comm, best_control=control, no_sharing_control=no_share,
                        evaluated=schedule_count(info, prune), method=Method.DECOMPOSITION, detail=f"({tag})", control_costs=None,
                        total_costs=None, seconds=time.perf_counter() - t0, full_sharing_control=full)


def _budget_bounded(problem: Problem, info: InfoStructure, K: int, time_limit, progress, t0, tag,
                    found: Optional[list] = None) -> SearchResult:
    """Lagrangian: for mu >= 0, min_{el(S) <= K} J(S) >= min_S J(S) + mu (el(S) - K) >= L(mu) - mu K,
    L(mu) the bounded search's certified lower bound at prices alpha_i + mu.  mu is bisected
    on the elements of the schedules found; the best feasible one is the answer."""
    from .bounded import DEFAULT_TIME_LIMIT
    limit = DEFAULT_TIME_LIMIT if time_limit is None else float(time_limit)
    deadline = t0 + limit
    el = option_elements(info)
    cost = np.asarray(info.layout.option_cost)
    best_bits = np.zeros(info.n_options, dtype=int)
    best_total, lower, no_share, full = math.inf, -math.inf, None, None
    evaluated = 0
    lo_mu, hi_mu = 0.0, None
    for s in range(_MAX_PRICES):
        # the first price gets a third of the time (its slice includes the compilation), each
        # later one a quarter of what is left
        left = max(0.2, (deadline - time.perf_counter()) / (3 if s == 0 else 4))
        mu = lo_mu if s == 0 else 0.5 * (lo_mu + hi_mu)
        res, L = _bounded_call(problem, [a + mu for a in problem.alpha], left, progress)
        evaluated += res.evaluated
        if found is not None:                # every price's best schedule (the per-step repair's starts)
            found.append(np.asarray(res.best_bits, dtype=np.int64))
        if no_share is None:
            no_share, full = res.no_sharing_control, res.full_sharing_control
            best_total = no_share            # no sharing is always within budget
            # past this price per element no schedule shares anything (no element saves more)
            hi_mu = 2.0 * max(no_share - full, 0.0)
        lower = max(lower, L - mu * K)
        e = int(res.best_bits @ el)
        if e <= K:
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
    proven = cert.proven(lower, best_total)
    comm = float(best_bits @ cost)
    return SearchResult(best_bits=best_bits, best_total=best_total, best_control=best_total - comm,
                        no_sharing_control=no_share, evaluated=evaluated, method=Method.BOUNDED, detail=f"({tag}, Lagrangian)",
                        control_costs=None, total_costs=None, seconds=time.perf_counter() - t0,
                        lower_bound=lower, proven_optimal=bool(proven), full_sharing_control=full)


def _per_step_bounded(problem: Problem, info: InfoStructure, K: Optional[int], caps, time_limit, progress, t0,
                      tag) -> SearchResult:
    """Per-step budgets past the decomposition (docs/frontier.md, section 4).

    Lower bound: moving every late share of a per-step-feasible S to its observation's own
    time keeps el(S) and comm(S) and does not raise c(S) (dominance), and the result has at
    most K' = min(K, sum_h min(K_h, E_h)) elements (E_h: the elements of the options of
    share time h): so the total-budget bound at K' (:func:`_budget_bounded`, share at once) is
    a lower bound on the per-step optimum.  Schedule: that search's best schedule repaired to
    the per-step budgets, time by time: where time h holds more than K_h elements, the shares
    of least value (each one's removal re-costed exactly, one vmapped batch) are moved to a
    later time with room where an option exists and that lowers the total, else dropped (and
    then shares of least value dropped while a total budget K is exceeded).  Every price's
    best schedule is repaired so, the least total kept.  The answer carries the certified
    gap between the two (proven only where they meet)."""
    from ..schedule import batched_control_cost
    from .bounded import DEFAULT_TIME_LIMIT
    limit = DEFAULT_TIME_LIMIT if time_limit is None else float(time_limit)
    H = info.horizon
    el = option_elements(info)
    cost = np.asarray(info.layout.option_cost)
    stage = np.array([o.share_time for o in info.options], dtype=np.int64)
    caps = np.asarray(caps, np.int64)
    E_h = np.array([int(el[stage == h].sum()) for h in range(1, H + 1)], np.int64)
    K_rel = int(np.minimum(caps, E_h).sum()) if K is None else min(int(K), int(np.minimum(caps, E_h).sum()))
    starts: list = []
    rel = _budget_bounded(problem, info, K_rel, 0.7 * limit, progress, t0, f"budget {K_rel}", found=starts)
    params, layout = as_jax(problem.params), as_jax(info.layout)
    index = {(o.agent, o.label_time, o.share_time): k for k, o in enumerate(info.options)}

    def costs(batch):
        batch = np.asarray(batch, np.float64).reshape(-1, info.n_options)
        out = []
        for a in range(0, len(batch), 32):          # fixed chunk shapes: one compilation per problem
            chunk = batch[a:a + 32]
            pad = np.concatenate([chunk, np.zeros((32 - len(chunk), chunk.shape[1]))]) if len(chunk) < 32 else chunk
            out.append(np.asarray(batched_control_cost(params, layout, jnp.asarray(pad)))[:len(chunk)])
        return np.concatenate(out) if out else np.zeros(0)

    evaluated = rel.evaluated

    def loss_without(cur, on):
        """(len(on),) control cost of cur without each share in ``on``, less that share's price."""
        nonlocal evaluated
        drops = np.repeat(cur[None], len(on), axis=0)
        drops[np.arange(len(on)), on] = 0
        evaluated += len(on)
        return costs(drops) - cost[on]

    def repair(cur):
        nonlocal evaluated
        cur = cur.copy()
        for h in range(1, H + 1):
            on = np.flatnonzero((cur == 1) & (stage == h))
            if int(el[on].sum()) <= caps[h - 1]:
                continue
            order = on[np.argsort(loss_without(cur, on))]          # least valuable first
            for o in order:
                if int(el[(cur == 1) & (stage == h)].sum()) <= caps[h - 1]:
                    break
                cur[o] = 0
                i, t = info.options[o].agent, info.options[o].label_time
                later = [index[(i, t, g)] for g in range(h + 1, H + 1) if (i, t, g) in index
                         and int(el[(cur == 1) & (stage == g)].sum()) + el[o] <= caps[g - 1]]
                if later:
                    trial = np.repeat(cur[None], len(later) + 1, axis=0)
                    trial[np.arange(1, len(later) + 1), later] = 1
                    tot = costs(trial) + trial @ cost
                    evaluated += len(trial)
                    j = int(np.argmin(tot))
                    if j > 0:
                        cur[later[j - 1]] = 1
        while K is not None and int(cur @ el) > K:  # and the total budget: the least valuable share off
            on = np.flatnonzero(cur == 1)
            cur[on[int(np.argmin(loss_without(cur, on)))]] = 0
        return cur

    # repair the best schedule of every price the relaxation tried (the unconstrained optimum
    # among them), keep the least total: within the per-step budgets by construction
    deadline = t0 + limit
    seen, best = set(), None
    for cand in [np.asarray(rel.best_bits, dtype=np.int64)] + starts:
        key = cand.tobytes()
        if key in seen or (best is not None and time.perf_counter() > deadline):
            continue
        seen.add(key)
        fixed = repair(cand)
        control = float(costs(fixed[None])[0])
        if best is None or control + float(fixed @ cost) < best[0] + float(best[1] @ cost):
            best = (control, fixed)
    control, cur = best
    comm = float(cur @ cost)
    total = control + comm
    lower = min(float(rel.lower_bound), total)
    proven = cert.proven(lower, total)
    return SearchResult(best_bits=cur, best_total=total, best_control=control, no_sharing_control=rel.no_sharing_control,
                        evaluated=evaluated, method=Method.BOUNDED,
                        detail=f"({tag}; bound: total budget {K_rel} at once, Lagrangian; schedule: repaired to the per-step budget)", control_costs=None, total_costs=None,
                        seconds=time.perf_counter() - t0, lower_bound=lower, proven_optimal=bool(proven),
                        full_sharing_control=rel.full_sharing_control)


# ----------------------------------------------------------------------------- many instances


class BatchFrontier(NamedTuple):
    """One instance's Pareto points from :func:`frontier_batch`: elements (p,) int,
    control (p,), bits (p, k) int (each attains its point)."""

    elements: np.ndarray
    control: np.ndarray
    bits: np.ndarray


def frontier_batch(info: InfoStructure, const, f) -> List[BatchFrontier]:
    """Exact Pareto frontiers of S instances of one structure in one vmapped call.

    const: (S,), f: (S, H, 2^m) the instances' stage tables (e.g. vmapped
    :func:`~jcco_jax.core.team.stage_value_tables` over stacked Params).  The budgeted DP
    (:func:`~jcco_jax.core.budget.budget_shortest_path_segmented`, price 0 on share-at-once slots)
    runs vmapped over the instances; time O(S H m 2^m E), memory O(S H 2^m E).
    """
    import jax
    tab = decomposition_tables(info, (1.0,) * info.agents, prune=True)
    H, m = tab.real.shape
    E = _max_elements(info)
    w = slot_weights(info, tab)
    add = addable_slots(tab, w, np.zeros((H, m)))
    seg = budget_segments(add.weight, E)
    _require_dp_memory(info, m, E, 1, "frontier of the instances", m_a=info.agents, copies=len(np.atleast_1d(const)),
                       segments=seg)
    per = _jnp_add(add._replace(weight=np.zeros_like(add.weight)))
    run = jax.vmap(lambda fs: budget_shortest_path_segmented(fs, jnp.asarray(tab.nxt), jnp.asarray(tab.real), per,
                                                                 jnp.asarray(add.weight), jnp.zeros(H, jnp.int64),
                                                                 m=m, E=E, segments=seg, A=1))
    W1, best = run(jnp.asarray(f))
    c = np.asarray(const)[:, None] + np.asarray(W1)
    best = [np.asarray(b) for b in best]
    el = option_elements(info)
    contrib = jnp.asarray(tab.contrib)
    out = []
    for s in range(c.shape[0]):
        keep = pareto_points(np.arange(E + 1), c[s])
        bits = reconstruct_budget_schedules(info, tab, add, tuple(b[s] for b in best), add.weight, keep)
        ctrl = np.asarray(costs_from_tables(const[s], jnp.asarray(f[s]), contrib, jnp.asarray(bits, jnp.int64)))
        if np.any(np.abs(ctrl - c[s][keep]) > 1e-9 * np.abs(ctrl)):
            raise ProblemError("numerical failure: the frontier's dynamic program and its schedule disagree "
                               "(check the problem's scaling)")
        out.append(BatchFrontier(bits @ el, ctrl, bits))
    return out


__all__ += ["BatchFrontier", "frontier_batch"]
