"""Figures (matplotlib's object API: no global state; matplotlib is imported only when a
figure is drawn): the paper's Figures 1 and 2 from an experiment, the relaxation study, the
schedule and cost split of a solution (:func:`plot_solution`) or a stationary result
(:func:`plot_stationary`), and the trade-off curves of a frontier."""

from __future__ import annotations

import io
from typing import Dict, List, Optional, Sequence

import numpy as np

from .answers import write_atomic

__all__ = ["make_figure1", "make_figure2", "figure1", "figure2", "relax_gaps", "relax_curves", "CELL_CATEGORIES",
           "cell_categories", "make_schedule_figure", "solution_figure", "stationary_grid", "stationary_figure",
           "plot_solution", "plot_stationary"]

_LABELS = {"one_step_delay": "one-step delay", "one_direction_one_step_delay": "one-direction\none-step delay",
           "single_controller": "single controller", "turn_based": "turn-based"}


def _save(fig, path):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130, bbox_inches="tight")
    write_atomic(path, buf.getvalue())


def make_figure1(rows, structures: Sequence[str], alphas: Sequence[float]):
    """Figure 1 as a matplotlib Figure: (a) mean control and communication cost, stacked;
    (b) mean number of shared elements.  Bars coloured by alpha (a sequential map); each
    legend sits outside its axes, so it never covers a bar."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    fig = Figure(figsize=(13, 5.2), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    width = 0.8 / max(len(alphas), 1)
    x = np.arange(len(structures))
    cmap = colormaps["viridis"]
    colors = [cmap(0.1 + 0.75 * j / max(len(alphas) - 1, 1)) for j in range(len(alphas))]
    for j, a in enumerate(alphas):
        ctrl = [np.mean([r.control_cost for r in rows if r.structure == s and r.alpha == a]) for s in structures]
        comm = [np.mean([r.communication_cost for r in rows if r.structure == s and r.alpha == a]) for s in structures]
        shared = [np.mean([r.shared_elements for r in rows if r.structure == s and r.alpha == a]) for s in structures]
        pos = x - 0.4 + width * (j + 0.5)
        ax1.bar(pos, ctrl, width, color=colors[j], edgecolor="k", linewidth=0.4, label=f"alpha = {a:g}")
        ax1.bar(pos, comm, width, bottom=ctrl, color=colors[j], alpha=0.4, hatch="//", edgecolor="k",
                linewidth=0.4)
        ax2.bar(pos, shared, width, color=colors[j], edgecolor="k", linewidth=0.4, label=f"alpha = {a:g}")
    for ax in (ax1, ax2):
        ax.set_xticks(x)
        ax.set_xticklabels([_LABELS.get(s, s) for s in structures], fontsize=8)
        ax.set_xlabel("baseline sharing protocol")
    n_seeds = len({r.seed for r in rows})
    ax1.set_ylabel("mean cost (cost units)")
    ax1.set_title(f"(a) optimal cost: control (solid) + communication (hatched)\nmean of {n_seeds} seeds",
                  fontsize=10)
    handles = [Patch(facecolor=c, edgecolor="k", label=f"alpha = {a:g}") for c, a in zip(colors, alphas)]
    handles += [Patch(facecolor="0.5", edgecolor="k", label="control cost"),
                Patch(facecolor="0.5", alpha=0.4, hatch="//", edgecolor="k", label="communication cost")]
    ax1.legend(handles=handles, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3,
               frameon=False)
    ax2.set_ylabel("mean number of additionally shared elements")
    ax2.set_title(f"(b) additionally shared elements at the optimum\nmean of {n_seeds} seeds", fontsize=10)
    ax2.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=len(alphas), frameon=False)
    return fig


def figure1(rows, path: str, structures: Sequence[str], alphas: Sequence[float]) -> None:
    """Write :func:`make_figure1` to ``path`` (PNG, whole or not at all)."""
    _save(make_figure1(rows, structures, alphas), path)


def make_figure2(data: Dict[str, dict], alpha_max: float = 0.6):
    """Figure 2 as a matplotlib Figure: total cost against alpha for the best schedule with
    each number N of shared elements, one colour per N from a sequential map (colour bar),
    the lower envelope dashed; the legend sits outside the axes."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import BoundaryNorm
    from matplotlib.figure import Figure

    keys = list(data)
    fig = Figure(figsize=(6.2 * len(keys) + 1.2, 5.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(keys)))
    alpha = np.linspace(0.0, alpha_max, 121)
    cmap = colormaps["viridis"]
    n_max = max(len(data[k]["by_count"]) for k in keys) - 1
    norm = BoundaryNorm(np.arange(-0.5, n_max + 1.5), cmap.N)
    for ax, key, tag in zip(axes, keys, "abcd"):
        by = data[key]["by_count"]
        Ns = [N for N in range(len(by)) if np.isfinite(by[N])]
        lines = np.array([by[N] + alpha * N for N in Ns])
        for k, N in enumerate(Ns):
            ax.plot(alpha, lines[k], lw=1.2, color=cmap(norm(N)))
        ax.plot(alpha, lines.min(axis=0), "--", color="crimson", lw=2.2, label="optimum (lower envelope)")
        ax.set_xlabel("communication price alpha (cost per shared element)")
        ax.set_ylabel("total cost J = control + communication (cost units)")
        ax.set_title(f"({tag}) {_LABELS.get(key, key).replace(chr(10), ' ')}, seed {data[key]['seed']}:\n"
                     "total cost of the best schedule sharing N elements", fontsize=10)
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), frameon=False)
    cb = fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=list(axes), pad=0.02,
                      ticks=np.arange(0, n_max + 1, max(1, (n_max + 1) // 11)))
    cb.set_label("N = number of additionally shared elements")
    return fig


def figure2(data: Dict[str, dict], path: str, alpha_max: float = 0.6) -> None:
    """Write :func:`make_figure2` to ``path`` (PNG, whole or not at all)."""
    _save(make_figure2(data, alpha_max), path)


def relax_gaps(rows, path: str) -> None:
    """Distribution of the relaxation search's relative gap to the exact optimum, per structure."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.2))
    ax = fig.subplots()
    structures = list(dict.fromkeys(r.structure for r in rows))
    floor = 1e-12
    for j, s in enumerate(structures):
        g = np.sort([max(r.relative_gap, floor) for r in rows if r.structure == s])
        ax.step(g, np.arange(1, len(g) + 1) / len(g), where="post", color=f"C{j}",
                label=f"{_LABELS.get(s, s).replace(chr(10), ' ')} ({np.mean([x <= 1e-9 for x in g]):.0%} exact)")
    ax.set_xscale("log")
    ax.set_xlabel(f"relative gap to the exact optimum (gaps below {floor:g} drawn at {floor:g})")
    ax.set_ylabel("fraction of instances")
    ax.set_title(f"relaxation + rounding + local search: {len(rows)} instances")
    ax.legend(fontsize=8, loc="lower right")
    _save(fig, path)


def relax_curves(rows, path: str, count: int = 4) -> None:
    """Relaxed objective against optimisation step (best restart) for a few instances."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.2))
    ax = fig.subplots()
    picked = []
    for r in rows:                      # first instance of each structure, then any
        if r.structure not in {p.structure for p in picked}:
            picked.append(r)
    picked = picked[:count]
    for j, r in enumerate(picked):
        h = r.history[int(np.argmin(r.history[:, -1]))]
        ax.plot(np.arange(len(h)), h / r.exact_total, color=f"C{j}",
                label=f"{_LABELS.get(r.structure, r.structure).replace(chr(10), ' ')}, seed {r.seed}, alpha {r.alpha:g}")
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="exact optimum")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("relaxed J(w) + alpha w  /  exact optimum")
    ax.legend(fontsize=8)
    _save(fig, path)


# ----------------------------------------------------------------------------- a solution's or stationary result's schedule

#: schedule cell categories drawn by :func:`make_schedule_figure`, in order: (label, colour)
CELL_CATEGORIES = (("common at once by the baseline (nothing to decide)", "#9e9e9e"),
                   ("not shared: private until the baseline releases it", "#f4f1de"),
                   ("shared at its own time", "#1f5fa8"),
                   ("shared later, before the baseline's release (number: steps after t)", "#e07b1f"))
#: the figures' resolution (dots per inch), fixed so that cell positions map to pixels exactly
SCHEDULE_DPI = 100


def cell_categories(grid) -> np.ndarray:
    """:func:`jcco_jax.answers.schedule_grid` codes -> :data:`CELL_CATEGORIES` indices:
    0 baseline (code -1), 1 not shared (0), 2 shared at its own time (1), 3 shared later (>= 2)."""
    g = np.asarray(grid)
    return np.select([g < 0, g == 0, g == 1], [0, 1, 2], 3).astype(int)


def make_schedule_figure(grid, costs: Sequence[tuple], title: str = "",
                         time_label: str = "label time t of the observation $Y_{i,t}$",
                         row_labels: Sequence[str] = (), bound: Optional[float] = None):
    """The schedule as an agent x time grid of coloured cells and, below it, the cost split.

    grid: (n, T) codes of :func:`jcco_jax.answers.schedule_grid` (-1 baseline, 0 not shared,
    d + 1 shared d steps after t); costs: ``(label, control, communication)`` per bar (the
    first is the optimum); bound: a lower bound drawn as a dashed line where it is below the
    optimum.  Returns ``(figure, categories)`` with the (n, T) :data:`CELL_CATEGORIES`
    indices drawn: cell (i, t) is the rectangle [t - 0.5, t + 0.5] x [i - 0.5, i + 0.5] in
    the first axes' data coordinates (agent 1 on top)."""
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    grid = np.asarray(grid, dtype=int)
    n, T = grid.shape
    cats = cell_categories(grid)
    width = float(np.clip(5.5 + 0.32 * T, 9.0, 20.0))
    h_sched = 0.9 + 0.32 * n
    fig = Figure(figsize=(width, h_sched + 3.6), dpi=SCHEDULE_DPI, layout="constrained")
    ax, axc = fig.subplots(2, 1, height_ratios=[h_sched, 2.2])
    cmap = ListedColormap([c for _, c in CELL_CATEGORIES])
    norm = BoundaryNorm(np.arange(-0.5, len(CELL_CATEGORIES)), cmap.N)
    ax.pcolormesh(np.arange(T + 1) + 0.5, np.arange(n + 1) + 0.5, cats, cmap=cmap, norm=norm,
                  edgecolors="white", linewidth=0.6)
    ax.set_xlim(0.5, T + 0.5)
    ax.set_ylim(n + 0.5, 0.5)                       # agent 1 on top
    if T * n <= 2000:
        for i in range(n):
            for t in range(T):
                if grid[i, t] >= 2:
                    ax.text(t + 1.2, i + 1.15, str(grid[i, t] - 1), fontsize=7, color="white", ha="center",
                            va="center")
    step = max(1, int(np.ceil(T / 40)))
    ax.set_xticks(np.arange(1, T + 1, step))
    ax.set_yticks(np.arange(1, n + 1, max(1, int(np.ceil(n / 30)))))
    if row_labels:
        ax.set_yticks(np.arange(1, n + 1))
        ax.set_yticklabels(row_labels, fontsize=8)
    ax.set_xlabel(time_label)
    ax.set_ylabel("agent i")
    shared = int((cats >= 2).sum())
    noun = "observation" if shared == 1 else "observations"
    ax.set_title((title + "\n" if title else "") + f"optimal schedule: {shared} {noun} shared", fontsize=10)
    ax.legend(handles=[Patch(facecolor=c, edgecolor="0.4", label=lab) for lab, c in CELL_CATEGORIES], fontsize=8,
              loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    _draw_costs(axc, costs, bound)
    return fig, cats


def _draw_costs(axc, costs: Sequence[tuple], bound: Optional[float]) -> None:
    """The cost split of :func:`make_schedule_figure`: one stacked bar per ``(label, control,
    communication)``, the bound dashed where it is below the first (the optimum)."""
    labels = [c[0] for c in costs]
    ctrl = np.array([c[1] for c in costs], dtype=float)
    comm = np.array([c[2] for c in costs], dtype=float)
    y = np.arange(len(costs))
    axc.barh(y, ctrl, color="#4c72b0", edgecolor="k", linewidth=0.4, label="control cost")
    axc.barh(y, comm, left=ctrl, color="#b9b0d9", hatch="//", edgecolor="k", linewidth=0.4,
             label="communication cost")
    lo = float(np.min(ctrl)) * 0.9
    hi = float(np.max(ctrl + comm))
    axc.set_xlim(lo, hi + 0.18 * (hi - lo))
    for k in range(len(costs)):
        axc.text(ctrl[k] + comm[k] + 0.01 * (hi - lo), k, f"{ctrl[k] + comm[k]:.4g}", va="center", fontsize=8)
    if bound is not None and bound < ctrl[0] + comm[0] - 1e-12 * abs(ctrl[0] + comm[0]):
        axc.axvline(bound, color="crimson", ls="--", lw=1.2, label="certified lower bound")
    axc.set_yticks(y)
    axc.set_yticklabels(labels, fontsize=8)
    axc.set_ylim(len(costs) - 0.5, -0.5)
    axc.set_xlabel("cost (cost units; axis starts at 90% of the least control cost)")
    axc.set_title("cost split: control + communication", fontsize=10)
    axc.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)


def _release_labels(release, n: int) -> List[str]:
    """``agent i`` with the baseline's delay where it is the same for every time."""
    out = []
    for i in range(n):
        d = {r - (t + 1) for t, r in enumerate(release[i]) if r is not None}
        if len(d) == 1:
            k = d.pop()
            out.append(f"agent {i + 1} (baseline: at t{f'+{k}' if k else ''})")
        else:
            out.append(f"agent {i + 1}")
    return out


def solution_figure(sol):
    """:func:`make_schedule_figure` of a :class:`~jcco_jax.solve.Solution` (agent x label time)."""
    from .answers import bound_json, full_sharing_total, schedule_grid

    s = sol.search
    full = full_sharing_total(sol)
    costs = [("optimal", sol.control_cost, sol.communication_cost),
             ("no sharing", s.no_sharing_control, 0.0),
             ("full sharing", s.full_sharing_control, full - s.full_sharing_control)]
    bound = bound_json(s)
    return make_schedule_figure(schedule_grid(sol.info, sol.bits), costs, title=sol.problem.name,
                                row_labels=_release_labels(sol.info.release, sol.info.agents),
                                bound=None if bound["proven_optimal"] else bound["lower"])


def stationary_grid(res) -> np.ndarray:
    """(n, period) codes of a stationary schedule (as :func:`jcco_jax.answers.schedule_grid`):
    -1 common at once by the baseline, 1 shares its current observation, 0 keeps it."""
    model = res.model
    n, p = model.problem.agents, model.period
    g = np.zeros((n, res.period), dtype=int)
    for i in range(1, n + 1):
        for j in range(res.period):
            g[i - 1, j] = -1 if model.delay[i - 1, j % p] == 0 else (1 if i in res.schedule[j] else 0)
    return g


def stationary_figure(res):
    """:func:`make_schedule_figure` of a :class:`~jcco_jax.stationary.solve.StationaryResult`
    (agent x phase of the periodic schedule; average costs per stage)."""
    costs = [("optimal (average per stage)", res.control_cost, res.communication_cost),
             ("no sharing", res.no_sharing.control_cost, res.no_sharing.communication_cost),
             ("full sharing", res.full_sharing.control_cost, res.full_sharing.communication_cost)]
    return make_schedule_figure(stationary_grid(res), costs, title=res.name, time_label="phase of the period")


def _save_exact(fig, path):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)
    write_atomic(path, buf.getvalue())


