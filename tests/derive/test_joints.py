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
