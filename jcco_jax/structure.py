"""Information structure: sharing options, the paper's conditions, and the fixed-shape layout.

Compilation turns a problem's release table into a :class:`Layout`: arrays of fixed shape
that let one compiled function cost *any* open-loop schedule, given as a 0/1 weight per
sharing option.

The representation.  At time h (after sharing, h^+) the common-information belief is a
Gaussian over the augmented vector

    Z_h = [X_h ; Y_{i,t} for every slot (i, t) with t <= h < release(i, t)]     (n_Z)

whose slots are the observations that *may* still be private at h (their set depends only
on the baseline, so the shape is schedule independent).  A slot that the schedule has
shared is simply known exactly: its conditional variance is zero.  Stage h (h = 0..H)
maps Z_h to Z_{h+1} through

    V_{h+1} = [X_{h+1} ; Y_{h+1} (all agents) ; the slots of Z_h]                (n_V)

followed by exact (masked) measurements of the components of V_{h+1} that become common
at (h+1) -- released by the baseline or shared by the schedule -- and a selection of the
components that Z_{h+1} keeps.  Stage 0 is a virtual first step whose "noise" is the prior
of [X_1; Y_1]; at stage H the measurement of X_{H+1} closes the recursion (the paper's
L_H, Upsilon_H).  All stages are padded to the same n_Z, n_V so they run in one lax.scan.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, NamedTuple, Optional, Tuple

import numpy as np

from ._numerics import block_offsets
from .errors import ProblemError
from .problem import Problem
from .types import Arr, Float, Int, Shaped

__all__ = [
    "SharingOption",
    "InfoStructure",
    "Layout",
    "Condition",
    "compile_structure",
    "schedule_mask",
    "check_conditions",
    "require_conditions",
]

_INFLUENCE_RTOL = 1e-12


class SharingOption(NamedTuple):
    """Agent ``agent`` may share Y_{agent,label_time} at ``share_time`` (after baseline sharing)."""

    agent: int
    label_time: int
    share_time: int

    def as_dict(self) -> dict:
        """The spec's JSON form ``{"agent", "label_time", "share_time"}``."""
        return {"agent": self.agent, "label_time": self.label_time, "share_time": self.share_time}


class Layout(NamedTuple):
    """Fixed-shape arrays describing the information structure (a pytree of arrays).

    Shapes: H+1 stages, k options, n_V, n_Z, n_q free prescription entries, du controls.

    base_mask:   (H+1, n_V)     1 where the baseline makes a component of V_{h+1} common
    opt_stage:   (k,) int        stage (share time - 1) at which option o measures
    opt_comp:    (k, d) int      the components of V it makes common (d = max d_y)
    opt_on:      (k, d)          1 for real components (d_y^i of them)
    sel:         (H+1, n_Z, n_V) selection V_{h+1} -> Z_{h+1}
    free_row:    (H+1, n_q) int  control row of each free prescription entry
    free_col:    (H+1, n_q) int  private slot column (in Z_h) of each free entry
    free_on:     (H+1, n_q)      1 for real entries, 0 for padding
    option_cost: (k,)            communication cost of each option (alpha_i * d_y^i)
    sel_idx:     (H+1, n_Z) int  the same selection as indices (sel_on: 1 where used)
    sel_on:      (H+1, n_Z)
    perm:        (H+1, n_V) int  order of the components of V_{h+1} in all stage arrays
                                 (V stored as V[perm[h]]): the measurable ones first
    may_measure: (H+1, n_m)      1 for the (leading) components some schedule may measure

    base_mask, opt_comp and sel are already in the permuted order; :func:`schedule_mask`
    turns a weight vector into the (H+1, n_V) measurement mask.
    """

    base_mask: Float[Arr, "H+1 nV"]
    opt_stage: Int[Arr, "k"]
    opt_comp: Int[Arr, "k d"]
    opt_on: Float[Arr, "k d"]
    sel: Float[Arr, "H+1 nZ nV"]
    free_row: Int[Arr, "H+1 nq"]
    free_col: Int[Arr, "H+1 nq"]
    free_on: Float[Arr, "H+1 nq"]
    option_cost: Float[Arr, "k"]
    sel_idx: Int[Arr, "H+1 nZ"]
    sel_on: Float[Arr, "H+1 nZ"]
    perm: Int[Arr, "H+1 nV"]
    may_measure: Float[Arr, "H+1 nm"]


