"""Point contacts (md.contact) and the standing quadruped's statics on them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg
from sympy.physics.mechanics import inertia

from derive.emit import build_functions, write
from derive.equations import solve_numeric
from derive.model import GROUND, Model, ModelError, T
from derive.pipeline import derive
from tests.models import quadruped

EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def quad():
    """The quadruped derived once: (derivation, {function name: function}, default parameters)."""
    d = derive(quadruped.build(), samples=20)
    f = {e.function.name(): e.function for e in build_functions(d)}
    return d, f, np.array([p.default for p in d.model.parameters])


def _call(f, *args) -> np.ndarray:
    return np.asarray(f(*args), dtype=float)


def hold(f: dict, q: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The minimum-norm joint torques and the contact forces that hold the robot still at ``q``:
    ``D u + A^T lam = tau_g`` (qdd = 0, qd = 0). The contact forces are eliminated on the null space
    ``Z`` of A (Z^T A^T = 0), the torques solved there by least squares (minimum norm), the
    forces from the rest."""
    tau_g = _call(f["generalized_gravity"], q, p).ravel()
    D, A = _call(f["input_matrix"], q, p), _call(f["constraint_matrix"], q, p)
    Z = scipy.linalg.null_space(A)
    u = scipy.linalg.lstsq(Z.T @ D, Z.T @ tau_g)[0]
    lam = scipy.linalg.lstsq(A.T, tau_g - D @ u)[0]
    np.testing.assert_allclose(D @ u + A.T @ lam, tau_g, rtol=0, atol=1e-12 * np.linalg.norm(tau_g))
    return u, lam


def test_the_standing_quadruped_carries_its_weight_on_its_feet(quad):
    """With the torques that hold it, the generated constrained forward dynamics keep it at rest
    (qdd = 0 to round-off) and its multipliers are the ground's forces: their vertical sum is the
    weight, their horizontal sum zero, their moment about the mass centre zero, as the statics
    solution says; the three methods' KKT systems at that state agree."""
    d, f, p = quad
    md = d.model
    q, qd = np.array(quadruped.standing()), np.zeros(len(md.q))
    u, lam = hold(f, q, p)
    M = _call(f["mass_matrix"], q, p)
    qdd = _call(f["forward_dynamics"], q, qd, u, p).ravel()
    tau_scale = np.linalg.norm(_call(f["generalized_gravity"], q, p))
    assert np.max(np.abs(qdd)) < 100 * EPS * np.linalg.cond(M) * tau_scale / np.linalg.eigvalsh(M)[-1]
    lam_fd = _call(f["multipliers"], q, qd, u, p).ravel()
    np.testing.assert_allclose(lam_fd, lam, rtol=0, atol=1e-11 * np.linalg.norm(lam))
    names = [c.name for c in md.constraints]
    assert list(md.contacts) == [f"foot_{leg}" for leg in quadruped.LEGS]
    force = {leg: np.array([lam_fd[names.index(f"foot_{leg}_{k}")] for k in "xz"]) for leg in quadruped.LEGS}
    pv = dict(zip([prm.name for prm in md.parameters], p))
    weight = pv["g"] * (pv["m_trunk"] + 4 * (pv["m1"] + pv["m2"]))
    total = sum(force.values())
    np.testing.assert_allclose(total, [0.0, weight], rtol=0, atol=1e-11 * weight)
    com = _call(f["com"], q, p).ravel()
    feet = _call(f["feet"], q, p).ravel().reshape(len(quadruped.LEGS), 2)
    moment = sum((r - com)[1] * fo[0] - (r - com)[0] * fo[1] for r, fo in zip(feet, force.values()))  # about y
    assert abs(moment) < 1e-11 * weight * np.max(np.abs(feet - com))
    assert all(force[leg][1] > 0 for leg in quadruped.LEGS)  # this stance pushes on the ground with every foot
    state = [{"q": q, "qd": qd, "p": dict(zip(md.param_symbols, p))}]
    z = {meth: solve_numeric(md, e, state, [u], d.signals)[0] for (meth, _), e in d.equations.items()}
    n, m = len(md.q), len(names)
    for meth, zm in z.items():
        np.testing.assert_allclose(zm[:n], 0, atol=1e-9, err_msg=meth)
        if meth != "kane":  # Kane's equations have no multipliers
            np.testing.assert_allclose(zm[n:n + m], lam, rtol=0, atol=1e-10 * weight, err_msg=meth)
    assert sorted(z) == ["kane", "lagrange", "newton_euler"]


