"""Every "proven" and "exact" the solver prints is true: the CI slice of the
certificate audit (tests/audit.py; the 10,000-instance run is bench/audit_certificates.py).

The truth is the NumPy reference's brute force over every schedule (tests/reference.py, no
library code), except in the last regression test, whose 2^20 schedules are summed from the
reference's per-time costs (``audit.SeparableTruth``: one-step delay makes the control cost a
sum over the times, checked against the reference's own cost of random schedules).  The
property, for every engine and every answer: lower bound <= truth <= printed cost, proven
implies the printed cost is the truth (GAP_RTOL of jcco_jax/certificate.py plus a reference
slack of 1e-11), and a frontier or envelope marked exact equals the brute force everywhere.
"""

import json

import numpy as np
import pytest

import audit as A
import jcco_jax
import reference as R
from jcco_jax import certificate as cert
from jcco_jax.search.frontier import budget_search

ALL = A.ENGINES
SCALES = tuple(s for s in A.SCALES if s != 1.0)
#: every engine but the enumerations (fewer programs to compile on the shapes past the paper's)
MOST = tuple(e for e in ALL if not e.endswith("exhaustive") and e != "closed_loop")
#: the bounded engines, stopped early and not, and the exact frontier
BOUNDED = ("solve:bounded", "bounded_search:time0", "bounded_search:gap0.5", "frontier:decomposition",
           "frontier:bounded", "frontier:bounded-time1e-3", "budget:bounded")

# (shape, kind, seed, engines, scales): every kind, every engine and every unit at least once
# (the paper's shape with every engine; the file took about 45 s, compilation included, 2026-12-23, 2-core x86_64 CPU)
SAMPLE = [
    ("paper", "plain", 0, ALL, SCALES),
    ("paper", "free", 0, ALL, (1e-13, 1e13)),
    ("paper", "zero", 0, ALL, (1e-10,)),
    ("paper", "tiny", 1, ALL, ()),
    ("paper", "huge", 1, ALL, ()),
    ("paper", "ties", 2, ALL, ()),
    ("paper", "breakpoint", 2, ALL, (1e5,)),
    ("paper", "singular", 3, ALL, ()),
    ("paper", "uniform", 3, ALL, ()),
    ("osd-n2-H3", "ties", 0, MOST, ()),
    ("osd-n2-H3", "zero", 1, BOUNDED, ()),
    ("sc3-n2-H4", "free", 0, MOST, ()),
    ("sc3-n2-H4", "singular", 1, BOUNDED, ()),
    ("tb-n2-H3", "huge", 0, MOST, ()),
    ("tb-n2-H3", "breakpoint", 1, BOUNDED, ()),
    ("osd-n2-H2-vec", "plain", 0, BOUNDED, (1e-13, 1e13)),
    ("rel-n2-H3", "tiny", 0, BOUNDED, ()),
    ("odosd-n3-H2", "ties", 0, BOUNDED, ()),
    ("tb-n3-H3", "breakpoint", 0, BOUNDED + ("bounded_search:time1e-3", "bounded_search:nodes8",
                                             "bounded_search:perspective"), ()),      # 3,456 schedules
    # found by bench/audit_certificates.py --seed 7 with every node bound 1 % too high: the
    # relaxation's floor then rises above the optimum (each proven optimum alone does not show it)
    ("tb-n3-H2", "ties", 7000077, ("solve:bounded", "bounded_search:default"), ()),
    ("rel-n3-H2-vec", "uniform", 7000212, ("solve:bounded", "bounded_search:no-perspective"), ()),
]


def _id(c):
    return f"{c[0]}-{c[1]}-seed{c[2]}" + (f"-units{len(c[4])}" if c[4] else "")


def _assert_clean(au: A.Audit):
    msg = "\n".join(str(v) for v in au.violations[:40])
    assert len(au.violations) == 0, f"{len(au.violations)} certificate violations:\n{msg}"
    assert len(au.errors) == 0, "engines failed:\n" + "\n".join(au.errors)
    # a "numerical failure" refusal prints no number; it is honest only where the numbers are hard
    assert {k for k, _ in au.refusals} <= {"singular"}, dict(au.refusals)


