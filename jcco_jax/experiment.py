"""Batched studies over random instances: the paper's Section VI-B, reproducible by seed.

Instances (Section VI-B): each nonzero block of A_h, B_{i,h}, E_{i,h} uniform on
[0.8, 1.3], [0.5, 1.2], [0.7, 1.3]; noise covariances diagonal with entries uniform on
[0.5, 2.0]; Sigma_1 diagonal, uniform on [1.0, 3.0]; B zero where the structure says so.
The paper does not state its cost matrices: Q^1_h = I and Q^2_h = I here.  For vector
dimensions every entry of a block is drawn from its range, and A_h is divided by d_x to
keep its spectral radius comparable to the scalar case.  A seed (with the structure and
sizes) fully determines an instance through jax.random; instances of one size stack into
one Params pytree, so the stage tables are vmapped over seeds, computed once and reused
for every alpha.
"""

from __future__ import annotations

import csv
import functools
import io
import os
from typing import Dict, List, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .programs import entry, register_cache
from . import certificate as cert
from ._numerics import as_jax, x64
from .core.dp import reconstruct_schedule, shortest_path
from .core.lqr import centralized_riccati
from .core.team import decomposition_tables, stage_index, stage_value_tables
from .sharding import device_mesh, pad_batch, pad_to_multiple, sharded_batch_map, to_host
from .errors import ProblemError
from .problem import STRUCTURES, structure_hint, Params, Problem, make_problem, problem_to_dict, turn_based_controller
from .answers import dumps, write_atomic
from .structure import InfoStructure, compile_structure, require_conditions

__all__ = ["PAPER_HORIZON", "PAPER_ALPHAS", "controller_mask", "random_params", "random_instance",
           "ExperimentRow", "RelaxRow", "run_experiment", "best_cost_by_count"]

PAPER_HORIZON = {"one_step_delay": 7, "one_direction_one_step_delay": 7, "single_controller": 6, "turn_based": 6}
PAPER_ALPHAS = (0.05, 0.1, 0.2, 0.5)
_CSV_COLUMNS = ["structure", "seed", "alpha", "total_cost", "control_cost", "communication_cost",
                "shared_elements", "schedule", "problem"]
_RELAX_COLUMNS = ["structure", "seed", "alpha", "k", "exact_total", "relaxed_total", "rounded_total", "improved_total",
                  "relative_gap", "found_optimum", "rounds", "exact_evaluations", "seconds", "exact_schedule",
                  "improved_schedule"]
#: relative gap under which the search counts as having found the exact optimum
FOUND_RTOL = 1e-9


def controller_mask(structure: str, n: int, H: int) -> np.ndarray:
    """(H, n) 1 where B_{i,h} may be nonzero under the named structure."""
    m = np.ones((H, n))
    if structure == "single_controller":
        m[:, 1:] = 0
    elif structure == "turn_based":
        m[:] = 0
        for h in range(1, H + 1):
            m[h - 1, turn_based_controller(h, n) - 1] = 1
    return m


def random_params(key, structure: str, n: int, H: int, dx: int = 1, dy: int = 1, du: int = 1) -> Params:
    """One random instance's arrays (jittable, vmappable over ``key``)."""
    ks = jax.random.split(key, 7)
    u = jax.random.uniform
    A = u(ks[0], (H, dx, dx), minval=0.8, maxval=1.3) / dx
    cmask = jnp.repeat(jnp.asarray(controller_mask(structure, n, H)), du, axis=1)[:, None, :]
    B = u(ks[1], (H, dx, n * du), minval=0.5, maxval=1.2) * cmask
    E = u(ks[2], (H, n * dy, dx), minval=0.7, maxval=1.3)
    S0 = jax.vmap(jnp.diag)(u(ks[3], (H, dx), minval=0.5, maxval=2.0))
    So = jax.vmap(jnp.diag)(u(ks[4], (H, n * dy), minval=0.5, maxval=2.0))
    S1 = jnp.diag(u(ks[5], (dx,), minval=1.0, maxval=3.0))
    Q1 = jnp.broadcast_to(jnp.eye(dx), (H + 1, dx, dx))
    Q2 = jnp.broadcast_to(jnp.eye(n * du), (H, n * du, n * du))
    return Params(A=A, B=B, E=E, Sigma_1=S1, Sigma_0=S0, Sigma_obs=So, Q1=Q1, Q2=Q2)


