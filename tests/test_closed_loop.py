"""Closed-loop communication (Section V, Algorithm 1; docs/closed_loop.md).

The certification is the independent oracle of tests/reference.py (NumPy, no library code):
closed-loop rules that react to the common estimate, evaluated on the true system with paired
samples (common random numbers and a zero-mean control variate), against the open-loop
optimum of the Ho-Chu reference.  The library's Algorithm 1, its closed-loop simulator, its
two-phase beliefs and its value functions are then checked against that oracle, exactly
where an exact evaluation exists, and the library's simulator runs a paired Monte Carlo of
deviating rules of its own (detection power asserted: 6 SE below the excess it must see).
That the quadratic part R_h of the value functions does not depend on the message history is
a structural fact of the recursion (R_h never reads the filter), asserted as such and not as
evidence for the theorem.
"""

import json

import chex
import numpy as np
import pytest

import jcco_jax
import reference as R
from jcco_jax.cli import main
from jcco_jax.closed_loop import closed_loop_solve, simulate_closed_loop
from problems import random_problem

# A Monte Carlo comparison passes within 4 standard errors; a difference of 6 SE is detected
# with probability >= 97.7 % (one-sided normal tail at 2 SE).  "Detectable" below means 6 SE.
BAND, DETECT = 4.0, 6.0
PAPER_PATHS = 200_000
RANDOM_PATHS = 150_000

CASES = [("one_step_delay", dict(n=2, H=3)), ("one_direction_one_step_delay", dict(n=2, H=3)),
         ("single_controller", dict(n=2, H=3, delay=2)), ("single_controller", dict(n=2, H=4, delay=3)),
         ("turn_based", dict(n=2, H=3))]


def _id(c):
    return f"{c[0]}-H{c[1]['H']}" + (f"-d{c[1]['delay']}" if "delay" in c[1] else "")


class Table:
    """The reference's exact open-loop table of a problem: every schedule's total cost."""

    def __init__(self, problem):
        self.options, bits, self.control, self.total = R.all_schedule_costs(problem)
        self.sets = [frozenset(o for b, o in zip(row, self.options) if b) for row in bits]
        self.cost = dict(zip(self.sets, self.total))
        self.best = self.sets[int(np.argmin(self.total))]
        self.optimum = float(self.total.min())
        self.gap = float(np.sort(self.total)[1] - self.optimum)     # best vs second-best schedule

    def continuation(self, history, h):
        """The cheapest schedule that agrees with ``history`` (options of times < h) before h."""
        past = frozenset(history)
        ok = [s for s in self.sets if {o for o in s if o[2] < h} == past]
        return min(ok, key=self.cost.get)


def _paths(problem, n, seed):
    """n samples of the primitive randomness xi = [X_1, W_0, W_obs] (the reference's layout)."""
    L = R.primitive_sqrt(problem)
    return np.random.default_rng(seed).standard_normal((n, L.shape[0])) @ L.T


def _noise(problem, xi):
    """The same samples as (X_1, W_0, W_obs) for the library's simulator."""
    H, dx, dy = problem.horizon, problem.state_dim, sum(problem.obs_dims)
    s = len(xi)
    return xi[:, :dx], xi[:, dx:dx + H * dx].reshape(s, H, dx), xi[:, dx + H * dx:].reshape(s, H, dy)


def optimal_rule(table):
    return lambda h, x, hs: ([[o for o in table.continuation(hs, h) if o[2] == h]], 0)


def threshold_rule(table, at, c, low, high, *, prefix=None, signed=False):
    """Share ``prefix``'s options before ``at``; at ``at`` share ``low`` when z <= c and ``high``
    otherwise (z = |xhat_1|, or xhat_1 when signed: xhat = E[X_at | C_{at^-}]); afterwards the
    best open-loop continuation of the history."""
    def rule(h, x, hs):
        if h < at:
            src = table.best if prefix is None else prefix
            return [[o for o in src if o[2] == h]], 0
        if h == at:
            z = x[:, 0] if signed else np.abs(x[:, 0])
            return [list(low), list(high)], (z > c).astype(int)
        return [[o for o in table.continuation(hs, h) if o[2] == h]], 0
    return rule


