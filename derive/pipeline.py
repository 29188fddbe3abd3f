"""Derive a model by the three methods, cross-check, linearize: everything emission needs."""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import spatial, tree
from .crosscheck import PairResult, crosscheck, crosscheck_tree
from .equations import MODES, Equations, has_mode
from .linearize import LinearModel, linearize
from .model import Model, ModelError

MODELS_DIR = Path(__file__).parent / "models"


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


def load_model(name: str) -> Model:
    """Import ``derive/models/<name>.py`` and build its description (:func:`derive` validates it)."""
    if name not in available_models():
        raise ModelError(f"no model {name!r} in {MODELS_DIR} (have: {', '.join(available_models())})")
    module = importlib.import_module(f"derive.models.{name}")
    return module.build()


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


__all__ = ["Derivation", "derive", "load_model", "available_models", "LinearModel"]
