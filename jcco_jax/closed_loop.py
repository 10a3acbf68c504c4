"""Closed-loop communication (Section V, Algorithm 1) in the linear-quadratic case.

Under Assumption 4 the message M_h may depend on the common information before sharing,
C_{h^-}, and on past messages.  docs/closed_loop.md proves (via the per-time decomposition
of docs/decomposition.md, which holds for *every* strategy) that the value functions of
Algorithm 1 are

    V_{h^-}(Theta, M_{1:h-1}) = q_h(Theta) + W_h(M_{1:h-1}),

with a quadratic part q_h that does not depend on the message history, and a constant
W_h that does not depend on Theta.  Hence the optimal communication rule
g^m_h(C_{h^-}, M_{1:h-1}) does not depend on the realised common information, and the
closed-loop optimum equals the open-loop optimum.

:func:`two_phase_beliefs` is the two-phase CIB filter (Theta and Sigma at h^- and h^+, batched
over message histories and data paths); :func:`value_functions` gives the value functions in
closed form (Theta' R_h Theta + constants) with the control prescriptions.
:func:`closed_loop_solve` runs Algorithm 1 on the tree of message histories (every M_h
a subset of the options of time h whose observation is not yet shared), with stage costs
f_h(sigma_h(M_{1:h})) and prices, certifies that the Riccati quadratic parts R_h are the
same for every history it visits, and returns the optimal rule; beyond ``max_histories``
it collapses histories to the states sigma_h (the decomposition's dynamic program, the
same recursion).  :func:`simulate_closed_loop` evaluates any closed-loop rule by Monte
Carlo on the true system with the team-optimal controls for the realised messages (the
two-phase filter's means and Algorithm 1's prescriptions of the realised history).
"""

from __future__ import annotations

import itertools
from typing import Callable, Dict, List, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from .programs import entry
from ._numerics import RTOL, as_jax, block_offsets, x64
from .core.dp import reconstruct_schedule, shortest_path
from .core.lqr import centralized_riccati
from .core.team import decomposition_tables, stage_index, stage_value_tables
from .errors import ProblemError
from .core.filter import StepInputs, cib_filter, filter_step, stage_arrays
from .problem import Problem
from .relaxation.rounding import round_weights
from .core.riccati import riccati
from .structure import InfoStructure, schedule_mask
from .prepared import prepared

__all__ = ["ClosedLoopResult", "closed_loop_solve", "simulate_closed_loop", "MonteCarloRule",
           "TwoPhaseBeliefs", "two_phase_beliefs", "ValueFunctions", "value_functions",
           "continuation"]

History = Tuple[int, ...]  # option indices shared so far, in time order


class ClosedLoopResult(NamedTuple):
    """total_cost: Algorithm 1's optimum; open_loop_total: the open-loop optimum (same
    problem); depends_on_common_information: whether the optimal rule depends on C_{h^-};
    quadratic_deviation: max |R_h(M) - R_h(no sharing)| / max|R_h| over the histories
    checked; histories: message histories in the tree (0 when collapsed); method;
    rule: {(h, history): options shared at h} on every visited history (tree) or on the
    optimal path (collapsed); bits: the optimal (open-loop) schedule the rule produces;
    branch_values: {(h, history): c_0 + costs of times < h along the history +
    W_h(history)}, the expected total cost of following ``history`` and then the optimal
    rule (tree only; the constant part of Algorithm 1's V_{h^-} plus the cost so far)."""

    total_cost: float
    open_loop_total: float
    depends_on_common_information: bool
    quadratic_deviation: float
    histories: int
    method: str
    rule: Dict[Tuple[int, History], Tuple[int, ...]]
    bits: np.ndarray
    branch_values: Dict[Tuple[int, History], float]


class TwoPhaseBeliefs(NamedTuple):
    """The two-phase CIB beliefs N(Theta, Sigma) of Z_h = [X_h; private slots of time h].

    Theta_minus: (..., H, n_Z)     E[Z_h | C_{h^-}] (baseline and messages of times < h)
    Theta_plus:  (..., H, n_Z)     E[Z_h | C_{h^+}] (and the messages of time h)
    Sigma_minus: (..., H, n_Z, n_Z) the conditional covariances; they depend on the message
    Sigma_plus:  (..., H, n_Z, n_Z) history only, never on the realised data (Theorem 5)

    Row h-1 belongs to time h; the first d_x components of Z_h are the state, the others the
    slots ``info.slots[h]`` in order (a slot already common holds its realised value).
    """

    Theta_minus: jax.Array
    Theta_plus: jax.Array
    Sigma_minus: jax.Array
    Sigma_plus: jax.Array


