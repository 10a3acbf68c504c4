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


# ----------------------------------------------------------------------------- jcco solve / stationary --plot

def _png_pixels(fig):
    """The figure as written by the CLI (PNG at the figure's dpi), read back: (rows, cols, 3) floats."""
    import io

    from matplotlib.image import imread
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)
    buf.seek(0)
    return imread(buf)[..., :3]


def _cell_colours(fig, img, n, T):
    """Colour of each schedule cell read from the picture, a quarter cell from its lower
    left corner (clear of the white cell borders and of the digit at the centre)."""
    _draw(fig)                                     # the constrained layout places the axes at drawing
    ax = fig.axes[0]
    H = img.shape[0]
    out = np.zeros((n, T, 3))
    for i in range(n):
        for t in range(T):
            x, y = ax.transData.transform((t + 1 - 0.25, i + 1 + 0.25))     # agent i+1 (y grows downwards)
            out[i, t] = img[int(round(H - y)), int(round(x))]
    return out


def _categories_from_colours(colours):
    from jcco_jax.figures import CELL_CATEGORIES
    ref = np.array([_rgb(c) for _, c in CELL_CATEGORIES])
    d = np.linalg.norm(colours[..., None, :] - ref, axis=-1)
    assert np.all(d.min(axis=-1) < 0.02), "a cell's colour is none of the categories'"
    return d.argmin(axis=-1)


def test_schedule_figure_cells_are_the_grid_and_legible():
    from jcco_jax.figures import CELL_CATEGORIES, make_schedule_figure
    grid = np.array([[-1, -1, -1, -1, -1, -1, -1],
                     [1, 0, 3, 1, 0, 0, 2],
                     [0, 1, 1, 2, 0, 1, 0]])
    fig, cats = make_schedule_figure(grid, [("optimal", 10.0, 1.5), ("no sharing", 12.0, 0.0),
                                            ("full sharing", 9.5, 3.0)], title="synthetic", bound=11.0)
    want = np.select([grid < 0, grid == 0, grid == 1], [0, 1, 2], 3)
    np.testing.assert_array_equal(cats, want)
    img = _png_pixels(fig)
    np.testing.assert_array_equal(_categories_from_colours(_cell_colours(fig, img, 3, 7)), want)
    r = _draw(fig)
    ax, axc = fig.axes[:2]
    assert len({_rgb(c) for _, c in CELL_CATEGORIES}) == len(CELL_CATEGORIES)
    bars = [p.get_window_extent(r) for p in axc.patches]
    assert len(bars) == 6                                      # control + communication, three schedules
    for a in (ax, axc):
        box = a.get_legend().get_window_extent(r)
        assert not box.overlaps(ax.get_window_extent(r)) and not box.overlaps(axc.get_window_extent(r))
        fb = fig.bbox
        assert fb.x0 <= box.x0 and box.x1 <= fb.x1 and fb.y0 <= box.y0 and box.y1 <= fb.y1, "legend cut off"
        assert a.get_xlabel() and a.get_title()
    assert [t.get_text() for t in ax.texts] == ["2", "1", "1"]         # steps after t of the later shares
    assert any(ln.get_linestyle() == "--" for ln in axc.get_lines())  # the bound, below the optimum


def _expected_categories(answer, n, H, common_at_once):
    """From the --json answer alone: 0 common at once (no option), 1 not shared, 2 shared at
    its own time, 3 shared later."""
    cats = np.ones((n, H), dtype=int)
    for (i, t) in common_at_once:
        cats[i - 1, t - 1] = 0
    for b, o in zip(answer["optimal"]["bits"], answer["sharing_options"]):
        if b:
            cats[o["agent"] - 1, o["label_time"] - 1] = 2 if o["share_time"] == o["label_time"] else 3
    return cats


def test_solve_plot_cells_match_the_answers_bits(tmp_path, capsys):
    import json

    import jcco_jax
    from jcco_jax.cli import main
    from jcco_jax.experiment import random_instance
    from jcco_jax.figures import solution_figure
    from jcco_jax.problem import problem_to_dict
    p = random_instance(1, "single_controller", n=3, H=20, alpha=0.1)        # tests/test_report.py's problem
    path = tmp_path / "sc3.json"
    path.write_text(json.dumps(problem_to_dict(p)))
    png = tmp_path / "schedule.png"
    assert main(["solve", str(path), "--json", "--plot", str(png)]) == 0
    ans = json.loads(capsys.readouterr().out)
    # single controller: agent 1's observations are common at once, agents 2, 3 have options
    want = _expected_categories(ans, 3, 20, [(1, t) for t in range(1, 21)])
    assert 0 < (want == 2).sum() < 40                                         # a mixed schedule
    from matplotlib.image import imread
    img = imread(str(png))[..., :3]
    fig, cats = solution_figure(jcco_jax.solve(p, policy=False))              # the same layout, for positions
    np.testing.assert_array_equal(cats, want)
    assert img.shape[:2] == (int(round(fig.bbox.height)), int(round(fig.bbox.width)))
    np.testing.assert_array_equal(_categories_from_colours(_cell_colours(fig, img, 3, 20)), want)


def test_stationary_plot(tmp_path, capsys):
    import json

    from jcco_jax import time_invariant_problem
    from jcco_jax.cli import main
    from jcco_jax.problem import problem_to_dict
    p = time_invariant_problem(A=[[0.95]], B=[[[1.0]], [[-0.8]]], E=[[[1.1]], [[0.9]]], Sigma_0=[[0.6]],
                               Sigma_obs=[[[1.2]], [[0.7]]], Q1=[[1.0]], Q2=np.eye(2), Sigma_1=[[1.0]],
                               baseline={"structure": "one_step_delay"}, alpha=0.02, horizon=4)
    path = tmp_path / "ti.json"
    path.write_text(json.dumps(problem_to_dict(p)))
    png = tmp_path / "st.png"
    assert main(["stationary", str(path), "--json", "--plot", str(png)]) == 0
    ans = json.loads(capsys.readouterr().out)
    want = np.array([[2 if i in s else 1 for s in ans["schedule"]] for i in (1, 2)])  # one-step delay: no "-"
    from matplotlib.image import imread
    img = imread(str(png))[..., :3]
    from jcco_jax.figures import stationary_figure
    from jcco_jax.stationary import solve_stationary
    fig, cats = stationary_figure(solve_stationary(p))
    np.testing.assert_array_equal(cats, want)
    np.testing.assert_array_equal(_categories_from_colours(_cell_colours(fig, img, 2, ans["period"])), want)
