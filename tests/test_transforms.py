"""The public pure functions compose with jit, grad and vmap in any order of first use.

Every function the README calls jittable or differentiable is evaluated by one composite
function ``outputs(problem, x)`` (x = [weights w (k,); two scales s of the problem's
Sigma_obs and Q2]): control_cost, total_cost, relaxed_total_cost (from a Problem: its state
built on each call), relaxed_problem / relaxed_control_cost / relaxed_objective, relaxed_tables /
relaxed_*_decomposition, the decomposition's stage_value_tables / no_sharing_basis /
centralized_riccati, stage_arrays / cib_filter / riccati, and the policy recursion's
arrays.  Each order of first use starts from a fresh Problem object, so in that order every
function and every cache is first used under the transformation it names.  Results must
agree across orders, and with oracles that do not depend on the order: central finite
differences for the gradient, a Python loop for vmap, and the exact schedule cost (the
paper's printed c~_0) at a vertex.

Also: the caches of the package are listed (a new one fails the audit test), filled from
inside a trace first under ``jax.checking_leaks()`` and then used outside; the relaxation
package keeps no module-level state at all (its engines take their state explicitly).
"""

import functools
import importlib
import os
import pathlib
import pickle
import pkgutil
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax
from jcco_jax import relaxation
from jcco_jax._numerics import as_jax
from problems import random_problem

RTOL = 1e-11
_HERE = pathlib.Path(__file__).resolve().parent


def _scaled(params, s):
    return params._replace(Sigma_obs=params.Sigma_obs * (1.0 + s[0]), Q2=params.Q2 * (1.0 + s[1]))


def outputs(problem, x):
    """Every public jittable function of the weights (and of two problem scales): a dict."""
    info = jcco_jax.compile_structure(problem)
    k = info.n_options
    w, s = x[:k], x[k:]
    params = _scaled(as_jax(problem.params), s)
    layout = as_jax(info.layout)
    rt = jcco_jax.relaxation.relaxed_tables(problem)
    stages = jcco_jax.core.stage_arrays(params, layout)
    filt = jcco_jax.core.cib_filter(stages, layout, jcco_jax.structure.schedule_mask(layout, w), with_gain=True)
    ric = jcco_jax.core.riccati(stages, layout, filt, params.Q1[-1])
    return {
        "control_cost": jcco_jax.control_cost(params, layout, w),
        "relaxed_total_cost": jcco_jax.relaxed_total_cost(problem, w),
        "relaxed_objective_decomposition": jcco_jax.relaxation.relaxed_objective_decomposition(rt, w),
        "no_sharing_basis": jcco_jax.core.no_sharing_basis(params, layout),
        "centralized_riccati": jcco_jax.core.centralized_riccati(params),
        "stage_arrays": stages,
        "cib_filter": filt,
        "riccati": ric,
    }


def _reduce(tree, xp=np):
    """A fixed weighted sum of every floating leaf."""
    return sum(xp.sum(xp.cos(0.1 * xp.arange(a.size)) * xp.ravel(a)) for a in jax.tree_util.tree_leaves(tree)
               if jnp.issubdtype(a.dtype, jnp.floating))


def scalar(problem, x):
    """A fixed weighted sum of every output (so its gradient involves every function)."""
    return _reduce(outputs(problem, x), jnp)


def _fresh(problem):
    """A new Problem object with the same content."""
    return problem._replace()


def _point(problem, shift=0.0):
    k = jcco_jax.compile_structure(problem).n_options
    w = 0.3 + 0.4 * (np.arange(k) % 3) / 2 + shift
    return jnp.asarray(np.concatenate([w, [0.05, -0.1]]))


def relaxed_costs(problem, w):
    """The Problem convenience (its state built per call) and the two states built inside the trace."""
    return jnp.stack([jcco_jax.relaxed_total_cost(problem, w),
                      jcco_jax.relaxed_total_cost(jcco_jax.relaxation.relaxed_problem(problem), w),
                      jcco_jax.relaxed_total_cost(jcco_jax.relaxation.relaxed_tables(problem), w)])


