"""Newton-Euler for planar multibody systems, with the reactions as explicit unknowns.

Per body: the in-plane components of ``F = m a`` and the moment equation about the mass
centre along the inertial z axis. Unknowns: the accelerations, one reaction force per no-slip
constraint (along its direction, at its point) and two in-plane reaction components per
revolute joint (on the child, opposite on the parent). The differentiated no-slip constraints
close the system. SymPy has no Newton-Euler method, so this one is ours.
"""

from __future__ import annotations

import sympy as sp
from sympy.physics.vector import Vector

from ..equations import Equations, Symbols, linear_split, mode_inputs, mode_loads, set_velocities
from ..model import Model, ModelError, T


class NotApplicable(ModelError):
    """This method cannot derive the model (not planar, or a joint it does not know); others still can."""


def _require_planar(model: Model) -> None:
    """Every body must turn about z only and move in the xy plane, or these equations are incomplete."""
    N = model.inertial
    for b in model.bodies:
        w = b.frame.ang_vel_in(N)
        v = model.velocity(b.masscenter)
        off_plane = [sp.simplify(w.dot(N.x)), sp.simplify(w.dot(N.y)), sp.simplify(v.dot(N.z))]
        if any(e != 0 for e in off_plane):
            raise NotApplicable(f"model {model.name!r}: body {b.name!r} leaves the plane; our Newton-Euler is planar")


def derive(model: Model, mode: str) -> Equations:
    """Newton-Euler equations of a planar ``model`` in input ``mode``."""
    set_velocities(model)
    N = model.inertial
    _require_planar(model)
    lam = [sp.Symbol(f"lam{i + 1}", real=True) for i in range(len(model.constraints))]
    joint_r = [(sp.Symbol(f"{j.name}_Rx", real=True), sp.Symbol(f"{j.name}_Ry", real=True)) for j in model.joints]
    # every load as (body, point or None, vector)
    loads = [(body, point, vec) for _, point, vec, body in mode_loads(model, mode)]
    for c, l in zip(model.constraints, lam):
        loads.append((c.body, c.point, l * c.direction))
    for j, (rx, ry) in zip(model.joints, joint_r):
        reaction = rx * N.x + ry * N.y
        loads += [(j.child, j.point, reaction), (j.parent, j.point, -reaction)]  # "ground" takes no equation
    rows = []
    for b in model.bodies:
        force, moment = Vector(0), Vector(0)
        for body, point, vec in loads:
            if body != b.name:
                continue
            if point is None:
                moment += vec
            else:
                force += vec
                moment += point.pos_from(b.masscenter).cross(vec)
        acc = model.velocity(b.masscenter).dt(N)
        w = b.frame.ang_vel_in(N)
        alpha = w.dt(N)
        hdot = (b.inertia.dot(alpha) + w.cross(b.inertia.dot(w)))
        rows += [(force - b.mass * acc).dot(N.x), (force - b.mass * acc).dot(N.y), (moment - hdot).dot(N.z)]
    A = model.constraint_rows()
    if A.rows:
        rows += list((A * sp.Matrix(model.qd)).diff(T))
    extra = [r for pair in joint_r for r in pair]
    unknowns_count = len(model.q) + len(lam) + len(extra)
    if len(rows) != unknowns_count:
        raise NotApplicable(f"model {model.name!r}: Newton-Euler has {len(rows)} equations (3 per planar body + "
                         f"{A.rows} constraints) for {unknowns_count} unknowns; is the model planar with "
                         "one revolute joint per extra body?")
    sym = Symbols.of(model)
    rows = sym.plain(model, sp.Matrix(rows))
    matrix, rhs = linear_split(-rows, sym.qdd + lam + extra)
    return Equations("newton_euler", mode, len(model.q), len(lam), matrix, rhs, mode_inputs(model, mode))