_random_params_batch = jax.jit(jax.vmap(random_params, in_axes=(0, None, None, None, None, None, None)),
                               static_argnums=(1, 2, 3, 4, 5, 6))


def _baseline(structure: str, delay: int) -> dict:
    b = {"structure": structure}
    if structure == "single_controller":
        b["delay"] = delay
    return b


def _problem(params: Params, structure: str, n: int, delay: int, alpha: float, name: str, dy: int, du: int) -> Problem:
    P = jax.tree_util.tree_map(np.asarray, params)
    return make_problem(A=P.A, B=P.B, E=P.E, Sigma_1=P.Sigma_1, Sigma_0=P.Sigma_0, Sigma_obs=P.Sigma_obs, Q1=P.Q1,
                        Q2=P.Q2, obs_dims=[dy] * n, control_dims=[du] * n, baseline=_baseline(structure, delay),
                        alpha=alpha, name=name)


@x64
def random_instance(seed: int, structure: str, n: int = 3, H: Optional[int] = None, delay: int = 2,
                    alpha: float = 0.1, dx: int = 1, dy: int = 1, du: int = 1) -> Problem:
    """The instance of ``seed`` (Section VI-B sampling), as a validated Problem."""
    H = H or PAPER_HORIZON[structure]
    params = jax.tree_util.tree_map(lambda a: a[0], _random_params_batch(
        jnp.asarray([jax.random.PRNGKey(seed)]), structure, n, H, dx, dy, du))
    return _problem(params, structure, n, delay, alpha, f"{structure} n={n} H={H} seed={seed}", dy, du)


class ExperimentRow(NamedTuple):
    structure: str
    seed: int
    alpha: float
    total_cost: float
    control_cost: float
    communication_cost: float
    shared_elements: int
    schedule: str
    problem: str


class RelaxRow(NamedTuple):
    structure: str
    seed: int
    alpha: float
    k: int
    exact_total: float
    relaxed_total: float
    rounded_total: float
    improved_total: float
    relative_gap: float
    found_optimum: bool
    rounds: int
    exact_evaluations: int
    seconds: float
    exact_schedule: str
    improved_schedule: str
    history: np.ndarray


def best_cost_by_count(info: InfoStructure, tab, const: float, f: np.ndarray) -> np.ndarray:
    """Least control cost among schedules sharing exactly N elements, N = 0..max: (N_max+1,).

    A forward dynamic program over (sigma_h, elements shared so far) on the decomposition's
    stage tables (inf where no schedule shares exactly N elements).
    """
    H = info.horizon
    dys = info.obs_dims
    total_el = sum(dys[i - 1] for (i, t) in info.choice_obs)
    C = total_el + 1
    INF = np.inf
    D = np.full((1, C), INF)
    D[0, 0] = 0.0
    prev_slots: Sequence = ()
    for h in range(1, H + 1):
        slots = info.slots[h]
        m = len(slots)
        pos = {s: b for b, s in enumerate(slots)}
        # project the previous states onto the slots that continue to h
        E = np.full((1 << m, C), INF)
        for sp in range(D.shape[0]):
            tau = 0
            for b, s in enumerate(prev_slots):
                if sp >> b & 1 and s in pos:
                    tau |= 1 << pos[s]
            E[tau] = np.minimum(E[tau], D[sp])
        el = np.array([dys[i - 1] for (i, t) in slots], dtype=int)
        Dn = np.full((1 << m, C), INF)
        for tau in range(1 << m):
            if not np.isfinite(E[tau]).any():
                continue
            free = [b for b in range(m) if not tau >> b & 1]
            for r in range(1 << len(free)):
                add = sum(1 << free[j] for j in range(len(free)) if r >> j & 1)
                k = int(sum(el[b] for b in range(m) if add >> b & 1))
                shifted = np.full(C, INF)
                shifted[k:] = E[tau][: C - k]
                Dn[tau | add] = np.minimum(Dn[tau | add], shifted)
        D = Dn + f[h - 1][: 1 << m, None]
        prev_slots = slots
    return const + D.min(axis=0)


