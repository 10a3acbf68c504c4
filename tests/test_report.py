"""`jcco solve`'s readable report, through the command as a user calls it.

Oracles: the `--json` answer of the same run (its sharing options, bits, costs and gains,
whose values are checked elsewhere against the paper and the NumPy reference) and the
problem file's release table, read here without library code; the paper example's printed
values (c~_0 = 45.947, J = 46.347, Section VI-A).
"""

import json

import pytest

import jcco_jax
from jcco_jax.cli import main
from jcco_jax.experiment import random_instance
from jcco_jax.problem import problem_to_dict

WIDTH = 120


def run(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def three_agents(tmp_path_factory):
    """3 agents, H = 20, single controller (delay 2), alpha = 0.1: a mixed optimal schedule."""
    path = tmp_path_factory.mktemp("report") / "sc3.json"
    path.write_text(json.dumps(problem_to_dict(random_instance(1, "single_controller", n=3, H=20, alpha=0.1))))
    return path


def _expected_grid(problem_file, answer):
    """Cell characters of the report's grid from the file's release table and the answer's
    bits: '-' common at once (R(i,t) = t), 'x' shared at t, a digit: shared that many steps
    after t, '.' not shared."""
    d = json.loads(problem_file.read_text())
    n, H = d["agents"], d["horizon"]
    base = d["baseline"]
    delay = {"one_step_delay": [1] * n, "single_controller": [0] + [base.get("delay")] * (n - 1)}[base["structure"]]
    grid = [["-" if delay[i] == 0 else "." for t in range(H)] for i in range(n)]   # the spec's named baselines
    for b, o in zip(answer["optimal"]["bits"], answer["sharing_options"]):
        if b:
            d_ = o["share_time"] - o["label_time"]
            grid[o["agent"] - 1][o["label_time"] - 1] = "x" if d_ == 0 else str(d_)
    return grid


def _report_grid(out, n):
    """The grid rows of a report: {agent: [cells]} (blocks joined)."""
    rows = {i: [] for i in range(1, n + 1)}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) > 2 and parts[0] == "agent" and parts[1].isdigit() and line.startswith("  agent"):
            rows[int(parts[1])] += parts[2:]
    return [rows[i] for i in range(1, n + 1)]


def test_default_report_of_3_agents_h20_is_narrow_with_the_grid(capsys, three_agents):
    code, out, err = run(capsys, "solve", three_agents)
    assert code == 0 and err == ""
    lines = out.splitlines()
    assert max(len(s) for s in lines) <= WIDTH, max(lines, key=len)
    assert len(out) < 4000 and len(lines) < 45
    assert not any("U_{" in s for s in lines), "the policy tables only with --policy"
    code, js, _ = run(capsys, "solve", three_agents, "--json")
    ans = json.loads(js)
    assert 0 < sum(ans["optimal"]["bits"]) < len(ans["optimal"]["bits"]), "the case must be a mixed schedule"
    assert _report_grid(out, 3) == _expected_grid(three_agents, ans)
    opt = ans["optimal"]
    assert f"  optimal total J  {opt['total_cost']:14.6f}  = control c~_0 {opt['control_cost']:.6f} + communication " \
           f"{opt['communication_cost']:.6f} ({sum(opt['bits'])} elements)" in lines
    assert f"  lower bound      {ans['bound']['lower']:14.6f}  (proven optimal)" in lines
    assert f"  no sharing       {ans['no_sharing']['total_cost']:14.6f}  (control only)" in lines
    save = ans["no_sharing"]["total_cost"] - opt["total_cost"]
    assert f"  the optimal schedule saves {save:.6f} ({save / ans['no_sharing']['total_cost']:.2%}) against no " \
           "sharing" in lines
    # every shared observation listed once, as "Y_{i,t} at h"
    shares = " ".join(s.strip() for s in lines if s.startswith("    Y_{"))
    assert shares == ", ".join(f"Y_{{{o['agent']},{o['label_time']}}} at {o['share_time']}" for o in opt["shares"])
    assert "control strategy: expanded and observation forms computed; --policy prints the gains" in out


def test_policy_report_is_narrow_and_says_what_it_leaves_out(capsys, three_agents):
    code, out, _ = run(capsys, "solve", three_agents, "--policy", "--policy-recursion")
    assert code == 0
    lines = out.splitlines()
    assert max(len(s) for s in lines) <= WIDTH, max(lines, key=len)
    # a policy over the default's size (about 600 kB): its every gain with --full-policy
    code, js, _ = run(capsys, "solve", three_agents, "--json", "--policy-recursion", "--full-policy")
    ans = json.loads(js)
    small = sum(all(abs(g) < 5e-4 for row in t["gain"] for g in row)
                for e in ans["optimal"]["policy"] for t in e["expanded_form"] + e["observation_form"])
    assert small > 0
    assert f"  ({small} terms with every gain entry below 0.0005 in magnitude left out; --json --full-policy gives " \
           "every gain)" in lines
    # the recursive form: one line per agent and time, its numbers the answer's gains
    last = ans["policy_recursion"]["times"][-1]
    c = last["controls"][0]
    gains = " ".join(f"{x:+.3f}" for x in c["common_gain"][0])
    priv = " ".join(f"{q['gain'][0][0]:+.3f} Y~_{{{q['agent']},{q['time']}}}" for q in c["private"])
    assert f"  U_{{1,20}} = [{gains}] Theta_h" + (f" {priv}" if priv else "") in lines


