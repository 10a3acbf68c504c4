"""The window dual (docs/bounded.md, "The window dual"): a Lagrangian lower bound where
observations stay private over several stages.

Oracles: the decomposition's subset-lattice tables (not the stage oracle) enumerate the
dual's value at a split (every stage's minimum over its priced slots, the rest shared
free) and the exact optimum (the decomposition's dynamic program); the windows and prices
are read from the compiled structure here, not from the search's variables.
"""

import math
import time

import numpy as np
import pytest

import jcco_jax
from jcco_jax._numerics import as_jax
from jcco_jax.core.lqr import centralized_riccati
from jcco_jax.core.team import decomposition_tables, stage_index, stage_value_tables
from jcco_jax.errors import ProblemError
from jcco_jax.search import bounded, lagrangian as lag
from jcco_jax.search.bounded import Settings, bounded_search, window_dual
from jcco_jax.search.bounded import dual as bdual, phases as bphases
from jcco_jax.search.bounded.setup import setup as bsetup
from test_bounded import NODE_CASES, _Clock, _case, _exact_tables, _force_small

CASES = NODE_CASES[1:] + [dict(structure="single_controller", n=3, H=6, delay=4),
                          dict(structure="turn_based", n=3, H=5, dx=2)]
IDS = ["sc3", "tb", "release", "singular", "sc-d4", "tb3"]


def _const(p, info):
    tab = decomposition_tables(info, p.alpha)
    params = as_jax(p.params)
    _, Lam, K = centralized_riccati(params)
    return float(stage_value_tables(params, as_jax(info.layout), stage_index(info, tab, Lam, K))[0])


def _windows(info):
    """{own-time option: [0-based stages of its window]} read from the structure's slots."""
    out = {}
    for k, o in enumerate(info.options):
        if o.share_time == o.label_time:
            st = [h - 1 for h in range(1, info.horizon + 1) if (o.agent, o.label_time) in info.slots[h]]
            if st:
                out[k] = st
    return out


def _enumerated(info, f, const, split):
    """L(split) by enumeration: per stage, min over subsets T of the priced slots P of
    f(T + the other slots) + the shares of T."""
    total = const
    for h in range(1, info.horizon + 1):
        slots = info.slots[h]
        priced = {}
        for (k, s), x in split.items():
            if s == h - 1 and x > 0:
                o = info.options[k]
                priced[slots.index((o.agent, o.label_time))] = x
        bl = sorted(priced)
        Z = ((1 << len(slots)) - 1) & ~sum(1 << b for b in bl)
        total += min(f[h - 1, Z | sum(1 << bl[i] for i in range(len(bl)) if T >> i & 1)]
                     + sum(priced[bl[i]] for i in range(len(bl)) if T >> i & 1) for T in range(1 << len(bl)))
    return total


def _random_split(info, rng):
    price = np.asarray(info.layout.option_cost)
    split = {}
    for k, st in _windows(info).items():
        w = rng.exponential(size=len(st)) * (rng.random(len(st)) < 0.6)
        w[rng.integers(len(st))] += 0.1
        w = price[k] * w / w.sum()
        split.update({(k, s): float(x) for s, x in zip(st, w) if x > 0})
    return split


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_window_dual_at_a_split_is_its_enumerated_value(kw, rng):
    """L(split) at random splits equals its enumeration from the decomposition's tables
    (1e-9 relative; a value 1 % high, or free slots not shared, fails) and is below the
    exact optimum; the own-time split gives the own-time relaxation's optimum."""
    p = _case(rng, kw, 0.05)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    price = np.asarray(info.layout.option_cost)
    own = {(k, st[0]): float(price[k]) for k, st in _windows(info).items()}
    for split in [own] + [_random_split(info, rng) for _ in range(3)]:
        got = window_dual(p, info=info, split=split, iterations=1)
        want = _enumerated(info, f, const, split)
        assert got.iterations == 1 and got.open_stages == 0
        assert abs(got.bound - want) <= 1e-10 * abs(want), (got.bound, want)
        assert got.bound <= opt + 1e-12 * abs(opt)
        assert {k: v for k, v in got.split.items()} == pytest.approx(split, rel=1e-15)
    r, st = bounded_search(p, info=info, time_limit=None, progress=False)
    assert abs(st.relaxation_bound - _enumerated(info, f, const, own)) <= 1e-9 * abs(opt)


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_window_dual_ascent_is_a_proof_at_its_split(kw, rng):
    """The ascent's bound is L at the split it reports (enumerated), that split is valid
    (shares >= 0 on the option's window, summing to its price), and the bound lies between
    the own-time relaxation's optimum and the exact optimum.  bounded_search's raw bound is
    at least the dual's and at most the optimum when its tree is stopped at once."""
    p = _case(rng, kw, 0.02)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    price = np.asarray(info.layout.option_cost)
    win = _windows(info)
    own = _enumerated(info, f, const, {(k, st[0]): float(price[k]) for k, st in win.items()})
    got = window_dual(p, info=info)
    sums = {}
    for (k, s), x in got.split.items():
        assert k in win and s in win[k] and x > 0
        sums[k] = sums.get(k, 0.0) + x
    assert sums.keys() == win.keys()
    for k, v in sums.items():
        assert abs(v - price[k]) <= 1e-12 * price[k]
    want = _enumerated(info, f, const, got.split)
    assert abs(got.bound - want) <= 1e-10 * abs(want)
    assert own - 1e-9 * abs(opt) <= got.bound <= opt + 1e-12 * abs(opt)
    r, st = bounded_search(p, info=info, time_limit=None, progress=False, max_nodes=1, batch_nodes=1)
    assert st.dual_iterations > 0 or st.relaxation_bound >= r.best_total - 1e-9 * abs(opt)
    assert r.lower_bound <= opt + 1e-12 * abs(opt)
    if st.dual_iterations:
        assert r.lower_bound >= st.window_bound and st.window_bound <= opt + 1e-12 * abs(opt)


def test_window_dual_closes_what_the_own_time_relaxation_leaves():
    """Where the own-time relaxation leaves a gap (a single controller, delay 4, H = 8), the
    ascent closes most of it: a bound that only reported the own-time value fails here."""
    p = _case(np.random.default_rng(7), dict(structure="single_controller", n=3, H=8, delay=4), 0.02)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    price = np.asarray(info.layout.option_cost)
    own = window_dual(p, info=info, split={(k, st[0]): float(price[k]) for k, st in _windows(info).items()},
                      iterations=1).bound
    got = window_dual(p, info=info).bound
    assert opt - own > 1e-5 * opt                       # a gap to close
    assert got <= opt + 1e-12 * abs(opt)
    assert opt - got <= 0.05 * (opt - own), (own, got, opt)


