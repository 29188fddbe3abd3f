"""Studies: reproductions of published results on the generated models, found by registration.

A study is a package ``runtime/studies/<name>/`` whose ``__init__`` calls :func:`register`
with its ``run_report`` (and optionally a short ``demo``). The CLI and ``make demo`` find
every registered study through :func:`available`; adding a study changes no other file.
A study declares the extra options its ``run_report`` takes (:class:`Option`); the CLI offers
them as ``--name`` and passes the ones given as keywords (:data:`PARALLEL_OPTIONS`: run count
and where the chunks run, :mod:`runtime.parallel`).
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol


class RunReport(Protocol):
    """A study's ``run_report(out, quick=False, only=None)``.

    The options a study declares (:class:`Option`) are further keyword parameters of its own;
    the CLI passes only those, so the protocol requires none.
    """

    def __call__(self, out: Path, quick: bool = False, only: str | None = None) -> object: ...


@dataclass(frozen=True)
class Option:
    """An option of a study's ``run_report``, offered by the CLI as ``--<name>``.

    Attributes
    ----------
    name : str
        Keyword of ``run_report`` (dashes on the command line, underscores here).
    help : str
    type : callable
        Converts the command-line text (ignored for flags).
    flag : bool
        A switch (``--resume``) rather than an option with a value.
    metavar : str, optional
    """

    name: str
    help: str
    type: Callable[[str], Any] = str
    flag: bool = False
    metavar: str | None = None


class OptionError(ValueError):
    """A study option has a value the study cannot use (the CLI shows it as a usage error)."""


def positive_int(text: str) -> int:
    """An integer >= 1 from the command line (an ``argparse`` type: bad text is a usage error)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


PARALLEL_OPTIONS = (
    Option("runs", "total Monte Carlo runs over the study's table (split evenly over its cells)", positive_int,
           metavar="N"),
    Option("workers", "run the chunks on a Dask LocalCluster of N worker processes "
           "(pip install 'eomc[dask]')", positive_int, metavar="N"),
    Option("scheduler", "run the chunks on the running Dask scheduler at ADDRESS (tcp://host:8786)",
           metavar="ADDRESS"),
    Option("resume", "continue from the finished chunks an interrupted run left in the output folder",
           flag=True),
)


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
        ``run_report(out, quick=False, only=None, **options)`` writes ``report.md``,
        ``report.json`` and figures (``options``: the keywords of :attr:`options`).
    parts : tuple of str
        Values accepted by ``--only``.
    options : tuple of Option
        Further keywords ``run_report`` accepts (e.g. :data:`PARALLEL_OPTIONS`).
    demo : callable, optional
        A short run for ``make demo`` (no arguments).
    order : int
        Position in ``make demo`` (smaller first).
    """

    name: str
    title: str
    run_report: RunReport
    parts: tuple[str, ...] = ()
    options: tuple[Option, ...] = ()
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
