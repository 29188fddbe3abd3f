"""Generic 3-D features on a small model: a thin disc rolling on the ground.

Full inertia dyadics, a gravity field, a holonomic constraint with a named dependent
coordinate, the rolling-disc helper (material contact point) and 3-D Newton-Euler, checked
against each other and against the disc's closed-form critical speed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp
from sympy.physics.mechanics import inertia

import runtime
from derive.emit import write
from derive.model import Linearization, Model, ModelError, T
from derive.pipeline import derive


def disc(holonomic: bool = False, products: bool = False, linearize: bool = False) -> Model:
    """A thin wheel: contact point (x, y) as coordinates, or its centre (x, y, z) with the contact height
    as a holonomic constraint fixing z. Axial inertia C, diametral A (free parameters)."""
    md = Model("disc_h" if holonomic else "disc")
    r = md.parameter("r", 0.3, "m", "radius")
    m = md.parameter("m", 2.0, "kg", "mass")
    g = md.parameter("g", 9.81, "m/s^2", "gravity")
    A = md.parameter("A", 0.06, "kg m^2", "diametral moment of inertia (C <= 2 A: a physical wheel)")
    C = md.parameter("C", 0.11, "kg m^2", "axial moment of inertia")
    v = md.parameter("v", 2.0, "m/s", "nominal rolling speed")
    if holonomic:
        x, y, z, psi, phi, th = md.coordinates("x y z psi phi th")
    else:
        x, y, psi, phi, th = md.coordinates("x y psi phi th")
    md.independent_speeds = [psi.diff(T), phi.diff(T), th.diff(T)]
    N, O = md.inertial_frame("N")
    md.gravity(g * N.z)  # z down
    Y = N.orientnew("Y", "Axis", [psi, N.z])
    R = Y.orientnew("R", "Axis", [phi, Y.x])
    W = R.orientnew("W", "Axis", [th, R.y])
    if holonomic:
        centre = O.locatenew("C", x * N.x + y * N.y + z * N.z)
    else:
        centre = O.locatenew("P", x * N.x + y * N.y).locatenew("C", -md.disc_contact_offset(R.y, r, N.z))
    if products:  # an unbalanced wheel, given by its six tensor entries
        k = md.parameter("k", 0.004, "kg m^2", "product of inertia (tensor entry xz)")
        md.body("wheel", centre, W, m, ixx=A, iyy=C, izz=A, izx=k)
    else:
        md.body("wheel", centre, W, m, inertia_dyadic=inertia(W, A, C, A))
    md.rolling_disc("wheel", "wheel", centre, R.y, r, dependent=z if holonomic else None)
    (tau,) = md.input("tau")
    md.torque(tau * R.y, "wheel")
    if linearize:
        nominal = {x: v * T, y: 0, psi: 0, phi: 0, th: -v * T / r, x.diff(T): v, y.diff(T): 0, psi.diff(T): 0,
                   phi.diff(T): 0, th.diff(T): -v / r}
        if holonomic:
            nominal.update({z: -r, z.diff(T): 0})
        md.linearization = Linearization(states=[phi, phi.diff(T), psi.diff(T)], nominal=nominal,
                                         nominal_inputs={tau: 0})
    return md


@pytest.mark.parametrize("holonomic", [False, True])
@pytest.mark.parametrize("products", [False, True])
def test_three_methods_agree_on_a_rolling_disc(holonomic, products):
    d = derive(disc(holonomic, products), samples=20)
    assert not d.skipped, d.skipped
    qdd = {r.pair for r in d.residuals if r.quantity == "qdd"}
    assert qdd == {"kane~lagrange", "kane~newton_euler", "lagrange~newton_euler", "articulated_body~lagrange"}
    power = {r.pair for r in d.residuals if r.quantity == "power balance dT/dt = P"}
    assert power == {"kane~energy", "lagrange~energy", "newton_euler~energy"}   # per method
    assert max(r.residual for r in d.residuals) < 1e-10


def test_contact_on_the_coordinates_is_a_support_and_a_free_height_a_holonomic_constraint():
    md = disc(holonomic=False)
    assert [s.name for s in md.supports] == ["wheel_normal"] and not md.holonomic_constraints
    md = disc(holonomic=True)
    assert [h.name for h in md.holonomic_constraints] == ["wheel_height"] and not md.supports
    assert md.holonomic_constraints[0].dependent == md.q[2]


def test_both_formulations_give_the_same_motion(tmp_path):
    """Contact coordinates vs centre coordinates with a holonomic height: the same disc."""
    models = {}
    for h in (False, True):
        write(derive(disc(h), samples=20), tmp_path)
        models[h] = runtime.load("disc_h" if h else "disc", root=tmp_path)
    rng = np.random.default_rng(4)
    psi, phi, th = 0.3, 0.4, 1.1
    nu = rng.normal(size=3)  # psi', phi', th'
    r = 0.3
    flat, tall = models[False], models[True]
    q_flat = np.array([0.5, -0.2, psi, phi, th])
    A = flat.constraint_matrix(q_flat)
    qd_flat = np.zeros(5)
    qd_flat[2:] = nu
    qd_flat[:2] = np.linalg.solve(A[:, :2], -A[:, 2:] @ nu)
    # same angles; the centre is r cos(phi) above the ground (z down); where it is in x, y does not matter
    q_tall = np.array([0.0, 0.0, -r * math.cos(phi), psi, phi, th])
    assert tall.holonomic_residual(q_tall) == pytest.approx([0.0], abs=1e-15)
    A2 = tall.constraint_matrix(q_tall)
    qd_tall = np.zeros(6)
    qd_tall[3:] = nu
    qd_tall[:3] = np.linalg.solve(A2[:, :3], -A2[:, 3:] @ nu)
    a_flat = flat.forward_dynamics(q_flat, qd_flat, [0.7])
    a_tall = tall.forward_dynamics(q_tall, qd_tall, [0.7])
    assert a_tall[3:] == pytest.approx(a_flat[2:], rel=1e-11, abs=1e-11)  # yaw, lean, spin accelerations
    assert tall.kinetic_energy(q_tall, qd_tall) == pytest.approx(flat.kinetic_energy(q_flat, qd_flat), rel=1e-12)


@pytest.mark.parametrize("holonomic", [False, True])
def test_linearized_disc_has_the_closed_form_critical_speed(tmp_path, holonomic):
    """Upright rolling is stable above Omega^2 = A m g r / (C (C + m r^2)), v = Omega r (conservative:
    imaginary eigenvalues above, a positive real one below)."""
    md = disc(holonomic, linearize=True)
    write(derive(md, samples=20), tmp_path)
    model = runtime.load(md.name, root=tmp_path)
    p = {"r": 0.3, "m": 2.0, "g": 9.81, "A": 0.06, "C": 0.11}
    v_c = p["r"] * math.sqrt(p["A"] * p["m"] * p["g"] * p["r"] / (p["C"] * (p["C"] + p["m"] * p["r"] ** 2)))
    for factor, stable in ((1.02, True), (0.98, False)):
        F, _ = model.linear_model(p={**p, "v": factor * v_c})
        growth = np.linalg.eigvals(F).real.max()
        assert (growth < 1e-8) if stable else (growth > 1e-3), (factor, growth)


def test_material_point_not_geometric_point():
    """The no-slip rows use the wheel's material point at the contact (v_G + omega x r): a wheel
    spinning on the spot slips (material point moving at r omega) although the geometric contact
    point stays where it is; the derivative of the contact's position would miss that."""
    md = disc()
    x, y, psi, phi, th = md.q
    row_material = md.constraint_velocity(md.constraints[0])
    contact = md.discs[0].contact
    row_geometric = md.frame.x.dot(md.velocity(contact))
    # pure spin about the axle at constant x, y: the material point moves back, the geometric one not
    vals = {x.diff(T): 0, y.diff(T): 0, psi.diff(T): 0, phi.diff(T): 0, th.diff(T): 1.0, psi: 0, phi: 0}
    r = md.param_symbols[0]
    assert sp.simplify(row_geometric.subs(vals)) == 0
    assert sp.simplify(row_material.subs(vals) - r) == 0  # omega N.y x r N.z = r N.x


