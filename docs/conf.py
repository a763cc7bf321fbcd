"""Sphinx configuration of fesmpc's documentation site.

Built by ``python -m sphinx -W --keep-going -b html docs docs/_build/html`` (the command of the docs'
contributing page and of ``.ci/run``): warnings are errors, so a broken cross-reference, an undocumented or
unknown parameter of a documented function, or a failing example fails the build.
"""

from __future__ import annotations

import os

import fesmpc

os.environ.setdefault("MPLBACKEND", "Agg")

project = "fesmpc"
author = "the fesmpc developers"
copyright = "2026, the fesmpc developers"
release = fesmpc.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "numpydoc",
    "sphinx_gallery.gen_gallery",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
# the gallery's own outputs beside its pages (notebooks, scripts, zips, timing) are not pages
exclude_patterns = ["_build", "firmware", "**/README.md", "auto_examples/*.ipynb", "auto_examples/*.py"]
exclude_patterns += ["auto_examples/*.zip", "auto_examples/*.json", "auto_examples/*.md5"]
templates_path = ["_templates"]
nitpicky = True
# what numpydoc writes for the types of a docstring's parameters ("float, optional", "array of shape (3,)"):
# prose, not cross-references
nitpick_ignore_regex = [(r"py:class", r".*")]

# MyST: headings get anchors (the pages link to sections), ``{eval-rst}`` blocks for autodoc on Markdown pages
myst_heading_anchors = 3
myst_enable_extensions = ["colon_fence"]

# the API reference: one page per public object, generated from the docstrings (numpydoc style)
autosummary_generate = True
autodoc_default_options = {"members": True, "inherited-members": False, "show-inheritance": False}
autodoc_typehints = "none"
numpydoc_show_class_members = False
numpydoc_xref_param_type = False
# a documented function's parameter that its docstring omits (PR01) or names wrongly (PR02) is a warning, and
# so (with -W) a failed build
numpydoc_validation_checks = {"PR01", "PR02"}
numpydoc_validation_exclude = {r"\.__init__$", r"\.__call__$", r"\.model_post_init$", r"\.__post_init__$"}

sphinx_gallery_conf = {
    "examples_dirs": os.environ.get("FESMPC_EXAMPLES_DIR", "../examples"),
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"/plot_",
    "abort_on_example_error": True,
    "only_warn_on_example_error": False,
    "download_all_examples": False,
    "remove_config_comments": True,
    "within_subsection_order": "FileNameSortKey",
    "reset_modules": ("matplotlib",),
    "show_memory": False,
    "plot_gallery": "True",
}

html_theme = "pydata_sphinx_theme"
html_title = f"fesmpc {release}"
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "footer_start": ["copyright"],
    "footer_end": [],
}
html_static_path: list[str] = []
html_show_sourcelink = False