@dataclass(frozen=True)
class InfoStructure:
    """Static description of the information structure of one problem."""

    horizon: int
    agents: int
    state_dim: int
    obs_dims: Tuple[int, ...]
    control_dims: Tuple[int, ...]
    release: Tuple[Tuple[Optional[int], ...], ...]
    useful: Tuple[Tuple[bool, ...], ...]          # useful[h-1][i-1]: B_{i,h} != 0
    options: Tuple[SharingOption, ...]            # in bit order (share_time, agent, label_time)
    choice_obs: Tuple[Tuple[int, int], ...]       # observations (i, t) that have options
    choice_options: Tuple[Tuple[int, ...], ...]   # their option indices, by share time
    slots: Tuple[Tuple[Tuple[int, int], ...], ...]  # slots[h] for h = 0..H+1 (Z_h), sorted
    n_Z: int
    n_V: int
    n_q: int
    layout: Layout

    @property
    def n_options(self) -> int:
        return len(self.options)

    @property
    def n_schedules(self) -> int:
        """Number of distinct open-loop schedules (each observation shared at most once)."""
        out = 1
        for opts in self.choice_options:
            out *= 1 + len(opts)
        return out

    def is_valid_bits(self, bits) -> bool:
        bits = np.asarray(bits)
        if bits.shape != (self.n_options,) or not np.all((bits == 0) | (bits == 1)):
            return False
        return all(int(bits[list(o)].sum()) <= 1 for o in self.choice_options)

    def common_time(self, bits) -> dict:
        """{(i, t): time from which Y_{i,t} is common after sharing, or None}."""
        out = {}
        for i in range(1, self.agents + 1):
            for t in range(1, self.horizon + 1):
                out[(i, t)] = self.release[i - 1][t - 1]
        for b, o in zip(np.asarray(bits), self.options):
            if b:
                out[(o.agent, o.label_time)] = o.share_time
        return out

    def action_common_time(self, i: int, t: int) -> Optional[int]:
        """Time from which a useful action U_{i,t} is common in the strict expansion (t + 1)."""
        if not self.useful[t - 1][i - 1] or t >= self.horizon:
            return None
        return t + 1


def _options(release, H, n):
    opts = []
    for i in range(1, n + 1):
        for t in range(1, H + 1):
            r = release[i - 1][t - 1]
            last = H if r is None else r - 1
            opts.extend(SharingOption(i, t, h) for h in range(t, last + 1))
    return tuple(sorted(opts, key=lambda o: (o.share_time, o.agent, o.label_time)))


def compile_structure(problem: Problem) -> InfoStructure:
    """Compile a problem's information structure into static index data and a :class:`Layout`.

    Does not check the paper's conditions; :func:`require_conditions` does.

    Args:
        problem: a validated problem.

    Returns:
        An :class:`InfoStructure`: the sharing options in the spec's order (``options``),
        the slots that may be private at each time, ``n_schedules`` and the fixed-shape
        ``layout`` (a pytree of arrays: one compiled function serves every schedule).

    Example:
        >>> import jcco_jax
        >>> info = jcco_jax.compile_structure(jcco_jax.load_problem("examples/paper_example.json"))
        >>> info.n_options, info.n_schedules, [tuple(o) for o in info.options][:2]
        (4, 16, [(1, 1, 1), (2, 1, 1)])
    """
    H, n, dx = problem.horizon, problem.agents, problem.state_dim
    dys, dus = problem.obs_dims, problem.control_dims
    rel = problem.release
    B = np.asarray(problem.params.B)
    cu = block_offsets(dus)
    useful = tuple(tuple(bool(np.any(B[h, :, cu[i]:cu[i + 1]] != 0)) for i in range(n)) for h in range(H))
    options = _options(rel, H, n)
    choice_obs, choice_options = _choices(options)
    slots, slot_pos, D_s = _slots(rel, H, n, dys)
    n_Z, n_V = dx + D_s, dx + sum(dys) + D_s
    base_mask, sel = _stage_maps(rel, H, n, dx, dys, slot_pos, n_Z, n_V)
    opts = _option_arrays(options, base_mask, dx, dys, slot_pos, np.asarray(problem.alpha))
    free_row, free_col, free_on = _free_entries(H, dx, dys, cu, slot_pos)
    perm, may_measure = _measurable_first(opts.measurable, base_mask, sel)
    inv = np.argsort(perm, axis=1)
    opt_comp = inv[opts.opt_stage[:, None], opts.opt_comp] * (opts.opt_on > 0)
    layout = Layout(base_mask=base_mask, opt_stage=opts.opt_stage, opt_comp=opt_comp, opt_on=opts.opt_on, sel=sel,
                    free_row=free_row, free_col=free_col, free_on=free_on, option_cost=opts.option_cost,
                    sel_idx=np.argmax(sel, axis=2).astype(np.int64),
                    sel_on=sel.sum(axis=2), perm=perm, may_measure=may_measure)
    return InfoStructure(
        horizon=H, agents=n, state_dim=dx, obs_dims=tuple(dys), control_dims=tuple(dus), release=rel,
        useful=useful, options=options, choice_obs=choice_obs, choice_options=choice_options,
        slots=tuple(slots), n_Z=n_Z, n_V=n_V, n_q=free_row.shape[1], layout=layout,
    )


