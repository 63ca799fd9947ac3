"""Guard rails of the package layout, read from the source with ``ast`` (nothing is imported)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "reachjax"
#: The command-line layer: the only module that may parse arguments.
CLI_MODULES = {"reachjax.cli", "reachjax.__main__"}
#: The only library module that may import matplotlib.
PLOTTING_MODULES = {"reachjax.plotting"}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """``(module, names)`` of every import in ``path``, anywhere in the file (relative resolved)."""
    tree = ast.parse(path.read_text())
    package = _module_name(path).rsplit(".", 1)[0] if path.name != "__init__.py" else _module_name(path)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            found.append((base, [alias.name for alias in node.names]))
    return found


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _internal_edges(name: str) -> set[str]:
    """Modules of ``reachjax`` that ``name`` imports (``from reachjax import x`` counts as ``reachjax.x``)."""
    edges = set()
    for module, names in _imports(MODULES[name]):
        if not module.startswith("reachjax"):
            continue
        targets = [f"{module}.{n}" for n in names if f"{module}.{n}" in MODULES] or [module]
        edges.update(t for t in targets if t in MODULES and t != name)
    return edges


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return [*stack[stack.index(nxt):], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        state[node] = "done"
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_module_list_is_complete():
    assert {"reachjax.cli", "reachjax.modes", "reachjax.runner", "reachjax.systems.base"} <= set(MODULES)


def test_import_graph_has_no_cycle():
    graph = {name: _internal_edges(name) for name in MODULES}
    # a package's __init__ re-exports its own modules; that edge is not a cycle of concerns
    for name in graph:
        graph[name] = {t for t in graph[name] if not (name.startswith(t + ".") and t in MODULES)}
    assert _find_cycle(graph) is None, f"import cycle: {' -> '.join(_find_cycle(graph))}"


def test_cycle_finder_can_fail():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("name", sorted(MODULES))
def test_only_the_cli_parses_arguments(name):
    imported = {module for module, _ in _imports(MODULES[name])}
    if name not in CLI_MODULES:
        assert "argparse" not in imported, f"{name} imports argparse: command-line code belongs in reachjax.cli"
        assert "reachjax.cli" not in imported and not any(
            m == "reachjax" and "cli" in names for m, names in _imports(MODULES[name])), f"{name} imports the CLI"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_only_plotting_imports_matplotlib(name):
    if name not in PLOTTING_MODULES:
        bad = sorted(m for m, _ in _imports(MODULES[name]) if m.split(".")[0] == "matplotlib")
        assert not bad, f"{name} imports {bad}: figures belong in reachjax.plotting"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_library_never_imports_experiments_or_benchmarks(name):
    bad = sorted(m for m, _ in _imports(MODULES[name]) if m.split(".")[0] in ("experiments", "benchmarks"))
    assert not bad, f"{name} imports {bad}"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_private_names_imported_across_modules(name):
    for module, names in _imports(MODULES[name]):
        if module.startswith("reachjax"):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            assert not private, f"{name} imports private {private} from {module}"


def test_no_function_needs_scrolling():
    longest = max(((node.end_lineno - node.lineno + 1, f"{name}:{node.name}")
                   for name, path in MODULES.items() for node in ast.walk(ast.parse(path.read_text()))
                   if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))))
    assert longest[0] <= 80, f"longest function {longest[1]} has {longest[0]} lines"
