"""Monte Carlo simulation of a strategy on the true system (jcco_jax.monte_carlo).

Every check is paired: two strategies simulated on the same noise (the noise depends only on
the seed), and the mean of the per-path difference is compared with the exact difference of
their costs (tests/reference.py: policy_cost, no library code).  A comparison passes within
4 standard errors; a bias of 6 SE is detected with probability >= 97.7 %, and each test
asserts that 6 SE is below the smallest cost difference it must tell apart.
"""

import chex
import numpy as np
import pytest

import jcco_jax
from jcco_jax import compile_structure, monte_carlo, optimal_policy
from jcco_jax.schedule import index_to_bits
from problems import random_problem
from reference import all_schedule_costs, policy_cost

BAND, DETECT = 4.0, 6.0


def _paired(p, G1, G2, samples, seed):
    a = monte_carlo(p, G_obs=G1, samples=samples, seed=seed, keep_costs=True)
    b = monte_carlo(p, G_obs=G2, samples=samples, seed=seed, keep_costs=True)
    d = a.costs - b.costs
    return a, float(d.mean()), float(d.std(ddof=1) / np.sqrt(len(d)))


def test_paper_policy_cost_by_paired_monte_carlo(paper, seed):
    """The optimal policy against the optimal policy of every other schedule (100,000 paired
    paths): each simulated difference equals the exact one, and 6 SE of the paired difference
    (about 0.013-0.03) is below the smallest control-cost difference to the optimum (0.062);
    the unpaired band (4 SE = 0.51) could not tell the 16 schedules (spread 0.62) apart."""
    sol = jcco_jax.solve(paper)
    opts, bits, ctrl, tot = all_schedule_costs(paper)
    k0 = [tuple(b) for b in bits].index(tuple(int(b) for b in sol.bits))
    must = np.sort(np.abs(ctrl - ctrl[k0]))[1]                       # 0.0623
    exact0 = policy_cost(paper, sol.policy.G_obs)
    mc = monte_carlo(paper, G_obs=sol.policy.G_obs, samples=100_000, seed=seed, keep_costs=True)
    for k in range(len(bits)):
        if k == k0:
            continue
        G = optimal_policy(paper, bits[k])[0].G_obs
        diff = mc.costs - monte_carlo(paper, G_obs=G, samples=100_000, seed=seed, keep_costs=True).costs
        d, se = diff.mean(), diff.std(ddof=1) / np.sqrt(len(diff))
        assert abs(d - (exact0 - policy_cost(paper, G))) < BAND * se, (k, d, se)
        assert DETECT * se < must, (k, se, must)
    assert abs(mc.mean - sol.control_cost) < BAND * mc.stderr          # unpaired: 4 SE = 0.51
    # the expanded form (actions fed back) simulates the same strategy: the same cost on every path
    K = monte_carlo(paper, K=sol.policy.K, samples=20_000, seed=seed, keep_costs=True)
    G = monte_carlo(paper, G_obs=sol.policy.G_obs, samples=20_000, seed=seed, keep_costs=True)
    chex.assert_trees_all_close(K.costs, G.costs, rtol=1e-9)


@pytest.mark.parametrize("case", [
    dict(structure="turn_based", n=3, H=4, dx=2, dys=[1, 2, 1], dus=[1, 1, 2]),
    dict(structure="release", n=2, H=3, dx=2, dys=[2, 1], singular=True),
])
def test_random_policies_by_paired_monte_carlo(rng, seed, case):
    """The no-sharing and the share-everything policies of random problems (100,000 paired
    paths): simulated difference = exact difference, and 6 SE is below that difference."""
    p = random_problem(rng, **case)
    info = compile_structure(p)
    pols = [optimal_policy(p, np.asarray(index_to_bits(info, [i]))[0]) for i in (0, info.n_schedules - 1)]
    exact = [policy_cost(p, pol.G_obs) for pol, _ in pols]
    for (pol, c0), e in zip(pols, exact):
        assert c0 == pytest.approx(e, rel=1e-10)                      # the reported cost is exact
    _, d, se = _paired(p, pols[0][0].G_obs, pols[1][0].G_obs, 100_000, seed)
    assert abs(d - (exact[0] - exact[1])) < BAND * se, (d, se, exact)
    assert DETECT * se < abs(exact[0] - exact[1]), (se, exact)


def test_simulator_against_exact_evaluation_of_an_arbitrary_policy(rng, seed):
    """The simulator on a non-optimal causal strategy: paired with the optimal policy, the
    simulated excess equals the exact excess, and 6 SE is below 10 % of it."""
    p = random_problem(rng, "one_step_delay", n=2, H=3, dx=2)
    H, dy, du = p.horizon, sum(p.obs_dims), sum(p.control_dims)
    G = np.tril(rng.normal(scale=0.3, size=(H * du, H * dy)))
    for h in range(H):                       # causal: U_h uses Y_{1:h}
        G[h * du:(h + 1) * du, (h + 1) * dy:] = 0
    info = compile_structure(p)
    opt = optimal_policy(p, np.zeros(info.n_options))[0].G_obs
    excess = policy_cost(p, G) - policy_cost(p, opt)
    _, d, se = _paired(p, G, opt, 100_000, seed)
    assert abs(d - excess) < BAND * se, (d, se, excess)
    assert DETECT * se < 0.1 * excess, (se, excess)