def plot_solution(sol, path: str) -> np.ndarray:
    """Write :func:`solution_figure` to ``path`` (PNG, whole or not at all); returns the categories."""
    fig, cats = solution_figure(sol)
    _save_exact(fig, path)
    return cats


def plot_stationary(res, path: str) -> np.ndarray:
    """Write :func:`stationary_figure` to ``path`` (PNG, whole or not at all); returns the categories."""
    fig, cats = stationary_figure(res)
    _save_exact(fig, path)
    return cats


# ----------------------------------------------------------------------------- the trade-off (issue 22)

__all__ += ["make_frontier_figure", "plot_frontier", "frontier_grid"]


def make_frontier_figure(fr, title: str = ""):
    """(a) least control cost against shared elements (the Pareto points, a step curve);
    (b) J*(lambda) against the price scale lambda, breakpoints marked."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4.6), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    e = np.array([p.elements for p in fr.points] + [fr.max_elements])
    c = np.array([p.control_cost for p in fr.points])
    ax1.step(e, np.r_[c, c[-1]], where="post", color="C0")
    ax1.plot(e[:-1], c, "o", color="C0", ms=4, label="Pareto point (exact)" if fr.exact else "Pareto point")
    lows = np.array([p.lower for p in fr.points])
    if not fr.exact:
        ax1.plot(e[:-1], lows, "v", color="C3", ms=4, label="certified lower bound")
    ax1.set_xlabel("shared observation elements")
    ax1.set_ylabel("least control cost")
    ax1.legend(loc="upper right")
    brk = np.array([p.lambda_from for p in fr.envelope[1:]])
    last = brk.max() * 1.3 if len(brk) else 1.0
    lam = np.linspace(0.0, max(last, 1e-9), 400)
    J = np.min([p.control_cost + lam * p.communication_cost for p in fr.envelope], axis=0)
    ax2.plot(lam, J, color="C1")
    if len(brk):
        Jb = np.min([p.control_cost + brk * p.communication_cost for p in fr.envelope], axis=0)
        ax2.plot(brk, Jb, "o", color="C3", ms=4, label=f"{len(brk)} breakpoints")
        ax2.legend(loc="lower right")
    ax2.set_xlabel(r"price scale $\lambda$ (every $\alpha_i \times \lambda$)")
    ax2.set_ylabel(r"$J^*(\lambda)$")
    if title:
        fig.suptitle(title)
    return fig


def plot_frontier(fr, path: str, title: str = "") -> None:
    """:func:`make_frontier_figure` written to ``path`` (PNG, whole or not at all)."""
    _save(make_frontier_figure(fr, title), path)


def frontier_grid(curves: Dict[str, list], path: str) -> None:
    """The experiment's frontiers, one panel per structure: least control cost against
    shared elements for every seed.  curves: {structure: [(elements (p,), control (p,)), ...]}."""
    from matplotlib.figure import Figure

    names = list(curves)
    fig = Figure(figsize=(4 * max(len(names), 1), 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, max(len(names), 1)))
    for ax, s in zip(axes, names):
        for j, (e, c) in enumerate(curves[s]):
            ax.step(e, c, where="post", color="C0", alpha=0.55, lw=1)
        ax.set_title(_LABELS.get(s, s).replace("\n", " "))
        ax.set_xlabel("shared elements")
    axes[0].set_ylabel("least control cost (each seed)")
    _save(fig, path)
