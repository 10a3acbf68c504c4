"""The `jcco` command line and the spec's `jcco solve --json` contract."""

import contextlib
import importlib.util
import io
import json
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

import compile_settings
import jcco_jax
from jcco_jax.cli import main
from jcco_jax.cli.translate import CLI_HINTS

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"
SPEC_TOP_KEYS = {"format", "sharing_options", "optimal", "no_sharing", "method", "schedules_evaluated"}


def run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_solve_json_contract(capsys, paper_path):
    code, out, err = run(capsys, "solve", str(paper_path), "--json")
    assert code == 0
    ans = json.loads(out)
    assert set(ans) == SPEC_TOP_KEYS | {"full_sharing", "bound"}      # the spec's keys, two optional ones
    assert ans["format"] == "jcco-solution/1"
    assert ans["bound"] == {"lower": ans["optimal"]["total_cost"], "gap": 0.0, "proven_optimal": True}
    # full sharing (both observations at their own times) is the least control cost of the 16
    # schedules (computed, 45.788, the minimum of test_all_schedules' range) and costs 0.8
    assert round(ans["full_sharing"]["control_cost"], 3) == 45.788
    assert ans["full_sharing"]["total_cost"] == pytest.approx(ans["full_sharing"]["control_cost"] + 0.8, abs=1e-12)
    assert ans["sharing_options"] == [
        {"agent": 1, "label_time": 1, "share_time": 1}, {"agent": 2, "label_time": 1, "share_time": 1},
        {"agent": 1, "label_time": 2, "share_time": 2}, {"agent": 2, "label_time": 2, "share_time": 2}]
    opt = ans["optimal"]
    assert set(opt) == {"bits", "shares", "total_cost", "control_cost", "communication_cost", "policy"}
    assert opt["bits"] == [1, 0, 0, 1]
    assert opt["shares"] == [{"agent": 1, "label_time": 1, "share_time": 1},
                             {"agent": 2, "label_time": 2, "share_time": 2}]
    assert round(opt["control_cost"], 3) == 45.947 and round(opt["total_cost"], 3) == 46.347
    assert opt["communication_cost"] == pytest.approx(0.4, abs=1e-15)
    assert round(ans["no_sharing"]["control_cost"], 3) == 46.410
    assert ans["no_sharing"]["total_cost"] == ans["no_sharing"]["control_cost"]
    assert ans["method"] == "decomposition" and ans["schedules_evaluated"] == 16
    pol = {(e["agent"], e["time"]): e for e in opt["policy"]}
    assert set(pol) == {(1, 1), (2, 1), (1, 2), (2, 2)}
    for e in opt["policy"]:
        assert set(e) == {"agent", "time", "observation_form", "expanded_form"}
        for t in e["observation_form"] + e["expanded_form"]:
            assert set(t) == {"variable", "agent", "time", "gain"} and t["variable"] in ("Y", "U")
    g22 = {(t["variable"], t["agent"], t["time"]): t["gain"][0][0] for t in pol[(2, 2)]["observation_form"]}
    assert round(g22[("Y", 2, 2)], 3) == -0.410 and round(g22[("Y", 2, 1)], 3) == -0.006
    assert err == ""


def test_all_schedules(capsys, paper_path):
    code, out, _ = run(capsys, "solve", str(paper_path), "--json", "--all-schedules")
    ans = json.loads(out)
    s = ans["schedules"]
    assert len(s) == 16 and {tuple(x["bits"]) for x in s} == {tuple((i >> k) & 1 for k in range(4)) for i in range(16)}
    ctrl = [x["control_cost"] for x in s]
    assert round(min(ctrl), 3) == 45.788 and round(max(ctrl), 3) == 46.410
    best = min(s, key=lambda x: x["total_cost"])
    assert best["bits"] == ans["optimal"]["bits"] and best["total_cost"] == pytest.approx(ans["optimal"]["total_cost"])


def test_report_and_output_file(capsys, paper_path, tmp_path):
    out_file = tmp_path / "answer.json"
    code, out, _ = run(capsys, "solve", str(paper_path), "-o", str(out_file))
    assert code == 0
    assert "    Y_{1,1} at 1, Y_{2,2} at 2" in out.splitlines()
    assert "45.947440" in out and "46.347440" in out
    assert "U_{2,2} =" not in out                                      # the gains only with --policy
    assert json.loads(out_file.read_text())["optimal"]["bits"] == [1, 0, 0, 1]
    assert [p.name for p in tmp_path.iterdir()] == ["answer.json"]   # no temporary left behind


def test_errors_are_one_line(capsys, tmp_path, paper_dict):
    bad = tmp_path / "bad.json"
    d = dict(paper_dict, Sigma_1=[[-2.0]])
    bad.write_text(json.dumps(d))
    code, out, err = run(capsys, "solve", str(bad), "--json")
    assert code == 2 and out == ""
    assert err.strip().count("\n") == 0
    assert err.startswith("jcco: error: Sigma_1: matrix is not positive semidefinite")
    code, out, err = run(capsys, "solve", str(tmp_path / "none.json"))
    assert code == 2 and "cannot read the problem file" in err and err.count("\n") == 1
    out_file = tmp_path / "o.json"
    code, _, _ = run(capsys, "solve", str(bad), "-o", str(out_file))
    assert code == 2 and not out_file.exists()


def test_check_command(capsys, paper_path):
    code, out, _ = run(capsys, "check", str(paper_path))
    assert code == 0
    assert "partial nestedness (baseline)" in out and "FAILS" not in out


