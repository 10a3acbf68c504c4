"""The paper's Section VI-A example: every number it prints (the independent reference)."""

import json

import chex
import numpy as np

import jcco_jax
from conftest import SHARED_EXAMPLE

# (variable, agent, time) -> gain, as printed in the paper (three decimals)
PAPER_EXPANDED = {
    (1, 1): {("Y", 1, 1): -0.410},
    (2, 1): {("Y", 1, 1): -0.219, ("Y", 2, 1): -0.292},
    (1, 2): {("Y", 1, 1): -0.038, ("Y", 2, 1): -0.019, ("U", 1, 1): -0.060, ("U", 2, 1): -0.054,
             ("Y", 1, 2): -0.196, ("Y", 2, 2): -0.200},
    (2, 2): {("Y", 1, 1): -0.079, ("Y", 2, 1): -0.038, ("U", 1, 1): -0.123, ("U", 2, 1): -0.110,
             ("Y", 2, 2): -0.410},
}
PAPER_OBSERVATION = {
    (1, 1): {("Y", 1, 1): -0.410},
    (2, 1): {("Y", 1, 1): -0.219, ("Y", 2, 1): -0.292},
    (1, 2): {("Y", 1, 1): -0.002, ("Y", 2, 1): -0.003, ("Y", 1, 2): -0.196, ("Y", 2, 2): -0.200},
    (2, 2): {("Y", 1, 1): -0.004, ("Y", 2, 1): -0.006, ("Y", 2, 2): -0.410},
}


def test_bundled_example_is_the_shared_one(paper_dict):
    if SHARED_EXAMPLE.exists():
        assert json.loads(SHARED_EXAMPLE.read_text()) == paper_dict


def test_optimal_schedule_and_costs(paper):
    sol = jcco_jax.solve(paper, keep_all=True)
    opts = sol.info.options
    shared = {(o.agent, o.label_time, o.share_time) for b, o in zip(sol.bits, opts) if b}
    assert shared == {(1, 1, 1), (2, 2, 2)}          # g^m_{1,1} = g^m_{2,2} = 1
    assert round(sol.control_cost, 3) == 45.947
    assert round(sol.total_cost, 3) == 46.347
    assert abs(sol.control_cost - 45.947440) < 5e-7    # the Ho-Chu value the README gives
    chex.assert_trees_all_close(sol.communication_cost, 0.4, atol=1e-15)
    ctrl = sol.search.control_costs
    assert sol.search.evaluated == 16 and ctrl.shape == (16,)
    assert round(float(ctrl.min()), 3) == 45.788     # share everything
    assert round(float(ctrl.max()), 3) == 46.410     # share nothing
    assert int(np.argmax(ctrl)) == 0 and int(np.argmin(ctrl)) == 15


def _as_dict(terms):
    return {(t["variable"], t["agent"], t["time"]): t["gain"] for t in terms}


def test_printed_gains_both_forms(paper):
    sol = jcco_jax.solve(paper)
    entries = jcco_jax.policy_terms(paper, sol.bits, sol.policy, sol.info)
    assert len(entries) == 4
    for e in entries:
        key = (e["agent"], e["time"])
        for form, ref in (("expanded_form", PAPER_EXPANDED), ("observation_form", PAPER_OBSERVATION)):
            got = _as_dict(e[form])
            assert set(got) == set(ref[key]), (key, form)
            for var, g in ref[key].items():
                assert np.shape(got[var]) == (1, 1)
                assert round(got[var][0][0], 3) == g, (key, form, var, got[var])
