"""The time limit covers the whole answer, and what the command says while it works.

* ``solve(time_limit=T)``: the bounded search gets T less the time spent before it and the
  finish's reserve (the policy's programs compiled and timed first, ``warm_finish``), on
  an injected clock (no wall-clock assertion: ``jcco_jax.search.bounded.clock.time`` and
  ``jcco_jax.cli.commands.time`` are replaced, as tests/test_bounded.py does);
* the certificate is the search's own, whatever the search was given (never more);
* ``jcco solve --time-limit T`` counts from the start of ``main()``, each later file from its
  own start, and keeps time for its output;
* the status line: on standard error only where progress is on, standard output pure JSON.

Oracles: the decomposition's exact optimum, the bounded search called directly.
"""

import importlib
import io
import json
import sys
import time

import numpy as np
import pytest

import jcco_jax
from jcco_jax import certificate as cert
from jcco_jax.cli import main
from jcco_jax.problem import problem_to_dict
from problems import random_problem
from test_bounded import _Clock          # a fake time: perf_counter moves by a tick a read

SOLVE = importlib.import_module("jcco_jax.solve")      # the module (jcco_jax.solve is the function)


def _slow_start(monkeypatch, clock, module, name):
    """The CLI's start made slow on the fake clock (JAX's cache set-up 1 s, each file's
    loading 1.5 s), and ``module.name`` recording the time_limit it is called with; returns
    the list of those limits."""
    from jcco_jax import cli, problem
    real_load, real_cache, real_call, limits = problem.load_problem, cli._compilation_cache, getattr(module, name), []

    def slow_load(path):
        clock.now += 1.5
        return real_load(path)

    def slow_cache():
        clock.now += 1.0
        real_cache()

    def recording(*a, **k):
        limits.append(k["time_limit"])
        return real_call(*a, **k)

    monkeypatch.setattr(problem, "load_problem", slow_load)
    monkeypatch.setattr(cli, "_compilation_cache", slow_cache)
    monkeypatch.setattr(module, name, recording)
    return limits


@pytest.fixture
def clock(monkeypatch):
    from jcco_jax.cli import commands
    from jcco_jax.search import lagrangian, perspective, stage
    from jcco_jax.search.bounded import clock as bclock
    fake = _Clock(tick=1e-6)        # a microsecond a read: a deadline of now passes at the next read
    for mod in (bclock, stage, lagrangian, perspective, commands):
        monkeypatch.setattr(mod, "time", fake)
    return fake


@pytest.fixture
def searches(monkeypatch):
    """Records every bounded search solve runs: its time limit and its result."""
    from jcco_jax.search import bounded
    real, calls = bounded.bounded_search, []

    def recording(*a, **k):
        out = real(*a, **k)
        calls.append((k["time_limit"], out[0]))
        return out

    monkeypatch.setattr(bounded, "bounded_search", recording)
    return calls


def _problem(seed=5):
    return random_problem(np.random.default_rng(seed), "turn_based", n=3, H=5, alpha=0.02)


def _warm_taking(monkeypatch, clock, seconds, reserve):
    """solve's warm-up replaced by one that takes ``seconds`` of the clock and keeps ``reserve``."""
    def warm(c, policy, recursion, status=None):
        clock.now += seconds
        return SOLVE.Finish(warm=seconds, run=0.0, reserve=reserve)

    monkeypatch.setattr(SOLVE, "warm_finish", warm)


def test_the_search_gets_what_the_finish_leaves(clock, searches, monkeypatch):
    """The bounded search's limit is the whole call's limit less the time spent before it
    (2 s here, the warm-up's) and the finish's reserve (1.55 s): 6.45 s of 10, 56.45 of the
    default 60, and 0 (the setup's bound at once) where the limit is below them."""
    p = _problem()
    _warm_taking(monkeypatch, clock, 2.0, 1.55)
    for limit, want in ((10.0, 6.45), (None, 56.45), (3.0, 0.0)):
        jcco_jax.solve(p, method="bounded", time_limit=limit, progress=False)
        assert searches[-1][0] == pytest.approx(want, abs=1e-3), limit
    jcco_jax.solve(p, method="decomposition", time_limit=10.0, progress=False)   # exact: no warm-up, no search
    assert len(searches) == 3
    with pytest.raises(jcco_jax.ProblemError, match="time_limit=-1"):
        jcco_jax.solve(p, method="bounded", time_limit=-1, progress=False)