def _paired(problem, table, rules, xi):
    """Paired differences of the rules against the open-loop optimum on common random numbers.

    y = control + communication - martingale has the mean of the total cost (the martingale is
    the zero-mean term 2 W_{0,h}' P_{h+1}(A X_h + B U_h)); returns, per rule, the mean excess
    D, its standard error, the excess the open-loop costs of the realised histories predict
    (mean over paths of J(history) - J*), D minus that prediction with its standard error, and
    the fraction of paths whose history is not the optimal one."""
    def y(o):
        return o.control + o.communication - o.martingale

    base = R.closed_loop_costs(problem, optimal_rule(table), xi)
    y0 = y(base)
    out = []
    for rule in rules:
        o = R.closed_loop_costs(problem, rule, xi)
        d = y(o) - y0
        j = np.array([table.cost[frozenset(hs)] for hs in o.histories])[o.history] - table.optimum
        se = lambda v: float(v.std(ddof=1) / np.sqrt(len(v)))  # noqa: E731
        opt = frozenset(table.best)
        dev = float(np.mean(np.array([frozenset(hs) != opt for hs in o.histories])[o.history]))
        out.append((float(d.mean()), se(d), float(j.mean()), float((d - j).mean()), se(d - j), dev))
    return y0, out


@pytest.fixture(scope="module")
def paper_table(paper):
    return Table(paper)


def _random_case():
    # seed 1, alpha = 0.05: the optimum shares Y_{2,1} at 1 and Y_{2,2} at 2; best and second
    # best schedule differ by 0.041; Y_{1,t} is common at t, so the rule at time 1 sees data
    return random_problem(np.random.default_rng(1), "single_controller", n=2, H=3, delay=2, alpha=0.05)


def test_oracle_is_exact_on_open_loop_rules(paper, paper_table):
    """The oracle's controls (team-optimal given the realised history) are checked where its
    cost is exact: for a rule that ignores the data, every schedule's cost equals the Ho-Chu
    optimum of that schedule (two derivations in the reference: step-1 controls and the QP)."""
    for p, table in ((paper, paper_table), (_random_case(), None)):
        table = table or Table(p)
        got = np.array([R.exact_schedule_cost(p, s) for s in table.sets])
        chex.assert_trees_all_close(got, table.control, rtol=1e-12)
    assert paper_table.optimum == pytest.approx(46.347440254, abs=1e-8)    # J* = 45.947440 + 0.4
    assert paper_table.gap == pytest.approx(0.016082, abs=1e-6)            # {Y11, Y22} vs {Y11}


def _paper_rules(table, q):
    """Closed-loop rules of the paper example: C_{1^-} is empty (one-step delay), so the first
    message is a constant M_1; at time 2 the rule switches on the common estimate E[X_2 | C_{2^-}]."""
    t2 = [(1, 2, 2), (2, 2, 2)]
    msgs = [(), (t2[0],), (t2[1],), tuple(t2)]
    rules = []
    best2 = tuple(o for o in table.best if o[2] == 2)
    for other in msgs:                            # after the optimal M_1: switch to/from the best M_2
        if other == best2:
            continue
        for c in q:
            rules.append((f"M2=best if |x|<={c:.3f} else {other}",
                          threshold_rule(table, 2, c, best2, other)))
        rules.append((f"M2={other} if |x|<={q[1]:.3f} else best", threshold_rule(table, 2, q[1], other, best2)))
        rules.append((f"M2=best if x<=0 else {other}", threshold_rule(table, 2, 0.0, best2, other, signed=True)))
    for m1 in ([(1, 1, 1), (2, 1, 1)],):                    # another first message
        cont = tuple(o for o in table.continuation(m1, 2) if o[2] == 2)
        other = () if cont else (t2[1],)
        rules.append((f"M1={m1}, M2=best if |x|<={q[1]:.3f} else {other}",
                      threshold_rule(table, 2, q[1], cont, other, prefix=m1)))
    return rules


