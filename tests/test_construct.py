"""Your own system in: the constructors (NumPy, python-control), the time-invariant shorthand,
the optimal gains back as arrays, and the messages a user sees for each mistake a newcomer makes.

Independent references: the problem written out by hand in the file format (per agent, per
time), the paper's printed gains, a NumPy Monte Carlo of the returned controller on the true
system, and the exact lines the command prints.
"""

import json
import re

import chex
import numpy as np
import pytest

import jcco_jax
from jcco_jax import ProblemError
from jcco_jax.answers import dumps, solution_json
from jcco_jax.cli import main
from jcco_jax.problem import make_problem, problem_from_dict, problem_to_dict, time_invariant_problem

from conftest import ROOT

TWO_AGENTS = ROOT / "examples" / "two_agents.json"
OWN_SYSTEM = ROOT / "examples" / "own_system.py"

# the system of examples/two_agents.json, as joint matrices
A2 = np.array([[0.9, 0.2], [0.1, 0.8]])
B2 = np.eye(2)
C2 = np.array([[1.0, 0.5], [0.5, 1.0]])
W2, V2, S12 = 0.5 * np.eye(2), np.diag([1.0, 2.0]), np.eye(2)
H2 = 4


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _by_hand(baseline, alpha=0.03):
    """The two-agent system written out in the file format by hand: every time, every agent."""
    H = H2
    B = [[[[1.0], [0.0]], [[0.0], [1.0]]] for _ in range(H)]
    if baseline.get("structure") == "single_controller":
        B = [[[[1.0], [0.0]], [[0.0], [0.0]]] for _ in range(H)]
    if baseline.get("structure") == "turn_based":                 # agent (h-1) % 2 + 1 controls at h
        B = [[[[1.0], [0.0]], [[0.0], [0.0]]] if h % 2 == 0 else [[[0.0], [0.0]], [[0.0], [1.0]]]
             for h in range(H)]
    return {
        "format": "jcco-problem/1", "name": "two agents", "horizon": H, "agents": 2, "state_dim": 2,
        "obs_dims": [1, 1], "control_dims": [1, 1],
        "A": [[[0.9, 0.2], [0.1, 0.8]] for _ in range(H)], "B": B,
        "E": [[[[1.0, 0.5]], [[0.5, 1.0]]] for _ in range(H)],
        "Sigma_1": [[1.0, 0.0], [0.0, 1.0]], "Sigma_0": [[[0.5, 0.0], [0.0, 0.5]] for _ in range(H)],
        "Sigma_obs": [[[[1.0]], [[2.0]]] for _ in range(H)],
        "Q1": [[[1.0, 0.0], [0.0, 1.0]] for _ in range(H + 1)], "Q2": [[[1.0, 0.0], [0.0, 1.0]] for _ in range(H)],
        "baseline": baseline, "communication": {"cost_per_element": alpha},
    }


BASELINES = [{"structure": "one_step_delay"}, {"structure": "one_direction_one_step_delay"},
             {"structure": "single_controller", "delay": 2}, {"structure": "turn_based"}]


@pytest.mark.parametrize("baseline", BASELINES, ids=[b["structure"] for b in BASELINES])
def test_every_form_gives_the_same_answer_to_the_last_digit(baseline, tmp_path):
    """The spelled-out file, the shorthand file, from_matrices, make_problem without a time
    axis and time_invariant_problem build the same problem bit for bit, and the solution's
    JSON answer is the same text (with the strategy on the one-step delay)."""
    hand = problem_from_dict(_by_hand(baseline))
    B = np.asarray(hand.params.B)
    Bt = B[0] if np.all(B == B[:1]) else B                          # turn-based: B changes over time
    forms = {
        "from_matrices": jcco_jax.from_matrices(A2, Bt, C2, control_dims=[1, 1], obs_dims=[1, 1], W=W2, V=V2,
                                                Q=np.eye(2), R=np.eye(2), Sigma_1=S12, horizon=H2,
                                                baseline=baseline, alpha=0.03, name="two agents"),
        "make_problem": make_problem(A=A2, B=Bt, E=C2, Sigma_1=S12, Sigma_0=W2, Sigma_obs=V2, Q1=np.eye(2),
                                     Q2=np.eye(2), obs_dims=[1, 1], control_dims=[1, 1], baseline=baseline,
                                     alpha=0.03, name="two agents", horizon=H2),
    }
    jcco_jax.save_problem(hand, tmp_path / "short.json")
    forms["shorthand file"] = jcco_jax.load_problem(tmp_path / "short.json")
    if Bt.ndim == 2:
        forms["time_invariant_problem"] = time_invariant_problem(
            A=A2, B=[Bt[:, :1], Bt[:, 1]], E=[C2[0], C2[1:]], Sigma_0=W2, Sigma_obs=[[[1.0]], 2.0], Q1=np.eye(2),
            Q2=np.eye(2), Sigma_1=S12, baseline=baseline, alpha=0.03, horizon=H2, name="two agents")
        short = json.loads((tmp_path / "short.json").read_text())
        assert short["A"] == A2.tolist() and short["B"] == [[[1.0], [0.0]], Bt[:, 1:].tolist()]
    for name, p in forms.items():
        chex.assert_trees_all_equal(p.params, hand.params)
        assert p._replace(params=None) == hand._replace(params=None), name
    policy = baseline["structure"] == "one_step_delay"           # the strategy once (compile time)
    want = dumps(solution_json(jcco_jax.solve(hand, policy=policy)))
    for name, p in forms.items():
        assert dumps(solution_json(jcco_jax.solve(p, policy=policy))) == want, name


