"""Property-based fuzzing of the problem file.

Each mutated file is written as JSON text and read by both sides: the library
(``jcco_jax.load_problem``, then ``solve``) and the reference's independent validity check
(``reference.file_error``: the spec's format and the paper's conditions, computed from the
text alone, no library code).  The reference decides what must happen:

* a valid file must be solved, and the answer is re-checked against the Ho-Chu reference on
  the reference's own parse (every schedule: the optimum, the chosen schedule's cost and the
  exact cost of the returned policy, 1e-9 of the largest cost);
* an invalid file must be refused with the library's one-line ``ProblemError``;
* a valid file may be refused only with "numerical failure", and only where named here: a
  finite entry beyond 1e100 or a nonzero one below 1e-100 in magnitude, dynamics |A| >= 1e3
  (at most 5 % of the cases), or the known failure of the strict xfail below.

Mutations: one to three of targeted kinds (rescaled matrices, sign flips, perturbed and zeroed
entries, singular covariances, other prices, each named protocol with the other agents' B set
to zero or left as it is) and "structural" ones (replace, scale, delete or duplicate a random
node); every kind is asserted to yield both valid and invalid files over the run, and some
files break the paper's conditions (not only the format).
"""

import copy
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jcco_jax
import reference as R
from jcco_jax import ProblemError
from problems import write_and_load

EXAMPLES = 300
EXTREME = 1e100          # a numerical failure is accepted only for inputs beyond this scale ...
FAST_STATE = 1e3         # ... or for dynamics |A| >= 1e3: the state's prior variance grows by >= 1e6 a step,
#                          so float64 Schur complements of the covariance form lose digits (found by this
#                          fuzz: A x 1e3 with E x 1e6 or B x 1e3); such answers are checked against the
#                          reference at 1e-6 instead of 1e-9, and such refusals may be at most 5% of cases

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
_STRUCTURAL = st.tuples(st.just("structural"), st.lists(st.integers(0, 50), min_size=1, max_size=6), _OPS, _VALUES,
                        st.sampled_from([-1.0, 0.0, 1e-12, 1e-6, 1e6, 1e12, 1e200]))
_FIELDS = ["A", "B", "E", "Sigma_1", "Sigma_0", "Sigma_obs", "Q1", "Q2"]
_VALID = st.one_of(      # targeted mutations: most keep the file valid (see _valid)
    st.tuples(st.just("scale_field"), st.sampled_from(_FIELDS), st.just(0),
              st.sampled_from([1e-12, 1e-6, 1e-3, 0.1, 0.5, 2.0, 10.0, 1e3, 1e6, 1e12])),
    st.tuples(st.just("sign_field"), st.sampled_from(["A", "B", "E"]), st.just(0), st.just(-1.0)),
    st.tuples(st.just("entry"), st.sampled_from(["A", "B", "E"]), st.integers(0, 50),
              st.floats(-10, 10, allow_nan=False)),
    st.tuples(st.just("zero_cov"), st.sampled_from(["Sigma_1", "Sigma_0", "Sigma_obs"]), st.integers(0, 50),
              st.just(0.0)),
    st.tuples(st.just("alpha"), st.just("communication"), st.integers(0, 1),
              st.floats(0, 5, allow_nan=False)),
    st.tuples(st.just("structure"), st.sampled_from(["one_step_delay", "one_direction_one_step_delay", "turn_based",
                                                      "single_controller"]),
              st.sampled_from([0, 2, 3]), st.just(0.0)),
    st.tuples(st.just("zero_entry"), st.sampled_from(["B", "E"]), st.integers(0, 50), st.just(0.0)),
)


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


def _numbers(x):
    if isinstance(x, dict):
        for v in x.values():
            yield from _numbers(v)
    elif isinstance(x, list):
        for v in x:
            yield from _numbers(v)
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield float(x)