def _choices(options):
    """The observations that have options, and their option indices by share time."""
    by_obs = {}
    for k, o in enumerate(options):
        by_obs.setdefault((o.agent, o.label_time), []).append(k)
    choice_obs = tuple(sorted(by_obs))
    return choice_obs, tuple(tuple(sorted(by_obs[q], key=lambda k: options[k].share_time)) for q in choice_obs)


def _slots(rel, H: int, n: int, dys):
    """slots[h]: the observations that may be private at h^+, h = 0..H+1 (empty at 0 and
    H+1); slot_pos[h][(i, t)]: the offset of Y_{i,t} within the slot part of Z_h; the
    largest slot part.  Built from each observation's window t..R(i,t)-1: work
    proportional to the slots."""
    windows = [[] for _ in range(H + 2)]
    for i in range(1, n + 1):
        for t in range(1, H + 1):
            r = rel[i - 1][t - 1]
            for h in range(t, H + 1 if r is None else min(r, H + 1)):
                windows[h].append((i, t))
    slots = [()] + [tuple(sorted(windows[h])) for h in range(1, H + 1)] + [()]
    slot_pos = []
    D_s = 0
    for h in range(H + 2):
        pos, off = {}, 0
        for (i, t) in slots[h]:
            pos[(i, t)] = off
            off += dys[i - 1]
        slot_pos.append(pos)
        D_s = max(D_s, off)
    return slots, slot_pos, D_s


def _stage_maps(rel, H: int, n: int, dx: int, dys, slot_pos, n_Z: int, n_V: int):
    """Per stage h (V_{h+1} -> Z_{h+1}): the baseline's measurement mask and the selection."""
    cy = block_offsets(dys)
    yoff, soff = dx, dx + sum(dys)  # offsets of the Y_{h+1} block and the old-slot block in V
    base_mask = np.zeros((H + 1, n_V))
    sel = np.zeros((H + 1, n_Z, n_V))
    for h in range(H + 1):
        if h == H:
            base_mask[h, :dx] = 1.0  # X_{H+1} is measured to close the recursion
        else:
            for i in range(1, n + 1):
                if rel[i - 1][h] == h + 1:
                    base_mask[h, yoff + cy[i - 1]: yoff + cy[i]] = 1.0
        for (i, t), p in slot_pos[h].items():
            if rel[i - 1][t - 1] == h + 1:
                base_mask[h, soff + p: soff + p + dys[i - 1]] = 1.0
        sel[h, np.arange(dx), np.arange(dx)] = 1.0
        for (i, t), p in slot_pos[h + 1].items():
            src = yoff + cy[i - 1] if t == h + 1 else soff + slot_pos[h][(i, t)]
            for c in range(dys[i - 1]):
                sel[h, dx + p + c, src + c] = 1.0
    return base_mask, sel


class _OptionArrays(NamedTuple):
    """What :func:`_option_arrays` returns (V in the unpermuted order; k options, d = max d_y).

    opt_stage:   (k,) int        stage (share time - 1) at which option o measures
    opt_comp:    (k, d) int      the components of V it makes common (unpermuted)
    opt_on:      (k, d)          1 for real components
    option_cost: (k,)            alpha_i * d_y^i
    measurable:  (H+1, n_V) bool the components some schedule (or the baseline) may measure
    """

    opt_stage: Int[Arr, "k"]
    opt_comp: Int[Arr, "k d"]
    opt_on: Float[Arr, "k d"]
    option_cost: Float[Arr, "k"]
    measurable: Shaped[Arr, "H+1 nV"]


