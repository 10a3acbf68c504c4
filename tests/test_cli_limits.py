"""Every valid problem gets an answer or a one-line refusal: the method
choice, the refusals by estimate, time limits with certified bounds, and a structural fuzz
through `jcco solve`.  Oracles: the decomposition's exact optimum (computed separately)."""

import json
import time

import numpy as np
import pytest

from jcco_jax import certificate as cert
import jcco_jax
from jcco_jax.cli import main
from jcco_jax.problem import problem_to_dict
from problems import random_problem


def run(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def _write(tmp_path, p, name="p.json"):
    path = tmp_path / name
    path.write_text(json.dumps(problem_to_dict(p)))
    return path


def _one_line_refusal(code, out, err, *words):
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jcco: error: ") and "internal error" not in lines[0], err
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_exhaustive_beyond_2_62_schedules_is_refused(capsys, tmp_path, rng):
    p = random_problem(rng, "one_step_delay", n=64, H=1)        # 64 options: 2^64 schedules
    code, out, err = run(capsys, "solve", _write(tmp_path, p), "--json", "--method", "exhaustive")
    _one_line_refusal(code, out, err, "1.845e+19 schedules", "cannot be enumerated", "--method decomposition")
    code, out, err = run(capsys, "solve", _write(tmp_path, p), "--json", "--all-schedules")
    _one_line_refusal(code, out, err, "--all-schedules", "cannot be enumerated")


def test_auto_chooses_bounded_where_the_tables_do_not_fit(capsys, tmp_path, rng, monkeypatch):
    p = random_problem(rng, "single_controller", n=3, H=6, delay=4, alpha=0.05)
    exact = jcco_jax.decomposition_search(p)
    path = _write(tmp_path, p)
    monkeypatch.setenv("JCCO_MEMORY_LIMIT", "250K")              # filter arrays fit (113 kB), tables do not (500 kB)
    code, out, err = run(capsys, "solve", path, "--json")
    assert code == 0 and err == ""
    ans = json.loads(out)
    assert ans["method"] == "bounded"
    # proven by the rule of docs/certificates.md: the printed bound within 1e-9 of the total
    assert ans["bound"]["proven_optimal"] and 0.0 <= ans["bound"]["gap"] <= cert.GAP_RTOL
    assert abs(ans["optimal"]["total_cost"] - exact.best_total) <= 1e-9 * exact.best_total
    # the dense policy does not fit either: the recursive form instead, its cost (Theorem 4's
    # filter and recursion, checked inside solve) the optimum
    assert ans["optimal"]["policy"] is None
    assert abs(ans["policy_recursion"]["control_cost"] - ans["optimal"]["control_cost"]) <= 1e-9 * exact.best_total
    # said so, and the same strategy as the compact controller too
    assert "would need about" in ans["optimal"]["policy_omitted"] and "not computed" in ans["optimal"]["policy_omitted"]
    assert abs(ans["optimal"]["controller"]["control_cost"] - ans["optimal"]["control_cost"]) <= 1e-9 * exact.best_total
    code, out, err = run(capsys, "solve", path, "--json", "--method", "decomposition")
    _one_line_refusal(code, out, err, "--method decomposition", "tables need about", "--method bounded")
    monkeypatch.setenv("JCCO_MEMORY_LIMIT", "20K")               # not even the filter's arrays
    code, out, err = run(capsys, "solve", path, "--json")
    _one_line_refusal(code, out, err, "CIB filter", "needs about", "available")
    monkeypatch.setenv("JCCO_MEMORY_LIMIT", "lots")
    code, out, err = run(capsys, "solve", path, "--json")
    _one_line_refusal(code, out, err, "JCCO_MEMORY_LIMIT")


def test_time_limit_answers_with_a_certified_bound(capsys, tmp_path, rng):
    p = random_problem(rng, "turn_based", n=3, H=6, alpha=0.01)
    opt = jcco_jax.decomposition_search(p).best_total
    path = _write(tmp_path, p)
    from jcco_jax.search.bounded import bounded_search
    for extra, limits in ((["--time-limit", "1e-9"], dict(time_limit=1e-9)), (["--gap", "0.002"], dict(gap=0.002)),
                          ([], {})):
        code, out, err = run(capsys, "solve", path, "--json", "--method", "bounded", "--no-policy", *extra)
        assert code == 0, err
        ans = json.loads(out)
        b, total = ans["bound"], ans["optimal"]["total_cost"]
        # the search's own bound, raw (before bound_json clamps it), against the exact optimum
        raw, _ = bounded_search(p, progress=False, **{"time_limit": None, **limits})
        assert raw.lower_bound <= opt + 1e-12 * opt and total >= opt - 1e-12 * opt
        assert raw.lower_bound >= ans["full_sharing"]["control_cost"] - 1e-12 * opt
        if extra[:1] == ["--time-limit"]:                           # stopped at once: a root bound
            assert not b["proven_optimal"] and raw.lower_bound < opt * (1 - 1e-6)
            assert abs(b["lower"] - raw.lower_bound) <= 1e-12 * opt   # the JSON's lower is that bound
        if extra[:1] == ["--gap"]:                                  # within 0.2 %: a bound 1 % high fails
            assert raw.lower_bound >= (1 - 0.002) * raw.best_total - 1e-12 * opt
            assert b["proven_optimal"] or b["gap"] <= 0.002
        assert abs(b["gap"] * total - (total - b["lower"])) <= 1e-12 * opt
        if b["proven_optimal"]:
            # proven means the printed bound meets the printed total under the one rule, and
            # that bound is the search's guaranteed one (below the optimum), not the total
            assert abs(total - opt) <= 1e-9 * opt and 0.0 <= b["gap"] <= cert.GAP_RTOL
            assert b["lower"] <= opt + 1e-12 * opt and cert.proven(b["lower"], total)
    assert b["proven_optimal"]                                  # no limit: proven
    code, out, err = run(capsys, "solve", path, "--method", "bounded", "--time-limit", "1e-9")
    assert code == 0 and "lower bound" in out and "full sharing" in out
    for bad in (["--time-limit", "0"], ["--gap", "1.5"]):
        _one_line_refusal(*run(capsys, "solve", path, *bad))


def _fuzz_problem(rng, case):
    """A random valid problem of a size a user might try, small enough to write as a file:
    many agents (up to 100) and a short horizon, few agents and a long one (up to 400), or wide
    dimensions (d_x up to 30)."""
    kind = case % 3
    if kind == 0:
        n, H, dx, dy, du = int(rng.integers(20, 101)), int(rng.integers(1, 3)), 1, 1, 1
    elif kind == 1:
        n, H, dx, dy, du = int(rng.integers(2, 5)), int(rng.integers(100, 401)), 1, 1, 1
    else:
        n, H, dx, dy, du = 2, int(rng.integers(2, 4)), int(rng.integers(10, 31)), int(rng.integers(3, 11)), 2
    structure = ["one_step_delay", "one_direction_one_step_delay", "single_controller", "turn_based"][rng.integers(4)]
    if kind == 2:
        structure = "one_step_delay"
    delay = int(rng.integers(2, 7))
    return random_problem(rng, structure, n=n, H=H, dx=dx, dys=[dy] * n, dus=[du] * n, delay=delay,
                          alpha=float(rng.choice([0.01, 0.1]))), (structure, n, H, dx, dy, du)


@pytest.mark.slow
def test_structural_fuzz_answers_or_refuses_in_one_line(capsys, tmp_path, rng, monkeypatch):
    """Random valid sizes through `jcco solve --json` (derandomized by the test's seed, 2 s
    search limit): exit 0 with a valid answer whose bound holds, or exit 2 with one line; never
    an internal error."""
    monkeypatch.setenv("JCCO_MEMORY_LIMIT", "3G")
    outcomes = []
    for case in range(3):
        t0 = time.perf_counter()
        p, size = _fuzz_problem(rng, case)
        path = _write(tmp_path, p, f"fuzz{case}.json")
        code, out, err = run(capsys, "solve", path, "--json", "--time-limit", "2", "--no-progress")
        assert code in (0, 2), (size, err)
        if code == 2:
            _one_line_refusal(code, out, err)
            outcomes.append(("refused", size, err.strip()))
            continue
        ans = json.loads(out)
        b, opt = ans["bound"], ans["optimal"]
        assert np.isfinite(opt["total_cost"]) and b["lower"] <= opt["total_cost"] + 1e-12 * opt["total_cost"]
        assert b["lower"] >= ans["full_sharing"]["control_cost"] - 1e-12 * opt["total_cost"]
        assert ans["full_sharing"]["control_cost"] <= opt["control_cost"] + 1e-9 * opt["control_cost"]
        assert opt["control_cost"] <= ans["no_sharing"]["control_cost"] + 1e-9 * opt["control_cost"]
        outcomes.append((ans["method"], size, b["gap"], round(time.perf_counter() - t0, 1)))
    print(outcomes)
    assert sum(o[0] != "refused" for o in outcomes) >= 2, outcomes


def test_several_files_in_one_process(capsys, tmp_path, rng, paper_path):
    """One answer per line, in the files' order; a refused file gives its own line and the
    others are still answered (exit 2)."""
    p = random_problem(rng, "one_step_delay", n=2, H=2)
    other = _write(tmp_path, p)
    code, out, err = run(capsys, "solve", paper_path, other, paper_path, "--json")
    assert code == 0 and err == ""
    lines = out.splitlines()
    assert len(lines) == 3
    ans = [json.loads(line) for line in lines]
    assert ans[0] == ans[2] and ans[0]["optimal"]["bits"] == [1, 0, 0, 1]
    assert abs(ans[1]["optimal"]["total_cost"] - jcco_jax.decomposition_search(p).best_total) <= 1e-12
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    code, out, err = run(capsys, "solve", paper_path, bad, "--json")
    assert code == 2 and len(out.splitlines()) == 1
    assert len(err.strip().splitlines()) == 1 and str(bad) in err and "internal" not in err


def test_the_library_refuses_in_api_terms(rng, monkeypatch):
    """The refusals of jcco_jax.limits name the API's arguments (the CLI prints its flags:
    the tests above); no flag of the command line."""
    from jcco_jax.limits import require_decomposition, require_exhaustive
    p = random_problem(rng, "one_step_delay", n=64, H=1)        # 2^64 schedules
    info = jcco_jax.compile_structure(p)
    for kw, head, fix in ((dict(), "method='exhaustive': 1.845e+19 schedules",
                           "use method='decomposition' or 'bounded' (or 'auto')"),
                          (dict(what="keep_all=True", fix="leave out keep_all=True"), "keep_all=True: 1.845e+19",
                           "leave out keep_all=True")):
        with pytest.raises(jcco_jax.ProblemError) as e:
            require_exhaustive(info, **kw)
        msg = str(e.value)
        assert msg.startswith(head) and msg.endswith(fix) and "--" not in msg, msg
    with pytest.raises(jcco_jax.ProblemError) as e:
        jcco_jax.solve(p, keep_all=True, policy=False)
    assert str(e.value).startswith("keep_all=True: 1.845e+19 schedules") and "--" not in str(e.value)
    q = random_problem(rng, "single_controller", n=3, H=6, delay=4, alpha=0.05)
    monkeypatch.setenv("JCCO_MEMORY_LIMIT", "250K")              # the decomposition's tables do not fit
    with pytest.raises(jcco_jax.ProblemError) as e:
        require_decomposition(jcco_jax.compile_structure(q))
    msg = str(e.value)
    assert msg.startswith("method='decomposition': ") and msg.endswith("use method='bounded' (or 'auto')"), msg
    assert "--" not in msg