def test_no_closed_loop_rule_beats_the_open_loop_optimum(paper, paper_table, seed):
    """Paired Monte Carlo (200,000 common paths) of 16 rules that react to the common estimate:
    none beats the open-loop optimum J*, each one's excess equals the mean open-loop excess of
    the histories it produces (so reacting to the data gains nothing), and the detectable
    difference (6 SE of the paired excess) is below the best/second-best gap (0.0161)."""
    table = paper_table
    xi = _paths(paper, PAPER_PATHS, seed)
    seen = []
    xs = []

    def record(h, x, hs):
        if h == 2:
            xs.append(np.abs(x[:, 0]))
        return optimal_rule(table)(h, x, hs)

    R.closed_loop_costs(paper, record, xi[:4000])
    q = tuple(np.quantile(np.concatenate(xs), [0.1, 0.5, 0.9]))
    rules = _paper_rules(table, q)
    y0, res = _paired(paper, table, [r for _, r in rules], xi)
    se0 = y0.std(ddof=1) / np.sqrt(len(y0))
    assert abs(y0.mean() - table.optimum) < BAND * se0            # the oracle attains J* (SE 0.08)
    for (name, _), (d, se, pred, resid, se_r, _) in zip(rules, res):
        seen.append((name, d, se, pred))
        assert d >= -BAND * se, (name, d, se)                    # never better than the optimum
        assert abs(resid) <= BAND * se_r, (name, d, pred, se_r)  # no gain from the data
        assert DETECT * max(se, se_r) < table.gap, (name, se, se_r)
    print("\n".join(f"{n:45s} D={d:.5f} SE={se:.5f} open-loop excess={pr:.5f}" for n, d, se, pr in seen))
    # detection: every rule whose open-loop excess is above the detectable 6 SE is seen as worse
    # (>= 4 SE), and among them are rules worse than J* by less than the gap (e.g. the one that
    # drops the best M_2 when |xhat| is above its median: excess 0.5 x gap)
    above = [(name, d, se, pred) for (name, d, se, pred) in seen if pred > DETECT * se]
    assert all(d > BAND * se for (name, d, se, pred) in above), above
    assert any(pred < 0.75 * table.gap for (name, d, se, pred) in above), seen


def test_no_closed_loop_rule_beats_the_optimum_random_single_controller(seed):
    """The same on a random single-controller problem, where the rule at time 1 already sees
    data (Y_{1,1} is common at 1): thresholds at times 1 and 2 (150,000 paired paths)."""
    p = _random_case()
    table = Table(p)
    xi = _paths(p, RANDOM_PATHS, seed)
    m1 = tuple(o for o in table.best if o[2] == 1)
    alt1 = [(), ((2, 1, 1),)][m1 == ()]
    xs = {1: [], 2: []}

    def record(h, x, hs):
        xs[h].append(x[:, 0]) if h in xs else None
        return optimal_rule(table)(h, x, hs)

    R.closed_loop_costs(p, record, xi[:4000])
    x1, x2 = np.concatenate(xs[1]), np.concatenate(xs[2])
    rules = []
    for q in (0.1, 0.5, 0.9):         # thresholds at quantiles of |xhat| at time 1: each rule deviates
        c = float(np.quantile(np.abs(x1), q))
        rules += [threshold_rule(table, 1, c, m1, alt1), threshold_rule(table, 1, c, alt1, m1)]
    m2 = tuple(o for o in table.best if o[2] == 2)
    alt2 = [(), ((2, 2, 2),)][m2 == ()]
    # at time 2 the paired variance is larger (dropping Y_{2,2} moves the controls a lot): the
    # rules deviate on 10 % of the paths, which keeps 6 SE below the gap
    rules += [threshold_rule(table, 2, float(np.quantile(np.abs(x2), 0.9)), m2, alt2),
              threshold_rule(table, 2, float(np.quantile(x2, 0.9)), m2, alt2, signed=True)]
    _, res = _paired(p, table, rules, xi)
    for k, (d, se, pred, resid, se_r, dev) in enumerate(res):
        assert 0.05 < dev < 0.95, (k, dev)                          # the rule deviates from the optimum
        assert d >= -BAND * se and abs(resid) <= BAND * se_r, (k, d, se, pred, resid, se_r)
        assert DETECT * max(se, se_r) < table.gap, (k, se, se_r, table.gap)
    # detection with asserted power: every rule's excess is above its detectable 6 SE, and every
    # rule is seen as worse than the optimum (>= 4 SE)
    assert all(pred > DETECT * se and d > BAND * se for d, se, pred, *_ in res), res
    print("\n".join(f"D={d:.5f} SE={se:.5f} open-loop excess={pr:.5f} deviating={dev:.2f} gap={table.gap:.4f}"
                    for d, se, pr, _, _, dev in res))


