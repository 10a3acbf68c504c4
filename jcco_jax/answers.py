"""Answers: every JSON answer, text report and file write of the project, in one place.

The computing modules (core, engines) return NamedTuples of arrays and never import this
module; the CLI, the experiment and the figures do.  Formats: ``jcco-solution/1`` (the spec,
docs/format.md), ``jcco-stationary/1`` (docs/stationary.md), ``jcco-relax/1``.
"""

from __future__ import annotations

import json
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from ._numerics import block_offsets
from . import certificate as cert
from ._io import write_atomic          # whole or nothing, honouring the umask (one implementation)
from .limits import fmt_bytes
from .errors import ProblemError
from .policy import (CompactController, PolicyRecursion, compact_controller, dense_policy_bytes,
                     policy_json_bytes, policy_term_counts, policy_terms)
from .problem import Problem
from .schedule import full_sharing_bits, index_to_bits
from .search.result import SearchResult
from .solve import Solution
from .closed_loop import ClosedLoopResult
from .relaxation import RelaxResult
from .stationary.solve import Averages, StationaryResult
from .structure import InfoStructure
from .prepared import prepared

__all__ = ["SOLUTION_FORMAT", "STATIONARY_FORMAT", "RELAX_FORMAT", "bound_json", "certificate_json", "solution_json", "solution_report",
           "stationary_json", "stationary_report", "relax_json", "relax_report", "closed_loop_json",
           "policy_recursion_json", "controller_json", "FULL_POLICY_MAX_BYTES", "full_sharing_total", "write_atomic", "dumps", "schedule_grid", "grid_lines",
           "wrap_items", "Hints", "REPORT_WIDTH", "GRID_BASELINE", "GRID_KEPT", "GRID_LEGEND", "COMPACT_DEPTH"]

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
    return certificate_json(lower, total)


def certificate_json(lower: float, value: float) -> Dict[str, Any]:
    """``{"lower", "gap", "proven_optimal"}`` of a value and a proven lower bound on its
    optimum, by the one rule of :mod:`jcco_jax.certificate`: the lower bound printed is the
    guaranteed one (no larger than the value: min(lower, value) is as valid), and
    ``proven_optimal`` says whether it meets the printed value.  JSON has no infinity: a
    bound that is not finite, or a relative gap that is not (a value of 0), is null."""
    value = float(value)
    lower = min(float(lower), value)
    if not np.isfinite(lower):              # no bound (JSON has no infinity): said as null
        return {"lower": None, "gap": None, "proven_optimal": False}
    gap = cert.relative_gap(lower, value)           # inf only at a cost of 0 with a bound below it
    return {"lower": lower, "gap": gap if np.isfinite(gap) else None, "proven_optimal": cert.proven(lower, value)}


class Hints(NamedTuple):
    """Where the readable report (and a large answer's ``policy_omitted``) points its reader for
    more, in the caller's words.  The defaults name the library's calls; the ``jcco`` command
    passes its flags (:data:`jcco_jax.cli.translate.CLI_HINTS`)."""

    full_answer: str = "solution_json()"          #: every gain and every bit
    gains: str = "solution_report(policy=True)"   #: the strategy's gains printed in the report
    no_policy: str = "solve(policy=False)"        #: how the strategy came to be skipped
    full_policy: str = "solution_json(full_policy=True)"   #: the full policy of a large answer


#: the answer's ``policy`` list is written in full by default where its estimated JSON size
#: (:func:`~jcco_jax.policy.policy_json_bytes`) is at most this many bytes; a larger one is
#: null, with ``policy_omitted`` and the same strategy as ``controller`` (docs/format.md)
FULL_POLICY_MAX_BYTES = 100_000