def test_example_file_is_the_spelled_out_problem(capsys, tmp_path):
    """examples/two_agents.json (the shorthand) and the same problem written out by hand give
    byte-identical `jcco solve --json` answers; the example passes `jcco check`."""
    full = tmp_path / "full.json"
    full.write_text(json.dumps(dict(_by_hand({"structure": "one_step_delay"}),
                                    name=json.loads(TWO_AGENTS.read_text())["name"])))
    code, short_out, _ = run(capsys, "solve", TWO_AGENTS, "--json")
    assert code == 0
    code, full_out, _ = run(capsys, "solve", full, "--json")
    assert code == 0 and full_out == short_out
    ans = json.loads(short_out)
    assert ans["bound"]["proven_optimal"] and len(ans["sharing_options"]) == 8
    code, out, _ = run(capsys, "check", TWO_AGENTS)
    assert code == 0 and out.splitlines()[-1] == "all conditions hold: jcco solve accepts this problem"


# ----------------------------------------------------------------------------- python-control


def _plant(dt=1.0, D=0.0):
    import control
    A = [[0.9, 0.2, 0.0], [0.1, 0.8, 0.2], [0.0, 0.1, 0.9]]
    B = [[1.0, 0.0, 0.3], [0.0, 1.0, 0.0], [0.2, 0.0, 1.0]]
    C = [[1.0, 0.5, 0.0], [0.0, 1.0, 0.5], [0.5, 0.0, 1.0]]
    return control.ss(A, B, C, D, dt=dt, inputs=["u1", "u2", "u3"], outputs=["y1", "y2", "y3"], name="plant")


# the system's input order u1, u2, u3 and output order y1, y2, y3
V3 = np.array([[1.0, 0.0, 0.3], [0.0, 2.0, 0.0], [0.3, 0.0, 1.5]])     # y1, y3 correlated: one agent's
R3 = np.array([[1.0, 0.1, 0.0], [0.1, 2.0, 0.2], [0.0, 0.2, 3.0]])
W3 = np.diag([0.5, 0.4, 0.3])


def test_from_statespace_equals_the_hand_built_problem():
    """Agent 1 applies u2 and measures y2; agent 2 applies u1, u3 and measures y1, y3 (signals
    by name and by index): the problem is the one written out by hand per agent, and R and V
    are reordered with the groups."""
    p = jcco_jax.from_statespace(_plant(), inputs=["u2", ["u1", "u3"]], outputs=[1, [0, 2]], W=W3, V=V3,
                                 Q=np.eye(3), R=R3, Sigma_1=np.eye(3), horizon=3, alpha=[0.1, 0.2])
    hand = problem_from_dict({
        "format": "jcco-problem/1", "name": "plant", "horizon": 3, "agents": 2, "state_dim": 3,
        "obs_dims": [1, 2], "control_dims": [1, 2],
        "A": [[0.9, 0.2, 0.0], [0.1, 0.8, 0.2], [0.0, 0.1, 0.9]],
        "B": [[[0.0], [1.0], [0.0]], [[1.0, 0.3], [0.0, 0.0], [0.2, 1.0]]],
        "E": [[[0.0, 1.0, 0.5]], [[1.0, 0.5, 0.0], [0.5, 0.0, 1.0]]],
        "Sigma_1": np.eye(3).tolist(), "Sigma_0": W3.tolist(),
        "Sigma_obs": [[[2.0]], [[1.0, 0.3], [0.3, 1.5]]],
        "Q1": np.eye(3).tolist(),
        "Q2": [[2.0, 0.1, 0.2], [0.1, 1.0, 0.0], [0.2, 0.0, 3.0]],
        "baseline": {"structure": "one_step_delay"}, "communication": {"cost_per_element": [0.1, 0.2]},
    })
    chex.assert_trees_all_equal(p.params, hand.params)
    assert p._replace(params=None) == hand._replace(params=None)
    # python-control's automatic names are not used as labels; dt=True (unspecified) is discrete
    import control
    q = jcco_jax.from_statespace(control.ss(_plant().A, _plant().B, _plant().C, 0, dt=True), inputs=[1, [0, 2]],
                                 outputs=[1, [0, 2]], W=W3, V=V3, Q=np.eye(3), R=R3, Sigma_1=np.eye(3), horizon=3,
                                 alpha=[0.1, 0.2])
    assert q.name == "" and q.params.B.tobytes() == hand.params.B.tobytes()


STATESPACE_MISTAKES = [
    (dict(V=np.array([[1.0, 0.2, 0.0], [0.2, 2.0, 0.0], [0.0, 0.0, 1.5]])),
     "V: not block diagonal across agents: row 1, column 2 = 0.2 correlates the observation noise of agents 1 and 2; "
     "the model needs each agent's noise independent of the others' (set the cross-agent blocks to zero)"),
    (dict(V=np.ones(3)), "V: expected a 3x3 matrix, got shape (3,) (for independent components write np.diag(v))"),
    (dict(inputs=["u1", "u2"]), "inputs: 'u3' belongs to no agent (every signal of the system must be given to one "
                                "agent)"),
    (dict(inputs=["u1", "u2", "u4"]), "inputs: agent 3: no signal named 'u4' (the system has u1, u2, u3)"),
    (dict(inputs=[0, 1, 3]), "inputs: agent 3: index 3 is not in 0..2 (python-control numbers signals from 0)"),
    (dict(inputs=[0, 1, [2, 0]]), "inputs: 'u1' belongs to agents 1 and 3"),
    (dict(outputs=[0, [1, 2]]), "inputs, outputs: expected one group per agent in each, got 3 and 2"),
    (dict(inputs="u1"), "inputs: expected one entry per agent (a list; an entry: an index, a name or a list of "
                        "them), got str"),
    (dict(horizon=0), "horizon: must be an integer >= 1, got 0"),
    (dict(W=np.eye(2)), "W: expected a 3x3 matrix, got shape (2, 2): 2 rows and 2 columns, but "
                        "the state dimension is 3, from A of shape (3, 3)"),
]


