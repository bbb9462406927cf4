"""The API reference's pages, written from the packages' ``__all__`` lists.

``docs/conf.py`` calls :func:`write_api_pages` before autosummary runs, so a name added to
(or moved inside) a package's ``__all__`` appears in the reference without editing a page.
Every object has one page, at its canonical name: ``commsched.NAME`` for the names of
``commsched.__all__``, else the documented module that defines it (the first one listing
it when none does); the other modules that export it link to that page.
"""

from __future__ import annotations

import importlib
import inspect
import types
from pathlib import Path

#: The public modules, in the order of the reference.
MODULES = [
    "commsched.systems",
    "commsched.systems.gusts",
    "commsched.systems.sensing",
    "commsched.policies",
    "commsched.channels",
    "commsched.bounds",
    "commsched.filtering",
    "commsched.criteria",
    "commsched.detection",
    "commsched.detection.cusum",
    "commsched.detect_curve",
    "commsched.sweeps",
    "commsched.experiments",
    "commsched.experiments.robustness",
    "commsched.results",
    "commsched.registry",
    "commsched.errors",
]

#: Sections of the top-level page, by the subpackage that defines a name.
SECTIONS = {
    "engine": "Simulating",
    "experiments": "Scenarios and experiments",
    "results": "Results",
    "systems": "Systems",
    "policies": "Schedulers (policies)",
    "channels": "Channels",
    "errors": "Errors and warnings",
}

TOP = "commsched"

#: Type words of numpydoc sections that name no object of ours (numpydoc's default aliases
#: point them at the Python and numpy inventories): shown as plain text.
PLAIN_TYPES = ("None", "True", "False", "bool", "boolean", "int", "float", "complex", "str",
               "string", "list", "tuple", "dict", "set", "object", "callable", "iterable",
               "sequence", "mapping", "generator", "contextmanager", "namedtuple", "scalar",
               "array", "ndarray", "array_like", "array-like", "np.ndarray", "numpy")


def _kind(obj) -> str:
    if isinstance(obj, types.ModuleType):
        return "Modules"
    if inspect.isclass(obj):
        return "Exceptions and warnings" if issubclass(obj, BaseException) else "Classes"
    if callable(obj):
        return "Functions"
    return "Constants"


def canonical_names() -> dict[int, str]:
    """id(object) -> the full name of the page that documents it."""
    top = importlib.import_module(TOP)
    pages: dict[int, str] = {}
    for name in top.__all__:
        obj = getattr(top, name)
        if not isinstance(obj, types.ModuleType):
            pages[id(obj)] = f"{TOP}.{name}"
    modules = {m: importlib.import_module(m) for m in MODULES}
    # Defined in a documented module: documented there.
    for module_name, module in modules.items():
        for name in module.__all__:
            obj = getattr(module, name)
            defined = getattr(obj, "__module__", None) or ""
            if id(obj) not in pages and _documentable(obj) and (
                    defined == module_name or defined.startswith(module_name + ".")):
                pages[id(obj)] = f"{module_name}.{name}"
    for module_name, module in modules.items():
        for name in module.__all__:
            obj = getattr(module, name)
            if _documentable(obj):
                pages.setdefault(id(obj), f"{module_name}.{name}")
    return pages


def _section(obj) -> str | None:
    """The top-level page's section of an object: by the subpackage defining it."""
    parts = (getattr(obj, "__module__", None) or "").split(".")
    return SECTIONS.get(parts[1]) if len(parts) > 1 and parts[0] == TOP else None


def _documentable(obj) -> bool:
    """Classes and functions have an identity of their own; constants are documented
    wherever they are listed (``ORDERS`` of two modules are two entries)."""
    return inspect.isclass(obj) or inspect.isfunction(obj) or inspect.isbuiltin(obj)


def _table(entries: list[str], toctree: bool) -> list[str]:
    lines = [".. autosummary::"]
    if toctree:
        lines += ["   :toctree: .", "   :template: autosummary/object.rst"]
    lines += ["   :nosignatures:", ""]
    lines += [f"   {entry}" for entry in entries]
    return lines + [""]


