"""The library's words -> the command line's: the one table from API arguments to flags.

The library names what a caller can change in the caller's terms, as API arguments written
``name=value`` or ``name=`` (``use method='decomposition' or 'bounded' (or 'auto')``,
``keep_all=True: not available with budget= or budget_per_step=``); it never names a
flag.  The ``jcco`` command passes each :class:`~jcco_jax.errors.ProblemError` message
through :func:`to_flags` before printing it, so its user reads the flag they would type
(``use --method decomposition or bounded (or auto)``, ``--all-schedules: not available
with --budget or --budget-per-step``).  Words that are not in the table are left alone,
and so is anything that is not written ``name=``: a problem's fields (``alpha: ...``,
``A at time 5 ...``) are the file's keys, the same for both.

The readable report's pointers to more output (:class:`~jcco_jax.answers.Hints`) are
given as :data:`CLI_HINTS`, in flags, by the CLI.
"""

from __future__ import annotations

import re
from typing import Dict, Tuple

__all__ = ["VALUED", "SWITCHES", "CLI_HINTS", "CLI_HINT_WORDS", "to_flags", "flag_of"]

#: API argument -> the flag that takes its value (``method='bounded'`` -> ``--method bounded``).
#: One table for every command: an argument has the same flag wherever it appears.
VALUED: Dict[str, str] = {
    # solve, budget_search, frontier
    "method": "--method", "time_limit": "--time-limit", "gap": "--gap", "chunk_size": "--chunk-size",
    "budget": "--budget", "budget_per_step": "--budget-per-step",
    # prices: the problem's alpha (overridden by --alpha), run_experiment's alphas
    "alpha": "--alpha", "alphas": "--alpha",
    # run_experiment
    "seeds": "--seeds", "structures": "--structures", "agents": "--agents", "horizon": "--horizon",
    "delay": "--delay", "dims": "--dims",
    # relax_search
    "steps": "--steps", "restarts": "--restarts", "learning_rate": "--learning-rate", "seed": "--seed",
    "engine": "--engine",
}

#: (API argument, value) -> the switch that sets it; ``None``: the argument named bare (``keep_all=``).
SWITCHES: Dict[Tuple[str, str], str] = {
    ("keep_all", "True"): "--all-schedules", ("keep_all", None): "--all-schedules",
    ("prune", "True"): "--prune", ("prune", "False"): "--no-prune", ("prune", None): "--prune",
    ("policy", "False"): "--no-policy", ("policy", None): "--no-policy",
    ("full_policy", "True"): "--full-policy", ("full_policy", None): "--full-policy",
    ("recursion", "True"): "--policy-recursion", ("recursion", None): "--policy-recursion",
    ("progress", "False"): "--no-progress",
    ("polish", "False"): "--no-local-search",
    ("figures", "False"): "--no-figures",
    ("relax", "True"): "--relax", ("frontier", "True"): "--frontier",
}

#: the report's pointers to more output, as the ``jcco solve`` user asks for them (the fields
#: of :class:`~jcco_jax.answers.Hints`; ``CLI_HINTS`` is that Hints, built on first use so that
#: importing the CLI imports no JAX)
CLI_HINT_WORDS: Dict[str, str] = {"full_answer": "--json", "gains": "--policy", "no_policy": "--no-policy",
                                  "full_policy": "--json --full-policy"}


def __getattr__(name):
    if name == "CLI_HINTS":
        from ..answers import Hints
        return Hints(**CLI_HINT_WORDS)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

_NAMES = sorted({*VALUED, *(name for name, _ in SWITCHES)}, key=len, reverse=True)
_QUOTED = r"'[^']*'|\"[^\"]*\""
# one or more quoted alternatives: 'decomposition' or 'bounded' (or 'auto')
_ALTERNATIVES = rf"(?:{_QUOTED})(?:(?:,\s*|\s+or\s+|\s*\(or\s+)(?:{_QUOTED}))*"
_VALUE = rf"{_ALTERNATIVES}|\([^)]*\)|\[[^\]]*\]|[^\s:;,()\[\]'\"]+"
# not part of a longer name (``fs.method=``, ``--budget=``) nor a call's argument (``solve(keep_all=True)``)
_ARG = re.compile(rf"(?<![\w.\-])(?<!\w\()(?P<name>{'|'.join(_NAMES)})=(?P<value>{_VALUE})?")


def flag_of(name: str, value=None) -> str:
    """The flag of API argument ``name`` (with ``value``, as written in a message; None: bare):
    ``flag_of("keep_all", "True") == "--all-schedules"``, ``flag_of("method") == "--method"``;
    a name not in the table is returned as it is."""
    switch = SWITCHES.get((name, value))
    if switch is not None:
        return switch
    if name in VALUED:
        return VALUED[name] if value is None else f"{VALUED[name]} {_unquote(value)}"
    return name if value is None else f"{name}={value}"


def _unquote(value: str) -> str:
    """``'decomposition' or 'bounded'`` -> ``decomposition or bounded`` (a list or tuple as it is)."""
    return re.sub(_QUOTED, lambda m: m.group(0)[1:-1], value) if value[:1] in "'\"" else value


def _replace(m: re.Match) -> str:
    name, value = m.group("name"), m.group("value")
    if (name, value) in SWITCHES or (value is None and (name, None) in SWITCHES) or name in VALUED:
        return flag_of(name, value)
    return m.group(0)                                   # a switch with a value it has no flag for


def to_flags(message: str) -> str:
    """``message`` with every API argument of the table written as the flag that sets it.

    >>> to_flags("keep_all=True: not available with budget= or budget_per_step=")
    '--all-schedules: not available with --budget or --budget-per-step'
    >>> to_flags("use method='decomposition' or 'bounded' (or 'auto')")
    'use --method decomposition or bounded (or auto)'
    """
    return _ARG.sub(_replace, message)