@pytest.mark.parametrize("change,line", STATESPACE_MISTAKES, ids=[m[1][:30] for m in STATESPACE_MISTAKES])
def test_from_statespace_mistakes_are_one_line(change, line):
    kw = dict(inputs=["u1", "u2", "u3"], outputs=[0, 1, 2], W=W3, V=np.diag([1.0, 2.0, 1.5]), Q=np.eye(3),
              R=np.eye(3), Sigma_1=np.eye(3), horizon=3, alpha=0.1)
    kw.update(change)
    with pytest.raises(ProblemError) as e:
        jcco_jax.from_statespace(_plant(), **kw)
    assert str(e.value) == line


def test_from_statespace_refuses_continuous_time_and_feedthrough():
    kw = dict(inputs=[0, 1, 2], outputs=[0, 1, 2], W=W3, V=np.eye(3), Q=np.eye(3), R=np.eye(3),
              Sigma_1=np.eye(3), horizon=3)
    with pytest.raises(ProblemError) as e:
        jcco_jax.from_statespace(_plant(dt=0), **kw)
    assert str(e.value) == "sys: a continuous-time system; discretize it first (control.c2d(sys, Ts))"
    with pytest.raises(ProblemError) as e:
        jcco_jax.from_statespace(_plant(D=np.eye(3)), **kw)
    assert str(e.value) == "sys: the feedthrough D is nonzero; the model measures y = C x + v (D = 0)"
    with pytest.raises(ProblemError) as e:
        jcco_jax.from_statespace(np.eye(3), **kw)
    assert str(e.value) == "sys: expected a control.StateSpace, got ndarray"


# ----------------------------------------------------------------------------- joint matrices


def test_correlated_observation_noise_is_refused():
    """No silent data loss: a joint covariance correlating two agents' noise is refused
    (make_problem and from_matrices; a constant and a per-time one), never truncated."""
    S = np.eye(3) + 0.2 * (np.ones((3, 3)) - np.eye(3))
    kw = dict(A=0.9 * np.eye(3), B=np.eye(3), E=np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0], [1.0, 0.0, 1.0]]),
              Sigma_1=np.eye(3), Sigma_0=np.eye(3), Q1=np.eye(3), Q2=np.eye(3), obs_dims=[1, 1, 1],
              control_dims=[1, 1, 1], baseline="one_step_delay", alpha=0.1, horizon=5)
    tail = ("correlates the observation noise of agents 1 and 2; the model needs each agent's noise independent "
            "of the others' (set the cross-agent blocks to zero)")
    with pytest.raises(ProblemError) as e:
        make_problem(Sigma_obs=S, **kw)
    assert str(e.value) == "Sigma_obs: not block diagonal across agents: row 1, column 2 = 0.2 " + tail
    per_time = np.repeat(np.eye(3)[None], 5, 0)
    per_time[3, 2, 0] = per_time[3, 0, 2] = 0.1
    with pytest.raises(ProblemError) as e:
        make_problem(Sigma_obs=per_time, **kw)
    assert str(e.value) == ("Sigma_obs at time 4: not block diagonal across agents: row 1, column 3 = 0.1 correlates "
                            "the observation noise of agents 1 and 3; the model needs each agent's noise independent "
                            "of the others' (set the cross-agent blocks to zero)")
    with pytest.raises(ProblemError) as e:
        jcco_jax.from_matrices(kw["A"], kw["B"], kw["E"], control_dims=[1, 1, 1], obs_dims=[1, 1, 1], W=np.eye(3),
                               V=S, Q=np.eye(3), R=np.eye(3), Sigma_1=np.eye(3), horizon=5)
    assert str(e.value) == "V: not block diagonal across agents: row 1, column 2 = 0.2 " + tail
    # correlation inside one agent's block is the model's (kept, not refused)
    S2 = np.array([[1.0, 0.3, 0.0], [0.3, 1.0, 0.0], [0.0, 0.0, 1.0]])
    p = make_problem(Sigma_obs=S2, **dict(kw, obs_dims=[2, 1], control_dims=[2, 1], E=np.ones((3, 3)) + np.eye(3)))
    np.testing.assert_array_equal(p.params.Sigma_obs[4], S2)