class _PassInputs(NamedTuple):
    """Per-stage inputs of the two-phase covariance pass (leading axis H+1 when scanned).

    T: (n_V, n_Z), SigN: (n_V, n_V) the stage matrices; idx: (n_Z,) int, on: (n_Z,) the
    selection of Z_{s+1}; mask_minus: (n_V,) the baseline components (C_{(s+1)^-});
    mask_plus: (n_V,) the baseline and the schedule's messages (C_{(s+1)^+}); ref: (n_V,)
    channel reference variances (ones: every weight here is 0 or 1).
    """

    T: jax.Array
    SigN: jax.Array
    idx: jax.Array
    on: jax.Array
    mask_minus: jax.Array
    mask_plus: jax.Array
    ref: jax.Array


class _MeanInputs(NamedTuple):
    """Per-stage inputs of the two-phase mean pass of one data path (leading axis H+1 when scanned).

    T: (n_V, n_Z), Tu: (n_V, du) the stage matrices; G_minus, G_plus: (n_V, n_V) the gains
    of the h^- and h^+ conditionings; idx: (n_Z,) int, on: (n_Z,) the selection of Z_{s+1};
    v: (n_V,) realised V_{s+1}; u: (du,) the actions of stage s.
    """

    T: jax.Array
    Tu: jax.Array
    G_minus: jax.Array
    G_plus: jax.Array
    idx: jax.Array
    on: jax.Array
    v: jax.Array
    u: jax.Array


def _two_phase_pass(stages, layout, bits, rtol: float = RTOL):
    """Covariance pass of the two-phase filter for one message history ``bits`` (k,): pure.

    At stage s the prior of V_{s+1} given C_{s^+} is conditioned twice by the filter's own
    step: on the baseline components only (C_{(s+1)^-}: an option's component is measured at
    its share time, so the messages of time s+1 are exactly the schedule's part of row s) and
    on the baseline plus the messages (C_{(s+1)^+}), which the recursion carries on.  Returns
    Sigma_minus (H+1, n_Z, n_Z) of times 1..H+1, G_minus (H+1, n_V, n_V) and the h^+ filter
    (:class:`FilterResult` with gains, the same as ``cib_filter(..., with_gain=True)``).
    """
    n_m = layout.may_measure.shape[-1]
    plus = schedule_mask(layout, bits)
    ones = jnp.ones_like(plus)

    def step(Sigma, xs):
        shared = dict(T=xs.T, SigN=xs.SigN, idx=xs.idx, on=xs.on, ref=xs.ref)
        S_m, out_m = filter_step(Sigma, StepInputs(mask=xs.mask_minus, **shared), n_m, True, rtol)
        S_p, out_p = filter_step(Sigma, StepInputs(mask=xs.mask_plus, **shared), n_m, True, rtol)
        return S_p, (S_m, out_m.G, out_p)

    n_Z = layout.sel.shape[1]
    xs = _PassInputs(T=stages.T, SigN=stages.SigN, idx=layout.sel_idx, on=layout.sel_on,
                     mask_minus=jnp.asarray(layout.base_mask), mask_plus=plus, ref=ones)
    _, (S_m, G_m, filt) = jax.lax.scan(step, jnp.zeros((n_Z, n_Z), stages.T.dtype), xs)
    return S_m, G_m, filt


def _two_phase_means(stages, layout, G_minus, G_plus, V, U):
    """Mean pass for one data path: (Theta_minus, Theta_plus) (H+1, n_Z) of times 1..H+1.

    V: (H+1, n_V) realised V_{s+1} in the layout's order (components never measured may hold
    anything); U: (H+1, du) the actions of stage s (zero at stage 0), known to all at s+1.
    """
    def step(Theta, xs):
        prior = xs.T @ Theta + xs.Tu @ xs.u
        th_m = (prior + xs.G_minus @ (xs.v - prior))[xs.idx] * xs.on
        th_p = (prior + xs.G_plus @ (xs.v - prior))[xs.idx] * xs.on
        return th_p, (th_m, th_p)

    xs = _MeanInputs(T=stages.T, Tu=stages.Tu, G_minus=G_minus, G_plus=G_plus, idx=layout.sel_idx,
                     on=layout.sel_on, v=V, u=U)
    _, out = jax.lax.scan(step, jnp.zeros(layout.sel.shape[1], stages.T.dtype), xs)
    return out


