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
from typing import TYPE_CHECKING

import sympy as sp

from .equations import Equations, Symbols
from .model import Model, ModelError, T
from .sym2casadi import SympyToCasADi

if TYPE_CHECKING:
    import casadi as ca

    from .spatial import Signals


@dataclass
class LinearModel:
    """``Xdot = F X + G u`` (deviations) and output matrices, symbolic in the parameters."""

    F: sp.Matrix
    G: sp.Matrix
    outputs: dict  # name -> H matrix
    nominal_inputs: list
    states: list
    second_order: dict | None = None  # name, M, C1, K0, K2 (SX in the parameters)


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


# ---- the CasADi route: exact AD Jacobians of the SX equations -----------------------------
def linearize_sx(model: Model, eqs: Equations, sig: Signals) -> LinearModel:
    """Linearize SX equations about ``model.linearization`` by algorithmic differentiation.

    States are independent coordinates and independent speeds (dependent coordinates follow the
    holonomic constraints to first order, dependent speeds the velocity constraints); the
    declared states may be a subset when the others do not enter their rates (checked).
    ``F``, ``G`` and the output matrices are SX functions of the parameters.
    """
    import casadi as ca

    from .equations import solve_kkt
    from .spatial import projection

    lin = model.linearization
    if lin is None:
        raise ModelError(f"model {model.name!r} declares no nominal trajectory to linearize about")
    _check_nominal(model, lin)
    sym = Symbols.of(model)
    n, m = len(model.q), model.n_constraints
    ind, _ = model.speed_indices()
    qdep = [model.q.index(c) for c in model.dependent_coordinates]
    qind = [i for i in range(n) if i not in qdep]
    full = [sym.q[i] for i in qind] + [sym.qd[i] for i in ind]
    declared = [sym.plain(model, s) for s in lin.states]
    wrong = [s for s in declared if s not in full]
    if wrong or len(set(declared)) != len(declared):
        raise ModelError(f"model {model.name!r}: linearization states must be independent coordinates and "
                         f"independent speeds (dependent coordinates {model.dependent_coordinates} follow from the "
                         f"constraints), got {declared}")
    pconv = SympyToCasADi({s: sig.base[s] for s in model.param_symbols})
    nom = {sym.plain(model, k): sp.sympify(sym.plain(model, v)).subs(T, 0) for k, v in lin.nominal.items()}
    q0, qd0 = pconv.matrices([sp.Matrix([nom[s] for s in sym.q]), sp.Matrix([nom[s] for s in sym.qd])])
    _check_holonomic_nominal(model, lin, sig)
    delta, nu, du = ca.SX.sym("dq", len(qind)), ca.SX.sym("dnu", len(ind)), ca.SX.sym("du", len(eqs.inputs))
    E = ca.SX.zeros(n, len(qind))
    for j, i in enumerate(qind):
        E[i, j] = 1
    missing = ModelError(f"model {model.name!r}: the signals carry no constraint rows to linearize with")
    if qdep:
        if sig.holonomic is None:
            raise missing
        Jf = ca.substitute(ca.jacobian(sig.holonomic, sig.q), sig.q, q0)
        E[qdep, :] = -ca.solve(Jf[:, qdep], Jf[:, qind])  # tangent of the constraint manifold
    q = q0 + E @ delta
    if m:
        if sig.A is None:
            raise missing
        qd = projection(ca.substitute(sig.A, sig.q, q), ind, [i for i in range(n) if i not in ind]) @ (qd0[ind] + nu)
    else:
        qd = qd0 + nu
    u0 = _nominal_inputs_sx(model, lin, eqs, sig, q0, qd0)
    K = ca.substitute(eqs.casadi["matrix"], ca.vertcat(sig.q, sig.qd), ca.vertcat(q, qd))
    r = ca.substitute(eqs.casadi["rhs"], ca.vertcat(sig.q, sig.qd, sig.u[eqs.mode]), ca.vertcat(q, qd, u0 + du))
    z = solve_kkt(K, r, n, m)
    xdot = ca.vertcat(qd[qind], z[ind])
    X = ca.vertcat(delta, nu)
    at = ca.vertcat(X, du)
    zero = ca.DM.zeros(at.shape)
    F = ca.substitute(ca.jacobian(xdot, X), at, zero)
    G = ca.substitute(ca.jacobian(xdot, du), at, zero)
    pick = [full.index(s) for s in declared]
    _check_closed(model, F, G, pick, sig, full)
    Fs, Gs = F[pick, pick], G[pick, :]
    outputs = {}
    for name, members in lin.outputs.items():
        y = sig.converter(eqs.mode).matrices([sp.Matrix([sym.plain(model, model.outputs[k]) for k in members])])[0]
        y = ca.substitute(y, ca.vertcat(sig.q, sig.qd), ca.vertcat(q, qd))
        outputs[name] = ca.substitute(ca.jacobian(y, X), at, zero)[:, pick]
    out = LinearModel(Fs, Gs, outputs, _nominal_input_values(lin, eqs), declared)
    if lin.second_order is not None:
        out.second_order = second_order_split(model, Fs, Gs, sig, lin.second_order)
    return out


def _nominal_input_values(lin, eqs: Equations) -> list:
    return [sp.sympify((lin.nominal_inputs or {}).get(u, 0)) for u in eqs.inputs]


