"""Property-based fuzzing of the problem file.

Each mutated file is written as JSON text and read by both sides: the library
(``jcco_jax.load_problem``, then ``solve``) and the reference's independent validity check
(``reference.file_error``: the spec's format and the paper's conditions, computed from the
text alone, no library code).  The reference decides what must happen:

* a valid file must be solved, and the answer is re-checked against the Ho-Chu reference on
  the reference's own parse (every schedule: the optimum, the chosen schedule's cost and the
  exact cost of the returned policy, 1e-9 of the largest cost);
* an invalid file must be refused with the library's one-line ``ProblemError``;
* a refusal names what the reference names: the same top-level key for a format error, the
  same condition and (agent, time) for a broken condition, the same token for a non-JSON
  number; never "numerical failure" for an invalid file;
* a valid file may be refused only with "numerical failure", and only where named here: a
  finite entry beyond 1e100 or a nonzero one below 1e-100 in magnitude, or fast dynamics
  (|A| >= 1e3) in a file that is not otherwise well scaled (see ``_well_scaled_fast_state``:
  a noise-free observation, |A| >= 1e4, another field outside [0.1, 10], or a prior-to-noise
  ratio of 5e8 or more); a fast state in an otherwise well-scaled file must be solved (checked
  at 1e-6).  Each example is judged on its own (no share of refusals is allowed), and the
  explicit examples (``EXPLICIT``) run whatever examples a version of hypothesis draws;
* two known failures, each with its strict xfail below, are counted rather than failed: the
  noise-free fast state, and the library's Assumption 3 check at extreme magnitudes; and
  where the reference's own costs exceed 1e50 a solved answer is counted, not compared.

Mutations: one to three of targeted kinds (rescaled matrices, sign flips, perturbed and zeroed
entries, singular covariances, other prices, each named protocol with the other agents' B set
to zero or left as it is) and "structural" ones (replace, scale, delete or duplicate a random
node); every kind is asserted to yield both valid and invalid files over the run, and some
files break the paper's conditions (not only the format).
"""

import copy
import json
import math
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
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
#                          reference at 1e-6 instead of 1e-9, and such a file may be refused only where it is
#                          not otherwise well scaled (_well_scaled_fast_state)
WELL_SCALED_A = 1e4      # a fast state is "well scaled" below |A| = 1e4, with every other nonzero entry of A's
WELL_SCALED = (0.1, 10.0)  # companions in this range, Q2's diagonal nonzero and every observation noisy, and
WELL_SCALED_SNR = 5e8    # (|A| |E|)^2 max(Sigma_1, Sigma_0) / min Sigma_obs, the prior-to-noise ratio, below this
EXTREME_COST = 1e50      # where the reference's costs exceed this (A x 1e24: 4.7e95) its float64 Ho-Chu and
#                          policy costs contradict each other (the returned policy "costs" 1.1e95, below the
#                          optimum), so a solved answer cannot be judged: counted, not compared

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


def _well_scaled_fast_state(d):
    """Fast dynamics (FAST_STATE <= |A| < WELL_SCALED_A) in an otherwise well-scaled file: every
    nonzero entry of B, E, the covariances and the costs within WELL_SCALED, Q2's diagonal
    nonzero, every agent's observation noisy (no zero Sigma_obs block), and the prior-to-noise
    ratio (|A| |E|)^2 max(Sigma_1, Sigma_0) / min Sigma_obs (largest entries, smallest
    diagonal entry) below WELL_SCALED_SNR (the float64 covariance form loses about that many
    units in the last place).  Such a file must be solved: a library that refuses fast
    dynamics as such fails the fuzz.  (Measured: every such file solved, of a grid, A x 1e3 to
    x 7.9e3 with one B or E entry in [-10, 10] or another field scaled by 0.1 to 5, and of
    9,000 random draws; valid files refused have a ratio of 1.4e9 (A x 2.5e3 and an E entry
    9.5) or more, a zero Q2 (A x 1e6), or another field out of range (A x 1e3, Sigma_1 x 1e6).)"""
    try:
        a = max(abs(v) for v in _numbers(d["A"]))
        others = [abs(v) for k in ("B", "E", "Sigma_1", "Sigma_0", "Sigma_obs", "Q1", "Q2") for v in _numbers(d[k])]
        noisy = all(any(_numbers(m)) for row in d["Sigma_obs"] for m in row)
        control_priced = all(np.all(np.diagonal(np.asarray(q, dtype=float)) != 0) for q in d["Q2"])
        prior = max(abs(v) for k in ("Sigma_1", "Sigma_0") for v in _numbers(d[k]))
        noise = min(float(x) for row in d["Sigma_obs"] for m in row for x in np.diagonal(np.asarray(m, dtype=float)))
        snr = (a * max(abs(v) for v in _numbers(d["E"]))) ** 2 * prior / noise if noise > 0 else math.inf
    except (KeyError, TypeError, ValueError):
        return False
    lo, hi = WELL_SCALED
    return (FAST_STATE <= a < WELL_SCALED_A and noisy and control_priced and snr < WELL_SCALED_SNR
            and all(lo <= v <= hi for v in others if v != 0))