def solution_json(sol: Solution, all_schedules: bool = False, full_policy: Optional[bool] = None,
                  hints: Hints = Hints()) -> Dict[str, Any]:
    """The spec's ``jcco-solution/1`` answer (docs/format.md); ``all_schedules``: every
    schedule's costs too (needs ``solve(keep_all=True)``).

    ``full_policy``: None (default) writes the ``policy`` list where its estimated size is at
    most :data:`FULL_POLICY_MAX_BYTES`, else ``policy`` null, ``policy_omitted`` (why, and how
    to get it) and ``controller`` (:func:`controller_json`: the same strategy, compact); True
    always writes the list (as before the threshold); False always the controller.
    ``hints``: how the reader asks for the full policy (the CLI passes its flags)."""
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
            **_policy_fields(sol, full_policy, hints),
        },
        "no_sharing": {"total_cost": sol.search.no_sharing_control,
                       "control_cost": sol.search.no_sharing_control},
        "full_sharing": {"total_cost": full_sharing_total(sol), "control_cost": sol.search.full_sharing_control},
        "bound": bound_json(sol.search),
        "method": sol.search.method_text,
        "schedules_evaluated": int(sol.search.evaluated),
    }
    if sol.recursion is not None:
        out["policy_recursion"] = policy_recursion_json(sol.problem, sol.bits, sol.recursion, info)
    if all_schedules:
        out["schedules"] = _schedules_json(sol)
    return out


def _schedules_json(sol: Solution) -> List[Dict[str, Any]]:
    """Every schedule's ``{"bits", "control_cost", "total_cost"}`` (``solve(keep_all=True)``)."""
    if sol.search.control_costs is None:
        raise ValueError("solve(keep_all=True) is needed for all_schedules")
    bits = np.asarray(index_to_bits(sol.info, np.arange(len(sol.search.control_costs)),
                                    prune=sol.search.pruned)).astype(int)
    return [{"bits": b.tolist(), "control_cost": float(c), "total_cost": float(t)}
            for b, c, t in zip(bits, sol.search.control_costs, sol.search.total_costs)]


def policy_is_small(sol: Solution) -> bool:
    """Whether the solution's ``policy`` list is built and within :data:`FULL_POLICY_MAX_BYTES`
    (estimated from its counts, without building it)."""
    return sol.policy is not None and policy_json_bytes(sol.info, sol.bits) <= FULL_POLICY_MAX_BYTES


def _policy_fields(sol: Solution, full_policy: Optional[bool], hints: Hints) -> Dict[str, Any]:
    """``policy`` and, where it is left out, ``policy_omitted`` and ``controller``; where the
    controller cannot be built, the policy as before and ``controller_unavailable``."""
    if sol.policy is None and sol.recursion is None:              # not computed: solve(policy=False)
        return {"policy": None}
    if full_policy or (full_policy is None and policy_is_small(sol)):
        return {"policy": _full_policy(sol)}
    try:
        controller = controller_json(compact_controller(sol))
    except ProblemError as e:
        instead = "see policy_recursion" if sol.policy is None else "the full policy is given instead"
        return {"policy": _full_policy(sol),
                "controller_unavailable": f"the state-space controller could not be built ({e}); {instead}"}
    return {"policy": None, "policy_omitted": _omitted_text(sol, hints), "controller": controller}


def _full_policy(sol: Solution) -> Optional[List[Dict]]:
    """The spec's ``policy`` list, null where the dense forms were not computed."""
    return None if sol.policy is None else policy_terms(sol.problem, sol.bits, sol.policy, sol.info)


def _omitted_text(sol: Solution, hints: Hints) -> str:
    """``policy_omitted``: how large the full policy would be and how to get it."""
    if sol.policy is None:
        return (f"the dense policy tables would need about {fmt_bytes(dense_policy_bytes(sol.info, sol.bits))} "
                "of memory, more than is available: not computed; controller and policy_recursion give the "
                "same strategy")
    c = policy_term_counts(sol.info, sol.bits)
    return (f"the full policy (observation_form and expanded_form of every agent and time) has {c.terms:,} terms "
            f"with {c.entries:,} gain entries, about {fmt_bytes(policy_json_bytes(sol.info, sol.bits))} of JSON, "
            f"over the {fmt_bytes(FULL_POLICY_MAX_BYTES)} written by default: {hints.full_policy} gives it; "
            "controller is the same strategy")


