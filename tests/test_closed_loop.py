"""Closed-loop communication: Algorithm 1 on the message-history tree against the open-loop
optimum (decomposition and exhaustive), and Monte Carlo of closed-loop rules on the true system."""

import json

import numpy as np
import pytest

import jcco_jax
from jcco_jax.cli import main
from jcco_jax.closed_loop import closed_loop_solve, simulate_closed_loop
from problems import random_problem

CASES = [("one_step_delay", dict(n=2, H=3)), ("one_direction_one_step_delay", dict(n=2, H=3)),
         ("single_controller", dict(n=2, H=3, delay=2)), ("turn_based", dict(n=2, H=3))]


@pytest.mark.parametrize("structure,kw", CASES, ids=[c[0] for c in CASES])
def test_algorithm1_equals_open_loop_optimum(structure, kw):
    p = random_problem(np.random.default_rng(11), structure, alpha=0.05, **kw)
    r = closed_loop_solve(p)
    ex = jcco_jax.exhaustive_search(p)
    assert not r.depends_on_common_information and r.quadratic_deviation <= 1e-12
    assert r.method == "message-history tree" and r.histories >= jcco_jax.compile_structure(p).horizon
    assert r.total_cost == pytest.approx(ex.best_total, rel=1e-10)        # never above, here equal
    assert r.total_cost == pytest.approx(r.open_loop_total, rel=1e-10)
    info = jcco_jax.compile_structure(p)
    assert info.is_valid_bits(r.bits)
    tot = jcco_jax.schedule_costs(p, r.bits[None])[0] + r.bits @ info.layout.option_cost
    assert tot == pytest.approx(r.total_cost, rel=1e-10)
    if structure == "single_controller":   # collapsing histories to sigma-states gives the same optimum
        c = closed_loop_solve(p, max_histories=0)
        assert c.method == "sigma-state dynamic program" and c.total_cost == pytest.approx(r.total_cost, rel=1e-10)


def test_monte_carlo_of_rules(paper):
    """Simulated on the true system: the optimal rule attains the certified optimum, and
    hand-written rules that react to the common estimate do not beat it."""
    r = closed_loop_solve(paper)
    info = jcco_jax.compile_structure(paper)
    n = 40_000
    opt = simulate_closed_loop(paper, lambda h, xm, hist: r.rule.get((h, hist), ()), samples=n, seed=1)
    assert abs(opt.mean - r.total_cost) < 4 * opt.stderr
    assert opt.communication == pytest.approx(0.4)

    def threshold(c):
        def rule(h, xm, hist):
            shared = {(info.options[o].agent, info.options[o].label_time) for o in hist}
            if abs(xm[0]) <= c:
                return ()
            return tuple(o for o, op in enumerate(info.options)
                         if op.share_time == h and (op.agent, op.label_time) not in shared)
        return rule

    for rule in (threshold(0.2), threshold(0.05), lambda h, xm, hist: ()):
        mc = simulate_closed_loop(paper, rule, samples=n, seed=2)
        assert mc.mean > r.total_cost - 4 * mc.stderr
    none = simulate_closed_loop(paper, lambda h, xm, hist: (), samples=n, seed=3)
    exact_none = jcco_jax.schedule_costs(paper, np.zeros((1, 4)))[0]
    assert abs(none.mean - exact_none) < 4 * none.stderr


def test_rule_errors(paper):
    with pytest.raises(jcco_jax.ProblemError, match="rule: option"):
        simulate_closed_loop(paper, lambda h, xm, hist: (0,), samples=10)     # option 0 shares at time 1 only


def test_cli_closed_loop(capsys, paper_path):
    assert main(["solve", str(paper_path), "--json", "--closed-loop"]) == 0
    ans = json.loads(capsys.readouterr().out)
    cl = ans["closed_loop"]
    assert cl["depends_on_common_information"] is False
    assert cl["total_cost"] == pytest.approx(ans["optimal"]["total_cost"], rel=1e-10)
    first = [e for e in cl["rule"] if e["time"] == 1 and e["history"] == []][0]
    assert first["share"] == [{"agent": 1, "label_time": 1, "share_time": 1}]
    assert main(["solve", str(paper_path), "--closed-loop"]) == 0
    assert "does not depend on the common information" in capsys.readouterr().out


def test_value_functions_match_monte_carlo(paper):
    """Algorithm 1's values (constant part of V_{h^-} + cost so far) of every history of the first
    two times, against Monte Carlo of "follow this history, then the optimal rule"."""
    r = closed_loop_solve(paper)
    info = jcco_jax.compile_structure(paper)
    branches = [(k, v) for k, v in r.branch_values.items() if k[0] <= 2]
    assert len(branches) == 1 + 4          # the root and the 4 message choices at time 1
    for (h, hist), value in branches:
        def rule(t, xm, past, hist=hist):
            if t < h:
                return tuple(o for o in hist if info.options[o].share_time == t)
            return r.rule[(t, past)]
        mc = simulate_closed_loop(paper, rule, samples=20_000, seed=h + len(hist))
        assert abs(mc.mean - value) < 4 * mc.stderr, (hist, mc, value)
    assert min(v for (h, _), v in branches if h == 2) == pytest.approx(r.total_cost, rel=1e-12)


def test_two_phase_covariances_match_dense_conditioning():
    """Sigma_{h^-}, Sigma_{h^+} of message histories against dense joint-Gaussian conditioning."""
    from jcco_jax.closed_loop import two_phase_covariances
    from reference import dense_belief_covariance

    p = random_problem(np.random.default_rng(5), "single_controller", n=2, H=3, delay=2, dx=2, dys=[1, 2])
    info = jcco_jax.compile_structure(p)
    bits = np.asarray(jcco_jax.index_to_bits(info, np.arange(info.n_schedules)))
    minus, plus = two_phase_covariances(p, bits)
    assert minus.shape == plus.shape == (len(bits), p.horizon, info.n_Z, info.n_Z)
    for b, Sm, Sp in zip(bits, minus, plus):
        shares = {(o.agent, o.label_time): o.share_time for x, o in zip(b, info.options) if x}
        for h in range(1, p.horizon + 1):
            base = {(i, t) for i in range(1, p.agents + 1) for t in range(1, h + 1)
                    if p.release[i - 1][t - 1] is not None and p.release[i - 1][t - 1] <= h}
            for S, last in ((Sm, h - 1), (Sp, h)):
                common = base | {lab for lab, s in shares.items() if s <= last}
                ref = dense_belief_covariance(p, info.slots[h], common, h)
                m = ref.shape[0]
                np.testing.assert_allclose(S[h - 1][:m, :m], ref, atol=1e-9 * max(1.0, np.abs(ref).max()))
        # sharing can only shrink the covariance: Sigma^+ <= Sigma^-
        assert np.all(np.linalg.eigvalsh(Sm - Sp) > -1e-9)
