"""Independent exact reference: the Ho-Chu static reduction, solved as a convex QP in NumPy.

Under partial nestedness the optimal linear team strategy of a fixed schedule can be found
by writing each U_{i,h} as a linear function G of the *zero-control* observations
Y^0_{j,t} in agent i's information at h, and minimising the (convex, quadratic) expected
cost over the gains.  Nothing here uses the library's code, its parse included: :func:`parse_problem` reads a
``jcco-problem/1`` file (its JSON text, with Python's ``json`` module) into a
:class:`RefProblem` by the definitions of docs/format.md (the format contract), and the release
table, the sharing options and the schedules are derived here from the same definitions.
:func:`file_error` decides, from the text alone, whether a file is valid (the spec's format
and the paper's conditions: partial nestedness, Assumptions 2 and 3, as
jcco_jax/structure.py states them), for the fuzz.

Every function below takes a :class:`RefProblem`, or a library ``Problem`` that
tests/problems.py (or the ``paper`` fixture) loaded from a file it wrote: :func:`register`
records that object with the reference's own parse of the same file, and
:func:`as_reference` returns it.  Only a library problem the tests built in memory (not
from a file, e.g. ``p._replace(alpha=...)``) falls back to its own fields.

Also here: :func:`policy_cost`, the exact cost of an observation-form strategy;
:func:`closed_loop_costs`, an evaluator of *closed-loop* communication rules (messages that
depend on the common estimate) on the true system, sample by sample, with the team-optimal
controls of the realised message history (dense Gaussian conditioning on the primitive
randomness, a centralized Riccati recursion written here); and
:func:`dense_belief_covariance`.
"""

from __future__ import annotations

import itertools
import json
import math
import pathlib
from fractions import Fraction
from typing import Any, NamedTuple, Optional

import numpy as np


# ----------------------------------------------------------------------------- the problem file, read here

FORMAT = "jcco-problem/1"
STRUCTURES = ("one_step_delay", "one_direction_one_step_delay", "single_controller", "turn_based")
_REQUIRED = ("format", "horizon", "agents", "state_dim", "obs_dims", "control_dims", "A", "B", "E",
             "Sigma_1", "Sigma_0", "Sigma_obs", "Q1", "Q2", "baseline", "communication")
SYM_RTOL = 1e-9       # symmetric / PSD up to float64 rounding: 1e-9 of the largest entry


class FileError(ValueError):
    """The file breaks the spec (``kind`` "format") or the paper's conditions ("conditions")."""

    def __init__(self, msg, kind="format"):
        super().__init__(msg)
        self.kind = kind


class RefParams(NamedTuple):
    """Joint arrays: A (H, dx, dx), B (H, dx, du), E (H, dy, dx), Sigma_1 (dx, dx), Sigma_0 (H, dx, dx),
    Sigma_obs (H, dy, dy) block diagonal, Q1 (H+1, dx, dx), Q2 (H, du, du)."""

    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    Sigma_1: np.ndarray
    Sigma_0: np.ndarray
    Sigma_obs: np.ndarray
    Q1: np.ndarray
    Q2: np.ndarray


class RefProblem(NamedTuple):
    """A problem as the reference reads it from the file (attribute names as the library's)."""

    name: str
    horizon: int
    agents: int
    state_dim: int
    obs_dims: tuple
    control_dims: tuple
    baseline: dict
    alpha: tuple
    release: list
    params: RefParams
    blocks: dict          # the per-agent matrices as written: "B", "E", "Sigma_obs" -> [h][i] arrays


def read_json(src) -> Any:
    """The decoded JSON of a path, a JSON text or an already decoded object; NaN and
    Infinity literals are not JSON numbers (FileError)."""
    if isinstance(src, (dict, list)):
        return src
    if isinstance(src, pathlib.Path) or (isinstance(src, str) and not src.lstrip().startswith(("{", "["))):
        src = pathlib.Path(src).read_text(encoding="utf-8")

    def constant(name):
        raise FileError(f"{name} is not a JSON number")
    try:
        return json.loads(src, parse_constant=constant)
    except json.JSONDecodeError as e:
        raise FileError(f"invalid JSON: {e.msg}") from None


def _is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _depth(v):
    return 1 + _depth(v[0]) if isinstance(v, list) and v else 0


def _mat(v, key, r, c):
    if not (isinstance(v, list) and len(v) == r and all(isinstance(row, list) and len(row) == c for row in v)):
        raise FileError(f"{key}: not a {r}x{c} matrix (list of rows)")
    for row in v:
        for x in row:
            if not _is_num(x) or not math.isfinite(x):
                raise FileError(f"{key}: entry {x!r} is not a finite number")
    return np.array(v, dtype=np.float64).reshape(r, c)


def _sym_psd(m, key):
    scale = float(np.abs(m).max(initial=0.0))
    if np.abs(m - m.T).max(initial=0.0) > SYM_RTOL * scale:
        raise FileError(f"{key}: not symmetric")
    m = 0.5 * (m + m.T)
    if m.size and np.linalg.eigvalsh(m).min() < -SYM_RTOL * scale:
        raise FileError(f"{key}: not positive semidefinite")
    return m