def _two_phase(params, layout, maps, bits, Y, U):
    """TwoPhaseBeliefs (times 1..H) of one history ``bits`` (k,) and data paths Y (s, H dy),
    U (s, H du): the covariance pass once, the mean pass vmapped over the paths."""
    stages = stage_arrays(params, layout)
    S_m, G_m, filt = _two_phase_pass(stages, layout, bits)
    data = jnp.concatenate([Y, U], axis=1)                                # (s, N)
    V = jnp.einsum("hvn,sn->shv", maps.JV, data)
    Us = jnp.einsum("hun,sn->shu", maps.JU, data)
    th_m, th_p = jax.vmap(lambda v, u: _two_phase_means(stages, layout, G_m, filt.G, v, u))(V, Us)
    H = S_m.shape[0] - 1
    return TwoPhaseBeliefs(Theta_minus=th_m[:, :H], Theta_plus=th_p[:, :H], Sigma_minus=S_m[:H],
                           Sigma_plus=filt.Sigma[1:])


_two_phase_batch = jax.jit(jax.vmap(_two_phase, in_axes=(None, None, None, 0, None, None)))
_two_phase_paired = jax.jit(jax.vmap(_two_phase, in_axes=(None, None, None, 0, 0, 0)))


@x64
def two_phase_beliefs(problem: Problem, bits, Y=None, U=None) -> TwoPhaseBeliefs:
    """The two-phase CIB filter of Section V, batched over message histories and data paths.

    bits: (k,) or (m, k) 0/1 message histories (the spec's option order: the messages a path
    has sent, of any time; time h's beliefs use those of times <= h).  Y: (s, H, dy) realised
    observations and U: (s, H, du) realised actions (any strategy of the problem's information
    structure, e.g. the team-optimal one), the same paths for every history; or (m, s, H, .),
    paths per history; or (H, .), one path.  Both default to one zero path.  Returns
    :class:`TwoPhaseBeliefs` with Theta (m, s, H, n_Z) and Sigma (m, H, n_Z, n_Z); the axes of
    a single history and of a single path are dropped.  One covariance pass per history, a
    mean pass per path (jit + vmap).
    """
    from .policy import variable_maps

    c, b = _histories(problem, bits, "two_phase_beliefs")
    info = c.info
    H, dy, du = info.horizon, sum(info.obs_dims), sum(info.control_dims)
    single_b = np.ndim(bits) == 1
    Y = np.zeros((H, dy)) if Y is None else np.asarray(Y, np.float64)
    U = np.zeros(Y.shape[:-2] + (H, du)) if U is None else np.asarray(U, np.float64)
    paired = Y.ndim == 4
    if (Y.ndim not in (2, 3, 4) or Y.shape[-2:] != (H, dy) or U.shape[-2:] != (H, du) or Y.shape[:-2] != U.shape[:-2]
            or (paired and Y.shape[0] != len(b))):
        raise ProblemError(f"two_phase_beliefs: Y must be ([m,] s, {H}, {dy}) and U ([m,] s, {H}, {du}) with the same "
                           f"leading axes (m = {len(b)} histories); got {Y.shape} and {U.shape}")
    if not (np.isfinite(Y).all() and np.isfinite(U).all()):
        raise ProblemError("two_phase_beliefs: Y and U must be finite (NaN or inf found)")
    single_s = Y.ndim == 2
    lead = (len(b), -1) if paired else (-1,)
    Y, U = jnp.asarray(Y.reshape(lead + (H * dy,))), jnp.asarray(U.reshape(lead + (H * du,)))
    run = _two_phase_paired if paired else _two_phase_batch
    out = run(c.params, c.layout, as_jax(variable_maps(info)), jnp.asarray(b), Y, U)
    out = TwoPhaseBeliefs(*(np.asarray(x) for x in out))
    if single_s:
        out = out._replace(Theta_minus=out.Theta_minus[:, 0], Theta_plus=out.Theta_plus[:, 0])
    if single_b:
        out = TwoPhaseBeliefs(*(x[0] for x in out))
    return out


