"""Closed-loop communication: Algorithm 1 on the message-history tree against the open-loop
optimum (decomposition and exhaustive), and Monte Carlo of closed-loop rules on the true system."""

import json

import numpy as np
import pytest

import jcco_jax
from jcco_jax.cli import main
from jcco_jax.closed_loop import closed_loop_solve, simulate_closed_loop
from problems import random_problem

CASES = [("one_step_delay", dict(n=2, H=3)), ("one_direction_one_step_delay", dict(n=2, H=3)),
         ("single_controller", dict(n=2, H=3, delay=2)), ("turn_based", dict(n=2, H=3))]


@pytest.mark.parametrize("structure,kw", CASES, ids=[c[0] for c in CASES])
def test_algorithm1_equals_open_loop_optimum(structure, kw):
    p = random_problem(np.random.default_rng(11), structure, alpha=0.05, **kw)
    r = closed_loop_solve(p)
    ex = jcco_jax.exhaustive_search(p)
    assert not r.depends_on_common_information and r.quadratic_deviation <= 1e-12
    assert r.method == "message-history tree" and r.histories >= jcco_jax.compile_structure(p).horizon
    assert r.total_cost == pytest.approx(ex.best_total, rel=1e-10)        # never above, here equal
    assert r.total_cost == pytest.approx(r.open_loop_total, rel=1e-10)
    info = jcco_jax.compile_structure(p)
    assert info.is_valid_bits(r.bits)
    tot = jcco_jax.schedule_costs(p, r.bits[None])[0] + r.bits @ info.layout.option_cost
    assert tot == pytest.approx(r.total_cost, rel=1e-10)
    if structure == "single_controller":   # collapsing histories to sigma-states gives the same optimum
        c = closed_loop_solve(p, max_histories=0)
        assert c.method == "sigma-state dynamic program" and c.total_cost == pytest.approx(r.total_cost, rel=1e-10)


def test_monte_carlo_of_rules(paper):
    """Simulated on the true system: the optimal rule attains the certified optimum, and
    hand-written rules that react to the common estimate do not beat it."""
    r = closed_loop_solve(paper)
    info = jcco_jax.compile_structure(paper)
    n = 40_000
    opt = simulate_closed_loop(paper, lambda h, xm, hist: r.rule.get((h, hist), ()), samples=n, seed=1)
    assert abs(opt.mean - r.total_cost) < 4 * opt.stderr
    assert opt.communication == pytest.approx(0.4)

    def threshold(c):
        def rule(h, xm, hist):
            shared = {(info.options[o].agent, info.options[o].label_time) for o in hist}
            if abs(xm[0]) <= c:
                return ()
            return tuple(o for o, op in enumerate(info.options)
                         if op.share_time == h and (op.agent, op.label_time) not in shared)
        return rule

    for rule in (threshold(0.2), threshold(0.05), lambda h, xm, hist: ()):
        mc = simulate_closed_loop(paper, rule, samples=n, seed=2)
        assert mc.mean > r.total_cost - 4 * mc.stderr
    none = simulate_closed_loop(paper, lambda h, xm, hist: (), samples=n, seed=3)
    exact_none = jcco_jax.schedule_costs(paper, np.zeros((1, 4)))[0]
    assert abs(none.mean - exact_none) < 4 * none.stderr


def test_rule_errors(paper):
    with pytest.raises(jcco_jax.ProblemError, match="rule: option"):
        simulate_closed_loop(paper, lambda h, xm, hist: (0,), samples=10)     # option 0 shares at time 1 only


def test_cli_closed_loop(capsys, paper_path):
    assert main(["solve", str(paper_path), "--json", "--closed-loop"]) == 0
    ans = json.loads(capsys.readouterr().out)
    cl = ans["closed_loop"]
    assert cl["depends_on_common_information"] is False
    assert cl["total_cost"] == pytest.approx(ans["optimal"]["total_cost"], rel=1e-10)
    first = [e for e in cl["rule"] if e["time"] == 1 and e["history"] == []][0]
    assert first["share"] == [{"agent": 1, "label_time": 1, "share_time": 1}]
    assert main(["solve", str(paper_path), "--closed-loop"]) == 0
    assert "does not depend on the common information" in capsys.readouterr().out


