"""The model description that a file in ``derive/models/`` fills in.

A model reads like its free-body diagram: parameters, coordinates, frames and points
(``sympy.physics.mechanics`` objects), rigid bodies, no-slip constraints, loads, inputs,
actuators, outputs and an optional nominal trajectory. The three derivation methods
(``derive/spatial.py``, in CasADi SX) all read the same description; nothing model-specific
lives outside the model file.

Three-dimensional mechanisms use the same description: bodies with a full inertia dyadic,
one uniform gravity field (:meth:`Model.gravity`), holonomic constraints as position
equations with named dependent coordinates (:meth:`Model.holonomic`), revolute joints with
an axis, and thin wheels that roll without slip (:meth:`Model.rolling_disc`). No-slip rows
always use the velocity of the body's *material* point (``v_G + omega x r``); a model that
means a geometric point says so (``no_slip(..., geometric=True)``). A point contact
(:meth:`Model.contact`) is such rows along the axes the point can move along. A body of zero
mass and inertia is a frame between joints (a universal joint's cross), allowed when a body
with mass hangs from it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import sympy as sp
from sympy.core.function import AppliedUndef
from sympy.physics.mechanics import Point, ReferenceFrame, RigidBody, dynamicsymbols, inertia
from sympy.physics.vector import Dyadic, Vector

T = dynamicsymbols._t


GROUND = "ground"  # joint parent meaning the inertial frame (Newton-Euler writes no equations for it)


class ModelError(ValueError):
    """A model description is invalid; the message names the model and what is wrong."""


DOMAINS = {"real": sp.Reals, "positive": sp.Interval.open(0, sp.oo), "nonnegative": sp.Interval(0, sp.oo)}
DomainLike: TypeAlias = "str | sp.Set | tuple"


def as_domain(spec: DomainLike) -> sp.Set:
    """A parameter domain: ``"real"``, ``"positive"``, ``"nonnegative"``, a closed interval
    ``(lo, hi)`` or any ``sympy.Interval`` (``sympy.Interval.Lopen(0, 1)``, ...)."""
    if isinstance(spec, str):
        if spec not in DOMAINS:
            raise ModelError(f"parameter domain {spec!r} is not one of {', '.join(DOMAINS)} (or an interval)")
        return DOMAINS[spec]
    dom = sp.Interval(*spec) if isinstance(spec, tuple) else spec
    if dom != sp.Reals and not isinstance(dom, sp.Interval):
        raise ModelError(f"parameter domain {spec!r} must be an interval of the reals")
    return dom


def domain_text(dom: sp.Set) -> str:
    """Interval notation: ``(0, inf)``, ``[0, 1]``, ``(-inf, inf)``."""
    if dom == sp.Reals:
        return "(-inf, inf)"
    end = lambda v: "inf" if v == sp.oo else "-inf" if v == -sp.oo else f"{float(v):g}"  # noqa: E731
    return f"{'(' if dom.left_open else '['}{end(dom.left)}, {end(dom.right)}{')' if dom.right_open else ']'}"


@dataclass(frozen=True)
class Parameter:
    """A named constant of the model (SI units) and the interval its values must lie in."""

    symbol: sp.Symbol
    default: float
    unit: str
    doc: str
    domain: sp.Set = sp.Reals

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
    inertia: Dyadic  # about the mass centre

    def rigid_body(self) -> RigidBody:
        return RigidBody(self.name, self.masscenter, self.frame, self.mass, (self.inertia, self.masscenter))


@dataclass
class Joint:
    """A revolute joint: ``child`` is pinned to ``parent`` (a body or ``"ground"``) at ``point``.

    Without ``axis`` it is a planar pin about the inertial z axis (two in-plane reaction
    components); with ``axis`` (a vector fixed in both bodies) it is a spatial revolute joint
    transmitting a force (3 components) and a moment normal to the axis (2 components).
    Only Newton-Euler needs joints (their reactions are unknowns there); the coordinates
    already encode them for Lagrange and Kane.
    """

    name: str
    parent: str
    child: str
    point: Point
    axis: Vector | None = None
    kind: str = "revolute"  # or "prismatic": the child slides along ``axis`` (``point`` fixed in the child)


JOINT_KINDS = ("revolute", "prismatic", "spherical", "free")


@dataclass
class CoordinateGroup:
    """Coordinates of one joint that are not its speeds' integrals (a unit quaternion or complex number).

    ``kind`` is the Lie group of the joint's configuration, in the conventions of Pinocchio:

    ============== ============================== =================================================
    ``circle``     ``cos, sin`` (unit complex)    the angular rate (a continuous revolute joint)
    ``quaternion`` ``qx, qy, qz, qw`` (unit)      the child's angular velocity in its own frame
    ``free``       ``x, y, z, qx, qy, qz, qw``    the child's linear then angular velocity in its own frame
    ============== ============================== =================================================
    """

    joint: str
    kind: str
    coordinates: list  # dynamic symbols, contiguous in Model.q
    speeds: list[str]  # the names of its speeds

    @property
    def nq(self) -> int:
        return len(self.coordinates)

    @property
    def nv(self) -> int:
        return len(self.speeds)


@dataclass
class NoSlip:
    """Nonholonomic constraint ``direction . v = 0`` with ``v`` the velocity of the material
    point of ``body`` at ``point`` (``v_G + omega x (point - G)``; the time derivative of the
    point's position when ``geometric``). The reaction ``lam * direction`` acts on ``body`` at
    ``point``; with this row scaling the Lagrange multiplier equals the reaction force in newtons."""

    name: str
    point: Point
    direction: Vector
    body: str
    geometric: bool = False


@dataclass
class Holonomic:
    """Configuration constraint ``expr(q) = 0``; ``dependent`` is the coordinate it fixes.

    Its velocity row is the gradient of ``expr``; its acceleration row is derived. When the
    constraint stands for a contact, ``reaction`` = (point, direction, body) is the force it
    exerts; a loop closure between two bodies adds (other_point, other_body), where the opposite
    force acts (see :meth:`Model.loop`). Newton-Euler needs it; the gradient row must equal
    ``direction . v_material`` (the difference of the two points' for a loop), which the
    cross-check proves.
    """

    name: str
    expr: sp.Expr
    dependent: sp.Function  # the coordinate (a dynamic symbol of time)
    reaction: tuple | None = None


@dataclass
class Support:
    """A contact the coordinates already enforce (a wheel placed on the ground by construction).

    Lagrange and Kane need nothing; Newton-Euler gets the reaction ``R * direction`` on ``body``
    at ``point`` as an unknown.
    """

    name: str
    point: Point
    direction: Vector
    body: str


@dataclass
class RollingDisc:
    """A thin wheel of ``radius`` with ``axis`` fixed in ``body``, rolling without slip on the ground."""

    name: str
    body: str
    centre: Point
    axis: Vector
    radius: sp.Expr
    contact: Point
    normal: Vector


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

    def voltage_for(self, wheel_torque: sp.Expr, rate: sp.Expr, rate_dot: sp.Expr = sp.S.Zero) -> sp.Expr:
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
    # second-order split M qdd + s C1 qd + (g K0 + s^2 K2) q = u of the linear model:
    # {"name": function name, "speed": parameter s, "gravity": parameter g}
    second_order: dict | None = None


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
        self.contacts: dict[str, list[str]] = {}  # point contact -> its constraints (multipliers), in order
        self.holonomic_constraints: list[Holonomic] = []
        self.supports: list[Support] = []
        self.discs: list[RollingDisc] = []
        self.gravity_field: Vector | None = None
        self.crosscheck_spread: float = math.pi  # coordinates sampled in U(-spread, spread)
        self.loads: list = []
        self.inputs: list[sp.Symbol] = []
        self.units: dict[str, str] = {}  # coordinate or input name -> unit, where declared
        self.motors: list[DCMotor] = []
        self.outputs: dict[str, sp.Expr] = {}
        self.output_groups: dict[str, list[str]] = {}
        self.linearization: Linearization | None = None
        self.aliases: dict[str, str] = {}
        self.partition: Partition | None = None
        self.voltage_limit: sp.Symbol | None = None
        self.crosscheck_parameters: list[dict] = []
        self.links: dict[str, tuple] = {}  # URDF import: link -> (its frame, its origin, the body that carries it)
        self.groups: list[CoordinateGroup] = []  # coordinates that are not integrals of speeds (quaternions)
        self.joint_info: dict[str, dict] = {}  # joint -> type, limits, effort and velocity bounds (URDF)
        self.source_file: Path | None = None  # the file the description was read from (model file or URDF)
        self.source_files: dict[str, Path] = {}  # it and the helper modules it imported, by path relative to its folder
        self.options: dict[str, Any] = {}  # the keyword options build() was called with (defaults filled in)

    # ---- declaration helpers -------------------------------------------------------
    def parameter(self, name: str, default: float, unit: str, doc: str, domain: DomainLike = "real") -> sp.Symbol:
        """Declare a parameter; returns its (real) symbol.

        ``domain`` (see :func:`as_domain`) is where its values may lie: the default is checked
        when the model is validated, every override when the runtime calls a function.
        """
        if any(p.name == name for p in self.parameters):
            raise ModelError(f"model {self.name!r}: parameter {name!r} declared twice")
        try:
            dom = as_domain(domain)
        except ModelError as exc:
            raise ModelError(f"model {self.name!r}: parameter {name!r}: {exc}") from None
        sym = sp.Symbol(name, real=True)
        self.parameters.append(Parameter(sym, float(default), unit, doc, dom))
        return sym

    def coordinates(self, names: str, units: str | Sequence[str] | None = None) -> list:
        """Declare the generalized coordinates (dynamic symbols of time).

        ``units`` (optional, one per name: ``"m m rad"``, or a sequence such as ``["N m"]``) label them in the
        manifest, for plots and reports.
        """
        qs = list(dynamicsymbols(names, real=True, seq=True))
        self.units.update(self._units(f"coordinates {names!r}", [str(q.func) for q in qs], units))
        self.q.extend(qs)
        return qs

    def _units(self, what: str, names: list[str], units: str | Sequence[str] | None) -> dict[str, str]:
        if units is None:
            return {}
        given = units.split() if isinstance(units, str) else [str(u) for u in units]
        if len(given) != len(names):
            raise ModelError(f"model {self.name!r}: {what}: {len(given)} units for {len(names)} names")
        return dict(zip(names, given))

    def inertial_frame(self, name: str = "N") -> tuple[ReferenceFrame, Point]:
        """The inertial frame and a fixed origin point."""
        self.frame = ReferenceFrame(name)
        self.origin = Point("O")
        self.origin.set_vel(self.frame, 0)
        return self.frame, self.origin

    def input(self, names: str, units: str | Sequence[str] | None = None) -> list[sp.Symbol]:
        """Declare named inputs (torques or forces); ``units`` as for :meth:`coordinates`."""
        syms = list(sp.symbols(names, real=True, seq=True))
        self.units.update(self._units(f"inputs {names!r}", [str(u) for u in syms], units))
        self.inputs.extend(syms)
        return syms

    def body(self, name: str, masscenter: Point, frame: ReferenceFrame, mass: sp.Expr, *, ixx: sp.Expr = 0,
             iyy: sp.Expr = 0, izz: sp.Expr = 0, ixy: sp.Expr = 0, iyz: sp.Expr = 0, izx: sp.Expr = 0,
             inertia_dyadic: Dyadic | None = None) -> Body:
        """A rigid body with its central inertia: the six tensor entries in its own frame, or any
        central inertia dyadic (``sympy.physics.mechanics.inertia``, in any frame fixed in the body).

        The entries are keyword-only, in SymPy's order (``inertia(frame, ixx, iyy, izz, ixy, iyz,
        izx)``), so a positional call cannot mistake one for another; a planar body needs ``izz`` only.
        """
        comps = (ixx, iyy, izz, ixy, iyz, izx)
        if inertia_dyadic is not None and any(sp.sympify(v) != 0 for v in comps):
            raise ModelError(f"model {self.name!r}: body {name!r} gives both an inertia dyadic and inertia "
                             "components; give one of them")
        dyadic = inertia_dyadic if inertia_dyadic is not None else inertia(frame, *comps)
        b = Body(name, masscenter, frame, sp.sympify(mass), dyadic)
        self.bodies.append(b)
        return b

    def joint(self, name: str, parent: str, child: str, point: Point, axis: Vector | None = None,
              kind: str = "revolute") -> None:
        """A joint between ``parent`` (a body or ``"ground"``) and ``child``; Newton-Euler takes its reactions.

        ``kind="revolute"`` (default): ``point`` on the axis (a planar pin about z without ``axis``).
        ``kind="prismatic"``: the child slides along ``axis``; ``point`` is a point of the child
        where the reactions act (the force normal to the axis and the whole moment).
        Joints also make the bodies a kinematic tree, for the recursive algorithms.
        """
        if kind not in JOINT_KINDS:
            raise ModelError(f"model {self.name!r}: joint {name!r} of kind {kind!r}; kinds: {', '.join(JOINT_KINDS)}")
        if kind == "prismatic" and axis is None:
            raise ModelError(f"model {self.name!r}: prismatic joint {name!r} needs its axis")
        self.joints.append(Joint(name, parent, child, point, axis, kind))

    def revolute(self, name: str, parent: str, child: str, frame: ReferenceFrame, point: Point, axis: Vector,
                 coordinate: sp.Function, actuated: bool = True) -> ReferenceFrame:
        """A revolute joint, declared once: kinematics, reactions and actuator.

        The child's frame is ``frame`` turned by ``coordinate`` about ``axis``; the joint carries
        Newton-Euler's reactions (the force and the moment normal to the axis) and makes the
        bodies a kinematic tree.

        Parameters
        ----------
        name : str
            Joint name (its effort input is ``tau_<name>``).
        parent, child : str
            Body names; ``parent`` may be ``"ground"``. Declare the child body in the returned frame.
        frame : ReferenceFrame
            The joint frame, fixed in the parent.
        point : Point
            A point of the axis, fixed in the parent (the child's origin for the recursive algorithms).
        axis : Vector
            The rotation axis, fixed in ``frame`` (normalized here: the effort is per radian).
        coordinate : dynamic symbol
            The joint angle, one of the model's coordinates.
        actuated : bool
            Declare the effort input: a torque about the axis on the child and its reaction on the parent.

        Returns
        -------
        ReferenceFrame
            The child's frame (named after the child); declare the child body in it.
        """
        axis = _unit(axis, f"model {self.name!r}: revolute joint {name!r}")
        child_frame = frame.orientnew(child, "Axis", [coordinate, axis])
        self.joint(name, parent, child, point, axis=axis)
        if actuated:
            (tau,) = self.input(f"tau_{name}")
            self._torque_pair(tau * axis, child, parent)
        return child_frame

    def prismatic(self, name: str, parent: str, child: str, frame: ReferenceFrame, point: Point, axis: Vector,
                  coordinate: sp.Function, actuated: bool = True) -> tuple[ReferenceFrame, Point]:
        """A prismatic joint, declared once: the child slides by ``coordinate`` along ``axis``.

        The joint carries Newton-Euler's reactions (the force normal to the axis and the whole
        moment, at the child's origin) and makes the bodies a kinematic tree.

        Parameters
        ----------
        name : str
            Joint name (its effort input is ``tau_<name>``).
        parent, child : str
            Body names; ``parent`` may be ``"ground"``.
        frame : ReferenceFrame
            The joint frame, fixed in the parent; the child's frame is parallel to it.
        point : Point
            Fixed in the parent: the child's origin at ``coordinate = 0``.
        axis : Vector
            The sliding direction, fixed in ``frame`` (normalized here: the coordinate is in metres).
        coordinate : dynamic symbol
            The displacement, one of the model's coordinates.
        actuated : bool
            Declare the effort input: a force along the axis on the child and its reaction on the parent.

        Returns
        -------
        (ReferenceFrame, Point)
            The child's frame and origin; declare the child body relative to them.
        """
        axis = _unit(axis, f"model {self.name!r}: prismatic joint {name!r}")
        child_frame = frame.orientnew(child, "Axis", [0, frame.z])  # parallel to the joint frame
        origin = point.locatenew(child, coordinate * axis)
        self.joint(name, parent, child, origin, axis=axis, kind="prismatic")
        if actuated:
            (tau,) = self.input(f"tau_{name}")
            self.force(origin, tau * axis, child)
            if parent != GROUND:
                self.force(origin, -tau * axis, parent)
        return child_frame, origin

    def spherical(self, name: str, parent: str, child: str, frame: ReferenceFrame, point: Point,
                  actuated: bool = False) -> ReferenceFrame:
        """A spherical (ball) joint, declared once: a unit quaternion turns the child about ``point``.

        The coordinates are ``<name>_qx, _qy, _qz, _qw`` (x y z w, as Pinocchio); the speeds are the
        child's angular velocity relative to the parent in the child's frame (``<name>_wx, _wy, _wz``).
        The joint carries Newton-Euler's reaction force (no moment) and makes the bodies a tree.

        Parameters
        ----------
        name : str
            Joint name (its effort inputs are ``tau_<name>_x, _y, _z``).
        parent, child : str
            Body names; ``parent`` may be ``"ground"``.
        frame : ReferenceFrame
            The joint frame, fixed in the parent: the child's frame at the identity quaternion.
        point : Point
            The centre of the joint, fixed in the parent (the child's origin for the recursive algorithms).
        actuated : bool
            Declare the effort inputs: a torque on the child in its own frame and its reaction on the parent.

        Returns
        -------
        ReferenceFrame
            The child's frame; declare the child body in it.
        """
        qx, qy, qz, qw = self.coordinates(" ".join(f"{name}_{c}" for c in ("qx", "qy", "qz", "qw")))
        child_frame = ReferenceFrame(child)
        child_frame.orient_quaternion(frame, [qw, qx, qy, qz])
        self.joint(name, parent, child, point, kind="spherical")
        self.groups.append(CoordinateGroup(name, "quaternion", [qx, qy, qz, qw], [f"{name}_w{c}" for c in "xyz"]))
        if actuated:
            taus = self.input(" ".join(f"tau_{name}_{c}" for c in "xyz"))
            self._torque_pair(taus[0] * child_frame.x + taus[1] * child_frame.y + taus[2] * child_frame.z, child, parent)
        return child_frame

    def free(self, name: str, child: str, frame: ReferenceFrame | None = None, point: Point | None = None,
             parent: str = GROUND) -> tuple[ReferenceFrame, Point]:
        """A free joint (a floating base), declared once: position and unit quaternion of the child.

        The coordinates are ``<name>_x, _y, _z`` (the child's origin from ``point`` in ``frame``)
        and ``<name>_qx, _qy, _qz, _qw``; the speeds are the child's linear velocity (of its origin)
        and angular velocity, both in the child's frame (``<name>_vx`` ... ``<name>_wz``): Pinocchio's
        free-flyer. No reactions; loads on the child (thrusts, contacts) are declared as usual.

        Parameters
        ----------
        name : str
            Joint name.
        child : str
            The floating body.
        frame, point : ReferenceFrame, Point
            Fixed in the parent (default: the inertial frame and origin).
        parent : str
            Default ``"ground"``.

        Returns
        -------
        (ReferenceFrame, Point)
            The child's frame and origin; declare the child body relative to them.
        """
        if parent != GROUND and (frame is None or point is None):
            raise ModelError(f"model {self.name!r}: free joint {name!r} on body {parent!r} needs the frame and point "
                             "fixed in that body its coordinates are measured in")
        frame = frame if frame is not None else self.inertial
        point = point if point is not None else self.origin
        assert point is not None  # the inertial frame declares the origin
        names = [f"{name}_{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
        coords = self.coordinates(" ".join(names))
        x, y, z, qx, qy, qz, qw = coords
        child_frame = ReferenceFrame(child)
        child_frame.orient_quaternion(frame, [qw, qx, qy, qz])
        origin = point.locatenew(child, x * frame.x + y * frame.y + z * frame.z)
        self.joint(name, parent, child, origin, kind="free")
        self.groups.append(CoordinateGroup(name, "free", coords, [f"{name}_{c}" for c in
                                                                   ("vx", "vy", "vz", "wx", "wy", "wz")]))
        return child_frame, origin

    def continuous(self, name: str, parent: str, child: str, frame: ReferenceFrame, point: Point, axis: Vector,
                   actuated: bool = True) -> ReferenceFrame:
        """A revolute joint without limits in Pinocchio's coordinates: ``cos, sin`` of its angle.

        The coordinates are ``<name>_c, <name>_s`` (a unit complex number), the speed ``<name>_w``;
        otherwise as :meth:`revolute`.
        """
        c, s = self.coordinates(f"{name}_c {name}_s")
        axis = _unit(axis, f"model {self.name!r}: continuous joint {name!r}")
        child_frame = ReferenceFrame(child)
        a = axis.to_matrix(frame)
        K = sp.Matrix([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        # Rodrigues with cos and sin as coordinates: frame.dcm(child) = I + s K + (1 - c) K^2
        child_frame.orient_explicit(frame, sp.eye(3) + s * K + (1 - c) * K * K)
        self.joint(name, parent, child, point, axis=axis)
        self.groups.append(CoordinateGroup(name, "circle", [c, s], [f"{name}_w"]))
        if actuated:
            (tau,) = self.input(f"tau_{name}")
            self._torque_pair(tau * axis, child, parent)
        return child_frame

    def _torque_pair(self, torque: Vector, child: str, parent: str) -> None:
        """A joint's effort: ``torque`` on the child and its reaction on the parent (none on the ground)."""
        self.torque(torque, child)
        if parent != GROUND:
            self.torque(-torque, parent)

    def no_slip(self, name: str, point: Point, direction: Vector, body: str, geometric: bool = False) -> None:
        """No velocity of ``body``'s material point at ``point`` along ``direction``.

        ``geometric=True`` constrains the time derivative of the point's position instead
        (a point that is not a material point of the body, e.g. a moving contact point).
        """
        self.constraints.append(NoSlip(name, point, direction, body, geometric))

    def contact(self, name: str, point: Point, body: str, directions: list[Vector] | None = None) -> list[str]:
        """A point contact: the material point of ``body`` at ``point`` is held by the ground.

        One velocity row per direction (:meth:`no_slip` on the material point), named
        ``<name>_x``, ``<name>_y``, ``<name>_z`` for the inertial axes (``<name>_1``, ... for other
        directions); their multipliers are the ground's reaction force on ``body`` along them [N].
        By default the inertial axes along which the point can move: three in 3-D, the two in
        the plane of a planar model. Declare the independent speeds the contacts leave.

        The rows hold the point's velocity, not its position: the contact holds wherever the
        point is (touch-down fixes it, not a parameter), any configuration is admissible, no
        coordinate has to be named dependent, and the rows are linear in the speeds only, so
        they stay valid when coordinates and speeds differ (quaternions). Position drift in a
        long simulation is the integrator's to correct.

        Returns
        -------
        list of str
            The constraint (multiplier) names, in order.
        """
        if name in self.contacts:
            raise ModelError(f"model {self.name!r}: contact {name!r} declared twice")
        if body not in {b.name for b in self.bodies}:
            raise ModelError(f"model {self.name!r}: contact {name!r} refers to body {body!r}; declare the body first "
                             f"(bodies: {', '.join(b.name for b in self.bodies)})")
        N = self.inertial
        axes = {"x": N.x, "y": N.y, "z": N.z}
        if directions is None:
            speed = point.pos_from(self.origin).dt(N)
            directions = [e for e in axes.values() if not _vanishes(speed.dot(e))]
            if not directions:
                raise ModelError(f"model {self.name!r}: contact {name!r}: point {point.name} cannot move, so there "
                                 "is nothing to hold")
        names = []
        for k, d in enumerate(directions, start=1):
            axis = next((a for a, e in axes.items() if d == e), str(k))
            names.append(f"{name}_{axis}")
            self.no_slip(names[-1], point, d, body)
        self.contacts[name] = names
        return names

    def gravity(self, acceleration: Vector) -> None:
        """The uniform gravity field (acceleration vector, e.g. ``g * N.z`` with z down); once per model."""
        if self.gravity_field is not None:
            raise ModelError(f"model {self.name!r}: gravity declared twice ({self.gravity_field} and "
                             f"{acceleration}); declare the field once")
        self.gravity_field = acceleration

    def holonomic(self, name: str, expr: sp.Expr, dependent: sp.Function,
                  reaction: tuple | None = None) -> None:
        """A configuration constraint ``expr(q) = 0`` fixing the coordinate ``dependent``.

        The velocity and acceleration forms are derived. ``reaction`` = (point, direction,
        body) names the force the constraint exerts, for Newton-Euler.
        """
        self.holonomic_constraints.append(Holonomic(name, sp.sympify(expr), dependent, reaction))

    def loop(self, name: str, point: Point, body: str, other_point: Point, other_body: str,
             dependent: list) -> None:
        """Close a kinematic loop: ``point`` of ``body`` and ``other_point`` of ``other_body`` coincide.

        One holonomic constraint per inertial axis along which the two positions can differ (a
        planar loop gives two), each fixing one coordinate of ``dependent`` (in that order); the
        multipliers are the force on ``body`` along the axes (the opposite force acts on
        ``other_body``), and the kinematic tree stays open, so the recursive algorithms apply.
        """
        N, O = self.inertial, self.origin
        gap = point.pos_from(O) - other_point.pos_from(O)
        rows = [(axis, e) for axis, e in zip("xyz", (N.x, N.y, N.z)) if not _vanishes(gap.dot(e))]
        if len(rows) != len(dependent):
            raise ModelError(f"model {self.name!r}: loop {name!r} closes {len(rows)} position components "
                             f"({', '.join(a for a, _ in rows)}) but names {len(dependent)} dependent coordinates")
        for (axis, e), q in zip(rows, dependent):
            self.holonomic(f"{name}_{axis}", gap.dot(e), q, reaction=(point, e, body, other_point, other_body))

    def support(self, name: str, point: Point, direction: Vector, body: str) -> None:
        """A contact the coordinates enforce; Newton-Euler takes its reaction as an unknown."""
        self.supports.append(Support(name, point, direction, body))

    @staticmethod
    def disc_contact_offset(axis: Vector, radius: sp.Expr, normal: Vector) -> Vector:
        """Vector from a thin disc's centre to its contact with a plane whose normal ``normal``
        points into the ground: ``radius`` along the part of ``normal`` normal to ``axis``."""
        a = axis.normalize() if not _is_unit(axis) else axis
        down = normal - normal.dot(a) * a
        return radius * down / sp.sqrt(1 - normal.dot(a) ** 2)

    def rolling_disc(self, name: str, body: str, centre: Point, axis: Vector, radius: sp.Expr,
                     normal: Vector | None = None, dependent: sp.Function | None = None) -> RollingDisc:
        """A thin wheel (body ``body``, centre ``centre``, ``axis`` fixed in the body) rolling
        without slip on the ground plane through the origin with normal ``normal`` (an inertial
        axis pointing into the ground; default: the inertial z axis).

        Adds two no-slip rows at the wheel's material contact point (along the two inertial axes
        in the ground plane) and the contact itself: a holonomic constraint "contact height = 0"
        fixing ``dependent`` when the coordinates leave the height free, or a :class:`Support`
        when they already place the wheel on the ground.
        """
        N = self.inertial
        normal = N.z if normal is None else normal
        tangents = [e for e in (N.x, N.y, N.z) if normal.dot(e) == 0]
        if len(tangents) != 2:
            raise ModelError(f"model {self.name!r}: rolling disc {name!r}: the ground normal {normal} must be an "
                             "axis of the inertial frame")
        contact = centre.locatenew(f"{name}_contact", self.disc_contact_offset(axis, radius, normal))
        disc = RollingDisc(name, body, centre, axis, sp.sympify(radius), contact, normal)
        self.discs.append(disc)
        for k, t in zip("xy", tangents):
            self.no_slip(f"{name}_{k}", contact, t, body)
        height = contact.pos_from(self.origin).dot(normal)
        if _vanishes(height):
            if dependent is not None:
                raise ModelError(f"model {self.name!r}: rolling disc {name!r} already touches the ground by its "
                                 f"coordinates; it fixes no dependent coordinate (drop dependent={dependent})")
            self.support(f"{name}_normal", contact, normal, body)
        else:
            if dependent is None:
                raise ModelError(f"model {self.name!r}: rolling disc {name!r}: the coordinates leave its height "
                                 "free, so its contact is a holonomic constraint; name the coordinate it fixes "
                                 "(dependent=...)")
            self.holonomic(f"{name}_height", height, dependent, reaction=(contact, normal, body))
        return disc

    def force(self, point: Point, vector: Vector, body: str) -> None:
        self.loads.append(Force(point, vector, body))

    def torque(self, vector: Vector, body: str) -> None:
        self.loads.append(Torque(vector, body))

    def dc_motor(self, **kw: Any) -> DCMotor:
        """Declare a DC motor (the fields of :class:`DCMotor`)."""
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

    def layout(self) -> list[tuple[CoordinateGroup | None, list[int], list[int]]]:
        """Every coordinate block: (group or None for a plain coordinate, indices in q, indices in the speeds).

        Speeds follow the coordinates' order, a group's block standing where its coordinates stand.
        """
        group_of = {c: g for g in self.groups for c in g.coordinates}
        out: list = []
        i = v = 0
        while i < len(self.q):
            g = group_of.get(self.q[i])
            if g is None:
                out.append((None, [i], [v]))
                i, v = i + 1, v + 1
                continue
            if self.q[i:i + g.nq] != g.coordinates:
                raise ModelError(f"model {self.name!r}: the coordinates of joint {g.joint!r} must stay together, "
                                 f"in order ({[str(c.func) for c in g.coordinates]})")
            out.append((g, list(range(i, i + g.nq)), list(range(v, v + g.nv))))
            i, v = i + g.nq, v + g.nv
        return out

    @property
    def nv(self) -> int:
        """The number of speeds (the number of coordinates unless a joint has a quaternion)."""
        return len(self.q) - sum(g.nq - g.nv for g in self.groups)

    @property
    def speed_names(self) -> list[str]:
        """The speeds' names: ``<coordinate>_d`` for a plain coordinate, the group's own for a joint's block."""
        return [name for g, qi, _ in self.layout()
                for name in (g.speeds if g is not None else [f"{self.q[qi[0]].func}_d"])]

    @property
    def tangent_names(self) -> list[str]:
        """Names of the tangent coordinates the methods differentiate in: a plain coordinate's own,
        a joint's speeds' for its chart offsets."""
        return [name for g, qi, _ in self.layout()
                for name in (g.speeds if g is not None else [str(self.q[qi[0]].func)])]

    def speed_index(self, coordinate: sp.Expr) -> int:
        """The speed (and tangent-space) index of a plain coordinate (a clear error for a quaternion entry)."""
        for g, qi, vi in self.layout():
            if self.q[qi[0]] == coordinate and g is None:
                return vi[0]
            if g is not None and coordinate in g.coordinates:
                raise ModelError(f"model {self.name!r}: {coordinate} is a coordinate of the {g.kind} joint {g.joint!r}, "
                                 "which has no speed of its own; name a plain coordinate")
        raise ModelError(f"model {self.name!r}: {coordinate} is not one of the coordinates")

    @property
    def dependent_coordinates(self) -> list:
        return [h.dependent for h in self.holonomic_constraints]

    @property
    def independent_coordinates(self) -> list:
        dep = set(self.dependent_coordinates)
        return [qi for qi in self.q if qi not in dep]

    @property
    def n_constraints(self) -> int:
        """Velocity constraints: no-slip rows and the velocity forms of the holonomic constraints."""
        return len(self.constraints) + len(self.holonomic_constraints)

    @property
    def is_spatial(self) -> bool:
        """Uses a 3-D feature (gravity field, holonomic constraint, support, spatial joint, rolling disc)."""
        return bool(self.gravity_field is not None or self.holonomic_constraints or self.supports or self.discs
                    or any(j.axis is not None for j in self.joints))

    def material_velocity(self, point: Point, body: str) -> Vector:
        """Velocity of the material point of ``body`` at ``point``: v_G + omega x (point - G)."""
        b = self.body_named(body)
        return self.velocity(b.masscenter) + b.frame.ang_vel_in(self.frame).cross(point.pos_from(b.masscenter))

    def constraint_velocity(self, c: NoSlip) -> sp.Expr:
        v = self.velocity(c.point) if c.geometric else self.material_velocity(c.point, c.body)
        return c.direction.dot(v)

    def speed_name(self, speed: Any) -> str:
        """The name of an independent speed: a coordinate's rate (``<coordinate>_d``) or a speed's name
        (a joint's body-frame speeds, e.g. ``root_joint_vx``, have no rate symbol)."""
        return speed if isinstance(speed, str) else f"{speed.args[0].func}_d"

    def speed_indices(self) -> tuple[list[int], list[int]]:
        """Indices in the speeds of the independent and of the dependent ones.

        Without constraints every speed is independent.
        """
        n = self.nv
        names = self.speed_names
        ind = [names.index(self.speed_name(v)) for v in self.independent_speeds] if self.n_constraints \
            else list(range(n))
        return ind, [i for i in range(n) if i not in ind]

    @property
    def param_symbols(self) -> list[sp.Symbol]:
        return [p.symbol for p in self.parameters]

    @property
    def defaults(self) -> dict:
        return {p.symbol: p.default for p in self.parameters}

    @property
    def inertial(self) -> ReferenceFrame:
        """The inertial frame (a clear error when :meth:`inertial_frame` was not called)."""
        if self.frame is None:
            raise ModelError(f"model {self.name!r}: no inertial frame; call md.inertial_frame() first")
        return self.frame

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
        exprs = [self.constraint_velocity(c) for c in self.constraints]
        if not exprs:
            return sp.zeros(0, len(self.q))  # SymPy rows are in the coordinates' rates (plain models only)
        return sp.Matrix(exprs).jacobian(self.qd)

    def inertia_matrix(self, b: Body) -> sp.Matrix | None:
        """The central inertia of ``b`` in the frame its dyadic is written in (its own frame when
        written in several): principal moments and positive semi-definiteness do not depend on the
        frame, and no rotation is composed (None when it depends on the coordinates)."""
        I = _inertia_matrix(b.inertia, b.frame)
        if I.atoms(AppliedUndef) or I.has(T):
            return None
        return I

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
        n, m = self.nv, self.n_constraints
        self.layout()  # each joint's coordinates together
        if m >= n:
            raise ModelError(f"{where}: {m} constraints for {n} speeds leave no motion (need fewer constraints than speeds)")
        if m and len(self.independent_speeds) != n - m:
            raise ModelError(f"{where}: {len(self.independent_speeds)} independent speeds declared, "
                             f"but {n} speeds and {m} constraints leave {n - m}")
        for p in self.parameters:
            if not sp.Float(p.default).is_finite:
                raise ModelError(f"{where}: parameter {p.name!r} default {p.default} is not finite")
            if not p.domain.contains(sp.Float(p.default)):
                raise ModelError(f"{where}: parameter {p.name!r} default {p.default:g} {p.unit} lies outside its "
                                 f"domain {domain_text(p.domain)}")
        for b in self.bodies:
            mass = float(sp.sympify(b.mass).xreplace(self.defaults))
            if not mass >= 0:
                raise ModelError(f"{where}: body {b.name!r} has a negative mass {mass} at the default parameters")
        self._check_massless()
        self._check_names()
        self._check_partition()
        self._check_symbols()
        self._check_spatial()

    def massless(self, b: Body) -> bool:
        """Zero mass at the default parameters: a frame between joints (its inertia must vanish too)."""
        return float(sp.sympify(b.mass).xreplace(self.defaults)) == 0

    def _check_massless(self) -> None:
        """A massless body is a frame between joints: no inertia of its own, and some body with mass
        hangs below it, else the coordinates of its joint carry no inertia and M is singular."""
        where = f"model {self.name!r}"
        massless = {b.name for b in self.bodies if self.massless(b)}
        for name in sorted(massless):
            I = self.inertia_matrix(self.body_named(name))
            if I is None or any(float(sp.sympify(e).xreplace(self.defaults)) != 0 for e in I):
                raise ModelError(f"{where}: body {name!r} has no mass but a rotational inertia at the default "
                                 "parameters; a massless frame has neither")
        children: dict[str, list[str]] = {}
        for j in self.joints:
            children.setdefault(j.parent, []).append(j.child)

        def carries_mass(body: str, seen: frozenset = frozenset()) -> bool:
            return body not in massless or any(carries_mass(c, seen | {body}) for c in children.get(body, [])
                                               if c not in seen)

        for name in sorted(massless):
            if not carries_mass(name):
                raise ModelError(f"{where}: body {name!r} has no mass and no body with mass hangs from it (a massless "
                                 "leaf of the kinematic tree): the coordinates that move it carry no inertia, so the "
                                 "mass matrix would be singular; give it a mass and an inertia, or remove it")

    def _check_spatial(self) -> None:
        """Holonomic constraints, inertia dyadics and wheels that can be derived (see ``validate``)."""
        where = f"model {self.name!r}"
        dep = self.dependent_coordinates
        for h in self.holonomic_constraints:
            if h.dependent not in self.q:
                raise ModelError(f"{where}: holonomic constraint {h.name!r} names {h.dependent} as its dependent "
                                 f"coordinate, which is not one of {self.q}")
            if dep.count(h.dependent) > 1:
                raise ModelError(f"{where}: coordinate {h.dependent} is the dependent coordinate of two holonomic "
                                 "constraints; each constraint fixes its own coordinate")
            if self.qd[self.q.index(h.dependent)] in self.independent_speeds:
                raise ModelError(f"{where}: holonomic constraint {h.name!r} fixes {h.dependent}, so its rate "
                                 "cannot be an independent speed")
            if h.expr.atoms(sp.Derivative) or T in h.expr.xreplace({qi: sp.Dummy() for qi in self.q}).free_symbols:
                raise ModelError(f"{where}: holonomic constraint {h.name!r} must be a position equation f(q) = 0 "
                                 "(no speeds, no explicit time)")
        for b in self.bodies:
            I = self.inertia_matrix(b)
            if I is None:
                continue  # the inertia depends on the coordinates; the mass-matrix check catches trouble
            moments = physical_inertia_violation(np.array(I.subs(self.defaults).evalf(), dtype=float),
                                                 planar=is_planar_inertia(I))
            if moments is not None:
                raise ModelError(f"{where}: the inertia of body {b.name!r} is not physical at the default parameters "
                                 f"(principal moments {', '.join(f'{e:.4g}' for e in moments)}: each must be >= 0 and "
                                 "at most the sum of the other two); check the moments, the products of inertia and "
                                 "their sign convention (tensor entries)")
        for disc in self.discs:
            frame = self.body_named(disc.body).frame
            drift = disc.axis.dt(frame).to_matrix(frame)
            if not all(_vanishes(e) for e in drift):
                raise ModelError(f"{where}: rolling disc {disc.name!r}: the axis {disc.axis} is not fixed in body "
                                 f"{disc.body!r} (its frame {frame}); give the axis as a vector of the wheel's "
                                 "frame or of a frame it spins about")

    def _check_names(self) -> None:
        """Parameter, input and voltage names must not collide with the symbols the methods create."""
        where = f"model {self.name!r}"
        coords = [str(c.func) for c in self.q]
        derived = set(coords) | {f"{c}_d" for c in coords} | {f"{c}_dd" for c in coords}
        derived |= {f"lam{i + 1}" for i in range(self.n_constraints)}
        derived |= {f"{j.name}_{a}" for j in self.joints for a in ("Rx", "Ry", "Rz", "M1", "M2")}
        derived |= {s.name for s in self.supports}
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
                + [("joint", j.child) for j in self.joints] + [("support", s.body) for s in self.supports] \
                + [("rolling disc", dk.body) for dk in self.discs]:
            if body not in bodies:
                raise ModelError(f"{where}: a {what} refers to body {body!r}; bodies: {', '.join(sorted(bodies))}")
        speeds = self.speed_names
        bad = [v for v in self.independent_speeds if (v not in speeds if isinstance(v, str) else v not in self.qd)]
        if bad:
            raise ModelError(f"{where}: independent speeds {bad} are neither rates of the coordinates {coords} nor "
                             f"speeds {speeds}")

    def _check_partition(self) -> None:
        if self.partition is None:
            return
        if self.groups:
            raise ModelError(f"model {self.name!r}: a partition q1 / q2 splits plain coordinates, but joints "
                             f"{[g.joint for g in self.groups]} have quaternion (or cos, sin) coordinates; use the "
                             "state-feedback loop (runtime.state_feedback) for such a model")
        q1, q2 = list(self.partition.q1), list(self.partition.q2)
        if sorted(map(str, q1 + q2)) != sorted(map(str, self.q)) or set(q1) & set(q2):
            raise ModelError(f"model {self.name!r}: partition q1 {q1} / q2 {q2} must split the coordinates {self.q}")

    def _check_symbols(self) -> None:
        """Every symbol of the description is a parameter, an input, a motor voltage or a coordinate.

        Only the small pieces the model file wrote are read: each frame's orientation relative to
        the frame it was oriented from, each point's offset from the point it was located from,
        masses, inertia entries and load components in the frames they are written in, constraint
        directions, outputs. Nothing is composed into the inertial frame, so the cost grows with
        the size of the description, not with the depth of the kinematic tree.
        """
        known = set(self.param_symbols) | set(self.inputs) | {m.voltage for m in self.motors} | {T}
        dyn = set(self.q)
        frames: dict = {}  # frame -> what first referred to it (for the error message)
        offsets: set = set()  # points whose offset from the point they were located from is checked

        def check(expr, what: str) -> None:
            expr = sp.sympify(expr)
            unknown = (expr.free_symbols - known) | {f for f in expr.atoms(AppliedUndef) if f not in dyn}
            if unknown:
                names = ", ".join(sorted(str(s) for s in unknown))
                raise ModelError(f"model {self.name!r}: {what} uses undefined symbol(s) {names} "
                                 "(declare them as parameters, inputs or coordinates)")

        def vector(vec, what: str) -> None:
            for comps, frame in Vector(vec).args if not isinstance(vec, Vector) else vec.args:
                frames.setdefault(frame, what)
                check(comps, what)

        origin = self.origin
        if origin is None:
            raise ModelError(f"model {self.name!r}: no inertial frame declared")
        towards_origin = _towards(origin, "_pos_dict")  # point -> the point it was located from

        def point(pt: Point, what: str) -> None:
            if pt not in towards_origin:
                raise ModelError(f"model {self.name!r}: {what}: point {pt.name} is not located relative to the "
                                 f"origin {origin.name}")
            while pt is not origin and pt not in offsets:  # up to a point checked from another one
                offsets.add(pt)
                b = towards_origin[pt]
                vector(pt._pos_dict[b], f"{what} (offset of point {pt.name} from {b.name})")
                pt = b

        for b in self.bodies:
            check(b.mass, f"mass of body {b.name!r}")
            frames.setdefault(b.frame, f"body {b.name!r}")
            for coef, v1, v2 in b.inertia.args:
                frames.setdefault(v1.args[0][1], f"inertia of body {b.name!r}")
                frames.setdefault(v2.args[0][1], f"inertia of body {b.name!r}")
                check(coef, f"inertia of body {b.name!r}")
            point(b.masscenter, f"position of body {b.name!r}")
        for ld in self.loads:
            vector(ld.vector, f"a load on body {ld.body!r}")
            if isinstance(ld, Force):
                point(ld.point, f"the point of a load on body {ld.body!r}")
        for c in self.constraints:
            vector(c.direction, f"constraint {c.name!r}")
            point(c.point, f"constraint {c.name!r}")
        for h in self.holonomic_constraints:
            check(h.expr, f"holonomic constraint {h.name!r}")
            if h.reaction is not None:
                point(h.reaction[0], f"the reaction of holonomic constraint {h.name!r}")
                vector(h.reaction[1], f"the reaction of holonomic constraint {h.name!r}")
        for j in self.joints:
            point(j.point, f"joint {j.name!r}")
            if j.axis is not None:
                vector(j.axis, f"the axis of joint {j.name!r}")
        for sup in self.supports:
            point(sup.point, f"support {sup.name!r}")
            vector(sup.direction, f"support {sup.name!r}")
        if self.gravity_field is not None:
            vector(self.gravity_field, "the gravity field")
        for mt in self.motors:
            for fld in ("rate", "torque_per_input", "N", "k_T", "k_E", "R_a", "J", "f_V"):
                check(getattr(mt, fld), f"{fld} of motor {mt.name!r}")
        for name, e in self.outputs.items():
            check(e, f"output {name!r}")
        self._check_frames(frames, check)

    def _check_frames(self, frames: dict, check) -> None:
        """Each frame's orientation (and relative angular velocity) towards the inertial frame,
        one adjacent pair at a time, as the model file wrote them."""
        N = self.inertial
        towards_n = _towards(N, "_dcm_dict")  # frame -> the frame it was oriented from
        seen: set = set()
        for frame, what in frames.items():
            if frame not in towards_n:
                raise ModelError(f"model {self.name!r}: {what}: frame {frame.name} is not oriented relative to the "
                                 f"inertial frame {N.name}")
            while frame is not N and frame not in seen:  # up to a frame checked from another one
                seen.add(frame)
                b = towards_n[frame]
                where = f"the orientation of frame {frame.name} relative to {b.name} ({what})"
                check(frame._dcm_dict[b], where)
                if b in frame._ang_vel_dict:
                    for comps, _ in frame._ang_vel_dict[b].args:
                        check(comps, where)
                frame = b


def _towards(root, links: str) -> dict:
    """Breadth-first tree of SymPy points (``_pos_dict``) or frames (``_dcm_dict``) from ``root``:
    each reachable node -> its neighbour one step closer to ``root`` (the shortest chain, as SymPy's
    own ``pos_from``/``dcm`` take it)."""
    parent = {root: None}
    queue = [root]
    for node in queue:
        for nb in getattr(node, links):
            if nb not in parent:
                parent[nb] = node
                queue.append(nb)
    return parent


def _inertia_matrix(dy: Dyadic, fallback: ReferenceFrame) -> sp.Matrix:
    """A dyadic's matrix in the one frame its terms are written in (no rotation composed), else in
    ``fallback``."""
    written = {v.args[0][1] for _, v1, v2 in dy.args for v in (v1, v2)}
    if len(written) != 1:
        return dy.to_matrix(fallback)
    out = sp.zeros(3, 3)
    for coef, v1, v2 in dy.args:
        i, j = (list(v.args[0][0]).index(1) for v in (v1, v2))
        out[i, j] += coef
    return out


INERTIA_TOL = 32 * float(np.finfo(float).eps)  # on the triangle margins relative to the trace


def is_planar_inertia(I: sp.Matrix) -> bool:
    """Only ``I_zz`` given (``md.body(..., izz=...)``): the planar form, whose other moments the
    model leaves unsaid."""
    return all(sp.sympify(I[i, j]) == 0 for i in range(3) for j in range(3) if (i, j) != (2, 2))


def physical_inertia_violation(I: np.ndarray, planar: bool = False) -> list[float] | None:
    """The principal moments of a central inertia that no mass distribution has, else None.

    Physical: positive semi-definite and each principal moment at most the sum of the other
    two (``I_x + I_y >= I_z``, ...). A planar inertia (:func:`is_planar_inertia`) needs
    ``I_zz >= 0`` only.
    """
    if planar:
        return None if I[2, 2] >= 0 else [float(I[2, 2])]
    moments = np.linalg.eigvalsh((I + I.T) / 2)
    scale = max(float(moments.sum()), float(np.finfo(float).tiny))
    if moments[0] < -INERTIA_TOL * scale or moments[2] - moments[0] - moments[1] > INERTIA_TOL * scale:
        return [float(e) for e in moments]
    return None


def _unit(v: Vector, where: str) -> Vector:
    """``v`` as a unit vector (efforts and coordinates are per unit of the axis)."""
    if _vanishes(v.magnitude()):
        raise ModelError(f"{where}: the axis is the zero vector")
    return v if _is_unit(v) else v.normalize()


def _is_unit(v: Vector) -> bool:
    return sp.simplify(v.magnitude() - 1) == 0


def _vanishes(expr) -> bool:
    """True when ``expr`` is zero: structurally, or numerically at a few random arguments."""
    expr = sp.sympify(expr)
    if expr == 0:
        return True
    dyn = sorted(expr.atoms(AppliedUndef), key=str)
    ders = sorted(expr.atoms(sp.Derivative), key=str)
    plain = {d: sp.Symbol(f"_d{i}") for i, d in enumerate(ders)}
    plain.update({f: sp.Symbol(f"_q{i}") for i, f in enumerate(dyn)})
    e = expr.xreplace(plain)
    syms = sorted(e.free_symbols, key=str)
    import random

    rnd = random.Random(7)
    for _ in range(3):
        val = complex(e.xreplace({s: sp.Float(rnd.uniform(0.3, 1.7)) for s in syms}).evalf())
        if abs(val) > 1e-12:
            return False
    return True
