"""The communication-control trade-off (docs/frontier.md): the exact Pareto frontier, J*(lambda)
and its breakpoints, total and per-step budgets, against enumeration of every schedule.

The oracle is independent of the decomposition: every schedule's control cost by the
Theorem 4 path (exhaustive_search keep_all=True), and the NumPy Ho-Chu reference
(tests/reference.py) on the paper's example; the Pareto sets, envelopes and budgeted minima
are computed here by brute force over those arrays.
"""

import json
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax

from jcco_jax import compile_structure, exhaustive_search, frontier, load_problem, make_problem, solve
from jcco_jax._numerics import as_jax
from jcco_jax.cli import main
from jcco_jax.prepared import prepare
from jcco_jax.search.result import Method
from jcco_jax.core.lqr import centralized_riccati
from jcco_jax.core.team import decomposition_tables, stage_index, stage_value_tables
from jcco_jax.problem import problem_to_dict
from jcco_jax.schedule import index_to_bits
from jcco_jax.search.frontier import budget_search, frontier_batch
from problems import random_problem
from reference import all_schedule_costs

CASES = [   # every named baseline and a random release table, 36 to 3,456 schedules
    dict(structure="one_step_delay", n=2, H=3, alpha=[0.05, 0.3]),
    dict(structure="one_direction_one_step_delay", n=3, H=3, alpha=[0.1, 0.02, 0.2]),
    dict(structure="single_controller", n=2, H=4, delay=3, dx=2, dys=[1, 2], alpha=[0.1, 0.05]),
    dict(structure="turn_based", n=3, H=3, alpha=[0.02, 0.1, 0.05]),
    dict(structure="release", n=2, H=3, dys=[2, 1], alpha=[0.1, 0.1]),
]


def _id(c):
    return f"{c['structure']}-n{c['n']}-H{c['H']}"


def brute(problem):
    """Every schedule: bits (N, k), elements (N,), control (N,) (Theorem 4), comm (N,), share time (k,)."""
    info = compile_structure(problem)
    ex = exhaustive_search(problem, keep_all=True, progress=False)
    bits = np.asarray(index_to_bits(info, np.arange(info.n_schedules))).astype(int)
    el = np.array([problem.obs_dims[o.agent - 1] for o in info.options])
    return info, bits, bits @ el, np.asarray(ex.control_costs), bits @ np.asarray(info.layout.option_cost), el


def brute_pareto(elements, control, tol=1e-11):
    """(e, least control with at most e elements) where it strictly drops."""
    out, best = [], np.inf
    for e in range(int(elements.max()) + 1):
        c = control[elements <= e].min()
        if c < best - tol * max(1.0, abs(c)):
            out.append((e, c))
            best = c
    return out


@pytest.fixture(scope="module", params=CASES, ids=_id)
def case(request):
    c = dict(request.param)
    rng = np.random.default_rng(zlib.crc32(_id(c).encode()))
    alpha = c.pop("alpha")
    p = random_problem(rng, **c, alpha=alpha)
    return (p,) + brute(p)


def recost(bits, enum_bits, enum_ctrl):
    """Control costs of ``bits`` (s, k) looked up in the enumeration (the Theorem 4 path)."""
    rows = [int(np.flatnonzero((enum_bits == b).all(1))[0]) for b in np.atleast_2d(bits)]
    return enum_ctrl[rows]