def test_window_dual_refuses_a_bad_split(rng):
    """A share off the option's window, a negative, NaN, boolean or string share, or shares
    not summing to the price: one ProblemError naming it."""
    p = _case(rng, NODE_CASES[1], 0.05)
    info = jcco_jax.compile_structure(p)
    win = _windows(info)
    price = np.asarray(info.layout.option_cost)
    good = {(k, st[0]): float(price[k]) for k, st in win.items()}
    k0 = next(iter(win))
    with pytest.raises(ProblemError, match=f"split key \\({k0}, {info.horizon + 3}\\) is not \\(own-time option"):
        window_dual(p, info=info, split={**good, (k0, info.horizon + 3): 0.0}, iterations=1)
    for bad in (-1.0, float("nan"), True, "0.1"):
        with pytest.raises(ProblemError, match=f"share \\({k0}, {win[k0][0]}\\) = .* is not a finite number >= 0"):
            window_dual(p, info=info, split={**good, (k0, win[k0][0]): bad}, iterations=1)
    with pytest.raises(ProblemError, match=f"shares of option {k0} sum to"):
        window_dual(p, info=info, split={**good, (k0, win[k0][0]): 2.0 * price[k0]}, iterations=1)


def test_projection_and_support_rules(rng):
    """project_split is the Euclidean projection on {y >= 0 on the mask, sum = price}: no
    random feasible point is nearer; support keeps the own time and the largest positive
    marginals per stage; grow adds only slots whose own-time copy is not shared."""
    for _ in range(50):
        n = int(rng.integers(1, 7))
        x = rng.normal(size=n)
        mask = rng.random(n) < 0.7
        mask[0] = True
        price = float(rng.uniform(0.01, 2.0))
        y = lag.project_split(x, price, mask)
        assert np.all(y >= 0) and np.all(y[~mask] == 0) and math.isclose(y.sum(), price, rel_tol=1e-12)
        assert y.sum() <= price
        # optimality (KKT): one tau with y = x - tau where y > 0 and x <= tau where y = 0
        pos = mask & (y > 0)
        tau = float(np.mean(x[pos] - y[pos]))
        np.testing.assert_allclose(x[pos] - y[pos], tau, rtol=0, atol=1e-12)
        assert np.all(x[mask & (y == 0)] <= tau + 1e-12)
    for price in (1e-17, 1e-20, 0.0):            # below the rounding of x: still a split of the price
        y = lag.project_split(np.array([1.0, -1.0, 0.5]), price, np.array([True, True, True]))
        assert np.all(y >= 0) and y.sum() <= price and math.isclose(y.sum(), price, rel_tol=1e-12, abs_tol=0)
    stages = [(0, 1, 2), (1, 2), (2,), (0, 1, 2)]
    bits = [(0, 0, 0), (1, 1), (2,), (3, 3, 3)]
    marg = {(1, 0): 0.5, (2, 0): 0.1, (2, 1): 0.3, (1, 3): 0.0, (2, 3): 0.2}
    sup = lag.support(stages, bits, lambda h, b: marg[(h, b)], size=1)
    assert [list(m) for m in sup] == [[True, True, False], [True, True], [True], [True, False, False]]
    windows = [lag.Window(1.0, s, b, m) for s, b, m in zip(stages, bits, sup)]
    wider = lag.grow(windows, [0b0001, 0b0000, 0b0000], lambda h, b: marg[(h, b)], size=2)
    # variable 0 is shared at its own time (stage 0, bit 0): left as it is
    assert [list(w.support) for w in wider] == [[True, True, False], [True, True], [True], [True, False, True]]


@pytest.mark.parametrize("kw", [CASES[0], CASES[4]], ids=["sc3", "sc-d4"])
def test_stage_searches_stopped_early_and_support_growth_stay_proofs(kw, rng, monkeypatch):
    """With every one-stage search stopped at its root (node limit 0), the value at a split is
    at most its enumeration and some stages are reported open; from the own-time support
    alone the ascent grows its support, and its bound is still the enumerated value at the
    split it reports, below the optimum."""
    p = _case(rng, kw, 0.02)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    split = _random_split(info, rng)
    got = window_dual(p, info=info, split=split, iterations=1, settings=Settings(dual_stage_nodes=0))
    want = _enumerated(info, f, const, split)
    assert got.open_stages > 0
    assert got.bound <= want + 1e-10 * abs(want)
    assert window_dual(p, info=info).bound <= opt + 1e-12 * abs(opt)
    monkeypatch.undo()
    # growth: from the own-time support alone, on a problem whose own-time relaxation has a gap
    p = _case(np.random.default_rng(7), dict(structure="single_controller", n=3, H=8, delay=4), 0.02)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    grown = []
    real_grow = lag.grow

    def counting(*a, **k):
        out = real_grow(*a, **k)
        grown.append(sum(int(w.support.sum()) for w in out) - sum(int(w.support.sum()) for w in a[0]))
        return out

    monkeypatch.setattr(lag, "grow", counting)
    got = window_dual(p, info=info, support_size=0)
    assert grown and grown[0] > 0, grown
    want = _enumerated(info, f, const, got.split)
    assert abs(got.bound - want) <= 1e-10 * abs(want)
    assert got.bound <= opt + 1e-12 * abs(opt)


def test_deadlines_of_the_dual(rng, monkeypatch):
    """dual_value gives up (None) once the deadline passes between stages; ascend keeps the
    best complete iteration and uses a stage's proven lower bound where its search stopped
    (closed False); bounded_search runs the dual until 80 % of its limit."""
    windows = [lag.Window(1.0, (0, 1), (0, 0), np.array([True, True])),
               lag.Window(0.5, (1,), (1,), np.array([True]))]

    def slow(h, prices, warm, deadline, exclude=0):
        time.sleep(0.05)
        return 1.0, 1.0, 0, True

    assert lag.dual_value(windows, [np.array([1.0, 0.0]), np.array([0.5])], 2, 0.0, slow,
                          deadline=time.perf_counter() + 0.01) is None
    calls = []

    def open_stage(h, prices, warm, deadline, exclude=0):           # lower 2 below best 3: the lower is used
        calls.append(dict(prices))
        return 2.0, 3.0, 0, False

    r = lag.ascend(windows, 2, 10.0, open_stage, lambda: 20.0, max_iterations=3)
    assert r.bound == 14.0 and r.open_stages == 2 and r.iterations == 3
    assert calls[0] == {0: 1.0} and calls[1] == {1: 0.5}          # the own-time split first
    r = lag.ascend(windows, 2, 10.0, slow, lambda: 20.0, deadline=time.perf_counter() - 1.0)
    assert r.bound == -math.inf and r.iterations == 0
    p = _case(np.random.default_rng(7), dict(structure="single_controller", n=3, H=8, delay=4), 0.02)
    seen = []
    real = bphases.run_dual

    def recording(s, upper, deadline, *a, **k):
        seen.append((time.perf_counter(), deadline, k["finish"]))
        return real(s, upper, deadline, *a, **k)

    monkeypatch.setattr(bphases, "run_dual", recording)
    t0 = time.perf_counter()
    r, st = bounded_search(p, time_limit=40.0, progress=False)
    (t_call, deadline, finish), = seen
    assert t0 < deadline - 32.0 <= t_call                   # t0 + 80 % of 40 s
    assert abs(finish - deadline - 6.0) < 1e-9              # an iteration may run to 95 %
    assert st.dual_iterations > 0 and r.lower_bound >= st.window_bound