def test_library_simulator_by_paired_monte_carlo(paper, paper_table, seed):
    """The library's simulator (simulate_closed_loop: two-phase filter and Algorithm 1's controls,
    simulated forward) in a paired Monte Carlo of its own (20,000 common paths, the oracle's
    zero-mean martingale of the same paths as control variate): rules that deviate from the
    optimum (always M_2 = {} instead of the best: the best/second-best gap 0.0161; drop the best
    M_2 above the median of |xhat|; another M_1: 0.103) cost, by the library, what the open-loop
    costs of their histories predict (4 SE), none beats J*, and those whose excess is above 6 SE
    are seen to be worse (>= 4 SE); 6 SE is asserted below the excess of another M_1 (measured
    6 SE = 0.018); at 20,000 paths the gap 0.0161 is not (6 SE = 0.032: the oracle's 200,000-path
    test above resolves it)."""
    table = paper_table
    info = jcco_jax.compile_structure(paper)
    xi = _paths(paper, 20_000, seed)
    best2 = tuple(o for o in table.best if o[2] == 2)
    m1 = [(1, 1, 1), (2, 1, 1)]
    cont = tuple(o for o in table.continuation(m1, 2) if o[2] == 2)
    seen = []

    def record(h, x, hs):
        seen.append(np.abs(x[:, 0])) if h == 2 else None
        return optimal_rule(table)(h, x, hs)

    R.closed_loop_costs(paper, record, xi[:4000])
    median = float(np.median(np.concatenate(seen)))
    rules = [("always M2 = {}", threshold_rule(table, 2, -1.0, best2, ()), False),
             ("M2 = {} above the median", threshold_rule(table, 2, median, best2, ()), False),
             ("another M1", threshold_rule(table, 2, -1.0, (), cont, prefix=m1), True)]

    def y(rule):
        ref = R.closed_loop_costs(paper, rule, xi)
        lib = simulate_closed_loop(paper, _library_rule(info, rule), noise=_noise(paper, xi)).costs
        j = np.array([table.cost[frozenset(hs)] for hs in ref.histories])[ref.history] - table.optimum
        return lib - ref.martingale, j

    y0, _ = y(optimal_rule(table))
    assert abs(y0.mean() - table.optimum) < BAND * y0.std(ddof=1) / np.sqrt(len(y0))
    for name, rule, power in rules:
        yr, j = y(rule)
        d = yr - y0
        dm, se = d.mean(), d.std(ddof=1) / np.sqrt(len(d))
        se_r = (d - j).std(ddof=1) / np.sqrt(len(d))
        assert 0 < np.mean(j > 0) and abs(dm - j.mean()) <= BAND * max(se_r, 1e-12), (name, dm, j.mean(), se_r)
        assert dm >= -BAND * se, (name, dm, se)
        if power:
            assert DETECT * se < j.mean(), (name, se, j.mean())
        if j.mean() > DETECT * se:
            assert dm > BAND * se, (name, dm, se)


