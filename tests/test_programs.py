"""A long-lived process stays bounded (jcco_jax/programs.py): many solves of new
sizes in one process keep the compiled programs and the memory mappings under their limit.

The measured run at scale (thousands of solves, with and without the persistent cache) is
``bench/long_lived.py``; here a small program limit shows the same mechanism in a minute.
"""

import threading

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


def test_compile_watch_counts_each_moment_once_and_the_cache_reads():
    """CompileWatch adds up the union of the compilation stages' time spans of its thread (a
    program traced inside another's trace counts once; other events and another thread's
    spans not at all) and the seconds the
    persistent cache saved; stats() counts the cache's hits and the programs compiled."""
    import jax
    import jax.monitoring as m
    trace, lower, backend = programs.COMPILE_EVENTS
    before = programs.stats()
    with programs.CompileWatch() as w:
        m.record_event_time_span(trace, 10.0, 12.0)
        m.record_event_time_span(trace, 10.5, 11.0)             # inside the first
        m.record_event_time_span(backend, 11.5, 13.0)           # overlapping it
        m.record_event_time_span(lower, 20.0, 20.5)
        m.record_event_time_span("/jax/not/a/compilation", 30.0, 40.0)
        m.record_event_duration_secs("/jax/compilation_cache/compile_time_saved_sec", 2.5)
        m.record_event("/jax/compilation_cache/cache_hits")
        other = threading.Thread(target=lambda: (m.record_event_time_span(backend, 70.0, 80.0),
                                                 m.record_event_duration_secs(
                                                     "/jax/compilation_cache/compile_time_saved_sec", 4.0)))
        other.start()                                           # another thread's: not this work's
        other.join()
    m.record_event_time_span(trace, 50.0, 60.0)                 # after the watch
    assert w.seconds == pytest.approx(3.5) and w.saved == 2.5
    assert programs.stats().cache_hits == before.cache_hits + 1
    with programs.CompileWatch() as real:
        jax.jit(lambda x: x * 3.0 - 1.0)(np.arange(7.0))       # a new program
    after = programs.stats()
    assert real.seconds > 0 and after.compiled == before.compiled + 1
    assert after.compile_seconds > before.compile_seconds


def test_older_emitters_programs_compute_the_same_and_fall_back(monkeypatch):
    """A program compiled with the older emitters' options (the policy's dense forms) gives what
    XLA's defaults give, to rounding; its ``lower`` and ``_cache_size`` are a jitted function's;
    where XLA does not know an option, the defaults serve."""
    import jax
    from jcco_jax._numerics import as_jax
    from jcco_jax.policy import dense
    from jcco_jax.prepared import prepare
    c = prepare(_problem(3, 4, 2))
    args = (c.params, c.layout, as_jax(dense.variable_maps(c.info)), jax.numpy.ones(c.info.n_options))
    with jax.enable_x64(True):
        K, c0 = dense.policy_matrices(*args)
        K_ref, c0_ref = jax.jit(dense.policy_matrices.__wrapped__)(*args)
        np.testing.assert_allclose(np.asarray(K), np.asarray(K_ref), rtol=1e-12, atol=1e-12)
        assert abs(float(c0) - float(c0_ref)) <= 1e-12 * abs(float(c0_ref))
    def triple(x):
        return 3.0 * x
    g = programs.older_emitters_jit(triple)
    n0 = g._cache_size()
    g(np.ones(2)), g(np.ones(2))
    assert g._cache_size() == n0 + 1                  # one program per shape, as jax.jit
    g(np.ones(5))
    assert g._cache_size() == n0 + 2
    assert "multiply" in g.lower(np.ones(2)).as_text()
    if jax.default_backend() == "cpu":                # the copy with the older emitters ran, not
        assert jax.jit(triple)._cache_size() == 0     # the defaults' (a plain jit shares its cache)
    monkeypatch.setitem(programs.OLDER_EMITTERS, "xla_cpu_no_such_option", False)
    f = programs.older_emitters_jit(lambda x: 2.0 * x + 1.0)
    np.testing.assert_array_equal(np.asarray(f(np.arange(3.0))), [1.0, 3.0, 5.0])
    np.testing.assert_array_equal(np.asarray(f(np.arange(2.0))), [1.0, 3.0])


_THREADS_CHILD = """
import importlib, json, sys, threading, time
import jax
import jcco_jax
from jcco_jax import programs
sys.path.insert(0, {tests!r})
from test_programs import _problem
mod = importlib.import_module("jcco_jax.solve")
real, guard, inside, overlaps = mod._answer, threading.Lock(), [0], [0]

def answer(*a, **k):                     # the body of jcco_jax.solve, inside its entry
    with guard:
        inside[0] += 1
        overlaps[0] += inside[0] > 1
    try:
        time.sleep(0.2)                  # room for the other thread to come in, were it let
        return real(*a, **k)
    finally:
        with guard:
            inside[0] -= 1

mod._answer = answer
p = _problem(3, 3, 5)
got = {{}}
def run(k):
    got[k] = jcco_jax.solve(p, policy=True).total_cost        # nested entries: the search's, the policy's
threads = [threading.Thread(target=run, args=(k,), daemon=True) for k in range(2)]
for t in threads:
    t.start()
end = time.perf_counter() + 120
for t in threads:
    t.join(timeout=max(0.0, end - time.perf_counter()))
free = programs._STATE.calls.acquire(timeout=5)         # no thread still holds it
alone = jcco_jax.solve(p, policy=True).total_cost if free else None
print(json.dumps(dict(cpu=jax.default_backend() == "cpu", alive=sum(t.is_alive() for t in threads),
                      overlaps=overlaps[0], got=[got.get(0), got.get(1)], alone=alone, free=free)))
"""


def test_top_level_calls_of_two_threads_run_one_at_a_time():
    """On the CPU a top-level call waits while another thread's runs (XLA's CPU runtime can
    hang when two threads run the perspective program at once: bench/threads_hang.py): in a
    child process, two threads each calling ``jcco_jax.solve`` (its body wrapped to count
    the threads inside it, with a pause that lets the other in were it not held out) never
    overlap there, their nested entries (the search's, the policy's) pass, both finish, the
    lock is free after, and both answers equal a third, single-threaded solve."""
    import json
    import os
    import subprocess
    import sys

    tests = os.path.dirname(os.path.abspath(__file__))
    env = dict(os.environ, PYTHONPATH=os.path.dirname(tests) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    child = _THREADS_CHILD.format(tests=tests)
    try:
        out = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=400, env=env)
    except subprocess.TimeoutExpired:                # a call that never returns (a deadlock)
        pytest.fail("the two threads' solves did not finish in 400 s")
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    if not res["cpu"]:
        pytest.skip("the calls are serialised on the CPU only")
    assert res["alive"] == 0 and res["free"], res
    assert res["overlaps"] == 0, res
    assert res["got"][0] == res["got"][1] == res["alone"], res
