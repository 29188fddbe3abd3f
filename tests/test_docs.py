"""The documentation site builds with warnings as errors (what `make docs` runs)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytest.importorskip("sphinx", reason="the docs extra (pip install 'eomc[docs]') builds the documentation")


def test_docs_build_without_warnings(tmp_path):
    res = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
                          "-d", str(tmp_path / "doctrees"), str(REPO / "docs"), str(tmp_path / "html")],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    html = tmp_path / "html"
    index = (html / "index.html").read_text(encoding="utf-8")
    for page in ("getting-started", "studies", "interop", "models/leonard", "models/homer", "theses"):
        assert f'href="{page}.html"' in index, page
    # the API reference lists modules found at build time, with their docstrings
    api = (html / "api" / "generated" / "runtime.interop.html").read_text(encoding="utf-8")
    assert "to_statespace" in api and "zero-order hold" in api
    assert (html / "api" / "generated" / "derive.model.html").exists()
    # pages still being written elsewhere appear, as placeholders when missing
    for name in ("your-own-model", "glossary"):
        real = (REPO / "docs" / f"{name}.md").exists()
        assert f'href="{name if real else "placeholders/" + name}.html"' in index, name