def _library_rule(info, rule):
    """The reference rule as the library's per-path rule (option indices)."""
    opts = [tuple(o) for o in info.options]

    def lib(h, x, hist):
        cands, pick = rule(h, np.asarray(x)[None], tuple(opts[o] for o in hist))
        return [opts.index(o) for o in cands[int(np.asarray(pick).reshape(-1)[0])]]
    return lib


@pytest.mark.parametrize("which", ["paper", "random"])
def test_library_simulator_equals_the_oracle_path_by_path(paper, which, seed):
    """simulate_closed_loop (the library's two-phase filter and Algorithm 1's prescriptions,
    simulated forward) against the oracle (dense conditioning of the primitive randomness) on
    the same noise: every path's total cost, for the optimal and a data-dependent rule."""
    p = paper if which == "paper" else _random_case()
    table = Table(p)
    info = jcco_jax.compile_structure(p)
    assert [tuple(o) for o in info.options] == table.options
    xi = _paths(p, 1000, seed)
    at = 2 if which == "paper" else 1
    best = tuple(o for o in table.best if o[2] == at)
    for rule in (optimal_rule(table), threshold_rule(table, at, 0.1, best, ())):
        ref = R.closed_loop_costs(p, rule, xi)
        mc = simulate_closed_loop(p, _library_rule(info, rule), noise=_noise(p, xi))
        total = ref.control + ref.communication
        chex.assert_trees_all_close(mc.costs, total, rtol=1e-10, atol=1e-10 * np.abs(total).max())
        assert mc.samples == len(xi) and mc.communication == pytest.approx(ref.communication.mean(), rel=1e-12)


@pytest.mark.parametrize("structure,kw", CASES, ids=[_id(c) for c in CASES])
def test_algorithm1_against_the_reference_optimum(structure, kw):
    """Algorithm 1's optimum, rule and branch values against the reference's exact open-loop
    table: the optimum is the minimum over every schedule, and every branch value (follow this
    history, then the optimal rule) is the exact total cost of that open-loop schedule."""
    p = random_problem(np.random.default_rng(11), structure, alpha=0.05, **kw)
    table = Table(p)
    r = closed_loop_solve(p)
    info = jcco_jax.compile_structure(p)
    assert r.method == "message-history tree"
    assert r.total_cost == pytest.approx(table.optimum, rel=1e-12)
    assert r.open_loop_total == pytest.approx(table.optimum, rel=1e-12)
    assert frozenset(tuple(info.options[o]) for o in np.flatnonzero(r.bits)) == table.best
    opts = [tuple(o) for o in info.options]
    checked = 0
    for (h, hist), value in r.branch_values.items():
        cont = jcco_jax.closed_loop.continuation(info, r, h, hist)
        exact = table.cost[frozenset(opts[o] for o in np.flatnonzero(cont))]
        assert value == pytest.approx(exact, rel=1e-12), (h, hist)
        # and the rule picks the cheapest continuation at every history (not only on the path)
        assert exact == pytest.approx(table.cost[table.continuation([opts[o] for o in hist], h)], rel=1e-12)
        checked += 1
    assert checked == len(r.branch_values) >= info.horizon
    if structure == "single_controller":   # collapsing histories to sigma-states gives the same optimum
        c = closed_loop_solve(p, max_histories=0)
        assert c.method == "sigma-state dynamic program"
        assert c.total_cost == pytest.approx(table.optimum, rel=1e-12)


def test_structural_fact_quadratic_part_is_history_free():
    """A documented structural fact, not a certification of the theorem: the recursion for
    R_h reads only the stage matrices, never the filter, so R_h is the same for every message
    history (``quadratic_deviation`` is 0 by construction)."""
    p = random_problem(np.random.default_rng(3), "single_controller", n=2, H=3, delay=2)
    r = closed_loop_solve(p)
    assert not r.depends_on_common_information and r.quadratic_deviation == 0.0


