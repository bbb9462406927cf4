"""Every public name is documented, numpydoc style, with every parameter listed."""

from __future__ import annotations

import inspect

import pytest

import commsched
import commsched.bounds
import commsched.experiments
import commsched.policies
import commsched.sweeps
import commsched.systems

MODULES = [commsched, commsched.bounds, commsched.experiments, commsched.policies,
           commsched.sweeps, commsched.systems]


def _public():
    seen = {}
    for module in MODULES:
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isfunction(obj) or inspect.isclass(obj):
                seen[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return sorted(seen.items())


@pytest.mark.parametrize("qualname, obj", _public(), ids=[q for q, _ in _public()])
def test_public_name_is_documented(qualname, obj):
    doc = inspect.getdoc(obj)
    assert doc and len(doc) > 20, f"{qualname} has no docstring"
    function = obj.__init__ if inspect.isclass(obj) else obj
    if inspect.isclass(obj) and function is object.__init__:
        return
    try:
        parameters = inspect.signature(function).parameters
    except (TypeError, ValueError):
        return
    names = [p for p in parameters if p not in {"self", "cls"} and not p.startswith("_")
             and parameters[p].kind not in (inspect.Parameter.VAR_POSITIONAL,
                                            inspect.Parameter.VAR_KEYWORD)]
    if inspect.isclass(obj) and hasattr(obj, "__dataclass_fields__"):
        return  # dataclass attributes are documented under "Attributes"
    full = doc + "\n" + (inspect.getdoc(function) or "")
    # numpydoc parameter lines: "name : type" or "a, name, b : type"
    listed = set()
    for line in full.splitlines():
        head, sep, _ = line.partition(" : ")
        if sep or line.rstrip().endswith(tuple(names)):
            listed.update(part.strip().lstrip("*") for part in head.split(","))
    missing = [n for n in names if n not in listed]
    assert not missing, f"{qualname}: parameters not documented: {missing}"


def test_docs_hold_no_control_characters():
    """The Markdown documents hold no stray control characters (a TeX ``\\b`` or ``\\t``
    written through an escaping string ends up as a backspace or a tab)."""
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent
    for path in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        text = path.read_text(encoding="utf-8")
        bad = [(number, line) for number, line in enumerate(text.splitlines(), 1)
               if any(ord(c) < 32 for c in line)]
        assert not bad, f"{path.name}: control characters on lines {[n for n, _ in bad]}"
