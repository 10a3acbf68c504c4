"""Solving a problem end to end, and the ``jcco-solution/1`` answer of the spec."""

from __future__ import annotations

import json
import os
import tempfile
from typing import Any, Dict, List, NamedTuple, Optional

import numpy as np

from ._numerics import x64
from .errors import ProblemError
from .limits import fmt_bytes
from .policy import (Policy, PolicyRecursion, dense_policy_bytes, dense_policy_fits, optimal_policy, policy_recursion,
                     policy_recursion_json, policy_terms)
from .problem import Problem
from .schedule import full_sharing_bits, index_to_bits, schedule_costs, schedule_count
from .search.exhaustive import SearchResult, exhaustive_search
from .structure import InfoStructure, compile_structure, require_conditions

__all__ = ["Solution", "solve", "solution_json", "solution_report", "bound_json", "write_atomic", "METHODS"]

SOLUTION_FORMAT = "jcco-solution/1"


class Solution(NamedTuple):
    """The optimal open-loop schedule of a problem with its optimal control strategy."""

    problem: Problem
    info: InfoStructure
    search: SearchResult
    bits: np.ndarray
    control_cost: float
    communication_cost: float
    total_cost: float
    policy: Optional[Policy]
    recursion: Optional[PolicyRecursion] = None


METHODS = ("auto", "exhaustive", "decomposition", "bounded")


def choose_method(info: InfoStructure, method: str = "auto") -> str:
    """``auto``: the decomposition (exact whenever the paper's conditions hold) where its
    tables fit this machine's memory and its estimated time is short, else the bounded
    search (exact where it proves optimality, else a certified gap).  An explicit method
    that cannot finish is refused in one line (:mod:`jcco_jax.limits`)."""
    from .limits import decomposition_estimate, require_decomposition, require_exhaustive
    if method not in METHODS:
        raise ProblemError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if method == "exhaustive":
        require_exhaustive(info)
    elif method == "decomposition":
        require_decomposition(info)
    if method != "auto":
        return method
    est = decomposition_estimate(info)
    return "decomposition" if est.fits and est.seconds <= AUTO_DECOMPOSITION_SECONDS else "bounded"


#: ``auto`` prefers the bounded search where the decomposition's estimated time is longer.
AUTO_DECOMPOSITION_SECONDS = 30.0