def _over_time(v, key, length, per_time_depth):
    """The per-time list of a key, or its time-invariant shorthand (one entry, depth one less)."""
    d = _depth(v)
    if d == per_time_depth:
        if len(v) != length:
            raise FileError(f"{key}: {len(v)} entries, expected {length}")
        return list(v)
    if d == per_time_depth - 1:
        return [v] * length
    raise FileError(f"{key}: nesting depth {d}, expected {per_time_depth} (or {per_time_depth - 1})")


def _per_agent(v, key, n):
    if not isinstance(v, list) or len(v) != n:
        raise FileError(f"{key}: expected one matrix per agent ({n})")
    return v


def parse_problem(src) -> RefProblem:
    """A :class:`RefProblem` from a problem file (path, text or decoded object), by the spec;
    FileError (kind "format") for anything the spec does not allow.  The paper's conditions
    are :func:`condition_error`'s."""
    d = read_json(src)
    if not isinstance(d, dict):
        raise FileError("top level: not an object")
    for k in _REQUIRED:
        if k not in d:
            raise FileError(f"{k}: missing")
    for k in d:
        if k not in _REQUIRED and k != "name":
            raise FileError(f"{k}: not a key of the format")
    if d["format"] != FORMAT:
        raise FileError("format: not jcco-problem/1")
    name = d.get("name", "")
    if not isinstance(name, str):
        raise FileError("name: not a string")
    for k in ("horizon", "agents", "state_dim"):
        if not _is_int(d[k]) or d[k] < 1:
            raise FileError(f"{k}: not an integer >= 1")
    H, n, dx = d["horizon"], d["agents"], d["state_dim"]
    dims = {}
    for k in ("obs_dims", "control_dims"):
        v = d[k]
        if not isinstance(v, list) or len(v) != n or not all(_is_int(x) and x >= 1 for x in v):
            raise FileError(f"{k}: not {n} integers >= 1")
        dims[k] = tuple(v)
    dys, dus = dims["obs_dims"], dims["control_dims"]
    dy, du = sum(dys), sum(dus)
    cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)

    A = np.stack([_mat(m, f"A[{h}]", dx, dx) for h, m in enumerate(_over_time(d["A"], "A", H, 3))])
    B, E, So = np.zeros((H, dx, du)), np.zeros((H, dy, dx)), np.zeros((H, dy, dy))
    blocks = {"B": [], "E": [], "Sigma_obs": []}
    for h, per in enumerate(_over_time(d["B"], "B", H, 4)):
        row = [_mat(m, f"B[{h}][{i}]", dx, dus[i]) for i, m in enumerate(_per_agent(per, f"B[{h}]", n))]
        blocks["B"].append(row)
        B[h] = np.hstack(row)
    for h, per in enumerate(_over_time(d["E"], "E", H, 4)):
        row = [_mat(m, f"E[{h}][{i}]", dys[i], dx) for i, m in enumerate(_per_agent(per, f"E[{h}]", n))]
        blocks["E"].append(row)
        E[h] = np.vstack(row)
    for h, per in enumerate(_over_time(d["Sigma_obs"], "Sigma_obs", H, 4)):
        row = [_sym_psd(_mat(m, f"Sigma_obs[{h}][{i}]", dys[i], dys[i]), f"Sigma_obs[{h}][{i}]")
               for i, m in enumerate(_per_agent(per, f"Sigma_obs[{h}]", n))]
        blocks["Sigma_obs"].append(row)
        for i in range(n):
            So[h, cy[i]:cy[i + 1], cy[i]:cy[i + 1]] = row[i]
    S1 = _sym_psd(_mat(d["Sigma_1"], "Sigma_1", dx, dx), "Sigma_1")
    S0 = np.stack([_sym_psd(_mat(m, f"Sigma_0[{h}]", dx, dx), f"Sigma_0[{h}]")
                   for h, m in enumerate(_over_time(d["Sigma_0"], "Sigma_0", H, 3))])
    Q1 = np.stack([_sym_psd(_mat(m, f"Q1[{h}]", dx, dx), f"Q1[{h}]")
                   for h, m in enumerate(_over_time(d["Q1"], "Q1", H + 1, 3))])
    Q2 = np.stack([_sym_psd(_mat(m, f"Q2[{h}]", du, du), f"Q2[{h}]")
                   for h, m in enumerate(_over_time(d["Q2"], "Q2", H, 3))])

    b = d["baseline"]
    if not isinstance(b, dict):
        raise FileError("baseline: not an object")
    if "release" in b:
        if set(b) != {"release"}:
            raise FileError("baseline: a release table stands alone")
        R = b["release"]
        if not (isinstance(R, list) and len(R) == n and all(isinstance(r, list) and len(r) == H for r in R)):
            raise FileError(f"baseline.release: not {n} lists of {H} entries")
        for row in R:
            for t, r in enumerate(row, start=1):
                if r is not None and not (_is_int(r) and t <= r <= H):
                    raise FileError(f"baseline.release: entry {r!r} for label time {t} not in {t}..{H} or null")
        baseline = {"release": [list(r) for r in R]}
    else:
        s = b.get("structure")
        if not isinstance(s, str) or s not in STRUCTURES:
            raise FileError(f"baseline.structure: {s!r} is not a named protocol")
        if s == "single_controller":
            if set(b) != {"structure", "delay"} or not _is_int(b["delay"]) or b["delay"] < 2:
                raise FileError("baseline.delay: single_controller needs an integer delay >= 2 (and nothing else)")
        elif set(b) != {"structure"}:
            raise FileError("baseline: unknown key")
        baseline = dict(b)

    c = d["communication"]
    if not isinstance(c, dict) or set(c) != {"cost_per_element"}:
        raise FileError("communication: expected exactly cost_per_element")
    a = c["cost_per_element"]
    a = a if isinstance(a, list) else [a] * n
    if len(a) != n or not all(_is_num(x) and math.isfinite(x) and x >= 0 for x in a):
        raise FileError("communication.cost_per_element: not a number >= 0 (or one per agent)")

    release = spec_release(baseline, n, H)
    return RefProblem(name=name, horizon=H, agents=n, state_dim=dx, obs_dims=dys, control_dims=dus,
                      baseline=baseline, alpha=tuple(float(x) for x in a), release=release,
                      params=RefParams(A, B, E, S1, S0, So, Q1, Q2), blocks=blocks)


