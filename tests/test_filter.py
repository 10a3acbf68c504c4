"""The CIB filter against dense joint-Gaussian conditioning (dynamax-style check)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax
from jcco_jax.structure import schedule_mask
from jcco_jax import compile_structure
from jcco_jax.core import cib_filter, stage_arrays
from jcco_jax._numerics import as_jax
from problems import random_problem
from reference import dense_belief_covariance

CASES = [
    dict(structure="one_step_delay", n=2, H=3),
    dict(structure="turn_based", n=3, H=4),
    dict(structure="single_controller", n=2, H=4, delay=3),
    dict(structure="one_step_delay", n=2, H=3, dx=2, dys=[2, 1], dus=[1, 2], singular=True),
    dict(structure="release", n=3, H=3, dx=3, dys=[1, 2, 1], singular=True),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c['structure']}-dx{c.get('dx', 1)}")
def test_covariances_match_dense_conditioning(rng, case):
    p = random_problem(rng, **case)
    info = compile_structure(p)
    params, layout = as_jax(p.params), as_jax(info.layout)
    stages = stage_arrays(params, layout)
    idx = rng.choice(info.n_schedules, size=min(6, info.n_schedules), replace=False)
    for bits in np.asarray(jcco_jax.schedule.index_to_bits(info, idx)):
        mask = schedule_mask(layout, jnp.asarray(bits))
        filt = jax.jit(cib_filter)(stages, layout, mask)

        ct = info.common_time(bits)
        for h in range(1, p.horizon + 1):
            common = {(j, t) for (j, t), c in ct.items() if t <= h and c is not None and c <= h}
            ref = dense_belief_covariance(p, info.slots[h], common, h)
            m = ref.shape[0]
            got = np.asarray(filt.Sigma[h])
            scale = max(1.0, np.abs(ref).max())
            chex.assert_trees_all_close(got[:m, :m], ref, atol=1e-9 * scale)
            assert np.all(got[m:, :] == 0) and np.all(got[:, m:] == 0)


def test_float32_is_refused(paper):
    info = compile_structure(paper)
    params32 = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), paper.params)
    with pytest.raises(TypeError, match="expected float64"):
        stage_arrays(params32, info.layout)
