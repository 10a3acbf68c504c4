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
         ("single_controller", dict(n=2, H=3, delay=2)), ("turn_based", dict(n=2, H=3)),
         ("release", dict(n=2, H=3))]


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
    # collapsing histories to sigma-states gives the same optimum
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
