"""The common-information-based (CIB) Kalman filter of Lemma 3, on the fixed-shape layout.

Pure functions, composed with ``lax.scan`` in the style of dynamax's
``linear_gaussian_ssm/inference.py``: :func:`_predict` forms the prior of
V_{h+1} = [X_{h+1}; Y_{h+1}; slots of Z_h] given the common information at h (all useful
actions U_h are common at h+1, so they enter as known inputs and leave the covariance
alone), :func:`_condition_on` conditions on the components that become common, exactly
(weight 1) or through a Gaussian channel (weight in (0, 1), used by the relaxation).

Because the beliefs are strategy independent (Theorem 3), the covariances are computed
once per schedule, without any control strategy.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._numerics import RTOL, check_float64, sym
from .problem import Params
from .structure import Layout

__all__ = ["Stages", "FilterResult", "stage_arrays", "cib_filter", "reference_variances"]

_TINY = float(jnp.finfo(jnp.float64).tiny)


class Stages(NamedTuple):
    """Per-stage model matrices (stage h = 0..H maps Z_h to Z_{h+1}).

    T:    (H+1, n_V, n_Z)  V_{h+1} = T Z_h + Tu U_h + N_h
    Tu:   (H+1, n_V, du)
    SigN: (H+1, n_V, n_V)  covariance of N_h (stage 0: the prior of [X_1; Y_1])
    Q1:   (H+1, dx, dx)    state cost of stage h (zero at the virtual stage 0)
    Q2:   (H+1, du, du)    control cost of stage h (zero at stage 0)
    """

    T: jax.Array
    Tu: jax.Array
    SigN: jax.Array
    Q1: jax.Array
    Q2: jax.Array


class FilterResult(NamedTuple):
    """Output of :func:`cib_filter`, per stage h = 0..H.

    Sigma: (H+1, n_Z, n_Z)  covariance of Z_h given the common information at h
    C:     (H+1, n_Z, n_Z)  Cov(Theta_{h+1} - E[Theta_{h+1} | C_h, U_h], Z_h - Theta_h)
    D:     (H+1, n_Z, n_Z)  Cov(Theta_{h+1} - E[Theta_{h+1} | C_h, U_h])
    G:     (H+1, n_V, n_V)  composite gain: posterior mean of V_{h+1} = prior + G (V - prior)
    """

    Sigma: jax.Array
    C: jax.Array
    D: jax.Array
    G: jax.Array


def stage_arrays(params: Params, layout: Layout) -> Stages:
    """Build the stage matrices from the problem arrays (differentiable in ``params``)."""
    check_float64(*params, where="stage_arrays")
    A, B, E = params.A, params.B, params.E
    H, dx = A.shape[0], A.shape[-1]
    du = B.shape[-1]
    n_Z, n_V = layout.sel.shape[1], layout.sel.shape[2]
    D_s = n_Z - dx
    dy = n_V - n_Z
    zx = jnp.zeros((1, dx, dx))
    A_ext = jnp.concatenate([zx, A])                                 # stage 0 has no dynamics
    B_ext = jnp.concatenate([jnp.zeros((1, dx, du)), B])
    Qn = jnp.concatenate([params.Sigma_1[None], params.Sigma_0])     # stage 0 "noise" = X_1
    E_next = jnp.concatenate([E, jnp.zeros((1, dy, dx))])            # Y_{h+1}; none after H
    So_next = jnp.concatenate([params.Sigma_obs, jnp.zeros((1, dy, dy))])

    EA = E_next @ A_ext
    top = jnp.concatenate([A_ext, jnp.zeros((H + 1, dx, D_s))], axis=2)
    mid = jnp.concatenate([EA, jnp.zeros((H + 1, dy, D_s))], axis=2)
    bot = jnp.broadcast_to(jnp.concatenate([jnp.zeros((D_s, dx)), jnp.eye(D_s)], axis=1), (H + 1, D_s, n_Z))
    T = jnp.concatenate([top, mid, bot], axis=1)
    Tu = jnp.concatenate([B_ext, E_next @ B_ext, jnp.zeros((H + 1, D_s, du))], axis=1)
    QE = Qn @ jnp.swapaxes(E_next, 1, 2)
    SigN_xy = jnp.concatenate(
        [jnp.concatenate([Qn, QE], axis=2),
         jnp.concatenate([jnp.swapaxes(QE, 1, 2), E_next @ QE + So_next], axis=2)], axis=1)
    SigN = jnp.zeros((H + 1, n_V, n_V)).at[:, : dx + dy, : dx + dy].set(SigN_xy)
    Q1 = jnp.concatenate([zx, params.Q1[:H]])
    Q2 = jnp.concatenate([jnp.zeros((1, du, du)), params.Q2])
    return Stages(T=T, Tu=Tu, SigN=sym(SigN), Q1=Q1, Q2=Q2)


def _predict(Sigma, T, SigN):
    """Prior covariance of V_{h+1} given the common information at h: T Sigma T' + SigN."""
    return sym(T @ Sigma @ T.T + SigN)


