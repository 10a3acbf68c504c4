import numpy as np
import pytest

import jcco_jax
from jcco_jax import ProblemError, compile_structure
from jcco_jax.schedule import index_to_bits, bits_to_index
from problems import random_problem


def test_paper_options_in_spec_order(paper):
    info = compile_structure(paper)
    assert [tuple(o) for o in info.options] == [(1, 1, 1), (2, 1, 1), (1, 2, 2), (2, 2, 2)]
    assert info.n_schedules == 16


@pytest.mark.parametrize("structure,n,H,k,N", [
    ("one_step_delay", 3, 7, 21, 2 ** 21),
    ("one_direction_one_step_delay", 3, 7, 14, 2 ** 14),
    ("single_controller", 3, 6, 2 * (4 * 2 + 2 + 1), 486 ** 2),
    ("turn_based", 3, 6, None, 47_775_744),
])
def test_schedule_counts(rng, structure, n, H, k, N):
    p = random_problem(rng, structure, n=n, H=H)
    info = compile_structure(p)
    assert info.n_schedules == N
    if k is not None:
        assert info.n_options == k
    keys = [(o.share_time, o.agent, o.label_time) for o in info.options]
    assert keys == sorted(keys)


def test_enumeration_is_a_bijection_onto_valid_schedules(rng):
    p = random_problem(rng, "turn_based", n=2, H=4)
    info = compile_structure(p)
    bits = np.asarray(index_to_bits(info, np.arange(info.n_schedules))).astype(int)
    assert bits.shape == (info.n_schedules, info.n_options)
    assert len({tuple(b) for b in bits}) == info.n_schedules
    assert all(info.is_valid_bits(b) for b in bits)
    assert not bits[0].any()
    for i in (0, 1, 17, info.n_schedules - 1):
        assert bits_to_index(info, bits[i]) == i
    # every valid schedule appears: count by brute force over all 2^k bit vectors
    k = info.n_options
    allv = ((np.arange(2 ** k)[:, None] >> np.arange(k)) & 1)
    assert sum(info.is_valid_bits(b) for b in allv) == info.n_schedules


def test_paper_conditions_hold(paper):
    assert all(c.holds for c in jcco_jax.check_conditions(paper))


def _two_agent(rng, release, B_mask, E2=1.0):
    p = random_problem(rng, "release", n=2, H=3, release=release)
    d = jcco_jax.problem.problem_to_dict(p)
    for h in range(3):
        for i in range(2):
            if not B_mask[h][i]:
                d["B"][h][i] = [[0.0]]
            else:
                d["B"][h][i] = [[1.0]]
    d["E"][1][1] = [[E2]]
    return jcco_jax.problem.problem_from_dict(d)


def test_not_partially_nested_is_refused(rng):
    # U_{1,1} acts and Y_{1,1} is released only at 3, but agent 2 observes X_2 at time 2
    p = _two_agent(rng, [[3, 3, None], [2, 3, None]], [[1, 0], [0, 0], [0, 0]])
    with pytest.raises(ProblemError, match=r"not partially nested: U_\{1,1\} influences Y_\{2,2\}, but agent 2 "
                                           r"at time 2 does not know agent 1's information at time 1"):
        jcco_jax.structure.require_conditions(p)
    with pytest.raises(ProblemError, match="not partially nested"):
        jcco_jax.exhaustive_search(p)
    with pytest.raises(ProblemError, match="not partially nested"):
        jcco_jax.search.window_dual(p)


def test_assumption_3_is_refused(rng):
    # B_{1,1} != 0 but agent 2 does not see X_2 at all (E_{2,2} = 0)
    p = _two_agent(rng, [[2, 3, None], [2, 3, None]], [[1, 0], [0, 0], [0, 0]], E2=0.0)
    with pytest.raises(ProblemError, match=r"breaks Assumption 3: B_\{1,1\} != 0 but E_\{-1,2\} B_\{1,1\} = 0"):
        jcco_jax.structure.require_conditions(p)


def test_long_window_custom_release_is_accepted(rng):
    # agent 2 never acts and keeps Y_{2,t} private for the whole horizon
    p = _two_agent(rng, [[2, 3, None], [None, None, None]], [[1, 0], [1, 0], [1, 0]])
    jcco_jax.structure.require_conditions(p)
    info = compile_structure(p)
    assert info.slots[3] == ((1, 3), (2, 1), (2, 2), (2, 3))