def condition_error(p: RefProblem) -> Optional[str]:
    """The first of the paper's conditions that ``p`` breaks, or None; exact arithmetic on the
    float64 entries (fractions), so "nonzero" means nonzero, with no rounding.

    * declared controllers: single_controller lets only agent 1 act (B_{i,h} = 0, i >= 2);
      turn_based only agent (h-1) mod n + 1 at h;
    * Assumption 3: B_{j,h} != 0 (h < H) implies E_{k,h+1} B_{j,h} != 0 for some k != j;
    * partial nestedness: if U_{j,t} (B_{j,t} != 0) influences Y_{k,s} (s > t: E_{k,s}
      A_{s-1} ... A_{t+1} B_{j,t} != 0), then every agent other than j that holds Y_{k,s} at some
      time (agent k from s, every agent from its release time) knows, at that time, agent j's
      observations up to t (Y_{j,t'} released by then for t' <= t).  Assumptions 1 and 2 hold by
      the format (release tables; useless actions enter no information).
    """
    H, n = p.horizon, p.agents
    B, E, A = p.blocks["B"], p.blocks["E"], p.params.A
    s = p.baseline.get("structure")

    def F(m):
        return [[Fraction(float(x)) for x in row] for row in np.asarray(m)]

    def mul(X, Y):
        return [[sum((X[i][k] * Y[k][j] for k in range(len(Y))), Fraction(0)) for j in range(len(Y[0]))]
                for i in range(len(X))]

    def nonzero(X):
        return any(x != 0 for row in X for x in row)

    for h in range(1, H + 1):
        for i in range(1, n + 1):
            ctrl = True
            if s == "single_controller":
                ctrl = i == 1
            elif s == "turn_based":
                ctrl = (h - 1) % n + 1 == i
            if not ctrl and np.any(B[h - 1][i - 1] != 0):
                return f"B[{h - 1}][{i - 1}]: nonzero for an agent that does not control under {s}"
    Bf = [[F(B[h][i]) for i in range(n)] for h in range(H)]
    Ef = [[F(E[h][i]) for i in range(n)] for h in range(H)]
    Af = [F(A[h]) for h in range(H)]
    for h in range(1, H):
        for j in range(n):
            if nonzero(Bf[h - 1][j]) and not any(nonzero(mul(Ef[h][k], Bf[h - 1][j])) for k in range(n) if k != j):
                return f"Assumption 3: B_{{{j + 1},{h}}} != 0 but no other agent sees it at {h + 1}"
    rel = p.release

    def R(i, t):          # 1-based agent and label time; H + 1 = never
        r = rel[i - 1][t - 1]
        return H + 1 if r is None else r

    for t in range(1, H + 1):
        for j in range(1, n + 1):
            M = Bf[t - 1][j - 1]
            if not nonzero(M):
                continue
            known = max(R(j, tp) for tp in range(1, t + 1))   # from then on everyone knows I_{j,t}
            for s_ in range(t + 1, H + 1):
                for k in range(1, n + 1):
                    if not nonzero(mul(Ef[s_ - 1][k - 1], M)):
                        continue
                    holders = ([s_] if k != j else []) + ([R(k, s_)] if R(k, s_) <= H and n > 1 else [])
                    if any(known > when for when in holders):
                        return f"not partially nested: U_{{{j},{t}}} influences Y_{{{k},{s_}}}"
                M = mul(Af[s_ - 1], M)
    return None


def file_error(src) -> Optional[FileError]:
    """None if the file is a valid problem (spec and paper conditions), else the FileError."""
    try:
        p = parse_problem(src)
    except FileError as e:
        return e
    reason = condition_error(p)
    return None if reason is None else FileError(reason, kind="conditions")


# ----------------------------------------------------------------------------- library problems

_REGISTERED = {}


def register(library_problem, ref: RefProblem):
    """Record that ``library_problem`` (the library's load of a file) is the file ``ref`` was
    parsed from: the reference's functions then use ``ref``."""
    _REGISTERED[id(library_problem)] = (library_problem, ref)


