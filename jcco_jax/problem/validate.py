"""Validation of the parts of a problem, one line per mistake.

Messages name the key and, 1-based as in the file format and the paper, the time and the
agent: "A at time 5", "B at time 2, agent 1", "Sigma_obs (every time), agent 3" for the
time-invariant shorthand, "row 2" of a matrix.  The functions here check one piece each
(a matrix, a covariance, the baseline, the prices); :mod:`.format` puts them together.
"""

from __future__ import annotations

import difflib
import json
import math
import numbers
from typing import Tuple

import numpy as np

from .._numerics import block_offsets
from ..errors import ProblemError
from ..memory import require_memory
from .params import Problem
from .release import STRUCTURES, release_table, structure_hint, turn_based_controller

__all__ = [
    "PSD_RTOL", "is_int", "is_number", "int_key", "short", "suggest", "as_list", "depth", "matrix", "psd", "dims",
    "over_time", "per_agent", "parse_baseline", "parse_communication", "check_declared_controllers",
]

#: Relative tolerance of the symmetry and PSD checks of input matrices.
PSD_RTOL = 1e-9


def is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def is_number(v) -> bool:
    t = type(v)
    if t is float or t is int:          # what JSON gives: the fast path (a bool's type is bool, not int)
        return True
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def int_key(d: dict, key: str, minimum: int) -> int:
    v = d[key]
    if not is_int(v):
        raise ProblemError(f"{key}: expected an integer, got {short(v)}")
    if v < minimum:
        raise ProblemError(f"{key}: must be >= {minimum}, got {v}")
    return int(v)


def short(v) -> str:
    """``v`` as at most 40 characters of one line (JSON where it can be)."""
    try:
        s = json.dumps(v) if not isinstance(v, float) or math.isfinite(v) else repr(v)
    except (TypeError, ValueError):
        s = " ".join(repr(v).split())          # one line, whatever the object
    return s if len(s) <= 40 else s[:37] + "..."


def suggest(word, choices) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``choices``, or the empty string."""
    if not isinstance(word, str):
        return ""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def as_list(v, key: str, length: int, what: str) -> list:
    if not isinstance(v, list):
        raise ProblemError(f"{key}: expected a list of {length} {what}, got {short(v)}")
    if len(v) != length:
        raise ProblemError(f"{key}: expected {length} {what}, got {len(v)}")
    return v


def depth(v) -> int:
    """Nesting depth along first elements: a number 0, a matrix 2, a list of matrices 3."""
    d = 0
    while isinstance(v, list) and v:
        v = v[0]
        d += 1
    return d


def finite(x) -> bool:
    """Whether a number is finite (an integer too large for a float is not)."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def require_params_fit(H: int, dx: int, dy: int, du: int) -> None:
    """Refuse, in one line, a problem whose matrices alone (A, B, E, the covariances and the
    weights, every time, float64, twice over for the checks' copies) would not fit the memory
    budget: before a one-entry-for-every-time shorthand is expanded."""
    per_time = dx * dx + dx * du + dy * dx + dx * dx + dy * dy + 2 * dx * dx + du * du
    require_memory(f"the problem's matrices (H = {H}, d_x = {dx}, d_y = {dy}, d_u = {du})",
                   2 * 8.0 * (H + 1) * per_time, "reduce the horizon or the dimensions")


def matrix(v, key: str, rows: int, cols: int) -> np.ndarray:
    """A rows x cols matrix given as a list of rows of finite numbers."""
    if not isinstance(v, list) or (rows > 0 and not all(isinstance(r, list) for r in v)):
        raise ProblemError(f"{key}: expected a {rows}x{cols} matrix (a list of rows), got {short(v)}")
    if len(v) != rows:
        raise ProblemError(f"{key}: expected a {rows}x{cols} matrix, got {len(v)} rows")
    for r, row in enumerate(v, start=1):
        if len(row) != cols:
            raise ProblemError(f"{key}: expected a {rows}x{cols} matrix, row {r} has {len(row)} entries")
        for x in row:
            if not is_number(x):
                raise ProblemError(f"{key}: entries must be numbers, got {short(x)}")
            if not finite(x):
                raise ProblemError(f"{key}: entries must be finite, got {short(x)}")
    return np.asarray(v, dtype=np.float64).reshape(rows, cols)


