"""Problems from the matrices a control researcher already has, and the optimal gains back.

* :func:`from_matrices`: joint NumPy matrices with per-agent partitions (``control_dims``
  splits the columns of B, ``obs_dims`` the rows of C), control-style names (W, V, Q, R);
* :func:`from_statespace`: a discrete-time ``control.StateSpace`` of python-control (an
  optional extra: ``pip install '.[control]'``), inputs and outputs grouped per agent;
* :func:`policy_gains`: the optimal strategy of a solution as a linear time-varying
  controller in state-space form, plain NumPy arrays a python-control user can simulate.

Every mistake is one :class:`~jcco_jax.errors.ProblemError` line naming the argument.
docs/format.md describes the problem each constructor builds.
"""

from __future__ import annotations

import numbers
import re
from typing import Optional, Sequence

import numpy as np

from .errors import ProblemError
from .problem import Problem, make_problem

__all__ = ["from_matrices", "from_statespace"]


def from_matrices(
    A, B, C, *, control_dims: Sequence[int], obs_dims: Sequence[int], W, V, Q, R, Sigma_1,
    horizon: Optional[int] = None, baseline="one_step_delay", alpha=0.0, Q_final=None, name: str = "",
) -> Problem:
    """A JCCO problem from joint matrices, as in ``x+ = A x + B u + w``, ``y = C x + v``.

    Shapes (d_u = sum(control_dims), d_y = sum(obs_dims)); each matrix may instead carry a
    leading time axis (one per time, Q_final excepted):

    ============  ============  ================================================
    A             (dx, dx)      dynamics (paper: A_h)
    B             (dx, d_u)     joint input matrix, columns agent by agent (B_{i,h})
    C             (d_y, dx)     joint output matrix, rows agent by agent (E_{i,h})
    W             (dx, dx)      process-noise covariance (Sigma_{0,h})
    V             (d_y, d_y)    observation-noise covariance (Sigma_{i,h}); block diagonal
                                across agents: correlated noise between agents is refused
    Q             (dx, dx)      state cost (Q^1_h), also the terminal cost unless Q_final
    R             (d_u, d_u)    joint control cost (Q^2_h)
    Sigma_1       (dx, dx)      covariance of the initial state X_1
    ============  ============  ================================================

    ``horizon``: H (needed when no matrix has a time axis); ``baseline``: a structure name
    (``"one_step_delay"``, ...) or a file-format object (``{"structure": "single_controller",
    "delay": 2}``, ``{"release": R}``); ``alpha``: price per shared observation element, one
    number or one per agent.  A vector (dx,) is taken as a column of B or a row of C where
    that is the only reading; a vector covariance is refused (write ``np.diag(v)``).

    Args:
        A, B, C, W, V, Q, R, Sigma_1: the matrices above.
        control_dims, obs_dims: d_u^i and d_y^i per agent (the column and row split).
        horizon: H.
        baseline: the baseline sharing protocol.
        alpha: price per shared observation element.
        Q_final: the terminal state cost (default: Q).
        name: an optional label.

    Returns:
        The validated :class:`~jcco_jax.Problem`.

    Example:
        >>> import numpy as np, jcco_jax
        >>> p = jcco_jax.from_matrices(np.array([[0.9, 0.2], [0.1, 0.8]]), np.eye(2), np.eye(2),
        ...                            control_dims=[1, 1], obs_dims=[1, 1], W=0.5 * np.eye(2),
        ...                            V=np.eye(2), Q=np.eye(2), R=np.eye(2), Sigma_1=np.eye(2),
        ...                            horizon=3, alpha=0.05)
        >>> p.agents, p.params.B.shape, p.alpha
        (2, (3, 2, 2), (0.05, 0.05))
    """
    try:
        Q1 = Q if Q_final is None else _with_terminal(Q, Q_final, horizon)
        return make_problem(A=A, B=B, E=C, Sigma_1=Sigma_1, Sigma_0=W, Sigma_obs=V, Q1=Q1, Q2=R,
                            obs_dims=obs_dims, control_dims=control_dims, baseline=baseline, alpha=alpha,
                            name=name, horizon=horizon)
    except ProblemError as e:
        raise ProblemError(_own_names(str(e))) from None