def as_reference(problem) -> RefProblem:
    """The reference's problem for ``problem`` (see the module doc)."""
    if isinstance(problem, RefProblem):
        return problem
    hit = _REGISTERED.get(id(problem))
    if hit is not None and hit[0] is problem:
        return hit[1]
    P = problem.params          # in-memory problem (not from a file): its own fields
    params = RefParams(*(np.asarray(x, np.float64) for x in P))
    baseline = dict(problem.baseline)
    return RefProblem(name=problem.name, horizon=problem.horizon, agents=problem.agents,
                      state_dim=problem.state_dim, obs_dims=tuple(problem.obs_dims),
                      control_dims=tuple(problem.control_dims), baseline=baseline, alpha=tuple(problem.alpha),
                      release=spec_release(baseline, problem.agents, problem.horizon), params=params, blocks={})


# ----------------------------------------------------------------------------- the spec's definitions


def spec_release(baseline, n, H):
    """Release table (n lists of H entries: 1-based time at which Y_{i,t} becomes common, or None)
    of a baseline object as the spec defines it (docs/format.md, "`baseline`")."""
    if "release" in baseline:
        return [list(r) for r in baseline["release"]]
    s = baseline["structure"]

    def cap(h):
        return h if h <= H else None

    rows = []
    for i in range(1, n + 1):
        row = []
        for t in range(1, H + 1):
            if s == "one_step_delay":                  # every Y_{i,t} common at t+1
                r = t + 1
            elif s == "one_direction_one_step_delay":  # Y_{1,t} at t; the others at t+1
                r = t if i == 1 else t + 1
            elif s == "single_controller":             # Y_{1,t} at t; the others at t+d
                r = t if i == 1 else t + baseline["delay"]
            elif s == "turn_based":                    # agent i controls at h with (h-1) mod n + 1 = i;
                tau = next(h for h in range(t, t + n) if (h - 1) % n + 1 == i)
                r = tau + 1                            # and shares what is not yet common at h+1
            else:
                raise ValueError(s)
            row.append(cap(r))
        rows.append(row)
    return rows


def problem_release(problem):
    """The reference's release table of ``problem``, from the baseline it was written with."""
    problem = as_reference(problem)
    return spec_release(dict(problem.baseline), problem.agents, problem.horizon)


def spec_options(release, n, H):
    """Sharing options (agent, label_time, share_time): t <= h <= H and h before the release
    time of Y_{i,t}; ordered by (share_time, agent, label_time) as the spec's bits are."""
    opts = [(i, t, h) for i in range(1, n + 1) for t in range(1, H + 1)
            for h in range(t, H + 1) if release[i - 1][t - 1] is None or h < release[i - 1][t - 1]]
    return sorted(opts, key=lambda o: (o[2], o[0], o[1]))


def problem_options(problem):
    problem = as_reference(problem)
    return spec_options(problem_release(problem), problem.agents, problem.horizon)


def spec_schedules(options):
    """Every open-loop schedule as 0/1 bits (N, k): each Y_{i,t} shared at most once."""
    by_obs = {}
    for k, (i, t, h) in enumerate(options):
        by_obs.setdefault((i, t), []).append(k)
    choices = [[None] + ks for ks in by_obs.values()]
    out = np.zeros((int(np.prod([len(c) for c in choices])), len(options)), int)
    for r, pick in enumerate(itertools.product(*choices)):
        out[r, [k for k in pick if k is not None]] = 1
    return out


def prices(problem, options):
    """Price of each option: the sharing agent's alpha times the observation's dimension."""
    problem = as_reference(problem)
    return np.array([problem.alpha[i - 1] * problem.obs_dims[i - 1] for (i, t, h) in options])


def all_schedule_costs(problem):
    """(options, bits (N, k), control costs (N,), total costs (N,)) of every schedule, Ho-Chu."""
    problem = as_reference(problem)
    opts = problem_options(problem)
    bits = spec_schedules(opts)
    ctrl = np.array([ho_chu(problem, shares_of(opts, b))[0] for b in bits])
    return opts, bits, ctrl, ctrl + bits @ prices(problem, opts)


def information_sets(release, shares, n, H):
    """labels[(i, h)] = set of observation labels (j, t) agent i knows at h^+ (1-based).

    release: n x H table of release times or None; shares: {(i, t): share time}.
    """
    common = {}
    for i in range(1, n + 1):
        for t in range(1, H + 1):
            c = release[i - 1][t - 1]
            s = shares.get((i, t))
            if s is not None:
                c = s if c is None else min(c, s)
            common[(i, t)] = c
    labels = {}
    for i in range(1, n + 1):
        for h in range(1, H + 1):
            L = {(i, t) for t in range(1, h + 1)}
            L |= {(j, t) for (j, t), c in common.items() if t <= h and c is not None and c <= h}
            labels[(i, h)] = L
    return labels


