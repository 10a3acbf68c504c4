"""The perspective bound in the one-stage searches (docs/bounded.md, "The perspective bound
in the one-stage searches"): the own-time relaxation's, the window dual's and the dual
tree's searches bound their nodes by the perspective relaxation, computed on the stage
oracle's reduced problems and on the control rows that act.

Oracles: the decomposition's subset-lattice tables (not the stage oracle, not the
perspective kernel) enumerate every node's minimum; the full-size dense kernel (every
control row, Z_h whole) is the reference the reduced forms are compared with.
"""

import math

import numpy as np
import pytest

import jcco_jax
from jcco_jax.core.team import max_slots
from jcco_jax.search import perspective as persp_mod
from jcco_jax.search.bounded import bounded_search, setup as bsetup_mod
from jcco_jax.search.bounded import dual as bdual
from jcco_jax.search.perspective import PerspectiveOracle, perspective_data
from test_bounded import _case, _exact_tables, _force_small
from test_lowrank import _enumerated_shared
from test_window_dual import CASES, IDS


def _nodes(info, h, rng, count):
    """Random one-stage search nodes of stage h (0-based): labels per slot (0 free, 1
    shared, 2 never shared: the base G, the search's variables V and the nodes' choices
    among them) and prices on the free slots; the base and var masks they lie between."""
    m = len(info.slots[h + 1])
    base = sum(1 << b for b in range(m) if rng.random() < 0.4)
    var = ((1 << m) - 1) & ~base
    if m > 2:
        var &= ~(1 << int(rng.integers(m)))              # a slot never shared (the dual tree's exclusions)
    rows = []
    for _ in range(count):
        lab = np.full(m, 2)
        for b in range(m):
            if base >> b & 1:
                lab[b] = 1
            elif var >> b & 1:
                lab[b] = int(rng.choice([0, 0, 1, 2]))
        lam = np.where(lab == 0, rng.exponential(0.05, size=m), 0.0)
        rows.append((h, lab, lam))
    return base, var, rows


def _key(h, lab, lam):
    I = sum(1 << b for b in range(len(lab)) if lab[b] == 1)
    F = sum(1 << b for b in range(len(lab)) if lab[b] == 0)
    return (h, I, F, tuple((b, float(lam[b])) for b in range(len(lab)) if lab[b] == 0))


def _enumerated(f, h, lab, lam):
    """min over T in F of f_h(I + T) + lambda(T), from the tables."""
    I = sum(1 << b for b in range(len(lab)) if lab[b] == 1)
    F = [b for b in range(len(lab)) if lab[b] == 0]
    return min(f[h, I | sum(1 << F[i] for i in range(len(F)) if t >> i & 1)]
               + sum(lam[F[i]] for i in range(len(F)) if t >> i & 1) for t in range(1 << len(F)))


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_reduced_bounds_are_below_the_enumeration_and_at_least_the_full_ones(kw, rng, monkeypatch):
    """At random nodes of one-stage searches (a random base G shared, var V, each node
    between G and G + V) of every stage, the bound from the reduced problem (Sigma_h
    conditioned on G once, restricted to the state, the free columns and V's components)
    and its per-slot bounds are at most the enumerated minima (1e-9 of the stages' largest value), and, run to
    convergence, at least the full-size kernel's less 1e-7 of it (the reduced
    problem's separable part is at least as large: a principal submatrix).  Some node's
    bound is within 1 % of its minimum (so a reduced bound 1 % high fails), but where an
    observation is noise-free (the bound does not apply there)."""
    _force_small(monkeypatch)
    p = _case(rng, kw, 0.05)
    info = jcco_jax.compile_structure(p)
    f = _exact_tables(p, info)
    s = bsetup_mod.setup(p, info)
    full = PerspectiveOracle(perspective_data(s.data), max_slots(info))
    close, views = 0, 0
    for h in range(info.horizon):
        base, var, rows = _nodes(info, h, rng, 6)
        rec = s.oracle.reduced_record(h, base, var)
        assert rec is not None and rec.C is not None
        view = full.restricted([(h, rec)])
        assert view is not full
        views += 1
        keys = [_key(*row) for row in rows]
        keys = [k for k in keys if k[2]]                 # nodes with a free slot
        rows = [row for row in rows if _key(*row)[2]]
        if not keys:
            continue
        view.ensure(keys)
        got = np.array([view.get(k) for k in keys])
        inb = np.array([view._inb[k] for k in keys])
        ref = PerspectiveOracle(perspective_data(s.data), max_slots(info))
        ref.ensure(keys)
        scale = np.max(np.abs(f))                         # the stages' magnitude
        for k, row, g in zip(keys, rows, got):
            want = _enumerated(f, *row)
            assert g <= want + 1e-9 * scale, (h, k, g, want)
            if np.isfinite(ref.get(k)) and np.isfinite(g):
                assert g >= ref.get(k) - 1e-7 * scale, (h, k, g, ref.get(k))
            close += bool(np.isfinite(g) and g >= want - 0.01 * abs(want) and abs(want) > 1e-6 * scale)
        for r, (hh, lab, lam) in enumerate(rows):
            for b, w in _enumerated_shared(f, hh, lab, lam).items():
                assert inb[r, b] <= w + 1e-9 * scale, (h, b, inb[r, b], w)
    assert views == info.horizon and (close >= 1 or kw.get("singular"))   # noise-free: mostly -inf
    assert full.evaluations > 0                           # the views' bounds are counted by their oracle


