"""Exact schedule search in polynomial time: the per-time decomposition of the optimal cost.

With P_h the centralized Riccati solution, Lambda_h = Q2_h + B_h' P_{h+1} B_h and
K_h = Lambda_h^+ B_h' P_{h+1} A_h, completing the square gives for every strategy

    J = tr(P_1 Sigma_1) + sum_h tr(P_{h+1} Sigma_{0,h}) + sum_h E||U_h + K_h X_h||^2_{Lambda_h}.

Every useful action is common one step later (partial nestedness + Assumption 3), so the
common part of U_h can cancel K_h E[X_h | C_h] whatever happened before, and the last sum
splits into independent static team problems, one per time (docs/decomposition.md):

    f_h(sigma_h) = min_F E||K_h e_x + F e_p||^2_{Lambda_h},    e = Z_h - E[Z_h | C_h],

F block diagonal (agent i's rows on agent i's private slots), where sigma_h is the set of
slots of Z_h (observations that may still be private at h) that the schedule has shared
by h.  Cov(e) is the no-sharing CIB covariance conditioned on the shared slots, so every
f_h(sigma) comes from one filter run.  The best schedule is a shortest path over
sigma_1, ..., sigma_H: a slot once shared stays shared until the baseline releases it, and
adding slot b at time h costs alpha_i d_y^i.

Work: H x 2^m stage problems, m = max_h |slots(h)|, instead of 2^k schedules.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import RTOL, as_jax, psd_solve, sym, x64
from ..errors import ProblemError
from ..filter import cib_filter, stage_arrays
from ..problem import Params, Problem
from ..schedule import _radix_tables
from .exhaustive import SearchResult
from ..structure import InfoStructure, Layout, compile_structure, require_conditions

__all__ = ["DecompositionTables", "decomposition_tables", "max_slots", "lqr_step", "centralized_riccati",
           "stage_value_tables", "stage_index",
           "active_entries", "stage_value", "no_sharing_basis",
           "decomposition_search", "decomposition_costs", "MAX_SLOTS"]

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

    comp: np.ndarray
    comp_on: np.ndarray
    real: np.ndarray
    nxt: np.ndarray
    price: np.ndarray
    contrib: np.ndarray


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
        for h in range(s, H + 1):
            b = pos[h].get((i, t))
            if b is not None:
                contrib[o, h - 1] = 1 << b
    return DecompositionTables(comp=comp, comp_on=comp_on, real=real, nxt=nxt, price=price, contrib=contrib)


def lqr_step(P_next, xs, rtol: float = RTOL):
    """One step of the centralized Riccati recursion: xs = (A, B, Q1, Q2) of time h and
    P_{h+1} -> (P_h, (P_h, Lambda_h, K_h)) (a ``lax.scan`` body; U_h = -K_h X_h)."""
    A, B, Q1, Q2 = xs
    BP = B.T @ P_next
    Lam = sym(Q2 + BP @ B)
    K = psd_solve(Lam, BP @ A, rtol)
    P = sym(Q1 + A.T @ P_next @ A - (BP @ A).T @ K)
    return P, (P, Lam, K)


def centralized_riccati(params: Params, rtol: float = RTOL):
    """P_h (h = 1..H+1), Lambda_h and K_h (h = 1..H): shapes (H+1, dx, dx), (H, du, du), (H, du, dx)."""
    H = params.A.shape[0]
    P_end = params.Q1[H]
    _, (P, Lam, K) = jax.lax.scan(functools.partial(lqr_step, rtol=rtol), P_end,
                                  (params.A, params.B, params.Q1[:H], params.Q2), reverse=True)
    return jnp.concatenate([P, P_end[None]]), Lam, K


def _stage_values_one(Sigma_base, ridx, sidx, s_on, Lam, K, fr, fcR, fon, rtol):
    """f_h(sigma) for all 2^m states sigma of one time: (2^m,).

    The states are built on the subset lattice: level b conditions the states without
    slot b on slot b.  Each level carries only the covariance of R (X and the slots the
    stage problem needs, ``ridx``) and of the slots not yet decided (``sidx[b:]``), so the
    matrices shrink as the number of states grows.  A slot in R appears twice; conditioning
    on its copy zeroes both (exact Gaussian conditioning of duplicated variables).
    Index n_Z points at an appended zero row (padding).
    """
    n_Z = Sigma_base.shape[0]
    m, d = sidx.shape
    r = ridx.shape[0]
    Sp = jnp.zeros((n_Z + 1, n_Z + 1), Sigma_base.dtype).at[:n_Z, :n_Z].set(Sigma_base)
    idx = jnp.concatenate([ridx, sidx.reshape(-1)])
    S = Sp[idx][:, idx][None]                                    # (1, r + m d, r + m d)
    for b in range(m):
        C = S
        d0 = jnp.diagonal(S, axis1=1, axis2=2)
        for c in range(d):
            k = r + c
            col = C[:, :, k]                                     # (states, D)
            piv = col[:, k]
            ok = (s_on[b, c] > 0) & (piv > rtol * d0[:, k] + _TINY)
            g = jnp.where(ok[:, None], col / jnp.where(ok, piv, 1.0)[:, None], 0.0)
            C = C - g[:, :, None] * col[:, None, :]
        S = jnp.concatenate([S, sym(C)])
        keep = np.r_[0:r, r + d: S.shape[1]]                     # drop slot b's block
        S = S[:, keep][:, :, keep]
    return jax.vmap(lambda Sig: stage_value(Sig, Lam, K, fr, fcR, fon, rtol))(S)


def stage_value(Sig, Lam, K, fr, fc, fon, rtol: float = RTOL):
    """f = min over block-diagonal F of E||K e_x + F e_p||^2_Lambda for e ~ N(0, Sig): a scalar.

    Sig: (r, r) covariance whose first dx components are e_x; fr, fc, fon: (n_q,) the free
    entries F[fr, fc] (fc indexes Sig); Lam: (du, du); K: (du, dx).
    """
    dx = K.shape[1]
    LK = Lam @ K
    Hq = Lam[fr][:, fr] * (fon[:, None] * fon[None, :]) * Sig[fc][:, fc]
    bq = jnp.sum(LK[fr] * Sig[:dx, fc].T, axis=1) * fon
    f = psd_solve(Hq, -bq, rtol)
    return jnp.vdot(LK @ Sig[:dx, :dx], K) + f @ Hq @ f + 2.0 * bq @ f


def _restricted_indices(info: InfoStructure, comp, comp_on, free):
    """ridx (H, r) and the free columns as positions in R, for :func:`_stage_values_one`."""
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


def no_sharing_basis(params: Params, layout: Layout, rtol: float = RTOL):
    """What every stage problem starts from (pure): the constant tr(P_1 Sigma_1) +
    sum_h tr(P_{h+1} Sigma_{0,h}) (), the no-sharing CIB covariances of Z_h (H, n_Z, n_Z),
    and the centralized Lambda_h (H, du, du), K_h (H, du, dx)."""
    P, Lam, K = centralized_riccati(params, rtol)
    filt = cib_filter(stage_arrays(params, layout), layout, layout.base_mask, rtol=rtol)
    const = jnp.vdot(P[0], params.Sigma_1) + jnp.sum(jnp.einsum("hij,hij->h", P[1:], params.Sigma_0))
    return const, filt.Sigma[1:], Lam, K


def stage_value_tables(params: Params, layout: Layout, index, rtol: float = RTOL):
    """The constant tr(P_1 Sigma_1) + sum_h tr(P_{h+1} Sigma_{0,h}) and f: (H, 2^m).

    Pure and jittable; ``index`` = (ridx, sidx, s_on, fr, fcR, fon) from :func:`stage_index`.
    """
    const, Sigma, Lam, K = no_sharing_basis(params, layout, rtol)
    ridx, sidx, s_on, fr, fcR, fon = index
    xs = (Sigma, ridx, sidx, s_on, Lam, K, fr, fcR, fon)
    f = jax.lax.map(lambda x: _stage_values_one(*x, rtol), xs)
    return const, f


_stage_value_tables = jax.jit(stage_value_tables)
_centralized_riccati = jax.jit(centralized_riccati)


def stage_index(info: InfoStructure, tab: "DecompositionTables", Lams=None, Ks=None):
    """Index arrays for :func:`stage_value_tables` (jnp); Lams, Ks (optional, one or a
    batch of instances) let :func:`active_entries` drop exactly decoupled agents."""
    lay = info.layout
    if Lams is None:
        free = (np.asarray(lay.free_row)[1:], np.asarray(lay.free_col)[1:], np.asarray(lay.free_on)[1:])
    else:
        free = active_entries(lay, info.control_dims, Lams, Ks)
    ridx, sidx, fcR = _restricted_indices(info, tab.comp, tab.comp_on, free)
    return tuple(jnp.asarray(x) for x in (ridx, sidx, tab.comp_on, free[0], fcR, free[2]))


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
    cu = np.concatenate([[0], np.cumsum(control_dims)]).astype(int)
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


def _superset_min(V, price, m):
    """W(tau) = min over sigma >= tau of V(sigma) + price(sigma - tau), and its argmin."""
    n = V.shape[0]
    idx = jnp.arange(n, dtype=jnp.int64)
    best = idx
    W = V
    for b in range(m):
        bit = jnp.int64(1) << b
        has = (idx & bit) != 0
        up = idx | bit
        cand = W[up] + price[b]
        take = (~has) & (cand < W)
        W = jnp.where(take, cand, W)
        best = jnp.where(take, best[up], best)
    return W, best


@functools.partial(jax.jit, static_argnames=("m",))
def _dp(f, price, nxt, real, m: int):
    """Backward shortest path over the per-time states; returns (J - const, argmin table)."""
    H, n = f.shape
    idx = jnp.arange(n, dtype=jnp.int64)
    bits = (idx[:, None] >> jnp.arange(m, dtype=jnp.int64)[None, :]) & 1          # (n, m)

    def step(W_next, xs):
        f_h, price_h, nxt_h, real_h = xs
        # tau(sigma): continuing slots' bits at their positions in slots(h+1)
        shift = jnp.where(nxt_h >= 0, jnp.int64(1) << jnp.maximum(nxt_h, 0), 0)
        tau = jnp.sum(bits * shift[None, :] * real_h[None, :].astype(jnp.int64), axis=1)
        V = f_h + W_next[tau]
        W, best = _superset_min(V, price_h, m)
        return W, (W, best)

    W_end = jnp.zeros(n, f.dtype)
    W1, (W, best) = jax.lax.scan(step, W_end, (f, price, nxt, real), reverse=True)
    return W1[0], best, W


@x64
def decomposition_search(problem: Problem, *, prune: bool = False, info: Optional[InfoStructure] = None,
                         check: bool = True) -> SearchResult:
    """The exact optimal open-loop schedule by the per-time dynamic program.

    ``prune`` allows only sharing at the observation's own time (exact when prices do not
    depend on the share time, as in the problem format: docs/decomposition.md).
    """
    t0 = time.perf_counter()
    if check:
        require_conditions(problem)
    info = info or compile_structure(problem)
    tab = decomposition_tables(info, problem.alpha, prune)
    H, m = tab.real.shape
    params, layout = as_jax(problem.params), as_jax(info.layout)
    _, Lam, K = _centralized_riccati(params)
    const, f = _stage_value_tables(params, layout, stage_index(info, tab, Lam, K))
    best_rest, best, _ = _dp(f, jnp.asarray(tab.price), jnp.asarray(tab.nxt), jnp.asarray(tab.real), m)
    bits = reconstruct_schedule(info, tab, np.asarray(best))
    total = float(const + best_rest)
    control = float(_costs_from_tables(const, f, jnp.asarray(tab.contrib), jnp.asarray(bits[None], jnp.int64))[0])
    no_share = float(const + jnp.sum(f[:, 0]))
    full = np.array([(1 << len(info.slots[h])) - 1 for h in range(1, H + 1)])
    full_share = float(const + jnp.sum(f[jnp.arange(H), jnp.asarray(full)]))
    comm = float(bits @ info.layout.option_cost)
    if not all(np.isfinite(v) for v in (total, control, no_share)):
        raise ProblemError("numerical failure: a stage cost is not finite (check the problem's scaling)")
    if abs(control + comm - total) > 1e-9 * max(1.0, abs(total)):
        raise ProblemError("decomposition: internal inconsistency between the path and its schedule")
    n_sched = int(np.prod(_radix_tables(info, prune)[0], dtype=object))
    return SearchResult(best_bits=bits, best_total=control + comm, best_control=control, no_sharing_control=no_share,
                        evaluated=n_sched, method="decomposition" + (" (pruned)" if prune else ""),
                        control_costs=None, total_costs=None, seconds=time.perf_counter() - t0,
                        full_sharing_control=full_share)


def reconstruct_schedule(info: InfoStructure, tab: DecompositionTables, best) -> np.ndarray:
    """Bits of the optimal path: sigma_h = best[h-1, tau_h], tau_1 = empty (forward pass)."""
    bits = np.zeros(info.n_options, dtype=int)
    index = {(o.agent, o.label_time, o.share_time): k for k, o in enumerate(info.options)}
    tau = 0
    for h in range(1, info.horizon + 1):
        sigma = int(best[h - 1, tau])
        new = sigma & ~tau
        for b, (i, t) in enumerate(info.slots[h]):
            if new >> b & 1:
                bits[index[(i, t, h)]] = 1
        tau = 0
        for b in range(len(info.slots[h])):
            if sigma >> b & 1 and tab.nxt[h - 1, b] >= 0:
                tau |= 1 << int(tab.nxt[h - 1, b])
    return bits


@jax.jit
def _costs_from_tables(const, f, contrib, bits):
    sigma = bits @ contrib                                     # (m, H) state index per time
    H = f.shape[0]
    return const + jnp.sum(f[jnp.arange(H)[None, :], sigma], axis=1)


@x64
def decomposition_costs(problem: Problem, bits, info: Optional[InfoStructure] = None,
                        check: bool = True) -> np.ndarray:
    """Control cost of each schedule in ``bits`` (m, k) by the decomposition: (m,)."""
    if check:
        require_conditions(problem)
    info = info or compile_structure(problem)
    tab = decomposition_tables(info, problem.alpha)
    params = as_jax(problem.params)
    _, Lam, K = _centralized_riccati(params)
    const, f = _stage_value_tables(params, as_jax(info.layout), stage_index(info, tab, Lam, K))
    b = jnp.asarray(np.asarray(bits, dtype=np.int64).reshape(-1, info.n_options))
    return np.asarray(_costs_from_tables(const, f, jnp.asarray(tab.contrib), b))
