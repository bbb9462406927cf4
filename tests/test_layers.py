"""The package's layers (``pyproject.toml``, ``[tool.commsched.layers]``; drawn in
``docs/architecture.md``): a module imports only from layers below its own, imports inside
functions included, and no import of the package's own modules hides in a function except
the command line's lazy loading and modules that load numba, dask or MuJoCo (each
commented). The check reads every module's syntax tree, so it needs nothing installed.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The source folder checked: the repository's, or another (the planted copy of a test).
SOURCE = Path(os.environ.get("COMMSCHED_LAYERS_SOURCE", ROOT / "src"))
#: Third-party packages whose import is heavy enough to load lazily.
HEAVY = ("numba", "dask", "distributed", "mujoco")
#: Modules that load the package's other modules lazily (the command line).
LAZY_LOADERS = ("commsched.cli",)
#: Other packages a function may import, each with a comment why: heavy to import
#: (``import commsched`` loads none of them) or there on some systems only (POSIX).
LAZY_PACKAGES = (*HEAVY, "matplotlib", "pandas", "pyarrow", "scipy", "tqdm", "fcntl",
                 "resource", "subprocess")


@dataclass(frozen=True)
class Import:
    """One import statement's target (among the package's modules, or another package)."""

    module: str          # the importing module
    target: str          # the imported module
    line: int
    in_function: bool
    commented: bool      # a comment on the line or the line above


def modules(source: Path) -> dict[str, Path]:
    """Every module of the package under ``source``, by dotted name."""
    out = {}
    for path in sorted((source / "commsched").rglob("*.py")):
        parts = list(path.relative_to(source).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _resolve(name: str, known: dict[str, Path]) -> str | None:
    while name not in known and "." in name:
        name = name.rsplit(".", 1)[0]
    return name if name in known else None


def imports(source: Path) -> list[Import]:
    """Every import of one of the package's modules by another, as the interpreter resolves
    it (``from . import x`` imports the module ``x`` where there is one)."""
    known = modules(source)
    return [found for module, path in known.items()
            for found in _module_imports(module, path, known)]


def other_imports_in_functions(source: Path) -> list[Import]:
    """Every import of another package (its top-level name) inside a function."""
    known = modules(source)
    return [found for module, path in known.items()
            for found in _module_imports(module, path, known, own=False)
            if found.in_function]


def _module_imports(module: str, path: Path, known: dict[str, Path],
                    own: bool = True) -> list[Import]:
    text = path.read_text()
    lines = text.splitlines()
    tree = ast.parse(text)
    import_lines = {line for node in ast.walk(tree)
                    if isinstance(node, (ast.Import, ast.ImportFrom))
                    for line in range(node.lineno, node.end_lineno + 1)}
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                      ast.Lambda))
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                if isinstance(child, ast.Import):
                    targets = [alias.name for alias in child.names]
                else:
                    if child.level:
                        base = package[:len(package) - child.level + 1]
                        origin = ".".join(base + ([child.module] if child.module else []))
                    else:
                        origin = child.module or ""
                    targets = [f"{origin}.{alias.name}" if f"{origin}.{alias.name}" in known
                               else origin for alias in child.names]
                line = child.lineno
                # A comment on the statement, or above the imports it stands among.
                above = line - 1
                while above in import_lines:
                    above -= 1
                commented = any("#" in lines[j - 1]
                                for j in range(line, child.end_lineno + 1)) or (
                    above >= 1 and lines[above - 1].strip().startswith("#"))
                for target in dict.fromkeys(targets):
                    resolved = _resolve(target, known) if target.startswith(
                        "commsched") else None
                    if own and resolved is not None and resolved != module:
                        out.append(Import(module, resolved, line, inner, commented))
                    elif not own and not target.startswith("commsched") and target:
                        out.append(Import(module, target.split(".")[0], line, inner,
                                          commented))
            visit(child, inner)

    visit(tree, False)
    return out


def layers(pyproject: Path = ROOT / "pyproject.toml") -> list[list[str]]:
    """The layers, lowest first, each a list of entries (``=name``: that module alone)."""
    table = tomllib.loads(pyproject.read_text())["tool"]["commsched"]["layers"]
    return [[entry.strip() for entry in row.split("|")] for row in reversed(table["order"])]


def layer_of(module: str, order: list[list[str]]) -> int | None:
    """The layer of ``module``: that of the longest entry naming it or a package above it."""
    best, found = -1, None
    for level, row in enumerate(order):
        for entry in row:
            exact = entry.startswith("=")
            name = entry.lstrip("=")
            if module == name or (not exact and module.startswith(name + ".")):
                if len(name) > best:
                    best, found = len(name), level
    return found


def heavy_modules(source: Path) -> set[str]:
    """The package's modules that import numba, dask or MuJoCo at module level."""
    out = set()
    for module, path in modules(source).items():
        for node in ast.parse(path.read_text()).body:
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            if any(name.split(".")[0] in HEAVY for name in names):
                out.add(module)
    return out