@x64
def solve(problem: Problem, *, method: str = "auto", prune: bool = False, keep_all: bool = False,
          progress: Optional[bool] = None, chunk_size: Optional[int] = None, policy: bool = True,
          time_limit: Optional[float] = None, gap: float = 0.0, recursion: bool = False) -> Solution:
    """Check the paper's conditions, find the optimal schedule, and build the optimal policy.

    method: ``exhaustive`` (Theorem 4 on every schedule), ``decomposition`` (the per-time
    dynamic program, docs/decomposition.md), ``bounded`` (branch and bound with a certified
    lower bound, docs/bounded.md) or ``auto``; ``prune``: only schedules that share each
    observation at its own time or never (exact); ``keep_all``: every schedule's costs;
    ``policy=False`` skips the strategy (for huge problems); ``time_limit`` (seconds; the
    bounded search only, default :data:`~jcco_jax.search.bounded.DEFAULT_TIME_LIMIT`) and
    ``gap`` (relative) stop a bounded search early with its certified bound.  The policy
    is given in the spec's dense form where its tables fit half the memory budget
    (:func:`~jcco_jax.policy.dense_policy_fits`), and in recursive form
    (:func:`~jcco_jax.policy.policy_recursion`, O(H) memory) where they do not or with
    ``recursion``; either form's cost is checked against the search's.
    """
    from .search.bounded import DEFAULT_TIME_LIMIT, bounded_search
    from .limits import require_structure_fits
    from .search.decomposition import decomposition_costs, decomposition_search
    require_structure_fits(problem)
    require_conditions(problem)
    info = compile_structure(problem)
    method = choose_method(info, method)
    if keep_all:
        from .limits import require_exhaustive
        require_exhaustive(info, prune=prune, what="--all-schedules")
    if method == "exhaustive":
        search = exhaustive_search(problem, keep_all=keep_all, progress=progress, chunk_size=chunk_size,
                                   info=info, prune=prune, check=False)
    elif method == "bounded":
        search, _ = bounded_search(problem, info=info, check=False, progress=progress, gap=gap,
                                   time_limit=DEFAULT_TIME_LIMIT if time_limit is None else time_limit)
    else:
        search = decomposition_search(problem, prune=prune, info=info, check=False)
    if keep_all and search.control_costs is None:  # every schedule's cost by the decomposition (exhaustive order)
        all_bits = np.asarray(index_to_bits(info, np.arange(schedule_count(info, prune)), prune=prune))
        ctrl = decomposition_costs(problem, all_bits, info=info, check=False)
        search = search._replace(control_costs=ctrl, total_costs=ctrl + all_bits @ info.layout.option_cost)
    if search.full_sharing_control is None:
        full = float(schedule_costs(problem, full_sharing_bits(info)[None])[0])
        search = search._replace(full_sharing_control=full)
    bits = search.best_bits
    comm = float(bits @ info.layout.option_cost)
    if not policy:
        return Solution(problem=problem, info=info, search=search, bits=bits, control_cost=search.best_control,
                        communication_cost=comm, total_cost=search.best_control + comm, policy=None)
    dense, rec, costs = None, None, []
    if dense_policy_fits(info, bits):
        dense, c0 = optimal_policy(problem, bits, info=info)
        costs.append(c0)
    if recursion or dense is None:
        rec = policy_recursion(problem, bits, info=info)
        costs.append(float(rec.control_cost))
    for c0 in costs:
        if not np.isfinite(c0) or abs(c0 - search.best_control) > 1e-9 * max(1.0, abs(c0)):
            raise ProblemError("numerical failure: the policy's cost disagrees with the search (check scaling)")
    return Solution(problem=problem, info=info, search=search, bits=bits, control_cost=search.best_control,
                    communication_cost=comm, total_cost=search.best_control + comm, policy=dense, recursion=rec)


def full_sharing_total(sol: Solution) -> float:
    """Total cost of sharing every observation at its own time (control + its price)."""
    return sol.search.full_sharing_control + float(full_sharing_bits(sol.info) @ sol.info.layout.option_cost)


def bound_json(search: SearchResult, total: Optional[float] = None) -> Dict[str, Any]:
    """``{"lower", "gap", "proven_optimal"}`` of a search; ``total``: the cost of the schedule
    the bound is reported for (default: the search's own best)."""
    total = search.best_total if total is None else float(total)
    lower = search.best_total if search.lower_bound is None else search.lower_bound
    lower = min(lower, total)
    proven = bool(search.proven_optimal and total <= search.best_total + 1e-12 * max(1.0, abs(total)))
    if proven:
        lower = total
    return {"lower": lower, "gap": (total - lower) / abs(total) if total else 0.0, "proven_optimal": proven}


def solution_json(sol: Solution, all_schedules: bool = False) -> Dict[str, Any]:
    """The spec's ``jcco solve --json`` answer."""
    info = sol.info
    out = {
        "format": SOLUTION_FORMAT,
        "sharing_options": [o.as_dict() for o in info.options],
        "optimal": {
            "bits": [int(b) for b in sol.bits],
            "shares": [o.as_dict() for b, o in zip(sol.bits, info.options) if b],
            "total_cost": sol.total_cost,
            "control_cost": sol.control_cost,
            "communication_cost": sol.communication_cost,
            "policy": None if sol.policy is None else policy_terms(sol.problem, sol.bits, sol.policy, info),
        },
        "no_sharing": {"total_cost": sol.search.no_sharing_control,
                       "control_cost": sol.search.no_sharing_control},
        "full_sharing": {"total_cost": full_sharing_total(sol), "control_cost": sol.search.full_sharing_control},
        "bound": bound_json(sol.search),
        "method": sol.search.method,
        "schedules_evaluated": int(sol.search.evaluated),
    }
    if sol.recursion is not None:
        out["policy_recursion"] = policy_recursion_json(sol.problem, sol.bits, sol.recursion, info)
    if all_schedules:
        if sol.search.control_costs is None:
            raise ValueError("solve(keep_all=True) is needed for all_schedules")
        prune = sol.search.method.endswith("(pruned)")
        bits = np.asarray(index_to_bits(info, np.arange(len(sol.search.control_costs)), prune=prune)).astype(int)
        out["schedules"] = [
            {"bits": b.tolist(), "control_cost": float(c), "total_cost": float(t)}
            for b, c, t in zip(bits, sol.search.control_costs, sol.search.total_costs)
        ]
    return out


