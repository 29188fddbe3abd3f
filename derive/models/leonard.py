"""Leonard: GPS-guided differential-drive ground vehicle (thesis 000, spec/leonard.md).

Frames (eq. 4): inertial I (i1 East, i2 North, i3 up); body S with s2 forward and s1 to the
right, heading phi clockwise from North, so S is I turned by -phi about i3. Coordinates are
the control point C (x, y) and phi (Appendix C). Points lie on the body axis at signed
distances L_A (axle midpoint A), L_B (mass centre B*), L_S (GPS antenna) from C.
One no-slip constraint at A along s1 (eq. 21) whose reaction is F_N (eq. 13). Wheels are
massless; their torques C_R, C_L act as traction forces C/R along s2 at the wheel contacts.
Each wheel has a DC motor with reducer (eqs. 49-74), used for the voltage-input model.
"""

from __future__ import annotations

import sympy as sp

from derive.model import Linearization, Model, T


def build() -> Model:
    """The Leonard model description."""
    md = Model("leonard", __doc__.splitlines()[0])
    P = md.parameter
    m = P("m", 82.74, "kg", "vehicle mass (Table 3.4)", "positive")
    L = P("L", 0.8128, "m", "body length", "positive")
    W = P("W", 0.6096, "m", "track (distance between the wheels)", "positive")
    R = P("R", 0.127, "m", "wheel radius", "positive")
    L_A = P("L_A", 0.2032, "m", "signed distance from C to the axle midpoint A")
    L_B = P("L_B", 0.4064, "m", "signed distance from C to the mass centre B*")
    L_S = P("L_S", 0.4064, "m", "signed distance from C to the GPS antenna S")
    # Erratum L9 (ours): Table 3.4 prints "9.7401 mph = 1.3542 m/s"; 9.7401 mph is 4.3542 m/s, the
    # 10 mph requirement (Ch. II) and the value that reproduces Table 4.1's x-dot column.
    V = P("V", 4.3542, "m/s", "nominal speed along y (9.7401 mph, erratum L9); negative for backward motion")
    R_a = P("R_a", 0.28, "ohm", "armature resistance", "positive")
    k_T = P("k_T", 0.215, "N m/A", "motor torque constant", "positive")
    # Erratum L1: 1.344 is the datasheet's 22.4 V/krpm per rev/s; SI would be 0.2139 V s/rad.
    k_E = P("k_E", 1.344, "V s/rad", "back-EMF constant as printed (erratum L1)", "positive")
    J = P("J", 2.33e-4, "kg m^2", "rotor inertia (erratum L8)", "nonnegative")
    f_V = P("f_V", 0.003, "N m s/rad", "viscous friction at the motor shaft", "nonnegative")
    N = P("N", 3.2727, "1", "reducer ratio", "positive")

    x, y, phi = md.coordinates("x y phi", units="m m rad")
    md.independent_speeds = [y.diff(T), phi.diff(T)]  # Kane's choice in Appendix C
    I, O = md.inertial_frame("I")
    S = I.orientnew("S", "Axis", [-phi, I.z])  # s1 = cos(phi) i1 - sin(phi) i2, s2 = sin(phi) i1 + cos(phi) i2

    C = O.locatenew("C", x * I.x + y * I.y)
    A = C.locatenew("A", L_A * S.y)
    B = C.locatenew("B", L_B * S.y)
    antenna = C.locatenew("S", L_S * S.y)
    right = A.locatenew("P_R", W / 2 * S.x)
    left = A.locatenew("P_L", -W / 2 * S.x)

    md.body("body", B, S, m, izz=m * (L**2 + W**2) / 12)  # eq. 9
    md.no_slip("F_N", A, S.x, "body")  # eq. 21; reaction F_N along s1 (eq. 13)

    C_R, C_L = md.input("C_R C_L", units=["N m", "N m"])
    md.force(right, C_R / R * S.y, "body")
    md.force(left, C_L / R * S.y, "body")

    # Wheel rates from rolling (eqs. 22, 28): w R = forward speed of the wheel centre.
    omega_R = md.velocity(right).dot(S.y) / R
    omega_L = md.velocity(left).dot(S.y) / R
    u_R, u_L = sp.symbols("u_R u_L", real=True)
    for drives, volt, rate, name in ((C_R, u_R, omega_R, "motor_R"), (C_L, u_L, omega_L, "motor_L")):
        md.dc_motor(name=name, drives=drives, voltage=volt, rate=rate, torque_per_input=sp.Integer(1),
                    N=N, k_T=k_T, k_E=k_E, R_a=R_a, J=J, f_V=f_V, dynamic=True)

    pos = antenna.pos_from(O)
    md.output("x_s", pos.dot(I.x), group="sensor")  # eq. 31
    md.output("y_s", pos.dot(I.y), group="sensor")  # eq. 32
    md.output("omega_L", omega_L, group="wheel_rates")
    md.output("omega_R", omega_R, group="wheel_rates")

    # Straight line along y at speed V (eqs. 33-42), states [ydot, phidot, x, y, phi].
    md.linearization = Linearization(
        states=[y.diff(T), phi.diff(T), x, y, phi],
        nominal={x: 0, y: V * T, phi: 0, x.diff(T): 0, y.diff(T): V, phi.diff(T): 0},
        outputs={"H_gps": ["x_s", "y_s"], "H_enc": ["x_s", "y_s", "omega_L", "omega_R"]},
    )
    md.aliases = {"constraint_force": "multipliers"}
    return md