@pytest.mark.parametrize("scale", [1.0, 1e6, 1e-6])
def test_small_cross_agent_noise_is_refused_at_the_rounding_tolerance(scale):
    """The tolerance of the block-diagonal check is the one of the PSD checks (docs/format.md:
    1e-9 of the largest entry of the matrix at that time), not more: a cross-agent entry of
    1e-4, 1e-6 or 2e-9 of the scale is refused in one line naming the key, the time and the
    entry; one at float-rounding level (1e-15) or just inside the tolerance (5e-10) is accepted
    and dropped (the problem holds only the per-agent blocks).  A check tolerating 1e-3 of the
    scale, or 1e-8, fails here."""
    kw = dict(A=0.9 * np.eye(3), B=np.eye(3), E=np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0], [1.0, 0.0, 1.0]]),
              Sigma_1=np.eye(3), Sigma_0=np.eye(3), Q1=np.eye(3), Q2=np.eye(3), obs_dims=[1, 1, 1],
              control_dims=[1, 1, 1], baseline="one_step_delay", alpha=0.1, horizon=4)

    def noise(rel, at=None):
        S = scale * np.diag([1.0, 0.5, 0.25])           # the largest entry is `scale`
        if at is None:
            S[0, 2] = S[2, 0] = rel * scale
            return S
        S = np.repeat(S[None], 4, 0)
        S[at - 1, 1, 2] = S[at - 1, 2, 1] = rel * scale
        return S

    for rel in (1e-4, 1e-6, 2e-9):
        tail = (" correlates the observation noise of agents {} and {}; the model needs each agent's noise "
                "independent of the others' (set the cross-agent blocks to zero)")
        with pytest.raises(ProblemError) as e:
            make_problem(Sigma_obs=noise(rel), **kw)
        assert str(e.value) == (f"Sigma_obs: not block diagonal across agents: row 1, column 3 = {rel * scale:.6g}"
                                + tail.format(1, 3)), (rel, str(e.value))
        with pytest.raises(ProblemError) as e:
            make_problem(Sigma_obs=noise(rel, at=3), **kw)
        assert str(e.value) == (f"Sigma_obs at time 3: not block diagonal across agents: row 2, column 3 = "
                                f"{rel * scale:.6g}" + tail.format(2, 3)), (rel, str(e.value))
        with pytest.raises(ProblemError) as e:
            jcco_jax.from_matrices(kw["A"], kw["B"], kw["E"], control_dims=[1, 1, 1], obs_dims=[1, 1, 1],
                                   W=np.eye(3), V=noise(rel), Q=np.eye(3), R=np.eye(3), Sigma_1=np.eye(3), horizon=4)
        assert str(e.value).startswith(f"V: not block diagonal across agents: row 1, column 3 = {rel * scale:.6g} ")
        assert "\n" not in str(e.value)
    for rel in (1e-15, 5e-10):
        for S in (noise(rel), noise(rel, at=3)):
            p = make_problem(Sigma_obs=S, **kw)
            kept = np.diag([1.0, 0.5, 0.25]) * scale
            np.testing.assert_array_equal(np.asarray(p.params.Sigma_obs), np.repeat(kept[None], 4, 0))


def test_issue_habits_are_handled_or_refused_in_one_line():
    """A python-control user's habits: a joint B, a 1-D column of B, make_problem with
    no time axis; each gives the same problem as the careful form or one line saying what to do."""
    A = 0.9 * np.eye(3)
    E = [np.array([[1.0, 1.0, 0.0]]), np.array([[0.0, 1.0, 1.0]]), np.array([[1.0, 0.0, 1.0]])]
    kw = dict(A=A, E=E, Sigma_0=np.eye(3), Sigma_obs=[np.eye(1)] * 3, Q1=np.eye(3), Q2=np.eye(3), Sigma_1=np.eye(3),
              baseline={"structure": "one_step_delay"}, alpha=0.1, horizon=5)
    with pytest.raises(ProblemError) as e:
        time_invariant_problem(B=np.eye(3), **kw)
    assert str(e.value) == ("B: expected one matrix per agent (a list); for joint matrices with per-agent "
                            "partitions use jcco_jax.from_matrices(..., control_dims=..., obs_dims=...)")
    columns = time_invariant_problem(B=[np.eye(3)[:, i] for i in range(3)], **kw)         # 1-D columns
    matrices = time_invariant_problem(B=[np.eye(3)[:, i:i + 1] for i in range(3)], **kw)
    chex.assert_trees_all_equal(columns.params, matrices.params)
    rows = time_invariant_problem(B=[np.eye(3)[:, i] for i in range(3)], **dict(kw, E=[e[0] for e in E]))
    chex.assert_trees_all_equal(rows.params, matrices.params)
    joint = dict(A=A, B=np.eye(3), E=np.vstack(E), Sigma_1=np.eye(3), Sigma_0=np.eye(3), Sigma_obs=np.eye(3),
                 Q1=np.eye(3), Q2=np.eye(3), obs_dims=[1, 1, 1], control_dims=[1, 1, 1], baseline="one_step_delay",
                 alpha=0.1)
    with pytest.raises(ProblemError) as e:
        make_problem(**joint)
    assert str(e.value) == ("horizon: no argument has a time axis (every matrix stands for every time): "
                            "give horizon=H")
    chex.assert_trees_all_equal(make_problem(horizon=5, **joint).params, matrices.params)
    # one argument with a time axis sets the horizon; the others must agree
    chex.assert_trees_all_equal(make_problem(**dict(joint, A=np.repeat(A[None], 5, 0))).params, matrices.params)
    with pytest.raises(ProblemError) as e:
        make_problem(**dict(joint, A=np.repeat(A[None], 5, 0), Q1=np.repeat(np.eye(3)[None], 5, 0)))
    assert str(e.value) == ("Q1: expected 6 (H + 1) matrices along the time axis, got 5 "
                            "(the horizon H = 5 was taken from A)")


