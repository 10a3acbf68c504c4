"""The ``jcco`` subcommands solve, check, relax and experiment, and the checks of their flags.

Each ``run_*`` takes the parsed arguments and returns the exit status; a flag the command
refuses raises :class:`UsageError` (one line, exit status 2), a problem the library refuses
its :class:`~jcco_jax.errors.ProblemError` (in the API's words, printed in flags by
:func:`jcco_jax.cli.main`).  The library is imported inside the functions, as each is
needed (``jcco --help`` imports no JAX).
"""

from __future__ import annotations

import math
import os
import sys
import time

from .translate import to_flags

__all__ = ["UsageError", "parse_alpha", "with_alpha", "require_matplotlib", "run_solve", "run_check",
           "run_relax", "run_experiment", "now", "seconds_left", "solve_seconds", "answer_seconds", "EXIT_SECONDS",
           "JSON_SECONDS_PER_TERM"]

#: seconds ``jcco solve`` keeps at the end of its time limit for the report, Python's start
#: before ``main()`` (about 0.1 s) and the process's exit (:func:`jcco_jax.cli.run`: at once)
EXIT_SECONDS = 0.25
#: and per term of the JSON answer's policy, with ``--json`` or ``-o`` (building and writing
#: the answer: 4-6 us of CPU per term measured on the 2-core CPU of docs/performance.md;
#: twice that kept)
JSON_SECONDS_PER_TERM = 10e-6


def now() -> float:
    """The command's clock (``time.perf_counter()``, as the library's deadlines count)."""
    return time.perf_counter()


class UsageError(Exception):
    """A flag the command refuses (its value, or a combination): one line, exit status 2."""


def parse_alpha(text: str):
    """``--alpha``: one price or one per agent, comma-separated: a tuple of floats >= 0.
    Bad syntax, a non-finite or a negative price: one line (exit status 2)."""
    try:
        values = tuple(float(x) for x in str(text).split(","))
    except ValueError:
        raise UsageError(f"--alpha: expected a number or one per agent separated by commas (e.g. 0.1 or "
                         f"0.1,0.2,0.3), got {text!r}") from None
    for x in values:
        if not math.isfinite(x):
            raise UsageError(f"--alpha: prices must be finite numbers, got {x}")
        if x < 0:
            raise UsageError(f"--alpha: prices must be >= 0, got {x:g}")
    return values


def with_alpha(problem, alpha):
    """``problem`` with the prices ``alpha`` (from :func:`parse_alpha`; None: unchanged).
    One price stands for every agent; otherwise there must be one per agent."""
    if alpha is None:
        return problem
    from ..errors import ProblemError
    n = problem.agents
    if len(alpha) not in (1, n):
        raise ProblemError(f"--alpha: expected 1 price or {n} (one per agent), got {len(alpha)}")
    return problem._replace(alpha=tuple(float(a) for a in (alpha * n if len(alpha) == 1 else alpha)))


def require_matplotlib(what: str = "--plot: needs", alternative: str = "") -> None:
    """Refuse, before any work, a command that would need matplotlib where it is not installed:
    ``"{what} matplotlib, which is not installed: pip install '.[plot]' (or {alternative})"``."""
    try:
        import matplotlib  # noqa: F401  (only whether it imports)
    except ImportError:
        raise UsageError(f"{what} matplotlib, which is not installed: pip install '.[plot]'"
                         + (f" (or {alternative})" if alternative else "")) from None


# ----------------------------------------------------------------------------- jcco solve

def _check_solve_flags(args) -> None:
    if args.chunk_size is not None and args.chunk_size < 1:
        raise UsageError("--chunk-size: must be >= 1")
    if args.time_limit is not None and not args.time_limit > 0:
        raise UsageError("--time-limit: must be > 0 seconds")
    if not 0 <= args.gap < 1:
        raise UsageError("--gap: must be in [0, 1)")
    if args.full_policy and args.no_policy:
        raise UsageError("--full-policy: not with --no-policy (which skips the control strategy)")
    if args.plot:
        if len(args.problem) > 1:
            raise UsageError("--plot: draws one problem's answer; give one problem file")
        require_matplotlib()