def _fake_watch(seconds: float, saved: float):
    """A CompileWatch stand-in class: compiling took ``seconds``, the cache saved ``saved``."""

    class Watch:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

    Watch.seconds, Watch.saved = seconds, saved
    return Watch


def test_the_warm_up_times_the_run_apart_from_the_compilation(clock, monkeypatch):
    """warm_finish: the warm-up's clock time less its compilation (CompileWatch) is the run,
    the reserve 1.5 x the run + 0.05 s; nothing to warm without a policy.  On a real problem,
    the warm-up (the no-sharing schedule) compiles the program every schedule then uses: the
    policy of another schedule compiles nothing more."""
    from jcco_jax import programs
    from jcco_jax.prepared import prepare

    Watch = _fake_watch(seconds=0.3, saved=0.0)

    def forms(c, bits, recursion, warm=False):
        clock.now += 1.0
        assert warm and not np.any(bits)

    c = prepare(_problem())
    with monkeypatch.context() as m:
        m.setattr(SOLVE, "CompileWatch", Watch)
        m.setattr(SOLVE, "_policy_forms", forms)
        f = SOLVE.warm_finish(c, True, False)
        assert (f.warm, f.run, f.reserve) == pytest.approx((1.0, 0.7, 1.5 * 0.7 + 0.05), abs=1e-3)
        assert SOLVE.warm_finish(c, False, False) == (0.0, 0.0, 0.05)
    shape = random_problem(np.random.default_rng(11), "one_step_delay", n=2, H=7, dx=3, alpha=0.05)
    c = prepare(shape)                                       # a shape of this test's own
    # no clear by count in between (the suite's earlier programs may reach the limit here)
    limit = programs.set_program_limit(None)
    try:
        SOLVE.warm_finish(c, True, False)
        before = programs.stats().compiled
        jcco_jax.optimal_policy(c, np.ones(c.info.n_options, dtype=int))
    finally:
        programs.set_program_limit(limit)
    assert programs.stats().compiled == before


def test_the_certificate_is_the_searchs_own(clock, searches, monkeypatch):
    """Whatever time the search is left, the answer carries the bounded search's own result:
    with none left, the setup's bound (not proven here, below the optimum); with time, the
    proof.  proven_optimal is the one rule on the search's bound, never more."""
    p = _problem()
    opt = jcco_jax.decomposition_search(p).best_total
    tol = 1e-9 * abs(opt)
    _warm_taking(monkeypatch, clock, 2.0, 0.5)
    for limit in (1.0, 30.0):
        sol = jcco_jax.solve(p, method="bounded", time_limit=limit, progress=False)
        given, inner = searches[-1]
        s = sol.search
        assert (s.lower_bound, s.best_total, s.proven_optimal) == (inner.lower_bound, inner.best_total,
                                                                  inner.proven_optimal)
        np.testing.assert_array_equal(s.best_bits, inner.best_bits)
        assert s.proven_optimal == cert.proven(s.lower_bound, s.best_total)
        assert s.lower_bound <= opt + tol <= s.best_total + 2 * tol
        assert abs(sol.total_cost - s.best_total) <= tol and abs(sol.control_cost - s.best_control) <= tol
        if limit == 1.0:
            assert given == 0.0 and not s.proven_optimal and s.lower_bound < opt * (1 - 1e-6)
        else:
            assert given == pytest.approx(27.5, abs=1e-3) and s.proven_optimal and abs(s.best_total - opt) <= tol


def _write(tmp_path, p, name):
    path = tmp_path / name
    path.write_text(json.dumps(problem_to_dict(p)))
    return str(path)


