"""Monte Carlo simulation of a linear control strategy on the true system.

The strategy is U_h = Gy[h] @ Y_{1:H} + Gu[h] @ U_{1:H} with causal gains (an observation
form has Gu = 0; the expanded form uses past common actions).  One jitted scan over time,
vmapped over independent samples of X_1 and all noises.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .programs import entry
from ._numerics import as_jax, x64
from .problem import Params, Problem

__all__ = ["MonteCarlo", "simulate_costs", "monte_carlo"]


class MonteCarlo(NamedTuple):
    """mean, standard error and number of samples of the simulated total control cost."""

    mean: float
    stderr: float
    samples: int
    costs: Optional[np.ndarray] = None     # per-sample costs (with keep_costs=True)


def _sqrt_psd(S):
    """A square root L (L L' = S) of PSD matrices (..., n, n) that works for singular S."""
    w, V = jnp.linalg.eigh(S)
    return V * jnp.sqrt(jnp.clip(w, 0.0))[..., None, :]


class _SimStep(NamedTuple):
    """The per-time inputs of one path's scan (leading axis H when scanned).

    h: () int the time index (0-based); A: (dx, dx), B: (dx, du), E: (dy, dx), Q1: (dx, dx),
    Q2: (du, du) the system and costs of time h; w0: (dx,), wo: (dy,) the path's process and
    observation noises; Gy: (du, H dy), Gu: (du, H du) the strategy's gains of time h.
    """

    h: jax.Array
    A: jax.Array
    B: jax.Array
    E: jax.Array
    Q1: jax.Array
    Q2: jax.Array
    w0: jax.Array
    wo: jax.Array
    Gy: jax.Array
    Gu: jax.Array


def simulate_costs(params: Params, Gy, Gu, key, samples: int):
    """Total control cost of ``samples`` independent runs: (samples,).

    Gy: (H, du, H dy), Gu: (H, du, H du) causal gains (row block h uses only past actions).
    """
    A, B, E = params.A, params.B, params.E
    H, dx = A.shape[0], A.shape[-1]
    dy, du = E.shape[1], B.shape[-1]
    L1, L0, Lo = _sqrt_psd(params.Sigma_1), _sqrt_psd(params.Sigma_0), _sqrt_psd(params.Sigma_obs)

    def one(k):
        k1, k0, ko = jax.random.split(k, 3)
        x = L1 @ jax.random.normal(k1, (dx,))
        w0 = jnp.einsum("hij,hj->hi", L0, jax.random.normal(k0, (H, dx)))
        wo = jnp.einsum("hij,hj->hi", Lo, jax.random.normal(ko, (H, dy)))

        def step(carry, xs):
            x, yh, uh, cost = carry
            y = xs.E @ x + xs.wo
            yh = jax.lax.dynamic_update_slice(yh, y, (xs.h * dy,))
            u = xs.Gy @ yh + xs.Gu @ uh
            uh = jax.lax.dynamic_update_slice(uh, u, (xs.h * du,))
            cost = cost + x @ xs.Q1 @ x + u @ xs.Q2 @ u
            return (xs.A @ x + xs.B @ u + xs.w0, yh, uh, cost), None

        init = (x, jnp.zeros(H * dy), jnp.zeros(H * du), jnp.zeros(()))
        xs = _SimStep(h=jnp.arange(H), A=A, B=B, E=E, Q1=params.Q1[:H], Q2=params.Q2, w0=w0, wo=wo, Gy=Gy, Gu=Gu)
        (xT, _, _, cost), _ = jax.lax.scan(step, init, xs)
        return cost + xT @ params.Q1[H] @ xT

    return jax.vmap(one)(jax.random.split(key, samples))


_simulate = jax.jit(simulate_costs, static_argnames=("samples",))


@entry
@x64
def monte_carlo(problem: Problem, G_obs=None, K=None, *, samples: int = 100_000, seed: int = 0,
                batch: int = 50_000, keep_costs: bool = False) -> MonteCarlo:
    """Monte Carlo estimate of a strategy's control cost.

    Give either ``G_obs`` (H du, H dy) (observation form) or ``K`` (H du, H dy + H du)
    (expanded form, as :class:`jcco_jax.policy.Policy` holds them).  The noise depends only on
    ``seed``, ``samples`` and ``batch``, not on the strategy: two strategies simulated with the
    same ones see the same paths (paired samples; ``keep_costs`` returns the per-sample costs).

    Args:
        problem: a validated problem (the true system simulated).
        G_obs: the observation form of a linear strategy, or None.
        K: the expanded form, or None.
        samples: the number of paths.
        seed: the noise seed.
        batch: paths per compiled batch (memory).
        keep_costs: also return every path's cost.

    Returns:
        :class:`MonteCarlo` (``mean``, ``stderr``, ``samples``, ``costs``).

    Example:
        >>> import jcco_jax
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> sol = jcco_jax.solve(p)
        >>> mc = jcco_jax.monte_carlo(p, G_obs=sol.policy.G_obs, samples=20_000)
        >>> bool(abs(mc.mean - sol.control_cost) < 4 * mc.stderr)
        True
    """
    H = problem.horizon
    dy, du = sum(problem.obs_dims), sum(problem.control_dims)
    if K is not None:
        K = np.asarray(K)
        Gy, Gu = K[:, : H * dy], K[:, H * dy:]
    else:
        Gy, Gu = np.asarray(G_obs), np.zeros((H * du, H * du))
    Gy = jnp.asarray(Gy.reshape(H, du, H * dy))
    Gu = jnp.asarray(Gu.reshape(H, du, H * du))
    params = as_jax(problem.params)
    key = jax.random.PRNGKey(seed)
    costs = []
    done = 0
    while done < samples:
        m = min(batch, samples - done)
        key, sub = jax.random.split(key)
        costs.append(np.asarray(_simulate(params, Gy, Gu, sub, samples=batch))[:m])
        done += m
    c = np.concatenate(costs)
    return MonteCarlo(mean=float(c.mean()), stderr=float(c.std(ddof=1) / np.sqrt(len(c))), samples=len(c),
                      costs=c if keep_costs else None)
