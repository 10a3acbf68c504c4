"""The `jcco` command line and the spec's `jcco solve --json` contract."""

import json
import os
import subprocess
import sys

import pytest

from jcco_jax.cli import main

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
    assert "share Y_{1,1} at time 1" in out and "share Y_{2,2} at time 2" in out
    assert "45.947440" in out and "46.347440" in out
    assert "U_{2,2} = -0.079 Y_{1,1} -0.038 Y_{2,1} -0.123 U_{1,1} -0.110 U_{2,1} -0.410 Y_{2,2}" in out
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
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-m", "jcco_jax", "solve", str(paper_path), "--json"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["optimal"]["bits"] == [1, 0, 0, 1]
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
