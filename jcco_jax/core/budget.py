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
           "budget_segments", "budget_shortest_path_segmented", "reconstruct_budget_schedules", "budget_dp_bytes"]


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


class _BudgetStep(NamedTuple):
    """The per-time inputs of :func:`_budget_scan`'s step (leading axis H' when scanned).

    f: (2^m,) stage values; nxt, real: (m,) of the tables; pos, weight, price: (m_a,) of
    :class:`AddableSlots`; total_weight: (m_a,) int; cap: () int per-step cap."""

    f: jax.Array
    nxt: jax.Array
    real: jax.Array
    pos: jax.Array
    weight: jax.Array
    price: jax.Array
    total_weight: jax.Array
    cap: jax.Array


def _budget_scan(W_end, f, nxt, real, add: AddableSlots, total_weight, cap, m: int, A: int):
    """The backward scan of :func:`budget_shortest_path` over the times of ``f`` (H', 2^m),
    entered at its end with W_end (2^m, E1).  Returns (W (2^m, E1) at its first time,
    code (H', 2^m, E1))."""
    n = f.shape[1]
    idx = jnp.arange(n, dtype=jnp.int64)
    bits = (idx[:, None] >> jnp.arange(m, dtype=jnp.int64)[None, :]) & 1          # (n, m)

    def step(W_next, xs):
        shift = jnp.where(xs.nxt >= 0, jnp.int64(1) << jnp.maximum(xs.nxt, 0), 0)
        tau = jnp.sum(bits * shift[None, :] * xs.real[None, :].astype(jnp.int64), axis=1)
        V = xs.f[:, None] + W_next[tau]
        return budget_transition(V, xs.pos, xs.weight, xs.price, xs.total_weight, xs.cap, A)

    xs = _BudgetStep(f=f, nxt=nxt, real=real, pos=add.pos, weight=add.weight, price=add.price,
                     total_weight=total_weight, cap=cap)
    return jax.lax.scan(step, W_end, xs, reverse=True)


def _budget_shortest_path(f, nxt, real, add: AddableSlots, total_weight, cap, m: int, E: int, A: int = 1):
    """Backward dynamic program over (slot state, elements left) for every budget at once.

    f: (H, 2^m) stage values; nxt, real: (H, m) of
    :class:`~jcco_jax.core.team.DecompositionTables`; add: :class:`AddableSlots` (jnp), whose
    ``weight`` counts against the per-step caps (zeros and A = 1: no per-step budget);
    total_weight: (H, m_a) int elements counted against the total budget (zeros and E = 0:
    no total budget); cap: (H,) int per-step caps, at most A - 1.
    Returns (W1 (E+1,): least cost - const from time 1 with at most e elements left,
    code (H, 2^m, E+1) uint8/16/32: the optimal additions for (h, tau, e), bit j = addable slot j).
    """
    W1, code = _budget_scan(jnp.zeros((f.shape[1], E + 1), f.dtype), f, nxt, real, add, total_weight, cap, m, A)
    return W1[0], code


#: Jitted (static m, E, A); vmap it over f for many instances.
budget_shortest_path = jax.jit(_budget_shortest_path, static_argnames=("m", "E", "A"))


def budget_segments(total_weight, E: int, max_segments: int = 4, min_saving: float = 0.15):
    """Static runs of the horizon for :func:`budget_shortest_path_segmented`.

    From time h on at most r_h = min(E, elements addable at times h..H) can still be spent,
    so W_h(tau, e) = W_h(tau, r_h) for e >= r_h: a run of times needs only the budget levels
    0..r of its first time.  The runs minimise sum_g L_g (E_g + 1) (the DP's work) over at
    most ``max_segments`` runs; one run (the plain DP) unless that saves ``min_saving`` of it.

    Args:
        total_weight: (..., H, m_a) int elements of each addable slot counted against the
            total budget (leading axes: several instances or components; their largest
            remaining budget is used).
        E: the DP's largest budget level.
        max_segments: at most this many runs (each is a scan of its own in the compiled
            program).
        min_saving: the least fraction of the work the runs must save.

    Returns:
        ((L_1, E_1), ..., (L_G, E_G)): run lengths in time order (sum H) and their budget
        levels (non-increasing, at most E).

    Example:
        >>> import numpy as np
        >>> budget_segments(np.ones((8, 2), int), 16, max_segments=2)
        ((4, 16), (4, 8))
    """
    tw = np.asarray(total_weight, np.int64)
    tw = tw.reshape((-1,) + tw.shape[-2:])
    H = tw.shape[1]
    rem = np.minimum(int(E), np.cumsum(tw.sum(axis=2)[:, ::-1], axis=1)[:, ::-1].max(axis=0))   # (H,)
    whole = ((H, int(E)),)
    if H < 2 or max_segments < 2:
        return whole
    INF = np.iinfo(np.int64).max // 4
    # cost[g, s]: least work of times s..H-1 in at most g runs; choice[g, s]: the first run's end
    cost = np.full((max_segments + 1, H + 1), INF, np.int64)
    choice = np.zeros((max_segments + 1, H + 1), np.int64)
    cost[:, H] = 0
    ends = np.arange(H + 1)
    for g in range(1, max_segments + 1):
        for s in range(H):
            t = ends[s + 1:]
            c = (t - s) * (rem[s] + 1) + cost[g - 1, t]
            j = int(np.argmin(c))
            cost[g, s], choice[g, s] = c[j], t[j]
    if cost[max_segments, 0] > (1.0 - min_saving) * H * (int(E) + 1):
        return whole
    out, s, g = [], 0, max_segments
    while s < H:
        t = int(choice[g, s])
        out.append((t - s, int(rem[s])))
        s, g = t, g - 1
    return tuple(out)