CONSTRUCTOR_MISTAKES = [
    (dict(B=np.ones((3, 2))), "B: expected a 3x3 matrix, got shape (3, 2): 2 columns, but control_dims [1, 1, 1] "
                              "sum to 3"),
    (dict(B=np.ones(3)), "B: expected a 3x3 matrix, got shape (3,): rows: the state dimension is 3, from A of shape (3, 3); "
                         "columns: control_dims [1, 1, 1] sum to 3"),
    (dict(C=np.ones((2, 3))), "C: expected a 3x3 matrix, got shape (2, 3): 2 rows, but obs_dims [1, 1, 1] sum to 3"),
    (dict(V=np.ones(3)), "V: expected a 3x3 covariance matrix, got a vector of shape (3,) "
                         "(for independent components write np.diag(v))"),
    (dict(V=-np.eye(3)), "V (every time), agent 1: matrix is not positive semidefinite (smallest eigenvalue -1)"),
    (dict(W=np.eye(2)), "W: expected a 3x3 matrix, got shape (2, 2): 2 rows and 2 columns, but "
                        "the state dimension is 3, from A of shape (3, 3)"),
    (dict(A=np.ones((3, 2))), "A: expected a square matrix, or one per time (H, dx, dx), got shape (3, 2)"),
    (dict(A=np.ones((2, 3, 3, 3))), "A: expected a square matrix, or one per time (H, dx, dx), got shape (2, 3, 3, 3)"),
    (dict(A=[[1.0, 0.0], [0.0]]), "A: expected an array of numbers, got [[1.0, 0.0], [0.0]]"),
    (dict(A=np.full((3, 3), np.nan)), "A: entries must be finite"),
    (dict(Q=np.eye(3) + np.eye(3, k=1)), "Q (every time): matrix is not symmetric"),
    (dict(Q=np.eye(3) - 2), "Q (every time): matrix is not positive semidefinite (smallest eigenvalue -5)"),
    (dict(control_dims=[1, 1, 2]), "B: expected a 3x4 matrix, got shape (3, 3): 3 columns, but control_dims "
                                   "[1, 1, 2] sum to 4"),
    (dict(control_dims=[1, 1]), "control_dims: expected 3 integers (one per agent, as obs_dims), got 2"),
    (dict(obs_dims=[1, 0, 2]), "obs_dims: expected one integer >= 1 per agent, got [1, 0, 2]"),
    (dict(obs_dims="abc"), "obs_dims: expected one integer >= 1 per agent, got ['a', 'b', 'c']"),
    (dict(baseline="one_step_dely"), "baseline.structure: unknown structure 'one_step_dely'; did you mean "
                                     "'one_step_delay'? (expected one of one_step_delay, "
                                     "one_direction_one_step_delay, single_controller, turn_based, or a release "
                                     "table)"),
    (dict(baseline=3), "baseline: expected a structure name or an object such as {'structure': "
                       "'one_step_delay'}, got int"),
    (dict(alpha="cheap"), "alpha: expected a finite number >= 0 or one per agent, got \"cheap\""),
    (dict(alpha=None), "alpha: expected a finite number >= 0 or one per agent, got null"),
    (dict(alpha=-0.5), "alpha: expected a finite number >= 0 or one per agent, got -0.5"),
    (dict(alpha=[0.1, 0.2]), "communication.cost_per_element: expected 3 numbers (one per agent), got 2"),
    (dict(horizon=2.5), "horizon: must be an integer >= 1, got 2.5"),
    (dict(Q_final=np.eye(2)), "Q_final: expected the shape of Q (3, 3), got (2, 2)"),
]


@pytest.mark.parametrize("change,line", CONSTRUCTOR_MISTAKES, ids=[m[1][:30] for m in CONSTRUCTOR_MISTAKES])
def test_from_matrices_mistakes_are_one_line(change, line):
    kw = dict(A=0.9 * np.eye(3), B=np.eye(3), C=np.ones((3, 3)) + np.eye(3), control_dims=[1, 1, 1],
              obs_dims=[1, 1, 1], W=np.eye(3), V=np.eye(3), Q=np.eye(3), R=np.eye(3), Sigma_1=np.eye(3), horizon=4)
    kw.update(change)
    A, B, C = kw.pop("A"), kw.pop("B"), kw.pop("C")
    with pytest.raises(ProblemError) as e:
        jcco_jax.from_matrices(A, B, C, **kw)
    assert str(e.value) == line


GARBAGE = [None, "x", [1, [2]], {"a": 1}, np.full((3, 3), np.inf), np.ones((3, 3, 3, 3)), 1.0, [], object()]


