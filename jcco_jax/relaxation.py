"""Relaxed communication weights: a differentiable schedule cost J(w) and gradient search.

The relaxation.  Option o = (i, t, s) with weight w_o in [0, 1] sends every component c of
Y_{i,t} at time s through a Gaussian channel: the common information receives
sqrt(w_o) Y_c + sqrt(1 - w_o) V_c, with V_c ~ N(0, S_c) independent of everything and S_c
the unconditional variance of Y_c under zero control (:func:`reference_variances`).  The
relaxed problem is again a partially nested LQG team, now with a Gaussian common
measurement, so its optimal control cost J(w) comes from the same CIB filter and Theorem 4
recursion as the exact schedules (``filter._condition_on`` conditions through the channel);
the communication cost is ``w @ option_cost`` (alpha_i d_y^i per unit weight).

Properties (tests/test_relaxation.py): J is continuous on [0, 1]^k, equals the exact
schedule cost at every 0/1 vertex, equals the Ho-Chu optimum of the channel problem at
interior points, and is smooth on [0, 1)^k, w = 0 included (the channel gain
w col / (w S_kk + (1 - w) S_c) has a finite derivative there).

Two engines compute the same J(w):

* ``"riccati"``: the Theorem 4 path (one ``lax.scan`` forward, one backward);
* ``"decomposition"``: the per-time decomposition of docs/decomposition.md.  The relaxed
  cost is const + sum_h f_h(w), f_h the static team problem of time h on the no-sharing
  CIB covariance conditioned on the channels of the options shared by h (a static slot
  measured at s through a channel is the same Gaussian measurement at every later time);
  the H stage problems are independent, so they are vmapped instead of scanned.

The search (:func:`relax_search`): logits theta, w = sigmoid(theta); any optax
transformation (default: Adam with a cosine-decayed step); restarts vmapped (and instances
vmapped in :func:`relax_search_batch`); each restart's weights rounded at 1/2 (an
observation shared at several times keeps its earliest share); then a best-improvement
local search over single moves (share one observation at another time, or stop sharing
it), every move costed exactly by the Theorem 4 path, so the result is never worse than
the best rounded schedule.
"""

from __future__ import annotations

import functools
import time
from typing import Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._numerics import RTOL, as_jax, concrete, sym, x64
from .core.team import no_sharing_basis, stage_value
from .errors import ProblemError
from .core.filter import channel_gain, reference_variances, stage_arrays
from .problem import Params, Problem
from .schedule import batched_control_cost, control_cost
from .sharding import default_devices, device_mesh, pad_batch, pad_to_multiple, sharded_batch_map, to_host
from .structure import InfoStructure, Layout, compile_structure, require_conditions

__all__ = [
    "RelaxedProblem", "RelaxedTables", "relaxed_problem", "relaxed_tables", "relaxed_control_cost",
    "relaxed_objective", "relaxed_control_cost_decomposition", "relaxed_objective_decomposition",
    "relaxed_total_cost", "round_weights", "local_search", "default_optimizer", "optimize_logits",
    "RelaxResult", "relax_search", "relax_search_batch", "ENGINES",
]

ENGINES = ("riccati", "decomposition")


# ----------------------------------------------------------------------------- the relaxed cost


class RelaxedProblem(NamedTuple):
    """Data of the Theorem 4 engine (a pytree; stack ``params`` over instances to vmap).

    params: :class:`Params`; layout: :class:`Layout`; ref_var: (H+1, n_V) channel
    reference variances S_c in the layout's component order (1 where a component is
    deterministic, which no channel then changes).
    """

    params: Params
    layout: Layout
    ref_var: jax.Array


def _positive_ref(ref):
    return jnp.where(ref > 0, ref, 1.0)


def _reference(params: Params, layout: Layout):
    return _positive_ref(reference_variances(stage_arrays(params, layout), layout))


def relaxed_control_cost(rp: RelaxedProblem, weights, rtol: float = RTOL):
    """J(w), the optimal control cost of the channel problem: a scalar (weights (k,))."""
    return control_cost(rp.params, rp.layout, weights, rtol, ref_var=rp.ref_var)


