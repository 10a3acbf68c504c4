"""The JSON form of the dense strategy: the spec's ``policy`` list of terms."""

from __future__ import annotations

from typing import Dict, List, NamedTuple, Optional


from .._numerics import block_offsets
from ..problem import Problem
from ..structure import InfoStructure
from ..prepared import prepared
from .dense import Policy, info_masks, u_index, y_index

__all__ = ['policy_terms']


class _TermKey(NamedTuple):
    """One variable of a form, in the terms' order when sorted: (time, Y before U, agent)."""

    time: int
    order: int          # 0 for Y, 1 for U
    agent: int
    variable: str       # "Y" or "U"
    column: int         # its first column in the form's gain matrix
    dim: int            # its dimension


def policy_terms(problem: Problem, bits, policy: Policy, info: Optional[InfoStructure] = None) -> List[Dict]:
    """The spec's ``policy`` list: one entry per agent and time with both forms as terms.

    Each form lists every variable of the agent's information in that form, ordered by
    (time, Y before U, agent), with its gain (a d_u^i x dim matrix, possibly zero).
    """
    c = prepared(problem, check=False, info=info)
    problem, info = c.problem, c.info
    H, n = info.horizon, info.agents
    du = sum(info.control_dims)
    cu = block_offsets(info.control_dims)
    exp, obs = info_masks(info, bits)
    out = []
    for h in range(1, H + 1):
        for i in range(1, n + 1):
            rows = slice((h - 1) * du + cu[i - 1], (h - 1) * du + cu[i])

            def terms(mask, M, with_u):
                res = []
                keys = []
                for t in range(1, h + 1):
                    for j in range(1, n + 1):
                        y0 = y_index(info, j, t)
                        if mask[y0]:
                            keys.append(_TermKey(t, 0, j, "Y", y0, info.obs_dims[j - 1]))
                        if with_u:
                            u0 = u_index(info, j, t)
                            if mask[u0]:
                                keys.append(_TermKey(t, 1, j, "U", u0, info.control_dims[j - 1]))
                for key in sorted(keys):
                    res.append({"variable": key.variable, "agent": key.agent, "time": key.time,
                                "gain": M[rows, key.column:key.column + key.dim].tolist()})
                return res

            out.append({
                "agent": i, "time": h,
                "observation_form": terms(obs[(i, h)], policy.G_obs, False),
                "expanded_form": terms(exp[(i, h)], policy.K, True),
            })
    return out