def module_page(module_name: str, pages: dict[int, str]) -> str:
    """The reST of one module's page: its docstring, then its names by kind."""
    module = importlib.import_module(module_name)
    title = f"``{module_name}``"
    lines = [title, "=" * len(title), "", f".. automodule:: {module_name}", "   :no-members:",
             "", f".. currentmodule:: {module_name}", ""]
    groups: dict[str, list[str]] = {}
    for name in sorted(module.__all__, key=str.lower):
        obj = getattr(module, name)
        if isinstance(obj, types.ModuleType):
            groups.setdefault("Modules", []).append(
                obj.__name__.removeprefix(f"{module_name}."))
            continue
        page = pages.get(id(obj), f"{module_name}.{name}")
        if not _documentable(obj):
            page = f"{module_name}.{name}"
        heading = (_section(obj) if module_name == TOP else None) or _kind(obj)
        if page == f"{module_name}.{name}":
            groups.setdefault(heading, []).append(name)
        else:
            groups.setdefault("Also exported here", []).append(f"~{page}")
    order = [*SECTIONS.values(), "Classes", "Exceptions and warnings", "Functions",
             "Constants", "Modules", "Also exported here"]
    for heading in sorted(groups, key=lambda h: order.index(h) if h in order else 99):
        lines += [heading, "-" * len(heading), ""]
        if heading == "Also exported here":
            lines += ["Documented where they are defined:", ""]
        lines += _table(groups[heading], toctree=heading not in ("Modules",
                                                               "Also exported here"))
    return "\n".join(lines)


def write_api_pages(folder: Path) -> list[Path]:
    """Write ``commsched.rst`` and one page per module of :data:`MODULES` into ``folder``,
    and ``modules.inc``, the table of contents of those pages that the reference's index
    includes (only files whose text changed, so that Sphinx rebuilds only what moved)."""
    folder.mkdir(parents=True, exist_ok=True)
    pages = canonical_names()
    written = []
    texts = {f"{module_name}.rst": module_page(module_name, pages) + "\n"
             for module_name in [TOP, *MODULES]}
    texts["modules.inc"] = "\n".join(
        [".. toctree::", "   :maxdepth: 1", ""]
        + [f"   generated/{module_name}" for module_name in [TOP, *MODULES]]) + "\n"
    for name, text in texts.items():
        path = folder / name
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
        written.append(path)
    # autosummary keeps the stub of a name that moved or went, and Sphinx would then fail
    # on it: remove the stubs whose object no longer exists.
    for path in folder.glob("*.rst"):
        if path.name not in texts and _lookup(path.stem) is _MISSING:
            path.unlink()
    return written


def type_aliases() -> dict[str, str]:
    """numpydoc's type aliases: each documented class by its short name (``Scenario`` in
    a "Parameters" type links to ``commsched.Scenario``), where the short name is unique."""
    import commsched
    objects = {id(getattr(commsched, name)): getattr(commsched, name)
               for name in commsched.__all__}
    for module_name in MODULES:
        module = importlib.import_module(module_name)
        objects.update({id(getattr(module, n)): getattr(module, n) for n in module.__all__})
    names: dict[str, set[str]] = {}
    for key, page in canonical_names().items():
        if inspect.isclass(objects.get(key)):
            names.setdefault(page.rsplit(".", 1)[1], set()).add(page)
    return {short: pages.pop() for short, pages in names.items() if len(pages) == 1}


# -- references from docstrings ---------------------------------------------------------
#
# Docstrings name other objects as Python code does: relative to their own module and class
# (``:func:`simulation_criterion``` in the adaptive policy's module, ``:meth:`segments```
# inherited by a scheduler). Such a reference that Sphinx cannot find verbatim is resolved
# here, in the namespace of the object that holds the docstring: to the page of the object
# it names when that object is documented (under whichever name), to plain text when it
# exists but is internal (a private helper, a compiled kernel), and not at all when no such
# object exists: then Sphinx warns, and the build (``-W``) fails.

_TARGETS: dict[int, tuple[str, str]] = {}  # id(object) -> (py object type, documented name)


