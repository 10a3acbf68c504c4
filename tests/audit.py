"""The certificate audit: every "proven" and "exact" the solver prints is true.

A plain module (not a test file), used by ``tests/test_certificates.py`` (a fixed, seeded CI
slice) and ``bench/audit_certificates.py`` (10,000 instances, by hand).

**Instances** are small random problems built to be hard for certificates, each written as a
spelled-out ``jcco-problem/1`` file and loaded both by the library and by the independent
NumPy reference (``tests/problems.write_and_load``).  A *shape* fixes the structure and the
sizes (a fixed menu, :data:`SHAPES`, so that the library compiles few programs: it compiles
per shape); a *kind* fixes how the values are drawn (:data:`KINDS`): per-agent prices near
the value of sharing, one price for all, free agents (price 0 for some), every price 0, tiny
prices (1e-9 of the costs), huge prices, exact ties (identical agents, a price at an exact
breakpoint), a price at a breakpoint of the Pareto hull, near-singular noise covariances; a
*scale* s multiplies Q1, Q2 and the prices (every cost times s: the answer must be the same
schedule, the same proof status, bounds and costs times s).

**The truth** is the reference's brute force over every open-loop schedule
(``reference.all_schedule_costs``: the Ho-Chu static reduction solved in NumPy, no library
code), from which everything is derived here: the optimum, the optimum within a total or
per-step budget (late shares included), the least control cost c_e with at most e elements
for every e (the Pareto frontier), J*(lambda) = min_S c(S) + lambda comm(S) and its limit
min { c(S) : comm(S) = 0 }.  The control costs do not depend on the prices, so one brute
force serves every price rule of a problem (the files differ only in their prices; the
reference's parses of both are asserted to hold the same arrays); a scaled problem is brute
forced on its own file.

**The property**, one for every engine and answer: lower bound <= truth <= printed cost; the
printed cost is the cost of the printed schedule (re-costed by the reference); proven implies
printed cost == truth within ``GAP_RTOL * |cost|`` (jcco_jax/certificate.py) plus a reference
float slack of :data:`REF_RTOL` relative; a frontier marked exact has every point and piece
proven and equals the brute-force frontier at every element count and J* at every piece's
ends (and its limit); every piece's ``lower`` (at ``lambda_eval``) and ``lower_to`` (at
``lambda_to``, or the limit for the last piece; used where the field exists) are at most J*
there.  Violations are relative to |truth| and reported per (kind, engine, property); only
positive values are violations.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import pathlib
import zlib
from collections import defaultdict
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

import jcco_jax
import problems as P
import reference as R

try:                                       # the one rule for certificates (docs/certificates.md)
    from jcco_jax.certificate import GAP_RTOL
except ImportError:                        # pragma: no cover - older trees
    GAP_RTOL = 1e-9

#: the reference's float slack (relative): the library and the reference agree to 4e-15 on
#: regular problems and to 6e-13 on singular ones (docs/testing.md)
REF_RTOL = 1e-11
#: a printed cost must be its schedule's cost to this (relative to |truth|): the library
#: and the reference are two computations of the same number
COST_RTOL = 1e-9
SCALES = (1e-13, 1e-10, 1e-5, 1.0, 1e5, 1e13)
ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "examples" / "paper_example.json"


# ----------------------------------------------------------------------------- shapes and kinds


class Shape(NamedTuple):
    name: str
    structure: str                 # a named structure, "release" or "paper"
    n: int
    H: int
    dx: int = 1
    dys: Tuple[int, ...] = ()
    dus: Tuple[int, ...] = ()
    delay: int = 2
    release: Optional[Tuple[Tuple[Optional[int], ...], ...]] = None
    symmetric: bool = True         # agents (2..n for single controller / one direction) may be identical


SHAPES: Dict[str, Shape] = {s.name: s for s in [
    Shape("paper", "paper", 2, 2),
    Shape("osd-n2-H3", "one_step_delay", 2, 3),
    Shape("osd-n3-H2", "one_step_delay", 3, 2),
    Shape("osd-n2-H2-vec", "one_step_delay", 2, 2, dx=2, dys=(2, 1), dus=(1, 2)),
    Shape("odosd-n3-H2", "one_direction_one_step_delay", 3, 2),
    Shape("odosd-n2-H3-vec", "one_direction_one_step_delay", 2, 3, dx=2, dys=(1, 2)),
    Shape("sc2-n3-H2", "single_controller", 3, 2, delay=2),
    Shape("sc3-n2-H4", "single_controller", 2, 4, delay=3),
    Shape("sc2-n2-H3-vec", "single_controller", 2, 3, dx=2, dys=(2, 2), delay=2),
    Shape("tb-n2-H3", "turn_based", 2, 3, symmetric=False),
    Shape("tb-n3-H3", "turn_based", 3, 3, symmetric=False),          # 3456 schedules: the search branches
    Shape("tb-n2-H4", "turn_based", 2, 4, symmetric=False),
    Shape("sc3-n3-H3", "single_controller", 3, 3, delay=3),
    Shape("osd-n3-H3", "one_step_delay", 3, 3),
    Shape("tb-n3-H2", "turn_based", 3, 2, dx=2, symmetric=False),
    Shape("rel-n2-H3", "release", 2, 3, release=((2, None, 3), (1, 3, None)), symmetric=False),
    Shape("rel-n3-H2-vec", "release", 3, 2, dx=2, dys=(1, 2, 1), release=((None, None), (2, 2), (1, None)),
          symmetric=False),
]}

#: how the values are drawn (see the module doc)
KINDS = ("plain", "uniform", "free", "zero", "tiny", "huge", "ties", "breakpoint", "singular")


def _rng(*key) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(json.dumps(key, default=str).encode()))


def _near_singular(rng, d, scale=1.0):
    """A covariance with one eigenvalue 1e-9 of the largest (d = 1: a variance of 1e-9)."""
    if d == 1:
        return np.array([[scale * 10.0 ** rng.uniform(-9, -7)]])
    G = rng.normal(size=(d, d - 1))
    return scale * (G @ G.T / (d - 1) + 1e-9 * np.eye(d))


def shape_dict(shape: Shape, seed: int, *, ties: bool = False, singular: bool = False) -> dict:
    """The problem object of a shape (prices 0, scale 1), values drawn from ``seed``.

    As tests/problems.random_problem (a release table's B_{i,h} is zero unless agent i's
    information at h is all common at h+1), plus: ``ties``, identical agents (one column of
    B, one row block of E, one noise block and Q2 = a I + b 11' for every agent, agent 1 apart
    where the structure singles it out); ``singular``, near-singular noise covariances."""
    if shape.structure == "paper":
        d = json.loads(PAPER.read_text())
        d["communication"] = {"cost_per_element": 0.0}
        rng = _rng("paper", seed, ties, singular)
        if seed:                                        # the paper's sizes, its values perturbed
            for key in ("A", "B", "E"):
                d[key] = (np.asarray(d[key], float) * rng.uniform(0.8, 1.25, np.shape(d[key]))).tolist()
        if ties:                                        # agent 2 a copy of agent 1
            for key in ("B", "E", "Sigma_obs"):
                for h in range(len(d[key])):
                    d[key][h][1] = copy.deepcopy(d[key][h][0])
        if singular:                                    # noise variances down to 1e-9
            So = np.asarray(d["Sigma_obs"], float)
            So *= np.where(rng.random(So.shape) < 0.6, 10.0 ** rng.uniform(-9, -7, So.shape), 1.0)
            d["Sigma_obs"] = So.tolist()
            d["Sigma_0"] = (np.asarray(d["Sigma_0"], float) * 10.0 ** rng.uniform(-9, 0, (2, 1, 1))).tolist()
        return d
    rng = _rng(shape.name, seed, ties, singular)
    n, H, dx = shape.n, shape.H, shape.dx
    dys = list(shape.dys or [1] * n)
    dus = list(shape.dus or [1] * n)
    if ties:                                            # identical agents need identical sizes
        dys, dus = [dys[-1]] * n, [dus[-1]] * n
    dy, du = sum(dys), sum(dus)
    cu = np.concatenate([[0], np.cumsum(dus)]).astype(int)
    cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
    s = shape.structure
    baseline, may_control = P.baseline_and_controllers(s, n, H, delay=shape.delay, release=shape.release)
    first = 1 if s in ("single_controller", "one_direction_one_step_delay") else 0   # agents [first:] identical
    A = rng.uniform(0.6, 1.2, size=(H, dx, dx)) / np.sqrt(dx)
    B = rng.uniform(0.5, 1.2, size=(H, dx, du)) * rng.choice([-1, 1], size=(H, dx, du))
    E = rng.uniform(0.7, 1.3, size=(H, dy, dx)) * rng.choice([-1, 1], size=(H, dy, dx))
    blocks = [[None] * n for _ in range(H)]
    for h in range(H):
        for i in range(n):
            d_ = dys[i]
            near = singular and rng.random() < 0.7
            blocks[h][i] = _near_singular(rng, d_) if near else P._psd(rng, d_) + 0.5 * np.eye(d_)
    if ties:
        for h in range(H):
            for i in range(first + 1, n):
                B[h][:, cu[i]:cu[i + 1]] = B[h][:, cu[first]:cu[first + 1]]
                E[h][cy[i]:cy[i + 1]] = E[h][cy[first]:cy[first + 1]]
                blocks[h][i] = blocks[h][first]
    for h in range(1, H + 1):
        for i in range(1, n + 1):
            if not may_control(i, h):
                B[h - 1][:, cu[i - 1]:cu[i]] = 0.0
    if singular:
        S1 = _near_singular(rng, dx, 2.0)
        S0 = np.stack([_near_singular(rng, dx) if rng.random() < 0.5 else P._psd(rng, dx) + 0.3 * np.eye(dx)
                       for _ in range(H)])
    else:
        S1 = P._psd(rng, dx, scale=2.0) + 0.5 * np.eye(dx)
        S0 = np.stack([P._psd(rng, dx) + 0.3 * np.eye(dx) for _ in range(H)])
    Q1 = np.stack([P._psd(rng, dx) + 0.5 * np.eye(dx) for _ in range(H + 1)])
    if ties:        # Q2 invariant under permuting the identical agents (scalar controls: a I + b 11')
        Q2 = []
        for h in range(H):
            a, b = rng.uniform(0.8, 1.5), rng.uniform(-0.2, 0.3)
            M = a * np.eye(du)
            if all(x == 1 for x in dus):
                M[first:, first:] += b                  # a + b on the diagonal, b off it: PSD (a > 0.6 |b| n)
            Q2.append(M)
        Q2 = np.stack(Q2)
    else:
        Q2 = np.stack([P._psd(rng, du) + 0.5 * np.eye(du) for _ in range(H)])
    return {"format": "jcco-problem/1", "name": f"audit {shape.name} seed {seed}", "horizon": H, "agents": n,
            "state_dim": dx, "obs_dims": dys, "control_dims": dus, "A": A.tolist(),
            "B": [P._blocks(B[h], cu, 1) for h in range(H)], "E": [P._blocks(E[h], cy, 0) for h in range(H)],
            "Sigma_1": S1.tolist(), "Sigma_0": S0.tolist(),
            "Sigma_obs": [[blocks[h][i].tolist() for i in range(n)] for h in range(H)],
            "Q1": Q1.tolist(), "Q2": Q2.tolist(), "baseline": baseline,
            "communication": {"cost_per_element": 0.0}}


def scaled_dict(d: dict, s: float) -> dict:
    """Every cost times s: Q1, Q2 and the prices."""
    d = copy.deepcopy(d)
    d["Q1"] = (np.asarray(d["Q1"], float) * s).tolist()
    d["Q2"] = (np.asarray(d["Q2"], float) * s).tolist()
    a = d["communication"]["cost_per_element"]
    d["communication"]["cost_per_element"] = (np.asarray(a, float) * s).tolist()
    return d


def with_prices(d: dict, alpha) -> dict:
    d = copy.deepcopy(d)
    d["communication"] = {"cost_per_element": [float(a) for a in alpha]}
    return d


# ----------------------------------------------------------------------------- the truth


class Truth:
    """Every schedule of one problem file, by the reference (module doc), and what follows.

    opts: the reference's options (agent, label_time, share_time); bits (N, k); ctrl (N,);
    price (k,) per option; comm (N,); el (N,) elements; step_el (N, H) elements added per
    share time; ``row(bits)`` finds a schedule."""

    def __init__(self, problem, ctrl=None, opts=None, bits=None):
        ref = R.as_reference(problem)
        if ctrl is None:
            opts, bits, ctrl, _ = R.all_schedule_costs(ref)
        self.ref, self.opts, self.bits, self.ctrl = ref, list(opts), np.asarray(bits), np.asarray(ctrl, float)
        self.price = R.prices(ref, self.opts).astype(float)
        self.comm = self.bits @ self.price
        self.total = self.ctrl + self.comm
        dims = np.array([ref.obs_dims[i - 1] for (i, t, h) in self.opts])
        self.el = self.bits @ dims
        self.E = int(sum(ref.obs_dims[i - 1] for (i, t) in {(i, t) for (i, t, h) in self.opts}))
        self.step_el = np.stack([self.bits @ (dims * (np.array([h for (_, _, h) in self.opts]) == g))
                                 for g in range(1, ref.horizon + 1)], axis=1)
        self._rows = {b.tobytes(): j for j, b in enumerate(self.bits.astype(np.int8))}
        own = np.zeros(len(self.opts), np.int8)
        for k, (i, t, h) in enumerate(self.opts):
            own[k] = h == t
        # full sharing: every observation with an option at once
        full_row = self._rows.get(own.tobytes())
        self.full_ctrl = None if full_row is None else float(self.ctrl[full_row])
        self.no_ctrl = float(self.ctrl[self._rows[np.zeros(len(self.opts), np.int8).tobytes()]])
        self.pareto = np.array([self.ctrl[self.el <= e].min() for e in range(self.E + 1)])
        zero = self.comm == 0.0
        self.J_inf = float(self.ctrl[zero].min())
        self.breaks = breakpoints(self.ctrl, self.comm)

    # -- lookups
    def row(self, lib_bits, perm) -> Optional[int]:
        b = np.zeros(len(self.opts), np.int8)
        b[perm] = np.asarray(lib_bits).astype(np.int8)
        return self._rows.get(b.tobytes())

    def sched(self, lib_bits, perm) -> Optional["Sched"]:
        """The reference's numbers of a schedule given in the library's bit order (None: not a schedule)."""
        j = self.row(lib_bits, perm)
        if j is None:
            return None
        return Sched(float(self.ctrl[j]), float(self.comm[j]), float(self.total[j]), int(self.el[j]), self.step_el[j])

    def opt(self) -> float:
        return float(self.total.min())

    def budget(self, K=None, caps=None) -> float:
        ok = np.ones(len(self.total), bool)
        if K is not None:
            ok &= self.el <= K
        if caps is not None:
            ok &= np.all(self.step_el <= np.asarray(caps)[None], axis=1)
        return float(self.total[ok].min())

    def J(self, lam: float) -> float:
        if not math.isfinite(lam):
            return self.J_inf
        return float((self.ctrl + lam * self.comm).min())



class Sched(NamedTuple):
    ctrl: float
    comm: float
    total: float
    el: int
    step_el: np.ndarray


def breakpoints(ctrl, comm) -> List[float]:
    """The breakpoints of min_j ctrl_j + lambda comm_j over lambda >= 0 (lower envelope), ascending."""
    ctrl, comm = np.asarray(ctrl, float), np.asarray(comm, float)
    lam, out = 0.0, []
    j = int(np.lexsort((comm, ctrl))[0])
    for _ in range(len(ctrl) + 1):
        q, c = comm[j], ctrl[j]
        lower = comm < q
        if not lower.any():
            break
        cross = (ctrl[lower] - c) / (q - comm[lower])
        k = int(np.argmin(cross))
        nxt = max(float(cross[k]), lam)
        cand = np.flatnonzero(lower)[np.isclose(cross, cross[k], rtol=1e-12, atol=0)]
        j = int(cand[np.argmin(comm[cand])])
        out.append(nxt)
        lam = nxt
    return out


class SeparableTruth:
    """The truth of a one-step-delay problem too large to enumerate (n = 4, H = 5: 2^20
    schedules, too many for the reference's Ho-Chu cost per schedule).

    Under one-step delay every observation is common one step after its time, so the
    decomposition (docs/decomposition.md, eq. (3): c(S) = const + sum_h f_h(sigma_h(S)), with
    sigma_h here the time-h shares only) makes the control cost a sum over the times:
    c(S) = c(0) + sum_h g_h(S_h), g_h(T) = c(T) - c(0) for the schedule T sharing at h only.
    Every g_h comes from the reference's Ho-Chu cost of those 2^n schedules (n H 2^n QPs),
    and the sum is checked against the reference's own cost of ``checks`` random schedules
    (1e-10).  Everything else (J*, its limit and breakpoints, the frontier) is derived here.
    The same interface as :class:`Truth` (no budgets)."""

    def __init__(self, problem, checks: int = 6, seed: int = 0):
        ref = R.as_reference(problem)
        assert ref.baseline.get("structure") == "one_step_delay"
        self.ref = ref
        self.opts = R.problem_options(ref)
        H = ref.horizon
        self.price = R.prices(ref, self.opts).astype(float)
        dims = np.array([ref.obs_dims[i - 1] for (i, t, h) in self.opts])
        self.E = int(dims.sum())
        self.c0 = R.ho_chu(ref, {})[0]
        self.groups = [[k for k, o in enumerate(self.opts) if o[2] == h] for h in range(1, H + 1)]
        self.g, self.gcomm, self.gel = [], [], []
        for idx in self.groups:
            g, q, e = [], [], []
            for mask in range(1 << len(idx)):
                chosen = [idx[b] for b in range(len(idx)) if mask >> b & 1]
                g.append(R.ho_chu(ref, R.shares_of(self.opts, np.isin(np.arange(len(self.opts)), chosen)))[0]
                         - self.c0)
                q.append(float(self.price[chosen].sum()))
                e.append(int(dims[chosen].sum()))
            self.g.append(np.array(g))
            self.gcomm.append(np.array(q))
            self.gel.append(np.array(e))
        self.dims = dims
        rng = np.random.default_rng(seed)
        for _ in range(checks):                       # the sum against the reference's own cost
            b = rng.integers(0, 2, len(self.opts))
            direct = R.ho_chu(ref, R.shares_of(self.opts, b))[0]
            assert abs(self._ctrl(b) - direct) <= 1e-10 * abs(direct), (self._ctrl(b), direct)
        self.no_ctrl = self.c0
        self.full_ctrl = self.c0 + sum(float(g[-1]) for g in self.g)
        self.J_inf = self.c0 + sum(float(g[q == 0].min()) for g, q in zip(self.g, self.gcomm))
        self.breaks = sorted(set(x for g, q in zip(self.g, self.gcomm) for x in breakpoints(g, q)))
        F = np.zeros(1)
        for g, e in zip(self.g, self.gel):           # min-plus convolution of the "at most" frontiers
            f = np.array([g[e <= k].min() for k in range(int(e.max()) + 1)])
            F = np.array([min(F[min(a, len(F) - 1)] + f[k - a] for a in range(max(0, k - len(f) + 1), k + 1))
                          for k in range(len(F) + len(f) - 1)])
        self.pareto = self.c0 + F

    def _masks(self, b):
        return [sum(int(b[k]) << j for j, k in enumerate(idx)) for idx in self.groups]

    def _ctrl(self, b) -> float:
        return self.c0 + sum(float(g[m]) for g, m in zip(self.g, self._masks(b)))

    def sched(self, lib_bits, perm) -> Optional["Sched"]:
        b = np.zeros(len(self.opts), int)
        b[perm] = np.asarray(lib_bits).astype(int)
        ctrl = self._ctrl(b)
        comm = float(b @ self.price)
        step = np.array([int(self.dims[idx] @ b[idx]) for idx in self.groups])
        return Sched(ctrl, comm, ctrl + comm, int(b @ self.dims), step)

    def J(self, lam: float) -> float:
        if not math.isfinite(lam):
            return self.J_inf
        return self.c0 + sum(float((g + lam * q).min()) for g, q in zip(self.g, self.gcomm))

    def opt(self) -> float:
        return self.J(1.0)


# ----------------------------------------------------------------------------- cases


class Case(NamedTuple):
    """One problem of the audit: its spec, the library's problem, the truth, the bit map."""

    shape: str
    kind: str
    seed: int
    scale: float
    problem: Any
    truth: Truth
    perm: np.ndarray          # library option k -> reference option perm[k]
    info: Any
    dict_: dict


_TRUTH_CACHE: Dict[str, Tuple] = {}


def _ctrl_of(d: dict, p):
    """(opts, bits, ctrl) of the problem file's matrices (prices do not matter), cached by the
    file's text without its prices."""
    key = {k: v for k, v in d.items() if k not in ("communication", "name")}
    h = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()
    hit = _TRUTH_CACHE.get(h)
    if hit is None:
        opts, bits, ctrl, _ = R.all_schedule_costs(R.as_reference(p))
        hit = (opts, bits, ctrl, R.as_reference(p).params)
        _TRUTH_CACHE[h] = hit
    else:                                       # the same arrays, read by the reference from this file
        for a, b in zip(hit[3], R.as_reference(p).params):
            assert np.array_equal(a, b)
    return hit[:3]


def kind_prices(kind: str, rng, truth0: Truth) -> np.ndarray:
    """Per-agent prices (per element) of a kind, from the price-free brute force ``truth0``."""
    n = truth0.ref.agents
    ctrl = truth0.ctrl
    gap = max(float(ctrl.max() - ctrl.min()), 1e-300)       # the value of sharing everything
    E = max(truth0.E, 1)
    cbar = float(np.mean(ctrl))
    u = rng.uniform(0.1, 2.0, n)
    if kind in ("plain", "singular"):
        return u * gap / E
    if kind == "uniform":
        return np.full(n, u[0] * gap / E)
    if kind == "free":
        free = rng.permutation(n)[: rng.integers(1, n)]     # a nonempty proper subset
        a = u * gap / E
        a[free] = 0.0
        return a
    if kind == "zero":
        return np.zeros(n)
    if kind == "tiny":
        return u * 1e-9 * cbar
    if kind == "huge":
        return u * 1e6 * cbar
    if kind in ("ties", "breakpoint"):
        # one price per element at an exact tie between two Pareto points (lambda = 1 is a breakpoint
        # of the hull of (e, c_e) where they are consecutive hull vertices)
        c = truth0.pareto
        es = [e for e in range(1, len(c)) if c[e] < c[e - 1]]
        if not es:
            return np.zeros(n)
        e_b = es[rng.integers(len(es))]
        e_a = int(max([0] + [e for e in es if e < e_b and rng.random() < 0.5]))
        return np.full(n, (c[e_a] - c[e_b]) / (e_b - e_a))
    raise ValueError(kind)


def make_case(shape: str, kind: str, seed: int, scale: float = 1.0) -> Case:
    """The audit problem (shape, kind, seed, scale): prices drawn from the kind's rule on the
    price-free brute force at scale 1, then every cost times ``scale``."""
    sh = SHAPES[shape]
    d0 = shape_dict(sh, seed, ties=kind == "ties" and sh.symmetric, singular=kind == "singular")
    p0 = P.write_and_load(d0)
    opts, bits, ctrl = _ctrl_of(d0, p0)
    truth0 = Truth(p0, ctrl, opts, bits)
    alpha = kind_prices(kind, _rng("prices", shape, kind, seed), truth0)
    d = with_prices(d0, alpha)
    if scale != 1.0:
        d = scaled_dict(d, scale)
    p = P.write_and_load(d)
    opts, bits, ctrl = _ctrl_of(d, p)
    truth = Truth(p, ctrl, opts, bits)
    info = jcco_jax.compile_structure(p)
    index = {tuple(o): k for k, o in enumerate(truth.opts)}
    lib = [(o.agent, o.label_time, o.share_time) for o in info.options]
    assert sorted(lib) == sorted(index), "the library's options are not the reference's"
    perm = np.array([index[o] for o in lib])
    return Case(shape, kind, seed, scale, p, truth, perm, info, d)


def case_from_dict(d: dict, shape="custom", kind="custom", seed=0, scale=1.0, separable=False) -> Case:
    """A case of a given problem object; ``separable``: the truth of :class:`SeparableTruth`
    (one-step delay past the brute force)."""
    p = P.write_and_load(d)
    if separable:
        truth = SeparableTruth(p)
    else:
        opts, bits, ctrl = _ctrl_of(d, p)
        truth = Truth(p, ctrl, opts, bits)
    info = jcco_jax.compile_structure(p)
    index = {tuple(o): k for k, o in enumerate(truth.opts)}
    perm = np.array([index[(o.agent, o.label_time, o.share_time)] for o in info.options])
    return Case(shape, kind, seed, scale, p, truth, perm, info, d)


# ----------------------------------------------------------------------------- the checker


class Violation(NamedTuple):
    kind: str
    shape: str
    seed: int
    scale: float
    engine: str
    prop: str
    value: float          # relative to |truth|; > 0 is a violation
    detail: str

    def __str__(self):
        return (f"[{self.prop}] kind={self.kind} shape={self.shape} seed={self.seed} scale={self.scale:g} "
                f"engine={self.engine}: violation {self.value:.3e} ({self.detail})")


class Audit:
    """Counts instances per (kind, engine) and per (shape, engine), the largest value of every
    property per (kind, engine, property) (<= 0: holds), and keeps every violation."""

    def __init__(self, keep: int = 10_000):
        self.instances: Dict[Tuple[str, str], int] = defaultdict(int)
        self.shapes: Dict[Tuple[str, str], int] = defaultdict(int)
        self.checks: Dict[Tuple[str, str, str], int] = defaultdict(int)
        self.worst: Dict[Tuple[str, str, str], float] = {}
        self.worst_prop: Dict[str, Tuple[float, Optional[Violation]]] = {}
        self.violations: List[Violation] = []
        self.errors: List[str] = []
        #: one-line "numerical failure: ..." refusals (honest: no number printed), per (kind, engine)
        self.refusals: Dict[Tuple[str, str], int] = defaultdict(int)
        self.keep = keep

    def count(self, case: Case, engine: str):
        self.instances[(case.kind, engine)] += 1
        self.shapes[(case.shape, engine)] += 1

    def check(self, case: Case, engine: str, prop: str, value: float, detail: str = ""):
        value = float(value) if value is not None and not (isinstance(value, float) and math.isnan(value)) \
            else math.inf
        key = (case.kind, engine, prop)
        self.checks[key] += 1
        self.worst[key] = max(self.worst.get(key, -math.inf), value)
        v = Violation(case.kind, case.shape, case.seed, case.scale, engine, prop, value, detail)
        if value > self.worst_prop.get(prop, (-math.inf, None))[0]:
            self.worst_prop[prop] = (value, v)
        if value > 0 and len(self.violations) < self.keep:
            self.violations.append(v)

    def error(self, case: Case, engine: str, exc: BaseException):
        msg = str(exc)
        if isinstance(exc, jcco_jax.ProblemError) and msg.startswith("numerical failure:") and "\n" not in msg:
            self.refusals[(case.kind, engine)] += 1     # the library said it cannot trust its numbers
            return
        self.errors.append(f"kind={case.kind} shape={case.shape} seed={case.seed} scale={case.scale:g} "
                           f"engine={engine}: {type(exc).__name__}: {exc}")

    def merge(self, other: "Audit"):
        for k, v in other.instances.items():
            self.instances[k] += v
        for k, v in other.shapes.items():
            self.shapes[k] += v
        for k, v in other.refusals.items():
            self.refusals[k] += v
        for k, v in other.checks.items():
            self.checks[k] += v
        for k, v in other.worst.items():
            self.worst[k] = max(self.worst.get(k, -math.inf), v)
        for k, (v, viol) in other.worst_prop.items():
            if v > self.worst_prop.get(k, (-math.inf, None))[0]:
                self.worst_prop[k] = (v, viol)
        self.violations += other.violations
        self.errors += other.errors

    def summary(self) -> str:
        return "\n".join(str(v) for v in self.violations[:40]) + \
            ("" if not self.errors else "\nerrors:\n" + "\n".join(self.errors[:20]))


def _json_lower(b: dict) -> float:
    """A JSON bound's lower (null: no bound, -inf)."""
    return -math.inf if b.get("lower") is None else float(b["lower"])


def _fmt(x):
    return "None" if x is None else f"{float(x):.12g}"


class _Checker:
    """The property on one case, one engine's answer at a time."""

    def __init__(self, audit: Audit, case: Case, engine: str):
        self.a, self.c, self.e = audit, case, engine
        self.t = case.truth

    def put(self, prop, value, detail=""):
        self.a.check(self.c, self.e, prop, value, detail)

    def rel(self, x, truth):
        return float(x) / max(abs(float(truth)), 1e-300)

    # -- one optimum: lower <= truth <= cost, proven => cost == truth, the schedule attains the cost
    def bound(self, what: str, truth: float, cost: float, lower: Optional[float], proven: bool,
              prefix: str = ""):
        lo = cost if lower is None else lower
        d = f"{what}: truth {_fmt(truth)} cost {_fmt(cost)} lower {_fmt(lower)} proven {proven}"
        self.put(prefix + "lower<=truth", self.rel(lo - truth, truth) - REF_RTOL
                 if math.isfinite(lo) or lo == -math.inf else math.inf, d)
        self.put(prefix + "truth<=cost", self.rel(truth - cost, truth) - REF_RTOL, d)
        if proven:
            self.put(prefix + "proven=>optimal", self.rel(cost - truth - GAP_RTOL * abs(cost), truth) - REF_RTOL, d)
            self.put(prefix + "proven=>certified", self.rel(cost - lo - GAP_RTOL * abs(cost), truth), d)

    def attained(self, what: str, bits, control: float, total: Optional[float] = None, scale_truth=None):
        """The printed costs are the reference's costs of the printed schedule."""
        j = self.t.sched(bits, self.c.perm)
        ref = scale_truth if scale_truth is not None else self.t.opt()
        if j is None:
            self.put("schedule valid", math.inf, f"{what}: bits {list(map(int, bits))} are not a schedule")
            return None
        self.put("cost=schedule's", self.rel(abs(control - j.ctrl), ref) - COST_RTOL,
                 f"{what}: printed control {_fmt(control)}, the reference's {_fmt(j.ctrl)}")
        if total is not None:
            self.put("cost=schedule's", self.rel(abs(total - j.total), ref) - COST_RTOL,
                     f"{what}: printed total {_fmt(total)}, the reference's {_fmt(j.total)}")
        return j

    def search(self, what: str, res, truth: float, K=None, caps=None):
        """A SearchResult: its bound, its schedule, its feasibility, its no/full sharing costs."""
        lower = res.lower_bound
        self.bound(what, truth, res.best_total, lower, bool(res.proven_optimal))
        j = self.attained(what, res.best_bits, res.best_control, res.best_total, truth)
        if j is not None and (K is not None or caps is not None):
            ok = (K is None or j.el <= K) and (caps is None or np.all(j.step_el <= caps))
            self.put("feasible", 0.0 if ok else math.inf, f"{what}: elements {j.el} per step {list(j.step_el)}")
        if res.no_sharing_control is not None:
            self.put("no sharing cost", self.rel(abs(res.no_sharing_control - self.t.no_ctrl), truth)
                     - COST_RTOL, f"{what}: printed {_fmt(res.no_sharing_control)}, the reference's "
                     f"{_fmt(self.t.no_ctrl)}")
        if res.full_sharing_control is not None and self.t.full_ctrl is not None:
            self.put("full sharing cost", self.rel(abs(res.full_sharing_control - self.t.full_ctrl), truth)
                     - COST_RTOL, f"{what}: printed {_fmt(res.full_sharing_control)}, the reference's "
                     f"{_fmt(self.t.full_ctrl)}")

    def bound_json(self, what: str, res, truth: float):
        from jcco_jax.answers import bound_json
        b = bound_json(res)
        lower = _json_lower(b)
        self.bound(what + " (bound_json)", truth, res.best_total, lower, bool(b["proven_optimal"]), "json ")
        if b.get("gap") is not None and math.isfinite(lower):
            want = max(res.best_total - lower, 0.0) / abs(res.best_total) if res.best_total else 0.0
            self.put("json gap", abs(b["gap"] - want) - 1e-12 * max(1.0, want),
                     f"{what}: gap {b['gap']} for lower {lower} total {res.best_total}")

    def report(self, what: str, sol, truth: float):
        """The text report says "(proven optimal)" only where the JSON answer does, and then truly."""
        from jcco_jax.answers import bound_json, solution_report
        text = solution_report(sol)
        says = "(proven optimal)" in text
        js = bool(bound_json(sol.search)["proven_optimal"])
        self.put("report=json", 0.0 if says == js else math.inf,
                 f"{what}: the report says proven {says}, the JSON {js}")
        if says:
            self.put("report proven=>optimal",
                     self.rel(sol.total_cost - truth - GAP_RTOL * abs(sol.total_cost), truth) - REF_RTOL,
                     f"{what}: the report proves {_fmt(sol.total_cost)}, the truth {_fmt(truth)}")

    # -- the frontier
    def frontier(self, what: str, fr):
        t = self.t
        E = t.E
        pts = list(fr.points)
        ref = max(abs(t.pareto.min()), 1e-300)
        # shape: ascending elements, strictly decreasing control, elements 0 first
        ok = (len(pts) > 0 and pts[0].elements == 0 and all(a.elements < b.elements and a.control_cost > b.control_cost
                                                           for a, b in zip(pts, pts[1:])))
        self.put("points shape", 0.0 if ok else math.inf,
                 f"{what}: {[(p.elements, p.control_cost) for p in pts]}")
        for p in pts:
            e = int(p.elements)
            truth = float(t.pareto[min(e, E)])
            d = f"{what}: point e={e}"
            self.bound(d, truth, p.control_cost, p.lower, bool(p.proven_optimal))
            j = self.attained(d, p.bits, p.control_cost, None, truth)
            if j is not None:
                self.put("feasible", 0.0 if j.el <= e else math.inf, f"{d}: its schedule has {j.el} elements")
        # the claimed frontier c_e (the last point with at most e elements) at every e
        claimed = []
        for e in range(E + 1):
            cs = [p.control_cost for p in pts if p.elements <= e]
            claimed.append(min(cs) if cs else math.inf)
        if getattr(fr, "points_complete", False):
            # "every element count between two points is proven to have the first's least control cost"
            for e in range(E + 1):
                self.put("complete=>frontier", self.rel(abs(claimed[e] - t.pareto[e]) - GAP_RTOL * abs(claimed[e]),
                                                        t.pareto[e]) - REF_RTOL,
                         f"{what}: points_complete, c_{e} claimed {_fmt(claimed[e])}, truth {_fmt(t.pareto[e])}")
        if fr.exact:
            self.put("exact=>all proven", 0.0 if all(p.proven_optimal for p in pts) and
                     all(q.proven_optimal for q in fr.envelope) else math.inf,
                     f"{what}: points {[p.proven_optimal for p in pts]} "
                     f"pieces {[q.proven_optimal for q in fr.envelope]}")
            for e in range(E + 1):
                self.put("exact=>frontier", self.rel(abs(claimed[e] - t.pareto[e]) - GAP_RTOL * abs(claimed[e]),
                                                     t.pareto[e]) - REF_RTOL,
                         f"{what}: c_{e} claimed {_fmt(claimed[e])}, truth {_fmt(t.pareto[e])}")
        self.put("no sharing cost", self.rel(abs(fr.no_sharing_control - t.no_ctrl), ref) - COST_RTOL,
                 f"{what}: printed {_fmt(fr.no_sharing_control)}")
        if t.full_ctrl is not None:
            self.put("full sharing cost", self.rel(abs(fr.full_sharing_control - t.full_ctrl), ref)
                     - COST_RTOL, f"{what}: printed {_fmt(fr.full_sharing_control)}")
        self.envelope(what, fr)

    def envelope(self, what: str, fr):
        t = self.t
        env = list(fr.envelope)
        ok = (len(env) > 0 and env[0].lambda_from == 0.0 and env[-1].lambda_to == math.inf
              and all(a.lambda_to == b.lambda_from for a, b in zip(env, env[1:]))
              and all(a.lambda_from < a.lambda_to for a in env))
        self.put("envelope shape", 0.0 if ok else math.inf,
                 f"{what}: {[(q.lambda_from, q.lambda_to) for q in env]}")
        last_break = t.breaks[-1] if t.breaks else 0.0
        for k, q in enumerate(env):
            d = f"{what}: piece {k} [{q.lambda_from:.6g}, {q.lambda_to:.6g}] line {q.control_cost:.12g} + " \
                f"lambda {q.communication_cost:.6g}"
            j = self.attained(d, q.bits, q.control_cost, None, t.J(q.lambda_from))
            if j is not None:
                diff = abs(q.communication_cost - j.comm)
                self.put("cost=schedule's", 0.0 if diff == 0 else diff / max(abs(j.comm), 1e-300) - 1e-12,
                         f"{d}: printed comm {_fmt(q.communication_cost)}, the reference's {_fmt(j.comm)}")
            lam = q.lambda_eval
            Jl = t.J(lam)
            self.put("lower<=truth", self.rel(q.lower - Jl, Jl) - REF_RTOL,
                     f"{d}: lower {_fmt(q.lower)} at lambda {lam:.6g}, J* there {_fmt(Jl)}")
            lower_to = getattr(q, "lower_to", None)
            if lower_to is not None:
                Jt = t.J(q.lambda_to)
                self.put("lower_to<=truth", self.rel(lower_to - Jt, Jt) - REF_RTOL,
                         f"{d}: lower_to {_fmt(lower_to)}, J* at lambda_to {_fmt(Jt)}")
            if q.proven_optimal:
                # the printed bounds must prove it by the rule (jcco_jax/certificate.py)
                at = q.control_cost + lam * q.communication_cost
                self.put("proven=>certified", self.rel(at - q.lower - GAP_RTOL * abs(at), Jl),
                         f"{d}: proven with lower {_fmt(q.lower)} at lambda {lam:.6g}, the line {_fmt(at)}")
                if lower_to is not None and math.isfinite(q.lambda_to):
                    # (the last piece needs only its left end: J* is nondecreasing and at most its constant)
                    end = q.control_cost + q.lambda_to * q.communication_cost
                    self.put("proven=>certified", self.rel(end - lower_to - GAP_RTOL * abs(end), t.J(q.lambda_to)),
                             f"{d}: proven with lower_to {_fmt(lower_to)}, the line at lambda_to {_fmt(end)}")
                lams = [q.lambda_from]
                if math.isfinite(q.lambda_to):
                    lams += [0.5 * (q.lambda_from + q.lambda_to), q.lambda_to]
                else:
                    lams += [2.0 * max(q.lambda_from, last_break) + 1.0, 10.0 * max(q.lambda_from, last_break) + 1.0]
                for lm in lams:
                    line = q.control_cost + lm * q.communication_cost
                    Jl = t.J(lm)
                    self.put("proven=>optimal", self.rel(line - Jl - GAP_RTOL * abs(line), Jl) - REF_RTOL,
                             f"{d}: at lambda {lm:.6g} the piece says {_fmt(line)}, J* = {_fmt(Jl)}")
                if not math.isfinite(q.lambda_to):
                    self.put("proven=>optimal", math.inf if q.communication_cost > 0 else
                             self.rel(q.control_cost - t.J_inf - GAP_RTOL * abs(q.control_cost), t.J_inf) - REF_RTOL,
                             f"{d}: the last piece against lim J* = {_fmt(t.J_inf)}")

    def frontier_json(self, what: str, fr):
        from jcco_jax.answers import frontier_json
        js = frontier_json(self.c.info, fr, "audit")
        t = self.t
        self.put("json exact", 0.0 if bool(js["exact"]) == bool(fr.exact) else math.inf, what)
        for p in js["points"]:
            e = int(p["elements"])
            truth = float(t.pareto[min(e, t.E)])
            self.bound(f"{what} json point e={e}", truth, p["control_cost"], _json_lower(p["bound"]),
                       bool(p["bound"]["proven_optimal"]), "json ")
        for k, q in enumerate(js["envelope"]):
            lam = q["bound"]["lambda"]
            at = q["control_cost"] + lam * q["communication_cost"]
            self.bound(f"{what} json piece {k} at lambda {lam:.6g}", t.J(lam), at, _json_lower(q["bound"]),
                       bool(q["bound"]["proven_optimal"]), "json ")
            lt = q["bound"].get("lower_to")
            if lt is not None:
                hi = math.inf if q["lambda_to"] is None else q["lambda_to"]
                Jt = t.J(hi)
                self.put("json lower_to<=truth", self.rel(lt - Jt, Jt) - REF_RTOL,
                         f"{what} json piece {k}: lower_to {_fmt(lt)}, J* at lambda_to {_fmt(Jt)}")
            if js["exact"]:
                self.put("json exact=>all proven", 0.0 if q["bound"]["proven_optimal"] else math.inf, what)


# ----------------------------------------------------------------------------- engines


def _budgets(case: Case) -> List[int]:
    """0, every element count, and one past them all (= no budget)."""
    return list(range(case.truth.E + 2))


def _caps(case: Case, rng) -> List[List[int]]:
    H = case.truth.ref.horizon
    return [[0] * H, [1] * H, [int(x) for x in rng.integers(0, 3, H)]]


def run_engine(audit: Audit, case: Case, engine: str, rng=None, json_too: bool = True):
    """Run one engine (a name of :data:`ENGINES`) on the case and check every answer.  Returns
    what the units check compares (a list of (label, bits, cost, lower, proven))."""
    from jcco_jax.search.frontier import budget_search
    rng = rng if rng is not None else _rng("engine", case.shape, case.kind, case.seed, engine)
    ck = _Checker(audit, case, engine)
    t, p = case.truth, case.problem
    out = []
    fam, _, arg = engine.partition(":")
    if engine not in ENGINES + EXTRA_ENGINES:
        raise ValueError(f"unknown engine {engine!r}")
    try:
        if fam == "solve":
            audit.count(case, engine)
            method, _, tl = arg.partition("-time")
            sol = jcco_jax.solve(p, method=method, policy=False, **({"time_limit": float(tl)} if tl else {}))
            ck.search(engine, sol.search, t.opt())
            ck.attained(engine + " (Solution)", sol.bits, sol.control_cost, sol.total_cost, t.opt())
            if json_too:
                ck.bound_json(engine, sol.search, t.opt())
                ck.report(engine, sol, t.opt())
            out.append(("solve", sol.bits, sol.total_cost, sol.search.lower_bound, sol.search.proven_optimal))
        elif fam == "bounded_search":
            audit.count(case, engine)
            kw = {"default": dict(time_limit=30.0), "time0": dict(time_limit=0.0),
                  "time1e-3": dict(time_limit=1e-3), "gap0.5": dict(gap=0.5, time_limit=30.0),
                  "gap1e-3": dict(gap=1e-3, time_limit=30.0), "gap1e-3-time0": dict(gap=1e-3, time_limit=0.0),
                  "time0.01": dict(time_limit=0.01), "nodes1": dict(max_nodes=1, time_limit=30.0),
                  "nodes8": dict(max_nodes=8, time_limit=30.0),
                  "perspective": dict(perspective=True, time_limit=30.0),
                  "no-perspective": dict(perspective=False, time_limit=30.0)}[arg]
            res, stats = jcco_jax.bounded_search(p, progress=False, **kw)
            ck.search(f"{engine} (stopped: {stats.stopped})", res, t.opt())
            if "gap" in kw:
                ok = res.proven_optimal or stats.stopped != "gap" or \
                    res.best_total - res.lower_bound <= kw["gap"] * abs(res.best_total) * (1 + 1e-12)
                ck.put("gap stop honest", 0.0 if ok else math.inf,
                       f"{engine}: stopped at gap with lower {res.lower_bound} total {res.best_total}")
            if json_too:
                ck.bound_json(engine, res, t.opt())
            out.append(("bounded", res.best_bits, res.best_total, res.lower_bound, res.proven_optimal))
        elif fam == "frontier":
            audit.count(case, engine)
            method, _, tl = arg.partition("-time")
            fr = jcco_jax.frontier(p, method=method, progress=False,
                                   time_limit=float(tl) if tl else (30.0 if method == "bounded" else None))
            ck.frontier(engine, fr)
            if json_too:
                ck.frontier_json(engine, fr)
            out.append(("frontier", None, {"points": [(q.elements, q.control_cost) for q in fr.points],
                                           "envelope": [(q.lambda_from, q.lambda_to, q.control_cost,
                                                         q.communication_cost) for q in fr.envelope]},
                        None, fr.exact))
        elif fam == "budget":
            method, _, tl = arg.partition("-time")
            for K in _budgets(case):
                audit.count(case, engine)
                res = budget_search(p, budget=K, method=method, progress=False,
                                    time_limit=float(tl) if tl else (30.0 if method == "bounded" else None))
                ck.search(f"{engine} K={K}", res, t.budget(K=K), K=K)
                if json_too:
                    ck.bound_json(f"{engine} K={K}", res, t.budget(K=K))
                out.append((f"budget {K}", res.best_bits, res.best_total, res.lower_bound, res.proven_optimal))
        elif fam == "per_step":
            method, _, tl = arg.partition("-time")
            for caps in _caps(case, rng):
                for K in (None, int(rng.integers(0, t.E + 1))):
                    audit.count(case, engine)
                    res = budget_search(p, budget=K, budget_per_step=caps, method=method, progress=False,
                                        time_limit=float(tl) if tl else (30.0 if method == "bounded" else None))
                    ck.search(f"{engine} caps={caps} K={K}", res, t.budget(K=K, caps=caps), K=K, caps=np.array(caps))
                    out.append((f"per step {caps} {K}", res.best_bits, res.best_total, res.lower_bound,
                                res.proven_optimal))
        elif fam == "closed_loop":
            audit.count(case, engine)
            r = jcco_jax.closed_loop_solve(p)
            truth = t.opt()
            # both are exact claims (the closed-loop optimum is the open-loop one, docs/closed_loop.md)
            ck.bound(engine + " open-loop optimum", truth, r.open_loop_total, r.open_loop_total, True)
            ck.bound(engine + " closed-loop optimum", truth, r.total_cost, r.total_cost, True)
            j = t.sched(r.bits, case.perm)
            if j is None:
                ck.put("schedule valid", math.inf, f"{engine}: bits {list(r.bits)}")
            else:
                ck.put("cost=schedule's", ck.rel(abs(r.total_cost - j.total), truth) - COST_RTOL,
                       f"{engine}: printed {_fmt(r.total_cost)}, the reference's {_fmt(j.total)} for its schedule")
        elif fam == "relax":
            audit.count(case, engine)
            r = jcco_jax.relax_search(p, steps=20, restarts=2)
            truth = t.opt()
            for lab, bits, tot in (("rounded", r.rounded_bits, r.rounded_total),
                                   ("improved", r.improved_bits, r.improved_total)):
                j = t.sched(bits, case.perm)
                if j is None:
                    ck.put("schedule valid", math.inf, f"{engine} {lab}")
                    continue
                ck.put("cost=schedule's", ck.rel(abs(tot - j.total), truth) - COST_RTOL,
                       f"{engine} {lab}: printed {_fmt(tot)}, the reference's {_fmt(j.total)}")
                ck.put("truth<=cost", ck.rel(truth - tot, truth) - REF_RTOL, f"{engine} {lab}")
    except Exception as exc:           # a refusal is not a false certificate; it is reported
        audit.error(case, engine, exc)
        return None
    return out


#: every engine and stop rule the audit runs (``family:argument``)
ENGINES = (
    "solve:exhaustive", "solve:decomposition", "solve:bounded", "solve:bounded-time0",
    "bounded_search:default", "bounded_search:time0", "bounded_search:time1e-3", "bounded_search:time0.01",
    "bounded_search:gap0.5", "bounded_search:gap1e-3", "bounded_search:gap1e-3-time0", "bounded_search:nodes1",
    "bounded_search:nodes8", "bounded_search:perspective", "bounded_search:no-perspective",
    "frontier:exhaustive", "frontier:decomposition", "frontier:bounded", "frontier:bounded-time1e-3",
    "budget:exhaustive", "budget:decomposition", "budget:bounded", "budget:bounded-time1e-3",
    "per_step:exhaustive", "per_step:decomposition", "per_step:bounded",
    "closed_loop",
)
#: engines run only when asked for (the relaxation compiles its gradient programs: slow)
EXTRA_ENGINES = ("relax",)
#: engines whose answer does not depend on the clock (compared across units)
DETERMINISTIC = tuple(e for e in ENGINES if "time" not in e
                      # these split a time limit into slices of about a second per bounded search:
                      # a recompile under load (after a cache clear) may change what one slice proves
                      and e not in ("frontier:bounded", "budget:bounded", "per_step:bounded"))


def check_units(audit: Audit, base: Case, scaled: Case, engine: str, a, b):
    """The same schedule (its cost: ties may pick another of equal cost), the same proof status,
    costs and bounds times s."""
    s = scaled.scale / base.scale
    ck = _Checker(audit, scaled, engine)
    if a is None or b is None:
        return
    for (la, ba, ca, loa, pa), (lb, bb, cb, lob, pb) in zip(a, b):
        d = f"{engine} {la}: scale {s:g}"
        if isinstance(ca, dict):          # a frontier: the same points, the same function J*(lambda)
            pa_, pb_ = ca["points"], cb["points"]
            tol = GAP_RTOL + REF_RTOL
            ok = [e for e, _ in pa_] == [e for e, _ in pb_]
            worst = max([abs(x * s - y) / abs(y) for (_, x), (_, y) in zip(pa_, pb_)] + [0.0])
            ck.put("units: same answer", (worst - tol) if ok else math.inf,
                   f"{d}: points at scale 1 {[(e, _fmt(x)) for e, x in pa_]}, at scale s (divided by s) "
                   f"{[(e, _fmt(y / s)) for e, y in pb_]}")

            def value(env, lam):
                lo, hi, c, q = next(p for p in env if p[0] <= lam <= p[1])
                return c + lam * q
            ea, eb = ca["envelope"], cb["envelope"]
            grid = sorted({x for p in ea + eb for x in p[:2] if math.isfinite(x)})
            grid = grid + [0.5 * (a + b) for a, b in zip(grid, grid[1:])] + [2.0 * grid[-1] + 1.0]
            worst, at = 0.0, None
            for lam in grid:
                va, vb = value(ea, lam) * s, value(eb, lam)
                if abs(va - vb) / abs(vb) > worst:
                    worst, at = abs(va - vb) / abs(vb), (lam, va / s, vb / s)
            ck.put("units: same answer", worst - tol,
                   f"{d}: J*(lambda) at scale 1 and at scale s (divided by s) differ at {at}")
            ck.put("units: same proof status", 0.0 if pa == pb else math.inf, f"{d}: exact {pa} vs {pb}")
            continue
        ja, jb = base.truth.sched(ba, base.perm), scaled.truth.sched(bb, scaled.perm)
        if ja is None or jb is None:
            continue
        ta, tb = ja.total * s, jb.total
        ck.put("units: same schedule cost", abs(ta - tb) / abs(tb) - GAP_RTOL - REF_RTOL,
               f"{d}: schedule's total at scale 1 times s {_fmt(ta)}, at scale s {_fmt(tb)}")
        ck.put("units: same proof status", 0.0 if bool(pa) == bool(pb) else math.inf,
               f"{d}: proven {pa} at scale 1, {pb} at scale s")
        loa = ca if loa is None else loa
        lob = cb if lob is None else lob
        ck.put("units: bound times s", abs(loa * s - lob) / abs(tb) - 2 * GAP_RTOL - REF_RTOL,
               f"{d}: lower at scale 1 times s {_fmt(loa * s)}, at scale s {_fmt(lob)}")


def audit_case(audit: Audit, shape: str, kind: str, seed: int, engines: Sequence[str],
               scales: Sequence[float] = (1.0,), on_instance: Optional[Callable[[], None]] = None):
    """Run ``engines`` on the case at scale 1 and at every other scale of ``scales`` (with the
    units check against scale 1 for the deterministic engines)."""
    base = make_case(shape, kind, seed, 1.0)
    first = {}
    for e in engines:
        first[e] = run_engine(audit, base, e)
        if on_instance:
            on_instance()
    for s in scales:
        if s == 1.0:
            continue
        sc = make_case(shape, kind, seed, s)
        for e in engines:
            out = run_engine(audit, sc, e)
            if on_instance:
                on_instance()
            if e in DETERMINISTIC:
                check_units(audit, base, sc, e, first[e], out)
    return audit