def test_rule_errors(paper):
    with pytest.raises(jcco_jax.ProblemError, match="rule: option"):
        simulate_closed_loop(paper, lambda h, xm, hist: (0,), samples=10)     # option 0 shares at time 1 only
    with pytest.raises(jcco_jax.ProblemError, match="noise must be"):
        simulate_closed_loop(paper, lambda h, xm, hist: (), noise=(np.zeros((3, 1)), np.zeros((3, 2, 1)),
                                                                  np.zeros((3, 1, 2))))


def test_cli_closed_loop(capsys, paper_path, paper_table):
    assert main(["solve", str(paper_path), "--json", "--closed-loop"]) == 0
    ans = json.loads(capsys.readouterr().out)
    cl = ans["closed_loop"]
    assert cl["depends_on_common_information"] is False
    assert cl["total_cost"] == pytest.approx(paper_table.optimum, rel=1e-12)
    first = [e for e in cl["rule"] if e["time"] == 1 and e["history"] == []][0]
    assert first["share"] == [{"agent": 1, "label_time": 1, "share_time": 1}]
    assert main(["solve", str(paper_path), "--closed-loop"]) == 0
    assert "does not depend on the common information" in capsys.readouterr().out


def _common_labels(p, bits, h, last):
    """Observation labels common at time h: the baseline and the shares of times <= last
    (the reference's release table and options)."""
    rel = R.problem_release(p)
    base = {(i, t) for i in range(1, p.agents + 1) for t in range(1, h + 1)
            if rel[i - 1][t - 1] is not None and rel[i - 1][t - 1] <= h}
    return sorted(base | {(o[0], o[1]) for x, o in zip(bits, R.problem_options(p)) if x and o[2] <= last})


def _closed_loop_paths(p, bits, xi):
    """Y, U (s, H*dy), (s, H*du) of the primitive samples xi under the schedule's optimal
    observation-form strategy of the Ho-Chu reference, solved in closed loop."""
    S, Xmap, Bmap, Ymap, YB = R.primitives(p)
    G = R.ho_chu(p, R.shares_of(R.problem_options(p), bits))[1]
    G0 = np.linalg.solve(np.eye(G.shape[0]) - G @ YB, G)            # U = G0 Y^0
    U = xi @ Ymap.T @ G0.T
    return xi @ Ymap.T + U @ YB.T, U


def _yrows(p, labels):
    dy = sum(p.obs_dims)
    cy = np.concatenate([[0], np.cumsum(p.obs_dims)]).astype(int)
    return [(t - 1) * dy + j for (i, t) in labels for j in range(cy[i - 1], cy[i])]


def test_two_phase_beliefs_match_dense_conditioning():
    """Theta and Sigma at h^- and h^+ of every message history, on paths driven by the optimal
    strategy, against dense joint-Gaussian conditioning on the common observations."""
    from jcco_jax.closed_loop import two_phase_beliefs

    p = random_problem(np.random.default_rng(5), "single_controller", n=2, H=3, delay=2, dx=2, dys=[1, 2])
    info = jcco_jax.compile_structure(p)
    H, dy, du = p.horizon, sum(p.obs_dims), sum(p.control_dims)
    S, Xmap, Bmap, Ymap, YB = R.primitives(p)
    xi = _paths(p, 3, 0)
    bits = R.spec_schedules(R.problem_options(p))
    paths = [_closed_loop_paths(p, b, xi) for b in bits]
    bel = two_phase_beliefs(p, bits, np.stack([Y.reshape(3, H, dy) for Y, _ in paths]),
                            np.stack([U.reshape(3, H, du) for _, U in paths]))
    assert bel.Sigma_minus.shape == bel.Sigma_plus.shape == (len(bits), H, info.n_Z, info.n_Z)
    assert bel.Theta_minus.shape == bel.Theta_plus.shape == (len(bits), 3, H, info.n_Z)
    for b, (Y, U), Sm, Sp, Tm, Tp in zip(bits, paths, *bel[2:], *bel[:2]):
        for h in range(1, H + 1):
            Zm = np.vstack([Xmap[h - 1]] + [Ymap[_yrows(p, [lab])] for lab in info.slots[h]])
            Zu = np.vstack([Bmap[h - 1]] + [YB[_yrows(p, [lab])] for lab in info.slots[h]])
            for Sig, Th, last in ((Sm, Tm, h - 1), (Sp, Tp, h)):
                common = _common_labels(p, b, h, last)
                ref = R.dense_belief_covariance(p, info.slots[h], common, h)
                m = ref.shape[0]
                np.testing.assert_allclose(Sig[h - 1][:m, :m], ref, atol=1e-9 * max(1.0, np.abs(ref).max()))
                C = Ymap[_yrows(p, common)]
                gain = Zm @ S @ C.T @ np.linalg.pinv(C @ S @ C.T, rcond=1e-12, hermitian=True) if common else 0 * Zm[:, :0]
                mean = (xi @ C.T) @ gain.T + U @ Zu.T
                np.testing.assert_allclose(Th[:, h - 1, :m], mean, atol=1e-9 * max(1.0, np.abs(mean).max()))
        # sharing can only shrink the covariance: Sigma^+ <= Sigma^-
        assert np.all(np.linalg.eigvalsh(Sm - Sp) > -1e-9)