def relaxed_objective(rp: RelaxedProblem, weights, rtol: float = RTOL):
    """J(w) + w @ option_cost: a scalar."""
    return relaxed_control_cost(rp, weights, rtol) + weights @ rp.layout.option_cost


class RelaxedTables(NamedTuple):
    """Data of the decomposition engine; H times, M channel measurements per time, d = max d_y.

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


def _measurement_index(info: InfoStructure):
    """(m_opt, m_comp, m_on) numpy tables: at time h, the options shared by h of slots(h)."""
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


def _tables(params: Params, layout: Layout, ref_var, m_opt, m_comp, m_on, rtol=RTOL) -> RelaxedTables:
    """Pure (vmappable over ``params``): the parameter-dependent part of :class:`RelaxedTables`."""
    const, Sigma, Lam, K = no_sharing_basis(params, layout, rtol)
    # reference variance of option o's components: ref_var at its share stage and V components
    opt_ref = ref_var[layout.opt_stage[:, None], layout.opt_comp]                   # (k, d)
    opt_ref = jnp.concatenate([opt_ref, jnp.ones((1, opt_ref.shape[1]))])           # padding option k
    m_ref = jnp.where(m_on > 0, opt_ref[m_opt], 1.0)
    return RelaxedTables(const=const, Sigma=Sigma, Lam=Lam, K=K, fr=layout.free_row[1:],
                         fc=layout.free_col[1:], fon=layout.free_on[1:], m_opt=m_opt, m_comp=m_comp, m_on=m_on,
                         m_ref=m_ref, option_cost=layout.option_cost)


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


def relaxed_control_cost_decomposition(rt: RelaxedTables, weights, rtol: float = RTOL):
    """J(w) by the per-time decomposition: a scalar (weights (k,)); equals :func:`relaxed_control_cost`."""
    wp = jnp.concatenate([weights, jnp.zeros((1,), weights.dtype)])

    def one(Sig, Lam, K, fr, fc, fon, m_opt, m_comp, m_on, m_ref):
        S = _condition_channels(Sig, wp[m_opt], m_comp, m_on, m_ref, rtol)
        return stage_value(S, Lam, K, fr, fc, fon, rtol)

    f = jax.vmap(one)(rt.Sigma, rt.Lam, rt.K, rt.fr, rt.fc, rt.fon, rt.m_opt, rt.m_comp, rt.m_on, rt.m_ref)
    return rt.const + jnp.sum(f)


def relaxed_objective_decomposition(rt: RelaxedTables, weights, rtol: float = RTOL):
    """J(w) + w @ option_cost by the decomposition: a scalar."""
    return relaxed_control_cost_decomposition(rt, weights, rtol) + weights @ rt.option_cost


_reference_jit = jax.jit(_reference)
_tables_jit = jax.jit(_tables)


def _concrete_tree(tree, where: str):
    """``tree`` unchanged after checking that no leaf is a tracer (what a cache may keep)."""
    for leaf in jax.tree_util.tree_leaves(tree):
        if isinstance(leaf, jax.core.Tracer):
            raise AssertionError(f"{where}: a traced value would outlive its trace")  # pragma: no cover
    return tree


@x64
def relaxed_problem(problem: Problem, info: Optional[InfoStructure] = None) -> RelaxedProblem:
    """The Theorem 4 engine's data for ``problem`` (conditions checked).

    Always concrete arrays, even when called inside ``jit``/``grad``/``vmap``: the data
    depend only on the (NumPy) problem, so they are computed eagerly
    (``jax.ensure_compile_time_eval``) and never become tracers of the caller's trace.
    Build it once and close over it: ``jax.jit(lambda w: relaxed_objective(rp, w))``.
    """
    require_conditions(problem)
    info = info or compile_structure(problem)
    with jax.ensure_compile_time_eval():
        params, layout = as_jax(problem.params), as_jax(info.layout)
        rp = RelaxedProblem(params=params, layout=layout, ref_var=_reference_jit(params, layout))
    return _concrete_tree(rp, "relaxed_problem")


@x64
def relaxed_tables(problem: Problem, info: Optional[InfoStructure] = None) -> RelaxedTables:
    """The decomposition engine's data for ``problem`` (conditions checked); concrete even
    under a trace, like :func:`relaxed_problem`."""
    require_conditions(problem)
    info = info or compile_structure(problem)
    with jax.ensure_compile_time_eval():
        params, layout = as_jax(problem.params), as_jax(info.layout)
        idx = tuple(jnp.asarray(x) for x in _measurement_index(info))
        rt = _tables_jit(params, layout, _reference_jit(params, layout), *idx)
    return _concrete_tree(rt, "relaxed_tables")


#: id(problem) -> (problem, RelaxedProblem), at most 16 entries.  Filled only with concrete
#: arrays (:func:`relaxed_problem` computes eagerly even under a trace), so a first call
#: under ``jit``/``grad``/``vmap`` cannot leave tracers here (issue 16).
_CACHE: dict = {}


def _cached_relaxed_problem(problem: Problem) -> RelaxedProblem:
    key = id(problem)
    hit = _CACHE.get(key)
    if hit is None or hit[0] is not problem:
        rp = relaxed_problem(problem)
        if len(_CACHE) >= 16:
            _CACHE.pop(next(iter(_CACHE)))
        hit = (problem, _concrete_tree(rp, "relaxed_total_cost cache"))
        _CACHE[key] = hit
    return hit[1]


_objective_jit = jax.jit(relaxed_objective)
_objective_decomposition_jit = jax.jit(relaxed_objective_decomposition)


def relaxed_total_cost(problem, weights):
    """J(w) + alpha-cost of the float64 weights (k,) in the spec's option order: a scalar.

    ``problem``: a :class:`Problem` (its :class:`RelaxedProblem` is built once, eagerly,
    and reused), a :class:`RelaxedProblem` (Theorem 4 engine; its arrays may be traced,
    e.g. stacked instances under ``vmap`` or ``grad`` in ``params``) or a
    :class:`RelaxedTables` (decomposition engine).  Concrete weights outside [0, 1] are
    refused (traced ones cannot be checked).  Jittable, vmappable and differentiable in
    ``weights`` in any order of first use (close over ``problem``), e.g.
    ``jax.grad(lambda w: relaxed_total_cost(problem, w))``.  64-bit JAX must be enabled
    for tracing (``jax.config.update('jax_enable_x64', True)``); float32 weights are refused.
    """
    if isinstance(problem, RelaxedTables):
        data, objective, cost = problem, _objective_decomposition_jit, problem.option_cost
    elif isinstance(problem, RelaxedProblem):
        data, objective, cost = problem, _objective_jit, problem.layout.option_cost
    elif isinstance(problem, Problem):
        data = _cached_relaxed_problem(problem)
        objective, cost = _objective_jit, data.layout.option_cost
    else:
        raise TypeError(f"relaxed_total_cost: expected a Problem, RelaxedProblem or RelaxedTables, "
                        f"got {type(problem).__name__}")
    w = jnp.asarray(weights)
    if w.dtype != jnp.float64:
        raise TypeError(f"relaxed_total_cost: weights must be float64, got {w.dtype} (enable jax_enable_x64)")
    if w.shape != cost.shape:
        raise ProblemError(f"weights: expected shape {tuple(cost.shape)}, got {tuple(w.shape)}")
    wn = concrete(w)
    if wn is not None:                           # concrete weights: refuse what would give NaN
        if not np.all(np.isfinite(wn) & (wn >= 0) & (wn <= 1)):
            raise ProblemError("weights: every weight must be a finite number in [0, 1]")
    return objective(data, w)


# ----------------------------------------------------------------------------- rounding, local search


def _obs_of_option(info: InfoStructure) -> np.ndarray:
    out = np.zeros(info.n_options, np.int64)
    for q, opts in enumerate(info.choice_options):
        out[list(opts)] = q
    return out


def round_weights(info: InfoStructure, weights, threshold: float = 0.5) -> np.ndarray:
    """0/1 schedule(s) from weights (..., k): w >= threshold shares; an observation
    selected at several times keeps its earliest share (same information, one price)."""
    w = np.asarray(weights)
    bits = (w >= threshold).astype(np.int64)
    for opts in info.choice_options:            # sorted by share time
        opts = list(opts)
        sub = bits[..., opts]
        first = np.cumsum(sub, axis=-1) == 1
        bits[..., opts] = sub * first
    return bits


def _neighbours(bits: np.ndarray, same_obs: np.ndarray) -> np.ndarray:
    """Every single move from ``bits`` (k,): row o toggles option o (switching it on
    clears the observation's other share times): (k, k)."""
    nb = np.where(same_obs, 0, bits[None, :])
    np.fill_diagonal(nb, 1 - bits)
    return nb


def _batch_size(k: int, chunk: int = 1024) -> int:
    """One padded batch shape per problem (a power of two >= k + 1, at most ``chunk``)."""
    return min(chunk, 1 << int(np.ceil(np.log2(k + 1))))


def _exact_costs(params, layout, bits, size: int):
    """Theorem 4 control costs of the schedules ``bits`` (m, k), in padded batches of ``size``."""
    out = []
    for s in range(0, bits.shape[0], size):
        b = bits[s:s + size]
        bb = np.concatenate([b, np.repeat(b[:1], size - b.shape[0], axis=0)])
        out.append(np.asarray(batched_control_cost(params, layout, jnp.asarray(bb, jnp.float64)))[: b.shape[0]])
    return np.concatenate(out)


def _pair_neighbours(single: np.ndarray, same_obs: np.ndarray, moves: np.ndarray) -> np.ndarray:
    """Two single moves on different observations: (P, k)."""
    ia, ib = np.triu_indices(len(moves), 1)
    ia, ib = moves[ia], moves[ib]
    keep = ~same_obs[ia, ib]
    ia, ib = ia[keep], ib[keep]
    return np.where(same_obs[ib], single[ib], single[ia])


def local_search(info: InfoStructure, params, layout, bits, *, max_rounds: Optional[int] = None,
                 chunk: Optional[int] = None, allowed=None, pairs="auto", start_control: Optional[float] = None):
    """Best-improvement descent, every schedule costed exactly (Theorem 4).

    Moves: single moves (share an observation at another allowed time, or stop sharing it),
    and, when no single move improves, pairs of single moves on two observations
    (``pairs``: True, False or "auto" = when at most 64 options are allowed).  ``allowed``
    (k,) bool restricts the options a move may switch on; ``start_control`` is the control
    cost of ``bits`` when the caller already has it.  Returns (bits, total_cost,
    control_cost, rounds, evaluations); never worse than ``bits``.
    """
    option_cost = np.asarray(layout.option_cost)
    obs = _obs_of_option(info)
    same_obs = obs[:, None] == obs[None, :]
    allowed = np.ones(info.n_options, bool) if allowed is None else np.asarray(allowed, bool)
    bits = np.asarray(bits, np.int64)
    use_pairs = (int(allowed.sum()) <= 64) if pairs == "auto" else bool(pairs)
    chunk = chunk or _batch_size(info.n_options)
    ctrl = float(_exact_costs(params, layout, bits[None], chunk)[0]) if start_control is None else float(start_control)
    best = ctrl + float(bits @ option_cost)
    rounds = evals = 0
    while info.n_options and (max_rounds is None or rounds < max_rounds):
        moves = np.flatnonzero(allowed | (bits > 0))
        single = _neighbours(bits, same_obs)
        improved = False
        for nb in (single[moves], _pair_neighbours(single, same_obs, moves) if use_pairs else None):
            if nb is None or nb.shape[0] == 0:
                continue
            c = _exact_costs(params, layout, nb, chunk)
            tot = c + nb @ option_cost
            evals += nb.shape[0]
            j = int(np.argmin(tot))
            if tot[j] < best - 1e-12 * max(1.0, abs(best)):
                bits, best, ctrl, improved = nb[j], float(tot[j]), float(c[j]), True
                break
        rounds += 1
        if not improved:
            break
    return bits, best, ctrl, rounds, evals


# ----------------------------------------------------------------------------- gradient search


@functools.lru_cache(maxsize=16)
def default_optimizer(steps: int, learning_rate: float = 0.2) -> optax.GradientTransformation:
    """Adam on the logits with a cosine-decayed step (to 1% of ``learning_rate``)."""
    return optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.01))