def test_paper_report_lines(capsys, paper_path):
    code, out, _ = run(capsys, "solve", paper_path)
    assert code == 0
    lines = out.splitlines()
    for want in ["  2 agents, horizon H = 2, d_x = 1, d_y = 1 per agent, d_u = 1 per agent",
                 "  baseline one_step_delay; price alpha = 0.2 per shared element",
                 "  optimal total J       46.347440  = control c~_0 45.947440 + communication 0.400000 (2 elements)",
                 "  lower bound           46.347440  (proven optimal)",
                 "  no sharing            46.410349  (control only)",
                 "  the optimal schedule saves 0.062909 (0.14%) against no sharing",
                 "  time      1  2",
                 "  agent 1   x  .",
                 "  agent 2   .  x",
                 "    Y_{1,1} at 1, Y_{2,2} at 2",
                 "  bits: 1001"]:
        assert want in lines, want
    assert not any(s.startswith("  U_{") for s in lines)


def test_policy_recursion_changes_the_report(capsys, paper_path):
    outs = {}
    for args in ((), ("--policy-recursion",), ("--policy",), ("--policy", "--policy-recursion")):
        code, out, _ = run(capsys, "solve", paper_path, *args)
        assert code == 0
        outs[args] = out
    assert "expanded and observation forms and recursive form computed" in outs[("--policy-recursion",)]
    assert "  U_{2,2} = -0.079 Y_{1,1} -0.038 Y_{2,1} -0.123 U_{1,1} -0.110 U_{2,1} -0.410 Y_{2,2}" \
        in outs[("--policy",)].splitlines()
    assert "recursive form" not in outs[("--policy",)]
    rec = outs[("--policy", "--policy-recursion")].splitlines()
    assert "  h = 2: Z_h = [X; Y_{1,2}; Y_{2,2}]" in rec
    # U_{1,2}'s private gain on its own Y_{1,2} (private at 2: Y_{2,2} is the one shared)
    assert any(s.startswith("  U_{1,2} = [") and s.endswith("Theta_h -0.196 Y~_{1,2}") for s in rec)


def test_json_is_the_same_whatever_the_report_flags(capsys, paper_path):
    code, a, _ = run(capsys, "solve", paper_path, "--json")
    code, b, _ = run(capsys, "solve", paper_path, "--json", "--policy")
    assert a == b
    assert set(json.loads(a)) == {"format", "sharing_options", "optimal", "no_sharing", "full_sharing", "bound",
                                  "method", "schedules_evaluated"}


# ----------------------------------------------------------------------------- the README (item 12)

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _python_blocks(text):
    import re
    return [b for b in re.findall(r"```python\n(.*?)```", text, flags=re.S)]


def test_readme_is_short_and_its_own_system_snippets_are_the_tested_example():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.encode()) <= 8192
    example = (ROOT / "examples" / "own_system.py").read_text()
    blocks = [b.split("\n", 1)[1].strip() + "\n" for b in example.split("# --- ")[1:]]   # run by test_construct
    assert _python_blocks(readme) == blocks
    assert "pip install . && jcco solve examples/paper_example.json\n" \
        "pip install '.[test]' -c constraints-test.txt && python -m pytest" in readme
    # the README's test command is the one CI runs (.ci/run installs with the same constraints)
    ci = (ROOT / ".ci" / "run").read_text()
    assert "pip install --quiet '.[test]' -c constraints-test.txt" in ci and "python -m pytest" in ci
    for extra in ("'.[plot]'", "'.[control]'", "'.[test]'"):
        assert extra in readme, extra


def test_docs_cite_no_path_outside_the_repository_and_links_resolve():
    import re
    pages = ["README.md"] + sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md"))
    assert "docs/README.md" in pages and "docs/testing.md" in pages
    for page in pages:
        text = (ROOT / page).read_text()
        assert "../shared" not in text and "kappa" not in text, page
        assert not re.search(r"\bissue \d", text, flags=re.I), f"{page}: names an issue number, not the thing"
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
            if not target.startswith("http"):
                assert (ROOT / page).parent.joinpath(target).exists(), f"{page}: {target}"
    assert "You and K. Zhang, *Joint Communication-Control Strategy Optimization with" in \
        " ".join((ROOT / "README.md").read_text().split("\n"))


