"""The canonical form every derivation method is brought to, and shared load handling.

Each method returns an :class:`Equations`: a square linear system ``matrix @ z = rhs`` in the
unknowns ``z = [qdd, lam, extra...]`` (``extra`` are method-specific unknowns such as joint
reactions in Newton-Euler), plus, for methods that have them, the named pieces of the
Lagrangian form ``M qdd + Mdot qd - G - Q = A^T lam`` with ``Q = D u + Q0``. ``lam`` is the
reaction force of each no-slip constraint along its declared direction (see ``NoSlip``).
Systems are kept unsolved; they are solved numerically (cross-check) or in CasADi (emission).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from .model import T, Force, Model, ModelError, Torque

MODES = ("torque", "motor")


@dataclass
class Equations:
    """Canonical, unsolved equations of one method for one input mode.

    All expressions use plain symbols (see :class:`Symbols`): ``q_i``, ``qd_i``, the inputs
    ``u`` of the mode and the parameters.
    """

    method: str
    mode: str
    n: int
    m: int
    matrix: sp.Matrix
    rhs: sp.Matrix
    inputs: list
    pieces: dict = field(default_factory=dict)  # Lagrange: M, Mdot_qd, G, Q0, D, A, Adot_qd, T


@dataclass
class Symbols:
    """Plain symbols standing for q(t), q'(t), q''(t) in expressions sent to numerics."""

    q: list
    qd: list
    qdd: list

    @classmethod
    def of(cls, model: Model) -> "Symbols":
        n = len(model.q)
        names = [str(qi.func) for qi in model.q]
        return cls([sp.Symbol(f"{nm}", real=True) for nm in names],
                   [sp.Symbol(f"{nm}_d", real=True) for nm in names],
                   [sp.Symbol(f"{nm}_dd", real=True) for nm in names][:n])

    def plain(self, model: Model, expr):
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


def set_velocities(model: Model) -> None:
    """Give every point used by the model its inertial velocity from its position."""
    pts = [b.masscenter for b in model.bodies] + [c.point for c in model.constraints]
    pts += [ld.point for ld in model.loads if isinstance(ld, Force)] + [j.point for j in model.joints]
    for p in pts:
        p.set_vel(model.frame, model.velocity(p))


def linear_split(exprs: sp.Matrix, unknowns: list) -> tuple[sp.Matrix, sp.Matrix]:
    """Write ``exprs = 0`` as ``matrix @ unknowns = rhs`` (exprs must be affine in unknowns)."""
    matrix = exprs.jacobian(unknowns)
    rhs = -exprs.subs({u: 0 for u in unknowns})
    if matrix.free_symbols & set(unknowns):
        raise ModelError("equations are not linear in the accelerations and reactions")
    return matrix, rhs


def sample_states(model: Model, rng: np.random.Generator, count: int) -> list[dict]:
    """Random states on the constraint manifold and random parameter sets.

    The first samples use the defaults and the model's ``crosscheck_parameters`` sets exactly;
    the others scale every non-zero parameter by U(0.6, 1.4) and set zero ones to U(-0.5, 0.5);
    coordinates are U(-pi, pi), independent speeds N(0, 1), dependent speeds solved from A qd = 0.
    """
    sym = Symbols.of(model)
    A = sym.plain(model, model.constraint_rows())
    A_fn = sp.lambdify([sym.q, model.param_symbols], A, "numpy")
    ind, dep = model.speed_indices()
    names = [p.name for p in model.parameters]
    exact = [{}] + list(model.crosscheck_parameters)  # the defaults and the declared sets, unperturbed
    samples = []
    for k in range(count):
        base = dict(model.defaults)
        if k < len(exact):
            base.update({model.parameters[names.index(n)].symbol: v for n, v in exact[k].items()})
            pvals = base
        else:
            # scale non-zero parameters; zero defaults (angles, offsets) get an additive perturbation
            pvals = {s: v * rng.uniform(0.6, 1.4) if v != 0 else rng.uniform(-0.5, 0.5) for s, v in base.items()}
        q = rng.uniform(-np.pi, np.pi, len(model.q))
        qd = np.zeros(len(model.q))
        qd[ind] = rng.normal(size=len(ind))
        if dep:
            Am = np.asarray(A_fn(q, [pvals[s] for s in model.param_symbols]), dtype=float)
            qd[dep] = np.linalg.solve(Am[:, dep], -Am[:, ind] @ qd[ind])
        samples.append({"q": q, "qd": qd, "p": pvals})
    return samples


def solve_numeric(model: Model, eqs: Equations, samples: list[dict], u_values: list[np.ndarray]) -> list[np.ndarray]:
    """Solve ``matrix z = rhs`` at each sample; returns z per sample (qdd first, then lam)."""
    sym = Symbols.of(model)
    args = [sym.q, sym.qd, eqs.inputs, model.param_symbols]
    f = sp.lambdify(args, [eqs.matrix, eqs.rhs], "numpy")
    out = []
    for s, u in zip(samples, u_values):
        K, r = f(s["q"], s["qd"], u, [s["p"][p] for p in model.param_symbols])
        out.append(np.linalg.solve(np.asarray(K, dtype=float), np.asarray(r, dtype=float).ravel()))
    return out


__all__ = ["Equations", "Symbols", "MODES", "mode_inputs", "mode_loads", "motor_substitution", "has_mode",
           "set_velocities", "linear_split", "sample_states", "solve_numeric"]