def optimize_logits(objective: Callable, data, theta0, optimizer: optax.GradientTransformation, steps: int):
    """Minimise objective(data, sigmoid(theta)) from theta0 (k,): (theta (k,), values (steps,)).

    Pure; vmap over ``theta0`` (restarts) and over ``data`` (stacked instances).
    ``values[s]`` is the objective before update s.
    """
    def loss(theta):
        return objective(data, jax.nn.sigmoid(theta))

    def step(carry, _):
        theta, state = carry
        val, g = jax.value_and_grad(loss)(theta)
        updates, state = optimizer.update(g, state, theta)
        return (optax.apply_updates(theta, updates), state), val

    (theta, _), values = jax.lax.scan(step, (theta0, optimizer.init(theta0)), None, length=steps)
    return theta, values


@functools.lru_cache(maxsize=8)
def _masked(objective: Callable) -> Callable:
    """objective on (data, mask): options outside the mask keep weight 0."""
    def f(data_mask, w):
        data, mask = data_mask
        return objective(data, w * mask)
    return f


@functools.lru_cache(maxsize=32)
def _runner(objective: Callable, optimizer: optax.GradientTransformation, steps: int, batched: bool,
            devices: Optional[int] = None):
    """jit(vmap over restarts [, vmap over instances, split over the devices]) of
    optimize_logits + final values."""
    def one(data, theta0):
        theta, values = optimize_logits(objective, data, theta0, optimizer, steps)
        w = jax.nn.sigmoid(theta) * data[1]
        return w, objective(data, w), values

    f = jax.vmap(one, in_axes=(None, 0))
    if batched:
        f = sharded_batch_map(jax.vmap(f, in_axes=(0, 0)), device_mesh(devices), (True, True))
    return jax.jit(f)