def _option_arrays(options, base_mask, dx: int, dys, slot_pos, alpha) -> _OptionArrays:
    """Each option's stage, the components of V it makes common, its cost; and which
    components of each V_{h+1} some schedule may measure (an :class:`_OptionArrays`)."""
    cy = block_offsets(dys)
    yoff, soff = dx, dx + sum(dys)
    k, dmax = len(options), max(dys)
    opt_stage = np.zeros(k, dtype=np.int64)
    opt_comp = np.zeros((k, dmax), dtype=np.int64)
    opt_on = np.zeros((k, dmax))
    option_cost = np.zeros(k)
    measurable = base_mask > 0                                          # (H+1, n_V)
    for o_idx, o in enumerate(options):
        i, t, s = o
        h = s - 1
        start = yoff + cy[i - 1] if t == s else soff + slot_pos[h][(i, t)]
        opt_stage[o_idx] = h
        opt_comp[o_idx, : dys[i - 1]] = np.arange(start, start + dys[i - 1])
        opt_on[o_idx, : dys[i - 1]] = 1.0
        measurable[h, start: start + dys[i - 1]] = True
        option_cost[o_idx] = alpha[i - 1] * dys[i - 1]
    return _OptionArrays(opt_stage=opt_stage, opt_comp=opt_comp, opt_on=opt_on, option_cost=option_cost,
                         measurable=measurable)


def _free_entries(H: int, dx: int, dys, cu, slot_pos):
    """The free prescription entries: agent i's control rows x agent i's slot components of Z_h."""
    free = []
    for h in range(H + 1):
        entries = []
        if 1 <= h <= H:
            for (i, t), p in slot_pos[h].items():
                for r in range(cu[i - 1], cu[i]):
                    for c in range(dys[i - 1]):
                        entries.append((r, dx + p + c))
        free.append(entries)
    n_q = max(1, max(len(e) for e in free))
    free_row = np.zeros((H + 1, n_q), dtype=np.int64)
    free_col = np.zeros((H + 1, n_q), dtype=np.int64)
    free_on = np.zeros((H + 1, n_q))
    for h, entries in enumerate(free):
        for q, (r, c) in enumerate(entries):
            free_row[h, q], free_col[h, q], free_on[h, q] = r, c, 1.0
    return free_row, free_col, free_on


def _measurable_first(measurable, base_mask, sel):
    """Order the components of each V_{h+1} so that those some schedule may measure come
    first (the conditioning loop then runs over static positions 0..n_m-1); permutes
    ``base_mask`` and ``sel`` in place and returns the order and the may-measure mask."""
    H1, n_V = base_mask.shape
    n_m = max(1, int(measurable.sum(axis=1).max()))
    perm = np.zeros((H1, n_V), dtype=np.int64)
    may_measure = np.zeros((H1, n_m))
    for h in range(H1):
        on = np.flatnonzero(measurable[h])
        perm[h] = np.concatenate([on, np.flatnonzero(~measurable[h])])
        may_measure[h, : len(on)] = 1.0
        base_mask[h] = base_mask[h][perm[h]]
        sel[h] = sel[h][:, perm[h]]
    return perm, may_measure


def schedule_mask(layout: Layout, weights: Float[Arr, "k"]) -> Float[Arr, "H+1 nV"]:
    """Measurement mask (H+1, n_V) of a schedule: the baseline plus each option's weight.

    weights: (k,) in [0, 1] (0/1 for an exact schedule).  Pure jnp, vmappable.  Nonzero only
    on components some schedule may measure (``may_measure``), so it needs no restriction.
    """
    import jax.numpy as jnp

    w = jnp.asarray(weights)
    vals = w[:, None] * layout.opt_on
    return jnp.asarray(layout.base_mask).at[layout.opt_stage[:, None], layout.opt_comp].add(vals)


# ----------------------------------------------------------------------------- conditions


class Condition(NamedTuple):
    """One of the paper's conditions: ``holds`` or not, with the reason when it fails.

    ``reason``: one line naming the first violation (the error line of ``jcco solve``);
    ``explanation``: what the condition asks, in plain words, with every agent and time
    involved; ``fix``: a change to the problem that would satisfy it (both empty when the
    condition holds).  docs/conditions.md states each condition with examples.
    """

    name: str
    holds: bool
    reason: str
    explanation: str = ""
    fix: str = ""