#: what ``controller`` means, written into it
CONTROLLER_DEFINITION = (
    "for h = 1..H (times[h-1]): xi_{h+1} = A xi_h + B y_h, u_h = C xi_h + D y_h, xi_1 empty; "
    "y_h = [Y_{1,h}; ...; Y_{n,h}] (observation_dim), u_h = [U_{1,h}; ...; U_{n,h}] (control_dim); "
    "xi_h has one component per name in state (m_h of them): E[X_t], E[Y_{i,t}] the estimates given the "
    "common information at t = h-1, Y~_{i,t} = Y_{i,t} - E[Y_{i,t} | C_t] agent i's private innovation, (k) "
    "a vector's component k; A is m_{h+1} x m_h (m_{H+1} = 0), B m_{h+1} x observation_dim, C control_dim x "
    "m_h, D control_dim x observation_dim (a matrix with no rows is [], reshape by these sizes); agent i's rows "
    "of C and D read only common estimates, its own innovations and what it knows at h")


def controller_json(cc: CompactController) -> Dict[str, Any]:
    """The ``controller`` of a ``jcco-solution/1`` answer: :func:`~jcco_jax.policy.compact_controller`
    as ``{"definition", "observation_dim", "control_dim", "control_cost", "times": [{"time",
    "state", "A", "B", "C", "D"}]}``."""
    du, dy = cc.steps[0].D.shape if cc.steps else (0, 0)
    return {
        "definition": CONTROLLER_DEFINITION,
        "observation_dim": int(dy), "control_dim": int(du),
        "control_cost": float(cc.control_cost),
        "times": [{"time": s.time, "state": list(s.state), "A": _mat(s.A), "B": _mat(s.B), "C": _mat(s.C),
                   "D": _mat(s.D)} for s in cc.steps],
    }


#: the report's line width (a terminal's): every line of the default report fits
REPORT_WIDTH = 120
#: gains printed in the policy tables: terms whose every entry is below this are left out
SMALL_GAIN = 5e-4
#: codes of :func:`schedule_grid`'s cells (a shared observation's code is its delay + 1)
GRID_BASELINE = -1       # common at once by the baseline: nothing to decide
GRID_KEPT = 0            # not shared: common at the baseline's release (or never)


def schedule_grid(info: InfoStructure, bits) -> np.ndarray:
    """The schedule as an agent x time grid: (n, H) ints, cell [i-1, t-1] for Y_{i,t}.

    :data:`GRID_BASELINE` (-1): the baseline makes Y_{i,t} common at t (no sharing option);
    :data:`GRID_KEPT` (0): not shared (common at its baseline release, or never);
    d + 1 >= 1: shared d steps after t (1: at its own time t).
    """
    grid = np.full((info.agents, info.horizon), GRID_BASELINE, dtype=int)
    for b, o in zip(np.asarray(bits), info.options):
        i, t = o.agent - 1, o.label_time - 1
        if grid[i, t] == GRID_BASELINE:
            grid[i, t] = GRID_KEPT
        if b:
            grid[i, t] = o.share_time - o.label_time + 1
    return grid


def _grid_char(code: int) -> str:
    if code == GRID_BASELINE:
        return "-"
    if code == GRID_KEPT:
        return "."
    if code == 1:
        return "x"
    return str(code - 1) if code <= 10 else "+"


GRID_LEGEND = ("x: shared at its own time t; 1-9: shared that many steps after t (+: more); "
               ".: not shared, common at the baseline's release; -: common at once by the baseline")


