"""The house rules of docs/architecture.md, checked on the package's source (an ``ast`` walk).

* no module imports another module's underscore name;
* no import cycles between modules (every import counts, also those inside functions);
* every import points down the layers: problem -> structure -> core -> engines -> answers -> CLI;
* the computing modules never import :mod:`jcco_jax.answers`;
* :mod:`jcco_jax.answers` imports only layers below its own (not the figures or the
  experiment beside it, which build on it).
"""

from __future__ import annotations

import ast
import pathlib

import pytest

PKG = pathlib.Path(__file__).resolve().parents[1] / "jcco_jax"

#: The layers, lowest first (docs/architecture.md).  A module may import modules of its own
#: layer or below.  Patterns: a module name, or a package followed by ".*".
LAYERS = [
    ("base", ["jcco_jax.errors", "jcco_jax._numerics", "jcco_jax._io", "jcco_jax.types", "jcco_jax.cache",
              "jcco_jax.certificate", "jcco_jax.programs", "jcco_jax.memory", "jcco_jax.status"]),
    ("problem", ["jcco_jax.problem", "jcco_jax.problem.*", "jcco_jax.construct"]),
    ("structure", ["jcco_jax.structure", "jcco_jax.prepared"]),
    ("core", ["jcco_jax.core", "jcco_jax.core.*"]),
    ("support", ["jcco_jax.schedule", "jcco_jax.limits", "jcco_jax.sharding", "jcco_jax.simulate"]),
    ("engines", ["jcco_jax.search", "jcco_jax.search.*", "jcco_jax.policy", "jcco_jax.policy.*", "jcco_jax.relaxation",
                 "jcco_jax.relaxation.*", "jcco_jax.closed_loop", "jcco_jax.stationary", "jcco_jax.stationary.*",
                 "jcco_jax.solve"]),
    ("answers", ["jcco_jax.answers", "jcco_jax.figures", "jcco_jax.experiment"]),
    ("cli", ["jcco_jax.cli", "jcco_jax.cli.*", "jcco_jax.__main__", "jcco_jax"]),
]

#: Modules allowed to import jcco_jax.answers (output is formatted only above the engines).
ANSWER_USERS = {"jcco_jax", "jcco_jax.cli", "jcco_jax.cli.commands", "jcco_jax.cli.stationary", "jcco_jax.cli.frontier",
                "jcco_jax.cli.translate", "jcco_jax.figures",
                "jcco_jax.experiment", "jcco_jax.answers"}


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules():
    mods = {}
    for path in sorted(PKG.rglob("*.py")):
        mods[_module_name(path)] = (path, path.name == "__init__.py")
    return mods


MODULES = _modules()


def _resolve(module: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str):
    """(target module, imported name or None, line) for every jcco_jax import of ``module``."""
    path, is_pkg = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("jcco_jax"):
                    out.append((a.name, None, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, is_pkg, node)
            if not target.startswith("jcco_jax"):
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                if sub in MODULES:                     # `from . import module`
                    out.append((sub, None, node.lineno))
                else:
                    out.append((target, a.name, node.lineno))
    return out


def _graph():
    g = {}
    for m in MODULES:
        edges = set()
        for target, _, _ in _imports(m):
            if target not in MODULES:
                raise AssertionError(f"{m} imports {target}, which is not a module of the package")
            # a submodule's implicit import of its own enclosing packages is not an edge
            if m.startswith(target + "."):
                continue
            edges.add(target)
        g[m] = edges
    return g


def _layer(module: str) -> int:
    best = None
    for k, (_, pats) in enumerate(LAYERS):
        for p in pats:
            if p == module or (p.endswith(".*") and module.startswith(p[:-1])):
                # the most specific pattern wins (stationary.cli is on the CLI layer)
                spec = len(p)
                if best is None or spec > best[1]:
                    best = (k, spec)
    if best is None:
        raise AssertionError(f"{module}: not placed in a layer (tests/test_architecture.py LAYERS, "
                             "docs/architecture.md)")
    return best[0]


def test_every_module_has_a_layer():
    for m in MODULES:
        _layer(m)


def test_no_private_names_across_modules():
    bad = []
    for m in MODULES:
        for target, name, line in _imports(m):
            if name is not None and name.startswith("_") and target != m:
                bad.append(f"{MODULES[m][0].relative_to(PKG.parent)}:{line}: {m} imports {target}.{name}")
    assert not bad, "imports of another module's private names:\n" + "\n".join(bad)


def test_no_import_cycles():
    g = _graph()
    colour, stack, cycles = {}, [], []

    def visit(u):
        colour[u] = 1
        stack.append(u)
        for v in sorted(g[u]):
            if colour.get(v) == 1:
                cycles.append(stack[stack.index(v):] + [v])
            elif v not in colour:
                visit(v)
        stack.pop()
        colour[u] = 2

    for m in sorted(g):
        if m not in colour:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_imports_point_down_the_layers():
    g = _graph()
    bad = [f"{m} ({LAYERS[_layer(m)][0]}) imports {t} ({LAYERS[_layer(t)][0]})"
           for m in sorted(g) for t in sorted(g[m]) if _layer(t) > _layer(m)]
    assert not bad, "imports that point up the layers:\n" + "\n".join(bad)


def test_answers_only_above_the_engines():
    g = _graph()
    bad = [m for m in g if "jcco_jax.answers" in g[m] and m not in ANSWER_USERS]
    assert not bad, f"computing modules importing jcco_jax.answers: {bad}"


def test_answers_imports_only_layers_below_it():
    g = _graph()
    own = _layer("jcco_jax.answers")
    bad = [t for t in sorted(g["jcco_jax.answers"]) if _layer(t) >= own]
    assert not bad, f"jcco_jax.answers imports its own layer or above: {bad}"


@pytest.mark.parametrize("rule", ["private", "cycle", "layer", "answers"])
def test_the_checks_can_fail(rule, monkeypatch):
    """Each check above flags a planted violation (so a vacuous walk cannot pass)."""
    module, src = {"private": ("jcco_jax.core.team", "from ..search.exhaustive import _prefix_plan\n"),
                   "cycle": ("jcco_jax.core.team", "from ..solve import solve\n"),
                   "layer": ("jcco_jax.core.team", "from ..answers import dumps\n"),
                   "answers": ("jcco_jax.answers", "from .figures import plot_solution\n")}[rule]
    real = MODULES[module]
    fake = real[0]

    text = fake.read_text() + "\n" + src
    orig = pathlib.Path.read_text

    def read_text(self, *a, **k):
        if self == real[0]:
            return text
        return orig(self, *a, **k)

    monkeypatch.setattr(pathlib.Path, "read_text", read_text)
    check = {"private": test_no_private_names_across_modules, "cycle": test_no_import_cycles,
             "layer": test_imports_point_down_the_layers, "answers": test_answers_imports_only_layers_below_it}[rule]
    with pytest.raises(AssertionError):
        check()
