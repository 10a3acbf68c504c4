"""The window dual's bundle step (docs/bounded.md, "The bundle step"): a cutting-plane model
of the Lagrangian L, maximised in a box around the best split.

Oracles: the decomposition's subset-lattice tables (not the stage oracle) give L at any
split by enumeration, and the Lagrangian dual's optimum max L over every split as a linear
program over *every* set of every stage (no box, no cut generation, built here from the
tables and the structure's slots, not from the search's variables).
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import linprog

import jcco_jax
from jcco_jax.search import cutting_plane as cp, lagrangian as lag
from jcco_jax.search.bounded import Settings, bounded_search
from jcco_jax.search.bounded import dual as bdual
from jcco_jax.search.bounded.setup import setup as bsetup
from test_bounded import _case, _exact_tables
from test_window_dual import _const, _enumerated, _random_split, _windows

CASES = [dict(structure="single_controller", n=2, H=4, delay=3),
         dict(structure="single_controller", n=3, H=6, delay=4),
         dict(structure="turn_based", n=3, H=5, dx=2)]
IDS = ["sc3", "sc-d4", "tb3"]


def _dual_optimum(info, f, const, support=None):
    """max over splits of L, every stage of every window supported (or only the (option,
    stage) pairs in ``support``, the other slots shared free): the LP
    max sum_h theta_h, theta_h <= f_h(Z_h + T) + lambda_h(T) for every subset T of stage h's
    supported window slots, lambda >= 0 summing to each option's price."""
    price = np.asarray(info.layout.option_cost)
    win = {k: [s for s in st if support is None or (k, s) in support] for k, st in _windows(info).items()}
    var = {(k, s): i for i, (k, s) in enumerate((k, s) for k, st in sorted(win.items()) for s in st)}
    H, nv = info.horizon, len(var)
    rows, rhs = [], []
    for h in range(H):
        slots = info.slots[h + 1]
        at = {slots.index((info.options[k].agent, info.options[k].label_time)): i
              for (k, s), i in var.items() if s == h}
        bits = sorted(at)
        Z = ((1 << len(slots)) - 1) & ~sum(1 << b for b in bits)
        for T in range(1 << len(bits)):
            row = np.zeros(nv + H)
            row[nv + h] = 1.0
            for d, b in enumerate(bits):
                if T >> d & 1:
                    row[at[b]] = -1.0
            rows.append(row)
            rhs.append(f[h, Z | sum(1 << bits[d] for d in range(len(bits)) if T >> d & 1)])
    eq = np.zeros((len(win), nv + H))
    for r, k in enumerate(sorted(win)):
        for s in win[k]:
            eq[r, var[(k, s)]] = 1.0
    unit = float(price.max())                  # the LP in units of the largest price (its tolerances)
    res = linprog(np.r_[np.zeros(nv), -np.ones(H)], A_ub=np.array(rows), b_ub=np.array(rhs) / unit, A_eq=eq,
                  b_eq=np.array([price[k] for k in sorted(win)]) / unit,
                  bounds=[(0, None)] * nv + [(None, None)] * H, method="highs")
    assert res.status == 0
    return const - res.fun * unit


def _full_support(p, info):
    """The search's setup, its windows with every stage supported, and its stage solver."""
    s = bsetup(p, info)
    windows = [lag.Window(v.price, v.stages, v.bits, np.ones(len(v.stages), bool)) for v in s.variables]
    return s, windows, bdual.stage_solver(s, 64, [0], 20_000)


def _scaled(p, unit):
    P = p.params
    return p._replace(params=P._replace(Q1=np.asarray(P.Q1) * unit, Q2=np.asarray(P.Q2) * unit),
                      alpha=tuple(float(a) * unit for a in p.alpha))


@pytest.mark.parametrize("kw", CASES, ids=IDS)
@pytest.mark.parametrize("seed", [1, 2])
def test_bundle_ascent_reaches_the_dual_optimum(kw, seed, monkeypatch):
    """From the own-time split (below the dual's optimum on four of these six instances),
    the bundle ascent's bound is L at its split (enumerated, 1e-10), at most the dual's
    optimum and within 1e-9 of it (plain Polyak steps leave 3.9e-5 on sc-d4, seed 2, after 80
    iterations, deflected ones less); the model lies above L at random splits and meets it (within the stage
    searches' tolerances) at the best split, and its maximum over every split is at least
    the dual's optimum (it bounds L's)."""
    rng = np.random.default_rng(seed)
    p = _case(rng, kw, 0.05)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    best = _dual_optimum(info, f, const)
    price = np.asarray(info.layout.option_cost)
    own = _enumerated(info, f, const, {(k, st[0]): float(price[k]) for k, st in _windows(info).items()})
    s, windows, solve = _full_support(p, info)
    planes = cp.Planes(windows, info.horizon, s.const)
    got = lag.ascend(windows, info.horizon, s.const, solve, lambda: math.inf, max_iterations=80, planes=planes)
    at = bdual.split_dict(s.variables, got.split)
    assert abs(got.bound - _enumerated(info, f, const, at)) <= 1e-10 * abs(best)
    assert best - 1e-9 * abs(best) <= got.bound <= best + 1e-10 * abs(best), (got.bound, best, got.iterations)
    assert planes.value(got.split) - got.bound <= (info.horizon + 1) * s.tol + 1e-12 * abs(best)
    for _ in range(8):
        split = _random_split(info, rng)
        m = planes.value(bdual.given_split(s.variables, split))
        assert m >= _enumerated(info, f, const, split) - 1e-12 * abs(best)
    top = [lag.project_split(x, w.price, w.support) for x, w in zip(planes.propose(got.split, None), windows)]
    assert planes.value(top) >= best - 1e-10 * abs(best)
    assert own <= got.bound + (info.horizon + 1) * s.tol + 1e-12 * abs(best)
    if (kw["n"], seed) == (3, 2) and kw["structure"] == "single_controller":
        deflected = lag.ascend(windows, info.horizon, s.const, solve, lambda: math.inf, max_iterations=80)
        monkeypatch.setattr(lag, "DEFLECTION", 0.0)
        plain = lag.ascend(windows, info.horizon, s.const, solve, lambda: math.inf, max_iterations=80)
        assert plain.bound < best - 1e-6 * abs(best)
        assert plain.bound < deflected.bound <= best + 1e-10 * abs(best)


