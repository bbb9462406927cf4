"""The README's Python example runs as printed."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_examples_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "the README must show a Python example"
    for block in blocks:
        exec(compile(block, str(README), "exec"), {"__name__": "readme"})


# -- the README as a landing page ------------------------------------------------------------

ROOT = README.parent
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _slug(heading: str) -> str:
    """A heading's anchor as GitHub and the site (MyST) write it."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    return {_slug(line.lstrip("#")) for line in text.splitlines() if re.match(r"#+ ", line)}


def test_readme_is_a_landing_page_of_at_most_10_kb():
    size = len(README.read_bytes())
    assert size <= 10 * 1024, f"README.md is {size} bytes; move detail into docs/"


def test_every_link_in_the_readme_resolves():
    """Files and folders of the repository, and #anchors of Markdown pages; the README
    links nowhere else (an address outside cannot be checked offline)."""
    links = _LINK.findall(README.read_text())
    assert links, "the README links into the documentation"
    problems = []
    for link in links:
        if re.match(r"[a-z]+:", link):
            problems.append(f"{link}: only links inside the repository are allowed")
            continue
        target, _, anchor = link.partition("#")
        path = (README.parent / target).resolve() if target else README
        if not path.exists():
            problems.append(f"{link}: no such file or folder")
        elif anchor and (path.suffix != ".md" or anchor not in _anchors(path)):
            problems.append(f"{link}: no heading #{anchor} in {target or 'README.md'}")
    assert not problems, problems
