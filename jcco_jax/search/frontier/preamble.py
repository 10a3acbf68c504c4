"""The one preamble of every frontier and budget entry: the arguments parsed and checked, the
paper's conditions, the structure, the method chosen, the per-option arrays, and (for the
exact methods) the decomposition's stage tables.

Messages name the API's arguments (``budget=``, ``budget_per_step=``, ``method='...'``);
the command line translates them to its flags.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple, Optional, Tuple

import jax.numpy as jnp
import numpy as np

from ...core.budget import slot_weights
from ...core.dp import costs_from_tables
from ...core.team import max_slots
from ...errors import ProblemError
from ...problem import Problem
from ...schedule import index_to_bits, schedule_count
from ...structure import InfoStructure
from ...prepared import Compiled, prepared
from ..decomposition import stage_tables as decomposition_stage_tables
from ..exhaustive import second_opinion

__all__ = ["FRONTIER_METHODS", "MAX_BUDGET_EXHAUSTIVE", "Setup", "preamble", "frontier_method", "check_budget",
           "parse_budget_per_step", "option_elements", "max_elements", "Tables", "stage_tables", "recost",
           "Enumeration", "enumerate_schedules"]

FRONTIER_METHODS = ("auto", "exhaustive", "decomposition", "bounded")
#: Schedules a budgeted or frontier enumeration (``method="exhaustive"``) holds at most.
MAX_BUDGET_EXHAUSTIVE = 1 << 20


# ----------------------------------------------------------------------------- arguments


def check_budget(budget, what: str = "budget=") -> int:
    """A total budget: a non-negative integer (one-line ProblemError otherwise)."""
    shown = repr(budget) if len(repr(budget)) <= 40 else repr(budget)[:37] + "..."
    msg = f"{what} must be a non-negative integer number of elements, got {shown}"
    if isinstance(budget, bool) or budget is None:
        raise ProblemError(msg)
    try:
        v = float(budget)
    except (TypeError, ValueError, OverflowError):
        raise ProblemError(msg) from None
    if not math.isfinite(v) or v != int(v) or v < 0:
        raise ProblemError(msg)
    return int(v)


def parse_budget_per_step(spec, horizon: int) -> Tuple[int, ...]:
    """K (every step) or K_1,...,K_H (a string "3" / "1,0,2" or a number / sequence) -> H ints."""
    if isinstance(spec, str):
        vals = []
        for p in (p.strip() for p in spec.split(",")):
            try:
                vals.append(float(p))
            except ValueError:
                raise ProblemError(f"budget_per_step= must be K or K_1,...,K_{horizon} (integers >= 0), "
                                   f"got {spec!r}") from None
    else:
        try:
            ndim = np.ndim(spec)
        except ValueError:                                   # ragged nesting
            ndim = -1
        if ndim not in (0, 1):
            raise ProblemError(f"budget_per_step= must be K or K_1,...,K_{horizon} (integers >= 0), got {spec!r}")
        vals = [spec] if ndim == 0 else list(spec)
    if len(vals) == 1:
        vals = vals * horizon
    if len(vals) != horizon:
        raise ProblemError(f"budget_per_step= has {len(vals)} values for a horizon of {horizon} "
                           f"(give one K or exactly {horizon})")
    return tuple(check_budget(v, "budget_per_step=") for v in vals)


def option_elements(info: InfoStructure) -> np.ndarray:
    """(k,) int: elements d_y^i of each option."""
    return np.array([info.obs_dims[o.agent - 1] for o in info.options], dtype=np.int64)


def max_elements(info: InfoStructure) -> int:
    """E: the elements of sharing every observation."""
    return int(sum(info.obs_dims[i - 1] for (i, t) in info.choice_obs))


def frontier_method(info: InfoStructure, method: str, what: str) -> str:
    """The method a frontier or a budget search (``what``: the argument its refusals name)
    runs: ``method``, or ``auto`` resolved (the decomposition where its tables fit and at most
    22 observations are private at once, else the bounded search)."""
    from ...limits import decomposition_estimate, require_decomposition, require_exhaustive
    if method not in FRONTIER_METHODS:
        raise ProblemError(f"method= must be one of {', '.join(FRONTIER_METHODS)}, got {method!r}")
    if method == "decomposition":
        require_decomposition(info)
    if method == "exhaustive":
        require_exhaustive(info, what=f"{what} with method='exhaustive'")
    if method != "auto":
        return method
    return "decomposition" if decomposition_estimate(info).fits and max_slots(info) <= 22 else "bounded"


class Setup(NamedTuple):
    """What every entry starts from.  t0: the call's start (perf_counter); what: the
    argument its messages name ("frontier", "budget=" or "budget_per_step="); method: the
    one chosen; budget: K or None; caps: (K_1..K_H) or None; elements, cost, share_time:
    (k,) per option (elements d_y^i, price alpha_i d_y^i, share time h); max_elements: E."""

    t0: float
    compiled: Compiled
    what: str
    method: str
    budget: Optional[int]
    caps: Optional[Tuple[int, ...]]
    elements: np.ndarray
    cost: np.ndarray
    share_time: np.ndarray
    max_elements: int

    @property
    def info(self) -> InfoStructure:
        return self.compiled.info


def preamble(problem: Problem, method: str, info: Optional[InfoStructure], check: bool, *, budgets: bool = False,
            budget=None, budget_per_step=None) -> Setup:
    """The preamble: conditions (``check``), structure, budgets parsed (``budgets``: a budget
    search), the method chosen (``auto`` resolved; refusals in one line)."""
    t0 = time.perf_counter()
    c = prepared(problem, check=check, info=info)
    info = c.info
    K = None if budget is None else check_budget(budget)
    caps = None if budget_per_step is None else parse_budget_per_step(budget_per_step, info.horizon)
    what = "frontier" if not budgets else "budget=" if caps is None else "budget_per_step="
    method = frontier_method(info, method, what)
    share_time = np.array([o.share_time for o in info.options], dtype=np.int64)
    return Setup(t0=t0, compiled=c, what=what, method=method, budget=K, caps=caps, elements=option_elements(info),
                 cost=np.asarray(info.layout.option_cost), share_time=share_time, max_elements=max_elements(info))


# ----------------------------------------------------------------------------- stage tables


class Tables(NamedTuple):
    """The decomposition's tables of one problem (:func:`..decomposition.stage_tables`: tab,
    const, f) with what the budgeted programs add: weight (slot_weights), m (slots per
    time) and contrib (the tab's contributions as a JAX array, for :func:`recost`)."""

    info: InfoStructure
    tab: object
    const: object
    f: object
    weight: np.ndarray
    m: int
    contrib: object


def stage_tables(c: Compiled, prune: bool) -> Tables:
    """The decomposition's tables of a prepared problem, for the frontier and budgets."""
    tab, const, f = decomposition_stage_tables(c, prune)
    return Tables(info=c.info, tab=tab, const=const, f=f, weight=slot_weights(c.info, tab), m=tab.real.shape[1],
                  contrib=jnp.asarray(tab.contrib))


def recost(T: Tables, bits) -> np.ndarray:
    """Control costs (B,) of bits (B, k), re-costed from the stage tables in chunks of rows."""
    b = np.asarray(bits).reshape(-1, T.info.n_options)
    contrib = T.contrib
    step = max(1, min(len(b), (1 << 25) // max(1, b.shape[1])))       # at most 256 MiB of float64 bits a chunk
    return np.concatenate([np.asarray(costs_from_tables(T.const, T.f, contrib, jnp.asarray(b[a:a + step], jnp.int64)))
                           for a in range(0, len(b), step)]) if len(b) else np.zeros(0)


# ----------------------------------------------------------------------------- enumeration


class Enumeration(NamedTuple):
    """Every schedule: bits (N, k), control (N,) (Theorem 4, second-opinion checked), and the
    exhaustive search's result."""

    bits: np.ndarray
    control: np.ndarray
    search: object


def enumerate_schedules(c: Compiled, prune: bool, what: str) -> Enumeration:
    """Every schedule by the exhaustive search (at most :data:`MAX_BUDGET_EXHAUSTIVE`)."""
    info = c.info
    from ..exhaustive import exhaustive_search
    N = schedule_count(info, prune)
    if N > MAX_BUDGET_EXHAUSTIVE:
        raise ProblemError(f"{what} with method='exhaustive': {N:,} schedules, more than the "
                           f"{MAX_BUDGET_EXHAUSTIVE:,} a budgeted enumeration holds; pass method='decomposition' "
                           "(or 'auto')")
    ex = exhaustive_search(c, keep_all=True, progress=False, prune=prune, check=False)
    bits = np.asarray(index_to_bits(info, np.arange(len(ex.control_costs)), prune=prune)).astype(int)
    second_opinion(c, info, bits, np.asarray(ex.control_costs))
    return Enumeration(bits=bits, control=np.asarray(ex.control_costs), search=ex)
