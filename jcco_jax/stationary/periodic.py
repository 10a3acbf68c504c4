"""Period detection of a problem file and the periodic model it describes.

A problem is *periodic with period p* when every time-indexed entry repeats:
X[h] = X[h - p] for every h < H (0-based, as in problem-file keys) and every key
A, B, E, Sigma_0, Sigma_obs, Q1 (the terminal Q1[H] excepted) and Q2, and the baseline's
release delay R(i, t) - t depends on t only through t mod p.  p = 1 is a time-invariant
problem; a turn-based baseline needs p to be a multiple of n.  The smallest such p is the
period; the file must show two whole periods (2 p <= H) unless p is the structural
minimum (1, or n for turn-based) -- otherwise nothing in the file says it repeats, and it
is refused with one line naming the first key and time that break the minimal period.

From the period on, nothing of the file's horizon matters: :func:`unroll` builds
finite-horizon problems of any length with the same phases, which is how the stationary
code reuses the finite-horizon layout (the slots of Z_h, the stage matrices, the free
prescription entries) on one period in the middle of a long horizon.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import numpy as np

from .._numerics import block_offsets
from ..errors import ProblemError
from ..problem import Params, Problem

__all__ = ["PeriodicModel", "detect_period", "periodic_model", "unroll"]

# entries are compared exactly up to this relative tolerance (files written by a program that
# rounds the same matrix twice the same way compare equal; anything else is a different matrix)
_PERIOD_RTOL = 1e-12


class PeriodicModel(NamedTuple):
    """A periodic problem reduced to one period (numpy, float64).

    period: p; delay: (n, p) int, R(i, t) - t for t of phase q (0-based q = (t - 1) mod p),
    0 = common at once; params: :class:`Params` with a time axis of length p (Q1 (p, dx, dx),
    no terminal entry; Sigma_1 as in the file); the static fields of the file's problem.
    """

    period: int
    delay: np.ndarray
    params: Params
    problem: Problem

    @property
    def max_delay(self) -> int:
        return int(self.delay.max()) if self.delay.size else 0


def _differs(a, b) -> bool:
    scale = max(float(np.max(np.abs(a), initial=0.0)), float(np.max(np.abs(b), initial=0.0)), 1e-300)
    return bool(np.max(np.abs(a - b), initial=0.0) > _PERIOD_RTOL * scale)


def _blocks(problem: Problem):
    """(key, list over h of per-block matrices) for every time-indexed entry, named as in files."""
    P = problem.params
    cu = block_offsets(problem.control_dims)
    cy = block_offsets(problem.obs_dims)
    n, H = problem.agents, problem.horizon
    def at(key, h, i=None):                      # 1-based times and agents, as in problem messages
        return f"{key} at time {h + 1}" + ("" if i is None else f", agent {i + 1}")

    out = [("A", [[(at("A", h), P.A[h])] for h in range(H)])]
    out.append(("B", [[(at("B", h, i), P.B[h][:, cu[i]:cu[i + 1]]) for i in range(n)] for h in range(H)]))
    out.append(("E", [[(at("E", h, i), P.E[h][cy[i]:cy[i + 1]]) for i in range(n)] for h in range(H)]))
    out.append(("Sigma_0", [[(at("Sigma_0", h), P.Sigma_0[h])] for h in range(H)]))
    out.append(("Sigma_obs", [[(at("Sigma_obs", h, i), P.Sigma_obs[h][cy[i]:cy[i + 1], cy[i]:cy[i + 1]])
                               for i in range(n)] for h in range(H)]))
    out.append(("Q1", [[(at("Q1", h), P.Q1[h])] for h in range(H)]))
    out.append(("Q2", [[(at("Q2", h), P.Q2[h])] for h in range(H)]))
    return out


def _first_break(problem: Problem, p: int) -> Optional[str]:
    """The first 'key at time h' (in time order, then key order) with entry != the one p earlier."""
    blocks = _blocks(problem)
    for h in range(p, problem.horizon):
        for _, per_h in blocks:
            for (key, M), (key0, M0) in zip(per_h[h], per_h[h - p]):
                if _differs(np.asarray(M), np.asarray(M0)):
                    return f"{key}: differs from {key0}"
    structure = problem.baseline_dict.get("structure")
    if structure is None:  # a release table: the delay must repeat too (checked by _delays)
        try:
            _delays(problem, p)
        except ProblemError as e:
            return str(e)
    return None


def _delays(problem: Problem, p: int) -> np.ndarray:
    """(n, p) release delays R(i, t) - t of a periodic baseline; ProblemError naming the entry."""
    n, H = problem.agents, problem.horizon
    base = problem.baseline_dict
    s = base.get("structure")
    D = np.full((n, p), -1, np.int64)
    if s is not None:
        for q in range(p):
            t = q + 1
            for i in range(n):
                if s == "one_step_delay":
                    D[i, q] = 1
                elif s == "one_direction_one_step_delay":
                    D[i, q] = 0 if i == 0 else 1
                elif s == "single_controller":
                    D[i, q] = 0 if i == 0 else int(base["delay"])
                elif s == "turn_based":
                    tau = t + ((i - (t - 1)) % n)       # agent i+1's first control time >= t
                    D[i, q] = tau + 1 - t
        return D
    rel = problem.release
    for i in range(n):
        for t in range(1, H + 1):
            r = rel[i][t - 1]
            q = (t - 1) % p
            key = f"baseline.release, agent {i + 1}, label time {t}"
            if r is None:
                continue
            if D[i, q] < 0:
                D[i, q] = r - t
            elif r - t != D[i, q]:
                return_msg = (f"{key}: release delay {r - t} differs from {D[i, q]} at phase {q + 1} "
                              f"(the release table does not repeat with period {p})")
                raise ProblemError(return_msg)
        for t in range(1, H + 1):
            q = (t - 1) % p
            if rel[i][t - 1] is None and D[i, q] >= 0 and t + D[i, q] <= H:
                raise ProblemError(f"baseline.release, agent {i + 1}, label time {t}: null, but Y_{{{i + 1},{t}}} would be released "
                                   f"at {t + D[i, q]} <= H by the period-{p} pattern (the release table does not repeat)")
    for i in range(n):
        for q in range(p):
            if D[i, q] < 0:
                raise ProblemError(f"baseline.release, agent {i + 1}, label time {q + 1}: the release delay of agent {i + 1}'s observations "
                                   f"at phase {q + 1} is not given (a stationary analysis needs every observation "
                                   f"released after a bounded delay, shown in the file)")
    return D


def detect_period(problem: Problem) -> int:
    """The period p of a problem (see the module doc); ProblemError naming the first break."""
    n, H = problem.agents, problem.horizon
    p_min = n if problem.baseline_dict.get("structure") == "turn_based" else 1
    if H < p_min:
        raise ProblemError(f"horizon: a turn-based problem needs horizon >= n = {n} to show one period, got {H}")
    first = None
    for p in range(p_min, max(p_min, H // 2) + 1, p_min):
        br = _first_break(problem, p)
        if br is None:
            return p
        if first is None:
            first = br
    raise ProblemError(f"{first} (not periodic: no period p <= H/2{' that is a multiple of n' if p_min > 1 else ''} "
                       f"repeats every entry)")


def periodic_model(problem: Problem) -> PeriodicModel:
    """Detect the period and reduce the problem to one period."""
    p = detect_period(problem)
    D = _delays(problem, p)
    P = problem.params
    sl = lambda x: np.asarray(x, np.float64)[:p]  # noqa: E731
    params = Params(A=sl(P.A), B=sl(P.B), E=sl(P.E), Sigma_1=np.asarray(P.Sigma_1, np.float64),
                    Sigma_0=sl(P.Sigma_0), Sigma_obs=sl(P.Sigma_obs), Q1=sl(P.Q1), Q2=sl(P.Q2))
    return PeriodicModel(period=p, delay=D, params=params, problem=problem)


def unroll(model: PeriodicModel, horizon: int, params: Optional[Params] = None,
           Q1_final=None) -> Problem:
    """The finite-horizon problem of ``horizon`` steps with the model's phases (time h has
    phase (h - 1) mod p) and release R(i, t) = t + delay (None beyond the horizon).

    ``params`` (optional, one period of arrays, same shapes) replaces the model's numbers;
    ``Q1_final`` (dx, dx) the terminal cost (default: the phase-1 Q1).
    """
    pr = model.problem
    p, D = model.period, model.delay
    P = model.params if params is None else params
    H = int(horizon)
    ph = np.arange(H) % p
    take = lambda x: np.asarray(x, np.float64)[ph]  # noqa: E731
    Q1 = np.asarray(P.Q1, np.float64)
    q_end = Q1[H % p] if Q1_final is None else np.asarray(Q1_final, np.float64)
    rel = tuple(tuple((t + int(D[i, (t - 1) % p])) if t + int(D[i, (t - 1) % p]) <= H else None
                      for t in range(1, H + 1)) for i in range(pr.agents))
    new = Params(A=take(P.A), B=take(P.B), E=take(P.E), Sigma_1=np.asarray(P.Sigma_1, np.float64),
                 Sigma_0=take(P.Sigma_0), Sigma_obs=take(P.Sigma_obs),
                 Q1=np.concatenate([take(Q1), q_end[None]]), Q2=take(P.Q2))
    return pr._replace(horizon=H, release=rel, baseline=(("release", rel),), params=new)


def named_baseline(problem: Problem) -> Tuple[str, Optional[int]]:
    """(structure or 'release', delay or None), for reports."""
    b = problem.baseline_dict
    return (b.get("structure", "release"), b.get("delay"))