def test_no_bare_exception_from_any_constructor():
    """Every argument of every constructor, replaced by each kind of garbage: a ProblemError
    (one line) or a valid problem, never another exception."""
    base = dict(A=0.9 * np.eye(3), B=np.eye(3), C=np.ones((3, 3)) + np.eye(3), control_dims=[1, 1, 1],
                obs_dims=[1, 1, 1], W=np.eye(3), V=np.eye(3), Q=np.eye(3), R=np.eye(3), Sigma_1=np.eye(3), horizon=4,
                baseline="one_step_delay", alpha=0.1, Q_final=None, name="")
    mk = dict(A=0.9 * np.eye(3), B=np.eye(3), E=np.ones((3, 3)) + np.eye(3), Sigma_1=np.eye(3), Sigma_0=np.eye(3),
              Sigma_obs=np.eye(3), Q1=np.eye(3), Q2=np.eye(3), obs_dims=[1, 1, 1], control_dims=[1, 1, 1],
              baseline="one_step_delay", alpha=0.1, horizon=4, name="")
    ti = dict(A=0.9 * np.eye(3), B=[np.eye(3)[:, i] for i in range(3)], E=[np.ones(3)] * 3, Sigma_0=np.eye(3),
              Sigma_obs=[1.0] * 3, Q1=np.eye(3), Q2=np.eye(3), Sigma_1=np.eye(3), baseline="one_step_delay",
              alpha=0.1, horizon=4, Q1_final=None, name="")
    ss = dict(inputs=[0, 1, 2], outputs=[0, 1, 2], W=np.eye(3), V=np.eye(3), Q=np.eye(3), R=np.eye(3),
              Sigma_1=np.eye(3), horizon=3, baseline="one_step_delay", alpha=0.1, Q_final=None, name=None)

    def fm(**k):
        return jcco_jax.from_matrices(k.pop("A"), k.pop("B"), k.pop("C"), **k)

    calls = [(fm, base), (make_problem, mk), (time_invariant_problem, ti),
             (lambda **k: jcco_jax.from_statespace(_plant(), **k), ss)]
    tried = 0
    for fn, kw in calls:
        for key in kw:
            for bad in GARBAGE:
                try:
                    fn(**dict(kw, **{key: bad}))
                except ProblemError as e:
                    assert "\n" not in str(e) and str(e)
                tried += 1
    assert tried == len(GARBAGE) * sum(len(kw) for _, kw in calls)


# ----------------------------------------------------------------------------- the gains back


# the paper's printed observation form g^{a,*} (gain on Y_{agent,time}), three decimals
PAPER_OBSERVATION = {
    (1, 1): {(1, 1): -0.410}, (2, 1): {(1, 1): -0.219, (2, 1): -0.292},
    (1, 2): {(1, 1): -0.002, (2, 1): -0.003, (1, 2): -0.196, (2, 2): -0.200},
    (2, 2): {(1, 1): -0.004, (2, 1): -0.006, (2, 2): -0.410},
}


def _simulate(K, Y):
    """U (m, H, du) of the controller K on observation paths Y (m, H, dy), plain NumPy."""
    m, H, _ = Y.shape
    xi = np.zeros((m, K.A.shape[1]))
    U = []
    for h in range(H):
        U.append(xi @ K.C[h].T + Y[:, h] @ K.D[h].T)
        xi = xi @ K.A[h].T + Y[:, h] @ K.B[h].T
    return np.stack(U, axis=1)


def test_policy_gains_are_the_papers(paper):
    """The controller's response to a unit observation is the paper's printed gain of every
    agent, time and observation (zero where the paper prints no term)."""
    sol = jcco_jax.solve(paper, policy=False)                    # the recursion only (compile time)
    K = jcco_jax.policy_gains(sol)
    H, dy = paper.horizon, 2
    chex.assert_shape([K.A, K.B, K.C, K.D], [(H, None, None), (H, None, dy), (H, 2, None), (H, 2, dy)])
    assert K.A.dtype == np.float64 and abs(K.control_cost - 45.947440) < 5e-7
    U = _simulate(K, np.eye(H * dy).reshape(H * dy, H, dy))      # path c: Y = e_c (time-major)
    for (i, h), terms in PAPER_OBSERVATION.items():
        for j in (1, 2):
            for t in (1, 2):
                got = U[(t - 1) * dy + (j - 1), h - 1, i - 1]
                assert round(got, 3) == terms.get((j, t), 0.0), ((i, h), (j, t), got)
    # the same controller from the problem and the schedule's bits
    again = jcco_jax.policy_gains(paper, sol.bits)
    chex.assert_trees_all_close(again.D, K.D, atol=1e-12)
    with pytest.raises(ProblemError, match=r"^bits: a Problem needs its schedule's bits"):
        jcco_jax.policy_gains(paper)
    with pytest.raises(ProblemError, match=r"^policy_gains: expected a Solution or a Problem, got dict$"):
        jcco_jax.policy_gains({})


def test_policy_gains_closed_loop_cost_by_monte_carlo(paper):
    """The controller run on the true system (NumPy, 40,000 paths) costs the optimal control
    cost c~_0 to within four standard errors, and the no-sharing controller, run on the same
    paths, is detected as worse (paired difference beyond 6 SE of the difference)."""
    sol = jcco_jax.solve(paper, policy=False)
    P = paper.params
    m, H = 40_000, paper.horizon

    def simulate(K):
        rng = np.random.default_rng(20)                       # the same paths for every controller
        x = rng.normal(0.0, np.sqrt(P.Sigma_1[0, 0]), (m, 1))
        xi = np.zeros((m, K.A.shape[1]))
        cost = np.zeros(m)
        for h in range(H):
            noise = rng.normal(size=(m, 2)) * np.sqrt(np.diagonal(P.Sigma_obs[h]))
            y = x @ P.E[h].T + noise
            u = xi @ K.C[h].T + y @ K.D[h].T
            xi = xi @ K.A[h].T + y @ K.B[h].T
            cost += np.einsum("mi,ij,mj->m", x, P.Q1[h], x) + np.einsum("mi,ij,mj->m", u, P.Q2[h], u)
            x = x @ P.A[h].T + u @ P.B[h].T + rng.normal(0.0, np.sqrt(P.Sigma_0[h, 0, 0]), (m, 1))
        return cost + np.einsum("mi,ij,mj->m", x, P.Q1[H], x)

    cost = simulate(jcco_jax.policy_gains(sol))
    se = cost.std() / np.sqrt(m)
    assert abs(cost.mean() - sol.control_cost) < 4 * se, (cost.mean(), sol.control_cost, se)
    none = simulate(jcco_jax.policy_gains(paper, np.zeros(len(sol.bits), int)))
    d = none - cost
    se_d = d.std() / np.sqrt(m)
    exact = 46.41 - sol.control_cost                          # the paper's no-sharing cost 46.410
    assert 6 * se_d < exact, (exact, se_d)                    # detectable
    assert abs(d.mean() - exact) < 4 * se_d, (d.mean(), exact, se_d)