def test_frontier_envelope_and_budgets_against_enumeration(case):
    """Per case: the Pareto set, J*(lambda) at random prices and at every breakpoint (against
    the enumeration and against solve at that price), total and per-step budgets."""
    p, info, bits, el, ctrl, comm, opt_el = case
    fr = frontier(p)
    assert fr.method == "decomposition" and fr.exact
    ref = brute_pareto(el, ctrl)
    assert [q.elements for q in fr.points] == [e for e, _ in ref]
    np.testing.assert_allclose([q.control_cost for q in fr.points], [c for _, c in ref], rtol=1e-9, atol=0)
    # every reported schedule attains its point (re-costed: its Theorem 4 cost in the enumeration)
    pts = np.array([q.bits for q in fr.points])
    np.testing.assert_allclose(recost(pts, bits, ctrl), [q.control_cost for q in fr.points], rtol=1e-9)
    assert all(info.is_valid_bits(b) and int(b @ opt_el) == q.elements for b, q in zip(pts, fr.points))
    assert all(q.lower == q.control_cost and q.proven_optimal for q in fr.points)
    assert fr.no_sharing_control == pytest.approx(ctrl[0], rel=1e-9)
    assert fr.full_sharing_control == pytest.approx(ctrl.min(), rel=1e-9)

    # the envelope
    env = fr.envelope
    lo = np.array([q.lambda_from for q in env])
    assert lo[0] == 0.0 and np.all(np.diff(lo) > 0) and env[-1].lambda_to == np.inf
    assert all(a.lambda_to == b.lambda_from for a, b in zip(env, env[1:]))
    assert np.all(np.diff([q.communication_cost for q in env]) < 0)      # concave: slopes decrease
    assert env[-1].communication_cost == 0.0

    def J(lam):
        return (ctrl + lam * comm).min()

    def piece(lam):
        return [q for q in env if q.lambda_from <= lam <= q.lambda_to][0]

    rng = np.random.default_rng(1)
    for lam in list(rng.uniform(0, 1.5 * max(lo.max(), 1.0), 6)) + list(lo) + [1e6]:
        q = piece(lam)
        assert q.control_cost + lam * q.communication_cost == pytest.approx(J(lam), rel=1e-9)
    # both neighbours tie at each breakpoint, and the brute-force envelope has as many pieces
    for a, b in zip(env, env[1:]):
        assert a.control_cost + b.lambda_from * a.communication_cost == pytest.approx(J(b.lambda_from), rel=1e-9)
    grid = np.r_[0.0, np.sort(np.r_[lo, lo + 1e-7, lo[1:] - 1e-7]), 1e6]
    assert len({round(float(comm[np.argmin(ctrl + lam * comm)]), 9) for lam in grid}) == len(env)
    env_bits = np.array([q.bits for q in env])
    np.testing.assert_allclose(recost(env_bits, bits, ctrl), [q.control_cost for q in env], rtol=1e-9)
    np.testing.assert_allclose(env_bits @ np.asarray(info.layout.option_cost), [q.communication_cost for q in env],
                               rtol=1e-12, atol=1e-15)
    # J*(lambda) equals solve at that price: every breakpoint and a random price
    for lam in list(lo[1:]) + [float(rng.uniform(0.0, 2.0))]:
        s = solve(p._replace(alpha=tuple(a * lam for a in p.alpha)), policy=False)
        q = piece(lam)
        assert s.total_cost == pytest.approx(q.control_cost + lam * q.communication_cost, rel=1e-9)

    # --budget K: the minimum over every schedule with at most K elements
    total = ctrl + comm
    for K in range(int(el.max()) + 1):
        s = solve(p, budget=K, policy=False)
        assert s.total_cost == pytest.approx(total[el <= K].min(), rel=1e-9)
        assert int(s.bits @ opt_el) <= K and info.is_valid_bits(s.bits)
        assert s.control_cost == pytest.approx(recost(s.bits, bits, ctrl)[0], rel=1e-9)


def test_per_step_budgets_against_enumeration(case):
    """--budget-per-step: one K for every step, a list, and combined with a total budget."""
    p, info, bits, el, ctrl, comm, opt_el = case
    total = ctrl + comm
    stage = np.array([o.share_time for o in info.options])
    per_time = np.stack([bits @ (opt_el * (stage == h)) for h in range(1, info.horizon + 1)], axis=1)
    for caps in ([0] * info.horizon, [1] * info.horizon, [1, 0] + [2] * (info.horizon - 2)):
        ok = np.all(per_time <= np.asarray(caps)[None], axis=1)
        s = budget_search(p, budget_per_step=caps)
        assert s.best_total == pytest.approx(total[ok].min(), rel=1e-9)
        assert np.all(per_time[int(np.flatnonzero((bits == s.best_bits).all(1))[0])] <= caps)
        both = budget_search(p, budget_per_step=caps, budget=1)
        assert both.best_total == pytest.approx(total[ok & (el <= 1)].min(), rel=1e-9)


