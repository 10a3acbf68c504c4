"""The optimal strategy as a linear time-varying controller in state-space form: padded to a
fixed order (:func:`policy_gains`) or with only the components that matter
(:func:`compact_controller`, the ``controller`` of a large answer)."""

from __future__ import annotations

from typing import NamedTuple, Tuple

import jax
import numpy as np

from ..errors import ProblemError
from ..problem import Problem
from ..structure import compile_structure
from .recursion import PolicyRecursion, policy_recursion

__all__ = ['ControllerGains', 'policy_gains', 'ControllerStep', 'CompactController', 'compact_controller']


class ControllerGains(NamedTuple):
    """The optimal strategy as a linear time-varying controller, h = 1..H (index h - 1):

        xi_{h+1} = A[h] xi_h + B[h] y_h,      u_h = C[h] xi_h + D[h] y_h,      xi_1 = 0,

    with y_h the joint observation (dy,) at time h, agents in order, and u_h the joint
    control (du,).  The controller state xi_h = [Theta_{h-1}; s_{h-1}] holds the common
    estimate and the observations that may still be private after time h-1 (padded to a
    fixed size; padding stays zero).  Agent i's rows of C, D use only what agent i knows
    (the common estimate and its own private observations), so the joint controller is
    the decentralized optimum.  Shapes: A (H, m, m), B (H, m, dy), C (H, du, m), D (H, du, dy),
    m = the controller order; ``control_cost`` the optimal expected control cost c~_0.
    For time h: ``control.ss(A[h], B[h], C[h], D[h], dt)`` is the controller at that step.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    control_cost: float


def policy_gains(solution, bits=None) -> ControllerGains:
    """The optimal strategy of ``solution`` (a :class:`~jcco_jax.solve.Solution`), or of a
    Problem and its schedule ``bits``, as :class:`ControllerGains` (plain NumPy arrays).

    Runs on the host (NumPy).  Inside ``jax.jit``, ``jax.vmap`` or ``jax.grad`` it works on
    concrete inputs (a Solution or Problem closed over): the arrays are computed eagerly and
    are constants of the trace.  A traced schedule or traced problem arrays are refused with
    one :class:`~jcco_jax.ProblemError` line ("policy_gains: bits is traced ..."): call it
    outside the transformation.  For gradients in the problem's arrays use the pure core
    (:func:`jcco_jax.control_cost`).

    Args:
        solution: a Solution of :func:`jcco_jax.solve`, or a Problem (then ``bits`` is needed).
        bits: (k,) 0/1 schedule (default: the solution's own).

    Returns:
        :class:`ControllerGains`: per time h the linear controller xi_{h+1} = A[h] xi_h +
        B[h] y_h, u_h = C[h] xi_h + D[h] y_h (xi_1 = 0) and its control cost.

    Example:
        >>> import jcco_jax
        >>> sol = jcco_jax.solve(jcco_jax.load_problem("examples/paper_example.json"))
        >>> K = jcco_jax.policy_gains(sol)
        >>> K.D.shape[0], round(K.control_cost, 3)
        (2, 45.947)
    """
    st = _strategy_of(solution, bits, "policy_gains")
    return _controller_state_space(st.rec, st.problem.state_dim, sum(st.problem.obs_dims))


class _Strategy(NamedTuple):
    """What a controller is built from: the problem, its structure, the schedule, the recursion."""

    problem: Problem
    info: object
    bits: np.ndarray
    rec: PolicyRecursion


def _refuse_traced(where: str, **values) -> None:
    """One ProblemError line where any leaf of ``values`` is a tracer: these controllers are
    NumPy arrays built on the host, which a trace of jax.jit, jax.vmap or jax.grad cannot
    carry (its values are unknown until it runs)."""
    for name, value in values.items():
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(value)):
            raise ProblemError(f"{where}: {name} is traced (inside jax.jit, jax.vmap or jax.grad); the controller "
                               "is built on the host from concrete arrays: call it outside the transformation")


def _strategy_of(solution, bits=None, where: str = "policy_gains") -> _Strategy:
    """The recursion (NumPy arrays) of a Solution, or of a Problem and ``bits``.  Concrete
    inputs give concrete arrays also where the caller is inside a trace (computed eagerly,
    ``jax.ensure_compile_time_eval``); traced inputs are refused in one line."""
    if isinstance(solution, Problem):
        if bits is None:
            raise ProblemError("bits: a Problem needs its schedule's bits (or pass the Solution of jcco_jax.solve)")
        _refuse_traced(where, bits=bits, problem=(solution.params, solution.alpha))
        problem, info = solution, compile_structure(solution)
        with jax.ensure_compile_time_eval():
            rec = policy_recursion(problem, bits, info)
    elif hasattr(solution, "problem") and hasattr(solution, "bits"):
        _refuse_traced(where, bits=bits, solution=(solution.problem.params, solution.problem.alpha, solution.bits))
        problem, info = solution.problem, solution.info
        bits = solution.bits if bits is None else bits
        rec = solution.recursion if solution.recursion is not None and bits is solution.bits else None
        if rec is None:
            with jax.ensure_compile_time_eval():
                rec = policy_recursion(problem, bits, info)
    else:
        raise ProblemError(f"{where}: expected a Solution or a Problem, got {type(solution).__name__}")
    return _Strategy(problem=problem, info=info, bits=np.asarray(bits),
                     rec=PolicyRecursion(*(np.asarray(a) for a in rec)))


def _controller_state_space(rec, dx: int, dy: int) -> ControllerGains:
    """The recursion of :class:`~jcco_jax.policy.PolicyRecursion` in state-space form.

    Theta_h = M_h Theta_{h-1} + Bu_h u_{h-1} + L_h y_h + Ls_h s_{h-1}; s_h = Ss_h s_{h-1} + Sy_h y_h
    (a selection: slot c of s_h is Y_h's component or one of s_{h-1}'s); u_h = K_h [Theta_h; s_h]
    with K_h = [E_h - F_h P, F_h], P selecting Theta's slot part.  With u_{h-1} = K_{h-1} xi_h
    the map xi_h -> xi_{h+1} = [Theta_h; s_h] is linear in (xi_h, y_h).
    """
    H, du, nZ = rec.common_gain.shape
    Ds = rec.private_gain.shape[-1]
    m = nZ + Ds
    P = np.zeros((Ds, nZ))
    P[:, dx:] = np.eye(Ds)
    K = np.concatenate([rec.common_gain - rec.private_gain @ P, rec.private_gain], axis=2)   # (H, du, m)
    A = np.zeros((H, m, m))
    Bm = np.zeros((H, m, dy))
    for h in range(H):
        # selection of s_h from (s_{h-1}, y_h): slot_index holds flat time-major observation indices
        idx = rec.slot_index[h]
        prev = {int(v): c for c, v in enumerate(rec.slot_index[h - 1]) if v >= 0} if h > 0 else {}
        Ss = np.zeros((Ds, Ds))
        Sy = np.zeros((Ds, dy))
        for c, v in enumerate(idx):
            if v < 0:
                continue
            t, off = divmod(int(v), dy)
            if t == h:
                Sy[c, off] = 1.0
            else:
                Ss[c, prev[int(v)]] = 1.0
        Kp = K[h - 1] if h > 0 else np.zeros((du, m))
        A[h, :nZ, :nZ] = rec.estimate_prev[h]
        A[h, :nZ, nZ:] = rec.slot_prev[h]
        A[h, :nZ] += rec.control_prev[h] @ Kp
        Bm[h, :nZ] = rec.observation[h]
        A[h, nZ:, nZ:] = Ss
        Bm[h, nZ:] = Sy
    C = K @ A
    D = K @ Bm
    return ControllerGains(A=A, B=Bm, C=C, D=D, control_cost=float(rec.control_cost))


class ControllerStep(NamedTuple):
    """The compact controller at one time h (:func:`compact_controller`):

        xi_{h+1} = A xi_h + B y_h,      u_h = C xi_h + D y_h,

    xi_h with m_h components named by ``state`` (m_1 = 0: xi_1 is empty), y_h the joint
    observation (dy,) and u_h the joint control (du,).  Shapes: A (m_{h+1}, m_h), B (m_{h+1}, dy),
    C (du, m_h), D (du, dy); m_{H+1} = 0.
    """

    time: int
    state: Tuple[str, ...]
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray


class CompactController(NamedTuple):
    """The optimal strategy as a time-varying controller of varying order, one
    :class:`ControllerStep` per time h = 1..H, and its control cost c~_0."""

    steps: Tuple[ControllerStep, ...]
    control_cost: float


def compact_controller(solution, bits=None) -> CompactController:
    """The controller of :func:`policy_gains` with the state in innovation coordinates and
    every component that never matters removed.

    xi_h = [Theta_{h-1}; Y~_{h-1}]: the common estimate E[Z_{h-1} | C_{h-1}] of the state and of
    the observations that may still be private, then those observations' innovations
    Y~ = Y - E[Y | C_{h-1}] (agent i's own private information).  A component is removed
    where it is always zero (its rows of A and B at h-1 are zero on the components kept) or
    never read (its columns of C at h and of A at h into kept components are zero), by exact
    zeros only, so the map from observations to controls is that of :func:`policy_gains` (to
    rounding: the change of coordinates, and the innovation of an observation already common,
    zero in exact arithmetic, whose rows are set to zero).
    Agent i's rows of C and D read only common estimates, its own innovations and what it
    observes or is told at h.  ``state`` names each component: ``E[X_t](k)``, ``E[Y_{i,t}]``
    (the estimates given C_t, t = h - 1) and ``Y~_{i,t}``, with ``(k)`` the component of a
    vector of more than one element.

    Runs on the host (NumPy; the order of each step and the names depend on the values).
    Inside ``jax.jit``, ``jax.vmap`` or ``jax.grad`` it works on concrete inputs (a Solution
    or Problem closed over): the arrays are computed eagerly and are constants of the trace,
    the same as outside.  A traced schedule or traced problem arrays are refused with one
    :class:`~jcco_jax.ProblemError` line ("compact_controller: bits is traced ..."): call it
    outside the transformation.

    Args:
        solution: a Solution of :func:`jcco_jax.solve`, or a Problem (then ``bits`` is needed).
        bits: (k,) 0/1 schedule (default: the solution's own).

    Returns:
        :class:`CompactController`: one :class:`ControllerStep` per time and the control cost.

    Example:
        >>> import jcco_jax
        >>> sol = jcco_jax.solve(jcco_jax.load_problem("examples/paper_example.json"))
        >>> steps = jcco_jax.policy.compact_controller(sol).steps
        >>> [s.state for s in steps], steps[1].D.shape
        ([(), ('E[X_1]', 'Y~_{2,1}')], (2, 2))
    """
    st = _strategy_of(solution, bits, "compact_controller")
    problem, info = st.problem, st.info
    g = _controller_state_space(st.rec, problem.state_dim, sum(problem.obs_dims))
    A, B, C = _innovation_form(g, problem.state_dim)
    _zero_common_innovations(A, B, info, st.bits)
    keep = _needed_components(A, B, C)
    steps = []
    for h in range(problem.horizon):
        a, b = np.flatnonzero(keep[h]), np.flatnonzero(keep[h + 1])
        names = _state_names(info, h + 1, A.shape[-1])
        steps.append(ControllerStep(time=h + 1, state=tuple(names[c] for c in a), A=A[h][np.ix_(b, a)],
                                    B=B[h][b], C=C[h][:, a], D=g.D[h]))
    return CompactController(steps=tuple(steps), control_cost=g.control_cost)


def _innovation_form(g: ControllerGains, dx: int):
    """(A, B, C) of ``g`` in the coordinates [Theta; s - Theta's slot part] (D is unchanged):
    a change by a 0/+-1 matrix, so a column pair that cancels exactly becomes an exact zero."""
    m = g.A.shape[-1]
    Ds = (m - dx) // 2
    nZ = dx + Ds
    T, Ti = np.eye(m), np.eye(m)
    T[nZ:, dx:nZ] = -np.eye(Ds)
    Ti[nZ:, dx:nZ] = np.eye(Ds)
    return T @ g.A @ Ti, T @ g.B, g.C @ Ti


def _zero_common_innovations(A, B, info, bits) -> None:
    """Zero, in place, the rows of A[h-1], B[h-1] that give the innovation Y~_{i,t} in xi_{h+1}
    of an observation common at h (shared or released by then): zero in exact arithmetic (its
    conditional variance is 0), the rows' entries rounding noise."""
    common = info.common_time(bits)
    nZ = info.state_dim + (A.shape[-1] - info.state_dim) // 2
    for h in range(1, info.horizon + 1):
        off = nZ
        for (i, t) in info.slots[h]:
            d = info.obs_dims[i - 1]
            if common[(i, t)] is not None and common[(i, t)] <= h:
                A[h - 1, off:off + d] = 0.0
                B[h - 1, off:off + d] = 0.0
            off += d


def _needed_components(A, B, C):
    """Per time h = 1..H+1 (index h - 1), which components of xi_h can be nonzero and are read."""
    H, m, _ = A.shape
    reach = [np.zeros(m, bool)]                                     # xi_1 = 0
    for h in range(H):
        reach.append((A[h][:, reach[h]] != 0).any(axis=1) | (B[h] != 0).any(axis=1))
    live = [np.zeros(m, bool)]                                      # xi_{H+1} is read by nothing
    for h in range(H - 1, -1, -1):
        live.insert(0, (C[h] != 0).any(axis=0) | (A[h][live[0]] != 0).any(axis=0))
    return [r & k for r, k in zip(reach, live)]


def _state_names(info, h: int, m: int):
    """Names of the m (padded) components of xi_h = [Theta_{h-1}; Y~_{h-1}]."""
    t, dx = h - 1, info.state_dim
    Ds = (m - dx) // 2
    slots = [(f"{{{i},{s}}}", _part(info.obs_dims[i - 1], k)) for (i, s) in info.slots[t]
             for k in range(info.obs_dims[i - 1])]
    slots += [None] * (Ds - len(slots))
    est = [f"E[X_{t}]" + _part(dx, k) for k in range(dx)]
    est += ["padding" if c is None else f"E[Y_{c[0]}]{c[1]}" for c in slots]
    return est + ["padding" if c is None else f"Y~_{c[0]}{c[1]}" for c in slots]


def _part(d: int, k: int) -> str:
    """``(k)``, 1-based, for a component of a vector of d > 1 elements; "" for a scalar."""
    return f"({k + 1})" if d > 1 else ""