# ----------------------------------------------------------------------------- what the user sees


def test_mistakes_through_the_command_line(capsys, tmp_path):
    """Each mistake of the tests above in a file, as `jcco solve` and `jcco check` print it."""
    good = json.loads(TWO_AGENTS.read_text())
    cases = [
        (dict(good, comunication=good["communication"]), "communication",
         "comunication: unknown key (did you mean 'communication'?)"),
        (dict(good, A=[good["A"]] * 3 + [[[1.0, 0.0]]]), None, "A at time 4: expected a 2x2 matrix, got 1 rows"),
        (dict(good, Sigma_obs=[[[[1.0]], [[2.0]]]] * 3 + [[[[1.0]], [[2.0, 0.1]]]]), None,
         "Sigma_obs at time 4, agent 2: expected a 1x1 matrix, row 1 has 2 entries"),
        (dict(good, baseline={"structure": "one_step"}), None,
         "baseline.structure: unknown structure 'one_step'; did you mean 'one_step_delay'? (expected one of "
         "one_step_delay, one_direction_one_step_delay, single_controller, turn_based, or a release table)"),
        (dict(good, B=[[1.0, 0.0], [0.0, 1.0]]), None,
         "B: expected one matrix per agent (a list of 2), or one such list per time; got a single matrix (split "
         "the joint matrix per agent, or build the problem with jcco_jax.from_matrices)"),
    ]
    for d, drop, line in cases:
        d = dict(d)
        if drop:
            del d[drop]
        f = tmp_path / "p.json"
        f.write_text(json.dumps(d))
        for cmd in ("solve", "check"):
            code, out, err = run(capsys, cmd, f)
            assert (code, out, err) == (2, "", f"jcco: error: {line}\n"), cmd


def _own_state_problem(H=3, E=np.eye(3)):
    """A newcomer's natural system: each agent measures and moves its own state."""
    return jcco_jax.from_matrices(0.9 * np.eye(3), np.eye(3), E, control_dims=[1, 1, 1], obs_dims=[1, 1, 1],
                                  W=np.eye(3), V=np.eye(3), Q=np.eye(3), R=np.eye(3), Sigma_1=np.eye(3), horizon=H,
                                  alpha=0.1)


CHECK_OWN_STATE = """\
Assumption 1 (information evolution)   holds
Assumption 2 (useless actions unused)  holds
Assumption 3 (non-degeneracy)          FAILS
    why:     breaks Assumption 3: B_{1,1} != 0 but E_{-1,2} B_{1,1} = 0 (no other agent observes its
             effect at time 2)
    meaning: Assumption 3 asks that whenever an agent's control acts (B_{i,h} != 0, h < H), some
             other agent's observation at h+1 responds to it (E_{k,h+1} B_{i,h} != 0 for some k !=
             i). Here no other agent sees the effect of the control of agent 1 at times 1-2; agent 2
             at times 1-2; agent 3 at times 1-2. An action nobody else observes could be used to
             signal through sharing, and the optimal strategy may then be nonlinear (the paper's
             Lemma 3).
    to fix:  let another agent measure a state that agent 1's control moves (state component 1, the
             nonzero rows of B_{1,h}): e.g. give agent 2's E a nonzero entry in column 1 (each agent
             also measuring a neighbour's state), or let agent 1's control also move a state another
             agent measures; an agent that does not act at a time should have B = 0 there; the same
             for every agent listed
partial nestedness (baseline)          holds
1 of 4 conditions fail: jcco solve refuses this problem (docs/conditions.md)
"""


def test_check_explains_and_its_fix_works(capsys, tmp_path):
    """`jcco check` on the issue's system: the reason, what Assumption 3 means with every agent
    and time, and the change; making the change (each agent also measuring the state of the
    agent before it) satisfies every condition."""
    f = tmp_path / "own.json"
    jcco_jax.save_problem(_own_state_problem(), f)
    code, out, err = run(capsys, "check", f)
    assert (code, err) == (2, "") and out == CHECK_OWN_STATE
    assert max(len(line) for line in out.splitlines()) <= 104
    code, out, err = run(capsys, "solve", f)
    assert (code, out) == (2, "") and err == ("jcco: error: breaks Assumption 3: B_{1,1} != 0 but E_{-1,2} B_{1,1} = 0 "
                                              "(no other agent observes its effect at time 2)\n")
    ring = np.eye(3) + 0.5 * np.roll(np.eye(3), -1, axis=1)          # agent k also sees state k-1
    assert ring[1, 0] == 0.5                                         # agent 2's E, column 1: the fix
    jcco_jax.save_problem(_own_state_problem(E=ring), f)
    code, out, _ = run(capsys, "check", f)
    assert code == 0 and out.splitlines()[-1] == "all conditions hold: jcco solve accepts this problem"


