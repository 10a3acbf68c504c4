"""The relaxed cost J(w) by the Theorem 4 path (one ``lax.scan`` forward, one backward).

The engine's state is a :class:`RelaxedProblem`: the problem's arrays, its layout and the
channel reference variances, built once by :func:`relaxed_problem` (outside any trace) and
passed explicitly to the pure cost functions, in the manner of lineax's ``state=``.
Nothing is kept between calls.

Dimensions: H the horizon, n_V the components of the stage vector V_{h+1}, k the sharing
options.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from .._numerics import RTOL, x64
from ..core.filter import reference_variances, stage_arrays
from ..problem import Params, Problem
from ..schedule import control_cost
from ..structure import InfoStructure, Layout
from ..prepared import prepared

__all__ = ["RelaxedProblem", "reference_data", "relaxed_problem", "relaxed_control_cost", "relaxed_objective",
           "concrete_tree"]


def relaxed_control_cost(rp: "RelaxedProblem", weights, rtol: float = RTOL):
    """J(w), the optimal control cost of the channel problem, by the Theorem 4 path.

    Args:
        rp: the engine's state (:func:`relaxed_problem`).
        weights: (k,) float64 weights in [0, 1], in the spec's option order.
        rtol: the pivot tolerance of the filter and the Riccati recursion.

    Returns:
        () the relaxed optimal control cost; at a 0/1 vertex the exact schedule cost.
    """
    return control_cost(rp.params, rp.layout, weights, rtol, ref_var=rp.ref_var)


def relaxed_objective(rp: "RelaxedProblem", weights, rtol: float = RTOL):
    """J(w) + w @ option_cost (alpha_i d_y^i per unit weight): a scalar () (weights (k,))."""
    return relaxed_control_cost(rp, weights, rtol) + weights @ rp.layout.option_cost


class RelaxedProblem(NamedTuple):
    """State of the Theorem 4 engine (a pytree; stack ``params`` over instances to vmap).

    params: :class:`Params`; layout: :class:`Layout`; ref_var: (H+1, n_V) channel
    reference variances S_c in the layout's component order (1 where a component is
    deterministic, which no channel then changes).
    """

    params: Params
    layout: Layout
    ref_var: jax.Array

    engine = "riccati"

    @property
    def option_cost(self) -> jax.Array:
        """(k,) price per unit weight of each option."""
        return self.layout.option_cost

    def control_cost(self, weights, rtol: float = RTOL):
        """:func:`relaxed_control_cost` of this state."""
        return relaxed_control_cost(self, weights, rtol)

    def objective(self, weights, rtol: float = RTOL):
        """:func:`relaxed_objective` of this state."""
        return relaxed_objective(self, weights, rtol)


def reference_data(params: Params, layout: Layout) -> jax.Array:
    """Pure: (H+1, n_V) channel reference variances S_c (1 where a component's variance is 0)."""
    ref = reference_variances(stage_arrays(params, layout), layout)
    return jnp.where(ref > 0, ref, 1.0)


_reference_jit = jax.jit(reference_data)


def concrete_tree(tree, where: str):
    """``tree`` unchanged after checking that no leaf is a tracer (a state built from a
    Problem must be concrete, whatever trace its caller is in)."""
    for leaf in jax.tree_util.tree_leaves(tree):
        if isinstance(leaf, jax.core.Tracer):
            raise AssertionError(f"{where}: a traced value would outlive its trace")  # pragma: no cover
    return tree


@x64
def relaxed_problem(problem: Problem, info: Optional[InfoStructure] = None) -> RelaxedProblem:
    """The Theorem 4 engine's state for ``problem`` (the paper's conditions checked).

    Always concrete arrays, even when called inside ``jit``/``grad``/``vmap``: the state
    depends only on the (NumPy) problem, so it is computed eagerly
    (``jax.ensure_compile_time_eval``) and never becomes a tracer of the caller's trace.

    Args:
        problem: the problem.
        info: its compiled structure, when the caller has it (else compiled here).

    Returns:
        A :class:`RelaxedProblem`; build it once and close over it.

    Example:
        >>> import jax, jcco_jax
        >>> from jcco_jax.relaxation import relaxed_problem, relaxed_total_cost
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> rp = relaxed_problem(p)
        >>> with jax.enable_x64(True):
        ...     J = jax.jit(lambda w: relaxed_total_cost(rp, w))
        ...     print(round(float(J(jax.numpy.array([1.0, 0.0, 0.0, 1.0]))), 3))
        46.347
    """
    with jax.ensure_compile_time_eval():          # constants even where the first call is traced
        c = prepared(problem, info=info)
        problem, info = c.problem, c.info
        params, layout = c.params, c.layout
        rp = RelaxedProblem(params=params, layout=layout, ref_var=_reference_jit(params, layout))
    return concrete_tree(rp, "relaxed_problem")
