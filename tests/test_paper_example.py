"""The paper's Section VI-A example: every number it prints (the independent reference)."""

import json

import chex
import numpy as np

import jcco_jax
from conftest import ROOT
from reference import all_schedule_costs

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


# the data of the paper's Section VI-A, as printed
PAPER_DATA = dict(A=[1.25, 1.15], B=[[1.0, 0.9], [0.85, 1.1]], E=[[1.1, 0.8], [0.9, 1.2]], Sigma_0=[1.5, 2.0],
                  Sigma_obs=[[1.0, 1.5], [2.0, 0.8]], Sigma_1=2.0, Q1=[5.0, 6.0, 8.0], alpha=0.2)


def test_bundled_example_is_the_papers(paper):
    """examples/paper_example.json (always present: every paper test reads it) holds the
    paper's printed data."""
    P = paper.params
    np.testing.assert_array_equal(P.A[:, 0, 0], PAPER_DATA["A"])
    np.testing.assert_array_equal(P.B[:, 0, :], PAPER_DATA["B"])
    np.testing.assert_array_equal(P.E[:, :, 0], PAPER_DATA["E"])
    np.testing.assert_array_equal(P.Sigma_0[:, 0, 0], PAPER_DATA["Sigma_0"])
    np.testing.assert_array_equal(np.diagonal(P.Sigma_obs, axis1=1, axis2=2), PAPER_DATA["Sigma_obs"])
    assert np.count_nonzero(P.Sigma_obs - np.eye(2) * np.diagonal(P.Sigma_obs, axis1=1, axis2=2)[:, None, :]) == 0
    np.testing.assert_array_equal(P.Sigma_1, [[PAPER_DATA["Sigma_1"]]])
    np.testing.assert_array_equal(P.Q1[:, 0, 0], PAPER_DATA["Q1"])
    np.testing.assert_array_equal(P.Q2, np.broadcast_to(np.eye(2), (2, 2, 2)))
    assert tuple(paper.alpha) == (0.2, 0.2) and dict(paper.baseline) == {"structure": "one_step_delay"}


# the project's own copy of the reference problem of the format's specification (tests/data/README.md)
REFERENCE_EXAMPLE = ROOT / "tests" / "data" / "paper_example.json"
# the specification's copy, beside a checkout of the project's workspace (absent from a clone)
SPEC_EXAMPLE = ROOT.parent / "shared" / "examples" / "paper_example.json"


def test_bundled_example_is_the_reference_one(paper_dict):
    """The bundled example is the reference problem, key for key; where the specification's
    own copy is beside the checkout, the project's copy is that file byte for byte (a clone
    without it runs the same check on the project's copy: nothing is skipped)."""
    ref = REFERENCE_EXAMPLE.read_bytes()
    assert json.loads(ref) == paper_dict
    if SPEC_EXAMPLE.exists():
        assert SPEC_EXAMPLE.read_bytes() == ref


def test_ho_chu_reference_on_the_paper_example(paper):
    """The reference itself against the paper: the optimal schedule {Y_11 at 1, Y_22 at 2}
    costs c~_0 = 45.947 (45.947440 to the digits the README gives), J = 46.347; the 16 control
    costs span 45.788 (share everything) to 46.410 (share nothing), values the paper states in
    its text (the range is computed here, not printed in the paper)."""
    opts, bits, ctrl, tot = all_schedule_costs(paper)
    best = [o for b, o in zip(bits[int(np.argmin(tot))], opts) if b]
    assert best == [(1, 1, 1), (2, 2, 2)]
    assert abs(ctrl[int(np.argmin(tot))] - 45.947440) < 5e-7 and round(tot.min(), 3) == 46.347
    assert round(ctrl.min(), 3) == 45.788 and round(ctrl.max(), 3) == 46.410
    assert bits[int(np.argmin(ctrl))].all() and not bits[int(np.argmax(ctrl))].any()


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
    entries = jcco_jax.policy.policy_terms(paper, sol.bits, sol.policy, sol.info)
    assert len(entries) == 4
    for e in entries:
        key = (e["agent"], e["time"])
        for form, ref in (("expanded_form", PAPER_EXPANDED), ("observation_form", PAPER_OBSERVATION)):
            got = _as_dict(e[form])
            assert set(got) == set(ref[key]), (key, form)
            for var, g in ref[key].items():
                assert np.shape(got[var]) == (1, 1)
                assert round(got[var][0][0], 3) == g, (key, form, var, got[var])
