"""The shape annotations (jcco_jax.types, jaxtyping) hold on real pytrees.

Every annotated NamedTuple of one problem is checked against its annotation, binding each
dimension name (H, dx, nZ, k, ...) once for all of them: a wrong annotation, or a pytree
whose shape disagrees with its neighbours', fails.
"""

from __future__ import annotations

import typing

import numpy as np
import pytest

import jcco_jax
from jcco_jax._numerics import as_jax
from jcco_jax.core import cib_filter, riccati, stage_arrays
from jcco_jax.core.team import decomposition_tables
from jcco_jax.policy import policy_recursion
from jcco_jax.types import DIMENSIONS

from problems import random_problem


def _dim_strings(cls):
    """field -> dimension string of its annotation (None: not an array annotation)."""
    hints = typing.get_type_hints(cls, include_extras=True)
    out = {}
    for field, hint in hints.items():
        args = typing.get_args(hint) or (hint,)
        strs = set()
        for a in args:
            for b in typing.get_args(a) or (a,):
                if hasattr(b, "dim_str"):
                    strs.add(b.dim_str)
        assert len(strs) <= 1, f"{cls.__name__}.{field}: ambiguous annotation"
        out[field] = strs.pop() if strs else None
    return out


def _check(objs, bound):
    """Check every array field of ``objs`` against its annotation; ``bound``: name -> size."""
    pending = []
    for obj in objs:
        for field, dims in _dim_strings(type(obj)).items():
            value = getattr(obj, field)
            if dims is None or value is None:
                continue
            shape = np.shape(value)
            tokens = dims.split()
            assert len(tokens) == len(shape), f"{type(obj).__name__}.{field}: rank {len(shape)}, annotated {dims!r}"
            for tok, size in zip(tokens, shape):
                if tok.startswith("_"):                              # documented, not checked
                    continue
                if tok.isidentifier():
                    assert tok in DIMENSIONS or tok in ("N", "Ds"), f"{tok}: not a documented dimension"
                    if tok in bound:
                        assert bound[tok] == size, (f"{type(obj).__name__}.{field}: {tok} = {size}, "
                                                    f"elsewhere {bound[tok]}")
                    bound[tok] = size
                else:
                    pending.append((type(obj).__name__, field, tok, size))
    for name, field, expr, size in pending:                     # expressions such as H+1 or H*du
        assert eval(expr, {}, dict(bound)) == size, f"{name}.{field}: {expr} = {size}"  # noqa: S307
    return bound


@pytest.mark.parametrize("which", ["paper", "random"])
def test_annotated_pytrees_have_their_shapes(which, paper):
    p = paper if which == "paper" else random_problem(np.random.default_rng(5), "single_controller", n=3, H=4,
                                                      dx=2, dys=(2, 1, 1), dus=(1, 2, 1), delay=2)
    info = jcco_jax.compile_structure(p)
    params, layout = as_jax(p.params), as_jax(info.layout)
    stages = stage_arrays(params, layout)
    filt = cib_filter(stages, layout, layout.base_mask)
    ric = riccati(stages, layout, filt, params.Q1[-1])
    bits = np.zeros(info.n_options, int)
    tab = decomposition_tables(info, p.alpha)
    objs = [p.params, info.layout, stages, filt, ric, tab]
    if which == "paper":                      # the searches' and policies' shapes, on the small case
        objs += [jcco_jax.exhaustive_search(p, keep_all=True), policy_recursion(p, bits),
                 jcco_jax.optimal_policy(p, bits)[0]]
    bound = _check(objs, {})
    assert bound["H"] == p.horizon and bound["dx"] == p.state_dim and bound["k"] == info.n_options
    assert bound["dy"] == sum(p.obs_dims) and bound["du"] == sum(p.control_dims)


def test_a_wrong_shape_is_caught(paper):
    info = jcco_jax.compile_structure(paper)
    bad = paper.params._replace(Q2=np.zeros((paper.horizon + 1, 2, 2)))       # H+1 where H is annotated
    with pytest.raises(AssertionError, match="Q2|H"):
        _check([bad, info.layout], {})
