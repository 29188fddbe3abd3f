"""The canonical form every derivation method is brought to, and shared load handling.

Each method returns an :class:`Equations`: a square linear system ``matrix @ z = rhs`` in the
unknowns ``z = [qdd, lam, extra...]`` (``extra`` are method-specific unknowns such as joint
reactions in Newton-Euler), plus, for Lagrange, the named pieces of the form
``M qdd + Mdot qd - G - Q = A^T lam`` with ``Q = D u + Q0``. ``lam`` is the reaction force of
each no-slip constraint along its declared direction (see ``NoSlip``). Everything is CasADi SX
in the symbols of :class:`spatial.Signals`; systems are kept unsolved and solved numerically
(cross-check) or late in SX (emission).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np
import sympy as sp

from .model import Force, Model, ModelError, T, Torque

if TYPE_CHECKING:
    from .spatial import Signals

MODES = ("torque", "motor")


@dataclass
class Equations:
    """Canonical, unsolved equations of one method for one input mode.

    ``sx`` holds SX in the signals' ``q``, ``qd``, ``qdd``, ``u[mode]`` and ``p``: ``matrix`` and
    ``rhs`` for every method; Lagrange adds ``M``, ``M_eff``, ``G``, ``Mdot_qd``, ``Q0``, ``D``,
    ``A``, ``Adot_qd``, ``T``, ``V`` (and ``f``, the holonomic residuals); Kane adds the explicit
    accelerations of its reduced form, on demand (:meth:`explicit_qdd`), when no load depends on the
    accelerations.
    """

    method: str
    mode: str
    n: int
    m: int
    inputs: list  # the SymPy input symbols of the mode, in order
    sx: dict
    # Kane: its reduced form's explicit accelerations, built on demand (None when a load depends on qdd)
    explicit: Callable[[], ca.SX | None] | None = field(default=None, repr=False, compare=False)

    def explicit_qdd(self) -> ca.SX | None:
        """The method's explicit accelerations, when it has a cheap explicit form (Kane's reduced one)."""
        return self.explicit() if self.explicit is not None else None


@dataclass
class Symbols:
    """Plain symbols standing for q(t), q'(t), q''(t) in expressions sent to numerics."""

    q: list
    qd: list
    qdd: list

    @classmethod
    def of(cls, model: Model) -> Symbols:
        n = len(model.q)
        names = [str(qi.func) for qi in model.q]
        return cls([sp.Symbol(f"{nm}", real=True) for nm in names],
                   [sp.Symbol(f"{nm}_d", real=True) for nm in names],
                   [sp.Symbol(f"{nm}_dd", real=True) for nm in names][:n])

    def plain(self, model: Model, expr: sp.Basic | sp.MatrixBase | float) -> sp.Basic | sp.MatrixBase:
        """Replace q'', q', q (in that order) by plain symbols."""
        subs = {model.q[i].diff(T, 2): self.qdd[i] for i in range(len(model.q))}
        expr = sp.sympify(expr).subs(subs)
        expr = expr.subs({model.q[i].diff(T): self.qd[i] for i in range(len(model.q))})
        return expr.subs({model.q[i]: self.q[i] for i in range(len(model.q))})


def mode_inputs(model: Model, mode: str) -> list:
    """The input vector of a mode: model inputs, with motor-driven ones replaced by voltages."""
    if mode == "torque":
        return list(model.inputs)
    driven = {mt.drives: mt.voltage for mt in model.motors if mt.dynamic}
    return [driven.get(u, u) for u in model.inputs]


def motor_substitution(model: Model, mode: str) -> dict:
    """In motor mode, each driven input becomes the motor's wheel torque (with reflected inertia)."""
    if mode == "torque":
        return {}
    subs = {}
    for mt in model.motors:
        if mt.dynamic:
            subs[mt.drives] = mt.wheel_torque(mt.voltage, mt.rate, mt.rate.diff(T)) / mt.torque_per_input
    return subs


def has_mode(model: Model, mode: str) -> bool:
    return mode == "torque" or any(mt.dynamic for mt in model.motors)


def mode_loads(model: Model, mode: str) -> list:
    """Loads with the mode's input substitution applied: (kind, point_or_None, vector, body)."""
    subs = motor_substitution(model, mode)
    out = []
    for ld in model.loads:
        vec = ld.vector.subs(subs) if subs else ld.vector
        if isinstance(ld, Force):
            out.append(("force", ld.point, vec, ld.body))
        elif isinstance(ld, Torque):
            out.append(("torque", None, vec, ld.body))
    return out


