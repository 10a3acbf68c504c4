"""The ``jcco`` command line.

    jcco solve PROBLEM.json [PROBLEM.json ...] [--json] [--policy] [--plot FILE] [--alpha A] [--all-schedules]
               [--method auto|exhaustive|decomposition|bounded] [--prune] [--time-limit SECONDS] [--gap G]
               [-o FILE] [--no-policy] [--policy-recursion] [--chunk-size N] [--no-progress] [--verbose] [--closed-loop]
               [--budget K] [--budget-per-step K[,K2,...]]
    jcco check PROBLEM.json
    jcco relax PROBLEM.json [--json] [--alpha A] [--compare] [--steps N] [--restarts R] [--learning-rate LR]
               [--seed S] [--engine auto|riccati|decomposition] [--no-local-search] [--no-progress] [-o FILE]
    jcco stationary PROBLEM.json [--json] [--alpha A] [--plot FILE] [-o FILE] [--no-prune]
    jcco frontier PROBLEM.json [--json] [-o FILE] [--plot FILE] [--method ...] [--time-limit S]
    jcco experiment --out DIR [--structures ...] [--agents N] [--horizon H] [--delay D] [--alpha A ...] [--seeds 1-10]
    jcco --version

Every flag is described by ``jcco COMMAND --help`` (docs/cli.md).  ``jcco solve``'s time
limit counts from the start of :func:`main`, before JAX is imported (docs/cli.md, "Time
limits"); ``--verbose`` (or JCCO_VERBOSE=1, any command) ends with one line on standard
error: the programs compiled and how many of them were read from the persistent cache;
:func:`run` is the command as a process (it ends at once after the answer).  Errors are one
line on standard error and a nonzero exit status (2 for a problem the library refuses or a bad
flag, 1 for anything else); set JCCO_DEBUG=1 for a traceback.  The library words its
refusals in the API's terms (``method='bounded'``); this package prints them in flags
(``--method bounded``) through the one table of :mod:`jcco_jax.cli.translate`.

Modules: :mod:`.parser` (the flags, "did you mean"), :mod:`.commands` (solve, check, relax,
experiment), :mod:`.stationary` and :mod:`.frontier` (those subcommands), :mod:`.translate`.
"""

from __future__ import annotations

import atexit
import os
import sys

from ..cache import default_cache_dir, enable_compilation_cache
from . import commands as _commands
from .commands import UsageError, parse_alpha, require_matplotlib, with_alpha
from .parser import Parser
from .translate import to_flags

__all__ = ["main", "run", "parse_alpha", "with_alpha", "require_matplotlib", "build_parser", "to_flags"]


def _compilation_cache() -> None:
    """Keep compiled programs between runs (``jcco`` only, never on import of the library):
    :func:`enable_compilation_cache` with its default folder, unless the user set
    JAX_COMPILATION_CACHE_DIR (then JAX uses theirs, as configured) or JCCO_NO_CACHE=1."""
    if os.environ.get("JCCO_NO_CACHE") or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    enable_compilation_cache(default_cache_dir())


def build_parser() -> Parser:
    """The whole ``jcco`` parser (:func:`jcco_jax.cli.parser.build_parser` with the
    stationary and frontier subcommands)."""
    from . import frontier, parser, stationary
    return parser.build_parser(more=(stationary.add_parser, frontier.add_parser))


def _run(args) -> int:
    from . import commands, frontier, stationary

    if getattr(args, "plot", None) and args.command != "solve":
        require_matplotlib()
    return {"solve": commands.run_solve, "check": commands.run_check, "relax": commands.run_relax,
            "experiment": commands.run_experiment, "stationary": stationary.run,
            "frontier": frontier.run}[args.command](args)


def _starting(args):
    """The first words of a ``jcco solve`` whose progress is on (standard error a terminal,
    no ``--no-progress``), said before JAX is imported; returns that status line (off for
    the other commands)."""
    from ..status import Status
    status = Status(None if args.command == "solve" and not args.no_progress else False)
    status.say("starting: importing JAX, reading and checking the problem")
    return status


def _verbose(args) -> bool:
    return bool(getattr(args, "verbose", False) or os.environ.get("JCCO_VERBOSE"))


def _compile_line() -> str:
    """``jcco: compiled N programs (M read from the persistent cache), S s compiling``."""
    from ..programs import stats
    st = stats()
    return (f"jcco: compiled {st.compiled} programs ({st.cache_hits} read from the persistent cache), "
            f"{st.compile_seconds:.2f} s compiling")


def main(argv=None) -> int:
    """``jcco``: parse ``argv`` (default: the process's arguments), run the subcommand, return
    its exit status; a refused problem or flag is one line on standard error (status 2)."""
    started = _commands.now()                  # jcco solve's time limit counts from here
    from ..errors import ProblemError

    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] and argv[0].startswith("--") and not any(f.startswith(argv[0]) for f in parser.flags()):
        parser.error(f"unrecognized arguments: {argv[0]}")      # jcco --verison: not "COMMAND required"
    args, extra = parser.parse_known_args(argv)
    if extra:                  # a bad flag: the subcommand's own refusal (the closest flag), not the top level's
        parser.subcommands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    args.started = started
    status = _starting(args)
    try:
        _compilation_cache()
        if _verbose(args):
            from ..programs import stats
            stats()                            # counts from here: the listeners registered
        try:
            return _run(args)
        finally:
            status.close()
    except ProblemError as e:
        print(f"jcco: error: {to_flags(str(e))}", file=sys.stderr)
        return 2
    except UsageError as e:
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
    finally:
        if _verbose(args):
            print(_compile_line(), file=sys.stderr)


def run() -> None:
    """The ``jcco`` command as a process (the console script, ``python -m jcco_jax``):
    :func:`main`, then the process ends at once with its status: standard output and error
    flushed and the exit handlers run (JAX's own included), Python's teardown of the
    interpreter's objects skipped (0.1-0.4 s with JAX loaded, measured: docs/performance.md),
    since nothing is left to do after the answer."""
    status = main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):          # a closed pipe: nothing more can be said
            pass
    run_handlers = getattr(atexit, "_run_exitfuncs", None)
    if run_handlers is None:                   # pragma: no cover - not CPython: the usual exit
        sys.exit(status)
    run_handlers()
    os._exit(status)
