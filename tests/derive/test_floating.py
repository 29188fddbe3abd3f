"""Free, spherical and continuous joints (quaternion and cos-sin coordinates, body-frame speeds).

Oracles: Pinocchio (free-flyer, spherical and unbounded revolute joints; ``integrate`` and
``difference``) and MuJoCo (free and ball joints, whose velocities are converted: MuJoCo's free
joint takes the linear velocity in the world frame). Floating robots of example-robot-data (Solo12,
Talos reduced) come from their URDF with ``floating=True``, in Pinocchio's free-flyer order.
"""

from __future__ import annotations

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

import runtime  # noqa: E402
from derive import urdf  # noqa: E402
from derive.emit import write  # noqa: E402
from derive.pipeline import derive  # noqa: E402
from tests.derive.test_urdf import TINY, robot_file  # noqa: E402
from tests.models import free_body  # noqa: E402

EPS = np.finfo(float).eps
FLOATING = {"solo12": "solo_description/robots/solo12.urdf", "talos_reduced": "talos_data/robots/talos_reduced.urdf"}


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """Derive on demand, once per module: name -> (loaded model, Derivation)."""
    root = tmp_path_factory.mktemp("floating")
    cache: dict = {}

    def get(name: str):
        if name not in cache:
            if name in FLOATING:
                md = urdf.load(robot_file(FLOATING[name]), name=name, floating=True)
            else:
                md = free_body.build(pendulum=name == "free_body")
            d = derive(md, samples=12)
            write(d, root)
            cache[name] = (runtime.load(name, root=root), d)
        return cache[name]
    return get


def _pinocchio_free_body():
    pm = pin.Model()
    pm.gravity.linear[:] = [0, 0, -free_body.GRAVITY]
    j = pm.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "base")
    b, lk = free_body.BODY, free_body.LINK
    pm.appendBodyToJoint(j, pin.Inertia(b["mass"], np.array(b["com"]), np.array(b["inertia"])), pin.SE3.Identity())
    j2 = pm.addJoint(j, pin.JointModelSpherical(), pin.SE3(np.eye(3), np.array(free_body.BALL)), "ball")
    pm.appendBodyToJoint(j2, pin.Inertia(lk["mass"], np.array(lk["com"]), np.array(lk["inertia"])), pin.SE3.Identity())
    return pm


