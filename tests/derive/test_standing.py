"""Solo12 standing on its four feet: a floating base (quaternion) with point contacts.

The contacts' multipliers are the ground's forces on the feet; at rest, with joint torques that
hold the robot still, they must carry its weight and balance the moments about its mass centre
(statics, with Pinocchio's kinematics for the feet and the mass centre).
"""

from __future__ import annotations

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

import runtime  # noqa: E402
from derive import urdf  # noqa: E402
from derive.emit import write  # noqa: E402
from derive.pipeline import derive  # noqa: E402
from tests.derive.test_floating import FLOATING  # noqa: E402
from tests.derive.test_urdf import robot_file  # noqa: E402

FEET = ("FL_FOOT", "FR_FOOT", "HL_FOOT", "HR_FOOT")
EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def solo(tmp_path_factory):
    md = urdf.load(robot_file(FLOATING["solo12"]), name="solo12_standing", floating=True)
    for foot in FEET:
        _, point, body = md.links[foot]
        md.contact(foot, point, body)
    md.independent_speeds = [f"root_joint_{c}" for c in ("vx", "vy", "vz", "wx", "wy", "wz")]
    md.crosscheck_spread = 1.0  # away from the legs' stretched (singular) configurations
    root = tmp_path_factory.mktemp("standing")
    d = derive(md, samples=12)
    write(d, root)
    pm = pin.buildModelFromUrdf(str(robot_file(FLOATING["solo12"])), pin.JointModelFreeFlyer())
    return runtime.load("solo12_standing", root=root), d, pm


def _standing(pm):
    """A crouched stance: base 0.25 m up and tilted, the legs bent."""
    q = pin.neutral(pm)
    q[2] = 0.25
    q[3:7] = pin.Quaternion(pin.rpy.rpyToMatrix(0.05, -0.08, 0.3)).coeffs()
    q[7:] = [0.1, 0.8, -1.6, -0.1, 0.8, -1.6, 0.1, -0.8, 1.6, -0.1, -0.8, 1.6]  # front and hind knees bent
    return q


def test_the_feet_carry_the_weight_at_rest(solo):
    ours, d, pm = solo
    assert sorted(m for m, _ in d.equations) == ["kane", "lagrange", "newton_euler"]
    assert ours.manifest["constraints"] == [f"{f}_{a}" for f in FEET for a in "xyz"]
    q, v = _standing(pm), np.zeros(18)
    g, A, D = ours.generalized_gravity(q), ours.constraint_matrix(q), ours.input_matrix(q)
    # holding torques and forces: D tau + A^T lam = g (18 equations, 24 unknowns; the least-norm pair)
    x = np.linalg.lstsq(np.hstack([D, A.T]), g, rcond=None)[0]
    tau = x[:12]
    M = ours.mass_matrix(q)
    scale = EPS * np.linalg.cond(np.block([[M, A.T], [A, np.zeros((12, 12))]])) * np.linalg.norm(g)
    qdd = ours.forward_dynamics(q, v, tau)
    assert np.max(np.abs(qdd)) < 100 * scale / np.min(np.linalg.eigvalsh(M))
    lam = ours.multipliers(q, v, tau).reshape(4, 3)
    np.testing.assert_allclose(lam.ravel(), x[12:], rtol=0, atol=100 * scale)
    data = pm.createData()
    mass = sum(pm.inertias[i].mass for i in range(1, pm.njoints))
    np.testing.assert_allclose(lam.sum(axis=0), [0, 0, mass * 9.81], rtol=0, atol=1e-10 * mass * 9.81)
    pin.framesForwardKinematics(pm, data, q)
    c = pin.centerOfMass(pm, data, q)
    feet = np.array([data.oMf[pm.getFrameId(f)].translation for f in FEET])
    moment = sum(np.cross(p - c, f) for p, f in zip(feet, lam))
    np.testing.assert_allclose(moment, 0, atol=1e-10 * mass * 9.81)


def test_contacts_hold_and_agree_with_pinocchio_constrained_dynamics(solo):
    """Moving, with torques: the feet do not accelerate, and Pinocchio's KKT dynamics agrees."""
    ours, _, pm = solo
    data = pm.createData()
    rng = np.random.default_rng(3)
    q = _standing(pm)
    A = ours.constraint_matrix(q)
    ind = list(range(6))
    dep = list(range(6, 18))
    v = np.zeros(18)
    v[ind] = rng.normal(size=6) * 0.3
    v[dep] = -np.linalg.solve(A[:, dep], A[:, ind] @ v[ind])  # on the contact manifold
    tau = rng.normal(size=12)
    qdd = ours.forward_dynamics(q, v, tau)
    np.testing.assert_allclose(A @ qdd + ours.constraint_bias(q, v), 0, atol=1e-10)
    pin.computeJointJacobians(pm, data, q)
    pin.forwardKinematics(pm, data, q, v, np.zeros(18))
    pin.updateFramePlacements(pm, data)
    J = np.vstack([pin.getFrameJacobian(pm, data, pm.getFrameId(f), pin.LOCAL_WORLD_ALIGNED)[:3] for f in FEET])
    gamma = np.concatenate([pin.getFrameClassicalAcceleration(pm, data, pm.getFrameId(f),
                                                              pin.LOCAL_WORLD_ALIGNED).linear for f in FEET])
    np.testing.assert_allclose(A, J, rtol=0, atol=1e-12)
    want = pin.forwardDynamics(pm, data, q, v, np.concatenate([np.zeros(6), tau]), J, gamma, 0.0)
    M = ours.mass_matrix(q)
    tol = 1e3 * EPS * np.linalg.cond(np.block([[M, A.T], [A, np.zeros((12, 12))]])) * max(1, np.linalg.norm(want))
    np.testing.assert_allclose(qdd, want, rtol=0, atol=tol)
    np.testing.assert_allclose(ours.multipliers(q, v, tau), data.lambda_c, rtol=0,  # the force on the robot
                               atol=tol * np.linalg.norm(M))
