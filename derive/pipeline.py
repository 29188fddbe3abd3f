"""Derive a model by the three methods, cross-check, linearize: everything emission needs."""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import inspect
import json
import os
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from . import spatial, tree
from .crosscheck import PairResult, crosscheck, crosscheck_tree
from .equations import MODES, Equations, has_mode
from .linearize import LinearModel, linearize
from .model import Model, ModelError

MODELS_DIR = Path(__file__).resolve().parent / "models"


@dataclass
class Derivation:
    model: Model
    equations: dict  # (method, mode) -> Equations
    residuals: list[PairResult]
    linear: dict = field(default_factory=dict)  # mode -> LinearModel
    skipped: dict = field(default_factory=dict)  # method -> why it does not apply
    signals: Any = None  # spatial.Signals: the equations are SX in these
    trees: dict = field(default_factory=dict)  # mode -> tree.Tree where the bodies form a kinematic tree
    tree_skipped: dict = field(default_factory=dict)  # mode -> why the recursive algorithms do not apply
    timings: dict = field(default_factory=dict)  # stage -> seconds (never written into the manifest)

    def lagrange(self, mode: str) -> Equations:
        return self.equations[("lagrange", mode)]


def available_models() -> list[str]:
    return sorted(p.stem for p in MODELS_DIR.glob("*.py") if not p.stem.startswith("_"))


def load_model(name: str | Path, options: Mapping[str, Any] | None = None) -> Model:
    """Build the description of a shipped model (``derive/models/<name>.py``) or of a model file.

    Parameters
    ----------
    name : str or Path
        A shipped model's name, or the path of a model file (``.py``) anywhere: its ``build()``
        returns the :class:`~derive.model.Model`. The file may import modules from its own
        folder (they are imported afresh, and hashed into the manifest with it).
    options : mapping, optional
        Keyword options of ``build()`` (its parameters with defaults); the ones left out take
        their defaults, and all of them are recorded in the model (``model.options``).

    Raises
    ------
    ModelError
        No such model or file, or an option ``build()`` does not accept (the message lists the
        ones it does).
    """
    path = model_file(name)
    if path is None and _is_path(name):
        raise ModelError(f"no model file {name}")
    if path is None:
        raise ModelError(f"no model {str(name)!r} in {MODELS_DIR} (have: {', '.join(available_models())})")
    options = dict(options or {})
    folder = path.parent
    _forget_modules_in(folder)  # the helpers of the model's folder are read afresh (and hashed below)
    before = set(sys.modules)
    with _importable(folder):
        module = importlib.import_module(f"derive.models.{path.stem}") if folder == MODELS_DIR else _exec_file(path)
        build, kwargs = _build_options(module, path, options)
        md = build(**kwargs)
    if not isinstance(md, Model):
        raise ModelError(f"{path}: build() returned {type(md).__name__}, not a derive.model.Model")
    md.source_file = path
    md.options = kwargs
    md.source_files = {path.name: path, **_imported_from(folder, set(sys.modules) - before, path)}
    return md


def model_file(name: str | Path) -> Path | None:
    """The file of a shipped model name or of a model path (``.py``, resolved); None if there is none."""
    if _is_path(name):
        path = Path(name).expanduser().resolve()
        return path if path.is_file() else None
    return MODELS_DIR / f"{name}.py" if name in available_models() else None


def _is_path(name: str | Path) -> bool:
    text = str(name)
    return isinstance(name, Path) or text.endswith(".py") or "/" in text or os.sep in text


@contextlib.contextmanager
def _importable(folder: Path) -> Iterator[None]:
    """The model file's folder first on ``sys.path`` (its helper modules import by their names)
    while the file runs and builds; the shipped models' folder is a package and needs none."""
    if folder == MODELS_DIR:
        yield
        return
    sys.path.insert(0, str(folder))
    try:
        yield
    finally:
        sys.path.remove(str(folder))