def sample_states(model: Model, rng: np.random.Generator, count: int, signals: Signals) -> list[dict]:
    """Random states on the constraint manifold and random parameter sets.

    The first samples use the defaults and the model's ``crosscheck_parameters`` sets exactly;
    the others scale every non-zero parameter by U(0.6, 1.4) and set zero ones to U(-0.5, 0.5);
    coordinates are U(-s, s) (``s = model.crosscheck_spread``), dependent coordinates solved from
    the holonomic constraints by Newton's method (a draw without a solution is drawn again),
    independent speeds N(0, 1), dependent speeds solved from A qd = 0.
    """
    A_fn, hol = _constraint_numerics(model, signals)
    ind, dep = model.speed_indices()
    names = [p.name for p in model.parameters]
    exact = [{}] + list(model.crosscheck_parameters)  # the defaults and the declared sets, unperturbed
    spread = model.crosscheck_spread
    samples = []
    for k in range(count):
        base = dict(model.defaults)
        if k < len(exact):
            base.update({model.parameters[names.index(n)].symbol: v for n, v in exact[k].items()})
            pvals = base
        else:
            # scale non-zero parameters; zero defaults (angles, offsets) get an additive perturbation
            pvals = {s: v * rng.uniform(0.6, 1.4) if v != 0 else rng.uniform(-0.5, 0.5) for s, v in base.items()}
        pv = [pvals[s] for s in model.param_symbols]
        q = rng.uniform(-spread, spread, model.nv)  # tangent coordinates (the chart at the identity)
        if hol is not None:
            for _ in range(50):
                solved = hol(q, pv)
                if solved is not None:
                    q = solved
                    break
                q = rng.uniform(-spread, spread, model.nv)
            else:
                raise ModelError(f"model {model.name!r}: no configuration satisfying the holonomic constraints was "
                                 "found in 50 random draws; is crosscheck_spread too large?")
        qd = np.zeros(model.nv)
        qd[ind] = rng.normal(size=len(ind))
        if dep:
            Am = np.asarray(A_fn(q, pv), dtype=float)
            if np.linalg.cond(Am[:, dep]) > 1e12:
                names = [model.speed_names[i] for i in dep]
                raise ModelError(f"model {model.name!r}: the constraints do not determine the dependent speeds "
                                 f"{names} (their block of A(q) is singular); choose other independent speeds")
            qd[dep] = np.linalg.solve(Am[:, dep], -Am[:, ind] @ qd[ind])
        samples.append({"q": q, "qd": qd, "p": pvals})
    return samples


def _constraint_numerics(model: Model, signals):
    """A(q, p) as a callable, and a Newton solver for the dependent coordinates (or None)."""
    fA = signals.function("A", [signals.q, signals.p], [signals.A])
    if not model.holonomic_constraints:
        return (lambda q, p: fA(q, p).full()), None
    dep = [model.speed_index(c) for c in model.dependent_coordinates]
    f = signals.holonomic
    fJ = signals.function("f", [signals.q, signals.p], [f, ca.jacobian(f, signals.q)[:, dep]])
    guess = nominal_guess(model)

    def solve(q, p):
        q = np.array(q, dtype=float)
        for k, g in zip(dep, guess):
            if g is not None:
                q[k] = g(p)
        for _ in range(40):
            r, J = (np.asarray(v, dtype=float) for v in fJ(q, p))
            if np.max(np.abs(r)) < 1e-14:
                return q
            try:
                q[dep] -= np.linalg.solve(J, r.ravel())
            except np.linalg.LinAlgError:
                return None
            if not np.all(np.isfinite(q)):
                return None
        r = np.asarray(fJ(q, p)[0], dtype=float)
        return q if np.max(np.abs(r)) < 1e-12 else None

    return (lambda q, p: fA(q, p).full()), solve


def nominal_guess(model: Model) -> list:
    """Starting values p -> q_dep for the dependent coordinates: the nominal at t = 0 where the model
    declares one, else None (Newton starts from the random draw)."""
    out = []
    lin = model.linearization
    for c in model.dependent_coordinates:
        if lin is not None and c in lin.nominal:
            expr = sp.sympify(lin.nominal[c]).subs(T, 0)
            out.append(sp.lambdify([model.param_symbols], expr, "math"))
        else:
            out.append(None)
    return out


def system_function(eqs: Equations, signals: Signals) -> Callable[..., tuple[np.ndarray, ...]]:
    """(q, qd, u, p) -> (K, r) as numpy arrays."""
    f = signals.function("system", [signals.q, signals.qd, signals.u[eqs.mode], signals.p],
                             [eqs.sx["matrix"], eqs.sx["rhs"]])
    return lambda q, qd, u, p: tuple(np.asarray(v.full(), dtype=float) for v in f(q, qd, u, p))


def solve_numeric(model: Model, eqs: Equations, samples: list[dict], u_values: list[np.ndarray],
                  signals: Signals) -> list[np.ndarray]:
    """Solve ``matrix z = rhs`` at each sample; returns z per sample (qdd first, then lam)."""
    f = system_function(eqs, signals)
    out = []
    for s, u in zip(samples, u_values):
        K, r = f(s["q"], s["qd"], u, [s["p"][p] for p in model.param_symbols])
        out.append(np.linalg.solve(K, r.ravel()))
    return out


def solve_kkt(K: ca.SX, r: ca.SX, n: int, m: int) -> ca.SX:
    """Solve ``[[M, -A^T], [A, 0]] [qdd; lam] = [b; c]`` through the Schur complement.

    Eliminating qdd = M^-1 (b + A^T lam) first keeps the symbolic solves on the SPD mass
    matrix; a symbolic QR of the whole indefinite KKT matrix loses three digits (measured
    1.7e-11 against 2e-14 relative for Leonard) and costs more instructions.
    """
    if m == 0:
        return ca.solve(K, r)
    M, At, A = K[:n, :n], -K[:n, n:], K[n:, :n]
    b, c = r[:n], r[n:]
    Mi_At, Mi_b = ca.solve(M, At), ca.solve(M, b)
    lam = ca.solve(A @ Mi_At, c - A @ Mi_b)
    return ca.vertcat(Mi_b + Mi_At @ lam, lam)


__all__ = ["Equations", "Symbols", "MODES", "mode_inputs", "mode_loads", "motor_substitution", "has_mode",
           "sample_states", "solve_numeric", "system_function", "solve_kkt"]
