"""Solving a problem end to end, and the ``jcco-solution/1`` answer of the spec."""

from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import numpy as np

from .programs import CompileWatch, entry
from . import certificate as cert
from ._numerics import x64
from .errors import ProblemError
from .policy import Policy, PolicyRecursion, dense_policy_fits, optimal_policy, policy_recursion
from .problem import Problem
from .schedule import full_sharing_bits, index_to_bits, schedule_costs, schedule_count
from .search.bounded.clock import Clock, now
from .search.exhaustive import SearchResult, exhaustive_search, second_opinion
from .prepared import Compiled, prepared
from .status import Status
from .structure import InfoStructure

__all__ = ["Solution", "solve", "choose_method", "METHODS", "Finish", "warm_finish", "search_seconds",
           "FINISH_SAFETY", "FINISH_MARGIN"]


class Solution(NamedTuple):
    """The optimal open-loop schedule of a problem with its optimal control strategy
    (``compiled``: the preparation the solve used, for the calls that follow it)."""

    problem: Problem
    info: InfoStructure
    search: SearchResult
    bits: np.ndarray
    control_cost: float
    communication_cost: float
    total_cost: float
    policy: Optional[Policy]
    recursion: Optional[PolicyRecursion] = None
    compiled: Optional[Compiled] = None


METHODS = ("auto", "exhaustive", "decomposition", "bounded")


def choose_method(info: InfoStructure, method: str = "auto", seconds: Optional[float] = None) -> str:
    """``auto``: the decomposition (exact whenever the paper's conditions hold) where its
    tables fit this machine's memory and its estimated time is short (at most
    :data:`AUTO_DECOMPOSITION_SECONDS`), and, under a time limit (``seconds``: the time it
    leaves), where its compilation and run, estimated on this machine now, take at most half
    of that (:func:`~jcco_jax.limits.decomposition_in_time`); else the bounded search (exact
    where it proves optimality, else a certified gap).  An explicit method that cannot
    finish is refused in one line (:mod:`jcco_jax.limits`)."""
    from .limits import decomposition_estimate, decomposition_in_time, require_decomposition, require_exhaustive
    if method not in METHODS:
        raise ProblemError(f"method={method!r}: expected one of {', '.join(map(repr, METHODS))}")
    if method == "exhaustive":
        require_exhaustive(info)
    elif method == "decomposition":
        require_decomposition(info)
    if method != "auto":
        return method
    est = decomposition_estimate(info)
    if not est.fits or est.seconds > AUTO_DECOMPOSITION_SECONDS:
        return "bounded"
    return "decomposition" if seconds is None or decomposition_in_time(info, seconds) else "bounded"


#: exhaustive answers with at most this many schedules have every cost re-costed by the decomposition
SECOND_OPINION_ALL = 1 << 16
#: ``auto`` prefers the bounded search where the decomposition's estimated time is longer.
AUTO_DECOMPOSITION_SECONDS = 30.0
#: a time-limited solve keeps this many times its policy's measured run time at the end of
#: the limit, plus :data:`FINISH_MARGIN` seconds (the answer's assembly and checks)
FINISH_SAFETY = 1.5
FINISH_MARGIN = 0.05


class Finish(NamedTuple):
    """What the end of a time-limited solve keeps for itself (docs/bounded.md, "The time
    limit is kept").  warm: the seconds the warm-up took (compiling and running, once, the
    policy's programs on the no-sharing schedule); run: of these, the run's (the warm-up less
    its tracing and compilation); reserve: the seconds kept at the end of the limit for the
    final policy, ``FINISH_SAFETY * run + FINISH_MARGIN``."""

    warm: float
    run: float
    reserve: float