def _edge_pad(W, E1: int):
    """W (n, e1) extended to (n, E1) by its last column (``at most`` values stay constant)."""
    return jnp.pad(W, ((0, 0), (0, max(0, E1 - W.shape[1]))), mode="edge")


def _budget_shortest_path_segmented(f, nxt, real, add: AddableSlots, total_weight, cap, m: int, E: int,
                                    segments, A: int = 1):
    """:func:`budget_shortest_path` in runs of times with fewer budget levels (same values).

    segments: ((L_1, E_1), ...) from :func:`budget_segments` (static); run g keeps the
    levels 0..E_g of its own times, and the value entering it from the next run is extended
    by its last level (exact: no more than E_g elements can be spent from there on).

    Args:
        f: (H, 2^m) stage values.
        nxt: (H, m) int continuing-slot map of the tables.
        real: (H, m) real-slot flags.
        add: :class:`AddableSlots` (jnp); its ``weight`` counts against the per-step caps.
        total_weight: (H, m_a) int elements counted against the total budget.
        cap: (H,) int per-step caps, at most A - 1.
        m: static slot count.
        E: static largest budget level (the result has E + 1 levels).
        segments: static runs, as :func:`budget_segments` returns them.
        A: static number of per-step levels.

    Returns:
        (W1 (E+1,), codes): W1 as :func:`budget_shortest_path`'s; codes a tuple with one
        (L_g, 2^m, E_g + 1) code table per run, in time order
        (:func:`reconstruct_budget_schedules` takes the tuple).

    Example:
        >>> import jax.numpy as jnp, numpy as np
        >>> f = jnp.array([[1.0, 0.0], [1.0, 0.5]])                   # H = 2, one slot a time
        >>> add = AddableSlots(jnp.zeros((2, 1), int), jnp.zeros((2, 1)), jnp.zeros((2, 1), int))
        >>> W1, codes = budget_shortest_path_segmented(f, -jnp.ones((2, 1), int), jnp.ones((2, 1)), add,
        ...     jnp.ones((2, 1), int), jnp.zeros(2, int), m=1, E=2, segments=((1, 2), (1, 1)))
        >>> np.asarray(W1).tolist(), [c.shape for c in codes]
        ([2.0, 1.0, 0.5], [(1, 2, 3), (1, 2, 2)])
    """
    H = f.shape[0]
    n = f.shape[1]
    if sum(L for L, _ in segments) != H:
        raise ValueError(f"segments {segments} do not cover the horizon H = {H}")
    W = jnp.zeros((n, segments[-1][1] + 1), f.dtype)
    codes = []
    h1 = H
    for L, Eg in reversed(segments):
        h0 = h1 - L
        sl = lambda x: x[h0:h1]                                                       # noqa: E731
        W, code = _budget_scan(_edge_pad(W, Eg + 1), sl(f), sl(nxt), sl(real),
                               AddableSlots(sl(add.pos), sl(add.price), sl(add.weight)), sl(total_weight), sl(cap),
                               m, A)
        codes.insert(0, code)
        h1 = h0
    return _edge_pad(W, E + 1)[0], tuple(codes)


#: Jitted (static m, E, segments, A).
budget_shortest_path_segmented = jax.jit(_budget_shortest_path_segmented,
                                         static_argnames=("m", "E", "segments", "A"))


def budget_dp_bytes(H: int, m: int, E: int, A: int = 1, m_a: int = 16, segments=None) -> float:
    """Bytes the budgeted DP holds: the code table (1-4 bytes an entry) and the working set
    (``segments``, as :func:`budget_segments` returns them: the code tables of the runs)."""
    n = 2.0 ** m
    code = 1 if m_a <= 8 else 2 if m_a <= 16 else 4
    levels = H * (E + 1) if segments is None else sum(L * (Eg + 1) for L, Eg in segments)
    return code * n * levels + (8.0 * 4 + 2 * code) * n * A * (E + 1)


def reconstruct_budget_schedules(info: InfoStructure, tab: DecompositionTables, add: AddableSlots, code,
                                 total_weight, budgets, start: int = 0, out=None):
    """Bits (len(budgets), k) of the optimal paths for the starting budgets (forward pass).

    code: (H', 2^m, E+1) from :func:`budget_shortest_path` on times start+1..start+H' (the
    whole horizon by default; a component of it otherwise, entered with no continuing
    slot), or the tuple of per-run tables of :func:`budget_shortest_path_segmented` (a
    budget above a run's levels E_g is read at E_g: the same value, and no more than E_g
    elements are spent from there on); add: its :class:`AddableSlots` and total_weight
    (H, m_a) int for the whole horizon; budgets: (B,) int starting budgets (elements left
    at time start+1); out: an int array (B, k) to set the shared options' ones in (in place;
    a component's path touches only its own times' columns), or None for a new one.
    """
    runs = [np.asarray(c) for c in code] if isinstance(code, (tuple, list)) else [np.asarray(code)]
    table = [(c, j, c.shape[2] - 1) for c in runs for j in range(c.shape[0])]     # per time: (code, row, E_g)
    tw = np.asarray(total_weight)
    pos = np.asarray(add.pos)
    index = {(o.agent, o.label_time, o.share_time): k for k, o in enumerate(info.options)}
    e = np.asarray(budgets, np.int64).copy()
    B = e.shape[0]
    bits = np.zeros((B, info.n_options), dtype=int) if out is None else out
    tau = np.zeros(B, np.int64)
    for h in range(start + 1, start + len(table) + 1):
        c_run, row, E_g = table[h - 1 - start]
        e = np.minimum(e, E_g)
        c = c_run[row, tau, e].astype(np.int64)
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