def _lookup(path: str):
    """The object a dotted path names (modules imported as needed), or ``_MISSING``."""
    parts = path.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        except Exception:  # noqa: BLE001 - a module that fails to import names nothing
            return _MISSING
        for attribute in parts[cut:]:
            try:
                obj = inspect.getattr_static(obj, attribute) \
                    if inspect.isclass(obj) else getattr(obj, attribute)
            except AttributeError:
                fields = getattr(obj, "__dataclass_fields__", {})
                if attribute not in fields:
                    return _MISSING
                obj = fields[attribute]  # a field without a default
        return obj
    return _MISSING


_MISSING = object()


def _identity(obj) -> int:
    """What two names of one object share (a classmethod or property wrapper: its
    function)."""
    for wrapper in ("__func__", "fget"):
        if hasattr(obj, wrapper):
            obj = getattr(obj, wrapper)
    return id(obj)


def _targets(env) -> dict[int, tuple[str, str]]:
    if not _TARGETS:
        for name, entry in env.get_domain("py").objects.items():
            if entry.objtype in ("data", "attribute"):
                continue  # values (numbers, strings) share identities by accident
            obj = _lookup(name)
            if obj is not _MISSING:
                _TARGETS.setdefault(_identity(obj), (entry.objtype, name))
    return _TARGETS


def _candidates(target: str, module: str | None, klass: str | None) -> list[str]:
    target = target.lstrip("~.")
    names = []
    if module and klass:
        # In a class: its own attributes, then those of its module.
        names.append(f"{module}.{klass}.{target}")
    if module:
        names.append(f"{module}.{target}")
    names += [target, f"{TOP}.{target}"]
    return names


def _anywhere(name: str) -> list[str]:
    """Where in the package a short name is defined: the dotted paths of the distinct
    objects that modules of ``commsched`` hold under that name (their own, not imported)."""
    import sys
    found: dict[int, str] = {}
    for module_name, module in sorted(sys.modules.items()):
        if not (module_name == TOP or module_name.startswith(TOP + ".")) or module is None:
            continue
        obj = vars(module).get(name, _MISSING)
        if obj is _MISSING or isinstance(obj, types.ModuleType):
            continue
        home = getattr(obj, "__module__", None)
        if home in (None, module_name) or not (inspect.isclass(obj) or callable(obj)):
            found.setdefault(_identity(obj), f"{module_name}.{name}")
    return sorted(found.values())


def resolve_reference(app, env, node, contnode):
    """``missing-reference`` handler for the Python domain (see above)."""
    import builtins

    from docutils import nodes
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"]
    if target in PLAIN_TYPES or target.split(".")[0] in dir(builtins):
        return contnode
    module, klass = node.get("py:module"), node.get("py:class")
    source = node.get("refdoc", "")
    # Docstrings of objects documented under a top-level name live in their defining
    # module: try that module's namespace too.
    defined = None
    if module and klass:
        holder = _lookup(f"{module}.{klass}")
        defined = getattr(holder, "__module__", None) if holder is not _MISSING else None
    candidates = _candidates(target, module, klass)
    if defined:
        candidates += _candidates(target, defined, None)
        if node.get("refspecific") or target.lstrip("~").startswith("."):
            # ``.shapes.SCORES`` in a module of commsched.policies (Sphinx strips the dot
            # and marks the reference "specific"): relative to its package, as an import
            # would read it.
            package = getattr(_lookup(defined), "__package__", None)
            if package:
                candidates.append(f"{package}.{target.lstrip('~.')}")
    if "." not in target.lstrip("~."):
        # A short name that no namespace above holds: the one object of that name in the
        # package, if there is exactly one.
        candidates += _anywhere(target.lstrip("~.")) if len(_anywhere(
            target.lstrip("~."))) == 1 else []
    for name in candidates:
        obj = _lookup(name)
        if obj is _MISSING:
            continue
        found = _targets(env).get(_identity(obj))
        if found is None:
            return contnode if isinstance(contnode, nodes.Node) else None
        objtype, documented = found
        domain = env.get_domain("py")
        role = {"function": "func", "method": "meth", "class": "class",
                "exception": "exc", "module": "mod", "property": "attr"}.get(objtype, "obj")
        return domain.resolve_xref(env, source, app.builder, role, documented, node,
                                   contnode)
    return None


def setup(app):
    app.connect("missing-reference", resolve_reference)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
