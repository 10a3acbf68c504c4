"""Numerical robustness: singular and ill-scaled problems against the Ho-Chu reference,
long horizons, and the PSD kernels themselves."""

import chex
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax
from jcco_jax import compile_structure, optimal_policy
from jcco_jax.schedule import index_to_bits, schedule_costs
from jcco_jax._numerics import psd_solve
from problems import random_problem
from reference import ho_chu, policy_cost, problem_options, shares_of


def _rebuild(p, **kw):
    P, d = p.params, jcco_jax.problem.problem_to_dict(p)
    args = dict(A=P.A, B=P.B, E=P.E, Sigma_1=P.Sigma_1, Sigma_0=P.Sigma_0, Sigma_obs=P.Sigma_obs, Q1=P.Q1,
                Q2=P.Q2, obs_dims=p.obs_dims, control_dims=p.control_dims, baseline=d["baseline"], alpha=0.1)
    args.update(kw)
    return jcco_jax.make_problem(**args)


def _rescaled(p, sx, su, sc):
    """The same problem in other units: X -> sx X, U -> su U, costs -> sc cost."""
    P = p.params
    return _rebuild(p, B=P.B * sx / su, E=P.E / sx, Sigma_1=P.Sigma_1 * sx ** 2, Sigma_0=P.Sigma_0 * sx ** 2,
                    Q1=P.Q1 * sc / sx ** 2, Q2=P.Q2 * sc / su ** 2)


@pytest.fixture(scope="module")
def base():
    return random_problem(np.random.default_rng(3), "one_step_delay", n=2, H=3, dx=2, dys=[2, 1], dus=[1, 2])


def _all_costs(p):
    info = compile_structure(p)
    bits = np.asarray(index_to_bits(info, np.arange(info.n_schedules))).astype(int)
    ref = np.array([ho_chu(p, shares_of(problem_options(p), b))[0] for b in bits])
    return schedule_costs(p, bits), ref


@pytest.mark.parametrize("sx,su,sc", [(1e-6, 1, 1), (1e6, 1, 1), (1, 1e-6, 1), (1, 1e6, 1), (1, 1, 1e-6),
                                      (1, 1, 1e6), (1e3, 1e-3, 1e6)])
def test_ill_scaled_units(base, sx, su, sc):
    got, ref = _all_costs(_rescaled(base, sx, su, sc))
    chex.assert_trees_all_close(got, ref, rtol=1e-8)
    invariant, _ = _all_costs(base)
    chex.assert_trees_all_close(got / sc, invariant, rtol=1e-8)      # units do not change the answer


DEGENERATE = {
    "zero observation noise": lambda P: dict(Sigma_obs=np.zeros_like(P.Sigma_obs)),
    "zero observation and process noise": lambda P: dict(Sigma_obs=np.zeros_like(P.Sigma_obs),
                                                         Sigma_0=np.zeros_like(P.Sigma_0)),
    "singular Sigma_1": lambda P: dict(Sigma_1=np.outer([1.0, 2.0], [1.0, 2.0])),
    "zero Sigma_1": lambda P: dict(Sigma_1=np.zeros_like(P.Sigma_1)),
    "zero control cost block": lambda P: dict(Q2=P.Q2 * np.array([0.0, 1.0, 1.0])[:, None] * np.array([0.0, 1.0, 1.0])),
    "Q2 = 0": lambda P: dict(Q2=np.zeros_like(P.Q2)),
    "terminal cost only": lambda P: dict(Q1=np.concatenate([np.zeros_like(P.Q1[:-1]), P.Q1[-1:]])),
}


@pytest.mark.parametrize("name", sorted(DEGENERATE))
def test_degenerate_problems(base, name):
    p = _rebuild(base, **DEGENERATE[name](base.params))
    got, ref = _all_costs(p)
    assert np.all(np.isfinite(got))
    chex.assert_trees_all_close(got, ref, rtol=1e-8)
    sol = jcco_jax.solve(p)
    from reference import policy_cost
    assert policy_cost(p, sol.policy.G_obs) == pytest.approx(sol.control_cost, rel=1e-8)


def test_no_randomness_costs_nothing(base):
    P = base.params
    p = _rebuild(base, Sigma_1=np.zeros_like(P.Sigma_1), Sigma_0=np.zeros_like(P.Sigma_0))
    got, ref = _all_costs(p)
    chex.assert_trees_all_close(got, 0.0, atol=1e-14)
    chex.assert_trees_all_close(ref, 0.0, atol=1e-14)


def test_moderately_long_horizon_against_reference(rng):
    p = random_problem(rng, "one_step_delay", n=2, H=24)
    info = compile_structure(p)
    bits = (rng.random((3, info.n_options)) < 0.5).astype(int)
    got = schedule_costs(p, bits)
    ref = np.array([ho_chu(p, shares_of(problem_options(p), b))[0] for b in bits])
    chex.assert_trees_all_close(got, ref, rtol=1e-8)


@pytest.mark.parametrize("structure,H,kw", [("one_step_delay", 300, {}), ("single_controller", 200, {"delay": 6})])
def test_several_hundred_steps(rng, structure, H, kw):
    p = random_problem(rng, structure, n=2, H=H, **kw)
    info = compile_structure(p)
    bits = np.zeros(info.n_options, int)
    for o in rng.choice(len(info.choice_options), len(info.choice_options) // 3, replace=False):
        bits[info.choice_options[o][0]] = 1
    assert info.is_valid_bits(bits)
    pol, c0 = optimal_policy(p, bits)
    assert np.isfinite(c0) and np.all(np.isfinite(pol.G_obs))
    # the exact cost of the returned policy (no Monte Carlo: the exact evaluation is cheap)
    assert policy_cost(p, pol.G_obs) == pytest.approx(c0, rel=1e-10)


@pytest.mark.parametrize("n,rank,scale", [(6, 6, 1.0), (6, 3, 1.0), (5, 1, 1e9), (4, 0, 1.0), (7, 5, 1e-9)])
def test_psd_solve_minimises(rng, n, rank, scale):
    G = rng.normal(size=(n, rank)) * np.logspace(0, 3, rank)
    D = np.diag(np.logspace(-3, 3, n))
    M = scale * D @ G @ G.T @ D
    b = M @ rng.normal(size=n)
    x = np.asarray(psd_solve(jnp.asarray(M), jnp.asarray(b)))
    x_ref = np.linalg.lstsq(M, b, rcond=None)[0]
    val = lambda v: 0.5 * v @ M @ v - b @ v  # noqa: E731
    assert val(x) <= val(x_ref) + 1e-9 * max(1.0, abs(val(x_ref)))
    assert np.abs(M @ x - b).max() <= 1e-8 * max(1.0, np.abs(b).max())
