"""The structured perspective oracle (jcco_jax.search.lowrank; docs/bounded.md, "The
structured perspective oracle"): Sigma_h = F F' + N, Lambda_h = Q2_h + U U'.

Oracles independent of the structured code: the decomposition's subset-lattice tables
(every f_h(sigma) by the dense one-pivot conditioning of core.team), enumerated minima over a
node's schedules, and the dense perspective kernel."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax
from jcco_jax.core.team import max_slots
from jcco_jax.experiment import controller_mask
from jcco_jax.search import lowrank
import jcco_jax.search.bounded.setup as setup_mod
from jcco_jax.search.bounded import bounded_search
from jcco_jax.search.perspective import _bounds_jit, perspective_data, structured_values_jit
from jcco_jax.search.stage import StageOracle, stage_data
from test_bounded import _exact_tables        # the decomposition's dense subset-lattice tables


def _block_diag(blocks):
    n = sum(b.shape[0] for b in blocks)
    out, o = np.zeros((n, n)), 0
    for b in blocks:
        out[o:o + b.shape[0], o:o + b.shape[0]] = b
        o += b.shape[0]
    return out


def structured_problem(rng, n=4, H=2, dx=2, dys=None, dus=None, corr=0.0, structure="one_step_delay",
                       alpha=0.05, scale=1.0, noise_free=False, coupled_q2=False, sigma0=1.0, cheap=1.0):
    """A random problem with the structure: Q2 block-diagonal by agent (blocks of 2 controls
    are full), observation noises independent across components unless ``corr`` (the
    correlation within an agent's block); ``scale`` multiplies every cost matrix, ``cheap``
    Q2 alone (cheap control: Lambda ill-conditioned), ``sigma0`` the process noise; under
    turn_based B is zero outside each time's controller."""
    dys = dys or [1] * n
    dus = dus or [1] * n
    dy, du = sum(dys), sum(dus)
    M = rng.normal(size=(dx, dx))
    A = np.stack([M * 0.9 / max(np.max(np.abs(np.linalg.eigvals(M))), 1e-9)] * H)
    B = rng.normal(size=(H, dx, du))
    if structure == "turn_based":
        B = B * np.repeat(controller_mask("turn_based", n, H), dus, axis=1)[:, None, :]
    E = rng.normal(size=(H, dy, dx))

    def psd(d, eps):
        G = rng.normal(size=(d, d))
        return G @ G.T / d + eps * np.eye(d)

    def noise(d):
        v = np.diag(rng.uniform(0.3, 1.5, size=d))
        C = (1 - corr) * np.eye(d) + corr * np.ones((d, d))
        s = np.sqrt(np.diag(v))
        return s[:, None] * C * s[None, :]

    So = np.stack([_block_diag([noise(d) for d in dys]) for _ in range(H)])
    if noise_free:
        So[:, 0, :] = 0.0
        So[:, :, 0] = 0.0
    Q2 = np.stack([_block_diag([psd(d, 0.5) for d in dus]) for _ in range(H)])
    if coupled_q2:
        Q2[:, 0, 1] = Q2[:, 1, 0] = 0.1
    return jcco_jax.make_problem(
        A=A, B=B, E=E, Sigma_1=psd(dx, 0.5), Sigma_0=sigma0 * np.stack([psd(dx, 0.2) for _ in range(H)]),
        Sigma_obs=So, Q1=scale * np.stack([psd(dx, 0.5) for _ in range(H + 1)]), Q2=scale * cheap * Q2,
        obs_dims=dys, control_dims=dus,
        baseline={"structure": structure}, alpha=[alpha * scale * (1 + i % 3) for i in range(n)], name="structured")


def _lowrank(p):
    info = jcco_jax.compile_structure(p)
    _, data = stage_data(p, info)
    lr = lowrank.lowrank_data(data.Sigma, data.Lam, data.fr, data.fc, data.fon, p.params.Q2, p.params.B,
                              p.control_dims)
    return info, data, lr


def _random_nodes(rng, info, count):
    """count (stage, labels, prices) rows: labels 0 free, 1 shared, 2 not shared."""
    rows = []
    for k in range(count):
        h = k % info.horizon
        ms = len(info.slots[h + 1])
        lab = rng.integers(0, 3, size=ms)
        lab[rng.integers(ms)] = 0
        lam = rng.uniform(0, 0.3, size=ms) * (rng.random(ms) < 0.8) if k % 3 else np.zeros(ms)
        rows.append((h, lab, lam))
    return rows


def _bounds(pd, rows, m, scale=1.0, shared=False):
    """Perspective bounds of the rows (to convergence) in batches of 4; ``shared``: also
    the per-slot bounds with that slot shared (B, m)."""
    B = len(rows)
    hs = np.array([r[0] for r in rows])
    sh, fr, pr = np.zeros((B, m)), np.zeros((B, m)), np.zeros((B, m))
    for k, (h, lab, lam) in enumerate(rows):
        ms = len(lab)
        sh[k, :ms], fr[k, :ms], pr[k, :ms] = lab == 1, lab == 0, lam * scale
    extra = (np.full(B, np.inf), np.full(B, -np.inf), np.zeros((B,) + pd.own.shape[1:]), np.zeros(B))
    out = [_bounds_jit(pd, *(jnp.asarray(x[i: i + 4]) for x in (hs, sh, fr, pr) + extra), 400, per_node_nu=True)
           for i in range(0, B, 4)]
    vals = np.concatenate([np.asarray(o[0]) for o in out])
    return (vals, np.concatenate([np.asarray(o[3]) for o in out])) if shared else vals


def _enumerated(f, rows):
    """min over T in F of f_h(I + T) + lambda(T), and f_h(I + F), per row."""
    best, full = [], []
    for h, lab, lam in rows:
        I = sum(1 << b for b in range(len(lab)) if lab[b] == 1)
        F = [b for b in range(len(lab)) if lab[b] == 0]
        vals = [f[h, I | sum(1 << F[j] for j in range(len(F)) if t >> j & 1)]
                + sum(lam[F[j]] for j in range(len(F)) if t >> j & 1) for t in range(1 << len(F))]
        best.append(min(vals))
        full.append(f[h, I | sum(1 << b for b in F)])
    return np.array(best), np.array(full)


def _enumerated_shared(f, h, lab, lam):
    """{b: min over T in F with b in T of f_h(I + T) + lambda(T)} for each free slot b of one
    node (labels: 0 free, 1 shared, 2 not shared)."""
    I = sum(1 << b for b in range(len(lab)) if lab[b] == 1)
    F = [b for b in range(len(lab)) if lab[b] == 0]
    vals = {t: f[h, I | sum(1 << F[i] for i in range(len(F)) if t >> i & 1)]
            + sum(lam[F[i]] for i in range(len(F)) if t >> i & 1) for t in range(1 << len(F))}
    return {b: min(v for t, v in vals.items() if t >> j & 1) for j, b in enumerate(F)}


def _check_slot_bounds(f, rows, vals, inb):
    """The per-slot bounds inb (B, m) of nodes whose bounds are vals (B,): each at most the
    enumerated minimum over the node's schedules sharing the slot (1e-9 relative), at least
    the node's bound, -inf on the slots not free; and above the node's bound on at least 3
    slots.  Returns the (k, b, minimum) triples checked."""
    checked, raised = [], 0
    for k, (h, lab, lam) in enumerate(rows):
        want = _enumerated_shared(f, h, lab, lam)
        for b, w in want.items():
            assert inb[k, b] <= w + 1e-9 * abs(w), (k, b, inb[k, b], w)
            assert inb[k, b] >= vals[k] - 1e-12 * abs(w)
            raised += inb[k, b] > vals[k] + 1e-6 * abs(w)
            checked.append((k, b, w))
        assert np.all(np.isneginf(np.delete(inb[k], list(want))))
    assert raised >= 3
    return checked


STRUCTURED = [dict(n=4, H=2, dx=2),
              dict(n=3, H=2, dx=2, dys=[2, 1, 1], dus=[1, 2, 1]),           # blocks: 2 controls, 2 components
              dict(n=3, H=2, dx=3, dys=[1, 2, 1], dus=[2, 1, 1], corr=0.2),   # correlated: D~ gives up a margin
              dict(n=4, H=3, dx=2, structure="turn_based", sigma0=1e-4),     # own entries 1, 2, 3: padded groups
              dict(n=4, H=2, dx=2, cheap=1e-3)]                                 # cheap control: Lambda less well conditioned
STRUCTURED_IDS = ["scalar", "blocks", "correlated", "turn_based", "cheap_control"]


@pytest.mark.parametrize("kw", STRUCTURED, ids=STRUCTURED_IDS)
def test_structured_bound_is_below_the_enumeration_and_equals_the_dense_one(kw, rng):
    """At random nodes: the structured bound is at most the enumerated minimum over the node's
    schedules (1e-9 relative); where the noises are independent (margin at rounding) it is the
    dense kernel's bound and, with every price 0, f_h(I + F) exactly (so a 1 % inflation or a
    wrong own-entry solve fails); with correlated noise it is below the dense bound's value
    set by less than the margin it gave up, and still a bound."""
    p = structured_problem(rng, **kw)
    info, data, lr = _lowrank(p)
    assert lr is not None
    margin = float(np.max(np.asarray(lr.margin)))
    f = _exact_tables(p, info)
    rows = _random_nodes(rng, info, 16)
    m = max_slots(info)
    got = _bounds(perspective_data(data, lr), rows, m)
    dense = _bounds(perspective_data(data), rows, m)
    best, full = _enumerated(f, rows)
    scale = np.abs(best)
    assert np.all(np.isfinite(got))
    assert np.all(got <= best + 1e-9 * scale), np.max((got - best) / scale)
    if kw.get("corr"):
        assert margin > 1e-3                                   # the case exercises the margin
        assert np.any(got < dense - 1e-6 * scale)
    if margin > lowrank.EXACT_MARGIN:                          # a weaker problem: at most the dense bound
        assert np.all(got <= dense + 1e-7 * scale)
    else:
        assert margin <= lowrank.EXACT_MARGIN
        np.testing.assert_allclose(got, dense, rtol=1e-7)
        zero = np.array([not np.any(r[2]) for r in rows])
        np.testing.assert_allclose(got[zero], full[zero], rtol=1e-7)


@pytest.mark.parametrize("kw", STRUCTURED[:2], ids=STRUCTURED_IDS[:2])
def test_structured_stage_values_are_the_decompositions(kw, rng):
    """Every f_h(sigma) (all 2^m sets of each stage) from the structured program equals the
    decomposition's dense tables within 1e-11 relative; under vmap and jit as the oracle
    calls it."""
    p = structured_problem(rng, **kw)
    info, data, lr = _lowrank(p)
    assert lowrank.exact(lr)
    f = _exact_tables(p, info)
    m = max_slots(info)
    pd = perspective_data(data, lr)
    items = [(h, s) for h in range(info.horizon) for s in range(1 << len(info.slots[h + 1]))]
    masks = np.array([[s >> b & 1 for b in range(m)] for _, s in items], float)
    got = np.asarray(structured_values_jit(pd, jnp.asarray([h for h, _ in items]), jnp.asarray(masks)))
    want = np.array([f[h, s] for h, s in items])
    np.testing.assert_allclose(got, want, rtol=1e-11)


def test_structured_values_at_scale_match_the_dense_oracle(rng):
    """At n = 40 (where the search picks the structured form by itself) stage values of masks
    sharing 0-100 % of the slots equal the dense oracle's within 1e-10 relative."""
    p = structured_problem(rng, n=40, H=2, dx=3)
    info = jcco_jax.compile_structure(p)
    _, data = stage_data(p, info)
    sd = setup_mod.structured_data(data, info, p)
    assert sd is not None and lowrank.exact(sd.lowrank)
    m = max_slots(info)
    items = [(k % 2, int(sum(1 << b for b in range(m) if rng.random() < q))) for k, q in
             enumerate([0.0, 0.05, 0.2, 0.5, 0.8, 0.95, 1.0, 0.3])]
    dense = StageOracle(data, m)
    dense.small = False
    structured = StageOracle(data, m, program=setup_mod._structured_values(sd))
    a, b = dense.values(items), structured.values(items)
    np.testing.assert_allclose(b, a, rtol=1e-10)


def test_search_with_the_structured_oracle_proves_the_decompositions_optimum(rng, monkeypatch):
    """The structured form forced on a small problem (the dense work made to look infinite):
    the bounded search runs its stage values and perspective bounds through it, and proves
    the decomposition's optimum (total within 1e-9)."""
    p = structured_problem(rng, n=8, H=2, dx=2, alpha=0.02)
    calls = []
    real = setup_mod._structured_values

    def spy(structured):
        fn = real(structured)
        calls.append(fn is not None)
        return fn
    monkeypatch.setattr(setup_mod, "_dense_work", lambda data: np.inf)
    monkeypatch.setattr(setup_mod, "_structured_values", spy)
    opt = jcco_jax.decomposition_search(p).best_total
    r, st = bounded_search(p, time_limit=None, perspective=True, progress=False)
    assert calls == [True]
    assert st.perspective_bounds > 0
    assert r.proven_optimal
    assert abs(r.best_total - opt) <= 1e-9 * abs(opt)


@pytest.mark.parametrize("what", ["noise_free", "coupled_q2", "strong_correlation"])
def test_problems_without_the_structure_get_the_dense_oracle(what, rng):
    """A noise-free observation, controls coupled across agents in Q2, or noise correlated so
    strongly that D~ would give up more than half a variance: no structured form."""
    kw = dict(n=3, H=2, dx=2, dys=[2, 1, 1], dus=[1, 1, 1])
    if what == "strong_correlation":
        kw["corr"] = 0.9
    else:
        kw[what] = True
    _, _, lr = _lowrank(structured_problem(rng, **kw))
    assert lr is None


@pytest.mark.parametrize("form", ["dense", "structured"])
@pytest.mark.parametrize("kw", [STRUCTURED[0], STRUCTURED[1], STRUCTURED[3]], ids=["scalar", "blocks", "turn_based"])
def test_bounds_with_one_more_slot_shared_are_below_the_enumeration(kw, form, rng):
    """The kernel's per-slot bounds (docs/bounded.md, "Bounds for the children"): for each
    free slot b of a random node, at most min over T in F with b in T of f_h(I + T) +
    lambda(T), enumerated from the decomposition's tables (1e-9 relative), and above the
    node's own bound where the enumeration is (so a bound that ignores b's price, or adds
    kappa_b / 4 instead of taking it away, fails here); -inf on the slots that are not free."""
    p = structured_problem(rng, **kw)
    info, data, lr = _lowrank(p)
    f = _exact_tables(p, info)
    rows = _random_nodes(rng, info, 12)
    m = max_slots(info)
    vals, inb = _bounds(perspective_data(data, lr if form == "structured" else None), rows, m, shared=True)
    _check_slot_bounds(f, rows, vals, inb)


def test_ill_conditioned_lambda_gets_the_dense_oracle(rng):
    """Q2 times 1e-9 (cheap control): Lambda~'s condition number passes COND_MAX, where the
    Woodbury inverse would lose enough to make a bound false; no structured form."""
    _, _, lr = _lowrank(structured_problem(rng, n=4, H=2, dx=2, cheap=1e-9))
    assert lr is None


@pytest.mark.parametrize("corr", [0.0, 0.2], ids=["independent", "correlated"])
def test_the_stage_oracle_keeps_structured_values_only_where_they_are_the_true_ones(corr, rng, monkeypatch):
    """setup() with the structured form forced (the dense work made to look infinite): with
    independent noises (margins at rounding) the oracle keeps the structured program and its
    root values equal the dense oracle's; with a correlation its margins weigh past
    EXACT_MARGIN and the oracle falls back to the dense program (its values are the dense
    oracle's exactly), while the structured form still serves the bounds."""
    p = structured_problem(rng, n=3, H=2, dx=2, dys=[2, 1, 1], corr=corr)
    monkeypatch.setattr(setup_mod, "_dense_work", lambda data: np.inf)
    s = setup_mod.setup(p)
    assert s.structured is not None
    assert (s.oracle.program is not None) == (corr == 0.0)
    info = jcco_jax.compile_structure(p)
    _, data = stage_data(p, info)
    ref = StageOracle(data, max_slots(info))
    ref.small = False
    items = [(h, 0) for h in range(2)] + [(h, 1) for h in range(2)]
    np.testing.assert_allclose(s.oracle.values(items), ref.values(items), rtol=1e-11 if corr == 0.0 else 1e-14)


def test_exact_weighs_each_stages_margin_by_its_cost():
    """lowrank.exact's rule: sum_h margin_h f_h(none) <= EXACT_MARGIN |smallest total|; a
    large margin at a stage that costs little passes, the same margin at a costly stage does
    not, and every margin alone (no values) must pass."""
    lr = lowrank.LowRankData(*([None] * (len(lowrank.LowRankData._fields) - 1)), margin=np.array([1e-13, 3e-9]))
    assert lowrank.exact(lr, values=[30.0, 0.01], scale=38.0)
    assert not lowrank.exact(lr, values=[0.01, 30.0], scale=38.0)
    assert not lowrank.exact(lr)
    assert lowrank.exact(lr._replace(margin=np.array([1e-13, 1e-12])))
    assert not lowrank.exact(None)


@pytest.mark.parametrize("scale", [1e-13, 1e13])
def test_structured_bounds_in_other_cost_units(scale, rng):
    """Every cost matrix and price times 1e-13 or 1e13: the structured bounds and stage values
    scale exactly (1e-9 relative), and the structure is found in both units."""
    seed = int(rng.integers(1 << 30))
    base = structured_problem(np.random.default_rng(seed), n=4, H=2, dx=2)
    other = structured_problem(np.random.default_rng(seed), n=4, H=2, dx=2, scale=scale)
    rows = _random_nodes(np.random.default_rng(seed + 1), jcco_jax.compile_structure(base), 8)
    vals = []
    for p, s in ((base, 1.0), (other, scale)):
        info, data, lr = _lowrank(p)
        assert lr is not None and lowrank.exact(lr)
        vals.append(_bounds(perspective_data(data, lr), rows, max_slots(info), s))
    np.testing.assert_allclose(vals[1], scale * vals[0], rtol=1e-9)
