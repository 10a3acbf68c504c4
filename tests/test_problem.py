import copy
import os
import stat
import json

import chex
import numpy as np
import pytest

import jcco_jax
from jcco_jax import ProblemError
from jcco_jax.problem import problem_from_dict, problem_to_dict, release_table


def test_load_paper_example(paper):
    P = paper.params
    assert (paper.horizon, paper.agents, paper.state_dim) == (2, 2, 1)
    for a in P:
        assert a.dtype == np.float64
    chex.assert_shape([P.A, P.B, P.E, P.Sigma_obs, P.Q1, P.Q2], [(2, 1, 1), (2, 1, 2), (2, 2, 1), (2, 2, 2), (3, 1, 1), (2, 2, 2)])
    assert paper.release == ((2, None), (2, None))
    assert paper.alpha == (0.2, 0.2)
    np.testing.assert_array_equal(P.B[1], [[0.85, 1.1]])
    np.testing.assert_array_equal(P.Sigma_obs[0], np.diag([1.0, 1.5]))


def test_roundtrip(paper, paper_dict):
    d = problem_to_dict(paper)
    assert d == paper_dict
    again = problem_from_dict(json.loads(json.dumps(d)))
    chex.assert_trees_all_equal(again.params, paper.params)


def test_release_tables():
    assert release_table("one_step_delay", 3, 2) == ((2, 3, None), (2, 3, None))
    assert release_table("one_direction_one_step_delay", 3, 2) == ((1, 2, 3), (2, 3, None))
    assert release_table("single_controller", 4, 2, 2) == ((1, 2, 3, 4), (3, 4, None, None))
    # turn-based, n = 3: agent 1 controls at 1, 4; agent 2 at 2, 5; agent 3 at 3, 6
    assert release_table("turn_based", 6, 3) == (
        (2, 5, 5, 5, None, None), (3, 3, 6, 6, 6, None), (4, 4, 4, None, None, None))


def _vector_problem_dict():
    return {
        "format": "jcco-problem/1", "horizon": 2, "agents": 2, "state_dim": 2,
        "obs_dims": [2, 1], "control_dims": [1, 2],
        "A": [[[1.0, 0.1], [0.0, 0.9]], [[1.1, 0.0], [0.2, 1.0]]],
        "B": [[[[1.0], [0.5]], [[0.2, 0.0], [1.0, 0.3]]], [[[0.5], [1.0]], [[1.0, 0.0], [0.0, 1.0]]]],
        "E": [[[[1.0, 0.0], [0.0, 1.0]], [[1.0, 1.0]]], [[[0.5, 0.2], [0.1, 1.0]], [[0.3, 1.0]]]],
        "Sigma_1": [[1.0, 0.2], [0.2, 2.0]],
        "Sigma_0": [[[0.5, 0.0], [0.0, 0.5]], [[1.0, 0.0], [0.0, 0.0]]],
        "Sigma_obs": [[[[1.0, 0.0], [0.0, 0.0]], [[0.7]]], [[[0.4, 0.1], [0.1, 0.3]], [[0.0]]]],
        "Q1": [[[1.0, 0.0], [0.0, 1.0]]] * 3,
        "Q2": [[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0.5]]] * 2,
        "baseline": {"release": [[2, None], [1, None]]},
        "communication": {"cost_per_element": [0.1, 0.3]},
    }


def test_vector_problem_time_varying_and_release_table():
    p = problem_from_dict(_vector_problem_dict())
    assert p.obs_dims == (2, 1) and p.control_dims == (1, 2)
    chex.assert_shape(p.params.B, (2, 2, 3))
    np.testing.assert_array_equal(p.params.E[1], [[0.5, 0.2], [0.1, 1.0], [0.3, 1.0]])
    assert p.alpha == (0.1, 0.3)
    assert problem_to_dict(p)["baseline"] == {"release": [[2, None], [1, None]]}


def _mut(d, path, value):
    d = copy.deepcopy(d)
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    if value is _DELETE:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return d


_DELETE = object()

