"""Monte Carlo simulation of the computed policy on the true system."""

import numpy as np
import pytest

import jcco_jax
from jcco_jax import compile_structure, index_to_bits, monte_carlo, optimal_policy
from problems import random_problem
from reference import policy_cost


def test_paper_policy_cost_by_monte_carlo(paper):
    sol = jcco_jax.solve(paper)
    mc = monte_carlo(paper, G_obs=sol.policy.G_obs, samples=100_000, seed=11)
    assert abs(mc.mean - sol.control_cost) < 4 * mc.stderr
    mc = monte_carlo(paper, K=sol.policy.K, samples=100_000, seed=12)    # expanded form, actions fed back
    assert abs(mc.mean - sol.control_cost) < 4 * mc.stderr


@pytest.mark.parametrize("case", [
    dict(structure="turn_based", n=3, H=4, dx=2, dys=[1, 2, 1], dus=[1, 1, 2]),
    dict(structure="release", n=2, H=3, dx=2, dys=[2, 1], singular=True),
])
def test_random_policies_by_monte_carlo(rng, case):
    p = random_problem(rng, **case)
    info = compile_structure(p)
    for idx in (0, info.n_schedules - 1):
        bits = np.asarray(index_to_bits(info, [idx]))[0]
        pol, c0 = optimal_policy(p, bits)
        mc = monte_carlo(p, G_obs=pol.G_obs, samples=100_000, seed=idx)
        assert abs(mc.mean - c0) < 4 * mc.stderr, (mc, c0)


def test_simulator_against_exact_evaluation_of_an_arbitrary_policy(rng):
    """The simulator itself is checked on a non-optimal causal strategy evaluated exactly."""
    p = random_problem(rng, "one_step_delay", n=2, H=3, dx=2)
    H, dy, du = p.horizon, sum(p.obs_dims), sum(p.control_dims)
    G = np.tril(rng.normal(scale=0.3, size=(H * du, H * dy)))
    for h in range(H):                       # causal: U_h uses Y_{1:h}
        G[h * du:(h + 1) * du, (h + 1) * dy:] = 0
    exact = policy_cost(p, G)
    mc = monte_carlo(p, G_obs=G, samples=100_000, seed=5)
    assert abs(mc.mean - exact) < 4 * mc.stderr
