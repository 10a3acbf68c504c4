"""Every schedule's control cost against the Ho-Chu convex reformulation (tests/reference.py)."""

import zlib

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax
from jcco_jax import compile_structure, control_cost, exhaustive_search
from jcco_jax.schedule import index_to_bits
from jcco_jax._numerics import as_jax
from jcco_jax.schedule import batched_control_cost, schedule_costs
from problems import random_pn_release, random_problem
from reference import ho_chu, problem_options, shares_of, spec_schedules

CASES = [   # every structure; random release tables; vector dimensions; singular covariances
    dict(structure="one_direction_one_step_delay", n=3, H=3),
    dict(structure="single_controller", n=3, H=4, delay=2),
    dict(structure="turn_based", n=3, H=4),
    dict(structure="one_step_delay", n=2, H=3, dx=3, dys=[2, 1], dus=[2, 1]),
    dict(structure="turn_based", n=2, H=3, dx=2, dys=[2, 2], dus=[2, 1]),
    dict(structure="single_controller", n=2, H=3, dx=3, dys=[1, 2], dus=[2, 2], delay=2),
    dict(structure="one_direction_one_step_delay", n=2, H=3, dx=3, dys=[2, 1], dus=[1, 1], singular=True),
    dict(structure="release", n=2, H=4, dx=2, dys=[2, 1], dus=[1, 2], singular=True),
]


# agreement asserted with the Ho-Chu reference; measured when this bound was set: <= 4e-15
# relative on the regular cases below, 5.6e-13 on the singular release case
RTOL = 1e-11


def _id(c):
    return f"{c['structure']}-n{c['n']}-H{c['H']}-dx{c.get('dx', 1)}{'-singular' if c.get('singular') else ''}"


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_every_schedule_matches_ho_chu(case):
    rng = np.random.default_rng(zlib.crc32(_id(case).encode()))
    p = random_problem(rng, **case)
    info = compile_structure(p)
    res = exhaustive_search(p, keep_all=True)
    N = info.n_schedules
    assert [tuple(o) for o in info.options] == problem_options(p)              # the spec's options
    assert N == len(spec_schedules(problem_options(p)))
    idx = np.arange(N) if N <= 400 else np.concatenate([[0, N - 1], rng.choice(N, 300, replace=False)])
    bits = np.asarray(index_to_bits(info, idx)).astype(int)
    ref = np.array([ho_chu(p, shares_of(problem_options(p), b))[0] for b in bits])
    got = res.control_costs[idx]
    assert np.all(np.isfinite(got))
    chex.assert_trees_all_close(got, ref, rtol=RTOL)
    # the optimum is the arg-min of the exactly costed totals
    tot = res.control_costs + np.asarray(index_to_bits(info, np.arange(N))) @ info.layout.option_cost
    assert res.best_total == pytest.approx(tot.min(), rel=1e-14)
    chex.assert_trees_all_close(res.total_costs, tot, rtol=1e-14)


def test_random_release_tables_many(rng):
    """Many random partially nested release tables (the generator zeroes the B that PN forbids)."""
    for _ in range(3):
        rel = random_pn_release(rng, 2, 3)
        p = random_problem(rng, "release", n=2, H=3, release=rel, dx=2, dys=[1, 1], dus=[1, 1])
        jcco_jax.structure.require_conditions(p)
        info = compile_structure(p)
        bits = np.asarray(index_to_bits(info, np.arange(info.n_schedules))).astype(int)
        got = schedule_costs(p, bits)
        ref = np.array([ho_chu(p, shares_of(problem_options(p), b))[0] for b in bits])
        chex.assert_trees_all_close(got, ref, rtol=RTOL)


def test_vmap_equals_one_at_a_time_and_no_recompile(rng):
    p = random_problem(rng, "one_step_delay", n=3, H=3)
    info = compile_structure(p)
    params, layout = as_jax(p.params), as_jax(info.layout)
    bits = index_to_bits(info, np.arange(info.n_schedules))
    batched = jax.jit(jax.vmap(control_cost, in_axes=(None, None, 0)))(params, layout, bits)
    single = jax.jit(control_cost)
    n_before = single._cache_size()         # jit caches are shared per function (other tests may fill it)
    one = jnp.stack([single(params, layout, b) for b in bits[:20]])
    chex.assert_trees_all_close(batched[:20], one, rtol=1e-13)
    assert single._cache_size() - n_before <= 1             # 20 schedules, at most one new compilation
    schedule_costs(p, np.asarray(bits[:5]))
    n0 = batched_control_cost._cache_size()
    schedule_costs(p, np.asarray(bits[5:10]))              # another schedule batch of the same shape
    assert batched_control_cost._cache_size() == n0