@pytest.mark.parametrize("unit", [1e-13, 1e13])
def test_bundle_ascent_in_any_cost_unit(unit, rng):
    """Q1, Q2 and the prices times 1e-13 and 1e13: the bundle ascent still reaches unit times
    the dual's optimum (1e-7; the LP's tolerances are absolute, so it must be scaled)."""
    p = _case(rng, CASES[1], 0.05)
    info = jcco_jax.compile_structure(p)
    best = _dual_optimum(info, _exact_tables(p, info), _const(p, info))
    q = _scaled(p, unit)
    s, windows, solve = _full_support(q, info)
    got = lag.ascend(windows, info.horizon, s.const, solve, lambda: math.inf, max_iterations=80,
                     planes=cp.Planes(windows, info.horizon, s.const))
    assert abs(got.bound - unit * best) <= 1e-7 * unit * abs(best), (got.bound, unit * best)


def test_a_failed_lp_falls_back_to_polyak_steps(rng, monkeypatch):
    """Where the LP reports no solution the model proposes nothing and the ascent takes
    Polyak steps: its bound stays L at its split, below the dual's optimum."""
    p = _case(rng, CASES[1], 0.05)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    best = _dual_optimum(info, f, const)
    s, windows, solve = _full_support(p, info)
    monkeypatch.setattr(cp, "linprog", lambda *a, **k: SimpleNamespace(status=4, x=None))
    planes = cp.Planes(windows, info.horizon, s.const)
    got = lag.ascend(windows, info.horizon, s.const, solve, lambda: math.inf, max_iterations=6, planes=planes)
    assert got.iterations == 6 and planes.propose(got.split, 0.1) is None
    at = bdual.split_dict(s.variables, got.split)
    assert abs(got.bound - _enumerated(info, f, const, at)) <= 1e-10 * abs(best) and got.bound <= best


def test_model_needs_a_cut_per_stage(rng):
    """No proposal before every stage has a cut; cuts that are not finite are left out."""
    p = _case(rng, CASES[0], 0.05)
    info = jcco_jax.compile_structure(p)
    s, windows, _ = _full_support(p, info)
    planes = cp.Planes(windows, info.horizon, s.const)
    own = [np.eye(1, len(w.stages))[0] * w.price for w in windows]
    assert planes.propose(own, 0.1) is None and planes.value(own) == math.inf
    planes.add(own, [0] * info.horizon, [1.0] + [math.inf] * (info.horizon - 1))
    assert planes.propose(own, 0.1) is None
    planes.add(own, [0] * info.horizon, [1.0] * info.horizon)
    assert planes.propose(own, 0.1) is not None and planes.value(own) == s.const + info.horizon


@pytest.mark.parametrize("bundle", [True, False])
def test_search_proves_the_optimum_with_either_step(bundle, rng):
    """bounded_search proves the decomposition's optimum with the bundle step
    (``Settings(dual_bundle=True)``) and with Polyak steps (the default)."""
    p = _case(rng, CASES[1], 0.02)
    info = jcco_jax.compile_structure(p)
    opt = jcco_jax.decomposition_search(p, info=info).best_total
    r, st = bounded_search(p, info=info, time_limit=None, progress=False, settings=Settings(dual_bundle=bundle))
    assert r.proven_optimal and abs(r.best_total - opt) <= 1e-9 * abs(opt)
    assert r.lower_bound <= opt + 1e-12 * abs(opt)


def _support_split(variables, windows, rng):
    """A random split on the windows' supports, as {(option, stage): share}."""
    out = {}
    for v, w in zip(variables, windows):
        on = np.flatnonzero(w.support)
        x = rng.exponential(size=len(on)) * (rng.random(len(on)) < 0.6)
        x[rng.integers(len(on))] += 0.1
        out.update({(v.option, v.stages[r]): float(y) for r, y in zip(on, v.price * x / x.sum()) if y > 0})
    return out


