"""The static team problem of one stage (docs/decomposition.md) and its slot tables.

f_h(sigma) = min over block-diagonal F of E||K_h e_x + F e_p||^2_{Lambda_h}, with e the CIB
estimation error of Z_h after the slots sigma (observations that may still be private at h)
have been shared.  Every engine that prices stages (decomposition, bounded search, closed
loop, experiment, stationary) builds on the functions here.

Shapes: H horizon, m = max_h |slots(h)|, d = max d_y, n_Z the belief dimension, r the
restricted dimension of one stage problem, n_q the number of free prescription entries.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from typing import NamedTuple, Optional, Tuple

from .._numerics import RTOL, block_offsets, psd_solve, sym, to_device
from ..errors import ProblemError
from ..problem import Params
from ..structure import InfoStructure, Layout
from .filter import cib_filter, stage_arrays
from .lqr import centralized_riccati
from ..types import Arr, Float, Int

__all__ = ["MAX_SLOTS", "DecompositionTables", "max_slots", "decomposition_tables", "stage_value",
           "stage_values_lattice", "restricted_indices", "no_sharing_basis", "stage_value_tables", "stage_value_tables_given",
           "no_sharing_basis_given", "stage_value_run", "stage_index", "StageIndex", "active_entries"]

#: Largest number of possibly-private observations at one time the tables are built for.
MAX_SLOTS = 22
_TINY = float(np.finfo(np.float64).tiny)


class DecompositionTables(NamedTuple):
    """Static per-time data of the decomposition (numpy; m = max_h |slots(h)|, d = max d_y).

    comp:    (H, m, d) int   Z_h component indices of slot b's elements
    comp_on: (H, m, d)       1 for real elements
    real:    (H, m)          1 for real slots (the rest is padding)
    nxt:     (H, m) int      bit of slot b in slots(h+1), or -1 when it leaves (released)
    price:   (H, m)          cost of sharing slot b at time h (inf for padding; with
                             pruning, inf unless the slot is observed at h)
    contrib: (k, H) int      sigma_h += bits_o * contrib[o, h]: schedule -> per-time states
    """

    comp: Int[Arr, "H m d"]
    comp_on: Float[Arr, "H m d"]
    real: Float[Arr, "H m"]
    nxt: Int[Arr, "H m"]
    price: Float[Arr, "H m"]
    contrib: Optional[Int[Arr, "k H"]]



def max_slots(info: InfoStructure) -> int:
    """m: the most observations that may be private at one time (at least 1)."""
    return max(1, max(len(info.slots[h]) for h in range(1, info.horizon + 1)))



def decomposition_tables(info: InfoStructure, alpha, prune: bool = False, limit: bool = True) -> DecompositionTables:
    """The static tables; ``limit=False`` (the stage oracle of :mod:`.stage`) allows any m
    and leaves ``contrib`` (a bit set per time, which needs m < 63) as None."""
    H, dx = info.horizon, info.state_dim
    dys = info.obs_dims
    m = max_slots(info)
    if limit and m > MAX_SLOTS:
        raise ProblemError(f"decomposition: {m} observations may be private at one time (limit {MAX_SLOTS})")
    d = max(dys)
    comp = np.zeros((H, m, d), np.int64)
    comp_on = np.zeros((H, m, d))
    real = np.zeros((H, m))
    nxt = -np.ones((H, m), np.int64)
    price = np.full((H, m), np.inf)
    pos = [{s: b for b, s in enumerate(info.slots[h])} for h in range(H + 2)]
    for h in range(1, H + 1):
        off = dx
        for b, (i, t) in enumerate(info.slots[h]):
            for c in range(dys[i - 1]):
                comp[h - 1, b, c] = off + c
                comp_on[h - 1, b, c] = 1.0
            off += dys[i - 1]
            real[h - 1, b] = 1.0
            nxt[h - 1, b] = pos[h + 1].get((i, t), -1)
            if not prune or t == h:
                price[h - 1, b] = alpha[i - 1] * dys[i - 1]
    if not limit:
        return DecompositionTables(comp=comp, comp_on=comp_on, real=real, nxt=nxt, price=price, contrib=None)
    contrib = np.zeros((info.n_options, H), np.int64)
    for o, (i, t, s) in enumerate(info.options):
        for h in range(s, H + 1):       # slot (i, t) is a slot of t..R(i,t)-1: stop at its release
            b = pos[h].get((i, t))
            if b is None:
                break
            contrib[o, h - 1] = 1 << b
    return DecompositionTables(comp=comp, comp_on=comp_on, real=real, nxt=nxt, price=price, contrib=contrib)



def stage_values_lattice(Sigma_base, ridx, sidx, s_on, Lam, K, fr, fcR, fon, rtol):
    """f_h(sigma) for all 2^m states sigma of one time: (2^m,).

    The states are built on the subset lattice: level b conditions the states without
    slot b on slot b.  Each level carries only the covariance of the stage problem's
    variables (X, then one copy of the column of each free entry: ``ridx[fcR]``) and of the
    slots not yet decided, last slot first, so that slot b is the trailing block at level b
    and is dropped by a slice.  Conditioning is entrywise (entry (i, j) from (i, j), (i, k),
    (k, j), (k, k)), so the copies and the order change no value.  A slot in the problem
    appears twice; conditioning on its copy zeroes both (exact Gaussian conditioning of
    duplicated variables).  Index n_Z points at an appended zero row (padding).
    """
    n_Z = Sigma_base.shape[0]
    m, d = sidx.shape
    dx = K.shape[1]
    Sp = jnp.zeros((n_Z + 1, n_Z + 1), Sigma_base.dtype).at[:n_Z, :n_Z].set(Sigma_base)
    idx = jnp.concatenate([ridx[:dx], ridx[fcR], sidx[::-1].reshape(-1)])
    S = Sp[idx][:, idx][None]                                    # (1, D, D)
    for b in range(m):
        S = jnp.concatenate([S, _condition_on_last(S, s_on[b], rtol)])[:, :-d, :-d]
    return jax.vmap(lambda Sig: _team_value(Sig[:dx, :dx], Sig[:dx, dx:], Sig[dx:, dx:], Lam, K, fr, fon, rtol))(S)


def _condition_on_last(S, on, rtol):
    """The states S (states, D, D) conditioned on their trailing d = len(on) components
    (those with ``on``), one pivot at a time; a pivot below rtol times its starting
    diagonal is skipped."""
    D, d = S.shape[1], on.shape[0]
    d0 = jnp.maximum(jnp.diagonal(S, axis1=1, axis2=2), 0.0)     # rounded below 0: 0
    C = S
    for c in range(d):
        k = D - d + c
        col = C[:, :, k]                                         # (states, D)
        piv = col[:, k]
        ok = (on[c] > 0) & (piv > rtol * d0[:, k] + _TINY)
        g = jnp.where(ok[:, None], col / jnp.where(ok, piv, 1.0)[:, None], 0.0)
        C = C - g[:, :, None] * col[:, None, :]
    return sym(C)



def stage_value(Sig: Float[Arr, "r r"], Lam: Float[Arr, "du du"], K: Float[Arr, "du dx"], fr: Int[Arr, "nq"],
                fc: Int[Arr, "nq"], fon: Float[Arr, "nq"], rtol: float = RTOL, unroll=None) -> Float[Arr, ""]:
    """f = min over block-diagonal F of E||K e_x + F e_p||^2_Lambda for e ~ N(0, Sig): a scalar.

    Sig: (r, r) covariance whose first dx components are e_x; fr, fc, fon: (n_q,) the free
    entries F[fr, fc] (fc indexes Sig); Lam: (du, du); K: (du, dx).  ``unroll``: that of
    :func:`~jcco_jax._numerics.psd_solve` (the same value; only the compilation differs).
    """
    dx = K.shape[1]
    return _team_value(Sig[:dx, :dx], Sig[:dx, fc], Sig[fc][:, fc], Lam, K, fr, fon, rtol, unroll)


def _team_value(Sxx, Sxq, Sqq, Lam, K, fr, fon, rtol, unroll=None):
    """:func:`stage_value` from the covariance blocks of e_x (dx, dx), of e_x with the free
    entries' columns (dx, n_q) and of those columns (n_q, n_q)."""
    LK = Lam @ K
    Hq = Lam[fr][:, fr] * (fon[:, None] * fon[None, :]) * Sqq
    bq = jnp.sum(LK[fr] * Sxq.T, axis=1) * fon
    f = psd_solve(Hq, -bq, rtol, unroll)
    return jnp.vdot(LK @ Sxx, K) + f @ Hq @ f + 2.0 * bq @ f



