"""What a search or a table would cost, estimated before it is built, and one-line refusals.

Every estimate here is an estimate (stated as such in the messages): bytes from the array
shapes the computation allocates, seconds from per-operation rates calibrated by the
benchmarks on a CPU (README, Performance; an accelerator is assumed 50x faster for the
exhaustive search), so that a refusal errs only on runs that would take hours.  A refusal
names what to change as the API's arguments (``method='bounded'``); the CLI prints those
as its flags.  The memory budget is 75% of the memory the operating system reports available
(``MemAvailable``, or the container's limit), or ``JCCO_MEMORY_LIMIT`` (bytes, or with a K/M/G suffix) where set.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import numpy as np

from .errors import ProblemError
from .memory import fmt_bytes, memory_budget, require_memory
from .programs import register_cache
from .prepared import require_structure_fits, structure_sizes
from .schedule import schedule_count
from .core.team import max_slots
from .structure import InfoStructure

__all__ = ["Estimate", "memory_budget", "structure_sizes", "require_structure_fits", "decomposition_estimate",
           "exhaustive_estimate", "require_decomposition", "require_exhaustive", "require_memory", "fmt_bytes",
           "speed_factor", "decomposition_in_time", "decomposition_in_runs", "note_decomposition", "AUTO_LIMIT_SHARE",
           "SPEED_CAP", "SPEED_REFERENCE_SECONDS", "RUNS_FROM_SECONDS"]

#: exhaustive search: at most this many schedules (an int64 schedule number must hold them)
MAX_EXHAUSTIVE = 2 ** 62
#: exhaustive search: refused when its estimated time is longer than a day
MAX_EXHAUSTIVE_SECONDS = 86400.0


#: ``auto`` under a time limit runs the decomposition only where its estimated time on this
#: machine now (:func:`decomposition_in_time`) is at most this share of the time left
AUTO_LIMIT_SHARE = 0.5
#: the slowest :func:`speed_factor` believed (past it the machine is called this slow)
SPEED_CAP = 8.0
#: :func:`speed_factor`'s work took this long on the 2-core x86_64 CPU of docs/performance.md
#: (the least of 40 runs, 2026-12-24; the median 15.5 ms, other jobs running)
SPEED_REFERENCE_SECONDS = 9.0e-3
#: a time-limited decomposition whose estimate is at least this long runs its stage tables
#: in several runs of times, the deadline checked between them (:func:`decomposition_in_runs`)
RUNS_FROM_SECONDS = 0.5

_COMPILED: set = set()          # the shapes whose decomposition this process compiled
register_cache(_COMPILED.clear)     # forgotten with JAX's caches (jcco_jax.programs)


class Estimate(NamedTuple):
    """bytes and seconds (estimates) and whether the bytes fit :func:`memory_budget`;
    compile_seconds: what compiling its programs adds on a first run (no persistent cache)."""

    bytes: float
    seconds: float
    fits: bool
    compile_seconds: float = 0.0


def _fmt_seconds(s: float) -> str:
    if s >= 86400 * 365:
        return f"{s / (86400 * 365):.2g} years"
    if s >= 86400:
        return f"{s / 86400:.2g} days"
    if s >= 3600:
        return f"{s / 3600:.2g} hours"
    return f"{s:.0f} s"


def decomposition_estimate(info: InfoStructure) -> Estimate:
    """The decomposition's tables: H x 2^m stage problems; the subset-lattice build holds
    about 3 x 2^b covariances of size (r + (m - b) d)^2 at level b, and the dynamic program
    three (H, 2^m) tables.  Time: 1e-8 s x H x 2^m x r^2 (the rate calibrated by
    bench/bench_scaling.py).  Compilation: 1 s + 0.5 s per element of its unrolled loops,
    the larger of m d (the lattice's conditioning) and the most free gain entries at one time
    (the stage problem's elimination); measured 1.1-1.7 s at 2, 1.5 s at 4, 4.2-5.1 s at 10,
    13.3 s at 30 (2026-12-24, the 2-core x86_64 CPU, jax 0.10.2, no persistent cache)."""
    m = max_slots(info)
    d = max(info.obs_dims)
    r = info.state_dim + m * d
    build = max(3 * 8 * 2.0 ** b * (r + (m - b) * d) ** 2 for b in range(m + 1))
    dp = 3 * 8 * info.horizon * 2.0 ** m
    nbytes = build + dp
    seconds = 1e-8 * info.horizon * 2.0 ** m * r ** 2
    free = np.asarray(info.layout.free_on)[1:].sum(axis=-1)
    unrolled = max(m * d, int(free.max()) if free.size else 0)
    return Estimate(nbytes, seconds, nbytes <= memory_budget(), 1.0 + 0.5 * unrolled)


def speed_factor() -> float:
    """How many times slower than :data:`SPEED_REFERENCE_SECONDS` this machine runs a fixed
    piece of work now (small NumPy products in a Python loop: 9 ms), between 1 and
    :data:`SPEED_CAP`: the other jobs' load, or a slower CPU."""
    t = time.perf_counter()
    a, acc = np.eye(8) * 0.5, {}
    for i in range(6000):
        a = np.tanh(a @ a + 0.01)
        acc[i % 64] = acc.get(i % 64, 0.0) + float(a[0, 0])
    return min(SPEED_CAP, max(1.0, (time.perf_counter() - t) / SPEED_REFERENCE_SECONDS))


def decomposition_in_runs(info: InfoStructure) -> bool:
    """Whether a time-limited decomposition runs its stage tables in several runs of times
    (estimated at least :data:`RUNS_FROM_SECONDS`), so that it can stop between them."""
    return decomposition_estimate(info).seconds >= RUNS_FROM_SECONDS


def _shape(info: InfoStructure, runs: bool) -> tuple:
    lay = info.layout
    return (info.horizon, info.state_dim, info.n_Z, tuple(info.obs_dims), tuple(info.control_dims),
            max_slots(info), np.shape(lay.free_on), runs)


def note_decomposition(info: InfoStructure, runs: bool) -> None:
    """Record that this process compiled the decomposition of ``info``'s shape (in runs of
    times or not): :func:`decomposition_in_time` then counts no compilation for it."""
    _COMPILED.add(_shape(info, runs))


def decomposition_in_time(info: InfoStructure, seconds: float) -> bool:
    """Whether the decomposition (its compilation unless this process compiled its shape,
    then its run), estimated on this machine now (:func:`speed_factor`, measured only where
    it could matter), takes at most :data:`AUTO_LIMIT_SHARE` of ``seconds``."""
    est = decomposition_estimate(info)
    compiled = _shape(info, decomposition_in_runs(info)) in _COMPILED
    need = est.seconds + (0.0 if compiled else est.compile_seconds)
    room = AUTO_LIMIT_SHARE * seconds
    return need <= room and (need * SPEED_CAP <= room or need * speed_factor() <= room)


def exhaustive_estimate(info: InfoStructure, prune: bool = False) -> Estimate:
    """N schedules at 1.5e-6 s x H x (n_V / 7)^2.5 each on the CPU (the rate calibrated by
    bench/bench_scaling.py); 50x faster on an accelerator.  Memory is bounded by the chunking."""
    N = schedule_count(info, prune)
    per = 1.5e-6 * info.horizon * (info.n_V / 7.0) ** 2.5
    if jax.default_backend() != "cpu":
        per /= 50.0
    return Estimate(0.0, float(N) * per, True)


def require_exhaustive(info: InfoStructure, prune: bool = False, what: str = "method='exhaustive'",
                       fix: str = "use method='decomposition' or 'bounded' (or 'auto')") -> None:
    """Refuse, in one line, an enumeration that cannot finish (count or time): ``what`` names
    the call that asked for it, ``fix`` what to change (both in the API's terms)."""
    N = schedule_count(info, prune)
    est = exhaustive_estimate(info, prune)
    if N >= MAX_EXHAUSTIVE or est.seconds > MAX_EXHAUSTIVE_SECONDS:
        raise ProblemError(
            f"{what}: {N:.3e} schedules (about {_fmt_seconds(est.seconds)} at the estimated rate) cannot be "
            f"enumerated; {fix}")


def require_decomposition(info: InfoStructure) -> None:
    """Refuse, in one line, a decomposition whose tables would not fit in memory."""
    est = decomposition_estimate(info)
    if not est.fits:
        raise ProblemError(
            f"method='decomposition': {max_slots(info)} observations may be private at one time; its tables "
            f"need about {fmt_bytes(est.bytes)}, more than the {fmt_bytes(memory_budget())} available; "
            "use method='bounded' (or 'auto')")
