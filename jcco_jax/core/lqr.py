"""The centralized Riccati recursion (the full-information LQR of the decomposition).

With P_{H+1} = Q^1_{H+1}, for h = H..1:

    Lambda_h = Q^2_h + B_h' P_{h+1} B_h,   K_h = Lambda_h^+ B_h' P_{h+1} A_h,
    P_h = Q^1_h + A_h' P_{h+1} A_h - (B_h' P_{h+1} A_h)' K_h.

Shared by the decomposition, the bounded search, the closed-loop solver, the experiment and
the stationary solver (whose periodic fixed point iterates :func:`lqr_step`).
"""

from __future__ import annotations

import functools
from typing import Tuple

import jax
import jax.numpy as jnp

from .._numerics import RTOL, psd_solve, sym
from ..problem import Params
from ..types import Arr, Float

__all__ = ["lqr_step", "centralized_riccati"]


def lqr_step(P_next: Float[Arr, "dx dx"], xs, rtol: float = RTOL):
    """One step of the centralized Riccati recursion: xs = (A, B, Q1, Q2) of time h and
    P_{h+1} -> (P_h, (P_h, Lambda_h, K_h)) (a ``lax.scan`` body; U_h = -K_h X_h)."""
    A, B, Q1, Q2 = xs
    BP = B.T @ P_next
    Lam = sym(Q2 + BP @ B)
    K = psd_solve(Lam, BP @ A, rtol)
    P = sym(Q1 + A.T @ P_next @ A - (BP @ A).T @ K)
    return P, (P, Lam, K)



def _centralized_riccati(params: Params, rtol: float = RTOL) -> Tuple[Float[Arr, "H+1 dx dx"], Float[Arr, "H du du"],
                                                                    Float[Arr, "H du dx"]]:
    """P_h (h = 1..H+1), Lambda_h and K_h (h = 1..H): shapes (H+1, dx, dx), (H, du, du), (H, du, dx)."""
    H = params.A.shape[0]
    P_end = params.Q1[H]
    _, (P, Lam, K) = jax.lax.scan(functools.partial(lqr_step, rtol=rtol), P_end,
                                  (params.A, params.B, params.Q1[:H], params.Q2), reverse=True)
    return jnp.concatenate([P, P_end[None]]), Lam, K



#: Jitted once for every caller (one compile cache; ``rtol`` traced like the arrays, so
#: a caller inside a trace may pass its own and other tolerances compile nothing new).
centralized_riccati = jax.jit(_centralized_riccati)
