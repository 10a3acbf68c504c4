"""The perspective bound in the one-stage searches (docs/bounded.md, "The perspective bound
in the one-stage searches"): the own-time relaxation's, the window dual's and the dual
tree's searches bound their nodes by the perspective relaxation, computed on the stage
oracle's reduced problems and on the control rows that act.

Oracles: the decomposition's subset-lattice tables (not the stage oracle, not the
perspective kernel) enumerate every node's minimum and the own-time relaxation's and the
window dual's values (tests/test_window_dual.py's enumeration); the full-size dense kernel
(every control row, Z_h whole) is the reference the reduced forms are compared with.  The
last three tests came from a sceptical review: views of several stages and acting rows of
several agents, the floors against their enumeration, and keys outside a view's record.
"""

import math

import numpy as np
import pytest

import jcco_jax
from jcco_jax.core.team import max_slots
from jcco_jax.search import perspective as persp_mod
from jcco_jax.search.bounded import bounded_search, setup as bsetup_mod
from jcco_jax.search.bounded.probes import window_dual
from jcco_jax.search.perspective import PerspectiveOracle, perspective_data
from problems import random_problem
from test_bounded import _case, _exact_tables, _force_small
from test_lowrank import _enumerated_shared
from test_window_dual import CASES, IDS, _const, _enumerated as _enumerated_split, _random_split, _windows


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


def _spy_views(monkeypatch) -> list:
    """Record, for every ``PerspectiveOracle.restricted`` call, whether it gave a view."""
    used, real = [], PerspectiveOracle.restricted

    def spy(self, recs):
        view = real(self, recs)
        used.append(view is not self)
        return view

    monkeypatch.setattr(PerspectiveOracle, "restricted", spy)
    return used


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


def test_window_dual_takes_the_perspective_setting(rng, monkeypatch):
    """``window_dual(perspective=...)``: with True its stage searches hold reduced views (the
    reduced problems forced on), with False none; both bounds at most the decomposition's
    optimum."""
    _force_small(monkeypatch)
    p = _case(rng, CASES[-2], 0.1)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    used = _spy_views(monkeypatch)
    on = window_dual(p, info, perspective=True)
    assert any(used) and on.bound <= opt + 1e-9 * abs(opt)
    used.clear()
    off = window_dual(p, info, perspective=False)
    assert not used and off.bound <= opt + 1e-9 * abs(opt)


def _problem(rng, structure, idle=False, dead_row=False, **kw):
    """random_problem with Q2 diagonal (so the perspective data drop the control rows that do
    not act); ``idle``: agent (h + 1) mod n without effect at stage h (the rows that act are
    those of several agents, every stage drops one); ``dead_row``: the second control of the
    first two-control agent without effect (an agent acting on one of its rows only)."""
    p = random_problem(rng, structure, alpha=0.05, **kw)
    P = p.params
    B = np.array(P.B)
    cu = np.concatenate([[0], np.cumsum(p.control_dims)]).astype(int)
    if idle:
        for h in range(B.shape[0]):
            i = (h + 1) % p.agents
            B[h, :, cu[i]:cu[i + 1]] = 0.0
    if dead_row:
        i = [j for j, d in enumerate(p.control_dims) if d > 1][0]
        B[:, :, cu[i] + 1] = 0.0
    Q2 = np.stack([np.diag(np.diagonal(q)) for q in np.asarray(P.Q2)])
    return p._replace(params=P._replace(B=B, Q2=Q2))


def _rows(rng, m, base, var, f, h, count):
    """Nodes between base and base + var, prices on the scale of the stage's gains."""
    gap = max(f[h, base] - f[h, base | var], 1e-300) / max(1, bin(var).count("1"))
    rows = []
    for _ in range(count):
        lab = np.full(m, 2)
        for b in range(m):
            lab[b] = 1 if base >> b & 1 else (int(rng.choice([0, 0, 0, 1, 2])) if var >> b & 1 else 2)
        lam = np.where(lab == 0, rng.exponential(size=m) * gap * float(rng.choice([0.03, 0.3, 1.0, 3.0])), 0.0)
        if any(lab == 0):
            rows.append((h, lab, lam))
    return rows