def psd(m: np.ndarray, key: str) -> np.ndarray:
    """``m`` symmetrised, refused unless symmetric and positive semidefinite (to PSD_RTOL)."""
    scale = max(float(np.max(np.abs(m))) if m.size else 0.0, np.finfo(np.float64).tiny)
    if np.max(np.abs(m - m.T), initial=0.0) > PSD_RTOL * scale:
        raise ProblemError(f"{key}: matrix is not symmetric")
    m = 0.5 * m + 0.5 * m.T                           # no overflow near the largest float
    if m.size:
        lo = float(np.min(np.linalg.eigvalsh(m)))
        if lo < -PSD_RTOL * scale:
            raise ProblemError(f"{key}: matrix is not positive semidefinite (smallest eigenvalue {lo:.3g})")
    return m


def dims(d: dict, key: str, n: int) -> Tuple[int, ...]:
    v = as_list(d[key], key, n, "integers (one per agent)")
    for x in v:
        if not is_int(x):
            raise ProblemError(f"{key}: expected integers, got {short(x)}")
        if x < 1:
            raise ProblemError(f"{key}: dimensions must be >= 1, got {x}")
    return tuple(int(x) for x in v)


def over_time(v, key: str, count: int, per_agent: bool, n: int):
    """The entries of a time-indexed key: ``[(label, entry)]`` for h = 1..count.

    ``per_agent``: an entry is a list of n matrices (B, E, Sigma_obs), else one matrix.  The
    time-invariant shorthand (one entry standing for every time) is told apart by depth.
    """
    one = 3 if per_agent else 2                 # depth of one time's entry
    what = "lists of per-agent matrices" if per_agent else "matrices"
    if not isinstance(v, list):
        raise ProblemError(f"{key}: expected a list of {count} {what} (one per time) or one entry for "
                           f"every time, got {short(v)}")
    got = depth(v)
    if per_agent and got == 2:
        raise ProblemError(f"{key}: expected one matrix per agent (a list of {n}), or one such list per time; "
                           "got a single matrix (split the joint matrix per agent, or build the problem with "
                           "jcco_jax.from_matrices)")
    if got == one:
        return [(f"{key} (every time)", v)] * count
    tail = " and a terminal one" if key == "Q1" else ""
    v = as_list(v, key, count, f"{what} (one per time{tail}, {count}) or one entry for every time")
    return [(f"{key} at time {h}", e) for h, e in enumerate(v, start=1)]


def per_agent(v, label: str, n: int) -> list:
    v = as_list(v, label, n, "matrices (one per agent)")
    return [(f"{label}, agent {i}", m) for i, m in enumerate(v, start=1)]


# ----------------------------------------------------------------------------- baseline, prices


def parse_baseline(b, H: int, n: int):
    """``(release table, baseline items)`` of the file's ``baseline`` object."""
    if isinstance(b, str):
        raise ProblemError(f"baseline: expected an object, e.g. {{\"structure\": {json.dumps(b)}}}, got {short(b)}")
    if not isinstance(b, dict):
        raise ProblemError(f"baseline: expected an object, got {short(b)}")
    if "release" in b:
        extra = sorted(set(b) - {"release"}, key=str)
        if extra:
            raise ProblemError(f"baseline.{extra[0]}: unknown key (a release table stands alone)")
        table = _release_rows(b["release"], H, n)
        return table, (("release", table),)
    return _named_structure(b, H, n)