def primitives(problem):
    """Linear maps from the primitive randomness xi = [X_1, W_0 (H dx), W_obs (H dy)].

    Returns (S, Xmap, Bmap, Ymap, YB): Cov(xi); zero-control states X^0_h = Xmap[h-1] xi
    (h = 1..H+1); the effect of the controls on the state, X_h = X^0_h + Bmap[h-1] U;
    zero-control observations Y^0 = Ymap xi; and Y = Y^0 + YB U.
    """
    problem = as_reference(problem)
    P = problem.params
    A, B, E = (np.asarray(x) for x in (P.A, P.B, P.E))
    H, dx = A.shape[0], A.shape[1]
    dy, du = E.shape[1], B.shape[2]
    nxi = dx + H * dx + H * dy
    S = np.zeros((nxi, nxi))
    S[:dx, :dx] = P.Sigma_1
    for h in range(H):
        o = dx + h * dx
        S[o:o + dx, o:o + dx] = P.Sigma_0[h]
        o = dx + H * dx + h * dy
        S[o:o + dy, o:o + dy] = P.Sigma_obs[h]
    Xmap = np.zeros((H + 1, dx, nxi))
    Xmap[0][:, :dx] = np.eye(dx)
    Bmap = np.zeros((H + 1, dx, H * du))
    for h in range(H):
        Xmap[h + 1] = A[h] @ Xmap[h]
        Xmap[h + 1][:, dx + h * dx: dx + (h + 1) * dx] += np.eye(dx)
        Bmap[h + 1] = A[h] @ Bmap[h]
        Bmap[h + 1][:, h * du:(h + 1) * du] += B[h]
    Ymap = np.zeros((H * dy, nxi))
    YB = np.zeros((H * dy, H * du))
    for h in range(H):
        Ymap[h * dy:(h + 1) * dy] = E[h] @ Xmap[h]
        Ymap[h * dy:(h + 1) * dy, dx + H * dx + h * dy: dx + H * dx + (h + 1) * dy] += np.eye(dy)
        YB[h * dy:(h + 1) * dy] = E[h] @ Bmap[h]
    return S, Xmap, Bmap, Ymap, YB



def ho_chu(problem, shares, channels=()):
    """Optimal control cost and observation-form gains of the schedule ``shares``.

    Returns (cost, G_obs) with G_obs of shape (H du, H dy): U = G_obs @ Y (actual Y).

    ``channels``: extra common measurements (agent, label_time, share_time, w): every
    component c of Y_{i,t} reaches everyone from share_time on as sqrt(w) Y_c +
    sqrt(1 - w) V_c, V_c ~ N(0, Var(Y^0_c)) independent (the relaxation's channel; under
    partial nestedness its zero-control version is an information variable like Y^0).
    G_obs is then only meaningful without channels.
    """
    problem = as_reference(problem)
    P = problem.params
    A, B, E = (np.asarray(x) for x in (P.A, P.B, P.E))
    H, dx = A.shape[0], A.shape[1]
    dy, du = E.shape[1], B.shape[2]
    n = problem.agents
    dys, dus = problem.obs_dims, problem.control_dims
    cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
    cu = np.concatenate([[0], np.cumsum(dus)]).astype(int)

    S, Xmap, Bmap, Ymap, YB = primitives(problem)
    nxi = S.shape[0]

    Xall = Xmap.reshape((H + 1) * dx, nxi)
    Ball = Bmap.reshape((H + 1) * dx, H * du)
    Q1 = np.zeros(((H + 1) * dx, (H + 1) * dx))
    Q2 = np.zeros((H * du, H * du))
    for h in range(H + 1):
        Q1[h * dx:(h + 1) * dx, h * dx:(h + 1) * dx] = P.Q1[h]
    for h in range(H):
        Q2[h * du:(h + 1) * du, h * du:(h + 1) * du] = P.Q2[h]

    labels = information_sets(problem_release(problem), shares, n, H)
    n_y = Ymap.shape[0]
    if channels:                       # append channel noises to xi and channel outputs to Y^0
        var_y = np.diag(Ymap @ S @ Ymap.T)
        rows, noise = [], []
        for (i, t, s, w) in channels:
            for c in range(dys[i - 1]):
                r = (t - 1) * dy + cy[i - 1] + c
                v = var_y[r] if var_y[r] > 0 else 1.0
                rows.append((r, w))
                noise.append(v)
        m = len(rows)
        S = np.block([[S, np.zeros((nxi, m))], [np.zeros((m, nxi)), np.diag(noise)]])
        Ymap = np.hstack([Ymap, np.zeros((n_y, m))])
        Zrows = np.zeros((m, nxi + m))
        for j, (r, w) in enumerate(rows):
            Zrows[j] = np.sqrt(w) * Ymap[r]
            Zrows[j, nxi + j] = np.sqrt(1.0 - w)
        Ymap = np.vstack([Ymap, Zrows])
        Xall = np.hstack([Xall, np.zeros((Xall.shape[0], m))])
        chan_cols = []
        j = 0
        for (i, t, s, w) in channels:
            chan_cols.append((s, [n_y + j + c for c in range(dys[i - 1])]))
            j += dys[i - 1]
    else:
        chan_cols = []

    Sy = Ymap @ S @ Ymap.T
    Sxy = Xall @ S @ Ymap.T
    M = Ball.T @ Q1 @ Ball + Q2
    lin = Ball.T @ Q1 @ Sxy            # gradient/2 at G = 0
    const = np.trace(Q1 @ Xall @ S @ Xall.T)

    free = []
    for h in range(1, H + 1):
        for i in range(1, n + 1):
            cols = [(t - 1) * dy + cy[j - 1] + c for (j, t) in sorted(labels[(i, h)]) for c in range(dys[j - 1])]
            cols += [c for (s, cc) in chan_cols if s <= h for c in cc]
            rows = [(h - 1) * du + r for r in range(cu[i - 1], cu[i])]
            free.extend((r, c) for r in rows for c in cols)
    r_idx = np.array([f[0] for f in free])
    c_idx = np.array([f[1] for f in free])
    Hess = M[np.ix_(r_idx, r_idx)] * Sy[np.ix_(c_idx, c_idx)]
    b = lin[r_idx, c_idx]
    # Jacobi scaling first (gains on observations of very different sizes), then least squares
    dscale = np.sqrt(np.abs(np.diag(Hess)))
    dscale[dscale == 0] = 1.0
    g, *_ = np.linalg.lstsq(Hess / np.outer(dscale, dscale), -b / dscale, rcond=1e-13)
    g = g / dscale
    cost = const + 2 * b @ g + g @ Hess @ g
    if channels:
        return float(cost), None
    G0 = np.zeros((H * du, H * dy))
    G0[r_idx, c_idx] = g
    # U = G0 Y^0 = G0 (Y - YB U)  =>  U = (I + G0 YB)^{-1} G0 Y
    G_obs = np.linalg.solve(np.eye(H * du) + G0 @ YB, G0)
    return float(cost), G_obs


