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

import os
from typing import NamedTuple

import jax
import numpy as np

from ._numerics import available_memory_bytes
from .errors import ProblemError
from .schedule import schedule_count
from .core.team import max_slots
from .structure import InfoStructure

__all__ = ["Estimate", "memory_budget", "structure_sizes", "require_structure_fits", "decomposition_estimate",
           "exhaustive_estimate", "require_decomposition", "require_exhaustive", "require_memory", "fmt_bytes"]

#: exhaustive search: at most this many schedules (an int64 schedule number must hold them)
MAX_EXHAUSTIVE = 2 ** 62
#: exhaustive search: refused when its estimated time is longer than a day
MAX_EXHAUSTIVE_SECONDS = 86400.0
_SUFFIX = {"K": 2 ** 10, "M": 2 ** 20, "G": 2 ** 30, "T": 2 ** 40}


class Estimate(NamedTuple):
    """bytes and seconds (estimates) and whether the bytes fit :func:`memory_budget`."""

    bytes: float
    seconds: float
    fits: bool


def memory_budget() -> float:
    """Bytes a computation may use: JCCO_MEMORY_LIMIT, else 75% of what this process can
    still allocate (MemAvailable, or the container's limit where smaller)."""
    env = os.environ.get("JCCO_MEMORY_LIMIT", "").strip().upper()
    if env:
        try:
            return float(env[:-1]) * _SUFFIX[env[-1]] if env[-1] in _SUFFIX else float(env)
        except ValueError:
            raise ProblemError(f"JCCO_MEMORY_LIMIT: expected bytes such as 4G, got {env!r}") from None
    avail = available_memory_bytes()
    avail = 8 * 2 ** 30 if avail is None else avail
    return 0.75 * avail


def fmt_bytes(b: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if b >= size:
            return f"{b / size:.1f} {unit}"
    return f"{b / 1e3:.0f} kB"


def _fmt_seconds(s: float) -> str:
    if s >= 86400 * 365:
        return f"{s / (86400 * 365):.2g} years"
    if s >= 86400:
        return f"{s / 86400:.2g} days"
    if s >= 3600:
        return f"{s / 3600:.2g} hours"
    return f"{s:.0f} s"


def structure_sizes(problem) -> tuple:
    """(n_Z, n_V, slot entries summed over time) of a problem, in O(n H) without building
    its structure: each Y_{i,t} is a slot of Z_h for t <= h < R(i,t)."""
    H, dys = problem.horizon, problem.obs_dims
    diff = np.zeros(H + 2, dtype=np.int64)
    for i, rel in enumerate(problem.release):
        for t, r in enumerate(rel, start=1):
            end = H if r is None else min(r - 1, H)
            if end >= t:
                diff[t] += dys[i]
                diff[end + 1] -= dys[i]
    per_h = np.cumsum(diff)
    D_s = int(per_h.max()) if H else 0
    dx = problem.state_dim
    return dx + D_s, dx + sum(dys) + D_s, int(per_h.sum())


def require_structure_fits(problem) -> None:
    """Refuse, in one line, a problem whose stage arrays would not fit in memory: the
    layout's selection (H+1, n_Z, n_V), the stage matrices and the filter's and Riccati
    recursion's per-stage covariances, about 8 x (H+1) x (n_Z n_V + 4 n_V^2 + 4 n_Z^2) bytes,
    twice over for temporaries."""
    n_Z, n_V, _ = structure_sizes(problem)
    nbytes = 2 * 8.0 * (problem.horizon + 1) * (n_Z * n_V + 4 * n_V ** 2 + 4 * n_Z ** 2)
    require_memory(f"the CIB filter of this problem (H = {problem.horizon}, n_Z = {n_Z}, n_V = {n_V})", nbytes,
                   "reduce the horizon, the agents or the dimensions, or the baseline's delays")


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


def require_memory(what: str, nbytes: float, hint: str) -> None:
    """Refuse, in one line, an allocation estimated above the budget."""
    budget = memory_budget()
    if nbytes > budget:
        raise ProblemError(f"{what} needs about {fmt_bytes(nbytes)}, more than the {fmt_bytes(budget)} "
                           f"available; {hint}")
