"""Lagrange's equations with multipliers for the no-slip constraints (sympy LagrangesMethod).

Besides the unsolved KKT system it keeps the named pieces of the Lagrangian form
``M qdd + Mdot qd - G - Q = A^T lam`` (eqs. 2.34-2.35 in the HOMER thesis), which is what
the emitter turns into CasADi functions.
"""

from __future__ import annotations

import sympy as sp
from sympy.physics.mechanics import LagrangesMethod

from ..equations import Equations, Symbols, linear_split, mode_inputs, mode_loads, set_velocities
from ..model import Model, ModelError, T


def kinetic_energy(model: Model) -> sp.Expr:
    """Total kinetic energy of the bodies (massless wheels carry none)."""
    set_velocities(model)
    return sum(b.rigid_body().kinetic_energy(model.frame) for b in model.bodies)


def derive(model: Model, mode: str) -> Equations:
    """Lagrange equations of ``model`` in input ``mode`` ('torque' or 'motor')."""
    set_velocities(model)
    frame = model.frame
    forcelist = []
    for kind, point, vec, body in mode_loads(model, mode):
        forcelist.append((point, vec) if kind == "force" else (model.body_named(body).frame, vec))
    A = model.constraint_rows()
    coneqs = list(A * sp.Matrix(model.qd)) if A.rows else None
    lm = LagrangesMethod(sp.Matrix([kinetic_energy(model)]), model.q, forcelist=forcelist or None,
                         nonhol_coneqs=coneqs, frame=frame)
    eom = lm.form_lagranges_equations()
    # SymPy writes the constraint term as +A^T lam_s; our lam is the reaction, -lam_s.
    lam = [sp.Symbol(f"lam{i + 1}", real=True) for i in range(A.rows)]
    if A.rows:
        eom = eom.subs({ls: -l for ls, l in zip(lm.lam_vec, lam)})
    sym = Symbols.of(model)
    eom = sym.plain(model, eom)
    constraint_acc = sym.plain(model, (A * sp.Matrix(model.qd)).diff(T)) if A.rows else sp.zeros(0, 1)
    rows = sp.Matrix.vstack(eom, constraint_acc)
    matrix, rhs = linear_split(rows, sym.qdd + lam)
    inputs = mode_inputs(model, mode)
    return Equations("lagrange", mode, len(model.q), A.rows, matrix, rhs, inputs,
                     pieces=_pieces(model, sym, eom, lam, inputs, A))


def _pieces(model: Model, sym: Symbols, eom: sp.Matrix, lam: list, inputs: list, A: sp.Matrix) -> dict:
    """Named pieces of the Lagrangian form, all in plain symbols."""
    Tk = sym.plain(model, kinetic_energy(model))
    qd = sp.Matrix(sym.qd)
    M = sp.hessian(Tk, sym.qd)
    G = sp.Matrix([Tk]).jacobian(sym.q).T
    # d/dt of M, applied to qd: sum_k dM/dq_k qd_k
    Mdot = sum((M.diff(qk) * qdk for qk, qdk in zip(sym.q, sym.qd)), sp.zeros(*M.shape))
    Mdot_qd = Mdot * qd
    # eom = M_eff qdd + Mdot qd - G - Q(qd, qdd, u) + A^T lam: the generalized force is what remains.
    M_eff = eom.jacobian(sym.qdd)
    residual = eom.subs({a: 0 for a in sym.qdd + lam})
    Q = -(residual - Mdot_qd + G)
    D = Q.jacobian(inputs) if inputs else sp.zeros(len(sym.q), 0)
    if D.free_symbols & set(inputs):
        raise ModelError(f"model {model.name!r}: the generalized forces are not affine in the inputs {inputs}; "
                         "the input matrix D(q) would depend on u")
    Q0 = sp.expand(Q.subs({u: 0 for u in inputs}))  # often identically zero; expand shows it
    A_plain = sym.plain(model, A)
    Adot = sum((A_plain.diff(qk) * qdk for qk, qdk in zip(sym.q, sym.qd)), sp.zeros(*A_plain.shape))
    return {"T": Tk, "M": M, "M_eff": M_eff, "G": G, "Mdot_qd": Mdot_qd, "Q0": Q0, "D": D,
            "A": A_plain, "Adot_qd": Adot * qd}
