"""The search's variables (own-time sharing options) and the components they link.

By dominance (docs/decomposition.md) some optimal schedule shares every observation at its
own time or never, so the search's variables are the own-time options.  A variable's
*window* is the stages over which its observation may stay private; stages linked by a
window form a *component*, searched on its own (under one-step delay every stage is a
component; under a long delay the whole horizon is one).
"""

from __future__ import annotations

from typing import Dict, List, NamedTuple, Tuple

from ...structure import InfoStructure

__all__ = ["Variable", "Part", "variables", "components", "ones"]


class Variable(NamedTuple):
    """An own-time option: its index (the schedule's bit), its price alpha_i d_y^i, the
    0-based stages of its window (own time first) and its slot bit in each of them."""

    option: int
    price: float
    stages: Tuple[int, ...]
    bits: Tuple[int, ...]


class Part(NamedTuple):
    """One component: its stages (0-based, sorted) and its variables (indices)."""

    stages: List[int]
    variables: List[int]


def variables(info: InfoStructure, alpha) -> List[Variable]:
    """The own-time options of a structure, in the order of ``info.choice_obs``."""
    index = {(o.agent, o.label_time, o.share_time): k for k, o in enumerate(info.options)}
    pos = [{s: b for b, s in enumerate(info.slots[h])} for h in range(info.horizon + 2)]
    out = []
    for (i, t) in info.choice_obs:
        k = index.get((i, t, t))
        if k is None:
            continue
        st, bt = [], []
        for h in range(t, info.horizon + 1):
            b = pos[h].get((i, t))
            if b is None:
                break
            st.append(h - 1)
            bt.append(b)
        out.append(Variable(k, float(alpha[i - 1] * info.obs_dims[i - 1]), tuple(st), tuple(bt)))
    return out


def components(H: int, variables: List[Variable]) -> List[Part]:
    """The connected components of the H stages, linked by the variables' windows."""
    parent = list(range(H))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for v in variables:
        for s in v.stages[1:]:
            ra, rb = find(v.stages[0]), find(s)
            if ra != rb:
                parent[rb] = ra
    groups: Dict[int, Part] = {}
    for h in range(H):
        groups.setdefault(find(h), Part([], [])).stages.append(h)
    for j, v in enumerate(variables):
        groups[find(v.stages[0])].variables.append(j)
    return list(groups.values())


def ones(x: int):
    """The positions of the set bits of ``x``, lowest first."""
    while x:
        low = x & -x
        yield low.bit_length() - 1
        x ^= low
