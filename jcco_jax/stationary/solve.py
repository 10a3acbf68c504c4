"""Stationary JCCO: the optimal steady-state schedule and controller, its cost, JSON and report."""

from __future__ import annotations

import time
from typing import Any, Dict, NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from ..programs import entry
from .. import certificate as cert
from .._numerics import RTOL, block_offsets, psd_solve, x64
from ..errors import ProblemError
from ..problem import Params, Problem
from ..structure import require_conditions
from .filter import (PlanStatic, StationaryPlan, build_plan, stationary_filter_residual, unrolled_params, v_labels,
                     z_labels)
from .periodic import PeriodicModel, periodic_model, unroll
from .riccati import PeriodicRiccati, check_detectable, check_stabilizable, periodic_riccati, psd_sqrt
from ..core.team import stage_values_lattice
from .search import howard, stage_index, window_graph, window_tables
from ..core.filter import FilterResult, stage_arrays

__all__ = ["StationaryResult", "Averages", "solve_stationary", "stationary_cost", "stationary_plan",
           "periodic_params", "check_stationary"]



class Averages(NamedTuple):
    """Average cost per stage of a fixed policy: total = control + communication."""

    total_cost: float
    control_cost: float
    communication_cost: float


class StationaryResult(NamedTuple):
    """The stationary optimum of a periodic problem (all costs per stage).

    schedule: ``period`` tuples of 1-based agents that share their current observation at
    phase j (steps j, j + period, ...; phase 1 is a time h = 1 mod period);
    controller: one dict per phase (see :func:`stationary_json`); arrays: the controller as
    arrays for simulation (:func:`jcco_jax.stationary.simulate.simulate_stationary`).
    """

    name: str
    problem_period: int
    total_cost: float
    control_cost: float
    communication_cost: float
    period: int
    schedule: Tuple[Tuple[int, ...], ...]
    no_sharing: Averages
    full_sharing: Averages
    method: str
    window_states: int
    iterations: int
    controller: Tuple[Dict[str, Any], ...]
    arrays: Dict[str, np.ndarray]
    model: PeriodicModel
    plan: StationaryPlan
    static: PlanStatic
    seconds: float


