"""Sphinx configuration of the voxlung documentation.

Build: ``python3 -m sphinx -W --keep-going -b html docs OUT`` (what ``.ci/run`` runs). The
docs document the checkout they live in (its folder goes first on ``sys.path``), never an
installed copy elsewhere.
"""

from __future__ import annotations

import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(DOCS / "_ext"))

from voxlung.version import __version__  # noqa: E402

project = "voxlung"
author = "the voxlung authors"
copyright = "voxlung authors, BSD-3-Clause"
version = release = __version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
    "myst_parser",
    "voxlung_api",          # canonical names for re-exported objects, API coverage check
    "scene_reference",      # the scene-file reference, generated from voxlung.scene
    "notebook_pages",       # notebooks/*.py rendered as pages, never executed
    "house",                # the layers and the command reference, drawn from the code
    "benchtables",          # benchmark pages from the snapshots in docs/benchmarks/data
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
templates_path = ["_templates"]
html_static_path = ["_static"]
html_theme = "alabaster"
html_title = f"voxlung {release}"

# ------------------------------------------------------------------ references
# Every cross-reference must resolve: a broken one fails the `-W` build. Objects outside
# voxlung (the standard library, NumPy, SciPy, ...) have no inventory here (the build runs
# offline), so references to them are accepted as plain text.
nitpicky = True
nitpick_ignore_regex = [
    (r"py:.*", r"(numpy|np|scipy|pyamg|pyfftw|numba|h5py|SimpleITK|sitk|cv2|matplotlib|"
               r"tqdm|psutil|pyevtk|dataclasses|pathlib|os|io|typing|collections|argparse|"
               r"concurrent|multiprocessing|json|csv|tomllib|warnings|enum|functools|"
               r"contextlib|threading)(\..*)?"),
    (r"py:.*", r"(int|float|bool|str|bytes|dict|list|tuple|set|frozenset|object|type|"
               r"callable|None|Path|ndarray|Exception|[A-Za-z]*Error|[A-Za-z]*Warning|"
               r"KeyboardInterrupt|StopIteration|NotImplemented)"),
]

# ------------------------------------------------------------------ API reference
autosummary_generate = True
autosummary_imported_members = False
autosummary_ignore_module_all = True      # modules list what they define; packages their face
autodoc_member_order = "bysource"
autodoc_typehints = "none"                # types are in the numpydoc sections, in words
autodoc_class_signature = "mixed"
autodoc_default_options = {"show-inheritance": True}
autodoc_inherit_docstrings = False

numpydoc_show_class_members = False       # autodoc documents the members itself
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_validation_checks: set[str] = set()
numpydoc_attributes_as_param_list = True

# ------------------------------------------------------------------ markdown pages
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
