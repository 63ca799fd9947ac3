"""Guard rails of the package layout, read from the source with ``ast`` (nothing is imported).

Each rule is one test that lists every offender. The packages sit on floors; an import may
only go down (or stay inside its own package):

    8  __main__
    7  cli (reachjax.cli.*)
    6  study
    5  verification, plotting, deploy
    4  search, training
    3  simulate, grid
    2  value
    1  certificates, systems
    0  util, modes, types, zoo
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "reachjax"
TESTS = PACKAGE.parent / "tests"
FLOORS = {
    "util": 0, "modes": 0, "types": 0, "zoo": 0,
    "certificates": 1, "systems": 1,
    "value": 2,
    "simulate": 3, "grid": 3,
    "search": 4, "training": 4,
    "verification": 5, "plotting": 5, "deploy": 5,
    "study": 6,
    "__main__": 8, "cli": 7,
}
#: Packages that must run without JAX (``python -m reachjax certify`` and ``pretrained``).
JAX_FREE = {"certificates", "util", "modes", "zoo"}
#: Modules of a JAX-free package that may need JAX (imported by their module path only).
JAX_FREE_EXCEPTIONS = {"reachjax.util.chunking"}
HEAVY = ("jax", "jaxlib", "flax", "optax", "diffrax", "orbax", "hj_reachability", "matplotlib", "torch")


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str) -> list[tuple[str, list[str]]]:
    """``(module, names)`` of every import in module ``name``, anywhere in the file (relative resolved)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            found.append((base, [alias.name for alias in node.names]))
    return found


def _top_level_imports(name: str) -> list[str]:
    """Modules imported when module ``name`` is imported (not those imported inside a function)."""
    found, todo = [], list(ast.parse(MODULES[name].read_text()).body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Import):
            found += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            found.append(node.module or "")
        elif isinstance(node, (ast.If, ast.Try)):
            todo += [*node.body, *node.orelse, *getattr(node, "handlers", []), *getattr(node, "finalbody", [])]
        elif isinstance(node, ast.ExceptHandler):
            todo += node.body
    return found


def _internal_edges(name: str) -> set[str]:
    """Modules of ``reachjax`` that ``name`` imports (``from reachjax import x`` counts as ``reachjax.x``)."""
    edges = set()
    for module, names in _imports(name):
        if module.startswith("reachjax"):
            targets = [f"{module}.{n}" for n in names if f"{module}.{n}" in MODULES] or [module]
            edges.update(t for t in targets if t in MODULES and t != name)
    return edges


def _package(module: str) -> str:
    return module.split(".")[1] if "." in module else module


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


def test_every_module_sits_in_a_package_on_a_floor():
    assert {"reachjax.cli", "reachjax.cli.app", "reachjax.modes", "reachjax.training.runner",
            "reachjax.systems.base"} <= set(MODULES)
    homeless = sorted(m for m in MODULES if m != "reachjax" and _package(m) not in FLOORS)
    assert not homeless, f"modules outside the floors: {homeless}"


def test_imports_only_go_down_a_floor():
    upward = sorted(f"{name} -> {target}" for name in MODULES if name != "reachjax"
                    for target in _internal_edges(name)
                    if target != "reachjax" and _package(target) != _package(name)
                    and FLOORS[_package(target)] >= FLOORS[_package(name)])
    assert not upward, f"imports up or across a floor: {upward}"


def test_import_graph_has_no_cycle():
    graph = {name: _internal_edges(name) for name in MODULES}
    # a package's __init__ re-exports its own modules; that edge is not a cycle of concerns
    for name in graph:
        graph[name] = {t for t in graph[name] if not (name.startswith(t + ".") and t in MODULES)}
    assert _find_cycle(graph) is None, f"import cycle: {' -> '.join(_find_cycle(graph))}"


def test_cycle_finder_can_fail():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_jax_free_packages_import_no_jax():
    offenders = []
    for name in MODULES:
        if name == "reachjax" or _package(name) not in JAX_FREE or name in JAX_FREE_EXCEPTIONS:
            continue
        for module in _top_level_imports(name):  # JAX inside a function runs only when it is called
            if module.split(".")[0] in HEAVY:
                offenders.append(f"{name} imports {module}")
        for target in _internal_edges(name):
            if _package(target) not in JAX_FREE or target in JAX_FREE_EXCEPTIONS:
                offenders.append(f"{name} imports {target}")
    assert not offenders, f"JAX in a JAX-free package: {sorted(offenders)}"


def test_package_inits_are_re_export_lists():
    offenders = []
    for name, path in MODULES.items():
        if path.name != "__init__.py" or name == "reachjax":
            continue
        for node in ast.parse(path.read_text()).body:
            docstring = isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
            reexport = (isinstance(node, ast.ImportFrom) and (node.module or "").startswith(name + ".")
                        and all(a.asname == a.name for a in node.names))
            if not (docstring or reexport):
                offenders.append(f"{name}:{node.lineno}")
    assert not offenders, f"package __init__ lines that are not `from .mod import X as X`: {offenders}"


def test_only_the_cli_parses_arguments():
    """Only ``reachjax.cli.*`` imports ``argparse``; only the cli and ``__main__`` import the cli."""
    offenders = sorted(name for name in MODULES if _package(name) != "cli"
                       for module, names in _imports(name)
                       if module == "argparse"
                       or (_package(name) != "__main__"
                           and (module.startswith("reachjax.cli") or (module == "reachjax" and "cli" in names))))
    assert not offenders, f"argument parsing outside reachjax.cli: {offenders}"