class ValueFunctions(NamedTuple):
    """Algorithm 1's value functions along one history-and-continuation schedule (times 1..H):

        V_{h^-}(Theta, M_{1:h-1}) = Theta' R_h Theta + c_minus_h,
        V_{h^+}(Theta, M_{1:h})   = Theta' R_h Theta + c_plus_h,

    the expected remaining cost (state and control costs of times >= h, the terminal cost and
    the prices of the messages still to be sent: times >= h for V_{h^-}, > h for V_{h^+})
    given the common information, with Theta the matching two-phase mean.

    R: (H, n_Z, n_Z) (the same for every history, docs/closed_loop.md); c_minus, c_plus: (H,)
    Ehat, F: (H, du, n_Z) the optimal control prescriptions at h^+: U_h = Ehat_h Theta_{h^+}
    + F_h (Z_h - Theta_{h^+}), F_h nonzero only on each agent's own private slots.
    """

    R: jax.Array
    c_minus: jax.Array
    c_plus: jax.Array
    Ehat: jax.Array
    F: jax.Array


def _value_functions(params, layout, opt_time, price, bits):
    """ValueFunctions of one schedule ``bits`` (k,) read as history + continuation: pure."""
    stages = stage_arrays(params, layout)
    S_m, _, filt = _two_phase_pass(stages, layout, bits)      # the h^+ filter is the schedule's filter
    ric = riccati(stages, layout, filt, params.Q1[-1])
    H = params.A.shape[0]
    hs = jnp.arange(1, H + 1)
    R = ric.R[1:]
    later = jnp.sum((opt_time[None, :] > hs[:, None]) * bits * price, axis=1)
    now = jnp.sum((opt_time[None, :] == hs[:, None]) * bits * price, axis=1)
    c_plus = ric.c[1:] + later
    c_minus = c_plus + now + jnp.einsum("hij,hij->h", R, S_m[:H] - filt.Sigma[1:])
    return ValueFunctions(R=R, c_minus=c_minus, c_plus=c_plus, Ehat=ric.Ehat[1:], F=ric.F[1:])


_value_functions_batch = jax.jit(jax.vmap(_value_functions, in_axes=(None, None, None, None, 0)))


@x64
def value_functions(problem: Problem, bits) -> ValueFunctions:
    """:class:`ValueFunctions` of schedules ``bits`` (k,) or (m, k), batched (jit + vmap).

    With ``bits`` = a message history followed by the optimal rule (:func:`continuation`),
    these are Algorithm 1's V_{h^-}, V_{h^+} at that history; for any other continuation they
    are the value functions of following it.  (Their difference at h^- is the change of the
    mean's second moment: E[Theta_+' R Theta_+ | C_{h^-}] = Theta_-' R Theta_- +
    tr R (Sigma_- - Sigma_+).)
    """
    c, b = _histories(problem, bits, "value_functions")
    info = c.info
    out = _value_functions_batch(c.params, c.layout,
                                 jnp.asarray([o.share_time for o in info.options], jnp.int64),
                                 jnp.asarray(info.layout.option_cost), jnp.asarray(b))
    out = ValueFunctions(*(np.asarray(x) for x in out))
    return ValueFunctions(*(x[0] for x in out)) if np.ndim(bits) == 1 else out


def _histories(problem: Problem, bits, where: str):
    """(the prepared problem, float64 (m, k) bits) after the paper's conditions and one-line
    checks of ``bits``."""
    c = prepared(problem)
    info = c.info
    b = np.asarray(bits, np.float64)
    if b.ndim not in (1, 2) or b.shape[-1] != info.n_options:
        raise ProblemError(f"{where}: bits must be ({info.n_options},) or (m, {info.n_options}); got {b.shape}")
    b = b.reshape(-1, info.n_options)
    if not np.isin(b, (0.0, 1.0)).all() or not all(info.is_valid_bits(r) for r in b):
        raise ProblemError(f"{where}: bits must be 0/1 message histories sharing each observation at most once")
    return c, b