@pytest.mark.parametrize("case", SAMPLE, ids=_id)
def test_audit_sample(case):
    shape, kind, seed, engines, scales = case
    au = A.audit_case(A.Audit(), shape, kind, seed, engines, (1.0,) + tuple(scales))
    assert sum(au.instances.values()) >= len(engines)
    _assert_clean(au)


def test_sample_covers_every_kind_engine_and_unit():
    assert {c[1] for c in SAMPLE} == set(A.KINDS)
    assert {e for c in SAMPLE for e in c[3]} == set(A.ENGINES)
    assert {s for c in SAMPLE for s in c[4]} | {1.0} == set(A.SCALES)
    assert {A.SHAPES[c[0]].structure for c in SAMPLE} >= {"one_step_delay", "one_direction_one_step_delay",
                                                           "single_controller", "turn_based", "release"}
    assert any(max(A.SHAPES[c[0]].dys or (1,)) > 1 for c in SAMPLE)


# ----------------------------------------------------------------------------- regressions


def _paper(prices=None, scale=1.0):
    d = json.loads(A.PAPER.read_text())
    if prices is not None:
        d["communication"] = {"cost_per_element": list(prices)}
    if scale != 1.0:
        d = A.scaled_dict(d, scale)
    return A.case_from_dict(d, "paper", f"regression prices={prices} scale={scale:g}")


def _check_frontier(case, fr, engine):
    au = A.Audit()
    A._Checker(au, case, engine).frontier(engine, fr)
    A._Checker(au, case, engine).frontier_json(engine, fr)
    return au


def _piece(fr, lam):
    return [q for q in fr.envelope if q.lambda_from <= lam <= q.lambda_to][0]


def test_regression_free_communication_frontier_is_full_sharing():
    """(a) Every price 0: every schedule costs nothing to communicate, so J*(lambda) is the
    full-sharing control cost (45.7882, the centralized LQG cost) for every lambda; the
    bounded frontier gave the no-sharing line 46.4103 as proven."""
    c = _paper([0.0, 0.0])
    t = c.truth
    full = R.centralized_lqg_cost(t.ref)
    assert t.J_inf == pytest.approx(full, rel=1e-10) and t.J(0.0) == pytest.approx(full, rel=1e-10)
    fr = jcco_jax.frontier(c.problem, method="bounded", time_limit=20)
    for lam in (0.0, 0.5, 1.0, 10.0, 1e6):
        q = _piece(fr, lam)
        line = q.control_cost + lam * q.communication_cost
        assert line <= full * (1 + A.GAP_RTOL + A.REF_RTOL), \
            f"lambda {lam}: J* printed {line!r}, the truth (full sharing) {full!r}; proven {q.proven_optimal}"
        assert q.lower <= full * (1 + A.REF_RTOL), f"lambda {lam}: lower {q.lower!r} above J* = {full!r}"
    _assert_clean(_check_frontier(c, fr, "frontier:bounded"))


def test_regression_free_agent_last_piece_bound():
    """(b) Prices [0, 0.4]: agent 1 shares for free, so lim J* = 46.1617 (agent 1's
    observations shared, agent 2's not); the bounded frontier's last piece claimed the
    no-sharing 46.4103 as a proven lower bound from lambda 0.778 on."""
    c = _paper([0.0, 0.4])
    t = c.truth
    assert t.J_inf < t.no_ctrl * (1 - 1e-3)                  # free sharing is worth something
    fr = jcco_jax.frontier(c.problem, method="bounded", time_limit=20)
    last = fr.envelope[-1]
    J_at = t.J(last.lambda_eval)
    assert last.lower <= J_at * (1 + A.REF_RTOL), \
        f"last piece [{last.lambda_from}, inf): lower {last.lower!r} at lambda {last.lambda_eval}, J* = {J_at!r}"
    lower_to = getattr(last, "lower_to", None)
    if lower_to is not None:
        assert lower_to <= t.J_inf * (1 + A.REF_RTOL), f"lower_to {lower_to!r} above lim J* = {t.J_inf!r}"
    if last.proven_optimal:
        assert last.control_cost <= t.J_inf * (1 + A.GAP_RTOL + A.REF_RTOL) and last.communication_cost == 0.0, \
            f"last piece proven at {last.control_cost!r}, lim J* = {t.J_inf!r}"
    _assert_clean(_check_frontier(c, fr, "frontier:bounded"))


