"""The public relaxed total cost J(w) + alpha-cost, on an engine's state given explicitly."""

from __future__ import annotations

from typing import Union

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import concrete
from ..errors import ProblemError
from ..problem import Problem
from .decomposition_engine import RelaxedTables
from .riccati_engine import RelaxedProblem, relaxed_problem

__all__ = ["RelaxedState", "relaxed_total_cost"]

#: The state of either engine: :class:`RelaxedProblem` (Theorem 4 path) or
#: :class:`RelaxedTables` (per-time decomposition).  Both give ``state.objective(w)``.
RelaxedState = Union[RelaxedProblem, RelaxedTables]


def _objective(state, w):
    return state.objective(w)


# one jitted function for both engines: jit keys its compilations on the state's pytree type
_objective_jit = jax.jit(_objective)


def relaxed_total_cost(state: Union[RelaxedState, Problem], weights) -> jax.Array:
    """The relaxed total cost J(w) + w @ option_cost, on an engine's state.

    Pure in ``(state, weights)``: jittable, differentiable and vmappable in ``weights``
    (and in the state's arrays).  Concrete weights are checked (shape, and every weight a
    finite number in [0, 1]); traced weights only for shape.

    Args:
        state: the precomputed data of an engine, built once outside any trace and passed
            explicitly: a :class:`RelaxedProblem` (:func:`relaxed_problem`, the Theorem 4
            path) or a :class:`RelaxedTables` (:func:`relaxed_tables`, the per-time
            decomposition); the two give the same value (1e-9).  A :class:`Problem` is
            accepted as a convenience: its :class:`RelaxedProblem` is then built on every
            call (NumPy work repeated per call, outside any trace, so concrete even under one,
            and nothing is kept: no cache at module level), so build the state yourself when
            you call this repeatedly.
        weights: (k,) float64 weights, one per sharing option in the spec's order.

    Returns:
        () float64 J(w) + alpha-cost; at a 0/1 vertex the exact total cost of that schedule.

    Raises:
        TypeError: ``state`` is none of the above, or the weights are not float64
            (enable ``jax.config.update('jax_enable_x64', True)`` before tracing).
        ProblemError: the weights have the wrong shape or a concrete weight is outside [0, 1].

    Example:
        >>> import jax, jcco_jax
        >>> from jcco_jax.relaxation import relaxed_problem
        >>> jax.config.update("jax_enable_x64", True)
        >>> rp = relaxed_problem(jcco_jax.load_problem("examples/paper_example.json"))
        >>> J = lambda w: jcco_jax.relaxed_total_cost(rp, w)
        >>> jax.jit(jax.grad(J))(jax.numpy.zeros(4)).shape
        (4,)
    """
    if isinstance(state, Problem):
        state = relaxed_problem(state)
    elif not isinstance(state, (RelaxedProblem, RelaxedTables)):
        raise TypeError(f"relaxed_total_cost: expected a RelaxedProblem or RelaxedTables state (or a Problem), "
                        f"got {type(state).__name__}")
    cost = state.option_cost
    w = jnp.asarray(weights)
    if w.dtype != jnp.float64:
        raise TypeError(f"relaxed_total_cost: weights must be float64, got {w.dtype} (enable jax_enable_x64)")
    if w.shape != cost.shape:
        raise ProblemError(f"weights: expected shape {tuple(cost.shape)}, got {tuple(w.shape)}")
    wn = concrete(w)
    if wn is not None:                           # concrete weights: refuse what would give NaN
        if not np.all(np.isfinite(wn) & (wn >= 0) & (wn <= 1)):
            raise ProblemError("weights: every weight must be a finite number in [0, 1]")
    return _objective_jit(state, w)