@entry
@x64
def solve(problem: Problem, *, method: str = "auto", prune: bool = False, keep_all: bool = False,
          progress: Optional[bool] = None, chunk_size: Optional[int] = None, policy: bool = True,
          time_limit: Optional[float] = None, gap: float = 0.0, recursion: bool = False,
          budget: Optional[int] = None, budget_per_step=None) -> Solution:
    """Check the paper's conditions, find the optimal schedule, and build the optimal policy.

    The methods: ``exhaustive`` (Theorem 4 on every schedule), ``decomposition`` (the
    per-time dynamic program, docs/decomposition.md), ``bounded`` (branch and bound with a
    certified lower bound, docs/bounded.md) or ``auto`` (:func:`choose_method`).  The policy
    is given in the spec's dense form where its tables fit half the memory budget
    (:func:`~jcco_jax.policy.dense_policy_fits`), in recursive form
    (:func:`~jcco_jax.policy.policy_recursion`, O(H) memory) where they do not or with
    ``recursion``; either form's cost is checked against the search's.  A budget restricts
    the schedules (:func:`~jcco_jax.search.frontier.budget_search`, docs/frontier.md).

    Args:
        problem: a validated problem.
        method: ``auto``, ``exhaustive``, ``decomposition`` or ``bounded``.
        prune: only schedules that share each observation at its own time or never (exact).
        keep_all: keep every schedule's costs.
        progress: say on standard error what is happening (preparing, the programs being
            compiled, then the search's progress bar; default: where it is a terminal).
        chunk_size: schedules per batch of the exhaustive search.
        policy: build the optimal strategy (False: skip it, for huge problems).
        time_limit, gap: where a bounded search runs (plain or budgeted), the whole call
            answers within ``time_limit`` seconds (default
            :data:`~jcco_jax.search.bounded.DEFAULT_TIME_LIMIT`): the search gets what the
            preparation and the policy leave (:func:`warm_finish`, :func:`search_seconds`;
            docs/bounded.md, "The time limit is kept"), or stops at certified relative gap
            ``gap``.  The exact methods are not stopped; ``auto`` picks the decomposition
            only where its estimated compilation and run on this machine now take at most
            half of what is left (:func:`choose_method`), and where it would still end past
            the limit, stops it between runs of its stage tables and answers by the bounded
            search with the time left.
        recursion: give the policy in recursive form too.
        budget: at most this many shared elements in all.
        budget_per_step: at most K (or K_h, one per time) shared elements at each time.

    Returns:
        :class:`Solution`: ``bits`` (the optimal schedule, spec order), ``control_cost``,
        ``communication_cost``, ``total_cost``, ``search`` (the search's result with its
        bound), ``policy`` and/or ``recursion``.

    Example:
        >>> import jcco_jax
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> sol = jcco_jax.solve(p)
        >>> [int(b) for b in sol.bits], round(sol.control_cost, 3), round(sol.total_cost, 3)
        ([1, 0, 0, 1], 45.947, 46.347)
        >>> [int(b) for b in jcco_jax.solve(p, budget=1).bits]      # at most one shared element
        [1, 0, 0, 0]
    """
    call = _Call(method=method, prune=prune, keep_all=keep_all, progress=progress, chunk_size=chunk_size,
                 policy=policy, gap=gap, recursion=recursion, budget=budget, budget_per_step=budget_per_step)
    start = now()
    limit = None if time_limit is None else Clock.started(time_limit).limit    # refused here if not seconds >= 0
    status = Status(progress).watch()
    try:
        return _answer(problem, call, start, limit, status)
    finally:
        status.close()


class _Call(NamedTuple):
    """What a :func:`solve` call asked for (its arguments but the problem and the limit)."""

    method: str
    prune: bool
    keep_all: bool
    progress: Optional[bool]
    chunk_size: Optional[int]
    policy: bool
    gap: float
    recursion: bool
    budget: Optional[int]
    budget_per_step: object


def _answer(problem, call: _Call, start: float, limit: Optional[float], status: Status) -> Solution:
    """The solve after its clock started: prepare, (under a limit, warm the finish,) choose,
    search, finish."""
    if not isinstance(problem, Compiled):
        status.say("preparing: checking the conditions, compiling the structure")
    c = prepared(problem)
    budgeted = call.budget is not None or call.budget_per_step is not None
    if budgeted:
        _budget_arguments(call.keep_all, call.prune, call.budget_per_step)
    # auto under a limit: the finish's reserve first, so that the choice counts it
    finish = warm_finish(c, call.policy, call.recursion, status) if (
        call.method == "auto" and not budgeted and limit is not None) else None
    chosen = _method(c, call.method, budgeted, call.budget_per_step, limit, start, finish)
    left = _search_limit(c, chosen, limit, start, call, status, finish)
    status.say(f"searching ({chosen})")
    if budgeted:
        search = _budgeted(c, call.budget, call.budget_per_step, call.method, call.prune, call.keep_all, left,
                           call.progress)
    elif finish is not None and chosen == "decomposition":
        search = _decomposition_in_time(c, call, limit, start, finish, status)
    else:
        search = _search(c, chosen, call, left)
    status.watch().say("building the policy" if call.policy else "finishing")
    return _finish(c, search, call.policy, call.recursion)