def _release_rows(rows, H: int, n: int):
    rows = as_list(rows, "baseline.release", n, "lists (one per agent)")
    table = []
    for i, row in enumerate(rows, start=1):
        row = as_list(row, f"baseline.release, agent {i}", H, "entries (one per label time, H)")
        out = []
        for t, r in enumerate(row, start=1):
            key = f"baseline.release, agent {i}, label time {t}"
            if r is None:
                out.append(None)
                continue
            if not is_int(r):
                raise ProblemError(f"{key}: expected an integer time or null, got {short(r)}")
            if r < t:
                raise ProblemError(f"{key}: release time {r} of Y_{{{i},{t}}} is before its label time {t}")
            if r > H:
                raise ProblemError(f"{key}: release time {r} of Y_{{{i},{t}}} is after the horizon H={H} (use null)")
            out.append(int(r))
        table.append(tuple(out))
    return tuple(table)


def _named_structure(b: dict, H: int, n: int):
    if "structure" not in b:
        hint = next((suggest(k, ("structure", "release")) for k in b if suggest(k, ("structure", "release"))), "")
        raise ProblemError(f"baseline: expected a 'structure' or a 'release' key{hint}")
    s = b["structure"]
    if not isinstance(s, str):
        raise ProblemError(f"baseline.structure: expected a string, got {short(s)}")
    if s not in STRUCTURES:
        raise ProblemError(f"baseline.structure: {structure_hint(s)}")
    allowed = {"structure", "delay"} if s == "single_controller" else {"structure"}
    extra = sorted(set(b) - allowed, key=str)
    if extra:
        raise ProblemError(f"baseline.{extra[0]}: unknown key for structure {s!r}{suggest(extra[0], allowed)}")
    if s == "single_controller":
        if "delay" not in b:
            raise ProblemError("baseline.delay: missing key (single_controller needs a delay d >= 2)")
        delay = b["delay"]
        if not is_int(delay):
            raise ProblemError(f"baseline.delay: expected an integer, got {short(delay)}")
        if delay < 2:
            raise ProblemError(f"baseline.delay: must be >= 2, got {delay}")
        return release_table(s, H, n, int(delay)), (("structure", s), ("delay", int(delay)))
    return release_table(s, H, n), (("structure", s),)


def parse_communication(c, n: int) -> Tuple[float, ...]:
    """The prices per shared element (one per agent) of the file's ``communication`` object."""
    if not isinstance(c, dict):
        raise ProblemError(f"communication: expected an object, got {short(c)}")
    extra = sorted(set(c) - {"cost_per_element"}, key=str)
    for k in extra:
        hint = suggest(k, ("cost_per_element",))
        if hint:
            raise ProblemError(f"communication.{k}: unknown key{hint}")
    if "cost_per_element" not in c:
        raise ProblemError("communication.cost_per_element: missing key")
    if extra:
        raise ProblemError(f"communication.{extra[0]}: unknown key")
    a = c["cost_per_element"]
    values = a if isinstance(a, list) else [a] * n
    if isinstance(a, list) and len(a) != n:
        raise ProblemError(f"communication.cost_per_element: expected {n} numbers (one per agent), got {len(a)}")
    for x in values:
        if not is_number(x) or not finite(x):
            raise ProblemError(f"communication.cost_per_element: expected a finite number, got {short(x)}")
        if x < 0:
            raise ProblemError(f"communication.cost_per_element: must be >= 0, got {x}")
    return tuple(float(x) for x in values)


def check_declared_controllers(p: Problem) -> None:
    """Single-controller and turn-based problems: B must vanish for the agents that do not control."""
    s = p.baseline_dict.get("structure")
    if s not in ("single_controller", "turn_based"):
        return
    cu = block_offsets(p.control_dims)
    for h in range(p.horizon):
        for i in range(p.agents):
            ctrl = (i == 0) if s == "single_controller" else (turn_based_controller(h + 1, p.agents) == i + 1)
            if not ctrl and np.any(p.params.B[h, :, cu[i]:cu[i + 1]] != 0):
                who = "only agent 1 may control" if s == "single_controller" else \
                    f"only agent {turn_based_controller(h + 1, p.agents)} controls at time {h + 1}"
                raise ProblemError(f"B at time {h + 1}, agent {i + 1}: must be zero for structure {s!r} ({who})")
