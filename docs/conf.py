"""Sphinx configuration for torch_ifd (numpydoc API reference, math, generated gallery page)."""
import ast
import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))

import torch_ifd  # noqa: E402

project = "torch_ifd"
author = "torch_ifd developers"
copyright = "2026, torch_ifd developers"
version = release = torch_ifd.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",  # MathJax 3 shipped in the docs (_static/mathjax): math renders offline
    "sphinx.ext.viewcode",
    "numpydoc",
]
autosummary_generate = True
autosummary_imported_members = False
# a package re-exports its submodules' names in __all__: each object is documented once, on the page of the
# module that defines it
autodoc_default_options = {"members": True, "undoc-members": False, "ignore-module-all": True}
autodoc_typehints = "none"  # numpydoc sections carry the types
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_validation_checks = set()
templates_path = ["_templates"]
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
html_theme = "alabaster"
html_static_path = ["_static"]
html_theme_options = {"description": "Isotropic Filter Decomposition in PyTorch", "page_width": "1100px"}
# the docs must build and read offline: no intersphinx, no example execution, no CDN (MathJax is bundled)
nitpicky = False


# ------------------------------------------------------------------------------ gallery page
def _example_doc(path: Path):
    tree = ast.parse(path.read_text())
    doc = ast.get_docstring(tree) or path.stem
    lines = doc.strip().splitlines()
    title = lines[0].strip().rstrip(".")
    rest = lines[1:]
    if rest and rest[0].strip() and set(rest[0].strip()) <= set("=-~^*#"):
        rest = rest[1:]  # sphinx-gallery style underline
    body = "\n".join(rest).strip()
    return title, body


def _example_pngs(path: Path, gallery: Path):
    """PNGs of ``gallery`` that the script names in a string literal, or that start with its stem."""
    names = set(re.findall(r"[\"']([\w.-]+\.png)[\"']", path.read_text()))
    stem = path.stem
    found = {p.name for p in gallery.glob("*.png") if p.name in names or p.name.startswith(stem)}
    return sorted(found)


def build_gallery(app=None):
    """Write auto_examples/index.rst: one section per examples/plot_*.py with the PNGs it wrote.

    Examples save their figures into ``docs/_static/gallery`` (``--out``; the PNGs are committed), so
    the docs show them without running anything. A script's figures are the PNG names it spells out
    in its source, or files starting with its name.
    """
    out_dir = DOCS / "auto_examples"
    out_dir.mkdir(exist_ok=True)
    gallery = DOCS / "_static" / "gallery"
    parts = [
        "Gallery",
        "=======",
        "",
        "Figures written by the scripts in ``examples/``: ``python examples/<name>.py --out docs/_static/gallery``",
        "regenerates them, and ``python docs/record_gallery.py`` records the script's hash next to each",
        "(``tests/test_gallery.py`` fails on a figure older than its script). The documentation build",
        "only shows the stored PNGs and runs nothing.",
        "",
    ]
    for script in sorted((ROOT / "examples").glob("plot_*.py")):
        title, body = _example_doc(script)
        parts += [title, "-" * len(title), "", body, ""]
        pngs = _example_pngs(script, gallery)
        for png in pngs:
            parts += [f".. image:: /_static/gallery/{png}", f"   :alt: {png}", "   :width: 100%", ""]
        if not pngs:
            parts += [f"*(no stored figure yet: run* ``python examples/{script.name} --out docs/_static/gallery`` *)*", ""]
        parts += [f".. literalinclude:: ../../examples/{script.name}", "   :language: python", "   :lines: 1-",
                  "   :caption: " + f"examples/{script.name}", ""]
    text = "\n".join(parts) + "\n"
    target = out_dir / "index.rst"
    if not target.exists() or target.read_text() != text:
        target.write_text(text)


def setup(app):
    app.connect("builder-inited", build_gallery)
