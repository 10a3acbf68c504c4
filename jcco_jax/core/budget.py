"""The decomposition's shortest path with communication budgets (docs/frontier.md).

The states of :mod:`.dp` gain a budget dimension: W_h(tau, e) is the least cost from time h
on, entering h with the continuing shared slots tau and at most e shared elements left to
spend (e = 0..E, "at most": W is non-increasing in e).  Adding slot b at time h spends
``weight[h, b]`` elements (d_y^i) and costs ``price[h, b]`` (inf: not allowed there).  A
per-step cap K_h on the elements added at time h is handled inside the per-time transition
by a second, exact-count dimension a = elements added at h, a = 0..A-1 (A = max_h K_h + 1).

    W_h(tau, e) = min over sigma >= tau, w(sigma - tau) <= K_h, w(sigma - tau) <= e of
                  f_h(sigma) ... + price(sigma - tau) + W_{h+1}(tau_h(sigma), e - w(sigma - tau)),

with V_{H+1} = 0.  The frontier c_e = const + W_1(0, e) (price 0) is the least control cost
with at most e elements, for every e at once.  Everything here is pure and jittable, static
in the sizes (m, E, A) only, so one compilation serves every instance of a structure and
``jax.vmap`` over stacked stage tables f (S, H, 2^m) gives many instances' frontiers in one call.

Only the addable slots of each time enter the transform (:class:`AddableSlots`; with pruning,
the own-time observations: m_a <= n even where m is large), and the argmin is kept as the
code of the additions (m_a bits: uint8 for m_a <= 8).

Shapes: H horizon, m = max_h |slots(h)|, n = 2^m states, m_a addable slots per time, E + 1
budget levels, A per-step levels.  Cost: time O(H m_a 2^m (E + 1) A), memory
O(H 2^m (E + 1)) bytes x 1-2 for the code table plus O(2^m (E + 1) A) working set.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..structure import InfoStructure
from .team import DecompositionTables

__all__ = ["slot_weights", "AddableSlots", "addable_slots", "budget_transition", "budget_shortest_path",
           "budget_shortest_path_jit", "reconstruct_budget_schedules", "budget_dp_bytes"]


def slot_weights(info: InfoStructure, tab: DecompositionTables) -> np.ndarray:
    """(H, m) int: elements d_y^i of slot b at time h (0 for padding)."""
    H, m = tab.real.shape
    w = np.zeros((H, m), np.int64)
    for h in range(1, H + 1):
        for b, (i, t) in enumerate(info.slots[h]):
            w[h - 1, b] = info.obs_dims[i - 1]
    return w


class AddableSlots(NamedTuple):
    """The slots that may be added at each time, padded to m_a = max_h of their number.

    pos: (H, m_a) int bit position in slots(h) (0 for padding); price: (H, m_a) (inf for
    padding); weight: (H, m_a) int elements (0 for padding).  With pruning only the
    own-time observations are addable, so m_a <= n even where m is large (turn-based)."""

    pos: np.ndarray
    price: np.ndarray
    weight: np.ndarray


def addable_slots(tab: DecompositionTables, weight, price=None) -> AddableSlots:
    """:class:`AddableSlots` from the tables (a slot is addable where ``tab.price`` is
    finite); ``price`` (H, m) replaces the tables' prices (e.g. 0 for the frontier)."""
    price = np.asarray(tab.price if price is None else price, np.float64)
    ok = np.isfinite(np.asarray(tab.price))
    H = ok.shape[0]
    m_a = max(1, int(ok.sum(axis=1).max()))
    pos = np.zeros((H, m_a), np.int64)
    pr = np.full((H, m_a), np.inf)
    w = np.zeros((H, m_a), np.int64)
    for h in range(H):
        for j, b in enumerate(np.flatnonzero(ok[h])):
            pos[h, j], pr[h, j], w[h, j] = b, price[h, b], weight[h, b]
    return AddableSlots(pos, pr, w)


def _code_dtype(m_a: int):
    return jnp.uint8 if m_a <= 8 else jnp.uint16 if m_a <= 16 else jnp.uint32


def _shift(X, s, axis, fill, smax: int):
    """X shifted by s >= 0 (traced) along ``axis`` of static size smax + 1:
    Y[..., j, ...] = X[..., j - s, ...], ``fill`` below s (a padded copy and a dynamic slice);
    all ``fill`` when s > smax."""
    if smax == 0:
        return jnp.where(s > 0, jnp.asarray(fill, X.dtype), X)
    pad = [(0, 0)] * X.ndim
    pad[axis] = (smax, 0)
    P = jnp.pad(X, pad, constant_values=fill)
    start = [0] * X.ndim
    start[axis] = smax - jnp.minimum(s, smax)
    size = list(X.shape)
    return jnp.where(s > smax, jnp.asarray(fill, X.dtype), jax.lax.dynamic_slice(P, start, size))


