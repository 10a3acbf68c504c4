"""Stationary JCCO (jcco_jax.stationary): every number against an independent oracle.

Oracles: python-control's dlqr/dlqe (centralized LQG); the NumPy reference (tests/reference.py,
reading the problem files itself) through the growth (J(2H) - J(H)) / H of its finite-horizon
costs (Ho-Chu for no sharing and the optimal schedule, the textbook LQG formula for full
sharing), on a period-2 problem whose A, B, E and noises all vary with the phase and whose
optimum has period 2; Karp's theorem and brute force over periodic schedules (the cycle
search); Monte Carlo on the true system; finite differences (check_grads).  The library's own
finite-horizon optimum (decomposition search) through the same growth is a second route.
"""

import itertools
import json

import jax
import numpy as np
import pytest

import jcco_jax
import reference as R
from jcco_jax.errors import ProblemError
from jcco_jax.problem import make_problem, problem_to_dict, time_invariant_problem
from jcco_jax.stationary import (howard, karp, periodic_params, simulate_stationary, solve_stationary,
                                 stationary_cost, stationary_plan, unroll)
from jcco_jax.cli import main as jcco_main


def _ti(structure, n=2, dx=1, dy=1, du=1, seed=0, alpha=0.1, delay=2, H=4, A_scale=1.0):
    """A random time-invariant problem of a named structure satisfying the paper's conditions."""
    rng = np.random.default_rng(seed)
    A = A_scale * rng.uniform(0.6, 1.1, (dx, dx)) / dx
    B = [rng.uniform(0.5, 1.2, (dx, du)) * rng.choice([-1, 1], (dx, du)) for _ in range(n)]
    if structure == "single_controller":
        B = [B[0]] + [np.zeros((dx, du))] * (n - 1)
    E = [rng.uniform(0.7, 1.3, (dy, dx)) * rng.choice([-1, 1], (dy, dx)) for _ in range(n)]
    G = rng.normal(size=(dx, dx))
    S0 = G @ G.T / dx + 0.3 * np.eye(dx)
    So = [np.eye(dy) * rng.uniform(0.5, 1.5) for _ in range(n)]
    base = {"structure": structure}
    if structure == "single_controller":
        base["delay"] = delay
    if structure == "turn_based":
        # time-invariant B is impossible for turn-based: build a period-n problem by hand below
        raise AssertionError("use _turn_based")
    return time_invariant_problem(A=A, B=B, E=E, Sigma_0=S0, Sigma_obs=So, Q1=np.eye(dx), Q2=np.eye(n * du),
                                  Sigma_1=np.eye(dx), baseline=base, alpha=alpha, horizon=H)


def _turn_based(n=2, dx=1, dy=1, du=1, seed=0, alpha=0.1, H=None):
    """Period n: B_{i,h} = B_i at agent i's turns, and A, E and both noises vary with the phase too."""
    rng = np.random.default_rng(seed)
    H = H or 2 * n
    A = [rng.uniform(0.6, 1.1, (dx, dx)) / dx for _ in range(n)]
    Bi = [rng.uniform(0.5, 1.2, (dx, du)) * rng.choice([-1, 1], (dx, du)) for _ in range(n)]
    E = [np.concatenate([rng.uniform(0.7, 1.3, (dy, dx)) * rng.choice([-1, 1], (dy, dx)) for _ in range(n)])
         for _ in range(n)]
    S0 = []
    for _ in range(n):
        G = rng.normal(size=(dx, dx))
        S0.append(G @ G.T / dx + 0.3 * np.eye(dx))
    So = [np.kron(np.diag(rng.uniform(0.5, 1.5, n)), np.eye(dy)) for _ in range(n)]
    B = np.zeros((H, dx, n * du))
    for h in range(H):
        i = h % n
        B[h][:, i * du:(i + 1) * du] = Bi[i]
    return make_problem(A=np.stack([A[h % n] for h in range(H)]), B=B, E=np.stack([E[h % n] for h in range(H)]),
                        Sigma_1=np.eye(dx), Sigma_0=np.stack([S0[h % n] for h in range(H)]),
                        Sigma_obs=np.stack([So[h % n] for h in range(H)]),
                        Q1=np.repeat(np.eye(dx)[None], H + 1, 0), Q2=np.repeat(np.eye(n * du)[None], H, 0),
                        obs_dims=[dy] * n, control_dims=[du] * n, baseline={"structure": "turn_based"}, alpha=alpha)