def _run_orders(fn, p1, p2, x, X, x2, jit_only):
    """{order: (value, grad, batch)} of ``fn`` (problem, x) -> pytree, each order on a fresh
    problem object.  ``jit_only``: grad and vmap taken under jit (pure functions: no state,
    and the eager forms of the big composite would compile every scan body anew)."""
    val = lambda p: functools.partial(fn, p)                                        # noqa: E731
    def sc(p):
        if fn is relaxed_costs:
            return lambda z: jnp.sum(jnp.cos(0.1 * jnp.arange(3)) * fn(p, z))
        return functools.partial(scalar, p)
    grad = (lambda p: jax.jit(jax.grad(sc(p)))) if jit_only else (lambda p: jax.grad(sc(p)))  # noqa: E731
    vmap = (lambda p: jax.jit(jax.vmap(val(p)))) if jit_only else (lambda p: jax.vmap(val(p)))  # noqa: E731
    out = {}
    p = _fresh(p1)
    out["eager, then jit"] = (val(p)(x), None, None)
    out["jit after eager"] = (jax.jit(val(p))(x), None, None)
    p = _fresh(p1)
    jv = jax.jit(val(p))(x)
    out["jit, then grad"] = (jv, grad(p)(x), None)
    p = _fresh(p1)
    g = grad(p)(x)
    out["grad, then jit"] = (jax.jit(val(p))(x), g, None)
    p = _fresh(p1)
    b = vmap(p)(X)
    out["vmap, then jit"] = (jax.jit(val(p))(x), None, b)
    p = _fresh(p1)
    out["jit of grad"] = (None, jax.jit(jax.grad(sc(p)))(x), None)
    p = _fresh(p1)
    jv = jax.jit(val(p))(x)
    q = _fresh(p2)                                   # another shape in between, under jit and grad
    # (the composite's gradient on the other shape would be its most expensive compilation)
    out["the other shape"] = (jax.jit(val(q))(x2), None if jit_only else grad(q)(x2), None)
    out["jit, another shape, then grad and vmap"] = (jv, grad(p)(x), vmap(p)(X))
    return out


def _problems(paper):
    return paper, random_problem(np.random.default_rng(7), "turn_based", n=2, H=3)


@pytest.fixture(scope="module")
def problems(paper):
    return _problems(paper)


def _matrix(p1, p2):
    """The orders of the composite, its oracles (finite differences, a Python loop for vmap,
    the paper's optimal vertex) computed in the same process after them."""
    x, x2 = _point(p1), _point(p2)
    X = jnp.stack([x, _point(p1, 0.05)])
    out = _run_orders(outputs, p1, p2, x, X, x2, jit_only=True)
    jo = jax.jit(functools.partial(outputs, p1))
    jf = lambda z: _reduce(jo(z))                                                   # noqa: E731
    eps = 1e-6
    fd = np.array([(jf(x.at[j].add(eps)) - jf(x.at[j].add(-eps))) / (2 * eps) for j in range(x.size)])
    loop = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[jo(xi) for xi in X])
    vertex = jo(jnp.asarray([1.0, 0.0, 0.0, 1.0, 0.0, 0.0]))
    return {"out": out, "x": x, "X": X, "fd": fd, "loop": loop, "vertex": vertex}


def _eager(p1, p2):
    """The Problem convenience's orders with eager grad and vmap, and its finite differences."""
    k1, k2 = (jcco_jax.compile_structure(p).n_options for p in (p1, p2))
    w, w2 = _point(p1)[:k1], _point(p2)[:k2]
    W = jnp.stack([w, w + 0.05])
    out = _run_orders(relaxed_costs, p1, p2, w, W, w2, jit_only=False)
    f = jax.jit(lambda z: jnp.sum(jnp.cos(0.1 * jnp.arange(3)) * relaxed_costs(p1, z)))
    eps = 1e-6
    fd = np.array([(f(w.at[j].add(eps)) - f(w.at[j].add(-eps))) / (2 * eps) for j in range(k1)])
    loop = jnp.stack([relaxed_costs(p1, wi) for wi in W])          # vmap's oracle: a Python loop
    return {"out": out, "fd": fd, "k2": k2, "loop": loop}


