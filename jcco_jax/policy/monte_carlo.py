"""Monte Carlo of the recursive strategy on the true system (paired sample paths)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import as_jax, x64
from ..problem import Params, Problem
from ..types import Arr, Float, Int, Shaped
from .recursion import PolicyRecursion, RecursionStage, recursion_stages, recursion_step

__all__ = ['recursion_costs', 'recursion_monte_carlo']


class _PathState(NamedTuple):
    """The carry of one Monte Carlo path (one time step to the next).

    x:     (dx,)         true state X_h
    theta: (n_Z,)        common estimate Theta_{h-1}
    u:     (du,)         control U_{h-1}
    s:     (D_s,)        slot values s_{h-1}
    hist:  (H dy + 1,)   observations so far, time-major (last entry: padding, 0)
    cost:  ()            control cost so far
    """

    x: Float[Arr, "dx"]
    theta: Float[Arr, "nZ"]
    u: Float[Arr, "du"]
    s: Float[Arr, "Ds"]
    hist: Float[Arr, "_hist"]
    cost: Float[Arr, ""]


class _PathStage(NamedTuple):
    """One stage h (0-based) of a Monte Carlo path (leading axis H when stacked): the
    system's and the recursion's arrays at h (see :class:`PolicyRecursion`).

    h: () int;  key: the stage's PRNG key;  A: (dx, dx);  B: (dx, du);  E: (dy, dx);
    Q1: (dx, dx);  Q2: (du, du);  L0, Lo: square roots of Sigma_0 (dx, dx), Sigma_obs (dy, dy);
    rec: the recursion's arrays at h (:class:`~.recursion.RecursionStage`)
    """

    h: Int[Arr, ""]
    key: Shaped[Arr, "..."]
    A: Float[Arr, "dx dx"]
    B: Float[Arr, "dx du"]
    E: Float[Arr, "dy dx"]
    Q1: Float[Arr, "dx dx"]
    Q2: Float[Arr, "du du"]
    L0: Float[Arr, "dx dx"]
    Lo: Float[Arr, "dy dy"]
    rec: RecursionStage


def _sqrt_psd(S):
    w, V = jnp.linalg.eigh(S)
    return V * jnp.sqrt(jnp.clip(w, 0.0))[..., None, :]


def recursion_costs(params: Params, rec: PolicyRecursion, key, samples: int):
    """Total control cost of ``samples`` runs of the recursion on the true system: (samples,).

    Memory O(samples (H dy + n_Z)): the observation history is kept for the slot look-ups.
    """
    A, B, E = params.A, params.B, params.E
    H, dx = A.shape[0], A.shape[-1]
    dy = E.shape[1]
    du = B.shape[-1]
    n_Z = rec.common_gain.shape[-1]
    D_s = rec.private_gain.shape[-1]
    L1, L0, Lo = _sqrt_psd(params.Sigma_1), _sqrt_psd(params.Sigma_0), _sqrt_psd(params.Sigma_obs)

    def one(k):
        k1, k0, ko = jax.random.split(k, 3)
        x = L1 @ jax.random.normal(k1, (dx,))

        def step(c: _PathState, st: _PathStage):
            ka, kb = jax.random.split(st.key)
            x = c.x
            y = st.E @ x + st.Lo @ jax.random.normal(kb, (dy,))
            hist = jax.lax.dynamic_update_slice(c.hist, y, (st.h * dy,))
            theta, u, s = recursion_step(st.rec, c.theta, c.u, c.s, y, hist, dx)
            cost = c.cost + x @ st.Q1 @ x + u @ st.Q2 @ u
            x = st.A @ x + st.B @ u + st.L0 @ jax.random.normal(ka, (dx,))
            return _PathState(x=x, theta=theta, u=u, s=s, hist=hist, cost=cost), None

        init = _PathState(x=x, theta=jnp.zeros(n_Z), u=jnp.zeros(du), s=jnp.zeros(D_s), hist=jnp.zeros(H * dy + 1),
                          cost=jnp.zeros(()))
        xs = _PathStage(h=jnp.arange(H), key=jax.random.split(jax.random.fold_in(k0, 1), H), A=A, B=B, E=E,
                        Q1=params.Q1[:H], Q2=params.Q2, L0=L0, Lo=Lo, rec=recursion_stages(rec))
        last, _ = jax.lax.scan(step, init, xs)
        return last.cost + last.x @ params.Q1[H] @ last.x

    return jax.vmap(one)(jax.random.split(key, samples))


_recursion_costs = jax.jit(recursion_costs, static_argnames=("samples",))


@x64
def recursion_monte_carlo(problem: Problem, rec: PolicyRecursion, *, samples: int = 20_000, seed: int = 0,
                          batch: int = 10_000):
    """Monte Carlo estimate (mean, standard error) of the recursion's control cost on the true system."""
    params = as_jax(problem.params)
    rec = PolicyRecursion(*(jnp.asarray(a) for a in rec))
    key = jax.random.PRNGKey(seed)
    out, done = [], 0
    while done < samples:
        key, sub = jax.random.split(key)
        out.append(np.asarray(_recursion_costs(params, rec, sub, samples=batch))[: samples - done])
        done += out[-1].shape[0]
    c = np.concatenate(out)
    return float(c.mean()), float(c.std(ddof=1) / np.sqrt(c.size))