def test_value_functions_match_monte_carlo(paper):
    """Algorithm 1's values (constant part of V_{h^-} + cost so far) of every history of the first
    two times, against Monte Carlo of "follow this history, then the optimal rule"."""
    r = closed_loop_solve(paper)
    info = jcco_jax.compile_structure(paper)
    branches = [(k, v) for k, v in r.branch_values.items() if k[0] <= 2]
    assert len(branches) == 1 + 4          # the root and the 4 message choices at time 1
    for (h, hist), value in branches:
        def rule(t, xm, past, hist=hist):
            if t < h:
                return tuple(o for o in hist if info.options[o].share_time == t)
            return r.rule[(t, past)]
        mc = simulate_closed_loop(paper, rule, samples=20_000, seed=h + len(hist))
        assert abs(mc.mean - value) < 4 * mc.stderr, (hist, mc, value)
    assert min(v for (h, _), v in branches if h == 2) == pytest.approx(r.total_cost, rel=1e-12)


def _common_labels(p, info, bits, h, last):
    """Observation labels common at time h: the baseline and the shares of times <= last."""
    base = {(i, t) for i in range(1, p.agents + 1) for t in range(1, h + 1)
            if p.release[i - 1][t - 1] is not None and p.release[i - 1][t - 1] <= h}
    return sorted(base | {(o.agent, o.label_time) for x, o in zip(bits, info.options) if x and o.share_time <= last})


def _closed_loop_paths(p, bits, xi):
    """Y, U (s, H*dy), (s, H*du) of the primitive samples xi under the schedule's optimal
    observation-form strategy, solved in closed loop independently of the library's filter."""
    from reference import primitives

    S, Xmap, Bmap, Ymap, YB = primitives(p)
    G = jcco_jax.optimal_policy(p, bits)[0].G_obs
    G0 = np.linalg.solve(np.eye(G.shape[0]) - G @ YB, G)            # U = G0 Y^0
    U = xi @ Ymap.T @ G0.T
    return xi @ Ymap.T + U @ YB.T, U


def _yrows(p, labels):
    dy = sum(p.obs_dims)
    cy = np.concatenate([[0], np.cumsum(p.obs_dims)]).astype(int)
    return [(t - 1) * dy + j for (i, t) in labels for j in range(cy[i - 1], cy[i])]


def test_two_phase_beliefs_match_dense_conditioning():
    """Theta and Sigma at h^- and h^+ of every message history, on paths driven by the optimal
    strategy, against dense joint-Gaussian conditioning on the common observations."""
    from jcco_jax.closed_loop import two_phase_beliefs
    from reference import dense_belief_covariance, primitives

    p = random_problem(np.random.default_rng(5), "single_controller", n=2, H=3, delay=2, dx=2, dys=[1, 2])
    info = jcco_jax.compile_structure(p)
    H, dy, du = p.horizon, sum(p.obs_dims), sum(p.control_dims)
    S, Xmap, Bmap, Ymap, YB = primitives(p)
    w, V = np.linalg.eigh(S)
    xi = np.random.default_rng(0).standard_normal((3, len(S))) @ (V * np.sqrt(np.clip(w, 0, None))).T
    bits = np.asarray(jcco_jax.index_to_bits(info, np.arange(info.n_schedules)))
    paths = [_closed_loop_paths(p, b, xi) for b in bits]
    bel = two_phase_beliefs(p, bits, np.stack([Y.reshape(3, H, dy) for Y, _ in paths]),
                            np.stack([U.reshape(3, H, du) for _, U in paths]))
    assert bel.Sigma_minus.shape == bel.Sigma_plus.shape == (len(bits), H, info.n_Z, info.n_Z)
    assert bel.Theta_minus.shape == bel.Theta_plus.shape == (len(bits), 3, H, info.n_Z)
    for b, (Y, U), Sm, Sp, Tm, Tp in zip(bits, paths, *bel[2:], *bel[:2]):
        for h in range(1, H + 1):
            Zm = np.vstack([Xmap[h - 1]] + [Ymap[_yrows(p, [lab])] for lab in info.slots[h]])
            Zu = np.vstack([Bmap[h - 1]] + [YB[_yrows(p, [lab])] for lab in info.slots[h]])
            for Sig, Th, last in ((Sm, Tm, h - 1), (Sp, Tp, h)):
                common = _common_labels(p, info, b, h, last)
                ref = dense_belief_covariance(p, info.slots[h], common, h)
                m = ref.shape[0]
                np.testing.assert_allclose(Sig[h - 1][:m, :m], ref, atol=1e-9 * max(1.0, np.abs(ref).max()))
                C = Ymap[_yrows(p, common)]
                gain = Zm @ S @ C.T @ np.linalg.pinv(C @ S @ C.T, rcond=1e-12, hermitian=True) if common else 0 * Zm[:, :0]
                mean = (xi @ C.T) @ gain.T + U @ Zu.T
                np.testing.assert_allclose(Th[:, h - 1, :m], mean, atol=1e-9 * max(1.0, np.abs(mean).max()))
        # sharing can only shrink the covariance: Sigma^+ <= Sigma^-
        assert np.all(np.linalg.eigvalsh(Sm - Sp) > -1e-9)


