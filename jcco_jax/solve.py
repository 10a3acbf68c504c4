"""Solving a problem end to end, and the ``jcco-solution/1`` answer of the spec."""

from __future__ import annotations

import json
import os
import tempfile
from typing import Any, Dict, List, NamedTuple, Optional

import numpy as np

from ._numerics import x64
from .errors import ProblemError
from .policy import Policy, optimal_policy, policy_terms
from .problem import Problem
from .schedule import index_to_bits
from .search.exhaustive import SearchResult, exhaustive_search
from .structure import InfoStructure, compile_structure, require_conditions

__all__ = ["Solution", "solve", "solution_json", "solution_report", "write_atomic"]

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
    policy: Policy


METHODS = ("auto", "exhaustive", "decomposition")


def choose_method(info: InfoStructure, method: str = "auto", keep_all: bool = False) -> str:
    """``auto``: the decomposition (exact whenever the paper's conditions hold) unless too
    many observations may be private at one time."""
    from .search.decomposition import MAX_SLOTS
    if method not in METHODS:
        raise ProblemError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if method != "auto":
        return method
    m = max(len(s) for s in info.slots)
    return "exhaustive" if m > MAX_SLOTS else "decomposition"


@x64
def solve(problem: Problem, *, method: str = "auto", prune: bool = False, keep_all: bool = False,
          progress: Optional[bool] = None, chunk_size: Optional[int] = None, policy: bool = True) -> Solution:
    """Check the paper's conditions, find the optimal schedule, and build the optimal policy.

    method: ``exhaustive`` (Theorem 4 on every schedule), ``decomposition`` (the per-time
    dynamic program, docs/decomposition.md) or ``auto``; ``prune``: only schedules that
    share each observation at its own time or never (exact); ``keep_all``: every
    schedule's costs (exhaustive); ``policy=False`` skips the strategy (for huge problems).
    """
    from .search.decomposition import decomposition_search
    require_conditions(problem)
    info = compile_structure(problem)
    method = choose_method(info, method, keep_all)
    if method == "exhaustive":
        search = exhaustive_search(problem, keep_all=keep_all, progress=progress, chunk_size=chunk_size,
                                   info=info, prune=prune, check=False)
    else:
        search = decomposition_search(problem, prune=prune, info=info, check=False)
        if keep_all:  # every schedule's cost by the decomposition (same order as exhaustive)
            from .search.decomposition import decomposition_costs
            all_bits = np.asarray(index_to_bits(info, np.arange(search.evaluated), prune=prune))
            ctrl = decomposition_costs(problem, all_bits, info=info, check=False)
            search = search._replace(control_costs=ctrl, total_costs=ctrl + all_bits @ info.layout.option_cost)
    bits = search.best_bits
    if not policy:
        comm = float(bits @ info.layout.option_cost)
        return Solution(problem=problem, info=info, search=search, bits=bits, control_cost=search.best_control,
                        communication_cost=comm, total_cost=search.best_control + comm, policy=None)
    policy, c0 = optimal_policy(problem, bits, info=info)
    comm = float(bits @ info.layout.option_cost)
    if not np.isfinite(c0) or abs(c0 - search.best_control) > 1e-9 * max(1.0, abs(c0)):
        raise ProblemError("numerical failure: the policy's cost disagrees with the search (check scaling)")
    return Solution(problem=problem, info=info, search=search, bits=bits, control_cost=search.best_control,
                    communication_cost=comm, total_cost=search.best_control + comm, policy=policy)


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
        "method": sol.search.method,
        "schedules_evaluated": int(sol.search.evaluated),
    }
    if all_schedules:
        if sol.search.control_costs is None:
            raise ValueError("solve(keep_all=True) is needed for all_schedules")
        prune = sol.search.method.endswith("(pruned)")
        bits = np.asarray(index_to_bits(info, np.arange(sol.search.evaluated), prune=prune)).astype(int)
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
        "",
        "optimal control strategy (expanded form: CIB mean over common information; observation form):",
    ]
    if sol.policy is None:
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