def test_regression_bounded_solve_in_small_units():
    """(c) Q1, Q2 and the price times 1e-13: the same answer as at scale 1 (share Y_{1,1} and
    Y_{2,2}, J = 4.6347e-12); the bounded search proved no sharing (4.6410e-12), its
    tolerances absolute."""
    c = _paper(scale=1e-13)
    truth = c.truth.opt()
    got = {}
    for method in ("exhaustive", "decomposition", "bounded"):
        sol = jcco_jax.solve(c.problem, method=method, policy=False)
        got[method] = sol
        lower = sol.search.lower_bound if sol.search.lower_bound is not None else sol.total_cost
        assert lower <= truth * (1 + A.REF_RTOL), f"{method}: lower {lower!r} above the optimum {truth!r}"
        assert sol.total_cost <= truth * (1 + A.GAP_RTOL + A.REF_RTOL), \
            f"{method}: total {sol.total_cost!r} (proven {sol.search.proven_optimal}), the optimum {truth!r}"
    assert [int(b) for b in got["bounded"].bits] == [int(b) for b in got["exhaustive"].bits] == \
        [int(b) for b in got["decomposition"].bits]
    au = A.Audit()
    for method in ("exhaustive", "decomposition", "bounded"):
        A.run_engine(au, c, f"solve:{method}")
    _assert_clean(au)


def test_regression_bounded_budget_in_small_units():
    """(d) Times 1e-10, at most one element: the optimum shares one observation (4.6364e-9);
    the bounded budget search proved the no-sharing 4.6410e-9."""
    c = _paper(scale=1e-10)
    truth = c.truth.budget(K=1)
    res = budget_search(c.problem, budget=1, method="bounded", time_limit=20)
    assert res.lower_bound <= truth * (1 + A.REF_RTOL), f"lower {res.lower_bound!r} above the optimum {truth!r}"
    if res.proven_optimal:
        assert res.best_total <= truth * (1 + A.GAP_RTOL + A.REF_RTOL), \
            f"proven {res.best_total!r}, the optimum within the budget {truth!r}"
    au = A.Audit()
    A.run_engine(au, c, "budget:bounded")
    _assert_clean(au)


E_SHAPE = A.Shape("osd-n4-H5", "one_step_delay", 4, 5, dx=2)


@pytest.mark.parametrize("seed", [0, 2, 3])
def test_regression_bounded_frontier_last_piece(seed):
    """(e) One-step delay, n = 4, H = 5, d_x = 2, prices from {0, 0.02, 0.1, 0.3}: the bounded
    frontier's pieces (its last one above all) were marked proven from their left end only,
    above the true J* inside their range.  2^20 schedules: the truth is the reference's
    per-time costs summed (audit.SeparableTruth, not the library; the library's exact
    decomposition frontier is checked against the same truth as a second witness)."""
    rng = np.random.default_rng(seed)
    d = A.with_prices(A.shape_dict(E_SHAPE, seed), rng.choice([0.0, 0.02, 0.1, 0.3], 4))
    c = A.case_from_dict(d, E_SHAPE.name, "regression-e", seed, separable=True)
    t = c.truth
    fr = jcco_jax.frontier(c.problem, method="bounded", time_limit=20)
    last = fr.envelope[-1]
    J_at = t.J(last.lambda_from)
    if last.proven_optimal:
        assert last.control_cost + last.lambda_from * last.communication_cost <= \
            J_at * (1 + A.GAP_RTOL + A.REF_RTOL) and last.control_cost <= t.J_inf * (1 + A.GAP_RTOL + A.REF_RTOL), \
            (f"last piece [{last.lambda_from}, inf) proven at {last.control_cost!r}; J* = {J_at!r} there, "
             f"lim J* = {t.J_inf!r}")
    assert last.lower <= t.J(last.lambda_eval) * (1 + A.REF_RTOL)
    au = _check_frontier(c, fr, "frontier:bounded")
    exact = jcco_jax.frontier(c.problem, method="decomposition")
    au.merge(_check_frontier(c, exact, "frontier:decomposition"))
    _assert_clean(au)


