"""The optimal strategy: observation-form gains against Ho-Chu, exact evaluation, information sets;
the recursive form against the dense forms, Ho-Chu and Monte Carlo; the dense size estimate."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax
import jcco_jax.answers
from jcco_jax import compile_structure, optimal_policy
from jcco_jax.schedule import index_to_bits
from jcco_jax.simulate import simulate_costs
from jcco_jax._numerics import as_jax
from problems import random_problem
from reference import ho_chu, information_sets, policy_cost

def shares_of(info, bits):
    return {(o.agent, o.label_time): o.share_time for b, o in zip(bits, info.options) if b}


CASES = [
    dict(structure="one_step_delay", n=2, H=3, dx=2, dys=[1, 2], dus=[2, 1]),
    dict(structure="turn_based", n=3, H=4),
    dict(structure="single_controller", n=2, H=4, delay=2, dx=2, dys=[2, 1]),
    dict(structure="release", n=3, H=3),
    dict(structure="one_direction_one_step_delay", n=2, H=3, dx=2, dys=[2, 2], dus=[1, 2], singular=True),
    dict(structure="release", n=2, H=3, dx=3, dys=[2, 1], singular=True),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c['structure']}{'-singular' if c.get('singular') else ''}")
def test_policy_against_reference(rng, case):
    p = random_problem(rng, **case)
    info = compile_structure(p)
    H, dy, du = p.horizon, sum(p.obs_dims), sum(p.control_dims)
    for bits in np.asarray(index_to_bits(info, rng.choice(info.n_schedules, 4, replace=False))).astype(int):
        pol, c0 = optimal_policy(p, bits)
        ref_cost, ref_G = ho_chu(p, shares_of(info, bits))
        assert c0 == pytest.approx(ref_cost, rel=1e-8)
        # the reported strategy, evaluated exactly and independently, achieves the cost
        assert policy_cost(p, pol.G_obs) == pytest.approx(ref_cost, rel=1e-8)
        if not case.get("singular"):       # unique optimum: the gains themselves agree
            chex.assert_trees_all_close(pol.G_obs, ref_G, atol=1e-8 * max(1.0, np.abs(ref_G).max()))
        # gains only on information variables (labels from the reference's own rule)
        labels = information_sets(p.release, shares_of(info, bits), p.agents, H)
        cu = np.concatenate([[0], np.cumsum(p.control_dims)]).astype(int)
        cy = np.concatenate([[0], np.cumsum(p.obs_dims)]).astype(int)
        for (i, h), L in labels.items():
            allowed = np.zeros(H * dy, bool)
            for (j, t) in L:
                allowed[(t - 1) * dy + cy[j - 1]:(t - 1) * dy + cy[j]] = True
            rows = slice((h - 1) * du + cu[i - 1], (h - 1) * du + cu[i])
            assert np.abs(pol.G_obs[rows][:, ~allowed]).max(initial=0) < 1e-12
        assert pol.leak < 1e-12


def test_expanded_form_substitutes_to_observation_form(rng):
    """Driving the system with the expanded form (actions fed back) gives the same controls."""
    p = random_problem(rng, "turn_based", n=2, H=4, dx=2, dys=[1, 2])
    info = compile_structure(p)
    bits = np.asarray(index_to_bits(info, [info.n_schedules // 2]))[0]
    pol, _ = optimal_policy(p, bits)
    H, dy, du = p.horizon, sum(p.obs_dims), sum(p.control_dims)
    params = as_jax(p.params)
    key = jax.random.PRNGKey(3)
    K = pol.K
    a = simulate_costs(params, K[:, :H * dy].reshape(H, du, H * dy), K[:, H * dy:].reshape(H, du, H * du), key, 64)
    b = simulate_costs(params, pol.G_obs.reshape(H, du, H * dy), np.zeros((H, du, H * du)), key, 64)
    chex.assert_trees_all_close(a, b, rtol=1e-10)


def test_policy_terms_list_information_variables(paper):
    info = compile_structure(paper)
    pol, _ = optimal_policy(paper, [0, 0, 0, 0])
    entries = jcco_jax.policy.policy_terms(paper, [0, 0, 0, 0], pol)
    e = {(x["agent"], x["time"]): x for x in entries}
    # no sharing: agent 2 at time 2 knows Y_{1,1}, Y_{2,1}, U_{1,1}, U_{2,1} (common) and its own Y_{2,2}
    assert [(t["variable"], t["agent"], t["time"]) for t in e[(2, 2)]["expanded_form"]] == [
        ("Y", 1, 1), ("Y", 2, 1), ("U", 1, 1), ("U", 2, 1), ("Y", 2, 2)]
    assert [(t["variable"], t["agent"], t["time"]) for t in e[(1, 1)]["observation_form"]] == [("Y", 1, 1)]
    assert info.n_options == 4


# ----------------------------------------------------------------------------- the recursive form


@pytest.mark.parametrize("case", [CASES[1], CASES[4]], ids=lambda c: f"{c['structure']}{'-singular' if c.get('singular') else ''}")
def test_recursion_matches_dense_form_and_ho_chu(rng, case):
    """On simulated data the recursion's controls equal the dense observation form's; its
    observation form (the Jacobian of the recursion) costs the Ho-Chu optimum exactly."""
    from jcco_jax import policy as P
    p = random_problem(rng, **case)
    info = compile_structure(p)
    H, dy, du = p.horizon, sum(p.obs_dims), sum(p.control_dims)
    bits = np.asarray(index_to_bits(info, [rng.integers(info.n_schedules)]))[0].astype(int)
    pol, c0 = optimal_policy(p, bits)
    rec = P.policy_recursion(p, bits, info=info)
    ref_cost, _ = ho_chu(p, shares_of(info, bits))
    assert float(rec.control_cost) == pytest.approx(ref_cost, rel=1e-8)
    # simulated observation paths of the true system driven by the dense observation form
    m = H * dy                                     # as many paths as unit paths: one compiled batch
    Y = _simulated_observations(p, pol.G_obs, np.random.default_rng(5), m)         # (m, H, dy)
    U_dense = np.einsum("ij,sj->si", pol.G_obs, Y.reshape(m, H * dy)).reshape(m, H, du)
    U_rec = P.batch_controls(rec, Y)
    chex.assert_trees_all_close(U_rec, U_dense, atol=1e-9 * max(1.0, np.abs(U_dense).max()))
    G = P.recursion_gains(rec)
    assert policy_cost(p, G) == pytest.approx(ref_cost, rel=1e-8)
    # filter gains only on what becomes common; private gains only on the agent's own slots
    sl = P.slot_index(info)
    cu = np.concatenate([[0], np.cumsum(p.control_dims)]).astype(int)
    cy = np.concatenate([[0], np.cumsum(p.obs_dims)]).astype(int)
    ct = info.common_time(bits)
    for h in range(1, H + 1):
        for c, idx in enumerate(sl[h - 1]):
            if idx < 0:
                assert np.all(rec.private_gain[h - 1][:, c] == 0)
                continue
            t, j = idx // dy + 1, int(np.searchsorted(cy, idx % dy, side="right"))
            others = np.r_[0:cu[j - 1], cu[j]:du]
            assert np.all(rec.private_gain[h - 1][others, c] == 0)
            if ct[(j, t)] is not None and ct[(j, t)] <= h:              # common by now: no private gain
                assert np.abs(rec.private_gain[h - 1][:, c]).max() < 1e-12
        for j in range(1, p.agents + 1):                                 # Y_{j,h} not common at h: no gain
            if ct[(j, h)] is None or ct[(j, h)] > h:
                assert np.abs(rec.observation[h - 1][:, cy[j - 1]:cy[j]]).max() < 1e-12


def _simulated_observations(p, G_obs, rng, samples):
    """Observations (samples, H, dy) of the true system under U = G_obs Y (NumPy, causal)."""
    P = p.params
    H = P.A.shape[0]
    dy = P.E.shape[1]
    du = P.B.shape[2]
    out = np.zeros((samples, H, dy))

    def draw(S):
        w, V = np.linalg.eigh(S)
        return V @ (np.sqrt(np.clip(w, 0, None)) * rng.normal(size=w.shape))

    for s in range(samples):
        x = draw(P.Sigma_1)
        Y = np.zeros(H * dy)
        for h in range(H):
            Y[h * dy:(h + 1) * dy] = P.E[h] @ x + draw(P.Sigma_obs[h])
            u = G_obs[h * du:(h + 1) * du] @ Y
            x = P.A[h] @ x + P.B[h] @ u + draw(P.Sigma_0[h])
        out[s] = Y.reshape(H, dy)
    return out


def _recursion_paths(p, rec, seed, samples):
    """Per-path control costs (samples,) of the recursion on the true system; the noise depends only
    on the seed (jcco_jax.policy.recursion_costs draws it from the key alone): common random numbers."""
    from jcco_jax import policy as P
    params = jax.tree.map(jnp.asarray, p.params)
    rec = P.PolicyRecursion(*(jnp.asarray(a) for a in rec))
    return np.asarray(_RECURSION_COSTS(params, rec, jax.random.PRNGKey(seed), samples=samples))


PATHS = 100_000
_RECURSION_COSTS = jax.jit(jcco_jax.policy.recursion_costs, static_argnames=("samples",))


def test_recursion_by_paired_monte_carlo(paper, seed):
    """The recursion simulated on the true system (jcco_jax.policy.recursion_costs), paired (common
    random numbers, 100,000 paths) against the recursion of every other schedule of the paper example
    and against the optimum with its private gains dropped (exact excess 1.63): each simulated
    difference equals the exact one (tests/reference.py's policy_cost of the recursion's
    observation form, and the Ho-Chu costs) within 4 SE, and 6 SE of every paired difference is below the difference it must see
    (for the schedules the smallest, 0.062, between the optimum and the next one); an unpaired band
    (4 SE = 0.51 at 100,000 paths, 1.13 at 20,000) is wider than the 0.62 spread of all 16 schedules."""
    from jcco_jax import policy as P
    from reference import all_schedule_costs
    opts, all_bits, ctrl, _ = all_schedule_costs(paper)
    k0 = [tuple(b) for b in all_bits].index((1, 0, 0, 1))
    must = np.sort(np.abs(ctrl - ctrl[k0]))[1]                               # 0.0623
    assert 0.06 < must < 0.07
    rec0 = P.policy_recursion(paper, all_bits[k0])
    c0 = _recursion_paths(paper, rec0, seed, PATHS)
    dropped = rec0._replace(private_gain=np.zeros_like(rec0.private_gain))    # a policy term left out
    others = [(f"schedule {k}", P.policy_recursion(paper, all_bits[k]), ctrl[k]) for k in range(len(ctrl)) if k != k0]
    others.append(("private gains dropped", dropped, policy_cost(paper, P.recursion_gains(dropped))))
    for what, rec, exact in others:
        assert abs(exact - policy_cost(paper, P.recursion_gains(rec))) <= 1e-9 * exact, what
        diff = c0 - _recursion_paths(paper, rec, seed, PATHS)
        d, se = diff.mean(), diff.std(ddof=1) / np.sqrt(diff.size)
        assert abs(d - (ctrl[k0] - exact)) < 4 * se, (what, d, se, ctrl[k0] - exact)
        need = must if what.startswith("schedule") else abs(exact - ctrl[k0])   # dropped: 1.63
        assert 6 * se < need, (what, se, need)
    assert 6 * (c0.std(ddof=1) / np.sqrt(c0.size)) > 0.62                    # unpaired: could not tell them apart


def test_recursion_monte_carlo_and_json(paper):
    """The paper's optimum: the recursion's cost is c~_0 = 45.947; the JSON form lists each agent's
    private gains and round-trips."""
    import json
    from jcco_jax import policy as P
    bits = [1, 0, 0, 1]
    rec = P.policy_recursion(paper, bits)
    assert float(rec.control_cost) == pytest.approx(45.947, abs=5e-4)
    js = json.loads(json.dumps(jcco_jax.answers.policy_recursion_json(paper, bits, rec)))
    assert [t["time"] for t in js["times"]] == [1, 2]
    t2 = js["times"][1]
    # at 2, Y_{1,1}, Y_{2,1} are common and Y_{2,2} is shared: only agent 1's Y_{1,2} is private
    assert [(e["variable"], e["agent"], e["time"]) for e in t2["estimate"][1:]] == [("Y", 1, 2), ("Y", 2, 2)]
    assert [[(q["agent"], q["time"]) for q in c["private"]] for c in t2["controls"]] == [[(1, 2)], []]
    assert np.shape(t2["filter"]["previous_estimate"]) == (3, 3)
    assert js["control_cost"] == pytest.approx(45.947, abs=5e-4)
    # the paper's printed gains, observation form (Section VI-A), from the recursion
    pol, _ = optimal_policy(paper, bits)
    chex.assert_trees_all_close(P.recursion_gains(rec), pol.G_obs, atol=1e-12)


@pytest.mark.parametrize("case", [CASES[0], CASES[1], CASES[2], CASES[3]],
                         ids=lambda c: c["structure"])
def test_dense_size_counts(rng, case):
    """The estimate's term and entry counts equal those of the built policy list (exact with
    bits, and the bound without bits equals the count of the all-shared-at-once schedule)."""
    from jcco_jax import policy as P
    p = random_problem(rng, **case)
    info = compile_structure(p)
    early = np.array([o.share_time == o.label_time for o in info.options], int)
    for bits in (np.zeros(info.n_options, int), early):
        pol, _ = optimal_policy(p, bits)
        terms = jcco_jax.policy.policy_terms(p, bits, pol)
        n_terms = sum(len(e[f]) for e in terms for f in ("observation_form", "expanded_form"))
        n_entries = sum(np.size(t["gain"]) for e in terms for f in ("observation_form", "expanded_form") for t in e[f])
        assert P.size._term_counts(info, bits) == (n_terms, n_entries)
    assert P.size._term_counts(info) == P.size._term_counts(info, early)
    assert P.dense_policy_bytes(info) >= P.dense_policy_bytes(info, np.zeros(info.n_options, int))


def test_dense_refusal_is_one_line(monkeypatch):
    from jcco_jax import policy as P
    from jcco_jax.experiment import random_instance
    p = random_instance(0, "one_step_delay", n=2, H=300)
    info = compile_structure(p)
    est = P.dense_policy_bytes(info)
    assert 1.0e9 < est < 3.0e9                       # ~ 1.6 kB x 540,000 terms: grows as H^2
    monkeypatch.setenv("JCCO_MEMORY_LIMIT", "1G")
    assert not P.dense_policy_fits(info)
    with pytest.raises(jcco_jax.ProblemError) as e:
        P.require_dense_policy_fits(info)
    msg = str(e.value)
    assert "\n" not in msg and "policy=False" in msg and "GB" in msg and "1.1 GB available" in msg
    monkeypatch.setenv("JCCO_MEMORY_LIMIT", "1T")
    assert P.dense_policy_fits(info) and P.require_dense_policy_fits(info) == est
    assert P.recursion_bytes(info) < 10**7


def test_controllers_under_jax_transformations(paper):
    """compact_controller and policy_gains build NumPy arrays on the host (their docstrings).
    Called inside jax.jit, jax.vmap or jax.grad on concrete inputs (a Solution closed over)
    they work: the same arrays as outside, bit for bit, NumPy not tracers (under
    jax.checking_leaks), usable by the traced computation.  Given a traced schedule or
    traced problem arrays, each refuses with one ProblemError line naming itself and the
    traced argument, raised by the check itself (no JAX error chained to it)."""
    sol = jcco_jax.solve(paper)
    assert sol.recursion is None                   # the controller's recursion computed inside the trace
    eager, gains = jcco_jax.policy.compact_controller(sol), jcco_jax.policy_gains(sol)
    seen = []

    def controls(y):                               # u_2 of observation y at time 2, xi_2 = 0
        c = jcco_jax.policy.compact_controller(sol)
        seen.append((c, jcco_jax.policy_gains(sol)))
        return c.steps[1].D @ y

    y = jnp.array([0.3, -1.2])
    with jax.checking_leaks():
        outs = [jax.jit(controls)(y), jax.vmap(controls)(jnp.stack([y, 2 * y]))[0], controls(y)]
        g = jax.grad(lambda y: jnp.sum(controls(y)))(y)
    D = eager.steps[1].D
    for out in outs:
        np.testing.assert_allclose(np.asarray(out), D @ np.asarray(y), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(g), D.sum(axis=0), rtol=1e-15)
    assert len(seen) == 4
    for c, k in seen:
        assert c.control_cost == eager.control_cost and [s.state for s in c.steps] == [s.state for s in eager.steps]
        for s, e in zip(c.steps, eager.steps):
            for a, b in zip(s[2:], e[2:]):
                assert type(a) is np.ndarray and np.array_equal(a, b)
        for a, b in zip(k[:4], gains[:4]):
            assert type(a) is np.ndarray and np.array_equal(a, b)
    bits = jnp.asarray(np.asarray(sol.bits), jnp.float64)
    scaled = lambda s: paper._replace(params=paper.params._replace(Q1=paper.params.Q1 * s))
    for name, fn in (("compact_controller", jcco_jax.policy.compact_controller), ("policy_gains", jcco_jax.policy_gains)):
        for arg, call in (("bits", lambda: jax.jit(lambda b: fn(paper, b).control_cost)(bits)),
                          ("bits", lambda: jax.vmap(lambda b: fn(paper, b).control_cost)(jnp.stack([bits, bits]))),
                          ("problem", lambda: jax.grad(lambda s: fn(scaled(s), sol.bits).control_cost)(1.0)),
                          ("bits", lambda: jax.jit(lambda b: fn(sol, b).control_cost)(bits))):
            with pytest.raises(jcco_jax.ProblemError) as e:
                call()
            msg = str(e.value)
            assert msg.startswith(f"{name}: {arg} is traced (inside jax.jit, jax.vmap or jax.grad)"), msg
            assert "\n" not in msg and e.value.__cause__ is None and e.value.__context__ is None, msg
