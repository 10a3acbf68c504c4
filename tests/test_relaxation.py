"""The relaxed cost J(w) (both engines) against exact schedule costs, the Ho-Chu optimum of
the channel problem, finite differences; the gradient search and its guarantees."""

import inspect
import os
import pickle
import subprocess
import sys
import zlib

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.test_util import check_grads

import compile_settings

import jcco_jax
from jcco_jax import compile_structure, exhaustive_search, relaxation as R
from jcco_jax.relaxation import rounding
from jcco_jax._numerics import as_jax
from jcco_jax.schedule import control_cost, schedule_costs
from problems import random_problem
from reference import all_schedule_costs, ho_chu, prices, problem_options, shares_of

CASES = [
    dict(structure="one_direction_one_step_delay", n=3, H=2),
    dict(structure="single_controller", n=2, H=4, delay=2),
    dict(structure="turn_based", n=2, H=3),
    dict(structure="release", n=3, H=2),
    dict(structure="one_step_delay", n=2, H=2, dx=2, dys=[2, 1], dus=[1, 2]),
    dict(structure="release", n=2, H=3, dx=2, dys=[1, 2], singular=True),
]


_J = jax.jit(R.relaxed_control_cost)
_Jd = jax.jit(R.relaxed_control_cost_decomposition)
_obj = jax.jit(R.relaxed_objective)
_obj_d = jax.jit(R.relaxed_objective_decomposition)


def _id(c):
    return f"{c['structure']}-n{c['n']}-H{c['H']}-dx{c.get('dx', 1)}{'-singular' if c.get('singular') else ''}"


def _case(c):
    rng = np.random.default_rng(zlib.crc32(_id(c).encode()))
    kw = {k: v for k, v in c.items() if k != "structure"}
    return random_problem(rng, c["structure"], **kw), rng


@pytest.fixture(scope="module", params=CASES, ids=_id)
def case(request):
    p, rng = _case(request.param)
    return p, compile_structure(p), R.relaxed_problem(p), R.relaxed_tables(p), rng


def test_vertices_equal_the_ho_chu_optimum_of_the_schedule(case):
    """At every 0/1 vertex both engines give the Ho-Chu optimum of that exact schedule: an
    independent NumPy QP (tests/reference.py) on the reference's own option list and schedule
    enumeration, not the library's control_cost."""
    p, info, rp, rt, _ = case
    opts, bits, exact, _ = all_schedule_costs(p)
    assert [(o.agent, o.label_time, o.share_time) for o in info.options] == opts
    assert len(bits) == info.n_schedules
    w = jnp.asarray(bits, jnp.float64)
    a = np.asarray(jax.jit(jax.vmap(R.relaxed_control_cost, in_axes=(None, 0)))(rp, w))
    d = np.asarray(jax.jit(jax.vmap(R.relaxed_control_cost_decomposition, in_axes=(None, 0)))(rt, w))
    np.testing.assert_allclose(a, exact, rtol=1e-9, atol=0)
    np.testing.assert_allclose(d, exact, rtol=1e-9, atol=0)


def test_interior_equals_ho_chu_of_the_channel_problem(case):
    """J(w) is the exact optimum of the problem with Gaussian common channels (independent QP)."""
    p, info, rp, rt, rng = case
    for _ in range(3):
        w = rng.uniform(size=info.n_options)
        channels = [(o[0], o[1], o[2], wi) for o, wi in zip(problem_options(p), w)]
        ref, _ = ho_chu(p, {}, channels)
        a = float(_J(rp, jnp.asarray(w)))
        d = float(_Jd(rt, jnp.asarray(w)))
        np.testing.assert_allclose([a, d], ref, rtol=1e-9)


def test_gradients_match_finite_differences(paper):
    """check_grads (reverse mode against central differences) at w = 0 and inside the box
    (vector dimensions: the directional checks of the next test use the same gradients)."""
    p, rng = paper, np.random.default_rng(3)
    info = compile_structure(p)
    rp, rt = R.relaxed_problem(p), R.relaxed_tables(p)
    k = info.n_options
    for w in (jnp.zeros(k), jnp.asarray(rng.uniform(0.1, 0.9, size=k))):     # (a NaN gradient fails these)
        check_grads(lambda x: _obj(rp, x), (w,), order=1, modes=("rev",))
        check_grads(lambda x: _obj_d(rt, x), (w,), order=1, modes=("rev",))