# ---- clear errors ---------------------------------------------------------------------------
def test_gravity_declared_twice():
    md = disc()
    with pytest.raises(ModelError, match=r"model 'disc': gravity declared twice"):
        md.gravity(9.81 * md.frame.z)


@pytest.mark.parametrize("moments, products", [((1.0, 1.0, 1.0), (0, 0, 2.0)),  # not positive semi-definite
                                                ((1.0, 1.0, 2.5), (0, 0, 0)),  # positive, but 1 + 1 < 2.5
                                                ((0.5, 1.0, 2.0), (0, 0.3, 0))])  # the same, turned by a product
def test_inertia_no_mass_distribution_has(moments, products):
    md = Model("bad_inertia")
    (a,) = md.coordinates("a")
    N, O = md.inertial_frame("N")
    B = N.orientnew("B", "Axis", [a, N.z])
    md.body("plate", O, B, 1.0, inertia_dyadic=inertia(B, *moments, *products))
    with pytest.raises(ModelError, match=r"model 'bad_inertia': the inertia of body 'plate' is not physical at the "
                                         r"default parameters \(principal moments .*at most the sum of the other two"):
        md.validate()


def test_thin_disc_inertia_given_exactly_is_physical():
    md = Model("thin_disc")
    (a,) = md.coordinates("a")
    N, O = md.inertial_frame("N")
    B = N.orientnew("B", "Axis", [a, N.z])
    md.body("disc", O, B, 1.0, inertia_dyadic=inertia(B, 0.1, 0.2, 0.1))  # I_axle = 2 I_diameter: on the edge
    md.validate()