def _fmt_gain(g: List[List[float]]) -> str:
    if len(g) == 1 and len(g[0]) == 1:
        return f"{g[0][0]:+.3f}"
    return "[" + "; ".join(" ".join(f"{x:+.3f}" for x in row) for row in g) + "]"


def _fmt_terms(terms) -> str:
    parts = [f"{_fmt_gain(t['gain'])} {t['variable']}_{{{t['agent']},{t['time']}}}" for t in terms]
    return " ".join(parts) if parts else "0"


def solution_report(sol: Solution) -> str:
    """A readable report: problem, schedule, costs and the policy table."""
    p, info = sol.problem, sol.info
    base = p.baseline_dict
    bname = base.get("structure", "release table")
    if "delay" in base:
        bname += f" (delay {base['delay']})"
    lines = [
        f"problem: {p.name or '(unnamed)'}",
        f"  agents n={p.agents}, horizon H={p.horizon}, d_x={p.state_dim}, d_y={list(p.obs_dims)}, "
        f"d_u={list(p.control_dims)}; baseline: {bname}",
        f"  sharing options k={info.n_options}; schedules evaluated: {sol.search.evaluated:,} "
        f"({sol.search.method}, {sol.search.seconds:.2f} s)",
        "",
        "optimal schedule:",
    ]
    shares = [o for b, o in zip(sol.bits, info.options) if b]
    bound = bound_json(sol.search)
    full_total = full_sharing_total(sol)
    if shares:
        lines += [f"  share Y_{{{o.agent},{o.label_time}}} at time {o.share_time}" for o in shares]
    else:
        lines.append("  no additional sharing")
    lines += [
        f"  bits: {''.join(str(int(b)) for b in sol.bits) or '(none)'}",
        "",
        "costs:",
        f"  control cost c~_0     {sol.control_cost:14.6f}",
        f"  communication cost    {sol.communication_cost:14.6f}",
        f"  total cost J          {sol.total_cost:14.6f}",
        f"  no sharing: total     {sol.search.no_sharing_control:14.6f}",
        f"  full sharing: total   {full_total:14.6f}   (control {sol.search.full_sharing_control:.6f}: "
        "every observation shared at once)",
        f"  lower bound           {bound['lower']:14.6f}   "
        + ("(proven optimal)" if bound["proven_optimal"] else f"(NOT proven optimal: certified gap {bound['gap']:.3%})"),
        "",
        "optimal control strategy (expanded form: CIB mean over common information; observation form):",
    ]
    if sol.policy is None:
        if sol.recursion is not None:
            lines.append(f"  (the dense tables would need about {fmt_bytes(dense_policy_bytes(info, sol.bits))}; "
                         "the recursive form is in the --json answer, policy_recursion)")
        else:
            lines.append("  (not computed)")
        return "\n".join(lines)
    for e in policy_terms(p, sol.bits, sol.policy, info):
        head = f"U_{{{e['agent']},{e['time']}}}"
        lines.append(f"  {head} = {_fmt_terms(e['expanded_form'])}")
        lines.append(f"  {'':{len(head)}} = {_fmt_terms(e['observation_form'])}   (observation form)")
    return "\n".join(lines)


def write_atomic(path: str, data) -> None:
    """Write ``data`` (str or bytes) to ``path`` whole or not at all (temporary file + rename)."""
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".jcco-", dir=d)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def dumps(obj) -> str:
    return json.dumps(obj, indent=1, allow_nan=False) + "\n"
