"""Joints declared once (md.revolute, md.prismatic): kinematics, reactions and actuator from one call."""

from __future__ import annotations

import numpy as np
import pytest
from sympy.physics.mechanics import inertia

from derive.emit import build_functions
from derive.model import GROUND, Model, ModelError
from derive.pipeline import derive

pin = pytest.importorskip("pinocchio")


def rp_arm() -> Model:
    """A turntable (revolute about z) carrying a slider along its x axis, 0.2 m up, under gravity."""
    md = Model("rp_arm")
    g = md.parameter("g", 9.81, "m/s^2", "gravity")
    turn, reach = md.coordinates("turn reach")
    N, O = md.inertial_frame("N")
    md.gravity(-g * N.z)
    T = md.revolute("turn", GROUND, "table", N, O, N.z, turn)
    md.body("table", O.locatenew("G_table", 0.05 * T.x), T, 3.0, inertia_dyadic=inertia(T, 0.02, 0.03, 0.04, 0.001))
    base = O.locatenew("slot", 0.2 * T.z)
    S, origin = md.prismatic("reach", "table", "slider", T, base, T.x, reach)
    md.body("slider", origin.locatenew("G_slider", 0.1 * S.x + 0.02 * S.y), S, 1.5,
            inertia_dyadic=inertia(S, 0.004, 0.01, 0.012, 0, 0.0005))
    return md


def pinocchio_rp_arm():
    model = pin.Model()
    model.gravity.linear = np.array([0, 0, -9.81])
    j1 = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "turn")
    I1 = np.array([[0.02, 0.001, 0], [0.001, 0.03, 0], [0, 0, 0.04]])
    model.appendBodyToJoint(j1, pin.Inertia(3.0, np.array([0.05, 0, 0]), I1), pin.SE3.Identity())
    j2 = model.addJoint(j1, pin.JointModelPX(), pin.SE3(np.eye(3), np.array([0, 0, 0.2])), "reach")
    I2 = np.array([[0.004, 0, 0], [0, 0.01, 0.0005], [0, 0.0005, 0.012]])
    model.appendBodyToJoint(j2, pin.Inertia(1.5, np.array([0.1, 0.02, 0]), I2), pin.SE3.Identity())
    return model


def test_revolute_and_prismatic_declared_once_equal_pinocchio():
    md = rp_arm()
    assert [str(u) for u in md.inputs] == ["tau_turn", "tau_reach"]
    assert [(j.name, j.kind) for j in md.joints] == [("turn", "revolute"), ("reach", "prismatic")]
    d = derive(md, samples=20)
    assert not d.skipped and set(d.trees) == {"torque"}  # Newton-Euler gets both joints' reactions
    f = {e.function.name(): e.function for e in build_functions(d)}
    model = pinocchio_rp_arm()
    data = model.createData()
    rng = np.random.default_rng(5)
    for _ in range(5):
        q, v, tau, a = rng.normal(size=(4, 2))
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(np.asarray(f["mass_matrix"](q, [9.81])), M, atol=1e-14)
        np.testing.assert_allclose(np.asarray(f["forward_dynamics"](q, v, tau, [9.81])).ravel(),
                                   pin.aba(model, data, q, v, tau), atol=1e-12)
        np.testing.assert_allclose(np.asarray(f["inverse_dynamics"](q, v, a, [9.81])).ravel(),
                                   pin.rnea(model, data, q, v, a), atol=1e-12)


def test_a_prismatic_joint_needs_its_axis():
    md = Model("bad")
    with pytest.raises(ModelError, match="prismatic joint 'slide' needs its axis"):
        md.joint("slide", GROUND, "body", None, kind="prismatic")  # type: ignore[arg-type]
    with pytest.raises(ModelError, match="joint 'screw' of kind 'helical'"):
        md.joint("screw", GROUND, "body", None, kind="helical")  # type: ignore[arg-type]