def test_the_checker_sees_planted_errors():
    """The audit's checker against answers with planted errors (a lower bound 1e-8 above the
    optimum, a false proof, a cost that is not its schedule's, a missing Pareto point in an
    exact frontier, a piece proven past its breakpoint, a last piece that ignores free
    sharing): each is seen, under its property; the true answers pass."""
    c = _paper([0.0, 0.2])
    t = c.truth

    def props(fn):
        au = A.Audit()
        fn(A._Checker(au, c, "planted"))
        return {v.prop for v in au.violations}

    res = jcco_jax.solve(c.problem, method="decomposition", policy=False).search
    opt = t.opt()
    assert props(lambda ck: ck.search("true", res, opt)) == set()
    assert "lower<=truth" in props(lambda ck: ck.search("high", res._replace(lower_bound=opt * (1 + 1e-8)), opt))
    zero = np.zeros_like(res.best_bits)
    false = res._replace(best_bits=zero, best_total=t.no_ctrl, best_control=t.no_ctrl, lower_bound=t.no_ctrl)
    assert "proven=>optimal" in props(lambda ck: ck.search("false proof", false, opt))
    assert "cost=schedule's" in props(lambda ck: ck.search("off", res._replace(best_control=res.best_control
                                                                               * (1 + 1e-7)), opt))
    fr = jcco_jax.frontier(c.problem, method="decomposition")
    assert props(lambda ck: ck.frontier("true", fr)) == set()
    assert len(fr.points) > 2 and len(fr.envelope) > 1
    missing = fr._replace(points=fr.points[:1] + fr.points[2:])
    assert "exact=>frontier" in props(lambda ck: ck.frontier("missing point", missing))
    a, b = fr.envelope[0], fr.envelope[1]
    merged = fr._replace(envelope=[a._replace(lambda_to=b.lambda_to)] + list(fr.envelope[2:]))
    assert "proven=>optimal" in props(lambda ck: ck.frontier("past its breakpoint", merged))
    last = fr.envelope[-1]
    assert t.J_inf < t.no_ctrl                              # agent 1 shares for free
    wrong = last._replace(control_cost=t.no_ctrl, communication_cost=0.0, bits=zero, lower=t.no_ctrl)
    assert {"proven=>optimal", "lower<=truth"} <= props(
        lambda ck: ck.frontier("no sharing last", fr._replace(envelope=list(fr.envelope[:-1]) + [wrong])))
    high = last._replace(lower=t.J(last.lambda_eval) * (1 + 1e-8))
    assert "lower<=truth" in props(
        lambda ck: ck.frontier("high piece", fr._replace(envelope=list(fr.envelope[:-1]) + [high])))


def test_exhaustive_search_refuses_where_its_costs_lose_the_proof_s_digits():
    """Near-singular observation noise (variances 2e-8 and 4.6e-8 of a scalar state) costs the
    covariance-form filter of the exhaustive search 7.4e-9 relative on the schedules sharing
    both time-1 observations, more than GAP_RTOL: it printed 11.5151955001 as the proven
    optimum where the reference's optimum is 11.5151955608.  It must refuse in one line (or
    answer the truth), never print the wrong proof; the decomposition answers the truth."""
    c = A.make_case("paper", "singular", 2000494)
    truth = c.truth.opt()
    try:
        sol = jcco_jax.solve(c.problem, method="exhaustive", policy=False)
    except jcco_jax.ProblemError as e:
        assert str(e).startswith("numerical failure:") and "\n" not in str(e)
    else:
        assert abs(sol.total_cost - truth) <= 1e-10 * truth, (sol.total_cost, truth)
    sol = jcco_jax.solve(c.problem, method="decomposition", policy=False)
    assert abs(sol.total_cost - truth) <= 1e-12 * truth, (sol.total_cost, truth)