def continuation(info: InfoStructure, r: "ClosedLoopResult", h: int, history: History) -> np.ndarray:
    """Bits (k,) of the message ``history`` (options of times < h) followed, from time h on, by
    the optimal rule of ``r``.  Off the optimal path this needs the message-history tree."""
    return _follow(info, r.rule, h, tuple(history))


def _follow(info: InfoStructure, rule, h: int, hist: History) -> np.ndarray:
    """Bits of ``hist`` extended by ``rule`` from time h to H."""
    for t in range(h, info.horizon + 1):
        if (t, hist) not in rule:
            raise ProblemError(f"continuation: the rule of this result has no entry at time {t} after {hist} "
                               "(solve with the message-history tree: raise max_histories)")
        hist = hist + tuple(rule[(t, hist)])
    bits = np.zeros(info.n_options, int)
    bits[list(hist)] = 1
    return bits


def _quadratic_part(params, layout, w):
    """R_h (H+1, n_Z, n_Z) of the value functions for the messages ``w``: pure."""
    stages = stage_arrays(params, layout)
    filt = cib_filter(stages, layout, schedule_mask(layout, w))
    return riccati(stages, layout, filt, params.Q1[-1]).R


_quadratic_parts_batch = jax.jit(jax.vmap(_quadratic_part, in_axes=(None, None, 0)))


def _quadratic_deviation(params, layout, schedules: np.ndarray) -> float:
    """max |R_h(M) - R_h(first)| / max |R_h| over the message histories ``schedules`` (m, k)."""
    Rs = np.asarray(_quadratic_parts_batch(params, layout, jnp.asarray(schedules, jnp.float64)))
    return float(np.abs(Rs - Rs[:1]).max() / max(np.abs(Rs).max(), 1e-300))


@entry
@x64
def closed_loop_solve(problem: Problem, *, max_histories: int = 200_000, check_histories: int = 64,
                      seed: int = 0) -> ClosedLoopResult:
    """Algorithm 1 for closed-loop communication (see the module docstring, docs/closed_loop.md).

    Args:
        problem: a validated problem (its message histories are enumerated).
        max_histories: refuse, in one line, problems with more message histories.
        check_histories: histories whose value functions are checked by conditional Monte Carlo.
        seed: the seed of that check.

    Returns:
        :class:`ClosedLoopResult`: the optimal closed-loop total cost, the open-loop optimum
        beside it, the rule (which options to send given the message history), whether it
        depends on common information beyond the messages, and the method.

    Example:
        >>> import jcco_jax
        >>> r = jcco_jax.closed_loop_solve(jcco_jax.load_problem("examples/paper_example.json"))
        >>> round(r.total_cost, 3), round(r.open_loop_total, 3), r.histories
        (46.347, 46.347, 5)
    """
    c = prepared(problem)
    problem, info = c.problem, c.info
    params, layout = c.params, c.layout
    tab = decomposition_tables(info, problem.alpha)
    _, Lam, K = centralized_riccati(params)
    const, f = stage_value_tables(params, layout, stage_index(info, tab, Lam, K))
    const, f = float(const), np.asarray(f)
    # the open-loop optimum for comparison: the shortest path over sigma-states, same tables
    rest, best, _ = shortest_path(jnp.asarray(f), jnp.asarray(tab.price), jnp.asarray(tab.nxt), jnp.asarray(tab.real),
                        tab.real.shape[1])
    open_loop = const + float(rest)
    H = info.horizon
    cost = np.asarray(info.layout.option_cost)
    label = [(o.agent, o.label_time) for o in info.options]
    pos = [{s: b for b, s in enumerate(info.slots[h])} for h in range(H + 2)]
    by_time = [[o for o, op in enumerate(info.options) if op.share_time == h] for h in range(H + 2)]
    rule: Dict[Tuple[int, History], Tuple[int, ...]] = {}
    branch: Dict[Tuple[int, History], float] = {}

    def choices(h: int, hist: History):
        """(message, new history, its price + stage cost f_h(sigma_h)) for every M_h."""
        shared = {label[o] for o in hist}
        avail = [o for o in by_time[h] if label[o] not in shared]    # one option per observation and time
        for r in range(len(avail) + 1):
            for m in itertools.combinations(avail, r):
                new = hist + m
                sigma = sum(1 << pos[h][label[o]] for o in new if label[o] in pos[h])
                yield m, new, float(cost[list(m)].sum()) + f[h - 1, sigma]

    if info.n_schedules <= max_histories:
        memo: Dict[Tuple[int, History], float] = {}

        def V(h: int, hist: History) -> float:       # W_h(M_{1:h-1}): the Theta-free part of V_{h^-}
            if h > H:
                return 0.0
            if (h, hist) not in memo:
                vals = [(c + V(h + 1, new), m) for m, new, c in choices(h, hist)]
                memo[(h, hist)], rule[(h, hist)] = min(vals, key=lambda v: v[0])   # first minimum on ties
            return memo[(h, hist)]

        def walk(h: int, hist: History, so_far: float):
            if h <= H:
                branch[(h, hist)] = const + so_far + memo[(h, hist)]
                for _, new, c in choices(h, hist):
                    walk(h + 1, new, so_far + c)

        total = const + V(1, ())
        if len(memo) <= 4096:
            walk(1, (), 0.0)
        bits = _follow(info, rule, 1, ())
        n_hist, method = len(memo), "message-history tree"
    else:   # histories collapsed to sigma-states: the shortest path above is Algorithm 1
        total = open_loop
        bits = reconstruct_schedule(info, tab, np.asarray(best))
        prefix: History = ()
        for h in range(1, H + 1):
            m = tuple(int(o) for o in np.flatnonzero(bits) if info.options[o].share_time == h)
            rule[(h, prefix)] = m
            prefix = prefix + m
        n_hist, method = 0, "sigma-state dynamic program"
    rng = np.random.default_rng(seed)
    checks = np.concatenate([np.zeros((1, info.n_options)), bits[None].astype(float),
                             round_weights(info, rng.uniform(size=(check_histories, info.n_options)))])
    dev = _quadratic_deviation(params, layout, checks)
    if not np.isfinite(total):
        raise ProblemError("numerical failure: a closed-loop value is not finite (check the problem's scaling)")
    return ClosedLoopResult(total_cost=float(total), open_loop_total=float(open_loop),
                            depends_on_common_information=bool(dev > 1e-9), quadratic_deviation=dev,
                            histories=n_hist, method=method, rule=rule, bits=bits, branch_values=branch)