def _method(c: Compiled, method: str, budgeted: bool, budget_per_step, limit, start: float,
            finish: Optional[Finish]) -> str:
    """The search that will run (``auto`` resolved; the time left, where limited, counts,
    less the finish's reserve where it was warmed)."""
    if budgeted:
        from .search.frontier.preamble import frontier_method
        return frontier_method(c.info, method, "budget=" if budget_per_step is None else "budget_per_step=")
    if limit is None:
        return choose_method(c.info, method)
    left = max(0.0, limit - (now() - start)) if finish is None else search_seconds(limit, start, finish)
    return choose_method(c.info, method, left)


def _search_limit(c: Compiled, chosen: str, limit, start: float, call: _Call, status: Status,
                  finish: Optional[Finish] = None) -> Optional[float]:
    """The seconds the bounded search may take (None where another method runs: those are
    exact and not stopped): what the limit (default
    :data:`~jcco_jax.search.bounded.DEFAULT_TIME_LIMIT`) leaves after the time spent so far
    and the finish's reserve (:func:`warm_finish`, run now unless ``finish`` is given)."""
    if chosen != "bounded":
        return limit
    from .search.bounded import DEFAULT_TIME_LIMIT
    if finish is None:
        finish = warm_finish(c, call.policy, call.recursion, status)
    return search_seconds(DEFAULT_TIME_LIMIT if limit is None else limit, start, finish)


def _decomposition_in_time(c: Compiled, call: _Call, limit: float, start: float, finish: Finish,
                           status: Status) -> SearchResult:
    """``auto``'s decomposition under a limit: its stage tables in runs of times where its
    estimate is long (:func:`~jcco_jax.limits.decomposition_in_runs`), stopped before a run that
    would carry past the limit less the finish's reserve; then the bounded search with the
    time left, whose certified bound is the answer's (docs/cli.md, "Time limits")."""
    from .limits import decomposition_in_runs
    from .search.decomposition import DeadlineReached
    deadline = start + limit - finish.reserve if decomposition_in_runs(c.info) else None
    try:
        return _search(c, "decomposition", call, None, deadline)
    except DeadlineReached:
        status.say("searching (bounded: the decomposition would not end within the time limit)")
        search = _search(c, "bounded", call, search_seconds(limit, start, finish))
        return search._replace(detail="(the decomposition stopped at the time limit)")


def search_seconds(limit: float, start: float, finish: Finish) -> float:
    """The search's share of a whole-call limit: ``limit`` less the time since ``start`` and
    the finish's reserve; 0 at least (the bounded search then answers with its setup's
    certified bound at once)."""
    return max(0.0, limit - (now() - start) - finish.reserve)


def warm_finish(c: Compiled, policy: bool, recursion: bool, status: Optional[Status] = None) -> Finish:
    """Compile and run, once, the programs the final policy will run, on the no-sharing
    schedule (one compiled program serves every schedule of a problem), and time it: the
    run's seconds decide the finish's reserve (:class:`Finish`)."""
    t0 = now()
    if policy:
        if status is not None:
            status.say("preparing the policy (its programs compiled and timed before the search)")
        with CompileWatch() as w:
            _policy_forms(c, np.zeros(c.info.n_options, dtype=int), recursion, warm=True)
        spent = now() - t0
        run = max(0.0, spent - w.seconds)
    else:
        spent = run = 0.0
    return Finish(warm=spent, run=run, reserve=FINISH_SAFETY * run + FINISH_MARGIN)


def _forms(info: InfoStructure, bits, recursion: bool, warm: bool) -> Tuple[bool, bool]:
    """(dense, recursive): the policy's forms for ``bits``.  The dense forms where their tables
    fit, the recursive form with ``recursion`` or where they do not; for the warm-up (bits of
    no sharing, the smallest tables), every form some schedule could need."""
    dense = dense_policy_fits(info, bits)
    return dense, recursion or not (dense_policy_fits(info, None) if warm else dense)


def _policy_forms(c: Compiled, bits, recursion: bool, warm: bool = False):
    """(dense policy and its cost or None, recursive policy or None) of schedule ``bits``."""
    want_dense, want_rec = _forms(c.info, bits, recursion, warm)
    dense = optimal_policy(c, bits) if want_dense else None
    rec = policy_recursion(c, bits) if want_rec else None
    return dense, rec


