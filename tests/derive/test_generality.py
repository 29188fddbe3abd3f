"""Models other than the two theses': the compiler must work for them too (or say clearly why not)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import sympy as sp

import runtime
from derive.emit import write
from derive.model import Linearization, Model, ModelError, Partition, T
from derive.pipeline import derive


def pendulum(links: int = 2, with_input: bool = True, partition: bool = True) -> Model:
    """A planar chain of uniform rods pinned to the ground, gravity along -y, torque at the base."""
    md = Model(f"pendulum{links}")
    g = md.parameter("g", 9.81, "m/s^2", "gravity")
    ths = md.coordinates(" ".join(f"th{i + 1}" for i in range(links)))
    N, O = md.inertial_frame("N")
    parent_pt, parent_frame, parent = O, N, "ground"
    for i, th in enumerate(ths):
        m = md.parameter(f"m{i + 1}", 1.0 + i, "kg", "rod mass")
        ln = md.parameter(f"l{i + 1}", 0.8 - 0.2 * i, "m", "rod length")
        F = parent_frame.orientnew(f"B{i + 1}", "Axis", [th, N.z])
        G = parent_pt.locatenew(f"G{i + 1}", ln / 2 * F.x)
        md.body(f"rod{i + 1}", G, F, m, izz=m * ln**2 / 12)
        md.joint(f"pin{i + 1}", parent, f"rod{i + 1}", parent_pt)
        md.force(G, -m * g * N.y, f"rod{i + 1}")
        parent_pt, parent_frame, parent = G.locatenew(f"E{i + 1}", ln / 2 * F.x), F, f"rod{i + 1}"
    if with_input:
        (tau,) = md.input("tau")
        md.torque(tau * N.z, "rod1")
    if partition and links > 1:
        md.partition = Partition(q1=[ths[0]], q2=list(ths[1:]))
    return md


def test_unconstrained_chain_all_three_methods_and_a_partition(tmp_path):
    md = pendulum(2)
    d = derive(md, samples=20)
    assert {m for m, _ in d.equations} == {"newton_euler", "lagrange", "kane"} and not d.skipped
    assert max(r.residual for r in d.residuals) < 1e-10
    write(d, tmp_path)
    model = runtime.load("pendulum2", root=tmp_path)
    assert {"reduced_mass", "pd_control", "forward_dynamics"} <= set(model.functions)
    assert "constraint_matrix" not in model.functions
    q, qd = np.array([0.4, -0.7]), np.array([0.3, 1.1])
    q1dd_r, e, ed, Kp, Kd = [0.2], [0.05], [-0.1], [9.0], [6.0]
    u = model.pd_control(q, qd, q1dd_r, e, ed, Kp, Kd)
    qdd = model.forward_dynamics(q, qd, u)
    assert qdd[0] == pytest.approx(0.2 - 9.0 * 0.05 + 6.0 * 0.1, rel=1e-12)  # computed torque on the partition
    # energy: at rest with no torque the chain starts to fall (gravity), and T is quadratic in qd
    assert model.kinetic_energy(q, 2 * qd) == pytest.approx(4 * model.kinetic_energy(q, qd), rel=1e-13)


def test_single_coordinate_without_inputs_linearized_at_the_bottom(tmp_path):
    md = pendulum(1, with_input=False)
    (th,) = md.q
    md.linearization = Linearization(states=[th.diff(T), th], nominal={th: -sp.pi / 2, th.diff(T): 0})
    d = derive(md, samples=20)
    F, G = ca.Function("lin", [d.signals.p], [d.linear["torque"].F, d.linear["torque"].G])(
        [p.default for p in md.parameters])
    assert G.shape == (2, 0)
    omega2 = -float(F[0, 1])
    assert omega2 == pytest.approx(9.81 / (2 / 3 * 0.8), rel=1e-12)  # rod pivoted at one end: 3g/(2l)
    write(d, tmp_path)
    model = runtime.load("pendulum1", root=tmp_path)
    assert model.forward_dynamics([-np.pi / 2], [0.0], []) == pytest.approx([0.0], abs=1e-12)


def test_inconsistent_nominal_is_refused():
    md = pendulum(1, with_input=False)
    (th,) = md.q
    md.linearization = Linearization(states=[th.diff(T), th], nominal={th: 2 * T, th.diff(T): 0})
    with pytest.raises(ModelError, match="is not the rate of nominal"):
        derive(md, samples=20)


def test_non_planar_body_without_joints_skips_newton_euler_and_says_why():
    md = Model("gimbal")
    a, b = md.coordinates("a b")
    N, O = md.inertial_frame("N")
    A = N.orientnew("A", "Axis", [a, N.z])
    B = A.orientnew("B", "Axis", [b, A.x])
    m = md.parameter("m", 2.0, "kg", "mass")
    md.body("disc", O, B, m, izz=0.3, ixx=0.2, iyy=0.1)
    (tau,) = md.input("tau")
    md.torque(tau * B.x, "disc")
    d = derive(md, samples=20)
    # a body leaving the plane goes through the spatial route; with no joint declared to hold it,
    # Newton-Euler lacks the reactions and says so
    assert "newton_euler" in d.skipped and "declare the joints (with axes)" in d.skipped["newton_euler"]
    assert {r.pair for r in d.residuals if r.quantity == "qdd"} == {"kane~lagrange", "articulated_body~lagrange"}
    assert max(r.residual for r in d.residuals) < 1e-10


def test_reserved_names_and_bad_partitions_are_refused():
    md = pendulum(2)
    md.parameter("th1_d", 1.0, "1", "collides with the rate of th1")
    with pytest.raises(ModelError, match="'th1_d' is reserved"):
        md.validate()
    md = pendulum(2)
    md.partition = Partition(q1=[md.q[0]], q2=[md.q[0]])
    with pytest.raises(ModelError, match="must split the coordinates"):
        md.validate()
    md = pendulum(2)
    md.joints[0].parent = "nowhere"
    with pytest.raises(ModelError, match="joint 'pin1' refers to parent 'nowhere'"):
        md.validate()


def test_limiter_passes_inputs_without_a_motor(tmp_path):
    """A cart with a motor-driven wheel force and a free push: the push is never clipped."""
    md = Model("cart1")
    m = md.parameter("m", 10.0, "kg", "mass")
    r = md.parameter("r", 0.1, "m", "wheel radius")
    vmax = md.parameter("V_max", 12.0, "V", "voltage limit")
    (x,) = md.coordinates("x")
    N, O = md.inertial_frame("N")
    G = O.locatenew("G", x * N.x)
    md.body("cart", G, N, m, izz=1.0)
    F, push = md.input("F push")
    md.force(G, (F + push) * N.x, "cart")
    md.dc_motor(name="motor", drives=F, voltage=sp.Symbol("V_F", real=True), rate=x.diff(T) / r,
                torque_per_input=r, N=sp.Integer(5), k_T=sp.Float(0.05), k_E=sp.Float(0.05), R_a=sp.Float(1.0),
                dynamic=False)
    md.voltage_limit = vmax
    write(derive(md, samples=20), tmp_path)
    model = runtime.load("cart1", root=tmp_path)
    u_lim = model.limit_forces([0.0], [0.0], [1e4, 1e4])
    assert u_lim.shape == (2,) and u_lim[1] == 1e4 and u_lim[0] < 1e4
    assert model.motor_voltage([0.0], [0.0], u_lim) == pytest.approx([12.0], rel=1e-12)


def test_nominal_input_is_solved_from_steady_motion(tmp_path):
    """Without nominal_inputs, u0(p) makes the nominal steady: a rod held horizontal needs m g l / 2."""
    md = pendulum(1)
    (th,) = md.q
    md.linearization = Linearization(states=[th.diff(T), th], nominal={th: 0, th.diff(T): 0})
    write(derive(md, samples=20), tmp_path)
    model = runtime.load("pendulum1", root=tmp_path)
    for over in ({}, {"m1": 2.5, "l1": 1.3, "g": 3.7}):
        p = model.param_vector(over)
        m, ln, g = (p[model.param_names.index(k)] for k in ("m1", "l1", "g"))
        u0 = model.nominal_input(p)
        assert u0 == pytest.approx([m * g * ln / 2], rel=1e-12)
        assert model.forward_dynamics([0.0], [0.0], u0, p) == pytest.approx([0.0], abs=1e-12)


def test_nominal_input_not_determined_by_steady_motion_is_refused():
    md = pendulum(1)
    (th,) = md.q
    (tau2,) = md.input("tau2")
    md.torque(tau2 * md.inertial.z, "rod1")
    md.linearization = Linearization(states=[th.diff(T), th], nominal={th: 0, th.diff(T): 0})
    with pytest.raises(ModelError, match=r"pendulum1.*1 conditions .* for 2 inputs .*give nominal_inputs"):
        derive(md, samples=20)


def test_nominal_no_input_can_hold_is_refused():
    """Two rods held horizontal by one base torque: more conditions than inputs, and inconsistent."""
    md = pendulum(2)
    th1, th2 = md.q
    md.linearization = Linearization(states=[th1.diff(T), th2.diff(T), th1, th2],
                                     nominal={th1: 0, th2: 0, th1.diff(T): 0, th2.diff(T): 0})
    with pytest.raises(ModelError, match=r"'pendulum2': the nominal motion is not steady with the best inputs .*no input "
                                         r"holds it.*independent accelerations"):
        derive(md, samples=20)


def test_nominal_input_of_a_3d_model_is_solved_from_steady_motion(quadrotor):
    """The 3-D route: a hovering quadrotor, six independent accelerations for four thrusts (the
    normal equations, consistent), gives m g / 4 per rotor, as runtime.trim does from the forward dynamics."""
    from runtime.trim import trim

    for over in ({}, {"m": 2.0, "g": 3.7, "l": 0.3}):
        p = quadrotor.param_vector(over)
        m, g = (p[quadrotor.param_names.index(k)] for k in ("m", "g"))
        u0 = quadrotor.nominal_input(p)
        assert u0 == pytest.approx(np.full(4, m * g / 4), rel=1e-12)
        rest = {n: 0.0 for n in quadrotor.manifest["coordinates"]}
        rest.update({f"{n}_d": 0.0 for n in rest})
        assert trim(quadrotor, rest, p=p).u == pytest.approx(u0, rel=1e-12)