@pytest.mark.parametrize("deadline, finish, last, iterations, end", [
    (5.0, 9.0, 0.0, 3, 6.0),      # the third runs past the deadline and counts
    (5.0, None, 0.0, 2, 5.0),     # without finish: the third is cut at its second stage
    (4.5, 9.0, 0.0, 2, 4.0),      # less than half an iteration left: the third does not start
    (5.0, 5.5, 0.0, 2, 4.0),      # it would not end by the finish: it does not start
    (5.0, 4.0, 0.0, 2, 4.0),      # a finish before the deadline counts as the deadline
    (5.0, 9.0, 12.0, 0, 0.0),     # after a 12 s iteration in an earlier ascent: none starts
])
def test_an_iteration_started_in_time_runs_to_its_finish(deadline, finish, last, iterations, end, monkeypatch):
    """An iteration cut by the deadline gives no bound, so its time would be lost: with
    ``finish``, ascend starts an iteration only while the time left before the deadline is
    at least half the last one's and the time left before the finish all of it, and lets a
    started one run until the finish.  On a clock that only the stage searches move (1 s a
    stage, 2 stages, L rising every iteration, a search refusing to start what would end
    past its deadline), iterations end at 2, 4 and 6 s; each case says how many count and
    where the clock stops (the cases' comments).  The result carries the last iteration's
    seconds (2 s).  (Without the rule the first, third, fourth and sixth cases fail.)"""
    clock = _Clock()                # it stands still: the stage searches move it
    clock.now = 0.0
    monkeypatch.setattr(lag, "time", clock)
    windows = [lag.Window(1.0, (0, 1), (0, 0), np.array([True, True])),
               lag.Window(0.5, (1,), (1,), np.array([True]))]
    calls = []

    def solve(h, prices, warm, deadline, exclude=0):
        if deadline is not None and clock.now + 1.0 > deadline:
            return -math.inf, math.inf, 0, False
        clock.now += 1.0
        calls.append((clock.now, deadline))
        it = (len(calls) + 1) // 2
        return 5.0 * (1 - 0.5 ** it), 5.0, (1 - it % 2) if h else it % 2, True

    start = [np.array([0.5, 0.5]), np.array([0.5])]           # inside: the stages' choices move it
    r = lag.ascend(windows, 2, 10.0, solve, lambda: 20.0, deadline=deadline, finish=finish, split=start, last=last)
    assert r.iterations == iterations, (r, calls)
    assert r.seconds == (2.0 if iterations else last)
    if not iterations:
        assert r.bound == -math.inf and not calls and clock.now == end
        return
    assert r.bound == 10.0 + 10.0 * (1 - 0.5 ** iterations)
    assert clock.now == end, (clock.now, calls)
    assert all(d == (deadline if finish is None else max(deadline, finish)) for _, d in calls)


def _label_phases(monkeypatch):
    """bounded_search's phases, each wrapped to write its name in the returned one-item list
    while it runs (the spies of a test read which phase they were called from)."""
    from jcco_jax.search.bounded import engine
    running, real = [None], engine.run_phases

    def labelled(ph):
        def run(ctx, clock):
            running[0] = ph.name
            try:
                return ph.run(ctx, clock)
            finally:
                running[0] = None
        return ph._replace(run=run)

    phases = [labelled(ph) for ph in bphases.PHASES]
    monkeypatch.setattr(engine, "run_phases", lambda ctx, clock, phases=phases: real(ctx, clock, phases))
    return running


def _own_time_costs(p, info, f, const):
    """{frozenset of own-time options: J} for every own-time schedule, from the
    decomposition's tables and the structure's slots (not the search's variables)."""
    price = np.asarray(info.layout.option_cost)
    win = _windows(info)
    opts = sorted(win)
    bit = {(k, s): info.slots[s + 1].index((info.options[k].agent, info.options[k].label_time))
           for k, st in win.items() for s in st}
    out = {}
    for code in range(1 << len(opts)):
        S = [k for i, k in enumerate(opts) if code >> i & 1]
        masks = [0] * info.horizon
        for k in S:
            for s in win[k]:
                masks[s] |= 1 << bit[(k, s)]
        out[frozenset(S)] = const + float(sum(price[k] for k in S)) + sum(f[h, m] for h, m in enumerate(masks))
    return out