def violations(source: Path = SOURCE, pyproject: Path = ROOT / "pyproject.toml"
               ) -> list[str]:
    """What breaks the layers under ``source``: modules in no layer, imports of a layer
    above, and imports hidden in functions."""
    order = layers(pyproject)
    heavy = heavy_modules(source)
    out = [f"{module}: in no layer of pyproject.toml" for module in modules(source)
           if layer_of(module, order) is None]
    for found in imports(source):
        own, theirs = layer_of(found.module, order), layer_of(found.target, order)
        if own is not None and theirs is not None and theirs > own:
            out.append(f"{found.module}:{found.line} imports {found.target}, a layer above")
        if found.in_function:
            out += _lazy_rule(found, found.target in heavy)
    return out


def _lazy_rule(found: Import, allowed: bool) -> list[str]:
    """What is wrong with an import inside a function: none of the command line's and no
    ``allowed`` one, or no comment saying why."""
    if not (allowed or found.module in LAZY_LOADERS):
        return [f"{found.module}:{found.line} imports {found.target} inside a function"]
    if not found.commented:
        return [f"{found.module}:{found.line} imports {found.target} lazily without a "
                f"comment saying why"]
    return []


def cycles(source: Path = SOURCE) -> list[list[str]]:
    """Groups of modules that import each other in a circle (strongly connected)."""
    graph: dict[str, set[str]] = {module: set() for module in modules(source)}
    for found in imports(source):
        graph[found.module].add(found.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out = []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for other in graph[node]:
            if other not in index:
                connect(other)
                low[node] = min(low[node], low[other])
            elif other in stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                group.append(member)
                if member == node:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10_000))
    try:
        for node in sorted(graph):
            if node not in index:
                connect(node)
    finally:
        sys.setrecursionlimit(limit)
    return out


def lazy_violations(source: Path = SOURCE) -> list[str]:
    """Imports of other packages inside functions that are not of a lazy package, or
    carry no comment saying why."""
    return [problem for found in other_imports_in_functions(source)
            for problem in _lazy_rule(found, found.target in LAZY_PACKAGES)]


def test_every_module_imports_only_from_layers_below():
    assert violations() == []


def test_other_packages_load_lazily_only_where_heavy_and_commented():
    assert lazy_violations() == []


def test_importing_the_package_loads_none_of_the_lazy_packages():
    """What makes the lazy imports worth their place: ``import commsched`` (and the
    command line's module) loads none of them."""
    code = ("import sys, commsched, commsched.cli\n"
            f"print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}} & "
            f"set({LAZY_PACKAGES!r}))))")
    env = {**os.environ, "PYTHONPATH": str(SOURCE)}
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            env=env, check=True).stdout.split()
    assert loaded == []


def test_the_ci_script_runs_the_layer_check_before_the_suite():
    script = (ROOT / ".ci" / "run").read_text().splitlines()
    commands = [line.strip() for line in script if line.strip().startswith("python -m pytest")]
    assert commands[0] == "python -m pytest -q tests/test_layers.py"


def test_no_modules_import_each_other_in_a_circle():
    assert cycles() == []


def planted(tmp_path: Path, code: str) -> Path:
    """A copy of the package under ``tmp_path`` with ``code`` appended to its lowest
    module (``commsched.errors``); the copy's source folder."""
    shutil.copytree(SOURCE / "commsched", tmp_path / "commsched")
    errors = tmp_path / "commsched" / "errors.py"
    errors.write_text(errors.read_text() + "\n\n" + code)
    return tmp_path


def says(found: list[str], phrase: str) -> bool:
    """Whether the check's findings blame the planted module with ``phrase``."""
    return any(v.startswith("commsched.errors:") and phrase in v for v in found)


def test_planted_imports_fail_the_check(tmp_path):
    """An upward import hidden in a function, and lazy imports of other packages (one
    light, one heavy without a comment), planted in the lowest module."""
    source = planted(tmp_path, "def _planted():\n    from .engine import simulate\n"
                               "    import json\n    import pandas\n"
                               "    return simulate, json, pandas\n")
    found = violations(source)
    assert says(found, "imports commsched.engine, a layer above"), found
    assert says(found, "imports commsched.engine inside a function"), found
    assert cycles(source), "the planted import closes a circle"
    lazy = lazy_violations(source)
    assert says(lazy, "imports json inside a function"), lazy
    assert says(lazy, "imports pandas lazily without a comment"), lazy
    # The step of .ci/run itself fails on that tree (and passes on the package's own).
    step = [sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider",
            f"{Path(__file__)}::test_every_module_imports_only_from_layers_below"]
    failed = subprocess.run(step, capture_output=True, text=True, cwd=ROOT,
                            env={**os.environ, "COMMSCHED_LAYERS_SOURCE": str(source)})
    assert failed.returncode == 1, failed.stdout
    assert "commsched.errors" in failed.stdout and "a layer above" in failed.stdout


def test_a_module_outside_the_layers_fails_the_check(tmp_path):
    shutil.copytree(SOURCE / "commsched", tmp_path / "commsched")
    (tmp_path / "commsched" / "stray.py").write_text("")
    assert "commsched.stray: in no layer of pyproject.toml" in violations(tmp_path)