def test_budget_module_examples_and_segments():
    """The docstring examples of core.budget run; budget_segments on a known profile, with
    stacked inputs (several components: their largest remaining budget), and each run's levels
    are the elements still addable from its first time."""
    import doctest
    import jcco_jax.core.budget as cb
    assert doctest.testmod(cb, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE).failed == 0
    assert cb.budget_segments(np.ones((8, 2), int), 16, max_segments=2) == ((4, 16), (4, 8))
    assert cb.budget_segments(np.ones((8, 2), int), 16, max_segments=2, min_saving=0.3) == ((8, 16),)
    rng = np.random.default_rng(3)
    a, b = rng.integers(0, 3, (12, 3)), rng.integers(0, 3, (12, 3))
    rem = lambda w: np.cumsum(w.sum(axis=-1)[..., ::-1], axis=-1)[..., ::-1]          # noqa: E731
    both = cb.budget_segments(np.stack([a, b]), 40, max_segments=3, min_saving=0.0)
    r = np.minimum(40, np.maximum(rem(a), rem(b)))
    starts = np.cumsum([0] + [L for L, _ in both])[:-1]
    assert [Eg for _, Eg in both] == [int(r[s0]) for s0 in starts] and sum(L for L, _ in both) == 12
    rmax = np.maximum(rem(a), rem(b))                      # one profile with that remaining budget
    c = (rmax - np.append(rmax[1:], 0))[:, None]
    assert both == cb.budget_segments(c, 40, max_segments=3, min_saving=0.0)
    assert not np.array_equal(rem(a), rmax) and not np.array_equal(rem(b), rmax)   # the maximum of the two counts
    one = cb.budget_segments(a, 40, max_segments=3, min_saving=0.0)
    ra = np.minimum(40, rem(a))
    assert [Eg for _, Eg in one] == [int(ra[s0]) for s0 in np.cumsum([0] + [L for L, _ in one])[:-1]]