def _tree_parts(p, info, split):
    """The dual tree's inputs from the search's internals: windows and shares per variable
    (from a {(option, stage): share} split), the stage solver and the stage values."""
    s = bsetup(p, info)
    const, oracle, variables, tol = s.const, s.oracle, s.variables, s.tol
    shares = bdual.given_split(variables, split)
    windows = [lag.Window(v.price, v.stages, v.bits, x > 0) for v, x in zip(variables, shares)]
    solve = bdual.stage_solver(s, 64, [0], bounded.DUAL_STAGE_NODES)

    def values(items, stages=None):
        oracle.ensure(items)
        return [oracle.get(h, m) for h, m in items]

    return const, variables, windows, shares, solve, values, tol


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_dual_tree_bound_is_below_each_nodes_exact_minimum(kw, rng):
    """At random nodes (observations shared, never shared, free) and random splits, the dual
    tree's bound is at most the exact minimum over the node's own-time schedules
    (enumerated from the decomposition's tables) within 1e-9 relative, and is the exact cost
    where no observation is free; every node the tree expands (children computed by its
    shortcuts, not from scratch) is below its exact minimum too, and at its leaves within
    H + 1 tolerances of it (so a child's bound 1 % high fails)."""
    p = _case(rng, kw, 0.05)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    costs = _own_time_costs(p, info, f, const)
    price = np.asarray(info.layout.option_cost)
    own = {(k, st[0]): float(price[k]) for k, st in _windows(info).items()}
    for split in [own, _random_split(info, rng), _random_split(info, rng)]:
        c0, variables, windows, shares, solve, values, tol = _tree_parts(p, info, split)
        assert abs(c0 - const) <= 1e-12 * abs(const)
        opt_of = lambda IN, OUT: min(J for S, J in costs.items() if IN <= S and not (S & OUT))
        opts = [v.option for v in variables]
        scale = max(abs(J) for J in costs.values())
        draws = [np.ones(len(variables), int), np.full(len(variables), 2), rng.integers(1, 3, size=len(variables))]
        for r in draws + [rng.integers(0, 3, size=len(variables)) for _ in range(12)]:   # 0 free, 1 shared, 2 never
            IN = frozenset(j for j in range(len(variables)) if r[j] == 1)
            OUT = frozenset(j for j in range(len(variables)) if r[j] == 2)
            L = lag.node_value(windows, shares, info.horizon, c0, solve, IN, OUT).bound
            want = opt_of(frozenset(opts[j] for j in IN), frozenset(opts[j] for j in OUT))
            assert L <= want + 1e-9 * scale, (L, want)
            if not (r == 0).any():
                assert abs(L - want) <= (info.horizon + 1) * tol + 1e-12 * scale, (L, want)
        seen = []
        got = lag.branch(windows, shares, info.horizon, c0, solve, lambda: math.inf, values,
                         on_node=lambda IN, OUT, sets, L: seen.append((IN, OUT, L)), max_nodes=60)
        assert len(seen) > 1
        for IN, OUT, L in seen:
            want = opt_of(frozenset(opts[j] for j in IN), frozenset(opts[j] for j in OUT))
            assert L <= want + 1e-9 * scale, (IN, OUT, L, want)
            # the shortcuts' bound is the node's own (every stage search closes here): an
            # interior node's bound 1 % off fails
            fresh = lag.node_value(windows, shares, info.horizon, c0, solve, IN, OUT).bound
            assert abs(L - fresh) <= 2 * (info.horizon + 1) * tol + 1e-9 * scale, (IN, OUT, L, fresh)
        opt = min(costs.values())
        assert got.bound <= opt + 1e-9 * scale
        # pruning at the optimum: the tree closes, its bound within its tolerances of it
        target = (info.horizon + 1) * tol
        got = lag.branch(windows, shares, info.horizon, c0, solve, lambda: opt, values, target=target)
        assert got.closed and got.open == 0
        assert opt - target - 1e-12 * scale <= got.bound <= opt + 1e-9 * scale, (got.bound, opt)


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_dual_tree_proves_the_optimum_after_a_short_dual(kw, rng, monkeypatch):
    """With the ascent cut to one iteration, bounded_search's dual tree raises the floor and
    the search proves the decomposition's optimum; where the dual left a gap the tree ran
    (singular, sc-d4 and tb3; on the others the own-time relaxation closed it and no dual
    ran), and its bound is between the dual's and the optimum; with the tree stopped at
    once the raw bound stays below the optimum."""
    p = _case(rng, kw, 0.02)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    r, st = bounded_search(p, info=info, time_limit=None, progress=False, settings=Settings(dual_iterations=1))
    assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt), (r.best_total, opt)
    assert st.dual_iterations <= 1
    if st.dual_iterations and st.window_bound < opt - 1e-9 * abs(opt):     # the dual left a gap: the tree ran
        assert st.dual_tree_nodes > 0
    if st.dual_tree_nodes:
        assert st.window_bound - 1e-12 * abs(opt) <= st.dual_tree_bound <= opt + 1e-12 * abs(opt)

    r, st = bounded_search(p, info=info, time_limit=None, progress=False, max_nodes=1, batch_nodes=1,
                           settings=Settings(dual_iterations=1, dual_tree_nodes=1))
    assert r.lower_bound <= opt + 1e-12 * abs(opt)



@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_small_problems_and_the_relaxations_iteration_keep_the_proofs(kw, rng, monkeypatch):
    """With the stage oracle's small problems forced on (the one-stage searches' values from
    their reduced problems, the support's and the dual tree's estimates from the precision),
    the search proves the decomposition's optimum.  The window dual's first iteration is the
    own-time relaxation's searches (docs/bounded.md): with one iteration the dual's bound is
    the relaxation's exactly, at most L at the own-time split (enumerated from the tables)
    and within the stages' tolerances of it (a term 1 % high fails).  That part runs at a
    price (0.1) where the own-time relaxation leaves a gap on all six problems, so the dual
    runs on every case (asserted; at 0.02 the relaxation closes three of them and no dual
    runs there), and that iteration solves no stage search of its own (a dual that re-solves
    the relaxation's stages fails)."""
    _force_small(monkeypatch)
    p = _case(rng, kw, 0.02)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    r, st = bounded_search(p, info=info, time_limit=None, progress=False)
    assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt), (r.best_total, opt)
    p = p._replace(alpha=tuple(0.1 for _ in p.alpha))
    info = jcco_jax.compile_structure(p)            # the options' prices change
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    f, const = _exact_tables(p, info), _const(p, info)
    price = np.asarray(info.layout.option_cost)
    own = _enumerated(info, f, const, {(k, st[0]): float(price[k]) for k, st in _windows(info).items()})
    assert own < opt - 1e-9 * abs(opt)              # a gap the relaxation leaves: the dual runs
    real_solver, dual_solves = bdual.stage_solver, []

    def counting_solver(*a, **k):                   # the dual's (and the dual tree's) stage searches
        solve = real_solver(*a, **k)

        def counted(*b, **kw):
            dual_solves.append(bphases_running[0])
            return solve(*b, **kw)
        return counted

    bphases_running = _label_phases(monkeypatch)
    monkeypatch.setattr(bdual, "stage_solver", counting_solver)
    r, st = bounded_search(p, info=info, time_limit=None, progress=False, settings=Settings(dual_iterations=1))
    assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt)
    assert own - 1e-9 * abs(opt) <= st.relaxation_bound <= own + 1e-12 * abs(opt)
    assert st.dual_iterations == 1, st
    assert "window dual" not in dual_solves         # its one iteration taken whole from the relaxation
    assert st.window_bound == st.relaxation_bound, (st.window_bound, st.relaxation_bound, own)


def _covers(reduced, it):
    """Whether (h, sigma) lies between the base and base + var that ``reduced`` gives stage h."""
    h, sg = it
    if not reduced or h not in reduced:
        return False
    base, var = reduced[h]
    return sg & base == base and not sg & ~(base | var)


def _one_sided(near, it):
    """Whether (h, sigma) adds slots to its stage's center in ``near`` or removes some, not
    both (a greedy's flip)."""
    h, sg = it
    if not near or h not in near:
        return False
    return (sg & ~near[h] == 0) != (near[h] & ~sg == 0)