@pytest.mark.parametrize("kw", CASES[1:], ids=IDS[1:])
def test_bundle_dual_over_a_growing_support(kw, rng, monkeypatch):
    """run_dual(bundle=True) from the own-time support (support_size 0) grows the support and
    keeps one model across the supports (Planes.widen): its bound is L at its split, at most
    the full dual's optimum and within 1e-9 of the LP optimum over its last support (the
    ascent on it converged); the model lies above L at random splits of the last support (a
    cut dropping a newly supported slot, or a widen that keeps the old variables, fails)."""
    made = []

    class Recorded(cp.Planes):
        def widen(self, windows):
            self.given = list(windows)         # the supports run_dual passed (not the model's copy)
            self.widths = getattr(self, "widths", []) + [sum(int(w.support.sum()) for w in windows)]
            super().widen(windows)
            if self not in made:
                made.append(self)

    monkeypatch.setattr(cp, "Planes", Recorded)
    p = _case(rng, kw, 0.05)
    info = jcco_jax.compile_structure(p)
    f, const = _exact_tables(p, info), _const(p, info)
    full = _dual_optimum(info, f, const)
    s = bsetup(p, info)
    run = bdual.run_dual(s, lambda: math.inf, None, 0.0, support_size=0, max_iterations=300, bundle=True)
    planes, = made
    assert len(planes.widths) >= 2 and planes.widths == sorted(set(planes.widths)), planes.widths
    assert run.dual.iterations < 300
    last = {(v.option, v.stages[r]) for v, w in zip(s.variables, planes.given) for r in np.flatnonzero(w.support)}
    on_last = _dual_optimum(info, f, const, last)
    at = bdual.split_dict(s.variables, run.dual.split)
    assert set(at) <= last
    assert abs(run.dual.bound - _enumerated(info, f, const, at)) <= 1e-10 * abs(full)
    assert on_last - 1e-9 * abs(full) <= run.dual.bound <= full + 1e-10 * abs(full), (run.dual.bound, on_last, full)
    for _ in range(12):
        split = _support_split(s.variables, planes.given, rng)
        m = planes.value(bdual.given_split(s.variables, split))
        assert m >= _enumerated(info, f, const, split) - 1e-12 * abs(full), split


def test_bundle_record_moves_and_resizes_the_box():
    """The box's rule (docs/bounded.md): a better L moves the centre, and doubles r (up to the
    whole price) where it made at least 70 % of the model's predicted rise, else keeps r; an L
    no better shrinks r by 0.7 and keeps the centre."""
    old, new = [np.array([1.0, 0.0])], [np.array([0.5, 0.5])]
    state = lag._Ascent(10.0, old, 0, None, 0.2, 0)
    got = lambda L: lag.NodeValue(L, [L], [0], 0)
    step = lag._Step(10.0, 11.0, False)
    worse = lag._bundle_record(state, got(9.0), new, step)
    assert worse.best == 10.0 and worse.scale == pytest.approx(0.14, rel=1e-15) and worse.split[0].tolist() == [1.0, 0.0]
    good = lag._bundle_record(state, got(10.75), new, step)
    assert good.best == 10.75 and good.scale == pytest.approx(0.4, rel=1e-15) and good.split[0].tolist() == [0.5, 0.5]
    small = lag._bundle_record(state, got(10.5), new, step)
    assert small.best == 10.5 and small.scale == pytest.approx(0.2, rel=1e-15) and small.split[0].tolist() == [0.5, 0.5]
    assert lag._bundle_record(state._replace(scale=0.8), got(10.9), new, step).scale == 1.0


def test_convergence_is_the_models_maximum_not_the_boxs():
    """One observation over two stages, price 1; the model min(l0, 0.8) + min(1 - l0, 0.8)
    is 0.8 at the own time and 1 at l0 in [0.2, 0.8].  From the own time in a box of 1e-12
    the model barely rises, yet the ascent has not converged (its maximum is 0.2 higher);
    at l0 = 0.5 (L = 1) it has."""
    windows = [lag.Window(1.0, (0, 1), (0, 0), np.array([True, True]))]
    planes = cp.Planes(windows, 2, 0.0)
    planes.add([np.array([1.0, 0.0])], [1, 1], [1.0, 0.0])     # f = 0 with the slot shared
    planes.add([np.array([0.0, 1.0])], [0, 0], [0.8, 0.8])     # f = 0.8 without it
    for l0, want in ((1.0, 0.8), (0.5, 1.0), (0.1, 0.9)):
        assert planes.value([np.array([l0, 1.0 - l0])]) == pytest.approx(want, rel=1e-15)
    tiny = lag._Ascent(0.8, [np.array([1.0, 0.0])], 0, None, 1e-12, 0)
    lam, step = lag._bundle_step(planes, windows, tiny, math.inf, 0.0)
    assert step.model - step.center <= 1e-11 and not step.converged
    at_top = lag._Ascent(1.0, [np.array([0.5, 0.5])], 0, None, 0.1, 0)
    assert lag._bundle_step(planes, windows, at_top, math.inf, 0.0)[1].converged
