"""Problems from arrays: :func:`make_problem` (joint arrays) and :func:`time_invariant_problem`.

Both build a ``jcco-problem/1`` object and validate it through
:func:`~jcco_jax.problem.file_format.problem_from_dict`, so every problem, however built, passed
the same checks.  A shape mistake says which dimensions disagree and where each came from:
the state dimension from A, d_u and d_y from ``control_dims`` and ``obs_dims``.
"""

from __future__ import annotations

import numbers
from typing import Dict, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .._numerics import block_offsets
from ..errors import ProblemError
from .file_format import FORMAT, problem_from_dict
from .params import Problem
from .validate import PSD_RTOL, is_int, require_params_fit, short

__all__ = ["make_problem", "time_invariant_problem"]

_KEYS = ("A", "B", "E", "Sigma_1", "Sigma_0", "Sigma_obs", "Q1", "Q2")
_TIMED = ("A", "B", "E", "Sigma_0", "Sigma_obs", "Q1", "Q2")


class _Dim(NamedTuple):
    """A dimension and, for messages, where it came from ("the state dimension is 3, from A ...")."""

    size: int
    origin: str


def _array(x, key: str) -> np.ndarray:
    """A float64 array of finite numbers, or one line naming ``key``."""
    if x is None or isinstance(x, (bool, str)):
        raise ProblemError(f"{key}: expected an array of numbers, got {short(x)}")
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        got = short(x) if isinstance(x, list) else type(x).__name__
        raise ProblemError(f"{key}: expected an array of numbers, got {got}") from None
    if not np.all(np.isfinite(a)):
        raise ProblemError(f"{key}: entries must be finite")
    return a


def _shape_text(s) -> str:
    return "(" + ", ".join(str(int(x)) for x in s) + ("," if len(s) == 1 else "") + ")"


def _count(k: int, what: str) -> str:
    return f"{k} {what}{'' if k == 1 else 's'}"


def _disagreement(shape, rows: _Dim, cols: _Dim) -> str:
    """``: 2 rows, but the state dimension is 3, from A of shape (3, 3)``: which of the
    expected dimensions the shape misses, and where each expected one came from."""
    if len(shape) != 2:
        if rows.origin == cols.origin:
            return f": {rows.origin}"
        return f": rows: {rows.origin}; columns: {cols.origin}"
    bad_r, bad_c = shape[0] != rows.size, shape[1] != cols.size
    if bad_r and bad_c and rows.origin == cols.origin:
        return f": {_count(shape[0], 'row')} and {_count(shape[1], 'column')}, but {rows.origin}"
    parts = []
    if bad_r:
        parts.append(f"{_count(shape[0], 'row')}, but {rows.origin}")
    if bad_c:
        parts.append(f"{_count(shape[1], 'column')}, but {cols.origin}")
    return ": " + "; ".join(parts)