def shares_of(options, bits):
    """{(agent, label_time): share_time} of a bit vector; ``options``: the reference's option
    list (:func:`problem_options`; tests assert the library's list is the same)."""
    if hasattr(options, "options"):          # an InfoStructure (tests/test_policy.py still passes one)
        options = [tuple(o) for o in options.options]
    return {(o[0], o[1]): o[2] for b, o in zip(bits, options) if b}


def policy_cost(problem, G_obs):
    """Exact expected control cost of the observation-form strategy U = G_obs Y (closed loop).

    Independent of the library: U = G (Y^0 + YB U)  =>  U = (I - G YB)^{-1} G Y^0.
    """
    problem = as_reference(problem)
    P = problem.params
    H, dx = P.A.shape[0], P.A.shape[1]
    du = P.B.shape[2]
    S, Xmap, Bmap, Ymap, YB = primitives(problem)
    nxi = S.shape[0]
    G0 = np.linalg.solve(np.eye(H * du) - G_obs @ YB, G_obs)       # U = G0 Y^0 = G0 Ymap xi
    Umap = G0 @ Ymap
    Xall = Xmap.reshape((H + 1) * dx, nxi) + Bmap.reshape((H + 1) * dx, H * du) @ Umap
    cost = 0.0
    for h in range(H + 1):
        Xh = Xall[h * dx:(h + 1) * dx]
        cost += np.trace(P.Q1[h] @ Xh @ S @ Xh.T)
    for h in range(H):
        Uh = Umap[h * du:(h + 1) * du]
        cost += np.trace(P.Q2[h] @ Uh @ S @ Uh.T)
    return float(cost)


def dense_belief_covariance(problem, slots_h, common_labels, h):
    """Cov([X_h; Y_{slots}] | common observations) by dense joint-Gaussian conditioning.

    Zero control (the covariance is strategy independent); pseudo-inverse for singular cases.
    slots_h: labels (i, t) in the order of the belief vector; common_labels: labels known
    to everyone at h.
    """
    problem = as_reference(problem)
    P = problem.params
    E = np.asarray(P.E)
    H, dx = P.A.shape[0], P.A.shape[1]
    dy = E.shape[1]
    dys = problem.obs_dims
    cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
    S, Xmap, _, _, _ = primitives(problem)
    nxi = S.shape[0]
    X = [None] + list(Xmap)

    def ymap(i, t):
        rows = slice(cy[i - 1], cy[i])
        M = E[t - 1][rows] @ X[t]
        M[:, dx + H * dx + (t - 1) * dy + cy[i - 1]: dx + H * dx + (t - 1) * dy + cy[i]] += np.eye(dys[i - 1])
        return M

    Zm = np.vstack([X[h]] + [ymap(i, t) for (i, t) in slots_h])
    Cm = np.vstack([ymap(i, t) for (i, t) in sorted(common_labels)] or [np.zeros((0, nxi))])
    Szz = Zm @ S @ Zm.T
    if Cm.shape[0] == 0:
        return Szz
    # on square roots (S = L L'): Cov(Z | C) = (Z L)(I - Pi)(Z L)', Pi the projection onto the
    # row space of C L (an SVD of C L, not a pseudo-inverse of C S C', which squares its condition)
    w, V = np.linalg.eigh(S)
    L = V * np.sqrt(np.clip(w, 0, None))
    _, sv, Vt = np.linalg.svd(Cm @ L, full_matrices=False)
    Vr = Vt[sv > 1e-12 * max(sv.max(initial=0), 1e-300)]
    ZL = Zm @ L
    R = ZL - (ZL @ Vr.T) @ Vr
    return R @ R.T


# ----------------------------------------------------------------------------- closed-loop rules