def test_check_explains_partial_nestedness():
    """Witsenhausen's counterexample (the paper's Lemma 1) as a problem: the explanation names
    the actor, the influenced agent and the late observation; releasing it as the fix says
    makes the problem partially nested."""
    from test_structure import _witsenhausen
    pn = {c.name: c for c in jcco_jax.check_conditions(_witsenhausen())}["partial nestedness (baseline)"]
    assert pn.explanation == (
        "Partial nestedness asks that whoever is influenced by an action knows what the actor knew when it acted. "
        "Agent 1's control at time 1 reaches agent 2's observation at time 2 (through B_{1,1}, the dynamics and "
        "E_{2,2}), but agent 2 at time 2 does not know agent 1's observations at time 1: the baseline releases "
        "Y_{1,1} never within the horizon. Without it the optimal strategy may be nonlinear (Witsenhausen's "
        "counterexample, the paper's Lemma 1).")
    assert pn.fix.startswith("release agent 1's observations up to time 1 by time 2 (a release time <= 2 for "
                             "Y_{1,1} in the baseline")
    fixed = _witsenhausen(release_y11=2)
    assert all(c.holds and c.explanation == c.fix == "" for c in jcco_jax.check_conditions(fixed))


def _snippets():
    text = OWN_SYSTEM.read_text()
    parts = re.split(r"^# --- (.+?) -+$", text, flags=re.M)
    return {parts[k]: parts[k + 1] for k in range(1, len(parts), 2)}


def test_own_system_snippets_run_as_written(tmp_path, monkeypatch, capsys):
    """The README's two "your own system" snippets (examples/own_system.py), each run on its
    own as written; they describe the same plant, so they print the same optimum."""
    snippets = _snippets()
    assert list(snippets) == ["from NumPy", "from python-control"]
    for name, code in snippets.items():
        lines = [x for x in code.strip().splitlines()]
        assert len(lines) <= 22, (name, len(lines))
    monkeypatch.chdir(tmp_path)
    numpy_globals, control_globals = {}, {}
    exec(compile(snippets["from NumPy"], "own_system.py (NumPy)", "exec"), numpy_globals)
    out = capsys.readouterr().out.splitlines()
    assert out[:4] == [f"{c}: holds" for c in ("Assumption 1 (information evolution)",
                                                "Assumption 2 (useless actions unused)",
                                                "Assumption 3 (non-degeneracy)", "partial nestedness (baseline)")]
    total = re.match(r"J = (\S+) \(control", out[4]).group(1)
    saved = jcco_jax.load_problem(tmp_path / "my_system.json")
    assert saved.horizon == 6 and saved.agents == 3
    chex.assert_trees_all_equal(saved.params, numpy_globals["problem"].params)
    assert (tmp_path / "my_system.json").stat().st_size < 2000              # the shorthand: 1.3 KB
    exec(compile(snippets["from python-control"], "own_system.py (python-control)", "exec"), control_globals)
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 1 and out[0].startswith(f"J = {total}; state after 6 steps: [")
    pc = control_globals["problem"]
    chex.assert_trees_all_equal(pc.params, saved.params)                     # the same plant both ways
    assert pc.name == "chain" and control_globals["K"].A.shape[0] == 6


def test_a_shape_mistake_names_both_sides_of_the_disagreement():
    """A mistyped 3x3 A (the system has 2 states): the message on B says that its rows
    disagree with the state dimension, and that the state dimension came from A."""
    kw = dict(control_dims=[1, 1], obs_dims=[1, 1], W=np.eye(2), V=np.eye(2), Q=np.eye(2), R=np.eye(2),
              Sigma_1=np.eye(2), horizon=3)
    with pytest.raises(ProblemError) as e:
        jcco_jax.from_matrices(0.9 * np.eye(3), np.eye(2), np.eye(2), **kw)
    assert str(e.value) == ("B: expected a 3x2 matrix, got shape (2, 2): 2 rows, but the state dimension is 3, "
                            "from A of shape (3, 3)")
    with pytest.raises(ProblemError) as e:                       # the per-time form names the time too
        jcco_jax.from_matrices(np.repeat(0.9 * np.eye(2)[None], 3, 0), np.eye(2), np.ones((3, 2)), **kw)
    assert str(e.value) == "C: expected a 2x2 matrix, got shape (3, 2): 3 rows, but obs_dims [1, 1] sum to 2"
    with pytest.raises(ProblemError) as e:
        jcco_jax.time_invariant_problem(A=0.9 * np.eye(3), B=[np.ones((2, 1)), np.ones((3, 1))], E=[np.ones(3)] * 2,
                                        Sigma_0=np.eye(3), Sigma_obs=[1.0, 1.0], Q1=np.eye(3), Q2=np.eye(2),
                                        Sigma_1=np.eye(3), baseline="one_step_delay", alpha=0.1, horizon=3)
    assert str(e.value) == ("B, agent 1: expected a 3xd matrix, got shape (2, 1): 2 rows, but the state "
                            "dimension is 3, from A of shape (3, 3)")
    with pytest.raises(ProblemError) as e:
        jcco_jax.time_invariant_problem(A=0.9 * np.eye(2), B=[np.ones((2, 1))] * 2, E=[np.ones((2, 2)), np.ones(2)],
                                        Sigma_0=np.eye(2), Sigma_obs=[1.0, np.eye(2)], Q1=np.eye(2), Q2=np.eye(3),
                                        Sigma_1=np.eye(2), baseline="one_step_delay", alpha=0.1, horizon=3)
    assert str(e.value) == ("Sigma_obs, agent 2: expected a 1x1 matrix, got shape (2, 2): 2 rows and 2 columns, but "
                            "d_y^2 is 1, the rows of E, agent 2")