def test_the_rule_is_scale_free_and_says_null_where_json_cannot():
    """jcco_jax/certificate.py against its definition (cost - lower <= 1e-9 |cost|) at costs
    from 1e-13 to 1e13, and the JSON certificate's nulls (no infinity in JSON)."""
    from jcco_jax import certificate as cert
    from jcco_jax.answers import certificate_json, dumps
    for s in (1e-13, 1e-5, 1.0, 1e5, 1e13):
        cost = 46.347 * s
        assert cert.proven(cost - 0.9e-9 * cost, cost) and not cert.proven(cost - 1.1e-9 * cost, cost)
        assert cert.relative_gap(0.5 * cost, cost) == pytest.approx(0.5, rel=1e-15)
        assert cert.prune_tolerance(cost) == pytest.approx(1e-12 * cost, rel=1e-15)
        b = certificate_json(cost * (1 - 2e-3), cost)
        assert b["proven_optimal"] is False and b["gap"] == pytest.approx(2e-3, rel=1e-9)
    assert cert.proven(0.0, 0.0) and not cert.proven(-1e-300, 0.0)
    assert not cert.proven(float("-inf"), 1.0) and not cert.proven(float("nan"), 1.0)
    for lower, value in ((float("-inf"), 1.0), (-1.0, 0.0)):
        b = certificate_json(lower, value)
        assert b["gap"] is None and b["proven_optimal"] is False
        dumps(b)                                     # valid JSON: no Infinity, no NaN


def test_the_units_and_json_checks_see_planted_errors(monkeypatch):
    """The audit's units check and its JSON checks are not vacuous: an answer in units x1e6
    whose proof status flips, whose schedule costs other than s times the first's, or whose
    bound is not s times the first's, and a JSON bound above the optimum or a JSON gap that
    is not the printed numbers' gap, are each seen under their property; the true answers
    pass."""
    import jcco_jax.answers as answers
    s = 1e6
    base = _paper([0.0, 0.2])
    d = json.loads(A.PAPER.read_text())
    d["communication"] = {"cost_per_element": [0.0, 0.2]}
    scaled = A.case_from_dict(A.scaled_dict(d, s), "paper", "planted", scale=s)

    def units(b_rows):
        au = A.Audit()
        res = jcco_jax.solve(base.problem, method="decomposition", policy=False).search
        a = [("solve", res.best_bits, res.best_total, res.lower_bound, res.proven_optimal)]
        A.check_units(au, base, scaled, "planted", a, b_rows(res))
        return {v.prop for v in au.violations}

    assert units(lambda r: [("solve", r.best_bits, r.best_total * s, None, True)]) == set()
    assert "units: same proof status" in units(lambda r: [("solve", r.best_bits, r.best_total * s, None, False)])
    other = 1 - np.asarray(jcco_jax.solve(base.problem, policy=False).bits)
    assert "units: same schedule cost" in units(lambda r: [("solve", other, r.best_total * s, None, True)])
    assert "units: bound times s" in units(lambda r: [("solve", r.best_bits, r.best_total * s,
                                                        0.99 * r.best_total * s, True)])
    res = jcco_jax.solve(base.problem, method="decomposition", policy=False).search
    opt = base.truth.opt()

    def json_props():
        au = A.Audit()
        A._Checker(au, base, "planted").bound_json("json", res, opt)
        return {v.prop for v in au.violations}

    assert json_props() == set()
    real = answers.bound_json
    monkeypatch.setattr(answers, "bound_json", lambda r, total=None: {**real(r), "lower": opt * (1 + 1e-8)})
    assert "json lower<=truth" in json_props()
    monkeypatch.setattr(answers, "bound_json", lambda r, total=None: {**real(r), "lower": 0.99 * opt, "gap": 0.5,
                                                                      "proven_optimal": False})
    assert "json gap" in json_props()


