"""The ``jcco-problem/1`` file format: decoding and encoding, reading and writing files.

Every key is in docs/format.md.  Times and agents are 1-based in files and messages, as in
the paper; arrays are 0-based.  :func:`problem_from_dict` accepts the time-invariant
shorthand (one entry where a per-time list is expected); :func:`problem_to_dict` writes it
with ``compact=True``.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from .._numerics import block_offsets
from .._io import write_atomic
from ..errors import ProblemError
from .params import Params, Problem
from .validate import (check_declared_controllers, dims, int_key, matrix, over_time, parse_baseline,
                       parse_communication, per_agent, psd, require_params_fit, short, suggest)

__all__ = ["FORMAT", "problem_from_dict", "problem_to_dict", "load_problem", "save_problem"]

FORMAT = "jcco-problem/1"
_KEYS_REQUIRED = (
    "format", "horizon", "agents", "state_dim", "obs_dims", "control_dims", "A", "B", "E",
    "Sigma_1", "Sigma_0", "Sigma_obs", "Q1", "Q2", "baseline", "communication",
)
_KEYS_OPTIONAL = ("name",)


def problem_from_dict(d: Any) -> Problem:
    """Validate a decoded ``jcco-problem/1`` object and build the :class:`Problem`.

    Accepts the time-invariant shorthand (one entry where a per-time list is expected, see
    docs/format.md).  Raises :class:`ProblemError` with one line naming the key, and the
    1-based time and agent, at fault.  Only the file format is checked here; the paper's
    structural conditions (partial nestedness, Assumptions 2 and 3) are checked by
    :func:`jcco_jax.check_conditions`.
    """
    _check_keys(d)
    name = d.get("name", "")
    if not isinstance(name, str):
        raise ProblemError(f"name: expected a string, got {short(name)}")
    H = int_key(d, "horizon", 1)
    n = int_key(d, "agents", 1)
    dx = int_key(d, "state_dim", 1)
    dys = dims(d, "obs_dims", n)
    dus = dims(d, "control_dims", n)
    params = _params(d, H, n, dx, dys, dus)
    release, baseline = parse_baseline(d["baseline"], H, n)
    alpha = parse_communication(d["communication"], n)
    problem = Problem(name=name, horizon=H, agents=n, state_dim=dx, obs_dims=dys, control_dims=dus,
                      release=release, baseline=baseline, alpha=alpha, params=params)
    check_declared_controllers(problem)
    return problem


def _check_keys(d) -> None:
    """A JSON object with every required key, no unknown one, and this format's name."""
    if not isinstance(d, dict):
        raise ProblemError("problem: expected a JSON object at the top level")
    known = _KEYS_REQUIRED + _KEYS_OPTIONAL
    missing = [k for k in _KEYS_REQUIRED if k not in d]
    unknown = sorted((k for k in d if k not in known), key=str)
    for k in unknown:                           # a misspelt key first: it explains a missing one
        hint = suggest(k, missing or known)
        if hint:
            raise ProblemError(f"{k}: unknown key{hint}")
    if missing:
        raise ProblemError(f"{missing[0]}: missing key")
    if unknown:
        raise ProblemError(f"{unknown[0]}: unknown key")
    if d["format"] != FORMAT:
        raise ProblemError(f"format: expected {FORMAT!r}, got {short(d['format'])}")


