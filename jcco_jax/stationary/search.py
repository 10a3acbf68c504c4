"""The steady-state schedule as a minimum mean cycle over window states.

A window state of phase j is sigma, the set of slots of Z_h (observations that may still be
private at h, h of phase j) that the schedule has shared.  By dominance (share at once or
never, docs/stationary.md) a step chooses the set S of agents that share their current
observation, and sigma_{h+1} = tau_j(sigma_h) | S: tau_j keeps the shared slots the
baseline has not released yet.  Each step costs f_j(sigma_h) (the stationary stage
problem, docs/decomposition.md eq. (2)) plus the price of S, so the long-run cost per stage
of a schedule is the mean weight of the cycle it ends in, and the optimum is a minimum mean
cycle of this graph: :func:`howard` (policy iteration, exact at termination) solves it,
:func:`karp` (O(V E), for tests) checks it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..core.team import StageIndex, active_entries, restricted_indices
from .filter import PlanStatic

__all__ = ["WindowTables", "window_tables", "stage_index", "window_graph", "howard", "karp", "CycleResult",
           "MAX_WINDOW_SLOTS"]

#: Largest number of possibly-private observations at one phase.
MAX_WINDOW_SLOTS = 18


class WindowTables(NamedTuple):
    """Static data of the window states, per phase j = 0..p-1 (numpy; m = max_j |slots|).

    comp, comp_on: (p, m, d)  Z_h components of slot b (d = max d_y), 1 for real elements
    real:          (p, m)     1 for real slots
    nxt:           (p, m) int bit of slot b at the next step, -1 when the baseline releases it
    new:           (p, m)     1 for the slots observed at h (t = h), the shareable ones
    agent, age:    (p, m) int slot b is Y_{agent, h - age}
    price:         (p, m)     price of sharing slot b (alpha_i d_y^i)
    """

    comp: np.ndarray
    comp_on: np.ndarray
    real: np.ndarray
    nxt: np.ndarray
    new: np.ndarray
    agent: np.ndarray
    age: np.ndarray
    price: np.ndarray


def window_tables(static: PlanStatic, alpha, max_slots: int = MAX_WINDOW_SLOTS) -> WindowTables:
    from ..errors import ProblemError

    info, h0, L = static.info, static.h0, static.period
    dx, dys = info.state_dim, info.obs_dims
    hs = range(h0, h0 + L)
    m = max(1, max(len(info.slots[h]) for h in hs))
    if m > max_slots:
        raise ProblemError(f"stationary: {m} observations may be private at one time (limit {max_slots} "
                           f"window slots, 2^{max_slots} states per phase)")
    d = max(dys)
    shape = (L, m)
    comp = np.zeros(shape + (d,), np.int64)
    comp_on = np.zeros(shape + (d,))
    real, new, price = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    nxt, agent, age = -np.ones(shape, np.int64), np.zeros(shape, np.int64), np.zeros(shape, np.int64)
    for j, h in enumerate(hs):
        pos_next = {(i, t): b for b, (i, t) in enumerate(info.slots[h + 1])}
        off = dx
        for b, (i, t) in enumerate(info.slots[h]):
            comp[j, b, : dys[i - 1]] = off + np.arange(dys[i - 1])
            comp_on[j, b, : dys[i - 1]] = 1.0
            off += dys[i - 1]
            real[j, b] = 1.0
            nxt[j, b] = pos_next.get((i, t), -1)
            new[j, b] = float(t == h)
            agent[j, b], age[j, b] = i, h - t
            price[j, b] = alpha[i - 1] * dys[i - 1]
    return WindowTables(comp=comp, comp_on=comp_on, real=real, nxt=nxt, new=new, agent=agent, age=age, price=price)


def stage_index(static: PlanStatic, tab: WindowTables, Lam, K, control_dims):
    """Index arrays for :func:`jcco_jax.core.team.stage_values_lattice`, per phase: a
    :class:`~jcco_jax.core.team.StageIndex` with leading axis L (the plan's period) for H."""
    lay, h0, L = static.info.layout, static.h0, static.period
    cut = slice(h0 - 1, h0 + L)                       # active_entries reads free_*[j + 1]
    lay_cut = lay._replace(free_row=np.asarray(lay.free_row)[cut], free_col=np.asarray(lay.free_col)[cut],
                           free_on=np.asarray(lay.free_on)[cut])
    free = active_entries(lay_cut, control_dims, np.asarray(Lam)[None], np.asarray(K)[None])
    ridx, sidx, fcR = restricted_indices(static.info, tab.comp, tab.comp_on, free)
    return StageIndex(ridx=jnp.asarray(ridx), sidx=jnp.asarray(sidx), s_on=jnp.asarray(tab.comp_on),
                      fr=jnp.asarray(free[0]), fcR=jnp.asarray(fcR), fon=jnp.asarray(free[2]))


# ----------------------------------------------------------------------------- the graph


def window_graph(tab: WindowTables, f, prune: bool = True):
    """Successors and edge weights of the window-state graph: (succ (V, k) int, w (V, k)).

    Node id = j * 2^m + sigma.  With ``prune`` (dominance) an edge adds a subset of the next
    phase's new slots; without it any subset of the next phase's slots not already shared
    (the unrestricted open-loop schedules: a slot may be shared at any time before its
    release).  Missing edges have weight +inf; nodes with bits on padding slots are
    unreachable and have no edges.
    """
    L, m = tab.real.shape
    n = 1 << m
    f = np.asarray(f, np.float64)
    sig = np.arange(n, dtype=np.int64)
    bits = (sig[:, None] >> np.arange(m)) & 1                        # (n, m)
    succ_all, w_all = [], []
    for j in range(L):
        jn = (j + 1) % L
        shift = np.where(tab.nxt[j] >= 0, np.left_shift(1, np.maximum(tab.nxt[j], 0)), 0)
        tau = (bits * (shift * tab.real[j]).astype(np.int64)).sum(1)          # (n,)
        realmask = int(sum(1 << b for b in range(m) if tab.real[j, b]))
        valid = (sig & ~realmask) == 0
        if prune:
            cand = [b for b in range(m) if tab.new[jn, b]]
        else:
            cand = [b for b in range(m) if tab.real[jn, b]]
        k = len(cand)
        sub = np.arange(1 << k, dtype=np.int64)
        add = np.zeros(1 << k, np.int64)
        cost = np.zeros(1 << k)
        for c, b in enumerate(cand):
            on = (sub >> c) & 1
            add |= on << b
            cost += on * tab.price[jn, b]
        dst = tau[:, None] | add[None, :]                                   # (n, 2^k)
        ok = valid[:, None] & ((tau[:, None] & add[None, :]) == 0)
        w = np.where(ok, f[j][:, None] + cost[None, :], np.inf)
        succ_all.append(jn * n + dst)
        w_all.append(w)
    return np.concatenate(succ_all), np.concatenate(w_all)


class CycleResult(NamedTuple):
    """Minimum mean cycle: value, the cycle's nodes in order, and the iterations used."""

    value: float
    cycle: np.ndarray
    iterations: int


def _policy_values(nxt, wv):
    """Cycle means eta (V,) and biases x (V,) of the functional graph v -> nxt[v] (vectorised,
    pointer doubling): x(v) = wv(v) - eta(v) + x(nxt(v)), x = 0 at each cycle's smallest node."""
    V = nxt.shape[0]
    K = max(1, int(np.ceil(np.log2(max(V, 2)))) + 1)
    J = nxt.copy()
    mn = np.arange(V)
    for _ in range(K):
        mn = np.minimum(mn, mn[J])
        J = J[J]
    on = np.zeros(V, bool)
    on[J] = True
    # cycle nodes: mn over 2^K >= V steps is the smallest node of the cycle
    lab_c = np.where(on, mn, -1)
    label = lab_c[J]                                            # every node: its cycle's label
    cnt = np.bincount(label[on], minlength=V)
    tot = np.bincount(label[on], weights=wv[on], minlength=V)
    eta_lab = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.inf)
    eta = eta_lab[label]
    rep = np.arange(V) == label
    g = np.where(rep, 0.0, wv - eta)
    P = np.where(rep, np.arange(V), nxt)
    S = g.copy()
    for _ in range(K):
        S = S + S[P]
        P = P[P]
    return eta, S, label