# (mutation path, new value, the exact line): every one must be refused, indices 1-based
MALFORMED = [
    (("A",), _DELETE, "A: missing key"),
    (("extra",), 1, "extra: unknown key"),
    (("format",), "jcco-problem/2", "format: expected 'jcco-problem/1', got \"jcco-problem/2\""),
    (("horizon",), 0, "horizon: must be >= 1, got 0"),
    (("horizon",), 2.5, "horizon: expected an integer, got 2.5"),
    (("agents",), True, "agents: expected an integer, got true"),
    (("state_dim",), "1", "state_dim: expected an integer, got \"1\""),
    (("obs_dims",), [1], "obs_dims: expected 2 integers (one per agent), got 1"),
    (("control_dims",), [1, 0], "control_dims: dimensions must be >= 1, got 0"),
    (("A",), [[[1.0]]], "A: expected 2 matrices (one per time, 2) or one entry for every time, got 1"),
    (("A", 0), [[1.0, 2.0]], "A at time 1: expected a 1x1 matrix, row 1 has 2 entries"),
    (("A", 1), [1.0], "A at time 2: expected a 1x1 matrix (a list of rows), got [1.0]"),
    (("B", 0), [[[1.0]]], "B at time 1: expected 2 matrices (one per agent), got 1"),
    (("E", 1, 0), [[1.0], [2.0]], "E at time 2, agent 1: expected a 1x1 matrix, got 2 rows"),
    (("A", 0, 0, 0), "x", "A at time 1: entries must be numbers, got \"x\""),
    (("A", 0, 0, 0), None, "A at time 1: entries must be numbers, got null"),
    (("Sigma_1",), [[-1.0]], "Sigma_1: matrix is not positive semidefinite (smallest eigenvalue -1)"),
    (("Q2", 0), [[1.0, 0.5], [0.0, 1.0]], "Q2 at time 1: matrix is not symmetric"),
    (("Q2", 1), [[1.0, 2.0], [2.0, 1.0]], "Q2 at time 2: matrix is not positive semidefinite (smallest eigenvalue -1)"),
    (("Sigma_obs", 0, 1), [[-0.5]],
     "Sigma_obs at time 1, agent 2: matrix is not positive semidefinite (smallest eigenvalue -0.5)"),
    (("Sigma_0",), [[[1.0]]], "Sigma_0: expected 2 matrices (one per time, 2) or one entry for every time, got 1"),
    (("Q1",), [[[1.0]], [[1.0]]],
     "Q1: expected 3 matrices (one per time and a terminal one, 3) or one entry for every time, got 2"),
    (("B",), [[1.0, 0.9]], "B: expected one matrix per agent (a list of 2), or one such list per time; got a single "
                           "matrix (split the joint matrix per agent, or build the problem with jcco_jax.from_matrices)"),
    (("communication", "cost_per_element"), -0.1, "communication.cost_per_element: must be >= 0, got -0.1"),
    (("communication", "cost_per_element"), [0.1],
     "communication.cost_per_element: expected 2 numbers (one per agent), got 1"),
    (("communication",), {"price": 1}, "communication.cost_per_element: missing key"),
    (("communication",), {"cost_per_elment": 1}, "communication.cost_per_elment: unknown key (did you mean "
                                                  "'cost_per_element'?)"),
    (("baseline",), {"structure": "two_step_delay"},
     "baseline.structure: unknown structure 'two_step_delay'; did you mean 'one_step_delay'? (expected one of "
     "one_step_delay, one_direction_one_step_delay, single_controller, turn_based, or a release table)"),
    (("baseline",), {"structure": "sngle_controller", "delay": 2},
     "baseline.structure: unknown structure 'sngle_controller'; did you mean 'single_controller'? (expected one "
     "of one_step_delay, one_direction_one_step_delay, single_controller, turn_based, or a release table)"),
    (("baseline",), {"structure": "centralized"},
     "baseline.structure: unknown structure 'centralized' (expected one of one_step_delay, "
     "one_direction_one_step_delay, single_controller, turn_based, or a release table)"),
    (("baseline",), {"structur": "one_step_delay"},
     "baseline: expected a 'structure' or a 'release' key (did you mean 'structure'?)"),
    (("baseline",), "one_step_delay",
     "baseline: expected an object, e.g. {\"structure\": \"one_step_delay\"}, got \"one_step_delay\""),
    (("baseline",), {"structure": "single_controller"}, "baseline.delay: missing key (single_controller needs a delay d >= 2)"),
    (("baseline",), {"structure": "single_controller", "delay": 1}, "baseline.delay: must be >= 2, got 1"),
    (("baseline",), {"structure": "single_controller", "dealy": 2},
     "baseline.dealy: unknown key for structure 'single_controller' (did you mean 'delay'?)"),
    (("baseline",), {"release": [[2, None], [0, None]]},
     "baseline.release, agent 2, label time 1: release time 0 of Y_{2,1} is before its label time 1"),
    (("baseline",), {"release": [[2, 3], [2, None]]},
     "baseline.release, agent 1, label time 2: release time 3 of Y_{1,2} is after the horizon H=2 (use null)"),
    (("baseline",), {"release": [[2, None]]}, "baseline.release: expected 2 lists (one per agent), got 1"),
    (("baseline",), {"release": [[2, None], [2]]},
     "baseline.release, agent 2: expected 2 entries (one per label time, H), got 1"),
    (("baseline",), {"release": [[2, None], [2, "x"]]},
     "baseline.release, agent 2, label time 2: expected an integer time or null, got \"x\""),
    (("baseline",), {}, "baseline: expected a 'structure' or a 'release' key"),
    (("baseline",), {"structure": "one_step_delay", "delay": 2}, "baseline.delay: unknown key for structure 'one_step_delay'"),
    (("baseline",), {"structure": "single_controller", "delay": 2},
     "B at time 1, agent 2: must be zero for structure 'single_controller' (only agent 1 may control)"),
    (("baseline",), {"structure": "turn_based"},
     "B at time 1, agent 2: must be zero for structure 'turn_based' (only agent 1 controls at time 1)"),
    (("name",), 3, "name: expected a string, got 3"),
]


