"""Whipple bicycle: the benchmark of Meijaard, Papadopoulos, Ruina and Schwab (2007).

Four rigid bodies: rear wheel R, rear frame B (with the rider), front frame H (fork and
handlebar), front wheel F; knife-edge wheels rolling without slip on level ground. Axes as in
the paper: x forward, y to the right, z down; gravity g along +z.

Frames: yaw psi about N.z, roll phi about the yawed x axis, pitch theta about the rolled y
axis gives the rear frame B, whose z axis is the steer axis (so theta = lambda when upright);
B0 is B turned back by lambda, the paper's rear-frame axes; the front frame H turns by the
steer angle delta about B.z (H0 the paper's axes for it); each wheel spins about its frame's
y axis. Coordinates [x, y] are the rear contact point; the pitch theta is the dependent
coordinate of the front wheel's ground contact (holonomic). Independent speeds: roll, rear
wheel and steer rates. Inputs: lean torque T_phi on the rear frame (against the ground, about
the roll axis) and steer torque T_delta between rear and front frames.
"""

from __future__ import annotations

import math

from sympy.physics.mechanics import inertia

from derive.model import Linearization, Model, T


def build() -> Model:
    """The Whipple bicycle description with the benchmark parameters (Table 1) as defaults."""
    md = Model("whipple", __doc__.splitlines()[0])
    P = md.parameter
    w = P("w", 1.02, "m", "wheel base", "positive")
    c = P("c", 0.08, "m", "trail")
    lam = P("lambda", math.pi / 10, "rad", "steer axis tilt (from vertical, top leaning back)")
    g = P("g", 9.81, "m/s^2", "gravity")
    v = P("v", 5.0, "m/s", "forward speed of the nominal (upright, straight) motion")
    r_R = P("r_R", 0.3, "m", "rear wheel radius", "positive")
    m_R = P("m_R", 2.0, "kg", "rear wheel mass", "positive")
    I_Rxx = P("I_Rxx", 0.0603, "kg m^2", "rear wheel moment of inertia about a diameter", "positive")
    I_Ryy = P("I_Ryy", 0.12, "kg m^2", "rear wheel moment of inertia about the axle", "positive")
    x_B = P("x_B", 0.3, "m", "rear frame mass centre, forward of the rear contact")
    z_B = P("z_B", -0.9, "m", "rear frame mass centre, z (down) from the ground")
    m_B = P("m_B", 85.0, "kg", "rear frame mass (with rider)", "positive")
    I_Bxx = P("I_Bxx", 9.2, "kg m^2", "rear frame inertia xx (paper axes, about its mass centre)", "positive")
    I_Byy = P("I_Byy", 11.0, "kg m^2", "rear frame inertia yy", "positive")
    I_Bzz = P("I_Bzz", 2.8, "kg m^2", "rear frame inertia zz", "positive")
    I_Bxz = P("I_Bxz", 2.4, "kg m^2", "rear frame inertia tensor entry xz")
    x_H = P("x_H", 0.9, "m", "front frame mass centre, forward of the rear contact")
    z_H = P("z_H", -0.7, "m", "front frame mass centre, z (down) from the ground")
    m_H = P("m_H", 4.0, "kg", "front frame mass", "positive")
    I_Hxx = P("I_Hxx", 0.05892, "kg m^2", "front frame inertia xx (paper axes, about its mass centre)", "positive")
    I_Hyy = P("I_Hyy", 0.06, "kg m^2", "front frame inertia yy", "positive")
    I_Hzz = P("I_Hzz", 0.00708, "kg m^2", "front frame inertia zz", "positive")
    I_Hxz = P("I_Hxz", -0.00756, "kg m^2", "front frame inertia tensor entry xz")
    r_F = P("r_F", 0.35, "m", "front wheel radius", "positive")
    m_F = P("m_F", 3.0, "kg", "front wheel mass", "positive")
    I_Fxx = P("I_Fxx", 0.1405, "kg m^2", "front wheel moment of inertia about a diameter", "positive")
    I_Fyy = P("I_Fyy", 0.28, "kg m^2", "front wheel moment of inertia about the axle", "positive")

    x, y, psi, phi, theta, th_R, delta, th_F = md.coordinates("x y psi phi theta th_R delta th_F", units="m m rad rad rad rad rad rad")
    md.independent_speeds = [phi.diff(T), th_R.diff(T), delta.diff(T)]
    N, O = md.inertial_frame("N")
    md.gravity(g * N.z)

    Y = N.orientnew("Y", "Axis", [psi, N.z])
    R = Y.orientnew("R", "Axis", [phi, Y.x])
    B = R.orientnew("B", "Axis", [theta, R.y])  # B.z is the steer axis
    B0 = B.orientnew("B0", "Axis", [-lam, B.y])  # the paper's rear-frame axes
    W_R = B.orientnew("W_R", "Axis", [th_R, B.y])
    H = B.orientnew("H", "Axis", [delta, B.z])
    H0 = H.orientnew("H0", "Axis", [-lam, H.y])  # the paper's front-frame axes
    W_F = H.orientnew("W_F", "Axis", [th_F, H.y])

    contact_R = O.locatenew("P_R", x * N.x + y * N.y)
    hub_R = contact_R.locatenew("C_R", -md.disc_contact_offset(B.y, r_R, N.z))
    G_B = hub_R.locatenew("G_B", x_B * B0.x + (z_B + r_R) * B0.z)
    steer = hub_R.locatenew("S", (w + c) * B0.x + r_R * B0.z)  # where the steer axis meets the ground, upright
    hub_F = steer.locatenew("C_F", -c * H0.x - r_F * H0.z)
    G_H = steer.locatenew("G_H", (x_H - w - c) * H0.x + z_H * H0.z)

    md.body("rear_wheel", hub_R, W_R, m_R, inertia_dyadic=inertia(W_R, I_Rxx, I_Ryy, I_Rxx))
    md.body("rear_frame", G_B, B, m_B, inertia_dyadic=inertia(B0, I_Bxx, I_Byy, I_Bzz, 0, 0, I_Bxz))
    md.body("front_frame", G_H, H, m_H, inertia_dyadic=inertia(H0, I_Hxx, I_Hyy, I_Hzz, 0, 0, I_Hxz))
    md.body("front_wheel", hub_F, W_F, m_F, inertia_dyadic=inertia(W_F, I_Fxx, I_Fyy, I_Fxx))
    md.joint("rear_hub", "rear_frame", "rear_wheel", hub_R, axis=B.y)
    md.joint("steer", "rear_frame", "front_frame", steer, axis=B.z)
    md.joint("front_hub", "front_frame", "front_wheel", hub_F, axis=H.y)

    md.rolling_disc("rear", "rear_wheel", hub_R, B.y, r_R)  # placed on the ground by x, y
    md.rolling_disc("front", "front_wheel", hub_F, H.y, r_F, dependent=theta)

    T_phi, T_delta = md.input("T_phi T_delta", units=["N m", "N m"])
    md.torque(T_phi * Y.x, "rear_frame")
    md.torque(T_delta * B.z, "front_frame")
    md.torque(-T_delta * B.z, "rear_frame")

    md.linearization = Linearization(
        states=[phi, delta, phi.diff(T), delta.diff(T)],
        nominal={x: v * T, y: 0, psi: 0, phi: 0, theta: lam, th_R: -v * T / r_R, delta: 0, th_F: -v * T / r_F,
                 x.diff(T): v, y.diff(T): 0, psi.diff(T): 0, phi.diff(T): 0, theta.diff(T): 0,
                 th_R.diff(T): -v / r_R, delta.diff(T): 0, th_F.diff(T): -v / r_F},
        nominal_inputs={T_phi: 0, T_delta: 0},
        second_order={"name": "benchmark_matrices", "speed": v, "gravity": g},
    )
    md.crosscheck_spread = 1.0  # rad and m: upright-ish configurations, where the contact geometry is regular
    return md