# the file format's keys -> this module's argument names, in messages
_NAMES = {"E": "C", "Sigma_0": "W", "Sigma_obs": "V", "Q1": "Q", "Q2": "R"}


def _own_names(msg: str) -> str:
    key, sep, rest = msg.partition(" ") if " " in msg.split(":")[0] else msg.partition(":")
    return _NAMES.get(key, key) + sep + rest


def _with_terminal(Q, Q_final, horizon):
    """Q with the terminal cost Q_final appended: (H + 1, dx, dx)."""
    try:
        Qa = np.asarray(Q, np.float64)
        Qf = np.asarray(Q_final, np.float64)
    except (TypeError, ValueError):
        raise ProblemError("Q, Q_final: expected matrices of numbers") from None
    if Qf.shape != Qa.shape[-2:] or Qa.ndim not in (2, 3):
        raise ProblemError(f"Q_final: expected the shape of Q {Qa.shape[-2:]}, got {Qf.shape}")
    if Qa.ndim == 3:
        return np.concatenate([Qa, Qf[None]], axis=0)
    if not isinstance(horizon, numbers.Integral) or isinstance(horizon, bool) or horizon < 1:
        raise ProblemError(f"horizon: an integer >= 1 is needed with Q_final when Q has no time axis, got {horizon!r}")
    return np.stack([Qa] * int(horizon) + [Qf])


def _groups(spec, labels: Sequence[str], what: str):
    """Per-agent index groups from ``spec``: one entry per agent, each an index, a label or a
    list of them; every signal in exactly one group."""
    if not isinstance(spec, (list, tuple)) or not spec:
        raise ProblemError(f"{what}: expected one entry per agent (a list; an entry: an index, a name or a list "
                           f"of them), got {type(spec).__name__}")
    out, seen = [], {}
    for i, g in enumerate(spec, start=1):
        items = list(g) if isinstance(g, (list, tuple)) else [g]
        if not items:
            raise ProblemError(f"{what}: agent {i} has no {what[:-1]}")
        idx = []
        for x in items:
            if isinstance(x, str):
                if x not in labels:
                    raise ProblemError(f"{what}: agent {i}: no signal named {x!r} (the system has "
                                       f"{', '.join(labels)})")
                k = list(labels).index(x)
            elif isinstance(x, numbers.Integral) and not isinstance(x, bool):
                if not 0 <= x < len(labels):
                    raise ProblemError(f"{what}: agent {i}: index {x} is not in 0..{len(labels) - 1} "
                                       "(python-control numbers signals from 0)")
                k = int(x)
            else:
                raise ProblemError(f"{what}: agent {i}: expected an index or a name, got {x!r}")
            if k in seen:
                raise ProblemError(f"{what}: {labels[k]!r} belongs to agents {seen[k]} and {i}")
            seen[k] = i
            idx.append(k)
        out.append(idx)
    left = [labels[k] for k in range(len(labels)) if k not in seen]
    if left:
        raise ProblemError(f"{what}: {', '.join(repr(x) for x in left)} belong{'s' if len(left) == 1 else ''} "
                           "to no agent (every signal of the system must be given to one agent)")
    return out


