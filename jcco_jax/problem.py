"""JCCO problems: the parameter pytree, the problem file format, loading and validation.

The file format is ``jcco-problem/1`` (every key in docs/format.md).  Times and agents are
1-based in files and messages, as in the paper; arrays are 0-based.

Shapes (``H`` horizon, ``dx`` state dimension, ``dy = sum_i d_y^i``, ``du = sum_i d_u^i``):

============  ===================  ==============================================
field         shape                meaning
============  ===================  ==============================================
A             (H, dx, dx)          A_h
B             (H, dx, du)          [B_{1,h} ... B_{n,h}]
E             (H, dy, dx)          [E_{1,h}; ...; E_{n,h}]
Sigma_1       (dx, dx)             covariance of X_1
Sigma_0       (H, dx, dx)          process noise covariance Sigma_{0,h}
Sigma_obs     (H, dy, dy)          block-diagonal observation noise covariance
Q1            (H + 1, dx, dx)      state cost, the last one terminal
Q2            (H, du, du)          joint control cost
============  ===================  ==============================================
"""

from __future__ import annotations

import difflib
import json
import math
import numbers
from typing import Any, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from ._io import write_atomic
from .errors import ProblemError
from .types import Arr, Float

__all__ = [
    "Params",
    "Problem",
    "STRUCTURES",
    "load_problem",
    "make_problem",
    "problem_from_dict",
    "problem_to_dict",
    "release_table",
    "save_problem",
    "structure_hint",
    "time_invariant_problem",
]

FORMAT = "jcco-problem/1"
STRUCTURES = (
    "one_step_delay",
    "one_direction_one_step_delay",
    "single_controller",
    "turn_based",
)
_KEYS_REQUIRED = (
    "format", "horizon", "agents", "state_dim", "obs_dims", "control_dims", "A", "B", "E",
    "Sigma_1", "Sigma_0", "Sigma_obs", "Q1", "Q2", "baseline", "communication",
)
_KEYS_OPTIONAL = ("name",)
# Relative tolerance of the symmetry and PSD checks of input matrices.
_PSD_RTOL = 1e-9


class Params(NamedTuple):
    """The numeric data of a problem: a pytree of float64 arrays (shapes in the module doc).

    Stack several Params of one size along a new leading axis to vmap over instances.
    """

    A: Float[Arr, "H dx dx"]
    B: Float[Arr, "H dx du"]
    E: Float[Arr, "H dy dx"]
    Sigma_1: Float[Arr, "dx dx"]
    Sigma_0: Float[Arr, "H dx dx"]
    Sigma_obs: Float[Arr, "H dy dy"]
    Q1: Float[Arr, "H+1 dx dx"]
    Q2: Float[Arr, "H du du"]


class Problem(NamedTuple):
    """A validated JCCO problem: static description plus :class:`Params`.

    ``release[i][t]`` is the 1-based time at which Y_{i+1,t+1} becomes common before
    sharing, or None when the baseline never releases it; ``alpha[i]`` is agent i+1's
    price per shared observation element.
    """

    name: str
    horizon: int
    agents: int
    state_dim: int
    obs_dims: Tuple[int, ...]
    control_dims: Tuple[int, ...]
    release: Tuple[Tuple[Optional[int], ...], ...]
    baseline: Tuple[Tuple[str, Any], ...]
    alpha: Tuple[float, ...]
    params: Params

    @property
    def baseline_dict(self) -> dict:
        return dict(self.baseline)


# ----------------------------------------------------------------------------- release


def release_table(structure: str, horizon: int, agents: int, delay: Optional[int] = None):
    """Release table (n lists of H entries, 1-based times or None) of a named protocol."""
    H, n = horizon, agents

    def within(h):
        return h if h <= H else None

    if structure == "one_step_delay":
        return tuple(tuple(within(t + 1) for t in range(1, H + 1)) for _ in range(n))
    if structure == "one_direction_one_step_delay":
        return tuple(
            tuple(t if i == 0 else within(t + 1) for t in range(1, H + 1)) for i in range(n)
        )
    if structure == "single_controller":
        return tuple(
            tuple(t if i == 0 else within(t + delay) for t in range(1, H + 1)) for i in range(n)
        )
    if structure == "turn_based":
        rows = []
        for i in range(1, n + 1):
            row = []
            for t in range(1, H + 1):
                # first own control time tau >= t (agent i controls when (tau-1) % n + 1 == i)
                tau = t + ((i - 1 - (t - 1)) % n)
                row.append(within(tau + 1))
            rows.append(tuple(row))
        return tuple(rows)
    raise ProblemError(f"baseline.structure: {structure_hint(structure)}")


def structure_hint(name) -> str:
    """``unknown structure 'x'; did you mean 'y'? (expected one of ...)`` for a bad name."""
    close = difflib.get_close_matches(name, STRUCTURES, n=1, cutoff=0.6) if isinstance(name, str) else []
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"unknown structure {name!r}{hint} (expected one of {', '.join(STRUCTURES)}, or a release table)"


