"""Static checks that `make test` (and so CI) runs: ruff, mypy, and type hints on the public API.

The ruff rule set and the mypy settings are in pyproject.toml ([tool.ruff], [tool.mypy]).
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("runtime", "derive")


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_ruff_is_clean():
    pytest.importorskip("ruff", reason="the lint extra (pip install 'eomc[lint]') has ruff")
    res = _run("ruff", "check", "--no-cache", ".")
    assert res.returncode == 0, res.stdout[-6000:] + res.stderr[-2000:]


def test_mypy_is_clean():
    pytest.importorskip("mypy", reason="the lint extra (pip install 'eomc[lint]') has mypy")
    res = _run("mypy")  # files and settings from pyproject.toml
    assert res.returncode == 0, res.stdout[-6000:] + res.stderr[-2000:]


def test_packages_are_marked_typed():
    for package in PACKAGES:
        assert (REPO / package / "py.typed").is_file(), package


def _modules() -> list[str]:
    names = []
    for package in PACKAGES:
        pkg = importlib.import_module(package)
        names.append(package)
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, prefix=f"{package}.")
                  if not m.name.endswith("__main__")]
    return names


def _public_callables(module):
    """Functions and classes defined in ``module`` with public names, and their public methods."""
    for name, obj in vars(module).items():
        if name.startswith("_") or getattr(obj, "__module__", None) != module.__name__:
            continue
        if inspect.isfunction(obj):
            yield name, obj
        elif inspect.isclass(obj):
            for attr, member in vars(obj).items():
                func = member.fget if isinstance(member, property) else member
                func = func.__func__ if isinstance(func, (staticmethod, classmethod)) else func
                if inspect.isfunction(func) and (not attr.startswith("_") or attr == "__init__") \
                        and func.__qualname__.startswith(obj.__qualname__):
                    yield f"{name}.{attr}", func


def _missing(func) -> list[str]:
    sig = inspect.signature(func)
    missing = [p for p, v in sig.parameters.items()
               if p not in ("self", "cls") and v.annotation is inspect.Parameter.empty]
    if sig.return_annotation is inspect.Signature.empty:
        missing.append("return")
    return missing


def test_public_api_has_type_hints():
    """Every public function and method of runtime/ and derive/ annotates its arguments and result."""
    gaps = []
    for name in _modules():
        module = importlib.import_module(name)
        for qual, func in _public_callables(module):
            if missing := _missing(func):
                gaps.append(f"{name}.{qual}: {', '.join(missing)}")
    assert not gaps, "missing annotations:\n" + "\n".join(gaps)
