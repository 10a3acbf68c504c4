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

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from .._numerics import BLOCKED_MIN, RTOL, block_size, check_float64, elimination_panel, sym
from ..problem import Params
from ..structure import Layout
from ..types import Arr, Float

__all__ = ["Stages", "FilterResult", "StepInputs", "stage_arrays", "cib_filter", "reference_variances", "filter_step",
           "channel_gain", "measured"]

_TINY = float(jnp.finfo(jnp.float64).tiny)
UNROLL = 8
#: measured components conditioned on in straight-line code (fused by XLA); a loop beyond
MAX_UNROLLED = 32


class Stages(NamedTuple):
    """Per-stage model matrices (stage h = 0..H maps Z_h to Z_{h+1}).

    T:    (H+1, n_V, n_Z)  V_{h+1} = T Z_h + Tu U_h + N_h
    Tu:   (H+1, n_V, du)
    SigN: (H+1, n_V, n_V)  covariance of N_h (stage 0: the prior of [X_1; Y_1])
    Q1:   (H+1, dx, dx)    state cost of stage h (zero at the virtual stage 0)
    Q2:   (H+1, du, du)    control cost of stage h (zero at stage 0)
    """

    T: Float[Arr, "H+1 nV nZ"]
    Tu: Float[Arr, "H+1 nV du"]
    SigN: Float[Arr, "H+1 nV nV"]
    Q1: Float[Arr, "H+1 dx dx"]
    Q2: Float[Arr, "H+1 du du"]


class FilterResult(NamedTuple):
    """Output of :func:`cib_filter`, per stage h = 0..H.

    Sigma: (H+1, n_Z, n_Z)  covariance of Z_h given the common information at h
    C:     (H+1, n_Z, n_Z)  Cov(Theta_{h+1} - E[Theta_{h+1} | C_h, U_h], Z_h - Theta_h)
    D:     (H+1, n_Z, n_Z)  Cov(Theta_{h+1} - E[Theta_{h+1} | C_h, U_h])
    G:     (H+1, n_V, n_V)  composite gain: posterior mean of V_{h+1} = prior + G (V - prior)
    """

    Sigma: Float[Arr, "H+1 nZ nZ"]
    C: Float[Arr, "H+1 nZ nZ"]
    D: Float[Arr, "H+1 nZ nZ"]
    G: Float[Arr, "H+1 _nV _nV"]  # (H+1, 0, 0) unless the gains are asked for


class StepInputs(NamedTuple):
    """The per-stage inputs of :func:`filter_step` (the ``xs`` of the filter's scan; each field
    has a leading stage axis H+1 when scanned, none inside one step).

    T:    (n_V, n_Z)  stage matrix: V_{h+1} = T Z_h + Tu U_h + N_h
    SigN: (n_V, n_V)  covariance of N_h
    idx:  (n_Z,) int  the layout's selection of Z_{h+1} from V_{h+1} (``Layout.sel_idx``)
    on:   (n_Z,)      1 where that selection is a real component (``Layout.sel_on``)
    mask: (n_V,)      measurement weights in [0, 1] (1 = becomes common exactly)
    ref:  (n_V,)      channel reference variances (used where 0 < mask < 1)
    """

    T: Arr
    SigN: Arr
    idx: Arr
    on: Arr
    mask: Arr
    ref: Arr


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
    # store V in the layout's per-stage component order
    perm = jnp.asarray(layout.perm)
    T = jnp.take_along_axis(T, perm[:, :, None], axis=1)
    Tu = jnp.take_along_axis(Tu, perm[:, :, None], axis=1)
    SigN = jnp.take_along_axis(jnp.take_along_axis(SigN, perm[:, :, None], axis=1), perm[:, None, :], axis=2)
    return Stages(T=T, Tu=Tu, SigN=sym(SigN), Q1=Q1, Q2=Q2)


def _predict(Sigma, T, SigN):
    """Prior covariance of V_{h+1} given the common information at h: T Sigma T' + SigN."""
    return sym(T @ Sigma @ T.T + SigN)