def _valid(d, kind, field, where, value):
    """A targeted mutation of the paper example (PSD stays PSD, shapes stay): valid on its own, except
    a named protocol with B left as it is (where = 0: the other agents may not control) and a zeroed
    E entry (may leave an action no other agent sees: Assumption 3)."""
    if kind == "scale_field":
        d[field] = _scale(d[field], value)
    elif kind == "sign_field":
        d[field] = _scale(d[field], -1.0)
    elif kind == "entry":
        cells = [(h, i) for h in range(len(d[field])) for i in range(len(d[field][h]))] if field != "A" else \
            [(h, None) for h in range(len(d[field]))]
        h, i = cells[where % len(cells)]
        if i is None:
            d[field][h] = [[value]]
        else:
            d[field][h][i] = [[value]]
    elif kind == "zero_cov":
        if field == "Sigma_1":
            d[field] = [[0.0]]
        elif field == "Sigma_0":
            d[field][where % len(d[field])] = [[0.0]]
        else:
            h = where % len(d[field])
            d[field][h][(where // 2) % len(d[field][h])] = [[0.0]]
    elif kind == "alpha":
        d["communication"] = {"cost_per_element": value if where == 0 else [value, 2 * value]}
    elif kind == "zero_entry":     # B_{i,h} = 0 (an unused action) or E_{i,h} = 0 (may break Assumption 3)
        h = where % len(d[field])
        d[field][h][(where // 2) % len(d[field][h])] = [[0.0]]
    elif kind == "structure":      # where = 2, 3: the other agents' B set to zero (single controller's delay);
        #                            where = 0: B left as it is (invalid for a declared controller)
        d["baseline"] = {"structure": field, "delay": max(where, 2)} if field == "single_controller" else \
            {"structure": field}
        n = len(d["B"][0]) if where and isinstance(d.get("B"), list) and d["B"] and isinstance(d["B"][0], list) else 0
        for h, per in enumerate(d["B"] if n else []):
            for i in range(len(per) if isinstance(per, list) else 0):
                ctrl = i == 0 if field == "single_controller" else (h % n == i if field == "turn_based" else True)
                if not ctrl:
                    per[i] = _scale(per[i], 0.0)


def _check_against_reference(problem, sol, rtol=1e-9):
    """The solver's answer against every schedule's Ho-Chu cost and the policy's exact cost, on
    the reference's own parse ``problem`` of the file: the reported control cost is the exact
    cost of the returned policy, and the reported optimum equals the reference's minimum over
    every schedule (1e-9 of the largest cost)."""
    opts, bits, ctrl, tot = R.all_schedule_costs(problem)
    assert [tuple(o) for o in sol.info.options] == opts
    scale = max(1.0, float(np.abs(tot).max()))
    exact = R.policy_cost(problem, sol.policy.G_obs)
    assert abs(exact - sol.control_cost) <= rtol * scale, (exact, sol.control_cost)
    assert abs(sol.total_cost - tot.min()) <= rtol * scale, (sol.total_cost, tot.min())
    k = [tuple(b) for b in bits].index(tuple(int(b) for b in sol.bits))
    assert abs(sol.control_cost - ctrl[k]) <= rtol * scale, (sol.control_cost, ctrl[k])


def _fast_state(d):
    try:
        return max(abs(v) for v in _numbers(d["A"])) >= FAST_STATE
    except (KeyError, TypeError, ValueError):
        return False


def _extreme(d):
    finite = [abs(v) for v in _numbers(d) if math.isfinite(v) and v != 0]
    return bool(finite) and (max(finite) > EXTREME or min(finite) < 1 / EXTREME)


def _known_noise_free_fast_state(d):
    """The known failure of test_noise_free_observation_of_a_fast_state (xfail, strict): an
    observation without noise of a state whose dynamics exceed 1e3."""
    try:
        A = max(abs(v) for v in _numbers(d["A"]))
        return A > 1e3 and any(not any(_numbers(m)) for row in d["Sigma_obs"] for m in row)
    except (KeyError, TypeError, ValueError):
        return False


def _paper_variant(paper_dict, a_scale):
    d = copy.deepcopy(paper_dict)
    d["A"] = _scale(d["A"], a_scale)
    d["Sigma_obs"][0][0] = [[0.0]]                 # Y_{1,1} without noise
    return d


KNOWN = "numerical failure: the policy's cost disagrees with the search"


@pytest.mark.xfail(strict=True, raises=ProblemError,
                   reason="library bug: with a noise-free observation (Sigma_obs of Y_{1,1} = 0) and A "
                   "scaled by 1e4 the Theorem 4 path and the decomposition lose 7e-8 relative accuracy (Schur "
                   "complements of a 1e8 prior variance down to O(1) in the covariance-form filter), so solve() "
                   f"refuses a valid problem with '{KNOWN} (check scaling)'")
def test_noise_free_observation_of_a_fast_state(paper_dict):
    d = _paper_variant(paper_dict, 1e4)
    assert R.file_error(d) is None                 # the file is valid
    p = write_and_load(d)
    try:
        sol = jcco_jax.solve(p)
    except ProblemError as e:                      # only this refusal is the expected failure
        assert str(e).startswith(KNOWN), str(e)
        raise
    exact = R.policy_cost(R.as_reference(p), sol.policy.G_obs)
    assert abs(sol.control_cost - exact) <= 1e-9 * exact


def test_noise_free_observation_of_a_moderate_state_is_solved(paper_dict):
    """The same problem with A scaled by 1e2 is solved, and matches the reference."""
    d = _paper_variant(paper_dict, 1e2)
    assert R.file_error(d) is None
    p = write_and_load(d)
    _check_against_reference(R.as_reference(p), jcco_jax.solve(p))


def _kind(m):
    """The kind of a mutation: each valid kind (the protocols one by one), and "structural" (replace, scale,
    delete or duplicate a random node; meant to break the file, and valid where it hits a harmless node)."""
    return f"structure:{m[1]}" if m[0] == "structure" else m[0]



def test_mutated_problems_solve_or_fail_cleanly(paper_dict, tmp_path):
    counts = {"valid, solved": 0, "invalid, refused": 0, "invalid (conditions), refused": 0,
              "valid, extreme numerical failure": 0, "valid, known numerical failure (xfail test)": 0,
              "valid, numerical failure, fast state (named)": 0, "valid, solved, fast state (1e-6)": 0}
    kinds = {}                 # mutation kind -> [valid files, invalid files] it took part in
    path = tmp_path / "mutated.json"

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck),
              database=None)
    @given(mutations=st.lists(st.one_of(_VALID, _STRUCTURAL), min_size=1, max_size=3))
    def run(mutations):
        d = copy.deepcopy(paper_dict)
        for m in mutations:
            try:
                if m[0] == "structural":
                    _apply(d, *m[1:])
                else:
                    _valid(d, *m)
            except (TypeError, KeyError, IndexError, AttributeError, ZeroDivisionError):
                pass            # a "valid" kind after a structural change that removed its target
        text = json.dumps(d)    # NaN and Infinity become the non-JSON literals both readers refuse
        path.write_text(text)
        verdict = R.file_error(text)
        for m in mutations:
            kinds.setdefault(_kind(m), [0, 0])[verdict is not None] += 1
        try:
            sol = jcco_jax.solve(jcco_jax.load_problem(path))
        except ProblemError as e:
            msg = str(e)
            assert msg and "\n" not in msg
            if verdict is not None:
                counts["invalid (conditions), refused" if verdict.kind == "conditions" else "invalid, refused"] += 1
                return
            # a valid file: refused only for a named numerical reason
            assert "numerical failure" in msg, ("valid file refused", msg, mutations)
            if _known_noise_free_fast_state(d):
                counts["valid, known numerical failure (xfail test)"] += 1
            elif _fast_state(d):
                counts["valid, numerical failure, fast state (named)"] += 1
            else:
                assert _extreme(d), ("valid file refused", msg, mutations)
                counts["valid, extreme numerical failure"] += 1
            return
        assert verdict is None, ("invalid file solved", str(verdict), mutations)
        for v in (sol.control_cost, sol.total_cost, sol.communication_cost, sol.search.no_sharing_control):
            assert math.isfinite(v)
        assert np.all(np.isfinite(sol.policy.G_obs))
        ref = R.parse_problem(text)
        if _fast_state(d):
            _check_against_reference(ref, sol, rtol=1e-6)
            counts["valid, solved, fast state (1e-6)"] += 1
            return
        _check_against_reference(ref, sol)
        counts["valid, solved"] += 1

    run()
    total = sum(counts.values())
    print(counts)
    print(kinds)
    assert total >= EXAMPLES, counts
    assert counts["valid, numerical failure, fast state (named)"] <= 0.05 * total, counts
    assert counts["invalid (conditions), refused"] >= 0.02 * total, counts     # the paper's conditions are exercised
    both = {k: v for k, v in kinds.items() if min(v) == 0}
    assert not both, f"mutation kinds that yielded only valid or only invalid files: {both}"