class RelaxResult(NamedTuple):
    """Outcome of :func:`relax_search` for one problem.

    weights: (k,) relaxed weights of the best restart; relaxed_total: its J(w) + alpha-cost;
    rounded_bits / rounded_total: the best rounded restart (costed exactly);
    improved_bits / improved_total / improved_control: after the local search;
    history: (restarts, steps) objective per step; restart_totals: (restarts,) relaxed
    optimum of each restart; rounds, evaluations: local-search rounds and exact costings;
    steps, restarts, engine; seconds: wall time (compilation included).
    """

    weights: np.ndarray
    relaxed_total: float
    rounded_bits: np.ndarray
    rounded_total: float
    improved_bits: np.ndarray
    improved_total: float
    improved_control: float
    history: np.ndarray
    restart_totals: np.ndarray
    rounds: int
    evaluations: int
    steps: int
    restarts: int
    engine: str
    seconds: float


def _initial_logits(key, restarts: int, k: int):
    """Restart 0 at w = 1/2 everywhere; the others with w uniform on (0.05, 0.95)."""
    u = jax.random.uniform(key, (restarts, k), jnp.float64, 0.05, 0.95)
    u = u.at[0].set(0.5)
    return jnp.log(u) - jnp.log1p(-u)


def _choose_engine(engine: str) -> str:
    if engine == "auto":
        return "decomposition"
    if engine not in ENGINES:
        raise ProblemError(f"engine: expected auto or one of {', '.join(ENGINES)}, got {engine!r}")
    return engine


