"""The exhaustive open-loop schedule search: Theorem 4 on every schedule, in chunks.

The search enumerates every distinct schedule by its mixed-radix number
(:mod:`jcco_jax.schedule`), in chunks, so memory stays bounded however many schedules there
are; for large searches the filter and stage terms of the first stages are computed once per
schedule prefix and reused by every schedule that shares it (see "shared prefixes" below).
"""

from __future__ import annotations

import functools
import math
import time
from typing import Callable, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from .. import certificate as cert
from ..programs import entry, register_cache
from .._numerics import RTOL, x64
from ..errors import ProblemError
from ..core.digits import digits, digits_to_bits, radix_tables
from ..core.filter import StepInputs, filter_step, stage_arrays
from ..problem import Problem
from ..core.riccati import stage_cost, stage_cost_constants
from ..schedule import control_cost, schedule_count
from ..sharding import device_mesh, pad_to_multiple, replicate, sharded_batch_map, to_host
from ..structure import InfoStructure, schedule_mask
from ..prepared import Compiled, prepared
from .result import Method, SearchResult

__all__ = ["second_opinion", "SearchResult", "exhaustive_search", "default_chunk_size"]


def default_chunk_size(info: InfoStructure, budget_bytes: Optional[float] = None) -> int:
    """Schedules per chunk so that the per-chunk working set stays within ``budget_bytes``
    (default 256 MB on CPU, 1 GB on an accelerator), at most 4096 on CPU (a cache-resident
    working set) and 2^18 on an accelerator (which needs wide batches)."""
    cpu = jax.default_backend() == "cpu"
    budget_bytes = budget_bytes or (256e6 if cpu else 1e9)
    per = 8 * (info.horizon + 1) * (3 * info.n_Z ** 2 + 4 * info.n_V ** 2 + info.n_q ** 2 + info.n_options)
    size = int(budget_bytes // max(per, 1))
    cap = 1 << 12 if cpu else 1 << 18
    size = max(256, min(size, cap))
    return 1 << int(math.log2(size))


# ----------------------------------------------------------------------------- shared prefixes
#
# Theorem 4's cost is a sum of stage terms, c~_0 = sum_h term_h, where term_h depends on the
# filter's (Sigma_h, C_h, D_h) and on R_{h+1}; R never depends on the schedule, and the filter
# at stage h only on the options measured at stages <= h.  So the exhaustive search runs the
# filter and the stage terms once per *prefix* (the options of stages 0..j), level by level:
# the level-j table (Sigma_{j+1} and the partial sum of every prefix) is one filter step and
# one stage term from its parent's entry in the level-(j-1) table.  The schedules then run only
# stages L+1..H from their level-L entry.  Same formulas, same step functions; only the
# summation order of the terms differs.


def _prefix_radices(info: InfoStructure, tables, L: int) -> tuple:
    """Mixed radices of the level-L prefixes: per observation, 1 + its options of stages <= L
    (an observation's options are numbered in share-time order, so a prefix digit is the
    schedule digit where that is below the prefix radix, else 0: not shared yet)."""
    radices, opt_choice, opt_digit = tables
    stage = np.asarray(info.layout.opt_stage)
    pre = np.ones(len(radices), dtype=np.int64)
    for o in range(info.n_options):
        if opt_digit[o] >= 1 and stage[o] <= L:
            pre[opt_choice[o]] += 1
    return tuple(int(r) for r in pre)


def _prefix_plan(info: InfoStructure, tables, budget_bytes: float = 64e6, min_schedules: int = 1 << 14):
    """(L, prefix radices) for the largest L whose prefixes pay off (at most 1/8 of the
    schedules) and whose table fits ``budget_bytes`` (two are held while a level is built);
    None when no split pays, or below ``min_schedules`` (where the second compilation would
    cost more than it saves)."""
    radices = tables[0]
    N = int(np.prod(radices, dtype=object)) if len(radices) else 1
    if N < min_schedules:
        return None
    best = None
    for L in range(info.horizon + 1):
        pre = _prefix_radices(info, tables, L)
        P = int(np.prod(pre, dtype=object)) if pre else 1
        if P * 8 > N or P * 8 * info.n_Z ** 2 > budget_bytes:
            break
        best = (L, pre)
    return best


class _StageInputs(NamedTuple):
    """The schedule-free inputs of one stage of the Theorem 4 path (each with a leading
    H+1 axis where stacked over the stages): the filter step's T, SigN and selection
    sel_idx, sel_on (:func:`jcco_jax.core.filter.filter_step`), and the stage cost's R_next
    (R_{h+1}), RL1, Lam, Q1 and free prescription entries free_row, free_col, free_on
    (:func:`jcco_jax.core.riccati.stage_cost`)."""

    T: jnp.ndarray
    SigN: jnp.ndarray
    sel_idx: jnp.ndarray
    sel_on: jnp.ndarray
    R_next: jnp.ndarray
    RL1: jnp.ndarray
    Lam: jnp.ndarray
    Q1: jnp.ndarray
    free_row: jnp.ndarray
    free_col: jnp.ndarray
    free_on: jnp.ndarray


def _cost_step(Sigma, xs, n_m: int, rtol: float):
    """One stage of the Theorem 4 path from Sigma (n_Z, n_Z): filter step and the stage's
    cost term.  xs = (:class:`_StageInputs` of the stage, its mask (n_V,))."""
    x, mask = xs
    filt = StepInputs(T=x.T, SigN=x.SigN, idx=x.sel_idx, on=x.sel_on, mask=mask, ref=jnp.ones_like(mask))
    Sigma_next, out = filter_step(Sigma, filt, n_m, False, rtol)
    term, _ = stage_cost(x.R_next, x.RL1, x.Lam, x.Q1, out.Sigma, out.C, out.D,
                         x.free_row, x.free_col, x.free_on, rtol)
    return Sigma_next, term


@functools.partial(jax.jit, static_argnames="rtol")
def _stage_xs(params, layout, rtol: float = RTOL) -> _StageInputs:
    """Per-stage inputs of :func:`_cost_step` except the mask (H+1 leading), schedule free:
    computed once per search and passed to the prefix and chunk programs."""
    stages = stage_arrays(params, layout)
    R_next, RL1, Lam = stage_cost_constants(stages, layout, params.Q1[-1], rtol)
    return _StageInputs(T=stages.T, SigN=stages.SigN, sel_idx=layout.sel_idx, sel_on=layout.sel_on,
                       R_next=R_next, RL1=RL1, Lam=Lam, Q1=stages.Q1, free_row=layout.free_row,
                       free_col=layout.free_col, free_on=layout.free_on)


def _run_stages(xs: _StageInputs, lo: int, hi: int, Sigma, mask, n_m: int, rtol: float):
    """Stages lo..hi-1 from Sigma for one schedule's mask (H+1, n_V): (Sigma_hi, sum of terms)."""
    step = functools.partial(_cost_step, n_m=n_m, rtol=rtol)
    Sigma, terms = jax.lax.scan(step, Sigma, (jax.tree.map(lambda a: a[lo:hi], xs), mask[lo:hi]))
    return Sigma, jnp.sum(terms)


def _parent_index(digits, parent_radices):
    """Index (...,) of the prefix table entry of the nodes with these digits (..., q): a digit at
    or above its parent radix is an option of a later stage, so the parent has 0 there."""
    pr = jnp.asarray(parent_radices, dtype=jnp.int64)
    mult = jnp.cumprod(jnp.concatenate([jnp.ones(1, jnp.int64), pr[:-1]]))
    return jnp.sum(jnp.where(digits < pr, digits, 0) * mult, axis=-1)


@functools.lru_cache(maxsize=64)
def _expand_fn(opt_choice: tuple, opt_digit: tuple, chunk: int, rtol: float = RTOL):
    """jit: ``chunk`` entries [start, start + chunk) of a level-j prefix table from the
    level-(j-1) table, written in place into ``out``.  The level (j, its radices, its parent's
    radices, its size) is data, so one compilation serves every level; the tables are padded to
    one size.  On several devices every device computes the (small) tables in full, so they
    are replicated for the chunks without a transfer."""

    def expand(xs, layout, j, radices, parent_radices, size, parent, out, start):
        n_m = layout.may_measure.shape[-1]
        idx = jnp.minimum(start + jnp.arange(chunk, dtype=jnp.int64), size - 1)
        pid = _parent_index(digits(idx, radices), parent_radices)
        bits = digits_to_bits(idx, radices, opt_choice, opt_digit)
        x = jax.tree.map(lambda a: a[j], xs)

        def one(b, p):
            mask = schedule_mask(layout, b)[j]
            Sigma, term = _cost_step(parent[0][p], (x, mask), n_m, rtol)
            return Sigma, parent[1][p] + term

        Sigma, cost = jax.vmap(one)(bits, pid)
        return (jax.lax.dynamic_update_slice(out[0], Sigma, (start, 0, 0)),
                jax.lax.dynamic_update_slice(out[1], cost, (start,)))

    return jax.jit(expand, donate_argnums=(7,))


register_cache(_expand_fn.cache_clear)       # its jitted functions go with JAX's caches (jcco_jax.programs)


def _prefix_tables(info: InfoStructure, tables, plan, xs, layout, mesh):
    """(Sigma_{L+1}, partial cost) of every level-L prefix, (P', n_Z, n_Z) and (P',) with
    P' >= P (padding), built level by level from stage 0 (:func:`_expand_fn`), in batches of
    :func:`default_chunk_size` prefixes."""
    L, pre_L = plan
    P_L = int(np.prod(pre_L, dtype=object)) if pre_L else 1
    chunk = min(default_chunk_size(info), 1 << max(0, (P_L - 1).bit_length()))
    size = -(-P_L // chunk) * chunk
    expand = _expand_fn(tuple(int(x) for x in tables[1]), tuple(int(x) for x in tables[2]), chunk)
    empty = lambda: replicate((jnp.zeros((size, info.n_Z, info.n_Z)), jnp.zeros(size)), mesh)  # noqa: E731
    src, dst = empty(), empty()                  # level -1: one zero Sigma, cost 0, at index 0
    parent = np.ones(len(tables[0]), dtype=np.int64)
    for j in range(L + 1):
        rad = np.asarray(_prefix_radices(info, tables, j), dtype=np.int64)
        P_j = int(np.prod(rad, dtype=object)) if len(rad) else 1
        for c in range(-(-P_j // chunk)):
            dst = expand(xs, layout, j, rad, parent, P_j, src, dst, c * chunk)
        src, dst, parent = dst, src, rad
    return src


class _ChunkCosts(NamedTuple):
    """One chunk's answer (:func:`_chunk_fn`): every schedule's control and total cost
    (chunk,) (past the last schedule: padding), the chunk's least total (inf past the last
    schedule), its schedule index and control cost, and the control cost of the chunk's
    first schedule (scalars)."""

    control: jnp.ndarray
    total: jnp.ndarray
    best_total: jnp.ndarray
    best_index: jnp.ndarray
    best_control: jnp.ndarray
    first_control: jnp.ndarray


@functools.lru_cache(maxsize=64)
def _chunk_fn(radices: tuple, opt_choice: tuple, opt_digit: tuple, chunk: int, devices: Optional[int] = None,
              plan: Optional[tuple] = None):
    """One compiled chunk evaluator per (structure, chunk size, devices, prefix plan); params,
    layout and the prefix tables are arguments.  The chunk's schedules are split over the
    local devices (``devices``: how many; None = all).  With ``plan`` = (L, prefix radices)
    each schedule runs stages L+1..H from its prefix's tables; without, the whole path
    (:func:`control_cost`).  Returns (run, chunk), the chunk a multiple of the devices;
    ``run`` returns :class:`_ChunkCosts`."""
    total = int(np.prod(radices, dtype=object)) if radices else 1
    mesh = device_mesh(devices)
    chunk = pad_to_multiple(chunk, mesh)

    def local(params, xs, layout, idx, pre_Sigma, pre_cost):      # this device's slice of the chunk
        idx = jnp.minimum(idx, total - 1)
        bits = digits_to_bits(idx, radices, opt_choice, opt_digit)
        if plan is None:
            ctrl = jax.vmap(control_cost, in_axes=(None, None, 0))(params, layout, bits)
        else:
            L, pre_r = plan
            pid = _parent_index(digits(idx, radices), pre_r)
            n_m = layout.may_measure.shape[-1]
            H1 = layout.sel.shape[0]

            def tail(b, p):
                mask = schedule_mask(layout, b)
                return pre_cost[p] + _run_stages(xs, L + 1, H1, pre_Sigma[p], mask, n_m, RTOL)[1]

            ctrl = jax.vmap(tail)(bits, pid)
        return ctrl, ctrl + bits @ layout.option_cost

    costs = sharded_batch_map(local, mesh, (False, False, False, True, False, False))

    @jax.jit
    def run(params, xs, layout, start, pre_Sigma, pre_cost):
        idx = start + jnp.arange(chunk, dtype=jnp.int64)
        ctrl, tot = costs(params, xs, layout, idx, pre_Sigma, pre_cost)
        valid = idx < total
        tot_masked = jnp.where(valid, tot, jnp.inf)
        j = jnp.argmin(tot_masked)
        return _ChunkCosts(ctrl, tot, tot_masked[j], idx[j], ctrl[j], ctrl[0])

    return run, chunk


register_cache(_chunk_fn.cache_clear)       # its jitted functions go with JAX's caches (jcco_jax.programs)


@entry
@x64
def exhaustive_search(problem: Problem, *, chunk_size: Optional[int] = None, keep_all: bool = False,
                      progress: Optional[bool] = None, info: Optional[InfoStructure] = None,
                      prune: bool = False, check: bool = True, devices: Optional[int] = None,
                      shared_prefixes: bool = True) -> SearchResult:
    """Cost every distinct open-loop schedule with the Theorem 4 path and return the best.

    Ties are broken towards the smaller schedule index.  ``keep_all`` returns every
    schedule's costs (8 bytes x 2 per schedule, in :func:`index_to_bits` order);
    ``progress`` shows a bar on standard error (default: when there is more than one chunk
    and stderr is a terminal).  ``prune`` enumerates only the schedules that share each
    observation at its own time or never (exact: docs/decomposition.md).  ``check=False``
    skips the paper's conditions (for callers that have just checked them).  Each chunk
    is split over ``devices`` local devices (default: all, e.g. every GPU of the machine, and
    after ``jax.distributed.initialize`` every device of every process, :mod:`jcco_jax.sharding`;
    the same optimum as one device, costs equal to rounding).  With ``shared_prefixes`` (default) the filter and
    stage costs of the first stages are computed once per prefix of the schedule, level by
    level (see :func:`_prefix_plan`, :func:`_prefix_tables`); ``False`` runs the whole Theorem 4
    path per schedule.

    Cost: one compiled program per problem shape; memory bounded by the chunk size
    (:func:`default_chunk_size`), time linear in the number of schedules (refused in one line
    past 2^62 schedules or an estimated day, :mod:`jcco_jax.limits`).

    Args:
        problem: a validated problem (:func:`jcco_jax.load_problem`).
        chunk_size: schedules per compiled batch (default: from the memory budget).
        keep_all: also return every schedule's control and total cost.
        progress: show a progress bar (default: on a terminal, when there are several chunks).
        info: the compiled structure, if the caller has it.
        prune: only share-at-once-or-never schedules.
        check: check the paper's conditions first.
        devices: local devices to split the chunks over (default: all).
        shared_prefixes: compute the first stages once per schedule prefix.

    Returns:
        A :class:`jcco_jax.search.SearchResult` (``best_bits`` in the spec's order,
        ``best_total``, ``best_control``, ``no_sharing_control``, ``evaluated``, ...).

    Example:
        >>> import jcco_jax
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> r = jcco_jax.exhaustive_search(p, keep_all=True)
        >>> r.evaluated, [int(b) for b in r.best_bits], round(r.best_total, 3)
        (16, [1, 0, 0, 1], 46.347)
    """
    t0 = time.perf_counter()
    c = prepared(problem, check=check, info=info)
    plan = _plan(c, prune, chunk_size, devices, shared_prefixes)
    best = _sweep(plan, keep_all, progress)
    best_bits = digits_to_bits(best.index, *plan.tables, xp=np).astype(int)
    if not (np.isfinite(best.total) and np.isfinite(best.control) and np.isfinite(best.no_sharing)):
        raise ProblemError("numerical failure: a schedule cost is not finite (check the problem's scaling)")
    return SearchResult(best_bits=best_bits, best_total=best.total, best_control=best.control,
                        no_sharing_control=best.no_sharing, evaluated=plan.N, method=Method.EXHAUSTIVE,
                        pruned=bool(prune), control_costs=best.control_costs, total_costs=best.total_costs,
                        seconds=time.perf_counter() - t0)


class _Plan(NamedTuple):
    """What an exhaustive search runs: the radix tables (radices, option choice, option
    digit; :func:`jcco_jax.core.digits.radix_tables`), the N schedules, the compiled chunk
    program ``run`` (:func:`_chunk_fn`) and its chunk size, and its inputs: params,
    per-stage inputs xs (:class:`_StageInputs`, or () without shared prefixes), layout, and
    the prefix tables pre = (Sigma (P', n_Z, n_Z), partial cost (P',))."""

    tables: tuple
    N: int
    run: Callable
    chunk: int
    params: object
    xs: object
    layout: object
    pre: tuple


def _plan(c: Compiled, prune: bool, chunk_size: Optional[int], devices: Optional[int],
          shared_prefixes: bool) -> _Plan:
    """The chunk program, its inputs and the prefix tables of one search (built here)."""
    info = c.info
    tables = radix_tables(info, prune)
    N = schedule_count(info, prune)
    chunk = min(chunk_size or default_chunk_size(info), N)
    chunk = max(chunk, 1)
    key = tuple(tuple(int(x) for x in a) for a in tables)
    prefix = _prefix_plan(info, key) if shared_prefixes else None
    run, chunk = _chunk_fn(*key, chunk, devices, prefix)
    params, layout = c.params, c.layout
    if prefix is None:
        xs, pre = (), (jnp.zeros((1, info.n_Z, info.n_Z)), jnp.zeros(1))
    else:
        mesh = device_mesh(devices)
        xs, layout = replicate((_stage_xs(params, layout), layout), mesh)
        pre = _prefix_tables(info, key, prefix, xs, layout, mesh)
    return _Plan(tables, N, run, chunk, params, xs, layout, pre)


class _Best(NamedTuple):
    """The sweep's answer: the least total cost, its schedule index and control cost, the
    no-sharing schedule's control cost, and every schedule's control and total costs (N,)
    where kept (else None)."""

    total: float
    index: int
    control: float
    no_sharing: float
    control_costs: Optional[np.ndarray]
    total_costs: Optional[np.ndarray]


def _sweep(plan: _Plan, keep_all: bool, progress: Optional[bool]) -> _Best:
    """Every chunk of ``plan`` run in order (each dispatched while the previous one is read
    back); ties go to the smaller schedule index."""
    N, chunk = plan.N, plan.chunk
    n_chunks = -(-N // chunk)
    ctrl_all = np.empty(N) if keep_all else None
    tot_all = np.empty(N) if keep_all else None
    best_val, best_idx, best_ctrl, no_share = np.inf, 0, np.nan, None
    bar = _progress(n_chunks, chunk, N, progress)

    def launch(c):        # asynchronous dispatch: returns at once, the device computes
        if c >= n_chunks:
            return None
        return plan.run(plan.params, plan.xs, plan.layout, jnp.asarray(c * chunk, dtype=jnp.int64), *plan.pre)

    pending = launch(0)
    for c in range(n_chunks):
        start = c * chunk
        out, pending = pending, launch(c + 1)      # the next chunk runs while this one is read back
        val = float(out.best_total)
        if c == 0:
            no_share = float(out.first_control)     # schedule 0: no sharing
        if val < best_val:
            best_val, best_idx, best_ctrl = val, int(out.best_index), float(out.best_control)
        if keep_all:
            m = min(chunk, N - start)
            ctrl, tot = to_host((out.control, out.total))
            ctrl_all[start:start + m] = ctrl[:m]
            tot_all[start:start + m] = tot[:m]
        if bar is not None:
            bar.update(min(chunk, N - start))
    if bar is not None:
        bar.close()
    return _Best(best_val, best_idx, best_ctrl, no_share, ctrl_all, tot_all)


def _progress(n_chunks, chunk, N, progress):
    """A tqdm bar over the N schedules on standard error, or None (``progress`` None: when
    there are several chunks and stderr is a terminal)."""
    import sys
    if progress is None:
        progress = n_chunks > 1 and sys.stderr.isatty()
    if not progress:
        return None
    from tqdm import tqdm
    from ..status import pause_all
    pause_all()                                  # a status line (jcco_jax.status) gives the line to the bar
    return tqdm(total=N, unit="sched", unit_scale=True, desc="schedules", file=sys.stderr, leave=False)


def second_opinion(problem: Union[Problem, Compiled], info: InfoStructure, bits, control) -> None:
    """An exhaustive answer is exact only as far as its Theorem 4 costs are: where the
    decomposition fits, it re-costs the schedules ``bits`` (m, k) by its own route, and a
    disagreement with ``control`` (m,) beyond a tenth of the certificate's tolerance is a
    one-line refusal (near-singular covariances cost the covariance-form filter digits),
    never printed as a proof."""
    from ..limits import decomposition_estimate
    from .decomposition import decomposition_costs
    if not decomposition_estimate(info).fits:
        return
    control = np.asarray(control, dtype=np.float64).reshape(-1)
    other = np.asarray(decomposition_costs(problem, np.asarray(bits).reshape(len(control), -1), info=info,
                                           check=False))
    scale = np.maximum(np.abs(other), np.abs(control))
    diff = np.abs(other - control)
    if np.all(diff <= 0.1 * cert.GAP_RTOL * scale):
        return
    rel = float(np.max(diff / np.where(scale > 0, scale, 1.0)))
    raise ProblemError(f"numerical failure: the exhaustive search's costs and the decomposition's differ by "
                       f"{rel:.1e} relative, more than the proof allows (near-singular covariances?); "
                       "try method='decomposition'")
