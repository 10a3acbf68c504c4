"""The stationary (periodic) CIB covariance of a time-invariant or periodic problem.

For a periodic schedule of L steps (L a multiple of the period p) the no-sharing or
scheduled CIB filter of :mod:`jcco_jax.filter` repeats its stage matrices with period L
once the horizon's edges are far away.  A :class:`StationaryPlan` holds, as fixed-shape
arrays, one such period cut from the middle of an unrolled finite-horizon layout
(stages h0 .. h0+L-1, h0 = 1 mod L, far enough from time 1 that every slot of Z_h0 is a
real observation and from the end that no release is cut off); the stationary covariance
of Z_h0 is the fixed point of the composed L-stage filter map (:func:`stationary_filter`),
differentiable in the problem's arrays through :func:`jcco_jax.stationary.riccati.fixed_point`.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import RTOL
from ..errors import ProblemError
from ..core.filter import FilterResult, StepInputs, filter_step, stage_arrays
from ..problem import Params
from ..structure import InfoStructure, Layout, compile_structure
from .periodic import PeriodicModel, unroll
from .riccati import fixed_point

__all__ = ["StationaryPlan", "PlanStatic", "build_plan", "unrolled_params", "stationary_filter", "z_labels"]


class StationaryPlan(NamedTuple):
    """A periodic schedule on the unrolled layout (a pytree of arrays, no parameters).

    phase:  (H_u + 1,) int   phase (0..p-1) of each unrolled time index (tiles the arrays)
    layout: :class:`Layout` of the unrolled horizon H_u
    stages: (L,) int         the stages h0 .. h0+L-1 of one schedule period
    mask:   (L, n_V)         their measurement masks (baseline releases + the schedule's shares)
    price:  ()               communication cost per stage of the schedule
    """

    phase: jax.Array
    layout: Layout
    stages: jax.Array
    mask: jax.Array
    price: jax.Array


class PlanStatic(NamedTuple):
    """Static companions of a plan: the unrolled structure, h0, L and the schedule."""

    info: InfoStructure
    h0: int
    period: int
    schedule: tuple


def _check_schedule(model: PeriodicModel, schedule) -> tuple:
    p, n = model.period, model.problem.agents
    if not isinstance(schedule, (list, tuple)) or len(schedule) == 0:
        raise ProblemError("schedule: expected a non-empty list of lists of 1-based agents (one per phase)")
    L = len(schedule)
    if L % p:
        raise ProblemError(f"schedule: its length {L} must be a multiple of the problem's period {p}")
    out = []
    for j, s in enumerate(schedule):
        try:
            agents = sorted(int(a) for a in s)
        except (TypeError, ValueError):
            raise ProblemError(f"schedule[{j}]: expected a list of 1-based agents, got {s!r}") from None
        if len(set(agents)) != len(agents):
            raise ProblemError(f"schedule[{j}]: an agent is listed twice")
        for a in agents:
            if not 1 <= a <= n:
                raise ProblemError(f"schedule[{j}]: agent {a} is not in 1..{n}")
            if model.delay[a - 1, j % p] == 0:
                raise ProblemError(f"schedule[{j}]: agent {a}'s observation at phase {j % p + 1} is common at "
                                   f"once (nothing to share)")
        out.append(tuple(agents))
    return tuple(out)


def build_plan(model: PeriodicModel, schedule: Sequence[Sequence[int]]):
    """(:class:`StationaryPlan`, :class:`PlanStatic`) of a periodic schedule: ``schedule[j]``
    lists the agents that share their current observation at steps j, j + L, j + 2L, ..."""
    sched = _check_schedule(model, schedule)
    L = len(sched)
    maxD = model.max_delay
    h0 = 1 + L * max(1, math.ceil(maxD / L))
    H_u = h0 + L + maxD + 1
    problem = unroll(model, H_u)
    info = compile_structure(problem)
    bits = np.zeros(info.n_options)
    for k, o in enumerate(info.options):
        if o.share_time == o.label_time and o.agent in sched[(o.label_time - 1) % L]:
            bits[k] = 1.0
    lay = info.layout
    # schedule_mask + measured of jcco_jax.structure / jcco_jax.filter, in numpy (no tracing)
    mask = np.array(lay.base_mask, np.float64)
    np.add.at(mask, (np.asarray(lay.opt_stage)[:, None], np.asarray(lay.opt_comp)), bits[:, None] * np.asarray(lay.opt_on))
    n_m = np.asarray(lay.may_measure).shape[-1]
    mask[:, :n_m] *= np.asarray(lay.may_measure)
    stages = np.arange(h0, h0 + L)
    # the cut must repeat: the same layout one period later
    for name in ("sel_idx", "sel_on", "perm", "free_row", "free_col", "free_on"):
        a = np.asarray(getattr(lay, name))
        if not np.array_equal(a[h0], a[h0 + L]):
            raise ProblemError(f"stationary: internal error, the unrolled layout ({name}) is not periodic")
    if not np.array_equal(mask[h0], mask[h0 + L]):
        raise ProblemError("stationary: internal error, the unrolled mask is not periodic")
    dys = model.problem.obs_dims
    price = sum(model.problem.alpha[a - 1] * dys[a - 1] for s in sched for a in s) / L
    phase = np.arange(H_u + 1) % model.period
    plan = StationaryPlan(phase=jnp.asarray(phase, jnp.int64),
                          layout=jax.tree_util.tree_map(jnp.asarray, lay),
                          stages=jnp.asarray(stages, jnp.int64), mask=jnp.asarray(mask[stages], jnp.float64),
                          price=jnp.asarray(price, jnp.float64))
    return plan, PlanStatic(info=info, h0=h0, period=L, schedule=sched)


def unrolled_params(params: Params, phase) -> Params:
    """Periodic arrays (time axis p) tiled over the unrolled horizon (pure, differentiable)."""
    H = phase.shape[0] - 1
    t = phase[:H]
    return Params(A=params.A[t], B=params.B[t], E=params.E[t], Sigma_1=params.Sigma_1,
                  Sigma_0=params.Sigma_0[t], Sigma_obs=params.Sigma_obs[t], Q1=params.Q1[phase], Q2=params.Q2[t])


def _period_map(arrays: StepInputs, Sigma, n_m, rtol):
    """The composed filter map of one schedule period (arrays: :class:`StepInputs` (L, ...))."""
    step = functools.partial(filter_step, n_m=n_m, with_gain=False, rtol=rtol)
    S, _ = jax.lax.scan(step, Sigma, arrays)
    return S


def stationary_filter(params: Params, plan: StationaryPlan, rtol: float = RTOL) -> FilterResult:
    """See :func:`stationary_filter_residual` (this drops the residual)."""
    return stationary_filter_residual(params, plan, rtol)[0]


def stationary_filter_residual(params: Params, plan: StationaryPlan, rtol: float = RTOL):
    """The stationary CIB filter over one schedule period (pure, jittable, implicit gradients).

    params: one period of arrays (time axis p); returns a :class:`FilterResult` with a
    leading axis L: Sigma[j] (n_Z, n_Z) the covariance of Z_h given C_h at h = h0 + j, and
    G[j] (n_V, n_V) the composite gain of stage h (posterior mean of V_{h+1} = prior + G (V - prior)),
    and the fixed point's residual max |map(Sigma) - Sigma| ().
    """
    lay = plan.layout
    st = stage_arrays(unrolled_params(params, plan.phase), lay)
    s = plan.stages
    arrays = StepInputs(T=st.T[s], SigN=st.SigN[s], idx=lay.sel_idx[s], on=lay.sel_on[s], mask=plan.mask,
                        ref=jnp.ones_like(plan.mask))
    n_m = lay.may_measure.shape[-1]
    n_Z = lay.sel.shape[1]
    Sigma0 = jnp.zeros((n_Z, n_Z), st.T.dtype)
    Sig = fixed_point(lambda a, S: _period_map(a, S, n_m, rtol), arrays, Sigma0)
    step = functools.partial(filter_step, n_m=n_m, with_gain=True, rtol=rtol)
    last, out = jax.lax.scan(step, Sig, arrays)
    return out, jnp.max(jnp.abs(last - Sig))


def _ylab(i, t, ref, d, c):
    off = t - ref
    return f"Y{i}(h{off:+d})".replace("h+0", "h") + (f"[{c}]" if d > 1 else "")


def z_labels(info: InfoStructure, h: int, ref=None):
    """Names of the components of Z_h: 'X[k]' and 'Yi(h-a)[c]', times relative to ``ref`` (default h)."""
    ref = h if ref is None else ref
    lab = [f"X{'' if ref == h else f'(h{h - ref:+d})'}[{k}]" for k in range(info.state_dim)]
    for (i, t) in info.slots[h]:
        for c in range(info.obs_dims[i - 1]):
            lab.append(_ylab(i, t, ref, info.obs_dims[i - 1], c))
    return lab


def v_labels(info: InfoStructure, h: int):
    """Names of the components of V_{h+1} (stage h) in the layout's raw order (before ``perm``),
    times relative to h."""
    dx = info.state_dim
    lab = [f"X(h+1)[{k}]" for k in range(dx)]
    for i in range(1, info.agents + 1):
        for c in range(info.obs_dims[i - 1]):
            lab.append(_ylab(i, h + 1, h, info.obs_dims[i - 1], c))
    lab += z_labels(info, h)[dx:]
    return lab + ["pad"] * (info.n_V - len(lab))