def test_continuous_at_the_vertices(paper):
    """Next to every vertex (every weight eps away) J equals the Ho-Chu optimum of the channel
    problem there (1e-12), and it moves linearly in eps: |J - J(vertex)| / eps is the same at
    eps = 1e-3 and 1e-6 (1 %), and at 1e-3 it is below 1 % of J's range over the vertices."""
    rp = R.relaxed_problem(paper)
    opts, bits, exact, _ = all_schedule_costs(paper)         # the vertices' Ho-Chu optima
    f = jax.jit(jax.vmap(R.relaxed_control_cost, in_axes=(None, 0)))
    slope = {}
    for eps in (1e-3, 1e-6):
        near = np.abs(bits - eps)                     # every weight eps away from its vertex
        J = np.asarray(f(rp, jnp.asarray(near)))
        ref = [ho_chu(paper, {}, [(o[0], o[1], o[2], w) for o, w in zip(opts, wv)])[0] for wv in near]
        np.testing.assert_allclose(J, ref, rtol=1e-12)
        slope[eps] = np.abs(J - exact) / eps
    assert slope[1e-3].min() > 0
    np.testing.assert_allclose(slope[1e-6], slope[1e-3], rtol=1e-2)
    assert 1e-3 * slope[1e-3].max() < 1e-2 * (exact.max() - exact.min())


def test_public_relaxed_total_cost(paper):
    info = compile_structure(paper)
    w = jnp.asarray([0.3, 0.0, 1.0, 0.7])
    val = jcco_jax.relaxed_total_cost(paper, w)
    jitted = jax.jit(lambda x: jcco_jax.relaxed_total_cost(paper, x))(w)
    np.testing.assert_allclose(float(jitted), float(val), rtol=1e-13)
    chex.assert_shape(val, ())
    g = jax.grad(lambda x: jcco_jax.relaxed_total_cost(paper, x))(w)
    chex.assert_shape(g, (info.n_options,))
    # at a vertex it is the exact total cost (the Ho-Chu optimum plus the prices; c~_0 + 0.4 = 46.347)
    b = np.array([1, 0, 0, 1])
    opts = problem_options(paper)
    exact = ho_chu(paper, shares_of(opts, b))[0] + b @ prices(paper, opts)
    assert abs(exact - 46.347) < 5e-4
    for state in (paper, R.relaxed_problem(paper), R.relaxed_tables(paper)):
        np.testing.assert_allclose(float(jcco_jax.relaxed_total_cost(state, jnp.asarray(b, jnp.float64))), exact,
                                   rtol=1e-12)
    with pytest.raises(TypeError, match="expected a RelaxedProblem or RelaxedTables"):
        jcco_jax.relaxed_total_cost(info, w)
    with pytest.raises(TypeError, match="float64"):
        jcco_jax.relaxed_total_cost(paper, jnp.zeros(4, jnp.float32))
    with pytest.raises(jcco_jax.ProblemError, match="weights: expected shape"):
        jcco_jax.relaxed_total_cost(paper, jnp.zeros(3))
    for bad in ([0.3, 0.0, 1.5, 0.7], [0.3, np.nan, 1.0, 0.7], [-0.1, 0.0, 1.0, 0.7]):
        with pytest.raises(jcco_jax.ProblemError, match=r"in \[0, 1\]"):
            jcco_jax.relaxed_total_cost(paper, jnp.asarray(bad))


def test_rounding_keeps_the_earliest_share():
    p, _ = _case(dict(structure="single_controller", n=2, H=4, delay=2))
    info = compile_structure(p)
    w = np.full(info.n_options, 0.9)
    bits = R.round_weights(info, w)
    assert info.is_valid_bits(bits)
    for opts in info.choice_options:
        assert bits[opts[0]] == 1 and bits[list(opts[1:])].sum() == 0
    assert R.round_weights(info, np.full(info.n_options, 0.4)).sum() == 0


