import numpy as np
import pytest

import jcco_jax
from jcco_jax import ProblemError, compile_structure, index_to_bits, bits_to_index
from problems import random_problem


def test_paper_options_in_spec_order(paper):
    info = compile_structure(paper)
    assert [tuple(o) for o in info.options] == [(1, 1, 1), (2, 1, 1), (1, 2, 2), (2, 2, 2)]
    assert info.n_schedules == 16


@pytest.mark.parametrize("structure,n,H,k,N", [
    ("one_step_delay", 3, 7, 21, 2 ** 21),
    ("one_direction_one_step_delay", 3, 7, 14, 2 ** 14),
    ("single_controller", 3, 6, 2 * (4 * 2 + 2 + 1), 486 ** 2),
    ("turn_based", 3, 6, None, 47_775_744),
])
def test_schedule_counts(rng, structure, n, H, k, N):
    p = random_problem(rng, structure, n=n, H=H)
    info = compile_structure(p)
    assert info.n_schedules == N
    if k is not None:
        assert info.n_options == k
    keys = [(o.share_time, o.agent, o.label_time) for o in info.options]
    assert keys == sorted(keys)


def test_enumeration_is_a_bijection_onto_valid_schedules(rng):
    p = random_problem(rng, "turn_based", n=2, H=4)
    info = compile_structure(p)
    bits = np.asarray(index_to_bits(info, np.arange(info.n_schedules))).astype(int)
    assert bits.shape == (info.n_schedules, info.n_options)
    assert len({tuple(b) for b in bits}) == info.n_schedules
    assert all(info.is_valid_bits(b) for b in bits)
    assert not bits[0].any()
    for i in (0, 1, 17, info.n_schedules - 1):
        assert bits_to_index(info, bits[i]) == i
    # every valid schedule appears: count by brute force over all 2^k bit vectors
    k = info.n_options
    allv = ((np.arange(2 ** k)[:, None] >> np.arange(k)) & 1)
    assert sum(info.is_valid_bits(b) for b in allv) == info.n_schedules


def test_paper_conditions_hold(paper):
    assert all(c.holds for c in jcco_jax.check_conditions(paper))


def _two_agent(rng, release, B_mask, E2=1.0):
    p = random_problem(rng, "release", n=2, H=3, release=release)
    d = jcco_jax.problem_to_dict(p)
    for h in range(3):
        for i in range(2):
            if not B_mask[h][i]:
                d["B"][h][i] = [[0.0]]
            else:
                d["B"][h][i] = [[1.0]]
    d["E"][1][1] = [[E2]]
    return jcco_jax.problem_from_dict(d)


def test_not_partially_nested_is_refused(rng):
    # U_{1,1} acts and Y_{1,1} is released only at 3, but agent 2 observes X_2 at time 2
    p = _two_agent(rng, [[3, 3, None], [2, 3, None]], [[1, 0], [0, 0], [0, 0]])
    with pytest.raises(ProblemError, match=r"not partially nested: U_\{1,1\} influences Y_\{2,2\}, but agent 2 "
                                           r"at time 2 does not know agent 1's information at time 1"):
        jcco_jax.require_conditions(p)
    with pytest.raises(ProblemError, match="not partially nested"):
        jcco_jax.exhaustive_search(p)


def test_assumption_3_is_refused(rng):
    # B_{1,1} != 0 but agent 2 does not see X_2 at all (E_{2,2} = 0)
    p = _two_agent(rng, [[2, 3, None], [2, 3, None]], [[1, 0], [0, 0], [0, 0]], E2=0.0)
    with pytest.raises(ProblemError, match=r"breaks Assumption 3: B_\{1,1\} != 0 but E_\{-1,2\} B_\{1,1\} = 0"):
        jcco_jax.require_conditions(p)


def test_long_window_custom_release_is_accepted(rng):
    # agent 2 never acts and keeps Y_{2,t} private for the whole horizon
    p = _two_agent(rng, [[2, 3, None], [None, None, None]], [[1, 0], [1, 0], [1, 0]])
    jcco_jax.require_conditions(p)
    info = compile_structure(p)
    assert info.slots[3] == ((1, 3), (2, 1), (2, 2), (2, 3))