def test_console_entry_point(paper_path):
    """As a user runs it: a new process, XLA's default compilation (the suite's own processes
    compile otherwise, tests/compile_settings.py), the answer against the paper's printed values;
    the process ends at once after its answer (jcco_jax.cli.run), its output flushed and its
    exit status kept."""
    env = compile_settings.user_env()
    env["JAX_PLATFORMS"] = "cpu"
    r = subprocess.run([sys.executable, "-m", "jcco_jax", "solve", str(paper_path), "--json"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    opt = json.loads(r.stdout)["optimal"]
    assert opt["bits"] == [1, 0, 0, 1]
    assert abs(opt["control_cost"] - 45.947) < 5e-4 and abs(opt["total_cost"] - 46.347) < 5e-4   # Section VI-A
    buffered = {k: v for k, v in env.items() if k != "PYTHONUNBUFFERED"}
    r = subprocess.run([sys.executable, "-m", "jcco_jax", "solve", str(paper_path)],      # the report, unflushed
                       capture_output=True, text=True, env=buffered, timeout=300)     # until the exit flushes it
    assert r.returncode == 0 and "proven optimal" in r.stdout and r.stdout.endswith("\n"), r.stderr
    r = subprocess.run([sys.executable, "-m", "jcco_jax", "solve", "/nonexistent.json"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1


def test_methods_agree(capsys, paper_path):
    answers = {}
    for args in (["--method", "exhaustive"], ["--method", "decomposition"], ["--method", "exhaustive", "--prune"],
                 ["--method", "decomposition", "--prune"]):
        code, out, _ = run(capsys, "solve", str(paper_path), "--json", *args)
        assert code == 0
        answers[" ".join(args)] = json.loads(out)
    methods = {k: a["method"] for k, a in answers.items()}
    assert methods == {"--method exhaustive": "exhaustive", "--method decomposition": "decomposition",
                       "--method exhaustive --prune": "exhaustive (pruned)",
                       "--method decomposition --prune": "decomposition (pruned)"}
    ref = answers["--method exhaustive"]["optimal"]
    for a in answers.values():
        assert a["optimal"]["bits"] == ref["bits"]
        assert a["optimal"]["total_cost"] == pytest.approx(ref["total_cost"], rel=1e-12)


def test_all_schedules_both_ways(capsys, paper_path):
    tables = {}
    for method in ("exhaustive", "decomposition"):
        code, out, _ = run(capsys, "solve", str(paper_path), "--json", "--all-schedules", "--method", method)
        assert code == 0
        tables[method] = json.loads(out)["schedules"]
    ex, de = tables["exhaustive"], tables["decomposition"]
    assert [s["bits"] for s in ex] == [s["bits"] for s in de]
    for a, b in zip(ex, de):
        assert a["control_cost"] == pytest.approx(b["control_cost"], rel=1e-9)
        assert a["total_cost"] == pytest.approx(b["total_cost"], rel=1e-9)


def test_relax_json_and_compare(capsys, paper_path, tmp_path):
    out_file = tmp_path / "relax.json"
    code, out, err = run(capsys, "relax", str(paper_path), "--json", "--compare", "--steps", "60", "--restarts", "4",
                         "-o", str(out_file))
    assert code == 0, err
    ans = json.loads(out)
    assert json.loads(out_file.read_text()) == ans
    assert {"weights", "relaxed_total_cost", "rounded", "improved", "steps", "seconds", "exact_optimum",
            "relative_gap"} <= set(ans)
    assert len(ans["weights"]) == 4 and all(0 <= w <= 1 for w in ans["weights"])
    assert set(ans["rounded"]) == set(ans["improved"]) == {"bits", "total_cost"}
    assert ans["steps"] == 60
    assert ans["improved"]["total_cost"] <= ans["rounded"]["total_cost"] + 1e-12
    assert ans["exact_optimum"]["bits"] == [1, 0, 0, 1]
    assert round(ans["exact_optimum"]["total_cost"], 3) == 46.347
    gap = (ans["improved"]["total_cost"] - ans["exact_optimum"]["total_cost"]) / ans["exact_optimum"]["total_cost"]
    assert ans["relative_gap"] == pytest.approx(gap, abs=1e-15) and gap >= -1e-12
    # the readable report
    code, out, _ = run(capsys, "relax", str(paper_path), "--steps", "60", "--restarts", "4", "--compare")
    assert code == 0 and "relative gap" in out and "after local search" in out


def test_relax_errors_are_one_line(capsys, paper_path):
    for args in (["--steps", "0"], ["--learning-rate", "-1"]):
        code, out, err = run(capsys, "relax", str(paper_path), *args)
        assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and err.startswith("jcco: error:")


# ----------------------------------------------------------------------------- a user's flags, messages, files

def _paper_with_alpha(tmp_path, paper_dict, alpha, name="alpha.json"):
    path = tmp_path / name
    path.write_text(json.dumps(dict(paper_dict, communication={"cost_per_element": alpha})))
    return path


def test_alpha_overrides_the_file(capsys, paper_path, paper_dict, tmp_path):
    """--alpha 0.05 gives the answer of a file that says 0.05 (one price, or one per agent)."""
    for flag, in_file in (("0.05", 0.05), ("0.05,0.3", [0.05, 0.3])):
        code, out, err = run(capsys, "solve", str(paper_path), "--json", "--alpha", flag)
        assert code == 0, err
        code, ref, _ = run(capsys, "solve", str(_paper_with_alpha(tmp_path, paper_dict, in_file)), "--json")
        assert json.loads(out) == json.loads(ref)
    assert json.loads(out)["optimal"]["communication_cost"] == pytest.approx(
        sum(a * b for a, b in zip([0.05, 0.3, 0.05, 0.3], json.loads(out)["optimal"]["bits"])), abs=1e-15)
    code, out, _ = run(capsys, "solve", str(paper_path), "--alpha", "0.05")
    assert "  baseline one_step_delay; price alpha = 0.05 per shared element" in out.splitlines()


@pytest.mark.parametrize("flag, line", [
    ("-0.1", "jcco: error: --alpha: prices must be >= 0, got -0.1"),
    ("0.1,0.2,0.3", "jcco: error: --alpha: expected 1 price or 2 (one per agent), got 3"),
    ("cheap", "jcco: error: --alpha: expected a number or one per agent separated by commas (e.g. 0.1 or "
              "0.1,0.2,0.3), got 'cheap'"),
    ("nan", "jcco: error: --alpha: prices must be finite numbers, got nan"),
])
def test_alpha_errors_are_one_exact_line(capsys, paper_path, flag, line):
    for command in ("solve", "stationary", "relax"):
        code, out, err = run(capsys, command, str(paper_path), f"--alpha={flag}")
        assert (code, out, err) == (2, "", line + "\n"), command


def _ti_file(tmp_path, alpha=0.1):
    """A 2-agent scalar time-invariant problem (period 1) for ``jcco stationary``."""
    import numpy as np
    from jcco_jax import time_invariant_problem
    from jcco_jax.problem import problem_to_dict
    p = time_invariant_problem(A=[[0.95]], B=[[[1.0]], [[-0.8]]], E=[[[1.1]], [[0.9]]], Sigma_0=[[0.6]],
                               Sigma_obs=[[[1.2]], [[0.7]]], Q1=[[1.0]], Q2=np.eye(2), Sigma_1=[[1.0]],
                               baseline={"structure": "one_step_delay"}, alpha=alpha, horizon=4)
    path = tmp_path / f"ti-{alpha}.json"
    path.write_text(json.dumps(problem_to_dict(p)))
    return path


def test_alpha_on_stationary_and_relax(capsys, tmp_path, paper_path, paper_dict):
    code, out, err = run(capsys, "stationary", str(_ti_file(tmp_path)), "--json", "--alpha", "0.02")
    assert code == 0, err
    code, ref, _ = run(capsys, "stationary", str(_ti_file(tmp_path, 0.02)), "--json")
    a, b = json.loads(out), json.loads(ref)
    a.pop("seconds", None), b.pop("seconds", None)
    assert a == b
    # the relaxation with test_relax_json_and_compare's sizes (its compiled programs)
    code, out, err = run(capsys, "relax", str(paper_path), "--json", "--alpha", "0.05", "--steps", "60",
                         "--restarts", "4", "--no-progress")
    assert code == 0, err
    code, ref, _ = run(capsys, "relax", str(_paper_with_alpha(tmp_path, paper_dict, 0.05)), "--json", "--steps", "60",
                       "--restarts", "4", "--no-progress")
    a, b = json.loads(out), json.loads(ref)
    for d in (a, b):
        d.pop("seconds")
    assert a == b


def test_bad_flag_prints_the_subcommands_usage(capsys, paper_path):
    """A flag close to none of the command's: the subcommand's usage and argparse's error."""
    for command, first in (("solve", "usage: jcco solve "), ("stationary", "usage: jcco stationary "),
                           ("relax", "usage: jcco relax "), ("check", "usage: jcco check ")):
        with pytest.raises(SystemExit) as e:
            main([command, str(paper_path), "--qqqq", "0.1"])
        assert e.value.code == 2
        out, err = capsys.readouterr()
        lines = err.splitlines()
        assert out == "" and lines[0].startswith(first), err
        assert lines[-1] == f"jcco {command}: error: unrecognized arguments: --qqqq 0.1"


@pytest.mark.parametrize("args, line", [
    (["solve", "P", "--time-limt", "5"],
     "jcco solve: error: unrecognized arguments: --time-limt 5 (did you mean --time-limit?)"),
    (["solve", "P", "--time-limt=5"], "jcco solve: error: unrecognized arguments: --time-limt=5 (did you mean "
                                      "--time-limit?)"),
    (["solve", "P", "--alhpa", "0.1", "--polcy"], "jcco solve: error: unrecognized arguments: --alhpa 0.1 --polcy "
                                                  "(did you mean --alpha for --alhpa, --policy for --polcy?)"),
    (["stationary", "P", "--no-prnue"], "jcco stationary: error: unrecognized arguments: --no-prnue (did you mean "
                                        "--no-prune?)"),
    (["frontier", "P", "--jsno"], "jcco frontier: error: unrecognized arguments: --jsno (did you mean --json?)"),
    (["slove", "P"], "jcco: error: argument COMMAND: invalid choice: 'slove' (did you mean solve?)"),
    (["solve", "P", "--method", "decompositon"],
     "jcco solve: error: argument --method: invalid choice: 'decompositon' (did you mean decomposition?)"),
    (["--verison"], "jcco: error: unrecognized arguments: --verison (did you mean --version?)"),
])
def test_a_mistyped_flag_or_command_names_the_closest_one(capsys, paper_path, args, line):
    """One line, exit status 2, before any work: the closest valid flag, choice or subcommand."""
    with pytest.raises(SystemExit) as e:
        main([str(paper_path) if a == "P" else a for a in args])
    out, err = capsys.readouterr()
    assert (e.value.code, out, err) == (2, "", line + "\n")


def test_version(capsys):
    import jcco_jax
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out == f"jcco {jcco_jax.__version__}\n"


def test_every_flag_has_help():
    import argparse

    from jcco_jax.cli import build_parser
    p = build_parser()
    missing = []
    for name, sub in [("jcco", p)] + sorted(p.subcommands.items()):
        for act in sub._actions:
            if isinstance(act, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            if not (act.help or "").strip():
                missing.append(f"{name} {act.option_strings or act.dest}")
    assert not missing, missing
    assert set(p.subcommands) >= {"solve", "check", "relax", "stationary", "experiment"}


def test_check_help_says_what_is_checked_and_what_exit_2_means(capsys):
    with pytest.raises(SystemExit):
        main(["check", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for words in ("Assumption 1", "Assumption 2", "Assumption 3", "partial nestedness",
                  "Exit status 0: every condition holds", "2: a condition fails or the file is invalid"):
        assert words in text, words


def test_all_schedules_advice_names_the_real_fix(capsys, tmp_path, rng):
    from jcco_jax.problem import problem_to_dict
    from problems import random_problem
    p = random_problem(rng, "one_step_delay", n=2, H=32)          # 2^64 schedules, small decomposition tables
    path = tmp_path / "big.json"
    path.write_text(json.dumps(problem_to_dict(p)))
    code, out, err = run(capsys, "solve", str(path), "--json", "--all-schedules", "--method", "decomposition")
    assert code == 2 and out == ""
    assert err.startswith("jcco: error: --all-schedules: 1.845e+19 schedules (about ")
    assert err.endswith("cannot be enumerated; leave out --all-schedules (the optimum alone needs no enumeration)\n")
    assert "--method decomposition" not in err


def _no_matplotlib(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)           # `import matplotlib` raises ImportError


def test_experiment_without_matplotlib_refuses_before_any_work(capsys, tmp_path, monkeypatch):
    _no_matplotlib(monkeypatch)
    import jcco_jax.experiment
    monkeypatch.setattr(jcco_jax.experiment, "run_experiment", lambda *a, **k: pytest.fail("work was started"))
    code, out, err = run(capsys, "experiment", "--out", str(tmp_path / "vi"))
    assert (code, out) == (2, "")
    assert err == ("jcco: error: jcco experiment: the figures need matplotlib, which is not installed: "
                   "pip install '.[plot]' (or run with --no-figures)\n")
    assert not (tmp_path / "vi").exists()


def test_plot_without_matplotlib_refuses_before_any_work(capsys, paper_path, tmp_path, monkeypatch):
    _no_matplotlib(monkeypatch)
    import jcco_jax.problem
    monkeypatch.setattr(jcco_jax.problem, "load_problem", lambda *a, **k: pytest.fail("work was started"))
    for command in ("solve", "stationary"):
        code, out, err = run(capsys, command, str(paper_path), "--plot", str(tmp_path / "s.png"))
        assert (code, out, err) == (2, "", "jcco: error: --plot: needs matplotlib, which is not installed: "
                                           "pip install '.[plot]'\n"), command


def test_plot_of_several_files_is_refused(capsys, paper_path, tmp_path):
    code, out, err = run(capsys, "solve", str(paper_path), str(paper_path), "--plot", str(tmp_path / "s.png"))
    assert (code, out, err) == (2, "", "jcco: error: --plot: draws one problem's answer; give one problem file\n")


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_files_honour_the_umask(capsys, paper_path, tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        code, _, _ = run(capsys, "solve", str(paper_path), "-o", str(tmp_path / "a.json"))
        from jcco_jax.answers import write_atomic
        write_atomic(str(tmp_path / "b.txt"), b"bytes")
    finally:
        os.umask(old)
    assert code == 0
    for name in ("a.json", "b.txt"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.txt"]


def test_write_atomic_is_whole_or_nothing(tmp_path):
    from jcco_jax.answers import write_atomic
    target = tmp_path / "x.json"
    target.write_text("old")

    class Boom(str):
        def encode(self, *a, **k):
            raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_atomic(str(target), Boom("new"))
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_enable_compilation_cache(tmp_path):
    """In a fresh process (it changes JAX's global configuration, which the test workers share
    with their own persistent cache)."""
    code = f"""
import os, pathlib, jax, jcco_jax
tmp = pathlib.Path({str(tmp_path)!r})
target = tmp / "cache" / "xla"
assert jcco_jax.enable_compilation_cache(target) == str(target)
assert target.is_dir() and jax.config.jax_compilation_cache_dir == str(target)
assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
os.environ["XDG_CACHE_HOME"] = str(tmp / "xdg")
assert jcco_jax.enable_compilation_cache() == str(tmp / "xdg" / "jcco_jax" / "xla")
(tmp / "file").write_text("")
assert jcco_jax.enable_compilation_cache(tmp / "file" / "x") is None     # cannot be created
print("ok")
"""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_the_library_changes_nothing_at_import():
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    code = "import jax, jcco_jax; print(jax.config.jax_compilation_cache_dir, jax.config.jax_enable_x64)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["None", "False"]


def test_relax_shows_a_progress_bar_unless_told_not_to(capsys, paper_path, monkeypatch):
    import importlib
    mods = [importlib.import_module(m) for m in ("jcco_jax.relaxation", "jcco_jax.relaxation.search")]
    real, seen = mods[0].relax_search, []

    def spy(*a, **k):
        seen.append(k.get("progress"))
        return real(*a, **k)

    for m in mods:                                  # wherever the CLI imports it from
        monkeypatch.setattr(m, "relax_search", spy)
    for extra in ((), ("--no-progress",)):
        code, _, err = run(capsys, "relax", str(paper_path), "--json", "--steps", "60", "--restarts", "4", *extra)
        assert code == 0, err
    assert seen == [True, False]


# ------------------------------------------------------------------------ API terms in the library, flags in the CLI

def test_to_flags_translates_the_api_arguments():
    from jcco_jax.cli.translate import to_flags
    cases = {
        "keep_all=True: not available with budget= or budget_per_step=":
            "--all-schedules: not available with --budget or --budget-per-step",
        "prune=True: not valid with budget_per_step= (sharing late can be optimal)":
            "--prune: not valid with --budget-per-step (sharing late can be optimal)",
        "method='exhaustive': 2 schedules; use method='decomposition' or 'bounded' (or 'auto')":
            "--method exhaustive: 2 schedules; use --method decomposition or bounded (or auto)",
        "budget=3 with method='exhaustive': too many": "--budget 3 with --method exhaustive: too many",
        "rerun with policy=False (the recursive form)": "rerun with --no-policy (the recursive form)",
        "seeds=: no seeds in '5-1'": "--seeds: no seeds in '5-1'",
        "alphas=: prices must be >= 0": "--alpha: prices must be >= 0",
        "time_limit=: must be > 0": "--time-limit: must be > 0",
        "stationary: prune=False searches every share time": "stationary: --no-prune searches every share time",
        # left alone: the problem's fields, calls, longer names, switches without a flag
        "alpha: expected 2 prices": "alpha: expected 2 prices",
        "solve(keep_all=True) is needed": "solve(keep_all=True) is needed",
        "sol.method='x' and my_budget=3": "sol.method='x' and my_budget=3",
        "policy=True is the default": "policy=True is the default",
        "A at time 5, agent 1: not PSD": "A at time 5, agent 1: not PSD",
    }
    for api, cli in cases.items():
        assert to_flags(api) == cli, api


def test_every_translated_flag_is_a_flag_of_jcco():
    from jcco_jax.cli import build_parser
    from jcco_jax.cli.translate import SWITCHES, VALUED
    p = build_parser()
    flags = {f for sub in p.subcommands.values() for f in sub.flags()}
    assert set(VALUED.values()) | set(SWITCHES.values()) <= flags, \
        (set(VALUED.values()) | set(SWITCHES.values())) - flags


def test_the_library_speaks_api_terms_and_the_cli_flags(capsys, paper_path):
    """The same refusal: from the library in argument names, from `jcco solve` in flags."""
    p = jcco_jax.load_problem(paper_path)
    for kw, api, flags in (
            (dict(keep_all=True, budget=1), "keep_all=True: not available with budget= or budget_per_step=",
             ["--all-schedules", "--budget", "1"]),
            (dict(prune=True, budget_per_step=1), "prune=True: not valid with budget_per_step= (sharing late",
             ["--prune", "--budget-per-step", "1"])):
        with pytest.raises(jcco_jax.ProblemError) as e:
            jcco_jax.solve(p, **kw)
        assert str(e.value).startswith(api) and "--" not in str(e.value), str(e.value)
        code, out, err = run(capsys, "solve", str(paper_path), *flags)
        assert code == 2 and out == "" and err.count("\n") == 1
        assert err.startswith("jcco: error: " + api.replace("keep_all=True", "--all-schedules")
                              .replace("prune=True", "--prune").replace("budget_per_step=", "--budget-per-step")
                              .replace("budget=", "--budget")), err
    with pytest.raises(jcco_jax.ProblemError, match=r"^method='fast': expected one of 'auto', 'exhaustive'"):
        jcco_jax.solve(p, method="fast")



# ------------------------------------------------------------------------ a large policy: the compact controller

SPEC_OPTIMAL_KEYS = {"bits", "shares", "total_cost", "control_cost", "communication_cost", "policy"}


def _platoon(cars, horizon):
    """examples/platoon.py's problem (the issue's 4-car platoon: d_x = 8, H = 30, 120 options)."""
    spec = importlib.util.spec_from_file_location("platoon_example", EXAMPLES / "platoon.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.platoon(cars, horizon)


@pytest.fixture(scope="module")
def platoon4(tmp_path_factory):
    """The 4-car platoon's file, solution and `jcco solve` answers: default --json (stdout and
    -o FILE) and --full-policy."""
    d = tmp_path_factory.mktemp("platoon")
    problem = _platoon(4, 30)
    jcco_jax.save_problem(problem, d / "p4.json")
    texts = {}
    for name, extra in (("default", ["-o", str(d / "out.json")]), ("full", ["--full-policy"])):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert main(["solve", str(d / "p4.json"), "--json", "--no-progress", *extra]) == 0
        texts[name] = buf.getvalue()
    texts["file"] = (d / "out.json").read_text()
    return problem, texts


def _step_matrices(ctrl, h):
    """A, B, C, D of the answer's `controller` at time h + 1 (index h), plain NumPy, reshaped by
    the sizes the answer states (a matrix with no rows is written [])."""
    dy, du, times = ctrl["observation_dim"], ctrl["control_dim"], ctrl["times"]
    m, m_next = len(times[h]["state"]), len(times[h + 1]["state"]) if h + 1 < len(times) else 0
    tm = times[h]
    return (np.array(tm["A"], float).reshape(m_next, m), np.array(tm["B"], float).reshape(m_next, dy),
            np.array(tm["C"], float).reshape(du, m), np.array(tm["D"], float).reshape(du, dy))


def _controls_of_controller(ctrl, Y):
    """U (paths, H, du) of the answer's `controller` on observation paths Y (paths, H, dy)."""
    xi, U = np.zeros((Y.shape[0], 0)), []
    for h in range(len(ctrl["times"])):
        A, B, C, D = _step_matrices(ctrl, h)
        U.append(xi @ C.T + Y[:, h] @ D.T)
        xi = xi @ A.T + Y[:, h] @ B.T
    return np.stack(U, axis=1)


def _controls_of_observation_form(policy, Y, obs_dims, control_dims):
    """U (paths, H, du) of the full policy's observation_form terms: U_{i,h} = sum gain Y_{j,t}."""
    cy, cu = np.cumsum([0, *obs_dims]), np.cumsum([0, *control_dims])
    U = np.zeros(Y.shape[:2] + (cu[-1],))
    for e in policy:
        i, h = e["agent"], e["time"]
        for t in e["observation_form"]:
            assert t["variable"] == "Y"
            y = Y[:, t["time"] - 1, cy[t["agent"] - 1]:cy[t["agent"]]]
            U[:, h - 1, cu[i - 1]:cu[i]] += y @ np.array(t["gain"], float).T
    return U


def test_a_small_policy_is_written_in_full_as_before(capsys, paper_path):
    """The paper example and examples/two_agents.json: the default answer is the --full-policy
    one (the answer of before the threshold), byte for byte, with the spec's keys only."""
    for path in (paper_path, paper_path.parent / "two_agents.json"):
        p = jcco_jax.load_problem(path)
        _, default, _ = run(capsys, "solve", str(path), "--json")
        _, full, _ = run(capsys, "solve", str(path), "--json", "--full-policy")
        assert default == full
        opt = json.loads(default)["optimal"]
        assert set(opt) == SPEC_OPTIMAL_KEYS and len(opt["policy"]) == p.agents * p.horizon


def test_the_policy_size_is_estimated_without_building_it(paper):
    """policy_json_bytes (counts only) within 10 % of the policy list as the answer writes it
    (indented under optimal), on gains of one entry and of four; the threshold keeps the paper
    example whole."""
    from jcco_jax.answers import FULL_POLICY_MAX_BYTES, dumps
    from jcco_jax.policy import policy_json_bytes
    from problems import random_problem
    cases = [paper, jcco_jax.load_problem(EXAMPLES / "two_agents.json"),
             random_problem(np.random.default_rng(3), "one_step_delay", n=2, H=6, dx=3, dys=[2, 2], dus=[2, 2])]
    for p in cases:
        sol = jcco_jax.solve(p, progress=False)
        pol = jcco_jax.policy.policy_terms(p, sol.bits, sol.policy, sol.info)
        real = len(dumps({"optimal": {"policy": pol}})) - len(dumps({"optimal": {"policy": None}}))
        est = policy_json_bytes(sol.info, sol.bits)
        assert abs(est - real) <= 0.1 * real, (p.name, est, real)
    assert policy_json_bytes(jcco_jax.solve(paper).info, [1, 0, 0, 1]) < FULL_POLICY_MAX_BYTES / 20


def test_a_large_policy_is_left_out_for_the_controller(platoon4):
    """The 4-car platoon (3.1 MB with the full policy): the default answer, on standard output
    and in -o FILE alike, has policy null, policy_omitted naming the flag, and the controller,
    in under 200 kB; --full-policy gives the spec's policy list, the one policy_terms builds."""
    problem, texts = platoon4
    assert texts["default"] == texts["file"]
    assert len(texts["default"].encode()) < 200_000 and len(texts["full"].encode()) > 1_500_000
    ans, full = json.loads(texts["default"]), json.loads(texts["full"])
    opt = ans["optimal"]
    assert set(opt) == SPEC_OPTIMAL_KEYS | {"policy_omitted", "controller"} and opt["policy"] is None
    assert "21,474 terms" in opt["policy_omitted"] and "--json --full-policy gives it" in opt["policy_omitted"]
    ctrl = opt["controller"]
    assert set(ctrl) == {"definition", "observation_dim", "control_dim", "control_cost", "times"}
    assert (ctrl["observation_dim"], ctrl["control_dim"]) == (4, 4) and len(ctrl["times"]) == 30
    assert abs(ctrl["control_cost"] - opt["control_cost"]) <= 1e-9 * opt["control_cost"]
    assert [tm["time"] for tm in ctrl["times"]] == list(range(1, 31)) and ctrl["times"][0]["state"] == []
    # --full-policy: the answer of before, its policy the list of the library's policy_terms
    assert set(full["optimal"]) == SPEC_OPTIMAL_KEYS
    assert {k: v for k, v in ans.items() if k != "optimal"} == {k: v for k, v in full.items() if k != "optimal"}
    sol = jcco_jax.solve(problem, progress=False)
    assert full["optimal"]["bits"] == opt["bits"] == [int(b) for b in sol.bits]
    assert full["optimal"]["policy"] == jcco_jax.policy.policy_terms(problem, sol.bits, sol.policy, sol.info)


def test_the_default_answer_does_not_build_the_large_policy(platoon4, monkeypatch):
    """The size is decided from counts: the policy list is never built for the default answer."""
    import jcco_jax.answers as answers
    problem, texts = platoon4
    sol = jcco_jax.solve(problem, progress=False)
    monkeypatch.setattr(answers, "policy_terms", lambda *a, **k: pytest.fail("the full policy was built"))
    assert answers.dumps(answers.solution_json(sol, hints=CLI_HINTS)) == texts["default"]


def test_the_controller_gives_the_observation_forms_controls(platoon4, paper):
    """On random observation paths, the controller of the answer (NumPy on its numbers) gives
    the controls of the full policy's observation_form terms: the platoon's default answer
    against its --full-policy one, the paper example's controller (full_policy=False), and a
    single controller (delay 2) sharing nothing, whose state carries private observations
    that no control reads until they are released."""
    from jcco_jax.answers import controller_json, solution_json
    from problems import random_problem
    problem, texts = platoon4
    sol = jcco_jax.solve(paper)
    single = random_problem(np.random.default_rng(0), "single_controller", n=3, H=7, delay=2)
    none = np.zeros(len(jcco_jax.structure.compile_structure(single).options), int)
    cases = [(json.loads(texts["default"])["optimal"]["controller"],
              json.loads(texts["full"])["optimal"]["policy"], problem),
             (solution_json(sol, full_policy=False)["optimal"]["controller"],
              solution_json(sol)["optimal"]["policy"], paper),
             (controller_json(jcco_jax.policy.compact_controller(single, none)),
              jcco_jax.policy.policy_terms(single, none, jcco_jax.optimal_policy(single, none)[0]), single)]
    rng = np.random.default_rng(36)
    for ctrl, policy, p in cases:
        Y = rng.normal(size=(5, p.horizon, sum(p.obs_dims)))
        got = _controls_of_controller(ctrl, Y)
        want = _controls_of_observation_form(policy, Y, p.obs_dims, p.control_dims)
        assert np.abs(got - want).max() <= 1e-9 * np.abs(want).max(), (p.name, np.abs(got - want).max())


def test_the_controllers_monte_carlo_cost_is_the_control_cost(platoon4):
    """The platoon's answer controller run on the true system (NumPy, 20,000 paths) costs the
    reported control_cost to within four standard errors; against the no-sharing schedule's
    controller (policy_gains' padded arrays, not the answer's form) on the same paths, the
    paired difference is the exact one (the search's no_sharing cost 1126.808 - the optimum)
    to within four of its much smaller standard errors (0.14 on a difference of 19.3)."""
    problem, texts = platoon4
    ans = json.loads(texts["default"])
    opt = ans["optimal"]
    K = jcco_jax.policy_gains(problem, np.zeros(len(opt["bits"]), int))
    P = jax_free(problem.params)
    m, H = 20_000, problem.horizon

    def simulate(step, order):
        rng = np.random.default_rng(7)                        # the same paths for both controllers
        x = rng.normal(size=(m, problem.state_dim)) @ np.linalg.cholesky(P.Sigma_1).T
        xi, cost = np.zeros((m, order)), np.zeros(m)
        for h in range(H):
            y = x @ P.E[h].T + rng.normal(size=(m, P.E.shape[1])) @ np.linalg.cholesky(P.Sigma_obs[h]).T
            A, B, C, D = step(h)
            u = xi @ C.T + y @ D.T
            xi = xi @ A.T + y @ B.T
            cost += np.einsum("mi,ij,mj->m", x, P.Q1[h], x) + np.einsum("mi,ij,mj->m", u, P.Q2[h], u)
            x = x @ P.A[h].T + u @ P.B[h].T + rng.normal(size=x.shape) @ np.linalg.cholesky(P.Sigma_0[h]).T
        return cost + np.einsum("mi,ij,mj->m", x, P.Q1[H], x)

    cost = simulate(lambda h: _step_matrices(opt["controller"], h), 0)
    se = cost.std() / np.sqrt(m)
    assert abs(cost.mean() - opt["control_cost"]) < 4 * se, (cost.mean(), opt["control_cost"], se)
    d = simulate(lambda h: (K.A[h], K.B[h], K.C[h], K.D[h]), K.A.shape[1]) - cost
    se_d = d.std() / np.sqrt(m)
    exact = ans["no_sharing"]["control_cost"] - opt["control_cost"]
    assert 6 * se_d < exact and abs(d.mean() - exact) < 4 * se_d, (d.mean(), exact, se_d)


def jax_free(params):
    """A problem's Params as NumPy arrays."""
    return type(params)(*(np.asarray(a, float) for a in params))


def test_a_controller_that_cannot_be_built_leaves_the_full_policy(paper, monkeypatch):
    """Where the compact controller fails, the answer keeps the full policy and says why."""
    import jcco_jax.answers as answers
    sol = jcco_jax.solve(paper)
    whole = answers.solution_json(sol)["optimal"]

    def fail(*a, **k):
        raise jcco_jax.ProblemError("planted failure")

    monkeypatch.setattr(answers, "compact_controller", fail)
    opt = answers.solution_json(sol, full_policy=False)["optimal"]
    assert set(opt) == SPEC_OPTIMAL_KEYS | {"controller_unavailable"} and opt["policy"] == whole["policy"]
    assert opt["controller_unavailable"] == ("the state-space controller could not be built (planted failure); "
                                             "the full policy is given instead")


def test_full_policy_flag_is_refused_with_no_policy(capsys, paper_path):
    code, out, err = run(capsys, "solve", str(paper_path), "--json", "--full-policy", "--no-policy")
    assert code == 2 and out == ""
    assert err == "jcco: error: --full-policy: not with --no-policy (which skips the control strategy)\n"
    from jcco_jax.cli.translate import to_flags
    assert to_flags("full_policy=True gives it") == "--full-policy gives it"


def test_each_agents_controls_read_only_what_it_knows(platoon4):
    """The controller's meaning: agent i's rows of C read the common estimates E[.], its own
    innovations Y~_{i,t} and others' only once common; its rows of D another agent's Y_{j,h}
    only where that is common at h (shared at h)."""
    import re
    problem, texts = platoon4
    opt = json.loads(texts["default"])["optimal"]
    common = jcco_jax.solve(problem, progress=False).info.common_time(np.asarray(opt["bits"]))
    known = lambda i, j, t, h: j == i or (common[(j, t)] is not None and common[(j, t)] <= h)  # noqa: E731
    seen = 0
    for h, tm in enumerate(opt["controller"]["times"]):
        _, _, C, D = _step_matrices(opt["controller"], h)
        tol = 1e-12 * max(np.abs(C).max(initial=0), np.abs(D).max())
        for c, name in enumerate(tm["state"]):
            m = re.fullmatch(r"Y~_\{(\d+),(\d+)\}", name)
            assert m or name.startswith("E["), name
            for i in range(1, 5):
                if m and not known(i, int(m[1]), int(m[2]), h + 1):
                    assert abs(C[i - 1, c]) <= tol, (h + 1, i, name)
        for i in range(1, 5):
            for j in range(1, 5):
                if not known(i, j, h + 1, h + 1):
                    assert abs(D[i - 1, j - 1]) <= tol, (h + 1, i, j)
                    seen += 1
                elif i == j:
                    assert abs(D[i - 1, j - 1]) > tol, (h + 1, i)          # its own observation: used
    assert seen > 100                        # a one-step delay: Y_{j,h} not shared at h is private
# ------------------------------------------------------------------------ start-up, the JSON text, the cache's use

def test_importing_the_package_or_the_cli_loads_no_jax():
    """``import jcco_jax`` and the CLI's modules load no JAX (jcco starts its clock and says its
    first words before JAX is imported); each public name loads its module on first use, and
    importing the module ``jcco_jax.solve`` leaves ``jcco_jax.solve`` the function."""
    code = ("import sys, jcco_jax, jcco_jax.cli\n"
            "assert 'jax' not in sys.modules, 'jax imported'\n"
            "from jcco_jax.solve import choose_method\n"
            "assert callable(jcco_jax.solve) and jcco_jax.solve.__name__ == 'solve'\n"
            "assert all(hasattr(jcco_jax, n) for n in jcco_jax.__all__) and 'solve' in dir(jcco_jax)\n"
            "assert jcco_jax.schedule.schedule_costs\n"
            "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_dumps_indents_as_json_does_down_to_the_compact_depth(capsys, paper_path, monkeypatch):
    """The answers' JSON text: json.dumps(indent=1)'s lines above answers.COMPACT_DEPTH, each
    container that deep on one line (the policy's terms: a line each); the same JSON value;
    no NaN."""
    from jcco_jax import answers
    obj = {"a": [1, 2.5, "é", None, True], "b": {"c": {"d": {"e": {"f": [[1.0, 2.0]], "g": {}}}}}, "h": [],
           7: {"x": [[[[["deep"]]]]]}}
    text = answers.dumps(obj)
    assert json.loads(text) == json.loads(json.dumps(obj))
    assert '     "f": [[1.0, 2.0]],' in text.splitlines() and '     [["deep"]]' in text.splitlines()
    with monkeypatch.context() as m:
        m.setattr(answers, "COMPACT_DEPTH", 99)
        assert answers.dumps(obj) == json.dumps(obj, indent=1) + "\n"
    with pytest.raises(ValueError):
        answers.dumps({"a": {"b": [float("nan")]}})
    code, out, _ = run(capsys, "solve", str(paper_path), "--json")
    terms = [line.strip().rstrip(",") for line in out.splitlines() if line.lstrip().startswith('{"variable"')]
    ans = json.loads(out)
    assert code == 0 and len(terms) == sum(len(e["observation_form"]) + len(e["expanded_form"])
                                           for e in ans["optimal"]["policy"]) > 0
    assert all(set(json.loads(t)) == {"variable", "agent", "time", "gain"} for t in terms)


def test_verbose_counts_programs_and_the_persistent_cache_serves_a_second_run(paper_path, tmp_path):
    """As a user runs it twice (a new process each, XLA's defaults, a cache folder of its own):
    ``--verbose`` ends standard error with one line; the first run compiles every program
    (none read from the cache), the second reads every one of them from the cache."""
    env = {k: v for k, v in compile_settings.user_env().items() if not k.startswith("JAX_PERSISTENT_CACHE")
           and k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(JAX_PLATFORMS="cpu", XDG_CACHE_HOME=str(tmp_path / "xdg"))
    counts = []
    for _ in range(2):
        r = subprocess.run([sys.executable, "-m", "jcco_jax", "solve", str(paper_path), "--json", "--verbose"],
                           capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0 and json.loads(r.stdout)["optimal"]["bits"] == [1, 0, 0, 1], r.stderr
        last = r.stderr.splitlines()[-1]
        m = re.fullmatch(r"jcco: compiled (\d+) programs \((\d+) read from the persistent cache\), "
                         r"[0-9.]+ s compiling", last)
        assert m, last
        counts.append((int(m[1]), int(m[2])))
    (n1, hits1), (n2, hits2) = counts
    assert n1 > 5 and hits1 == 0 and n2 == n1 and hits2 == n2, counts
