"""One-stage searches restarted from the last search's cover (jcco_jax.search.bounded.restart).

The oracle is enumeration: each stage's minimum over every subset of its priced slots, from
the decomposition's subset-lattice tables (not the stage oracle the searches read).
"""

import itertools
import math

import numpy as np
import pytest

import jcco_jax
from jcco_jax.search.bounded import dual as bdual, restart as rs
from jcco_jax.search.bounded.component import Component, single_stage
from jcco_jax.search.bounded.node import Node
from jcco_jax.search.bounded.setup import setup as bsetup, stage_perspective_oracle
from test_bounded import _case, _exact_tables

CASES = [dict(structure="turn_based", n=5, H=5), dict(structure="single_controller", n=5, H=4, delay=3)]
IDS = ["tb5", "sc5-d3"]


def _stage_case(rng, kw):
    """A random problem's exact tables (decomposition), its search setup, the one-stage
    searches' perspective oracle, and its stage with the most slots and their count."""
    p = _case(rng, kw, 0.05)
    info = jcco_jax.compile_structure(p)
    s = bsetup(p, info)
    h = max(range(info.horizon), key=lambda t: len(info.slots[t + 1]))
    return _exact_tables(p, info), s, stage_perspective_oracle(s, info, True), h, len(info.slots[h + 1])


def _stage_minimum(f, h, m, prices):
    """min over T within the priced slots of f_h(T + the unpriced slots) + prices(T), and f."""
    bits = sorted(prices)
    rest = ((1 << m) - 1) & ~sum(1 << b for b in bits)
    best = math.inf
    for code in range(1 << len(bits)):
        T = sum(1 << b for i, b in enumerate(bits) if code >> i & 1)
        best = min(best, f[h, rest | T] + sum(prices[b] for b in bits if T >> b & 1))
    return best


def _price_path(rng, f, h, m, steps, again=True):
    """Prices of stage h's slots near each slot's value (some sharing pays, some not), a
    third of them 0 at first (shared free), then random moves up and down, slots dropping to
    0 and others priced again (a slot the last search shared free: that search starts from
    its root)."""
    full = (1 << m) - 1
    gain = np.array([0.5 * (f[h, 0] - f[h, 1 << b]) + f[h, full & ~(1 << b)] - f[h, full] for b in range(m)])
    value = rng.uniform(0.2, 1.5, m) * np.maximum(gain, 1e-3 * gain.max())
    p = value * (rng.random(m) > 0.33)
    path = []
    for _ in range(steps):
        path.append({b: float(x) for b, x in enumerate(p) if x > 0})
        back = (p == 0) & (rng.random(m) < (0.3 if again else 0.0))
        p = np.maximum(p * (1.0 + rng.normal(0.0, 0.3, m)), 0.0) * (rng.random(m) > 0.1)
        p = np.where(back, value, p)
    return path


def _exact_offers(monkeypatch, f, h):
    """Every incumbent a one-stage search of stage h is offered is checked against its set's
    cost from the decomposition's tables (1e-12 relative); returns the count checked."""
    real, seen = Component.offer, [0]

    def offer(c, value, chosen):
        if c.stages == [h] and math.isfinite(value):
            I = c.masks(chosen)[0]
            want = f[h, I] + sum(c.price[d] for d in range(c.K) if chosen >> d & 1)
            assert abs(value - want) <= 1e-12 * float(np.max(np.abs(f[h]))), (value, want)
            seen[0] += 1
        real(c, value, chosen)

    monkeypatch.setattr(Component, "offer", offer)
    return seen


class _Counts:
    """What the restarts did, summed: nodes reopened, kept pruned, cover nodes with a
    variable fixed in past their depth (the "every schedule sharing v_r" prunes), restarts
    refused, and searches a kept cover did not fit (a slot the last search shared free is
    priced now: from the root)."""

    def __init__(self, monkeypatch, share):
        self.pushed = self.kept = self.fixed_in = self.refused = self.unfit = 0
        self.restarted = False
        real, real_fitting = rs.restart, rs.Covers.fitting

        def fitting(covers, h, prices, exclude):
            got = real_fitting(covers, h, prices, exclude)
            self.unfit += got is None and h in covers.by_stage
            return got

        monkeypatch.setattr(rs.Covers, "fitting", fitting)

        def counted(cover, c, tol, seq, share_=share, most=math.inf):
            self.fixed_in += sum(1 for nd in cover.nodes if nd.chosen >> nd.depth)
            ok = real(cover, c, tol, seq, share_, most if share_ != math.inf else math.inf)
            self.pushed += len(c.heap) if ok else 0
            self.kept += len(c.cover) if ok else 0
            self.refused += not ok
            self.restarted = ok
            # what it keeps is pruned: a bound at least the incumbent less the tolerance
            assert not ok or all(nd.exact or nd.bound >= c.best - tol for nd in c.cover)
            return ok

        monkeypatch.setattr(bdual, "restart", counted)


