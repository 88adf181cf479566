"""Sphinx configuration of idem_yade's docs and API reference (built by tests/test_docs.py with -W)."""

import os
import sys

sys.path.insert(0, os.path.abspath(".."))

project = "idem_yade"
author = "idem_yade developers"
copyright = "2026, idem_yade developers"
release = "0.1.0"

extensions = ["sphinx.ext.autodoc", "sphinx.ext.autosummary", "sphinx.ext.mathjax", "numpydoc", "myst_parser"]
# the Markdown pages (method, validation, ...; MyST: Debian's python3-myst-parser)
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
# YADE is importable only inside the yade executable: document its modules from a stub
autodoc_mock_imports = ["yade"]
autodoc_default_options = {"members": True, "show-inheritance": False}
autodoc_member_order = "bysource"
autosummary_generate = False
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
exclude_patterns = ["_build", "figures"]
html_theme = "alabaster"
html_static_path = []
suppress_warnings = []
