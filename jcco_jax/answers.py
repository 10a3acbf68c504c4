"""Answers: every JSON answer, text report and file write of the project, in one place.

The computing modules (core, engines) return NamedTuples of arrays and never import this
module; the CLI, the experiment and the figures do.  Formats: ``jcco-solution/1`` (the spec,
docs/format.md), ``jcco-stationary/1`` (docs/stationary.md), ``jcco-relax/1``.
"""

from __future__ import annotations

import json
import os
import tempfile
from typing import Any, Dict, List, Optional

import numpy as np

from .limits import fmt_bytes
from .policy import PolicyRecursion, dense_policy_bytes, policy_terms
from .problem import Problem
from .schedule import full_sharing_bits, index_to_bits
from .search.result import SearchResult
from .solve import Solution
from .closed_loop import ClosedLoopResult
from .relaxation import RelaxResult
from .stationary.solve import Averages, StationaryResult
from .structure import InfoStructure, compile_structure

__all__ = ["SOLUTION_FORMAT", "STATIONARY_FORMAT", "RELAX_FORMAT", "bound_json", "solution_json", "solution_report",
           "stationary_json", "stationary_report", "relax_json", "relax_report", "closed_loop_json",
           "policy_recursion_json", "full_sharing_total", "write_atomic", "dumps"]

SOLUTION_FORMAT = "jcco-solution/1"
STATIONARY_FORMAT = "jcco-stationary/1"
RELAX_FORMAT = "jcco-relax/1"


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


def stationary_json(r: StationaryResult) -> Dict[str, Any]:
    """The ``jcco-stationary/1`` answer (every key in docs/stationary.md)."""
    def avg(a: Averages):
        return {"total_cost": a.total_cost, "control_cost": a.control_cost, "communication_cost": a.communication_cost}

    return {
        "format": STATIONARY_FORMAT, "name": r.name, "problem_period": r.problem_period,
        "total_cost": r.total_cost, "control_cost": r.control_cost, "communication_cost": r.communication_cost,
        "period": r.period, "schedule": [list(s) for s in r.schedule],
        "no_sharing": avg(r.no_sharing), "full_sharing": avg(r.full_sharing),
        "method": r.method, "window_states": r.window_states,
        "controller": list(r.controller),
    }


def _mat_text(M, indent):
    M = np.asarray(M)
    if M.size == 0:
        return "[]"
    rows = ["[" + " ".join(f"{x: .4g}" for x in row) + "]" for row in M]
    return ("\n" + " " * indent).join(rows)


def stationary_report(r: StationaryResult) -> str:
    """The readable report: costs, the schedule as an agent x phase table, the controller."""
    pr = r.model.problem
    base = pr.baseline_dict
    bl = base.get("structure", "release table") + (f", delay {base['delay']}" if "delay" in base else "")
    lines = [f"jcco stationary: {r.name or '(unnamed problem)'}",
             f"  problem period {r.problem_period}, {pr.agents} agents, baseline {bl}",
             "",
             f"optimal average cost per stage  {r.total_cost:.6f}  = control {r.control_cost:.6f}"
             f" + communication {r.communication_cost:.6f}",
             f"  no sharing                    {r.no_sharing.total_cost:.6f}",
             f"  full sharing                  {r.full_sharing.total_cost:.6f}  = control "
             f"{r.full_sharing.control_cost:.6f} + communication {r.full_sharing.communication_cost:.6f}",
             "",
             f"optimal schedule, period {r.period} (x: shares its current observation, .: keeps it, "
             f"-: common at once by the baseline)"]
    p = r.model.period
    head = "  phase   " + " ".join(f"{j + 1:>3}" for j in range(r.period))
    lines.append(head)
    for i in range(1, pr.agents + 1):
        cells = []
        for j in range(r.period):
            if r.model.delay[i - 1, j % p] == 0:
                cells.append("  -")
            else:
                cells.append("  x" if i in r.schedule[j] else "  .")
        lines.append(f"  agent {i:<2}" + " ".join(cells))
    lines += ["", "stationary controller, per phase: U_h = common_gain x_hat_h + sum_i private_gain_i "
                  "(agent i's private innovations)"]
    for c in r.controller:
        lines.append(f"  phase {c['phase']}: common_gain = {_mat_text(c['common_gain'], 24)}")
        for pg in c["private_gains"]:
            lines.append(f"    agent {pg['agent']} on {', '.join(pg['innovations'])}: {_mat_text(pg['gain'], 8)}")
        fl = c["filter"]
        lines.append(f"    CIB filter gain: {len(fl['state'])} x {len(fl['measured'])} "
                     f"(Z_h+1 = {', '.join(fl['state'])}; measured {', '.join(fl['measured']) or 'nothing'})")
    lines += ["", f"method: {r.method}; {r.iterations} policy iterations; {r.seconds:.2f} s"]
    return "\n".join(lines)


def relax_json(info: InfoStructure, r: RelaxResult, exact=None) -> dict:
    """The ``jcco relax --json`` answer; ``exact`` (a SearchResult) adds the comparison."""
    out = {
        "format": RELAX_FORMAT,
        "sharing_options": [o.as_dict() for o in info.options],
        "weights": [float(x) for x in r.weights],
        "relaxed_total_cost": r.relaxed_total,
        "rounded": {"bits": [int(b) for b in r.rounded_bits], "total_cost": r.rounded_total},
        "improved": {"bits": [int(b) for b in r.improved_bits], "total_cost": r.improved_total},
        "steps": r.steps,
        "restarts": r.restarts,
        "engine": r.engine,
        "local_search": {"rounds": r.rounds, "exact_evaluations": r.evaluations},
        "seconds": r.seconds,
    }
    if exact is not None:
        out["exact_optimum"] = {"bits": [int(b) for b in exact.best_bits], "total_cost": exact.best_total,
                                "method": exact.method}
        out["relative_gap"] = (r.improved_total - exact.best_total) / abs(exact.best_total)
    return out


