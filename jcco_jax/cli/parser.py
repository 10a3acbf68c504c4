"""The ``jcco`` argument parser: every subcommand's flags, and "did you mean" for a mistyped one.

A flag or a subcommand that is not one of the command's (``jcco solve x.json --time-limt 5``,
``jcco slove x.json``, ``--method decompositon``) is refused in one line naming the closest
valid one (:func:`difflib.get_close_matches`), exit status 2; where nothing is close, the
usual usage text and error.
"""

from __future__ import annotations

import argparse
import difflib
import re
import sys

__all__ = ["Parser", "build_parser", "ALPHA_HELP", "METHODS"]

ALPHA_HELP = ("price per shared observation element, overriding the file's communication.cost_per_element: "
              "one number for every agent (0.1) or one per agent, comma-separated (0.1,0.2,0.3)")
#: the search methods of jcco solve and jcco frontier (jcco_jax.solve.METHODS)
METHODS = ["auto", "exhaustive", "decomposition", "bounded"]

_CHOICE = re.compile(r"^(?P<head>.*invalid choice: (?P<bad>'[^']*'|\S+)) \(choose from (?P<choices>.*)\)$")


def _close(word: str, candidates) -> str:
    found = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return found[0] if found else ""


class Parser(argparse.ArgumentParser):
    """An :class:`argparse.ArgumentParser` whose refusal of an unknown flag or choice names
    the closest valid one in one line (``jcco solve: error: unrecognized arguments:
    --time-limt 5 (did you mean --time-limit?)``)."""

    def flags(self):
        """Every option string of this parser (``--json``, ``-o``, ...)."""
        return [s for action in self._actions for s in action.option_strings]

    def closest_flag(self, token: str) -> str:
        """The long flag closest to ``token`` (``--time-limt=5`` -> ``--time-limit``), "" where
        none is close: compared without the dashes, which every flag shares."""
        names = {f.lstrip("-"): f for f in self.flags() if f.startswith("--")}
        best = _close(token.split("=", 1)[0].lstrip("-"), names)
        return names[best] if best else ""

    def suggestion(self, message: str) -> str:
        """``message`` with "did you mean ...?" where an unknown flag or choice in it is close to
        a valid one; "" where none is."""
        m = _CHOICE.match(message)
        if m:
            choices = [c.strip().strip("'\"") for c in m.group("choices").split(",")]
            best = _close(m.group("bad").strip("'\""), choices)
            return f"{m.group('head')} (did you mean {best}?)" if best else ""
        if message.startswith("unrecognized arguments: "):
            tokens = message[len("unrecognized arguments: "):].split()
            pairs = [(t, self.closest_flag(t)) for t in tokens if t.startswith("-")]
            pairs = [(t, best) for t, best in pairs if best]
            if len(pairs) == 1:
                return f"{message} (did you mean {pairs[0][1]}?)"
            if pairs:
                return f"{message} (did you mean " + ", ".join(f"{b} for {t}" for t, b in pairs) + "?)"
        return ""

    def error(self, message: str):
        hint = self.suggestion(message)
        if not hint:
            super().error(message)                # usage and the error, exit status 2
        self.exit(2, f"{self.prog}: error: {hint}\n")


def _add_solve(sub) -> None:
    s = sub.add_parser("solve", help="optimal open-loop schedule and control strategy of a problem file",
                       description="The optimal open-loop communication schedule and control strategy of each "
                                   "problem file; by default a readable report (costs, bound, value of "
                                   "communication, the schedule as an agent x time grid).")
    s.add_argument("problem", nargs="+", help="jcco-problem/1 JSON file(s); several are solved in one process")
    s.add_argument("--json", action="store_true", help="print the jcco-solution/1 answer on standard output "
                                                       "(several files: one answer per line)")
    s.add_argument("--policy", action="store_true",
                   help="print the control strategy's gains in the report (the --json answer always has them: the "
                        "full policy where small, else the same strategy as a state-space controller)")
    s.add_argument("--plot", metavar="FILE", help="draw the schedule (agent x time) and the cost split to this PNG "
                                                  "(one problem file; needs matplotlib: pip install '.[plot]')")
    s.add_argument("--alpha", metavar="A", help=ALPHA_HELP)
    s.add_argument("--all-schedules", action="store_true", help="add every schedule's costs (with --json)")
    s.add_argument("-o", "--output", help="also write the JSON answer to this file (whole or not at all)")
    s.add_argument("--method", choices=METHODS, default="auto",
                   help="exhaustive: Theorem 4 on every schedule; decomposition: the per-time dynamic "
                        "program (and, with --all-schedules, every schedule's cost from its stage tables); "
                        "bounded: branch and bound with a certified lower bound (any size); "
                        "auto (default): the decomposition where its tables fit, else bounded")
    s.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="answer within this long, counted from the command's start (default 60): a bounded "
                        "search gets what the preparation, the policy and the output leave, and answers with "
                        "its best schedule and certified bound")
    s.add_argument("--gap", type=float, default=0.0,
                   help="stop a bounded search once its certified relative gap is at most this (default 0: prove)")
    s.add_argument("--prune", action="store_true",
                   help="only schedules that share each observation at its own time or never (exact)")
    s.add_argument("--no-policy", action="store_true", help="skip the control strategy (huge problems)")
    s.add_argument("--full-policy", action="store_true",
                   help="with --json or -o: give the full policy (observation and expanded forms of every agent and "
                        "time) however large; by default it is given where its JSON is at most about 100 kB, the "
                        "compact controller otherwise (docs/format.md)")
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
    s.add_argument("--no-progress", action="store_true",
                   help="say nothing on standard error while working (default: on a terminal, what is "
                        "happening and a progress bar)")
    s.add_argument("--verbose", action="store_true",
                   help="end with one line on standard error: the programs compiled and how many were read "
                        "from the persistent cache (also JCCO_VERBOSE=1, any command)")


def _add_check(sub) -> None:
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


def _add_relax(sub) -> None:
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


def _add_experiment(sub) -> None:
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


def build_parser(more=()) -> Parser:
    """The ``jcco`` parser with solve, check, relax, experiment and the subcommands that the
    functions ``more`` add (each ``add(subparsers)``); ``.subcommands``: name -> its parser
    (its own usage on a bad flag)."""
    p = Parser(prog="jcco", description="Joint communication-control strategy optimisation (LQG).")
    version = getattr(sys.modules.get("jcco_jax"), "__version__", "unknown")
    p.add_argument("--version", action="version", version=f"jcco {version}", help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_solve, _add_check, _add_relax, _add_experiment, *more):
        add(sub)
    p.subcommands = sub.choices
    return p
