"""The model description that a file in ``derive/models/`` fills in.

A model reads like its free-body diagram: parameters, coordinates, frames and points
(``sympy.physics.mechanics`` objects), rigid bodies, no-slip constraints, loads, inputs,
actuators, outputs and an optional nominal trajectory. The derivation methods in
``derive/methods`` all read the same description; nothing model-specific lives outside the
model file.

The Newton-Euler route (the one we write ourselves) supports planar systems: every body
moves in the plane normal to the inertial z axis, and joints are revolute about z.
Lagrange and Kane have no such restriction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import sympy as sp
from sympy.physics.mechanics import Point, ReferenceFrame, RigidBody, dynamicsymbols, inertia
from sympy.core.function import AppliedUndef
from sympy.physics.vector import Vector

T = dynamicsymbols._t


GROUND = "ground"  # joint parent meaning the inertial frame (Newton-Euler writes no equations for it)


class ModelError(ValueError):
    """A model description is invalid; the message names the model and what is wrong."""


@dataclass(frozen=True)
class Parameter:
    """A named constant of the model (SI units)."""

    symbol: sp.Symbol
    default: float
    unit: str
    doc: str

    @property
    def name(self) -> str:
        return self.symbol.name


@dataclass
class Body:
    """A rigid body: mass centre point, body-fixed frame, mass and central inertia dyadic."""

    name: str
    masscenter: Point
    frame: ReferenceFrame
    mass: sp.Expr
    inertia: object  # sympy Dyadic about the mass centre

    def rigid_body(self) -> RigidBody:
        return RigidBody(self.name, self.masscenter, self.frame, self.mass, (self.inertia, self.masscenter))


@dataclass
class Joint:
    """A planar revolute joint about z: ``child`` is pinned to ``parent`` (a body or ``"ground"``) at ``point``.

    Only Newton-Euler needs joints (their reaction forces are unknowns there); the
    coordinates already encode them for Lagrange and Kane.
    """

    name: str
    parent: str
    child: str
    point: Point


@dataclass
class NoSlip:
    """Nonholonomic constraint ``direction . v_point = 0``; the reaction ``lam * direction``
    acts on ``body`` at ``point``. With this row scaling the Lagrange multiplier equals the
    reaction force in newtons."""

    name: str
    point: Point
    direction: Vector
    body: str


@dataclass
class Force:
    """A force vector acting on ``body`` at ``point`` (may depend on inputs)."""

    point: Point
    vector: Vector
    body: str


@dataclass
class Torque:
    """A torque vector acting on ``body``."""

    vector: Vector
    body: str


@dataclass
class DCMotor:
    """DC motor with reducer driving a wheel (current quasi-static, armature inductance neglected).

    Wheel torque ``C = N k_T (u - k_E N w) / R_a - N^2 f_V w - N^2 J dw/dt`` for wheel rate ``w``
    relative to the body; the model input it drives is ``C / torque_per_input``
    (1 for a torque input, the wheel radius for a traction-force input).
    ``dynamic=True`` puts the reflected inertia and friction into the equations of motion
    (forward, voltage-input model); otherwise the motor is only an inverse map (voltage needed
    for a commanded input) used by limiters.
    """

    name: str
    drives: sp.Symbol
    voltage: sp.Symbol
    rate: sp.Expr
    torque_per_input: sp.Expr
    N: sp.Expr
    k_T: sp.Expr
    k_E: sp.Expr
    R_a: sp.Expr
    J: sp.Expr = sp.Integer(0)
    f_V: sp.Expr = sp.Integer(0)
    dynamic: bool = True

    def wheel_torque(self, voltage: sp.Expr, rate: sp.Expr, rate_dot: sp.Expr) -> sp.Expr:
        """Forward model: wheel torque from voltage (eqs. 49-60 with erratum L2)."""
        return (self.N * self.k_T * (voltage - self.k_E * self.N * rate) / self.R_a
                - self.N**2 * self.f_V * rate - self.N**2 * self.J * rate_dot)

    def voltage_for(self, wheel_torque: sp.Expr, rate: sp.Expr, rate_dot: sp.Expr = sp.Integer(0)) -> sp.Expr:
        """Inverse model: the voltage that produces ``wheel_torque`` at wheel rate ``rate``."""
        motor_torque = (wheel_torque + self.N**2 * self.f_V * rate + self.N**2 * self.J * rate_dot) / self.N
        return self.R_a * motor_torque / self.k_T + self.k_E * self.N * rate


@dataclass
class Linearization:
    """A nominal trajectory and the state vector to linearize about it.

    ``states`` lists coordinates and independent speeds (as ``q`` or ``q.diff(t)``);
    ``nominal`` maps every coordinate and speed to its nominal value (may use ``t`` and
    parameters). Nominal inputs are solved from steady motion unless given.
    """

    states: list
    nominal: dict
    nominal_inputs: dict | None = None
    outputs: dict = field(default_factory=dict)  # name -> list of output names


@dataclass
class Partition:
    """Split of the coordinates into controlled ``q1`` and remaining ``q2`` (eqs. 3.10-3.18)."""

    q1: list
    q2: list


class Model:
    """A multibody model description. Fill it in, then call :meth:`validate`."""

    def __init__(self, name: str, doc: str = "") -> None:
        self.name = name
        self.doc = doc
        self.parameters: list[Parameter] = []
        self.q: list = []
        self.independent_speeds: list = []
        self.frame: ReferenceFrame | None = None
        self.origin: Point | None = None
        self.bodies: list[Body] = []
        self.joints: list[Joint] = []
        self.constraints: list[NoSlip] = []
        self.loads: list = []
        self.inputs: list[sp.Symbol] = []
        self.motors: list[DCMotor] = []
        self.outputs: dict[str, sp.Expr] = {}
        self.output_groups: dict[str, list[str]] = {}
        self.linearization: Linearization | None = None
        self.aliases: dict[str, str] = {}
        self.partition: Partition | None = None
        self.voltage_limit: sp.Symbol | None = None
        self.crosscheck_parameters: list[dict] = []

    # ---- declaration helpers -------------------------------------------------------
    def parameter(self, name: str, default: float, unit: str, doc: str) -> sp.Symbol:
        """Declare a parameter; returns its (real) symbol."""
        if any(p.name == name for p in self.parameters):
            raise ModelError(f"model {self.name!r}: parameter {name!r} declared twice")
        sym = sp.Symbol(name, real=True)
        self.parameters.append(Parameter(sym, float(default), unit, doc))
        return sym

    def coordinates(self, names: str) -> list:
        """Declare the generalized coordinates (dynamic symbols of time)."""
        qs = list(dynamicsymbols(names, real=True, seq=True))
        self.q.extend(qs)
        return qs

    def inertial_frame(self, name: str = "N") -> tuple[ReferenceFrame, Point]:
        """The inertial frame and a fixed origin point."""
        self.frame = ReferenceFrame(name)
        self.origin = Point("O")
        self.origin.set_vel(self.frame, 0)
        return self.frame, self.origin

    def input(self, names: str) -> list[sp.Symbol]:
        """Declare named inputs (torques or forces)."""
        syms = list(sp.symbols(names, real=True, seq=True))
        self.inputs.extend(syms)
        return syms

    def body(self, name: str, masscenter: Point, frame: ReferenceFrame, mass: sp.Expr, izz: sp.Expr,
             ixx: sp.Expr = 0, iyy: sp.Expr = 0) -> Body:
        """A rigid body with central inertia diag(ixx, iyy, izz) in its own frame."""
        b = Body(name, masscenter, frame, sp.sympify(mass), inertia(frame, ixx, iyy, izz))
        self.bodies.append(b)
        return b

    def joint(self, name: str, parent: str, child: str, point: Point) -> None:
        self.joints.append(Joint(name, parent, child, point))

    def no_slip(self, name: str, point: Point, direction: Vector, body: str) -> None:
        self.constraints.append(NoSlip(name, point, direction, body))

    def force(self, point: Point, vector: Vector, body: str) -> None:
        self.loads.append(Force(point, vector, body))

    def torque(self, vector: Vector, body: str) -> None:
        self.loads.append(Torque(vector, body))

    def dc_motor(self, **kw) -> DCMotor:
        m = DCMotor(**kw)
        self.motors.append(m)
        return m

    def output(self, name: str, expr: sp.Expr, group: str | None = None) -> None:
        self.outputs[name] = sp.sympify(expr)
        if group:
            self.output_groups.setdefault(group, []).append(name)

    # ---- derived views -------------------------------------------------------------
    @property
    def qd(self) -> list:
        return [qi.diff(T) for qi in self.q]

    @property
    def qdd(self) -> list:
        return [qi.diff(T, 2) for qi in self.q]

    @property
    def dependent_speeds(self) -> list:
        ind = set(self.independent_speeds)
        return [v for v in self.qd if v not in ind]

    def speed_indices(self) -> tuple[list[int], list[int]]:
        """Indices in ``qd`` of the independent and of the dependent speeds.

        Without constraints every speed is independent.
        """
        n = len(self.q)
        ind = [self.qd.index(v) for v in self.independent_speeds] if self.constraints else list(range(n))
        return ind, [i for i in range(n) if i not in ind]

    @property
    def param_symbols(self) -> list[sp.Symbol]:
        return [p.symbol for p in self.parameters]

    @property
    def defaults(self) -> dict:
        return {p.symbol: p.default for p in self.parameters}

    def body_named(self, name: str) -> Body:
        for b in self.bodies:
            if b.name == name:
                return b
        raise ModelError(f"model {self.name!r}: no body named {name!r}")

    def velocity(self, point: Point) -> Vector:
        """Inertial velocity of a point from its position (no velocity bookkeeping in models)."""
        return point.pos_from(self.origin).dt(self.frame)

    def constraint_rows(self) -> sp.Matrix:
        """A(q) with ``A qd = 0``: one row per no-slip constraint.

        Holonomic constraints are declared in this velocity form too (a point that cannot move
        along a direction); the position-level constraint is then an initial condition.
        """
        exprs = [c.direction.dot(self.velocity(c.point)) for c in self.constraints]
        if not exprs:
            return sp.zeros(0, len(self.q))
        return sp.Matrix(exprs).jacobian(self.qd)

    # ---- validation ----------------------------------------------------------------
    def validate(self) -> None:
        """Raise :class:`ModelError` for descriptions that cannot be derived."""
        where = f"model {self.name!r}"
        if self.frame is None:
            raise ModelError(f"{where}: no inertial frame declared")
        if not self.q:
            raise ModelError(f"{where}: no generalized coordinates declared")
        if not self.bodies:
            raise ModelError(f"{where}: no bodies declared")
        n, m = len(self.q), len(self.constraints)
        if m >= n:
            raise ModelError(f"{where}: {m} constraints for {n} speeds leave no motion (need fewer constraints than speeds)")
        if self.constraints and len(self.independent_speeds) != n - m:
            raise ModelError(f"{where}: {len(self.independent_speeds)} independent speeds declared, "
                             f"but {n} speeds and {m} constraints leave {n - m}")
        for p in self.parameters:
            if not sp.Float(p.default).is_finite:
                raise ModelError(f"{where}: parameter {p.name!r} default {p.default} is not finite")
        for b in self.bodies:
            mass = float(sp.sympify(b.mass).subs(self.defaults))
            if not mass > 0:
                raise ModelError(f"{where}: body {b.name!r} has non-positive mass {mass} at the default parameters")
        self._check_names()
        self._check_partition()
        self._check_symbols()

    def _check_names(self) -> None:
        """Parameter, input and voltage names must not collide with the symbols the methods create."""
        where = f"model {self.name!r}"
        coords = [str(c.func) for c in self.q]
        derived = set(coords) | {f"{c}_d" for c in coords} | {f"{c}_dd" for c in coords}
        derived |= {f"lam{i + 1}" for i in range(len(self.constraints))}
        derived |= {f"{j.name}_R{a}" for j in self.joints for a in "xy"}
        names = [p.name for p in self.parameters] + [str(u) for u in self.inputs] + [str(m.voltage) for m in self.motors]
        for nm in names:
            if nm in derived:
                raise ModelError(f"{where}: the name {nm!r} is reserved for a derived quantity (coordinates, their "
                                 "rates '<q>_d', '<q>_dd', multipliers 'lam<k>', joint reactions); rename it")
        dup = sorted({nm for nm in names if names.count(nm) > 1})
        if dup:
            raise ModelError(f"{where}: names declared twice: {', '.join(dup)}")
        bodies = {b.name for b in self.bodies}
        parents = bodies | {GROUND}
        for j in self.joints:
            if j.parent not in parents:
                raise ModelError(f"{where}: joint {j.name!r} refers to parent {j.parent!r}; bodies: "
                                 f"{', '.join(sorted(parents))}")
        for what, body in [("load", ld.body) for ld in self.loads] + [("constraint", c.body) for c in self.constraints] \
                + [("joint", j.child) for j in self.joints]:
            if body not in bodies:
                raise ModelError(f"{where}: a {what} refers to body {body!r}; bodies: {', '.join(sorted(bodies))}")
        bad = [v for v in self.independent_speeds if v not in self.qd]
        if bad:
            raise ModelError(f"{where}: independent speeds {bad} are not rates of the coordinates {coords}")

    def _check_partition(self) -> None:
        if self.partition is None:
            return
        q1, q2 = list(self.partition.q1), list(self.partition.q2)
        if sorted(map(str, q1 + q2)) != sorted(map(str, self.q)) or set(q1) & set(q2):
            raise ModelError(f"model {self.name!r}: partition q1 {q1} / q2 {q2} must split the coordinates {self.q}")

    def _check_symbols(self) -> None:
        known = set(self.param_symbols) | set(self.inputs) | {m.voltage for m in self.motors} | {T}
        dyn = set(self.q)

        def check(expr, what: str) -> None:
            expr = sp.sympify(expr)
            unknown = (expr.free_symbols - known) | {f for f in expr.atoms(AppliedUndef) if f not in dyn}
            if unknown:
                names = ", ".join(sorted(str(s) for s in unknown))
                raise ModelError(f"model {self.name!r}: {what} uses undefined symbol(s) {names} "
                                 "(declare them as parameters, inputs or coordinates)")

        for b in self.bodies:
            check(b.mass, f"mass of body {b.name!r}")
            check(b.inertia.to_matrix(b.frame), f"inertia of body {b.name!r}")
            check(b.masscenter.pos_from(self.origin).to_matrix(self.frame), f"position of body {b.name!r}")
        for ld in self.loads:
            check(ld.vector.to_matrix(self.frame), f"a load on body {ld.body!r}")
        for c in self.constraints:
            check(c.direction.dot(self.velocity(c.point)), f"constraint {c.name!r}")
        for name, e in self.outputs.items():
            check(e, f"output {name!r}")