def periodic_params(problem: Problem) -> Params:
    """One period of the problem's arrays (time axis p, float64 jnp): the argument of
    :func:`stationary_cost`."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), periodic_model(problem).params)


def stationary_plan(problem, schedule: Sequence[Sequence[int]]) -> StationaryPlan:
    """The :class:`StationaryPlan` of a periodic schedule (``schedule[j]``: 1-based agents
    sharing their current observation at phase j; its length a multiple of the period)."""
    model = problem if isinstance(problem, PeriodicModel) else periodic_model(problem)
    return build_plan(model, schedule)[0]


def _stage_gain(Sig, Lam, K, fr, fc, fon, rtol: float = RTOL):
    """(value, F (du, n_Z)) of the stage problem min_F E||K e_x + F e_p||^2_Lam, e ~ N(0, Sig)."""
    dx = K.shape[1]
    LK = Lam @ K
    Hq = Lam[fr][:, fr] * (fon[:, None] * fon[None, :]) * Sig[fc][:, fc]
    bq = jnp.sum(LK[fr] * Sig[:dx, fc].T, axis=1) * fon
    f = psd_solve(Hq, -bq, rtol)
    val = jnp.vdot(LK @ Sig[:dx, :dx], K) + f @ Hq @ f + 2.0 * bq @ f
    F = jnp.zeros((K.shape[0], Sig.shape[0]), Sig.dtype).at[fr, fc].add(f * fon)
    return val, F


class _Parts(NamedTuple):
    """The stationary pieces of a periodic schedule, per stage j of its period L.

    const: (L,)           tr(P_{q+1} Sigma_0,q), the centralized part of the stage cost
    val:   (L,)           the stage problem's value (the private-information part)
    F:     (L, du, n_Z)   its optimal private-innovation gain
    filt:  :class:`FilterResult` (L, ...) of the stationary CIB filter
    ric:   :class:`PeriodicRiccati` of the control Riccati equation
    res_S: ()             the filter fixed point's residual
    """

    const: jax.Array
    val: jax.Array
    F: jax.Array
    filt: FilterResult
    ric: PeriodicRiccati
    res_S: jax.Array


def _parts(params: Params, plan: StationaryPlan, rtol: float = RTOL) -> _Parts:
    filt, res_S = stationary_filter_residual(params, plan, rtol)
    ric = periodic_riccati(params.A, params.B, params.Q1, params.Q2, rtol)
    L = plan.stages.shape[0]
    p = params.A.shape[0]
    q = jnp.arange(L) % p
    lay = plan.layout
    s = plan.stages
    const = jnp.einsum("jab,jab->j", ric.P[(q + 1) % p], params.Sigma_0[q])
    val, F = jax.vmap(lambda S, La, K, a, b, c: _stage_gain(S, La, K, a, b, c, rtol))(
        filt.Sigma, ric.Lam[q], ric.K[q], lay.free_row[s], lay.free_col[s], lay.free_on[s])
    return _Parts(const=const, val=val, F=F, filt=filt, ric=ric, res_S=res_S)


def stationary_cost(params: Params, plan: StationaryPlan, rtol: float = RTOL):
    """Average control + communication cost per stage of a fixed periodic schedule: ().

    params: one period of the problem's arrays (:func:`periodic_params`; A (p, dx, dx), B
    (p, dx, du), E (p, dy, dx), Sigma_0 (p, dx, dx), Sigma_obs (p, dy, dy), Q1 (p, dx, dx),
    Q2 (p, du, du); Sigma_1 is unused); plan: :func:`stationary_plan`.  Pure and jittable;
    reverse-mode gradients in ``params`` come from the implicit function theorem at the
    fixed points of the control Riccati equation and of the CIB filter.
    """
    parts = _parts(params, plan, rtol)
    return jnp.mean(parts.const + parts.val) + plan.price


_stationary_cost = jax.jit(stationary_cost)


@jax.jit
def _controller_arrays(params: Params, plan: StationaryPlan):
    parts = _parts(params, plan)
    ric, filt = parts.ric, parts.filt
    lay = plan.layout
    st = stage_arrays(unrolled_params(params, plan.phase), lay)
    s = plan.stages
    p = params.A.shape[0]
    q = jnp.arange(s.shape[0]) % p
    return dict(const=parts.const, val=parts.val, F=parts.F, K=ric.K[q], Lam=ric.Lam[q], P=ric.P, Sigma=filt.Sigma,
                G=filt.G, T=st.T[s], Tu=st.Tu[s], sel_idx=lay.sel_idx[s], sel_on=lay.sel_on[s], perm=lay.perm[s],
                mask=plan.mask, res_P=ric.residual, res_S=parts.res_S,
                scale_P=jnp.max(jnp.abs(ric.P)), scale_S=jnp.max(jnp.abs(filt.Sigma)))


@jax.jit
def _stage_values(Sigma, Lam, K, index):
    """f (L, 2^m) of every phase's window states; index: the :class:`StageIndex` of :func:`stage_index`."""
    xs = (Sigma, index.ridx, index.sidx, index.s_on, Lam, K, index.fr, index.fcR, index.fon)
    return jax.lax.map(lambda x: stage_values_lattice(*x, RTOL), xs)


def _check_converged(arr) -> None:
    for what, r, sc in (("control Riccati equation", arr["res_P"], arr["scale_P"]),
                        ("CIB filter", arr["res_S"], arr["scale_S"])):
        if not np.isfinite(r) or not np.isfinite(sc) or r > 1e-8 * cert.magnitude(sc):
            raise ProblemError(f"{what}: the stationary iteration does not converge to a finite solution "
                               f"(residual {float(r):.3g}; check the problem's scaling)")


