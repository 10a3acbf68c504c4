"""Tree-level check of the children's bounds (docs/bounded.md "Bounds for the children"):
the bound each sharing child starts from (Tree._shared_bounds, and what _expand pushes) is at
most the exact minimum over that child's schedules, enumerated from the decomposition's
tables, for exclusion-chain widths 1, 2 and 3, on the search's components and on the own-time
relaxation's one-stage components; and it is above the parent's bound and within 1 % of the
child's minimum at some children (so a bound inflated by 1 % fails)."""

import math

import numpy as np
import pytest

import jcco_jax
from jcco_jax.prepared import prepared
from jcco_jax.search.bounded.component import single_stage
from jcco_jax.search.bounded.setup import branching_order, perspective_oracle, setup
from jcco_jax.search.bounded.node import Node
from jcco_jax.search.bounded.tree import Tree, _Popped

from test_bounded import NODE_CASES, NODE_IDS, _case, _exact_tables


def _comps(s, relax):
    """The search's components, or the own-time relaxation's (phases.relaxation, setup order)."""
    if not relax:
        return s.comps, s.oracle
    H = len(s.full_h)
    reduced, comps = {}, []
    for h in range(H):
        vs = branching_order(s.variables, s.gain, [j for j, v in enumerate(s.variables) if v.stages[0] == h])
        own = sum(1 << s.variables[j].bits[0] for j in vs)
        reduced[h] = (s.full_h[h] & ~own, own)
        comps.append(single_stage(h, [s.variables[j].bits[0] for j in vs], [s.variables[j].price for j in vs],
                                  vs, reduced[h][0]))
    return comps, s.oracle.view(reduced)


def _cost(c, f, chosen):
    return sum(c.price[d] for d in range(c.K) if chosen >> d & 1) + sum(
        f[h, m] for h, m in zip(c.stages, c.masks(chosen)))


def child_bound_check(p, relax, widths=(1, 2, 3)):
    info = jcco_jax.compile_structure(p)
    f = _exact_tables(p, info)
    cp = prepared(p, check=False, info=info)
    s = setup(cp)
    persp = perspective_oracle(s.data, cp.info, s.comps, True, s.structured)
    comps, oracle = _comps(s, relax)
    tree = Tree(comps, oracle, s.const, s.tol, 1, persp, chain=8)
    checked = raised = close = 0
    worst = -math.inf
    for c in comps:
        if not c.K or c.K > 10:
            continue
        cost = [_cost(c, f, ch) for ch in range(1 << c.K)]
        full = (1 << c.K) - 1
        for d in range(c.K):
            for chosen in range(1 << d):
                I, U = c.masks(chosen), c.masks(chosen | (full ^ ((1 << d) - 1)))
                if I == U:
                    continue
                oracle.ensure([(h, m) for h, m in zip(c.stages + c.stages, I + U)])
                persp.ensure([k for row in c.persp_keys(I, U) for k in row if k is not None])
                price = sum(c.price[j] for j in range(d) if chosen >> j & 1)
                fI, fU = tree.stage_values(c, I), tree.stage_values(c, U)
                for w in widths:
                    nd = Node(-math.inf, 0, d, I, U, price, chosen, True, None, w)
                    nd = nd._replace(bound=tree.persp_bound(c, nd, None, fI, fU))
                    pk = c.persp_keys(I, U)
                    inb = tree._shared_bounds(c, nd, pk)
                    for r, v in inb.items():
                        # the child: v_r shared, v_d .. v_{r-1} not, the rest free
                        base = chosen | 1 << r
                        want = min(cost[base | t << (r + 1)] for t in range(1 << (c.K - r - 1)))
                        scale = max(abs(want), 1e-300)
                        checked += 1
                        worst = max(worst, (v - want) / scale)
                        assert v <= want + 1e-9 * scale, (c.stages, d, chosen, w, r, v, want)
                        if v > nd.bound + 1e-9 * scale:
                            raised += 1
                            close += v > want - 0.01 * scale
                    # through _expand: every pushed child's bound below its minimum
                    c.heap, c.best = [], math.inf
                    c.offer = lambda *a: None
                    tree._expand([_Popped(c, nd)], None)
                    for kid in c.heap:
                        ks = [kid.chosen | t << kid.depth for t in range(1 << (c.K - kid.depth))]
                        # bits d..depth-1 not in kid.chosen are excluded, the rest free
                        want = min(cost[x] for x in ks)
                        assert kid.bound <= want + 1e-9 * max(abs(want), 1e-300), (kid, want)
                    del c.offer
                    c.heap = []
    return checked, raised, close, worst


@pytest.mark.parametrize("relax", [False, True], ids=["comps", "relaxation"])
@pytest.mark.parametrize("kw", NODE_CASES[:4], ids=NODE_IDS[:4])
def test_child_bounds_are_below_the_childs_exact_minimum(kw, relax, rng):
    """Every child bound the tree starts from (Tree._shared_bounds, and what _expand pushes)
    at most the enumerated minimum over the child's schedules; raised above the parent's and
    within 1 % of the minimum at some child (a 1 % inflation, or v_r's price counted twice,
    fails all 8 cases)."""
    p = _case(rng, kw, 0.05)
    checked, raised, close, worst = child_bound_check(p, relax)
    print(kw["structure"], relax, "checked", checked, "raised", raised, "close", close, "worst", worst)
    assert checked > 0 and worst <= 1e-9
    if kw["structure"] != "single_controller":   # sc3: few one-stage variables; raised at other prices
        assert raised >= 1 and close >= 1, (checked, raised, close)
