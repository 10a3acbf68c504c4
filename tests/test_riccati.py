"""Theorem 4's backward recursion: structure of R_h and the cost of the recursion."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jcco_jax.structure import schedule_mask
from jcco_jax import compile_structure
from jcco_jax.core import cib_filter, riccati, stage_arrays
from jcco_jax.schedule import index_to_bits
from jcco_jax._numerics import as_jax
from problems import random_problem
from reference import ho_chu, problem_options, shares_of


def centralized_riccati(p):
    P = p.params
    H = p.horizon
    out = [None] * (H + 2)
    out[H + 1] = P.Q1[H]
    for h in range(H, 0, -1):
        A, B, Q1, Q2, Pn = P.A[h - 1], P.B[h - 1], P.Q1[h - 1], P.Q2[h - 1], out[h + 1]
        Lam = Q2 + B.T @ Pn @ B
        out[h] = Q1 + A.T @ Pn @ A - A.T @ Pn @ B @ np.linalg.pinv(Lam) @ B.T @ Pn @ A
    return out


@pytest.mark.parametrize("case", [
    dict(structure="one_step_delay", n=3, H=4),
    dict(structure="turn_based", n=2, H=4, dx=2, dys=[1, 2], dus=[2, 1]),
    dict(structure="one_direction_one_step_delay", n=2, H=3, dx=3, dys=[2, 2], dus=[1, 1], singular=True),
])
def test_value_function_quadratic_part(rng, case):
    """R_h acts on the state mean only, as the centralized Riccati P_h (certainty equivalence
    of the mean dynamics): an independent check of the Theorem 4 recursion."""
    p = random_problem(rng, **case)
    info = compile_structure(p)
    params, layout = as_jax(p.params), as_jax(info.layout)
    stages = stage_arrays(params, layout)
    Pc = centralized_riccati(p)
    dx = p.state_dim
    for bits in np.asarray(index_to_bits(info, [0, info.n_schedules - 1, info.n_schedules // 3])):
        mask = schedule_mask(layout, jnp.asarray(bits))
        filt = cib_filter(stages, layout, mask)
        ric = jax.jit(riccati)(stages, layout, filt, params.Q1[-1])
        for h in range(1, p.horizon + 1):
            R = np.asarray(ric.R[h])
            chex.assert_trees_all_close(R[:dx, :dx], Pc[h], rtol=1e-10, atol=1e-10)
            assert np.abs(R[dx:, :]).max(initial=0) < 1e-10 * np.abs(Pc[h]).max()
        # the optimal cost c~_0 of the recursion against the Ho-Chu optimum of the schedule
        ref = ho_chu(p, shares_of(problem_options(p), bits))[0]
        chex.assert_trees_all_close(float(ric.c0), ref, rtol=1e-11)
        assert np.all(np.diff(np.asarray(ric.c)) <= 1e-12 * float(ric.c0))  # costs-to-go shrink