def budget_transition(V, pos, weight, price, total_weight, cap, A: int):
    """One time's superset-min transform with budgets.

    V: (n, E1) value after the additions (sigma, elements left); pos: (m_a,) int bit
    positions of the addable slots; weight, total_weight: (m_a,) int elements of each for
    the per-step count and for the total budget (0 where the dimension is not used);
    price: (m_a,) (inf: padding); cap: () int per-step cap; A: static number of per-step
    levels (no per-step budget: weight = 0, A = 1).
    Returns W (n, E1) = min over additions D (addable, disjoint from tau, w(D) <= cap) of
    V(tau | D, e - total_weight(D)) + price(D), and D's code (n, E1) (bit j: addable slot j).
    """
    n, E1 = V.shape
    m_a = pos.shape[0]
    dt = _code_dtype(m_a)
    idx = jnp.arange(n, dtype=jnp.int32)
    S = jnp.full((n, A, E1), jnp.inf, V.dtype).at[:, 0, :].set(V)     # S[tau, a, e]: exactly a added
    code = jnp.zeros((n, A, E1), dt)
    for j in range(m_a):
        bit = jnp.left_shift(jnp.int32(1), pos[j].astype(jnp.int32))
        has = (idx & bit) != 0
        up = idx | bit
        cand = _shift(_shift(S[up], weight[j], 1, jnp.inf, A - 1), total_weight[j], 2, jnp.inf, E1 - 1) + price[j]
        cc = _shift(_shift(code[up], weight[j], 1, 0, A - 1), total_weight[j], 2, 0, E1 - 1) | dt(1 << j)
        take = (~has)[:, None, None] & (cand < S)
        S = jnp.where(take, cand, S)
        code = jnp.where(take, cc, code)
    S = jnp.where((jnp.arange(A) <= cap)[None, :, None], S, jnp.inf)
    a = jnp.argmin(S, axis=1)                                            # (n, E1)
    W = jnp.take_along_axis(S, a[:, None, :], axis=1)[:, 0, :]
    return W, jnp.take_along_axis(code, a[:, None, :], axis=1)[:, 0, :]


def budget_shortest_path(f, nxt, real, add: AddableSlots, total_weight, cap, m: int, E: int, A: int = 1):
    """Backward dynamic program over (slot state, elements left) for every budget at once.

    f: (H, 2^m) stage values; nxt, real: (H, m) of
    :class:`~jcco_jax.core.team.DecompositionTables`; add: :class:`AddableSlots` (jnp), whose
    ``weight`` counts against the per-step caps (zeros and A = 1: no per-step budget);
    total_weight: (H, m_a) int elements counted against the total budget (zeros and E = 0:
    no total budget); cap: (H,) int per-step caps, at most A - 1.
    Returns (W1 (E+1,): least cost - const from time 1 with at most e elements left,
    code (H, 2^m, E+1) uint8/16/32: the optimal additions for (h, tau, e), bit j = addable slot j).
    """
    H, n = f.shape
    idx = jnp.arange(n, dtype=jnp.int64)
    bits = (idx[:, None] >> jnp.arange(m, dtype=jnp.int64)[None, :]) & 1          # (n, m)

    def step(W_next, xs):
        f_h, nxt_h, real_h, pos_h, w_h, price_h, tw_h, cap_h = xs
        shift = jnp.where(nxt_h >= 0, jnp.int64(1) << jnp.maximum(nxt_h, 0), 0)
        tau = jnp.sum(bits * shift[None, :] * real_h[None, :].astype(jnp.int64), axis=1)
        V = f_h[:, None] + W_next[tau]
        return budget_transition(V, pos_h, w_h, price_h, tw_h, cap_h, A)

    W_end = jnp.zeros((n, E + 1), f.dtype)
    W1, code = jax.lax.scan(step, W_end, (f, nxt, real, add.pos, add.weight, add.price, total_weight, cap),
                            reverse=True)
    return W1[0], code


#: :func:`budget_shortest_path` jitted (static m, E, A); vmap it over f for many instances.
budget_shortest_path_jit = jax.jit(budget_shortest_path, static_argnames=("m", "E", "A"))


def budget_dp_bytes(H: int, m: int, E: int, A: int = 1, m_a: int = 16) -> float:
    """Bytes the budgeted DP holds: the code table (1-4 bytes an entry) and the working set."""
    n = 2.0 ** m
    code = 1 if m_a <= 8 else 2 if m_a <= 16 else 4
    return code * H * n * (E + 1) + (8.0 * 4 + 2 * code) * n * A * (E + 1)


def reconstruct_budget_schedules(info: InfoStructure, tab: DecompositionTables, add: AddableSlots, code,
                                 total_weight, budgets, start: int = 0):
    """Bits (len(budgets), k) of the optimal paths for the starting budgets (forward pass).

    code: (H', 2^m, E+1) from :func:`budget_shortest_path` on times start+1..start+H' (the
    whole horizon by default; a component of it otherwise, entered with no continuing
    slot); add: its :class:`AddableSlots` and total_weight (H, m_a) int for the whole
    horizon; budgets: (B,) int starting budgets (elements left at time start+1).
    """
    code = np.asarray(code)
    tw = np.asarray(total_weight)
    pos = np.asarray(add.pos)
    index = {(o.agent, o.label_time, o.share_time): k for k, o in enumerate(info.options)}
    e = np.asarray(budgets, np.int64).copy()
    B = e.shape[0]
    bits = np.zeros((B, info.n_options), dtype=int)
    tau = np.zeros(B, np.int64)
    for h in range(start + 1, start + code.shape[0] + 1):
        c = code[h - 1 - start, tau, e].astype(np.int64)
        sigma = tau.copy()
        slots = info.slots[h]
        for j in range(pos.shape[1]):
            on = (c >> j) & 1
            if on.any():
                b = int(pos[h - 1, j])
                i, t = slots[b]
                bits[on == 1, index[(i, t, h)]] = 1
                e = e - on * tw[h - 1, j]
                sigma |= on << b
        nt = np.zeros(B, np.int64)
        for b in range(len(slots)):
            if tab.nxt[h - 1, b] >= 0:
                nt |= ((sigma >> b) & 1) << int(tab.nxt[h - 1, b])
        tau = nt
    return bits
