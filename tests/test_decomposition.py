"""The per-time decomposition against the Theorem 4 path (docs/decomposition.md)."""

import zlib

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax
from jcco_jax import compile_structure, decomposition_search, exhaustive_search
from jcco_jax.search import decomposition_costs
from jcco_jax.schedule import index_to_bits
from jcco_jax.core.dp import shortest_path
from jcco_jax.core.team import (decomposition_tables, no_sharing_basis, stage_index, stage_value, stage_value_tables,
                                stage_values_lattice)
from jcco_jax._numerics import as_jax
from problems import random_pn_release, random_problem
from reference import ho_chu, prices, problem_options, shares_of

CASES = [   # one per structure, scalar and vector, plus a singular release table
    dict(structure="one_direction_one_step_delay", n=3, H=3),
    dict(structure="single_controller", n=2, H=4, delay=3, dx=2, dys=[1, 2]),
    dict(structure="turn_based", n=2, H=3, dx=2, dys=[2, 1], dus=[1, 2]),
    dict(structure="release", n=2, H=3, dx=3, dys=[2, 1], singular=True),
    dict(structure="one_step_delay", n=2, H=3, dx=3, dys=[2, 2], dus=[2, 1], singular=True),
]


def _id(c):
    return f"{c['structure']}-n{c['n']}-H{c['H']}-dx{c.get('dx', 1)}{'-s' if c.get('singular') else ''}"


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_every_schedule_and_the_optimum(case):
    rng = np.random.default_rng(zlib.crc32(_id(case).encode()))
    p = random_problem(rng, **case, alpha=float(rng.choice([0.01, 0.1, 0.5])))
    info = compile_structure(p)
    ex = exhaustive_search(p, keep_all=True)
    bits = np.asarray(index_to_bits(info, np.arange(info.n_schedules))).astype(int)
    dec = decomposition_costs(p, bits)
    chex.assert_trees_all_close(dec, ex.control_costs, rtol=1e-9)
    # and directly against the Ho-Chu reference (the spec's options, every schedule)
    opts = problem_options(p)
    assert [tuple(o) for o in info.options] == opts
    ref = np.array([ho_chu(p, shares_of(opts, b))[0] for b in bits])
    chex.assert_trees_all_close(dec, ref, rtol=1e-9)
    ref_total = ref + bits @ prices(p, opts)
    assert decomposition_search(p).best_total == pytest.approx(ref_total.min(), rel=1e-10)
    d = decomposition_search(p)
    assert d.best_total == pytest.approx(ex.best_total, rel=1e-10)
    assert d.best_control == pytest.approx(ex.control_costs[jcco_jax.schedule.bits_to_index(info, d.best_bits)], rel=1e-9)
    assert d.no_sharing_control == pytest.approx(ex.no_sharing_control, rel=1e-10)
    # dominance: sharing at the label time or never loses nothing (the pruned exhaustive
    # enumeration is a second compile: run where later sharing times exist, the delayed case)
    pruned = [decomposition_search(p, prune=True)] + ([exhaustive_search(p, prune=True)] if "delay" in case else [])
    for r in pruned:
        assert r.best_total == pytest.approx(ex.best_total, rel=1e-10)
        assert all(o.share_time == o.label_time for b, o in zip(r.best_bits, info.options) if b)


def test_random_release_tables(rng):
    for _ in range(1):
        p = random_problem(rng, "release", n=3, H=3, release=random_pn_release(rng, 3, 3), alpha=0.05)
        info = compile_structure(p)
        bits = np.asarray(index_to_bits(info, np.arange(info.n_schedules))).astype(int)
        exact = np.array([ho_chu(p, shares_of(problem_options(p), b))[0] for b in bits])
        chex.assert_trees_all_close(decomposition_costs(p, bits), exact, rtol=1e-9)
        best = np.min(exact + bits @ info.layout.option_cost)
        assert decomposition_search(p).best_total == pytest.approx(best, rel=1e-10)


def test_stage_values_are_monotone(rng):
    """More common information never raises a stage cost (the dominance argument)."""
    p = random_problem(rng, "turn_based", n=3, H=5, dx=2)
    info = compile_structure(p)
    tab = decomposition_tables(info, p.alpha)
    _, f = stage_value_tables(as_jax(p.params), as_jax(info.layout), stage_index(info, tab))
    f = np.asarray(f)
    H, n = f.shape
    for b in range(tab.real.shape[1]):
        lo = np.array([s for s in range(n) if not s >> b & 1])
        assert np.all(f[:, lo | (1 << b)] <= f[:, lo] * (1 + 1e-12) + 1e-12)


def test_paper_example(paper):
    bits = np.asarray(index_to_bits(compile_structure(paper), np.arange(16))).astype(int)
    ref = [ho_chu(paper, shares_of(problem_options(paper), b))[0] for b in bits]
    chex.assert_trees_all_close(decomposition_costs(paper, bits), np.array(ref), rtol=1e-12)
    d = decomposition_search(paper)
    assert d.best_bits.tolist() == [1, 0, 0, 1]
    assert round(d.best_control, 3) == 45.947 and round(d.best_total, 3) == 46.347


def _superset_min_by_gathers(V, price, m):
    """The superset-min transform as it was written before the reshape (a gather per level)."""
    idx = np.arange(V.shape[0])
    W, best = V.copy(), idx.copy()
    for b in range(m):
        up, has = idx | (1 << b), (idx >> b & 1) == 1
        cand = W[up] + price[b]
        take = ~has & (cand < W)
        W, best = np.where(take, cand, W), np.where(take, best[up], best)
    return W, best


