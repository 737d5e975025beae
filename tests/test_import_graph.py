"""The package layering holds: every import (module- or function-level) goes to a package at or
below the importer's layer, and no two modules import each other, directly or through others."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: a package may import the packages before it in this list, and modules of its own package
LAYERS = ["envs", "dbmm_rl.common", "dbmm_rl.model", "dbmm_rl.benchmarks", "dbmm_rl.training",
          "dbmm_rl.records", "dbmm_rl.decisions"]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for top in ("envs", "dbmm_rl") for p in (ROOT / top).rglob("*.py")
            if "conf" not in p.relative_to(ROOT).parts}


def _imports(path: Path, known: set[str]) -> set[str]:
    """Every project module ``path`` imports, at any depth of the file (functions included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    return found


def _layer(module: str) -> int:
    for i, layer in reversed(list(enumerate(LAYERS))):
        if module == layer or module.startswith(layer + "."):
            return i
    return len(LAYERS)  # the top-level dbmm_rl package: may export anything


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    known = set(modules)
    graph = {}
    for name, path in modules.items():
        # a package's own __init__ is what `import a.b.c` runs first: not an edge worth tracking
        deps = {m for m in _imports(path, known) if m != name and not name.startswith(m + ".")}
        graph[name] = deps
    return graph


def test_every_import_goes_down_the_layers():
    wrong = [f"{name} imports {dep}" for name, deps in _graph().items() for dep in deps
             if _layer(dep) > _layer(name)]
    assert not wrong, "\n".join(sorted(wrong))


def test_no_import_cycles():
    graph = _graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(node, stack):
        state[node] = 1
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                cycles.append(" -> ".join(stack[stack.index(dep):] + [dep]))
            elif dep not in state:
                visit(dep, stack + [dep])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, "\n".join(cycles)


@pytest.mark.parametrize("layer", LAYERS[1:])
def test_every_subpackage_says_what_it_may_import(layer):
    doc = ast.get_docstring(ast.parse((ROOT / layer.replace(".", "/") / "__init__.py").read_text()))
    assert doc and "May import" in doc


def test_the_checks_see_a_cycle_and_an_upward_import(tmp_path, monkeypatch):
    """The walker itself: a function-level import counts, and a cycle through it is found."""
    (tmp_path / "envs").mkdir()
    (tmp_path / "dbmm_rl" / "model").mkdir(parents=True)
    (tmp_path / "envs" / "__init__.py").write_text("")
    (tmp_path / "dbmm_rl" / "__init__.py").write_text("")
    (tmp_path / "dbmm_rl" / "model" / "__init__.py").write_text("")
    (tmp_path / "dbmm_rl" / "model" / "a.py").write_text("def f():\n    from dbmm_rl.model.b import g\n")
    (tmp_path / "dbmm_rl" / "model" / "b.py").write_text("from dbmm_rl.model import a\n")
    (tmp_path / "envs" / "e.py").write_text("def f():\n    import dbmm_rl.model.a\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
    graph = _graph()
    assert graph["dbmm_rl.model.a"] == {"dbmm_rl.model.b"} and graph["dbmm_rl.model.b"] == {"dbmm_rl.model.a"}
    with pytest.raises(AssertionError, match="envs.e imports dbmm_rl.model.a"):
        test_every_import_goes_down_the_layers()
    with pytest.raises(AssertionError, match="dbmm_rl.model.a -> dbmm_rl.model.b -> dbmm_rl.model.a"):
        test_no_import_cycles()