def _exec_file(path: Path) -> ModuleType:
    """Run a model file as a module of its own (not importable by name: two folders may both have chain.py)."""
    spec = importlib.util.spec_from_file_location(f"_eomc_model_{path.stem}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _build_options(module, path: Path, options: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """``module.build`` and its keyword arguments: the given options with the defaults filled in."""
    build = getattr(module, "build", None)
    if not callable(build):
        raise ModelError(f"{path}: no function build() returning the model description")
    params = inspect.signature(build).parameters
    accepted = {n: p for n, p in params.items()
                if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    listing = ", ".join(f"{n}={p.default!r}" if p.default is not p.empty else n for n, p in accepted.items())
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ModelError(f"{path}: build() has no option {', '.join(map(repr, unknown))}; "
                         f"its options: {listing or 'none'}")
    missing = [n for n, p in accepted.items() if p.default is p.empty and n not in options]
    if missing:
        raise ModelError(f"{path}: build() needs the option {', '.join(map(repr, missing))} "
                         f"(give --set {missing[0]}=VALUE); its options: {listing}")
    kwargs = {n: options[n] if n in options else p.default for n, p in accepted.items()}
    for n, v in kwargs.items():
        try:
            json.dumps(v)
        except TypeError:
            raise ModelError(f"{path}: option {n} = {v!r} is not recorded in a manifest (use numbers, strings, "
                             "booleans, None, lists, tuples or dicts of them)") from None
    return build, kwargs


def _forget_modules_in(folder: Path) -> None:
    """Drop the modules imported from ``folder`` so the next import reads their files again."""
    for key, mod in list(sys.modules.items()):
        f = getattr(mod, "__file__", None)
        if f and _is_helper(Path(f), folder):
            del sys.modules[key]


def _imported_from(folder: Path, names: set[str], model: Path) -> dict[str, Path]:
    """The model's helper modules: those of ``names`` whose files lie in ``folder`` (or below it),
    by path relative to it; eomc's own packages and the Python installation are not helpers."""
    out = {}
    for key in names:
        f = getattr(sys.modules.get(key), "__file__", None)
        if f and _is_helper(Path(f), folder) and Path(f).resolve() != model:
            path = Path(f).resolve()
            out[path.relative_to(folder).as_posix()] = path
    return dict(sorted(out.items()))


def _is_helper(path: Path, folder: Path) -> bool:
    """A Python file in ``folder`` or below it, other than the folder's package ``__init__.py``, and
    not in eomc's own packages or the Python installation (unless the model lives there)."""
    path = path.resolve()
    here = Path(__file__).resolve().parent
    outside = [Path(p).resolve() for p in {sys.prefix, sys.base_prefix, sys.exec_prefix}] + [here, here.parent / "runtime"]
    return (path.suffix == ".py" and path.is_relative_to(folder) and path != folder / "__init__.py"
            and not any(path.is_relative_to(o) and not folder.is_relative_to(o) for o in outside))


def derive(model: Model, samples: int = 24) -> Derivation:
    """Validate, then the three methods per input mode in CasADi SX, cross-checked; linear models
    where a nominal is declared."""
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    model.validate()
    timings["validation"] = time.perf_counter() - t0
    modes = [mode for mode in MODES if has_mode(model, mode)]
    equations, skipped, signals = spatial.derive_all(model, modes, timings)
    if len({meth for meth, _ in equations}) < 2:
        raise ModelError(f"model {model.name!r}: fewer than two derivation methods apply, nothing to cross-check "
                         f"({'; '.join(skipped.values())})")
    d = Derivation(model, equations, [], skipped=skipped, signals=signals, timings=timings)
    t0 = time.perf_counter()
    d.trees, d.tree_skipped = tree.build_all(model, signals, modes)
    timings["kinematic tree"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _check_mass_matrix(model, d)
    d.residuals = crosscheck(model, equations, signals, samples=samples)
    if d.trees:
        d.residuals += crosscheck_tree(model, equations, d.trees, signals, samples=samples)
    timings["cross-check"] = time.perf_counter() - t0
    if model.linearization is not None:
        t0 = time.perf_counter()
        for mode in MODES:
            if ("lagrange", mode) in equations:
                d.linear[mode] = linearize(model, equations[("lagrange", mode)], signals)
        timings["linearization"] = time.perf_counter() - t0
    return d


def _check_mass_matrix(model: Model, d: Derivation) -> None:
    """The emitted mass matrix must be the one of the equations, and regular at the defaults."""
    import numpy as np

    from .equations import sample_states

    lag = d.lagrange("torque")
    f, f_eff = _mass_functions(lag, d.signals)
    rng = np.random.default_rng(1)
    pv = [model.defaults[p] for p in model.param_symbols]
    for s in sample_states(model, rng, 3, signals=d.signals):
        Mv = np.asarray(f(s["q"], pv), dtype=float)
        if not np.allclose(np.asarray(f_eff(s["q"], s["qd"], pv), dtype=float), Mv, rtol=1e-12, atol=1e-12):
            # mass_matrix (Hessian of T) would not be the matrix of the equations of motion
            raise ModelError(f"model {model.name!r}: a load depends on the accelerations in the torque-input mode; "
                             "only dynamic motors may add inertia")
        if np.linalg.cond(Mv) > 1e12:
            raise ModelError(f"model {model.name!r}: the mass matrix is singular (condition {np.linalg.cond(Mv):.1e}) "
                             "at the default parameters; does every coordinate carry inertia?")


def _mass_functions(lag: Equations, signals: spatial.Signals):
    """M(q, p) and the equations' own matrix M_eff(q, qd, p) (at qdd = 0) as numeric callables."""
    import casadi as ca

    fm = signals.function("M", [signals.q, signals.p], [lag.sx["M"]])
    fe = signals.function("M_eff", [signals.q, signals.qd, signals.p],
                     [ca.substitute(lag.sx["M_eff"], signals.qdd, 0 * signals.qdd)])
    return (lambda q, p: fm(q, p).full()), (lambda q, qd, p: fe(q, qd, p).full())


__all__ = ["Derivation", "derive", "load_model", "model_file", "available_models", "LinearModel"]
