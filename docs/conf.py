"""Sphinx configuration of the newton_vbd documentation (pages in MyST Markdown, API from the docstrings).

Build: ``sphinx-build -W --keep-going -n -b html docs docs/_build/html`` (what ``.ci/run`` does).
"""

import sys
from pathlib import Path

# Document this checkout's package, whichever newton_vbd an installed environment points at.
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "docs" / "_ext"))

import newton_vbd  # noqa: E402

project = "newton_vbd"
author = "newton_vbd authors"
copyright = "newton_vbd authors, Apache-2.0"
release = newton_vbd.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "plain_docstrings",  # the docstrings as written: Google sections (napoleon), |x|, indented blocks
    "package_references",  # references to public objects by their module name, to internal objects
    "sphinx.ext.mathjax",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build"]
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

html_theme = "furo"
html_title = f"newton_vbd {release}"

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_class_signature = "separated"


# Nitpicky (-n): every cross-reference must resolve, so a renamed function breaks the build. Types
# of other packages (annotations such as warp.array, newton.Model, numpy.ndarray) have no pages
# here (the build is offline, no intersphinx); they are the only ones let through.
nitpick_ignore_regex = [
    (r"py:.*", r"(newton|warp|wp|numpy|np|scipy|pathlib|collections|typing|types|argparse|dataclasses|pxr)(\..*)?"),
]
