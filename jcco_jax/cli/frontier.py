"""``jcco frontier PROBLEM.json [--json] [-o FILE] [--plot FILE] [--method ...] [--time-limit S]``.

The exact communication-control trade-off (docs/frontier.md): the Pareto points (shared
elements, least control cost) and the pieces of J*(lambda).  Wired into ``jcco``
(:func:`jcco_jax.cli.main`, which owns the error handling: one line on standard error, exit
status 2 for a refused problem) by ``add_parser(subparsers)`` and ``run(args)``.
"""

from __future__ import annotations

import sys

from .commands import UsageError
from .parser import METHODS

__all__ = ["add_parser", "run"]


def add_parser(subparsers):
    s = subparsers.add_parser(
        "frontier", help="exact Pareto frontier of (shared elements, control cost) and J*(lambda) with breakpoints")
    s.add_argument("problem", help="a jcco-problem/1 JSON file")
    s.add_argument("--json", action="store_true", help="print the jcco-frontier/1 answer on standard output")
    s.add_argument("-o", "--output", help="also write the JSON answer to this file (whole or not at all)")
    s.add_argument("--plot", metavar="FILE", help="draw both curves (PNG): control cost against elements, "
                                                  "J*(lambda) with its breakpoints")
    s.add_argument("--method", choices=METHODS, default="auto",
                   help="decomposition: the budgeted dynamic program (exact); exhaustive: every schedule "
                        "(small problems); bounded: Lagrangian prices on the bounded search, certified bounds; "
                        "auto (default): the decomposition where it fits, else bounded")
    s.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="bounded method: seconds shared by all its searches (default 60)")
    s.add_argument("--no-progress", action="store_true", help="never show a progress bar")
    return s


def run(args) -> int:
    from ..answers import dumps, frontier_json, frontier_report, write_atomic
    from ..prepared import prepare
    from ..problem import load_problem
    from ..search.frontier import frontier

    if args.time_limit is not None and not args.time_limit > 0:
        raise UsageError("--time-limit: must be > 0 seconds")
    problem = load_problem(args.problem)
    c = prepare(problem)
    info = c.info
    fr = frontier(c, method=args.method, time_limit=args.time_limit, progress=False if args.no_progress else None)
    text = None
    if args.json or args.output:
        text = dumps(frontier_json(info, fr, problem.name))
        if args.output:
            write_atomic(args.output, text)
    if args.plot:
        from ..figures import plot_frontier
        plot_frontier(fr, args.plot, problem.name)
    sys.stdout.write(text if args.json else frontier_report(info, fr, problem.name) + "\n")
    return 0