def grid_lines(cells: np.ndarray, head: str = "time", width: int = REPORT_WIDTH, first: int = 1) -> List[str]:
    """An (n, T) grid of single characters as text rows ``agent i``, one column per time,
    in blocks of as many times as fit ``width``."""
    n, T = cells.shape
    cw = max(3, len(str(first + T - 1)) + 1)
    label = max(8, len(f"agent {n}") + 1, len(head) + 1)
    per = max(1, (width - 2 - label) // cw)
    out: List[str] = []
    for s in range(0, T, per):
        if s:
            out.append("")
        cols = range(s, min(T, s + per))
        out.append("  " + f"{head:<{label}}" + "".join(f"{first + j:>{cw}}" for j in cols))
        for i in range(n):
            out.append("  " + f"{f'agent {i + 1}':<{label}}" + "".join(f"{cells[i, j]:>{cw}}" for j in cols))
    return out


def wrap_items(items: Sequence[str], width: int = REPORT_WIDTH, indent: str = "  ", sep: str = ", ") -> List[str]:
    """``items`` joined by ``sep`` into lines of at most ``width`` characters (an item longer
    than a line stands alone)."""
    lines, cur = [], ""
    for k, it in enumerate(items):
        piece = it + (sep.rstrip() if k < len(items) - 1 else "")
        cand = (cur + " " + piece) if cur else indent + piece
        if cur and len(cand) > width:
            lines.append(cur)
            cur = indent + piece
        else:
            cur = cand
    if cur:
        lines.append(cur)
    return lines


def _fmt_gain(g: List[List[float]]) -> str:
    if len(g) == 1 and len(g[0]) == 1:
        return f"{g[0][0]:+.3f}"
    return "[" + "; ".join(" ".join(f"{x:+.3f}" for x in row) for row in g) + "]"


def _small(g) -> bool:
    return bool(np.all(np.abs(np.asarray(g, np.float64)) < SMALL_GAIN))


def _term_strings(terms) -> Tuple[List[str], int]:
    """Printed terms (gain and variable) and the number left out as negligible."""
    kept = [t for t in terms if not _small(t["gain"])]
    return ([f"{_fmt_gain(t['gain'])} {t['variable']}_{{{t['agent']},{t['time']}}}" for t in kept],
            len(terms) - len(kept))


def _equation(head: str, parts: Sequence[str], tail: str, width: int) -> List[str]:
    """``head = part part ...  tail`` wrapped at ``width``, continuation lines under the first term."""
    first = f"  {head} = "
    body = wrap_items(list(parts) or ["0"], width=width - len(first), indent="", sep=" ")
    lines = [first + body[0]] + [" " * len(first) + b for b in body[1:]]
    if tail:
        if len(lines[-1]) + 2 + len(tail) <= width:
            lines[-1] += "  " + tail
        else:
            lines.append(" " * len(first) + tail)
    return lines


def _alpha_text(alpha) -> str:
    if len(set(alpha)) == 1:
        return f"price alpha = {alpha[0]:g} per shared element"
    if len(alpha) <= 12:
        return "prices alpha = " + ", ".join(f"{a:g}" for a in alpha) + " per shared element (agents 1..n)"
    return f"prices alpha from {min(alpha):g} to {max(alpha):g} per shared element (one per agent)"


def _count_text(n: int) -> str:
    """A count for people: digits grouped up to 10^15, else 1.072e+301, with 2^k where it is
    a power of two (every schedule of k options)."""
    n = int(n)
    if n < 10 ** 15:
        text = f"{n:,}"
    else:
        digits = str(n)                          # beyond a float's range too (2^k, k > 1023)
        m, e = (int(digits[:5]) + 5) // 10, len(digits) - 1
        if m == 10_000:
            m, e = 1000, e + 1
        text = f"{m // 1000}.{m % 1000:03d}e+{e}"
    return text + (f" (2^{n.bit_length() - 1})" if n > 1024 and n & (n - 1) == 0 else "")


def _dims_text(d) -> str:
    if len(set(d)) == 1:
        return f"{d[0]} per agent"
    return (" ".join(str(x) for x in d) if len(d) <= 12 else f"{min(d)}..{max(d)}") + " (per agent)"


def _cost_text(x: float, scale: float, width: int = 0) -> str:
    """A cost in the problem's own unit: six decimals where the problem's costs are between
    1e-2 and 1e8, else seven significant digits (a cost of 4.6e-12 is not 0.000000)."""
    text = f"{x:.6f}" if 1e-2 <= scale < 1e8 or scale == 0 else f"{x:.6e}"
    return f"{text:>{width}}" if width else text


def _pct(x: float, ref: float) -> str:
    return f"{x / abs(ref):.2%}" if ref else "-"


def solution_report(sol: Solution, policy: bool = False, width: int = REPORT_WIDTH,
                    hints: Hints = Hints()) -> str:
    """The readable report of a :class:`~jcco_jax.solve.Solution`: problem summary, costs and
    bound, the value of communication, the schedule as an agent x time grid
    (:func:`schedule_grid`) and, with ``policy``, the strategy's gains (both dense forms
    where computed, terms below :data:`SMALL_GAIN` left out; the recursive form where
    computed).  No line is wider than ``width`` (except a single term longer than a line).
    ``hints``: how the reader asks for more (:class:`Hints`; the CLI passes its flags)."""
    p, info = sol.problem, sol.info
    base = p.baseline_dict
    bname = base.get("structure", "release table")
    if "delay" in base:
        bname += f" (delay {base['delay']})"
    lines = [
        f"problem: {p.name or '(unnamed)'}",
        f"  {p.agents} agents, horizon H = {p.horizon}, d_x = {p.state_dim}, d_y = {_dims_text(p.obs_dims)}, "
        f"d_u = {_dims_text(p.control_dims)}",
        f"  baseline {bname}; {_alpha_text(p.alpha)}",
        f"  sharing options k = {info.n_options}; "
        f"schedules {'covered' if sol.search.proven_optimal else 'priced exactly'}: {_count_text(sol.search.evaluated)} "
        f"({sol.search.method_text}, {sol.search.seconds:.2f} s)",
        "",
    ]
    lines += _cost_lines(sol) + [""] + _schedule_lines(sol, width, hints)
    lines += [""] + _strategy_lines(sol, policy, width, hints)
    return "\n".join(lines)


def _cost_lines(sol: Solution) -> List[str]:
    """The report's costs, bound and value of communication."""
    info = sol.info
    elements = sum(info.obs_dims[o.agent - 1] for b, o in zip(sol.bits, info.options) if b)
    full_elements = int(sum(info.obs_dims[o.agent - 1] for b, o in zip(full_sharing_bits(info), info.options) if b))
    bound = bound_json(sol.search)
    full_total = full_sharing_total(sol)
    none_total = sol.search.no_sharing_control
    full_ctrl = sol.search.full_sharing_control
    scale = cert.magnitude(none_total, sol.total_cost)

    def num(x, w=0):                       # costs in the problem's own unit (fixed or exponent)
        return _cost_text(x, scale, w)

    lower = "none" if bound["lower"] is None else num(bound["lower"], 14)
    proven = bound["proven_optimal"]
    return [
        "costs:",
        f"  {'optimal total J' if proven else 'best found J':<15}  {num(sol.total_cost, 14)}  = control c~_0 {num(sol.control_cost)} + communication "
        f"{num(sol.communication_cost)} ({elements} elements)",
        f"  lower bound      {lower:>14}  "
        + ("(proven optimal)" if proven
           else f"(NOT proven optimal: best found; {gap_text(bound)})"),
        f"  no sharing       {num(none_total, 14)}  (control only)",
        f"  full sharing     {num(full_total, 14)}  = control {num(full_ctrl)} + communication "
        f"{num(full_total - full_ctrl)} (all {full_elements} elements, at once)",
        "",
        "value of communication:",
        f"  the {'optimal' if proven else 'best found'} schedule saves {num(none_total - sol.total_cost)} "
        f"({_pct(none_total - sol.total_cost, none_total)}) against no sharing",
        f"  and {num(full_total - sol.total_cost)} ({_pct(full_total - sol.total_cost, full_total)}) against full "
        "sharing;",
        f"  free communication would lower the control cost by at most {num(none_total - full_ctrl)} "
        f"({_pct(none_total - full_ctrl, none_total)})",
    ]


def _schedule_lines(sol: Solution, width: int, hints: Hints) -> List[str]:
    """The report's optimal schedule (or the best found, said so): the agent x time grid, the
    shares and the bits."""
    info = sol.info
    shares = [o for b, o in zip(sol.bits, info.options) if b]
    head = "optimal schedule" if bound_json(sol.search)["proven_optimal"] else "best schedule found (NOT proven optimal)"
    lines = [f"{head}: {len(shares)} of {len(info.choice_obs)} observations shared "
             f"(agent x label time t of Y_{{i,t}})"]
    lines += wrap_items(GRID_LEGEND.split("; "), width=width, sep="; ")
    cells = np.vectorize(_grid_char, otypes=[object])(schedule_grid(info, sol.bits)) if sol.problem.horizon else None
    lines += grid_lines(cells, width=width)
    if shares:
        items = [f"Y_{{{o.agent},{o.label_time}}} at {o.share_time}" for o in shares[:60]]
        if len(shares) > 60:
            items.append(f"... ({len(shares)} in all: {hints.full_answer})")
        lines += ["", "  shares (observation at share time):"] + wrap_items(items, width=width, indent="    ")
    bits = "".join(str(int(b)) for b in sol.bits) or "(none)"
    lines.append(f"  bits: {bits}" if len(bits) + 8 <= width else
                 f"  bits: {len(bits)} (the optimal.bits of {hints.full_answer}, in the order of sharing_options)")
    return lines


def _strategy_lines(sol: Solution, policy: bool, width: int, hints: Hints) -> List[str]:
    p, info = sol.problem, sol.info
    forms = (["expanded and observation forms"] if sol.policy is not None else []) + \
            (["recursive form"] if sol.recursion is not None else [])
    if not forms:
        return [f"control strategy: not computed ({hints.no_policy})"]
    if not policy:
        return [f"control strategy: {' and '.join(forms)} computed; {hints.gains} prints the gains, "
                f"{hints.full_answer} gives every gain"]
    every = hints.full_answer if policy_is_small(sol) else hints.full_policy    # the dense terms' every gain
    out: List[str] = []
    if sol.policy is not None:
        out.append("optimal control strategy (expanded form: the CIB mean over the common information; "
                   "observation form):")
        omitted = 0
        for e in policy_terms(p, sol.bits, sol.policy, info):
            head = f"U_{{{e['agent']},{e['time']}}}"
            exp, k1 = _term_strings(e["expanded_form"])
            obs, k2 = _term_strings(e["observation_form"])
            omitted += k1 + k2
            out += _equation(head, exp, "", width)
            out += _equation(" " * len(head), obs, "(observation form)", width)
        if omitted:
            out.append(f"  ({omitted} terms with every gain entry below {SMALL_GAIN:g} in magnitude left out; "
                       f"{every} gives every gain)")
    elif sol.recursion is not None:
        out.append(f"  (the dense tables would need about {fmt_bytes(dense_policy_bytes(info, sol.bits))}: "
                   "the recursive form only)")
    if sol.recursion is not None:
        rj = policy_recursion_json(p, sol.bits, sol.recursion, info)
        if out:
            out.append("")
        out += ["optimal control strategy, recursive form:",
                "  U_{i,h} = common gain . Theta_h + sum over agent i's private Y of gain Y~, Y~ = Y - E[Y | C_h];",
                f"  Theta_h = E[Z_h | C_h], updated by the CIB filter (its gains: {hints.full_answer}, "
                "policy_recursion)"]
        for tm in rj["times"]:
            comps = ["X"] + [f"Y_{{{c['agent']},{c['time']}}}" for c in tm["estimate"][1:]]
            out += wrap_items([f"h = {tm['time']}: Z_h = [" + "; ".join(comps) + "]"], width=width)
            for c in tm["controls"]:
                g = np.asarray(c["common_gain"], np.float64)
                parts = [f"{x:+.3f}" for x in g.ravel()] if g.shape[0] == 1 else \
                    ["[" + " ".join(f"{x:+.3f}" for x in row) + "]" for row in g]
                priv = [f"{_fmt_gain(q['gain'])} Y~_{{{q['agent']},{q['time']}}}" for q in c["private"]]
                head = f"  U_{{{c['agent']},{tm['time']}}}"
                body = (["[" + parts[0]] + parts[1:-1] + [parts[-1] + "] Theta_h"]) if len(parts) > 1 else \
                    ["[" + "".join(parts) + "] Theta_h"]
                out += _equation(head.strip(), body + priv, "", width)
    return out


#: containers nested this deep or deeper are written on one line by :func:`dumps` (the
#: policy's terms: one line each)
COMPACT_DEPTH = 5


def dumps(obj) -> str:
    """``obj`` as JSON text: indented one space a level as ``json.dumps(obj, indent=1)``
    writes it, except that a list or object nested :data:`COMPACT_DEPTH` deep or deeper is
    written on one line by JSON's C encoder (a 20-car platoon's answer: 45 MB written in
    1.4 s of CPU, against 79 MB in 3.5 s indented to the last number); no NaN or infinity."""
    out: List[str] = []
    _encode(obj, 0, out)
    return "".join(out) + "\n"


def _key(k) -> str:
    """An object key as ``json.dumps`` writes it (non-strings converted as JSON does)."""
    if isinstance(k, str):
        return json.dumps(k)
    return json.dumps(json.dumps(k) if k is not None and not isinstance(k, bool) else
                      {True: "true", False: "false", None: "null"}[k])


def _encode(x, depth: int, out: List[str]) -> None:
    if depth < COMPACT_DEPTH and isinstance(x, (dict, list, tuple)) and len(x):
        pad = "\n" + " " * (depth + 1)
        is_dict = isinstance(x, dict)
        sep = ("{" if is_dict else "[") + pad
        for item in (x.items() if is_dict else x):
            if is_dict:
                out.append(sep + _key(item[0]) + ": ")
                _encode(item[1], depth + 1, out)
            else:
                out.append(sep)
                _encode(item, depth + 1, out)
            sep = "," + pad
        out.append("\n" + " " * depth + ("}" if is_dict else "]"))
    else:
        out.append(json.dumps(x, allow_nan=False))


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
    cells = np.empty((pr.agents, r.period), dtype=object)
    for i in range(1, pr.agents + 1):
        for j in range(r.period):
            cells[i - 1, j] = "-" if r.model.delay[i - 1, j % p] == 0 else ("x" if i in r.schedule[j] else ".")
    lines += grid_lines(cells, head="phase")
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
    """The ``jcco-relax/1`` answer; ``exact`` (a SearchResult) adds the comparison."""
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
                                "method": exact.method_text}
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
        lines.append(f"exact optimum ({exact.method_text:<13})  {exact.best_total:14.6f}   bits {bits(exact.best_bits)}")
        lines.append(f"relative gap                     {gap:14.3e}")
    shares = [o for b, o in zip(r.improved_bits, info.options) if b]
    lines += ["", "schedule found:"]
    lines += [f"  share Y_{{{o.agent},{o.label_time}}} at time {o.share_time}" for o in shares] or \
        ["  no additional sharing"]
    return "\n".join(lines)