def _times_text(times) -> str:
    """1, 2, 3, 5 -> "1-3, 5"."""
    times = sorted(times)
    runs, start = [], None
    for k, t in enumerate(times):
        if start is None:
            start = t
        if k + 1 == len(times) or times[k + 1] != t + 1:
            runs.append(f"{start}" if start == t else f"{start}-{t}")
            start = None
    return ", ".join(runs)


def _components_text(rows) -> str:
    rows = [r + 1 for r in rows]
    shown = ", ".join(str(r) for r in rows[:6]) + (", ..." if len(rows) > 6 else "")
    return f"state component{'s' if len(rows) > 1 else ''} {shown}"


def _fmt_release(r):
    return "never within the horizon" if r is None else f"only at time {r}"


def check_conditions(problem: Problem) -> List[Condition]:
    """Check the paper's conditions for the problem's baseline information structure.

    * Assumption 1 (information evolution) holds by construction of the release-table
      format: information only grows, observations are released once and stay common.
    * Assumption 2 (useless actions are never used or shared) holds by construction: an
      action with B_{i,h} = 0 never enters anyone's information.
    * Assumption 3 (non-degeneracy): B_{i,h} != 0 implies E_{-i,h+1} B_{i,h} != 0, h < H.
    * Partial nestedness, from the dynamics: if U_{j,t} influences an observation in agent
      k's information at time s (E_{k',s'} A_{s'-1}..A_{t+1} B_{j,t} != 0), then agent k
      at s knows agent j's information at t.

    Args:
        problem: a validated problem.

    Returns:
        One :class:`Condition` per condition (``name``, ``holds``, ``reason``, and for one
        that fails ``explanation`` and ``fix`` in plain words; docs/conditions.md).

    Example:
        >>> import jcco_jax
        >>> conds = jcco_jax.check_conditions(jcco_jax.load_problem("examples/paper_example.json"))
        >>> for c in conds:
        ...     print(c.name, c.holds)
        Assumption 1 (information evolution) True
        Assumption 2 (useless actions unused) True
        Assumption 3 (non-degeneracy) True
        partial nestedness (baseline) True
    """
    facts = _facts(problem)
    return [rule(facts) for rule in RULES]


class _Facts(NamedTuple):
    """What the rules read of a problem: sizes, block offsets, release table, A, B, E."""

    H: int
    n: int
    cy: np.ndarray
    cu: np.ndarray
    rel: Tuple[Tuple[Optional[int], ...], ...]
    A: np.ndarray
    B: np.ndarray
    E: np.ndarray

    def B_of(self, j: int, h: int) -> np.ndarray:
        """B_{j+1,h} (0-based agent, 1-based time)."""
        return self.B[h - 1][:, self.cu[j]:self.cu[j + 1]]

    def E_of(self, k: int, s: int) -> np.ndarray:
        """E_{k+1,s} (0-based agent, 1-based time)."""
        return self.E[s - 1][self.cy[k]:self.cy[k + 1]]

    def release_of(self, i: int, t: int) -> int:
        """R(i+1, t), H + 1 for never (0-based agent, 1-based time)."""
        r = self.rel[i][t - 1]
        return self.H + 1 if r is None else r


def _facts(problem: Problem) -> _Facts:
    P = problem.params
    return _Facts(H=problem.horizon, n=problem.agents, cy=block_offsets(problem.obs_dims),
                  cu=block_offsets(problem.control_dims), rel=problem.release, A=np.asarray(P.A), B=np.asarray(P.B), E=np.asarray(P.E))


def _influences(Ek, M) -> bool:
    """Whether Ek @ M != 0 relative to |Ek| |M|, each scaled to a largest entry of 1
    first (entries near overflow or subnormal decide nothing about influence)."""
    a, b = np.max(np.abs(Ek), initial=0.0), np.max(np.abs(M), initial=0.0)
    if a == 0 or b == 0:
        return False
    Es, Ms = Ek / a, M / b
    return np.max(np.abs(Es @ Ms), initial=0.0) > _INFLUENCE_RTOL * np.linalg.norm(Es) * np.linalg.norm(Ms)


# --- the rules, in the order check_conditions reports them


