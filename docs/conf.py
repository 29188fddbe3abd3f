"""Sphinx configuration: `make docs` builds docs/ into docs/_build/html (warnings are errors).

The API reference is generated at build time from the packages themselves (every module of
runtime/ and derive/ that imports), so moving or adding modules needs no edit here. Pages that
are still being written elsewhere (see ``PENDING``) fall back to a marked placeholder.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
import warnings
from pathlib import Path

DOCS = Path(__file__).resolve().parent
REPO = DOCS.parent
sys.path.insert(0, str(REPO))

project = "eomc"
author = "the eomc developers"
copyright = "the eomc developers"
extensions = ["myst_parser", "sphinx.ext.autodoc", "numpydoc", "sphinx.ext.mathjax"]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
myst_enable_extensions = ["dollarmath"]
myst_heading_anchors = 3
html_theme = "alabaster"
html_title = "eomc"
html_theme_options = {"page_width": "1160px", "sidebar_width": "240px"}
exclude_patterns = ["_build", "theses", "api/README.md"]
nitpicky = False
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # numpydoc's Parameters sections carry the types
numpydoc_show_class_members = False
numpydoc_validation_checks: set[str] = set()
suppress_warnings = ["myst.header"]  # the README starts with a command block, then its title

# numpydoc parses the docstrings of SymPy classes our derive/ modules subclass or use
warnings.filterwarnings("ignore", message="Unknown section", category=UserWarning, module="numpydoc")

PACKAGES = ("runtime", "derive")
SKIP = ("__main__",)
# docname -> placeholder docname, used while the page itself is not in docs/ yet
PENDING = {"your-own-model": "placeholders/your-own-model", "glossary": "placeholders/glossary"}


def modules(package: str) -> list[str]:
    """Every importable module of ``package`` (sorted), without ``__main__``."""
    pkg = importlib.import_module(package)
    names = [package]
    for info in pkgutil.walk_packages(pkg.__path__, prefix=f"{package}."):
        if info.name.rsplit(".", 1)[-1] not in SKIP:
            names.append(info.name)
    return sorted(names)


def write_api_pages() -> None:
    """docs/api/generated/<module>.rst per module and the reference's table of contents."""
    out = DOCS / "api" / "generated"
    out.mkdir(parents=True, exist_ok=True)
    pages: dict[str, str] = {}
    toc = []
    for package in PACKAGES:
        toc += [".. toctree::", f"   :caption: {package}", "   :maxdepth: 1", ""]
        for name in modules(package):
            pages[f"{name}.rst"] = f"{name}\n{'=' * len(name)}\n\n.. automodule:: {name}\n"
            toc.append(f"   generated/{name}")
        toc.append("")
    pages["toc.txt"] = "\n".join(toc)
    for old in out.iterdir():  # modules that moved or went away
        if old.name not in pages:
            old.unlink()
    for fname, text in pages.items():  # unchanged pages keep their time stamps (incremental builds)
        path = out / fname
        if not path.exists() or path.read_text() != text:
            path.write_text(text)


def nav(name: str) -> str:
    """The document to list for ``name``: the page when it exists, else its placeholder."""
    return name if (DOCS / f"{name}.md").exists() else PENDING[name]


exclude_patterns += [PENDING[n] + ".md" for n in PENDING if nav(n) == n]
write_api_pages()


def _fill(app, docname: str, source: list[str]) -> None:
    for name in PENDING:
        source[0] = source[0].replace(f"@{name}@", nav(name))


def setup(app):
    app.connect("source-read", _fill)