def relax_report(problem: Problem, info: InfoStructure, r: RelaxResult, exact=None) -> str:
    """A readable report of a relaxation search."""
    bits = lambda b: "".join(str(int(x)) for x in b) or "(none)"  # noqa: E731
    lines = [
        f"problem: {problem.name or '(unnamed)'}",
        f"  sharing options k={info.n_options}; {r.restarts} restarts x {r.steps} steps ({r.engine} engine), "
        f"{r.seconds:.2f} s",
        "",
        f"relaxed optimum J(w) + alpha w   {r.relaxed_total:14.6f}",
        f"rounded schedule                 {r.rounded_total:14.6f}   bits {bits(r.rounded_bits)}",
        f"after local search               {r.improved_total:14.6f}   bits {bits(r.improved_bits)}"
        f"   ({r.rounds} rounds, {r.evaluations} exact costings)",
    ]
    if exact is not None:
        gap = (r.improved_total - exact.best_total) / abs(exact.best_total)
        lines.append(f"exact optimum ({exact.method:<13})  {exact.best_total:14.6f}   bits {bits(exact.best_bits)}")
        lines.append(f"relative gap                     {gap:14.3e}")
    shares = [o for b, o in zip(r.improved_bits, info.options) if b]
    lines += ["", "schedule found:"]
    lines += [f"  share Y_{{{o.agent},{o.label_time}}} at time {o.share_time}" for o in shares] or \
        ["  no additional sharing"]
    return "\n".join(lines)


def closed_loop_json(info: InfoStructure, r: ClosedLoopResult, max_entries: int = 512) -> dict:
    """The ``closed_loop`` object of ``jcco solve --closed-loop``."""
    entries = sorted(r.rule.items(), key=lambda kv: (kv[0][0], len(kv[0][1]), kv[0][1]))
    return {
        "total_cost": r.total_cost,
        "open_loop_total_cost": r.open_loop_total,
        "depends_on_common_information": r.depends_on_common_information,
        "quadratic_part_max_relative_deviation": r.quadratic_deviation,
        "method": r.method,
        "message_histories": r.histories,
        "rule": [{"time": h, "history": [info.options[o].as_dict() for o in hist],
                  "share": [info.options[o].as_dict() for o in m]}
                 for (h, hist), m in entries[:max_entries]],
        "rule_truncated": len(entries) > max_entries,
    }


def _mat(M) -> list:
    return np.asarray(M, np.float64).tolist()


def policy_recursion_json(problem: Problem, bits, rec: PolicyRecursion,
                          info: Optional[InfoStructure] = None) -> Dict:
    """A JSON-able form of the recursion: the estimate's components and, per time, the
    filter's gains and each agent's control gains (matrices trimmed to the real sizes).

    ``{"estimate_definition", "control_cost", "times": [{"time", "estimate": [components of
    Z_h], "filter": {"previous_estimate", "previous_controls", "observations",
    "previous_slots"}, "controls": [{"agent", "common_gain", "private": [{"variable": "Y",
    "agent", "time", "gain"}]}]}]}``; ``private`` lists the agent's own observations that
    are still private at h under the schedule, with the gain on Y - E[Y | C_h].
    """
    info = info or compile_structure(problem)
    H, dx, n = info.horizon, info.state_dim, info.agents
    dys = info.obs_dims
    cu = np.concatenate([[0], np.cumsum(info.control_dims)]).astype(int)
    ct = info.common_time(np.asarray(bits))
    rec = PolicyRecursion(*(np.asarray(a) for a in rec))

    def comps(h):
        out = [{"variable": "X", "dim": dx}]
        out += [{"variable": "Y", "agent": i, "time": t, "dim": dys[i - 1]} for (i, t) in info.slots[h]]
        return out

    size = [dx + sum(dys[i - 1] for (i, t) in info.slots[h]) for h in range(H + 1)]
    times = []
    for h in range(1, H + 1):
        nz, nz0 = size[h], size[h - 1]
        controls = []
        for i in range(1, n + 1):
            rows = slice(cu[i - 1], cu[i])
            private, off = [], 0
            for (j, t) in info.slots[h]:
                d = dys[j - 1]
                c = ct[(j, t)]
                if j == i and (c is None or c > h):
                    private.append({"variable": "Y", "agent": j, "time": t,
                                    "gain": _mat(rec.private_gain[h - 1, rows, off:off + d])})
                off += d
            controls.append({"agent": i, "common_gain": _mat(rec.common_gain[h - 1, rows, :nz]), "private": private})
        times.append({
            "time": h,
            "estimate": comps(h),
            "filter": {"previous_estimate": _mat(rec.estimate_prev[h - 1, :nz, :nz0]),
                       "previous_controls": _mat(rec.control_prev[h - 1, :nz]),
                       "observations": _mat(rec.observation[h - 1, :nz]),
                       "previous_slots": _mat(rec.slot_prev[h - 1, :nz, :nz0 - dx])},
            "controls": controls,
        })
    return {
        "estimate_definition": "Theta_h = E[Z_h | common information at h], Z_h = [X_h; estimate components]; "
                               "Theta_h = previous_estimate Theta_{h-1} + previous_controls U_{h-1} "
                               "+ observations Y_h + previous_slots s_{h-1} (Theta_0 = 0, U_0 = 0); "
                               "U_{i,h} = common_gain Theta_h + sum over private of gain (Y - E[Y | C_h])",
        "control_cost": float(rec.control_cost),
        "times": times,
    }