def test_segmented_budget_dp_equals_the_plain_one(case):
    """The budgeted DP in runs with fewer budget levels (core.budget.budget_segments) gives the
    plain DP's values at every starting budget (1e-12), with and without per-step caps and at
    the tables' prices; at price 0 (the frontier's DP, where every level binds) its values and
    the schedules read from its run tables equal the enumeration's least control cost with at
    most e elements, for every e, in two and three runs."""
    import jcco_jax.core.budget as cb
    from jcco_jax.search.frontier import stage_tables
    p, info, bits, el, ctrl, comm, opt_el = case
    for prune, per_step in ((True, False), (False, True)):
        T = stage_tables(prepare(p, check=False, info=info), prune)
        H, m = T.tab.real.shape
        add = cb.addable_slots(T.tab, T.weight)
        E = int(add.weight.sum())
        seg = cb.budget_segments(add.weight, E, max_segments=3, min_saving=0.0)
        rem = np.cumsum(add.weight.sum(axis=1)[::-1])[::-1]
        starts = np.cumsum([0] + [L for L, _ in seg])[:-1]
        assert len(seg) > 1 and sum(L for L, _ in seg) == H and [Eg for _, Eg in seg] == [int(rem[s0]) for s0 in starts]
        sw = add.weight if per_step else np.zeros_like(add.weight)
        A = int(add.weight.sum(axis=1).max()) + 1 if per_step else 1
        cap = np.minimum(1, add.weight.sum(axis=1)) if per_step else np.zeros(H, np.int64)
        args = (jnp.asarray(T.f), jnp.asarray(T.tab.nxt), jnp.asarray(T.tab.real),
                cb.AddableSlots(*(jnp.asarray(x) for x in add._replace(weight=sw))), jnp.asarray(add.weight),
                jnp.asarray(cap))
        W_plain, code_plain = cb.budget_shortest_path(*args, m=m, E=E, A=A)
        W_seg, code_seg = cb.budget_shortest_path_segmented(*args, m=m, E=E, segments=seg, A=A)
        np.testing.assert_allclose(np.asarray(W_seg), np.asarray(W_plain), rtol=1e-12, atol=0)
        assert [c.shape[2] for c in code_seg] == [Eg + 1 for _, Eg in seg]
        budgets = np.arange(E + 1)
        got = cb.reconstruct_budget_schedules(info, T.tab, add, code_seg, add.weight, budgets)
        cost = np.asarray(info.layout.option_cost)
        total_got = recost(got, bits, ctrl) + got @ cost          # re-costed in the enumeration
        np.testing.assert_allclose(total_got, float(T.const) + np.asarray(W_plain), rtol=1e-9)
        assert np.all(got @ opt_el <= budgets)
        if per_step:
            stage = np.array([o.share_time for o in info.options])
            assert all(np.all(got @ (opt_el * (stage == h)) <= cap[h - 1]) for h in range(1, H + 1))
    # price 0, pruned tables (the frontier's DP): every level binds; oracle = the enumeration
    T = stage_tables(prepare(p, check=False, info=info), True)
    H, m = T.tab.real.shape
    add = cb.addable_slots(T.tab, T.weight, np.zeros((H, m)))
    E = int(add.weight.sum())
    want = np.array([ctrl[el <= e].min() for e in range(E + 1)])
    for runs in (2, 3):
        seg = cb.budget_segments(add.weight, E, max_segments=runs, min_saving=0.0)
        per = cb.AddableSlots(*(jnp.asarray(x) for x in add._replace(weight=np.zeros_like(add.weight))))
        W_seg, code_seg = cb.budget_shortest_path_segmented(
            jnp.asarray(T.f), jnp.asarray(T.tab.nxt), jnp.asarray(T.tab.real), per, jnp.asarray(add.weight),
            jnp.zeros(H, jnp.int64), m=m, E=E, segments=seg, A=1)
        np.testing.assert_allclose(float(T.const) + np.asarray(W_seg), want, rtol=1e-9)
        got = cb.reconstruct_budget_schedules(info, T.tab, add, code_seg, add.weight, np.arange(E + 1))
        np.testing.assert_allclose(recost(got, bits, ctrl), want, rtol=1e-9)
        assert np.all(got @ opt_el <= np.arange(E + 1))


def test_paper_example_against_ho_chu(paper):
    """The paper's example: frontier and J*(lambda) from the NumPy Ho-Chu costs of all 16
    schedules; at lambda = 1 (alpha = 0.2) the envelope is the paper's optimum J = 46.347."""
    opts, bits, ctrl, tot = all_schedule_costs(paper)
    el = bits.sum(axis=1)
    comm = tot - ctrl
    fr = frontier(paper)
    ref = brute_pareto(el, ctrl)
    assert [q.elements for q in fr.points] == [e for e, _ in ref]
    np.testing.assert_allclose([q.control_cost for q in fr.points], [c for _, c in ref], rtol=1e-9)
    for lam in [0.0, 0.3, 1.0, 1.2, 5.0] + [q.lambda_from for q in fr.envelope]:
        q = [q for q in fr.envelope if q.lambda_from <= lam <= q.lambda_to][0]
        assert q.control_cost + lam * q.communication_cost == pytest.approx((ctrl + lam * comm).min(), rel=1e-9)
    at1 = [q for q in fr.envelope if q.lambda_from <= 1.0 <= q.lambda_to][0]
    assert list(at1.bits) == [1, 0, 0, 1] and round(at1.control_cost + at1.communication_cost, 3) == 46.347
    # exhaustive method: same frontier and breakpoints
    ex = frontier(paper, method="exhaustive")
    assert [q.elements for q in ex.points] == [e for e, _ in ref]
    np.testing.assert_allclose([q.control_cost for q in ex.points], [c for _, c in ref], rtol=1e-9)
    assert [q.lambda_from for q in ex.envelope] == pytest.approx([q.lambda_from for q in fr.envelope], rel=1e-9)


