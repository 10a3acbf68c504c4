"""Property-based fuzzing of the problem file: every mutated file is either solved with
finite costs or refused with the library's own error, never another exception."""

import copy
import math

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import jcco_jax
from jcco_jax import ProblemError, problem_from_dict

_VALUES = st.one_of(
    st.integers(-3, 8),
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, -1.0, 1e-300, 1e-8, 1e8, 1e300, 2, 3]),
    st.none(), st.booleans(), st.text(max_size=3),
    st.lists(st.floats(-2, 2), max_size=3),
    st.just({}), st.just([[1.0]]), st.just([[[1.0]]]),
    st.sampled_from(["one_step_delay", "turn_based", "single_controller", "one_direction_one_step_delay"]),
)
_OPS = st.sampled_from(["replace", "replace", "replace", "scale", "scale", "delete", "duplicate"])


def _apply(d, path_choices, op, value, factor):
    """Walk to a random node using ``path_choices`` and mutate it in place."""
    parent, key, node = None, None, d
    for c in path_choices:
        if isinstance(node, dict) and node:
            k = sorted(node)[c % len(node)]
        elif isinstance(node, list) and node:
            k = c % len(node)
        else:
            break
        parent, key, node = node, k, node[k]
    while op == "scale" and isinstance(node, (list, dict)) and node:   # scale a number, deep down
        k = 0 if isinstance(node, list) else sorted(node)[0]
        parent, key, node = node, k, node[k]
    if parent is None:
        return
    if op == "replace":
        parent[key] = copy.deepcopy(value)
    elif op == "scale":
        if isinstance(node, (int, float)) and not isinstance(node, bool):
            parent[key] = node * factor
        elif isinstance(node, list):
            parent[key] = _scale(node, factor)
    elif op == "delete":
        del parent[key]
    elif op == "duplicate" and isinstance(parent, list):
        parent.insert(key, copy.deepcopy(node))


def _scale(x, f):
    if isinstance(x, list):
        return [_scale(v, f) for v in x]
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return x * f
    return x


@settings(max_examples=500, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(mutations=st.lists(st.tuples(st.lists(st.integers(0, 50), min_size=1, max_size=6), _OPS, _VALUES,
                                    st.sampled_from([-1.0, 0.0, 1e-12, 1e-6, 1e6, 1e12, 1e200])),
                          min_size=1, max_size=3))
def test_mutated_problems_solve_or_fail_cleanly(paper_dict, mutations):
    d = copy.deepcopy(paper_dict)
    for path, op, value, factor in mutations:
        _apply(d, path, op, value, factor)
    try:
        problem = problem_from_dict(d)
        sol = jcco_jax.solve(problem)
    except ProblemError as e:
        msg = str(e)
        assert msg and "\n" not in msg
        event("refused: " + msg.split(":")[0].split("[")[0])
        return
    event("solved")
    for v in (sol.control_cost, sol.total_cost, sol.communication_cost, sol.search.no_sharing_control):
        assert math.isfinite(v)
    assert sol.total_cost <= sol.search.no_sharing_control * (1 + 1e-12) + 1e-12
    assert np.all(np.isfinite(sol.policy.G_obs))