def _assumption_1(f: _Facts) -> Condition:
    """Holds by construction of the release-table format: information only grows."""
    return Condition("Assumption 1 (information evolution)", True, "release-table protocol: information only grows")


def _assumption_2(f: _Facts) -> Condition:
    """Holds by construction: an action with B_{i,h} = 0 never enters anyone's information."""
    return Condition("Assumption 2 (useless actions unused)", True, "actions with B = 0 never enter any information")


def _assumption_3(f: _Facts) -> Condition:
    """B_{i,h} != 0 implies E_{-i,h+1} B_{i,h} != 0 for h < H; the reason names the first
    failing (agent, time), the explanation every one."""
    name = "Assumption 3 (non-degeneracy)"
    failing, moved, reason = _a3_failures(f)
    if reason is None:
        return Condition(name, True, "holds")
    where = "; ".join(f"agent {j + 1} at time{'s' if len(ts) > 1 else ''} {_times_text(ts)}"
                      for j, ts in sorted(failing.items()))
    explanation = (
        "Assumption 3 asks that whenever an agent's control acts (B_{i,h} != 0, h < H), some other agent's "
        "observation at h+1 responds to it (E_{k,h+1} B_{i,h} != 0 for some k != i). Here no other agent sees "
        f"the effect of the control of {where}. An action nobody else observes could be used to signal through "
        "sharing, and the optimal strategy may then be nonlinear (the paper's Lemma 3).")
    return Condition(name, False, reason, explanation, _a3_fix(f.n, failing, moved))


def _a3_failures(f: _Facts):
    """0-based agent -> [1-based failing times h]; agent -> the state rows its input moves;
    the reason line of the first failure (None when the assumption holds)."""
    failing, moved, reason = {}, {}, None
    for h in range(1, f.H):
        for j in range(f.n):
            Bj = f.B_of(j, h)
            if not np.any(Bj != 0):
                continue
            others = [k for k in range(f.n) if k != j]
            # relative to each observer's own E (not E of all agents): an agent's units do not decide
            if not others or not any(_influences(f.E_of(k, h + 1), Bj) for k in others):
                failing.setdefault(j, []).append(h)
                moved.setdefault(j, np.flatnonzero(np.any(Bj != 0, axis=1)).tolist())
                if reason is None:
                    who = "no other agent" if not others else "no other agent observes its effect"
                    reason = (f"breaks Assumption 3: B_{{{j + 1},{h}}} != 0 but E_{{-{j + 1},{h + 1}}} "
                              f"B_{{{j + 1},{h}}} = 0 ({who} at time {h + 1})")
    return failing, moved, reason


def _a3_fix(n: int, failing: dict, moved: dict) -> str:
    if n == 1:
        return ("with one agent there is no other agent to observe the action: add an agent that measures the "
                "state (or make B zero after time 1, or use H = 1)")
    j0 = min(failing)
    k0 = (j0 + 1) % n
    comp = _components_text(moved[j0])
    fix = (f"let another agent measure a state that agent {j0 + 1}'s control moves ({comp}, the nonzero "
           f"rows of B_{{{j0 + 1},h}}): e.g. give agent {k0 + 1}'s E a nonzero entry in column "
           f"{moved[j0][0] + 1} (each agent also measuring a neighbour's state), or let agent {j0 + 1}'s "
           "control also move a state another agent measures; an agent that does not act at a time should "
           "have B = 0 there")
    if len(failing) > 1:
        fix += "; the same for every agent listed"
    return fix


