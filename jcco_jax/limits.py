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

from typing import NamedTuple

import jax

from .errors import ProblemError
from .memory import fmt_bytes, memory_budget, require_memory
from .prepared import require_structure_fits, structure_sizes
from .schedule import schedule_count
from .core.team import max_slots
from .structure import InfoStructure

__all__ = ["Estimate", "memory_budget", "structure_sizes", "require_structure_fits", "decomposition_estimate",
           "exhaustive_estimate", "require_decomposition", "require_exhaustive", "require_memory", "fmt_bytes"]

#: exhaustive search: at most this many schedules (an int64 schedule number must hold them)
MAX_EXHAUSTIVE = 2 ** 62
#: exhaustive search: refused when its estimated time is longer than a day
MAX_EXHAUSTIVE_SECONDS = 86400.0


class Estimate(NamedTuple):
    """bytes and seconds (estimates) and whether the bytes fit :func:`memory_budget`."""

    bytes: float
    seconds: float
    fits: bool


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
    bench/bench_scaling.py)."""
    m = max_slots(info)
    d = max(info.obs_dims)
    r = info.state_dim + m * d
    build = max(3 * 8 * 2.0 ** b * (r + (m - b) * d) ** 2 for b in range(m + 1))
    dp = 3 * 8 * info.horizon * 2.0 ** m
    nbytes = build + dp
    seconds = 1e-8 * info.horizon * 2.0 ** m * r ** 2
    return Estimate(nbytes, seconds, nbytes <= memory_budget())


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
