import copy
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

# (mutation path, new value, expected message fragment): every one must be refused
MALFORMED = [
    (("A",), _DELETE, "A: missing key"),
    (("extra",), 1, "extra: unknown key"),
    (("format",), "jcco-problem/2", "format: expected"),
    (("horizon",), 0, "horizon: must be >= 1"),
    (("horizon",), 2.5, "horizon: expected an integer"),
    (("agents",), True, "agents: expected an integer"),
    (("state_dim",), "1", "state_dim: expected an integer"),
    (("obs_dims",), [1], "obs_dims: expected 2"),
    (("control_dims",), [1, 0], "control_dims: dimensions must be >= 1"),
    (("A",), [[[1.0]]], "A: expected 2 matrices"),
    (("A", 0), [[1.0, 2.0]], "A[0]: expected a 1x1 matrix, row 0 has 2 entries"),
    (("A", 1), [1.0], "A[1]: expected a 1x1 matrix"),
    (("B", 0), [[[1.0]]], "B[0]: expected 2 matrices"),
    (("E", 1, 0), [[1.0], [2.0]], "E[1][0]: expected a 1x1 matrix, got 2 rows"),
    (("A", 0, 0, 0), "x", "A[0]: entries must be numbers"),
    (("A", 0, 0, 0), None, "A[0]: entries must be numbers"),
    (("Sigma_1",), [[-1.0]], "Sigma_1: matrix is not positive semidefinite"),
    (("Q2", 0), [[1.0, 0.5], [0.0, 1.0]], "Q2[0]: matrix is not symmetric"),
    (("Q2", 1), [[1.0, 2.0], [2.0, 1.0]], "Q2[1]: matrix is not positive semidefinite"),
    (("Sigma_obs", 0, 1), [[-0.5]], "Sigma_obs[0][1]: matrix is not positive semidefinite"),
    (("Sigma_0",), [[[1.0]]], "Sigma_0: expected 2 matrices"),
    (("Q1",), [[[1.0]], [[1.0]]], "Q1: expected 3 matrices"),
    (("communication", "cost_per_element"), -0.1, "communication.cost_per_element: must be >= 0"),
    (("communication", "cost_per_element"), [0.1], "communication.cost_per_element: expected 2 numbers"),
    (("communication",), {"price": 1}, "communication.cost_per_element: missing key"),
    (("baseline",), {"structure": "two_step_delay"}, "baseline.structure: unknown structure 'two_step_delay'"),
    (("baseline",), {"structure": "single_controller"}, "baseline.delay: missing key"),
    (("baseline",), {"structure": "single_controller", "delay": 1}, "baseline.delay: must be >= 2"),
    (("baseline",), {"release": [[2, None], [0, None]]}, "baseline.release[1][0]: release time 0 of Y_{2,1} is before"),
    (("baseline",), {"release": [[2, 3], [2, None]]}, "baseline.release[0][1]: release time 3 of Y_{1,2} is after the horizon"),
    (("baseline",), {"release": [[2, None]]}, "baseline.release: expected 2 lists"),
    (("baseline",), {"release": [[2, None], [2, "x"]]}, "baseline.release[1][1]: expected an integer time or null"),
    (("baseline",), {}, "baseline: expected a 'structure' or a 'release' key"),
    (("baseline",), {"structure": "one_step_delay", "delay": 2}, "baseline.delay: unknown key"),
    (("baseline",), {"structure": "single_controller", "delay": 2}, "B[0][1]: must be zero for structure 'single_controller'"),
    (("baseline",), {"structure": "turn_based"}, "B[0][1]: must be zero for structure 'turn_based'"),
    (("name",), 3, "name: expected a string"),
]


@pytest.mark.parametrize("path,value,message", MALFORMED, ids=[m[2][:40] for m in MALFORMED])
def test_malformed_problems_are_refused(paper_dict, path, value, message):
    with pytest.raises(ProblemError) as e:
        problem_from_dict(_mut(paper_dict, path, value))
    text = str(e.value)
    assert message in text
    assert "\n" not in text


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