PARAM_FIELDS = ["A", "B", "E", "Sigma_1", "Sigma_0", "Sigma_obs", "Q1", "Q2"]


@pytest.mark.parametrize("which", ["paper", "vector"])
def test_optimal_cost_differentiable_in_every_problem_array(paper, which):
    """d c~_0 / d(params) of a fixed schedule against finite differences, array by array."""
    if which == "paper":
        p, bits = paper, np.array([1.0, 0.0, 0.0, 1.0])
    else:
        p, _ = _case(CASES[4])
        bits = np.zeros(compile_structure(p).n_options)
        bits[::2] = 1.0
    info = compile_structure(p)
    params, layout = as_jax(p.params), as_jax(info.layout)
    w = jnp.asarray(bits)
    cost = jax.jit(control_cost)
    # array by array: <grad, d> against central differences along d (d random, in that array only)
    grad = jax.jit(jax.grad(control_cost))(params, layout, w)
    chex.assert_tree_all_finite(grad)
    rng = np.random.default_rng(7)
    for name in PARAM_FIELDS:
        x = np.asarray(getattr(params, name))
        d = rng.normal(size=x.shape)
        eps = 1e-5 * max(1.0, np.abs(x).max())
        plus = cost(params._replace(**{name: jnp.asarray(x + eps * d)}), layout, w)
        minus = cost(params._replace(**{name: jnp.asarray(x - eps * d)}), layout, w)
        fd = float(plus - minus) / (2 * eps)
        an = float(np.sum(np.asarray(getattr(grad, name)) * d))
        assert abs(fd - an) <= 1e-6 * max(1.0, abs(an)), (name, fd, an)


def test_search_never_worse_than_its_rounding_and_finds_the_paper_optimum(paper):
    exact = exhaustive_search(paper)
    r = R.relax_search(paper, steps=60, restarts=4)
    info = compile_structure(paper)
    assert info.is_valid_bits(r.improved_bits) and info.is_valid_bits(r.rounded_bits)
    assert r.improved_total <= r.rounded_total + 1e-12
    np.testing.assert_array_equal(r.improved_bits, exact.best_bits)
    np.testing.assert_allclose(r.improved_total, exact.best_total, rtol=1e-12)
    # the reported costs are exact costs of the reported schedules (Ho-Chu, tests/reference.py)
    opts = problem_options(paper)
    for bits, tot in ((r.rounded_bits, r.rounded_total), (r.improved_bits, r.improved_total)):
        np.testing.assert_allclose(ho_chu(paper, shares_of(opts, bits))[0] + bits @ prices(paper, opts), tot,
                                   rtol=1e-12)
    np.testing.assert_allclose(float(jcco_jax.relaxed_total_cost(paper, jnp.asarray(r.weights))), r.relaxed_total,
                               rtol=1e-10)
    chex.assert_shape(r.history, (4, 60))
    assert r.history[:, -1].min() <= r.history[:, 0].min()


def test_one_sgd_step_moves_the_logits_by_minus_lr_times_the_gradient(paper):
    """The optax loop feeds the optimizer the gradient of the relaxed total cost in the logits,
    unscaled: one plain sgd step from restart 0's start (w = 1/2, theta = 0), with every
    option free (prune=False), lands at theta_1 = -lr * grad, the gradient taken independently
    by central finite differences of ``jcco_jax.relaxed_total_cost`` (the Theorem 4 engine,
    the search runs the decomposition's) composed with the sigmoid.  Asserted to 1e-6 of the
    step (measured: 1e-7); a gradient scaled by 1.01, or a step of the wrong sign, fails."""
    lr = 0.5
    r = R.relax_search(paper, steps=1, restarts=1, optimizer=optax.sgd(lr), prune=False, polish=False)
    rp = R.relaxed_problem(paper)
    k = len(r.weights)

    def total(theta):
        return float(jcco_jax.relaxed_total_cost(rp, jax.nn.sigmoid(jnp.asarray(theta, jnp.float64))))

    eps = 1e-5
    grad = np.array([(total(eps * e) - total(-eps * e)) / (2 * eps) for e in np.eye(k)])
    assert np.abs(grad).min() > 1e-3                        # every option moves (the check sees each one)
    theta1 = np.log(r.weights) - np.log1p(-r.weights)       # the logits after the step
    np.testing.assert_allclose(r.history[0, 0], total(np.zeros(k)), rtol=1e-12)   # the value before it
    np.testing.assert_allclose(theta1, -lr * grad, rtol=1e-6)