def turn_based_controller(h: int, agents: int) -> int:
    """1-based agent that controls at 1-based time h in the turn-based protocol."""
    return (h - 1) % agents + 1


# ----------------------------------------------------------------------------- parsing
#
# Messages name the key and, 1-based as in the file format and the paper, the time and the
# agent: "A at time 5", "B at time 2, agent 1", "Sigma_obs (every time), agent 3" for the
# time-invariant shorthand, "row 2" of a matrix.


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_number(v) -> bool:
    t = type(v)
    if t is float or t is int:          # what JSON gives: the fast path (a bool's type is bool, not int)
        return True
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _int(d: dict, key: str, minimum: int) -> int:
    v = d[key]
    if not _is_int(v):
        raise ProblemError(f"{key}: expected an integer, got {_short(v)}")
    if v < minimum:
        raise ProblemError(f"{key}: must be >= {minimum}, got {v}")
    return int(v)


def _short(v) -> str:
    try:
        s = json.dumps(v) if not isinstance(v, float) or math.isfinite(v) else repr(v)
    except (TypeError, ValueError):
        s = " ".join(repr(v).split())          # one line, whatever the object
    return s if len(s) <= 40 else s[:37] + "..."


def _suggest(word, choices) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``choices``, or the empty string."""
    if not isinstance(word, str):
        return ""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _list(v, key: str, length: int, what: str) -> list:
    if not isinstance(v, list):
        raise ProblemError(f"{key}: expected a list of {length} {what}, got {_short(v)}")
    if len(v) != length:
        raise ProblemError(f"{key}: expected {length} {what}, got {len(v)}")
    return v


def _depth(v) -> int:
    """Nesting depth along first elements: a number 0, a matrix 2, a list of matrices 3."""
    d = 0
    while isinstance(v, list) and v:
        v = v[0]
        d += 1
    return d


def _matrix(v, key: str, rows: int, cols: int) -> np.ndarray:
    """A rows x cols matrix given as a list of rows of finite numbers."""
    if not isinstance(v, list) or (rows > 0 and not all(isinstance(r, list) for r in v)):
        raise ProblemError(f"{key}: expected a {rows}x{cols} matrix (a list of rows), got {_short(v)}")
    if len(v) != rows:
        raise ProblemError(f"{key}: expected a {rows}x{cols} matrix, got {len(v)} rows")
    for r, row in enumerate(v, start=1):
        if len(row) != cols:
            raise ProblemError(f"{key}: expected a {rows}x{cols} matrix, row {r} has {len(row)} entries")
        for x in row:
            if not _is_number(x):
                raise ProblemError(f"{key}: entries must be numbers, got {_short(x)}")
            if not math.isfinite(x):
                raise ProblemError(f"{key}: entries must be finite, got {x!r}")
    return np.asarray(v, dtype=np.float64).reshape(rows, cols)


def _psd(m: np.ndarray, key: str) -> np.ndarray:
    scale = max(float(np.max(np.abs(m))) if m.size else 0.0, np.finfo(np.float64).tiny)
    if np.max(np.abs(m - m.T), initial=0.0) > _PSD_RTOL * scale:
        raise ProblemError(f"{key}: matrix is not symmetric")
    m = 0.5 * (m + m.T)
    if m.size:
        lo = float(np.min(np.linalg.eigvalsh(m)))
        if lo < -_PSD_RTOL * scale:
            raise ProblemError(f"{key}: matrix is not positive semidefinite (smallest eigenvalue {lo:.3g})")
    return m


def _dims(d: dict, key: str, n: int) -> Tuple[int, ...]:
    v = _list(d[key], key, n, "integers (one per agent)")
    for x in v:
        if not _is_int(x):
            raise ProblemError(f"{key}: expected integers, got {_short(x)}")
        if x < 1:
            raise ProblemError(f"{key}: dimensions must be >= 1, got {x}")
    return tuple(int(x) for x in v)


def _over_time(v, key: str, count: int, per_agent: bool, n: int):
    """The entries of a time-indexed key: ``[(label, entry)]`` for h = 1..count.

    ``per_agent``: an entry is a list of n matrices (B, E, Sigma_obs), else one matrix.  The
    time-invariant shorthand (one entry standing for every time) is told apart by depth.
    """
    one = 3 if per_agent else 2                 # depth of one time's entry
    what = "lists of per-agent matrices" if per_agent else "matrices"
    if not isinstance(v, list):
        raise ProblemError(f"{key}: expected a list of {count} {what} (one per time) or one entry for "
                           f"every time, got {_short(v)}")
    depth = _depth(v)
    if per_agent and depth == 2:
        raise ProblemError(f"{key}: expected one matrix per agent (a list of {n}), or one such list per time; "
                           "got a single matrix (split the joint matrix per agent, or build the problem with "
                           "jcco_jax.from_matrices)")
    if depth == one:
        return [(f"{key} (every time)", v)] * count
    tail = " and a terminal one" if key == "Q1" else ""
    v = _list(v, key, count, f"{what} (one per time{tail}, {count}) or one entry for every time")
    return [(f"{key} at time {h}", e) for h, e in enumerate(v, start=1)]


def _per_agent(v, label: str, n: int) -> list:
    v = _list(v, label, n, "matrices (one per agent)")
    return [(f"{label}, agent {i}", m) for i, m in enumerate(v, start=1)]


def problem_from_dict(d: Any) -> Problem:
    """Validate a decoded ``jcco-problem/1`` object and build the :class:`Problem`.

    Accepts the time-invariant shorthand (one entry where a per-time list is expected, see
    docs/format.md).  Raises :class:`ProblemError` with one line naming the key, and the
    1-based time and agent, at fault.  Only the file format is checked here; the paper's
    structural conditions (partial nestedness, Assumptions 2 and 3) are checked by
    :func:`jcco_jax.check_conditions`.
    """
    if not isinstance(d, dict):
        raise ProblemError("problem: expected a JSON object at the top level")
    known = _KEYS_REQUIRED + _KEYS_OPTIONAL
    missing = [k for k in _KEYS_REQUIRED if k not in d]
    unknown = sorted((k for k in d if k not in known), key=str)
    for k in unknown:                           # a misspelt key first: it explains a missing one
        hint = _suggest(k, missing or known)
        if hint:
            raise ProblemError(f"{k}: unknown key{hint}")
    if missing:
        raise ProblemError(f"{missing[0]}: missing key")
    if unknown:
        raise ProblemError(f"{unknown[0]}: unknown key")
    if d["format"] != FORMAT:
        raise ProblemError(f"format: expected {FORMAT!r}, got {_short(d['format'])}")
    name = d.get("name", "")
    if not isinstance(name, str):
        raise ProblemError(f"name: expected a string, got {_short(name)}")
    H = _int(d, "horizon", 1)
    n = _int(d, "agents", 1)
    dx = _int(d, "state_dim", 1)
    dys = _dims(d, "obs_dims", n)
    dus = _dims(d, "control_dims", n)
    dy, du = sum(dys), sum(dus)
    cu = np.concatenate([[0], np.cumsum(dus)])
    cy = np.concatenate([[0], np.cumsum(dys)])

    A = np.stack([_matrix(m, k, dx, dx) for k, m in _over_time(d["A"], "A", H, False, n)])
    B = np.zeros((H, dx, du))
    E = np.zeros((H, dy, dx))
    S_obs = np.zeros((H, dy, dy))
    for h, (k, per) in enumerate(_over_time(d["B"], "B", H, True, n)):
        for i, (ki, m) in enumerate(_per_agent(per, k, n)):
            B[h, :, cu[i]:cu[i + 1]] = _matrix(m, ki, dx, dus[i])
    for h, (k, per) in enumerate(_over_time(d["E"], "E", H, True, n)):
        for i, (ki, m) in enumerate(_per_agent(per, k, n)):
            E[h, cy[i]:cy[i + 1], :] = _matrix(m, ki, dys[i], dx)
    for h, (k, per) in enumerate(_over_time(d["Sigma_obs"], "Sigma_obs", H, True, n)):
        for i, (ki, m) in enumerate(_per_agent(per, k, n)):
            S_obs[h, cy[i]:cy[i + 1], cy[i]:cy[i + 1]] = _psd(_matrix(m, ki, dys[i], dys[i]), ki)
    S1 = _psd(_matrix(d["Sigma_1"], "Sigma_1", dx, dx), "Sigma_1")
    S0 = np.stack([_psd(_matrix(m, k, dx, dx), k) for k, m in _over_time(d["Sigma_0"], "Sigma_0", H, False, n)])
    Q1 = np.stack([_psd(_matrix(m, k, dx, dx), k) for k, m in _over_time(d["Q1"], "Q1", H + 1, False, n)])
    Q2 = np.stack([_psd(_matrix(m, k, du, du), k) for k, m in _over_time(d["Q2"], "Q2", H, False, n)])

    release, baseline = _baseline(d["baseline"], H, n)
    alpha = _communication(d["communication"], n)
    params = Params(A=A, B=B, E=E, Sigma_1=S1, Sigma_0=S0, Sigma_obs=S_obs, Q1=Q1, Q2=Q2)
    problem = Problem(name=name, horizon=H, agents=n, state_dim=dx, obs_dims=dys, control_dims=dus,
                      release=release, baseline=baseline, alpha=alpha, params=params)
    _check_declared_controllers(problem)
    return problem


def _baseline(b, H: int, n: int):
    if isinstance(b, str):
        raise ProblemError(f"baseline: expected an object, e.g. {{\"structure\": {json.dumps(b)}}}, got {_short(b)}")
    if not isinstance(b, dict):
        raise ProblemError(f"baseline: expected an object, got {_short(b)}")
    if "release" in b:
        extra = sorted(set(b) - {"release"}, key=str)
        if extra:
            raise ProblemError(f"baseline.{extra[0]}: unknown key (a release table stands alone)")
        rows = _list(b["release"], "baseline.release", n, "lists (one per agent)")
        table = []
        for i, row in enumerate(rows, start=1):
            row = _list(row, f"baseline.release, agent {i}", H, "entries (one per label time, H)")
            out = []
            for t, r in enumerate(row, start=1):
                key = f"baseline.release, agent {i}, label time {t}"
                if r is None:
                    out.append(None)
                    continue
                if not _is_int(r):
                    raise ProblemError(f"{key}: expected an integer time or null, got {_short(r)}")
                if r < t:
                    raise ProblemError(f"{key}: release time {r} of Y_{{{i},{t}}} is before its label time {t}")
                if r > H:
                    raise ProblemError(f"{key}: release time {r} of Y_{{{i},{t}}} is after the horizon H={H} (use null)")
                out.append(int(r))
            table.append(tuple(out))
        return tuple(table), (("release", tuple(table)),)
    if "structure" not in b:
        hint = next((_suggest(k, ("structure", "release")) for k in b if _suggest(k, ("structure", "release"))), "")
        raise ProblemError(f"baseline: expected a 'structure' or a 'release' key{hint}")
    s = b["structure"]
    if not isinstance(s, str):
        raise ProblemError(f"baseline.structure: expected a string, got {_short(s)}")
    if s not in STRUCTURES:
        raise ProblemError(f"baseline.structure: {structure_hint(s)}")
    allowed = {"structure", "delay"} if s == "single_controller" else {"structure"}
    extra = sorted(set(b) - allowed, key=str)
    if extra:
        raise ProblemError(f"baseline.{extra[0]}: unknown key for structure {s!r}{_suggest(extra[0], allowed)}")
    if s == "single_controller":
        if "delay" not in b:
            raise ProblemError("baseline.delay: missing key (single_controller needs a delay d >= 2)")
        delay = b["delay"]
        if not _is_int(delay):
            raise ProblemError(f"baseline.delay: expected an integer, got {_short(delay)}")
        if delay < 2:
            raise ProblemError(f"baseline.delay: must be >= 2, got {delay}")
        return release_table(s, H, n, int(delay)), (("structure", s), ("delay", int(delay)))
    return release_table(s, H, n), (("structure", s),)


def _communication(c, n: int) -> Tuple[float, ...]:
    if not isinstance(c, dict):
        raise ProblemError(f"communication: expected an object, got {_short(c)}")
    extra = sorted(set(c) - {"cost_per_element"}, key=str)
    for k in extra:
        hint = _suggest(k, ("cost_per_element",))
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
        if not _is_number(x) or not math.isfinite(x):
            raise ProblemError(f"communication.cost_per_element: expected a finite number, got {_short(x)}")
        if x < 0:
            raise ProblemError(f"communication.cost_per_element: must be >= 0, got {x}")
    return tuple(float(x) for x in values)


def _check_declared_controllers(p: Problem) -> None:
    """Single-controller and turn-based problems: B must vanish for the agents that do not control."""
    s = p.baseline_dict.get("structure")
    if s not in ("single_controller", "turn_based"):
        return
    cu = np.concatenate([[0], np.cumsum(p.control_dims)])
    for h in range(p.horizon):
        for i in range(p.agents):
            ctrl = (i == 0) if s == "single_controller" else (turn_based_controller(h + 1, p.agents) == i + 1)
            if not ctrl and np.any(p.params.B[h, :, cu[i]:cu[i + 1]] != 0):
                who = "only agent 1 may control" if s == "single_controller" else \
                    f"only agent {turn_based_controller(h + 1, p.agents)} controls at time {h + 1}"
                raise ProblemError(f"B at time {h + 1}, agent {i + 1}: must be zero for structure {s!r} ({who})")


def load_problem(path) -> Problem:
    """Read and validate a ``jcco-problem/1`` file (docs/format.md).

    Args:
        path: the file (str or path-like).

    Returns:
        The validated :class:`Problem` (arrays in float64 NumPy).

    Raises:
        ProblemError: one line naming the key (and the 1-based agent and time) of the first
        mistake, or the file that cannot be read.

    Example:
        >>> import jcco_jax
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> p.agents, p.horizon, p.params.A.shape
        (2, 2, (2, 1, 1))
    """
    try:
        with open(path, "r", encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise ProblemError(f"{path}: cannot read the problem file ({e.strerror or e})") from None
    try:
        d = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as e:
        raise ProblemError(f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except ValueError as e:  # NaN / Infinity literals
        raise ProblemError(f"{path}: {e}") from None
    return problem_from_dict(d)


def _reject_constant(name):
    raise ValueError(f"non-finite number {name} is not allowed in a problem file")


# ----------------------------------------------------------------------------- writing


def problem_to_dict(p: Problem, compact: bool = False) -> dict:
    """The ``jcco-problem/1`` object of a problem (inverse of :func:`problem_from_dict`).

    ``compact=True`` writes the time-invariant shorthand (one entry for every time) for each
    key whose entries are equal at every time; the file then means exactly the same problem.
    """
    P = p.params
    H, n = p.horizon, p.agents
    cu = np.concatenate([[0], np.cumsum(p.control_dims)])
    cy = np.concatenate([[0], np.cumsum(p.obs_dims)])
    m = lambda a: np.asarray(a, dtype=np.float64).tolist()  # noqa: E731
    base = p.baseline_dict
    baseline = {"release": [list(r) for r in p.release]} if "release" in base else dict(base)
    alpha = p.alpha[0] if len(set(p.alpha)) == 1 else list(p.alpha)

    def over_time(arr, entry):
        arr = np.asarray(arr)
        if compact and np.all(arr == arr[:1]):
            return entry(0)
        return [entry(h) for h in range(arr.shape[0])]

    d = {"format": FORMAT}
    if p.name:
        d["name"] = p.name
    d.update({
        "horizon": H, "agents": n, "state_dim": p.state_dim,
        "obs_dims": list(p.obs_dims), "control_dims": list(p.control_dims),
        "A": over_time(P.A, lambda h: m(P.A[h])),
        "B": over_time(P.B, lambda h: [m(P.B[h][:, cu[i]:cu[i + 1]]) for i in range(n)]),
        "E": over_time(P.E, lambda h: [m(P.E[h][cy[i]:cy[i + 1], :]) for i in range(n)]),
        "Sigma_1": m(P.Sigma_1),
        "Sigma_0": over_time(P.Sigma_0, lambda h: m(P.Sigma_0[h])),
        "Sigma_obs": over_time(P.Sigma_obs, lambda h: [m(P.Sigma_obs[h][cy[i]:cy[i + 1], cy[i]:cy[i + 1]])
                                                       for i in range(n)]),
        "Q1": over_time(P.Q1, lambda h: m(P.Q1[h])),
        "Q2": over_time(P.Q2, lambda h: m(P.Q2[h])),
        "baseline": baseline,
        "communication": {"cost_per_element": alpha},
    })
    return d


def save_problem(problem: Problem, path, compact: bool = True) -> None:
    """Write ``problem`` as a ``jcco-problem/1`` file, whole or not at all.

    ``compact`` (default): the time-invariant shorthand for every key that does not change
    over time (``compact=False`` spells every time out); :func:`load_problem` reads either
    back to the same problem, bit for bit.

    Args:
        problem: a :class:`Problem`.
        path: the file to write (its folder must exist).
        compact: use the time-invariant shorthand where it applies.

    Returns:
        None.

    Example:
        >>> import os, tempfile, jcco_jax
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> path = os.path.join(tempfile.mkdtemp(), "copy.json")
        >>> jcco_jax.save_problem(p, path)
        >>> jcco_jax.load_problem(path).params.A.tolist() == p.params.A.tolist()
        True
    """
    if not isinstance(problem, Problem):
        raise ProblemError(f"save_problem: expected a Problem, got {type(problem).__name__}")
    text = json.dumps(problem_to_dict(problem, compact=compact), indent=1, allow_nan=False) + "\n"
    try:
        write_atomic(path, text)
    except OSError as e:
        raise ProblemError(f"{path}: cannot write the problem file ({e.strerror or e})") from None


# ----------------------------------------------------------------------------- constructors


def _array(x, key: str) -> np.ndarray:
    """A float64 array of finite numbers, or one line naming ``key``."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        got = _short(x) if isinstance(x, list) else type(x).__name__
        raise ProblemError(f"{key}: expected an array of numbers, got {got}") from None
    if not np.all(np.isfinite(a)):
        raise ProblemError(f"{key}: entries must be finite")
    return a