def test_wheel_axis_not_fixed_in_its_body():
    md = Model("loose_axis")
    x, y, psi, phi, th = md.coordinates("x y psi phi th")
    md.independent_speeds = [psi.diff(T), phi.diff(T), th.diff(T)]
    N, O = md.inertial_frame("N")
    Y = N.orientnew("Y", "Axis", [psi, N.z])
    R = Y.orientnew("R", "Axis", [phi, Y.x])
    W = R.orientnew("W", "Axis", [th, R.y])
    # R.x turns against the wheel frame W (which spins about R.y): not a wheel axis
    centre = O.locatenew("P", x * N.x + y * N.y).locatenew("C", -md.disc_contact_offset(R.x, 0.3, N.z))
    md.body("wheel", centre, W, 1.0, inertia_dyadic=inertia(W, 0.1, 0.2, 0.1))
    md.rolling_disc("wheel", "wheel", centre, R.x, 0.3)
    with pytest.raises(ModelError, match=r"model 'loose_axis': rolling disc 'wheel': the axis R.x is not fixed in "
                                         r"body 'wheel'"):
        md.validate()


def test_holonomic_contact_needs_its_dependent_coordinate():
    md = disc(holonomic=True)
    with pytest.raises(ModelError, match=r"rolling disc 'again'.*name the coordinate it fixes"):
        md.rolling_disc("again", "wheel", md.bodies[0].masscenter, md.discs[0].axis, 0.3)


def test_singular_choice_of_dependent_coordinate():
    md = disc(holonomic=True)
    x = md.q[0]
    md.holonomic_constraints[0].dependent = x  # the height does not depend on x
    md.independent_speeds = [md.q[2].diff(T), md.q[4].diff(T), md.q[5].diff(T)]
    with pytest.raises(ModelError, match=r"model 'disc_h': the holonomic constraints \['wheel_height'\] do not "
                                         r"determine the dependent coordinates \['x'\]"):
        derive(md, samples=20)


def test_singular_choice_of_dependent_speeds():
    md = disc()
    x, y, psi, phi, th = md.q
    md.independent_speeds = [x.diff(T), y.diff(T), phi.diff(T)]  # the contact speeds are what rolling fixes
    with pytest.raises(ModelError, match=r"model 'disc': the constraints do not determine the dependent speeds"):
        derive(md, samples=20)


def cartesian_pendulum(reaction: bool) -> Model:
    """A bob on a rod of length l in Cartesian coordinates: holonomic sqrt(x^2 + y^2) - l = 0 fixing y,
    gravity along +y (y down); the rod's tension is the constraint's reaction when declared."""
    md = Model("bob")
    m = md.parameter("m", 1.3, "kg", "bob mass")
    ln = md.parameter("l", 1.5, "m", "rod length")
    g = md.parameter("g", 9.81, "m/s^2", "gravity")
    x, y = md.coordinates("x y")
    md.independent_speeds = [x.diff(T)]
    N, O = md.inertial_frame("N")
    md.gravity(g * N.y)
    bob = O.locatenew("B", x * N.x + y * N.y)
    md.body("bob", bob, N, m, inertia_dyadic=inertia(N, 0, 0, 0))
    radial = (x * N.x + y * N.y) / sp.sqrt(x**2 + y**2)
    md.holonomic("rod", sp.sqrt(x**2 + y**2) - ln, y, reaction=(bob, radial, "bob") if reaction else None)
    md.crosscheck_spread = 1.0  # |x| < l: the rod reaches
    return md


def test_holonomic_constraint_declared_as_a_position_equation(tmp_path):
    d = derive(cartesian_pendulum(reaction=True), samples=20)
    assert not d.skipped and max(r.residual for r in d.residuals) < 1e-10
    write(d, tmp_path)
    bob = runtime.load("bob", root=tmp_path)
    m, ln, g, speed = 1.3, 1.5, 9.81, 2.0
    q, qd = np.array([0.0, ln]), np.array([speed, 0.0])  # at the bottom, moving sideways
    qdd = bob.forward_dynamics(q, qd, [])
    assert qdd == pytest.approx([0.0, -speed**2 / ln], rel=1e-12, abs=1e-12)  # centripetal, no tangential
    # the multiplier is the force along +radial (outwards): minus the rod tension m g + m v^2 / l
    assert bob.multipliers(q, qd, []) == pytest.approx([-(m * g + m * speed**2 / ln)], rel=1e-12)
    assert bob.holonomic_residual(q) == pytest.approx([0.0], abs=1e-15)


def test_holonomic_constraint_without_a_reaction_skips_newton_euler():
    d = derive(cartesian_pendulum(reaction=False), samples=20)
    assert "declares no reaction" in d.skipped["newton_euler"]
    assert {r.pair for r in d.residuals if r.quantity == "qdd"} == {"kane~lagrange", "articulated_body~lagrange"}
