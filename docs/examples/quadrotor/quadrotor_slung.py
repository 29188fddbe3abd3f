"""quadrotor_slung: a quadrotor carrying a load on a cable, hanging from a point below its mass centre.

Frames: inertial N (n3 up); body B of the quadrotor, turned from N by the z-y-x Euler angles
psi (yaw), theta (pitch), phi (roll). Coordinates: the body's mass centre G (x, y, z) in N,
the three angles, and the cable's swing: alpha about B.x, then beta about the turned y axis.
The cable hangs from H, a distance h below G along -B.z, and holds the load (a point mass m_L)
at its end, a distance ell from H.

Rotors 1-4 sit at l from G on B.x, B.y, -B.x, -B.y; rotor i pushes with T_i along B.z, and its
drag turns the body by -s_i k_tau T_i about B.z with spins s = (+1, -1, +1, -1).

The two swing joints are revolute joints in series (a universal joint) with a massless cross
between them. A spherical joint would not do for a point mass: the spin about the cable would
carry no inertia and the mass matrix would be singular.
"""

from __future__ import annotations

from derive.model import Linearization, Model, T

SPIN = (1, -1, 1, -1)


def build() -> Model:
    """The quadrotor_slung model description."""
    md = Model("quadrotor_slung", __doc__.splitlines()[0])
    P = md.parameter
    m = P("m", 1.2, "kg", "quadrotor mass", "positive")
    l = P("l", 0.2, "m", "arm length (mass centre to rotor axis)", "positive")
    Ixx = P("Ixx", 0.012, "kg m^2", "quadrotor moment of inertia about B.x", "positive")
    Iyy = P("Iyy", 0.012, "kg m^2", "quadrotor moment of inertia about B.y", "positive")
    Izz = P("Izz", 0.022, "kg m^2", "quadrotor moment of inertia about B.z", "positive")
    k_tau = P("k_tau", 0.016, "m", "rotor drag torque per unit thrust", "positive")
    h = P("h", 0.05, "m", "cable attachment H below the mass centre", "nonnegative")
    ell = P("ell", 0.6, "m", "cable length", "positive")
    m_L = P("m_L", 0.3, "kg", "load mass", "positive")
    g = P("g", 9.81, "m/s^2", "gravity (along -N.z)", "positive")

    x, y, z, psi, theta, phi, alpha, beta = md.coordinates(
        "x y z psi theta phi alpha beta", units="m m m rad rad rad rad rad")
    N, O = md.inertial_frame("N")
    B = N.orientnew("B", "Body", [psi, theta, phi], "ZYX")
    G = O.locatenew("G", x * N.x + y * N.y + z * N.z)
    md.body("body", G, B, m, ixx=Ixx, iyy=Iyy, izz=Izz)
    md.gravity(-g * N.z)

    H = G.locatenew("H", -h * B.z)
    J = md.revolute("swing_x", "body", "joint_link", B, H, B.x, alpha, actuated=False)
    md.body("joint_link", H, J, 0)  # the massless cross of the universal joint
    C = md.revolute("swing_y", "joint_link", "load", J, H, J.y, beta, actuated=False)
    md.body("load", H.locatenew("L", -ell * C.z), C, m_L)

    thrusts = md.input("T1 T2 T3 T4", units="N N N N")
    for i, (Ti, arm, s) in enumerate(zip(thrusts, (B.x, B.y, -B.x, -B.y), SPIN), start=1):
        md.force(G.locatenew(f"R{i}", l * arm), Ti * B.z, "body")
        md.torque(-s * k_tau * Ti * B.z, "body")

    qs = [x, y, z, psi, theta, phi, alpha, beta]
    md.linearization = Linearization(states=qs + [q.diff(T) for q in qs],
                                     nominal={**{q: 0 for q in qs}, **{q.diff(T): 0 for q in qs}})
    return md
