"""A quadrotor: one rigid body, four rotor thrusts along its z axis, their drag torques, gravity.

Coordinates (minimal, until a free joint with a quaternion replaces them): the mass centre's
position ``x, y, z`` in the inertial frame N (z up) and the body-fixed z-y-x Euler angles
``psi`` (yaw), ``theta`` (pitch), ``phi`` (roll) of the body frame B. The rotors sit at ``l``
from the mass centre on B.x (1), B.y (2), -B.x (3), -B.y (4); rotor ``i`` pushes with ``T_i``
along B.z and its drag turns the body by ``-s_i k_tau T_i`` about B.z, with spin directions
``s = (+1, -1, +1, -1)`` (the inputs are the thrusts; a yaw torque is a thrust difference).
Hover: every thrust ``m g / 4``, the only steady state with level attitude.
"""

from __future__ import annotations

from derive.model import Linearization, Model, T

SPIN = (1, -1, 1, -1)


def _rigid_body(md: Model, B, G) -> None:
    """Parameters, the body at its mass centre G in frame B, gravity, and the four rotors."""
    P = md.parameter
    m = P("m", 1.2, "kg", "mass", "positive")
    l = P("l", 0.2, "m", "arm length (mass centre to rotor axis)", "positive")
    Ixx = P("Ixx", 0.012, "kg m^2", "moment of inertia about B.x", "positive")
    Iyy = P("Iyy", 0.012, "kg m^2", "moment of inertia about B.y", "positive")
    Izz = P("Izz", 0.022, "kg m^2", "moment of inertia about B.z", "positive")
    k_tau = P("k_tau", 0.016, "m", "rotor drag torque per unit thrust", "positive")
    g = P("g", 9.81, "m/s^2", "gravity (along -N.z)", "positive")
    md.body("body", G, B, m, ixx=Ixx, iyy=Iyy, izz=Izz)
    md.gravity(-g * md.inertial.z)
    thrusts = md.input("T1 T2 T3 T4", units="N N N N")
    for Ti, arm, s in zip(thrusts, (B.x, B.y, -B.x, -B.y), SPIN):
        md.force(G.locatenew(f"R{len(md.loads)}", l * arm), Ti * B.z, "body")
        md.torque(-s * k_tau * Ti * B.z, "body")


def build(name: str = "quadrotor") -> Model:
    """The quadrotor description, linearized about hover at the origin (nominal inputs solved)."""
    md = Model(name, "quadrotor: rigid body with four rotor thrusts and their drag torques")
    x, y, z, psi, theta, phi = md.coordinates("x y z psi theta phi", units="m m m rad rad rad")
    N, O = md.inertial_frame("N")
    B = N.orientnew("B", "Body", [psi, theta, phi], "ZYX")
    _rigid_body(md, B, O.locatenew("G", x * N.x + y * N.y + z * N.z))
    for name_, expr in (("x", x), ("y", y), ("z", z)):
        md.output(f"pos_{name_}", expr, "position")
    qs = [x, y, z, psi, theta, phi]
    md.linearization = Linearization(
        states=qs + [q.diff(T) for q in qs],
        nominal={**{q: 0 for q in qs}, **{q.diff(T): 0 for q in qs}},
        outputs={"H_pos": ["pos_x", "pos_y", "pos_z"]},
    )
    return md


def build_free(name: str = "quadrotor_free") -> Model:
    """The same quadrotor on a free joint: position and unit quaternion, body-frame speeds (no
    Euler-angle singularity; linearized at run time, in the tangent space)."""
    md = Model(name, "quadrotor on a free joint: four rotor thrusts and their drag torques")
    md.inertial_frame("N")
    B, G = md.free("base", "body")  # the origin at the mass centre
    _rigid_body(md, B, G)
    return md