def test_jcco_counts_from_the_start_of_main(clock, capsys, monkeypatch, tmp_path):
    """``jcco solve --time-limit 10``: JAX's import (1 s of the clock) and the file's loading
    (1.5 s) count; the library gets the rest less what the output keeps (the exit's 0.25 s,
    and with --json 10 us per term of the largest policy).  A second file counts from its
    own start."""
    from jcco_jax.cli import commands
    from jcco_jax.policy.size import term_counts
    from jcco_jax.prepared import prepare
    p = _problem()
    paths = [_write(tmp_path, p, "a.json"), _write(tmp_path, p, "b.json")]
    limits = _slow_start(monkeypatch, clock, SOLVE, "solve")
    terms = term_counts(prepare(p).info)[0]
    assert main(["solve", paths[0], "--time-limit", "10", "--no-progress"]) == 0
    assert limits[-1] == pytest.approx(10 - 1.0 - 1.5 - commands.EXIT_SECONDS, abs=1e-3)
    assert main(["solve", *paths, "--time-limit", "10", "--json", "--no-progress"]) == 0
    json_out = commands.EXIT_SECONDS + commands.JSON_SECONDS_PER_TERM * terms
    assert limits[-2:] == pytest.approx([10 - 2.5 - json_out, 10 - 1.5 - json_out], abs=1e-3)
    assert main(["solve", paths[0], "--no-progress"]) == 0          # the default limit, 60 s
    assert limits[-1] == pytest.approx(60 - 2.5 - commands.EXIT_SECONDS, abs=1e-3)
    capsys.readouterr()


def test_jcco_frontier_counts_from_the_start_of_main(clock, capsys, monkeypatch, tmp_path):
    """``jcco frontier --time-limit 10`` as ``jcco solve``: JAX's import (1 s of the clock)
    and the file's loading (1.5 s) count, and the exit's 0.25 s is kept; with --json also
    10 us per bit of the points and pieces the answer may hold (at most JSON_ENTRIES)."""
    from jcco_jax.cli import commands, frontier as cli_frontier
    from jcco_jax.prepared import prepare
    from jcco_jax.search import frontier as engine
    from jcco_jax.search.frontier.preamble import max_elements
    p = _problem()
    path = _write(tmp_path, p, "a.json")
    limits = _slow_start(monkeypatch, clock, engine, "frontier")
    info = prepare(p).info
    bits = min(cli_frontier.JSON_ENTRIES, 2 * (max_elements(info) + 1)) * info.n_options
    assert main(["frontier", path, "--time-limit", "10", "--no-progress"]) == 0
    assert limits[-1] == pytest.approx(10 - 2.5 - commands.EXIT_SECONDS, abs=1e-3)
    assert main(["frontier", path, "--time-limit", "10", "--json", "--no-progress"]) == 0
    assert limits[-1] == pytest.approx(10 - 2.5 - commands.EXIT_SECONDS - commands.JSON_SECONDS_PER_TERM * bits,
                                       abs=1e-3)
    assert main(["frontier", path, "--method", "bounded", "--no-progress"]) == 0      # the default limit, 60 s
    assert limits[-1] == pytest.approx(60 - 2.5 - commands.EXIT_SECONDS, abs=1e-3)
    capsys.readouterr()


def _tty(monkeypatch):
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)


def test_progress_on_standard_error_only_where_it_is_on(capsys, monkeypatch, paper_path):
    """On a terminal, jcco solve says what it is doing on standard error (one line rewritten
    in place) and standard output is the JSON answer alone; with --no-progress, or where
    standard error is not a terminal, nothing is said."""
    code = main(["solve", str(paper_path), "--json"])
    out, err = capsys.readouterr()
    assert code == 0 and err == "" and json.loads(out)["format"] == "jcco-solution/1"
    _tty(monkeypatch)
    code = main(["solve", str(paper_path), "--json"])
    out, err = capsys.readouterr()
    assert code == 0 and json.loads(out)["optimal"]["bits"] == [1, 0, 0, 1] and "\x1b" not in out
    for words in ("\r\x1b[Kstarting: importing JAX, reading and checking the problem",
                  "\r\x1b[Ksearching (decomposition)", "\r\x1b[Kbuilding the policy"):
        assert words in err, (words, err)
    assert err.endswith("\r\x1b[K")                       # the line cleared at the end
    code = main(["solve", str(paper_path), "--json", "--no-progress"])
    out, err = capsys.readouterr()
    assert code == 0 and err == "" and json.loads(out)["format"] == "jcco-solution/1"