def closed_loop_json(info: InfoStructure, r: ClosedLoopResult, max_entries: int = 512) -> dict:
    """The ``closed_loop`` object of a ``jcco-solution/1`` answer (:func:`~jcco_jax.closed_loop.closed_loop_solve`)."""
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
    c = prepared(problem, check=False, info=info)
    problem, info = c.problem, c.info
    H, dx, n = info.horizon, info.state_dim, info.agents
    dys = info.obs_dims
    cu = block_offsets(info.control_dims)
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


# ----------------------------------------------------------------------------- jcco-frontier/1 (issue 22)

FRONTIER_FORMAT = "jcco-frontier/1"
__all__ += ["FRONTIER_FORMAT", "frontier_json", "frontier_report"]


def gap_text(bound: Dict[str, Any]) -> str:
    """``certified gap 1.234%`` of a :func:`certificate_json` (``unknown`` where there is none)."""
    return "certified gap " + ("unknown" if bound["gap"] is None else f"{bound['gap']:.3%}")


def _frontier_bound(value: float, lower: float, proven: bool) -> Dict[str, Any]:
    """A point's or piece's certificate: the engine's flag, which the rule must confirm."""
    out = certificate_json(lower, value)
    out["proven_optimal"] = bool(proven) and out["proven_optimal"]
    return out