def test_the_partitioned_forms_hold_it_with_the_same_minimum_norm_torques(quad):
    """M qdd + f = H u with qdd = 0 at the statics torques; the computed-torque PD law asked for no
    acceleration of the trunk at rest returns the minimum-norm holding torques themselves (the
    reduced equations have the same solution set in u as the contact statics)."""
    d, f, p = quad
    q, qd = np.array(quadruped.standing()), np.zeros(len(d.model.q))
    u, _ = hold(f, q, p)
    fproj = _call(f["projected_bias"], q, qd, p).ravel()
    H = _call(f["projected_input"], q, p)
    np.testing.assert_allclose(H @ u, fproj, rtol=0, atol=1e-11 * np.linalg.norm(fproj))
    ft, Ht = _call(f["reduced_bias"], q, qd, p).ravel(), _call(f["reduced_input"], q, p)
    np.testing.assert_allclose(Ht @ u, ft, rtol=0, atol=1e-11 * np.linalg.norm(ft))
    zero = np.zeros(3)
    u_pd = _call(f["pd_control"], q, qd, zero, zero, zero, np.ones(3), np.ones(3), p).ravel()
    np.testing.assert_allclose(u_pd, u, rtol=0, atol=1e-10 * np.linalg.norm(u))


def test_contacts_in_the_manifest_name_their_multipliers(quad, tmp_path):
    d, _, _ = quad
    write(d, tmp_path)
    man = json.loads((tmp_path / "quadruped" / "manifest.json").read_text())
    assert man["contacts"]["foot_hl"] == {"body": "shank_hl", "multipliers": ["foot_hl_x", "foot_hl_z"]}
    assert man["constraints"][:2] == ["foot_fl_x", "foot_fl_z"]
    assert man["independent_speeds"] == ["x_d", "z_d", "pitch_d"]
    assert "point contacts" in next(fn["doc"] for fn in man["functions"] if fn["name"] == "multipliers")


def top() -> Model:
    """A spinning top in 3-D with minimal coordinates: three slides and three turns (Euler angles
    z, y, x) through massless frames; its tip is the contact."""
    md = Model("top")
    g = md.parameter("g", 9.81, "m/s^2", "gravity")
    x, y, z, a, b, c = md.coordinates("x y z a b c")
    N, O = md.inertial_frame("N")
    md.gravity(-g * N.z)
    frame, point, parent = N, O, GROUND
    for name, axis_of, coord in (("sx", "x", x), ("sy", "y", y), ("sz", "z", z)):
        frame, point = md.prismatic(name, parent, name, frame, point, getattr(frame, axis_of), coord, actuated=False)
        md.body(name, point, frame, 0)
        parent = name
    for name, axis_of, coord in (("ra", "z", a), ("rb", "y", b)):
        frame = md.revolute(name, parent, name, frame, point, getattr(frame, axis_of), coord, actuated=False)
        md.body(name, point, frame, 0)
        parent = name
    R = md.revolute("rc", parent, "top", frame, point, frame.x, c, actuated=False)
    md.body("top", point, R, 2.0, inertia_dyadic=inertia(R, 0.02, 0.025, 0.03, 0.001, 0.002, -0.001))
    md.independent_speeds = [v.diff(T) for v in (a, b, c)]
    md.crosscheck_spread = 1.2  # away from the Euler angles' gimbal lock (b = pi/2)
    return md


def tip(md: Model):
    R = md.body_named("top").frame
    return md.body_named("top").masscenter.locatenew("tip", -0.3 * R.z + 0.05 * R.x)


def test_default_directions_are_the_axes_the_point_can_move_along():
    md = top()
    N = md.inertial
    assert md.contact("tip", tip(md), "top") == ["tip_x", "tip_y", "tip_z"]
    assert [c.direction for c in md.constraints] == [N.x, N.y, N.z]
    assert md.contact("side", tip(md), "top", directions=[0.6 * N.x + 0.8 * N.y, N.z]) == ["side_1", "side_z"]
    assert md.contacts == {"tip": ["tip_x", "tip_y", "tip_z"], "side": ["side_1", "side_z"]}
    with pytest.raises(ModelError, match="contact 'tip' declared twice"):
        md.contact("tip", tip(md), "top")
    with pytest.raises(ModelError, match="contact 'toe' refers to body 'foot'; declare the body first"):
        md.contact("toe", tip(md), "foot")
    with pytest.raises(ModelError, match="contact 'pivot': point O cannot move"):
        md.contact("pivot", md.origin, "top")
    planar = quadruped.build()
    assert planar.contacts["foot_fr"] == ["foot_fr_x", "foot_fr_z"]  # y cannot move in the x-z plane


def test_a_spatial_contact_is_derived_by_all_methods_and_the_tree():
    """A top on its tip (three rows in 3-D, the multipliers the ground's force): the methods and
    the tree agree on the accelerations and the forces, and released at rest the ground's force
    is the top's momentum balance, m (aG - g)."""
    md = top()
    md.contact("tip", tip(md), "top")
    d = derive(md, samples=20)
    assert not d.skipped and set(d.trees) == {"torque"}
    worst = {(r.pair, r.quantity): r.residual for r in d.residuals}
    assert worst[("lagrange~newton_euler", "lambda")] < 1e-10
    assert worst[("articulated_body~lagrange", "lambda")] < 1e-10
    f = {e.function.name(): e.function for e in build_functions(d)}
    q = np.array([0.1, -0.2, 0.3, 0.4, -0.3, 0.2])
    qd = np.zeros(6)
    qdd = _call(f["forward_dynamics"], q, qd, np.zeros(0), [9.81]).ravel()
    lam = _call(f["multipliers"], q, qd, np.zeros(0), [9.81]).ravel()
    # Newton for the whole top: the ground's force = m (aG - g); aG from the mass centre's
    # acceleration, which at rest is J_G qdd (the base coordinates are the mass centre's position)
    np.testing.assert_allclose(lam, 2.0 * (qdd[:3] - [0, 0, -9.81]), rtol=1e-12, atol=1e-12)


