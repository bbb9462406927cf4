"""Sphinx configuration of the commsched documentation site.

Build it from the repository root (warnings are errors)::

    python -m sphinx -W -b html docs docs/_build/html

The API reference is generated from the packages' ``__all__`` lists and numpydoc
docstrings (``docs/apiref.py`` writes one page per public module into ``docs/api/generated``
before autosummary runs); the gallery runs every ``examples/gallery/plot_*.py`` script and
shows its output and figures. ``-D plot_gallery=0`` builds the site without running the
gallery.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # docs/apiref.py

from apiref import PLAIN_TYPES, type_aliases, write_api_pages  # noqa: E402

import commsched  # noqa: E402

os.environ.setdefault("MPLBACKEND", "Agg")
# The gallery runs on the numpy engine, the reference that the compiled engine reproduces
# number for number (same seed, same errors and decisions: the test suite checks it). Its
# small runs take seconds there, where compiling the kernels into a cold cache would take
# minutes. COMMSCHED_BACKEND=auto before the build runs the gallery compiled.
os.environ.setdefault("COMMSCHED_BACKEND", "numpy")

project = "commsched"
author = "commsched developers"
copyright = "commsched developers"
release = version = commsched.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
    "sphinx-mathjax-offline",
    "apiref",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "**/__pycache__", "gallery/*.md5", "gallery/*.py",
                    "gallery/*.zip", "gallery/*.ipynb"]
templates_path = ["_templates"]

# -- cross-references: every reference to commsched must resolve --------------------------
nitpicky = True
# Names outside commsched (no intersphinx: the build runs offline) and the types numpydoc
# reads from "Parameters" sections are not checked.
_OUTSIDE = (r"(python|numpy|np|pandas|pd|matplotlib|mpl|scipy|dask|distributed|mujoco|"
            r"pyarrow|control|numba|collections|typing|pathlib|os|io|concurrent|"
            r"dataclasses|enum|abc|tqdm|click|json)([.:].*)?")
nitpick_ignore_regex = [(r"py:.*", _OUTSIDE), (r"std:term", _OUTSIDE)]

# -- autodoc and numpydoc -------------------------------------------------------------------
autosummary_generate = True
autosummary_ignore_module_all = False
autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "none"  # numpydoc sections give the types
autoclass_content = "class"
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = True
numpydoc_xref_ignore = "all"  # keeps plain words of type descriptions unlinked
# Class names in "Parameters" and "Returns" types link to their pages.
# numpydoc's default aliases name entries of the Python and numpy inventories, which an
# offline build does not have: those words stay plain text (``apiref`` keeps a reference to
# a builtin or to one of ``PLAIN_TYPES`` unlinked).
numpydoc_xref_aliases = {
    **{word: word for word in PLAIN_TYPES},
    **type_aliases(),
}
write_api_pages(HERE / "api" / "generated")

# -- Markdown pages -------------------------------------------------------------------------
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
myst_dmath_double_inline = True

# -- the gallery ----------------------------------------------------------------------------
# An example is one file, examples/gallery/plot_NAME.py: a docstring with a title
# (underlined with "="), what it shows, and in bold how many runs it simulates
# ("**20 Monte-Carlo runs**"); then code, with "# %%" comment blocks as text between the
# figures. It is found by its name, runs on the numpy engine at every build, and its page,
# thumbnail and the "Examples using" lists of the API pages follow. It should run in
# seconds: the whole gallery is held to 3 minutes on two cores. Its place in the gallery:
# after docs/galleryconf.py's READING_ORDER, by file name, unless it is listed there.
sphinx_gallery_conf = {
    "examples_dirs": str(HERE.parent / "examples" / "gallery"),
    "gallery_dirs": str(HERE / "gallery"),
    "filename_pattern": r"/plot_",
    "ignore_pattern": r"__init__\.py",
    "within_subsection_order": "galleryconf.ReadingOrder",
    "download_all_examples": False,
    "remove_config_comments": True,
    "reset_modules": ("matplotlib", "galleryconf.tight_figures"),
    "min_reported_time": 1,
    "doc_module": ("commsched",),
    "backreferences_dir": str(HERE / "api" / "generated" / "backreferences"),
    "copyfile_regex": r".*\.toml$",
}

# -- HTML -----------------------------------------------------------------------------------
html_theme = "pydata_sphinx_theme"
html_title = f"commsched {release}"
html_static_path = ["_static"]
html_css_files = ["commsched.css"]
html_theme_options = {
    "navbar_align": "left",
    "show_toc_level": 2,
    "navigation_with_keys": False,
    "secondary_sidebar_items": ["page-toc"],
    "footer_start": ["copyright"],
    "footer_end": ["sphinx-version"],
}
html_sidebars = {"index": [], "getting-started": []}
html_show_sourcelink = False