def _against_pinocchio(ours, pm, states: int, actuated_from: int) -> None:
    data = pm.createData()
    rng = np.random.default_rng(5)
    for _ in range(states):
        q = pin.randomConfiguration(pm, np.maximum(pm.lowerPositionLimit, -2), np.minimum(pm.upperPositionLimit, 2))
        v, a = rng.normal(size=(2, pm.nv))
        tau = np.zeros(pm.nv)
        tau[actuated_from:] = rng.normal(size=pm.nv - actuated_from)
        M = pin.crba(pm, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(ours.mass_matrix(q), M, rtol=0, atol=1e-13 * np.linalg.norm(M))
        qdd = pin.aba(pm, data, q, v, tau)
        tol = 50 * EPS * np.linalg.cond(M) * max(1.0, np.linalg.norm(qdd))
        np.testing.assert_allclose(ours.forward_dynamics(q, v, tau[actuated_from:]), qdd, rtol=0, atol=tol)
        rnea = pin.rnea(pm, data, q, v, a)
        scale = np.linalg.norm(M) * np.linalg.norm(a) + np.linalg.norm(rnea)
        np.testing.assert_allclose(ours.inverse_dynamics(q, v, a), rnea, rtol=0, atol=1e-13 * scale)


def test_free_body_with_spherical_pendulum_equals_pinocchio(generated):
    ours, d = generated("free_body")
    assert sorted(m for m, _ in d.equations) == ["kane", "lagrange", "newton_euler"]  # all three, cross-checked
    man = ours.manifest
    assert man["speeds"] == [f"base_{c}" for c in ("vx", "vy", "vz", "wx", "wy", "wz")] + ["ball_wx", "ball_wy", "ball_wz"]
    assert [(g["kind"], g["q"][0], g["v"][0]) for g in man["configuration"]] == [("free", 0, 0), ("quaternion", 7, 6)]
    _against_pinocchio(ours, _pinocchio_free_body(), states=8, actuated_from=6)


@pytest.mark.parametrize("robot", sorted(FLOATING))
def test_floating_robots_equal_pinocchio(robot, generated):
    ours, d = generated(robot)
    assert sorted(m for m, _ in d.equations) == ["kane", "lagrange", "newton_euler"]
    pm = pin.buildModelFromUrdf(str(robot_file(FLOATING[robot])), pin.JointModelFreeFlyer())
    names = [pm.names[i] for i in range(2, pm.njoints)]
    assert ours.manifest["coordinates"][:7] == [f"root_joint_{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    assert ours.manifest["coordinates"][7:] == names and ours.manifest["inputs"]["torque"] == [f"tau_{n}" for n in names]
    _against_pinocchio(ours, pm, states=4, actuated_from=6)


def test_integrate_and_difference_equal_pinocchio(generated):
    ours, _ = generated("solo12")
    pm = pin.buildModelFromUrdf(str(robot_file(FLOATING["solo12"])), pin.JointModelFreeFlyer())
    rng = np.random.default_rng(2)
    for scale in (1e-9, 1e-3, 0.3, 2.0):  # the series near zero and the closed forms
        q = pin.randomConfiguration(pm, -np.ones(pm.nq), np.ones(pm.nq))
        v = rng.normal(size=pm.nv) * scale
        q1 = ours.integrate(q, v, 0.5)
        want = pin.integrate(pm, q, 0.5 * v)
        np.testing.assert_allclose(q1, want, rtol=0, atol=20 * EPS * max(1.0, scale))
        assert abs(np.linalg.norm(q1[3:7]) - 1) < 4 * EPS  # unit quaternions stay unit
        np.testing.assert_allclose(ours.difference(q, q1), pin.difference(pm, q, want), rtol=0,
                                   atol=50 * EPS * max(1.0, scale))
        np.testing.assert_allclose(ours.difference(q, q1), 0.5 * v, rtol=0, atol=50 * EPS * max(1.0, scale))


def test_configuration_rates_are_the_derivative_of_integrate(generated):
    """q_dot = d/dt integrate(q, v t) at t = 0, by central differences (error h^2 |v|^3)."""
    ours, _ = generated("free_body")
    rng = np.random.default_rng(4)
    q = np.concatenate([rng.normal(size=3), *(x / np.linalg.norm(x) for x in rng.normal(size=(2, 4)))])
    v = rng.normal(size=9)
    h = 1e-5
    fd = (ours.integrate(q, v, h) - ours.integrate(q, v, -h)) / (2 * h)
    np.testing.assert_allclose(ours.configuration_rates(q, v), fd, rtol=0, atol=1e-9)


def test_free_body_and_ball_joint_equal_mujoco(generated):
    mujoco = pytest.importorskip("mujoco")
    ours, _ = generated("free_body")
    mm = mujoco.MjModel.from_xml_string(free_body.mjcf())
    data = mujoco.MjData(mm)
    rng = np.random.default_rng(8)
    for _ in range(6):
        quats = [x / np.linalg.norm(x) for x in rng.normal(size=(2, 4))]
        q = np.concatenate([rng.normal(size=3), quats[0], quats[1]])  # ours: x y z w
        v, tau = rng.normal(size=9), rng.normal(size=3)
        R = pin.Quaternion(quats[0][3], *quats[0][:3]).toRotationMatrix()
        data.qpos[:] = np.concatenate([q[:3], np.roll(quats[0], 1), np.roll(quats[1], 1)])  # MuJoCo: w x y z
        data.qvel[:] = np.concatenate([R @ v[:3], v[3:]])  # MuJoCo: the free joint's linear velocity in the world
        data.qfrc_applied[:] = np.concatenate([np.zeros(6), tau])
        mujoco.mj_forward(mm, data)
        Mmj = np.zeros((9, 9))
        mujoco.mj_fullM(mm, data, Mmj)  # MuJoCo 3.3+ (data, dst)
        T = np.eye(9)
        T[:3, :3] = R.T  # our speeds = T @ MuJoCo's
        M = ours.mass_matrix(q)
        np.testing.assert_allclose(T.T @ M @ T, Mmj, rtol=0, atol=1e-13 * np.linalg.norm(M))
        a = ours.forward_dynamics(q, v, tau)
        # MuJoCo's linear acceleration is the world-frame rate of the world-frame velocity
        a_mj = np.concatenate([R @ (a[:3] + np.cross(v[3:6], v[:3])), a[3:]])
        tol = 50 * EPS * np.linalg.cond(M) * max(1.0, np.linalg.norm(a))
        np.testing.assert_allclose(a_mj, data.qacc, rtol=0, atol=tol)


def test_continuous_joints_take_cos_and_sin(tmp_path):
    text = TINY.replace('name="wrist" type="revolute"', 'name="wrist" type="continuous"')
    path = tmp_path / "tiny.urdf"
    path.write_text(text)
    md = urdf.load(path)
    assert [str(c.func) for c in md.q][-2:] == ["wrist_c", "wrist_s"] and md.speed_names[-1] == "wrist_w"
    write(derive(md, samples=12), tmp_path / "gen")
    ours = runtime.load("tiny", root=tmp_path / "gen")
    pm = pin.buildModelFromXML(text)
    assert pm.nq == len(md.q) and pm.nv == md.nv
    _against_pinocchio(ours, pm, states=6, actuated_from=0)


def test_a_partition_or_a_declared_linearization_of_quaternion_coordinates_is_refused():
    from derive.model import Linearization, ModelError, Partition
    from derive.pipeline import derive as run

    md = free_body.build(pendulum=False)
    md.partition = Partition(q1=md.q[:3], q2=md.q[3:])
    with pytest.raises(ModelError, match=r"partition q1 / q2 splits plain coordinates, but joints \['base'\]"):
        md.validate()
    md = free_body.build(pendulum=False)
    md.linearization = Linearization(states=[], nominal={})
    with pytest.raises(ModelError, match=r"declared linearization takes plain coordinates .* \['base'\]"):
        run(md, samples=4)


def test_functions_without_parameters_refuse_them(generated):
    ours, _ = generated("free_body")
    q = np.r_[np.zeros(3), 0, 0, 0, 1, 0, 0, 0, 1]
    with pytest.raises(TypeError, match=r"free_body.integrate\(q, v, dt\) takes no parameters p"):
        ours.integrate(q, np.zeros(9), 0.1, p=[9.81])


def test_a_free_joint_on_a_body_needs_its_frame_and_point():
    from derive.model import ModelError

    md = free_body.build(pendulum=False)
    with pytest.raises(ModelError, match=r"free joint 'drone' on body 'body' needs the frame and point"):
        md.free("drone", "drone_body", parent="body")