def from_statespace(
    sys, *, inputs, outputs, W, V, Q, R, Sigma_1, horizon: int, baseline="one_step_delay", alpha=0.0,
    Q_final=None, name: Optional[str] = None,
) -> Problem:
    """A JCCO problem from a discrete-time ``control.StateSpace`` (python-control).

    ``inputs`` / ``outputs``: one entry per agent, the system's inputs it applies and the
    outputs it measures, each an index (from 0, as python-control numbers them), a signal
    name or a list of them; every input and output belongs to exactly one agent.  ``W``
    (nstates x nstates) process-noise covariance, ``V`` (noutputs x noutputs) measurement
    noise covariance in the system's output order (block diagonal across agents), ``Q``
    (nstates x nstates), ``R`` (ninputs x ninputs) in the system's input order, ``Sigma_1``
    the covariance of X_1.  The feedthrough D must be zero (y = C x + v) and the system
    discrete time (any sampling time).  The problem's agents order inputs and outputs as
    the groups list them; other arguments as :func:`from_matrices`.

    Args:
        sys: a discrete-time ``control.StateSpace`` with D = 0.
        inputs, outputs: per agent, its inputs and outputs (indices from 0 or names).
        W, V, Q, R, Sigma_1: covariances and costs in the system's own orders.
        horizon: H.
        baseline, alpha, Q_final, name: as :func:`from_matrices` (name: default the system's).

    Returns:
        The validated :class:`~jcco_jax.Problem`.

    Example:
        >>> import control, numpy as np, jcco_jax
        >>> plant = control.ss([[0.9, 0.2], [0.1, 0.8]], np.eye(2), np.eye(2), 0, dt=1,
        ...                    inputs=["u1", "u2"], outputs=["y1", "y2"])
        >>> p = jcco_jax.from_statespace(plant, inputs=["u1", "u2"], outputs=["y1", "y2"],
        ...                              W=0.5 * np.eye(2), V=np.eye(2), Q=np.eye(2), R=np.eye(2),
        ...                              Sigma_1=np.eye(2), horizon=3, alpha=0.05)
        >>> p.agents, p.obs_dims, p.control_dims
        (2, (1, 1), (1, 1))
    """
    A, B, Cm = _discrete_system(sys)
    nu, ny = B.shape[1], Cm.shape[0]
    in_labels = list(getattr(sys, "input_labels", [f"u[{k}]" for k in range(nu)]))
    out_labels = list(getattr(sys, "output_labels", [f"y[{k}]" for k in range(ny)]))
    gin = _groups(inputs, in_labels, "inputs")
    gout = _groups(outputs, out_labels, "outputs")
    if len(gin) != len(gout):
        raise ProblemError(f"inputs, outputs: expected one group per agent in each, got {len(gin)} and {len(gout)}")
    pin = [k for g in gin for k in g]
    pout = [k for g in gout for k in g]
    Rm = _square(R, nu, "R")
    Vm = _square(V, ny, "V")
    if name is None:                  # python-control's automatic names ("sys[3]") are not labels
        name = str(getattr(sys, "name", "") or "")
        name = "" if re.fullmatch(r"sys\[\d+\]", name) else name
    return from_matrices(
        A, B[:, pin], Cm[pout, :], control_dims=[len(g) for g in gin], obs_dims=[len(g) for g in gout],
        W=W, V=Vm[np.ix_(pout, pout)], Q=Q, R=Rm[np.ix_(pin, pin)], Sigma_1=Sigma_1, horizon=horizon,
        baseline=baseline, alpha=alpha, Q_final=Q_final, name=name)


def _discrete_system(sys):
    """(A, B, C) of a discrete-time state-space system without feedthrough."""
    for attr in ("A", "B", "C", "D", "dt"):
        if not hasattr(sys, attr):
            raise ProblemError(f"sys: expected a control.StateSpace, got {type(sys).__name__}")
    dt = sys.dt
    if dt is None or dt is False or (not isinstance(dt, bool) and dt == 0):
        raise ProblemError("sys: a continuous-time system; discretize it first (control.c2d(sys, Ts))")
    A, B, Cm, D = (np.asarray(getattr(sys, k), np.float64) for k in ("A", "B", "C", "D"))
    if D.size and np.any(D != 0):
        raise ProblemError("sys: the feedthrough D is nonzero; the model measures y = C x + v (D = 0)")
    return A, B, Cm


def _square(x, d: int, key: str) -> np.ndarray:
    try:
        a = np.asarray(x, np.float64)
    except (TypeError, ValueError):
        raise ProblemError(f"{key}: expected a {d}x{d} matrix of numbers") from None
    if a.ndim == 0 and d == 1:
        a = a.reshape(1, 1)
    if a.shape != (d, d):
        extra = " (for independent components write np.diag(v))" if a.ndim == 1 else ""
        raise ProblemError(f"{key}: expected a {d}x{d} matrix, got shape {a.shape}{extra}")
    return a