SWEEP = [dict(structure="single_controller", n=3, H=4, delay=3, dus=[2, 1, 1], dys=[1, 2, 1]),
         dict(structure="turn_based", n=3, H=4, dx=2, dus=[2, 1, 2]),
         dict(structure="one_step_delay", n=3, H=2, dx=2, dys=[1, 2, 1], idle=True),
         dict(structure="one_step_delay", n=4, H=2, dx=1, idle=True),
         dict(structure="one_step_delay", n=3, H=2, dx=2, dys=[2, 1, 1], dus=[1, 2, 1], dead_row=True)]
SWEEP_IDS = ["sc-2row", "tb-2row", "osd-idle", "osd4-idle", "osd-dead-row"]


@pytest.mark.parametrize("kw", SWEEP, ids=SWEEP_IDS)
def test_views_of_several_stages_and_rows_of_several_agents(kw, rng, monkeypatch):
    """Views of one stage and of every stage at once (the own-time relaxation's: the keys of
    stage h go to its stage's view, a routing slip reads another stage's), on problems whose
    acting control rows are several (of one agent, of several agents: a renumbering slip
    moves an own entry to another agent's row) or part of an agent's (its other row owns
    entries and does not act): bounds and per-slot bounds at most the enumerated minima (1e-9
    of the stages' largest value), and some within 1 % (so 1 % high fails)."""
    _force_small(monkeypatch)
    kw = dict(kw)
    dead = kw.get("dead_row", False)
    p = _problem(rng, kw.pop("structure"), **kw)
    info = jcco_jax.compile_structure(p)
    f = _exact_tables(p, info)
    scale = np.max(np.abs(f))
    s = bsetup_mod.setup(p, info)
    root = PerspectiveOracle(perspective_data(s.data), max_slots(info))
    # rows dropped (where an agent acts on part of its rows only, its other rows own entries)
    assert dead or root.data.Lam.shape[-1] < s.data.Lam.shape[-1]
    specs = []
    for h in range(info.horizon):
        m = len(info.slots[h + 1])
        base = sum(1 << b for b in range(m) if rng.random() < 0.4)
        var = ((1 << m) - 1) & ~base
        if m and var:
            specs.append((h, m, base, var, s.oracle.reduced_record(h, base, var)))
    views = [(root.restricted([(h, rec)]), [sp]) for sp in specs for h, rec in [(sp[0], sp[4])]]
    several = root.restricted([(h, rec) for h, _, _, _, rec in specs])
    views.append((several, specs))
    assert len(specs) < 2 or set(several.views) == {sp[0] for sp in specs}
    close = checked = 0
    for view, sps in views:
        assert view is not root
        rows = [r for h, m, base, var, _ in sps for r in _rows(rng, m, base, var, f, h, 6)]
        rows = list({_key(*r): r for r in rows}.values())
        keys = [_key(*r) for r in rows]
        view.ensure(keys)
        for k, row in zip(keys, rows):
            g, want = view.get(k), _enumerated(f, *row)
            assert g <= want + 1e-9 * scale, (k, g, want)
            checked += math.isfinite(g)
            close += bool(math.isfinite(g) and g >= want - 0.01 * abs(want))
            inb = view._inb[k]
            for b, w in _enumerated_shared(f, *row).items():
                assert inb[b] <= w + 1e-9 * scale, (k, b, inb[b], w)
    assert checked >= 10 and close >= 3


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_floors_with_the_stage_searches_perspective_are_enumerated(kw, rng, monkeypatch):
    """With the views on (forced small problems, ``perspective=True``: the main tree's and
    the one-stage searches'): the search proves the decomposition's optimum, its stage
    searches holding views; the own-time relaxation's proven bound is its enumerated optimum
    (a view bound too high, which the search with its exact incumbent still 'proves', raises
    it), and the window dual at random splits, one iteration, equals L(split) enumerated
    (1e-9 relative)."""
    _force_small(monkeypatch)
    p = _case(rng, kw, 0.1)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    price = np.asarray(info.layout.option_cost)
    own = _enumerated_split(info, f, const, {(k, st[0]): float(price[k]) for k, st in _windows(info).items()})
    used = _spy_views(monkeypatch)
    r, st = bounded_search(p, info=info, time_limit=None, progress=False, perspective=True)
    assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt), (r.best_total, opt)
    assert st.perspective_bounds > 0 or kw.get("singular")      # there the search may close at its roots
    assert any(used) and abs(st.relaxation_bound - own) <= 1e-9 * abs(opt), (st.relaxation_bound, own)
    used.clear()
    for split in [_random_split(info, rng) for _ in range(3)]:
        got = window_dual(p, info=info, split=split, iterations=1, perspective=True)
        want = _enumerated_split(info, f, const, split)
        assert got.open_stages == 0 and abs(got.bound - want) <= 1e-9 * abs(want), (got.bound, want)
    assert any(used)