def test_one_stage_searches_take_their_values_from_reduced_problems(monkeypatch):
    """docs/bounded.md, "Stage values of one-stage searches": the own-time relaxation's, the
    window dual's and the dual tree's one-stage searches compute their stage values from
    reduced problems (Sigma_h conditioned on the search's base once, restricted to the
    state, the free columns and the variable slots' components), and so do the greedy's
    flips ("The greedy's flips"), and the dual tree's branching values where Sigma_h's
    precision gives no estimate (its single flips of the node's minimisers).  Spied in one
    search with the small problems forced on at this size and the estimates off (single
    controller, delay 4, H = 8, two dual iterations so that each of the phases computes
    values of its own, a first support of 2 slots so that the tree flips slots its stage
    searches share free): each of the four computes values through a reduced record with its
    base; the greedy and the dual tree price flips of their centers from those records; no
    value that the call's (base, var) covers, and no flip of a center, is computed by the
    one-pass program (nor a flip by the sparse path);
    and every value the reduced path computed equals the one-pass program's (a fresh oracle
    with the small problems off, 1e-12 of the largest value).  At the default thresholds the same search computes none
    through them (Z_h has 9 components here, below 2 x REDUCED_MIN)."""
    from jcco_jax.search import stage as stage_mod
    _force_small(monkeypatch)
    monkeypatch.setattr(stage_mod, "_ESTIMATE_MAX", 0)      # no estimate: the tree's flips computed
    p = _case(np.random.default_rng(7), dict(structure="single_controller", n=3, H=8, delay=4), 0.02)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    running = _label_phases(monkeypatch)
    Oracle = stage_mod.StageOracle
    real_ensure, real_run, real_reduced_run = Oracle.ensure, Oracle._run, Oracle._reduced_run
    active, centers, one_pass, reduced_vals, oracles, flips_elsewhere = [None], [None], [], {}, [], []
    flip_phases = set()
    near_items = []

    def ensure(self, items, deadline=None, strict=True, reduced=None, near=None):
        if self not in oracles:
            oracles.append(self)
        active[0], centers[0] = reduced, near
        if near and running[0] == "dual tree":
            near_items.extend((h, sg, near[h]) for h, sg in items if h in near)
        try:
            return real_ensure(self, items, deadline, strict, reduced, near)
        finally:
            active[0], centers[0] = None, None

    def run(self, part, size):
        one_pass.extend((running[0], it, _covers(active[0], it) or _one_sided(centers[0], it)) for it in part)
        return real_run(self, part, size)

    def reduced_run(self, owner, r):
        inner = real_reduced_run(self, owner, r)

        def spied(part, size):
            vals = inner(part, size)
            for it, v in zip(part, vals):
                reduced_vals[it] = (running[0], owner[it].full, owner[it].base, float(v))
                if owner[it].full and _one_sided(centers[0], it):
                    flips_elsewhere.append(it)           # a flip not from its group's record
                elif _one_sided(centers[0], it):
                    flip_phases.add(running[0])
            return vals
        return spied

    monkeypatch.setattr(Oracle, "ensure", ensure)
    monkeypatch.setattr(Oracle, "_run", run)
    monkeypatch.setattr(Oracle, "_reduced_run", reduced_run)
    r, st = bounded_search(p, info=info, time_limit=None, progress=False, settings=Settings(dual_iterations=2, support_size=2))
    assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt)
    assert st.dual_iterations == 2 and st.dual_tree_nodes > 0, st
    for phase in ("relaxation", "greedy", "window dual", "dual tree"):
        based = [it for it, (ph, full, base, _) in reduced_vals.items() if ph == phase and not full]
        assert based and any(reduced_vals[it][2] for it in based), phase        # a record with a base
    assert not [x for x in one_pass if x[2]], [x for x in one_pass if x[2]][:5]
    assert not flips_elsewhere, flips_elsewhere[:5]
    assert flip_phases == {"greedy", "dual tree"}, flip_phases
    assert near_items and all(bin(sg ^ c).count("1") == 1 for _, sg, c in near_items), near_items[:5]        # flips of centers: both price them so
    # the values against the one-pass program
    oracle, = oracles
    ref = stage_mod.StageOracle(oracle.data, oracle.m)
    ref.small = False
    items = sorted(reduced_vals)
    real_ensure(ref, items)
    want = np.array([ref.cache[it] for it in items])
    got = np.array([reduced_vals[it][3] for it in items])
    assert np.array_equal(got, [oracle.cache[it] for it in items])          # what the searches read
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.max(np.abs(want)))
    # at the default thresholds nothing here is small enough to gain
    monkeypatch.setattr(stage_mod, "REDUCED_MIN", 64)
    monkeypatch.setattr(stage_mod, "REDUCED_SHARE", 0.5)
    reduced_vals.clear()
    r, st = bounded_search(p, info=info, time_limit=None, progress=False, settings=Settings(dual_iterations=2))
    assert r.proven_optimal and not reduced_vals and oracle.data.Sigma.shape[-1] < 2 * stage_mod.REDUCED_MIN


@pytest.mark.parametrize("case", ["sc-d4-H8", "tb3"])
def test_relaxation_stopped_by_its_deadline_leaves_the_dual_a_proof(case, monkeypatch):
    """The own-time relaxation stopped by its deadline (a fake clock: its deadline k reads of
    the clock after it starts, for k from 0 to past what it needs, the rest of the search
    unlimited), its open searches' bounds become the window dual's first iteration: every
    bound the search reports (the relaxation's, the dual's, the dual tree's, the answer's)
    stays at most the decomposition's optimum, the dual runs wherever the relaxation was
    stopped, with one iteration the dual's bound is the stopped relaxation's value, and the
    certificate rule holds (proven exactly where the printed bound meets the printed cost
    within GAP_RTOL, and then the cost is the optimum), both run to proof and stopped early
    (one dual iteration, one dual-tree node, the tree search's deadline at once)."""
    from jcco_jax import certificate as cert
    from jcco_jax.search import perspective, stage as stage_mod
    from jcco_jax.search.bounded import clock as bclock, engine
    if case == "tb3":
        p = _case(np.random.default_rng(3), dict(structure="turn_based", n=3, H=5, dx=2), 0.1)
    else:
        p = _case(np.random.default_rng(7), dict(structure="single_controller", n=3, H=8, delay=4), 0.02)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    tol = 1e-12 * abs(opt)
    bounded_search(p, info=info, time_limit=None, progress=False)        # compiled before the clock is faked
    fake = _Clock(tick=1e-6)        # every deadline of the search a number of reads away
    for mod in (bclock, stage_mod, lag, perspective):
        monkeypatch.setattr(mod, "time", fake)
    real_run_phases, reads, relax = engine.run_phases, {}, []

    def with_reads(ph):                             # the phase's deadline reads[name] reads away
        def run(ctx, clock):
            if ph.name not in reads:
                return ph.run(ctx, clock)
            t0 = fake.now
            f = ph.run(ctx, clock._replace(deadline=fake.now + (reads[ph.name] + 0.5) * fake.tick))
            if ph.name == "relaxation":
                relax.append((f, round((fake.now - t0) / fake.tick)))
            return f
        return ph._replace(run=run)

    phases = [with_reads(ph) for ph in bphases.PHASES]
    monkeypatch.setattr(engine, "run_phases", lambda ctx, clock, phases=phases: real_run_phases(ctx, clock, phases))
    reads["relaxation"] = 10 ** 9                   # unlimited: how many reads the relaxation makes
    r, st = bounded_search(p, info=info, time_limit=1e6, progress=False)
    (free, need), = relax
    assert free.detail.open_stages == 0 and r.proven_optimal
    stopped = 0
    for k in sorted(set(range(need + 3)) | {21, 55}):
        for early in (False, True):
            reads.clear()
            reads["relaxation"] = k
            if early:
                reads["tree search"] = 0
            settings = Settings(dual_iterations=1, dual_tree_nodes=1) if early else Settings()
            relax.clear()
            r, st = bounded_search(p, info=info, time_limit=1e6, progress=False, settings=settings)
            (f, _), = relax
            stopped += f.detail.open_stages > 0
            for b in (r.lower_bound, st.relaxation_bound, st.window_bound, st.dual_tree_bound, f.detail.bound):
                assert b <= opt + tol, (k, b, opt)
            if f.detail.open_stages:                # stopped before its proof: the dual runs from it
                assert st.dual_iterations > 0, (k, st)
                if early:
                    assert st.window_bound == f.detail.bound, (k, st.window_bound, f.detail)
            assert r.best_total >= opt - tol and r.lower_bound <= r.best_total
            assert r.proven_optimal == cert.proven(r.lower_bound, r.best_total), (k, r.lower_bound, r.best_total)
            if r.proven_optimal:
                assert abs(r.best_total - opt) <= cert.GAP_RTOL * abs(opt), (k, r.best_total, opt)
            else:
                assert early, (k, r.lower_bound, r.best_total, opt)
    assert stopped >= 8, stopped                    # most of the deadlines stopped the relaxation