@pytest.mark.parametrize("path,value,message", MALFORMED, ids=[m[2][:40] for m in MALFORMED])
def test_malformed_problems_are_refused(paper_dict, path, value, message):
    with pytest.raises(ProblemError) as e:
        problem_from_dict(_mut(paper_dict, path, value))
    assert str(e.value) == message


def test_misspelt_keys_say_did_you_mean(paper_dict):
    """A misspelt key is named as unknown, with the key it resembles, before the key it
    leaves missing; an unknown key that resembles nothing is still reported after the
    missing ones (as before)."""
    d = dict(paper_dict)
    d["comunication"] = d.pop("communication")
    with pytest.raises(ProblemError) as e:
        problem_from_dict(d)
    assert str(e.value) == "comunication: unknown key (did you mean 'communication'?)"
    d = dict(paper_dict)
    d["sigma_obs"] = d.pop("Sigma_obs")
    with pytest.raises(ProblemError, match=r"^sigma_obs: unknown key \(did you mean 'Sigma_obs'\?\)$"):
        problem_from_dict(d)
    d = dict(paper_dict, nmae="x")                   # nothing missing: the closest of every key
    with pytest.raises(ProblemError, match=r"^nmae: unknown key \(did you mean 'name'\?\)$"):
        problem_from_dict(d)
    d = dict(paper_dict)
    del d["A"]
    d["zzz"] = 1
    with pytest.raises(ProblemError, match=r"^A: missing key$"):
        problem_from_dict(d)


def test_indices_in_messages_are_one_based(paper_dict):
    """Every time and agent a message names counts from 1, as the format does: the last time
    and the last agent are H and n (never H-1), and a matrix's first row is row 1."""
    d = _vector_problem_dict()                       # H = 2, n = 2, d_y = (2, 1)
    cases = [
        (("A", 1), [[1.0, 0.0]], "A at time 2: expected a 2x2 matrix, got 1 rows"),
        (("B", 1, 1), [[1.0, 0.0]], "B at time 2, agent 2: expected a 2x2 matrix, got 1 rows"),
        (("E", 1, 1), [[1.0]], "E at time 2, agent 2: expected a 1x2 matrix, row 1 has 1 entries"),
        (("Sigma_obs", 1, 1), [[-1.0]],
         "Sigma_obs at time 2, agent 2: matrix is not positive semidefinite (smallest eigenvalue -1)"),
        (("Sigma_0", 1), [[1.0, 2.0], [0.0, 1.0]], "Sigma_0 at time 2: matrix is not symmetric"),
        (("Q1", 2), [[1.0, 0.0], [0.0, -1.0]], "Q1 at time 3: matrix is not positive semidefinite (smallest eigenvalue -1)"),
        (("Q2", 1), [[1.0, 0, 0], [0, 1.0, 0], [0, 0]], "Q2 at time 2: expected a 3x3 matrix, row 3 has 2 entries"),
    ]
    for path, value, message in cases:
        with pytest.raises(ProblemError) as e:
            problem_from_dict(_mut(d, path, value))
        assert str(e.value) == message