def test_search_any_optax_optimizer_and_batch_equals_single():
    probs = [random_problem(np.random.default_rng(s), "turn_based", n=2, H=3, alpha=0.05) for s in range(2)]
    opt = optax.sgd(0.5)
    batch = R.relax_search_batch(probs, steps=5, restarts=2, optimizer=opt)
    swapped = R.relax_search_batch(probs[::-1], steps=5, restarts=2, optimizer=opt)   # same compiled search
    one = swapped[0]                                  # probs[1] in the other batch position
    np.testing.assert_allclose(one.history, batch[1].history, rtol=1e-10)
    np.testing.assert_array_equal(one.improved_bits, batch[1].improved_bits)
    for p, rb in zip(probs, batch):
        assert rb.improved_total <= rb.rounded_total + 1e-12
        assert rb.improved_total >= exhaustive_search(p).best_total - 1e-12
        assert rb.engine == "decomposition"
    # without pruning every option gets a weight (same compiled search: the mask is data)
    info = compile_structure(probs[0])
    later = np.array([o.share_time > o.label_time for o in info.options])
    assert later.any()
    full = R.relax_search_batch(probs, steps=5, restarts=2, optimizer=opt, prune=False)[0]
    assert np.all(full.weights[later] > 0) and np.all(one.weights[later] == 0)
    assert info.is_valid_bits(full.improved_bits)
    assert exhaustive_search(probs[0]).best_total - 1e-12 <= full.improved_total <= full.rounded_total + 1e-12


def test_local_search_reaches_a_local_optimum(rng):
    p = random_problem(rng, "single_controller", n=2, H=4, alpha=0.02)
    info = compile_structure(p)
    params, layout = as_jax(p.params), as_jax(info.layout)
    start = np.zeros(info.n_options, np.int64)
    obs = rounding.option_observation(info)
    same = obs[:, None] == obs[None, :]
    for pairs in (False, True):
        ls = R.local_search(info, params, layout, start, pairs=pairs)
        bits, tot = ls.bits, ls.total_cost
        assert info.is_valid_bits(bits) and ls.rounds >= 1 and ls.evaluations >= info.n_options
        assert tot <= schedule_costs(p, start[None])[0] + 1e-12
        # no single move (and with pairs, no pair of moves) improves on the result
        nb = rounding.single_moves(bits, same)
        if pairs:
            nb = np.concatenate([nb, rounding.pair_moves(nb, same, np.arange(info.n_options))])
        assert all(info.is_valid_bits(b) for b in nb)
        costs = schedule_costs(p, nb) + nb @ info.layout.option_cost
        assert costs.min() >= tot - 1e-12


def test_search_rejects_bad_arguments(paper):
    with pytest.raises(jcco_jax.ProblemError, match="engine"):
        R.relax_search(paper, engine="newton")
    with pytest.raises(jcco_jax.ProblemError, match="steps"):
        R.relax_search(paper, steps=0)


_BITWISE_SCRIPT = """
import io, pickle, sys
import jax, numpy as np, optax, jcco_jax
from jcco_jax import relaxation as R
jax.config.update("jax_enable_x64", True)
p = jcco_jax.load_problem(sys.argv[1])
opt = optax.sgd(0.5, momentum=0.9)
plain = R.relax_search(p, steps=6, restarts=2, optimizer=opt)
class Tty(io.StringIO):
    def isatty(self):
        return True
sys.stderr = Tty()
shown = R.relax_search(p, steps=6, restarts=2, optimizer=opt, progress=True)
drawn = sys.stderr.getvalue()
sys.stderr = sys.__stderr__
as_np = lambda r: {k: np.asarray(v) if hasattr(v, "shape") else v for k, v in r._asdict().items()}
with open(sys.argv[2], "wb") as f:
    pickle.dump({"drawn": drawn, "plain": as_np(plain), "shown": as_np(shown)}, f)
"""


