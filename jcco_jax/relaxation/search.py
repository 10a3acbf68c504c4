"""Gradient search on the relaxed cost: the optax loop, restarts, instances, rounding and polish.

Logits theta, w = sigmoid(theta); any optax ``GradientTransformation`` (default
:func:`default_optimizer`: Adam with a cosine-decayed step); restarts vmapped (restart 0 from
w = 1/2, the others uniform on (0.05, 0.95), the same starting points for every instance);
instances vmapped and split over the devices (:func:`relax_search_batch`).  Each restart's
weights are rounded (:func:`~.rounding.round_weights`), the best rounded schedule is polished
by the exact local search (:func:`~.rounding.local_search`).

No state is kept between calls: the engine's data are built per call and passed explicitly;
compiled programs are reused through ``jax.jit``'s own cache, keyed on the static options
(steps, learning rate, optimizer object, devices), so pass the same optimizer object to reuse
a compiled search.

Dimensions: k sharing options, R restarts, N instances, steps S.
"""

from __future__ import annotations

import functools
import sys
import time
from typing import Callable, NamedTuple, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..programs import entry
from .._numerics import x64
from ..errors import ProblemError
from ..problem import Problem
from ..sharding import default_devices, device_mesh, pad_batch, pad_to_multiple, sharded_batch_map, to_host
from ..prepared import prepared
from .decomposition_engine import measurement_index, tables
from .riccati_engine import RelaxedProblem, reference_data
from .rounding import LocalSearchResult, batch_size, exact_control_costs, local_search, round_weights

__all__ = ["ENGINES", "RelaxResult", "default_optimizer", "optimize_logits", "relax_search", "relax_search_batch"]

ENGINES = ("riccati", "decomposition")


def default_optimizer(steps: int, learning_rate: float = 0.2) -> optax.GradientTransformation:
    """Adam on the logits with a cosine-decayed step, from ``learning_rate`` to 1% of it
    over ``steps`` steps."""
    return optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.01))


def optimize_logits(objective: Callable, data, theta0, optimizer: optax.GradientTransformation, steps: int,
                    state=None, length: Optional[int] = None):
    """Minimise objective(data, sigmoid(theta)) from theta0 (k,).

    Pure; vmap over ``theta0`` (restarts) and over ``data`` (stacked instances).

    Args:
        objective: (data, w (k,)) -> () the function to minimise.
        data: its first argument (a pytree).
        theta0: (k,) starting logits.
        optimizer: any optax transformation.
        steps: the number of steps (when ``length`` is None).
        state: the optimizer state to continue from (default ``optimizer.init(theta0)``).
        length: run this many steps and also return the optimizer state (a segment of a
            longer run: segments continued with ``state`` give the same iterates).

    Returns:
        (theta (k,), values (steps,)), ``values[s]`` the objective before update s; with
        ``length``: (theta, values (length,), state).
    """
    def loss(theta):
        return objective(data, jax.nn.sigmoid(theta))

    def step(carry, _):
        theta, state = carry
        val, g = jax.value_and_grad(loss)(theta)
        updates, state = optimizer.update(g, state, theta)
        return (optax.apply_updates(theta, updates), state), val

    state = optimizer.init(theta0) if state is None else state
    (theta, state), values = jax.lax.scan(step, (theta0, state), None, length=steps if length is None else length)
    return (theta, values) if length is None else (theta, values, state)


def _masked_objective(data_mask, w):
    """The engine state's objective with the options outside the mask at weight 0."""
    state, mask = data_mask
    return state.objective(w * mask)


def _batched(f, devices):
    """f vmapped over restarts (second argument), then over instances and split over the devices."""
    f = jax.vmap(f, in_axes=(None, 0))
    return sharded_batch_map(jax.vmap(f, in_axes=(0, 0)), device_mesh(devices), (True, True))


def _search(data, theta0, *, optimizer, steps, learning_rate, devices):
    """The whole gradient search in one program: (w (N, R, k), finals (N, R), values (N, R, S))."""
    opt = optimizer or default_optimizer(steps, learning_rate)

    def one(data, theta0):
        theta, values = optimize_logits(_masked_objective, data, theta0, opt, steps)
        w = jax.nn.sigmoid(theta) * data[1]
        return w, _masked_objective(data, w), values

    return _batched(one, devices)(data, theta0)


def _init(theta0, *, optimizer, steps, learning_rate, devices):
    """The optimizer state of every instance and restart (theta0 (N, R, k))."""
    opt = optimizer or default_optimizer(steps, learning_rate)
    return jax.vmap(jax.vmap(opt.init))(theta0)


def _segment(data, theta, state, *, optimizer, steps, learning_rate, devices, length):
    """``length`` steps of the search from (theta, state): (theta, values (N, R, length), state)."""
    opt = optimizer or default_optimizer(steps, learning_rate)

    def one(data, carry):
        theta, state = carry
        return optimize_logits(_masked_objective, data, theta, opt, steps, state, length)

    return _batched(one, devices)(data, (theta, state))