def test_a_non_finite_number_names_the_file_and_its_key(tmp_path):
    """A NaN or Infinity in a file: the file, the literal and the key path of the first one."""
    p = jcco_jax.load_problem("examples/paper_example.json")
    d = problem_to_dict(p)
    d["A"][1] = [[float("nan")]]
    d["Q2"][0][0][0] = float("-inf")
    f = tmp_path / "p.json"
    f.write_text(json.dumps(d))
    with pytest.raises(ProblemError) as e:
        jcco_jax.load_problem(f)
    assert str(e.value) == (f"{f}: non-finite number NaN is not allowed in a problem file (at A[1][0][0]; "
                            "list indices from 0, as in the JSON)")
    d = problem_to_dict(p)
    d["baseline"] = {"structure": "one_step_delay", "delay": float("inf")}
    f.write_text(json.dumps(d))
    with pytest.raises(ProblemError) as e:
        jcco_jax.load_problem(f)
    assert str(e.value) == (f"{f}: non-finite number Infinity is not allowed in a problem file (at "
                            "baseline.delay; list indices from 0, as in the JSON)")
    f.write_text("NaN")
    with pytest.raises(ProblemError) as e:
        jcco_jax.load_problem(f)
    assert str(e.value).endswith("non-finite number NaN is not allowed in a problem file (at the top level; "
                                 "list indices from 0, as in the JSON)")
    f.write_text('{"horizon": NaN, ')                  # no JSON even with NaN: no key path, still the literal
    with pytest.raises(ProblemError) as e:
        jcco_jax.load_problem(f)
    assert str(e.value) == f"{f}: non-finite number NaN is not allowed in a problem file"


def test_malformed_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "jcco-problem/1",')
    with pytest.raises(ProblemError, match="invalid JSON at line 1"):
        jcco_jax.load_problem(bad)
    bad.write_text('{"horizon": NaN}')
    with pytest.raises(ProblemError, match="non-finite number NaN"):
        jcco_jax.load_problem(bad)
    with pytest.raises(ProblemError, match="cannot read the problem file"):
        jcco_jax.load_problem(tmp_path / "missing.json")
    bad.write_text("[1, 2]")
    with pytest.raises(ProblemError, match="expected a JSON object"):
        jcco_jax.load_problem(bad)


# ----------------------------------------------------------------------------- time-invariant shorthand


def _spelled_out(d):
    """The shorthand expanded by hand (independent of the parser): every time written out."""
    d = copy.deepcopy(d)
    H = d["horizon"]
    for key, count, depth in (("A", H, 2), ("Sigma_0", H, 2), ("Q1", H + 1, 2), ("Q2", H, 2),
                              ("B", H, 3), ("E", H, 3), ("Sigma_obs", H, 3)):
        v, k = d[key], 0
        x = v
        while isinstance(x, list):
            x, k = x[0], k + 1
        if k == depth:
            d[key] = [copy.deepcopy(v) for _ in range(count)]
    return d


def test_shorthand_means_every_time(paper_dict):
    """One entry where a per-time list is expected stands for every time (Q1: h = 1..H+1),
    key by key and mixed with spelled-out keys; the problem is the spelled-out one, bit for bit."""
    d = _vector_problem_dict()
    short = dict(d, A=d["A"][0], B=d["B"][1], Sigma_obs=d["Sigma_obs"][0], Q1=d["Q1"][0], Q2=d["Q2"][0])
    full = _spelled_out(short)
    assert full["A"] == [d["A"][0]] * 2 and full["B"] == [d["B"][1]] * 2 and len(full["Q1"]) == 3
    a, b = problem_from_dict(short), problem_from_dict(full)
    chex.assert_trees_all_equal(a.params, b.params)
    assert a._replace(params=None) == b._replace(params=None)
    np.testing.assert_array_equal(a.params.A[1], d["A"][0])             # time 2 is time 1's matrix
    np.testing.assert_array_equal(a.params.Q1[2], d["Q1"][0])           # and so is the terminal cost
    # the paper's example: only its Q2 repeats; writing it once changes nothing
    p = problem_from_dict(dict(paper_dict, Q2=paper_dict["Q2"][0]))
    chex.assert_trees_all_equal(p.params, problem_from_dict(paper_dict).params)


def test_shorthand_messages_say_every_time(paper_dict):
    for key, value, message in [
        ("A", [[1.0, 2.0]], "A (every time): expected a 1x1 matrix, row 1 has 2 entries"),
        ("B", [[[1.0]]], "B (every time): expected 2 matrices (one per agent), got 1"),
        ("Sigma_obs", [[[1.0]], [[-1.0]]],
         "Sigma_obs (every time), agent 2: matrix is not positive semidefinite (smallest eigenvalue -1)"),
        ("Q1", [[-1.0]], "Q1 (every time): matrix is not positive semidefinite (smallest eigenvalue -1)"),
        ("Q2", [[1.0, 0.5], [0.0, 1.0]], "Q2 (every time): matrix is not symmetric"),
        ("A", 1.25, "A: expected a list of 2 matrices (one per time) or one entry for every time, got 1.25"),
    ]:
        with pytest.raises(ProblemError) as e:
            problem_from_dict(dict(paper_dict, **{key: value}))
        assert str(e.value) == message