def channel_gain(col, s_kk, d0_k, w, ref, rtol: float = RTOL):
    """Gain (n,) of one scalar measurement sqrt(w) V_k + sqrt(1 - w) noise (noise variance
    ``ref``) given the current column ``col`` = Cov(V, V_k), its diagonal entry ``s_kk`` and
    the prior variance ``d0_k``; zero when the remaining variance is below ``rtol`` of the
    prior (already known).  No ``w > 0`` test: g = 0 at w = 0 anyway, and its derivative
    there (col / ref) is kept."""
    denom = w * s_kk + (1.0 - w) * ref
    ok = denom > rtol * (w * d0_k + (1.0 - w) * ref) + _TINY
    return jnp.where(ok, w * col / jnp.where(ok, denom, 1.0), 0.0)


def _condition_on(Sigma_V, weights, ref_var, n_m: int, TS=None, with_gain=False, rtol: float = RTOL):
    """Condition on components 0..n_m-1 of V (those with weight > 0), one scalar at a time.

    Sigma_V: (n_V, n_V) prior; weights, ref_var: (n_V,) (components from n_m on are
    never measured); TS: (n_V, n_Z) Cov(V, Z_h) = T Sigma_h.

    Component k is observed as sqrt(w_k) V_k + sqrt(1 - w_k) noise, noise ~ N(0, ref_var_k):
    exactly when w_k = 1, not at all when w_k = 0 (ref_var_k > 0 required where
    0 <= w_k < 1).  The update is smooth in w_k on [0, 1) (gain w col / (w S_kk + (1-w) r)).  A component whose remaining variance
    is below ``rtol`` of its prior is already known and is skipped (exact for singular
    covariances).  Returns (Sigma_post, X, G): X = Cov(mean update, Z_h) (n_V, n_Z) when TS
    is given, and G (n_V, n_V), the composite gain (posterior mean = prior + G (V - prior)),
    when ``with_gain``.
    """
    n = Sigma_V.shape[0]
    d0 = jnp.diagonal(Sigma_V)
    S = Sigma_V
    X = jnp.zeros_like(TS) if TS is not None else None
    G = jnp.zeros_like(Sigma_V) if with_gain else None
    def one(k, S, X, G):
        col = S[:, k]
        g = channel_gain(col, col[k], d0[k], weights[k], ref_var[k], rtol)
        S = S - jnp.outer(g, col)
        if X is not None:
            X = X + jnp.outer(g, TS[k] - X[k])
        if G is not None:
            G = G.at[:, k].add(g) - jnp.outer(g, G[k])
        return S, X, G

    if n_m <= MAX_UNROLLED:
        for k in range(n_m):  # static positions: plain slices, fused by XLA
            S, X, G = one(k, S, X, G)
    elif n >= BLOCKED_MIN:  # the same updates, a block of components at a time (BLAS 3)
        S, X, G = _condition_blocked(S, X, G, TS, weights, ref_var, n_m, rtol)
    else:  # a loop: the program (and its compile time) stays the same size for any n_m
        S, X, G = jax.lax.fori_loop(0, n_m, lambda k, c: one(k, *c), (S, X, G))
    if G is None:
        G = jnp.zeros((n, 0), Sigma_V.dtype)
    return sym(S), X, G