def test_value_functions_match_conditional_monte_carlo():
    """V_{h^-}(Theta, M_{1:h-1}) and V_{h^+}(Theta, M_{1:h}) of Algorithm 1 at every message history
    of time 2, at the realised common information c and at 0: the expected remaining cost given
    C = c, by Monte Carlo of the optimal rule on the true system with the primitives drawn from
    their conditional law given c (exact conditional sampling)."""
    from jcco_jax.closed_loop import continuation, two_phase_beliefs, value_functions
    from reference import primitives

    p = random_problem(np.random.default_rng(2), "single_controller", n=2, H=3, delay=2, dx=2, alpha=0.02)
    r = closed_loop_solve(p)
    info = jcco_jax.compile_structure(p)
    H, dy, du, h = p.horizon, sum(p.obs_dims), sum(p.control_dims), 2
    P = p.params
    S, Xmap, Bmap, Ymap, YB = primitives(p)
    w, V = np.linalg.eigh(S)
    L = V * np.sqrt(np.clip(w, 0, None))
    rng = np.random.default_rng(7)
    opt_time = np.array([o.share_time for o in info.options])
    hists = sorted(hist for (t, hist) in r.rule if t == h)
    assert len(hists) >= 2
    vf = value_functions(p, np.stack([continuation(info, r, h, hist) for hist in hists]))
    np.testing.assert_allclose(vf.R, np.broadcast_to(vf.R[:1], vf.R.shape), rtol=0, atol=1e-12 * np.abs(vf.R).max())
    values = []
    for k, hist in enumerate(hists):
        bits = continuation(info, r, h, hist)
        for phase, last in (("minus", h - 1), ("plus", h)):
            C = Ymap[_yrows(p, _common_labels(p, info, bits, h, last))]
            Kc = S @ C.T @ np.linalg.pinv(C @ S @ C.T, rcond=1e-12, hermitian=True)
            for scale in (0.0, 2.5):
                c = C @ (scale * (L @ rng.standard_normal(len(S))))
                free = rng.standard_normal((30_000, len(S))) @ L.T
                xi = free + (c - free @ C.T) @ Kc.T                    # xi | C xi = c
                Y, U = _closed_loop_paths(p, bits, xi)
                cost = bits @ (info.layout.option_cost * (opt_time >= (h if phase == "minus" else h + 1)))
                for t in range(h, H + 2):
                    Xt = xi @ Xmap[t - 1].T + U @ Bmap[t - 1].T
                    cost = cost + np.einsum("si,ij,sj->s", Xt, P.Q1[t - 1], Xt)
                for t in range(h, H + 1):
                    Ut = U[:, (t - 1) * du:t * du]
                    cost = cost + np.einsum("si,ij,sj->s", Ut, P.Q2[t - 1], Ut)
                bel = two_phase_beliefs(p, bits, Y[:20].reshape(20, H, dy), U[:20].reshape(20, H, du))
                Th = (bel.Theta_minus if phase == "minus" else bel.Theta_plus)[:, h - 1]
                np.testing.assert_allclose(Th, np.broadcast_to(Th[:1], Th.shape), atol=1e-9 * max(1, np.abs(Th).max()))
                if phase == "plus":     # the prescriptions reproduce the simulated team-optimal actions
                    Z = np.hstack([xi[:20] @ Xmap[h - 1].T + U[:20] @ Bmap[h - 1].T]
                                  + [Y[:20, _yrows(p, [lab])] for lab in info.slots[h]])
                    m = Z.shape[1]
                    u = Th[:, :m] @ vf.Ehat[k, h - 1][:, :m].T + (Z - Th[:, :m]) @ vf.F[k, h - 1][:, :m].T
                    np.testing.assert_allclose(u, U[:20, (h - 1) * du:h * du], atol=1e-9 * max(1, np.abs(u).max()))
                const = (vf.c_minus if phase == "minus" else vf.c_plus)[k, h - 1]
                value = Th[0] @ vf.R[k, h - 1] @ Th[0] + const
                se = cost.std(ddof=1) / np.sqrt(len(cost))
                assert abs(cost.mean() - value) < 4 * se, (hist, phase, scale, cost.mean(), se, value)
                values.append((phase, scale, value))
    assert len({round(v, 6) for ph, sc, v in values if sc > 0}) > 1       # the Theta term is exercised
    # at the root, E[V_{1^-}(Theta_{1^-})] = tr R_1 Cov(Theta_{1^-}) + c_minus is Algorithm 1's optimum
    from reference import dense_belief_covariance
    k = [tuple(continuation(info, r, h, hist)) for hist in hists].index(tuple(r.bits))
    prior = dense_belief_covariance(p, info.slots[1], [], 1)
    m = len(prior)
    cov_theta = prior - bel.Sigma_minus[0][:m, :m]             # Cov(Theta_{1^-}); Sigma_{1^-} is history free
    assert np.vdot(vf.R[k, 0][:m, :m], cov_theta) + vf.c_minus[k, 0] == pytest.approx(r.total_cost, rel=1e-10)


