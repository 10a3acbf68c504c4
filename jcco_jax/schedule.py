"""Schedule costs and the numbering of schedules.

A schedule is a float64 array of 0/1 weights over the sharing options (the spec's bit
order).  :func:`control_cost` is the Theorem 4 path (CIB filter + Riccati recursion) as one
pure function of (params, layout, weights): jit it once per problem size and vmap it over
schedules and over stacked instances.  Every distinct schedule (each observation shared at
most once) has a mixed-radix number (:func:`index_to_bits`, :func:`bits_to_index`), which
the exhaustive search of :mod:`jcco_jax.search.exhaustive` enumerates.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._numerics import RTOL, concrete, x64
from .errors import ProblemError
from .core.digits import digits_to_bits, radix_tables
from .core.filter import cib_filter, stage_arrays
from .problem import Params, Problem
from .core.riccati import riccati
from .prepared import prepared
from .structure import InfoStructure, Layout, schedule_mask
from .types import Arr, Float

__all__ = [
    "control_cost",
    "total_cost",
    "schedule_costs",
    "index_to_bits",
    "bits_to_index",
    "schedule_count",
    "full_sharing_bits",
    "batched_control_cost",
]


def control_cost(params: Params, layout: Layout, weights: Float[Arr, "k"], rtol: float = RTOL,
                 ref_var: Optional[Float[Arr, "H+1 nV"]] = None) -> Float[Arr, ""]:
    """Optimal expected control cost c~_0 of the schedule ``weights`` (shape (k,)): a scalar.

    Pure and jittable; vmap over ``weights`` (schedules) and/or ``params`` (instances).
    Differentiable in every array of ``params`` (``jax.grad``): the derivative is that of
    the exact optimal cost wherever the ranks of the conditioned covariances and of the
    stage Hessians are locally constant (exact zeros from sharing, zero noise or structure
    stay zero under perturbation, so the usual singular cases are fine).  At a point where
    a rank changes (e.g. a noise variance exactly 0 perturbed to > 0) the cost is
    continuous but the pseudo-inverse makes the derivative undefined; what is returned
    there is the one-sided derivative along the rank-preserving directions.
    Fractional ``weights`` with ``ref_var`` (H+1, n_V) give the relaxed cost J(w) of
    :mod:`jcco_jax.relaxation` (Gaussian channels).

    Args:
        params: the problem arrays (float64; ``as_jax(problem.params)``), optionally stacked.
        layout: the fixed-shape structure (``compile_structure(problem).layout``).
        weights: (k,) schedule weights, 0/1 (or in [0, 1] with ``ref_var``).
        rtol: relative pivot tolerance of the singular eliminations.
        ref_var: reference variances of the relaxation's channels.

    Returns:
        The scalar c~_0.

    Example:
        >>> import jax, jax.numpy as jnp, jcco_jax
        >>> from jcco_jax._numerics import as_jax
        >>> jax.config.update("jax_enable_x64", True)
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> info = jcco_jax.compile_structure(p)
        >>> cost = jax.jit(jax.vmap(jcco_jax.control_cost, in_axes=(None, None, 0)))
        >>> bits = jnp.array([[0., 0, 0, 0], [1, 0, 0, 1]])
        >>> [round(float(c), 3) for c in cost(as_jax(p.params), as_jax(info.layout), bits)]
        [46.41, 45.947]
    """
    stages = stage_arrays(params, layout)
    mask = schedule_mask(layout, weights)
    filt = cib_filter(stages, layout, mask, ref_var=ref_var, rtol=rtol)
    return riccati(stages, layout, filt, params.Q1[-1], rtol).c0


def total_cost(params: Params, layout: Layout, weights: Float[Arr, "k"], rtol: float = RTOL) -> Float[Arr, ""]:
    """Control cost plus communication cost ``weights @ option_cost``: a scalar."""
    return control_cost(params, layout, weights, rtol) + weights @ layout.option_cost


batched_control_cost = jax.jit(jax.vmap(control_cost, in_axes=(None, None, 0)))


@x64
def schedule_costs(problem: Problem, bits) -> np.ndarray:
    """Control costs of the schedules ``bits`` (shape (m, k) of 0/1): (m,) float64.
    ``problem``: a problem (its conditions checked) or a :class:`~jcco_jax.prepared.Compiled`."""
    c = prepared(problem)
    bits = np.asarray(bits, dtype=np.float64).reshape(-1, c.info.n_options)
    return np.asarray(batched_control_cost(c.params, c.layout, jnp.asarray(bits)))


# ----------------------------------------------------------------------------- enumeration


@x64
def index_to_bits(info: InfoStructure, index, prune: bool = False):
    """Schedule number(s) -> bits.  Index 0 is no sharing; digits are per observation.

    index: integer array (m,); returns float64 (m, k).  With ``prune`` the numbering runs
    over the schedules that share each observation at its own time or never.  Concrete
    indices outside 0..N-1 are refused (a traced index is the caller's to keep in range).
    """
    tables = radix_tables(info, prune)
    i = concrete(index)
    if i is not None:
        N = int(np.prod(tables[0], dtype=object)) if len(tables[0]) else 1
        if not np.issubdtype(i.dtype, np.integer) or (i.size and (i.min() < 0 or i.max() >= N)):
            raise ProblemError(f"index: schedule numbers must be integers in 0..{N - 1}")
    return digits_to_bits(index, *tables)


def bits_to_index(info: InfoStructure, bits) -> int:
    """Inverse of :func:`index_to_bits` for one valid schedule."""
    radices, opt_choice, opt_digit = radix_tables(info)
    if len(radices) == 0:
        return 0
    digits = np.zeros(len(radices), dtype=np.int64)
    for o, b in enumerate(np.asarray(bits)):
        if b:
            digits[opt_choice[o]] = opt_digit[o]
    index, mult = 0, 1
    for d, r in zip(digits, radices):
        index += int(d) * mult
        mult *= int(r)
    return index


def schedule_count(info: InfoStructure, prune: bool = False) -> int:
    """The number of distinct schedules (a Python int: it may exceed every integer dtype)."""
    return int(np.prod(radix_tables(info, prune)[0], dtype=object)) if info.n_options else 1


def full_sharing_bits(info: InfoStructure) -> np.ndarray:
    """(k,) 0/1: every observation shared at its own time (where it may be private then)."""
    return np.array([1 if o.share_time == o.label_time else 0 for o in info.options], dtype=np.int64)
