"""The relaxed cost J(w) by the per-time decomposition (docs/decomposition.md, docs/relaxation.md).

J(w) = const + sum_h f_h(w), f_h the static team problem of time h on the no-sharing CIB
covariance of Z_h conditioned on the channels of the options shared by h (a static slot
measured at s through a channel is the same Gaussian measurement at every later time).
The H stage problems are independent, so they are vmapped instead of scanned.

The engine's state is a :class:`RelaxedTables`, built once by :func:`relaxed_tables`
(outside any trace) and passed explicitly to the pure cost functions (lineax's ``state=``).

Dimensions: H the horizon, n_Z the slots of Z_h, du/dx the control/state dimensions, n_q
the free prescription entries, M the channel measurements per time, d = max d_y, k the
sharing options.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import RTOL, sym, x64
from ..core.filter import channel_gain
from ..core.team import no_sharing_basis, stage_value
from ..problem import Params, Problem
from ..structure import InfoStructure, Layout
from ..prepared import prepared
from .riccati_engine import concrete_tree, reference_data

__all__ = ["RelaxedTables", "measurement_index", "tables", "relaxed_tables", "relaxed_control_cost_decomposition",
           "relaxed_objective_decomposition"]


def _condition_channels(S, w, comp, on, ref, rtol):
    """Condition S (n, n) on channels of components ``comp`` (M, d) with weights w (M,)."""
    d0 = jnp.diagonal(S)
    M, d = comp.shape

    def body(j, S):
        mi, c = j // d, j % d
        k = comp[mi, c]
        wk = w[mi] * on[mi, c]
        r = ref[mi, c]
        col = S[:, k]
        return S - jnp.outer(channel_gain(col, col[k], d0[k], wk, r, rtol), col)

    return sym(jax.lax.fori_loop(0, M * d, body, S, unroll=M * d <= 16))


def relaxed_control_cost_decomposition(rt: "RelaxedTables", weights, rtol: float = RTOL):
    """J(w) by the per-time decomposition; equals :func:`~.riccati_engine.relaxed_control_cost`.

    Args:
        rt: the engine's state (:func:`relaxed_tables`).
        weights: (k,) float64 weights in [0, 1], in the spec's option order.
        rtol: the pivot tolerance of the stage problems.

    Returns:
        () the relaxed optimal control cost.
    """
    wp = jnp.concatenate([weights, jnp.zeros((1,), weights.dtype)])

    def one(Sig, Lam, K, fr, fc, fon, m_opt, m_comp, m_on, m_ref):
        S = _condition_channels(Sig, wp[m_opt], m_comp, m_on, m_ref, rtol)
        return stage_value(S, Lam, K, fr, fc, fon, rtol)

    f = jax.vmap(one)(rt.Sigma, rt.Lam, rt.K, rt.fr, rt.fc, rt.fon, rt.m_opt, rt.m_comp, rt.m_on, rt.m_ref)
    return rt.const + jnp.sum(f)


def relaxed_objective_decomposition(rt: "RelaxedTables", weights, rtol: float = RTOL):
    """J(w) + w @ option_cost by the decomposition: a scalar () (weights (k,))."""
    return relaxed_control_cost_decomposition(rt, weights, rtol) + weights @ rt.option_cost


class RelaxedTables(NamedTuple):
    """State of the decomposition engine (a pytree; stacks over instances to vmap).

    const: () tr(P_1 Sigma_1) + sum_h tr(P_{h+1} Sigma_{0,h});  Sigma: (H, n_Z, n_Z) the
    no-sharing CIB covariance of Z_h;  Lam: (H, du, du), K: (H, du, dx) centralized gains;
    fr, fc, fon: (H, n_q) free prescription entries;  m_opt: (H, M) int option of each
    measurement (k: padding, weight 0);  m_comp: (H, M, d) int its Z_h components;
    m_on, m_ref: (H, M, d) real-component flags and channel reference variances;
    option_cost: (k,).
    """

    const: jax.Array
    Sigma: jax.Array
    Lam: jax.Array
    K: jax.Array
    fr: jax.Array
    fc: jax.Array
    fon: jax.Array
    m_opt: jax.Array
    m_comp: jax.Array
    m_on: jax.Array
    m_ref: jax.Array
    option_cost: jax.Array

    engine = "decomposition"

    def control_cost(self, weights, rtol: float = RTOL):
        """:func:`relaxed_control_cost_decomposition` of this state."""
        return relaxed_control_cost_decomposition(self, weights, rtol)

    def objective(self, weights, rtol: float = RTOL):
        """:func:`relaxed_objective_decomposition` of this state."""
        return relaxed_objective_decomposition(self, weights, rtol)


def measurement_index(info: InfoStructure):
    """Static tables of the channel measurements: at time h, the options shared by h of slots(h).

    Returns:
        (m_opt (H, M) int, m_comp (H, M, d) int, m_on (H, M, d) float) NumPy arrays, the
        fields of :class:`RelaxedTables` that depend on the structure only.
    """
    H, dx = info.horizon, info.state_dim
    dys = info.obs_dims
    d = max(dys)
    per_time = []
    for h in range(1, H + 1):
        off, pos = dx, {}
        for (i, t) in info.slots[h]:
            pos[(i, t)] = off
            off += dys[i - 1]
        per_time.append([(o, pos[(op.agent, op.label_time)], dys[op.agent - 1])
                         for o, op in enumerate(info.options)
                         if op.share_time <= h and (op.agent, op.label_time) in pos])
    M = max(1, max(len(x) for x in per_time))
    m_opt = np.full((H, M), info.n_options, np.int64)
    m_comp = np.zeros((H, M, d), np.int64)
    m_on = np.zeros((H, M, d))
    for h, meas in enumerate(per_time):
        for j, (o, start, dy) in enumerate(meas):
            m_opt[h, j] = o
            m_comp[h, j, :dy] = start + np.arange(dy)
            m_on[h, j, :dy] = 1.0
    return m_opt, m_comp, m_on


def tables(params: Params, layout: Layout, ref_var, m_opt, m_comp, m_on, rtol: float = RTOL) -> RelaxedTables:
    """Pure (vmappable over ``params``, ``layout``, ``ref_var``): the engine's state.

    Args:
        params, layout: the problem's arrays and layout.
        ref_var: (H+1, n_V) channel reference variances (:func:`~.riccati_engine.reference_data`).
        m_opt, m_comp, m_on: :func:`measurement_index` of the structure.
        rtol: the pivot tolerance.

    Returns:
        The :class:`RelaxedTables`.
    """
    const, Sigma, Lam, K = no_sharing_basis(params, layout, rtol)
    # reference variance of option o's components: ref_var at its share stage and V components
    opt_ref = ref_var[layout.opt_stage[:, None], layout.opt_comp]                   # (k, d)
    opt_ref = jnp.concatenate([opt_ref, jnp.ones((1, opt_ref.shape[1]))])           # padding option k
    m_ref = jnp.where(m_on > 0, opt_ref[m_opt], 1.0)
    return RelaxedTables(const=const, Sigma=Sigma, Lam=Lam, K=K, fr=layout.free_row[1:],
                         fc=layout.free_col[1:], fon=layout.free_on[1:], m_opt=m_opt, m_comp=m_comp, m_on=m_on,
                         m_ref=m_ref, option_cost=layout.option_cost)


_reference_jit = jax.jit(reference_data)
_tables_jit = jax.jit(tables)


@x64
def relaxed_tables(problem: Problem, info: Optional[InfoStructure] = None) -> RelaxedTables:
    """The decomposition engine's state for ``problem`` (the paper's conditions checked).

    Concrete even under a trace, like :func:`~.riccati_engine.relaxed_problem`.

    Args:
        problem: the problem.
        info: its compiled structure, when the caller has it.

    Returns:
        A :class:`RelaxedTables`; build it once and close over it.

    Example:
        >>> import jax, jcco_jax
        >>> from jcco_jax.relaxation import relaxed_tables, relaxed_total_cost
        >>> rt = relaxed_tables(jcco_jax.load_problem("examples/paper_example.json"))
        >>> with jax.enable_x64(True):
        ...     print(round(float(relaxed_total_cost(rt, jax.numpy.array([1.0, 0.0, 0.0, 1.0]))), 3))
        46.347
    """
    with jax.ensure_compile_time_eval():          # constants even where the first call is traced
        c = prepared(problem, info=info)
        problem, info = c.problem, c.info
        params, layout = c.params, c.layout
        idx = tuple(jnp.asarray(x) for x in measurement_index(info))
        rt = _tables_jit(params, layout, _reference_jit(params, layout), *idx)
    return concrete_tree(rt, "relaxed_tables")