def check_stationary(model: PeriodicModel, horizon_check: Optional[Problem] = None) -> None:
    """The existence conditions, each refused in one line: (A, B) stabilizable,
    (A, Q1^{1/2}) detectable, (A, E) detectable (the no-sharing CIB filter is stable: every
    observation is released after a bounded delay), and the paper's conditions on one
    unrolled stretch of the periodic problem."""
    P = model.params
    check_stabilizable(P.A, P.B, "(A, B)")
    check_detectable(P.A, psd_sqrt(P.Q1), "(A, Q1^{1/2})",
                     " in the state cost, so the control Riccati equation has no stabilising solution")
    check_detectable(P.A, P.E, "(A, E)",
                     " from the observations the baseline releases, so the no-sharing CIB filter is unstable")
    require_conditions(horizon_check if horizon_check is not None else unroll(model, 3 * model.period + 2 * model.max_delay + 2))


def _averages(const, f_vals, comm) -> Averages:
    c = float(const + np.mean(f_vals))
    return Averages(total_cost=c + comm, control_cost=c, communication_cost=comm)


@entry
@x64
def solve_stationary(problem: Problem, *, prune: bool = True) -> StationaryResult:
    """The optimal steady-state schedule and controller of a periodic problem (one call).

    Detects the period (refusing a non-periodic file with the first key and time that
    break it), checks existence, tabulates the stationary stage values of every window state
    and finds the minimum mean cycle by Howard's policy iteration; ``prune=False`` searches
    every open-loop schedule (any share time before the release), the check of dominance.

    Args:
        problem: a problem whose entries repeat with a period (e.g. time invariant).
        prune: only share-at-once-or-never schedules (exact: docs/stationary.md).

    Returns:
        :class:`StationaryResult`: the optimal average cost per stage (total, control,
        communication), the periodic schedule (per phase, the agents that share their current
        observation), no-sharing and full-sharing averages, and the stationary controller.

    Example:
        >>> import jcco_jax
        >>> r = jcco_jax.solve_stationary(jcco_jax.load_problem("examples/two_agents.json"))
        >>> r.period, r.schedule, round(r.total_cost, 4), round(r.no_sharing.total_cost, 4)
        (1, ((),), 2.1114, 2.1114)
    """
    t0 = time.perf_counter()
    model = periodic_model(problem)
    check_stationary(model)
    pj = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), model.params)
    p = model.period
    plan0, static0 = build_plan(model, [()] * p)
    tab = window_tables(static0, problem.alpha)
    base = {k: np.asarray(v) for k, v in _controller_arrays(pj, plan0).items()}
    _check_converged(base)
    index = stage_index(static0, tab, base["Lam"], base["K"], problem.control_dims)
    const = float(np.mean(base["const"]))
    f = np.asarray(_stage_values(jnp.asarray(base["Sigma"]), jnp.asarray(base["Lam"]), jnp.asarray(base["K"]), index))
    if not np.all(np.isfinite(f[:, 0])) or not np.isfinite(const):
        raise ProblemError("CIB filter: the no-sharing stationary covariance is not finite (check the problem's scaling)")
    m = tab.real.shape[1]
    succ, w = window_graph(tab, f, prune=prune)
    cyc = howard(succ, w)
    n = 1 << m
    # the cycle as (phase, sigma), rotated to start at phase 0
    nodes = [(int(v) // n, int(v) % n) for v in cyc.cycle]
    k0 = min((k for k, (j, s) in enumerate(nodes) if j == 0), key=lambda k: (nodes[k][1], k))
    nodes = nodes[k0:] + nodes[:k0]
    L = len(nodes)
    schedule, added = [], []
    for k, (j, s) in enumerate(nodes):
        jp, sp = nodes[k - 1]
        shift = np.where(tab.nxt[jp] >= 0, np.left_shift(1, np.maximum(tab.nxt[jp], 0)), 0)
        tau = int(sum(int(shift[b]) for b in range(m) if (sp >> b) & 1 and tab.real[jp, b]))
        new = s & ~tau
        added.append(new)
        schedule.append(tuple(sorted({int(tab.agent[j, b]) for b in range(m) if (new >> b) & 1})))
    if not prune and any(tab.new[j, b] == 0 for (j, s), a in zip(nodes, added) for b in range(m) if (a >> b) & 1):
        raise ProblemError("stationary: the unpruned optimum shares an observation late "
                           "(dominance says it never needs to); report this problem")
    comm = float(np.mean([sum(tab.price[j, b] for b in range(m) if (a >> b) & 1) for (j, _), a in zip(nodes, added)]))
    control = const + float(np.mean([f[j, s] for j, s in nodes]))
    total = control + comm
    no_sh = _averages(const, f[:, 0], 0.0)
    full = [int(sum(1 << b for b in range(m) if tab.real[j, b])) for j in range(p)]
    full_comm = float(np.mean([sum(tab.price[j, b] for b in range(m) if tab.new[j, b]) for j in range(p)]))
    full_sh = _averages(const, [f[j, full[j]] for j in range(p)], full_comm)
    if not cert.agree(total, const + cyc.value):
        raise ProblemError("numerical failure: the stationary cycle and its schedule disagree (check the problem's scaling)")
    # the controller of the optimal schedule (its own stationary filter: a second, independent route)
    plan, static = build_plan(model, schedule)
    arr = {k: np.asarray(v) for k, v in _controller_arrays(pj, plan).items()}
    _check_converged(arr)
    control2 = float(np.mean(arr["const"] + arr["val"]))
    if not cert.agree(control2, control, 1e-8):
        raise ProblemError(f"numerical failure: the stationary schedule's own filter gives {control2!r} "
                           f"and the window-state tables {control!r}")
    controller = _controller(static, arr, schedule, problem)
    states = int(sum(1 << int(tab.real[j].sum()) for j in range(p)))
    method = (f"minimum mean cycle (Howard policy iteration) over {states} window states "
              f"({p} phase{'s' if p > 1 else ''})" + ("" if prune else ", every share time (unpruned)"))
    return StationaryResult(
        name=problem.name, problem_period=p, total_cost=total, control_cost=control, communication_cost=comm,
        period=L, schedule=tuple(schedule), no_sharing=no_sh, full_sharing=full_sh, method=method,
        window_states=states, iterations=cyc.iterations, controller=controller, arrays=arr, model=model, plan=plan,
        static=static, seconds=time.perf_counter() - t0)


def _controller(static: PlanStatic, arr, schedule, problem: Problem):
    info, h0 = static.info, static.h0
    cu = block_offsets(problem.control_dims)
    out = []
    for j in range(static.period):
        h = h0 + j
        zl = z_labels(info, h)
        nz = len(zl)
        F = arr["F"][j]
        Sig = arr["Sigma"][j]
        private = []
        for i in range(1, problem.agents + 1):
            cols = [c for c in range(info.state_dim, nz)
                    if zl[c].startswith(f"Y{i}(") and Sig[c, c] > 1e-12 * float(np.max(np.diag(Sig)))]
            if not cols:
                continue
            private.append({"agent": i, "innovations": [zl[c] for c in cols],
                            "gain": F[cu[i - 1]:cu[i]][:, cols].tolist()})
        perm = arr["perm"][j]
        vl = v_labels(info, h)
        meas = [k for k in range(arr["mask"].shape[1]) if arr["mask"][j, k] > 0]
        zn = z_labels(info, h + 1, ref=h)
        rows = arr["sel_idx"][j][: len(zn)]
        G = arr["G"][j]
        out.append({
            "phase": j + 1, "shares": list(schedule[j]),
            "common_gain": (-arr["K"][j]).tolist(),
            "private_gains": private,
            "filter": {"state": zn, "measured": [vl[perm[k]] for k in meas],
                       "gain": G[np.ix_(rows, meas)].tolist()},
        })
    return tuple(out)