def late_sharing_problem():
    """Single controller (agent 1), delay 2, H = 2: Y_{2,1} and Y_{3,1} are informative, the
    time-2 observations of agents 2 and 3 nearly useless (noise variance 1e4).  With one
    element per step, the optimum shares one of Y_{2,1}, Y_{3,1} at time 1 and the other at 2."""
    H = 2
    B = np.zeros((H, 1, 3))
    B[:, 0, 0] = 1.0
    So = np.stack([np.eye(3), np.diag([1.0, 1e4, 1e4])])
    return make_problem(A=np.ones((H, 1, 1)), B=B, E=np.ones((H, 3, 1)), Sigma_1=2 * np.eye(1),
                        Sigma_0=np.ones((H, 1, 1)), Sigma_obs=So, Q1=np.ones((H + 1, 1, 1)), Q2=np.eye(3),
                        obs_dims=[1, 1, 1], control_dims=[1, 1, 1],
                        baseline={"structure": "single_controller", "delay": 2}, alpha=0.01, name="late sharing")


def test_per_step_budget_can_share_late():
    p = late_sharing_problem()
    info, bits, el, ctrl, comm, opt_el = brute(p)
    stage = np.array([o.share_time for o in info.options])
    late = np.array([o.share_time > o.label_time for o in info.options])
    per_time = np.stack([bits @ (opt_el * (stage == h)) for h in (1, 2)], axis=1)
    ok = np.all(per_time <= 1, axis=1)
    total = ctrl + comm
    best = total[ok].min()
    own_time = total[ok & ~(bits @ late > 0)].min()
    assert own_time > best + 1e-4                 # every optimum shares after the label time (gap 4e-4)
    s = solve(p, budget_per_step=1, policy=False)
    assert s.total_cost == pytest.approx(best, rel=1e-9) and s.search.method is Method.DECOMPOSITION
    assert (s.bits @ late) == 1
    assert all(s.bits @ (opt_el * (stage == h)) <= 1 for h in (1, 2))


@pytest.mark.parametrize("which", ["late", "turn_based", "last_step_binds"])
def test_per_step_budget_past_the_window_has_a_certified_bound(which):
    """The bounded per-step answer (forced with method="bounded"; it is what auto uses past
    the decomposition): its schedule meets the per-step budget, its costs are the NumPy
    reference's (Ho-Chu) for that schedule, and its raw lower bound is at most the per-step
    optimum over every schedule the reference enumerates (late shares included)."""
    if which == "late":
        p, caps = late_sharing_problem(), [1, 1]
    else:     # last_step_binds: the relaxation's schedules share at the last step, where the cap is 0
        alpha = 0.1 if which == "turn_based" else 1e-4
        p = random_problem(np.random.default_rng(5), "turn_based", n=2, H=3, alpha=alpha)
        caps = [1, 1, 1] if which == "turn_based" else [2, 2, 0]
    info = compile_structure(p)
    H = info.horizon
    opts, rbits, rctrl, rtot = all_schedule_costs(p)
    r_el = np.array([p.obs_dims[i - 1] for (i, t, h) in opts])
    r_stage = np.array([h for (i, t, h) in opts])
    ok = np.all(np.stack([rbits @ (r_el * (r_stage == h)) for h in range(1, H + 1)], axis=1) <= caps, axis=1)
    best = rtot[ok].min()
    # the relaxation the bound is taken on: share-at-once schedules with at most K' elements
    E_h = [int(r_el[r_stage == h].sum()) for h in range(1, H + 1)]
    K_rel = sum(min(c, e) for c, e in zip(caps, E_h))
    at_once = np.array([all(h == t for (i, t, h), b in zip(opts, row) if b) for row in rbits])
    relaxed = rtot[at_once & (rbits @ r_el <= K_rel)].min()
    b = budget_search(p, budget_per_step=caps, method="bounded", time_limit=6)
    assert b.method is Method.BOUNDED and b.detail.startswith("(per-step budget")
    assert [(o.agent, o.label_time, o.share_time) for o in info.options] == list(opts)   # same bit order
    row = int(np.flatnonzero((rbits == np.asarray(b.best_bits)).all(1))[0])
    assert ok[row]                                                           # within every step's budget
    assert b.best_control == pytest.approx(rctrl[row], rel=1e-9) and b.best_total == pytest.approx(rtot[row], rel=1e-9)
    assert b.lower_bound <= best * (1 + 1e-12) and best <= b.best_total * (1 + 1e-12)
    # and on the relaxation it is taken on (min(L, total) <= L <= the relaxation's optimum):
    # a bound 1 % too high, or a relaxation one element too tight, fails here on "late"
    assert b.lower_bound <= relaxed * (1 + 1e-12), (b.lower_bound, relaxed)
    assert b.proven_optimal == (b.best_total - b.lower_bound <= 1e-9 * b.best_total)
    if which == "late":            # the repair moves a share to a later step: the optimum here
        assert b.best_total == pytest.approx(best, rel=1e-9)


