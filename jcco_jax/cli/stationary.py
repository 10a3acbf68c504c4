"""``jcco stationary PROBLEM.json [--json] [--alpha A] [--plot FILE] [-o FILE] [--no-prune]``.

Wired into ``jcco`` (:func:`jcco_jax.cli.main`, which owns the error handling: one line on
standard error, exit status 2 for a refused problem) by ``add_parser(subparsers)`` and
``run(args)``; ``--alpha`` is applied as in ``jcco solve`` (:func:`.commands.with_alpha`).
"""

from __future__ import annotations

import sys

from .commands import parse_alpha, with_alpha
from .parser import ALPHA_HELP

__all__ = ["add_parser", "run"]


def add_parser(subparsers):
    s = subparsers.add_parser(
        "stationary", help="optimal steady-state schedule and controller of a time-invariant or periodic problem",
        description="The optimal steady-state (periodic) communication schedule and controller of a problem "
                    "whose entries repeat with a period: average cost per stage, the schedule as an agent x "
                    "phase grid, no-sharing and full-sharing averages (docs/stationary.md).")
    s.add_argument("problem", help="a jcco-problem/1 JSON file whose entries repeat with a period")
    s.add_argument("--json", action="store_true", help="print the jcco-stationary/1 answer on standard output")
    s.add_argument("--alpha", metavar="A", help=ALPHA_HELP)
    s.add_argument("--plot", metavar="FILE", help="draw the periodic schedule (agent x phase) and the cost split "
                                                  "to this PNG (needs matplotlib: pip install '.[plot]')")
    s.add_argument("-o", "--output", help="also write the JSON answer to this file (whole or not at all)")
    s.add_argument("--no-prune", action="store_true",
                   help="search every share time before the release, not only share-at-once (the dominance check)")
    return s


def run(args) -> int:
    from ..answers import dumps, stationary_json, stationary_report, write_atomic
    from ..problem import load_problem
    from ..stationary.solve import solve_stationary

    plot = getattr(args, "plot", None)
    prices = None if args.alpha is None else parse_alpha(args.alpha)     # a bad price before any work
    problem = with_alpha(load_problem(args.problem), prices)
    res = solve_stationary(problem, prune=not getattr(args, "no_prune", False))
    text = None
    if args.json or args.output:
        text = dumps(stationary_json(res))
        if args.output:
            write_atomic(args.output, text)
    sys.stdout.write(text if args.json else stationary_report(res) + "\n")
    if plot:
        from ..figures import plot_stationary
        plot_stationary(res, plot)
    return 0