def centralized_riccati(problem):
    """P_h (h = 1..H+1), Lambda_h, K_h (h = 1..H), row h-1: the centralized LQR, U_h = -K_h X_h."""
    problem = as_reference(problem)
    P = problem.params
    A, B, Q1, Q2 = (np.asarray(x) for x in (P.A, P.B, P.Q1, P.Q2))
    H = A.shape[0]
    Ps, Lam, K = [None] * (H + 1), [None] * H, [None] * H
    Ps[H] = Q1[H]
    for h in range(H - 1, -1, -1):
        Lam[h] = Q2[h] + B[h].T @ Ps[h + 1] @ B[h]
        K[h] = np.linalg.pinv(Lam[h], hermitian=True) @ B[h].T @ Ps[h + 1] @ A[h]
        Pn = Q1[h] + A[h].T @ Ps[h + 1] @ (A[h] - B[h] @ K[h])
        Ps[h] = 0.5 * (Pn + Pn.T)
    return np.stack(Ps), np.stack(Lam), np.stack(K)


def centralized_lqg_cost(problem):
    """Optimal control cost of the centralized problem (every observation common at its own time:
    the full-sharing schedule), by the textbook finite-horizon LQG formula
    tr(P_1 Sigma_1) + sum_h tr(P_{h+1} Sigma_{0,h}) + sum_h tr(K_h' Lambda_h K_h Sigma_{h|h}),
    with this module's Riccati recursion and a Kalman filter written here (pseudo-inverse for
    singular innovations)."""
    problem = as_reference(problem)
    P = problem.params
    A, E, S0, So = (np.asarray(x) for x in (P.A, P.E, P.Sigma_0, P.Sigma_obs))
    Ps, Lam, K = centralized_riccati(problem)
    H = A.shape[0]
    cost = float(np.trace(Ps[0] @ P.Sigma_1))
    S = np.asarray(P.Sigma_1)                                  # Cov(X_h | Y_{1:h-1})
    for h in range(H):
        G = S @ E[h].T @ np.linalg.pinv(E[h] @ S @ E[h].T + So[h], hermitian=True)
        Sf = S - G @ E[h] @ S                                  # Cov(X_h | Y_{1:h})
        cost += float(np.trace(Ps[h + 1] @ S0[h]) + np.trace(K[h].T @ Lam[h] @ K[h] @ Sf))
        S = A[h] @ Sf @ A[h].T + S0[h]
    return cost


class ClosedLoopSample(NamedTuple):
    """Per-sample control cost, communication cost and the zero-mean control variate
    sum_h 2 W_{0,h}' P_{h+1} (A_h X_h + B_h U_h) (s,) each: control - martingale has the mean
    of control and, for two rules on common random numbers, a far smaller paired variance."""

    control: np.ndarray
    communication: np.ndarray
    martingale: np.ndarray
    history: np.ndarray         # (s,) index into histories: the options each path shared
    histories: list             # the distinct message histories (tuples of options)