def _condition_on(Sigma_V, weights, ref_var, rtol: float = RTOL):
    """Condition on the components of V with weight > 0, one scalar at a time.

    Component k is observed as sqrt(w_k) V_k + sqrt(1 - w_k) noise, noise ~ N(0, ref_var_k):
    exactly when w_k = 1, not at all when w_k = 0.  A component whose remaining variance
    is below ``rtol`` of its prior is already known and is skipped (exact for singular
    covariances).  Returns (Delta, G): the posterior is Sigma_V - Delta, and the posterior
    mean is prior + G (V - prior) + (channel noise terms).
    """
    n = Sigma_V.shape[0]
    eye = jnp.eye(n, dtype=Sigma_V.dtype)
    d0 = jnp.diagonal(Sigma_V)

    def body(k, carry):
        Delta, G = carry
        e = eye[k]
        w = weights[k]
        col = (Sigma_V - Delta) @ e
        s = e @ col
        denom = w * s + (1.0 - w) * ref_var[k]
        ok = (w > 0) & (denom > rtol * (w * d0[k] + (1.0 - w) * ref_var[k]) + _TINY)
        g = jnp.where(ok, w * col / jnp.where(ok, denom, 1.0), 0.0)
        Delta = Delta + jnp.outer(g, col)
        G = G + jnp.outer(g, e - e @ G)
        return Delta, G

    zero = jnp.zeros_like(Sigma_V)
    Delta, G = jax.lax.fori_loop(0, n, body, (zero, zero))
    return sym(Delta), G


def _filter_step(Sigma, xs, rtol):
    T, SigN, sel, mask, ref = xs
    Sigma_V = _predict(Sigma, T, SigN)
    Delta, G = _condition_on(Sigma_V, mask, ref, rtol)
    Sigma_next = sym(sel @ (Sigma_V - Delta) @ sel.T)
    C = sel @ G @ T @ Sigma
    D = sym(sel @ Delta @ sel.T)
    return Sigma_next, FilterResult(Sigma=Sigma, C=C, D=D, G=G)


def cib_filter(stages: Stages, sel, mask, ref_var=None, rtol: float = RTOL) -> FilterResult:
    """Run the CIB filter over stages 0..H.

    stages: :class:`Stages`; sel: (H+1, n_Z, n_V); mask: (H+1, n_V) measurement weights
    in [0, 1] (1 = becomes common exactly); ref_var: (H+1, n_V) channel reference
    variances (only used where 0 < mask < 1).
    """
    n_Z = sel.shape[1]
    if ref_var is None:
        ref_var = jnp.ones_like(mask)
    Sigma0 = jnp.zeros((n_Z, n_Z), dtype=stages.T.dtype)
    _, out = jax.lax.scan(lambda c, xs: _filter_step(c, xs, rtol), Sigma0,
                          (stages.T, stages.SigN, sel, mask, ref_var))
    return out


def reference_variances(stages: Stages, sel) -> jax.Array:
    """Unconditional variances of every V_{h+1} component under zero control: (H+1, n_V).

    Schedule independent; the relaxation's channel uses them as reference noise levels.
    """
    n_Z = sel.shape[1]

    def step(Pi, xs):
        T, SigN, s = xs
        PV = _predict(Pi, T, SigN)
        return sym(s @ PV @ s.T), jnp.diagonal(PV)

    _, ref = jax.lax.scan(step, jnp.zeros((n_Z, n_Z)), (stages.T, stages.SigN, sel))
    return ref