def test_view_outside_its_record_is_not_a_false_bound(rng, monkeypatch):
    """A view asked for a key outside [G, G + V] (a free or shared slot its reduced problem
    does not hold) must not compute it on that problem: the key is the memo's, which the
    main tree reads too.  Bounds at most the enumerated minima."""
    _force_small(monkeypatch)
    p = random_problem(rng, "single_controller", n=3, H=4, delay=3, alpha=0.05)
    info = jcco_jax.compile_structure(p)
    f = _exact_tables(p, info)
    scale = np.max(np.abs(f))
    s = bsetup_mod.setup(p, info)
    root = PerspectiveOracle(perspective_data(s.data), max_slots(info))
    checked = 0
    for h in range(info.horizon):
        m = len(info.slots[h + 1])
        if m < 3:
            continue
        G, V = 1, ((1 << m) - 1) & ~3                    # slot 1 neither in G nor in V
        view = root.restricted([(h, s.oracle.reduced_record(h, G, V))])
        for lab in ([1, 0] + [0] * (m - 2), [1, 1] + [0] * (m - 2), [2, 2] + [0] * (m - 2)):
            lab = np.array(lab)
            lam = np.where(lab == 0, 0.02, 0.0)
            k = _key(h, lab, lam)
            view.ensure([k])
            assert view.get(k) <= _enumerated(f, h, lab, lam) + 1e-9 * scale, (h, lab, view.get(k))
            checked += 1
    assert checked >= 3


@pytest.mark.parametrize("unit", [1e-13, 1e13])
@pytest.mark.parametrize("kw", CASES[-2:], ids=IDS[-2:])
def test_cost_units_leave_the_proof_and_the_floor(kw, unit, rng, monkeypatch):
    """Every cost (Q1, Q2, the prices) times 1e-13 and 1e13, the views on: the search proves
    the scaled problem's optimum, unit times the problem's own (1e-9 relative), the own-time
    relaxation's bound is unit times its enumerated optimum, and the window dual at a random
    split (scaled) unit times its enumerated value (a view 1 % high fails there), and eight
    iterations of the ascent reach unit times the unscaled ascent's bound."""
    _force_small(monkeypatch)
    p = _case(rng, kw, 0.1)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    price = np.asarray(info.layout.option_cost)
    own = _enumerated_split(info, _exact_tables(p, info), _const(p, info),
                            {(k, st[0]): float(price[k]) for k, st in _windows(info).items()})
    P = p.params
    q = p._replace(params=P._replace(Q1=np.asarray(P.Q1) * unit, Q2=np.asarray(P.Q2) * unit),
                   alpha=tuple(float(a) * unit for a in p.alpha))
    used = _spy_views(monkeypatch)
    r, st = bounded_search(q, time_limit=None, progress=False, perspective=True)
    assert r.proven_optimal and abs(r.best_total - unit * opt) <= 1e-9 * unit * abs(opt), (r.best_total, unit * opt)
    assert any(used) and abs(st.relaxation_bound - unit * own) <= 1e-9 * unit * abs(opt)
    split = _random_split(info, rng)
    want = _enumerated_split(info, _exact_tables(p, info), _const(p, info), split)
    got = window_dual(q, split={k: x * unit for k, x in split.items()}, iterations=1, perspective=True)
    assert got.open_stages == 0 and abs(got.bound - unit * want) <= 1e-9 * unit * abs(want), (got.bound, unit * want)
    # the ascent (its deflected Polyak steps) takes the same path in any unit
    a, b = window_dual(p, iterations=8, perspective=True), window_dual(q, iterations=8, perspective=True)
    assert a.iterations == b.iterations and abs(b.bound - unit * a.bound) <= 1e-9 * unit * abs(a.bound), (a, b)