def test_vmap_over_instances(rng):
    """Instances of one size stack into one pytree; the cost vmaps over seeds and schedules."""
    probs = [random_problem(np.random.default_rng(s), "turn_based", n=2, H=3) for s in range(3)]
    info = compile_structure(probs[0])
    layout = as_jax(info.layout)
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[as_jax(q.params) for q in probs])
    bits = index_to_bits(info, np.arange(info.n_schedules))
    both = jax.jit(jax.vmap(jax.vmap(control_cost, in_axes=(None, None, 0)), in_axes=(0, None, None)))(
        stacked, layout, bits)
    chex.assert_shape(both, (3, info.n_schedules))
    for s, q in enumerate(probs):
        chex.assert_trees_all_close(both[s], schedule_costs(q, np.asarray(bits)), rtol=1e-13)


def test_chunking_does_not_change_results(rng):
    p = random_problem(rng, "one_direction_one_step_delay", n=3, H=3)
    full = exhaustive_search(p, keep_all=True)
    for chunk in (1, 7, 64):
        r = exhaustive_search(p, keep_all=True, chunk_size=chunk)
        np.testing.assert_array_equal(r.best_bits, full.best_bits)
        chex.assert_trees_all_close(r.control_costs, full.control_costs, rtol=1e-14)
        assert r.evaluated == full.evaluated == compile_structure(p).n_schedules


def test_shared_prefixes_equal_the_whole_path_per_schedule(rng):
    """The search's prefix split (filter and stage terms of the first stages once per prefix)
    against schedule_costs (the whole Theorem 4 path per schedule), every schedule."""
    from jcco_jax.core.digits import radix_tables
    from jcco_jax.search.exhaustive import _prefix_plan

    for p, partial in ((random_problem(rng, "one_step_delay", n=2, H=7, singular=True), False),  # 16,384
                       (random_problem(rng, "single_controller", n=3, H=5), True)):   # 26,244, radices 2-3
        info = compile_structure(p)
        radices = radix_tables(info)[0]
        plan = _prefix_plan(info, tuple(tuple(int(x) for x in a) for a in radix_tables(info)))
        assert plan is not None and plan[0] >= 1                    # the split is exercised
        # with delay 2 an observation can be shared at two stages; the split may fall between them
        assert partial == any(1 < r < R for r, R in zip(plan[1], radices))
        small = random_problem(rng, "one_step_delay", n=2, H=3)
        assert _prefix_plan(compile_structure(small), tuple(tuple(int(x) for x in a)
                                                            for a in radix_tables(compile_structure(small)))) is None
        r = exhaustive_search(p, keep_all=True)
        bits = np.asarray(index_to_bits(info, np.arange(info.n_schedules)))
        chex.assert_trees_all_close(r.control_costs, schedule_costs(p, bits), rtol=1e-12)
        tot = r.control_costs + bits @ info.layout.option_cost
        assert r.best_total == tot.min() and r.best_bits.tolist() == bits[np.argmin(tot)].astype(int).tolist()


def test_schedule_numbers_round_trip_and_out_of_range_is_one_error(rng):
    from jcco_jax.schedule import bits_to_index

    p = random_problem(rng, "single_controller", n=2, H=3, delay=2)           # radices 2 and 3
    info = compile_structure(p)
    N = info.n_schedules
    bits = np.asarray(index_to_bits(info, np.arange(N)))
    assert len({tuple(b) for b in bits}) == N and all(info.is_valid_bits(b.astype(int)) for b in bits)
    assert [bits_to_index(info, b) for b in bits] == list(range(N))
    traced = jax.jit(lambda i: index_to_bits(info, i))(jnp.arange(N))         # the traced path agrees
    np.testing.assert_array_equal(np.asarray(traced), bits)
    for bad in ([N], [-1], [0.5]):
        with pytest.raises(jcco_jax.ProblemError, match=rf"^index: schedule numbers must be integers in 0\.\.{N - 1}$"):
            index_to_bits(info, np.asarray(bad))
