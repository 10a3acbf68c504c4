"""What every phase of a bounded search starts from: the stage oracle, the variables in
branching order, the components, the two reference costs and the prune tolerance."""

from __future__ import annotations

import math
from typing import List, NamedTuple, Optional, Sequence

import numpy as np

from ... import certificate as cert
from ...core.team import max_slots
from ...prepared import prepared
from ...structure import InfoStructure
from ..lowrank import exact
from ..stage import DeadlineReached, StageData, StageOracle, stage_data
from .component import Component
from .settings import LATENT_MIN_WORK, PERSPECTIVE_MAX_WORK, PERSPECTIVE_MIN_VARIABLES
from .variables import Variable, components, variables

__all__ = ["Setup", "setup", "tolerance", "perspective_oracle", "stage_perspective_oracle", "structured_data",
           "branching_order"]


class Setup(NamedTuple):
    """const: the schedule-independent part of every total; oracle: the stage oracle
    (f_h at a slot mask); variables: the own-time options; full_h: per stage, the mask of
    every slot shared; comps: the components, each in branching order; gain: per variable,
    its single-share gain f_h(none) - f_h(it alone) at its own time (-inf where it was not
    computed in time); no_share, full_share: the totals of sharing nothing and of every
    observation at its own time, without communication cost; tol: the prune tolerance;
    data: the oracle's stage data; structured: the perspective data with the stages'
    structured form (:func:`structured_data`), or None."""

    const: float
    oracle: StageOracle
    variables: List[Variable]
    full_h: List[int]
    comps: List[Component]
    gain: List[float]
    no_share: float
    full_share: float
    tol: float
    data: StageData
    structured: Optional[object] = None


def branching_order(s_variables: Sequence[Variable], gain: Sequence[float], vids) -> List[int]:
    """Variables (indices) in branching order: by own time, largest single-share gain first,
    then by option."""
    return sorted(vids, key=lambda j: (s_variables[j].stages[0], -gain[j], s_variables[j].option))


def _gains(oracle: StageOracle, vs: List[Variable], deadline) -> List[float]:
    """Each variable's single-share gain at its own time, computed until ``deadline``."""
    singles = [(v.stages[0], 1 << v.bits[0]) for v in vs]
    try:
        oracle.ensure(sorted(set(singles)), deadline)
    except DeadlineReached:
        pass
    return [oracle.get(h, 0) - oracle.get(h, m) if oracle.known([(h, m)]) else -math.inf for h, m in singles]


def setup(problem, info: Optional[InfoStructure] = None, deadline: Optional[float] = None) -> Setup:
    """The stage oracle, variables and components (in branching order) of a problem (or a
    :class:`~jcco_jax.prepared.Compiled`).  The single-share gains that order the branching
    are computed until ``deadline``; variables left without one come last, in option order."""
    c = prepared(problem, check=False, info=info)
    info, H = c.info, c.info.horizon
    const, data = stage_data(c)
    structured = structured_data(data, info, c.problem)
    oracle = StageOracle(data, max_slots(info), program=_structured_values(structured))
    vs = variables(info, c.problem.alpha)
    full_h = [(1 << len(info.slots[h + 1])) - 1 for h in range(H)]
    # root values (always: the bound needs them), then single-share gains (the branching order)
    roots = [(h, 0) for h in range(H)] + [(h, full_h[h]) for h in range(H)]
    oracle.ensure(roots)
    if oracle.program is not None and not exact(structured.lowrank, [oracle.get(h, 0) for h in range(H)],
                                                const + sum(oracle.get(h, full_h[h]) for h in range(H))):
        oracle.set_program(None)               # the structured costs only bound the true ones here
        oracle.ensure(roots)
    gain = _gains(oracle, vs, deadline)
    no_share = const + sum(oracle.get(h, 0) for h in range(H))
    full_share = const + sum(oracle.get(h, full_h[h]) for h in range(H))
    comps = []
    for part in components(H, vs):
        loc = {h: s for s, h in enumerate(part.stages)}
        vids = branching_order(vs, gain, part.variables)
        comps.append(Component(part.stages, [[(loc[h], 1 << b) for h, b in zip(vs[j].stages, vs[j].bits)]
                                             for j in vids], [vs[j].price for j in vids], vids))
    tol = tolerance(no_share, full_share, len(comps) + 2 * H + 1)
    return Setup(const, oracle, vs, full_h, comps, gain, no_share, full_share, tol, data, structured)


def tolerance(no_share: float, full_share: float, terms: int) -> float:
    """The prune tolerance: PRUNE_RTOL of the no-sharing cost (the problem's scale), and
    small enough that ``terms`` of them (one per component and per dual stage, each pruned
    within it) stay inside half the certificate's gap at any total (every total is at least
    the full-sharing control cost), so that a search that closes is proven by the rule."""
    return min(cert.prune_tolerance(no_share), 0.5 * cert.GAP_RTOL * cert.magnitude(full_share) / terms)