@pytest.mark.parametrize("share", [math.inf, rs.RESTART_SHARE], ids=["always", "default"])
@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_restarted_stage_searches_prove_each_prices_minimum(kw, share, rng, monkeypatch):
    """A stage searched at a path of prices, each search restarted from the last one's cover
    (``always``: whatever it reopens; ``default``: the rule of RESTART_SHARE), gives the
    enumerated minimum at every step: its best value and best set's cost equal it, its lower
    bound lies within two tolerances below it, as the same searches from the root do; every
    incumbent offered is its set's cost (a fixed-in variable's price counted twice fails),
    every best set shares the unpriced slots, the nodes a restart keeps are pruned by its
    incumbent, and the cover counts the nodes of the stage's last search from the root; with
    ``always``, nodes were reopened, nodes kept pruned, nodes fixed in past their depth
    restarted, and covers left unused where a slot was priced again (so the test reaches
    every path of the restart)."""
    f, s, persp, h, m = _stage_case(rng, kw)
    counts = _Counts(monkeypatch, share)
    nodes_r, nodes_f = [0], [0]
    covers = rs.Covers()
    again = bdual.stage_solver(s, 8, nodes_r, 20_000, persp, covers=covers)
    fresh = bdual.stage_solver(s, 8, nodes_f, 20_000, persp, restarts=False)
    scale = float(np.max(np.abs(f[h])))
    offered = _exact_offers(monkeypatch, f, h)
    for prices in _price_path(rng, f, h, m, 10):
        want = _stage_minimum(f, h, m, prices)
        unpriced = ((1 << m) - 1) & ~sum(1 << b for b in prices)
        counts.restarted, before = False, nodes_r[0]
        got_r = again(h, prices, 0, None)
        # the cover's from-the-root count: this search's nodes, or the one it restarted from
        assert covers.by_stage[h].fresh == (fresh_nodes if counts.restarted else nodes_r[0] - before)
        fresh_nodes = covers.by_stage[h].fresh
        for got in (got_r, fresh(h, prices, 0, None)):
            assert got.closed
            cost = f[h, got.bits] + sum(x for b, x in prices.items() if got.bits >> b & 1)
            assert got.bits & unpriced == unpriced          # the unpriced slots shared, as in the base
            assert abs(got.best - want) <= 1e-12 * scale, (got.best, want)
            assert abs(cost - want) <= s.tol + 1e-12 * scale, (cost, want)
            assert want - 2 * s.tol - 1e-12 * scale <= got.lower <= want + 1e-12 * scale, (got.lower, want)
    assert offered[0] > 0
    if share == math.inf:
        assert counts.pushed > 0 and counts.kept > 0 and counts.fixed_in > 0 and counts.unfit > 0, vars(counts)
        assert counts.refused == 0


@pytest.mark.parametrize("kw", CASES[:1], ids=IDS[:1])
def test_restarts_of_searches_stopped_by_their_node_limit_stay_proofs(kw, rng, monkeypatch):
    """Searches stopped by a node limit of 2 leave open nodes in their cover; restarted from
    it (always), every lower bound is at most the enumerated minimum, and a search allowed
    to close afterwards, restarted from those covers, proves the minimum."""
    f, s, persp, h, m = _stage_case(rng, kw)
    counts = _Counts(monkeypatch, math.inf)
    solve = bdual.stage_solver(s, 1, [0], 2, persp)
    scale = float(np.max(np.abs(f[h])))
    path = _price_path(rng, f, h, m, 8, again=False)
    opened = 0
    for prices in path:
        got = solve(h, prices, 0, None)
        opened += not got.closed
        assert got.lower <= _stage_minimum(f, h, m, prices) + 1e-12 * scale
    assert opened > 0 and counts.pushed > 0, (opened, vars(counts))
    closing = bdual.stage_solver(s, 8, [0], 20_000, persp)
    for prices in path[-2:] + path[:1]:
        want = _stage_minimum(f, h, m, prices)
        got = closing(h, prices, 0, None)
        assert got.closed and abs(got.best - want) <= 1e-12 * scale
        assert want - 2 * s.tol - 1e-12 * scale <= got.lower <= want + 1e-12 * scale