def _nominal_inputs_sx(model: Model, lin, eqs: Equations, sig, q0, qd0):
    """The declared nominal inputs, checked steady (independent accelerations zero) at the defaults."""
    import casadi as ca
    import numpy as np

    from .equations import solve_kkt

    if eqs.inputs and lin.nominal_inputs is None:
        raise ModelError(f"model {model.name!r}: give nominal_inputs for the linearization (the CasADi route does "
                         "not solve for them)")
    u0 = SympyToCasADi({s: sig.base[s] for s in model.param_symbols}).matrices(
        [sp.Matrix(_nominal_input_values(lin, eqs)) if eqs.inputs else sp.zeros(0, 1)])[0]
    ind, _ = model.speed_indices()
    n, m = len(model.q), model.n_constraints
    z = solve_kkt(eqs.casadi["matrix"], eqs.casadi["rhs"], n, m)
    f = ca.Function("acc", [sig.q, sig.qd, sig.u[eqs.mode], sig.p], [z[ind]])
    pv = [model.defaults[s] for s in model.param_symbols]
    fq = ca.Function("nom", [sig.p], [q0, qd0, u0])
    acc = np.asarray(f(*fq(pv), pv)).ravel()
    scale = max(1.0, float(np.max(np.abs(np.asarray(fq(pv)[1])))))
    if np.max(np.abs(acc), initial=0.0) > 1e-9 * scale:
        raise ModelError(f"model {model.name!r}: the nominal motion is not steady with inputs "
                         f"{_nominal_input_values(lin, eqs)}: independent accelerations {acc.tolist()} at the defaults")
    return u0


def _check_holonomic_nominal(model: Model, lin, sig) -> None:
    """The nominal configuration must satisfy every holonomic constraint (at t = 0 and t = 1)."""
    if not model.holonomic_constraints:
        return
    import casadi as ca
    import numpy as np

    f = ca.Function("f", [sig.q, sig.p], [sig.holonomic])
    pv = [model.defaults[s] for s in model.param_symbols]
    for t in (0, 1):
        q0 = [float(sp.sympify(lin.nominal[qi]).subs(T, t).subs(model.defaults)) for qi in model.q]
        res = np.asarray(f(q0, pv)).ravel()
        for h, r in zip(model.holonomic_constraints, res):
            if not abs(r) <= 1e-10:
                raise ModelError(f"model {model.name!r}: the nominal trajectory violates holonomic constraint "
                                 f"{h.name!r} (residual {r:.3e} at t = {t}, default parameters); fix the nominal "
                                 f"value of {h.dependent} so that the constraint holds")


def _check_closed(model: Model, F, G, pick: list[int], sig, full: list) -> None:
    """Leaving states out is exact only when they do not enter the kept states' rates."""
    import casadi as ca
    import numpy as np

    rest = [i for i in range(F.shape[1]) if i not in pick]
    if not rest:
        return
    f = ca.Function("F", [sig.p], [F])
    for scale in (1.0, 1.13):
        pv = [model.defaults[s] * scale for s in model.param_symbols]
        Fv = np.asarray(f(pv))
        block = Fv[np.ix_(pick, rest)]
        tol = 1e-9 * max(1.0, np.max(np.abs(Fv[np.ix_(pick, pick)])))
        if np.max(np.abs(block)) > tol:
            i, j = np.unravel_index(np.argmax(np.abs(block)), block.shape)
            raise ModelError(f"model {model.name!r}: the linearization leaves out {full[rest[j]]}, but it enters the "
                             f"rate of {full[pick[i]]} ({block[i, j]:.3e}); keep it among the states")


def second_order_split(model: Model, F: ca.SX, G: ca.SX, sig: Signals, spec: dict) -> dict:
    """``M qdd + s C1 qd + (g K0 + s^2 K2) q = u`` from ``Xdot = F X + G u`` with X = [q, qd].

    ``M = (G_lower)^-1``; the damping and stiffness blocks are differentiated with respect to the
    speed parameter ``s`` (exact, by AD); linearity in ``s`` and ``g`` is checked numerically.
    """
    import casadi as ca
    import numpy as np

    k = F.shape[0] // 2
    if F.shape[0] != 2 * k or G.shape[1] != k:
        raise ModelError(f"model {model.name!r}: a second-order split needs states [q, qd] and one input per "
                         f"coordinate, got {F.shape[0]} states and {G.shape[1]} inputs")
    s, g = sig.base[spec["speed"]], sig.base[spec["gravity"]]
    Mm = ca.inv(G[k:, :])
    Kv = -Mm @ F[k:, :k]
    Cv = -Mm @ F[k:, k:]
    C1 = ca.reshape(ca.jacobian(ca.vec(Cv), s), k, k)
    K0 = ca.substitute(Kv, s, 0) / g
    K2 = 0.5 * ca.reshape(ca.jacobian(ca.jacobian(ca.vec(Kv), s), s), k, k)
    f = ca.Function("chk", [sig.p], [Cv, Kv, C1, K0, K2])
    names = [p.name for p in model.parameters]
    pv = np.array([model.defaults[x] for x in model.param_symbols])
    for fac in (1.0, 1.7):
        pt = pv.copy()
        pt[names.index(str(spec["speed"]))] *= fac
        Cvv, Kvv, C1v, K0v, K2v = (np.asarray(v) for v in f(pt))
        sv, gv = pt[names.index(str(spec["speed"]))], pt[names.index(str(spec["gravity"]))]
        if not (np.allclose(Cvv, sv * C1v, rtol=1e-9, atol=1e-9) and
                np.allclose(Kvv, gv * K0v + sv**2 * K2v, rtol=1e-9, atol=1e-9)):
            raise ModelError(f"model {model.name!r}: the linear model is not of the form s C1 qd + (g K0 + s^2 K2) q "
                             f"in the speed {spec['speed']} and gravity {spec['gravity']}")
    return {"name": spec["name"], "M": Mm, "C1": C1, "K0": K0, "K2": K2}
