"""The ``jcco`` command line.

    jcco solve PROBLEM.json [PROBLEM.json ...] [--json] [--all-schedules] [--method auto|exhaustive|decomposition|bounded] [--prune]
               [--time-limit SECONDS] [--gap G] [-o FILE] [--no-policy] [--chunk-size N] [--no-progress]
               [--closed-loop]
    jcco check PROBLEM.json
    jcco relax PROBLEM.json [--json] [--compare] [--steps N] [--restarts R] [--learning-rate LR] [--seed S]
               [--engine auto|riccati|decomposition] [--no-local-search] [-o FILE]
    jcco stationary PROBLEM.json [--json] [-o FILE] [--no-prune]
    jcco experiment --out DIR [--structures ...] [--agents N] [--horizon H] [--delay D] [--alpha A ...] [--seeds 1-10]

Errors are one line on standard error and a nonzero exit status (2 for a problem the
library refuses, 1 for anything else); set JCCO_DEBUG=1 for a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jcco", description="Joint communication-control strategy optimisation (LQG).")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="optimal open-loop schedule and control strategy of a problem file")
    s.add_argument("problem", nargs="+", help="jcco-problem/1 JSON file(s); several are solved in one process")
    s.add_argument("--json", action="store_true", help="print the jcco-solution/1 answer on standard output "
                                                       "(several files: one answer per line)")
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
                        "the control gains per time, O(H)); given anyway where the dense tables do not fit")
    s.add_argument("--closed-loop", action="store_true",
                   help="also solve closed-loop communication (Algorithm 1): adds a closed_loop object")
    s.add_argument("--chunk-size", type=int, default=None, help="schedules costed per compiled batch")
    s.add_argument("--no-progress", action="store_true", help="never show a progress bar")
    c = sub.add_parser("check", help="check the paper's structural conditions for a problem file")
    c.add_argument("problem")
    r = sub.add_parser("relax", help="gradient search on the relaxed schedule cost, rounding, exact local search")
    r.add_argument("problem", help="a jcco-problem/1 JSON file")
    r.add_argument("--json", action="store_true", help="print the jcco-relax/1 answer on standard output")
    r.add_argument("--compare", action="store_true", help="also solve exactly and report the relative gap")
    r.add_argument("--steps", type=int, default=200, help="optimiser steps per restart (default 200)")
    r.add_argument("--restarts", type=int, default=8, help="vmapped random restarts (default 8)")
    r.add_argument("--learning-rate", type=float, default=0.2, help="Adam step, cosine decayed (default 0.2)")
    r.add_argument("--seed", type=int, default=0, help="seed of the restarts' starting points")
    r.add_argument("--engine", choices=["auto", "riccati", "decomposition"], default="auto",
                   help="how J(w) is computed (same value): Theorem 4 scan or per-time decomposition (auto)")
    r.add_argument("--no-local-search", action="store_true", help="stop after rounding")
    r.add_argument("-o", "--output", help="also write the JSON answer to this file (whole or not at all)")
    e = sub.add_parser("experiment", help="the paper's Section VI experiments over random seeds")
    e.add_argument("--out", required=True, help="output folder (results.csv, problems/, figures)")
    e.add_argument("--structures", nargs="+", default=None, help="default: all four named structures")
    e.add_argument("--agents", type=int, default=3)
    e.add_argument("--horizon", type=int, default=None, help="default: 6 (single controller, turn-based) or 7")
    e.add_argument("--delay", type=int, default=2, help="single-controller delay (default 2)")
    e.add_argument("--alpha", nargs="+", type=float, default=None, help="default: 0.05 0.1 0.2 0.5")
    e.add_argument("--seeds", default="1-10", help="e.g. 1-10 or 1,3,5 (default 1-10)")
    e.add_argument("--dims", nargs=3, type=int, default=[1, 1, 1], metavar=("DX", "DY", "DU"),
                   help="state, per-agent observation and per-agent control dimensions (default 1 1 1)")
    e.add_argument("--relax", action="store_true",
                   help="also run the relaxation study (gradient search vs the exact optimum): relax.csv, figures")
    e.add_argument("--relax-steps", type=int, default=200)
    e.add_argument("--relax-restarts", type=int, default=8)
    e.add_argument("--no-figures", action="store_true")
    e.add_argument("--no-progress", action="store_true")
    from .stationary.cli import add_parser as add_stationary
    add_stationary(sub)
    return p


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
    many = len(args.problem) > 1
    texts, status = [], 0
    for path in args.problem:
        try:
            problem = load_problem(path)
            sol = solve(problem, method=args.method, prune=args.prune, keep_all=args.all_schedules,
                        progress=False if args.no_progress else None, chunk_size=args.chunk_size,
                        policy=not args.no_policy, time_limit=args.time_limit, gap=args.gap,
                        recursion=args.policy_recursion)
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
            sys.stdout.write((f"== {path}\n" if many else "") + solution_report(sol) + "\n")
            if closed is not None:
                dep = "depends" if closed["depends_on_common_information"] else "does not depend"
                sys.stdout.write(f"\nclosed-loop communication (Algorithm 1, {closed['method']}): total cost "
                                 f"{closed['total_cost']:.6f}; the optimal rule {dep} on the common information"
                                 f" (open-loop optimum {closed['open_loop_total_cost']:.6f})\n")
    if args.output and texts:
        write_atomic(args.output, "".join(texts))
    return status


def _relax(args) -> int:
    from .problem import load_problem
    from .answers import bound_json, dumps, relax_json, relax_report, write_atomic
    from .relaxation import relax_search
    from .solve import solve
    from .structure import compile_structure

    if args.steps < 1 or args.restarts < 1:
        raise _Usage("--steps and --restarts: must be >= 1")
    if not args.learning_rate > 0:
        raise _Usage("--learning-rate: must be > 0")
    problem = load_problem(args.problem)
    r = relax_search(problem, steps=args.steps, restarts=args.restarts, learning_rate=args.learning_rate,
                     seed=args.seed, engine=args.engine, polish=not args.no_local_search)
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
        tag = "proven optimal" if bound["proven_optimal"] else f"certified gap {bound['gap']:.3%}"
        sys.stdout.write(relax_report(problem, info, r, exact) + f"\nlower bound on the optimum: "
                         f"{bound['lower']:.6f} ({tag})\n")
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
    t0 = time.perf_counter()
    relaxed: list = []
    rows = run_experiment(args.out, structures=args.structures or STRUCTURES, agents=args.agents,
                          horizon=args.horizon, delay=args.delay, alphas=args.alpha or PAPER_ALPHAS,
                          seeds=args.seeds, figures=not args.no_figures, dims=tuple(args.dims),
                          progress=False if args.no_progress else None, relax=args.relax,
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
    from .problem import load_problem
    from .structure import check_conditions

    problem = load_problem(args.problem)
    conds = check_conditions(problem)
    w = max(len(c.name) for c in conds)
    for c in conds:
        sys.stdout.write(f"{c.name:<{w}}  {'holds' if c.holds else 'FAILS'}  {'' if c.holds else c.reason}\n")
    return 0 if all(c.holds for c in conds) else 2


class _Usage(Exception):
    pass


def _compilation_cache() -> None:
    """Keep compiled programs between runs (``jcco`` only, never on import of the library):
    JAX's persistent cache in $XDG_CACHE_HOME/jcco_jax/xla (default ~/.cache), unless the
    user set JAX_COMPILATION_CACHE_DIR (then JAX uses theirs) or JCCO_NO_CACHE=1."""
    if os.environ.get("JCCO_NO_CACHE") or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.path.join(base, "jcco_jax", "xla")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return                      # a read-only home: run without the cache
    import jax
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def main(argv=None) -> int:
    from .errors import ProblemError

    args = _parser().parse_args(argv)
    _compilation_cache()
    try:
        from .stationary.cli import run as _stationary
        return {"solve": _solve, "check": _check, "relax": _relax, "experiment": _experiment,
                "stationary": _stationary}[args.command](args)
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