def test_compact_round_trip(rng):
    """problem_to_dict(compact=True) writes one entry exactly for the keys that never change
    over time, and reads back to the same problem bit for bit; the default output is the
    spelled-out form (unchanged)."""
    d = _vector_problem_dict()
    d = dict(d, A=[d["A"][0]] * 2, Sigma_obs=[d["Sigma_obs"][1]] * 2, Q2=[d["Q2"][0]] * 2)
    d["Sigma_0"] = [[[0.5, 0.1], [0.1, 0.4 + 1e-15 * k]] for k in range(2)]   # differs in the last digit
    p = problem_from_dict(d)
    c = problem_to_dict(p, compact=True)
    assert c["A"] == d["A"][0] and c["Sigma_obs"] == d["Sigma_obs"][0] and c["Q2"] == d["Q2"][0]
    assert c["Q1"] == d["Q1"][0]                                          # all three equal
    assert c["B"] == d["B"] and c["E"] == d["E"] and c["Sigma_0"] == d["Sigma_0"]
    back = problem_from_dict(json.loads(json.dumps(c)))
    chex.assert_trees_all_equal(back.params, p.params)
    assert back._replace(params=None) == p._replace(params=None)
    full = problem_to_dict(p)
    assert full == problem_to_dict(back) and len(full["A"]) == 2 and len(full["Q1"]) == 3


def test_save_problem_writes_the_shorthand_atomically(paper, tmp_path):
    path = tmp_path / "p.json"
    old = os.umask(0o022)
    try:
        jcco_jax.save_problem(paper, path)
    finally:
        os.umask(old)
    assert [f.name for f in tmp_path.iterdir()] == ["p.json"]             # no temporary left behind
    assert stat.S_IMODE(path.stat().st_mode) == 0o644                     # as open() would make it
    d = json.loads(path.read_text())
    assert d["Q2"] == [[1.0, 0.0], [0.0, 1.0]] and len(d["A"]) == 2       # Q2 repeats, A does not
    chex.assert_trees_all_equal(jcco_jax.load_problem(path).params, paper.params)
    jcco_jax.save_problem(paper, path, compact=False)
    assert json.loads(path.read_text()) == problem_to_dict(paper)
    with pytest.raises(ProblemError, match=r"^save_problem: expected a Problem, got dict$"):
        jcco_jax.save_problem({}, path)
    with pytest.raises(ProblemError, match=r"cannot write the problem file"):
        jcco_jax.save_problem(paper, tmp_path / "no" / "such" / "dir.json")


def test_inputs_that_used_to_end_in_a_traceback_get_one_line(paper, tmp_path):
    """An integer too large for a float (a matrix entry, a price), a file that is not UTF-8,
    a horizon whose one-entry-for-every-time shorthand would not fit in memory, and a
    symmetric matrix near the largest float: one ProblemError line naming the key, never a
    Python error or an inf."""
    d = problem_to_dict(paper)
    big = copy.deepcopy(d)
    big["Sigma_1"] = [[10 ** 400]]
    with pytest.raises(ProblemError, match=r"^Sigma_1: entries must be finite, got 1000"):
        problem_from_dict(big)
    big = copy.deepcopy(d)
    big["communication"]["cost_per_element"] = 10 ** 400
    with pytest.raises(ProblemError, match=r"^communication.cost_per_element: expected a finite number"):
        problem_from_dict(big)
    path = tmp_path / "latin1.json"
    path.write_bytes(b"\xff\xfe{}")
    with pytest.raises(ProblemError, match=r"latin1.json: not UTF-8 text"):
        jcco_jax.load_problem(str(path))
    long = copy.deepcopy(d)
    long["horizon"] = 10 ** 9
    for k in ("A", "B", "E", "Sigma_0", "Sigma_obs", "Q1", "Q2"):
        long[k] = long[k][0]
    long["baseline"] = {"structure": "one_step_delay"}
    with pytest.raises(ProblemError, match=r"^the problem's matrices \(H = 1000000000, .*reduce the horizon"):
        problem_from_dict(long)
    near = copy.deepcopy(d)
    near["Q2"] = [[[1e308, 0.0], [0.0, 1e308]]] * 2
    p = problem_from_dict(near)
    assert np.all(np.isfinite(p.params.Q2)) and p.params.Q2.max() == 1e308