def _make(structure, **kw):
    return _turn_based(**kw) if structure == "turn_based" else _ti(structure, **kw)


# ----------------------------------------------------------------------------- centralized


def test_centralized_equals_textbook_lqg():
    """Every observation common at once (release R(i,t) = t): the average cost is the textbook
    LQG value tr(P W) + tr(K'(R + B'PB)K Sigma_filtered), from python-control's dlqr and dlqe."""
    control = pytest.importorskip("control")
    rng = np.random.default_rng(3)
    n, dx, H = 2, 2, 4
    A = np.array([[1.1, 0.3], [-0.2, 0.8]])
    B = [rng.normal(size=(dx, 1)) for _ in range(n)]
    E = [rng.normal(size=(1, dx)) for _ in range(n)]
    W = np.array([[1.0, 0.2], [0.2, 0.5]])
    V = [np.array([[0.7]]), np.array([[1.3]])]
    Q1 = np.array([[2.0, 0.1], [0.1, 1.0]])
    Q2 = np.diag([0.5, 1.5])
    rel = [[t for t in range(1, H + 1)] for _ in range(n)]
    p = time_invariant_problem(A=A, B=B, E=E, Sigma_0=W, Sigma_obs=V, Q1=Q1, Q2=Q2, Sigma_1=np.eye(dx),
                               baseline={"release": rel}, alpha=0.3, horizon=H)
    r = solve_stationary(p)
    Bj, Ej, Vj = np.hstack(B), np.vstack(E), np.diag([0.7, 1.3])
    K, P, _ = control.dlqr(A, Bj, Q1, Q2)
    _, Pp, _ = control.dlqe(A, np.eye(dx), Ej, W, Vj)          # a priori (predicted) covariance
    Sf = Pp - Pp @ Ej.T @ np.linalg.solve(Ej @ Pp @ Ej.T + Vj, Ej @ Pp)
    lqg = np.trace(P @ W) + np.trace(K.T @ (Q2 + Bj.T @ P @ Bj) @ K @ Sf)
    assert r.communication_cost == 0 and r.schedule == ((),)
    assert abs(r.total_cost - lqg) <= 1e-9 * lqg
    assert abs(r.no_sharing.total_cost - lqg) <= 1e-9 * lqg
    np.testing.assert_allclose(-np.asarray(r.controller[0]["common_gain"]), K, rtol=1e-8, atol=1e-10)


# Phase-varying (period 2) data: A, B, E and both noises change with the phase.
_PHASES = dict(A=[[[0.9]], [[1.25]]], B=[[[[1.0]], [[0.7]]], [[[0.8]], [[1.1]]]],
               E=[[[[1.0]], [[0.6]]], [[[0.7]], [[1.3]]]], Sigma_0=[[[1.0]], [[0.4]]],
               Sigma_obs=[[[[0.5]], [[1.5]]], [[[1.2]], [[0.3]]]])


def _periodic_file(H, alpha, phases=_PHASES):
    """The period-2 one-step-delay problem over horizon H, written as a spelled-out file and loaded
    by both sides (tests/problems.py: the reference reads the same file with its own parser)."""
    from problems import write_and_load
    p = len(phases["A"])
    d = {"format": "jcco-problem/1", "name": "period 2", "horizon": H, "agents": 2, "state_dim": 1,
         "obs_dims": [1, 1], "control_dims": [1, 1], "Sigma_1": [[1.0]],
         "Q1": [[[1.0]]] * (H + 1), "Q2": [[[1.0, 0.0], [0.0, 1.0]]] * H,
         "baseline": {"structure": "one_step_delay"}, "communication": {"cost_per_element": alpha}}
    d.update({k: [v[h % p] for h in range(H)] for k, v in phases.items()})
    return write_and_load(d)


def _growth(cost, H):
    """(J(2H) - J(H)) / H of the reference's finite-horizon cost ``cost(problem)``: the boundary
    terms cancel and the rest converges geometrically to the average cost per stage."""
    return (cost(_periodic_file(2 * H, 0.0)) - cost(_periodic_file(H, 0.0))) / H


