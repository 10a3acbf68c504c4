"""The optimal strategy as a linear time-varying controller in state-space form."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..errors import ProblemError
from ..problem import Problem
from ..structure import compile_structure
from .recursion import PolicyRecursion, policy_recursion

__all__ = ['ControllerGains', 'policy_gains']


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
    if isinstance(solution, Problem):
        if bits is None:
            raise ProblemError("bits: a Problem needs its schedule's bits (or pass the Solution of jcco_jax.solve)")
        problem, info = solution, compile_structure(solution)
        rec = policy_recursion(problem, bits, info)
    elif hasattr(solution, "problem") and hasattr(solution, "bits"):
        problem, info = solution.problem, solution.info
        bits = solution.bits if bits is None else bits
        rec = solution.recursion if solution.recursion is not None and bits is solution.bits else None
        if rec is None:
            rec = policy_recursion(problem, bits, info)
    else:
        raise ProblemError(f"policy_gains: expected a Solution or a Problem, got {type(solution).__name__}")
    rec = PolicyRecursion(*(np.asarray(a) for a in rec))
    return _controller_state_space(rec, problem.state_dim, sum(problem.obs_dims))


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
