"""The exact dynamic programs on the decomposition's stage tables (docs/frontier.md, sections
1 to 3): the frontier c_e for every element count (per component of times, then a min-plus
convolution), the shortest path at prices lambda alpha_i (the envelope's exact oracle), and the
budgeted optimum under total and per-step budgets."""

from __future__ import annotations

import math
from typing import Callable, List, NamedTuple, Tuple

import jax.numpy as jnp
import numpy as np

from ... import certificate as cert
from ...core.budget import (AddableSlots, addable_slots, budget_dp_bytes, budget_segments,
                            budget_shortest_path_segmented, reconstruct_budget_schedules)
from ...core.dp import reconstruct_schedule, shortest_path
from ...errors import ProblemError
from ...structure import InfoStructure
from ..envelope import Line, min_plus_convolve
from .preamble import Setup, Tables, recost
from .result import FrontierPoint

__all__ = ["require_dp_memory", "jnp_add", "components", "ComponentFrontier", "frontier_costs", "exact_points",
           "decomposition_oracle", "end_costs", "budget_levels", "BudgetOptimum", "budget_optimum"]

_DISAGREE = "numerical failure: the frontier's dynamic program and its schedule disagree (check the problem's scaling)"


def require_dp_memory(info: InfoStructure, m: int, E: int, A: int, what: str, m_a: int = 16, copies: int = 1,
                      segments=None, hint: str = "use a smaller budget or pass method='bounded'") -> None:
    """One-line refusal where the budgeted DP's codes and working set pass the memory budget."""
    from ...limits import decomposition_estimate, require_memory
    require_memory(f"{what}: the budgeted dynamic program (H = {info.horizon}, 2^{m} states, {E + 1} budget "
                   f"levels, {A} per-step levels)", copies * budget_dp_bytes(info.horizon, m, E, A, m_a, segments)
                   + decomposition_estimate(info).bytes, hint)


def jnp_add(add: AddableSlots) -> AddableSlots:
    return AddableSlots(*(jnp.asarray(x) for x in add))


# ----------------------------------------------------------------------------- the frontier


def components(tab) -> List[Tuple[int, int]]:
    """Maximal runs of times [a, b) linked by slots that continue (0-based): the frontier of
    the whole is the min-plus convolution of the runs' frontiers (they share no state)."""
    nxt, real = np.asarray(tab.nxt), np.asarray(tab.real)
    H = nxt.shape[0]
    out, a = [], 0
    for h in range(H):
        if not np.any((nxt[h] >= 0) & (real[h] > 0)):
            out.append((a, h + 1))
            a = h + 1
    if a < H:
        out.append((a, H))
    return out


class _Runs(NamedTuple):
    """The components' budgeted DPs: comps [a, b); E_c (elements addable in each); W[j]
    (E_c + 1,) and codes[j] of component j."""

    comps: List[Tuple[int, int]]
    E_c: List[int]
    W: list
    codes: list