def test_the_cli_imports_no_jax_at_module_level():
    """``--help`` and ``certify`` stay fast: a cli module imports, when it is imported, no heavy
    library and no reachjax module outside the cli and the JAX-free packages."""
    offenders = sorted(f"{name} imports {module}" for name in MODULES if _package(name) == "cli"
                       for module in _top_level_imports(name)
                       if module.split(".")[0] in HEAVY
                       or (module.startswith("reachjax.") and _package(module) not in JAX_FREE | {"cli"}))
    assert not offenders, f"heavy imports at the top of a cli module: {offenders}"


def test_only_plotting_imports_matplotlib():
    offenders = sorted(name for name in MODULES if name != "reachjax.plotting"
                       for module, _ in _imports(name) if module.split(".")[0] == "matplotlib")
    assert not offenders, f"matplotlib outside reachjax.plotting: {offenders}"


def test_library_never_imports_experiments_or_benchmarks():
    offenders = sorted(f"{name} -> {module}" for name in MODULES for module, _ in _imports(name)
                       if module.split(".")[0] in ("experiments", "benchmarks"))
    assert not offenders, offenders


def test_no_private_names_imported_across_modules():
    offenders = sorted(f"{name} imports {n} from {module}" for name in MODULES for module, names in _imports(name)
                       if module.startswith("reachjax") for n in names if n.startswith("_") and not n.startswith("__"))
    assert not offenders, offenders


def test_no_function_needs_scrolling():
    longest = max(((node.end_lineno - node.lineno + 1, f"{name}:{node.name}")
                   for name, path in MODULES.items() for node in ast.walk(ast.parse(path.read_text()))
                   if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))))
    assert longest[0] <= 80, f"longest function {longest[1]} has {longest[0]} lines"


#: Test files of the modules whose tests sit elsewhere by design; and modules with nothing to run.
TESTED_BY = {"reachjax": "test_api.py", "reachjax.__main__": "test_startup.py"}
NOTHING_TO_TEST = {"reachjax.types": "type aliases for annotations only"}


def _imported_modules(path: Path) -> set[str]:
    """Every ``reachjax`` module a test file imports, anywhere in the file."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found |= {node.module} | {f"{node.module}.{alias.name}" for alias in node.names}
    return found


def _reexported_modules(package: str) -> set[str]:
    return {module for module, _ in _imports(package) if module.startswith(package + ".")}


def mirror_offenders(tests: Path) -> list[str]:
    """Modules of ``reachjax`` without a test file of their name (``tests/<pkg>/test_<mod>.py``,
    ``tests/test_<mod>.py`` for a top-level module) whose package folder holds no test file that
    imports them, nor a ``test_<pkg>.py`` testing the package's names they provide."""
    offenders = []
    for name in sorted(MODULES):
        if name in NOTHING_TO_TEST or (name in TESTED_BY and (tests / TESTED_BY[name]).is_file()):
            continue
        parts = name.split(".")[1:]
        if not parts:  # the top-level package: its public names
            offenders.append(f"{name} (no tests/{TESTED_BY[name]})")
            continue
        is_package = MODULES[name].name == "__init__.py"
        folder = tests / parts[0] if is_package or len(parts) > 1 else tests
        files = sorted(folder.glob("test_*.py"))
        if is_package:
            covered = bool(files)
        else:
            own = folder / f"test_{parts[-1]}.py"
            package_file = folder / f"test_{parts[0]}.py"
            covered = (own.is_file() or any(name in _imported_modules(f) for f in files)
                       or (len(parts) > 1 and package_file.is_file() and name in _reexported_modules(
                           f"reachjax.{parts[0]}")))
        if not covered:
            offenders.append(f"{name} (no {folder.relative_to(tests.parent)}/test_{parts[-1]}.py)")
    return offenders


def test_the_tests_mirror_the_package():
    offenders = mirror_offenders(TESTS)
    assert not offenders, f"modules without a test file of their name or their package folder's: {offenders}"
    assert len(mirror_offenders(TESTS / "data")) == len(MODULES) - len(NOTHING_TO_TEST)  # a folder of no tests


#: Top-level test files of no single module: the package's layout, docs, start-up, examples, benchmarks,
#: the experiments' study table.
CROSS_CUTTING_TESTS = {"test_api.py", "test_architecture.py", "test_docs.py", "test_startup.py", "test_notebook.py",
                       "test_gpu_run.py", "test_roofline.py", "test_reproducibility.py", "test_new_system.py",
                       "test_targets.py"}


def misnamed_test_files(tests: Path) -> list[str]:
    """Test files not named after a module of their folder's package (``tests/<pkg>/test_<mod>.py``
    or the package's own ``test_<pkg>.py``; ``tests/test_<mod>.py`` for a top-level module)."""
    offenders = []
    for path in sorted(tests.rglob("test_*.py")):
        folder = path.parent.relative_to(tests).parts
        stem = path.stem.removeprefix("test_")
        if not folder:
            module = MODULES.get(f"reachjax.{stem}")
            ok = path.name in CROSS_CUTTING_TESTS or (module is not None and module.name != "__init__.py")
        else:
            ok = len(folder) == 1 and (stem == folder[0] or f"reachjax.{folder[0]}.{stem}" in MODULES)
        if not ok:
            offenders.append(str(path.relative_to(tests)))
    return offenders


def test_every_test_file_is_named_after_what_it_tests(tmp_path):
    offenders = misnamed_test_files(TESTS)
    assert not offenders, f"test files named after no module of their folder's package: {offenders}"
    for name in ("test_cli.py", "test_modes.py", "simulate/test_engine.py", "simulate/test_nope.py",
                 "systems/test_systems.py", "cli/test_verify.py", "util/sub/test_files.py"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("")
    assert misnamed_test_files(tmp_path) == ["simulate/test_nope.py", "test_cli.py", "util/sub/test_files.py"]