def _node_minimum(f, node, order, prices):
    """min over the node's schedules of f(T) + prices(T) (variables fixed in: ``chosen``;
    free: ``upper`` less ``shared``), by enumeration over a toy f on K variables."""
    K = len(order)
    fixed = [d for d in range(K) if node.chosen >> d & 1]
    free = [d for d in range(K) if node.upper[0] >> order[d] & 1 and not node.chosen >> d & 1]
    best = math.inf
    for k in range(len(free) + 1):
        for sub in itertools.combinations(free, k):
            T = fixed + list(sub)
            best = min(best, f[sum(1 << d for d in T)] + sum(prices[d] for d in T))
    return best


def test_moved_bounds_are_below_each_nodes_minimum_at_the_new_prices(rng):
    """The restart's moved bounds (a toy monotone f on 7 variables, nodes of every kind:
    prefixes, leaves, variables fixed in past the depth; base slots below and above the
    variables' ones; bounds exact at the old prices)
    are at most each node's minimum at new prices that move up, down and to 0, and equal
    it at the leaves; dropping the free variables' falls (min(0, p' - p)) breaks the first."""
    K = 7
    order = tuple(int(b) for b in rng.permutation(np.arange(2, 2 + K)))      # slot bits; the base's 0-1 and 20-21
    f = np.array([2.0 - 0.12 * bin(code).count("1") + 0.01 * rng.random() for code in range(1 << K)])   # monotone
    old = rng.uniform(0.0, 0.2, K)
    new = np.where(rng.random(K) < 0.2, 0.0, old * rng.uniform(0.2, 2.0, K))
    masks = lambda ds: (0b11 | 0b11 << 20) | sum(1 << order[d] for d in ds)
    nodes = []
    for depth in range(K + 1):
        for code in range(1 << depth):
            chosen = [d for d in range(depth) if code >> d & 1]
            extra = [[]] + [[r] for r in range(depth, K) if rng.random() < 0.3]
            for fix in extra:
                upper = masks(chosen + fix + list(range(depth, K)))
                nd = Node(0.0, 0, depth, (masks(chosen + fix),), (upper,), 0.0, sum(1 << d for d in chosen + fix),
                          exact=depth == K)
                nodes.append(nd._replace(bound=_node_minimum(f, nd, order, old)))
    leaf = Node(0.0, 0, 3, (masks([0, 2]),), (masks([0, 2]),), 0.0, 0b101, exact=True)
    nodes.append(leaf._replace(bound=_node_minimum(f, leaf, order, old)))
    # a prune's node with nothing free is no leaf: its bound may lie below its cost
    nodes.append(leaf._replace(bound=_node_minimum(f, leaf, order, old) - 0.05, exact=False))
    cover = rs.Cover((0b11 | 0b11 << 20), 0, order, old, nodes, 1)
    moved, _, leaf = rs._moved(cover, new)
    assert leaf.sum() >= 2 and (~leaf).sum() > 10
    worse = 0
    for nd, b, is_leaf in zip(nodes, moved, leaf):
        want = _node_minimum(f, nd, order, new)
        assert b <= want + 1e-12, (nd, b, want)
        if is_leaf:
            assert abs(b - want) <= 1e-12
        naive = nd.bound + sum(new[d] - old[d] for d in range(K) if nd.chosen >> d & 1)
        worse += naive > want + 1e-12
    assert worse > 0          # without the free variables' falls, some moved bound is false


def test_a_restart_that_would_reopen_most_of_its_cover_is_refused(rng):
    """restart() reopens a cover only where the nodes to reopen are at most RESTART_SHARE
    times the last search from the root's and at most ``most``: with no incumbent every node
    reopens, so a cover of 12 nodes is refused at fresh = 1 or most = 11 (nothing pushed, the
    search starts from its root) and taken at fresh = 100 and most 12 or more (all 12 pushed,
    the component open)."""
    order = (2, 3, 4)
    nodes = [Node(0.1 * k, 0, 1, (0b11 | (1 << 2 if k % 2 else 0),), (0b11 | 0b11100,), 0.0, k % 2)
             for k in range(12)]
    for fresh, most, ok in [(1, math.inf, False), (100, math.inf, True), (100, 11, False), (100, 12, True)]:
        c = single_stage(0, list(order), [0.1, 0.2, 0.3], list(order), 0b11)
        c.cover = []
        cover = rs.Cover(0b11, 0, order, np.array([0.1, 0.2, 0.3]), nodes, fresh)
        assert rs.restart(cover, c, 1e-9, iter(range(100)), most=most) is ok
        assert len(c.heap) == (12 if ok else 0) and c.closed is False
