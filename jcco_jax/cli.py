"""The ``jcco`` command line.

    jcco solve PROBLEM.json [PROBLEM.json ...] [--json] [--policy] [--plot FILE] [--alpha A] [--all-schedules]
               [--method auto|exhaustive|decomposition|bounded] [--prune] [--time-limit SECONDS] [--gap G]
               [-o FILE] [--no-policy] [--policy-recursion] [--chunk-size N] [--no-progress] [--closed-loop]
    jcco check PROBLEM.json
    jcco relax PROBLEM.json [--json] [--alpha A] [--compare] [--steps N] [--restarts R] [--learning-rate LR]
               [--seed S] [--engine auto|riccati|decomposition] [--no-local-search] [--no-progress] [-o FILE]
    jcco stationary PROBLEM.json [--json] [--alpha A] [--plot FILE] [-o FILE] [--no-prune]
    jcco experiment --out DIR [--structures ...] [--agents N] [--horizon H] [--delay D] [--alpha A ...] [--seeds 1-10]
    jcco --version

Every flag is described by ``jcco COMMAND --help`` (docs/cli.md).  Errors are one line on
standard error and a nonzero exit status (2 for a problem the library refuses or a bad
flag, 1 for anything else); set JCCO_DEBUG=1 for a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys

from .cache import default_cache_dir, enable_compilation_cache

__all__ = ["main", "parse_alpha", "with_alpha", "require_matplotlib"]

ALPHA_HELP = ("price per shared observation element, overriding the file's communication.cost_per_element: "
              "one number for every agent (0.1) or one per agent, comma-separated (0.1,0.2,0.3)")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jcco", description="Joint communication-control strategy optimisation (LQG).")
    version = getattr(sys.modules.get(__package__), "__version__", "unknown")
    p.add_argument("--version", action="version", version=f"jcco {version}", help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    s = sub.add_parser("solve", help="optimal open-loop schedule and control strategy of a problem file",
                       description="The optimal open-loop communication schedule and control strategy of each "
                                   "problem file; by default a readable report (costs, bound, value of "
                                   "communication, the schedule as an agent x time grid).")
    s.add_argument("problem", nargs="+", help="jcco-problem/1 JSON file(s); several are solved in one process")
    s.add_argument("--json", action="store_true", help="print the jcco-solution/1 answer on standard output "
                                                       "(several files: one answer per line)")
    s.add_argument("--policy", action="store_true",
                   help="print the control strategy's gains in the report (the --json answer always has them)")
    s.add_argument("--plot", metavar="FILE", help="draw the schedule (agent x time) and the cost split to this PNG "
                                                  "(one problem file; needs matplotlib: pip install '.[plot]')")
    s.add_argument("--alpha", metavar="A", help=ALPHA_HELP)
    s.add_argument("--all-schedules", action="store_true", help="add every schedule's costs (with --json)")
    s.add_argument("-o", "--output", help="also write the JSON answer to this file (whole or not at all)")
    s.add_argument("--method", choices=["auto", "exhaustive", "decomposition", "bounded"], default="auto",
                   help="exhaustive: Theorem 4 on every schedule; decomposition: the per-time dynamic "
                        "program (and, with --all-schedules, every schedule's cost from its stage tables); "
                        "bounded: branch and bound with a certified lower bound (any size); "
                        "auto (default): the decomposition where its tables fit, else bounded")
    s.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="stop a bounded search after this long with its best schedule and certified bound "
                        "(default 60)")
    s.add_argument("--gap", type=float, default=0.0,
                   help="stop a bounded search once its certified relative gap is at most this (default 0: prove)")
    s.add_argument("--prune", action="store_true",
                   help="only schedules that share each observation at its own time or never (exact)")
    s.add_argument("--no-policy", action="store_true", help="skip the control strategy (huge problems)")
    s.add_argument("--policy-recursion", action="store_true",
                   help="also give the strategy in recursive form (policy_recursion: the CIB filter's gains and "
                        "the control gains per time, O(H); printed with --policy); given anyway where the dense "
                        "tables do not fit")
    s.add_argument("--closed-loop", action="store_true",
                   help="also solve closed-loop communication (Algorithm 1): adds a closed_loop object")
    s.add_argument("--chunk-size", type=int, default=None, help="schedules costed per compiled batch")
    s.add_argument("--budget", default=None, metavar="K", help="at most K shared elements in all (docs/frontier.md)")
    s.add_argument("--budget-per-step", default=None, metavar="K[,K2,...]",
                   help="at most K (or K_h at time h: K_1,...,K_H) elements shared at each time")
    s.add_argument("--no-progress", action="store_true", help="never show a progress bar")
    c = sub.add_parser("check", help="check the paper's structural conditions for a problem file",
                       description="Reads a problem file (every key, shape and PSD matrix, as jcco solve does) and "
                                   "checks the paper's conditions: Assumption 1 (information evolution), "
                                   "Assumption 2 (useless actions unused), Assumption 3 (non-degeneracy: another "
                                   "agent sees each action's effect one step later) and partial nestedness from "
                                   "the dynamics and the baseline's release table; one line per "
                                   "condition, with what fails and how to satisfy it.  Exit status 0: every "
                                   "condition holds; 2: a condition fails or the file is invalid (jcco solve "
                                   "refuses such a file).  The conditions: docs/conditions.md.")
    c.add_argument("problem", help="a jcco-problem/1 JSON file")
    r = sub.add_parser("relax", help="gradient search on the relaxed schedule cost, rounding, exact local search",
                       description="A schedule by gradient descent on the relaxed cost J(w) (weights in [0, 1] "
                                   "per sharing option), rounded and polished by an exact local search, with a "
                                   "certified lower bound on the optimum.")
    r.add_argument("problem", help="a jcco-problem/1 JSON file")
    r.add_argument("--json", action="store_true", help="print the jcco-relax/1 answer on standard output")
    r.add_argument("--alpha", metavar="A", help=ALPHA_HELP)
    r.add_argument("--compare", action="store_true", help="also solve exactly and report the relative gap")
    r.add_argument("--steps", type=int, default=200, help="optimiser steps per restart (default 200)")
    r.add_argument("--restarts", type=int, default=8, help="vmapped random restarts (default 8)")
    r.add_argument("--learning-rate", type=float, default=0.2, help="Adam step, cosine decayed (default 0.2)")
    r.add_argument("--seed", type=int, default=0, help="seed of the restarts' starting points")
    r.add_argument("--engine", choices=["auto", "riccati", "decomposition"], default="auto",
                   help="how J(w) is computed (same value): Theorem 4 scan or per-time decomposition (auto)")
    r.add_argument("--no-local-search", action="store_true", help="stop after rounding")
    r.add_argument("--no-progress", action="store_true", help="never show a progress bar")
    r.add_argument("-o", "--output", help="also write the JSON answer to this file (whole or not at all)")
    e = sub.add_parser("experiment", help="the paper's Section VI experiments over random seeds",
                       description="The paper's Section VI-B study: random instances by seed, the exact optimum of "
                                   "every structure, seed and price; results.csv, problems/ and Figures 1-2 "
                                   "(figures need matplotlib: pip install '.[plot]', or --no-figures).")
    e.add_argument("--out", required=True, help="output folder (results.csv, problems/, figures)")
    e.add_argument("--structures", nargs="+", default=None,
                   help="named baselines to study (default: all four: one_step_delay one_direction_one_step_delay "
                        "single_controller turn_based)")
    e.add_argument("--agents", type=int, default=3, help="number of agents n (default 3)")
    e.add_argument("--horizon", type=int, default=None, help="default: 6 (single controller, turn-based) or 7")
    e.add_argument("--delay", type=int, default=2, help="single-controller delay (default 2)")
    e.add_argument("--alpha", nargs="+", type=float, default=None,
                   help="the prices per shared element to study, one configuration each (default: 0.05 0.1 0.2 0.5)")
    e.add_argument("--seeds", default="1-10", help="e.g. 1-10 or 1,3,5 (default 1-10)")
    e.add_argument("--dims", nargs=3, type=int, default=[1, 1, 1], metavar=("DX", "DY", "DU"),
                   help="state, per-agent observation and per-agent control dimensions (default 1 1 1)")
    e.add_argument("--frontier", action="store_true",
                   help="also write every instance's exact Pareto frontier (frontiers.csv) and frontiers.png")
    e.add_argument("--relax", action="store_true",
                   help="also run the relaxation study (gradient search vs the exact optimum): relax.csv, figures")
    e.add_argument("--relax-steps", type=int, default=200, help="optimiser steps per restart of --relax (default 200)")
    e.add_argument("--relax-restarts", type=int, default=8, help="random restarts of --relax (default 8)")
    e.add_argument("--no-figures", action="store_true",
                   help="write no figures (results and problems only; no matplotlib needed)")
    e.add_argument("--no-progress", action="store_true", help="never show a progress bar")
    from .stationary.cli import add_parser as add_stationary
    add_stationary(sub)
    from .frontier_cli import add_parser as add_frontier
    add_frontier(sub)
    p.subcommands = sub.choices          # name -> its parser (its own usage on a bad flag)
    return p


def parse_alpha(text: str):
    """``--alpha``: one price or one per agent, comma-separated: a tuple of floats >= 0.
    Bad syntax, a non-finite or a negative price: one line (exit status 2)."""
    import math
    try:
        values = tuple(float(x) for x in str(text).split(","))
    except ValueError:
        raise _Usage(f"--alpha: expected a number or one per agent separated by commas (e.g. 0.1 or "
                     f"0.1,0.2,0.3), got {text!r}") from None
    for x in values:
        if not math.isfinite(x):
            raise _Usage(f"--alpha: prices must be finite numbers, got {x}")
        if x < 0:
            raise _Usage(f"--alpha: prices must be >= 0, got {x:g}")
    return values


def _load(path):
    from .problem import load_problem
    return load_problem(path)


def with_alpha(problem, alpha):
    """``problem`` with the prices ``alpha`` (from :func:`parse_alpha`; None: unchanged).
    One price stands for every agent; otherwise there must be one per agent."""
    if alpha is None:
        return problem
    from .errors import ProblemError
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
        raise _Usage(f"{what} matplotlib, which is not installed: pip install '.[plot]'"
                     + (f" (or {alternative})" if alternative else "")) from None


def _solve(args) -> int:
    """One file: the answer as one indented JSON object (the spec).  Several files: solved in
    one process (compiled programs reused across problems of one shape), with ``--json`` one
    compact answer per line in the files' order; a refused file gives its one error line
    (naming the file) and the others are still solved (exit status 2 if any was refused)."""
    import json

    from .errors import ProblemError
    from .problem import load_problem
    from .answers import dumps, solution_json, solution_report, write_atomic
    from .solve import solve

    if args.chunk_size is not None and args.chunk_size < 1:
        raise _Usage("--chunk-size: must be >= 1")
    if args.time_limit is not None and not args.time_limit > 0:
        raise _Usage("--time-limit: must be > 0 seconds")
    if not 0 <= args.gap < 1:
        raise _Usage("--gap: must be in [0, 1)")
    alpha = parse_alpha(args.alpha) if args.alpha is not None else None
    many = len(args.problem) > 1
    if args.plot:
        if many:
            raise _Usage("--plot: draws one problem's answer; give one problem file")
        require_matplotlib()
    texts, status = [], 0
    for path in args.problem:
        try:
            problem = with_alpha(load_problem(path), alpha)
            sol = solve(problem, method=args.method, prune=args.prune, keep_all=args.all_schedules,
                        progress=False if args.no_progress else None, chunk_size=args.chunk_size,
                        policy=not args.no_policy, time_limit=args.time_limit, gap=args.gap,
                        recursion=args.policy_recursion, budget=args.budget, budget_per_step=args.budget_per_step)
            closed = None
            if args.closed_loop:
                from .answers import closed_loop_json
                from .closed_loop import closed_loop_solve
                closed = closed_loop_json(sol.info, closed_loop_solve(problem))
        except ProblemError as e:
            if not many:
                raise
            msg = str(e)
            print(f"jcco: error: {msg if msg.startswith(str(path)) else f'{path}: {msg}'}", file=sys.stderr)
            status = 2
            continue
        if args.json or args.output:
            ans = solution_json(sol, all_schedules=args.all_schedules)
            if closed is not None:
                ans["closed_loop"] = closed
            text = json.dumps(ans, allow_nan=False) + "\n" if many else dumps(ans)
            texts.append(text)
        if args.json:
            sys.stdout.write(text)
            sys.stdout.flush()
        else:
            sys.stdout.write((f"== {path}\n" if many else "") + solution_report(sol, policy=args.policy) + "\n")
            if closed is not None:
                dep = "depends" if closed["depends_on_common_information"] else "does not depend"
                sys.stdout.write(f"\nclosed-loop communication (Algorithm 1, {closed['method']}): total cost "
                                 f"{closed['total_cost']:.6f}; the optimal rule {dep} on the common information"
                                 f" (open-loop optimum {closed['open_loop_total_cost']:.6f})\n")
    if args.output and texts:
        write_atomic(args.output, "".join(texts))
    if args.plot and status == 0:
        from .figures import plot_solution
        plot_solution(sol, args.plot)
    return status


def _relax(args) -> int:
    from .problem import load_problem
    from .answers import bound_json, dumps, relax_json, relax_report, write_atomic
    from .relaxation.search import relax_search
    from .solve import solve
    from .structure import compile_structure

    if args.steps < 1 or args.restarts < 1:
        raise _Usage("--steps and --restarts: must be >= 1")
    if not args.learning_rate > 0:
        raise _Usage("--learning-rate: must be > 0")
    alpha = parse_alpha(args.alpha) if args.alpha is not None else None
    problem = with_alpha(load_problem(args.problem), alpha)
    r = relax_search(problem, steps=args.steps, restarts=args.restarts, learning_rate=args.learning_rate,
                     seed=args.seed, engine=args.engine, polish=not args.no_local_search,
                     progress=not args.no_progress)      # bars on standard error, where it is a terminal
    # the bound for the relaxation's schedule: from the exact search where it is proven,
    # else from a bounded search's certified lower bound (default time limit)
    best = solve(problem, policy=False).search
    exact = best if args.compare else None
    info = compile_structure(problem)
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
        if bound["lower"] is None:
            tail = "none (best found)"
        else:
            gap = "unknown" if bound["gap"] is None else f"{bound['gap']:.3%}"
            tag = "proven optimal" if bound["proven_optimal"] else f"best found; certified gap {gap}"
            tail = f"{bound['lower']:.10g} ({tag})"
        sys.stdout.write(relax_report(problem, info, r, exact) + f"\nlower bound on the optimum: {tail}\n")
    return 0


def _experiment(args) -> int:
    import time

    from .experiment import PAPER_ALPHAS, run_experiment
    from .problem import STRUCTURES

    if args.agents < 2:
        raise _Usage("--agents: must be >= 2")
    if min(args.dims) < 1:
        raise _Usage("--dims: dimensions must be >= 1")
    if args.relax_steps < 1 or args.relax_restarts < 1:
        raise _Usage("--relax-steps and --relax-restarts: must be >= 1")
    if not args.no_figures:
        require_matplotlib("jcco experiment: the figures need", "run with --no-figures")
    t0 = time.perf_counter()
    relaxed: list = []
    rows = run_experiment(args.out, structures=args.structures or STRUCTURES, agents=args.agents,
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


def _check(args) -> int:
    """One line per condition; under a failing one, the first violation, what the condition
    means (with every agent and time involved) and a change that would satisfy it, wrapped
    to 100 columns (docs/conditions.md)."""
    import textwrap

    from .problem import load_problem
    from .structure import check_conditions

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


class _Usage(Exception):
    pass


def _compilation_cache() -> None:
    """Keep compiled programs between runs (``jcco`` only, never on import of the library):
    :func:`enable_compilation_cache` with its default folder, unless the user set
    JAX_COMPILATION_CACHE_DIR (then JAX uses theirs, as configured) or JCCO_NO_CACHE=1."""
    if os.environ.get("JCCO_NO_CACHE") or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    enable_compilation_cache(default_cache_dir())


def main(argv=None) -> int:
    from .errors import ProblemError

    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    if extra:                  # a bad flag: the subcommand's own usage, not the top level's
        parser.subcommands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    _compilation_cache()
    try:
        if getattr(args, "alpha", None) is not None and args.command != "experiment":
            prices = parse_alpha(args.alpha)
            args.load = lambda path: with_alpha(_load(path), prices)
        if getattr(args, "plot", None) and args.command != "solve":
            require_matplotlib()
        from .stationary.cli import run as _stationary
        from .frontier_cli import run as _frontier
        return {"solve": _solve, "check": _check, "relax": _relax, "experiment": _experiment,
                "stationary": _stationary, "frontier": _frontier}[args.command](args)
    except ProblemError as e:
        print(f"jcco: error: {e}", file=sys.stderr)
        return 2
    except _Usage as e:
        print(f"jcco: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jcco: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - one line, never a traceback, unless debugging
        if os.environ.get("JCCO_DEBUG"):
            raise
        print(f"jcco: internal error: {type(e).__name__}: {e}".splitlines()[0], file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
