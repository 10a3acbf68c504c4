"""The Riccati-type backward recursion of Theorem 4 on the fixed-shape layout.

At stage h the value function is V_h(Theta) = Theta' R_h Theta + c_h.  With
L1 = Sel Tu and L2 = Sel T (the paper's L^1 = L^3 and L^2), and the filter's C, D
(C = L^4 Sigma_h, D = L^4 Sigma_h L^4' + Upsilon_h):

    Lambda_h = Q2_h + L1' R_{h+1} L1
    Ehat_h   = -Lambda_h^+ L1' R_{h+1} L2
    R_h      = Q1_h (on X) + Ehat' Q2 Ehat + (L2 + L1 Ehat)' R_{h+1} (L2 + L1 Ehat)
    F_h      = argmin over block-diagonal F (agent i's rows act only on agent i's private
               slots) of tr(F Sigma F' Lambda) + 2 tr(L1' R_{h+1} C F')
    c_h      = tr(Q1 Sigma_xx) + tr(F Sigma F' Lambda) + 2 tr(L1' R C F') + tr(D R_{h+1}) + c_{h+1}

The control is U_h = Ehat_h Theta_h + F_h (Z_h - Theta_h), i.e. the paper's
E~_h = Ehat_h - F_h Pi_p and F~_h = F_h.  The optimal control cost is c~_0 = c_0 (stage 0
adds E[Theta_1' R_1 Theta_1]).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._numerics import RTOL, psd_solve, sym
from .filter import FilterResult, Stages
from ..structure import Layout
from ..types import Arr, Float

__all__ = ["RiccatiResult", "RiccatiInputs", "riccati", "riccati_step", "stage_cost", "stage_matrices",
           "stage_cost_constants"]


class RiccatiResult(NamedTuple):
    """Output of :func:`riccati`.

    c0:   ()                  optimal expected control cost c~_0
    R:    (H+1, n_Z, n_Z)     R_h, h = 0..H
    c:    (H+1,)              c_h, h = 0..H
    Ehat: (H+1, du, n_Z)      common-mean gain of stage h
    F:    (H+1, du, n_Z)      private-innovation gain (zero outside agents' own slots)
    """

    c0: Float[Arr, ""]
    R: Float[Arr, "H+1 nZ nZ"]
    c: Float[Arr, "H+1"]
    Ehat: Float[Arr, "H+1 du nZ"]
    F: Float[Arr, "H+1 du nZ"]


class RiccatiInputs(NamedTuple):
    """The per-stage inputs of :func:`riccati_step` (the ``xs`` of the backward scan; each
    field has a leading stage axis H+1 when scanned, none inside one step).

    T:     (n_V, n_Z)  stage matrices of :class:`~jcco_jax.core.filter.Stages`
    Tu:    (n_V, du)
    Q1:    (dx, dx)    state cost of the stage
    Q2:    (du, du)    control cost of the stage
    sel:   (n_Z, n_V)  the layout's selection of Z_{h+1} from V_{h+1}
    Sigma: (n_Z, n_Z)  the filter's Sigma, C and D of the stage (:class:`FilterResult`)
    C:     (n_Z, n_Z)
    D:     (n_Z, n_Z)
    fr:    (n_q,) int  free prescription entries: rows (``Layout.free_row``),
    fc:    (n_q,) int  columns (``Layout.free_col``)
    fon:   (n_q,)      and 1 where the entry is real (``Layout.free_on``)
    """

    T: Arr
    Tu: Arr
    Q1: Arr
    Q2: Arr
    sel: Arr
    Sigma: Arr
    C: Arr
    D: Arr
    fr: Arr
    fc: Arr
    fon: Arr


def stage_matrices(R, T, Tu, Q2, sel):
    """L1 = Sel Tu, L2 = Sel T, R L1 and Lambda = Q2 + L1' R L1 of one stage (R = R_{h+1})."""
    L1 = sel @ Tu
    RL1 = R @ L1
    return L1, sel @ T, RL1, sym(Q2 + L1.T @ RL1)


def stage_cost(R, RL1, Lam, Q1, Sigma, C, D, fr, fc, fon, rtol):
    """c_h - c_{h+1} and the prescription entries f of one stage (R = R_{h+1}).

    The entries f_q = F[fr_q, fc_q]: tr(F Sigma F' Lam) = f' Hq f and tr(L1' R C F') = bq . f,
    so the stage cost needs no dense F.
    """
    dx = Q1.shape[0]
    on2 = fon[:, None] * fon[None, :]
    Hq = Lam[fr][:, fr] * Sigma[fc][:, fc] * on2                      # (n_q, n_q)
    bq = jnp.sum(RL1.T[fr] * C[:, fc].T, axis=1) * fon                # (n_q,)
    f = psd_solve(Hq, -bq, rtol)
    return jnp.vdot(Q1, Sigma[:dx, :dx]) + f @ Hq @ f + 2.0 * bq @ f + jnp.vdot(D, R), f


def riccati_step(carry, xs, rtol):
    """One backward stage: (R_{h+1}, c_{h+1}) -> (R_h, c_h), and (R_h, c_h, Ehat_h, F_h).

    xs: :class:`RiccatiInputs`."""
    R, c = carry
    dx = xs.Q1.shape[0]
    L1, L2, RL1, Lam = stage_matrices(R, xs.T, xs.Tu, xs.Q2, xs.sel)
    Ehat = psd_solve(Lam, -(RL1.T @ L2), rtol)
    Acl = L2 + L1 @ Ehat
    R_h = (Acl.T @ R @ Acl + Ehat.T @ xs.Q2 @ Ehat).at[:dx, :dx].add(xs.Q1)
    term, f = stage_cost(R, RL1, Lam, xs.Q1, xs.Sigma, xs.C, xs.D, xs.fr, xs.fc, xs.fon, rtol)
    F = jnp.zeros_like(Ehat).at[xs.fr, xs.fc].add(f * xs.fon)
    c_h = term + c
    return (sym(R_h), c_h), (R_h, c_h, Ehat, F)


def riccati(stages: Stages, layout: Layout, filt: FilterResult, Q_terminal: Float[Arr, "dx dx"],
            rtol: float = RTOL) -> RiccatiResult:
    """Backward recursion over stages H..0.

    layout: the :class:`Layout` (selections and free prescription entries); filt: the
    :class:`FilterResult` of the same schedule; Q_terminal: (dx, dx) Q^1_{H+1}.
    """
    sel = layout.sel
    n_Z = sel.shape[1]
    dx = Q_terminal.shape[0]
    R_end = jnp.zeros((n_Z, n_Z), dtype=Q_terminal.dtype).at[:dx, :dx].set(Q_terminal)
    xs = RiccatiInputs(T=stages.T, Tu=stages.Tu, Q1=stages.Q1, Q2=stages.Q2, sel=sel, Sigma=filt.Sigma,
                       C=filt.C, D=filt.D, fr=layout.free_row, fc=layout.free_col, fon=layout.free_on)
    (_, c0), (R, c, Ehat, F) = jax.lax.scan(
        lambda carry, x: riccati_step(carry, x, rtol), (R_end, jnp.zeros((), Q_terminal.dtype)), xs,
        reverse=True)
    return RiccatiResult(c0=c0, R=R, c=c, Ehat=Ehat, F=F)


def stage_cost_constants(stages: Stages, layout: Layout, Q_terminal, rtol: float = RTOL):
    """The schedule-independent inputs of every stage's cost term: (R_next, RL1, Lam), each
    (H+1, ...), with R_next[h] = R_{h+1}.  R never uses the filter (docs/closed_loop.md), so
    any filter gives it; a zero one is used."""
    n_Z = layout.sel.shape[1]
    H1 = stages.T.shape[0]
    z = jnp.zeros((H1, n_Z, n_Z), stages.T.dtype)
    ric = riccati(stages, layout, FilterResult(Sigma=z, C=z, D=z, G=z), Q_terminal, rtol)
    R_end = jnp.zeros((n_Z, n_Z), dtype=Q_terminal.dtype).at[:Q_terminal.shape[0], :Q_terminal.shape[0]].set(Q_terminal)
    R_next = jnp.concatenate([ric.R[1:], R_end[None]])
    _, _, RL1, Lam = jax.vmap(stage_matrices)(R_next, stages.T, stages.Tu, stages.Q2, layout.sel)
    return R_next, RL1, Lam