def _shape_text(s) -> str:
    return "(" + ", ".join(str(int(x)) for x in s) + ("," if len(s) == 1 else "") + ")"


def _as_matrix(a: np.ndarray, key: str, rows: int, cols: int, covariance: bool = False) -> np.ndarray:
    """One time's matrix: a scalar stands for a 1x1 matrix, a vector for a column (cols = 1)
    or a row (rows = 1); a vector where a covariance is expected is refused."""
    if a.ndim == 0 and rows == cols == 1:
        return a.reshape(1, 1)
    if a.ndim == 1:
        if covariance and rows > 1:
            raise ProblemError(f"{key}: expected a {rows}x{cols} covariance matrix, got a vector of shape "
                               f"{_shape_text(a.shape)} (for independent components write np.diag(v))")
        if cols == 1 and a.shape[0] == rows:
            return a.reshape(rows, 1)
        if rows == 1 and a.shape[0] == cols:
            return a.reshape(1, cols)
    if a.ndim != 2 or a.shape != (rows, cols):
        raise ProblemError(f"{key}: expected a {rows}x{cols} matrix, got shape {_shape_text(a.shape)}")
    return a


def _time_axis(a: np.ndarray, key: str, one_ndim: int) -> Optional[int]:
    """The length of ``a``'s leading time axis, or None for one matrix for every time."""
    if a.ndim <= one_ndim:
        return None
    if a.ndim == one_ndim + 1:
        return int(a.shape[0])
    raise ProblemError(f"{key}: expected a matrix, or one per time (a 3-d array), got shape {_shape_text(a.shape)}")