def frontier_json(info: InfoStructure, fr, name: str = "") -> Dict[str, Any]:
    """The ``jcco-frontier/1`` answer (every key in docs/frontier.md)."""
    def shares(bits):
        return [o.as_dict() for b, o in zip(bits, info.options) if b]

    def lam(x):
        return None if x is None or not np.isfinite(x) else float(x)

    env = []
    for p in fr.envelope:
        at = float(p.control_cost + p.lambda_eval * p.communication_cost)
        b = _frontier_bound(at, p.lower, p.proven_optimal)
        b["lambda"] = float(p.lambda_eval)
        # the bound at the piece's right end (the last piece: on J*'s limit), null where none
        b["lower_to"] = float(p.lower_to) if np.isfinite(p.lower_to) else None
        env.append({"lambda_from": float(p.lambda_from), "lambda_to": lam(p.lambda_to),
                    "control_cost": float(p.control_cost), "communication_cost": float(p.communication_cost),
                    "bits": [int(x) for x in p.bits], "shares": shares(p.bits), "bound": b})
    return {
        "format": FRONTIER_FORMAT,
        "name": name,
        "method": fr.method,
        "exact": bool(fr.exact),
        "points_complete": bool(fr.points_complete),
        "sharing_options": [o.as_dict() for o in info.options],
        "max_elements": int(fr.max_elements),
        "no_sharing": {"control_cost": float(fr.no_sharing_control)},
        "full_sharing": {"control_cost": float(fr.full_sharing_control)},
        "points": [{"elements": int(p.elements), "control_cost": float(p.control_cost),
                    "bits": [int(x) for x in p.bits], "shares": shares(p.bits),
                    "bound": _frontier_bound(p.control_cost, p.lower, p.proven_optimal)} for p in fr.points],
        "envelope": env,
        "evaluations": int(fr.evaluations),
        "seconds": float(fr.seconds),
    }


