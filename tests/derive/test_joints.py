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
    _equal_pinocchio({e.function.name(): e.function for e in build_functions(d)}, pinocchio_rp_arm(), seed=5)


def _equal_pinocchio(f: dict, model, seed: int, states: int = 5) -> None:
    """Mass matrix (CRBA), forward dynamics (ABA, to the conditioning of M) and inverse dynamics
    (RNEA) of the generated functions ``f`` against Pinocchio's ``model`` at random states."""
    data = model.createData()
    rng = np.random.default_rng(seed)
    for _ in range(states):
        q, v, tau, a = rng.normal(size=(4, model.nv))
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(np.asarray(f["mass_matrix"](q, [9.81])), M, atol=1e-14)
        qdd = pin.aba(model, data, q, v, tau)
        tol = 50 * np.finfo(float).eps * np.linalg.cond(M) * max(1.0, np.linalg.norm(qdd))
        np.testing.assert_allclose(np.asarray(f["forward_dynamics"](q, v, tau, [9.81])).ravel(), qdd,
                                   rtol=0, atol=tol)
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


def universal_arm() -> Model:
    """A universal joint (revolute z, then revolute y of the massless cross between them) carrying an
    arm, 0.1 m below it a forearm on a revolute x joint, under gravity."""
    md = Model("universal_arm")
    g = md.parameter("g", 9.81, "m/s^2", "gravity")
    yaw, pitch, roll = md.coordinates("yaw pitch roll")
    N, O = md.inertial_frame("N")
    md.gravity(-g * N.z)
    C = md.revolute("yaw", GROUND, "cross", N, O, N.z, yaw)
    md.body("cross", O, C, 0)  # a frame between the two joints: no mass, no inertia
    A = md.revolute("pitch", "cross", "arm", C, O, C.y, pitch)
    md.body("arm", O.locatenew("G_arm", 0.3 * A.x + 0.02 * A.z), A, 2.0,
            inertia_dyadic=inertia(A, 0.01, 0.05, 0.055, 0.002, 0.001, -0.003))
    elbow = O.locatenew("elbow", 0.6 * A.x - 0.1 * A.z)
    F = md.revolute("roll", "arm", "forearm", A, elbow, A.x, roll)
    md.body("forearm", elbow.locatenew("G_forearm", 0.05 * F.y + 0.2 * F.x), F, 0.7,
            inertia_dyadic=inertia(F, 0.002, 0.008, 0.009, 0.0005))
    return md


def pinocchio_universal_arm():
    model = pin.Model()
    model.gravity.linear = np.array([0, 0, -9.81])
    j1 = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "yaw")  # the cross: no body appended
    j2 = model.addJoint(j1, pin.JointModelRY(), pin.SE3.Identity(), "pitch")
    I2 = np.array([[0.01, 0.002, -0.003], [0.002, 0.05, 0.001], [-0.003, 0.001, 0.055]])
    model.appendBodyToJoint(j2, pin.Inertia(2.0, np.array([0.3, 0, 0.02]), I2), pin.SE3.Identity())
    j3 = model.addJoint(j2, pin.JointModelRX(), pin.SE3(np.eye(3), np.array([0.6, 0, -0.1])), "roll")
    I3 = np.array([[0.002, 0.0005, 0], [0.0005, 0.008, 0], [0, 0, 0.009]])
    model.appendBodyToJoint(j3, pin.Inertia(0.7, np.array([0.2, 0.05, 0]), I3), pin.SE3.Identity())
    return model


def test_a_universal_joint_with_a_massless_cross_equals_pinocchio():
    """Two revolute joints with a massless frame between them: M stays positive definite, and the
    three methods, the tree and Pinocchio's CRBA, ABA and RNEA agree."""
    md = universal_arm()
    d = derive(md, samples=20)
    assert not d.skipped and set(d.trees) == {"torque"}
    f = {e.function.name(): e.function for e in build_functions(d)}
    _equal_pinocchio(f, pinocchio_universal_arm(), seed=8, states=6)
    dom = f["parameter_domain"]([9.81])
    assert float(dom[0]) == 1  # the cross's mass margin is >= 0, not > 0


def test_a_massless_leaf_or_a_massless_body_with_inertia_is_refused():
    for massless, named in ((["forearm"], "forearm"), (["arm", "forearm"], "arm")):
        md = universal_arm()
        for b in md.bodies:
            if b.name in massless:
                b.mass, b.inertia = 0, inertia(b.frame, 0, 0, 0)
        with pytest.raises(ModelError, match=f"body '{named}' has no mass and no body with mass hangs from it"):
            md.validate()
    md = universal_arm()
    md.bodies[0].inertia = inertia(md.bodies[0].frame, 0, 0, 0.01)
    with pytest.raises(ModelError, match="body 'cross' has no mass but a rotational inertia"):
        md.validate()