def _dims_arg(v, key: str) -> Tuple[int, ...]:
    if isinstance(v, numbers.Integral) and not isinstance(v, bool):
        v = [v]
    try:
        out = tuple(v)
    except TypeError:
        raise ProblemError(f"{key}: expected one integer per agent, got {_short(v)}") from None
    if not out or not all(_is_int(x) and x >= 1 for x in out):
        shown = " ".join(repr(list(out)).split())
        shown = shown if len(shown) <= 40 else shown[:37] + "..."
        raise ProblemError(f"{key}: expected one integer >= 1 per agent, got {shown}")
    return tuple(int(x) for x in out)


def _baseline_arg(baseline):
    """A baseline given as an object of the file format, or by a structure's name."""
    if isinstance(baseline, str):
        return {"structure": baseline}
    if isinstance(baseline, dict):
        return dict(baseline)
    raise ProblemError(f"baseline: expected a structure name or an object such as {{'structure': 'one_step_delay'}}, "
                       f"got {type(baseline).__name__}")


def _alpha_arg(alpha):
    if isinstance(alpha, numbers.Real) and not isinstance(alpha, bool):
        return float(alpha)
    try:
        a = np.asarray(alpha, dtype=np.float64)
    except (TypeError, ValueError):
        raise ProblemError(f"alpha: expected a number or one number per agent, got {_short(alpha)}") from None
    return float(a) if a.ndim == 0 else [float(x) for x in a.ravel()]


