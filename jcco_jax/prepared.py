"""One preparation per solve: a problem checked, its structure compiled and its arrays on the device.

Every engine takes a :class:`Compiled` (or a :class:`~jcco_jax.problem.Problem`, which it
prepares itself): the paper's conditions are checked once, the information structure is
compiled once, the parameter and layout arrays are converted to float64 JAX arrays once,
and the per-agent offsets into the joint observation and control vectors are built once.
A solve, a frontier or an experiment prepares once and hands the same :class:`Compiled` to
each engine it runs (docs/architecture.md).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence, Union

import numpy as np

from ._numerics import as_jax, block_offsets, x64
from .memory import require_memory
from .problem import Params, Problem
from .structure import InfoStructure, Layout, compile_structure, require_conditions
from .types import Arr, Int

__all__ = ["Compiled", "prepare", "prepared", "reprice", "structure_sizes", "require_structure_fits"]


class Compiled(NamedTuple):
    """A problem ready for the engines.

    problem:         the validated problem (NumPy arrays)
    info:            its compiled information structure
    params:          ``problem.params`` as float64 JAX arrays
    layout:          ``info.layout`` as JAX arrays (integer index arrays kept integer)
    obs_offsets:     (n+1,) int: agent i's observation is Y[obs_offsets[i]:obs_offsets[i+1]]
    control_offsets: (n+1,) int: agent i's control is U[control_offsets[i]:control_offsets[i+1]]
    checked:         whether the paper's conditions were checked (and hold)

    Not a pytree to trace: pass ``params`` and ``layout`` to jitted functions.
    """

    problem: Problem
    info: InfoStructure
    params: Params
    layout: Layout
    obs_offsets: Int[Arr, "n+1"]
    control_offsets: Int[Arr, "n+1"]
    checked: bool


def structure_sizes(problem) -> tuple:
    """(n_Z, n_V, slot entries summed over time) of a problem, in O(n H) without building
    its structure: each Y_{i,t} is a slot of Z_h for t <= h < R(i,t)."""
    H, dys = problem.horizon, problem.obs_dims
    diff = np.zeros(H + 2, dtype=np.int64)
    for i, rel in enumerate(problem.release):
        for t, r in enumerate(rel, start=1):
            end = H if r is None else min(r - 1, H)
            if end >= t:
                diff[t] += dys[i]
                diff[end + 1] -= dys[i]
    per_h = np.cumsum(diff)
    D_s = int(per_h.max()) if H else 0
    dx = problem.state_dim
    return dx + D_s, dx + sum(dys) + D_s, int(per_h.sum())


def require_structure_fits(problem) -> None:
    """Refuse, in one line, a problem whose stage arrays would not fit in memory: the
    layout's selection (H+1, n_Z, n_V), the stage matrices and the filter's and Riccati
    recursion's per-stage covariances, about 8 x (H+1) x (n_Z n_V + 4 n_V^2 + 4 n_Z^2) bytes,
    twice over for temporaries."""
    n_Z, n_V, _ = structure_sizes(problem)
    nbytes = 2 * 8.0 * (problem.horizon + 1) * (n_Z * n_V + 4 * n_V ** 2 + 4 * n_Z ** 2)
    require_memory(f"the CIB filter of this problem (H = {problem.horizon}, n_Z = {n_Z}, n_V = {n_V})", nbytes,
                   "reduce the horizon, the agents or the dimensions, or the baseline's delays")


@x64
def prepare(problem: Problem, *, check: bool = True, info: InfoStructure = None) -> Compiled:
    """Check the paper's conditions (with ``check``), compile the structure (unless ``info``,
    the problem's own compiled structure, is given) and convert the arrays.

    Raises:
        ProblemError: the structure's arrays would not fit the memory budget
            (:func:`require_structure_fits`); with ``check``, the first condition that fails
            (partial nestedness, Assumption 2 or 3), naming it and how to fix it.
    """
    if isinstance(problem, Compiled):
        return prepared(problem, check=check)
    if info is None:
        require_structure_fits(problem)
    if check:
        require_conditions(problem)
    info = compile_structure(problem) if info is None else info
    return Compiled(problem=problem, info=info, params=as_jax(problem.params), layout=as_jax(info.layout),
                    obs_offsets=block_offsets(problem.obs_dims), control_offsets=block_offsets(problem.control_dims),
                    checked=bool(check))


def prepared(problem: Union[Problem, Compiled], *, check: bool = True, info: InfoStructure = None) -> Compiled:
    """``problem`` as a :class:`Compiled`: prepared now if it is a :class:`Problem`, returned
    as it is if it is already compiled (its conditions checked now where ``check`` asks and
    they were not)."""
    if not isinstance(problem, Compiled):
        return prepare(problem, check=check, info=info)
    if check and not problem.checked:
        require_conditions(problem.problem)
        return problem._replace(checked=True)
    return problem


@x64
def reprice(c: Compiled, alpha: Sequence[float]) -> Compiled:
    """The same problem at other prices per shared element (``alpha``: one per agent, >= 0).

    The prices enter the structure only through ``layout.option_cost`` (alpha_i d_y^i per
    option); the rest of the preparation (structure, conditions, arrays) is reused.

    Raises:
        ProblemError: ``alpha`` not one finite number >= 0 per agent.
    """
    from .errors import ProblemError
    a = np.asarray(alpha, dtype=np.float64)
    if a.shape != (c.problem.agents,) or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ProblemError(f"alpha: expected {c.problem.agents} finite prices >= 0, got {list(np.ravel(a))}")
    dys = np.asarray(c.problem.obs_dims, dtype=np.float64)
    cost = np.array([a[o.agent - 1] * dys[o.agent - 1] for o in c.info.options], dtype=np.float64).reshape(-1)
    info = dataclasses.replace(c.info, layout=c.info.layout._replace(option_cost=cost))
    problem = c.problem._replace(alpha=tuple(float(x) for x in a))
    return c._replace(problem=problem, info=info, layout=c.layout._replace(option_cost=as_jax(cost)))
