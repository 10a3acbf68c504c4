"""The bounded search (branch and bound, certified bounds) and the stage oracle it uses.

Oracles: the decomposition's subset-lattice tables (a different conditioning order and
code path) for the stage values, the decomposition's dynamic program for the optimum, the
NumPy Ho-Chu reference (tests/reference.py, no library code) for the reported schedule's
cost, and a NumPy centralized Kalman filter + LQR for the full-sharing cost.
"""

import functools
import itertools
import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax
from jcco_jax import certificate as cert
from jcco_jax._numerics import as_jax
from jcco_jax.search.bounded import bounded_search, node_bounds
from jcco_jax.core.lqr import centralized_riccati as lqr_riccati
from jcco_jax.core.team import (decomposition_tables, max_slots, stage_index,
                                stage_value_tables)
from jcco_jax.search.stage import StageOracle, stage_data, stage_values
from problems import random_problem
from reference import all_schedule_costs, centralized_riccati, ho_chu

CASES = [
    dict(structure="one_step_delay", n=3, H=4),
    dict(structure="one_direction_one_step_delay", n=3, H=4),
    dict(structure="single_controller", n=3, H=5, delay=3),
    dict(structure="turn_based", n=3, H=5),
    dict(structure="release", n=3, H=4),
    dict(structure="one_step_delay", n=2, H=3, dx=2, dys=[2, 1], dus=[1, 2]),
    dict(structure="single_controller", n=2, H=4, delay=2, dx=2, singular=True),
]
IDS = ["osd", "odosd", "sc3", "tb", "release", "vector", "singular"]


def _case(rng, kw, alpha):
    kw = dict(kw)
    return random_problem(rng, kw.pop("structure"), alpha=alpha, **kw)


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_bounded_equals_decomposition_and_ho_chu(kw, rng):
    """Per structure: the stage oracle equals the decomposition's tables on every state, and
    the bounded search proves the decomposition's optimum at two prices, its schedule
    re-costed by Ho-Chu; stopped early at either price, it bounds the optimum."""
    p = _case(rng, kw, 0.1)
    info = jcco_jax.compile_structure(p)
    const, data = stage_data(p, info)
    oracle = StageOracle(data, max_slots(info))
    tab = decomposition_tables(info, p.alpha)
    params = as_jax(p.params)
    _, Lam, K = lqr_riccati(params)
    c2, f = stage_value_tables(params, as_jax(info.layout), stage_index(info, tab, Lam, K))
    f = np.asarray(f)
    items = [(h, s) for h in range(info.horizon) for s in range(1 << len(info.slots[h + 1]))]
    got = oracle.values(items)
    want = np.array([f[h, s] for h, s in items])
    scale = np.max(np.abs(want))
    assert abs(const - float(c2)) <= 1e-12 * abs(const)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * scale)
    # the pure function under jit and vmap gives the same values
    hs = jnp.asarray([h for h, _ in items[:16]])
    masks = jnp.asarray(oracle._bits([s for _, s in items[:16]]))
    chex.assert_trees_all_close(np.asarray(jax.jit(stage_values)(data, hs, masks)), got[:16], rtol=1e-13)

    for alpha in (0.01, 0.4):          # a third price, 0.03, in test_proven_optimum_is_the_numpy_references_minimum
        p = p._replace(alpha=tuple(alpha for _ in p.alpha))
        info = jcco_jax.compile_structure(p)            # the options' prices change
        exact = jcco_jax.decomposition_search(p, info=info)
        r, st = bounded_search(p, info=info, time_limit=None, progress=False)
        assert r.proven_optimal and st.stopped == "proven"
        assert abs(r.best_total - exact.best_total) <= 1e-9 * abs(exact.best_total), alpha
        if alpha == 0.01 and kw in CASES[0:1] + CASES[2:5]:
            # with the perspective bound at every node (osd, sc3, tb, release): the same proven optimum
            rp, stp = bounded_search(p, info=info, time_limit=None, progress=False, perspective=True,
                                     batch_nodes=2)                # one compiled batch size
            assert rp.proven_optimal and abs(rp.best_total - exact.best_total) <= 1e-9 * abs(exact.best_total)
            assert stp.perspective_bounds > 0
        if info.n_schedules <= 400:                      # the NumPy reference's minimum over every schedule
            _, _, _, tot = all_schedule_costs(p)
            assert abs(r.best_total - tot.min()) <= 1e-9 * abs(tot.min()), alpha
        assert info.is_valid_bits(r.best_bits)
        shares = {(o.agent, o.label_time): o.share_time for b, o in zip(r.best_bits, info.options) if b}
        hc, _ = ho_chu(p, shares)                        # the reported schedule, re-costed independently
        assert abs(hc - r.best_control) <= 1e-9 * abs(hc)
        assert abs(r.no_sharing_control - exact.no_sharing_control) <= 1e-9 * abs(exact.no_sharing_control)
        assert abs(r.full_sharing_control - exact.full_sharing_control) <= 1e-9 * abs(exact.full_sharing_control)
        _early_stops_bound_the_optimum(p, info, exact.best_total)


def _early_stops_bound_the_optimum(p, info, opt):
    """Stopped by time, node or gap limits: the lower bound stays below the exact optimum, the
    schedule costs what is reported (Theorem 4), and a proven answer is the optimum."""
    tol = 1e-12 * abs(opt)
    for limits in (dict(time_limit=0.0), dict(time_limit=None, max_nodes=1), dict(time_limit=None, gap=0.05),
                   dict(time_limit=None, batch_nodes=1, max_nodes=3)):
        r, st = bounded_search(p, info=info, progress=False, **limits)
        assert r.lower_bound <= opt + tol, limits
        assert r.lower_bound >= r.full_sharing_control - tol      # every node bound is at least that
        assert r.best_total >= opt - tol, limits
        assert r.lower_bound <= r.best_total
        cost = float(jcco_jax.schedule.schedule_costs(p, r.best_bits[None])[0]) + r.best_bits @ info.layout.option_cost
        assert abs(cost - r.best_total) <= 1e-9 * abs(cost)
        if r.proven_optimal:
            assert abs(r.best_total - opt) <= 1e-9 * abs(opt)
        else:                                  # a bound equal to the incumbent would be a proof
            assert r.lower_bound < r.best_total - tol, limits
        if "gap" in limits:
            assert r.proven_optimal or r.best_total - r.lower_bound <= 0.05 * r.best_total


def _force_small(monkeypatch):
    """The stage oracle's small problems at every size (by default only where Z_h has at
    least 128 components, docs/bounded.md, "Stage values of one-stage searches")."""
    from jcco_jax.search import stage
    monkeypatch.setattr(stage, "REDUCED_MIN", 2)
    monkeypatch.setattr(stage, "REDUCED_SHARE", 100.0)


def _oracle_case(rng, kw):
    """A case of ``CASES`` at price 0.1: (its structure, its stage data, the decomposition's
    stage value tables f (H, states), the slots per stage at most)."""
    p = _case(rng, kw, 0.1)
    info = jcco_jax.compile_structure(p)
    _, data = stage_data(p, info)
    tab = decomposition_tables(info, p.alpha)
    params = as_jax(p.params)
    _, Lam, K = lqr_riccati(params)
    f = np.asarray(stage_value_tables(params, as_jax(info.layout), stage_index(info, tab, Lam, K))[1])
    return info, data, f, max_slots(info)


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_small_stage_problems_equal_the_tables(kw, rng, monkeypatch):
    """The oracle's small problems, forced on at these sizes, against the decomposition's
    tables (another code path and conditioning order): every set between a random base and
    base + var of every stage from its reduced problem (Sigma_h conditioned on the base once,
    restricted to the state, the free columns and var's components; every (base, var) where
    an observation is noise-free), every set from Sigma_h
    restricted to what it shares (the sparse path), to 1e-12; and the precision estimates
    (ranking only) of the sets sharing all but one or two slots to 1e-9, left out where
    Sigma_h is singular (noise-free observations)."""
    _force_small(monkeypatch)
    info, data, f, m = _oracle_case(rng, kw)
    scale = np.max(np.abs(f))
    for h in range(info.horizon):
        k = len(info.slots[h + 1])
        full = (1 << k) - 1
        specs = [(v, b) for v in range(1 << k) for b in range(1 << k) if not b & v] if kw.get("singular") else \
            [(v, int(rng.integers(0, 1 << k)) & ~v) for v in rng.integers(0, 1 << k, 3).tolist()]
        for var, base in specs:           # singular: every (var, base), a slot known from others on either side
            sets = [base | t for t in range(1 << k) if not t & ~var]
            oracle = StageOracle(data, m)
            oracle.view({h: (base, var)}).ensure([(h, x) for x in sets])
            assert oracle._reduced and all(r is not None for r in oracle._reduced.values())
            got = np.array([oracle.get(h, x) for x in sets])
            np.testing.assert_allclose(got, f[h, sets], rtol=0, atol=1e-12 * scale)
        sparse = StageOracle(data, m)
        got = sparse.values([(h, x) for x in range(1 << k)])
        assert not sparse._reduced and sparse.evaluations == 1 << k
        np.testing.assert_allclose(got, f[h, : 1 << k], rtol=0, atol=1e-12 * scale)
        near = [full] + [full & ~(1 << b) for b in range(k)] + [full & ~(3 << b) for b in range(k - 1)]
        est = StageOracle(data, m).estimates([(h, x) for x in near])
        if kw.get("singular"):
            continue
        assert len(est) == len(near)
        for x in near:
            assert abs(est[(h, x)] - f[h, x]) <= 1e-9 * scale, (h, x)
    if kw.get("singular"):              # a noise-free observation: its Sigma_h is not positive definite
        est = StageOracle(data, m).estimates([(h, (1 << len(info.slots[h + 1])) - 1) for h in range(info.horizon)])
        assert len(est) < info.horizon