def _shares_text(info: InfoStructure, bits, limit: int = 60) -> str:
    parts = [f"Y{o.agent},{o.label_time}@{o.share_time}" for b, o in zip(bits, info.options) if b]
    text = " ".join(parts) or "(none)"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def frontier_report(info: InfoStructure, fr, name: str = "") -> str:
    """The readable tables: the Pareto points and the pieces of J*(lambda)."""
    scale = cert.magnitude(fr.no_sharing_control, fr.full_sharing_control)

    def num(x, w=0):
        return _cost_text(x, scale, w)

    every = all(p.proven_optimal for p in list(fr.points) + list(fr.envelope))
    status = "exact" if fr.exact else ("every listed point and piece proven, the points not complete" if every
                                       else "certified lower bounds, NOT all proven")
    searches = f"{fr.evaluations} bounded searches, " if fr.evaluations else ""
    lines = [f"jcco frontier: {name or '(unnamed problem)'}",
             f"  method {fr.method} ({status}); "
             f"{len(fr.points)} Pareto points, {len(fr.envelope)} envelope pieces, {searches}"
             f"{fr.seconds:.2f} s",
             f"  no sharing: control {num(fr.no_sharing_control)}; full sharing ({fr.max_elements} elements): control "
             f"{num(fr.full_sharing_control)}",
             *([] if fr.points_complete else ["  points NOT complete: a Pareto point may be missing between two "
                                              "listed ones (their bounds do not meet)"]),
             "",
             "Pareto frontier: least control cost with at most E shared elements",
             f"  {'E':>5}  {'control cost':>14}  {'lower bound':>14}  schedule (Y agent,time @ share time)"]
    for p in fr.points:
        lo = "proven" if p.proven_optimal else (num(p.lower, 14) if np.isfinite(p.lower) else "none")
        lines.append(f"  {p.elements:>5}  {num(p.control_cost, 14)}  {lo:>14}  {_shares_text(info, p.bits)}")
    lines += ["", "J*(lambda) = min over schedules of control + lambda x communication (every alpha_i times lambda)",
              f"  {'lambda from':>12}  {'lambda to':>12}  {'control':>14}  {'comm (lambda=1)':>15}  schedule"]
    for p in fr.envelope:
        hi = "inf" if not np.isfinite(p.lambda_to) else f"{p.lambda_to:.6g}"
        tag = "" if p.proven_optimal else f"  (NOT proven: best found; {gap_text(_frontier_bound(p.control_cost + p.lambda_eval * p.communication_cost, p.lower, False))})"
        lines.append(f"  {p.lambda_from:>12.6g}  {hi:>12}  {num(p.control_cost, 14)}  {num(p.communication_cost, 15)}  "
                     f"{_shares_text(info, p.bits)}{tag}")
    return "\n".join(lines)