def test_the_library_says_it_where_progress_is_true(capsys, paper):
    """solve(progress=True) writes its status lines on standard error, nothing on standard
    output; progress=False says nothing; the bounded search's bar follows its status."""
    jcco_jax.solve(paper, progress=True)
    out, err = capsys.readouterr()
    assert out == "" and err.splitlines()[:2] == ["preparing: checking the conditions, compiling the structure",
                                                   "searching (decomposition)"]
    jcco_jax.solve(paper, method="bounded", time_limit=30, progress=True)
    out, err = capsys.readouterr()
    assert out == "" and "preparing the policy" in err and "searching (bounded)" in err and "bounded search" in err
    jcco_jax.solve(paper, progress=False)
    jcco_jax.solve(paper, method="bounded", time_limit=30, progress=False)
    assert capsys.readouterr() == ("", "")


def test_the_status_names_the_program_being_compiled():
    """A program named like one of the library's is announced as it compiles, once the status
    watches; others pass silently, and nothing is said once it is paused or off."""
    import jax
    from jcco_jax.status import Status

    def program(name):
        f = lambda x: x * 2.0 + 1.0         # noqa: E731 - a new function: a new compilation
        f.__name__ = f.__qualname__ = name
        return jax.jit(f)

    stream, off = io.StringIO(), io.StringIO()
    st, quiet = Status(True, stream=stream).watch(), Status(False, stream=off).watch()
    program("policy_matrices")(np.arange(3.0))
    program("not_ours")(np.arange(4.0))
    st.pause()
    program("no_sharing_basis")(np.arange(5.0))
    assert stream.getvalue() == "compiling the policy's dense forms (first run of this problem's shape)\n"
    assert off.getvalue() == ""
    quiet.close()


def test_auto_keeps_to_the_time_left(paper, monkeypatch):
    """With a limit, auto picks the decomposition only where its estimated compilation and
    run, times this machine's measured speed factor, take at most half the time left; a
    shape this process compiled counts no compilation; the factor is measured only where it
    could change the choice; explicit methods are kept."""
    from jcco_jax import limits
    from jcco_jax.solve import choose_method
    info = jcco_jax.compile_structure(paper)
    est = limits.decomposition_estimate(info)
    need = est.seconds + est.compile_seconds
    assert est.compile_seconds >= 1.0
    monkeypatch.setattr(limits, "_COMPILED", set())               # no shape compiled yet
    speed = [1.0]
    monkeypatch.setattr(limits, "speed_factor", lambda: speed[0])
    assert choose_method(info, "auto") == choose_method(info, "auto", 2.02 * need) == "decomposition"
    assert choose_method(info, "auto", 1.98 * need) == choose_method(info, "auto", 0.0) == "bounded"
    speed[0] = 3.0                                                # a loaded machine: 3 times slower
    assert choose_method(info, "auto", 2.02 * need) == "bounded"
    assert choose_method(info, "auto", 3 * 2.02 * need) == "decomposition"
    assert choose_method(info, "decomposition", 0.0) == "decomposition"
    jcco_jax.decomposition_search(paper)                          # compiled now: its run alone counts
    assert choose_method(info, "auto", 2.02 * need) == "decomposition"

    def unmeasured():
        raise AssertionError("the speed factor was measured where it could not matter")

    monkeypatch.setattr(limits, "speed_factor", unmeasured)
    assert choose_method(info, "auto", 2.02 * limits.SPEED_CAP * need) == "decomposition"