def _witsenhausen(E22=1.0, release_y11=None, k=0.2, sigma=5.0):
    """Witsenhausen's counterexample as a two-agent JCCO problem (paper, Lemmas 1 and 3).

    Agent 1 sees X_1 exactly and acts once (cost k^2 U^2); agent 2 sees X_2 = X_1 + U_{1,1}
    through unit noise and acts once, paying (X_2 - U_{2,2})^2 at the end.
    """
    z = [[0.0]]
    return jcco_jax.problem.problem_from_dict({
        "format": "jcco-problem/1", "name": "Witsenhausen", "horizon": 2, "agents": 2, "state_dim": 1,
        "obs_dims": [1, 1], "control_dims": [1, 1],
        "A": [[[1.0]], [[1.0]]],
        "B": [[[[1.0]], z], [z, [[-1.0]]]],
        "E": [[[[1.0]], z], [z, [[E22]]]],
        "Sigma_1": [[sigma ** 2]], "Sigma_0": [z, z],
        "Sigma_obs": [[z, z], [z, [[1.0]]]],
        "Q1": [z, z, [[1.0]]], "Q2": [[[k ** 2, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]],
        "baseline": {"release": [[release_y11, None], [None, None]]},
        "communication": {"cost_per_element": 100.0},
    })


def test_lemma1_witsenhausen_not_partially_nested():
    p = _witsenhausen()
    conds = {c.name: c for c in jcco_jax.check_conditions(p)}
    assert conds["Assumption 3 (non-degeneracy)"].holds
    pn = conds["partial nestedness (baseline)"]
    assert not pn.holds
    assert pn.reason == ("not partially nested: U_{1,1} influences Y_{2,2}, but agent 2 at time 2 does not know "
                         "agent 1's information at time 1 (Y_{1,1} becomes common never within the horizon)")
    with pytest.raises(ProblemError, match="not partially nested"):
        jcco_jax.solve(p)


def test_lemma1_made_partially_nested_is_solved():
    """Releasing Y_{1,1} at time 2 makes the same system partially nested (a centralized fix)."""
    p = _witsenhausen(release_y11=2)
    assert all(c.holds for c in jcco_jax.check_conditions(p))
    sol = jcco_jax.solve(p)
    assert sol.control_cost == pytest.approx(0.0, abs=1e-12)   # agent 2 learns X_1 and cancels it


def test_lemma3_null_observation_breaks_assumption_3():
    p = _witsenhausen(E22=0.0)
    conds = {c.name: c for c in jcco_jax.check_conditions(p)}
    assert conds["partial nestedness (baseline)"].holds          # nobody else sees U_{1,1}'s effect
    a3 = conds["Assumption 3 (non-degeneracy)"]
    assert not a3.holds
    assert a3.reason.startswith("breaks Assumption 3: B_{1,1} != 0 but E_{-1,2} B_{1,1} = 0")
    with pytest.raises(ProblemError, match="breaks Assumption 3"):
        jcco_jax.solve(p)


def test_lemma2_useless_actions_never_enter_information(paper_dict):
    """Assumption 2 holds by construction: the format cannot share an action, and an action
    with B = 0 is in nobody's information (so the construction of Lemma 2 cannot be written)."""
    d = dict(paper_dict, B=[[[[1.0]], [[0.0]]], [[[0.85]], [[1.1]]]])   # U_{2,1} useless
    d["E"] = paper_dict["E"]
    p = jcco_jax.problem.problem_from_dict(d)
    assert all(c.holds for c in jcco_jax.check_conditions(p))
    sol = jcco_jax.solve(p)
    for e in jcco_jax.policy.policy_terms(p, sol.bits, sol.policy):
        assert all(not (t["variable"] == "U" and t["agent"] == 2 and t["time"] == 1) for t in e["expanded_form"])
        if e["time"] == 2:
            assert any(t["variable"] == "U" and t["agent"] == 1 and t["time"] == 1 for t in e["expanded_form"])


def test_check_cli_reports_the_failure(tmp_path, capsys):
    from jcco_jax.cli import main
    f = tmp_path / "w.json"
    f.write_text(__import__("json").dumps(jcco_jax.problem.problem_to_dict(_witsenhausen())))
    assert main(["check", str(f)]) == 2
    out = capsys.readouterr().out
    assert "partial nestedness (baseline)" in out and "FAILS" in out and "U_{1,1} influences Y_{2,2}" in out
    assert main(["solve", str(f)]) == 2
    assert capsys.readouterr().err.startswith("jcco: error: not partially nested")


@pytest.mark.parametrize("release,B_mask", [
    ([[1, 2, 3], [None, None, None]], [[1, 0], [1, 0], [1, 0]]),          # agent 1 centralised, agent 2 silent
    ([[2, 3, None], [3, 3, None]], [[1, 0], [1, 1], [1, 1]]),              # agent 2 acts from t = 2 only
    ([[1, 3, 3], [2, 3, None]], [[1, 1], [0, 1], [1, 1]]),                 # a two-step window for agent 1
])
def test_unusual_release_tables_are_accepted_and_solved(rng, release, B_mask):
    p = _two_agent(rng, release, B_mask)
    jcco_jax.structure.require_conditions(p)
    from reference import ho_chu, shares_of
    info = compile_structure(p)
    res = jcco_jax.exhaustive_search(p, keep_all=True)
    bits = np.asarray(index_to_bits(info, np.arange(info.n_schedules))).astype(int)
    ref = np.array([ho_chu(p, shares_of(info, b))[0] for b in bits])
    np.testing.assert_allclose(res.control_costs, ref, rtol=1e-8)


def test_schedule_mask_only_on_measurable_components():
    """Callers pass schedule_mask straight to the filter steps: it must already be zero where
    no schedule may measure (the restriction cib_filter applies to arbitrary masks)."""
    import jax.numpy as jnp

    from jcco_jax.core.filter import measured
    from jcco_jax._numerics import as_jax
    from jcco_jax.structure import schedule_mask
    from problems import random_problem

    rng = np.random.default_rng(0)
    for st in ("one_step_delay", "single_controller", "turn_based", "release", "one_direction_one_step_delay"):
        p = random_problem(rng, st, n=3, H=4, dx=2, dys=[1, 2, 1])
        info = compile_structure(p)
        layout = as_jax(info.layout)
        m = schedule_mask(layout, jnp.asarray(rng.uniform(size=info.n_options)))
        np.testing.assert_array_equal(np.asarray(m), np.asarray(measured(layout, m)))
        assert np.asarray(m).max() > 0


@pytest.mark.parametrize("structure,n,H,kw", [
    ("one_step_delay", 3, 7, {}), ("one_direction_one_step_delay", 3, 7, {}), ("single_controller", 3, 6, {}),
    ("single_controller", 2, 4, {"delay": 3}), ("turn_based", 3, 6, {}), ("turn_based", 2, 4, {}),
    ("release", 3, 4, {}), ("release", 2, 3, {})])
def test_release_tables_and_options_follow_the_spec(rng, structure, n, H, kw):
    """The library's release table, sharing options (in bit order) and schedule count against
    the reference's, derived from the spec's definitions (tests/reference.py)."""
    from reference import problem_options, problem_release, spec_schedules

    p = random_problem(rng, structure, n=n, H=H, **kw)
    info = compile_structure(p)
    assert [list(r) for r in p.release] == problem_release(p)
    assert [tuple(o) for o in info.options] == problem_options(p)
    if info.n_schedules <= 5000:
        ref = spec_schedules(problem_options(p))
        got = np.asarray(index_to_bits(info, np.arange(info.n_schedules))).astype(int)
        assert {tuple(b) for b in got} == {tuple(b) for b in ref} and len(got) == len(ref)
    else:
        counts = {}
        for (i, t, h) in problem_options(p):
            counts[(i, t)] = counts.get((i, t), 1) + 1
        assert info.n_schedules == int(np.prod(list(counts.values())))


def test_latest_release_is_the_prefix_maximum(rng):
    """The partial-nestedness check's (when all of I_{j,t} is common, the observation
    released last), from prefix maxima: equal to the maximum over tp <= t and its first
    argument, on random release tables with observations never released."""
    from jcco_jax.structure import _Facts, _latest_release
    H, n = 9, 3
    rel = tuple(tuple(None if rng.random() < 0.2 else int(rng.integers(t, H + 2)) for t in range(1, H + 1))
                for _ in range(n))
    f = _Facts(H=H, n=n, cy=None, cu=None, rel=rel, A=None, B=None, E=None)
    for j in range(n):
        want = [(max(f.release_of(j, tp) for tp in range(1, t + 1)),
                 max(range(1, t + 1), key=lambda tp: f.release_of(j, tp))) for t in range(1, H + 1)]
        assert _latest_release(f, j) == want, (j, rel[j])
