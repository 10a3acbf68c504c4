"""A long-lived process stays bounded (jcco_jax/programs.py): many solves of new
sizes in one process keep the compiled programs and the memory mappings under their limit.

The measured run at scale (thousands of solves, with and without the persistent cache) is
``bench/long_lived.py``; here a small program limit shows the same mechanism in a minute.
"""

import numpy as np
import pytest

import jcco_jax
from jcco_jax import programs

LIMIT = 16      # a solve of these sizes compiles about 6 programs (2026-12-24), so ten sizes clear 3 times


def _problem(n: int, H: int, seed: int):
    rng = np.random.default_rng(seed)
    return jcco_jax.from_matrices(0.8 * np.eye(1), rng.normal(size=(1, n)), rng.normal(size=(n, 1)),
                                  control_dims=[1] * n, obs_dims=[1] * n, W=np.eye(1), V=np.eye(n), Q=np.eye(1),
                                  R=np.eye(n), Sigma_1=np.eye(1), horizon=H, alpha=0.05)


@pytest.fixture
def small_limit():
    old = programs.set_program_limit(LIMIT)
    yield
    programs.set_program_limit(old)


def test_new_sizes_in_one_process_keep_programs_and_mappings_bounded(small_limit):
    # start from empty caches, so that the sizes below compile again whatever ran before
    programs.set_program_limit(1)
    programs.keep_room()
    programs.set_program_limit(LIMIT)
    start = programs.stats()
    assert start.maps > 0 and start.max_maps > 0           # Linux: /proc is readable
    per_call, maps_seen = 0, []
    sizes = [(n, H) for H in (2, 3, 4, 5, 6) for n in (2, 3)]  # ten sizes, every one compiled afresh
    for k, (n, H) in enumerate(sizes):
        before = programs.stats().compiled
        sol = jcco_jax.solve(_problem(n, H, k), policy=False)
        assert np.isfinite(sol.total_cost)
        st = programs.stats()
        per_call = max(per_call, st.compiled - before)
        # cleared before a call once LIMIT were live: at most LIMIT + one call's programs live
        assert st.live < LIMIT + per_call, (k, st)
        maps_seen.append(st.maps)
    st = programs.stats()
    assert st.compiled - start.compiled > 2 * LIMIT          # the sizes compiled more than the limit holds
    assert st.clears - start.clears >= 2
    # the mappings do not grow with the number of sizes: bounded by the live programs' share
    assert max(maps_seen) - start.maps < (LIMIT + per_call) * 60, (start.maps, maps_seen)
    # and a clear gives the live programs' mappings back (measured: 15-37 per program)
    live, before = st.live, programs.memory_maps()
    programs.set_program_limit(1)
    assert programs.keep_room()
    assert before - programs.memory_maps() > 10 * live, (before, programs.memory_maps(), live)
    assert programs.stats().live == 0


def test_a_nested_call_never_clears_what_its_caller_uses(small_limit):
    """keep_room runs only where no library call is running: with a limit of one program, a
    solve whose searches call the library's other entries (the exhaustive search, the
    decomposition's second opinion, the policy) compiles many programs and clears none of
    them mid-way; the next call clears."""
    programs.set_program_limit(1)
    assert programs.keep_room() or programs.stats().live == 0
    before = programs.stats()
    jcco_jax.solve(_problem(4, 2, 99), method="exhaustive", policy=True)
    after = programs.stats()
    assert after.compiled - before.compiled >= 2 and after.clears == before.clears
    jcco_jax.solve(_problem(4, 2, 99), method="exhaustive", policy=True)
    assert programs.stats().clears == after.clears + 1


def test_program_limit_is_checked():
    for bad in (0, -1, 2.5, True, "10"):
        with pytest.raises((ValueError, TypeError)):
            programs.set_program_limit(bad)
    old = programs.set_program_limit(None)
    assert programs.stats().limit is None
    programs.set_program_limit(old)
    assert programs.stats().limit == old