def _finish(data, theta, *, devices):
    """Final weights and objective values: (w (N, R, k), finals (N, R))."""
    def one(data, theta):
        w = jax.nn.sigmoid(theta) * data[1]
        return w, _masked_objective(data, w)

    return _batched(one, devices)(data, theta)


_STATIC = ("optimizer", "steps", "learning_rate", "devices")
_PROGRAMS = (jax.jit(_search, static_argnames=_STATIC), jax.jit(_init, static_argnames=_STATIC),
             jax.jit(_segment, static_argnames=_STATIC + ("length",)), jax.jit(_finish, static_argnames=("devices",)))


def _segments(steps: int, most: int = 20) -> int:
    """The number of equal segments of a progress-reporting run: the largest divisor of
    ``steps`` that is at most ``most`` (one compiled segment length)."""
    return max(d for d in range(1, min(steps, most) + 1) if steps % d == 0)


def _bar(total: int, desc: str, unit: str, progress: bool):
    """A tqdm bar on standard error where ``progress`` and standard error is a terminal, else None."""
    if not (progress and sys.stderr.isatty()):
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False)


def _run(data, theta0, optimizer, steps, learning_rate, devices, progress):
    """The gradient search: (w (N, R, k), finals (N, R), values (N, R, steps)).

    One program; with a bar, the same steps in equal segments (the same iterates: the
    optimizer state is carried from one segment to the next)."""
    static = dict(optimizer=optimizer, steps=steps, learning_rate=learning_rate, devices=devices)
    try:
        hash(optimizer)
        search, init, segment, finish = _PROGRAMS
    except TypeError:               # an unhashable transformation: jitted closures, for this call only
        search, init, segment = (jax.jit(functools.partial(f, **static), static_argnames=a)
                                 for f, a in ((_search, ()), (_init, ()), (_segment, ("length",))))
        finish, static = _PROGRAMS[3], {}
    n, r = theta0.shape[:2]
    bar = _bar(steps, f"gradient search ({r} restarts x {n} instances)", "step", progress)
    if bar is None:
        return search(data, theta0, **static)
    seg = steps // _segments(steps)
    theta, state, values = theta0, init(theta0, **static), []
    for _ in range(steps // seg):
        theta, vals, state = segment(data, theta, state, length=seg, **static)
        values.append(vals)
        jax.block_until_ready(theta)
        bar.update(seg)
    bar.close()
    w, finals = finish(data, theta, devices=devices)
    return w, finals, jnp.concatenate(values, axis=-1)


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


_reference_jit = jax.jit(reference_data)
_tables_jit = jax.jit(tables)


@entry
@x64
def relax_search_batch(problems: Sequence[Problem], *, steps: int = 200, restarts: int = 8,
                       optimizer: Optional[optax.GradientTransformation] = None, learning_rate: float = 0.2,
                       seed: int = 0, engine: str = "auto", polish: bool = True, prune: bool = True,
                       pairs: Union[bool, str] = "auto", max_rounds: Optional[int] = None,
                       devices: Optional[int] = None, progress: bool = False) -> list:
    """:func:`relax_search` for several instances of one structure and size (stacked, vmapped).

    All problems must share the information structure (baseline, sizes); their arrays and
    prices may differ.  A problem's answer does not depend on its batch (the same starting
    points for every instance).

    Args:
        problems: the instances.
        steps, restarts, optimizer, learning_rate, seed, engine, polish, prune, pairs,
            max_rounds: as in :func:`relax_search`.
        devices: split the instances over this many local devices (default: as many as
            there are instances; after ``jax.distributed.initialize``, every device of every
            process, :mod:`jcco_jax.sharding`).
        progress: bars on standard error, where it is a terminal: the gradient steps (all
            restarts and instances together), then the instances' local searches.

    Returns:
        One :class:`RelaxResult` per problem, in order.
    """
    t0 = time.perf_counter()
    if steps < 1 or restarts < 1:
        raise ProblemError("relax: steps and restarts must be >= 1")
    engine = _choose_engine(engine)
    problems = list(problems)
    if not problems:
        raise ProblemError("relax: no problems given")
    compiled = [prepared(p) for p in problems]
    info = compiled[0].info
    for c in compiled:
        inf = c.info
        if (inf.slots, inf.options, inf.obs_dims, inf.control_dims) != (info.slots, info.options, info.obs_dims,
                                                                         info.control_dims):
            raise ProblemError(f"relax: problem {c.problem.name!r} has a different information structure from the first")
    problems = [c.problem for c in compiled]
    k = info.n_options
    layouts = [c.layout for c in compiled]
    params = [c.params for c in compiled]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    P, L = stack(params), stack(layouts)
    ref = jax.vmap(_reference_jit)(P, L)
    if engine == "riccati":
        state = RelaxedProblem(P, L, ref)
    else:
        idx = tuple(jnp.asarray(x) for x in measurement_index(info))
        state = jax.vmap(_tables_jit, in_axes=(0, 0, 0, None, None, None))(P, L, ref, *idx)
    allowed = np.array([(o.share_time == o.label_time) or not prune for o in info.options], bool)
    data = (state, jnp.broadcast_to(jnp.asarray(allowed, jnp.float64), (len(problems), k)))
    # the same starting points for every instance: a problem's answer does not depend on its batch
    theta0 = jnp.broadcast_to(_initial_logits(jax.random.PRNGKey(seed), restarts, k), (len(problems), restarts, k))
    n = len(problems)
    if devices is None:
        devices = default_devices(n)
    size = pad_to_multiple(n, device_mesh(devices))
    W, finals, hist = _run(pad_batch(data, size), pad_batch(theta0, size), optimizer, steps, learning_rate,
                           devices, progress)
    W, finals, hist = (x[:n] for x in to_host((W, finals, hist)))
    t_relax = time.perf_counter() - t0
    bar = _bar(n, "local search" if polish else "rounding", "instance", progress)
    out = []
    for s, (p, inf) in enumerate((c.problem, c.info) for c in compiled):
        t1 = time.perf_counter()
        rounded = np.unique(round_weights(info, W[s]), axis=0)
        ctrl = exact_control_costs(params[s], layouts[s], rounded, batch_size(k))
        tot = ctrl + rounded @ np.asarray(inf.layout.option_cost)
        j = int(np.argmin(tot))
        rb, rt = rounded[j], float(tot[j])
        if polish:
            ls = local_search(inf, params[s], layouts[s], rb, max_rounds=max_rounds, allowed=allowed, pairs=pairs,
                              start_control=ctrl[j])
        else:
            ls = LocalSearchResult(bits=rb, total_cost=rt, control_cost=float(ctrl[j]), rounds=0, evaluations=0)
        if not all(np.isfinite(v) for v in (rt, ls.total_cost, *finals[s])):
            raise ProblemError("numerical failure: a relaxed or exact cost is not finite (check the problem's scaling)")
        b = int(np.argmin(finals[s]))
        out.append(RelaxResult(weights=W[s, b], relaxed_total=float(finals[s, b]), rounded_bits=rb, rounded_total=rt,
                               improved_bits=np.asarray(ls.bits, np.int64), improved_total=float(ls.total_cost),
                               improved_control=float(ls.control_cost), history=hist[s], restart_totals=finals[s],
                               rounds=ls.rounds, evaluations=ls.evaluations + len(rounded), steps=steps,
                               restarts=restarts, engine=engine,
                               seconds=t_relax / len(problems) + time.perf_counter() - t1))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return out


@entry
def relax_search(problem: Problem, *, steps: int = 200, restarts: int = 8,
                 optimizer: Optional[optax.GradientTransformation] = None, learning_rate: float = 0.2,
                 seed: int = 0, engine: str = "auto", polish: bool = True, prune: bool = True,
                 pairs: Union[bool, str] = "auto", max_rounds: Optional[int] = None,
                 devices: Optional[int] = None, progress: bool = False) -> RelaxResult:
    """Gradient-based schedule search on the relaxed cost, rounding, exact local search.

    Args:
        problem: the problem (its conditions are checked).
        steps: gradient steps per restart.
        restarts: restarts, vmapped (restart 0 from w = 1/2, the others uniform on (0.05, 0.95)).
        optimizer: any optax transformation on the logits (default :func:`default_optimizer`
            of ``steps`` and ``learning_rate``); pass the same object again to reuse its
            compiled search.
        learning_rate: the default optimizer's initial step (ignored with ``optimizer``).
        seed: the PRNG seed of the restarts' starting points.
        engine: the relaxed cost's engine: "auto" (= "decomposition"), "decomposition" or
            "riccati" (the same J(w), docs/relaxation.md).
        polish: run the exact local search after rounding.
        prune: only options that share an observation at its own time get a weight and may
            be switched on by the local search (exact: sharing at once dominates sharing
            later when the price does not depend on the time, docs/decomposition.md).
        pairs: pair moves in the local search: True, False or "auto" (when at most 64
            options are allowed).
        max_rounds: local-search rounds at most (None: until no move improves).
        devices: local devices to run on (default: one for one problem).
        progress: bars on standard error, where it is a terminal: the gradient steps, then
            the local search.

    Returns:
        A :class:`RelaxResult`: the relaxed optimum, the best rounded schedule and the
        polished one (never worse than the rounded one), each with its exact total cost.

    Raises:
        ProblemError: the problem breaks a condition, a bad ``engine``, steps or restarts < 1,
            or a cost that is not finite.

    Example:
        >>> import jcco_jax
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> r = jcco_jax.relax_search(p, steps=20, restarts=2)
        >>> r.improved_bits.tolist(), round(r.improved_total, 3)
        ([1, 0, 0, 1], 46.347)
    """
    return relax_search_batch([problem], steps=steps, restarts=restarts, optimizer=optimizer,
                              learning_rate=learning_rate, seed=seed, engine=engine, polish=polish, prune=prune,
                              pairs=pairs, max_rounds=max_rounds, devices=devices, progress=progress)[0]