def test_unroll_reproduces_the_periodic_file_at_every_time():
    """The finite-horizon problem unrolled from a period-2 model has, at every time h, the
    arrays of the spelled-out file at that time (phase (h - 1) mod 2; the file is loaded by both
    sides, tests/problems.py) and its one-step-delay release table, for a longer horizon too."""
    from jcco_jax.stationary import periodic_model
    for H in (4, 7):
        model = periodic_model(_periodic_file(4, 0.05))
        got = unroll(model, H)
        want = _periodic_file(H, 0.05)
        for key in ("A", "B", "E", "Sigma_0", "Sigma_obs", "Q2"):
            np.testing.assert_array_equal(np.asarray(getattr(got.params, key)), np.asarray(getattr(want.params, key)),
                                          err_msg=key)
        np.testing.assert_array_equal(np.asarray(got.params.Q1), np.asarray(want.params.Q1))
        assert got.release == tuple(tuple(t + 1 if t + 1 <= H else None for t in range(1, H + 1)) for _ in range(2))


def test_period_two_optimum_and_averages_against_the_reference():
    """A period-2 problem (A, B, E, Sigma_0, Sigma_obs all alternate) whose optimum has period 2:
    agent 2 shares its observation at phase 2 only (alpha = 0.05).  Every average against the
    NumPy reference, from files it reads itself: no sharing and the optimal schedule by the
    growth (J(12) - J(6)) / 6 of their Ho-Chu costs (measured agreement 6e-8), full sharing
    by the growth (J(200) - J(100)) / 100 of the centralized LQG cost (measured 1e-14); the
    communication costs from the spec's prices (alpha per element of each shared observation)."""
    alpha = 0.05
    r = solve_stationary(_periodic_file(4, alpha))
    assert r.problem_period == 2 and r.period == 2 and r.schedule == ((), (2,))
    no = _growth(lambda q: R.ho_chu(q, {})[0], 6)
    opt = _growth(lambda q: R.ho_chu(q, {(2, t): t for t in range(2, q.horizon + 1, 2)})[0], 6)
    full = _growth(R.centralized_lqg_cost, 100)
    assert abs(r.no_sharing.control_cost - no) <= 2e-7 * no and r.no_sharing.communication_cost == 0
    assert abs(r.no_sharing.total_cost - no) <= 2e-7 * no
    assert abs(r.control_cost - opt) <= 2e-7 * opt
    assert abs(r.communication_cost - alpha * 1 / 2) <= 1e-15          # one element every other stage
    assert abs(r.total_cost - (opt + alpha / 2)) <= 2e-7 * opt
    assert abs(r.full_sharing.control_cost - full) <= 1e-12 * full
    assert abs(r.full_sharing.communication_cost - alpha * 2) <= 1e-15   # both agents, every stage
    assert abs(r.full_sharing.total_cost - (full + 2 * alpha)) <= 1e-12 * full
    # the schedule is optimal: below both constant ones and the other period-2 ones
    assert r.total_cost < min(no, full + 2 * alpha)


def test_no_and_full_sharing_of_a_time_invariant_problem():
    """One-step delay, time invariant: the full-sharing average is the textbook LQG cost
    (python-control's dlqr and dlqe; measured agreement 1e-16) plus alpha n d_y per stage, and the
    no-sharing average is the growth (J(12) - J(6)) / 6 of the NumPy reference's Ho-Chu cost."""
    control = pytest.importorskip("control")
    p = _ti("one_step_delay", n=2, seed=1, alpha=0.1)
    r = solve_stationary(p)
    P = p.params
    A, Bj, Ej, W, Vj, Q1, Q2 = (np.asarray(x[0]) for x in (P.A, P.B, P.E, P.Sigma_0, P.Sigma_obs, P.Q1, P.Q2))
    K, Pc, _ = control.dlqr(A, Bj, Q1, Q2)
    _, Pp, _ = control.dlqe(A, np.eye(len(A)), Ej, W, Vj)
    Sf = Pp - Pp @ Ej.T @ np.linalg.solve(Ej @ Pp @ Ej.T + Vj, Ej @ Pp)
    lqg = np.trace(Pc @ W) + np.trace(K.T @ (Q2 + Bj.T @ Pc @ Bj) @ K @ Sf)
    assert abs(r.full_sharing.control_cost - lqg) <= 1e-12 * lqg
    assert abs(r.full_sharing.communication_cost - 0.1 * 2) <= 1e-15
    assert abs(r.full_sharing.total_cost - (lqg + 0.2)) <= 1e-12 * lqg
    from problems import write_and_load
    d = problem_to_dict(p)

    def at(H):
        e = dict(d, horizon=H)
        e.update({k: [d[k][0]] * H for k in ("A", "B", "E", "Sigma_0", "Sigma_obs", "Q2")})
        e["Q1"] = [d["Q1"][0]] * (H + 1)
        return R.ho_chu(write_and_load(e), {})[0]
    no = (at(12) - at(6)) / 6
    assert abs(r.no_sharing.control_cost - no) <= 3e-9 * no and r.no_sharing.communication_cost == 0