def restricted_indices(info: InfoStructure, comp, comp_on, free):
    """ridx (H, r) and the free columns as positions in R, for :func:`stage_values_lattice`."""
    fr, fc, fon = (np.asarray(x) for x in free)
    H = fr.shape[0]
    dx, n_Z = info.state_dim, info.n_Z
    rel = [sorted({int(c) for c, o in zip(fc[h], fon[h]) if o > 0}) for h in range(H)]
    r = dx + max(len(x) for x in rel)
    ridx = np.full((H, r), n_Z, np.int64)
    fcR = np.zeros_like(fc)
    for h in range(H):
        ridx[h, :dx] = np.arange(dx)
        ridx[h, dx: dx + len(rel[h])] = rel[h]
        pos = {c: dx + j for j, c in enumerate(rel[h])}
        fcR[h] = [pos.get(int(c), 0) for c in fc[h]]
    sidx = np.where(np.asarray(comp_on) > 0, np.asarray(comp), n_Z)
    return ridx, sidx, fcR



def no_sharing_basis(params: Params, layout: Layout, rtol: float = RTOL) -> Tuple[
        Float[Arr, ""], Float[Arr, "H nZ nZ"], Float[Arr, "H du du"], Float[Arr, "H du dx"]]:
    """What every stage problem starts from (pure): the constant tr(P_1 Sigma_1) +
    sum_h tr(P_{h+1} Sigma_{0,h}) (), the no-sharing CIB covariances of Z_h (H, n_Z, n_Z),
    and the centralized Lambda_h (H, du, du), K_h (H, du, dx)."""
    P, Lam, K = centralized_riccati(params, rtol=rtol)
    return _basis_given(params, layout, P, rtol) + (Lam, K)


