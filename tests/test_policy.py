"""The optimal strategy: observation-form gains against Ho-Chu, exact evaluation, information sets."""

import chex
import jax
import numpy as np
import pytest

import jcco_jax
from jcco_jax import compile_structure, index_to_bits, optimal_policy
from jcco_jax.simulate import simulate_costs
from jcco_jax.schedule import _as_jax
from problems import random_problem
from reference import ho_chu, information_sets, policy_cost, shares_of

CASES = [
    dict(structure="one_step_delay", n=2, H=3, dx=2, dys=[1, 2], dus=[2, 1]),
    dict(structure="turn_based", n=3, H=4),
    dict(structure="single_controller", n=2, H=4, delay=2, dx=2, dys=[2, 1]),
    dict(structure="release", n=3, H=3),
    dict(structure="one_direction_one_step_delay", n=2, H=3, dx=2, dys=[2, 2], dus=[1, 2], singular=True),
    dict(structure="release", n=2, H=3, dx=3, dys=[2, 1], singular=True),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c['structure']}{'-singular' if c.get('singular') else ''}")
def test_policy_against_reference(rng, case):
    p = random_problem(rng, **case)
    info = compile_structure(p)
    H, dy, du = p.horizon, sum(p.obs_dims), sum(p.control_dims)
    for bits in np.asarray(index_to_bits(info, rng.choice(info.n_schedules, 4, replace=False))).astype(int):
        pol, c0 = optimal_policy(p, bits)
        ref_cost, ref_G = ho_chu(p, shares_of(info, bits))
        assert c0 == pytest.approx(ref_cost, rel=1e-8)
        # the reported strategy, evaluated exactly and independently, achieves the cost
        assert policy_cost(p, pol.G_obs) == pytest.approx(ref_cost, rel=1e-8)
        if not case.get("singular"):       # unique optimum: the gains themselves agree
            chex.assert_trees_all_close(pol.G_obs, ref_G, atol=1e-8 * max(1.0, np.abs(ref_G).max()))
        # gains only on information variables (labels from the reference's own rule)
        labels = information_sets(p.release, shares_of(info, bits), p.agents, H)
        cu = np.concatenate([[0], np.cumsum(p.control_dims)]).astype(int)
        cy = np.concatenate([[0], np.cumsum(p.obs_dims)]).astype(int)
        for (i, h), L in labels.items():
            allowed = np.zeros(H * dy, bool)
            for (j, t) in L:
                allowed[(t - 1) * dy + cy[j - 1]:(t - 1) * dy + cy[j]] = True
            rows = slice((h - 1) * du + cu[i - 1], (h - 1) * du + cu[i])
            assert np.abs(pol.G_obs[rows][:, ~allowed]).max(initial=0) < 1e-12
        assert pol.leak < 1e-12


def test_expanded_form_substitutes_to_observation_form(rng):
    """Driving the system with the expanded form (actions fed back) gives the same controls."""
    p = random_problem(rng, "turn_based", n=2, H=4, dx=2, dys=[1, 2])
    info = compile_structure(p)
    bits = np.asarray(index_to_bits(info, [info.n_schedules // 2]))[0]
    pol, _ = optimal_policy(p, bits)
    H, dy, du = p.horizon, sum(p.obs_dims), sum(p.control_dims)
    params = _as_jax(p.params)
    key = jax.random.PRNGKey(3)
    K = pol.K
    a = simulate_costs(params, K[:, :H * dy].reshape(H, du, H * dy), K[:, H * dy:].reshape(H, du, H * du), key, 64)
    b = simulate_costs(params, pol.G_obs.reshape(H, du, H * dy), np.zeros((H, du, H * du)), key, 64)
    chex.assert_trees_all_close(a, b, rtol=1e-10)


def test_policy_terms_list_information_variables(paper):
    info = compile_structure(paper)
    pol, _ = optimal_policy(paper, [0, 0, 0, 0])
    entries = jcco_jax.policy_terms(paper, [0, 0, 0, 0], pol)
    e = {(x["agent"], x["time"]): x for x in entries}
    # no sharing: agent 2 at time 2 knows Y_{1,1}, Y_{2,1}, U_{1,1}, U_{2,1} (common) and its own Y_{2,2}
    assert [(t["variable"], t["agent"], t["time"]) for t in e[(2, 2)]["expanded_form"]] == [
        ("Y", 1, 1), ("Y", 2, 1), ("U", 1, 1), ("U", 2, 1), ("Y", 2, 2)]
    assert [(t["variable"], t["agent"], t["time"]) for t in e[(1, 1)]["observation_form"]] == [("Y", 1, 1)]
    assert info.n_options == 4
