"""Our generated functions against MuJoCo (:mod:`tests.oracles.mujoco_tree`) on revolute and
prismatic trees: the spatial chain and the planar quadruped in flight (slides, hinges, massless
frames), mass matrix, forward and inverse dynamics and bias forces, with gravity."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import block_diag
from scipy.spatial.transform import Rotation

pytest.importorskip("mujoco")

from derive.emit import build_functions  # noqa: E402
from derive.pipeline import derive  # noqa: E402
from tests.models import chain, quadruped  # noqa: E402
from tests.oracles.mujoco_tree import Body, Joint, Tree, mjcf  # noqa: E402

EPS = np.finfo(float).eps
AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def chain_bodies(n: int, seed: int = 0) -> list[Body]:
    """The chain of :mod:`tests.models.chain` from its drawn numbers: body i at the joint offset in
    link i-1's frame, one hinge about the link's axis."""
    out, parent = [], None
    for i, lk in enumerate(chain.links(n, seed), start=1):
        out.append(Body(f"link{i}", parent, tuple(lk.offset), lk.mass, tuple(lk.com), lk.inertia,
                        (Joint(f"q{i}", "hinge", AXES[lk.axis]),)))
        parent = f"link{i}"
    return out


def quadruped_bodies(pv: dict) -> list[Body]:
    """The quadruped of :mod:`tests.models.quadruped` in flight, from its parameter values: the
    trunk carries the three base joints (MuJoCo has no massless moving bodies), each leg a
    thigh and a shank with one hinge about y."""
    mb, a, w, r = pv["m_trunk"], pv["a"], pv["w"], pv["r"]
    trunk = np.diag([mb * 2 * w**2 / 12, mb * (4 * a**2 + w**2) / 12, mb * (4 * a**2 + w**2) / 12])
    out = [Body("trunk", None, (0.0, 0.0, 0.0), mb, inertia=trunk, joints=(
        Joint("x", "slide", AXES["x"]), Joint("z", "slide", AXES["z"]), Joint("pitch", "hinge", AXES["y"])))]

    def rod(mass, length):
        across = mass * (3 * r**2 + length**2) / 12
        return dict(mass=mass, com=(0.0, 0.0, -length / 2), inertia=np.diag([across, across, mass * r**2 / 2]))

    for leg in quadruped.LEGS:
        out.append(Body(f"thigh_{leg}", "trunk", (quadruped.HIP_SIDE[leg] * a, 0.0, 0.0), **rod(pv["m1"], pv["l1"]),
                        joints=(Joint(f"hip_{leg}", "hinge", AXES["y"]),)))
        out.append(Body(f"shank_{leg}", f"thigh_{leg}", (0.0, 0.0, -pv["l1"]), **rod(pv["m2"], pv["l2"]),
                        joints=(Joint(f"knee_{leg}", "hinge", AXES["y"]),)))
    return out


def _ours(md):
    d = derive(md, samples=20)
    assert not d.skipped and set(d.trees) == {"torque"}
    return {e.function.name(): e.function for e in build_functions(d)}


def _against_mujoco(f: dict, tree: Tree, p: list, states: int, seed: int) -> None:
    """M, forward dynamics (inputs as qfrc_applied = D u), inverse dynamics and bias forces."""
    rng = np.random.default_rng(seed)
    n = tree.nv
    for _ in range(states):
        q, qd, qdd = rng.uniform(-np.pi, np.pi, n), rng.normal(size=n), rng.normal(size=n)
        D = np.asarray(f["input_matrix"](q, p))
        u = rng.normal(scale=3.0, size=D.shape[1])
        M = tree.mass_matrix(q)
        np.testing.assert_allclose(np.asarray(f["mass_matrix"](q, p)), M, rtol=0, atol=1e-13 * np.linalg.norm(M))
        qacc = tree.forward_dynamics(q, qd, D @ u)
        tol = 50 * EPS * np.linalg.cond(M) * max(1.0, np.linalg.norm(qacc))
        np.testing.assert_allclose(np.asarray(f["forward_dynamics"](q, qd, u, p)).ravel(), qacc, rtol=0, atol=tol)
        inv = tree.inverse_dynamics(q, qd, qdd)
        np.testing.assert_allclose(np.asarray(f["inverse_dynamics"](q, qd, qdd, p)).ravel(), inv, rtol=0,
                                   atol=1e-13 * max(1.0, np.linalg.norm(inv)))
        bias = tree.bias(q, qd)
        np.testing.assert_allclose(np.asarray(f["inverse_dynamics"](q, qd, np.zeros(n), p)).ravel(), bias, rtol=0,
                                   atol=1e-13 * max(1.0, np.linalg.norm(bias)))
        g = tree.bias(q, np.zeros(n))
        np.testing.assert_allclose(np.asarray(f["generalized_gravity"](q, p)).ravel(), g, rtol=0,
                                   atol=1e-13 * max(1.0, np.linalg.norm(g)))


def test_the_revolute_chain_equals_mujoco():
    f = _ours(chain.build(6))
    _against_mujoco(f, Tree(chain_bodies(6), gravity=(0.0, 0.0, -chain.G)), [], states=6, seed=1)


def test_the_flying_quadruped_equals_mujoco():
    """Slides and hinges, the base's massless frames against MuJoCo's joints of one body."""
    md = quadruped.build(contacts=False)
    pv = {prm.name: prm.default for prm in md.parameters}
    f = _ours(md)
    tree = Tree(quadruped_bodies(pv), gravity=(0.0, 0.0, -pv["g"]))
    assert tree.nq == tree.nv == len(md.q)
    _against_mujoco(f, tree, [prm.default for prm in md.parameters], states=6, seed=2)


def test_the_mjcf_switches_off_what_is_not_rigid_body_dynamics():
    text = mjcf(chain_bodies(2))
    assert '<flag contact="disable" constraint="disable"/>' in text
    tree = Tree(chain_bodies(2))
    m = tree.model
    assert np.all(m.dof_armature == 0) and np.all(m.dof_damping == 0) and np.all(m.dof_frictionloss == 0)
    assert np.all(m.jnt_stiffness == 0)
    with pytest.raises(ValueError, match="body 'cross' has joints but no mass"):
        mjcf([Body("cross", None, (0.0, 0.0, 0.0), 0.0, joints=(Joint("a", "hinge"),))])
    with pytest.raises(ValueError, match="a free joint is the only joint of a child of the world"):
        mjcf([Body("b", None, (0.0, 0.0, 0.0), 1.0, joints=(Joint("f", "free"), Joint("h", "hinge")))])


def test_free_and_ball_joints_follow_the_documented_conventions():
    """Evidence for the module docstring: with a free joint M = diag(m 1, I_c) at any orientation
    when the origin is the mass centre (linear velocity in the world, angular in the body: a
    world-frame angular velocity would give R I_c R^T), and qpos[3:] is the quaternion w x y z
    (the body's x axis after a quarter turn about z is the world's y); a ball joint's M is the
    body-frame inertia about the joint."""
    Ic = np.array([[0.3, 0.02, -0.01], [0.02, 0.5, 0.03], [-0.01, 0.03, 0.4]])
    free = Tree([Body("b", None, (0.0, 0.0, 0.0), 2.0, inertia=Ic, joints=(Joint("f", "free"),))])
    assert (free.nq, free.nv) == (7, 6)
    wxyz = Rotation.from_rotvec([0.4, -0.7, 1.1]).as_quat(scalar_first=True)
    M = free.mass_matrix(np.r_[0.1, 0.2, 0.3, wxyz])
    np.testing.assert_allclose(M, block_diag(2.0 * np.eye(3), Ic), atol=1e-14)
    quarter = np.r_[0.0, 0.0, 0.0, np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]
    free.mass_matrix(quarter)
    np.testing.assert_allclose(free.data.xmat[1].reshape(3, 3)[:, 0], [0.0, 1.0, 0.0], atol=1e-15)
    c = np.array([0.1, -0.05, 0.2])
    ball = Tree([Body("b", None, (0.0, 0.0, 0.0), 2.0, tuple(c), Ic, (Joint("s", "ball"),))])
    assert (ball.nq, ball.nv) == (4, 3)
    cx = np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])
    np.testing.assert_allclose(ball.mass_matrix(wxyz), Ic - 2.0 * cx @ cx, atol=1e-14)
    # off the mass centre: v_G = v + R (w x c), so the coupling block is -m R c~ (R: body to world)
    offset = Tree([Body("b", None, (0.0, 0.0, 0.0), 2.0, tuple(c), Ic, (Joint("f", "free"),))])
    M = offset.mass_matrix(np.r_[0.1, 0.2, 0.3, wxyz])
    R = Rotation.from_quat(wxyz, scalar_first=True).as_matrix()
    np.testing.assert_allclose(M[:3, 3:], -2.0 * R @ cx, atol=1e-14)