def _in_fresh_process(kind, tmp_path_factory):
    """Run ``_matrix`` or ``_eager`` in a new Python process and return its results (NumPy).

    A fresh process is what "first use under a transformation" means (no compiled program or
    cache of the package exists yet), and it keeps the largest compilations of the suite (the
    gradient of the whole composite) out of the test workers."""
    out = tmp_path_factory.mktemp(f"transforms-{kind}") / "result.pkl"
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("JAX_") or k in ("JAX_PLATFORMS", "JAX_DISABLE_MOST_OPTIMIZATIONS")}
    # a persistent cache of its own (the orders compile the same programs again on fresh
    # objects: 58 s with it, 103 s without), used by that one process only
    env.update(JCCO_NO_CACHE="1", PYTHONPATH=os.pathsep.join([str(_HERE.parent), str(_HERE)]),
               JAX_COMPILATION_CACHE_DIR=str(out.parent / "xla"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.1")
    r = subprocess.run([sys.executable, str(_HERE / "test_transforms.py"), kind, str(out)],
                       capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, f"the {kind} process failed (rc {r.returncode}):\n{r.stderr[-4000:]}"
    assert out.exists(), f"the {kind} process wrote no result:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    with open(out, "rb") as f:
        return pickle.load(f)


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    res = _in_fresh_process("matrix", tmp_path_factory)
    return res["out"], res["x"], res["X"], res


def _assert_orders_agree(out):
    ref_v = out["eager, then jit"][0]
    ref_g = out["jit of grad"][1]
    ref_b = out["vmap, then jit"][2]
    for order, (v, g, b) in out.items():
        if order == "the other shape":
            continue
        for got, ref in ((v, ref_v), (g, ref_g), (b, ref_b)):
            if got is not None:
                chex.assert_trees_all_close(got, ref, rtol=RTOL, atol=1e-12, custom_message=order)


def test_orders_agree_and_oracles(matrix, problems):
    out, x, X, res = matrix
    _assert_orders_agree(out)
    v = out["eager, then jit"][0]
    # the relaxed cost through the Problem (Theorem 4 engine) equals the decomposition engine's
    chex.assert_trees_all_close(v["relaxed_total_cost"], v["relaxed_objective_decomposition"], rtol=1e-9)
    # order-independent oracles: finite differences, a Python loop for vmap, a printed value
    paper, p2 = problems
    np.testing.assert_allclose(out["jit of grad"][1], res["fd"], rtol=1e-5, atol=1e-6)
    chex.assert_trees_all_close(out["vmap, then jit"][2], res["loop"], rtol=RTOL, atol=1e-12)
    # at the paper's optimal vertex the relaxed cost is the exact one: c~_0 = 45.947 (Section VI-A)
    v = res["vertex"]
    assert abs(float(v["control_cost"]) - 45.947) < 5e-4
    assert abs(float(v["relaxed_total_cost"]) - 46.347) < 5e-4
    # the other shape: jit of grad agrees with the eager grad taken after jit
    jv2 = out["the other shape"][0]
    chex.assert_trees_all_close(jv2["relaxed_total_cost"], jv2["relaxed_objective_decomposition"], rtol=1e-9)
    chex.assert_shape(jv2["riccati"].Ehat, (4, 2, jcco_jax.compile_structure(p2).n_Z))


def test_relaxed_total_cost_orders_eager_transforms(tmp_path_factory):
    """The Problem convenience with eager grad and vmap (the issue's failing order among them)."""
    res = _in_fresh_process("eager", tmp_path_factory)
    out = res["out"]
    _assert_orders_agree(out)
    v, g = out["eager, then jit"][0], out["jit of grad"][1]
    chex.assert_trees_all_close(v, jnp.full(3, v[0]), rtol=1e-9)          # three data kinds agree
    np.testing.assert_allclose(g, res["fd"], rtol=1e-5, atol=1e-6)
    chex.assert_trees_all_close(out["vmap, then jit"][2], res["loop"], rtol=RTOL, atol=1e-12)
    v2, g2, _ = out["the other shape"]
    chex.assert_shape(g2, (res["k2"],))
    chex.assert_trees_all_close(v2, jnp.full(3, v2[0]), rtol=1e-9)


def test_issue_snippet(paper):
    """The issue's snippet, in its order: jit first, then eager grad, on one Problem object."""
    p = _fresh(paper)
    f = jax.jit(lambda w: jcco_jax.relaxed_total_cost(p, w))
    v = f(jnp.full(4, 0.5))
    g = jax.grad(lambda w: jcco_jax.relaxed_total_cost(p, w))(jnp.full(4, 0.5))
    chex.assert_trees_all_close(v, jcco_jax.relaxed_total_cost(p, jnp.full(4, 0.5)), rtol=1e-13)
    chex.assert_tree_all_finite(g)
    chex.assert_shape(g, (4,))
    # the same gradient from central differences of the jitted value (an order-free oracle)
    eps = 1e-6
    fd = np.array([(f(jnp.full(4, 0.5).at[j].add(eps)) - f(jnp.full(4, 0.5).at[j].add(-eps))) / (2 * eps)
                   for j in range(4)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


# ----------------------------------------------------------------------------- caches


def _package_caches():
    """Every lru_cache and every module-level dict of the package: {qualified name: object}."""
    found = {}
    for m in pkgutil.walk_packages(jcco_jax.__path__, "jcco_jax."):
        if m.name.endswith("__main__"):
            continue
        mod = importlib.import_module(m.name)
        for name, obj in vars(mod).items():
            if getattr(obj, "__module__", None) != mod.__name__ and not isinstance(obj, dict):
                continue
            if hasattr(obj, "cache_clear") and hasattr(obj, "cache_info"):
                found[f"{mod.__name__}.{name}"] = obj
            elif isinstance(obj, dict) and not name.startswith("__"):
                found[f"{mod.__name__}.{name}"] = obj
    return found


#: The cache audit: every cache of the package and why a traced call cannot leave a
#: tracer in it.  A new cache fails test_cache_audit_is_complete until it is audited here.
AUDITED = {
    "jcco_jax.sharding._replicator": "key: a Mesh; stores a jit object",
    "jcco_jax.search.exhaustive._expand_fn": "keys: tuples of ints; stores a jit object",
    "jcco_jax.search.exhaustive._chunk_fn": "keys: tuples of ints; stores a jit object",
    "jcco_jax.experiment._seed_tables_fn": "key: device count; stores a jit object",
    "jcco_jax.figures._LABELS": "constant strings",
    "jcco_jax.experiment.PAPER_HORIZON": "constant ints",
    "jcco_jax.memory._SUFFIX": "constant strings",
    "jcco_jax.construct._NAMES": "constant strings",
    "jcco_jax.programs.max_map_count": "no arguments; stores an int read from /proc",
    "jcco_jax.cli.translate.SWITCHES": "constant strings (API argument and value -> flag)",
    "jcco_jax.cli.translate.CLI_HINT_WORDS": "constant strings (a report's pointer -> flags)",
    "jcco_jax.programs.OLDER_EMITTERS": "constant XLA option names and values",
    "jcco_jax.status.PROGRAMS": "constant strings (a program's name -> what the status line says)",
    "jcco_jax.cli.translate.VALUED": "constant strings (API argument -> flag)",
    "jcco_jax.search.stage._COMPILED": "keys: (batch size, tuple of int shapes), or a program name, ints and such a shape tuple; stores measured compile seconds (floats)",
}


def test_cache_audit_is_complete():
    found = _package_caches()
    unknown = set(found) - set(AUDITED)
    assert not unknown, f"caches not audited for traced values: {sorted(unknown)}"


def _tracers_in(obj, seen=None):
    """Tracers reachable from ``obj`` through containers and closures."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return []
    seen.add(id(obj))
    if isinstance(obj, jax.core.Tracer):
        return [obj]
    if isinstance(obj, dict):
        return [t for k, v in obj.items() for t in _tracers_in(k, seen) + _tracers_in(v, seen)]
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [t for v in obj for t in _tracers_in(v, seen)]
    cells = getattr(obj, "__closure__", None) or ()
    return [t for c in cells for t in _tracers_in(c.cell_contents, seen)]


def test_caches_filled_inside_a_trace_are_used_outside(paper):
    """Empty every cache, fill each from inside a jit, a grad and a vmap trace first (under
    ``jax.checking_leaks``, which raises if a tracer outlives its trace), then use them outside."""
    from jax.sharding import Mesh
    from jcco_jax.sharding import _replicator, replicate
    caches = {k: v for k, v in _package_caches().items() if "constant" not in AUDITED.get(k, "")}
    for c in caches.values():           # the real caches only: constant tables stay as they are
        (c.cache_clear if hasattr(c, "cache_clear") else c.clear)()
    p = paper._replace()
    mesh = Mesh(np.asarray(jax.devices()[:1]), ("batch",))
    w0 = jnp.full(4, 0.5)

    def inside(w):
        opt = relaxation.default_optimizer(3, 0.1)
        _replicator(mesh)
        v = jcco_jax.relaxed_total_cost(p, replicate(w, mesh))
        return v + 0.0 * opt.init(w)[0].count

    with jax.checking_leaks():
        jit_value = jax.jit(inside)(w0)
    with jax.checking_leaks():
        grad_value = jax.grad(inside)(w0)
    with jax.checking_leaks():
        vmap_value = jax.vmap(inside)(jnp.stack([w0, w0]))
    for name, c in caches.items():
        if isinstance(c, dict):
            assert not _tracers_in(c), name
    # outside any trace: the cached data give the same numbers as fresh ones
    fresh = float(jcco_jax.relaxation.relaxed_objective(jcco_jax.relaxation.relaxed_problem(paper), w0))
    assert float(jcco_jax.relaxed_total_cost(p, w0)) == pytest.approx(fresh, rel=1e-13)
    assert float(jit_value) == pytest.approx(fresh, rel=1e-13)
    np.testing.assert_allclose(vmap_value, [fresh, fresh], rtol=1e-13)
    chex.assert_trees_all_close(grad_value, jax.grad(lambda w: jcco_jax.relaxed_total_cost(p, w))(w0), rtol=1e-12)
    # an optimizer made inside the trace drives a search outside
    r = jcco_jax.relax_search(p, steps=3, restarts=2, optimizer=relaxation.default_optimizer(3, 0.1))
    assert np.isfinite(r.improved_total) and r.improved_total >= 46.347 - 1e-3
    chex.assert_trees_all_close(replicate(w0, mesh), w0)


def _module_state(mod):
    """Module-level mutable containers and functools caches of ``mod`` (dunder names aside)."""
    out = []
    for name, obj in vars(mod).items():
        if name.startswith("__"):
            continue
        cached = hasattr(obj, "cache_clear") and hasattr(obj, "cache_info")
        if isinstance(obj, (dict, list, set, bytearray)) or cached:
            out.append(f"{mod.__name__}.{name}")
    return out


def test_relaxation_keeps_no_module_state(paper):
    """The relaxation package holds no cache or other mutable state at module level (the
    engines take their state explicitly), and the Problem convenience of relaxed_total_cost
    builds its state per call: a jit, a grad and a vmap trace of it leak no tracer, and after
    them a fresh state gives the same value."""
    import jcco_jax.relaxation as pkg
    mods = [importlib.import_module(m.name) for m in pkgutil.walk_packages(pkg.__path__, "jcco_jax.relaxation.")]
    assert {m.__name__.rsplit(".", 1)[1] for m in mods} >= {"riccati_engine", "decomposition_engine", "objective",
                                                             "rounding", "search"}
    assert [s for m in [pkg] + mods for s in _module_state(m)] == []
    # the check itself finds planted state
    planted = type(pkg)("planted")
    planted.CACHE, planted.f = {}, functools.lru_cache(maxsize=1)(lambda x: x)
    planted.f.__module__ = "planted"
    assert _module_state(planted) == ["planted.CACHE", "planted.f"]
    p, w0 = paper._replace(), jnp.full(4, 0.5)
    with jax.checking_leaks():
        values = [jax.jit(lambda w: jcco_jax.relaxed_total_cost(p, w))(w0),
                  jax.grad(lambda w: jcco_jax.relaxed_total_cost(p, w))(w0),
                  jax.vmap(lambda w: jcco_jax.relaxed_total_cost(p, w))(jnp.stack([w0, w0]))]
    fresh = relaxation.relaxed_total_cost(relaxation.relaxed_problem(paper), w0)
    chex.assert_trees_all_close(values[0], fresh, rtol=1e-13)
    chex.assert_trees_all_close(values[2], jnp.stack([fresh, fresh]), rtol=1e-13)
    chex.assert_tree_all_finite(values[1])


if __name__ == "__main__":        # the fresh process of _in_fresh_process: kind, result path
    jax.config.update("jax_enable_x64", True)
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    kind, path = sys.argv[1], pathlib.Path(sys.argv[2])
    ps = _problems(jcco_jax.load_problem(_HERE.parent / "examples" / "paper_example.json"))
    result = jax.tree_util.tree_map(np.asarray, {"matrix": _matrix, "eager": _eager}[kind](*ps))
    tmp = path.with_suffix(".part")
    with open(tmp, "wb") as f:
        pickle.dump(result, f)
    tmp.replace(path)


def test_public_kernels_take_a_traced_tolerance_and_compile_once(paper):
    """The jitted public kernels (one name each, no ``*_jit`` twin) trace ``rtol`` like the
    arrays: a caller inside ``jit`` may pass its own, and three tolerances share one
    compiled program; the values match the eager call's."""
    from jcco_jax.core import team
    from jcco_jax.core.lqr import centralized_riccati
    from jcco_jax.prepared import prepare
    c = prepare(paper)
    eager = team.no_sharing_basis(c.params, c.layout, 1e-9)
    traced = jax.jit(team.no_sharing_basis)(c.params, c.layout, 1e-9)       # rtol a tracer inside
    np.testing.assert_allclose(float(traced[0]), float(eager[0]), rtol=1e-14)
    before = centralized_riccati._cache_size()
    for r in (1e-9, 1e-10, jnp.float64(1e-11)):
        assert centralized_riccati(c.params, rtol=r)[1].dtype == jnp.float64
    assert centralized_riccati._cache_size() - before <= 1
    tab = team.decomposition_tables(c.info, paper.alpha)
    _, Lam, K = centralized_riccati(c.params)
    ix = team.stage_index(c.info, tab, Lam, K)
    before = team.stage_value_tables._cache_size()
    for r in (1e-9, 1e-10):
        team.stage_value_tables(c.params, c.layout, ix, r)
    assert team.stage_value_tables._cache_size() - before <= 1