def _as_matrix(a: np.ndarray, key: str, rows: _Dim, cols: _Dim, covariance: bool = False) -> np.ndarray:
    """One time's matrix: a scalar stands for a 1x1 matrix, a vector for a column (cols = 1)
    or a row (rows = 1); a vector where a covariance is expected is refused."""
    r, c = rows.size, cols.size
    if a.ndim == 0 and r == c == 1:
        return a.reshape(1, 1)
    if a.ndim == 1:
        if covariance and r > 1:
            raise ProblemError(f"{key}: expected a {r}x{c} covariance matrix, got a vector of shape "
                               f"{_shape_text(a.shape)} (for independent components write np.diag(v))")
        if c == 1 and a.shape[0] == r:
            return a.reshape(r, 1)
        if r == 1 and a.shape[0] == c:
            return a.reshape(1, c)
    if a.ndim != 2 or a.shape != (r, c):
        raise ProblemError(f"{key}: expected a {r}x{c} matrix, got shape {_shape_text(a.shape)}"
                           + _disagreement(a.shape, rows, cols))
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
        raise ProblemError(f"{key}: expected one integer per agent, got {short(v)}") from None
    if not out or not all(is_int(x) and x >= 1 for x in out):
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
    """alpha: a price >= 0, or one per agent (a flat sequence), checked here so that the
    message names the argument (the file format's checks name its key)."""
    bad = ProblemError(f"alpha: expected a finite number >= 0 or one per agent, got {short(alpha)}")
    if alpha is None or isinstance(alpha, (bool, str)):
        raise bad
    try:
        a = np.asarray(alpha, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise bad from None
    if a.ndim > 1 or not np.all(np.isfinite(a)) or np.any(a < 0) \
            or (a.ndim == 1 and any(isinstance(x, bool) for x in alpha)):
        raise bad
    return float(a) if a.ndim == 0 else [float(x) for x in a]


def _horizon_arg(horizon) -> int:
    if not is_int(horizon) or horizon < 1:
        raise ProblemError(f"horizon: must be an integer >= 1, got {short(horizon)}")
    return int(horizon)


def _require_block_diagonal(S, dys: Sequence[int], key: str, times) -> None:
    """Refuse observation noise correlated across agents (the model has none)."""
    owner = np.repeat(np.arange(len(dys)), dys)
    cross = owner[:, None] != owner[None, :]
    for h, M in zip(times, S):
        scale = max(float(np.max(np.abs(M))), np.finfo(np.float64).tiny)
        bad = np.argwhere(cross & (np.abs(M) > PSD_RTOL * scale))
        if len(bad):
            r, c = (int(x) for x in bad[0])
            where = "" if h is None else f" at time {h}"
            raise ProblemError(
                f"{key}{where}: not block diagonal across agents: row {r + 1}, column {c + 1} = {M[r, c]:.6g} correlates "
                f"the observation noise of agents {owner[r] + 1} and {owner[c] + 1}; the model needs each agent's "
                "noise independent of the others' (set the cross-agent blocks to zero)")


# ----------------------------------------------------------------------------- make_problem


def _agent_dims(obs_dims, control_dims) -> Tuple[Tuple[int, ...], Tuple[int, ...]]:
    dys = _dims_arg(obs_dims, "obs_dims")
    dus = _dims_arg(control_dims, "control_dims")
    if len(dus) != len(dys):
        raise ProblemError(f"control_dims: expected {len(dys)} integers (one per agent, as obs_dims), got {len(dus)}")
    return dys, dus


def _state_dim(a: np.ndarray) -> _Dim:
    """dx from A (a scalar, a square matrix or one per time), with where it came from."""
    if a.ndim == 0:
        return _Dim(1, "the state dimension is 1, from A (a scalar)")
    if a.ndim in (2, 3) and a.shape[-1] == a.shape[-2]:
        dx = int(a.shape[-1])
        return _Dim(dx, f"the state dimension is {dx}, from A of shape {_shape_text(a.shape)}")
    raise ProblemError(f"A: expected a square matrix, or one per time (H, dx, dx), got shape {_shape_text(a.shape)}")


def _horizon_of(axes: Dict[str, Optional[int]], horizon) -> int:
    """H: ``horizon`` or the first time axis; every time axis must agree with it."""
    lengths = {k: (v - 1 if k == "Q1" else v) for k, v in axes.items() if v is not None}
    if horizon is not None:
        H = _horizon_arg(horizon)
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
    return H


def _joint_matrices(arrs, axes, dx: _Dim, dy: _Dim, du: _Dim) -> dict:
    """Each time-indexed key as one matrix for every time, or a list of one per time."""
    shapes = {"A": (dx, dx, False), "B": (dx, du, False), "E": (dy, dx, False), "Sigma_0": (dx, dx, True),
              "Sigma_obs": (dy, dy, True), "Q1": (dx, dx, True), "Q2": (du, du, True)}
    out = {}
    for k, (rows, cols, cov) in shapes.items():
        x = arrs[k]
        out[k] = (_as_matrix(x, k, rows, cols, cov) if axes[k] is None else
                  [_as_matrix(x[h], f"{k} at time {h + 1}", rows, cols, cov) for h in range(x.shape[0])])
    S1 = arrs["Sigma_1"]
    out["Sigma_1"] = _as_matrix(S1, "Sigma_1", dx, dx, True)
    if S1.ndim > 2:
        raise ProblemError(f"Sigma_1: expected one {dx.size}x{dx.size} matrix (the covariance of X_1), "
                           f"got shape {_shape_text(S1.shape)}")
    return out


def _file_dict(mats: dict, dys, dus, H: int, name: str, baseline, alpha) -> dict:
    """The ``jcco-problem/1`` object of joint matrices (per-agent blocks cut out)."""
    n, dx = len(dys), int(mats["Sigma_1"].shape[0])
    cu = block_offsets(dus)
    cy = block_offsets(dys)

    def each(k, f):
        x = mats[k]
        return f(x) if isinstance(x, np.ndarray) else [f(m) for m in x]

    def plain(m):
        return m.tolist()

    return {
        "format": FORMAT, "name": name, "horizon": H, "agents": n, "state_dim": dx,
        "obs_dims": list(dys), "control_dims": list(dus),
        "A": each("A", plain),
        "B": each("B", lambda m: [m[:, cu[i]:cu[i + 1]].tolist() for i in range(n)]),
        "E": each("E", lambda m: [m[cy[i]:cy[i + 1], :].tolist() for i in range(n)]),
        "Sigma_1": mats["Sigma_1"].tolist(), "Sigma_0": each("Sigma_0", plain),
        "Sigma_obs": each("Sigma_obs", lambda m: [m[cy[i]:cy[i + 1], cy[i]:cy[i + 1]].tolist() for i in range(n)]),
        "Q1": each("Q1", plain), "Q2": each("Q2", plain),
        "baseline": _baseline_arg(baseline),
        "communication": {"cost_per_element": _alpha_arg(alpha)},
    }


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
    dys, dus = _agent_dims(obs_dims, control_dims)
    arrs = {k: _array(v, k) for k, v in zip(_KEYS, (A, B, E, Sigma_1, Sigma_0, Sigma_obs, Q1, Q2))}
    dx = _state_dim(arrs["A"])
    axes = {k: _time_axis(arrs[k], k, 2) for k in _TIMED}
    H = _horizon_of(axes, horizon)
    require_params_fit(H, dx.size, sum(dys), sum(dus))
    dy = _Dim(sum(dys), f"obs_dims {list(dys)} sum to {sum(dys)}")
    du = _Dim(sum(dus), f"control_dims {list(dus)} sum to {sum(dus)}")
    mats = _joint_matrices(arrs, axes, dx, dy, du)
    So = mats["Sigma_obs"]
    if axes["Sigma_obs"] is None:
        _require_block_diagonal([So], dys, "Sigma_obs", [None])
    else:
        _require_block_diagonal(So, dys, "Sigma_obs", range(1, len(So) + 1))
    if not isinstance(name, str):
        raise ProblemError(f"name: expected a string, got {type(name).__name__}")
    return problem_from_dict(_file_dict(mats, dys, dus, H, name, baseline, alpha))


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
    H = _horizon_arg(horizon)
    Bs, Es, Ss = _per_agent_args(B, E, Sigma_obs)
    Am, dx = _one_dynamics(A)
    Bs = [_agent_matrix(b, f"B, agent {i}", rows=dx, vector="column") for i, b in enumerate(Bs, start=1)]
    Es = [_agent_matrix(e, f"E, agent {i}", cols=dx, vector="row") for i, e in enumerate(Es, start=1)]
    Ss = [_agent_matrix(s, f"Sigma_obs, agent {i}", rows=_obs_dim(Es, i), cols=_obs_dim(Es, i))
          for i, s in enumerate(Ss, start=1)]
    du = _Dim(sum(b.shape[1] for b in Bs), f"d_u is {sum(b.shape[1] for b in Bs)}, the columns of B summed over "
              "the agents")
    require_params_fit(H, dx.size, sum(e.shape[0] for e in Es), du.size)

    def m(x, key, size):
        return _as_matrix(_array(x, key), key, size, size, True).tolist()

    Q1s = m(Q1, "Q1", dx) if Q1_final is None else [m(Q1, "Q1", dx)] * H + [m(Q1_final, "Q1_final", dx)]
    d = {
        "format": FORMAT, "name": name, "horizon": H, "agents": len(Bs), "state_dim": dx.size,
        "obs_dims": [int(e.shape[0]) for e in Es], "control_dims": [int(b.shape[1]) for b in Bs],
        "A": Am.tolist(), "B": [b.tolist() for b in Bs], "E": [e.tolist() for e in Es],
        "Sigma_1": m(Sigma_1, "Sigma_1", dx), "Sigma_0": m(Sigma_0, "Sigma_0", dx),
        "Sigma_obs": [s.tolist() for s in Ss], "Q1": Q1s, "Q2": m(Q2, "Q2", du),
        "baseline": _baseline_arg(baseline), "communication": {"cost_per_element": _alpha_arg(alpha)},
    }
    return problem_from_dict(d)


def _one_dynamics(A) -> Tuple[np.ndarray, _Dim]:
    """time_invariant_problem's A (dx x dx) and dx, from its rows."""
    a = _array(A, "A")
    if a.ndim == 0:
        dx = _Dim(1, "the state dimension is 1, from A (a scalar)")
    else:
        dx = _Dim(int(a.shape[0]), f"the state dimension is {int(a.shape[0])}, from A of shape {_shape_text(a.shape)}")
    square = _Dim(dx.size, "A must be square")
    return _as_matrix(a, "A", square, square), dx


def _per_agent_args(B, E, Sigma_obs):
    """time_invariant_problem's per-agent lists, as many matrices in each."""
    for k, v in (("B", B), ("E", E), ("Sigma_obs", Sigma_obs)):
        if not isinstance(v, (list, tuple)):
            raise ProblemError(f"{k}: expected one matrix per agent (a list); for joint matrices with per-agent "
                               "partitions use jcco_jax.from_matrices(..., control_dims=..., obs_dims=...)")
    n = len(B)
    if n == 0:
        raise ProblemError("B: expected one matrix per agent, got an empty list")
    if len(E) != n or len(Sigma_obs) != n:
        raise ProblemError(f"E, Sigma_obs: expected {n} matrices (one per agent, as B), got {len(E)} and {len(Sigma_obs)}")
    return list(B), list(E), list(Sigma_obs)


def _obs_dim(Es, i: int) -> _Dim:
    dy = int(Es[i - 1].shape[0])
    return _Dim(dy, f"d_y^{i} is {dy}, the rows of E, agent {i}")


def _agent_matrix(x, key: str, rows: Optional[_Dim] = None, cols: Optional[_Dim] = None,
                  vector: Optional[str] = None) -> np.ndarray:
    """One agent's matrix; ``rows`` / ``cols`` None where this matrix sets that dimension;
    a vector (dx,) is a column of B (``vector="column"``) or a row of E (``"row"``)."""
    a = _array(x, key)
    dx = rows if vector == "column" else cols
    if a.ndim == 1 and vector is not None and a.shape[0] == dx.size:
        return a.reshape(-1, 1) if vector == "column" else a.reshape(1, -1)
    if a.ndim == 0:
        return a.reshape(1, 1)
    bad_r = rows is not None and a.ndim == 2 and a.shape[0] != rows.size
    bad_c = cols is not None and a.ndim == 2 and a.shape[1] != cols.size
    if a.ndim != 2 or bad_r or bad_c:
        want = f"{rows.size if rows is not None else 'd'}x{cols.size if cols is not None else 'd'}"
        r = rows if rows is not None else _Dim(a.shape[0] if a.ndim == 2 else -1, "")
        c = cols if cols is not None else _Dim(a.shape[1] if a.ndim == 2 else -1, "")
        why = _disagreement(a.shape, r, c) if a.ndim == 2 else ""
        raise ProblemError(f"{key}: expected a {want} matrix, got shape {_shape_text(a.shape)}{why}")
    return a