def _require_block_diagonal(S: np.ndarray, dys: Sequence[int], key: str, times) -> None:
    """Refuse observation noise correlated across agents (the model has none)."""
    owner = np.repeat(np.arange(len(dys)), dys)
    cross = owner[:, None] != owner[None, :]
    for h, M in zip(times, S):
        scale = max(float(np.max(np.abs(M))), np.finfo(np.float64).tiny)
        bad = np.argwhere(cross & (np.abs(M) > _PSD_RTOL * scale))
        if len(bad):
            r, c = (int(x) for x in bad[0])
            where = "" if h is None else f" at time {h}"
            raise ProblemError(
                f"{key}{where}: not block diagonal across agents: row {r + 1}, column {c + 1} = {M[r, c]:.6g} correlates "
                f"the observation noise of agents {owner[r] + 1} and {owner[c] + 1}; the model needs each agent's "
                "noise independent of the others' (set the cross-agent blocks to zero)")


def make_problem(
    *, A, B, E, Sigma_1, Sigma_0, Sigma_obs, Q1, Q2, obs_dims: Sequence[int], control_dims: Sequence[int],
    baseline, alpha, name: str = "", horizon: Optional[int] = None,
) -> Problem:
    """Build a problem from joint arrays through the validator.

    Each time-indexed argument is either one matrix for every time or one per time (a
    leading time axis; shapes as in :class:`Params`): A (dx, dx) or (H, dx, dx); B
    (dx, du) or (H, dx, du), columns split per agent by ``control_dims``; E (dy, dx) or
    (H, dy, dx), rows split by ``obs_dims``; Sigma_0 (dx, dx) or (H, ...); Sigma_obs (dy, dy)
    or (H, dy, dy), block diagonal across agents (correlated noise between agents is
    refused); Q1 (dx, dx) or (H + 1, dx, dx); Q2 (du, du) or (H, du, du); Sigma_1 (dx, dx).
    ``horizon`` is needed when no argument has a time axis.  A scalar stands for a 1x1
    matrix, a vector (d,) for a column of B or a row of E.  ``baseline``: a file-format object
    or a structure name; ``alpha``: a number or one per agent.  Any mistake is one
    :class:`ProblemError` line naming the argument (and the 1-based time).

    Args:
        A, B, E, Sigma_1, Sigma_0, Sigma_obs, Q1, Q2: the arrays above.
        obs_dims, control_dims: d_y^i and d_u^i per agent.
        baseline: ``{"structure": name, ...}``, ``{"release": table}`` or a structure name.
        alpha: the price per shared observation element, one number or one per agent.
        name: an optional label.
        horizon: H, where no argument has a time axis.

    Returns:
        The validated :class:`Problem`.

    Example:
        >>> import numpy as np, jcco_jax
        >>> p = jcco_jax.make_problem(A=0.9, B=np.eye(1, 2), E=np.ones((2, 1)), Sigma_1=1.0,
        ...                           Sigma_0=0.5, Sigma_obs=np.eye(2), Q1=1.0, Q2=np.eye(2),
        ...                           obs_dims=[1, 1], control_dims=[1, 1],
        ...                           baseline="one_step_delay", alpha=0.1, horizon=3)
        >>> p.params.B.shape, p.alpha
        ((3, 1, 2), (0.1, 0.1))
    """
    dys = _dims_arg(obs_dims, "obs_dims")
    dus = _dims_arg(control_dims, "control_dims")
    n = len(dys)
    if len(dus) != n:
        raise ProblemError(f"control_dims: expected {n} integers (one per agent, as obs_dims), got {len(dus)}")
    dy, du = sum(dys), sum(dus)
    arrs = {k: _array(v, k) for k, v in (("A", A), ("B", B), ("E", E), ("Sigma_1", Sigma_1), ("Sigma_0", Sigma_0),
                                         ("Sigma_obs", Sigma_obs), ("Q1", Q1), ("Q2", Q2))}
    a = arrs["A"]
    if a.ndim == 0:
        dx = 1
    elif a.ndim in (2, 3) and a.shape[-1] == a.shape[-2]:
        dx = int(a.shape[-1])
    else:
        raise ProblemError(f"A: expected a square matrix, or one per time (H, dx, dx), got shape {_shape_text(a.shape)}")
    axes = {k: _time_axis(arrs[k], k, 2) for k in ("A", "B", "E", "Sigma_0", "Sigma_obs", "Q1", "Q2")}
    lengths = {k: (v - 1 if k == "Q1" else v) for k, v in axes.items() if v is not None}
    if horizon is not None:
        if not _is_int(horizon) or horizon < 1:
            raise ProblemError(f"horizon: must be an integer >= 1, got {_short(horizon)}")
        H = int(horizon)
    elif lengths:
        H = next(iter(lengths.values()))
    else:
        raise ProblemError("horizon: no argument has a time axis (every matrix stands for every time): "
                           "give horizon=H")
    for k, L in lengths.items():
        if L != H:
            want = f"{H + 1} (H + 1)" if k == "Q1" else str(H)
            raise ProblemError(f"{k}: expected {want} matrices along the time axis, got {axes[k]}"
                               + ("" if horizon is not None else f" (the horizon H = {H} was taken from "
                                  f"{next(iter(lengths))})"))

    def joint(k, rows, cols, covariance=False):
        """One matrix for every time, or a list of one per time."""
        x = arrs[k]
        if axes[k] is None:
            return _as_matrix(x, k, rows, cols, covariance)
        return [_as_matrix(x[h], f"{k} at time {h + 1}", rows, cols, covariance) for h in range(x.shape[0])]

    cu = np.concatenate([[0], np.cumsum(dus)]).astype(int)
    cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
    Am = joint("A", dx, dx)
    Bm = joint("B", dx, du)
    Em = joint("E", dy, dx)
    S0 = joint("Sigma_0", dx, dx, True)
    So = joint("Sigma_obs", dy, dy, True)
    Q1m = joint("Q1", dx, dx, True)
    Q2m = joint("Q2", du, du, True)
    S1 = _as_matrix(arrs["Sigma_1"], "Sigma_1", dx, dx, True)
    if arrs["Sigma_1"].ndim > 2:
        raise ProblemError(f"Sigma_1: expected one {dx}x{dx} matrix (the covariance of X_1), "
                           f"got shape {_shape_text(arrs['Sigma_1'].shape)}")
    if axes["Sigma_obs"] is None:
        _require_block_diagonal([So], dys, "Sigma_obs", [None])
    else:
        _require_block_diagonal(So, dys, "Sigma_obs", range(1, len(So) + 1))
    if not isinstance(name, str):
        raise ProblemError(f"name: expected a string, got {type(name).__name__}")

    def each(x, f):
        return f(x) if isinstance(x, np.ndarray) else [f(m) for m in x]

    d = {
        "format": FORMAT, "name": name, "horizon": H, "agents": n, "state_dim": dx,
        "obs_dims": list(dys), "control_dims": list(dus),
        "A": each(Am, lambda m: m.tolist()),
        "B": each(Bm, lambda m: [m[:, cu[i]:cu[i + 1]].tolist() for i in range(n)]),
        "E": each(Em, lambda m: [m[cy[i]:cy[i + 1], :].tolist() for i in range(n)]),
        "Sigma_1": S1.tolist(), "Sigma_0": each(S0, lambda m: m.tolist()),
        "Sigma_obs": each(So, lambda m: [m[cy[i]:cy[i + 1], cy[i]:cy[i + 1]].tolist() for i in range(n)]),
        "Q1": each(Q1m, lambda m: m.tolist()), "Q2": each(Q2m, lambda m: m.tolist()),
        "baseline": _baseline_arg(baseline),
        "communication": {"cost_per_element": _alpha_arg(alpha)},
    }
    return problem_from_dict(d)


