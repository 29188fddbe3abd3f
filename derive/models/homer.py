"""HOMER: three-caster omnidirectional base (thesis 001, spec/homer.md).

Frames (eqs. 2.5-2.6, direction-cosine reading): inertial N (n3 up); main body B turned by
psi about n3, so b1 = cos(psi) n1 + sin(psi) n2; caster C_i turned by theta_i relative to B,
so c1_i = cos(psi + theta_i) n1 + sin(psi + theta_i) n2 and c2_i = n3 x c1_i. The body centre
O (its mass centre) is at (x, y). Caster i is pinned to B at P_i = O + R (cos phi_i b1 +
sin phi_i b2), where its mass centre also lies. No side slip at the axle midpoint
star_i = P_i - rho c1_i along c2_i (eq. 2.10); the multiplier is the ground's lateral force on
the caster in N along +c2_i. Wheels are massless; the inputs u = [F_R1, F_R2, F_R3, F_L1,
F_L2, F_L3] (eq. 2.23) are traction forces along +c1_i at the right (star_i - d c2_i) and
left (star_i + d c2_i) wheel centres. Each wheel has a geared DC motor (eqs. 2.40-2.43 with
errata H3-H5), used only as the inverse model of the voltage limiter (Ch. III.C).
"""

from __future__ import annotations

import math

import sympy as sp

from derive.model import Model, Partition, T


def build() -> Model:
    """The HOMER model description."""
    md = Model("homer", __doc__.splitlines()[0])
    P = md.parameter
    m1 = P("m1", 181.796185, "kg", "main body mass (500 lb total minus three casters)", "positive")
    m2 = P("m2", 15.0, "kg", "caster assembly mass, mass centre at the pivot", "positive")
    I_b = P("I", 32.7233133, "kg m^2", "main body inertia about O (solid cylinder, radius 0.60 m)", "positive")
    J = P("J", 0.190625, "kg m^2", "caster inertia about its pivot (brick 0.25 x 0.30 m)", "positive")
    R = P("R", 0.50, "m", "pivot radius", "positive")
    rho = P("rho", 0.0635, "m", "caster trail (pivot to axle midpoint)", "nonnegative")
    d = P("d", 0.1016, "m", "half wheel spacing (0: one wheel per caster)", "nonnegative")
    r = P("r", 0.0762, "m", "wheel radius (motor model only)", "positive")
    phis = [P(f"phi{i + 1}", val, "rad", f"angular position of pivot {i + 1} in the body frame")
            for i, val in enumerate((0.0, 2 * math.pi / 3, 4 * math.pi / 3))]
    K_e = P("K_e", 0.08671, "V s/rad", "back-EMF constant (9.08 V/kRPM, erratum H4)", "positive")
    K_t = P("K_t", 0.08672, "N m/A", "motor torque constant (12.28 oz-in/A)", "positive")
    R_c = P("R_c", 0.74, "ohm", "armature resistance", "positive")
    gear = P("gear", 7.0, "1", "reducer ratio", "positive")
    V_max = P("V_max", 24.0, "V", "motor voltage limit", "positive")

    x, y, psi, *thetas = md.coordinates("x y psi theta1 theta2 theta3", units="m m rad rad rad rad")
    md.independent_speeds = [x.diff(T), y.diff(T), psi.diff(T)]
    N, origin = md.inertial_frame("N")
    B = N.orientnew("B", "Axis", [psi, N.z])
    O = origin.locatenew("O_B", x * N.x + y * N.y)
    md.body("body", O, B, m1, izz=I_b)

    forces_R, forces_L = md.input("F_R1 F_R2 F_R3", units="N N N"), md.input("F_L1 F_L2 F_L3", units="N N N")
    for i, (theta, phi) in enumerate(zip(thetas, phis)):
        k = i + 1
        C = B.orientnew(f"C{k}", "Axis", [theta, B.z])
        pivot = O.locatenew(f"P{k}", R * (sp.cos(phi) * B.x + sp.sin(phi) * B.y))
        star = pivot.locatenew(f"star{k}", -rho * C.x)
        right = star.locatenew(f"W_R{k}", -d * C.y)
        left = star.locatenew(f"W_L{k}", d * C.y)
        md.body(f"caster{k}", pivot, C, m2, izz=J)
        md.joint(f"pivot{k}", "body", f"caster{k}", pivot)
        md.no_slip(f"lam{k}", star, C.y, f"caster{k}")  # eq. 2.10, lateral force along +c2_i
        for F, wheel, side in ((forces_R[i], right, "R"), (forces_L[i], left, "L")):
            md.force(wheel, F * C.x, f"caster{k}")
            # wheel-centre speed along c1_i (erratum H5: the signed component), = (D^T qd)_i
            rate = md.velocity(wheel).dot(C.x) / r
            md.dc_motor(name=f"motor_{side}{k}", drives=F, voltage=sp.Symbol(f"V_{side}{k}", real=True),
                        rate=rate, torque_per_input=r, N=gear, k_T=K_t, k_E=K_e, R_a=R_c,
                        J=sp.Integer(0), f_V=sp.Integer(0), dynamic=False)

    md.voltage_limit = V_max
    md.partition = Partition(q1=[x, y, psi], q2=list(thetas))
    md.crosscheck_parameters = [{"phi1": 0.2, "phi2": 2.3, "phi3": 4.0}]  # asymmetric: alpha, beta != 0
    return md