def _basis_given(params: Params, layout: Layout, P, rtol: float = RTOL):
    """:func:`no_sharing_basis`'s constant and covariances, given the Riccati solution P."""
    filt = cib_filter(stage_arrays(params, layout), layout, layout.base_mask, rtol=rtol)
    const = jnp.vdot(P[0], params.Sigma_1) + jnp.sum(jnp.einsum("hij,hij->h", P[1:], params.Sigma_0))
    return const, filt.Sigma[1:]



class StageIndex(NamedTuple):
    """Index arrays of every time's stage problem (:func:`stage_index`; jnp, n_q free entries).

    ridx: (H, r) int       Z_h components of the restricted problem (X, then the slots it needs)
    sidx: (H, m, d) int    Z_h components of each slot's elements (n_Z: padding)
    s_on: (H, m, d)        1 for real slot elements
    fr:   (H, n_q) int     free prescription entries: rows,
    fcR:  (H, n_q) int     columns as positions in the restricted problem,
    fon:  (H, n_q)         and 1 where the entry is real
    """

    ridx: jax.Array
    sidx: jax.Array
    s_on: jax.Array
    fr: jax.Array
    fcR: jax.Array
    fon: jax.Array


def _stage_value_tables(params: Params, layout: Layout, index, rtol: float = RTOL) -> Tuple[Float[Arr, ""],
                                                                                         Float[Arr, "H S"]]:
    """The constant tr(P_1 Sigma_1) + sum_h tr(P_{h+1} Sigma_{0,h}) and f: (H, 2^m).

    Pure and jittable; ``index``: the :class:`StageIndex` of :func:`stage_index`.
    """
    return _stage_value_tables_given(params, layout, index, centralized_riccati(params, rtol=rtol), rtol)


def _stage_value_tables_given(params: Params, layout: Layout, index, riccati, rtol: float = RTOL):
    """:func:`stage_value_tables` given ``riccati`` = (P, Lam, K) of
    :func:`~jcco_jax.core.lqr.centralized_riccati` (of the same params and rtol)."""
    P, Lam, K = riccati
    const, Sigma = _basis_given(params, layout, P, rtol)
    return const, _stage_value_rows(Sigma, index, Lam, K, rtol)


def _stage_value_rows(Sigma, index, Lam, K, rtol):
    """f (times, 2^m) of the times that Sigma, ``index``, Lam and K hold (one leading axis)."""
    ix: StageIndex = index
    xs = (Sigma, ix.ridx, ix.sidx, ix.s_on, Lam, K, ix.fr, ix.fcR, ix.fon)
    return jax.lax.map(lambda x: stage_values_lattice(*x, rtol), xs)