def test_dual_tree_runs_and_raises_the_bound(rng, monkeypatch):
    """On a problem whose one-iteration dual leaves a gap, the tree expands nodes and its
    bound is above the dual's (a tree that did nothing fails here)."""
    p = _case(np.random.default_rng(7), dict(structure="single_controller", n=3, H=8, delay=4), 0.02)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    r, st = bounded_search(p, info=info, time_limit=None, progress=False, settings=Settings(dual_iterations=1))
    assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt)
    assert st.dual_tree_nodes > 0
    assert st.window_bound < opt - 1e-6 * abs(opt)
    assert st.dual_tree_bound <= opt + 1e-12 * abs(opt)
    assert st.dual_tree_bound > st.window_bound + 0.5 * (opt - st.window_bound), (st.window_bound, st.dual_tree_bound, opt)


def test_dual_tree_stopped_anywhere_keeps_a_proof(rng):
    """A stage solver that gives up (the deadline) after k calls, for every k, and stage
    values that give up: the tree's bound stays between nothing and the optimum (a node
    lost from the heap, or a stage's give-up taken as a value, fails)."""
    p = _case(np.random.default_rng(7), dict(structure="single_controller", n=3, H=8, delay=4), 0.02)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    opt = min(_own_time_costs(p, info, f, const).values())
    price = np.asarray(info.layout.option_cost)
    own = {(k, st[0]): float(price[k]) for k, st in _windows(info).items()}
    c0, variables, windows, shares, solve, values, tol = _tree_parts(p, info, own)
    full = lag.branch(windows, shares, info.horizon, c0, solve, lambda: opt, values, target=(info.horizon + 1) * tol)
    root = lag.node_value(windows, shares, info.horizon, c0, solve).bound
    assert full.closed and root < opt - 1e-6 * abs(opt)
    calls = []

    def counted(*a, **k):
        calls.append(1)
        return solve(*a, **k)

    lag.branch(windows, shares, info.horizon, c0, counted, lambda: opt, values, target=(info.horizon + 1) * tol)
    for k in sorted(set(np.linspace(info.horizon, len(calls), 12).astype(int))):
        n = [0]

        def gives_up(*a, **kw):
            n[0] += 1
            return (-math.inf, math.inf, 0, False) if n[0] > k else solve(*a, **kw)

        got = lag.branch(windows, shares, info.horizon, c0, gives_up, lambda: opt, values,
                         target=(info.horizon + 1) * tol)
        assert root - 1e-9 * abs(opt) <= got.bound <= opt + 1e-9 * abs(opt), (k, got, root, opt)
        assert not got.closed or k >= len(calls)
    got = lag.branch(windows, shares, info.horizon, c0, solve, lambda: opt, lambda items, stages=None: None,
                     target=(info.horizon + 1) * tol)
    assert got.nodes == 0 and abs(got.bound - root) <= 1e-9 * abs(opt)


def test_ascent_stops_when_its_rise_slows(monkeypatch):
    """ascend's progress rule (k, fraction): a bound that stops rising stops the ascent after
    k + 1 iterations, marked stalled; one that closes half its gap each iteration runs on;
    without the rule the flat bound runs until its step has shrunk (not stalled).  Plain
    steps: the stage values here ignore the split, and the deflected second step keeps the
    split where the third iteration's minimisers give a zero supergradient, where the ascent
    rightly stops (no step raises a concave L there) after 3 iterations."""
    monkeypatch.setattr(lag, "DEFLECTION", 0.0)
    windows = [lag.Window(1.0, (0, 1), (0, 0), np.array([True, True])),
               lag.Window(0.5, (1,), (1,), np.array([True]))]

    def flat(h, prices, warm, deadline, exclude=0):
        return 1.0, 1.0, 0, True

    r = lag.ascend(windows, 2, 10.0, flat, lambda: 20.0, progress=(4, 0.1))
    assert r.stalled and r.iterations == 5 and r.bound == 12.0
    r = lag.ascend(windows, 2, 10.0, flat, lambda: 20.0)
    assert not r.stalled and r.iterations > 10
    calls = [0]

    def halving(h, prices, warm, deadline, exclude=0):              # L = 10 + 10 (1 - 2^-it)
        calls[0] += 1
        it = (calls[0] + 1) // 2
        own = it % 2                                     # stage 0 or stage 1 shares: a step
        return 5.0 * (1 - 0.5 ** it), 5.0, (1 - own) if h else own, True

    r = lag.ascend(windows, 2, 10.0, halving, lambda: 20.0, progress=(4, 0.1), max_iterations=12,
                   split=[np.array([0.5, 0.5]), np.array([0.5])])
    assert not r.stalled and r.iterations == 12