def answer_seconds(info, args) -> float:
    """The seconds kept at the end of the limit for what follows the solve: the report (or
    the JSON answer, :data:`JSON_SECONDS_PER_TERM` per term of the largest policy any
    schedule has, or of the largest written in full by default: one of at most
    ``FULL_POLICY_MAX_BYTES``) and the exit, :data:`EXIT_SECONDS`."""
    from ..answers import FULL_POLICY_MAX_BYTES
    from ..policy.size import term_counts
    json_out = (args.json or args.output) and not args.no_policy
    terms = term_counts(info)[0]
    if not args.full_policy:            # a larger policy is left out for its controller (docs/format.md)
        terms = min(terms, FULL_POLICY_MAX_BYTES // 50)
    return EXIT_SECONDS + (JSON_SECONDS_PER_TERM * terms if json_out else 0.0)


def seconds_left(time_limit, started: float, keep: float) -> float:
    """The library's time limit for a command's call: ``time_limit`` (default the bounded
    search's, 60 s) counted from ``started`` (the command's start), less ``keep``, the
    seconds kept for what follows the call (the output and the exit); 0 at least."""
    from ..search.bounded import DEFAULT_TIME_LIMIT
    limit = DEFAULT_TIME_LIMIT if time_limit is None else time_limit
    return max(0.0, limit - (now() - started) - keep)


def solve_seconds(args, started: float, info) -> float:
    """The library's time limit for one file: ``--time-limit`` counted from ``started`` (the
    command's start for the first file, the file's own start for the next), less what
    follows the solve (:func:`answer_seconds`)."""
    return seconds_left(args.time_limit, started, answer_seconds(info, args))


def _solve_file(path, args, alpha, started: float):
    """(solution, closed_loop object or None) of one problem file, its time limit counted
    from ``started``."""
    from ..prepared import prepare
    from ..problem import load_problem
    from ..solve import solve

    c = prepare(with_alpha(load_problem(path), alpha))
    sol = solve(c, method=args.method, prune=args.prune, keep_all=args.all_schedules,
                progress=False if args.no_progress else None, chunk_size=args.chunk_size,
                policy=not args.no_policy, time_limit=solve_seconds(args, started, c.info), gap=args.gap,
                recursion=args.policy_recursion, budget=args.budget, budget_per_step=args.budget_per_step)
    if not args.closed_loop:
        return sol, None
    from ..answers import closed_loop_json
    from ..closed_loop import closed_loop_solve
    return sol, closed_loop_json(sol.info, closed_loop_solve(sol.compiled))


def _closed_loop_line(closed) -> str:
    dep = "depends" if closed["depends_on_common_information"] else "does not depend"
    return (f"\nclosed-loop communication (Algorithm 1, {closed['method']}): total cost "
            f"{closed['total_cost']:.6f}; the optimal rule {dep} on the common information"
            f" (open-loop optimum {closed['open_loop_total_cost']:.6f})\n")


def _write_solution(path, sol, closed, args, many: bool):
    """Print one file's answer (JSON or the report); returns its JSON text where asked for."""
    import json

    from ..answers import dumps, solution_json, solution_report
    from . import translate
    text = None
    if args.json or args.output:
        ans = solution_json(sol, all_schedules=args.all_schedules, full_policy=True if args.full_policy else None,
                            hints=translate.CLI_HINTS)
        if closed is not None:
            ans["closed_loop"] = closed
        text = json.dumps(ans, allow_nan=False) + "\n" if many else dumps(ans)
    if args.json:
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        report = solution_report(sol, policy=args.policy, hints=translate.CLI_HINTS)
        sys.stdout.write((f"== {path}\n" if many else "") + report + "\n")
        if closed is not None:
            sys.stdout.write(_closed_loop_line(closed))
    return text


def run_solve(args) -> int:
    """One file: the answer as one indented JSON object (the spec).  Several files: solved in
    one process (compiled programs reused across problems of one shape), with ``--json`` one
    compact answer per line in the files' order; a refused file gives its one error line
    (naming the file) and the others are still solved (exit status 2 if any was refused)."""
    from ..answers import write_atomic
    from ..errors import ProblemError

    _check_solve_flags(args)
    alpha = parse_alpha(args.alpha) if args.alpha is not None else None
    many = len(args.problem) > 1
    texts, status, sol = [], 0, None
    started = getattr(args, "started", None)
    for path in args.problem:
        t0, started = now() if started is None else started, None     # later files: from their own start
        try:
            sol, closed = _solve_file(path, args, alpha, t0)
        except ProblemError as e:
            if not many:
                raise
            msg = to_flags(str(e))
            print(f"jcco: error: {msg if msg.startswith(str(path)) else f'{path}: {msg}'}", file=sys.stderr)
            status = 2
            continue
        text = _write_solution(path, sol, closed, args, many)
        if text is not None:
            texts.append(text)
    if args.output and texts:
        write_atomic(args.output, "".join(texts))
    if args.plot and status == 0:
        from ..figures import plot_solution
        plot_solution(sol, args.plot)
    return status


# ----------------------------------------------------------------------------- jcco relax

def _bound_tail(bound) -> str:
    if bound["lower"] is None:
        return "none (best found)"
    gap = "unknown" if bound["gap"] is None else f"{bound['gap']:.3%}"
    tag = "proven optimal" if bound["proven_optimal"] else f"best found; certified gap {gap}"
    return f"{bound['lower']:.10g} ({tag})"


def run_relax(args) -> int:
    from ..problem import load_problem
    from ..answers import bound_json, dumps, relax_json, relax_report, write_atomic
    from ..relaxation.search import relax_search
    from ..prepared import prepare
    from ..solve import solve

    if args.steps < 1 or args.restarts < 1:
        raise UsageError("--steps and --restarts: must be >= 1")
    if not args.learning_rate > 0:
        raise UsageError("--learning-rate: must be > 0")
    alpha = parse_alpha(args.alpha) if args.alpha is not None else None
    problem = with_alpha(load_problem(args.problem), alpha)
    c = prepare(problem)
    r = relax_search(c, steps=args.steps, restarts=args.restarts, learning_rate=args.learning_rate,
                     seed=args.seed, engine=args.engine, polish=not args.no_local_search,
                     progress=not args.no_progress)      # bars on standard error, where it is a terminal
    # the bound for the relaxation's schedule: from the exact search where it is proven,
    # else from a bounded search's certified lower bound (default time limit)
    best = solve(c, policy=False).search
    exact = best if args.compare else None
    info = c.info
    bound = bound_json(best, total=r.improved_total)
    if args.json or args.output:
        ans = relax_json(info, r, exact)
        ans["bound"] = bound
        text = dumps(ans)
        if args.output:
            write_atomic(args.output, text)
    if args.json:
        sys.stdout.write(text)
    else:
        sys.stdout.write(relax_report(problem, info, r, exact)
                         + f"\nlower bound on the optimum: {_bound_tail(bound)}\n")
    return 0


# ----------------------------------------------------------------------------- jcco experiment

def run_experiment(args) -> int:
    import time

    from ..experiment import PAPER_ALPHAS, run_experiment as experiment
    from ..problem import STRUCTURES

    if args.agents < 2:
        raise UsageError("--agents: must be >= 2")
    if min(args.dims) < 1:
        raise UsageError("--dims: dimensions must be >= 1")
    if args.relax_steps < 1 or args.relax_restarts < 1:
        raise UsageError("--relax-steps and --relax-restarts: must be >= 1")
    if not args.no_figures:
        require_matplotlib("jcco experiment: the figures need", "run with --no-figures")
    t0 = time.perf_counter()
    relaxed: list = []
    rows = experiment(args.out, structures=args.structures or STRUCTURES, agents=args.agents,
                      horizon=args.horizon, delay=args.delay, alphas=args.alpha or PAPER_ALPHAS,
                      seeds=args.seeds, figures=not args.no_figures, dims=tuple(args.dims),
                      progress=False if args.no_progress else None, relax=args.relax, frontier=args.frontier,
                      relax_options=dict(steps=args.relax_steps, restarts=args.relax_restarts),
                      relax_rows=relaxed)
    sys.stdout.write(f"{len(rows)} exact optima in {time.perf_counter() - t0:.1f} s; wrote "
                     f"{os.path.join(args.out, 'results.csv')}\n")
    if relaxed:
        import numpy as np
        gaps = np.array([r.relative_gap for r in relaxed])
        found = sum(r.found_optimum for r in relaxed)
        sys.stdout.write(f"relaxation: exact optimum found on {found}/{len(relaxed)}; relative gap median "
                         f"{np.median(gaps):.2e}, worst {gaps.max():.2e}; {sum(r.seconds for r in relaxed):.1f} s "
                         f"of search; wrote {os.path.join(args.out, 'relax.csv')}\n")
    return 0


# ----------------------------------------------------------------------------- jcco check

def run_check(args) -> int:
    """One line per condition; under a failing one, the first violation, what the condition
    means (with every agent and time involved) and a change that would satisfy it, wrapped
    to 100 columns (docs/conditions.md)."""
    import textwrap

    from ..problem import load_problem
    from ..structure import check_conditions

    problem = load_problem(args.problem)
    conds = check_conditions(problem)
    w = max(len(c.name) for c in conds)
    for c in conds:
        sys.stdout.write(f"{c.name:<{w}}  {'holds' if c.holds else 'FAILS'}\n")
        if c.holds:
            continue
        for head, text in (("why", c.reason), ("meaning", c.explanation), ("to fix", c.fix)):
            if text:
                sys.stdout.write(textwrap.fill(text, 100, initial_indent=f"    {head + ':':<9}",
                                               subsequent_indent=" " * 13, break_on_hyphens=False) + "\n")
    failed = [c for c in conds if not c.holds]
    sys.stdout.write(f"{len(failed)} of {len(conds)} conditions fail: jcco solve refuses this problem "
                     "(docs/conditions.md)\n" if failed else "all conditions hold: jcco solve accepts this problem\n")
    return 2 if failed else 0