def closed_loop_costs(problem, rule, xi):
    """Per-sample costs (:class:`ClosedLoopSample`) of a closed-loop communication rule on the
    true system, for the primitive samples ``xi`` (s, n_xi) (the layout of
    :func:`primitives`: common random numbers make two rules' costs paired samples).

    ``rule(h, xhat, history)`` -> (messages, pick): for the m sample paths that shared the options
    ``history`` (a tuple of (agent, label_time, share_time)) before h, with xhat (m, dx) their
    common estimates E[X_h | C_{h^-}], ``messages`` is a list of candidate messages (each a list
    of options (agent, label_time, h)) and ``pick`` (m,) (or a scalar) the index each path sends.

    The controls are the team-optimal ones for the realised message history (docs/closed_loop.md,
    step 1): U_h = -K_h E[X_h | C_h] + F_h e_h, with e_h agent by agent the innovations of the
    private observations given C_h and F_h block diagonal minimising E||K_h e_x + F e_p||^2 in
    the Lambda_h norm.  C_h: the baseline at h and the shared labels, conditioned on densely (a
    message is a function of C_{h^-}, so conditioning on C_h is Gaussian conditioning on the
    labels it holds); past useful actions are common (partial nestedness and Assumption 3), so
    they enter the common estimate as known.  For a rule that ignores the data, every map is
    linear in xi, and feeding the columns of a square root of Cov(xi) gives the exact expected
    cost (:func:`exact_schedule_cost`).
    """
    problem = as_reference(problem)
    P = problem.params
    Q1, Q2 = np.asarray(P.Q1), np.asarray(P.Q2)
    n, H = problem.agents, problem.horizon
    dx = Q1.shape[1]
    dys, dus = problem.obs_dims, problem.control_dims
    dy, du = sum(dys), sum(dus)
    cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
    cu = np.concatenate([[0], np.cumsum(dus)]).astype(int)
    S, Xmap, Bmap, Ymap, YB = primitives(problem)
    rel = problem_release(problem)
    options = set(problem_options(problem))
    alpha = problem.alpha
    Ps, Lam, K = centralized_riccati(problem)
    xi = np.asarray(xi, float)
    s = len(xi)

    def rows(labels):
        return [(t - 1) * dy + c for (i, t) in labels for c in range(cy[i - 1], cy[i])]

    def condition(T, labels):
        """(gain G with E[T xi | C xi] = G C xi, Cov(T xi | C xi), C) for the labels' Y^0."""
        if not labels:
            return np.zeros((T.shape[0], 0)), T @ S @ T.T, np.zeros((0, S.shape[0]))
        C = Ymap[rows(labels)]
        Sc = C @ S @ C.T
        G = T @ S @ C.T @ np.linalg.pinv(Sc, rcond=1e-12, hermitian=True)
        return G, T @ S @ T.T - G @ C @ S @ T.T, C

    hists = [()]                          # distinct message histories; each sample holds an index
    hid = np.zeros(s, int)
    U = np.zeros((s, H * du))
    comm = np.zeros(s)
    for h in range(1, H + 1):
        base = {(i, t) for i in range(1, n + 1) for t in range(1, h + 1)
                if rel[i - 1][t - 1] is not None and rel[i - 1][t - 1] <= h}
        new_hists, new_hid = [], np.empty(s, int)
        for g, hs in enumerate(hists):                        # h^-: the rule sees E[X_h | C_{h^-}]
            ix = np.flatnonzero(hid == g)
            if not len(ix):
                continue
            G, _, C = condition(Xmap[h - 1], sorted(base | {(i, t) for (i, t, _) in hs}))
            xhat = xi[ix] @ (C.T @ G.T) + U[ix] @ Bmap[h - 1].T
            cands, pick = rule(h, xhat, hs)
            pick = np.broadcast_to(np.asarray(pick, int), (len(ix),))
            for c, m in enumerate(cands):
                m = tuple(sorted(tuple(int(v) for v in o) for o in m))
                for (i, t, sh) in m:
                    if (i, t, sh) not in options or sh != h or any((i, t) == (a, b) for (a, b, _) in hs):
                        raise ValueError(f"rule: option {(i, t, sh)} cannot be shared at {h} after {hs}")
                if len({(i, t) for (i, t, _) in m}) != len(m):
                    raise ValueError(f"rule: one observation shared twice at {h}: {m}")
                sel = ix[pick == c]
                if len(sel):
                    new_hid[sel] = len(new_hists)
                    new_hists.append(hs + m)
                    comm[sel] += sum(alpha[i - 1] * dys[i - 1] for (i, t, _) in m)
        hists, hid = new_hists, new_hid
        for g, hs in enumerate(hists):                        # h^+: team-optimal controls of this history
            ix = np.flatnonzero(hid == g)
            common = sorted(base | {(i, t) for (i, t, _) in hs})
            private = [(i, t) for i in range(1, n + 1) for t in range(1, h + 1) if (i, t) not in common]
            Z = np.vstack([Xmap[h - 1]] + [Ymap[rows([lab])] for lab in private])
            G, Cz, C = condition(Z, common)
            mean = C.T @ G.T                                  # xi -> E[Z^0_h | C_h]
            innov = Z.T - mean                                # xi -> the innovations given C_h
            free, col = [], dx
            for (i, t) in private:                            # agent i's control rows, its own slots
                free += [(r, col + c) for r in range(cu[i - 1], cu[i]) for c in range(dys[i - 1])]
                col += dys[i - 1]
            F = np.zeros((du, Z.shape[0]))
            if free:
                r_i, c_i = np.array(free).T
                g_, *_ = np.linalg.lstsq(Lam[h - 1][np.ix_(r_i, r_i)] * Cz[np.ix_(c_i, c_i)],
                                         -(Lam[h - 1] @ K[h - 1] @ Cz[:dx])[r_i, c_i], rcond=1e-13)
                F[r_i, c_i] = g_
            # U_h = -K_h (E[X^0_h | C_h] + the effect of the past controls) + F_h e_h
            U[ix, (h - 1) * du:h * du] = (xi[ix] @ (innov @ F.T - mean[:, :dx] @ K[h - 1].T)
                                          - U[ix] @ (Bmap[h - 1].T @ K[h - 1].T))
    cost, mart = np.zeros(s), np.zeros(s)
    A, B = np.asarray(P.A), np.asarray(P.B)
    for h in range(H + 1):
        Xh = xi @ Xmap[h].T + U @ Bmap[h].T
        cost += np.einsum("si,ij,sj->s", Xh, Q1[h], Xh)
        if h < H:   # 2 W_{0,h}' P_{h+1} (A_h X_h + B_h U_h): mean zero (W_{0,h} is independent of both)
            Uh = U[:, h * du:(h + 1) * du]
            cost += np.einsum("si,ij,sj->s", Uh, Q2[h], Uh)
            W = xi[:, dx + h * dx: dx + (h + 1) * dx]
            mart += 2 * np.einsum("si,ij,sj->s", W, Ps[h + 1], Xh @ A[h].T + Uh @ B[h].T)
    return ClosedLoopSample(cost, comm, mart, hid, hists)


def primitive_sqrt(problem):
    """L with L L' = Cov(xi): xi = z @ L.T for standard normal z."""
    problem = as_reference(problem)
    S = primitives(problem)[0]
    w, V = np.linalg.eigh(S)
    return V * np.sqrt(np.clip(w, 0, None))


def exact_schedule_cost(problem, shared):
    """Exact expected control cost of the constant rule "share ``shared`` (options)" by
    :func:`closed_loop_costs`: its cost is a quadratic form xi' M xi, and the sum over the
    columns of a square root L of Cov(xi) is tr(L' M L) = E[xi' M xi]."""
    problem = as_reference(problem)
    shared = tuple(sorted(shared))
    ctrl = closed_loop_costs(problem, lambda h, x, hs: ([[o for o in shared if o[2] == h]], 0),
                                primitive_sqrt(problem).T).control
    return float(ctrl.sum())