def test_value_functions_equal_exact_conditional_expectations():
    """V_{h^-}(Theta, M_{1:h-1}) and V_{h^+}(Theta, M_{1:h}) of Algorithm 1 at every message
    history of time 2, at two realisations c of the common information (0 and a draw scaled by
    2.5, so that the Theta' R Theta term matters): the expected remaining cost given C = c of
    the Ho-Chu strategy of the history's continuation, computed exactly (the cost is a
    quadratic form xi' M xi; given C xi = c, xi is Gaussian with known mean and covariance)."""
    from jcco_jax.closed_loop import continuation, two_phase_beliefs, value_functions

    p = random_problem(np.random.default_rng(2), "single_controller", n=2, H=3, delay=2, dx=2, alpha=0.02)
    r = closed_loop_solve(p)
    info = jcco_jax.compile_structure(p)
    H, dy, du, h = p.horizon, sum(p.obs_dims), sum(p.control_dims), 2
    P = p.params
    S, Xmap, Bmap, Ymap, YB = R.primitives(p)
    L = R.primitive_sqrt(p)
    rng = np.random.default_rng(7)
    opt_time = np.array([o[2] for o in R.problem_options(p)])
    price = R.prices(p, R.problem_options(p))
    hists = sorted(hist for (t, hist) in r.rule if t == h)
    assert len(hists) >= 2
    vf = value_functions(p, np.stack([continuation(info, r, h, hist) for hist in hists]))
    values = []
    for k, hist in enumerate(hists):
        bits = continuation(info, r, h, hist)
        G = R.ho_chu(p, R.shares_of(R.problem_options(p), bits))[1]
        Umap = np.linalg.solve(np.eye(G.shape[0]) - G @ YB, G) @ Ymap     # U = Umap xi
        M = np.zeros_like(S)
        for t in range(h, H + 2):
            Xt = Xmap[t - 1] + Bmap[t - 1] @ Umap
            M += Xt.T @ P.Q1[t - 1] @ Xt
        for t in range(h, H + 1):
            Ut = Umap[(t - 1) * du:t * du]
            M += Ut.T @ P.Q2[t - 1] @ Ut
        for phase, last in (("minus", h - 1), ("plus", h)):
            C = Ymap[_yrows(p, _common_labels(p, bits, h, last))]
            Kc = S @ C.T @ np.linalg.pinv(C @ S @ C.T, rcond=1e-12, hermitian=True)
            S_c = S - Kc @ C @ S                                       # Cov(xi | C xi)
            for scale in (0.0, 2.5):
                c = C @ (scale * (L @ rng.standard_normal(len(S))))
                mu = Kc @ c                                            # E[xi | C xi = c]
                exact = mu @ M @ mu + np.vdot(M, S_c) + bits @ (price * (opt_time >= (h if phase == "minus" else h + 1)))
                free = rng.standard_normal((20, len(S))) @ L.T
                xi = free + (c - free @ C.T) @ Kc.T                    # 20 paths with C xi = c
                Y, U = _closed_loop_paths(p, bits, xi)
                bel = two_phase_beliefs(p, bits, Y.reshape(20, H, dy), U.reshape(20, H, du))
                Th = (bel.Theta_minus if phase == "minus" else bel.Theta_plus)[:, h - 1]
                np.testing.assert_allclose(Th, np.broadcast_to(Th[:1], Th.shape), atol=1e-9 * max(1, np.abs(Th).max()))
                if phase == "plus":     # the prescriptions reproduce the reference's team-optimal actions
                    Z = np.hstack([xi @ Xmap[h - 1].T + U @ Bmap[h - 1].T]
                                  + [Y[:, _yrows(p, [lab])] for lab in info.slots[h]])
                    m = Z.shape[1]
                    u = Th[:, :m] @ vf.Ehat[k, h - 1][:, :m].T + (Z - Th[:, :m]) @ vf.F[k, h - 1][:, :m].T
                    np.testing.assert_allclose(u, U[:, (h - 1) * du:h * du], atol=1e-9 * max(1, np.abs(u).max()))
                const = (vf.c_minus if phase == "minus" else vf.c_plus)[k, h - 1]
                value = Th[0] @ vf.R[k, h - 1] @ Th[0] + const
                assert value == pytest.approx(exact, rel=1e-10), (hist, phase, scale, value, exact)
                values.append((phase, scale, value))
    assert len({round(v, 6) for ph, sc, v in values if sc > 0}) > 1       # the Theta term is exercised
    # at the root, E[V_{1^-}(Theta_{1^-})] = tr R_1 Cov(Theta_{1^-}) + c_minus is the reference optimum
    k = [tuple(continuation(info, r, h, hist)) for hist in hists].index(tuple(r.bits))
    prior = R.dense_belief_covariance(p, info.slots[1], [], 1)
    m = len(prior)
    cov_theta = prior - bel.Sigma_minus[0][:m, :m]             # Cov(Theta_{1^-}); Sigma_{1^-} is history free
    assert np.vdot(vf.R[k, 0][:m, :m], cov_theta) + vf.c_minus[k, 0] == pytest.approx(Table(p).optimum, rel=1e-12)