_JSON_TOKEN = re.compile(r"^(NaN|-?Infinity) is not a JSON number$")


def _reference_reason(verdict):
    """What the reference's verdict names: ("json", token), ("Assumption 3", j, h),
    ("controller", h, i), ("partially nested", j, t, k, s) (1-based), or ("key", top-level key)."""
    msg = str(verdict)
    if _JSON_TOKEN.match(msg):
        return ("json", _JSON_TOKEN.match(msg).group(1))
    if msg.startswith("invalid JSON"):
        return ("json", "invalid")
    m = re.match(r"Assumption 3: B_\{(\d+),(\d+)\} != 0", msg)
    if m:
        return ("Assumption 3", *map(int, m.groups()))
    m = re.match(r"B\[(\d+)\]\[(\d+)\]: nonzero for an agent that does not control", msg)
    if m:
        return ("controller", int(m.group(1)) + 1, int(m.group(2)) + 1)
    m = re.match(r"not partially nested: U_\{(\d+),(\d+)\} influences Y_\{(\d+),(\d+)\}", msg)
    if m:
        return ("partially nested", *map(int, m.groups()))
    assert verdict.kind == "format", msg
    return ("key", re.split(r"[\[.: ]", msg, maxsplit=1)[0])


def _library_reason(msg, path):
    """What the library's refusal names, in the terms of :func:`_reference_reason` (or
    ("numerical failure",))."""
    prefix = f"{path}: "
    m = re.match(r"non-finite number (NaN|-?Infinity) is not allowed", msg[len(prefix):]) \
        if msg.startswith(prefix) else None
    if m:
        return ("json", m.group(1))
    if msg.startswith(prefix + "invalid JSON"):
        return ("json", "invalid")
    if msg.startswith("numerical failure"):
        return ("numerical failure",)
    m = re.match(r"breaks Assumption 3: B_\{(\d+),(\d+)\} != 0", msg)
    if m:
        return ("Assumption 3", *map(int, m.groups()))
    m = re.match(r"B at time (\d+), agent (\d+): must be zero for structure", msg)
    if m:
        return ("controller", *map(int, m.groups()))
    m = re.match(r"not partially nested: U_\{(\d+),(\d+)\} influences Y_\{(\d+),(\d+)\}", msg)
    if m:
        return ("partially nested", *map(int, m.groups()))
    return ("key", re.split(r"[\[.: ]", msg, maxsplit=1)[0])


def _known_noise_free_fast_state(d):
    """The known failure of test_noise_free_observation_of_a_fast_state (xfail, strict): an
    observation without noise of a state whose dynamics exceed 1e3."""
    try:
        A = max(abs(v) for v in _numbers(d["A"]))
        return A > 1e3 and any(not any(_numbers(m)) for row in d["Sigma_obs"] for m in row)
    except (KeyError, TypeError, ValueError):
        return False


EXTREME_E = [(1, 1, 1e155), (1, 0, 1e-313)]       # (time - 1, agent - 1, E entry), one agent's E at time 2


@pytest.mark.parametrize("h,i,value", EXTREME_E, ids=["E=1e155", "E=1e-313"])
def test_assumption_3_at_extreme_magnitudes(paper_dict, h, i, value):
    d = copy.deepcopy(paper_dict)
    d["E"][h][i] = [[value]]
    assert R.file_error(d) is None                 # valid: E_{k,2} B_{j,1} != 0 in exact arithmetic
    p = write_and_load(d)
    failing = [c.reason for c in jcco_jax.check_conditions(p) if not c.holds]
    assert not failing, failing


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
    try:
        p = write_and_load(d)
    except ProblemError as e:                      # not the expected failure: the file must load
        raise AssertionError(f"the valid file is refused when loaded: {e}") from None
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


# the paper file's keys in sorted order (a structural path's first choice): 13 horizon, 14 name
_HORIZON, _NAME = 13, 14
_BREAK = ("structural", [_HORIZON], "delete", None, 1.0)          # "horizon: missing"
#: Run first, whatever a version of hypothesis draws: every kind in a valid and in an invalid file,
#: each condition broken, a non-JSON number, and fast dynamics in well-scaled files (to be solved).
EXPLICIT = [
    [("scale_field", "A", 0, 1e3)],                                # fast, well scaled: solved
    [("scale_field", "A", 0, 5e3), ("sign_field", "B", 0, -1.0)],  # fast, well scaled: solved
    [("scale_field", "A", 0, 1e3), ("entry", "A", 1, -10.0)],      # fast, well scaled: solved
    [("scale_field", "Q2", 0, 0.1), _BREAK],
    [("sign_field", "E", 0, -1.0)], [("sign_field", "A", 0, -1.0), _BREAK],
    [("entry", "E", 3, 2.5)], [("entry", "B", 1, -3.0), _BREAK],
    [("zero_cov", "Sigma_obs", 1, 0.0)], [("zero_cov", "Sigma_0", 0, 0.0), _BREAK],
    [("alpha", "communication", 1, 0.3)], [("alpha", "communication", 0, 1.0), _BREAK],
    [("zero_entry", "B", 0, 0.0)],
    [("zero_entry", "E", 1, 0.0)],                                 # E_{1,2} = 0: Assumption 3 (agent 2, time 1)
    [("structure", "turn_based", 0, 0.0)],                         # agent 2 acts at time 1: declared controllers
    [("structure", "turn_based", 2, 0.0)],
    [("structure", "single_controller", 2, 0.0)], [("structure", "single_controller", 0, 0.0)],
    [("structure", "one_step_delay", 0, 0.0)], [("structure", "one_step_delay", 2, 0.0), _BREAK],
    [("structure", "one_direction_one_step_delay", 0, 0.0)],
    [("structure", "one_direction_one_step_delay", 2, 0.0), _BREAK],
    [("structural", [_NAME], "replace", "x", 1.0)], [_BREAK],
    [("structural", [_HORIZON], "replace", float("nan"), 1.0)],    # NaN: not a JSON number
]