def _same_results(r, plain, exact):
    """The iterates and results of ``r`` and ``plain``: bitwise, or to 1e-14 relative."""
    check = (np.testing.assert_array_equal if exact else
             lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-14, atol=0))
    check(r.history, plain.history)
    check(r.weights, plain.weights)
    check([r.relaxed_total, r.improved_total], [plain.relaxed_total, plain.improved_total])
    np.testing.assert_array_equal(r.improved_bits, plain.improved_bits)


def test_progress_bars_on_a_terminal_same_iterates(paper, paper_path, capsys, monkeypatch, tmp_path):
    """progress=True draws the bars only where standard error is a terminal; the bar's
    segmented run (the optimizer's state, momentum here, carried from segment to segment)
    gives the iterates and results of the one-program run: bitwise where both compile with
    XLA's default emitters (in a process with the user's default settings when this one has
    the suite's older emitters), to 1e-14 under those (tests/compile_settings.py), where the
    two programs round differently."""
    opt = optax.sgd(0.5, momentum=0.9)
    plain = R.relax_search(paper, steps=6, restarts=2, optimizer=opt)
    quiet = R.relax_search(paper, steps=6, restarts=2, optimizer=opt, progress=True)   # not a terminal
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    shown = R.relax_search(paper, steps=6, restarts=2, optimizer=opt, progress=True)
    err = capsys.readouterr().err
    assert "gradient search (2 restarts x 1 instances)" in err and "/6 [" in err and "local search" in err
    _same_results(quiet, plain, exact=True)             # the same program
    older = compile_settings.older_emitters()
    _same_results(shown, plain, exact=not older)
    if older:
        out_file = tmp_path / "bitwise.pkl"
        r = subprocess.run([sys.executable, "-c", _BITWISE_SCRIPT, str(paper_path), str(out_file)],
                           capture_output=True, text=True, env=dict(compile_settings.user_env(), JAX_PLATFORMS="cpu"),
                           timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        with open(out_file, "rb") as f:
            out = pickle.load(f)
        assert "/6 [" in out["drawn"] and "local search" in out["drawn"]
        RR = type(plain)
        _same_results(RR(**out["shown"]), RR(**out["plain"]), exact=True)
        _same_results(RR(**out["plain"]), plain, exact=False)


def test_relax_search_signature_is_explicit():
    """Every option is a named keyword with its default, documented, and the same for the batch."""
    single = inspect.signature(R.relax_search).parameters
    batch = inspect.signature(R.relax_search_batch).parameters
    names = [n for n in single if n != "problem"]
    assert names == [n for n in batch if n != "problems"]
    assert all(single[n].kind is inspect.Parameter.KEYWORD_ONLY for n in names)
    assert all(single[n].default == batch[n].default for n in names)
    assert single["progress"].default is False and single["steps"].default == 200
    doc = inspect.getdoc(R.relax_search)
    for n in names:
        assert f"    {n}:" in doc, n


def test_package_reexports_and_docstring_examples(monkeypatch):
    """Every name of the package's __all__ is importable from it; the examples in the docstrings
    of the package's modules run as written."""
    import doctest
    import pathlib
    from jcco_jax.relaxation import decomposition_engine, objective, riccati_engine
    for name in R.__all__:
        assert getattr(R, name) is not None
    monkeypatch.chdir(pathlib.Path(__file__).resolve().parents[1])
    failed = attempted = 0
    for mod in (riccati_engine, decomposition_engine, objective, rounding):     # relax_search's: test_doctests
        res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
        failed, attempted = failed + res.failed, attempted + res.attempted
    assert failed == 0 and attempted >= 10