def time_invariant_problem(
    *, A, B, E, Sigma_0, Sigma_obs, Q1, Q2, Sigma_1, baseline, alpha, horizon: int,
    Q1_final=None, name: str = "",
) -> Problem:
    """A time-invariant problem from matrices without a time axis, repeated over ``horizon``.

    A: (dx, dx); B: a list of n matrices (dx, d_u^i) (a vector (dx,) is a column); E: a list
    of n matrices (d_y^i, dx) (a vector (dx,) is a row); Sigma_0: (dx, dx); Sigma_obs: a list
    of n matrices (d_y^i, d_y^i); Q1: (dx, dx) (also the terminal cost unless ``Q1_final`` is
    given); Q2: (du, du), du = sum_i d_u^i; Sigma_1: (dx, dx); baseline: as in a problem
    file (``{"structure": ...}`` or ``{"release": R}`` with R for this horizon) or a
    structure name; alpha: a number or one per agent.  Validated like a problem file
    (:class:`ProblemError` naming the key), so every finite-horizon function accepts the
    result, and ``jcco_jax.stationary`` detects its period 1.  For joint matrices (B with
    all agents' columns, a joint observation-noise covariance) use
    :func:`jcco_jax.from_matrices`.

    Args:
        A, B, E, Sigma_0, Sigma_obs, Q1, Q2, Sigma_1: the matrices above (no time axis).
        baseline: as in a problem file, or a structure name.
        alpha: the price per shared element, one number or one per agent.
        horizon: H.
        Q1_final: the terminal state cost (default: Q1).
        name: an optional label.

    Returns:
        The validated :class:`Problem`, every time equal.

    Example:
        >>> import numpy as np, jcco_jax
        >>> p = jcco_jax.time_invariant_problem(
        ...     A=[[0.9]], B=[[[1.0]], [[0.5]]], E=[[[1.0]], [[1.0]]], Sigma_0=[[0.5]],
        ...     Sigma_obs=[[[1.0]], [[2.0]]], Q1=[[1.0]], Q2=np.eye(2), Sigma_1=[[1.0]],
        ...     baseline="one_step_delay", alpha=0.1, horizon=4)
        >>> p.horizon, p.params.Q1.shape
        (4, (5, 1, 1))
    """
    if not _is_int(horizon) or horizon < 1:
        raise ProblemError(f"horizon: must be an integer >= 1, got {_short(horizon)}")
    for k, v in (("B", B), ("E", E), ("Sigma_obs", Sigma_obs)):
        if not isinstance(v, (list, tuple)):
            raise ProblemError(f"{k}: expected one matrix per agent (a list); for joint matrices with per-agent "
                               "partitions use jcco_jax.from_matrices(..., control_dims=..., obs_dims=...)")
    n = len(B)
    if n == 0:
        raise ProblemError("B: expected one matrix per agent, got an empty list")
    if len(E) != n or len(Sigma_obs) != n:
        raise ProblemError(f"E, Sigma_obs: expected {n} matrices (one per agent, as B), got {len(E)} and {len(Sigma_obs)}")
    Am = _array(A, "A")
    dx = 1 if Am.ndim == 0 else int(Am.shape[0])
    Am = _as_matrix(Am, "A", dx, dx)

    def agent_matrix(x, key, rows, cols, kind):
        a = _array(x, key)
        if a.ndim == 1 and kind == "B" and a.shape[0] == dx:
            return a.reshape(dx, 1)
        if a.ndim == 1 and kind == "E" and a.shape[0] == dx:
            return a.reshape(1, dx)
        if a.ndim == 0:
            return a.reshape(1, 1)
        if a.ndim != 2 or (rows is not None and a.shape[0] != rows) or (cols is not None and a.shape[1] != cols):
            want = f"{rows if rows is not None else 'd'}x{cols if cols is not None else 'd'}"
            raise ProblemError(f"{key}: expected a {want} matrix, got shape {_shape_text(a.shape)}")
        return a

    Bs = [agent_matrix(b, f"B, agent {i}", dx, None, "B") for i, b in enumerate(B, start=1)]
    Es = [agent_matrix(e, f"E, agent {i}", None, dx, "E") for i, e in enumerate(E, start=1)]
    Ss = [agent_matrix(s, f"Sigma_obs, agent {i}", Es[i - 1].shape[0], Es[i - 1].shape[0], "S")
          for i, s in enumerate(Sigma_obs, start=1)]
    du = sum(b.shape[1] for b in Bs)

    def m(x, key, rows):
        return _as_matrix(_array(x, key), key, rows, rows, True).tolist()

    d = {
        "format": FORMAT, "name": name, "horizon": int(horizon), "agents": n, "state_dim": dx,
        "obs_dims": [int(e.shape[0]) for e in Es], "control_dims": [int(b.shape[1]) for b in Bs],
        "A": Am.tolist(), "B": [b.tolist() for b in Bs], "E": [e.tolist() for e in Es],
        "Sigma_1": m(Sigma_1, "Sigma_1", dx), "Sigma_0": m(Sigma_0, "Sigma_0", dx),
        "Sigma_obs": [s.tolist() for s in Ss],
        "Q1": m(Q1, "Q1", dx) if Q1_final is None else [m(Q1, "Q1", dx)] * int(horizon) + [m(Q1_final, "Q1_final", dx)],
        "Q2": m(Q2, "Q2", du), "baseline": _baseline_arg(baseline),
        "communication": {"cost_per_element": _alpha_arg(alpha)},
    }
    return problem_from_dict(d)