@x64
def relax_search_batch(problems: Sequence[Problem], *, steps: int = 200, restarts: int = 8,
                       optimizer: Optional[optax.GradientTransformation] = None, learning_rate: float = 0.2,
                       seed: int = 0, engine: str = "auto", polish: bool = True, prune: bool = True,
                       pairs="auto", max_rounds: Optional[int] = None, devices: Optional[int] = None) -> list:
    """:func:`relax_search` for several instances of one structure and size (stacked, vmapped).

    All problems must share the information structure (baseline, sizes); their arrays and
    prices may differ.  The instances are split over ``devices`` local devices (default:
    as many as there are instances; after ``jax.distributed.initialize``, every device of
    every process, :mod:`jcco_jax.sharding`).  Returns one :class:`RelaxResult` per problem.
    """
    t0 = time.perf_counter()
    if steps < 1 or restarts < 1:
        raise ProblemError("relax: steps and restarts must be >= 1")
    engine = _choose_engine(engine)
    problems = list(problems)
    if not problems:
        raise ProblemError("relax: no problems given")
    infos = []
    for p in problems:
        require_conditions(p)
        infos.append(compile_structure(p))
    info = infos[0]
    for p, inf in zip(problems, infos):
        if (inf.slots, inf.options, inf.obs_dims, inf.control_dims) != (info.slots, info.options, info.obs_dims,
                                                                         info.control_dims):
            raise ProblemError(f"relax: problem {p.name!r} has a different information structure from the first")
    k = info.n_options
    layouts = [as_jax(inf.layout) for inf in infos]
    params = [as_jax(p.params) for p in problems]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    P, L = stack(params), stack(layouts)
    ref = jax.vmap(_reference_jit)(P, L)
    if engine == "riccati":
        data, objective = RelaxedProblem(P, L, ref), relaxed_objective
    else:
        idx = tuple(jnp.asarray(x) for x in _measurement_index(info))
        data = jax.vmap(_tables_jit, in_axes=(0, 0, 0, None, None, None))(P, L, ref, *idx)
        objective = relaxed_objective_decomposition
    allowed = np.array([(o.share_time == o.label_time) or not prune for o in info.options], bool)
    data = (data, jnp.broadcast_to(jnp.asarray(allowed, jnp.float64), (len(problems), k)))
    objective = _masked(objective)
    optimizer = optimizer or default_optimizer(steps, learning_rate)
    # the same starting points for every instance: a problem's answer does not depend on its batch
    theta0 = jnp.broadcast_to(_initial_logits(jax.random.PRNGKey(seed), restarts, k), (len(problems), restarts, k))
    n = len(problems)
    if devices is None:
        devices = default_devices(n)
    size = pad_to_multiple(n, device_mesh(devices))
    W, finals, hist = _runner(objective, optimizer, steps, True, devices)(pad_batch(data, size),
                                                                         pad_batch(theta0, size))
    W, finals, hist = (x[:n] for x in to_host((W, finals, hist)))
    t_relax = time.perf_counter() - t0
    out = []
    for s, (p, inf) in enumerate(zip(problems, infos)):
        t1 = time.perf_counter()
        rounded = np.unique(round_weights(info, W[s]), axis=0)
        ctrl = _exact_costs(params[s], layouts[s], rounded, _batch_size(k))
        tot = ctrl + rounded @ np.asarray(inf.layout.option_cost)
        j = int(np.argmin(tot))
        rb, rt = rounded[j], float(tot[j])
        if polish:
            ib, it, ic, rounds, evals = local_search(inf, params[s], layouts[s], rb, max_rounds=max_rounds,
                                                     allowed=allowed, pairs=pairs, start_control=ctrl[j])
        else:
            ib, it, ic, rounds, evals = rb, rt, float(ctrl[j]), 0, 0
        if not all(np.isfinite(v) for v in (rt, it, *finals[s])):
            raise ProblemError("numerical failure: a relaxed or exact cost is not finite (check the problem's scaling)")
        b = int(np.argmin(finals[s]))
        out.append(RelaxResult(weights=W[s, b], relaxed_total=float(finals[s, b]), rounded_bits=rb, rounded_total=rt,
                               improved_bits=np.asarray(ib, np.int64), improved_total=float(it),
                               improved_control=float(ic), history=hist[s], restart_totals=finals[s],
                               rounds=rounds, evaluations=evals + len(rounded), steps=steps, restarts=restarts,
                               engine=engine, seconds=t_relax / len(problems) + time.perf_counter() - t1))
    return out


def relax_search(problem: Problem, **kwargs) -> RelaxResult:
    """Gradient-based schedule search on the relaxed cost, rounding, exact local search.

    Keyword arguments: steps (200), restarts (8), optimizer (any optax transformation;
    default :func:`default_optimizer`), learning_rate (0.2, for the default), seed (0),
    engine ("auto" = "decomposition", or "riccati"), polish (local search, True),
    prune (True: only options that share an observation at its own time get a weight and
    may be switched on by the local search -- exact, since sharing at once dominates sharing
    later when the price does not depend on the time, docs/decomposition.md),
    pairs (pair moves in the local search: "auto" = when at most 64 options are allowed),
    max_rounds (None: until no move improves).
    """
    return relax_search_batch([problem], **kwargs)[0]


# ----------------------------------------------------------------------------- answers