def test_frontiers_of_stacked_instances_in_one_vmapped_call():
    probs = [random_problem(np.random.default_rng(s), structure="one_direction_one_step_delay", n=2, H=3)
             for s in (11, 12, 13)]
    info = compile_structure(probs[0])
    tab = decomposition_tables(info, probs[0].alpha)
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *[p.params for p in probs])
    _, Lam, K = jax.vmap(centralized_riccati)(batch)
    const, f = jax.vmap(stage_value_tables, in_axes=(0, None, None))(batch, as_jax(info.layout),
                                                                      stage_index(info, tab, Lam, K))
    out = frontier_batch(info, np.asarray(const), np.asarray(f))
    for p, b in zip(probs, out):
        _, bits, el, ctrl, _, _ = brute(p)
        ref = brute_pareto(el, ctrl)
        assert list(b.elements) == [e for e, _ in ref]
        np.testing.assert_allclose(b.control, [c for _, c in ref], rtol=1e-9)
        np.testing.assert_allclose(recost(b.bits, bits, ctrl), b.control, rtol=1e-9)


def test_bounded_method_certifies_and_respects_budgets(case):
    """Past the window the bounded search answers; here the exact values are known."""
    p, info, bits, el, ctrl, comm, opt_el = case
    if p.baseline_dict.get("structure") != "turn_based":
        pytest.skip("one case suffices (time)")
    fr = frontier(p, method="bounded", time_limit=4)
    assert fr.method == "bounded" and len(fr.points) >= 2
    assert fr.points[0].elements == 0                               # no sharing is always a point
    for q in fr.points:
        exact = ctrl[el <= q.elements].min()
        assert np.isfinite(q.lower) and q.lower > 0
        if q.proven_optimal:
            assert q.control_cost == pytest.approx(exact, rel=1e-9)
        assert q.lower <= exact + 1e-9 * abs(exact)
        assert q.control_cost >= exact - 1e-9 * abs(exact)
        assert q.control_cost == pytest.approx(recost(q.bits, bits, ctrl)[0], rel=1e-9)
        assert int(q.bits @ opt_el) == q.elements
    total = ctrl + comm
    for K in (1, 3):
        s = budget_search(p, budget=K, method="bounded", time_limit=2)
        exact = total[el <= K].min()
        assert int(s.best_bits @ opt_el) <= K and np.isfinite(s.lower_bound)
        assert s.lower_bound <= exact + 1e-9 * exact <= s.best_total + 2e-9 * exact