def test_two_phase_and_value_function_inputs_are_one_line_errors(paper):
    from jcco_jax.closed_loop import two_phase_beliefs, value_functions

    for fn in (two_phase_beliefs, value_functions):
        name = fn.__name__
        with pytest.raises(jcco_jax.ProblemError, match=rf"^{name}: bits must be \(4,\)"):
            fn(paper, np.zeros(3))
        with pytest.raises(jcco_jax.ProblemError, match=rf"^{name}: bits must be 0/1"):
            fn(paper, np.full(4, 0.5))                        # relaxed weights are not histories
    q = random_problem(np.random.default_rng(1), "single_controller", n=2, H=3, delay=2)
    twice = np.zeros(jcco_jax.compile_structure(q).n_options)
    twice[list(next(o for o in jcco_jax.compile_structure(q).choice_options if len(o) > 1))] = 1
    for fn in (two_phase_beliefs, value_functions):        # one observation shared at two times
        with pytest.raises(jcco_jax.ProblemError, match=rf"^{fn.__name__}: bits must be 0/1"):
            fn(q, twice)
    with pytest.raises(jcco_jax.ProblemError, match=r"^two_phase_beliefs: Y must be"):
        two_phase_beliefs(paper, np.zeros(4), np.zeros((2, 3)))
    with pytest.raises(jcco_jax.ProblemError, match=r"^two_phase_beliefs: Y and U must be finite"):
        two_phase_beliefs(paper, np.zeros(4), np.full((2, 2), np.nan))