def four_bar() -> Model:
    """A parallelogram four-bar under gravity (-y): crank and rocker of length L on ground pivots D
    apart, the coupler of length D; the loop closes where the coupler meets the rocker."""
    from derive.model import T

    md = Model("four_bar")
    L, D = md.parameter("L", 0.4, "m", "crank and rocker length"), md.parameter("D", 0.9, "m", "coupler length")
    m, mc = md.parameter("m", 1.2, "kg", "crank and rocker mass"), md.parameter("mc", 2.5, "kg", "coupler mass")
    g = md.parameter("g", 9.81, "m/s^2", "gravity")
    crank, coupler, rocker = md.coordinates("crank coupler rocker")
    md.independent_speeds = [crank.diff(T)]
    N, O = md.inertial_frame("N")
    md.gravity(-g * N.y)

    def rod(name, frame, pivot, mass, length):
        md.body(name, pivot.locatenew(f"G_{name}", length / 2 * frame.x), frame, mass,
                inertia_dyadic=inertia(frame, 1e-4, mass * length**2 / 12, mass * length**2 / 12))

    C = md.revolute("crank", GROUND, "crank", N, O, N.z, crank)
    tip = O.locatenew("P1", L * C.x)
    K = md.revolute("coupler", "crank", "coupler", C, tip, C.z, coupler, actuated=False)
    Q = O.locatenew("Q", D * N.x)
    R = md.revolute("rocker", GROUND, "rocker", N, Q, N.z, rocker, actuated=False)
    rod("crank", C, O, m, L)
    rod("coupler", K, tip, mc, D)
    rod("rocker", R, Q, m, L)
    md.loop("close", tip.locatenew("P2", D * K.x), "coupler", Q.locatenew("P3", L * R.x), "rocker",
            dependent=[coupler, rocker])
    return md


def test_four_bar_loop_equals_its_closed_form():
    """On the parallelogram branch the coupler translates: (2 m L^2 / 3 + mc L^2) crank'' =
    tau - g L cos(crank) (m + mc), and the loop's multipliers come from the tree's Schur complement."""
    md = four_bar()
    assert [h.name for h in md.holonomic_constraints] == ["close_x", "close_y"]  # z cannot open: planar
    d = derive(md, samples=20)
    assert not d.skipped and set(d.trees) == {"torque"}
    f = {e.function.name(): (e.function, e.route) for e in build_functions(d)}
    p = [0.4, 0.9, 1.2, 2.5, 9.81]
    L, m, mc, g = 0.4, 1.2, 2.5, 9.81
    rng = np.random.default_rng(2)
    for _ in range(5):
        th, w, tau = rng.uniform(-1.2, 1.2), rng.normal(), rng.normal(scale=5)
        q, qd = [th, -th, th], [w, -w, w]
        qdd = np.asarray(f["forward_dynamics"][0](q, qd, [tau], p)).ravel()
        expected = (tau - g * L * np.cos(th) * (m + mc)) / (L**2 * (2 * m / 3 + mc))
        np.testing.assert_allclose(qdd, [expected, -expected, expected], rtol=1e-12, atol=1e-12)
        assert np.all(np.isfinite(np.asarray(f["multipliers"][0](q, qd, [tau], p))))
    worst = {(r.pair, r.quantity): r.residual for r in d.residuals}
    assert worst[("articulated_body~lagrange", "lambda")] < 1e-10
    assert worst[("lagrange~newton_euler", "lambda")] < 1e-10


def test_a_loop_names_one_dependent_coordinate_per_closed_component():
    md = four_bar()
    md.holonomic_constraints.clear()
    N, O = md.inertial, md.origin
    a, b = O.locatenew("A", 0 * N.x), O.locatenew("B", md.q[0] * N.y)
    with pytest.raises(ModelError, match="loop 'gap' closes 1 position components \\(y\\) but names 2"):
        md.loop("gap", a, "crank", b, "rocker", dependent=md.q[1:])