def _dense_work(data: StageData) -> float:
    du, n = data.Lam.shape[-1], data.Sigma.shape[-1]
    return float(du) * n * (du + n)


def _structured_work(data: StageData, info: InfoStructure) -> float:
    from ..lowrank import iteration_work
    return iteration_work(data.Lam.shape[-1], data.Sigma.shape[-1], data.K.shape[-1], max(info.control_dims, default=1))


def _latent_work(data: StageData, info: InfoStructure) -> float:
    from ..lowrank import latent_work
    return latent_work(data.Lam.shape[-1], data.Sigma.shape[-1], data.K.shape[-1], max(info.control_dims, default=1))


def structured_data(data: StageData, info: InfoStructure, problem):
    """The perspective data with the stages' structured form (:mod:`..lowrank`) where every
    stage has it, its operators do less than the dense work, and it is as strong as the
    dense form (every margin <= BOUND_MARGIN) or the dense form is too costly to run
    (PERSPECTIVE_MAX_WORK); else None."""
    from ..lowrank import BOUND_MARGIN, lowrank_data
    from ..perspective import perspective_data
    dense = _dense_work(data)
    if problem is None or not _structured_work(data, info) < dense:
        return None
    lr = lowrank_data(data.Sigma, data.Lam, data.fr, data.fc, data.fon, problem.params.Q2, problem.params.B,
                      info.control_dims)
    if lr is None or (float(np.max(np.asarray(lr.margin))) > BOUND_MARGIN and dense <= PERSPECTIVE_MAX_WORK):
        return None
    return perspective_data(data, lr)


def _structured_values(structured):
    """The stage oracle's program from the structured data (None without them: the dense
    program).  :func:`setup` keeps it only where its costs are the true ones to a tenth of
    the certificate's tolerance (:func:`..lowrank.exact`, judged on the root values)."""
    from ..perspective import structured_values_jit
    if structured is None:
        return None
    return lambda h, masks: structured_values_jit(structured, h, masks)


def perspective_oracle(data: StageData, info: InfoStructure, comps: List[Component], perspective: Optional[bool],
                       structured=None):
    """The perspective bounds' oracle (None: monotonicity only); ``perspective`` None means
    on where some component of one stage has more than :data:`PERSPECTIVE_MIN_VARIABLES`
    variables and one iteration's work is at most :data:`PERSPECTIVE_MAX_WORK`.  With the
    structured form, the latent dual (an evaluation O(n): on at every size) where the primal
    structured kernel's iteration passes :data:`LATENT_MIN_WORK`, else the primal kernel.
    ``structured``: :func:`structured_data`'s (the structured operators), or None (dense)."""
    return _oracle(data, info, [c.K for c in comps if len(c.stages) == 1], perspective, structured)


def stage_perspective_oracle(s: Setup, info: InfoStructure, perspective: Optional[bool], main=None):
    """The perspective oracle of the one-stage searches where windows overlap (the own-time
    relaxation's, the window dual's and the dual tree's; docs/bounded.md, "The perspective
    bound in the one-stage searches"), or None where no window overlaps: ``perspective`` None
    means on where some stage has more than :data:`PERSPECTIVE_MIN_VARIABLES` own-time
    observations (the relaxation's variables) and one iteration's work is at most
    :data:`PERSPECTIVE_MAX_WORK`; ``main``, the main tree's oracle, is shared where there is
    one (one memo)."""
    if perspective is False or not any(len(v.stages) > 1 for v in s.variables):
        return None
    if main is not None:
        return main
    own = np.bincount([v.stages[0] for v in s.variables], minlength=len(s.full_h))
    return _oracle(s.data, info, [int(k) for k in own], perspective, s.structured)


def _oracle(data: StageData, info: InfoStructure, sizes: List[int], perspective: Optional[bool], structured):
    """:func:`perspective_oracle` given the one-stage searches' variable counts ``sizes``."""
    from ..perspective import PerspectiveOracle, perspective_data
    if perspective is False:
        return None
    # the latent dual where the primal structured kernel's iteration passes LATENT_MIN_WORK
    # (about 170 agents at d_x = 3); below, the primal kernel, which measured faster there
    latent = structured is not None and _structured_work(data, info) > LATENT_MIN_WORK
    work = _dense_work(data) if structured is None else (_latent_work(data, info) if latent
                                                         else _structured_work(data, info))
    if perspective is None:
        perspective = work <= PERSPECTIVE_MAX_WORK and any(k > PERSPECTIVE_MIN_VARIABLES for k in sizes)
    if not perspective:
        return None
    return PerspectiveOracle(perspective_data(data) if structured is None else structured, max_slots(info), latent=latent)
