"""The examples in the docstrings of the public API run as written (doctest), and every public
function documents its arguments and its result."""

from __future__ import annotations

import doctest
import inspect
import pathlib

import pytest

import jcco_jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
PUBLIC = [n for n in jcco_jax.__all__ if inspect.isfunction(getattr(jcco_jax, n))]


@pytest.mark.parametrize("name", PUBLIC)
def test_public_function_is_documented(name):
    doc = inspect.getdoc(getattr(jcco_jax, name)) or ""
    for section in ("Args:", "Returns:", "Example"):
        assert section in doc, f"jcco_jax.{name}: docstring has no {section!r} section"


@pytest.mark.parametrize("name", PUBLIC)
def test_docstring_example_runs(name, monkeypatch):
    monkeypatch.chdir(ROOT)                                   # examples use paths from the repository root
    fn = getattr(jcco_jax, name)
    tests = doctest.DocTestFinder(recurse=False).find(fn, name, globs={})
    assert tests and tests[0].examples, f"jcco_jax.{name}: no doctest example"
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for t in tests:
        runner.run(t)
    res = runner.summarize(verbose=False)
    assert res.failed == 0, f"jcco_jax.{name}: {res.failed} of {res.attempted} doctest examples failed"