def pinocchio_quadruped(pv: dict):
    """The quadruped in Pinocchio from its parameter values: slides x and z and the pitch joint
    (no bodies on the slides: massless), the legs, and a frame at each foot."""
    pin = pytest.importorskip("pinocchio")
    model = pin.Model()
    model.gravity.linear = np.array([0.0, 0.0, -pv["g"]])
    mb, a, w, r = pv["m_trunk"], pv["a"], pv["w"], pv["r"]
    jx = model.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "x")
    jz = model.addJoint(jx, pin.JointModelPZ(), pin.SE3.Identity(), "z")
    jp = model.addJoint(jz, pin.JointModelRY(), pin.SE3.Identity(), "pitch")
    trunk = np.diag([mb * 2 * w**2 / 12, mb * (4 * a**2 + w**2) / 12, mb * (4 * a**2 + w**2) / 12])
    model.appendBodyToJoint(jp, pin.Inertia(mb, np.zeros(3), trunk), pin.SE3.Identity())

    def rod(jid, mass, length):
        across = mass * (3 * r**2 + length**2) / 12
        I = np.diag([across, across, mass * r**2 / 2])
        model.appendBodyToJoint(jid, pin.Inertia(mass, np.array([0, 0, -length / 2]), I), pin.SE3.Identity())

    feet = []
    for leg in quadruped.LEGS:
        hip = model.addJoint(jp, pin.JointModelRY(), pin.SE3(np.eye(3), np.array([quadruped.HIP_SIDE[leg] * a, 0, 0])),
                             f"hip_{leg}")
        rod(hip, pv["m1"], pv["l1"])
        knee = model.addJoint(hip, pin.JointModelRY(), pin.SE3(np.eye(3), np.array([0, 0, -pv["l1"]])), f"knee_{leg}")
        rod(knee, pv["m2"], pv["l2"])
        feet.append(model.addFrame(pin.Frame(f"foot_{leg}", knee, pin.SE3(np.eye(3), np.array([0, 0, -pv["l2"]])),
                                             pin.FrameType.OP_FRAME)))
    return model, feet


def test_the_contacts_equal_pinocchios_constrained_dynamics(quad):
    """Accelerations and contact forces at random states on the contact manifold, and at the
    standing one, against pin.forwardDynamics with the feet's x and z Jacobian rows (world
    axes) and their drift (the feet's classical accelerations at qdd = 0)."""
    pin = pytest.importorskip("pinocchio")
    d, f, p = quad
    pv = dict(zip([prm.name for prm in d.model.parameters], p))
    model, feet = pinocchio_quadruped(pv)
    data = model.createData()
    world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    rng = np.random.default_rng(4)
    stand = np.array(quadruped.standing())
    for k in range(6):
        q = stand if k == 0 else stand + rng.normal(scale=0.3, size=stand.size)
        A = _call(f["constraint_matrix"], q, p)
        qd = np.zeros(q.size) if k == 0 else scipy.linalg.null_space(A) @ rng.normal(size=3)
        u = hold(f, q, p)[0] if k == 0 else rng.normal(scale=5.0, size=8)
        D = _call(f["input_matrix"], q, p)
        pin.computeJointJacobians(model, data, q)
        pin.forwardKinematics(model, data, q, qd, np.zeros(q.size))
        pin.updateFramePlacements(model, data)
        J = np.vstack([pin.getFrameJacobian(model, data, fid, world)[[0, 2]] for fid in feet])
        drift = np.concatenate([pin.getFrameClassicalAcceleration(model, data, fid, world).linear[[0, 2]]
                                for fid in feet])
        np.testing.assert_allclose(A, J, rtol=0, atol=1e-14)
        qdd = pin.forwardDynamics(model, data, q, qd, D @ u, J, drift)
        lam = data.lambda_c.copy()
        M = _call(f["mass_matrix"], q, p)
        tol = 100 * EPS * np.linalg.cond(M) * max(1.0, np.linalg.norm(qdd))
        np.testing.assert_allclose(_call(f["forward_dynamics"], q, qd, u, p).ravel(), qdd, rtol=0, atol=tol)
        np.testing.assert_allclose(_call(f["multipliers"], q, qd, u, p).ravel(), lam, rtol=0,
                                   atol=100 * EPS * np.linalg.cond(M) * np.linalg.norm(lam))
