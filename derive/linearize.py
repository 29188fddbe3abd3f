"""Linearization about a declared nominal trajectory by algorithmic differentiation, parameters kept symbolic.

The state is the independent coordinates and the independent speeds; dependent coordinates follow
the holonomic constraints to first order, dependent speeds the velocity constraints,
``qd = S(q) nu`` with ``S = [I; -A_d^-1 A_i]``. The accelerations are defined implicitly by the
unsolved system ``K(q) z = r(q, qd, u)`` (``z = [qdd, lam, ...]``), solved in SX and
differentiated exactly (``jacobian``) at the nominal point. ``F``, ``G``, the output matrices and
the nominal inputs are SX functions of the parameters. Nominal inputs are solved from steady motion
(zero independent accelerations, which are affine in the inputs) unless the model gives them;
time-varying nominals are evaluated at t = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np
import sympy as sp

from .equations import Equations, Symbols, solve_kkt
from .model import Model, ModelError, T
from .sym2casadi import SympyToCasADi

if TYPE_CHECKING:
    from .spatial import Signals


@dataclass
class LinearModel:
    """``Xdot = F X + G u`` (deviations) and output matrices, SX in the parameters."""

    F: ca.SX
    G: ca.SX
    outputs: dict  # name -> H matrix (SX)
    nominal_inputs: ca.SX  # u0(p): the inputs that hold the nominal motion steady
    states: list
    second_order: dict | None = None  # name, M, C1, K0, K2 (SX in the parameters)


def _check_nominal(model: Model, lin) -> None:
    """Every coordinate and speed has a nominal value, and the nominal speeds are the rates of the coordinates."""
    missing = [v for v in list(model.q) + model.qd if v not in lin.nominal]
    if missing:
        raise ModelError(f"model {model.name!r}: the nominal trajectory gives no value for {missing}")
    for qi in model.q:
        if sp.simplify(sp.sympify(lin.nominal[qi]).diff(T) - lin.nominal[qi.diff(T)]) != 0:
            raise ModelError(f"model {model.name!r}: nominal {qi.diff(T)} = {lin.nominal[qi.diff(T)]} is not the rate "
                             f"of nominal {qi} = {lin.nominal[qi]}")


def linearize(model: Model, eqs: Equations, sig: Signals) -> LinearModel:
    """Linearize the equations ``eqs`` about ``model.linearization`` by algorithmic differentiation.

    States are independent coordinates and independent speeds (dependent coordinates follow the
    holonomic constraints to first order, dependent speeds the velocity constraints); the
    declared states may be a subset when the others do not enter their rates (checked).
    ``F``, ``G`` and the output matrices are SX functions of the parameters.
    """
    from .spatial import projection

    lin = model.linearization
    if lin is None:
        raise ModelError(f"model {model.name!r} declares no nominal trajectory to linearize about")
    if model.groups:
        raise ModelError(f"model {model.name!r}: a declared linearization takes plain coordinates as states, but "
                         f"joints {[g.joint for g in model.groups]} have quaternion (or cos, sin) coordinates; "
                         "linearize such a model in the tangent space at run time instead")
    _check_nominal(model, lin)
    sym = Symbols.of(model)
    n, m = len(model.q), model.n_constraints
    ind, _ = model.speed_indices()
    qdep = [model.speed_index(c) for c in model.dependent_coordinates]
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
    u0 = _nominal_inputs(model, lin, eqs, sig, q0, qd0)
    K = ca.substitute(eqs.sx["matrix"], ca.vertcat(sig.q, sig.qd), ca.vertcat(q, qd))
    r = ca.substitute(eqs.sx["rhs"], ca.vertcat(sig.q, sig.qd, sig.u[eqs.mode]), ca.vertcat(q, qd, u0 + du))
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
    out = LinearModel(Fs, Gs, outputs, u0, declared)
    if lin.second_order is not None:
        out.second_order = second_order_split(model, Fs, Gs, sig, lin.second_order)
    return out


def _nominal_inputs(model: Model, lin, eqs: Equations, sig: Signals, q0: ca.SX, qd0: ca.SX) -> ca.SX:
    """The inputs u0(p) that hold the nominal motion steady (independent accelerations zero).

    Declared ones are taken as given; otherwise, since the independent accelerations are affine in
    the inputs, ``acc = B(p) u + c(p)`` at the nominal point, u0 solves ``B u0 = -c`` (B square, or
    with more rows than inputs and full column rank: the normal equations, exact when the
    conditions are consistent). Either way the accelerations at u0 are checked to vanish at the
    default parameters.
    """
    ind, _ = model.speed_indices()
    n, m = len(model.q), model.n_constraints
    u = sig.u[eqs.mode]
    z = solve_kkt(eqs.sx["matrix"], eqs.sx["rhs"], n, m)
    acc = ca.substitute(z[ind], ca.vertcat(sig.q, sig.qd), ca.vertcat(q0, qd0))
    pv = [model.defaults[s] for s in model.param_symbols]
    declared = lin.nominal_inputs is not None or not eqs.inputs
    if declared:
        values = [sp.sympify((lin.nominal_inputs or {}).get(ui, 0)) for ui in eqs.inputs]
        u0 = SympyToCasADi({s: sig.base[s] for s in model.param_symbols}).matrices(
            [sp.Matrix(values) if values else sp.zeros(0, 1)])[0]
    else:
        B = ca.jacobian(acc, u)
        if ca.depends_on(B, u):
            raise ModelError(f"model {model.name!r}: the independent accelerations are not affine in the inputs "
                             f"{eqs.inputs}; give nominal_inputs")
        if B.shape[0] < B.shape[1]:
            raise ModelError(f"model {model.name!r}: steady motion gives {B.shape[0]} conditions (independent "
                             f"accelerations zero) for {B.shape[1]} inputs {eqs.inputs}, so it does not determine the "
                             "nominal inputs; give nominal_inputs")
        Bv = np.asarray(ca.Function("B", [sig.p], [B])(pv))
        if np.linalg.cond(Bv) > 1e12:
            raise ModelError(f"model {model.name!r}: steady motion does not determine the nominal inputs (the inputs "
                             f"{eqs.inputs} do not act independently on the independent accelerations at the "
                             "defaults); give nominal_inputs")
        c = ca.substitute(acc, u, ca.DM.zeros(u.shape))
        if c.is_zero():
            u0 = ca.SX.zeros(u.shape)
        elif B.shape[0] == B.shape[1]:
            u0 = ca.solve(B, -c)
        else:  # more conditions than inputs: the unique solution when they are consistent (checked below)
            u0 = ca.solve(B.T @ B, -B.T @ c)
    f = ca.Function("acc", [sig.p], [ca.substitute(acc, u, u0), qd0, u0])
    accv, qdv, u0v = (np.asarray(v, dtype=float).ravel() for v in f(pv))
    scale = max(1.0, float(np.max(np.abs(qdv), initial=0.0)))
    if np.max(np.abs(accv), initial=0.0) > 1e-9 * scale:
        given = f"inputs {u0v.tolist()}" if declared else f"the best inputs {u0v.tolist()} (no input holds it)"
        raise ModelError(f"model {model.name!r}: the nominal motion is not steady with {given}: independent "
                         f"accelerations {accv.tolist()} at the defaults")
    return u0


def _check_holonomic_nominal(model: Model, lin, sig) -> None:
    """The nominal configuration must satisfy every holonomic constraint (at t = 0 and t = 1)."""
    if not model.holonomic_constraints:
        return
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