def _condition_blocked(S, X, G, TS, weights, ref_var, n_m: int, rtol: float):
    """:func:`_condition_on`'s updates, b components at a time
    (:func:`~jcco_jax._numerics.elimination_panel`).  Component k's update is
    M_k = I - g e_k' on S (S - g S[k]), on X - TS (X + g (TS[k] - X[k]) - TS = M_k (X - TS))
    and on G - I (G + g e_k' - g G[k] - I = M_k (G - I)), so one product per block
    applies the block's b updates to each."""
    n = S.shape[0]
    d0 = jnp.diagonal(S)
    b = block_size(n)
    blocks = -(-n_m // b)
    pad = blocks * b - n_m                     # padding components: weight 0, no update
    w = jnp.concatenate([weights[:n_m], jnp.zeros(pad, weights.dtype)])
    ref = jnp.concatenate([ref_var[:n_m], jnp.ones(pad, ref_var.dtype)])
    ks_all = jnp.minimum(jnp.arange(blocks * b), n - 1).reshape(blocks, b)
    Xd = None if X is None else X - TS
    Gd = None if G is None else G - jnp.eye(n, dtype=S.dtype)

    def block(i, carry):
        S, Xd, Gd = carry
        ks, wi, ri = ks_all[i], w[i * b + jnp.arange(b)], ref[i * b + jnp.arange(b)]

        def pivot(j, col):
            g = channel_gain(col, col[ks[j]], d0[ks[j]], wi[j], ri[j], rtol)
            return -g, True

        U, _ = elimination_panel(S[:, ks], ks, pivot)
        return (S + U @ S[ks], None if Xd is None else Xd + U @ Xd[ks],
                None if Gd is None else Gd + U @ Gd[ks])

    S, Xd, Gd = jax.lax.fori_loop(0, blocks, block, (S, Xd, Gd))
    return S, None if Xd is None else Xd + TS, None if Gd is None else Gd + jnp.eye(n, dtype=S.dtype)


def _select(M, idx, on):
    """Rows and columns ``idx`` of M (zero where ``on`` is 0): Sel M Sel' without a matmul."""
    return M[idx][:, idx] * (on[:, None] * on[None, :])


def filter_step(Sigma, xs, n_m: int, with_gain: bool, rtol: float):
    """One stage: prior of V_{h+1}, conditioning, selection of Z_{h+1}.

    xs: :class:`StepInputs`."""
    Sigma_V = _predict(Sigma, xs.T, xs.SigN)
    Sigma_post, X, G = _condition_on(Sigma_V, xs.mask, xs.ref, n_m, xs.T @ Sigma, with_gain, rtol)
    Sigma_next = sym(_select(Sigma_post, xs.idx, xs.on))
    D = sym(_select(Sigma_V - Sigma_post, xs.idx, xs.on))
    return Sigma_next, FilterResult(Sigma=Sigma, C=X[xs.idx] * xs.on[:, None], D=D, G=G)


def measured(layout: Layout, mask):
    """The mask (H+1, n_V) restricted to the components a schedule may measure."""
    return mask.at[:, :layout.may_measure.shape[-1]].multiply(layout.may_measure)


def cib_filter(stages: Stages, layout: Layout, mask: Float[Arr, "H+1 nV"], ref_var: Optional[Float[Arr, "H+1 nV"]] = None,
               rtol: float = RTOL,
               with_gain: bool = False) -> FilterResult:
    """Run the CIB filter over stages 0..H.

    stages: :class:`Stages`; layout: :class:`Layout`; mask: (H+1, n_V) measurement
    weights in [0, 1] (1 = becomes common exactly); ref_var: (H+1, n_V) channel reference
    variances (only used where 0 < mask < 1).  ``G`` is returned (else empty) only with
    ``with_gain``.
    """
    n_Z = layout.sel.shape[1]
    n_m = layout.may_measure.shape[-1]
    if ref_var is None:
        ref_var = jnp.ones_like(mask)
    mask = measured(layout, mask)
    Sigma0 = jnp.zeros((n_Z, n_Z), dtype=stages.T.dtype)
    step = functools.partial(filter_step, n_m=n_m, with_gain=with_gain, rtol=rtol)
    _, out = jax.lax.scan(step, Sigma0, StepInputs(T=stages.T, SigN=stages.SigN, idx=layout.sel_idx,
                                                   on=layout.sel_on, mask=mask, ref=ref_var))
    return out


def reference_variances(stages: Stages, layout: Layout) -> Float[Arr, "H+1 nV"]:
    """Unconditional variances of every V_{h+1} component under zero control: (H+1, n_V).

    Schedule independent; the relaxation's channel uses them as reference noise levels.
    """
    n_Z = layout.sel.shape[1]

    def step(Pi, xs):
        T, SigN, idx, on = xs
        PV = _predict(Pi, T, SigN)
        return sym(_select(PV, idx, on)), jnp.diagonal(PV)

    _, ref = jax.lax.scan(step, jnp.zeros((n_Z, n_Z)), (stages.T, stages.SigN, layout.sel_idx, layout.sel_on))
    return ref  # in the layout's permuted component order, like every stage array