def test_estimates_are_kept_apart_and_asked_again_for_free(rng, monkeypatch):
    """``StageOracle.estimates`` keeps its last estimates apart from the values' memo (the
    dual tree's children ask for nearly their parents' sets): asked again, the same sets cost
    no program and give the same numbers; a call mixing known and new sets runs the program
    on the new ones only, each equal to a fresh oracle's estimate (1e-12 of the largest
    value) and to the tables (1e-9); nothing enters the values' memo; the memo holds at most
    its cap; a new program forgets them."""
    from jcco_jax.search import stage
    _force_small(monkeypatch)
    info, data, f, m = _oracle_case(rng, CASES[3])
    scale = np.max(np.abs(f))
    runs, real = [], stage._reduced_values

    def counted(data, hs, *a):
        runs.append(len(hs))
        return real(data, hs, *a)

    monkeypatch.setattr(stage, "_reduced_values", counted)
    asked, real_cov = [], StageOracle._estimate_covariances

    def covariances(self, part, *a):
        asked.extend(part)
        return real_cov(self, part, *a)

    monkeypatch.setattr(StageOracle, "_estimate_covariances", covariances)
    items = []
    for h in range(info.horizon):
        full = (1 << len(info.slots[h + 1])) - 1
        items += [(h, full)] + [(h, full & ~(1 << b)) for b in range(len(info.slots[h + 1]))]
    first, later = items[: len(items) // 2], items[len(items) // 2:]
    oracle = StageOracle(data, m)
    got = oracle.estimates(first)
    assert set(got) == set(first) and runs
    runs.clear()
    assert oracle.estimates(first) == got and not runs          # asked again: no program
    asked.clear()
    both = oracle.estimates(first + later)
    assert sorted(asked) == sorted(later)                       # the new sets only, each once
    assert runs and all(both[it] == got[it] for it in first)
    fresh = StageOracle(data, m).estimates(later)
    for it in later:
        assert abs(both[it] - fresh[it]) <= 1e-12 * scale, it
    for it in items:
        assert abs(both[it] - f[it]) <= 1e-9 * scale, it
    assert not oracle.cache and oracle.evaluations == 0
    monkeypatch.setattr(stage, "_ESTIMATE_MEMO", 5)
    capped = StageOracle(data, m)
    capped.estimates(later)
    assert 0 < len(capped._estimated) <= 5 and set(capped._estimated) <= set(later)
    assert all(abs(capped._estimated[it] - both[it]) <= 1e-12 * scale for it in capped._estimated)
    assert len(later) > 6
    runs.clear()
    assert capped.estimates(later[-5:]) and not runs                  # the most recent are kept
    lru = StageOracle(data, m)
    lru.estimates(later[:5])
    lru.estimates(later[:1])                                          # a hit: now the most recent
    lru.estimates(later[5:6])                                         # evicts later[1], not later[0]
    assert later[0] in lru._estimated and later[1] not in lru._estimated
    oracle.set_program(None)
    assert not oracle._estimated


def test_small_problems_where_a_known_variance_rounds_below_zero(monkeypatch):
    """A noise-free observation whose variance in Sigma_h rounds below 0 (about -1e-17 to
    -1e-16, depending on the compiler's rounding): a reduced record zeroes that known
    component, and the skip rule's threshold, rtol times the starting variance, was
    negative, so its pivot of exactly 0 passed it and the whole covariance became NaN, then
    0 (f_h = 0 where the one-pass program gives 0.097: a schedule priced below its cost).
    The threshold takes such a variance as 0.  Every (base, var) of every stage of six
    such problems (the small problems forced on) against the one-pass program, 1e-12 of
    the problem's largest value; some slot's component has a negative variance."""
    _force_small(monkeypatch)
    kw = CASES[IDS.index("singular")]
    negative = 0
    for seed in range(6):
        p = _case(np.random.default_rng(seed), kw, 0.1)
        info = jcco_jax.compile_structure(p)
        const, data = stage_data(p, info)
        m = max_slots(info)
        diag = np.diagonal(np.asarray(data.Sigma), axis1=1, axis2=2)
        comp, on = np.asarray(data.comp), np.asarray(data.comp_on)
        negative += int(np.any(np.take_along_axis(diag, comp.reshape(len(diag), -1), 1)[on.reshape(len(diag), -1) > 0] < 0))
        one = StageOracle(data, m)
        one.small = False
        wants = [one.values([(h, x) for x in range(1 << len(info.slots[h + 1]))]) for h in range(info.horizon)]
        scale = max(np.max(np.abs(w)) for w in wants)
        for h in range(info.horizon):
            k = len(info.slots[h + 1])
            specs = [(base, var) for var in range(1 << k) for base in range(1 << k) if not base & var]
            want = wants[h]
            for base, var in specs:
                sets = [base | t for t in range(1 << k) if not t & ~var]
                oracle = StageOracle(data, m)
                oracle.view({h: (base, var)}).ensure([(h, x) for x in sets])
                got = np.array([oracle.get(h, x) for x in sets])
                np.testing.assert_allclose(got, want[sets], rtol=0, atol=1e-12 * scale, err_msg=f"{seed} {h} {base} {var}")
    assert negative


def _flips_of(center: int, k: int, rng):
    """Sets one or two slots from ``center`` (k slots), added only or removed only, and a
    few that both add and remove (swaps)."""
    out_bits = [b for b in range(k) if not center >> b & 1]
    in_bits = [b for b in range(k) if center >> b & 1]
    flips = [center ^ (1 << b) for b in range(k)]
    flips += [center | 1 << a | 1 << b for a, b in zip(out_bits, out_bits[1:])]
    flips += [center & ~(1 << a | 1 << b) for a, b in zip(in_bits, in_bits[1:])]
    swaps = [center ^ (1 << a | 1 << b) for a, b in zip(rng.permutation(in_bits)[:2], out_bits[:2])]
    return flips, swaps


@pytest.mark.parametrize("least", [2, 64])
@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_flips_near_a_center_equal_the_tables(kw, least, rng, monkeypatch):
    """The greedy's flips (``StageOracle.ensure(..., near={h: center})``, docs/bounded.md,
    "The greedy's flips"): with the small problems forced on (their least padded size 2: many
    groups of few slots; 64: one group a direction), every set that adds one slot to a random
    center of a stage, or removes one (and at 64 every pair) comes from a group's small problem (base the center for those adding, the center less
    the group for those removing), never from the one-pass program, and equals that program
    (1e-12 of the largest value) and the decomposition's tables (another code path and
    order; 2e-11: on noise-free observations they round a true 0 to up to 7.5e-12), noise-free
    observations included; a set that both adds and removes, or spans two groups, is left
    to the other paths."""
    from jcco_jax.search import stage
    _force_small(monkeypatch)
    monkeypatch.setattr(stage, "REDUCED_MIN", least)
    info, data, f, m = _oracle_case(rng, kw)
    scale = np.max(np.abs(f))
    swapped = 0
    for h in range(info.horizon):
        k = len(info.slots[h + 1])
        for center in rng.integers(0, 1 << k, 2).tolist():
            flips, swaps = _flips_of(center, k, rng)
            oracle = StageOracle(data, m)
            work, rest = oracle._near([(h, x) for x in flips + swaps], {h: center})
            swapped += len(swaps)
            singles = {(h, center ^ (1 << b)) for b in range(k)}
            near = {it for _, it in work}
            assert singles <= near and not near & {(h, x) for x in swaps}
            assert near | set(rest) == {(h, x) for x in flips + swaps} and not near & set(rest)
            if least == 64:                          # one group a direction holds every pair
                assert near == {(h, x) for x in flips}
            for rec, (_, x) in work:                 # each between its record's base and base + var
                assert x & rec.base == rec.base and not x & ~(rec.base | rec.var)
                assert rec.base in (center, center & ~rec.var)

            def no_one_pass(part, size):
                raise AssertionError(f"one-pass program for {part[:3]}")
            oracle._run = no_one_pass
            mine = sorted(x for _, x in near)
            oracle.ensure([(h, x) for x in mine], near={h: center})
            assert oracle.evaluations == len(mine) and not oracle._reduced      # the records are not kept
            got = np.array([oracle.get(h, x) for x in mine])
            one = StageOracle(data, m)
            one.small = False
            np.testing.assert_allclose(got, one.values([(h, x) for x in mine]), rtol=0, atol=1e-12 * scale)
            # the tables round a noise-free observation's true 0 to up to 7.5e-12 of the scale
            np.testing.assert_allclose(got, f[h, mine], rtol=0, atol=2e-11 * scale)
    assert swapped, "no swap was checked"


def test_stage_values_never_rise_with_sharing(rng):
    """Monotonicity (docs/bounded.md), on random chains of subsets of a problem with more
    slots than the tables are built for in the tests (m = 12)."""
    p = random_problem(rng, "single_controller", n=3, H=8, delay=6)
    info = jcco_jax.compile_structure(p)
    m = max_slots(info)
    assert m >= 12
    oracle = StageOracle(stage_data(p, info)[1], m)
    items = []
    for _ in range(40):
        h = int(rng.integers(info.horizon))
        k = len(info.slots[h + 1])
        s = 0
        for b in rng.permutation(k):
            items.append((h, s, s | (1 << int(b))))
            s |= 1 << int(b)
    vals = oracle.values([(h, a) for h, a, _ in items]), oracle.values([(h, b) for h, _, b in items])
    scale = np.max(np.abs(vals[0]))
    assert np.all(vals[1] <= vals[0] + 1e-12 * scale)
    assert np.any(vals[1] < vals[0] - 1e-6 * scale)      # sharing does help somewhere


def _centralized_lqg(p):
    """NumPy: tr(P_1 Sigma_1) + sum_h tr(P_{h+1} Sigma_{0,h}) + sum_h tr(Lam_h K_h Sigma_{h|h} K_h'),
    with Sigma_{h|h} the Kalman filter's covariance given every observation up to h."""
    P, Lam, K = centralized_riccati(p)
    A, E = np.asarray(p.params.A), np.asarray(p.params.E)
    S0, So = np.asarray(p.params.Sigma_0), np.asarray(p.params.Sigma_obs)
    Sig = np.asarray(p.params.Sigma_1)
    J = np.trace(P[0] @ Sig) + sum(np.trace(P[h + 1] @ S0[h]) for h in range(p.horizon))
    for h in range(p.horizon):
        S_y = E[h] @ Sig @ E[h].T + So[h]
        post = Sig - Sig @ E[h].T @ np.linalg.pinv(S_y, hermitian=True) @ E[h] @ Sig
        J += np.trace(Lam[h] @ K[h] @ post @ K[h].T)
        Sig = A[h] @ post @ A[h].T + S0[h]
    return J


@pytest.mark.parametrize("kw", [CASES[0], CASES[2], CASES[5]], ids=["osd", "sc3", "vector"])
def test_full_sharing_is_the_centralized_lqg(kw, rng):
    p = _case(rng, kw, 0.1)
    r, _ = bounded_search(p, time_limit=0.0, progress=False)
    want = _centralized_lqg(p)
    assert abs(r.full_sharing_control - want) <= 1e-10 * abs(want)
    assert r.full_sharing_control <= r.best_control + 1e-12 * abs(want)   # a lower bound on every schedule


NODE_CASES = [                           # full trees of at most 2^8 leaves, every node enumerated
    dict(structure="one_step_delay", n=3, H=2, dx=2, dys=[2, 1, 1], dus=[1, 2, 1]),
    dict(structure="single_controller", n=2, H=4, delay=3),
    dict(structure="turn_based", n=2, H=4),
    dict(structure="release", n=2, H=4),
    dict(structure="single_controller", n=2, H=3, delay=2, dx=2, singular=True),
]
NODE_IDS = ["osd", "sc3", "tb", "release", "singular"]


def _exact_tables(p, info):
    """f: (H, 2^m) from the decomposition's subset-lattice tables (not the stage oracle)."""
    tab = decomposition_tables(info, p.alpha)
    params = as_jax(p.params)
    _, Lam, K = lqr_riccati(params)
    _, f = stage_value_tables(params, as_jax(info.layout), stage_index(info, tab, Lam, K))
    return np.asarray(f)


@pytest.mark.parametrize("perspective", [False, True], ids=["monotone", "perspective"])
@pytest.mark.parametrize("kw", NODE_CASES, ids=NODE_IDS)
def test_every_node_bound_is_below_the_nodes_exact_minimum(kw, perspective, rng):
    """At every node of the search trees (not only the root), the bound the search prunes with
    is at most the exact minimum over the node's schedules, enumerated with the decomposition's
    tables, within 1e-9 relative; at the leaves it is that minimum (so a bound inflated by 1 %
    at a leaf fails here).  With the perspective bound: it is above the monotone bound at some
    interior nodes, and within 1 % of the exact minimum at some of those (so a perspective
    bound inflated by 1 % fails), except where it does not apply (singular: noise-free)."""
    p = _case(rng, kw, 0.05)
    info = jcco_jax.compile_structure(p)
    f = _exact_tables(p, info)
    pos = [{s: b for b, s in enumerate(info.slots[h])} for h in range(info.horizon + 2)]
    price = np.asarray(info.layout.option_cost)
    nodes = node_bounds(p, info=info, perspective=perspective)
    mono = node_bounds(p, info=info) if perspective else nodes
    assert len(nodes) > 10
    leaves = raised = close = 0
    for nd, mo in zip(nodes, mono):
        assert (nd.shared, nd.unshared, nd.free) == (mo.shared, mo.unshared, mo.free)
        assert len(nd.free) <= 8
        best = np.inf
        for k in range(1 << len(nd.free)):
            S = list(nd.shared) + [o for b, o in enumerate(nd.free) if k >> b & 1]
            masks = {h: 0 for h in nd.stages}
            for o in S:
                opt = info.options[o]
                for h in nd.stages:
                    b = pos[h + 1].get((opt.agent, opt.label_time))
                    if b is not None and h + 1 >= opt.share_time:
                        masks[h] |= 1 << b
            best = min(best, sum(f[h, m] for h, m in masks.items()) + price[S].sum())
        scale = abs(best)
        assert nd.bound <= best + 1e-9 * scale, (nd, best)
        assert nd.bound >= mo.bound - 1e-12 * scale
        if nd.bound > mo.bound + 1e-9 * scale:
            raised += 1
            close += 1.01 * nd.bound > best
        if not nd.free:
            leaves += 1
            assert abs(nd.bound - best) <= 1e-9 * scale, (nd, best)
    assert leaves >= 2
    if perspective and not kw.get("singular"):
        assert raised >= 3, raised
        # where no raised node is within 1 % of its minimum, the 1 % check is the kernel's
        # (exact where every price is 0), below
        assert close >= 1 or kw["structure"] == "one_step_delay", (raised, close)
        diag = _perspective_kernel_against_enumeration(p, info, f, rng)
        # N = Cov(Z | X) is diagonal at some stages of sc3, tb and release (where the two nu
        # must agree) and not at the others (osd's two-component observation is correlated)
        assert diag.any() != (kw["structure"] == "one_step_delay"), diag


def _node_batch(rows, m):
    """(stages, shared, free, prices) arrays (B,), (B, m) x 3 of ``rows`` of (stage, labels:
    0 free, 1 shared, 2 not shared, prices)."""
    B = len(rows)
    hs = np.array([r[0] for r in rows])
    sh, fr, pr = np.zeros((B, m)), np.zeros((B, m)), np.zeros((B, m))
    for k, (h, lab, lam) in enumerate(rows):
        sh[k, :len(lab)], fr[k, :len(lab)], pr[k, :len(lab)] = lab == 1, lab == 0, lam
    return hs, sh, fr, pr


def _node_minimum(f, h, lab, lam):
    """min over T in F of f_h(I + T) + lambda(T) at a node (I: labels 1, F: labels 0),
    enumerated from the decomposition's tables f (H, 2^m)."""
    I = sum(1 << b for b in range(len(lab)) if lab[b] == 1)
    F = [b for b in range(len(lab)) if lab[b] == 0]
    return min(f[h, I | sum(1 << F[j] for j in range(len(F)) if t >> j & 1)]
               + sum(lam[F[j]] for j in range(len(F)) if t >> j & 1) for t in range(1 << len(F)))


def _kernel_at(pd, batch, per_node=False, extra=None):
    """Perspective bounds (batches of 4, the search's compiled size; nu the stage's, or per
    node) of a :func:`_node_batch`; ``extra``: (targets, floors, starts, curvatures), default
    run to convergence from zero."""
    from jcco_jax.search.perspective import _bounds_jit
    B = len(batch[0])
    if extra is None:
        extra = (np.full(B, np.inf), np.full(B, -np.inf), np.zeros((B,) + pd.own.shape[1:]), np.zeros(B))
    pad = [np.concatenate([x, x[: (-B) % 4]]) for x in tuple(batch) + tuple(extra)]
    out = [np.asarray(_bounds_jit(pd, *(jnp.asarray(x[i: i + 4]) for x in pad), 400, per_node_nu=per_node)[0])
           for i in range(0, len(pad[0]), 4)]
    return np.concatenate(out)[:B]


def _perspective_kernel_against_enumeration(p, info, f, rng):
    """perspective_bounds (the kernel, docs/bounded.md "The perspective bound") at random
    nodes (I shared, F free, random prices, some 0): at most min over T in F of
    f_h(I + T) + lambda(T), enumerated from the decomposition's tables, within 1e-9
    relative, run to convergence, stopped early at a target, and started from a random
    point with a wrong curvature (the certificate holds at any point); with every price 0
    it equals f_h(I + F) (the relaxation is exact there: a 1 % inflation fails); each with
    nu from the node's eigenvalue and from the stage's nu0, which agree where the stage's
    N = Cov(Z | X) is diagonal (returned: those rows).  Batches of 4, the search's compiled
    size."""
    from jcco_jax.search.perspective import perspective_data
    _, data = stage_data(p, info)
    pd = perspective_data(data)
    m = max_slots(info)
    shape = pd.own.shape[1:]
    rows = []
    for h in range(info.horizon):
        ms = len(info.slots[h + 1])
        for _ in range(2):
            lab = rng.integers(0, 3, size=ms)              # 0 free, 1 shared, 2 not shared
            if not np.any(lab == 0):
                lab[rng.integers(ms)] = 0
            rows.append((h, lab, rng.uniform(0, 0.2, size=ms) * (rng.random(ms) < 0.8)))
            rows.append((h, lab, np.zeros(ms)))
    rows = rows[: 4 * (len(rows) // 4)]
    B = len(rows)
    batch = _node_batch(rows, m)
    hs = batch[0]
    exact = np.array([_node_minimum(f, h, lab, lam) for h, lab, lam in rows])
    f_all = np.array([f[h, sum(1 << b for b in range(len(lab)) if lab[b] != 2)] for h, lab, _ in rows])
    inf = np.full(B, np.inf)
    z = np.zeros((B,) + shape)
    starts = {"converged": (inf, -inf, z, np.zeros(B)),
              "early": (0.9 * exact, -inf, z, np.zeros(B)),
              "random start": (inf, -inf, rng.normal(size=z.shape), np.full(B, 0.01))}
    got = {}
    for per_node in (True, False):             # nu from each node's eigenvalue, or the stage's nu0
        for name, extra in starts.items():
            got[name, per_node] = _kernel_at(pd, batch, per_node, extra)
    scale = np.abs(exact)
    for name, g in got.items():
        assert np.all(np.isfinite(g)), name             # it applies (noise on every observation)
        assert np.all(g <= exact + 1e-9 * scale), (name, np.max((g - exact) / scale))
    zero = np.array([not np.any(r[2]) for r in rows])
    for per_node in (True, False):
        np.testing.assert_allclose(got["converged", per_node][zero], f_all[zero], rtol=1e-7, atol=1e-12)
    # where the stage's N = Cov(Z | X) is diagonal the stage's nu0 is the per-node nu: the same bounds
    diag = np.asarray(pd.n0_diag)[hs] > 0
    np.testing.assert_allclose(got["converged", False][diag], got["converged", True][diag], rtol=1e-6)
    return diag


def _separable_part_holds(pd, rows, per_node):
    """At every node of ``rows``: the nu the kernel takes (:func:`perspective._separable_nu`)
    satisfies Sigma_zz >= diag(nu) there, Sigma_zz conditioned on the shared slots'
    components by a NumPy Schur complement (least eigenvalue at unit diagonal >= -1e-12);
    per node, nu is whichever of t diag(N) and the stage's clipped nu0 sums larger.  Returns
    the nodes where the two candidates differ."""
    from jcco_jax._numerics import RTOL
    from jcco_jax.search.perspective import _separable_nu
    from jcco_jax.search.stage import condition

    @functools.partial(jax.jit, static_argnums=5)          # one program a rule, not eager ops per node
    def nu_at(pd, h, comps, on, slot_free, per_node):
        S0 = pd.Sigma[h]
        Sig = condition(S0, comps, on, RTOL)
        return _separable_nu(pd, h, jnp.diagonal(S0), Sig, slot_free, RTOL, per_node)[0]

    dx, differ = pd.K.shape[-1], 0
    for h, lab, _ in rows:
        S0 = np.asarray(pd.Sigma[h])
        comp, on = np.asarray(pd.comp[h]), np.asarray(pd.comp_on[h])
        m = comp.shape[0]
        shared = np.zeros(m)
        shared[:len(lab)] = lab == 1
        slot = np.full(S0.shape[0], -1)
        for b in range(len(lab)):
            slot[comp[b][on[b] > 0]] = b
        I = [c for c in range(dx, S0.shape[0]) if slot[c] >= 0 and shared[slot[c]]]
        P = [c for c in range(dx, S0.shape[0]) if c not in I]
        Szz = S0[np.ix_(P, P)] - S0[np.ix_(P, I)] @ np.linalg.pinv(S0[np.ix_(I, I)]) @ S0[np.ix_(I, P)] if I \
            else S0[np.ix_(P, P)]
        args = (pd, h, jnp.asarray(comp.reshape(-1)), jnp.asarray((shared[:, None] * on).reshape(-1)),
                jnp.asarray([slot[c] >= 0 and lab[slot[c]] == 0 for c in range(S0.shape[0])]))
        nu = np.asarray(nu_at(*args, per_node))
        if per_node:
            stage = np.asarray(nu_at(*args, False))
            if not np.allclose(nu, stage):        # the per-node t diag(N) taken: it sums larger
                differ += 1
                assert nu.sum() >= stage.sum(), (h, lab)
        sd = np.sqrt(np.maximum(np.diagonal(Szz), 1e-300))
        w = np.linalg.eigvalsh((Szz - np.diag(nu[P])) / sd[:, None] / sd[None, :])
        assert w[0] >= -1e-12, (h, lab, per_node, w[0])
    return differ


@pytest.mark.parametrize("seed,dys", [(0, None), (1, None), (2, [2, 1, 1])], ids=["s0", "s1", "correlated"])
def test_the_states_separable_part_is_valid_and_raises_the_bound(seed, dys):
    """With more state dimensions than observations (one-step delay, n = 3, d_x = 6; one
    case with a two-component observation whose noise is correlated, so N = Cov(Z | X) is
    not diagonal), Sigma_zz = C P C' + R holds a separable part beyond the noise's
    (docs/bounded.md, "The state's part"): the stage's nu0 with it exceeds t diag(N) at some
    stage; at every node of every stage (each slot shared, free or not shared, random prices)
    the nu the kernel takes, by either rule, keeps Sigma_zz - diag(nu) PSD there (a NumPy
    Schur complement, 1e-12; :func:`_separable_part_holds`); the converged kernel's bound
    with it is at most the node's minimum enumerated from the decomposition's tables (1e-9
    relative), at least the bound without it (1e-8), and above it by 0.1 % of the minimum at
    some node; nu0 doubled (not a separable part of Sigma_zz) exceeds the minimum at some
    node, so the enumeration can fail; the search with the bound at every node (an
    end-to-end check: it expands few nodes) proves the decomposition's optimum."""
    from jcco_jax.search.perspective import _dense_stage_parts, perspective_data
    rng = np.random.default_rng(100 + seed)
    p = random_problem(rng, "one_step_delay", n=3, H=3, dx=6, dys=dys, alpha=0.05)
    info = jcco_jax.compile_structure(p)
    pd = perspective_data(stage_data(p, info)[1])
    assert (np.asarray(pd.n0_diag) > 0).all() == (dys is None)
    nuN = _dense_stage_parts(np.asarray(pd.Sigma), np.asarray(pd.Lam), pd.K.shape[-1], state_part=False)[2]
    assert np.max(np.asarray(pd.nu0) - nuN) > 1e-3 * np.max(nuN)
    f = _exact_tables(p, info)
    rows = [(h, np.array(lab), rng.uniform(0.0, 0.3, size=len(lab))) for h in range(info.horizon)
            for lab in itertools.product(range(3), repeat=len(info.slots[h + 1])) if 0 in lab]
    exact = np.array([_node_minimum(f, h, lab, lam) for h, lab, lam in rows])
    scale, batch = np.abs(exact), _node_batch(rows, max_slots(info))
    got = _kernel_at(pd, batch)
    without = _kernel_at(pd._replace(nu0=jnp.asarray(nuN)), batch)
    doubled = _kernel_at(pd._replace(nu0=2 * pd.nu0), batch)
    assert np.all(np.isfinite(got)) and np.all(got <= exact + 1e-9 * scale), np.max((got - exact) / scale)
    assert np.all(got >= without - 1e-8 * scale), np.min((got - without) / scale)
    assert np.max((got - without) / scale) > 1e-3
    assert np.max((doubled - exact) / scale) > 1e-3
    _separable_part_holds(pd, rows, False)
    if dys is not None:                  # N not diagonal: the search takes nu per node
        node = _kernel_at(pd, batch, per_node=True)
        assert np.all(node <= exact + 1e-9 * scale), np.max((node - exact) / scale)
        assert _separable_part_holds(pd, rows, True) > 0
    for alpha in (0.01, 0.05):
        q = p._replace(alpha=tuple(alpha for _ in p.alpha))
        qi = jcco_jax.compile_structure(q)
        opt = jcco_jax.decomposition_search(q, info=qi).best_total
        r, _ = bounded_search(q, info=qi, time_limit=None, progress=False, perspective=True, batch_nodes=2)
        assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt), alpha


@pytest.mark.parametrize("kw", NODE_CASES, ids=NODE_IDS)
def test_raw_lower_bound_at_early_stops_against_the_optimum(kw, rng):
    """SearchResult.lower_bound (the search's own bound, before any clamping) against the
    decomposition's optimum, at stops that leave a small gap: it never exceeds the optimum
    by more than 1e-12 and is within the gap target of it, so a bound 1 % too high fails."""
    p = _case(rng, kw, 0.02)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    for limits in (dict(gap=2e-3), dict(gap=5e-3, batch_nodes=1), dict(max_nodes=2, batch_nodes=1)):
        r, st = bounded_search(p, info=info, time_limit=None, progress=False, **limits)
        assert r.lower_bound <= opt + 1e-12 * abs(opt), limits
        if "gap" in limits:
            assert r.lower_bound >= (1 - limits["gap"]) * r.best_total - 1e-12 * abs(opt), limits
        if r.proven_optimal:
            assert abs(r.lower_bound - opt) <= 1e-9 * abs(opt) and abs(r.best_total - opt) <= 1e-9 * abs(opt)


def test_stage_cost_is_not_supermodular():
    """Why the search does not use sum-of-singleton bounds: f_h is not supermodular (gains do
    not diminish) on a random one-step-delay stage; sharing one observation can raise the gain
    of another (docs/bounded.md).  Values from the decomposition's tables."""
    p = random_problem(np.random.default_rng(3), "one_step_delay", n=5, H=1, dx=2)
    info = jcco_jax.compile_structure(p)
    f = _exact_tables(p, info)[0]
    m = len(info.slots[1])
    worst = 0.0
    for S in range(1 << m):
        for j in range(m):
            for k in range(j + 1, m):
                if not (S >> j & 1 or S >> k & 1):
                    worst = max(worst, f[S | 1 << j] + f[S | 1 << k] - f[S] - f[S | 1 << j | 1 << k])
    assert worst > 1e-6 * abs(f[0])


REF_CASES = [
    dict(structure="one_step_delay", n=3, H=2, dx=2),
    dict(structure="one_direction_one_step_delay", n=3, H=2),
    dict(structure="single_controller", n=2, H=3, delay=2),
    dict(structure="turn_based", n=2, H=3),
    dict(structure="release", n=2, H=3),
    dict(structure="one_step_delay", n=2, H=2, dx=2, dys=[2, 1], dus=[1, 2]),
    dict(structure="single_controller", n=2, H=3, delay=2, dx=2, singular=True),
]


@pytest.mark.parametrize("kw", REF_CASES, ids=IDS)
def test_proven_optimum_is_the_numpy_references_minimum(kw, rng):
    """On every structure of the suite: the bounded search's proven optimum equals the minimum,
    over every schedule (own-time or not), of the NumPy Ho-Chu reference's total cost, and its
    raw lower bound equals it too."""
    p = _case(rng, kw, 0.03)
    info = jcco_jax.compile_structure(p)
    assert info.n_schedules <= 600
    _, _, _, tot = all_schedule_costs(p)
    want = float(np.min(tot))
    r, st = bounded_search(p, info=info, time_limit=None, progress=False)
    assert r.proven_optimal and st.stopped == "proven"
    assert abs(r.best_total - want) <= 1e-9 * abs(want)
    assert abs(r.lower_bound - want) <= 1e-9 * abs(want)


@pytest.mark.parametrize("kw", [NODE_CASES[1], NODE_CASES[2], NODE_CASES[3], NODE_CASES[4]],
                         ids=["sc3", "tb", "release", "singular"])
def test_own_time_relaxation_bound_is_its_enumerated_optimum(kw, rng):
    """The own-time relaxation (each stage alone, its own-time observations the variables, the
    older slots shared free) solved by the search equals its optimum enumerated from the
    decomposition's tables (so a floor 1 % high fails), and is below the exact optimum."""
    p = _case(rng, kw, 0.05)
    info = jcco_jax.compile_structure(p)
    f = _exact_tables(p, info)
    tab = decomposition_tables(info, p.alpha)
    params = as_jax(p.params)
    _, Lam, K = lqr_riccati(params)
    const = float(stage_value_tables(params, as_jax(info.layout), stage_index(info, tab, Lam, K))[0])
    own_opts = {(o.agent, o.label_time): k for k, o in enumerate(info.options) if o.share_time == o.label_time}
    price = np.asarray(info.layout.option_cost)
    want = const
    for h in range(1, info.horizon + 1):
        own = [(b, own_opts[s]) for b, s in enumerate(info.slots[h]) if s[1] == h and s in own_opts]
        base = (1 << len(info.slots[h])) - 1
        for b, _ in own:
            base &= ~(1 << b)
        want += min(f[h - 1, base | sum(1 << own[i][0] for i in range(len(own)) if k >> i & 1)]
                    + sum(price[own[i][1]] for i in range(len(own)) if k >> i & 1) for k in range(1 << len(own)))
    r, st = bounded_search(p, info=info, time_limit=None, progress=False)
    assert abs(st.relaxation_bound - want) <= 1e-9 * abs(want)
    assert want <= r.best_total + 1e-12 * abs(want)


class _Clock:
    """A fake ``time`` for the search modules: ``perf_counter`` advances ``tick`` seconds per
    call and, on call ``jump_after + 1``, jumps 1e6 s ahead (past any deadline); the rest of
    the ``time`` module as it is.  What a search does then depends on how often it reads the
    clock, not on how fast the machine runs."""

    def __init__(self, tick=0.0, jump_after=None):
        self.calls, self.now, self.tick, self.jump_after = 0, 1000.0, tick, jump_after

    def perf_counter(self):
        self.calls += 1
        if self.calls == (self.jump_after or -1) + 1:
            self.now += 1e6
        self.now += self.tick
        return self.now

    def __getattr__(self, name):
        return getattr(time, name)


def _use_clock(monkeypatch, clock):
    """The search modules read ``clock``; the oracle's record of compile seconds is this
    call's own copy (fake seconds never reach the other tests), every size compiled so far
    recorded at 1 ms of the clock's time: what the warm-up's compilation took on this
    machine, under this load, decides nothing."""
    from jcco_jax.search import lagrangian, perspective, stage
    from jcco_jax.search.bounded import clock as bclock
    for mod in (bclock, stage, lagrangian, perspective):
        monkeypatch.setattr(mod, "time", clock)
    monkeypatch.setattr(stage, "_COMPILED", dict.fromkeys(stage._COMPILED, 1e-3))


def _clocked_search(monkeypatch, p, clock, **kw):
    with monkeypatch.context() as m:
        _use_clock(m, clock)
        return bounded_search(p, progress=False, **kw)


def test_time_limit_is_kept_on_an_injected_clock(monkeypatch):
    """The time limit through a fake clock (no wall-clock assertion, the same under any load).
    A clock that jumps past the deadline after k reads, for k from the first read after the
    start to the middle of the tree search: the search stops with "time limit", its lower
    bound at most the decomposition's optimum and its incumbent at least it (the exact cost of
    its schedule), and the same k gives the same answer (bits, bounds, nodes).  A clock of
    0.02 s a read with a 1 s limit (the search needs 83 reads to prove this problem): it
    stops with "time limit" within five reads of the limit (measured: three), having used it
    (seconds in the clock's time in (1, 1.1]); at 0.005 s a read it proves the optimum inside
    the limit."""
    p = random_problem(np.random.default_rng(5), "turn_based", n=3, H=5, alpha=0.02)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    tol = 1e-9 * abs(opt)
    bounded_search(p, info=info, time_limit=None, progress=False)     # compiled (real compile seconds recorded)
    gaps = []
    for k in (1, 2, 3, 5, 8, 13, 21, 34, 55):
        r, st = _clocked_search(monkeypatch, p, _Clock(jump_after=k), info=info, time_limit=10.0)
        assert st.stopped == "time limit", k
        # proven by the one rule (docs/certificates.md) wherever the bound met the cost before
        # the deadline, whatever stopped the search; and then the cost is the optimum
        assert r.proven_optimal == cert.proven(r.lower_bound, r.best_total), k
        assert not r.proven_optimal or abs(r.best_total - opt) <= tol, (k, r.best_total, opt)
        assert r.lower_bound <= opt + tol and r.best_total >= opt - tol, (k, r.lower_bound, r.best_total, opt)
        exact = float(jcco_jax.schedule.schedule_costs(p, np.asarray(r.best_bits)[None])[0]) \
            + float(r.best_bits @ info.layout.option_cost)
        assert abs(exact - r.best_total) <= tol, (k, exact, r.best_total)
        again, st2 = _clocked_search(monkeypatch, p, _Clock(jump_after=k), info=info, time_limit=10.0)
        assert (again.best_total, again.lower_bound, st2.nodes, st2.stopped) == (r.best_total, r.lower_bound,
                                                                                 st.nodes, st.stopped), k
        np.testing.assert_array_equal(again.best_bits, r.best_bits)
        gaps.append(r.best_total - r.lower_bound)
    assert gaps[0] > 1e-3 * opt and gaps[-1] < gaps[0]          # a later deadline: a tighter bound
    clock = _Clock(tick=0.02)
    r, st = _clocked_search(monkeypatch, p, clock, info=info, time_limit=1.0)
    assert st.stopped == "time limit" and 1.0 < r.seconds <= 1.0 + 5 * 0.02 + 1e-9, r.seconds
    assert r.lower_bound <= opt + tol <= r.best_total + 2 * tol
    r, st = _clocked_search(monkeypatch, p, _Clock(tick=0.005), info=info, time_limit=1.0)
    assert st.stopped == "proven" and r.seconds < 1.0 and abs(r.best_total - opt) <= tol


def test_stage_oracle_keeps_its_deadline_on_an_injected_clock(monkeypatch):
    """The oracle's two deadline rules, in the fake clock's time: it starts no batch whose
    measured run time would end past the deadline (DeadlineReached, nothing computed), and it
    compiles no new batch size with less than 1.5 compile times left (a compiled size
    instead): the search keeps its limit once one size is compiled."""
    from jcco_jax.search import stage
    from jcco_jax.search.stage import DeadlineReached
    p = random_problem(np.random.default_rng(5), "turn_based", n=3, H=5, alpha=0.02)
    info = jcco_jax.compile_structure(p)
    _, data = stage_data(p, info)
    clock = _Clock()
    _use_clock(monkeypatch, clock)
    oracle = StageOracle(data, max_slots(info))
    small, large = oracle.sizes
    items = [(h, s) for h in range(info.horizon) for s in range(1 << len(info.slots[h + 1]))]
    assert len(items) > small
    shapes = tuple(x.shape for x in data)
    stage._COMPILED.clear()
    stage._COMPILED[(small, shapes)] = 5.0                     # the small size compiled, in 5 s
    now = clock.now
    assert oracle._size(len(items), now + 7.4) == small         # 7.4 s left < 1.5 x 5 s: no new size
    assert oracle._size(len(items), now + 7.6) == large
    assert oracle._size(3, now + 0.1) == small
    oracle.run_seconds[small] = 0.5                            # a batch of the small size takes 0.5 s
    with pytest.raises(DeadlineReached):
        oracle.ensure(items[:3], deadline=clock.now + 0.4)
    assert oracle.evaluations == 0 and not oracle.cache
    oracle.ensure(items[:3], deadline=clock.now + 0.6)
    assert oracle.evaluations == 3
    oracle.ensure(items, deadline=clock.now + 7.4)               # every value, in batches of the small size
    assert oracle.known(items) and (large, shapes) not in stage._COMPILED


def test_setup_keeps_its_deadline_and_the_oracle_its_batch_cap(rng, monkeypatch):
    """The branching order's single-share gains stop at the setup's deadline, a quarter of
    the search's limit (the root values are always computed; variables left without a gain
    are ordered by option), and the stage oracle's CPU batch cap (sizes from the covariance
    and Hessian bytes) changes no value."""
    from jcco_jax.search import stage
    from jcco_jax.search.bounded import engine
    from jcco_jax.search.bounded.setup import setup as _setup
    p = random_problem(rng, "one_step_delay", n=5, H=3, alpha=0.05)
    seen = []

    def recording(problem, info=None, deadline=None):
        seen.append((time.perf_counter(), deadline))
        return _setup(problem, info, deadline)

    monkeypatch.setattr(engine, "setup", recording)
    t0 = time.perf_counter()
    bounded_search(p, time_limit=40.0, progress=False)
    bounded_search(p, time_limit=None, progress=False)
    monkeypatch.undo()
    (t_call, d40), (_, dnone) = seen
    assert dnone is None and t0 < d40 - 10.0 <= t_call      # t0 + 10 s: a quarter of 40 s
    info = jcco_jax.compile_structure(p)
    H = info.horizon
    early = _setup(p, info, deadline=time.perf_counter() - 1.0)
    oracle, variables, comps = early.oracle, early.variables, early.comps
    assert oracle.evaluations == 2 * H                     # f_h(no sharing), f_h(all shared)
    for c in comps:
        opts = [variables[j].option for j in c.option]
        assert opts == sorted(opts)
    later = _setup(p, info)
    full, variables, comps = later.oracle, later.variables, later.comps
    assert full.evaluations == 2 * H + len(variables)
    gains = {j: full.get(variables[j].stages[0], 0) - full.get(variables[j].stages[0], 1 << variables[j].bits[0])
             for j in range(len(variables))}
    for c in comps:                                         # largest single-share gain first
        g = [gains[j] for j in c.option]
        assert g == sorted(g, reverse=True)
    # the cap: (16, 256) for small stages, one size of 8 at n = 300 (1.45 MB a problem)
    cpu = jax.devices("cpu")[0]
    small = stage.StageData(*[jax.device_put(jnp.zeros(s), cpu) for s in [(1, 12, 12), (1, 5, 5), (1, 5, 2), (1, 5),
                                                                          (1, 5), (1, 5), (1, 5, 1), (1, 5, 1)]])
    big = small._replace(Sigma=jax.device_put(jnp.zeros((1, 302, 302)), cpu), fr=jax.device_put(jnp.zeros((1, 300)), cpu))
    assert stage.batch_sizes(small) == (16, 256) and stage.batch_sizes(big) == (8,)
    assert full.sizes == stage.batch_sizes(full.data)
    from jcco_jax.search.perspective import PerspectiveOracle, perspective_data
    assert PerspectiveOracle(perspective_data(full.data), full.m).sizes == (4,)   # one size on the CPU
    items = [(h, s) for h in range(H) for s in range(1 << len(info.slots[h + 1]))]
    capped = StageOracle(full.data, full.m)
    capped.sizes = (2,)
    np.testing.assert_allclose(capped.values(items), full.values(items), rtol=1e-13, atol=0)


@pytest.mark.parametrize("kw", [CASES[2], CASES[3]], ids=["sc3", "tb"])
def test_exclusion_chain_children_partition_the_node(kw, rng):
    """The children of a node expanded with an exclusion chain of any width (the node
    sharing v_r and none of v_d..v_{r-1}, for r in the chain, and the node sharing none of
    them) hold each of the node's schedules exactly once, their masks are those of the
    schedules they hold (rebuilt here from the variables' windows), and the chain's node
    doubles its width up to the cap.  Enumerated over every node of a depth and 16 random
    choices at widths 1..K; and with random variables left out (``out``: every child leaves
    them out of its U and none shares them), exactly the node's schedules that share none
    of them."""
    from jcco_jax.search.bounded.node import Node
    from jcco_jax.search.bounded.setup import setup
    p = _case(rng, kw, 0.05)
    info = jcco_jax.compile_structure(p)
    s = setup(p, info)
    variables, comps = s.variables, s.comps
    c = max(comps, key=lambda c: c.K)
    K = c.K
    assert K >= 6

    loc = {h: s for s, h in enumerate(c.stages)}

    def masks(bits):                      # the stage masks of the schedule ``bits``, from the windows
        m = [0] * len(c.stages)
        for d in range(K):
            if bits >> d & 1:
                v = variables[c.option[d]]
                for h, b in zip(v.stages, v.bits):
                    m[loc[h]] |= 1 << b
        return tuple(m)

    def schedules(prefix, depth):          # every schedule fixing the bits below depth to prefix's
        out = [prefix]
        for k in range(depth, K):
            out += [x | 1 << k for x in out]
        return out

    checked = 0
    for d in range(K):
        for chosen in rng.choice(1 << d, size=min(16, 1 << d), replace=False):
            chosen = int(chosen)
            free = ((1 << K) - 1) ^ ((1 << d) - 1)
            I, U = masks(chosen), masks(chosen | free)
            aI = sum(c.price[k] for k in range(d) if chosen >> k & 1)
            parent = set(schedules(chosen, d))
            for width in range(1, K - d + 2):
                kids = c.expand(Node(0.0, 0, d, I, U, aI, chosen, width=width), chain=8)
                seen = []
                for dd, Ik, Uk, aIk, ch in ((k.depth, k.shared, k.upper, k.price, k.chosen) for k in kids):
                    kfree = ((1 << K) - 1) ^ ((1 << dd) - 1)
                    assert ch & kfree == 0 and ch & ((1 << d) - 1) == chosen
                    assert (Ik, Uk) == (masks(ch), masks(ch | kfree))
                    assert abs(aIk - sum(c.price[k] for k in range(dd) if ch >> k & 1)) <= 1e-15
                    seen += schedules(ch, dd)
                assert len(seen) == len(set(seen)) and set(seen) == parent, (d, width)
                assert len(kids) == min(width, K - d) + 1
                assert [k.width for k in kids] == [1] * (len(kids) - 1) + [min(2 * width, 8)]
                # with variables left out (each pruned by a bound): the children hold exactly
                # the node's schedules that share none of them, and their U and rest say so
                out = frozenset(int(r) for r in range(d, K) if rng.random() < 0.3)
                ob = sum(1 << r for r in out)
                kids = c.expand(Node(0.0, 0, d, I, U, aI, chosen, width=width), chain=8, out=out)
                seen = []
                for k in kids:
                    kfree = ((1 << K) - 1) ^ ((1 << k.depth) - 1)
                    assert k.chosen & ob == 0
                    assert k.upper == masks(k.chosen | (kfree & ~ob))
                    bits, price = c.rest(k.depth, k.upper)
                    assert bits == kfree & ~ob and abs(price - sum(c.price[r] for r in range(K) if bits >> r & 1)) <= 1e-12
                    seen += [x for x in schedules(k.chosen, k.depth) if x & ob == 0]
                    # a grandchild (no variable left out at its parent) still never shares what
                    # its grandparent left out: its I within its U, and the partition holds
                    if k.depth < K and k.shared != k.upper:
                        mine = {x for x in schedules(k.chosen, k.depth) if x & ob == 0}
                        got = []
                        for g in c.expand(Node(0.0, 0, k.depth, k.shared, k.upper, k.price, k.chosen,
                                               width=k.width), chain=8):
                            assert all(i & ~u == 0 for i, u in zip(g.shared, g.upper)), (g, out)
                            got += [x for x in schedules(g.chosen, g.depth) if x & ob == 0]
                        assert len(got) == len(set(got)) and set(got) == mine
                assert len(seen) == len(set(seen)) and set(seen) == {x for x in parent if x & ob == 0}, (d, width, out)
                checked += 1
    assert checked > 50


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_exclusion_chains_prove_the_optimum_with_the_monotone_bound(kw, rng):
    """With exclusion chains (width up to 8) in every component and the monotone bound only,
    the search proves the decomposition's optimum on every structure (the chains are used
    with the perspective bound by default: tested at two prices above, and here without it)."""
    from jcco_jax.search.bounded.component import Component
    from jcco_jax.search.bounded.setup import setup
    from jcco_jax.search.bounded.tree import Tree
    p = _case(rng, kw, 0.02)
    info = jcco_jax.compile_structure(p)
    exact = jcco_jax.decomposition_search(p, info=info)
    s = setup(p, info)
    comps = s.comps
    engine = Tree(comps, s.oracle, s.const, s.tol, 4, None, chain=8)
    assert engine.chain == 8
    widths = []
    expand = Component.expand

    def recording(self, node, chain=1, out=frozenset()):
        widths.append(node.width)
        return expand(self, node, chain, out)

    Component.expand = recording
    try:
        assert engine.search(None, 0.0, 10 ** 6) == "proven"
    finally:
        Component.expand = expand
    ub, _ = engine.totals()
    assert abs(ub - exact.best_total) <= 1e-9 * abs(exact.best_total)
    if max(c.K for c in comps) >= 6:                     # trees deep enough to chain
        assert max(widths) > 1, widths


def test_one_perspective_program_serves_both_nu_rules(rng):
    """The perspective oracle's program takes its nu rule (the node's eigenvalue, or the
    stage's nu0) as a traced flag, so that one-stage views whose N is diagonal and views
    whose N is not share one compiled program per shape (docs/bounded.md, "The perspective
    bound in the one-stage searches": a second program cost 2.7-3.5 s of a 60 s limit at
    turn-based n = 16): the oracle's second flag compiles nothing new and the lowered
    program is the same for both (whatever compiled this shape before); on nodes where the
    two rules' bounds differ by more than 1e-3 of the scale, each flag gives the bounds of
    the program compiled with that branch alone (1e-12: XLA may round the two programs
    differently)."""
    from jcco_jax.search import perspective as persp_mod
    p = _case(rng, dict(structure="turn_based", n=3, H=5), 0.1)
    info = jcco_jax.compile_structure(p)
    _, data = stage_data(p, info)
    pd, m = persp_mod.perspective_data(data), max_slots(info)
    ms = len(info.slots[2])
    hs, sh, fr = np.ones(4, np.int64), np.zeros((4, m)), np.zeros((4, m))
    lab = rng.integers(0, 3, size=(4, ms))             # 0 free, 1 shared, 2 not shared
    lab[:, 0] = 0
    sh[:, :ms], fr[:, :ms] = lab == 1, lab == 0
    pr = np.where(fr > 0, rng.uniform(0, 0.5, (4, m)), 0.0)
    rest = (np.full(4, np.inf), np.full(4, -np.inf), np.zeros((4,) + pd.own.shape[1:]), np.zeros(4))
    oracle = persp_mod.PerspectiveOracle(pd, m)
    outs, programs = {}, []
    for flag in (True, False):
        oracle.per_node_nu = flag
        outs[flag] = oracle._run(persp_mod._Batch(hs, sh, fr, pr, *rest))
        programs.append(persp_mod._bounds_jit._cache_size())
    assert programs[1] == programs[0] >= 1             # the second rule compiled nothing new
    args = [jnp.asarray(x) for x in (hs, sh, fr, pr) + rest]
    texts = [persp_mod._bounds_jit.lower(pd, *args, oracle.iterations, per_node_nu=np.asarray(flag)).as_text()
             for flag in (True, False)]
    assert texts[0] == texts[1]                        # one program whatever ran before this test
    one_branch = jax.jit(persp_mod.perspective_bounds, static_argnums=(9, 11))
    scale = np.max(np.abs(outs[True][0]))
    for flag, out in outs.items():
        ref = one_branch(pd, *args, oracle.iterations, persp_mod.RTOL, flag)
        np.testing.assert_allclose(out[0], np.asarray(ref[0]), rtol=0, atol=1e-12 * scale)
    assert np.all(np.isfinite(outs[True][0]))
    assert np.max(np.abs(outs[True][0] - outs[False][0])) > 1e-3 * scale   # the rules differ here


def test_perspective_batches_time_the_run_not_the_first_compilation(rng, monkeypatch):
    """A first batch's compilation is paid once: the oracle keeps its run less the
    compilation (JAX's compile spans of its own thread, :class:`~jcco_jax.programs.
    CompileWatch`) as the next batch's estimate, so a deadline past the run but before the
    compile's time still runs a batch, and one before the run is refused (before, the first
    batch's 4.6-5.2 s was taken as every batch's, and the 20-car platoon's search stopped
    3.5-4.5 s before its limit with no node expanded); a span that began before the run,
    or another thread's, does not drive the estimate below half the last; a size not yet
    compiled is estimated by the first run whole (no compilation is started that it says
    would end past the deadline).  The run is faked: 0.05 s of work and, the first time, a
    recorded compile span of 0.4 s; the deadlines are 0.01, 0.25 and 0.3 s away."""
    import threading
    import jax.monitoring
    from jcco_jax.search import perspective as persp_mod
    from jcco_jax.search.stage import DeadlineReached
    span = "/jax/core/compile/backend_compile_duration"
    p = _case(rng, dict(structure="one_step_delay", n=3, H=2), 0.1)
    info = jcco_jax.compile_structure(p)
    oracle = persp_mod.PerspectiveOracle(persp_mod.perspective_data(stage_data(p, info)[1]), max_slots(info))
    runs = []

    def fake_run(batch):
        t0 = time.perf_counter()
        if not runs:                                   # the first: a compilation of 0.4 s
            time.sleep(0.4)
            jax.monitoring.record_event_time_span(span, t0, time.perf_counter())
        elif len(runs) == 2:                           # a span begun before, and another thread's
            jax.monitoring.record_event_time_span(span, t0 - 5.0, t0)
            other = threading.Thread(target=jax.monitoring.record_event_time_span, args=(span, t0, t0 + 0.05))
            other.start()
            other.join()
        time.sleep(0.05)
        runs.append(len(batch.h))
        B = len(batch.h)
        return np.zeros(B), np.zeros((B,) + oracle._shape), np.zeros(B), np.zeros((B, oracle.m))

    monkeypatch.setattr(oracle, "_run", fake_run)
    keys = [(0, 0, 1 << b, ((b, 0.1),)) for b in range(3)] + [(1, 0, 1 << b, ((b, 0.2),)) for b in range(3)]
    oracle.ensure(keys[:1])
    size = oracle.sizes[0]
    assert oracle.first_seconds[size] >= 0.45 and 0.05 <= oracle.seconds[size] < 0.4
    with pytest.raises(DeadlineReached):                             # before the run's end: refused
        oracle.ensure(keys[1:2], deadline=time.perf_counter() + 0.01)
    oracle.ensure(keys[1:2], deadline=time.perf_counter() + 0.25)    # past the run: it runs
    assert len(runs) == 2 and keys[1] in oracle.cache
    last = oracle.seconds[size]
    oracle.ensure(keys[2:3])                                         # the spans of the third run
    assert len(runs) == 3 and oracle.seconds[size] >= 0.5 * last > 0
    oracle.seconds.clear()                                           # as if no size were compiled
    with pytest.raises(DeadlineReached):
        oracle.ensure(keys[3:4], deadline=time.perf_counter() + 0.3)
    assert len(runs) == 3


def test_perspective_eigenvalue_floor_is_below_the_true_one():
    """The separable part of the perspective bound scales N's diagonal by a number at most
    N's least eigenvalue (unit diagonal).  Where that eigenvalue is near rounding, a relative
    margin alone can leave the computed one above the truth; the floor subtracts the
    eigensolver's backward error first.  Exact matrices: [[1, 1-d], [1-d, 1]] (least
    eigenvalue d) and the n x n matrix (1-d) 11' + d I (least eigenvalue d), built so that
    the stored matrix's least eigenvalue is known exactly.  (No case here breaks the old
    relative margin alone: LAPACK is more accurate than its bound; the floor keeps the
    bound proven where it is not.)"""
    import jax.numpy as jnp
    from jcco_jax.search.perspective import _least_eigenvalue_below
    eps = np.finfo(np.float64).eps
    for n in (2, 50, 300):
        for d in (0.5, 1e-3, 1e-9, 1e-13, 1e-16, 0.0):
            off = 1.0 - d                       # the stored off-diagonal; 1 - off is exact (Sterbenz)
            N = off * np.ones((n, n)) + (1.0 - off) * np.eye(n)
            least = 1.0 - off                   # the stored matrix's least eigenvalue, exactly
            for xp, w in ((np, np.linalg.eigvalsh(N)), (jnp, jnp.linalg.eigvalsh(jnp.asarray(N)))):
                t = float(_least_eigenvalue_below(w, xp=xp))
                assert 0.0 <= t <= least, (n, d, t)
                # and no lower than the backward error asks
                assert t >= least * (1 - 1e-6) - 16 * n * n * eps, (n, d, t)


def test_a_time_limit_that_is_not_seconds_is_one_line(paper):
    """time_limit < 0, NaN or not a number: one ProblemError naming the argument, from the
    bounded search and from the frontier and budgets that run it (never a search that stops
    at once and prints its root bound); NumPy numbers > 0 are seconds."""
    from jcco_jax.search.frontier import budget_search
    calls = [lambda t: jcco_jax.bounded_search(paper, time_limit=t, progress=False),
             lambda t: jcco_jax.frontier(paper, method="bounded", time_limit=t, progress=False),
             lambda t: budget_search(paper, budget=1, method="bounded", time_limit=t)]
    for bad in (-1e-9, -1.0, float("nan"), "60", True):
        for call in calls:
            with pytest.raises(jcco_jax.ProblemError, match=r"^time_limit=.*: expected seconds >= 0 \(0: the setup's bound at once\), or None"):
                call(bad)
    r, _ = jcco_jax.bounded_search(paper, time_limit=np.int64(30), progress=False)
    assert r.proven_optimal


def test_settings_out_of_range_are_one_line(paper):
    """A Settings field out of its range (a share outside [0, 1] or not a finite number, a
    negative count, a chain below 1, a malformed progress rule, a bundle flag that is not a
    bool): one ProblemError naming the field and its value, from bounded_search and
    window_dual, before any work (a negative stall_grow would otherwise grow all but one
    candidate slot).  Values at the ends of each range are taken."""
    from jcco_jax.search.bounded import Settings, window_dual
    bad = [("dual_share", 1.5), ("setup_share", -0.1), ("greedy_share", float("nan")), ("dual_tree_share", "0.9"),
           ("stall_grow", -1), ("support_size", 2.5), ("dual_iterations", True), ("dual_stage_nodes", -3),
           ("dual_tree_nodes", -1), ("chain", 0), ("dual_progress", (0, 0.1)), ("dual_progress", (8, -0.1)),
           ("dual_progress", [8, 0.1]), ("dual_bundle", 1)]
    for name, value in bad:
        st = Settings()._replace(**{name: value})
        for call in (lambda: jcco_jax.bounded_search(paper, time_limit=60, progress=False, settings=st),
                     lambda: window_dual(paper, settings=st)):
            with pytest.raises(jcco_jax.ProblemError) as e:
                call()
            msg = str(e.value)
            assert msg.startswith(f"Settings.{name}={value!r}: expected ") and "\n" not in msg, msg
    edge = Settings(setup_share=0.0, dual_tree_share=1.0, stall_grow=0, support_size=0, dual_iterations=1,
                    dual_stage_nodes=0, dual_tree_nodes=0, chain=1, dual_progress=None, dual_bundle=False)
    r, _ = jcco_jax.bounded_search(paper, time_limit=60, progress=False, settings=edge)
    assert r.proven_optimal
