"""The documentation site: the API reference covers the public names, the gallery has its
examples.

``.ci/run`` builds the site (``python -m sphinx -W -b html docs docs/_build/html``: a broken
cross-reference, a dead internal link or a failing gallery example fails it) and points
``COMMSCHED_DOCS_BUILD`` at the build, whose inventory these tests read. Without it they
build the site without running the gallery (``-D plot_gallery=0``, about a minute on two
cores), and without Sphinx (the ``docs`` extra) they are skipped.
"""

from __future__ import annotations

import ast
import importlib
import os
import re
import subprocess
import sys
import types
from pathlib import Path

import pytest

import commsched

ROOT = Path(__file__).resolve().parents[1]
GALLERY = ROOT / "examples" / "gallery"


@pytest.fixture(scope="module")
def inventory(tmp_path_factory) -> dict[str, set[str]]:
    """The built site's objects: role (``py:function``, ...) -> full names."""
    pytest.importorskip("sphinx")
    from sphinx.util.inventory import InventoryFile
    build = os.environ.get("COMMSCHED_DOCS_BUILD")
    if build:
        html = Path(build)
    else:
        html = tmp_path_factory.mktemp("site")
        completed = subprocess.run(
            [sys.executable, "-m", "sphinx", "-W", "-q", "-b", "html", "-D", "plot_gallery=0",
             "-d", str(html / ".doctrees"), str(ROOT / "docs"), str(html)],
            capture_output=True, text=True, cwd=ROOT, timeout=900)
        assert completed.returncode == 0, completed.stderr[-4000:]
    with open(html / "objects.inv", "rb") as stream:
        loaded = InventoryFile.load(stream, "", lambda base, uri: uri)
    items = loaded.data if hasattr(loaded, "data") else loaded  # Sphinx 9 / older
    return {role: set(entries) for role, entries in items.items()}


def test_every_name_of_commsched_all_is_in_the_api_reference(inventory):
    documented = set().union(*(names for role, names in inventory.items()
                               if role.startswith("py:")))
    missing = []
    for name in commsched.__all__:
        obj = getattr(commsched, name)
        full = obj.__name__ if isinstance(obj, types.ModuleType) else f"commsched.{name}"
        if full not in documented:
            missing.append(full)
    assert not missing, f"not in the API reference: {missing}"


def _reference_modules() -> list[str]:
    """The modules of the API reference (docs/apiref.py's ``MODULES``)."""
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        from apiref import MODULES
    finally:
        sys.path.remove(str(ROOT / "docs"))
    return list(MODULES)


PUBLIC_MODULES = ["commsched.systems", "commsched.policies", "commsched.channels",
                  "commsched.bounds", "commsched.criteria", "commsched.detection",
                  "commsched.sweeps", "commsched.registry"]


def test_the_reference_lists_the_public_modules():
    missing = [m for m in PUBLIC_MODULES if m not in _reference_modules()]
    assert not missing, f"docs/apiref.py MODULES lacks {missing}"


@pytest.mark.parametrize("module", _reference_modules())
def test_public_modules_have_their_pages_and_names(inventory, module):
    """Each public module is documented, and each name of its ``__all__`` has a page: under
    the module, or (a name that another documented module or the top level exports too)
    under one of the names of the same object."""
    assert module in inventory.get("py:module", set())
    documented = set().union(*(names for role, names in inventory.items()
                                   if role.startswith("py:")))
    imported = importlib.import_module(module)
    missing = [name for name in imported.__all__
               if f"{module}.{name}" not in documented
               and not any(entry.rsplit(".", 1)[-1] == name and _resolve(entry) is
                           getattr(imported, name) for entry in documented)]
    assert not missing, f"{module}: not in the API reference: {missing}"


def _resolve(path: str):
    """The object a documented dotted name stands for (None if it names nothing)."""
    module, _, name = path.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return None


def test_the_gallery_has_at_least_eight_examples_each_with_a_title_and_its_run_count():
    scripts = sorted(GALLERY.glob("plot_*.py"))
    assert len(scripts) >= 8, [s.name for s in scripts]
    for script in scripts:
        doc = ast.get_docstring(ast.parse(script.read_text())) or ""
        lines = doc.strip().splitlines()
        assert len(lines) > 2 and set(lines[1]) == {"="}, f"{script.name}: no title"
        assert re.search(r"\*\*[\d,]+ (Monte-Carlo )?runs", doc), \
            f"{script.name}: say (in bold) how many runs it simulates"
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        from galleryconf import READING_ORDER
    finally:
        sys.path.remove(str(ROOT / "docs"))
    stale = set(READING_ORDER) - {script.name for script in scripts}
    assert not stale, f"docs/galleryconf.py READING_ORDER names no script: {sorted(stale)}"


def _documented_objects():
    """The objects of the API reference's pages (docs/apiref.py's modules and the top
    level), with the methods and properties their class pages show."""
    import inspect
    seen: dict[int, tuple[str, object]] = {}
    for module_name in ["commsched", *_reference_modules()]:
        module = importlib.import_module(module_name)
        for name in module.__all__:
            obj = getattr(module, name)
            if isinstance(obj, types.ModuleType) or not (inspect.isclass(obj)
                                                         or inspect.isfunction(obj)):
                continue
            seen.setdefault(id(obj), (f"{module_name}.{name}", obj))
            if inspect.isclass(obj):
                for member, value in vars(obj).items():
                    if not member.startswith("_") and (inspect.isfunction(value)
                                                       or isinstance(value, property)):
                        seen.setdefault(id(value), (f"{module_name}.{name}.{member}", value))
    return sorted(seen.values(), key=lambda item: item[0])


def test_numpydoc_reads_every_section_of_the_documented_docstrings():
    """numpydoc leaves a section out of the page when it does not know its heading (or
    the underline is not as long as the heading), saying so only in a Python warning
    that the ``-W`` build does not see."""
    pytest.importorskip("numpydoc")
    import inspect
    import warnings

    from numpydoc.docscrape import NumpyDocString
    problems = []
    for name, obj in _documented_objects():
        doc = inspect.getdoc(obj)
        if not doc:
            continue
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            NumpyDocString(doc)
        problems += [f"{name}: {str(w.message).splitlines()[0]}" for w in caught]
    assert not problems, problems
