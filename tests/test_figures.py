"""Figures 1 and 2 can be read at a glance: legends never cover the data, one colour per N.

The figures are built from synthetic experiment rows (no solving), drawn with the Agg
canvas, and their matplotlib objects inspected: window extents of the legends against
those of the bars and of the axes, the line colours, the colour bar.
"""

import numpy as np

from jcco_jax.experiment import ExperimentRow
from jcco_jax.figures import figure1, figure2, make_figure1, make_figure2

STRUCTURES = ["one_step_delay", "one_direction_one_step_delay", "single_controller", "turn_based"]
ALPHAS = [0.05, 0.1, 0.2, 0.5]


def _rows():
    rng = np.random.default_rng(0)
    rows = []
    for si, s in enumerate(STRUCTURES):
        for seed in range(1, 4):
            for a in ALPHAS:
                shared = int(max(0, 12 - 20 * a + rng.integers(0, 3) - si))
                ctrl = 40.0 + 3 * si + 8 * a + rng.uniform(0, 1)
                rows.append(ExperimentRow(s, seed, a, ctrl + a * shared, ctrl, a * shared, shared, "", ""))
    return rows


def _fig2_data():
    N = np.arange(22)
    return {k: {"seed": 1, "by_count": 48.0 - 6.0 * (1 - np.exp(-N / (4.0 + j)))}
            for j, k in enumerate(["one_step_delay", "one_direction_one_step_delay"])}


def _rgb(c):
    from matplotlib.colors import to_rgb
    return tuple(np.round(to_rgb(c), 6))


def _draw(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    FigureCanvasAgg(fig).draw()
    return fig.canvas.get_renderer()


def test_figure1_legends_do_not_cover_bars():
    fig = make_figure1(_rows(), STRUCTURES, ALPHAS)
    r = _draw(fig)
    axes = fig.axes[:2]
    bars = [p.get_window_extent(r) for ax in axes for p in ax.patches]
    assert len(bars) == 2 * len(STRUCTURES) * len(ALPHAS) + len(STRUCTURES) * len(ALPHAS)
    for ax in axes:
        leg = ax.get_legend()
        assert leg is not None
        box = leg.get_window_extent(r)
        assert not any(box.overlaps(b) for b in bars), "a legend covers a bar"
        assert not box.overlaps(ax.get_window_extent(r)), "a legend lies inside the axes"
        fb = fig.bbox
        assert fb.x0 <= box.x0 and box.x1 <= fb.x1 and fb.y0 <= box.y0 and box.y1 <= fb.y1, "legend cut off"
    # one colour per alpha, the same in both panels
    colors = {tuple(np.round(p.get_facecolor()[:3], 6)) for p in axes[1].patches}
    assert len(colors) == len(ALPHAS)


def test_figure2_one_colour_per_count_and_a_colour_bar():
    data = _fig2_data()
    fig = make_figure2(data)
    r = _draw(fig)
    panels = [ax for ax in fig.axes if ax.get_legend() is not None]
    assert len(panels) == 2
    for ax in panels:
        lines = ax.get_lines()
        n_lines = [ln for ln in lines if ln.get_linestyle() == "-"]
        assert len(n_lines) == 22
        cols = [_rgb(ln.get_color()) for ln in n_lines]
        assert len(set(cols)) == 22, "two values of N share a colour"
        # sequential: the luminance changes monotonically with N
        lum = [0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2] for c in cols]
        d = np.diff(lum)
        assert np.all(d > 0) or np.all(d < 0)
        env = [ln for ln in lines if ln.get_linestyle() == "--"]
        assert len(env) == 1 and _rgb(env[0].get_color()) not in set(cols)
        box = ax.get_legend().get_window_extent(r)
        assert not box.overlaps(ax.get_window_extent(r)), "the legend lies inside the axes"
    # a colour bar (an extra axes) labelled by N, spanning 0..21
    cbars = [ax for ax in fig.axes if ax not in panels]
    assert len(cbars) == 1 and "N" in cbars[0].get_ylabel()
    lo, hi = sorted(cbars[0].get_ylim())
    assert lo <= 0 and hi >= 21


def test_figures_write_png(tmp_path):
    figure1(_rows(), str(tmp_path / "f1.png"), STRUCTURES, ALPHAS)
    figure2(_fig2_data(), str(tmp_path / "f2.png"))
    for name in ("f1.png", "f2.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