def _params(d: dict, H: int, n: int, dx: int, dys, dus) -> Params:
    """The file's matrices, per agent blocks put together, checked key by key in file order."""
    dy, du = sum(dys), sum(dus)
    require_params_fit(H, dx, dy, du)
    cu = block_offsets(dus)
    cy = block_offsets(dys)
    A = np.stack([matrix(m, k, dx, dx) for k, m in over_time(d["A"], "A", H, False, n)])
    B = np.zeros((H, dx, du))
    E = np.zeros((H, dy, dx))
    S_obs = np.zeros((H, dy, dy))
    for h, (k, per) in enumerate(over_time(d["B"], "B", H, True, n)):
        for i, (ki, m) in enumerate(per_agent(per, k, n)):
            B[h, :, cu[i]:cu[i + 1]] = matrix(m, ki, dx, dus[i])
    for h, (k, per) in enumerate(over_time(d["E"], "E", H, True, n)):
        for i, (ki, m) in enumerate(per_agent(per, k, n)):
            E[h, cy[i]:cy[i + 1], :] = matrix(m, ki, dys[i], dx)
    for h, (k, per) in enumerate(over_time(d["Sigma_obs"], "Sigma_obs", H, True, n)):
        for i, (ki, m) in enumerate(per_agent(per, k, n)):
            S_obs[h, cy[i]:cy[i + 1], cy[i]:cy[i + 1]] = psd(matrix(m, ki, dys[i], dys[i]), ki)
    S1 = psd(matrix(d["Sigma_1"], "Sigma_1", dx, dx), "Sigma_1")

    def covariances(key, count, size):
        return np.stack([psd(matrix(m, k, size, size), k) for k, m in over_time(d[key], key, count, False, n)])

    return Params(A=A, B=B, E=E, Sigma_1=S1, Sigma_0=covariances("Sigma_0", H, dx), Sigma_obs=S_obs,
                  Q1=covariances("Q1", H + 1, dx), Q2=covariances("Q2", H, du))


def load_problem(path) -> Problem:
    """Read and validate a ``jcco-problem/1`` file (docs/format.md).

    Args:
        path: the file (str or path-like).

    Returns:
        The validated :class:`Problem` (arrays in float64 NumPy).

    Raises:
        ProblemError: one line naming the key (and the 1-based agent and time) of the first
        mistake, or the file that cannot be read (and, for a NaN or Infinity, the file and
        the key path of the first one).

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
    except UnicodeDecodeError as e:
        raise ProblemError(f"{path}: not UTF-8 text (byte {e.start}); a problem file is JSON in UTF-8") from None
    try:
        d = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as e:
        raise ProblemError(f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except _NonFiniteLiteral as e:
        raise ProblemError(f"{path}: {e}{_where_non_finite(text, e.literal)}") from None
    except ValueError as e:  # e.g. an integer of too many digits
        raise ProblemError(f"{path}: {e}") from None
    return problem_from_dict(d)


class _NonFiniteLiteral(ValueError):
    def __init__(self, literal: str):
        super().__init__(f"non-finite number {literal} is not allowed in a problem file")
        self.literal = literal


def _reject_constant(name):
    raise _NonFiniteLiteral(name)


def _where_non_finite(text: str, literal: str) -> str:
    """`` (at A[1][0][0], ...)``: the key path of the first NaN / Infinity literal of ``text``,
    or the empty string where the text is no JSON even with them."""
    try:
        d = json.loads(text, parse_constant=_NonFinite)
    except ValueError:
        return ""
    found = _first_non_finite(d, "")
    if found is None or found[1] != literal:        # a duplicate key hid the first one
        return ""
    return f" (at {found[0] or 'the top level'}; list indices from 0, as in the JSON)"


class _NonFinite(str):
    """A NaN / Infinity / -Infinity literal as read, kept until its key path is known."""


def _first_non_finite(v, where: str):
    """``(key path, literal)`` of the first non-finite literal in ``v`` (document order), or None."""
    if isinstance(v, _NonFinite):
        return where, str(v)
    items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
    for k, x in items:
        sub = f"{where}[{k}]" if isinstance(k, int) else (f"{where}.{k}" if where else str(k))
        if isinstance(x, (dict, list, _NonFinite)):
            found = _first_non_finite(x, sub)
            if found is not None:
                return found
    return None


# ----------------------------------------------------------------------------- writing


def problem_to_dict(p: Problem, compact: bool = False) -> dict:
    """The ``jcco-problem/1`` object of a problem (inverse of :func:`problem_from_dict`).

    ``compact=True`` writes the time-invariant shorthand (one entry for every time) for each
    key whose entries are equal at every time; the file then means exactly the same problem.
    """
    P = p.params
    H, n = p.horizon, p.agents
    cu = block_offsets(p.control_dims)
    cy = block_offsets(p.obs_dims)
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