@pytest.mark.parametrize("ties", [False, True])
def test_superset_min_of_the_dynamic_program(rng, ties):
    """The DP's cost-to-go and argmin tables equal, bit for bit, a backward pass with the
    gather formulation (ties included: integer costs make many, and the first minimum found
    must be kept), and W equals the minimum over every superset (to rounding).

    Padded as the decomposition's tables pad (``decomposition_tables``): a time with fewer
    slots than m has its top bits off in ``real``, their price inf and f not depending on
    them (their components are switched off).  The tables put -1 in ``nxt`` there; here the
    padded entries hold junk (positions of real slots of the next time), which only the mask
    keeps out of the next state, so a DP that ignores ``real`` differs on the states with a
    padded bit set (and fails)."""
    H, m = 4, 5
    n = 1 << m
    bits = (np.arange(n)[:, None] >> np.arange(m)) & 1
    k = rng.integers(2, m + 1, H)
    k[0], k[1], k[rng.integers(2, H)] = m - 2, m - 1, m      # padded times before the last, one full
    real = (np.arange(m)[None, :] < k[:, None]).astype(float)
    f = rng.integers(0, 4, (H, n)).astype(float) if ties else rng.standard_normal((H, n))
    f = f[:, np.arange(n) & ((1 << k[:, None]) - 1)][np.arange(H), np.arange(H)]   # f(sigma) = f(sigma's real part)
    price = rng.integers(0, 3, (H, m)).astype(float) if ties else rng.uniform(0, 0.5, (H, m))
    price[rng.random((H, m)) < 0.2] = np.inf                   # slots that may not be added
    price[real == 0] = np.inf                                  # padding is never added
    nxt = np.full((H, m), -1)
    for h in range(H):
        kn = int(k[h + 1]) if h + 1 < H else m
        targets = rng.permutation(np.r_[np.arange(kn), -np.ones(max(0, int(k[h]) - kn) + 1, int)])[: k[h]]
        nxt[h, : k[h]] = targets                               # real slots: distinct next positions, or released
        nxt[h, k[h]:] = rng.integers(0, kn, m - k[h])          # padding: junk the mask must keep out
    assert (real == 0).any() and (nxt[real == 0] >= 0).any()
    rest, best, W = (np.asarray(x) for x in shortest_path(jnp.asarray(f), jnp.asarray(price), jnp.asarray(nxt),
                                                          jnp.asarray(real), m))
    W_next = np.zeros(n)
    for h in reversed(range(H)):
        live = (nxt[h] >= 0) & (real[h] > 0)
        tau = bits @ np.where(live, 1 << np.maximum(nxt[h], 0), 0)
        V = f[h] + W_next[tau]
        W_ref, best_ref = _superset_min_by_gathers(V, price[h], m)
        assert np.array_equal(W[h], W_ref) and np.array_equal(best[h], best_ref), h
        brute = [min(V[s] + price[h][bits[s] > bits[t]].sum() for s in range(n) if s & t == t) for t in range(n)]
        np.testing.assert_allclose(W_ref, np.array(brute), rtol=1e-14, atol=1e-14)   # prices summed in another order
        assert np.all(best_ref & ~((1 << k[h]) - 1) == np.arange(n) & ~((1 << k[h]) - 1))   # no padded bit added
        W_next = W_ref
    assert rest == W_next[0]


def _conditioned(S, J):
    """Cov S conditioned on its components J (exact Gaussian conditioning, pseudo-inverse)."""
    if not J:
        return S
    return S - S[:, J] @ np.linalg.pinv(S[np.ix_(J, J)], rcond=1e-13, hermitian=True) @ S[J, :]


@pytest.mark.parametrize("case", [dict(structure="turn_based", n=2, H=3, dx=2, dys=[2, 1], dus=[1, 2]),
                                  dict(structure="one_step_delay", n=3, H=3, dx=1, dys=[1, 2, 1], dus=[2, 1, 1])],
                         ids=lambda c: c["structure"])
def test_lattice_equals_conditioning_each_state(case):
    """stage_values_lattice (the states built on the subset lattice, the stage problem's
    columns copied once per free entry, the slots conditioned last first) against each
    state's covariance conditioned directly on its shared slots and priced by stage_value
    (the free entries' columns gathered): every state of every time."""
    rng = np.random.default_rng(zlib.crc32(case["structure"].encode()))
    p = random_problem(rng, **case)
    info = compile_structure(p)
    tab = decomposition_tables(info, p.alpha)
    params, layout = as_jax(p.params), as_jax(info.layout)
    _, Sigma, Lam, K = (np.asarray(x) for x in jax.jit(no_sharing_basis)(params, layout))
    ix = stage_index(info, tab, Lam, K)
    H, m, d = tab.comp.shape
    assert m >= 3 and d == 2                                   # several slots, vector observations
    for h in range(H):
        args = (Sigma[h], ix.ridx[h], ix.sidx[h], ix.s_on[h], Lam[h], K[h], ix.fr[h], ix.fcR[h], ix.fon[h])
        got = np.asarray(stage_values_lattice(*args, 1e-11))
        n_Z = Sigma.shape[1]
        ref = []
        for sigma in range(1 << m):
            J = [int(tab.comp[h, b, c]) for b in range(m) for c in range(d) if sigma >> b & 1 and tab.comp_on[h, b, c]]
            S = np.zeros((n_Z + 1, n_Z + 1))
            S[:n_Z, :n_Z] = _conditioned(Sigma[h], J)
            R = np.asarray(ix.ridx[h])
            ref.append(float(stage_value(jnp.asarray(S[np.ix_(R, R)]), Lam[h], K[h], ix.fr[h], ix.fcR[h], ix.fon[h])))
        chex.assert_trees_all_close(got, np.array(ref), rtol=1e-9, atol=1e-12)
