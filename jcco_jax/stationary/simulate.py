"""Monte Carlo of the stationary controller and schedule on the true system.

The true system is simulated from the problem's own matrices (X_{h+1} = A X + B U + W_0,
Y = E X + W), not from the layout's stage matrices; the controller keeps the CIB mean of
Z_h with its stationary gains and applies U_h = -K x_hat_h + F (Z_h - Z_hat_h), F acting on
each agent's own private slots only.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import x64
from .riccati import psd_sqrt

__all__ = ["StationaryMonteCarlo", "simulate_stationary"]


class StationaryMonteCarlo(NamedTuple):
    """Average control cost per stage over ``chains`` independent runs of ``steps`` steps
    (after ``burn_in``): mean and its standard error (across chains); per_chain (chains,)."""

    mean: float
    stderr: float
    per_chain: np.ndarray


class _TrueSystem(NamedTuple):
    """One period of the true system's arrays (time axis p), noises as square roots.

    A: (p, dx, dx), B: (p, dx, du), E: (p, dy, dx); S0h: (p, dx, dx) and Soh: (p, dy, dy)
    square roots of Sigma_0 and Sigma_obs; Q1: (p, dx, dx), Q2: (p, du, du).
    """

    A: jax.Array
    B: jax.Array
    E: jax.Array
    S0h: jax.Array
    Soh: jax.Array
    Q1: jax.Array
    Q2: jax.Array


def _run(key, arr, params: _TrueSystem, steps: int, burn_in: int, use_private: bool, common_scale: float):
    """Average control cost per stage of one chain; arr: the controller's arrays by name (per
    stage j of the schedule period L), params: the true system."""
    L = arr["T"].shape[0]
    p = params.A.shape[0]
    n_Z = arr["T"].shape[2]
    dx, dy = params.A.shape[1], params.E.shape[1]

    def step(carry, k):
        Z, Zh, key = carry
        j = k % L
        q = k % p
        key, k1, k2 = jax.random.split(key, 3)
        x = Z[:dx]
        e = Z - Zh
        U = -common_scale * arr["K"][j] @ Zh[:dx] + (arr["F"][j] @ e if use_private else 0.0)
        cost = x @ params.Q1[q] @ x + U @ params.Q2[q] @ U
        # the true system
        xn = params.A[q] @ x + params.B[q] @ U + params.S0h[q] @ jax.random.normal(k1, (dx,))
        qn = (k + 1) % p
        yn = params.E[qn] @ xn + params.Soh[qn] @ jax.random.normal(k2, (dy,))
        V = jnp.concatenate([xn, yn, Z[dx:]])[arr["perm"][j]]
        # the CIB mean (stationary gains)
        prior = arr["T"][j] @ Zh + arr["Tu"][j] @ U
        post = prior + arr["G"][j] @ (V - prior)
        Zn = V[arr["sel_idx"][j]] * arr["sel_on"][j]
        Zhn = post[arr["sel_idx"][j]] * arr["sel_on"][j]
        return (Zn, Zhn, key), cost

    Z0 = jnp.zeros(n_Z)
    _, costs = jax.lax.scan(step, (Z0, Z0, key), jnp.arange(burn_in + steps))
    return jnp.mean(costs[burn_in:])


@x64
def simulate_stationary(result, *, chains: int = 32, steps: int = 4000, burn_in: int = 400, seed: int = 0,
                        use_private: bool = True, common_scale: float = 1.0) -> StationaryMonteCarlo:
    """Monte Carlo estimate of the stationary controller's control cost per stage.

    ``use_private=False`` drops the private-innovation terms and ``common_scale`` scales the
    common gain (worse controllers, to show a test's power).  Starts at the start of a schedule period with X = 0 and a zero estimate
    (the burn-in forgets it).  Runs must start at the phase the plan starts at (1).
    """
    P = result.model.params
    arr = {k: jnp.asarray(result.arrays[k]) for k in ("T", "Tu", "G", "K", "F", "sel_idx", "sel_on", "perm")}
    params = _TrueSystem(A=jnp.asarray(P.A), B=jnp.asarray(P.B), E=jnp.asarray(P.E),
                         S0h=jnp.asarray(psd_sqrt(np.asarray(P.Sigma_0))),
                         Soh=jnp.asarray(psd_sqrt(np.asarray(P.Sigma_obs))), Q1=jnp.asarray(P.Q1), Q2=jnp.asarray(P.Q2))
    L = int(arr["T"].shape[0])
    burn_in = int(np.ceil(burn_in / L) * L)
    keys = jax.random.split(jax.random.PRNGKey(seed), chains)
    run = jax.jit(jax.vmap(lambda k: _run(k, arr, params, steps, burn_in, use_private, common_scale)))
    per = np.asarray(run(keys))
    return StationaryMonteCarlo(mean=float(per.mean()), stderr=float(per.std(ddof=1) / np.sqrt(chains)), per_chain=per)