def test_docs_index_lists_every_document():
    """docs/README.md, the newcomer's index, links every document of docs/, and the README links it."""
    import re
    index = (ROOT / "docs" / "README.md").read_text()
    linked = set(re.findall(r"\]\(([^)#/]+\.md)(?:#[^)]*)?\)", index))
    pages = {p.name for p in (ROOT / "docs").glob("*.md")} - {"README.md"}
    assert pages <= linked, sorted(pages - linked)
    assert "](docs/README.md)" in (ROOT / "README.md").read_text()


def test_counts_are_readable_at_any_size():
    """Schedule counts: digits grouped below 10^15, else 4 significant digits (against
    Python's float formatting where a float holds the count), with 2^k for powers of two."""
    from jcco_jax.answers import _count_text
    assert _count_text(3) == "3" and _count_text(1234) == "1,234"
    assert _count_text(2 ** 40) == f"{2 ** 40:,} (2^40)"
    for n in (10 ** 15, 2 ** 1000, 99_995 * 10 ** 20, 123_456_789 * 10 ** 30 + 1, 3 ** 500):
        want = f"{float(n):.3e}"
        assert _count_text(n).split(" ")[0] == want, n
    assert _count_text(2 ** 1000).endswith("(2^1000)")
    assert _count_text(2 ** 3000) == "1.230e+903 (2^3000)"            # past a float's range


def test_the_library_report_points_to_api_calls_and_jcco_to_flags(capsys, paper_path):
    """solution_report's pointers to more output are its caller's words (answers.Hints): the
    library's calls by default, the flags from `jcco solve`."""
    import jcco_jax
    from jcco_jax.answers import Hints, solution_report
    p = jcco_jax.load_problem(paper_path)
    text = solution_report(jcco_jax.solve(p))
    assert ("control strategy: expanded and observation forms computed; solution_report(policy=True) prints the "
            "gains, solution_json() gives every gain") in text.splitlines()
    assert "--" not in text
    bare = jcco_jax.solve(p, policy=False)
    assert solution_report(bare).splitlines()[-1] == "control strategy: not computed (solve(policy=False))"
    assert solution_report(bare, hints=Hints(no_policy="--no-policy")).endswith("not computed (--no-policy)")
    code, out, _ = run(capsys, "solve", paper_path, "--no-policy")
    assert code == 0 and out.splitlines()[-1] == "control strategy: not computed (--no-policy)"


def test_an_answer_not_proven_says_best_found_everywhere(paper):
    """A solution whose bound does not meet its cost (the certificate rule, on the printed
    numbers) is never called optimal: the costs say "best found" with the certified gap
    (1 % here, by construction), the schedule is "best schedule found (NOT proven
    optimal)", and the count is of schedules priced, not covered."""
    from jcco_jax.answers import solution_report
    sol = jcco_jax.solve(paper)
    lines = solution_report(sol).splitlines()
    assert any(s.startswith("  optimal total J") for s in lines) and "optimal schedule: 2 of 4 observations shared " \
        "(agent x label time t of Y_{i,t})" in lines
    cut = sol._replace(search=sol.search._replace(lower_bound=0.99 * sol.total_cost, proven_optimal=False))
    text = solution_report(cut)
    lines = text.splitlines()
    assert "optimal" not in text.replace("NOT proven optimal", "").replace("optimal control strategy", "") \
        .replace("the optimal.bits", ""), text
    assert any(s.startswith("  best found J") and s.endswith("(2 elements)") for s in lines), lines
    assert any("(NOT proven optimal: best found; certified gap 1.000%)" in s for s in lines), lines
    assert any(s.startswith("best schedule found (NOT proven optimal): 2 of 4") for s in lines), lines
    assert any("schedules priced exactly:" in s for s in lines) and not any("covered" in s for s in lines)


def test_a_frontier_piece_not_proven_gives_its_gap(paper):
    """The text frontier of a bounded run gives each unproven piece's certified gap (the
    JSON's, from the same rule), and the header tells an incomplete but fully proven list
    from one with unproven rows."""
    from jcco_jax.answers import frontier_json, frontier_report
    info = jcco_jax.compile_structure(paper)
    fr = jcco_jax.frontier(paper, method="decomposition")
    piece = fr.envelope[0]
    at = piece.control_cost + piece.lambda_eval * piece.communication_cost
    cut = fr._replace(exact=False, envelope=[piece._replace(lower=0.98 * at, proven_optimal=False)] + fr.envelope[1:])
    text = frontier_report(info, cut, "p")
    assert "(NOT proven: best found; certified gap 2.000%)" in text, text
    assert frontier_json(info, cut)["envelope"][0]["bound"]["gap"] == pytest.approx(0.02, rel=1e-12)
    assert "NOT all proven" in text
    complete = fr._replace(exact=False, points_complete=False)
    head = frontier_report(info, complete, "p").splitlines()[1]
    assert "every listed point and piece proven, the points not complete" in head, head
    assert "bounded searches" not in head                  # the exact frontier ran none