def howard(succ, w, max_iter: int = 10_000) -> CycleResult:
    """Minimum mean cycle of a graph given as out-edge tables succ, w (V, k) (+inf = no edge),
    by Howard's policy iteration (Cochet-Terrasson et al. 1998); every node needs an edge or
    must be unreachable (its eta is then +inf and it is ignored)."""
    succ = np.asarray(succ, np.int64)
    w = np.asarray(w, np.float64)
    V = succ.shape[0]
    rows = np.arange(V)
    has = np.isfinite(w).any(1)
    pi = np.argmin(w, axis=1)
    finite = w[np.isfinite(w)]
    tol = 1e-12 * (float(np.max(np.abs(finite))) if finite.size else 0.0)      # relative: scale-free
    for it in range(1, max_iter + 1):
        nxt = succ[rows, pi]
        wv = np.where(has, w[rows, pi], 0.0)
        nxt = np.where(has, nxt, rows)
        eta, x, _ = _policy_values(nxt, wv)
        eta = np.where(has, eta, np.inf)
        with np.errstate(invalid="ignore"):
            eta_e = np.where(np.isfinite(w), eta[succ], np.inf)            # (V, k)
            dev = np.abs(eta_e - eta[:, None])
        best_eta = eta_e.min(1)
        imp1 = has & (best_eta < eta - tol)
        if imp1.any():
            val = np.where(eta_e <= best_eta[:, None] + tol, w + x[succ], np.inf)
            pi = np.where(imp1, np.argmin(val, axis=1), pi)
            continue
        with np.errstate(invalid="ignore"):
            val = np.where(np.isfinite(w) & (dev <= tol), w - eta[:, None] + x[succ], np.inf)
        cand = np.argmin(val, axis=1)
        imp2 = has & (val[rows, cand] < x - tol)
        if not imp2.any():
            break
        pi = np.where(imp2, cand, pi)
    else:
        raise RuntimeError("howard: no convergence")
    v0 = int(np.argmin(eta))
    # walk to the cycle of v0 and list it
    seen = {}
    v, k = v0, 0
    while v not in seen:
        seen[v] = k
        v = int(nxt[v])
        k += 1
    start = v
    cyc = [start]
    v = int(nxt[start])
    while v != start:
        cyc.append(v)
        v = int(nxt[v])
    cyc = np.asarray(cyc)
    value = float(np.mean(w[cyc, pi[cyc]]))
    return CycleResult(value=value, cycle=cyc, iterations=it)


def karp(succ, w) -> float:
    """Minimum cycle mean by Karp's theorem (O(V E) time, O(V^2) memory: small graphs only)."""
    succ = np.asarray(succ, np.int64)
    w = np.asarray(w, np.float64)
    V = succ.shape[0]
    src = np.repeat(np.arange(V), succ.shape[1])
    dst, ww = succ.reshape(-1), w.reshape(-1)
    ok = np.isfinite(ww)
    src, dst, ww = src[ok], dst[ok], ww[ok]
    D = np.full((V + 1, V), np.inf)
    D[0] = 0.0
    for k in range(V):
        nd = np.full(V, np.inf)
        np.minimum.at(nd, dst, D[k][src] + ww)
        D[k + 1] = nd
    with np.errstate(invalid="ignore"):
        ratio = (D[V][None, :] - D[:V]) / (V - np.arange(V))[:, None]
    ratio = np.where(np.isfinite(D[:V]), ratio, -np.inf)
    best = np.where(np.isfinite(D[V]), ratio.max(0), np.inf)
    return float(best.min())