@pytest.mark.parametrize("kw", [dict(structure="single_controller", n=3, H=4, delay=3),
                                dict(structure="turn_based", n=3, H=4, dx=2),
                                dict(structure="one_step_delay", n=3, H=2, dx=2, dys=[2, 1, 1], dus=[1, 2, 1])],
                         ids=["single_controller", "turn_based", "one_step_delay"])
def test_acting_controls_keep_the_bound(kw, rng, monkeypatch):
    """The perspective data keep only the control rows that act (a row with no coupling in
    Lambda_h and K_h = 0: a control with B = 0): one row under a single controller and
    under turns, every row where every agent acts.  At random nodes, run to convergence, the
    bounds equal those computed with every row (1e-8 of the stages' largest value; a row renumbered
    wrong, or a dropped row that acts, changes them) and stay below the enumeration."""
    p = _case(rng, kw, 0.05)
    Q2 = np.asarray(p.params.Q2)                          # each agent's control cost its own: no coupling
    p = p._replace(params=p.params._replace(Q2=np.stack([np.diag(np.diagonal(q)) for q in Q2])))
    info = jcco_jax.compile_structure(p)
    f = _exact_tables(p, info)
    s = bsetup_mod.setup(p, info)
    du = s.data.Lam.shape[-1]
    pd = perspective_data(s.data)
    if kw["structure"] == "one_step_delay":
        assert pd.Lam.shape[-1] == du
    else:
        assert pd.Lam.shape[-1] == 1 < du
    reduced = PerspectiveOracle(pd, max_slots(info))
    monkeypatch.setattr(persp_mod, "_acting_controls", lambda Lam, K, fr, fon: (Lam, K, fr))
    whole = PerspectiveOracle(perspective_data(s.data), max_slots(info))
    assert whole.data.Lam.shape[-1] == du
    checked = 0
    for h in range(info.horizon):
        _, _, rows = _nodes(info, h, rng, 6)
        rows = [row for row in rows if _key(*row)[2]]
        keys = [_key(*row) for row in rows]
        reduced.ensure(keys)
        whole.ensure(keys)
        scale = np.max(np.abs(f))
        for k, row in zip(keys, rows):
            want = _enumerated(f, *row)
            a, b = reduced.get(k), whole.get(k)
            assert a <= want + 1e-9 * scale
            assert (math.isinf(a) and math.isinf(b)) or abs(a - b) <= 1e-8 * scale, (h, k, a, b, want)
            checked += math.isfinite(a)
    assert checked >= 5


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_search_with_the_stage_searches_perspective_proves_the_optimum(kw, rng, monkeypatch):
    """With the perspective bound on (``perspective=True``: the main tree's and the
    one-stage searches') and the reduced problems forced on, the search proves the
    decomposition's optimum, and the window dual's stage searches took their bounds from
    reduced problems (views asked for and used)."""
    _force_small(monkeypatch)
    p = _case(rng, kw, 0.1)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    used = []
    real = PerspectiveOracle.restricted

    def recording(self, recs):
        view = real(self, recs)
        used.append(view is not self)
        return view

    monkeypatch.setattr(PerspectiveOracle, "restricted", recording)
    r, st = bounded_search(p, info=info, time_limit=None, progress=False, perspective=True)
    assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt), (r.best_total, opt)
    assert any(used) and st.perspective_bounds > 0


def test_default_rule_for_the_stage_searches(rng):
    """``perspective=None``: the one-stage searches get the perspective bound where some
    stage has more than PERSPECTIVE_MIN_VARIABLES own-time observations and windows overlap;
    not where they do not overlap (one-step delay: the main tree's rule), not with
    ``perspective=False``, and it is the main tree's oracle where there is one."""
    from jcco_jax.search.bounded.settings import PERSPECTIVE_MIN_VARIABLES as k
    big = _case(rng, dict(structure="single_controller", n=k + 2, H=3, delay=2, dx=1), 0.05)
    small = _case(rng, dict(structure="single_controller", n=3, H=4, delay=3), 0.05)
    osd = _case(rng, dict(structure="one_step_delay", n=k + 2, H=2, dx=1), 0.05)
    for p, want in ((big, True), (small, False), (osd, False)):
        info = jcco_jax.compile_structure(p)
        s = bsetup_mod.setup(p, info)
        got = bsetup_mod.stage_perspective_oracle(s, info, None)
        assert (got is not None) == want, p.name
        assert bsetup_mod.stage_perspective_oracle(s, info, False) is None
        main = bsetup_mod.perspective_oracle(s.data, info, s.comps, True)
        assert bsetup_mod.stage_perspective_oracle(s, info, True, main) is (main if want or p is small else None)