def _parse_seeds(spec) -> List[int]:
    if isinstance(spec, (list, tuple)):
        return [int(s) for s in spec]
    out = []
    try:
        for part in str(spec).split(","):
            if "-" in part:
                a, b = part.split("-")
                out.extend(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise ProblemError(f"seeds=: expected a list like 1-10 or 1,3,5, got {spec!r}") from None
    if not out:
        raise ProblemError(f"seeds=: no seeds in {spec!r}")
    return out


@entry
@x64
def run_experiment(out_dir: str, structures: Sequence[str] = STRUCTURES, agents: int = 3,
                   horizon: Optional[int] = None, delay: int = 2, alphas: Sequence[float] = PAPER_ALPHAS,
                   seeds="1-10", figures: bool = True, progress: Optional[bool] = None,
                   dims: Sequence[int] = (1, 1, 1), relax: bool = False, relax_options: Optional[dict] = None,
                   relax_rows: Optional[list] = None, devices: Optional[int] = None,
                   frontier: bool = False) -> List[ExperimentRow]:
    """Exact optima for every (structure, seed, alpha); writes results.csv, problems/, figures.

    The seeds are split over ``devices`` local devices (default all; after
    ``jax.distributed.initialize`` every device of every process).  Every file is written
    whole or not at all (temporary file + rename).

    Args:
        out_dir: the folder written (results.csv, problems/, figures).
        structures: the baselines studied.
        agents, horizon, delay: the instances' size (horizon default: the paper's).
        alphas: the prices.
        seeds: e.g. ``"1-10"`` or a list of ints.
        figures: draw Figures 1-2 (needs matplotlib).
        progress: show progress (default: on a terminal).
        dims: (d_x, d_y, d_u) of the random instances.
        relax, relax_options, relax_rows: the relaxation study: for every (structure, alpha)
            the gradient search of :func:`relax_search_batch` (vmapped over the seeds;
            ``relax_options``: its keyword arguments) against the exact optimum; writes
            relax.csv, relax_gaps.png, relax_curves.png; appends :class:`RelaxRow` s to ``relax_rows``.
        devices: local devices for the seeds.
        frontier: also every instance's exact Pareto frontier (least control cost per number of
            shared elements: :func:`~jcco_jax.search.frontier.frontier_batch`, vmapped over the
            seeds on the same stage tables) to frontiers.csv, per structure to frontiers.png.

    Returns:
        One :class:`ExperimentRow` per (structure, seed, alpha).

    Example:
        >>> import tempfile, jcco_jax
        >>> rows = jcco_jax.run_experiment(tempfile.mkdtemp(), structures=["one_step_delay"], seeds="1",
        ...                                alphas=[0.1], figures=False, progress=False)
        >>> len(rows), rows[0].structure
        (1, 'one_step_delay')
    """
    seeds = _parse_seeds(seeds)
    _check_names(structures, alphas)
    os.makedirs(os.path.join(out_dir, "problems"), exist_ok=True)
    bar = _progress_bar(progress, len(structures) * len(seeds))
    out = _Outputs([], [] if relax_rows is None else relax_rows, {}, {})
    relax_kw = dict(devices=devices, **(relax_options or {})) if relax else None
    for structure in structures:
        t = _structure_tables(structure, agents, horizon or PAPER_HORIZON[structure], delay, alphas[0], seeds,
                              dims, devices)
        _study(out_dir, t, alphas, seeds, relax_kw, frontier, out)
        if bar is not None:
            bar.update(len(seeds))
    if bar is not None:
        bar.close()
    _write_outputs(out_dir, out, structures, alphas, seeds, agents, relax, figures)
    return out.rows


def _check_names(structures: Sequence[str], alphas: Sequence[float]) -> None:
    for s in structures:
        if s not in STRUCTURES:
            raise ProblemError(f"structures=: {structure_hint(s).replace(', or a release table', '')}")
    if any(a < 0 for a in alphas):
        raise ProblemError("alphas=: prices must be >= 0")


def _progress_bar(progress: Optional[bool], total: int):
    """A tqdm bar on standard error (default: where it is a terminal), or None."""
    import sys
    if not (sys.stderr.isatty() if progress is None else progress):
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc="instances", file=sys.stderr, leave=False)


class _Outputs(NamedTuple):
    """What the experiment collects for its files: rows, relaxation rows, Figure 2's data and
    the frontiers (structure -> (H, frontiers))."""

    rows: List[ExperimentRow]
    relaxed: list
    fig2: Dict[str, dict]
    fronts: Dict[str, tuple]


