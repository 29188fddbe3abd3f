"""Symbolic linearization about a declared nominal trajectory, parameters kept symbolic.

The state is the coordinates and the independent speeds; dependent speeds follow from the
constraints, ``qd = S(q) nu`` with ``S = [I; -A_d^-1 A_i]``. The accelerations are defined
implicitly by the unsolved system ``K(q) z = r(q, qd, u)`` (``z = [qdd, lam, ...]``), so the
Jacobian at the nominal point comes from the implicit function theorem,
``dz/dX = K0^-1 (dr/dX - d(K z0)/dX)``, without ever solving the system symbolically away
from the nominal point. Nominal inputs are solved from steady motion (zero independent
accelerations) unless the model gives them; time-varying nominals are evaluated at t = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from .equations import Equations, Symbols
from .model import T, Model, ModelError


@dataclass
class LinearModel:
    """``Xdot = F X + G u`` (deviations) and output matrices, symbolic in the parameters."""

    F: sp.Matrix
    G: sp.Matrix
    outputs: dict  # name -> H matrix
    nominal_inputs: list
    states: list


def dependent_speed_map(model: Model, sym: Symbols) -> dict:
    """Dependent speeds as functions of q and the independent speeds (plain symbols)."""
    if not model.constraints:
        return {}
    A = sym.plain(model, model.constraint_rows())
    ind, dep = model.speed_indices()
    nu = sp.Matrix([sym.qd[i] for i in ind])
    qd_dep = -A[:, dep].LUsolve(A[:, ind] * nu)
    return {sym.qd[i]: sp.simplify(e) for i, e in zip(dep, qd_dep)}


def linearize(model: Model, eqs: Equations) -> LinearModel:
    """Linearize ``eqs`` about ``model.linearization``."""
    lin = model.linearization
    if lin is None:
        raise ModelError(f"model {model.name!r} declares no nominal trajectory to linearize about")
    sym = Symbols.of(model)
    states = [sym.plain(model, s) for s in lin.states]
    ind, _ = model.speed_indices()
    expected = set(sym.q) | {sym.qd[i] for i in ind}
    if set(states) != expected or len(states) != len(expected):
        raise ModelError(f"model {model.name!r}: linearization states must be the coordinates and the independent "
                         f"speeds, got {states}")
    dep_map = dependent_speed_map(model, sym)
    _check_nominal(model, lin)
    nominal = {sym.plain(model, k): sp.sympify(sym.plain(model, v)).subs(T, 0) for k, v in lin.nominal.items()}
    u = list(eqs.inputs)
    K = eqs.matrix.subs(dep_map)
    r = eqs.rhs.subs(dep_map)
    u0 = _nominal_inputs(model, lin, eqs, K, r, nominal, ind)
    at = dict(nominal)
    at.update(zip(u, u0))
    K0 = sp.simplify(K.subs(at))
    z0 = sp.simplify(K0.LUsolve(r.subs(at)))
    dz = K0.LUsolve((r.jacobian(states) - (K * z0).jacobian(states)).subs(at))
    dz_du = K0.LUsolve(r.jacobian(u).subs(at)) if u else sp.zeros(K0.rows, 0)
    qd_full = sp.Matrix([dep_map.get(v, v) for v in sym.qd])
    rows_F, rows_G = [], []
    for s in states:
        if s in sym.q:  # coordinate: its rate
            e = qd_full[sym.q.index(s)]
            rows_F.append(sp.Matrix([e]).jacobian(states).subs(at))
            rows_G.append(sp.zeros(1, len(u)))
        else:  # independent speed: its acceleration
            i = sym.qd.index(s)
            rows_F.append(dz[i, :])
            rows_G.append(dz_du[i, :])
    F = sp.simplify(sp.Matrix.vstack(*rows_F))
    G = sp.simplify(sp.Matrix.vstack(*rows_G))
    outputs = {}
    for name, members in lin.outputs.items():
        exprs = sp.Matrix([sym.plain(model, model.outputs[k]) for k in members]).subs(dep_map)
        outputs[name] = sp.simplify(exprs.jacobian(states).subs(at))
    return LinearModel(F, G, outputs, [sp.simplify(v) for v in u0], states)


def _check_nominal(model: Model, lin) -> None:
    """Every coordinate and speed has a nominal value, and the nominal speeds are the rates of the coordinates."""
    missing = [v for v in list(model.q) + model.qd if v not in lin.nominal]
    if missing:
        raise ModelError(f"model {model.name!r}: the nominal trajectory gives no value for {missing}")
    for qi in model.q:
        if sp.simplify(sp.sympify(lin.nominal[qi]).diff(T) - lin.nominal[qi.diff(T)]) != 0:
            raise ModelError(f"model {model.name!r}: nominal {qi.diff(T)} = {lin.nominal[qi.diff(T)]} is not the rate "
                             f"of nominal {qi} = {lin.nominal[qi]}")


def _nominal_inputs(model: Model, lin, eqs: Equations, K, r, nominal: dict, ind: list) -> list:
    """Inputs that keep the nominal motion steady (independent accelerations zero)."""
    u = list(eqs.inputs)
    K0 = K.subs(nominal)
    z = K0.LUsolve(r.subs(nominal))
    acc = sp.Matrix([z[i] for i in ind])
    if lin.nominal_inputs is not None or not u:
        u0 = [sp.sympify((lin.nominal_inputs or {}).get(ui, 0)) for ui in u]
        left = sp.simplify(acc.subs(dict(zip(u, u0))))
        if left != sp.zeros(*left.shape):
            raise ModelError(f"model {model.name!r}: the nominal motion is not steady with inputs {u0}: independent "
                             f"accelerations {list(left)}")
        return u0
    sol = sp.solve(list(acc), u, dict=True)
    if not sol:
        raise ModelError(f"model {model.name!r}: no input keeps the nominal trajectory steady; give nominal_inputs")
    return [sp.simplify(sol[0].get(ui, 0)) for ui in u]
