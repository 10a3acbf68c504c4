"""``jcco stationary PROBLEM.json [--json] [-o FILE] [--no-prune]``.

Wired into ``jcco`` (:mod:`jcco_jax.cli`, which owns the error handling: one line on
standard error, exit status 2 for a refused problem) by ``add_parser(subparsers)`` and
``run(args)``.
"""

from __future__ import annotations

import sys

__all__ = ["add_parser", "run"]


def add_parser(subparsers):
    s = subparsers.add_parser(
        "stationary", help="optimal steady-state schedule and controller of a time-invariant or periodic problem")
    s.add_argument("problem", help="a jcco-problem/1 JSON file whose entries repeat with a period")
    s.add_argument("--json", action="store_true", help="print the jcco-stationary/1 answer on standard output")
    s.add_argument("-o", "--output", help="also write the JSON answer to this file (whole or not at all)")
    s.add_argument("--no-prune", action="store_true",
                   help="search every share time before the release, not only share-at-once (the dominance check)")
    return s


def run(args) -> int:
    from ..problem import load_problem
    from ..answers import dumps, stationary_json, stationary_report, write_atomic
    from .solve import solve_stationary

    problem = load_problem(args.problem)
    res = solve_stationary(problem, prune=not getattr(args, "no_prune", False))
    text = None
    if args.json or args.output:
        text = dumps(stationary_json(res))
        if args.output:
            write_atomic(args.output, text)
    sys.stdout.write(text if args.json else stationary_report(res) + "\n")
    return 0