def _component_dps(T: Tables, add: AddableSlots) -> _Runs:
    """The budgeted DP at price 0 on each component, vmapped over the components of one shape
    (refused in one line where they do not fit)."""
    import jax
    from ...limits import decomposition_estimate, require_memory
    m = T.m
    comps = components(T.tab)
    E_c = [int(add.weight[a:b].sum()) for a, b in comps]
    groups: dict = {}
    for j, (a, b) in enumerate(comps):
        groups.setdefault((b - a, E_c[j]), []).append(j)
    stack = lambda x, js: np.stack([np.asarray(x)[comps[j][0]:comps[j][1]] for j in js])     # noqa: E731
    # fewer budget levels where less is left to spend (the group's largest remaining budget)
    segs = {key: budget_segments(stack(add.weight, js), key[1]) for key, js in groups.items()}
    need = sum(len(js) * budget_dp_bytes(L, m, Ec, 1, T.info.agents, segs[(L, Ec)]) for (L, Ec), js in groups.items())
    plural = "s" if len(comps) != 1 else ""
    require_memory(f"frontier: the budgeted dynamic program ({len(comps)} component{plural} of times, 2^{m} states, "
                   f"up to {max(E_c) + 1} budget levels)", need + decomposition_estimate(T.info).bytes,
                   "pass method='bounded'")
    W, codes = [None] * len(comps), [None] * len(comps)
    f = jnp.asarray(T.f)
    for (L, Ec), js in groups.items():
        sl = lambda x: jnp.asarray(stack(x, js))                                                 # noqa: E731
        run = jax.vmap(lambda f_, n_, r_, p_, pr_, tw_: budget_shortest_path_segmented(
            f_, n_, r_, AddableSlots(p_, pr_, jnp.zeros_like(p_)), tw_, jnp.zeros(L, jnp.int64), m=m, E=Ec,
            segments=segs[(L, Ec)], A=1))
        W1, code = run(sl(f), sl(T.tab.nxt), sl(T.tab.real), sl(add.pos), sl(add.price), sl(add.weight))
        W1, code = np.asarray(W1), [np.asarray(c) for c in code]
        for q, j in enumerate(js):
            W[j], codes[j] = W1[q], tuple(c[q] for c in code)
    return _Runs(comps=comps, E_c=E_c, W=W, codes=codes)


class ComponentFrontier(NamedTuple):
    """costs (E+1,): c_e for e = 0..E; rebuild(budgets) -> bits (B, k) attaining c_e."""

    costs: np.ndarray
    rebuild: Callable[[np.ndarray], np.ndarray]


def frontier_costs(T: Tables, E: int) -> ComponentFrontier:
    """c_e, e = 0..E, by the budgeted DP on each component and a min-plus convolution over
    the components ("at most" functions stay "at most"), and the schedules attaining them."""
    H, m = T.tab.real.shape
    add = addable_slots(T.tab, T.weight, np.zeros((H, m)))
    zero_w = np.zeros_like(add.weight)
    runs = _component_dps(T, add)
    G, args = min_plus_convolve(runs.W, E)

    def rebuild(budgets):
        e = np.minimum(np.asarray(budgets, np.int64), [len(a) - 1 for a in args][-1] if args else 0)
        bits = np.zeros((len(e), T.info.n_options), dtype=np.int8)      # each component sets its own columns
        for j in range(len(runs.comps) - 1, -1, -1):
            e = np.minimum(e, len(args[j]) - 1)
            x = args[j][e]
            reconstruct_budget_schedules(T.info, T.tab, add._replace(weight=zero_w), runs.codes[j], add.weight,
                                         x, start=runs.comps[j][0], out=bits)
            e = e - x
        return bits

    return ComponentFrontier(costs=T.const + G, rebuild=rebuild)


def exact_points(T: Tables, setup: Setup, keep: np.ndarray, costs: np.ndarray,
                 rebuild: Callable[[np.ndarray], np.ndarray]) -> List[FrontierPoint]:
    """The Pareto points at element counts ``keep``, each schedule re-costed from the stage
    tables and checked against the DP's value (refused where they disagree)."""
    el = setup.elements
    allbits = rebuild(keep)
    ctrl = recost(T, allbits)
    points = []
    for j, e in enumerate(keep):
        if not cert.agree(ctrl[j], costs[e]) or int(allbits[j] @ el) > e:
            raise ProblemError(_DISAGREE)
        points.append(FrontierPoint(elements=int(allbits[j] @ el), control_cost=float(ctrl[j]), bits=allbits[j],
                                    lower=float(ctrl[j]), proven_optimal=True))
    return points


# ----------------------------------------------------------------------------- J*(lambda)