class _Tables(NamedTuple):
    """One structure's instances (seeds stacked) and their stage tables at unit prices."""

    structure: str
    agents: int
    H: int
    delay: int
    dims: tuple
    batch: Params
    info: InfoStructure
    tab: object
    const: np.ndarray        # (S,)
    f: np.ndarray            # (S, H, 2^m)


def _structure_tables(structure: str, agents: int, H: int, delay: int, alpha: float, seeds, dims,
                      devices) -> _Tables:
    dx, dy, du = dims
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    batch = _random_params_batch(keys, structure, agents, H, dx, dy, du)      # seeds stacked
    first = _problem(jax.tree_util.tree_map(lambda a: a[0], batch), structure, agents, delay, alpha, "", dy, du)
    require_conditions(first)
    info = compile_structure(first)
    tab = decomposition_tables(info, (1.0,) * agents)                         # unit prices
    layout = as_jax(info.layout)
    _, Lam, K = jax.vmap(centralized_riccati)(batch)
    index = stage_index(info, tab, Lam, K)                                   # union over seeds
    const, f = _seed_tables(batch, layout, index, devices)
    return _Tables(structure, agents, H, delay, tuple(dims), batch, info, tab, const, f)


def _study(out_dir: str, t: _Tables, alphas, seeds, relax_kw: Optional[dict], frontier: bool,
           out: _Outputs) -> None:
    """Every alpha's optima of one structure (and the relaxation study), Figure 2's data and
    the frontiers, collected in ``out``; each instance's problem file written."""
    for a in alphas:
        probs, rows = _alpha_rows(out_dir, t, a, seeds)
        out.rows.extend(rows)
        if relax_kw is not None:
            out.relaxed.extend(_relax_rows(probs, rows, t.info.n_options, relax_kw))
    if t.structure in ("one_step_delay", "one_direction_one_step_delay"):
        out.fig2[t.structure] = {"seed": seeds[0], "by_count": best_cost_by_count(t.info, t.tab, float(t.const[0]),
                                                                                  t.f[0])}
    if frontier:
        from .search.frontier import frontier_batch
        out.fronts[t.structure] = (t.H, frontier_batch(t.info, t.const, t.f))


def _alpha_rows(out_dir: str, t: _Tables, a: float, seeds):
    """(problems, rows) of every seed at price ``a``: the shortest path on the stage tables,
    checked against its schedule's cost; each instance's problem file written."""
    info, tab, H_, m = t.info, t.tab, t.tab.real.shape[0], t.tab.real.shape[1]
    _, dy, du = t.dims
    price = jnp.asarray(tab.price) * a
    rest, best, _ = jax.vmap(lambda fs: shortest_path(fs, price, jnp.asarray(tab.nxt), jnp.asarray(tab.real), m))(t.f)
    rest, best = np.asarray(rest), np.asarray(best)
    probs, rows = [], []
    for si, seed in enumerate(seeds):
        bits = reconstruct_schedule(info, tab, best[si])
        sigma = bits @ tab.contrib
        control = float(t.const[si] + t.f[si][np.arange(H_), sigma].sum())
        shared = int(sum(info.obs_dims[o.agent - 1] for b, o in zip(bits, info.options) if b))
        comm = float(a * shared)
        if not cert.agree(control + comm, t.const[si] + rest[si]):
            raise ProblemError("numerical failure: the experiment's dynamic program and its schedule disagree")
        name = f"{t.structure}-n{t.agents}-H{t.H}-seed{seed}-alpha{a:g}"
        rel = os.path.join("problems", f"{name}.json")
        prob = _problem(jax.tree_util.tree_map(lambda x: x[si], t.batch), t.structure, t.agents, t.delay, a,
                        f"{t.structure} n={t.agents} H={t.H} seed={seed} alpha={a:g}", dy, du)
        write_atomic(os.path.join(out_dir, rel), dumps(problem_to_dict(prob)))
        rows.append(ExperimentRow(t.structure, seed, float(a), control + comm, control, comm, shared,
                                  "".join(str(int(b)) for b in bits), rel))
        probs.append(prob)
    return probs, rows


