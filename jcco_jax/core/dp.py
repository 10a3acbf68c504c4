"""The shortest path over per-time slot states (the decomposition's dynamic program).

States sigma_h are bit sets over slots(h); a slot once shared stays shared until the
baseline releases it; adding slot b at time h costs price[h, b].
"""

from __future__ import annotations

import functools
from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np

from ..structure import InfoStructure
from .team import DecompositionTables
from ..types import Arr, Float, Int

__all__ = ["shortest_path", "reconstruct_schedule", "costs_from_tables"]


def _superset_min(V, price, m):
    """W(tau) = min over sigma >= tau of V(sigma) + price(sigma - tau), and its argmin.

    Level b pairs each state without bit b (``lo``) with the same state plus bit b (``hi``)
    by a reshape to (2^(m-b-1), 2, 2^b): no gather, which XLA's CPU backend runs slowly
    (with a gather per level: 16 ms per time at m = 15, now 0.4 ms; docs/performance.md)."""
    n = V.shape[0]
    W, best = V, jnp.arange(n, dtype=jnp.int64)
    for b in range(m):
        Wr, Br = W.reshape(n >> (b + 1), 2, 1 << b), best.reshape(n >> (b + 1), 2, 1 << b)
        cand = Wr[:, 1] + price[b]
        take = cand < Wr[:, 0]
        W = jnp.stack([jnp.where(take, cand, Wr[:, 0]), Wr[:, 1]], axis=1).reshape(n)
        best = jnp.stack([jnp.where(take, Br[:, 1], Br[:, 0]), Br[:, 1]], axis=1).reshape(n)
    return W, best



@functools.partial(jax.jit, static_argnames=("m",))
def shortest_path(f: Float[Arr, "H S"], price: Float[Arr, "H m"], nxt: Int[Arr, "H m"], real: Float[Arr, "H m"],
                  m: int) -> Tuple[Float[Arr, ""], Int[Arr, "H S"], Float[Arr, "H S"]]:
    """Backward shortest path over the per-time slot states.

    Args:
        f: stage costs f_h(sigma) for every state sigma (a bit set over slots(h)).
        price: the price of adding slot b at time h (inf: not allowed).
        nxt: the bit of slot b in slots(h+1), -1 when the baseline releases it.
        real: 1 for real slots, 0 for padding.
        m: the number of slot bits (static).

    Returns:
        (the optimal cost-to-go from the empty state at time 1 (J - const), the argmin table
        best[h, tau] = optimal sigma_h given the inherited state tau, the cost-to-go W[h, tau]).
    """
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
def costs_from_tables(const: Float[Arr, ""], f: Float[Arr, "H S"], contrib: Int[Arr, "k H"],
                      bits: Int[Arr, "batch k"]) -> Float[Arr, "batch"]:
    """Control costs of schedules from the stage tables: const (), f (H, 2^m), contrib (k, H), bits (s, k) -> (s,).

    The state indices come from a float64 product, because BLAS has kernels for it and none
    for int64, and a wide batch of schedules is one large matrix product (measured:
    docs/performance.md).  Exact, as every term is 0 or a power of two below 2^m and every
    sum is below 2^m, far below 2^53 wherever the tables f (H, 2^m) fit in memory."""
    f64 = jnp.float64
    sigma = (jnp.asarray(bits, f64) @ jnp.asarray(contrib, f64)).astype(jnp.int64)   # (s, H) state per time
    H = f.shape[0]
    return const + jnp.sum(f[jnp.arange(H)[None, :], sigma], axis=1)