def _partial_nestedness(f: _Facts) -> Condition:
    """If U_{j,t} influences an observation in agent k's information at time s, then agent
    k at s knows agent j's information at t (of the baseline)."""
    name = "partial nestedness (baseline)"
    found = _pn_violation(f)
    if found is None:
        return Condition(name, True, "holds")
    j, t, k, s = found.actor, found.time, found.influenced, found.influenced_time
    k2, s2, worst = found.knower, found.known_time, found.worst
    rel = f.rel
    reason = (f"not partially nested: U_{{{j + 1},{t}}} influences Y_{{{k + 1},{s}}}, "
              f"but agent {k2 + 1} at time {s2} does not know agent {j + 1}'s information "
              f"at time {t} (Y_{{{j + 1},{worst}}} becomes common "
              f"{_fmt_release(rel[j][worst - 1])})")
    late = [tp for tp in range(1, t + 1) if f.release_of(j, tp) > s2]
    seen = f"agent {k + 1}'s observation at time {s}" if k != j else \
        f"agent {j + 1}'s own observation at time {s}, which becomes common at time {s2}"
    explanation = (
        "Partial nestedness asks that whoever is influenced by an action knows what the actor knew when it "
        f"acted. Agent {j + 1}'s control at time {t} reaches {seen} (through B_{{{j + 1},{t}}}, the dynamics "
        f"and E_{{{k + 1},{s}}}), but agent {k2 + 1} at time {s2} does not know agent {j + 1}'s observations "
        f"at time{'s' if len(late) > 1 else ''} {_times_text(late)}: the baseline releases "
        f"Y_{{{j + 1},{worst}}} {_fmt_release(rel[j][worst - 1])}. Without it the optimal strategy may be "
        "nonlinear (Witsenhausen's counterexample, the paper's Lemma 1).")
    fix = (f"release agent {j + 1}'s observations up to time {t} by time {s2} (a release time <= {s2} for "
           + ", ".join(f"Y_{{{j + 1},{tp}}}" for tp in late)
           + " in the baseline, e.g. the one_step_delay structure when the influence takes a step), or remove "
           f"the influence (B_{{{j + 1},{t}}} = 0, or agent {k + 1} not measuring the state it moves)")
    return Condition(name, False, reason, explanation, fix)


class _PNViolation(NamedTuple):
    """A violation of partial nestedness (0-based agents, 1-based times): U_{actor,time}
    influences Y_{influenced,influenced_time}, which agent ``knower`` knows at ``known_time``
    before all of I_{actor,time} is common; ``worst``: the time of the actor's observation
    released last."""

    actor: int
    time: int
    influenced: int
    influenced_time: int
    knower: int
    known_time: int
    worst: int


def _pn_violation(f: _Facts) -> Optional[_PNViolation]:
    """The first :class:`_PNViolation` (0-based agents, 1-based times): U_{j,t} influences
    Y_{k,s}, which agent k2 knows at s2 before all of I_{j,t} is common (worst: the time of
    agent j's observation released last); None when partially nested."""
    latest = [_latest_release(f, j) for j in range(f.n)]
    for t in range(1, f.H):
        for j in range(f.n):
            Bj = f.B_of(j, t)
            if not np.any(Bj != 0):
                continue
            need, worst = latest[j][t - 1]      # when all of I_{j,t} is common; the time released last
            M = Bj.copy()
            # PN can only fail at times s < need (agent k != j at s, or everyone at the release
            # time R(j, s) >= s of one of agent j's own later observations)
            for s in range(t + 1, min(need, f.H + 1)):
                if not np.any(M != 0):
                    break
                for k in range(f.n):
                    if not _influences(f.E_of(k, s), M):
                        continue
                    for (k2, s2) in _knowers(f, j, k, s):
                        if need > s2:
                            return _PNViolation(actor=j, time=t, influenced=k, influenced_time=s, knower=k2,
                                                known_time=s2, worst=worst)
                M = f.A[s - 1] @ (M / np.max(np.abs(M)))      # rescaled: a fast A never overflows it
    return None


def _latest_release(f: _Facts, j: int):
    """[(max R(j, tp) over tp <= t, the first tp attaining it) for t = 1..H] (0-based agent):
    prefix maxima in one pass, not one scan per t."""
    out, need, worst = [], -1, 0
    for tp in range(1, f.H + 1):
        r = f.release_of(j, tp)
        if r > need:
            need, worst = r, tp
        out.append((need, worst))
    return out


def _knowers(f: _Facts, j: int, k: int, s: int):
    """Who knows Y_{k,s} and from when: agent k from s (unless k is the actor j), and
    everyone (the first agent other than j stands for them) from its release."""
    out = [] if k == j else [(k, s)]
    if f.release_of(k, s) <= f.H and f.n > 1:
        out.append((next(x for x in range(f.n) if x != j), f.release_of(k, s)))
    return out


#: The paper's conditions, in the order :func:`check_conditions` reports them: each takes
#: the problem's facts and returns its :class:`Condition` with the reason.
RULES = (_assumption_1, _assumption_2, _assumption_3, _partial_nestedness)


def require_conditions(problem: Problem) -> None:
    """Raise :class:`ProblemError` with the first failing condition's reason."""
    for c in check_conditions(problem):
        if not c.holds:
            raise ProblemError(c.reason)