#: The programs a search's oracles compile (stage values one-pass and reduced, the
#: conditioned covariances, the precision, the perspective and latent bounds, the setup's
#: filter and N_h); anything else is a one-operation program JAX compiles per array shape for
#: eager work (``jnp.asarray`` of a NumPy array: "stage"; eager indexing, diagonals, ...).
_ORACLE_PROGRAMS = {"jit(no_sharing_basis)", "jit(stage_values)", "jit(_reduced_value)", "jit(conditioned_sigma)",
                    "jit(_precision)", "jit(_given_state)", "jit(perspective_bounds)", "jit(latent_bounds)"}


def test_the_oracles_compile_no_program_per_array_shape(rng, monkeypatch):
    """The stage and perspective oracles hand their host batches and tables to their jitted
    programs as they are (NumPy, or ``jax.device_put``), never through ``jnp.asarray`` or an
    eager operation, which compile a program for every new shape (docs/performance.md).  With
    JAX's caches and the library's cleared first, listening to JAX's compile events: a search
    with the one-stage searches' reduced views on, a fresh stage oracle's one-pass values and
    a structured oracle's latent bounds compile only the oracles' own programs (a fresh
    function compiled in the same window is heard)."""
    import jax
    from jcco_jax import programs
    from jcco_jax.search import stage as stage_mod
    from jcco_jax.search.stage import StageOracle
    from test_lowrank import _lowrank, structured_problem
    _force_small(monkeypatch)
    p = _case(rng, CASES[-2], 0.1)
    info = jcco_jax.compile_structure(p)
    s = bsetup_mod.setup(p, info)
    sp = structured_problem(rng, n=4, H=2, dx=2)
    sinfo, sdata, lr = _lowrank(sp)
    m = max_slots(sinfo)
    key = (0, 0, (1 << len(sinfo.slots[1])) - 1, tuple((b, 0.05) for b in range(len(sinfo.slots[1]))))
    names = []

    def heard(event, seconds, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            names.append(kw.get("fun_name"))

    used = _spy_views(monkeypatch)
    limit = programs.set_program_limit(1)          # past one program since the last clear
    try:
        assert programs.keep_room()                  # JAX's caches and the library's, cleared
    finally:
        programs.set_program_limit(limit)
    jax.monitoring.register_event_duration_secs_listener(heard)
    try:
        r, st = bounded_search(p, info=info, time_limit=None, progress=False, perspective=True)
        monkeypatch.setattr(stage_mod, "REDUCED_MIN", 10 ** 9)          # the one-pass values
        fresh_values = StageOracle(s.oracle.data, s.oracle.m).values([(h, 0) for h in range(len(s.full_h))])
        lat = PerspectiveOracle(perspective_data(sdata, lr), m)
        lat.ensure([key])

        def fresh(x):
            return x * 3.0 + 1.0
        jax.jit(fresh)(np.arange(7.0))
    finally:
        jax.monitoring.unregister_event_duration_listener(heard)
    assert r.proven_optimal and st.perspective_bounds > 0 and any(used)
    assert np.all(np.isfinite(fresh_values)) and lat.latent and math.isfinite(lat.get(key))
    assert "jit(fresh)" in names and "jit(stage_values)" in names and "jit(latent_bounds)" in names, sorted(set(names))
    assert set(names) - {"jit(fresh)"} <= _ORACLE_PROGRAMS, sorted(set(names) - _ORACLE_PROGRAMS)
