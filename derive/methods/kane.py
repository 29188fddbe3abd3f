"""Kane's method with independent and dependent speeds (sympy KanesMethod).

Speeds are ``u_i = q_i'``; the dependent ones are eliminated through the no-slip
constraints. We take Kane's generalized active and inertia forces (``fr``, ``frstar``) and
split ``fr + frstar = 0`` together with the differentiated constraints ourselves, so that
loads that depend on accelerations (reflected motor inertia) land in the mass matrix.
"""

from __future__ import annotations

import sympy as sp
from sympy.physics.mechanics import KanesMethod, dynamicsymbols

from ..equations import Equations, Symbols, linear_split, mode_inputs, mode_loads, set_velocities
from ..model import Model, T


def derive(model: Model, mode: str) -> Equations:
    """Kane's equations of ``model`` in input ``mode``; unknowns are the n accelerations."""
    set_velocities(model)
    n = len(model.q)
    u = list(dynamicsymbols(f"kane_u1:{n + 1}"))
    to_u = {model.q[i].diff(T, 2): u[i].diff(T) for i in range(n)}
    to_u.update({model.q[i].diff(T): u[i] for i in range(n)})
    kd = [model.q[i].diff(T) - u[i] for i in range(n)]
    ind, dep = model.speed_indices()
    A = model.constraint_rows()
    vel_con = list((A * sp.Matrix(u)).subs(to_u)) if A.rows else None
    loads = []
    for kind, point, vec, body in mode_loads(model, mode):
        target = point if kind == "force" else model.body_named(body).frame
        loads.append((target, vec.subs(to_u)))
    km = KanesMethod(model.frame, q_ind=model.q, u_ind=[u[i] for i in ind], kd_eqs=kd,
                     u_dependent=[u[i] for i in dep] or None, velocity_constraints=vel_con)
    fr, frstar = km.kanes_equations([b.rigid_body() for b in model.bodies], loads)
    rows = -(fr + frstar)
    if A.rows:
        rows = sp.Matrix.vstack(rows, (A * sp.Matrix(u)).subs(to_u).diff(T))
    back = {u[i].diff(T): model.q[i].diff(T, 2) for i in range(n)}
    back.update({u[i]: model.q[i].diff(T) for i in range(n)})
    sym = Symbols.of(model)
    rows = sym.plain(model, rows.subs(back))
    matrix, rhs = linear_split(rows, sym.qdd)
    return Equations("kane", mode, n, A.rows, matrix, rhs, mode_inputs(model, mode),
                     pieces={"independent": ind, "dependent": dep, "reduced_rows": n - A.rows})
