"""The measures of a house a newcomer can change (docs/architecture.md), checked on the source
and on real calls:

* no function in ``jcco_jax/search/`` longer than 60 lines;
* no tuple of more than 4 fields unpacked by position anywhere in the package (named
  fields instead: a NamedTuple);
* no string outside the CLI that names a command-line flag (the library speaks in its
  arguments' names; the CLI translates);
* one preparation per call: ``compile_structure`` entered once by a solve, a frontier or
  a budget search, whatever the method;
* the suite's own order: the files ``tests/conftest.py`` starts first exist.
"""

from __future__ import annotations

import ast
import pathlib
import re
import sys

import numpy as np
import pytest

import jcco_jax

PKG = pathlib.Path(__file__).resolve().parents[1] / "jcco_jax"
EXAMPLE = pathlib.Path(__file__).resolve().parents[1] / "examples" / "paper_example.json"
MAX_LINES = 60
#: a command-line flag (XLA's own options, --xla_..., are not ours)
FLAG = re.compile(r"(?<![\w-])--(?!xla_)[a-z][a-z0-9_-]*[a-z0-9](?![\w])")


def _trees(root: pathlib.Path):
    for path in sorted(root.rglob("*.py")):
        yield path, ast.parse(path.read_text(), str(path))


def _long_functions(root: pathlib.Path):
    return [f"{p.relative_to(PKG.parent)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
            for p, tree in _trees(root) for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > MAX_LINES]


def _long_unpackings(root: pathlib.Path):
    out = []
    for p, tree in _trees(root):
        for n in ast.walk(tree):
            if isinstance(n, ast.Assign):
                targets = n.targets
            elif isinstance(n, (ast.For, ast.AsyncFor, ast.comprehension)):
                targets = [n.target]
            elif isinstance(n, (ast.With, ast.AsyncWith)):
                targets = [i.optional_vars for i in n.items if i.optional_vars is not None]
            else:
                targets = []
            out += [f"{p.relative_to(PKG.parent)}:{t.lineno} ({len(t.elts)} names)" for top in targets
                    for t in ast.walk(top) if isinstance(t, (ast.Tuple, ast.List)) and len(t.elts) > 4]
    return out


def _cli(path: pathlib.Path) -> bool:
    rel = path.relative_to(PKG)
    return rel.parts[0] == "cli" or rel.parts == ("__main__.py",)


def _flag_strings(root: pathlib.Path):
    return [f"{p.relative_to(PKG.parent)}:{n.lineno} {FLAG.findall(n.value)}" for p, tree in _trees(root)
            if not _cli(p) for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and FLAG.search(n.value)]


def test_search_functions_fit_on_a_screen():
    bad = _long_functions(PKG / "search")
    assert not bad, f"functions in search/ longer than {MAX_LINES} lines:\n" + "\n".join(bad)


def test_no_long_tuple_is_read_by_position():
    bad = _long_unpackings(PKG)
    assert not bad, "tuples of more than 4 fields unpacked by position (use named fields):\n" + "\n".join(bad)


def test_library_strings_name_no_flag():
    bad = _flag_strings(PKG)
    assert not bad, "library strings naming a command-line flag (name the argument; the CLI translates):\n" + \
        "\n".join(bad)


@pytest.mark.parametrize("rule", ["long", "tuple", "flag"])
def test_the_measures_can_fail(rule, tmp_path):
    """Each measure flags a planted violation in a copy of a module."""
    body = {"long": "def f():\n" + "    x = 1\n" * MAX_LINES + "    return x\n",
            "tuple": "with f() as (a, (b, c, d, e, g)):\n    pass\n",
            "flag": "MESSAGE = 'pass --l2-norm 3'\n"}[rule]
    (tmp_path / "planted.py").write_text(body)
    check = {"long": _long_functions, "tuple": _long_unpackings, "flag": _flag_strings}[rule]
    global PKG
    real = PKG
    PKG = tmp_path
    try:
        assert check(tmp_path)
    finally:
        PKG = real


@pytest.fixture
def compile_count(monkeypatch):
    """Counts every entry into ``compile_structure``, however a module imported it."""
    from jcco_jax import structure
    real = structure.compile_structure
    calls = []

    def counting(problem):
        calls.append(problem.name)
        return real(problem)

    counting.real = real
    for name, mod in list(sys.modules.items()):
        bound = getattr(mod, "compile_structure", None) if name.startswith("jcco_jax") else None
        # a module first imported under an earlier test's wrapper holds that wrapper
        if bound is real or getattr(bound, "real", None) is real:
            monkeypatch.setattr(mod, "compile_structure", counting)
    return calls


@pytest.mark.parametrize("method", ["auto", "exhaustive", "decomposition", "bounded"])
def test_one_preparation_per_solve(method, compile_count):
    p = jcco_jax.load_problem(EXAMPLE)
    sol = jcco_jax.solve(p, method=method)
    assert sol.search.best_total > 0
    assert len(compile_count) == 1, compile_count


@pytest.mark.parametrize("method", ["auto", "exhaustive", "decomposition", "bounded"])
def test_one_preparation_per_frontier_and_budget(method, compile_count):
    p = jcco_jax.load_problem(EXAMPLE)
    fr = jcco_jax.frontier(p, method=method, time_limit=20)
    assert len(fr.points) >= 1
    assert len(compile_count) == 1, compile_count
    compile_count.clear()
    from jcco_jax.search.frontier import budget_search
    r = budget_search(p, budget=1, method=method, time_limit=20)
    assert np.isfinite(r.best_total)
    assert len(compile_count) == 1, compile_count


def test_the_suites_longest_first_order_names_its_files():
    """conftest's LONGEST_FIRST names test files that exist, once each (a renamed file would
    silently lose its place); the collection puts them first, in that order, the others after
    in their own order; and xdist hands files out in that order (pyproject's addopts)."""
    import tomllib
    import conftest
    here = pathlib.Path(__file__).resolve().parent
    names = conftest.LONGEST_FIRST
    missing = [n for n in names if not (here / n).is_file()]
    assert not missing, f"tests/conftest.py LONGEST_FIRST names files that do not exist: {missing}"
    assert len(set(names)) == len(names), names
    addopts = tomllib.loads((here.parent / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]["addopts"]
    assert "--dist loadfile" in addopts and "--no-loadscope-reorder" in addopts.split(), addopts

    class Item:
        def __init__(self, name):
            self.path = here / name
    mixed = [n for pair in zip(("test_a.py", "test_b.py", "test_c.py") * 4, reversed(names)) for n in pair]
    items = [Item(n) for n in mixed]
    conftest.pytest_collection_modifyitems(None, items)
    assert [i.path.name for i in items] == list(names) + [n for n in mixed if n not in names]
