"""``jcco frontier PROBLEM.json [--json] [-o FILE] [--plot FILE] [--method ...] [--time-limit S]``.

The exact communication-control trade-off (docs/frontier.md): the Pareto points (shared
elements, least control cost) and the pieces of J*(lambda).  Wired into ``jcco``
(:func:`jcco_jax.cli.main`, which owns the error handling: one line on standard error, exit
status 2 for a refused problem) by ``add_parser(subparsers)`` and ``run(args)``.
"""

from __future__ import annotations

import sys

from .commands import EXIT_SECONDS, JSON_SECONDS_PER_TERM, UsageError, now, seconds_left
from .parser import METHODS

__all__ = ["add_parser", "run", "frontier_seconds", "JSON_ENTRIES"]

#: the Pareto points and envelope pieces the JSON answer's reserve counts at most (each
#: k bits and its shares: 5.7 us a bit measured, JSON_SECONDS_PER_TERM kept)
JSON_ENTRIES = 200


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
                   help="bounded method: answer within this many seconds of the command's start (default 60)")
    s.add_argument("--no-progress", action="store_true", help="never show a progress bar")
    return s


def frontier_seconds(args, started: float, info) -> float:
    """The library's time limit: ``--time-limit`` counted from ``started`` (the command's
    start), less the exit's :data:`~.commands.EXIT_SECONDS` and, with ``--json`` or ``-o``,
    :data:`~.commands.JSON_SECONDS_PER_TERM` per bit of at most :data:`JSON_ENTRIES` points
    and pieces (docs/cli.md, "Time limits")."""
    from ..search.frontier.preamble import max_elements
    entries = min(JSON_ENTRIES, 2 * (max_elements(info) + 1))
    json_out = args.json or args.output
    return seconds_left(args.time_limit, started, EXIT_SECONDS + (
        JSON_SECONDS_PER_TERM * entries * info.n_options if json_out else 0.0))


def run(args) -> int:
    from ..answers import dumps, frontier_json, frontier_report, write_atomic
    from ..prepared import prepare
    from ..problem import load_problem
    from ..search.frontier import frontier

    started = getattr(args, "started", None)
    started = now() if started is None else started
    if args.time_limit is not None and not args.time_limit > 0:
        raise UsageError("--time-limit: must be > 0 seconds")
    problem = load_problem(args.problem)
    c = prepare(problem)
    info = c.info
    fr = frontier(c, method=args.method, time_limit=frontier_seconds(args, started, info),
                  progress=False if args.no_progress else None)
    text = None
    if args.json or args.output:
        text = dumps(frontier_json(info, fr, problem.name))
        if args.output:
            write_atomic(args.output, text)
    sys.stdout.write(text if args.json else frontier_report(info, fr, problem.name) + "\n")
    sys.stdout.flush()
    if args.plot:                                   # after the answer, outside the limit (as jcco solve)
        from ..figures import plot_frontier
        plot_frontier(fr, args.plot, problem.name)
    return 0