def test_progress_rule_near_its_threshold_and_in_the_search(monkeypatch):
    """A bound that closes 9.5 % of its gap every 4 iterations stalls under (4, 0.1); one that
    closes 10.5 % runs on (the fraction, and the gap it is taken of, the one 4 iterations
    before, are pinned); with no finite schedule cost it never stalls; bounded_search
    passes DUAL_PROGRESS, and a stalled ascent grows the support by STALL_GROW_SIZE slots
    per stage (by default; with ``Settings(stall_grow=0)`` it ends the dual without growing
    it).  Plain steps: the stage values here ignore the split (as in the test above)."""
    default = lag.DEFLECTION
    monkeypatch.setattr(lag, "DEFLECTION", 0.0)
    windows = [lag.Window(1.0, (0, 1), (0, 0), np.array([True, True])),
               lag.Window(0.5, (1,), (1,), np.array([True]))]
    start = [np.array([0.5, 0.5]), np.array([0.5])]
    for closed, stalls in ((0.095, True), (0.105, False)):
        r4 = (1 - closed) ** 0.25                        # gap after it iterations: 8 r4^it
        calls = [0]

        def shrinking(h, prices, warm, deadline, exclude=0):
            calls[0] += 1
            it = (calls[0] - 1) // 2
            own = it % 2
            return (10.0 - 8.0 * r4 ** it) / 2, 5.0, (1 - own) if h else own, True

        r = lag.ascend(windows, 2, 10.0, shrinking, lambda: 20.0, progress=(4, 0.1), max_iterations=14, split=start)
        assert r.stalled == stalls and r.iterations == (5 if stalls else 14), (closed, r.iterations)
    # no finite schedule cost: never stalled
    calls = [0]

    def flat(h, prices, warm, deadline, exclude=0):
        calls[0] += 1
        own = ((calls[0] - 1) // 2) % 2
        return 1.0, 1.0, (1 - own) if h else own, True

    r = lag.ascend(windows, 2, 10.0, flat, lambda: math.inf, progress=(4, 0.1), max_iterations=9, split=start)
    assert not r.stalled and r.iterations == 9
    # the search's wiring, with the default steps
    monkeypatch.setattr(lag, "DEFLECTION", default)
    p = _case(np.random.default_rng(7), dict(structure="single_controller", n=3, H=8, delay=4), 0.02)
    seen, grown = [], []
    real_run, real_ascend = bphases.run_dual, lag.ascend

    def recording(*a, **k):
        seen.append(k.get("progress"))
        return real_run(*a, **k)

    def stalled(windows, H, const, solve, upper, deadline, target, max_iterations, *a, **k):
        return real_ascend(windows, H, const, solve, upper, deadline, target, 2, *a, **k)._replace(stalled=True)

    def unchanged(windows, sets, marginal, size):          # the support as it was: the dual ends
        grown.append(size)
        return windows

    monkeypatch.setattr(bphases, "run_dual", recording)
    monkeypatch.setattr(lag, "ascend", stalled)
    monkeypatch.setattr(lag, "grow", unchanged)
    for settings, sizes in ((Settings(), [lag.STALL_GROW_SIZE]), (Settings(stall_grow=0), [])):
        seen.clear(), grown.clear()
        r, st = bounded_search(p, time_limit=None, progress=False, settings=settings)
        assert seen == [bounded.DUAL_PROGRESS] and grown == sizes and st.dual_iterations == 2, (grown, st)
        assert r.proven_optimal


@pytest.mark.parametrize("kw", [dict(structure="single_controller", n=3, H=8, delay=4),
                                dict(structure="turn_based", n=3, H=6, dx=2)], ids=["sc-d4", "tb3"])
def test_a_stall_grows_the_support_and_the_ascent_resumes(kw, monkeypatch):
    """From the own-time support, every ascent cut to two iterations and every other one
    made to stall: the dual grows by ``stall_grow`` slots per stage after a stall and by
    GROW_SIZE after another stop, each ascent on a strictly wider support than the last,
    until a growth adds no slot; each resumed ascent starts from the best split so far, the
    bound is the best ascent's and the iterations their sum, and the cap on iterations holds
    across resumes; the bound is L enumerated from the decomposition's tables at the split it
    reports (1e-9 relative) and at most the decomposition's optimum; every cost times 1e-13
    and 1e13 gives the same supports and unit times the bound; and the search proves that
    optimum.  (From a sceptical review: a dual ending at the first stall, growing by 2
    at a stall or by the stall's size at another stop, growing once only, or from the first
    support, resuming from the first split, or ignoring the cap fails here.)"""
    p = _case(np.random.default_rng(11), kw, 0.02)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    s = bsetup(p, info)
    real_ascend, real_grow = lag.ascend, lag.grow
    log = dict(masks=[], starts=[], caps=[], got=[], sizes=[], changed=[], lasts=[], finish=[])

    def stalled(windows, H, const, solve, upper, deadline, target, max_iterations, *a, **k):
        log["masks"].append([w.support.copy() for w in windows])
        log["lasts"].append(k["last"]), log["finish"].append(k["finish"])
        log["starts"].append(k["split"]), log["caps"].append(max_iterations)
        got = real_ascend(windows, H, const, solve, upper, deadline, target, min(2, max_iterations), *a, **k)
        log["got"].append(got)
        return got._replace(stalled=len(log["got"]) % 2 == 1)      # stalls on ascents 1, 3, 5, ...

    def grow(windows, sets, marginal, size):
        out = real_grow(windows, sets, marginal, size)
        log["sizes"].append(size)
        log["changed"].append(any((a.support != b.support).any() for a, b in zip(out, windows)))
        return out

    monkeypatch.setattr(lag, "ascend", stalled)
    monkeypatch.setattr(lag, "grow", grow)
    run = bdual.run_dual(s, lambda: opt, None, 0.0, support_size=0, progress=(8, 0.1), stall_grow=1, finish=1e9)
    got, n = log["got"], len(log["got"])
    assert n >= 3, n
    for a, b in zip(log["masks"], log["masks"][1:]):
        assert all((x <= y).all() for x, y in zip(a, b)) and any((x < y).any() for x, y in zip(a, b))
    assert log["sizes"] == [1 if i % 2 == 0 else lag.GROW_SIZE for i in range(n)], log["sizes"]
    assert log["changed"] == [True] * (n - 1) + [False]
    for i in range(1, n):
        best = max(got[:i], key=lambda g: g.bound)
        assert all(np.array_equal(x, y) for x, y in zip(log["starts"][i], best.split)), i
    assert run.dual.bound == max(g.bound for g in got) and run.dual.iterations == sum(g.iterations for g in got)
    carried = 0.0
    for i in range(n):              # each resumed ascent knows the last iteration's seconds (its start rule)
        assert log["lasts"][i] == carried, (i, log["lasts"])
        carried = got[i].seconds or carried
    assert carried > 0 and log["finish"] == [1e9] * n
    want = _enumerated(info, f, const, bdual.split_dict(s.variables, run.dual.split))
    assert abs(run.dual.bound - want) <= 1e-9 * abs(want), (run.dual.bound, want)
    assert run.dual.bound <= opt + 1e-9 * abs(opt)
    masks = log["masks"]
    for unit in (1e-13, 1e13):                             # the same growths and unit times the bound
        for key in log:
            log[key] = []
        P = p.params
        q = p._replace(params=P._replace(Q1=np.asarray(P.Q1) * unit, Q2=np.asarray(P.Q2) * unit),
                       alpha=tuple(float(a) * unit for a in p.alpha))
        scaled = bdual.run_dual(bsetup(q, jcco_jax.compile_structure(q)), lambda: unit * opt, None, 0.0,
                                support_size=0, progress=(8, 0.1), stall_grow=1)
        assert len(log["masks"]) == len(masks) and all(
            all(np.array_equal(x, y) for x, y in zip(a, b)) for a, b in zip(log["masks"], masks)), unit
        assert abs(scaled.dual.bound - unit * run.dual.bound) <= 1e-9 * unit * abs(run.dual.bound), unit
    for key in log:
        log[key] = []
    capped = bdual.run_dual(s, lambda: opt, None, 0.0, support_size=0, progress=(8, 0.1), stall_grow=1,
                            max_iterations=5)
    done = [sum(g.iterations for g in log["got"][:i]) for i in range(len(log["got"]))]
    assert log["caps"] == [5 - d for d in done] and capped.dual.iterations == 5, (log["caps"], capped.dual.iterations)
    monkeypatch.undo()
    r, _ = bounded_search(p, info=info, time_limit=None, progress=False)
    assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt)


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_wrong_estimates_only_reorder_the_search(kw, rng, monkeypatch):
    """The stage oracle's precision estimates only rank (the support, the dual tree's
    branching): made wrong by up to +-50 % of the stage values' scale, with the small problems
    forced on, every bound stays at most the decomposition's optimum and a proof is still of
    the optimum (an estimate stored in the memo or read by a bound fails here)."""
    from jcco_jax.search import stage as stage_mod
    _force_small(monkeypatch)
    real = stage_mod.StageOracle.estimates
    noise = np.random.default_rng(5)
    called = []

    def wrong(self, items, deadline=None):
        out = real(self, items, deadline)
        called.append(len(out))
        return {k: v * (1.0 + noise.uniform(-0.5, 0.5)) for k, v in out.items()}

    monkeypatch.setattr(stage_mod.StageOracle, "estimates", wrong)
    p = _case(rng, kw, 0.02)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    for settings in (Settings(), Settings(dual_iterations=1)):
        r, st = bounded_search(p, info=info, time_limit=None, progress=False, settings=settings)
        for b in (r.lower_bound, st.relaxation_bound, st.window_bound, st.dual_tree_bound):
            assert b <= opt + 1e-12 * abs(opt), (b, opt)
        assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt), (r.best_total, opt)
    if not sum(called):      # the bounds above held; but no estimate applied to change them
        pytest.skip("no estimate applies here (Sigma_h not positive definite, or Z_h too small)")