# ----------------------------------------------------------------------------- Monte Carlo of rules


class MonteCarloRule(NamedTuple):
    """mean and standard error of the total cost (control + communication) of a rule, the
    mean communication cost, the number of samples, and the per-path total costs (samples,)."""

    mean: float
    stderr: float
    communication: float
    samples: int
    costs: Optional[np.ndarray] = None


def _sqrt_psd(S: np.ndarray) -> np.ndarray:
    """L (..., n, n) with L L' = S for PSD (possibly singular) S."""
    w, V = np.linalg.eigh(S)
    return V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]


def simulate_closed_loop(problem: Problem, rule: Callable, *, samples: int = 20_000, seed: int = 0,
                         noise=None) -> MonteCarloRule:
    """Monte Carlo of a closed-loop communication rule with the team-optimal controls.

    ``rule(h, xhat, history)`` -> option indices with share time h to share, given the common
    estimate xhat = E[X_h | C_{h^-}] (dx,) of one sample path and its past shares ``history``
    (a tuple of option indices).  The system is simulated forward (X_{h+1} = A_h X_h + B_h U_h +
    W_{0,h}); the common estimates are the two-phase filter's (:func:`two_phase_beliefs`) of
    the realised observations and actions, and the controls Algorithm 1's prescriptions
    (:func:`value_functions`) for the realised message history, U_h = Ehat_h Theta_{h^+} +
    F_h (Z_h - Theta_{h^+}).  ``noise``: optional (X_1 (s, dx), W_0 (s, H, dx), W_obs (s, H, dy))
    samples to use instead of drawing ``samples`` of them from ``seed`` (common random numbers).
    """
    c = prepared(problem)
    problem, info = c.problem, c.info
    P = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), problem.params)
    H, dx, k = info.horizon, info.state_dim, info.n_options
    dy, du = sum(info.obs_dims), sum(info.control_dims)
    cy = block_offsets(info.obs_dims)
    if noise is None:
        rng = np.random.default_rng(seed)
        X1 = rng.standard_normal((samples, dx)) @ _sqrt_psd(np.asarray(P.Sigma_1)).T
        W0 = np.einsum("hij,shj->shi", _sqrt_psd(np.asarray(P.Sigma_0)), rng.standard_normal((samples, H, dx)))
        Wo = np.einsum("hij,shj->shi", _sqrt_psd(np.asarray(P.Sigma_obs)), rng.standard_normal((samples, H, dy)))
    else:
        X1, W0, Wo = (np.asarray(a, np.float64) for a in noise)
        samples = len(X1)
        if X1.shape != (samples, dx) or W0.shape != (samples, H, dx) or Wo.shape != (samples, H, dy):
            raise ProblemError(f"simulate_closed_loop: noise must be (X_1 (s, {dx}), W_0 (s, {H}, {dx}), "
                               f"W_obs (s, {H}, {dy})); got {X1.shape}, {W0.shape}, {Wo.shape}")
    price = np.asarray(info.layout.option_cost)
    label = [(o.agent, o.label_time) for o in info.options]
    x = X1.copy()
    Y, U = np.zeros((samples, H, dy)), np.zeros((samples, H, du))
    cost, comm = np.zeros(samples), np.zeros(samples)
    hist: List[History] = [()] * samples

    # The two-phase means are linear in the data [Y, U] (zero initial mean): the filter is run
    # once per message history on the N = H (dy + du) unit data vectors (one compiled shape per
    # problem, whatever the number of samples), and applied to the paths as matrices.
    N = H * (dy + du)
    basis = np.eye(N)
    Yb, Ub = basis[:, :H * dy].reshape(N, H, dy), basis[:, H * dy:].reshape(N, H, du)
    cache: Dict[History, tuple] = {}

    def maps(hs):
        if hs not in cache:
            b = np.zeros(k)
            b[list(hs)] = 1.0
            bel = two_phase_beliefs(problem, b, Yb, Ub)
            cache[hs] = (bel.Theta_minus, bel.Theta_plus, value_functions(problem, b))
        return cache[hs]

    def groups():
        g: Dict[History, List[int]] = {}
        for s, hs in enumerate(hist):
            g.setdefault(hs, []).append(s)
        return [(hs, np.asarray(ix)) for hs, ix in g.items()]

    def data(ix):
        return np.concatenate([Y[ix].reshape(len(ix), -1), U[ix].reshape(len(ix), -1)], axis=1)

    for h in range(1, H + 1):
        Y[:, h - 1] = x @ P.E[h - 1].T + Wo[:, h - 1]
        new_hist = list(hist)
        for hs, ix in groups():               # h^-: the rule sees E[X_h | C_{h^-}]
            xm = data(ix) @ maps(hs)[0][:, h - 1, :dx]
            for j, s in enumerate(ix):
                m = tuple(int(o) for o in rule(h, xm[j], hs))
                for o in m:
                    if (not 0 <= o < k or info.options[o].share_time != h
                            or any(label[q] == label[o] for q in hs) or m.count(o) > 1):
                        raise ProblemError(f"rule: option {o} cannot be shared at time {h} after {hs}")
                new_hist[s] = hs + m
                comm[s] += price[list(m)].sum()
        hist = new_hist
        for hs, ix in groups():               # h^+: Algorithm 1's prescriptions for this history
            _, plus, vf = maps(hs)
            th = data(ix) @ plus[:, h - 1]
            Z = np.concatenate([x[ix]] + [Y[ix, t - 1, cy[i - 1]:cy[i]] for (i, t) in info.slots[h]], axis=1)
            m = Z.shape[1]
            U[ix, h - 1] = th[:, :m] @ vf.Ehat[h - 1][:, :m].T + (Z - th[:, :m]) @ vf.F[h - 1][:, :m].T
        u = U[:, h - 1]
        cost += np.einsum("si,ij,sj->s", x, P.Q1[h - 1], x) + np.einsum("si,ij,sj->s", u, P.Q2[h - 1], u)
        x = x @ P.A[h - 1].T + u @ P.B[h - 1].T + W0[:, h - 1]
    cost += np.einsum("si,ij,sj->s", x, P.Q1[H], x) + comm
    return MonteCarloRule(mean=float(cost.mean()), stderr=float(cost.std(ddof=1) / np.sqrt(samples)),
                          communication=float(comm.mean()), samples=samples, costs=cost)