COUNTS = ("valid, solved", "invalid, refused", "invalid (conditions), refused", "valid, extreme numerical failure",
          "valid, known numerical failure (xfail test)",
          "valid, numerical failure, fast state (not well scaled)", "valid, solved, fast state (1e-6)",
          "valid, solved, fast state, well scaled (1e-6)", "valid, solved, cost beyond 1e50 (reference inconclusive)")


def _judge(paper_dict, mutations, path):
    """Apply ``mutations`` to the paper file, write it to ``path``, and judge the library's
    answer against the reference's verdict; returns (the outcome, one of COUNTS; the verdict).
    Every rule holds for each file on its own."""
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
    try:
        sol = jcco_jax.solve(jcco_jax.load_problem(path))
    except ProblemError as e:
        msg = str(e)
        assert msg and "\n" not in msg
        if verdict is not None:
            # the refusal names what the reference names (never a numerical failure)
            assert _library_reason(msg, path) == _reference_reason(verdict), \
                ("refused for another reason", msg, str(verdict), mutations)
            return ("invalid (conditions), refused" if verdict.kind == "conditions" else "invalid, refused"), verdict
        # a valid file: refused only for a named numerical reason
        assert msg.startswith("numerical failure"), ("valid file refused", msg, mutations)
        assert not _well_scaled_fast_state(d), ("well-scaled fast state refused", msg, mutations)
        if _known_noise_free_fast_state(d):
            return "valid, known numerical failure (xfail test)", verdict
        if _fast_state(d):
            return "valid, numerical failure, fast state (not well scaled)", verdict
        assert _extreme(d), ("valid file refused", msg, mutations)
        return "valid, extreme numerical failure", verdict
    assert verdict is None, ("invalid file solved", str(verdict), mutations)
    for v in (sol.control_cost, sol.total_cost, sol.communication_cost, sol.search.no_sharing_control):
        assert math.isfinite(v)
    assert np.all(np.isfinite(sol.policy.G_obs))
    ref = R.parse_problem(text)
    if not _fast_state(d):
        _check_against_reference(ref, sol)
        return "valid, solved", verdict
    try:
        _check_against_reference(ref, sol, rtol=1e-6)
    except AssertionError:
        if _well_scaled_fast_state(d) or np.abs(R.all_schedule_costs(ref)[3]).max() <= EXTREME_COST:
            raise
        return "valid, solved, cost beyond 1e50 (reference inconclusive)", verdict
    return ("valid, solved, fast state, well scaled (1e-6)" if _well_scaled_fast_state(d)
            else "valid, solved, fast state (1e-6)"), verdict


def test_mutated_problems_solve_or_fail_cleanly(paper_dict, tmp_path):
    counts = dict.fromkeys(COUNTS, 0)
    kinds = {}                 # mutation kind -> [valid files, invalid files] it took part in
    path = tmp_path / "mutated.json"

    def run(mutations):
        outcome, verdict = _judge(paper_dict, mutations, path)
        counts[outcome] += 1
        for m in mutations:
            kinds.setdefault(_kind(m), [0, 0])[verdict is not None] += 1

    strategy = st.lists(st.one_of(_VALID, _STRUCTURAL), min_size=1, max_size=3)
    fuzz = given(mutations=strategy)(run)
    for mutations in EXPLICIT:
        fuzz = example(mutations=mutations)(fuzz)
    settings(max_examples=EXAMPLES, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck),
             database=None)(fuzz)()
    total = sum(counts.values())
    print(counts)
    print(kinds)
    assert total >= EXAMPLES, counts
    assert counts["valid, solved, fast state, well scaled (1e-6)"] >= 3, counts     # EXPLICIT's first three
    assert counts["invalid (conditions), refused"] >= 0.02 * total, counts     # the paper's conditions are exercised
    both = {k: v for k, v in kinds.items() if min(v) == 0}
    assert not both, f"mutation kinds that yielded only valid or only invalid files: {both}"