def _stage_value_run(Sigma, index, Lam, K, start, length: int, rtol: float = RTOL) -> Float[Arr, "L S"]:
    """f of the ``length`` times from ``start`` (0-based, traced: one program serves every
    start of a run length), given the no-sharing covariances Sigma of :func:`no_sharing_basis_given`
    and Lam, K of the Riccati pass (H leading); the same values as the rows of
    :func:`stage_value_tables`."""
    cut = lambda x: jax.lax.dynamic_slice_in_dim(x, start, length)      # noqa: E731
    return _stage_value_rows(cut(Sigma), jax.tree.map(cut, index), cut(Lam), cut(K), rtol)


#: Jitted once for every caller (one compile cache; ``rtol`` traced like the arrays).
stage_value_tables = jax.jit(_stage_value_tables)
#: The same, for a caller that has run the Riccati pass (its program compiles without it).
stage_value_tables_given = jax.jit(_stage_value_tables_given)
#: The stage tables' constant and no-sharing covariances (const, Sigma (H, n_Z, n_Z)) given P.
no_sharing_basis_given = jax.jit(_basis_given)
#: The rows of a run of times (:func:`_stage_value_run`): the stage tables in several runs.
stage_value_run = jax.jit(_stage_value_run, static_argnames="length")


def stage_index(info: InfoStructure, tab: "DecompositionTables", Lams=None, Ks=None):
    """The :class:`StageIndex` for :func:`stage_value_tables` (jnp); Lams, Ks (optional, one or a
    batch of instances) let :func:`active_entries` drop exactly decoupled agents."""
    lay = info.layout
    if Lams is None:
        free = (np.asarray(lay.free_row)[1:], np.asarray(lay.free_col)[1:], np.asarray(lay.free_on)[1:])
    else:
        free = active_entries(lay, info.control_dims, Lams, Ks)
    ridx, sidx, fcR = restricted_indices(info, tab.comp, tab.comp_on, free)
    i64, f64 = np.int64, np.float64
    return StageIndex(ridx=to_device(ridx, i64), sidx=to_device(sidx, i64), s_on=to_device(tab.comp_on, f64),
                      fr=to_device(free[0], i64), fcR=to_device(fcR, i64), fon=to_device(free[2], f64))



def active_entries(layout: Layout, control_dims, Lams, Ks):
    """Prescription entries that can be nonzero at the optimum, per time: (row, col, on) (H, n_q').

    Agent i's entries are dropped at time h when its control is exactly decoupled there:
    Lambda_h[i, j] = 0 for every j != i and (Lambda_h K_h)[i] = 0.  Its block of the stage
    problem then has a zero linear term and no coupling, so F_i = 0 is optimal (exact: the
    test is on exact zeros, which structural zeros of B and Q^2 produce).  Lams, Ks:
    (..., H, du, du), (..., H, du, dx), several instances at once (the union is kept).
    """
    Lams, Ks = np.asarray(Lams), np.asarray(Ks)
    Lams = Lams.reshape((-1,) + Lams.shape[-3:])
    Ks = Ks.reshape((-1,) + Ks.shape[-3:])
    cu = block_offsets(control_dims)
    agent_of_row = np.repeat(np.arange(len(control_dims)), control_dims)
    H = Lams.shape[1]
    LK = np.einsum("shij,shjk->shik", Lams, Ks)
    keep = []
    for h in range(H):
        active = np.zeros(len(control_dims), bool)
        for i in range(len(control_dims)):
            r = slice(cu[i], cu[i + 1])
            off = np.delete(Lams[:, h, r, :], np.arange(cu[i], cu[i + 1]), axis=2)
            active[i] = np.any(LK[:, h, r, :] != 0) or np.any(off != 0)
        on = np.asarray(layout.free_on[h + 1]) > 0
        rows = np.asarray(layout.free_row[h + 1])
        keep.append([q for q in range(len(on)) if on[q] and active[agent_of_row[rows[q]]]])
    n_q = max(1, max(len(k) for k in keep))
    fr = np.zeros((H, n_q), np.int64)
    fc = np.zeros((H, n_q), np.int64)
    fon = np.zeros((H, n_q))
    for h, k in enumerate(keep):
        fr[h, : len(k)] = np.asarray(layout.free_row[h + 1])[k]
        fc[h, : len(k)] = np.asarray(layout.free_col[h + 1])[k]
        fon[h, : len(k)] = 1.0
    return fr, fc, fon