def test_auto_stops_the_decomposition_at_the_limit(clock, searches, monkeypatch):
    """auto's decomposition under a limit (its stage tables in runs of times, 8 s of the
    clock each here) stops before a run that would end past the limit less the finish's
    reserve, and the bounded search answers with the time left (30 - 1 - 3 x 8 - 0.5 = 4.5 s
    of 30): its own certified bound, proven only by the one rule.  With time for every
    run, the decomposition's exact optimum."""
    from jcco_jax import limits
    from jcco_jax.search import decomposition
    from jcco_jax.search.result import Method
    p = _problem()
    opt = jcco_jax.decomposition_search(p).best_total
    tol = 1e-9 * abs(opt)
    real_run = decomposition.stage_value_run

    def slow_run(*a, **k):
        clock.now += 8.0
        return real_run(*a, **k)

    monkeypatch.setattr(limits, "RUNS_FROM_SECONDS", 0.0)         # this small problem's tables in runs
    monkeypatch.setattr(limits, "speed_factor", lambda: 1.0)
    monkeypatch.setattr(decomposition, "time", clock)
    monkeypatch.setattr(decomposition, "CompileWatch", _fake_watch(seconds=0.0, saved=0.0))
    monkeypatch.setattr(decomposition, "stage_value_run", slow_run)
    _warm_taking(monkeypatch, clock, 1.0, 0.5)
    sol = jcco_jax.solve(p, time_limit=30.0, progress=False)
    s = sol.search
    assert s.method == Method.BOUNDED and "decomposition stopped" in s.method_text
    assert len(searches) == 1 and searches[0][0] == pytest.approx(4.5, abs=1e-3)
    assert s.proven_optimal == cert.proven(s.lower_bound, s.best_total)
    assert s.lower_bound <= opt + tol and s.best_total >= opt - tol
    assert abs(sol.total_cost - s.best_total) <= tol
    sol = jcco_jax.solve(p, time_limit=100.0, progress=False)     # 5 runs of 8 s fit
    assert sol.search.method == Method.DECOMPOSITION and len(searches) == 1
    assert abs(sol.total_cost - opt) <= tol


def test_a_cached_first_call_counts_what_compiling_costs(monkeypatch):
    """The stage oracle's record of a batch size's first call adds what the persistent cache
    saved it (JAX's recorded compile time): a first call read from the cache in no time still
    keeps a new size from being compiled close to a deadline."""
    from jcco_jax.core.team import max_slots
    from jcco_jax.search import stage

    Watch = _fake_watch(seconds=0.0, saved=5.0)

    p = _problem()
    info = jcco_jax.compile_structure(p)
    _, data = stage.stage_data(p, info)
    monkeypatch.setattr(stage, "CompileWatch", Watch)
    monkeypatch.setattr(stage, "_COMPILED", {})
    oracle = stage.StageOracle(data, max_slots(info))
    small, large = oracle.sizes
    oracle.ensure([(0, 0), (0, 1)])
    shapes = tuple(x.shape for x in data)
    assert stage._COMPILED[(small, shapes)] >= 5.0
    assert oracle._size(large, time.perf_counter() + 7.0) == small       # 7 s < 1.5 x 5 s: no new size


def test_the_json_reserve_counts_the_policy_that_is_written():
    """--json keeps time for the policy it will write: the largest one in full with
    --full-policy, at most the default threshold's worth without (a larger one is left out
    for its controller)."""
    import argparse
    import pathlib
    import runpy
    from jcco_jax.answers import FULL_POLICY_MAX_BYTES
    from jcco_jax.cli import commands
    from jcco_jax.policy.size import term_counts
    from jcco_jax.prepared import prepare
    platoon = runpy.run_path(str(pathlib.Path(__file__).resolve().parents[1] / "examples" / "platoon.py"))["platoon"]
    info = prepare(platoon(4, 30)).info
    terms = term_counts(info)[0]
    assert terms > FULL_POLICY_MAX_BYTES // 50
    args = dict(json=True, output=None, no_policy=False)
    full = commands.answer_seconds(info, argparse.Namespace(full_policy=True, **args))
    default = commands.answer_seconds(info, argparse.Namespace(full_policy=False, **args))
    assert full == pytest.approx(commands.EXIT_SECONDS + commands.JSON_SECONDS_PER_TERM * terms)
    assert default == pytest.approx(commands.EXIT_SECONDS + commands.JSON_SECONDS_PER_TERM * (FULL_POLICY_MAX_BYTES // 50))