def test_polyak_steps_are_deflected_where_they_turn_back(rng, monkeypatch):
    """The deflection (Camerini, Fratta and Maffioli): where the supergradient d points away
    from the last direction p, the step goes along d + 1.5 (-<d, p> / ||p||^2) p, which no
    longer points away from p and keeps each variable's sum 0 over its support (so the
    projection still gives a split of each price); unchanged where they agree, where there
    is no last direction, or with the deflection off.  The ascent's splits stay valid and its
    bound is L at its split either way (enumerated)."""
    for _ in range(30):
        dirs, prev = [], []
        for _ in range(int(rng.integers(1, 6))):
            m = rng.random(int(rng.integers(1, 5))) < 0.7
            m[0] = True
            d, p = (np.where(m, x - x[m].mean(), 0.0) for x in rng.normal(size=(2, len(m))))
            dirs.append(d)
            prev.append(p)
        dot = sum(float(a @ b) for a, b in zip(dirs, prev))
        pn = sum(float(b @ b) for b in prev)
        norm = sum(float(a @ a) for a in dirs)
        got, got_norm = lag._deflect(dirs, norm, prev)
        if dot < 0:
            for g, a, b in zip(got, dirs, prev):
                np.testing.assert_allclose(g, a + lag.DEFLECTION * (-dot / pn) * b, rtol=1e-12, atol=1e-15)
                assert abs(g.sum()) <= 1e-12
            assert sum(float(g @ b) for g, b in zip(got, prev)) >= -1e-12 * pn
            assert math.isclose(got_norm, sum(float(g @ g) for g in got), rel_tol=1e-12)
        else:
            assert all(g is a for g, a in zip(got, dirs)) and got_norm == norm
        same, same_norm = lag._deflect(dirs, norm, None)
        assert same is dirs and same_norm == norm
    # directions turned straight back: d + p = 0 at DEFLECTION = 1, so d itself (no zero norm)
    monkeypatch.setattr(lag, "DEFLECTION", 1.0)
    d = [np.array([1.0, -1.0]), np.array([0.5, 0.0, -0.5])]
    dn = sum(float(x @ x) for x in d)
    back, back_norm = lag._deflect(d, dn, [-x for x in d])
    assert back is d and back_norm == dn
    # ... and the step goes along d itself
    w = [lag.Window(1.0, (0, 1), (0, 0), np.array([True, True]))]
    lam, sets = [np.array([0.5, 0.5])], [1, 0]                # stage 0 shares, stage 1 does not
    raw, _ = lag._supergradient(w, lam, sets)
    new, direction = lag._polyak_step(w, lam, sets, 1.0, 1.0, 2.0, 0.0, [-x for x in raw])
    assert np.array_equal(direction[0], raw[0]) and raw[0].any()
    assert np.all(new[0] >= 0) and math.isclose(new[0].sum(), 1.0, rel_tol=1e-12)
    monkeypatch.setattr(lag, "DEFLECTION", 0.0)
    off, off_norm = lag._deflect(d, dn, [-x for x in d])
    assert off is d and off_norm == dn
    p = _case(np.random.default_rng(7), dict(structure="single_controller", n=3, H=8, delay=4), 0.02)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    real_step, real_value = lag._polyak_step, lag.dual_value
    for deflection in (0.0, 1.5):
        monkeypatch.setattr(lag, "DEFLECTION", deflection)
        steps, splits = [], []

        def step_spy(windows, lam, sets, scale, L, ub, target, prev=None):
            out = real_step(windows, lam, sets, scale, L, ub, target, prev)
            steps.append((windows, [x.copy() for x in lam], sets, scale, L, ub, target, prev, out))
            return out

        def value_spy(windows, split, *a, **k):
            splits.append((windows, [x.copy() for x in split]))
            return real_value(windows, split, *a, **k)

        monkeypatch.setattr(lag, "_polyak_step", step_spy)
        monkeypatch.setattr(lag, "dual_value", value_spy)
        got = window_dual(p, info=info)
        assert abs(got.bound - _enumerated(info, f, const, got.split)) <= 1e-10 * abs(opt)
        assert got.bound <= opt + 1e-12 * abs(opt)
        # every split the ascent computes L at is a split of each price over its support
        assert len(splits) > 2
        for windows, split in splits:
            for wi, x in zip(windows, split):
                assert np.all(x >= 0) and np.all(x[~wi.support] == 0)
                assert abs(x.sum() - wi.price) <= 1e-12 * wi.price
        # each step: the last step's direction passed on, the move (room / ||d'||^2) d' projected
        linked = bent_steps = 0
        for i, (windows, lam, sets, scale, L, ub, target, prev, (new, direction)) in enumerate(steps):
            raw, raw_norm = lag._supergradient(windows, lam, sets)
            want, _ = lag._deflect(raw, raw_norm, prev)
            bent_steps += want is not raw
            assert direction is not None and all(np.array_equal(a, b) for a, b in zip(direction, want))
            size = scale * max(ub - L, target, 1e-12 * abs(L)) / sum(float(x @ x) for x in want)
            for wi, x, dx, y in zip(windows, lam, want, new):
                np.testing.assert_allclose(y, lag.project_split(x + size * dx, wi.price, wi.support) if dx.any() else x,
                                           rtol=0, atol=1e-15 * wi.price)
            if prev is not None:
                assert i > 0 and prev is steps[i - 1][-1][1]
                linked += 1
        assert len(steps) > 2 and linked >= len(steps) // 2
        assert (bent_steps > 0) == (deflection > 0)         # this instance turns back at least once
