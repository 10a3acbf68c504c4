"""Monte Carlo of the recursive strategy on the true system (paired sample paths)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import as_jax, x64
from ..problem import Params, Problem
from .recursion import PolicyRecursion

__all__ = ['recursion_costs', 'recursion_monte_carlo']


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

        def step(carry, xs):
            x, theta, u, s, hist, cost = carry
            h, kh, A_h, B_h, E_h, Q1, Q2, L0_h, Lo_h, Ap, Bp, Ly, Ls, Eh, Fp, idx = xs
            ka, kb = jax.random.split(kh)
            y = E_h @ x + Lo_h @ jax.random.normal(kb, (dy,))
            hist = jax.lax.dynamic_update_slice(hist, y, (h * dy,))
            theta = Ap @ theta + Bp @ u + Ly @ y + Ls @ s
            s = hist[idx]
            u = Eh @ theta + Fp @ (s - theta[dx:])
            cost = cost + x @ Q1 @ x + u @ Q2 @ u
            x = A_h @ x + B_h @ u + L0_h @ jax.random.normal(ka, (dx,))
            return (x, theta, u, s, hist, cost), None

        init = (x, jnp.zeros(n_Z), jnp.zeros(du), jnp.zeros(D_s), jnp.zeros(H * dy + 1), jnp.zeros(()))
        xs = (jnp.arange(H), jax.random.split(jax.random.fold_in(k0, 1), H), A, B, E, params.Q1[:H], params.Q2,
              L0, Lo, rec.estimate_prev, rec.control_prev, rec.observation, rec.slot_prev, rec.common_gain,
              rec.private_gain, rec.slot_index)
        (xT, *_, cost), _ = jax.lax.scan(step, init, xs)
        return cost + xT @ params.Q1[H] @ xT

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