def _budgeted(c: Compiled, budget, budget_per_step, method: str, prune: bool, keep_all: bool, time_limit,
              progress) -> SearchResult:
    """The budgeted search: ``decomposition`` exact (the budgeted dynamic program: time
    O(H m 2^m (K+1) A), memory O(H 2^m (K+1)) with A = max K_h + 1; a per-step budget
    searches every share time, as sharing late can be optimal there), ``exhaustive``
    enumerates (up to 2^20 schedules), ``bounded`` (total budget only) gives the best
    feasible schedule found by Lagrangian prices with its certified gap; a per-step budget
    past the decomposition is refused."""
    from .search.frontier import budget_search
    _budget_arguments(keep_all, prune, budget_per_step)
    return budget_search(c, budget=budget, budget_per_step=budget_per_step, method=method,
                         time_limit=time_limit, check=False, progress=progress)


def _budget_arguments(keep_all: bool, prune: bool, budget_per_step) -> None:
    """Refuse the arguments a budget search does not take (one line)."""
    if keep_all:
        raise ProblemError("keep_all=True: not available with budget= or budget_per_step=")
    if prune and budget_per_step is not None:
        raise ProblemError("prune=True: not valid with budget_per_step= (sharing late can be optimal under a "
                           "per-step budget; docs/frontier.md)")


def _search(c: Compiled, method: str, call: _Call, time_limit, deadline: Optional[float] = None) -> SearchResult:
    """The optimal schedule by ``method`` (already chosen; ``time_limit``: the bounded
    search's seconds; ``deadline``: the decomposition's, :func:`_decomposition_in_time`);
    with ``keep_all`` every schedule's costs (in the exhaustive search's order)."""
    info, prune, keep_all = c.info, call.prune, call.keep_all
    from .search.bounded import bounded_search
    from .search.decomposition import decomposition_costs, decomposition_search
    if keep_all:
        from .limits import require_exhaustive
        require_exhaustive(info, prune=prune, what="keep_all=True",
                           fix="leave out keep_all=True (the optimum alone needs no enumeration)")
    if method == "exhaustive":
        search = _exhaustive(c, prune, keep_all, call.progress, call.chunk_size)
    elif method == "bounded":
        search, _ = bounded_search(c, check=False, progress=call.progress, gap=call.gap, time_limit=time_limit)
    else:
        search = decomposition_search(c, prune=prune, check=False, deadline=deadline)
    if keep_all and search.control_costs is None:  # every schedule's cost by the decomposition (exhaustive order)
        all_bits = np.asarray(index_to_bits(info, np.arange(schedule_count(info, prune)), prune=prune))
        ctrl = decomposition_costs(c, all_bits, check=False)
        search = search._replace(control_costs=ctrl, total_costs=ctrl + all_bits @ info.layout.option_cost)
    return search


def _exhaustive(c: Compiled, prune: bool, keep_all: bool, progress, chunk_size) -> SearchResult:
    """The enumeration, every cost re-costed by the decomposition where there are at most
    :data:`SECOND_OPINION_ALL` schedules (an over-costed optimum shows too), else the winner."""
    info = c.info
    few = schedule_count(info, prune) <= SECOND_OPINION_ALL
    search = exhaustive_search(c, keep_all=keep_all or few, progress=progress, chunk_size=chunk_size,
                               prune=prune, check=False)
    if few:
        all_bits = np.asarray(index_to_bits(info, np.arange(len(search.control_costs)), prune=prune))
        second_opinion(c, info, all_bits, search.control_costs)
        if not keep_all:
            search = search._replace(control_costs=None, total_costs=None)
    else:
        second_opinion(c, info, search.best_bits[None], [search.best_control])
    return search


def _finish(c: Compiled, search: SearchResult, policy: bool, recursion: bool) -> Solution:
    """The full-sharing reference and the policy of the search's schedule."""
    problem, info = c.problem, c.info
    if search.full_sharing_control is None:
        full = float(schedule_costs(c, full_sharing_bits(info)[None])[0])
        search = search._replace(full_sharing_control=full)
    bits = search.best_bits
    comm = float(bits @ info.layout.option_cost)
    if not policy:
        return Solution(problem=problem, info=info, search=search, bits=bits, control_cost=search.best_control,
                        communication_cost=comm, total_cost=search.best_control + comm, policy=None, compiled=c)
    dense_c0, rec = _policy_forms(c, bits, recursion)
    dense = None if dense_c0 is None else dense_c0[0]
    costs = ([] if dense_c0 is None else [dense_c0[1]]) + ([] if rec is None else [float(rec.control_cost)])
    for c0 in costs:
        if not cert.agree(c0, search.best_control):
            raise ProblemError("numerical failure: the policy's cost disagrees with the search (check scaling)")
    return Solution(problem=problem, info=info, search=search, bits=bits, control_cost=search.best_control,
                    communication_cost=comm, total_cost=search.best_control + comm, policy=dense, recursion=rec,
                    compiled=c)