def test_units_at_the_blocked_order():
    """Cost units where the eliminations run blocked (docs/numerics.md): one-step delay,
    130 agents, H = 1 (Z_h of order 133, the Riccati's and the stage problem's solves of
    order 130, all past BLOCKED_MIN = 128), Q1, Q2 and the price times 1e-13 and 1e13
    (``audit.scaled_dict``, written and read as files).  Kept cheap (the programs at this
    order are slow to run with the suite's XLA passes off): the stage oracle's constant and
    its values of 12 slot sets (none, all, single shares, random) times s (1e-9 relative);
    the bounded search stopped at once (``time_limit=0``: the root's certified bound and
    the roots' schedules) and one that proves the optimum at its root (price 1; the setup's
    gains and the greedy, 130 stage values each, skipped by their time shares of 0): the
    same schedule, its cost, bound and reference costs times s
    (1e-9), and the same certificate status (not proven, proven).  Before psd_solve's
    blocked path scaled its matrix to unit diagonal, the Riccati gains at s = 1e13 were
    40 % off, the constant 3 % and the stage values up to a factor 5."""
    from jcco_jax._numerics import BLOCKED_MIN
    from jcco_jax.core.team import max_slots
    from jcco_jax.problem import problem_to_dict
    from jcco_jax.search.bounded import Settings, bounded_search
    from jcco_jax.search.stage import StageOracle, stage_data
    from problems import random_problem, write_and_load
    n = 130
    base = problem_to_dict(random_problem(np.random.default_rng(1), "one_step_delay", n=n, H=1, dx=3, alpha=0.2))
    rng = np.random.default_rng(2)
    sets = [0, (1 << n) - 1] + [1 << b for b in range(0, n, 29)] + [int(x) for x in rng.integers(0, 1 << 62, 5)]
    first = {}
    for s in (1.0, 1e-13, 1e13):
        p = write_and_load(A.scaled_dict(base, s))
        info = jcco_jax.compile_structure(p)
        const, data = jcco_jax._numerics.x64(stage_data)(p, info)
        assert data.Sigma.shape[-1] >= BLOCKED_MIN and data.fr.shape[-1] >= BLOCKED_MIN
        vals = StageOracle(data, max_slots(info)).values([(0, x) for x in sets])
        got = {"values": (const, vals)}
        for name, alpha, kw in (("stopped", 0.2, dict(time_limit=0.0)),     # the setup's gains and the greedy skipped:
                                ("proven", 1.0, dict(time_limit=1e6, settings=Settings(setup_share=0.0, greedy_share=0.0)))):
            q = write_and_load(A.scaled_dict(A.with_prices(base, [alpha] * n), s))
            r, st = bounded_search(q, progress=False, **kw)
            assert r.proven_optimal is (name == "proven") and r.proven_optimal == cert.proven(r.lower_bound, r.best_total)
            got[name] = (r.best_bits, r.proven_optimal, np.array([r.best_total, r.lower_bound, r.best_control,
                                                                  r.no_sharing_control, r.full_sharing_control]))
        if s == 1.0:
            first = got
            continue
        c1, v1 = first["values"]
        assert abs(got["values"][0] - s * c1) <= 1e-9 * abs(s * c1), (s, got["values"][0] / s, c1)
        np.testing.assert_allclose(got["values"][1], s * v1, rtol=1e-9, atol=0)
        for name in ("stopped", "proven"):
            (bits, proven, x), (bits1, proven1, x1) = got[name], first[name]
            assert np.array_equal(bits, bits1) and proven == proven1, (s, name)
            np.testing.assert_allclose(x, s * x1, rtol=1e-9, atol=0)
