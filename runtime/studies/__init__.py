"""Studies: reproductions of published results on the generated models, found by registration.

A study is a package ``runtime/studies/<name>/`` whose ``__init__`` calls :func:`register`
with its ``run_report`` (and optionally a short ``demo``). The CLI and ``make demo`` find
every registered study through :func:`available`; adding a study changes no other file.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol


class RunReport(Protocol):
    def __call__(self, out: Path, quick: bool = False, only: str | None = None) -> object: ...


@dataclass(frozen=True)
class Study:
    """One registered study.

    Attributes
    ----------
    name : str
        CLI name (``python -m runtime report NAME``).
    title : str
        One line for ``--help``.
    run_report : callable
        ``run_report(out, quick=False, only=None)`` writes ``report.md``, ``report.json`` and figures.
    parts : tuple of str
        Values accepted by ``--only``.
    demo : callable, optional
        A short run for ``make demo`` (no arguments).
    order : int
        Position in ``make demo`` (smaller first).
    """

    name: str
    title: str
    run_report: RunReport
    parts: tuple[str, ...] = ()
    demo: Callable[[], None] | None = None
    order: int = 100


_REGISTRY: dict[str, Study] = {}


def register(study: Study) -> Study:
    """Add ``study`` to the registry (called by the study package's ``__init__``)."""
    if study.name in _REGISTRY and _REGISTRY[study.name] is not study:
        raise ValueError(f"a study named {study.name!r} is already registered")
    _REGISTRY[study.name] = study
    return study


def available() -> dict[str, Study]:
    """Every study package under ``runtime/studies/``, imported and registered, by name."""
    for info in pkgutil.iter_modules(__path__):
        if info.ispkg:
            importlib.import_module(f"{__name__}.{info.name}")
    return dict(sorted(_REGISTRY.items(), key=lambda kv: (kv[1].order, kv[0])))