def _write_outputs(out_dir: str, out: _Outputs, structures, alphas, seeds, agents: int, relax: bool,
                   figures: bool) -> None:
    """results.csv, frontiers.csv, relax.csv and the figures."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_CSV_COLUMNS)
    for r in out.rows:
        w.writerow([r.structure, r.seed, f"{r.alpha:g}", repr(r.total_cost), repr(r.control_cost),
                    repr(r.communication_cost), r.shared_elements, r.schedule, r.problem])
    write_atomic(os.path.join(out_dir, "results.csv"), buf.getvalue())
    if out.fronts:
        _write_frontiers(out.fronts, seeds, agents, alphas[0], os.path.join(out_dir, "frontiers.csv"))
        if figures:
            from .figures import frontier_grid
            frontier_grid({s: [(np.r_[b.elements, b.elements[-1] + 1], np.r_[b.control, b.control[-1]])
                               for b in fr] for s, (_, fr) in out.fronts.items()},
                          os.path.join(out_dir, "frontiers.png"))
    if relax:
        write_relax_csv(out.relaxed, os.path.join(out_dir, "relax.csv"))
    if figures:
        from .figures import figure1, figure2, relax_curves, relax_gaps
        figure1(out.rows, os.path.join(out_dir, "figure1.png"), structures, alphas)
        if out.fig2:
            figure2(out.fig2, os.path.join(out_dir, "figure2.png"))
        if relax:
            relax_gaps(out.relaxed, os.path.join(out_dir, "relax_gaps.png"))
            relax_curves(out.relaxed, os.path.join(out_dir, "relax_curves.png"))


@functools.lru_cache(maxsize=8)
def _seed_tables_fn(devices):
    f = jax.vmap(stage_value_tables, in_axes=(0, None, None))
    return jax.jit(sharded_batch_map(f, device_mesh(devices), (True, False, False)))


register_cache(_seed_tables_fn.cache_clear)       # its jitted functions go with JAX's caches (jcco_jax.programs)


def _seed_tables(batch, layout, index, devices):
    """Stage tables of every seed (vmapped, the seeds split over the devices)."""
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    const, f = to_host(_seed_tables_fn(devices)(pad_batch(batch, pad_to_multiple(n, device_mesh(devices))), layout,
                                                 index))
    return const[:n], f[:n]


def _relax_rows(probs, exact_rows, k, options) -> List[RelaxRow]:
    from .relaxation.search import relax_search_batch
    out = []
    for r, e in zip(relax_search_batch(probs, **options), exact_rows):
        gap = (r.improved_total - e.total_cost) / abs(e.total_cost)
        if gap < -1e-9:
            raise ProblemError(f"experiment: the relaxation beat the exact optimum ({e.structure}, seed {e.seed})")
        out.append(RelaxRow(e.structure, e.seed, e.alpha, k, e.total_cost, r.relaxed_total, r.rounded_total,
                            r.improved_total, gap, bool(gap <= FOUND_RTOL), r.rounds, r.evaluations, r.seconds,
                            e.schedule, "".join(str(int(b)) for b in r.improved_bits), r.history))
    return out


def write_relax_csv(rows: Sequence[RelaxRow], path: str) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_RELAX_COLUMNS)
    for r in rows:
        w.writerow([r.structure, r.seed, f"{r.alpha:g}", r.k, repr(r.exact_total), repr(r.relaxed_total),
                    repr(r.rounded_total), repr(r.improved_total), repr(r.relative_gap), int(r.found_optimum),
                    r.rounds, r.exact_evaluations, f"{r.seconds:.4f}", r.exact_schedule, r.improved_schedule])
    write_atomic(path, buf.getvalue())


_FRONTIER_COLUMNS = ["structure", "seed", "elements", "control_cost", "schedule", "problem"]


def _write_frontiers(fronts: Dict[str, tuple], seeds, agents: int, alpha: float, path: str) -> None:
    """frontiers.csv: one row per Pareto point of every instance (``problem``: the instance's
    file at the first alpha under problems/; ``jcco frontier`` on it gives the same points)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_FRONTIER_COLUMNS)
    for structure, (H, fr) in fronts.items():
        for seed, b in zip(seeds, fr):
            for e, c, bits in zip(b.elements, b.control, b.bits):
                w.writerow([structure, seed, int(e), repr(float(c)), "".join(str(int(x)) for x in bits),
                            f"problems/{structure}-n{agents}-H{H}-seed{seed}-alpha{alpha:g}.json"])
    write_atomic(path, buf.getvalue())