def _cli(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_frontier_json_text_and_plot(capsys, paper_path, tmp_path):
    code, out, _ = _cli(capsys, "frontier", str(paper_path), "--json", "--plot", str(tmp_path / "f.png"))
    assert code == 0
    ans = json.loads(out)
    assert ans["format"] == "jcco-frontier/1" and ans["exact"] and ans["method"] == "decomposition"
    assert {"points", "envelope", "sharing_options", "max_elements", "no_sharing", "full_sharing"} <= set(ans)
    assert [q["elements"] for q in ans["points"]] == [0, 1, 2, 3, 4]
    assert set(ans["points"][0]) >= {"elements", "control_cost", "bits", "bound"}
    assert set(ans["envelope"][0]) >= {"lambda_from", "lambda_to", "control_cost", "communication_cost", "bits"}
    assert ans["envelope"][-1]["lambda_to"] is None and ans["envelope"][0]["lambda_from"] == 0.0
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, out, _ = _cli(capsys, "frontier", str(paper_path))
    assert code == 0 and "Pareto frontier" in out and "lambda from" in out and "46.163523" in out
    code, out, _ = _cli(capsys, "solve", str(paper_path), "--budget", "1", "--json", "--no-policy")
    assert code == 0 and sum(json.loads(out)["optimal"]["bits"]) == 1


def test_bad_budgets_one_line_exit_2(capsys, paper_path, tmp_path):
    big = random_problem(np.random.default_rng(0), structure="one_step_delay", n=3, H=7)   # 2^21 schedules
    path = tmp_path / "big.json"
    path.write_text(json.dumps(problem_to_dict(big)))
    cases = [(["--budget", "-1"], "--budget"), (["--budget", "1.5"], "--budget"), (["--budget", "two"], "--budget"),
             (["--budget-per-step", "1,2,3"], "--budget-per-step"),
             (["--budget-per-step", "1,-1"], "--budget-per-step")]
    for flags, key in cases:
        code, out, err = _cli(capsys, "solve", str(paper_path), *flags)
        assert code == 2 and len(err.strip().splitlines()) == 1 and key in err, (flags, err)
    code, out, err = _cli(capsys, "solve", str(path), "--budget", "3", "--method", "exhaustive")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--method exhaustive" in err and "2,097,152" in err
    # past the decomposition (forced here) a per-step budget gets an answer with its bound
    code, out, err = _cli(capsys, "solve", str(paper_path), "--budget-per-step", "1", "--method", "bounded",
                          "--json", "--no-policy", "--time-limit", "5")
    ans = json.loads(out)
    assert code == 0 and ans["method"].startswith("bounded (per-step budget 1"), err
    assert ans["bound"]["lower"] <= ans["optimal"]["total_cost"]
    with pytest.raises(Exception, match="budget="):
        budget_search(load_problem(str(paper_path)), budget=True)


def test_budget_arguments_of_every_type_get_one_line(paper):
    """A 0-d array is a K for every step; a ragged or 2-d spec, a budget too large for a
    float and a budget search with no budget at all are one-line refusals naming the
    argument (never a TypeError or OverflowError, nor a silent unconstrained optimum)."""
    from jcco_jax.search.frontier import budget_search
    a = budget_search(paper, budget_per_step=np.array(1), method="decomposition")
    b = budget_search(paper, budget_per_step=1, method="decomposition")
    assert a.best_total == b.best_total and list(a.best_bits) == list(b.best_bits)
    for kw, msg in [(dict(budget_per_step=[[1, 2]]), r"^budget_per_step= must be K or K_1,...,K_2"),
                    (dict(budget_per_step=[1, [2]]), r"^budget_per_step= must be K or K_1,...,K_2"),
                    (dict(budget=10 ** 400), r"^budget= must be a non-negative integer number of elements, got 1000"),
                    (dict(), r"^budget_search: give budget= .* or budget_per_step=")]:
        with pytest.raises(jcco_jax.ProblemError, match=msg):
            budget_search(paper, **kw)