def test_two_phase_and_value_function_inputs_are_one_line_errors(paper):
    from jcco_jax.closed_loop import two_phase_beliefs, value_functions

    for fn in (two_phase_beliefs, value_functions):
        name = fn.__name__
        with pytest.raises(jcco_jax.ProblemError, match=rf"^{name}: bits must be \(4,\)"):
            fn(paper, np.zeros(3))
        with pytest.raises(jcco_jax.ProblemError, match=rf"^{name}: bits must be 0/1"):
            fn(paper, np.full(4, 0.5))                        # relaxed weights are not histories
    q = random_problem(np.random.default_rng(1), "single_controller", n=2, H=3, delay=2)
    twice = np.zeros(jcco_jax.compile_structure(q).n_options)
    twice[list(next(o for o in jcco_jax.compile_structure(q).choice_options if len(o) > 1))] = 1
    for fn in (two_phase_beliefs, value_functions):        # one observation shared at two times
        with pytest.raises(jcco_jax.ProblemError, match=rf"^{fn.__name__}: bits must be 0/1"):
            fn(q, twice)
    with pytest.raises(jcco_jax.ProblemError, match=r"^two_phase_beliefs: Y must be"):
        two_phase_beliefs(paper, np.zeros(4), np.zeros((2, 3)))
    with pytest.raises(jcco_jax.ProblemError, match=r"^two_phase_beliefs: Y and U must be finite"):
        two_phase_beliefs(paper, np.zeros(4), np.full((2, 2), np.nan))
