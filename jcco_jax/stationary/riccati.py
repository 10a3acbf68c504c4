"""Fixed points with implicit gradients, the periodic control Riccati equation, and the
existence checks (stabilizability, detectability) of the stationary problem.

:func:`fixed_point` solves x = f(a, x) by iteration inside ``lax.while_loop`` and
differentiates the solution implicitly (``jax.custom_vjp``): the cotangent u solves
u = v + (df/dx)' u, by the same iteration on the transposed linearisation, and the
gradient is (df/da)' u.  Both iterations contract at a stabilising fixed point (the
linearisation of a Riccati map is X -> A_cl' X A_cl, spectral radius rho(A_cl)^2 < 1), so
no Jacobian is ever formed.  Reverse mode only (``check_grads(..., modes=["rev"])``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import RTOL
from ..errors import ProblemError
from ..core.lqr import lqr_step

__all__ = ["fixed_point", "PeriodicRiccati", "periodic_riccati", "riccati_map",
           "lifted", "check_stabilizable", "check_detectable", "MAX_ITER", "TOL"]

#: Iteration cap and relative tolerance of every fixed-point iteration.
MAX_ITER = 200_000
TOL = 1e-15


def _dist(x, y):
    """The relative change between two iterates, scale-free (a floor of 1 here stopped a
    Riccati fixed point of costs in units of 1e-13 at 1e-2 relative): 0 where both are 0."""
    xs, ys = jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y)
    num = sum(jnp.max(jnp.abs(a - b)) for a, b in zip(xs, ys))
    den = sum(jnp.maximum(jnp.max(jnp.abs(a)), jnp.max(jnp.abs(b))) for a, b in zip(xs, ys))
    return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)


def _iterate(g, x0, max_iter, tol):
    def cond(c):
        x, x_prev, k = c
        d = _dist(x, x_prev)
        return (k < max_iter) & ((d > tol) | (k < 2)) & jnp.isfinite(d)

    def body(c):
        x, _, k = c
        return g(x), x, k + 1

    x, _, _ = jax.lax.while_loop(cond, body, (g(x0), x0, jnp.asarray(1)))
    return x


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 3, 4))
def fixed_point(f, a, x0, max_iter: int = MAX_ITER, tol: float = TOL):
    """x* with x* = f(a, x*), iterated from x0 (f: a static callable; a, x pytrees)."""
    return _iterate(lambda x: f(a, x), x0, max_iter, tol)


def _fp_fwd(f, a, x0, max_iter, tol):
    x = fixed_point(f, a, x0, max_iter, tol)
    return x, (a, x)


def _fp_bwd(f, max_iter, tol, res, v):
    a, x = res
    _, vjp_x = jax.vjp(lambda z: f(a, z), x)
    u = _iterate(lambda u: jax.tree_util.tree_map(jnp.add, v, vjp_x(u)[0]), v, max_iter, tol)
    _, vjp_a = jax.vjp(lambda b: f(b, x), a)
    zero_x0 = jax.tree_util.tree_map(jnp.zeros_like, x)
    return vjp_a(u)[0], zero_x0


fixed_point.defvjp(_fp_fwd, _fp_bwd)


class PeriodicRiccati(NamedTuple):
    """Stationary (periodic) solution of the control Riccati equation, per phase q = 0..p-1.

    P:   (p, dx, dx)  P_q, the cost-to-go matrix at a time of phase q (P_{h+p} = P_h)
    Lam: (p, du, du)  Lambda_q = Q2_q + B_q' P_{q+1} B_q
    K:   (p, du, dx)  K_q = Lambda_q^+ B_q' P_{q+1} A_q  (U = -K X is the centralized optimum)
    residual: ()      max |P_1 - (period map)(P_1)| of the fixed point
    """

    P: jax.Array
    Lam: jax.Array
    K: jax.Array
    residual: jax.Array


def riccati_map(arrays, P_next, rtol: float = RTOL):
    """One period of the backward recursion: P_1 from P_{p+1} (arrays = (A, B, Q1, Q2), each (p, ...))."""
    P, _ = jax.lax.scan(functools.partial(lqr_step, rtol=rtol), P_next, arrays, reverse=True)
    return P


def periodic_riccati(A, B, Q1, Q2, rtol: float = RTOL) -> PeriodicRiccati:
    """The stabilising periodic solution (pure, jittable, differentiable by implicit gradients).

    A: (p, dx, dx), B: (p, dx, du), Q1: (p, dx, dx), Q2: (p, du, du), phase q = time (q + 1).
    Iterated from P = 0 (monotone convergence under stabilisability and detectability,
    which :func:`check_stabilizable` / :func:`check_detectable` verify first).
    """
    arrays = (A, B, Q1, Q2)
    P1 = fixed_point(lambda a, P: riccati_map(a, P, rtol), arrays, jnp.zeros_like(A[0]))
    _, (P, Lam, K) = jax.lax.scan(functools.partial(lqr_step, rtol=rtol), P1, arrays, reverse=True)
    return PeriodicRiccati(P=P, Lam=Lam, K=K, residual=jnp.max(jnp.abs(P[0] - P1)))


# ----------------------------------------------------------------------------- existence


def lifted(A, B):
    """Monodromy Phi = A_p ... A_1 (dx, dx) and the lifted input matrix
    [A_p..A_2 B_1, ..., B_p] (dx, p du) of a periodic pair (numpy)."""
    A, B = np.asarray(A), np.asarray(B)
    p, dx = A.shape[0], A.shape[1]
    Phi = np.eye(dx)
    cols = []
    for q in range(p):
        cols = [A[q] @ c for c in cols] + [B[q]]
        Phi = A[q] @ Phi
    return Phi, np.concatenate(cols, axis=1) if cols else np.zeros((dx, 0))


def _unstable_uncontrollable(Phi, Bl, tol=1e-9):
    """An eigenvalue |lambda| >= 1 of Phi with rank [Phi - lambda I, Bl] < dx, or None."""
    dx = Phi.shape[0]
    lam = np.linalg.eigvals(Phi)
    scale = max(1.0, float(np.linalg.norm(Phi, 2)), float(np.linalg.norm(Bl, 2)) if Bl.size else 0.0)
    for l in sorted(lam, key=lambda z: -abs(z)):
        if abs(l) < 1.0 - 1e-10:
            break
        M = np.concatenate([Phi - l * np.eye(dx), Bl.astype(complex)], axis=1)
        s = np.linalg.svd(M, compute_uv=False)
        if s[-1] <= tol * scale:
            return l
    return None


def _fmt(l) -> str:
    l = complex(l)
    return f"{l.real:.4g}" if abs(l.imag) < 1e-12 else f"{l.real:.4g}{l.imag:+.4g}j"


def check_stabilizable(A, B, what: str = "(A, B)") -> None:
    """ProblemError unless the periodic pair (A, B) is stabilizable (lifted PBH test)."""
    Phi, Bl = lifted(A, B)
    l = _unstable_uncontrollable(Phi, Bl)
    if l is not None:
        raise ProblemError(f"{what} is not stabilizable: the mode {_fmt(l)} of the "
                           f"{'period map' if np.asarray(A).shape[0] > 1 else 'state matrix'} (|lambda| >= 1) "
                           f"cannot be controlled, so no stationary controller has a finite cost")


def check_detectable(A, C, what: str = "(A, C)", why: str = "") -> None:
    """ProblemError unless the periodic pair (A, C) is detectable (dual of stabilizability).

    C: (p, r, dx) output matrices per phase.
    """
    A, C = np.asarray(A), np.asarray(C)
    At = np.transpose(A, (0, 2, 1))[::-1]
    Ct = np.transpose(C, (0, 2, 1))[::-1]
    Phi, Bl = lifted(At, Ct)
    l = _unstable_uncontrollable(Phi, Bl)
    if l is not None:
        raise ProblemError(f"{what} is not detectable: the mode {_fmt(l)} (|lambda| >= 1) is unobservable{why}")


def psd_sqrt(M):
    """Symmetric PSD square root (numpy), (..., d, d)."""
    w, V = np.linalg.eigh(0.5 * (M + np.swapaxes(M, -1, -2)))
    return (V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]) @ np.swapaxes(V, -1, -2)