def decomposition_oracle(T: Tables, option_cost) -> Tuple[Callable[[float], Line], Callable[[], Line]]:
    """The envelope's exact oracle: the shortest path at prices lambda alpha_i; and the right
    end, the least control over the schedules of no communication cost (price inf on every
    priced option)."""
    nxt, real, price0 = jnp.asarray(T.tab.nxt), jnp.asarray(T.tab.real), jnp.asarray(T.tab.price)

    def checked(minimum: float, value: float) -> float:
        """The DP's minimum is the bound; its schedule must re-cost to it (else refused)."""
        if not cert.agree(value, minimum, 0.1 * cert.GAP_RTOL):
            raise ProblemError("numerical failure: the frontier's shortest path and its schedule disagree "
                               "(check the problem's scaling)")
        return minimum

    def oracle(lam: float) -> Line:
        rest, best, _ = shortest_path(T.f, price0 * lam, nxt, real, T.m)
        bits = reconstruct_schedule(T.info, T.tab, np.asarray(best))
        c = float(recost(T, bits)[0])
        q = float(bits @ option_cost)
        return Line(c, q, bits, checked(float(T.const + rest), c + lam * q), lam)

    def right() -> Line:
        p = np.where(np.asarray(T.tab.price) > 0, np.inf, T.tab.price)
        rest, best, _ = shortest_path(T.f, jnp.asarray(p), nxt, real, T.m)
        bits = reconstruct_schedule(T.info, T.tab, np.asarray(best))
        c = float(recost(T, bits)[0])
        return Line(c, float(bits @ option_cost), bits, checked(float(T.const + rest), c), math.inf)

    return oracle, right


def end_costs(T: Tables) -> Tuple[float, float]:
    """(control of no sharing, control of sharing every observation at once) from the tables."""
    H = T.info.horizon
    full = np.array([(1 << len(T.info.slots[h])) - 1 for h in range(1, H + 1)])
    return (float(T.const + jnp.sum(T.f[:, 0])), float(T.const + jnp.sum(T.f[jnp.arange(H), jnp.asarray(full)])))


# ----------------------------------------------------------------------------- budgets


def budget_levels(K: int, E_total: int) -> int:
    """The DP's static budget size for a budget K: every level up to E_total where that is
    small (one compilation serves every K), else K rounded up to a power of two."""
    K = min(K, E_total)
    if E_total <= 256:
        return E_total
    return min(E_total, 1 << max(0, (K - 1).bit_length())) if K > 0 else 0


class BudgetOptimum(NamedTuple):
    """The budgeted DP's answer: bits (k,) of an optimal schedule and its total cost (the
    DP's value, const included)."""

    bits: np.ndarray
    total: float


def budget_optimum(T: Tables, setup: Setup) -> BudgetOptimum:
    """The least total cost within the budgets of ``setup`` by the budgeted DP: the total
    budget as a resource; per-step caps as a second, per-time resource (unpruned tables)."""
    info, K, caps, H = setup.info, setup.budget, setup.caps, setup.info.horizon
    m = T.m
    E = 0 if K is None else budget_levels(K, setup.max_elements)
    add = addable_slots(T.tab, T.weight)
    tw = add.weight if K is not None else np.zeros_like(add.weight)
    if caps is None:
        A, cap, sw = 1, np.zeros(H, np.int64), np.zeros_like(add.weight)
    else:
        sw = add.weight
        step_max = add.weight.sum(axis=1)
        cap = np.minimum(np.asarray(caps, np.int64), step_max)
        A = int(step_max.max()) + 1                  # static per structure: one compilation for every cap
    seg = budget_segments(tw, E)
    require_dp_memory(info, m, E, A, f"{setup.what} with method='decomposition'", m_a=add.pos.shape[1], segments=seg)
    W1, code = budget_shortest_path_segmented(T.f, jnp.asarray(T.tab.nxt), jnp.asarray(T.tab.real),
                                                  jnp_add(add._replace(weight=sw)), jnp.asarray(tw),
                                                  jnp.asarray(cap), m=m, E=E, segments=seg, A=A)
    start = 0 if K is None else min(K, E)
    bits = reconstruct_budget_schedules(info, T.tab, add, code, tw, np.array([start]))[0]
    return BudgetOptimum(bits=bits, total=float(T.const + W1[start]))
