"""JCCO problems: the parameter pytree, the problem file format, loading and validation.

The file format is ``jcco-problem/1`` of ``shared/spec/problem-format.md``.  Times and
agents are 1-based in files and messages, as in the paper; arrays are 0-based.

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

import json
import math
import numbers
from typing import Any, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .errors import ProblemError

__all__ = [
    "Params",
    "Problem",
    "STRUCTURES",
    "load_problem",
    "problem_from_dict",
    "problem_to_dict",
    "release_table",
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

    A: Any
    B: Any
    E: Any
    Sigma_1: Any
    Sigma_0: Any
    Sigma_obs: Any
    Q1: Any
    Q2: Any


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
    raise ProblemError(
        f"baseline.structure: unknown structure {structure!r} (expected one of {', '.join(STRUCTURES)})"
    )


def turn_based_controller(h: int, agents: int) -> int:
    """1-based agent that controls at 1-based time h in the turn-based protocol."""
    return (h - 1) % agents + 1


# ----------------------------------------------------------------------------- parsing


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_number(v) -> bool:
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
        s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def _list(v, key: str, length: int, what: str) -> list:
    if not isinstance(v, list):
        raise ProblemError(f"{key}: expected a list of {length} {what}, got {_short(v)}")
    if len(v) != length:
        raise ProblemError(f"{key}: expected {length} {what}, got {len(v)}")
    return v


def _matrix(v, key: str, rows: int, cols: int) -> np.ndarray:
    """A rows x cols matrix given as a list of rows of finite numbers."""
    if not isinstance(v, list) or (rows > 0 and not all(isinstance(r, list) for r in v)):
        raise ProblemError(f"{key}: expected a {rows}x{cols} matrix (a list of rows), got {_short(v)}")
    if len(v) != rows:
        raise ProblemError(f"{key}: expected a {rows}x{cols} matrix, got {len(v)} rows")
    for r, row in enumerate(v):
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


def problem_from_dict(d: Any) -> Problem:
    """Validate a decoded ``jcco-problem/1`` object and build the :class:`Problem`.

    Raises :class:`ProblemError` with one line naming the key or condition at fault.
    Only the file format is checked here; the paper's structural conditions (partial
    nestedness, Assumptions 2 and 3) are checked by :func:`jcco_jax.check_problem`.
    """
    if not isinstance(d, dict):
        raise ProblemError("problem: expected a JSON object at the top level")
    missing = [k for k in _KEYS_REQUIRED if k not in d]
    if missing:
        raise ProblemError(f"{missing[0]}: missing key")
    unknown = sorted(set(d) - set(_KEYS_REQUIRED) - set(_KEYS_OPTIONAL))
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

    A = np.stack([_matrix(m, f"A[{h}]", dx, dx) for h, m in enumerate(_list(d["A"], "A", H, "matrices (one per time, H)"))])
    B = np.zeros((H, dx, du))
    E = np.zeros((H, dy, dx))
    S_obs = np.zeros((H, dy, dy))
    cu = np.concatenate([[0], np.cumsum(dus)])
    cy = np.concatenate([[0], np.cumsum(dys)])
    for h, per in enumerate(_list(d["B"], "B", H, "lists (one per time, H)")):
        for i, m in enumerate(_list(per, f"B[{h}]", n, "matrices (one per agent)")):
            B[h, :, cu[i]:cu[i + 1]] = _matrix(m, f"B[{h}][{i}]", dx, dus[i])
    for h, per in enumerate(_list(d["E"], "E", H, "lists (one per time, H)")):
        for i, m in enumerate(_list(per, f"E[{h}]", n, "matrices (one per agent)")):
            E[h, cy[i]:cy[i + 1], :] = _matrix(m, f"E[{h}][{i}]", dys[i], dx)
    for h, per in enumerate(_list(d["Sigma_obs"], "Sigma_obs", H, "lists (one per time, H)")):
        for i, m in enumerate(_list(per, f"Sigma_obs[{h}]", n, "matrices (one per agent)")):
            key = f"Sigma_obs[{h}][{i}]"
            S_obs[h, cy[i]:cy[i + 1], cy[i]:cy[i + 1]] = _psd(_matrix(m, key, dys[i], dys[i]), key)
    S1 = _psd(_matrix(d["Sigma_1"], "Sigma_1", dx, dx), "Sigma_1")
    S0 = np.stack([_psd(_matrix(m, f"Sigma_0[{h}]", dx, dx), f"Sigma_0[{h}]")
                   for h, m in enumerate(_list(d["Sigma_0"], "Sigma_0", H, "matrices (one per time, H)"))])
    Q1 = np.stack([_psd(_matrix(m, f"Q1[{h}]", dx, dx), f"Q1[{h}]")
                   for h, m in enumerate(_list(d["Q1"], "Q1", H + 1, "matrices (one per time and a terminal one, H+1)"))])
    Q2 = np.stack([_psd(_matrix(m, f"Q2[{h}]", du, du), f"Q2[{h}]")
                   for h, m in enumerate(_list(d["Q2"], "Q2", H, "matrices (one per time, H)"))])

    release, baseline = _baseline(d["baseline"], H, n)
    alpha = _communication(d["communication"], n)
    params = Params(A=A, B=B, E=E, Sigma_1=S1, Sigma_0=S0, Sigma_obs=S_obs, Q1=Q1, Q2=Q2)
    problem = Problem(name=name, horizon=H, agents=n, state_dim=dx, obs_dims=dys, control_dims=dus,
                      release=release, baseline=baseline, alpha=alpha, params=params)
    _check_declared_controllers(problem)
    return problem


def _baseline(b, H: int, n: int):
    if not isinstance(b, dict):
        raise ProblemError(f"baseline: expected an object, got {_short(b)}")
    if "release" in b:
        extra = sorted(set(b) - {"release"})
        if extra:
            raise ProblemError(f"baseline.{extra[0]}: unknown key (a release table stands alone)")
        rows = _list(b["release"], "baseline.release", n, "lists (one per agent)")
        table = []
        for i, row in enumerate(rows):
            row = _list(row, f"baseline.release[{i}]", H, "entries (one per label time, H)")
            out = []
            for t, r in enumerate(row, start=1):
                key = f"baseline.release[{i}][{t - 1}]"
                if r is None:
                    out.append(None)
                    continue
                if not _is_int(r):
                    raise ProblemError(f"{key}: expected an integer time or null, got {_short(r)}")
                if r < t:
                    raise ProblemError(f"{key}: release time {r} of Y_{{{i + 1},{t}}} is before its label time {t}")
                if r > H:
                    raise ProblemError(f"{key}: release time {r} of Y_{{{i + 1},{t}}} is after the horizon H={H} (use null)")
                out.append(int(r))
            table.append(tuple(out))
        return tuple(table), (("release", tuple(table)),)
    if "structure" not in b:
        raise ProblemError("baseline: expected a 'structure' or a 'release' key")
    s = b["structure"]
    if not isinstance(s, str):
        raise ProblemError(f"baseline.structure: expected a string, got {_short(s)}")
    if s not in STRUCTURES:
        raise ProblemError(
            f"baseline.structure: unknown structure {s!r} (expected one of {', '.join(STRUCTURES)})")
    allowed = {"structure", "delay"} if s == "single_controller" else {"structure"}
    extra = sorted(set(b) - allowed)
    if extra:
        raise ProblemError(f"baseline.{extra[0]}: unknown key for structure {s!r}")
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
    if "cost_per_element" not in c:
        raise ProblemError("communication.cost_per_element: missing key")
    extra = sorted(set(c) - {"cost_per_element"})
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
                raise ProblemError(f"B[{h}][{i}]: must be zero for structure {s!r} ({who})")


def load_problem(path) -> Problem:
    """Read and validate a ``jcco-problem/1`` file; raises :class:`ProblemError`."""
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


def problem_to_dict(p: Problem) -> dict:
    """The ``jcco-problem/1`` object of a problem (inverse of :func:`problem_from_dict`)."""
    P = p.params
    H, n = p.horizon, p.agents
    cu = np.concatenate([[0], np.cumsum(p.control_dims)])
    cy = np.concatenate([[0], np.cumsum(p.obs_dims)])
    m = lambda a: np.asarray(a, dtype=np.float64).tolist()  # noqa: E731
    base = p.baseline_dict
    baseline = {"release": [list(r) for r in p.release]} if "release" in base else dict(base)
    alpha = p.alpha[0] if len(set(p.alpha)) == 1 else list(p.alpha)
    d = {"format": FORMAT}
    if p.name:
        d["name"] = p.name
    d.update({
        "horizon": H, "agents": n, "state_dim": p.state_dim,
        "obs_dims": list(p.obs_dims), "control_dims": list(p.control_dims),
        "A": [m(P.A[h]) for h in range(H)],
        "B": [[m(P.B[h][:, cu[i]:cu[i + 1]]) for i in range(n)] for h in range(H)],
        "E": [[m(P.E[h][cy[i]:cy[i + 1], :]) for i in range(n)] for h in range(H)],
        "Sigma_1": m(P.Sigma_1),
        "Sigma_0": [m(P.Sigma_0[h]) for h in range(H)],
        "Sigma_obs": [[m(P.Sigma_obs[h][cy[i]:cy[i + 1], cy[i]:cy[i + 1]]) for i in range(n)] for h in range(H)],
        "Q1": [m(P.Q1[h]) for h in range(H + 1)],
        "Q2": [m(P.Q2[h]) for h in range(H)],
        "baseline": baseline,
        "communication": {"cost_per_element": alpha},
    })
    return d


def make_problem(
    *, A, B, E, Sigma_1, Sigma_0, Sigma_obs, Q1, Q2, obs_dims: Sequence[int], control_dims: Sequence[int],
    baseline: dict, alpha, name: str = "",
) -> Problem:
    """Build a problem from joint arrays (shapes as in :class:`Params`) through the validator."""
    A = np.asarray(A, np.float64)
    H, dx = A.shape[0], A.shape[1]
    n = len(obs_dims)
    cu = np.concatenate([[0], np.cumsum(control_dims)])
    cy = np.concatenate([[0], np.cumsum(obs_dims)])
    B, E, S0, So, Q1, Q2 = (np.asarray(x, np.float64) for x in (B, E, Sigma_0, Sigma_obs, Q1, Q2))
    d = {
        "format": FORMAT, "name": name, "horizon": H, "agents": n, "state_dim": dx,
        "obs_dims": list(obs_dims), "control_dims": list(control_dims),
        "A": A.tolist(),
        "B": [[B[h][:, cu[i]:cu[i + 1]].tolist() for i in range(n)] for h in range(H)],
        "E": [[E[h][cy[i]:cy[i + 1], :].tolist() for i in range(n)] for h in range(H)],
        "Sigma_1": np.asarray(Sigma_1, np.float64).tolist(), "Sigma_0": S0.tolist(),
        "Sigma_obs": [[So[h][cy[i]:cy[i + 1], cy[i]:cy[i + 1]].tolist() for i in range(n)] for h in range(H)],
        "Q1": Q1.tolist(), "Q2": Q2.tolist(), "baseline": baseline,
        "communication": {"cost_per_element": alpha if np.isscalar(alpha) else list(alpha)},
    }
    return problem_from_dict(d)


def time_invariant_problem(
    *, A, B, E, Sigma_0, Sigma_obs, Q1, Q2, Sigma_1, baseline: dict, alpha, horizon: int,
    Q1_final=None, name: str = "",
) -> Problem:
    """A time-invariant problem from matrices without a time axis, repeated over ``horizon``.

    A: (dx, dx); B: a list of n matrices (dx, d_u^i); E: a list of n matrices (d_y^i, dx);
    Sigma_0: (dx, dx); Sigma_obs: a list of n matrices (d_y^i, d_y^i); Q1: (dx, dx) (also the
    terminal cost unless ``Q1_final`` is given); Q2: (du, du), du = sum_i d_u^i; Sigma_1:
    (dx, dx); baseline: as in a problem file (``{"structure": ...}`` or ``{"release": R}``
    with R for this horizon); alpha: a number or one per agent.  Validated like a problem
    file (:class:`ProblemError` naming the key), so every finite-horizon function accepts
    the result, and ``jcco_jax.stationary`` detects its period 1.
    """
    if not _is_int(horizon) or horizon < 1:
        raise ProblemError(f"horizon: must be an integer >= 1, got {_short(horizon)}")
    if not isinstance(B, (list, tuple)) or not isinstance(E, (list, tuple)) or not isinstance(Sigma_obs, (list, tuple)):
        raise ProblemError("B, E, Sigma_obs: expected one matrix per agent (a list)")
    n = len(B)
    if len(E) != n or len(Sigma_obs) != n:
        raise ProblemError(f"E, Sigma_obs: expected {n} matrices (one per agent, as B), got {len(E)} and {len(Sigma_obs)}")
    Bs = [np.atleast_2d(np.asarray(b, np.float64)) for b in B]
    Es = [np.atleast_2d(np.asarray(e, np.float64)) for e in E]
    Ss = [np.atleast_2d(np.asarray(s, np.float64)) for s in Sigma_obs]
    H = int(horizon)

    def m(x):
        return np.atleast_2d(np.asarray(x, np.float64)).tolist()

    q_end = Q1 if Q1_final is None else Q1_final
    d = {
        "format": FORMAT, "name": name, "horizon": H, "agents": n,
        "state_dim": int(np.atleast_2d(np.asarray(A)).shape[0]),
        "obs_dims": [int(e.shape[0]) for e in Es], "control_dims": [int(b.shape[1]) for b in Bs],
        "A": [m(A)] * H, "B": [[b.tolist() for b in Bs]] * H, "E": [[e.tolist() for e in Es]] * H,
        "Sigma_1": m(Sigma_1), "Sigma_0": [m(Sigma_0)] * H,
        "Sigma_obs": [[s.tolist() for s in Ss]] * H,
        "Q1": [m(Q1)] * H + [m(q_end)], "Q2": [m(Q2)] * H, "baseline": baseline,
        "communication": {"cost_per_element": alpha if np.isscalar(alpha) else [float(a) for a in alpha]},
    }
    return problem_from_dict(d)
