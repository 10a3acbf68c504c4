"""The latent dual (jcco_jax.search.latent; docs/bounded.md, "The latent dual"): the
structured perspective bound from its dual side, du r variables, O(n) an evaluation.

Oracles independent of its code: enumerated minima over a node's schedules from the
decomposition's dense subset-lattice tables, the accelerated proximal-gradient kernel run to
convergence (the same relaxation from the primal side), and f_h(I + F) where every price is 0."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax
from jcco_jax.core.team import max_slots
from jcco_jax.search import latent, lowrank
from jcco_jax.search.perspective import PerspectiveOracle, perspective_data, structured_values_jit
from test_bounded import _exact_tables
from test_lowrank import (STRUCTURED, STRUCTURED_IDS, _bounds, _check_slot_bounds, _enumerated, _enumerated_shared,
                          _lowrank, _random_nodes, structured_problem)


def _inputs(rows, m, scale=1.0):
    B = len(rows)
    hs = np.array([r[0] for r in rows])
    sh, fr, pr = np.zeros((B, m)), np.zeros((B, m)), np.zeros((B, m))
    for k, (h, lab, lam) in enumerate(rows):
        ms = len(lab)
        sh[k, :ms], fr[k, :ms], pr[k, :ms] = lab == 1, lab == 0, lam * scale
    return hs, sh, fr, pr


def _latent(pd, rows, m, scale=1.0, iterations=600, start=None):
    """(bounds (B,), inb (B, m)) of the latent dual, one node a call (as the CPU oracle runs it)."""
    hs, sh, fr, pr = _inputs(rows, m, scale)
    du, r = pd.own.shape[1], pd.lowrank.F.shape[-1]
    vals, inbs = [], []
    for k in range(len(rows)):
        G0 = np.zeros((1, du, r)) if start is None else start[k][None]
        v, _, inb = latent.latent_bounds_jit(pd, *(jnp.asarray(x[k: k + 1]) for x in (hs, sh, fr, pr)),
                                             jnp.full(1, np.inf), jnp.asarray(G0),
                                             iterations=iterations)
        vals.append(float(v[0]))
        inbs.append(np.asarray(inb[0]))
    return np.array(vals), np.stack(inbs)


@pytest.mark.parametrize("kw", STRUCTURED, ids=STRUCTURED_IDS)
def test_latent_bound_is_below_the_enumeration_and_reaches_the_relaxation(kw, rng):
    """At random nodes: the latent bound is at most the enumerated minimum (1e-9 relative);
    it reaches the primal kernel's converged bound of the same relaxation (within 1e-5 of the
    enumerated minimum, and never far above it: both bound the same minimum); with every
    price 0 it is f_h(I + F) (the convex problem's strong duality: a wrong term fails; with
    correlated noise, whose structured problem is weaker, the structured f~_h(I + F))."""
    p = structured_problem(rng, **kw)
    info, data, lr = _lowrank(p)
    f = _exact_tables(p, info)
    rows = _random_nodes(rng, info, 16)
    m = max_slots(info)
    pd = perspective_data(data, lr)
    got, _ = _latent(pd, rows, m)
    primal = _bounds(pd, rows, m)
    best, full = _enumerated(f, rows)
    scale = np.abs(best)
    assert np.all(np.isfinite(got))
    assert np.all(got <= best + 1e-9 * scale), np.max((got - best) / scale)
    assert np.all(got >= primal - 1e-5 * scale), np.min((got - primal) / scale)
    zero = np.array([not np.any(r[2]) for r in rows])
    assert zero.sum() >= 3
    hs, sh, fr, _ = _inputs(rows, m)
    weak = np.asarray(structured_values_jit(pd, jnp.asarray(hs), jnp.asarray(sh + fr)))   # by the primal solve
    assert np.all(weak <= full + 1e-9 * scale)
    if lowrank.exact(lr):
        np.testing.assert_allclose(weak, full, rtol=1e-9)
    if kw.get("corr"):
        assert np.any(weak < full - 1e-6 * scale)                    # the case is a weaker problem
    np.testing.assert_allclose(got[zero], weak[zero], rtol=1e-7)


@pytest.mark.parametrize("kw", STRUCTURED[:4], ids=STRUCTURED_IDS[:4])
def test_any_gamma_gives_a_bound(kw, rng):
    """Weak duality, the certificate's whole argument: the exact dual at random Gammas (of
    several sizes, warm starts as a parent would pass them) is at most the enumerated minimum,
    and so is each per-slot value with that slot shared; a sign error or a dropped term of
    the dual fails at random points far more often than at the optimum.  A slot left unshared
    gives the same dual as a component of no slot (owned, never shareable)."""
    p = structured_problem(rng, **kw)
    info, data, lr = _lowrank(p)
    f = _exact_tables(p, info)
    rows = _random_nodes(rng, info, 8)
    m = max_slots(info)
    pd = perspective_data(data, lr)
    hs, sh, fr, pr = _inputs(rows, m)
    du, r = pd.own.shape[1], lr.F.shape[-1]
    best, _ = _enumerated(f, rows)
    finite = moves = 0
    for k, (h, lab, lam) in enumerate(rows):
        lt = latent._parts(pd, jnp.asarray(hs[k]), jnp.asarray(sh[k]), jnp.asarray(fr[k]), jnp.asarray(pr[k]))
        want = _enumerated_shared(f, h, lab, lam)
        for size in (0.1, 1.0, 10.0):
            G = size * rng.normal(size=(du, r))
            v, inc = (np.asarray(x) for x in latent._dual(lt, jnp.asarray(G), 0.0))
            assert v <= best[k] + 1e-9 * abs(best[k])
            finite += np.isfinite(v)
            out = [b for b in range(len(lab)) if lab[b] == 2]
            if out:          # a slot left unshared counts as a component of no slot: the same dual
                cs = np.asarray(lt.col_slot).copy()
                cs[np.isin(cs, out)] = m
                moved = float(latent._dual(lt._replace(col_slot=jnp.asarray(cs)), jnp.asarray(G), 0.0)[0])
                assert abs(moved - float(v)) <= 1e-12 * abs(float(v)), (moved, float(v))
                moves += 1
            for b, w in want.items():
                assert v + inc[b] <= w + 1e-9 * abs(w), (k, b)
    assert finite == 3 * len(rows)
    assert moves >= 3


@pytest.mark.parametrize("kw", [STRUCTURED[0], STRUCTURED[1], STRUCTURED[3]], ids=["scalar", "blocks", "turn_based"])
def test_latent_child_bounds_are_below_the_enumeration(kw, rng):
    """The per-slot bounds at the dual's optimum: at most the enumerated minimum over the
    node's schedules sharing that slot (1e-9 relative), at least the node's bound, above it
    somewhere (so a value that ignores b's price fails), -inf on the slots not free.  (They
    are not always above the primal kernel's lambda_b - kappa_b / 4: each is the best of its
    own iterates, and neither kernel maximises a child's bound.)"""
    p = structured_problem(rng, **kw)
    info, data, lr = _lowrank(p)
    f = _exact_tables(p, info)
    rows = _random_nodes(rng, info, 12)
    m = max_slots(info)
    pd = perspective_data(data, lr)
    vals, inb = _latent(pd, rows, m)
    _, inb_primal = _bounds(pd, rows, m, shared=True)
    checked = _check_slot_bounds(f, rows, vals, inb)
    stronger = sum(inb[k, b] > inb_primal[k, b] + 1e-6 * abs(w) for k, b, w in checked)
    print(f"stronger than the primal kernel's on {stronger} slots")


@pytest.mark.parametrize("scale", [1e-13, 1e13])
def test_latent_bounds_in_other_cost_units(scale, rng):
    """Every cost matrix and price times 1e-13 or 1e13: the latent bounds scale exactly
    (1e-8 relative; the smoothing levels are relative to the node's own cost)."""
    seed = int(rng.integers(1 << 30))
    base = structured_problem(np.random.default_rng(seed), n=4, H=2, dx=2)
    other = structured_problem(np.random.default_rng(seed), n=4, H=2, dx=2, scale=scale)
    rows = _random_nodes(np.random.default_rng(seed + 1), jcco_jax.compile_structure(base), 8)
    vals = []
    for p, s in ((base, 1.0), (other, scale)):
        info, data, lr = _lowrank(p)
        vals.append(_latent(perspective_data(data, lr), rows, max_slots(info), s)[0])
    np.testing.assert_allclose(vals[1], scale * vals[0], rtol=1e-8)


def test_latent_bounds_under_vmap_jit_and_warm_starts(rng):
    """A batch of 3 vmapped equals the nodes one by one (1e-9 relative), under an outer jit as
    well; a random warm start (as a parent's last Gamma) still gives a bound at most the
    enumerated minimum, and a bound stopped at its target is at most the converged one."""
    p = structured_problem(rng, n=4, H=2, dx=2)
    info, data, lr = _lowrank(p)
    f = _exact_tables(p, info)
    rows = _random_nodes(rng, info, 3)
    m = max_slots(info)
    pd = perspective_data(data, lr)
    one, _ = _latent(pd, rows, m)
    hs, sh, fr, pr = (jnp.asarray(x) for x in _inputs(rows, m))
    du, r = pd.own.shape[1], lr.F.shape[-1]
    run = jax.jit(lambda pd, *a: latent.latent_bounds(pd, *a, iterations=600)[0])
    batch = np.asarray(run(pd, hs, sh, fr, pr, jnp.full(3, np.inf), jnp.zeros((3, du, r))))
    np.testing.assert_allclose(batch, one, rtol=1e-9)
    best, _ = _enumerated(f, rows)
    warm, _ = _latent(pd, rows, m, start=rng.normal(size=(3, du, r)))
    assert np.all(warm <= best + 1e-9 * np.abs(best))
    stopped = np.asarray(run(pd, hs, sh, fr, pr, jnp.asarray(one - 0.2 * np.abs(one)), 
                             jnp.zeros((3, du, r))))
    assert np.all(stopped <= one + 1e-12 * np.abs(one))
    assert np.all(stopped >= one - 0.2 * np.abs(one))


def test_the_structured_oracle_runs_the_latent_dual(rng):
    """PerspectiveOracle on structured data computes its bounds with the latent dual (its
    warm starts are Gammas (du, r)), and on dense data with the primal kernel."""
    p = structured_problem(rng, n=4, H=2, dx=2)
    info, data, lr = _lowrank(p)
    m = max_slots(info)
    o = PerspectiveOracle(perspective_data(data, lr), m)
    d = PerspectiveOracle(perspective_data(data), m)
    assert o.latent and not d.latent
    key = (0, 0, (1 << len(info.slots[1])) - 1, tuple((b, 0.05) for b in range(len(info.slots[1]))))
    o.ensure([key])
    d.ensure([key])
    assert o._warm[key][0].shape == (p.params.Q2.shape[-1], lr.F.shape[-1])
    assert abs(o.get(key) - d.get(key)) <= 1e-6 * abs(d.get(key))


@pytest.mark.parametrize("kw", [STRUCTURED[0], STRUCTURED[1], STRUCTURED[3]], ids=["scalar", "blocks", "turn_based"])
def test_the_stopping_rules_upper_bound_is_above_every_dual(kw, rng):
    """The relaxed objective at the point a Gamma gives (latent._primal, which ends a node's
    iterations once it meets the bound) is at least the exact dual at any other
    Gamma (weak duality between the relaxation and its dual), at every smoothing level; and at
    the dual's optimum the two nearly meet (so the rule can end a node that has converged)."""
    for _ in range(5):                     # a draw may lack the form (a turn-based stage without noise left)
        info, data, lr = _lowrank(structured_problem(rng, **kw))
        if lr is not None:
            break
    assert lr is not None
    rows = _random_nodes(rng, info, 6)
    m = max_slots(info)
    pd = perspective_data(data, lr)
    hs, sh, fr, pr = _inputs(rows, m)
    du, r = pd.own.shape[1], lr.F.shape[-1]
    best, _ = _latent(pd, rows, m)
    met = 0
    for k in range(len(rows)):
        lt = latent._parts(pd, jnp.asarray(hs[k]), jnp.asarray(sh[k]), jnp.asarray(fr[k]), jnp.asarray(pr[k]))
        duals = [float(latent._dual(lt, jnp.asarray(s * rng.normal(size=(du, r))), 0.0)[0]) for s in (0.1, 1.0)]
        low = max(duals + [best[k]])
        for s in (0.1, 1.0, 10.0):
            G = jnp.asarray(s * rng.normal(size=(du, r)))
            for mu in (0.0, 1e-3 * float(lt.scale)):
                assert float(latent._primal(lt, G, mu)) >= low - 1e-9 * abs(low)
        hs1, sh1, fr1, pr1 = (jnp.asarray(x[k: k + 1]) for x in (hs, sh, fr, pr))
        _, G, _ = latent.latent_bounds_jit(pd, hs1, sh1, fr1, pr1, jnp.full(1, np.inf),
                                           jnp.zeros((1, du, r)), iterations=600)
        up = float(latent._primal(lt, G[0], 1e-8 * float(lt.scale)))
        met += up - best[k] <= 1e-4 * abs(best[k])
    assert met >= len(rows) // 2


def test_latent_bound_is_not_raised_by_the_inverses_rounding(rng):
    """Cheap control (Lambda's condition number about 5e5, COND_MAX 1e6): the bound at random
    nodes, and the exact dual at points near its optimum, are at most the enumerated minimum
    within 1e-12 relative.  With Lambda~^{-1} (Woodbury form) in the value, its rounding,
    about eps cond(Lambda~) of the cost, entered the dual, and the best of the iterates picked
    it up: 1.3e-10 above the minimum here (about 3e-16 cond(Lambda~): 3e-10, a third of the
    certificate's GAP_RTOL, at COND_MAX)."""
    p = structured_problem(rng, n=4, H=2, dx=2, cheap=2e-5, sigma0=1e-3)
    info, data, lr = _lowrank(p)
    assert max(np.linalg.cond(np.asarray(data.Lam[h])) for h in range(2)) > 2e5
    f = _exact_tables(p, info)
    rows = _random_nodes(rng, info, 12)
    m = max_slots(info)
    pd = perspective_data(data, lr)
    hs, sh, fr, pr = _inputs(rows, m)
    B = len(rows)
    du, r = pd.own.shape[1], lr.F.shape[-1]
    got, Gams, _ = latent.latent_bounds_jit(pd, *(jnp.asarray(x) for x in (hs, sh, fr, pr)), jnp.full(B, np.inf),
                                            jnp.zeros((B, du, r)), iterations=600)
    got, Gams = np.asarray(got), np.asarray(Gams)
    best, _ = _enumerated(f, rows)
    assert np.all(np.isfinite(got))
    assert np.all(got <= best + 1e-12 * np.abs(best)), np.max((got - best) / np.abs(best))
    for k in range(B):
        lt = latent._parts(pd, jnp.asarray(hs[k]), jnp.asarray(sh[k]), jnp.asarray(fr[k]), jnp.asarray(pr[k]))
        for _ in range(10):
            G = Gams[k] * (1.0 + 1e-7 * rng.normal(size=Gams[k].shape))
            v = float(latent._dual(lt, jnp.asarray(G), 0.0)[0])
            assert v <= best[k] + 1e-12 * abs(best[k]), (k, (v - best[k]) / abs(best[k]))


def test_a_start_that_is_not_finite_is_not_taken(rng):
    """A warm start with a NaN or an inf (a parent's diverged iterate) gives the bounds, per-slot
    bounds and last Gammas of a cold start: never NaN, and not the dual at 0 (0 x NaN is NaN:
    every iterate after it, and every child started from it, would be stuck there)."""
    p = structured_problem(rng, n=4, H=2, dx=2)
    info, data, lr = _lowrank(p)
    rows = _random_nodes(rng, info, 3)
    m = max_slots(info)
    pd = perspective_data(data, lr)
    hs, sh, fr, pr = (jnp.asarray(x) for x in _inputs(rows, m))
    du, r = pd.own.shape[1], lr.F.shape[-1]
    run = lambda G0: [np.asarray(x) for x in latent.latent_bounds_jit(  # noqa: E731
        pd, hs, sh, fr, pr, jnp.full(3, np.inf), jnp.asarray(G0), iterations=600)]
    cold = run(np.zeros((3, du, r)))
    bad = np.full((3, du, r), 0.01)
    bad[0, 0, 0], bad[1] = np.nan, np.inf
    bad[2, -1, -1] = -np.inf
    warm = run(bad)
    for a, b in zip(warm, cold):
        assert not np.any(np.isnan(a))
        np.testing.assert_array_equal(a, b)
    assert np.all(np.isfinite(warm[1]))
    best, _ = _enumerated(_exact_tables(p, info), rows)
    assert np.all(cold[0] > 0.5 * best)                      # the case is not the dual at 0


def test_a_noise_free_column_that_can_be_used_makes_no_bound(rng):
    """A column with no noise left (dn = 0) but latent weight, that a free slot or an owner can
    use: its term of the dual is unbounded below, so the bound is -inf (as are the per-slot
    bounds), where a dropped term would give a finite number (dn = 0 made here in the
    structured data: lowrank_data itself refuses noise-free observations)."""
    p = structured_problem(rng, n=4, H=2, dx=2)
    info, data, lr = _lowrank(p)
    m = max_slots(info)
    dx = lr.F.shape[-1]
    rows = [(0, np.zeros(len(info.slots[1]), int), np.full(len(info.slots[1]), 0.05))]     # every slot free
    pd = perspective_data(data, lr)
    before, _ = _latent(pd, rows, m)
    assert np.all(np.isfinite(before))
    pd0 = pd._replace(lowrank=lr._replace(d=lr.d.at[0, dx].set(0.0)))
    got, inb = _latent(pd0, rows, m)
    assert np.all(np.isneginf(got)) and np.all(np.isneginf(inb))


def test_search_with_the_latent_dual_proves_the_decompositions_optimum(rng, monkeypatch):
    """The bounded search with the latent dual as its perspective oracle (the structured form
    forced, and the primal structured kernel made to look too costly, as past about 380
    agents): it proves the decomposition's optimum (total within 1e-9) with perspective
    bounds computed, on a one-step-delay and a block (2 controls, 2 components) team."""
    from jcco_jax.search import perspective as P
    from jcco_jax.search.bounded import bounded_search
    import jcco_jax.search.bounded.setup as setup_mod
    made = []
    real = P.PerspectiveOracle

    def spy(*a, **k):
        o = real(*a, **k)
        made.append(o.latent)
        return o
    monkeypatch.setattr(setup_mod, "_dense_work", lambda data: np.inf)
    monkeypatch.setattr(setup_mod, "_structured_work", lambda data, info: 1e12)
    monkeypatch.setattr(P, "PerspectiveOracle", spy)
    for kw in (dict(n=8, H=2, dx=2, alpha=0.02), dict(n=5, H=2, dx=2, dys=[2, 1, 1, 2, 1], dus=[1, 2, 1, 1, 2], alpha=0.02)):
        p = structured_problem(rng, **kw)
        opt = jcco_jax.decomposition_search(p).best_total
        r, st = bounded_search(p, time_limit=None, perspective=True, progress=False)
        assert made[-1] is True
        assert st.perspective_bounds > 0
        assert r.proven_optimal
        assert abs(r.best_total - opt) <= 1e-9 * abs(opt)