# ----------------------------------------------------------------------------- finite horizon


def _finite_optimum(model, H, tail):
    """Exact finite-horizon optimum (unpruned decomposition search) of the unrolled problem."""
    prob = unroll(model, H)
    return jcco_jax.decomposition_search(prob, prune=False), prob


def _middle_schedule(res, prob, lo, hi):
    info = jcco_jax.compile_structure(prob)
    out = []
    for h in range(lo, hi):
        out.append(tuple(sorted(o.agent for o, b in zip(info.options, res.best_bits)
                                if b and o.label_time == h and o.share_time == h)))
    late = [o for o, b in zip(info.options, res.best_bits) if b and o.share_time != o.label_time
            and lo <= o.share_time < hi]
    return out, late


CASES = [("one_step_delay", dict(n=2)), ("single_controller", dict(n=2, delay=2))]
VEC = [("one_direction_one_step_delay", dict(n=2)), ("turn_based", dict(n=2)), ("one_step_delay", dict(n=2, dx=2, dy=1)),
       ("single_controller", dict(n=2, dx=2, delay=2))]


def _finite_check(structure, kw, H=24, alpha=0.1):
    p = _make(structure, alpha=alpha, **kw)
    r = solve_stationary(p)
    model = r.model
    J1, _ = _finite_optimum(model, H, 0)
    J2, prob2 = _finite_optimum(model, 2 * H, 0)
    rate = (J2.best_total - J1.best_total) / H
    assert abs(rate - r.total_cost) <= 1e-12 * abs(r.total_cost), (rate, r.total_cost)   # measured 6e-16
    L = r.period
    lo = 1 + L * ((H // 2) // L)
    mid, late = _middle_schedule(J2, prob2, lo, lo + L * max(1, 4 // L))
    assert not late                                  # dominance: nothing shared late in the middle
    rots = [tuple(r.schedule[(k + s) % L] for k in range(len(mid))) for s in range(L)]
    assert tuple(mid) in rots, (mid, r.schedule)
    return r, rate


@pytest.mark.parametrize("structure,kw", CASES, ids=[c[0] for c in CASES])
def test_finite_horizon_rate_scalar(structure, kw):
    """(J*(2H) - J*(H)) / H of the exact finite-horizon optimum (the library's decomposition search
    over every schedule: a second route through the library, not an independent oracle; those are
    the tests above) equals the stationary optimum (1e-12 relative at H = 24; measured 6e-16), and
    the middle of the finite optimum repeats its schedule.
    The other structures and the vector cases run as ``slow`` (compilation per horizon)."""
    _finite_check(structure, kw)


@pytest.mark.slow
@pytest.mark.parametrize("structure,kw", VEC, ids=[c[0] for c in VEC])
def test_finite_horizon_rate_other_and_vector(structure, kw):
    _finite_check(structure, kw)


# ----------------------------------------------------------------------------- cycle search


def test_howard_matches_karp_on_random_graphs():
    rng = np.random.default_rng(7)
    for _ in range(30):
        V, k = int(rng.integers(2, 30)), int(rng.integers(1, 4))
        succ = rng.integers(0, V, (V, k))
        w = rng.normal(size=(V, k))
        w[rng.random((V, k)) < 0.2] = np.inf
        w[:, 0] = np.where(np.isfinite(w[:, 0]), w[:, 0], 1.0)     # every node keeps an edge
        res = howard(succ, w)
        assert abs(res.value - karp(succ, w)) < 1e-10
        # the returned cycle is a real cycle with that mean
        c = res.cycle
        ok = [np.isin(c[(j + 1) % len(c)], succ[c[j]]) for j in range(len(c))]
        assert all(ok)


def test_search_against_every_short_periodic_schedule_and_dominance():
    """The cycle search's optimum equals the best of every periodic schedule of period 1 and 2,
    each costed by stationary_cost (its own stationary filter, not the window-state tables),
    and the unpruned search (any share time) finds the same optimum."""
    p = _ti("single_controller", n=2, delay=2, alpha=0.15, seed=2)
    r = solve_stationary(p)
    params = periodic_params(p)
    cost = jax.jit(stationary_cost)
    best = np.inf
    for L in (1, 2):
        for sched in itertools.product([(), (2,)], repeat=L):
            best = min(best, float(cost(params, stationary_plan(p, sched))))
    assert abs(best - r.total_cost) <= 1e-9 * r.total_cost
    assert abs(float(cost(params, stationary_plan(p, r.schedule))) - r.total_cost) <= 1e-9 * r.total_cost
    r2 = solve_stationary(p, prune=False)
    assert abs(r2.total_cost - r.total_cost) <= 1e-9 * r.total_cost
    assert r.no_sharing.total_cost >= r.total_cost - 1e-12 and r.full_sharing.total_cost >= r.total_cost - 1e-12


# ----------------------------------------------------------------------------- Monte Carlo


def test_monte_carlo_of_the_stationary_controller():
    """Cost per stage of the stationary controller on the true system: within 4 standard errors
    (64 chains x 3000 steps, standard error about 0.4% of the cost); the same controller with
    its common gain scaled by 0.8 is detected as worse (> 4 standard errors away), which shows
    the test's power."""
    p = _ti("one_step_delay", n=2, dx=2, seed=5, alpha=0.02, A_scale=1.8)
    r = solve_stationary(p)
    mc = simulate_stationary(r, chains=64, steps=3000, burn_in=300, seed=1)
    assert abs(mc.mean - r.control_cost) <= 4 * mc.stderr, (mc.mean, r.control_cost, mc.stderr)
    bad = simulate_stationary(r, chains=64, steps=3000, burn_in=300, seed=2, common_scale=0.8)
    assert bad.mean - r.control_cost > 4 * bad.stderr


# ----------------------------------------------------------------------------- gradients


def test_gradients_of_the_average_cost():
    from jax.test_util import check_grads

    p = _ti("one_step_delay", n=2, dx=1, seed=4)
    params = periodic_params(p)
    plan = stationary_plan(p, [(1,)])
    f = jax.jit(lambda A, B, E, S0, So, Q1, Q2: stationary_cost(params._replace(
        A=A, B=B, E=E, Sigma_0=S0, Sigma_obs=So, Q1=Q1, Q2=Q2), plan))
    args = (params.A, params.B, params.E, params.Sigma_0, params.Sigma_obs, params.Q1, params.Q2)
    check_grads(f, args, order=1, modes=["rev"], atol=1e-6, rtol=1e-6, eps=1e-5)
    g = jax.grad(lambda a: f(a, *args[1:]))(params.A)
    assert np.all(np.isfinite(np.asarray(g))) and np.max(np.abs(np.asarray(g))) > 0


# ----------------------------------------------------------------------------- refusals


def _ti_simple(**over):
    kw = dict(A=[[1.2]], B=[[[1.0]], [[0.5]]], E=[[[1.0]], [[0.8]]], Sigma_0=[[1.0]], Sigma_obs=[[[1.0]], [[1.0]]],
              Q1=[[1.0]], Q2=np.eye(2), Sigma_1=[[1.0]], baseline={"structure": "one_step_delay"}, alpha=0.1,
              horizon=3)
    kw.update(over)
    return time_invariant_problem(**kw)


@pytest.mark.parametrize("over,msg", [
    (dict(B=[[[0.0]], [[0.0]]]), "(A, B) is not stabilizable: the mode 1.2"),
    (dict(Q1=[[0.0]]), "(A, Q1^{1/2}) is not detectable"),
    (dict(E=[[[0.0]], [[0.0]]]), "(A, E) is not detectable"),
])
def test_existence_failures(over, msg):
    with pytest.raises(ProblemError) as e:
        solve_stationary(_ti_simple(**over))
    s = str(e.value)
    assert s.startswith(msg) and "\n" not in s and "nan" not in s.lower()


def test_non_periodic_file_is_refused_with_key_and_time():
    d = problem_to_dict(_ti_simple(horizon=4))
    d["A"][2] = [[0.5]]
    with pytest.raises(ProblemError, match=r"^A at time 3: differs from A at time 2 \(not periodic"):
        solve_stationary(jcco_jax.problem.problem_from_dict(d))
    d = problem_to_dict(_ti_simple(horizon=4))
    d["E"][3][1] = [[0.3]]
    with pytest.raises(ProblemError, match=r"^E at time 4, agent 2: differs from E at time 3, agent 2"):
        solve_stationary(jcco_jax.problem.problem_from_dict(d))
    # a period-2 file is accepted, with period 2
    d = problem_to_dict(_ti_simple(horizon=4, A=[[0.9]]))
    d["A"][1] = d["A"][3] = [[1.1]]
    assert jcco_jax.stationary.detect_period(jcco_jax.problem.problem_from_dict(d)) == 2
    # a release table that does not repeat
    d = problem_to_dict(_ti_simple(horizon=4))
    d["baseline"] = {"release": [[2, 3, 4, None], [3, 3, 4, None]]}
    with pytest.raises(ProblemError, match=r"^baseline\.release, agent 2, label time 2: release delay 1 differs from 2"):
        solve_stationary(jcco_jax.problem.problem_from_dict(d))


def test_schedule_refusals():
    p = _ti("single_controller", n=2, delay=2)
    with pytest.raises(ProblemError, match=r"^schedule\[0\]: agent 1's observation at phase 1 is common at once"):
        stationary_plan(p, [(1,)])
    with pytest.raises(ProblemError, match=r"^schedule\[0\]: agent 3 is not in 1..2"):
        stationary_plan(p, [(3,)])


# ----------------------------------------------------------------------------- CLI and JSON


def test_cli_json_report_and_output(tmp_path, capsys):
    p = _ti("one_step_delay", n=2, seed=1)
    path = tmp_path / "p.json"
    path.write_text(json.dumps(problem_to_dict(p)))
    out = tmp_path / "ans.json"
    assert jcco_main(["stationary", str(path), "--json", "-o", str(out)]) == 0
    ans = json.loads(capsys.readouterr().out)
    assert ans == json.loads(out.read_text())
    assert ans["format"] == "jcco-stationary/1"
    for k in ("total_cost", "control_cost", "communication_cost", "period", "schedule", "no_sharing",
              "full_sharing", "method"):
        assert k in ans
    assert len(ans["schedule"]) == ans["period"]
    assert abs(ans["total_cost"] - ans["control_cost"] - ans["communication_cost"]) < 1e-12
    assert set(ans["no_sharing"]) >= {"total_cost", "control_cost"}
    assert jcco_main(["stationary", str(path)]) == 0
    rep = capsys.readouterr().out
    assert "optimal schedule, period" in rep and "agent 2" in rep
    bad = tmp_path / "bad.json"
    d = problem_to_dict(_ti_simple(B=[[[0.0]], [[0.0]]]))
    bad.write_text(json.dumps(d))
    assert jcco_main(["stationary", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jcco: error: (A, B) is not stabilizable") and err.count("\n") == 1


@pytest.mark.parametrize("s", [1e-13, 1e13])
def test_stationary_answer_is_the_same_in_any_cost_unit(s):
    """Q1, Q2 and the price times s: the same periodic schedule, every cost times s (1e-12).
    The iterations' stopping rule was relative to max(1, |P|): at s = 1e-13 the Riccati fixed
    point stopped at 1e-2 relative and the solve was refused as not converging."""
    import numpy as np
    A = np.array([[0.9, 0.2, 0.0], [0.1, 0.8, 0.2], [0.0, 0.1, 0.9]])
    C = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.5], [0.5, 0.0, 1.0]])

    def problem(k):
        return jcco_jax.from_matrices(A, np.eye(3), C, control_dims=[1] * 3, obs_dims=[1] * 3, W=0.5 * np.eye(3),
                                      V=np.diag([1.0, 2.0, 1.0]), Q=k * np.eye(3), R=k * np.eye(3),
                                      Sigma_1=np.eye(3), horizon=6, alpha=0.05 * k)
    one, other = jcco_jax.solve_stationary(problem(1.0)), jcco_jax.solve_stationary(problem(s))
    assert other.schedule == one.schedule and other.period == one.period
    for a, b in ((other.total_cost, one.total_cost), (other.control_cost, one.control_cost),
                 (other.no_sharing.total_cost, one.no_sharing.total_cost)):
        assert abs(a / s - b) <= 1e-12 * abs(b), (a / s, b)
