"""The paper's Figures 1 and 2 from an experiment (matplotlib's object API: no global state)."""

from __future__ import annotations

import io
from typing import Dict, Sequence

import numpy as np

from .answers import write_atomic

__all__ = ["make_figure1", "make_figure2", "figure1", "figure2", "relax_gaps", "relax_curves"]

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
