"""The recursive algorithms on kinematic trees: what makes a tree, what their cross-check catches,
which route each emitted function takes, and graphs that grow like the algorithms."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from sympy.physics.mechanics import inertia

from derive import spatial, tree
from derive.crosscheck import CrossCheckError, crosscheck_tree
from derive.emit import build_functions
from derive.model import GROUND, Model
from derive.pipeline import derive
from tests.models.chain import build as chain


def _sizes(d) -> dict:
    return {e.function.name(): (e.route, e.function.n_instructions()) for e in build_functions(d)}


def test_a_chain_takes_the_recursive_routes():
    d = derive(chain(4), samples=20)
    routes = {name: route for name, (route, _) in _sizes(d).items()}
    assert routes["forward_dynamics"] == "articulated_body"
    assert routes["mass_matrix"] == "composite_rigid_body"
    assert routes["inverse_dynamics"] == routes["generalized_gravity"] == "recursive_newton_euler"
    assert routes["kinetic_gradient"] == routes["mass_matrix_dot_qd"] == "tree_energy"
    pairs = {(r.pair, r.quantity) for r in d.residuals}
    for pair in [("articulated_body~lagrange", "qdd"), ("composite_rigid_body~lagrange", "mass matrix"),
                 ("recursive_newton_euler~lagrange", "inverse dynamics"),
                 ("recursive_newton_euler~lagrange", "generalized gravity dV/dq"),
                 ("tree_energy~lagrange", "T, dT/dq, Mdot qd")]:
        assert pair in pairs


def test_forward_dynamics_grows_linearly_with_the_links():
    """The articulated-body graph adds the same work per link (Pinocchio's ABA on SX: about 500
    instructions per link); a flattened closed form would grow as n^2 or faster."""
    sizes = {}
    for n in (4, 8, 16):
        md = chain(n)
        sig = spatial.Signals.of(md, ["torque"])
        tr = tree.build(md, sig, "torque")
        f = ca.Function("fd", [sig.q, sig.qd, sig.u["torque"], sig.p], [tr.forward_dynamics(sig.qd)], {"cse": True})
        sizes[n] = f.n_instructions()
    per_link_small = (sizes[8] - sizes[4]) / 4
    per_link_large = (sizes[16] - sizes[8]) / 8
    assert per_link_large == pytest.approx(per_link_small, rel=0.1)
    assert per_link_large < 500


@pytest.mark.parametrize("broken", ["force_up", "inertia_up"])
def test_the_tree_check_catches_a_wrong_transform(monkeypatch, broken):
    """Drop the moment arm r x f (or the shift of the articulated inertia) in the tree's
    transforms: the cross-check against Lagrange names the algorithms and the residual."""
    md = chain(3)
    d = derive(md, samples=20)
    good = getattr(tree.Tree, broken)

    def without_arm(link, x):
        shifted = tree.Link(link.name, link.parent, link.coords, link.E, 0 * link.r, link.S, link.cJ,
                            link.inertia, link.fext)
        return good(shifted, x)

    monkeypatch.setattr(tree.Tree, broken, staticmethod(without_arm))
    trees, _ = tree.build_all(md, d.signals, ["torque"])
    with pytest.raises(CrossCheckError, match=r"chain3.*torque.*(articulated_body|composite_rigid_body|"
                                              r"recursive_newton_euler)~lagrange.*residual"):
        crosscheck_tree(md, d.equations, trees, d.signals, samples=20)


def _two_links(absolute: bool, loop: bool = False) -> Model:
    """A planar double pendulum: relative angles (a tree), absolute angles (the second angle moves
    the second link relative to the first together with the first angle), or a second joint to
    the ground (a loop)."""
    md = Model("pendulum2")
    m, L = md.parameter("m", 1.0, "kg", "mass"), md.parameter("L", 0.5, "m", "length")
    g = md.parameter("g", 9.81, "m/s^2", "gravity")
    a, b = md.coordinates("a b")
    N, O = md.inertial_frame("N")
    md.gravity(-g * N.y)
    A = N.orientnew("A", "Axis", [a, N.z])
    B = (N if absolute else A).orientnew("B", "Axis", [b, N.z if absolute else A.z])
    P1 = O.locatenew("P1", L * A.x)
    P2 = P1.locatenew("P2", L * B.x)
    md.body("one", P1, A, m, inertia_dyadic=inertia(A, 0, 0, 0.01))
    md.body("two", P2, B, m, inertia_dyadic=inertia(B, 0, 0, 0.01))
    md.joint("hinge1", GROUND, "one", O, axis=N.z)
    md.joint("hinge2", "one", "two", P1, axis=A.z)
    if loop:
        md.joint("hinge3", GROUND, "two", P2, axis=N.z)
    (tau,) = md.input("tau")
    md.torque(tau * N.z, "one")
    return md


def test_relative_angles_make_a_tree():
    d = derive(_two_links(absolute=False), samples=20)
    assert set(d.trees) == {"torque"} and not d.tree_skipped
    assert d.trees["torque"].depth == 2


@pytest.mark.parametrize("absolute, loop, reason", [
    (True, False, "coordinate a moves both body 'one' and body 'two'"),
    (False, True, "body 'two' hangs from two joints"),
])
def test_a_model_that_is_no_tree_says_why(absolute, loop, reason):
    md = _two_links(absolute, loop)
    sig = spatial.Signals.of(md, ["torque"])
    trees, why = tree.build_all(md, sig, ["torque"])
    assert not trees and reason in why["torque"]


def test_absolute_angles_fall_back_to_the_flat_routes():
    d = derive(_two_links(absolute=True), samples=20)
    assert not d.trees and "moves both" in d.tree_skipped["torque"]
    routes = {name: route for name, (route, _) in _sizes(d).items()}
    assert routes["mass_matrix"] == "lagrange" and routes["forward_dynamics"] in ("kane", "lagrange")


def test_constrained_tree_multipliers_equal_lagrange():
    """HOMER's casters hang from its body: the tree's Schur-complement multipliers are Lagrange's."""
    from derive.pipeline import load_model

    md = load_model("homer")
    eqs, _, sig = spatial.derive_all(md, ["torque"], {})
    trees, why = tree.build_all(md, sig, ["torque"])
    assert not why
    res = crosscheck_tree(md, eqs, trees, sig, samples=20)
    worst = {(r.pair, r.quantity): r.residual for r in res}
    assert worst[("articulated_body~lagrange", "lambda")] < 1e-12
    assert worst[("articulated_body~lagrange", "qdd")] < 1e-12


def test_joint_inertia_of_a_multi_dof_joint_is_inverted_stably():
    """A free-rolling disc hangs from the ground by five coordinates: its 5 x 5 joint inertia is
    solved by LDL^T, so the tree's accelerations keep Lagrange's to round-off at random states."""
    from tests.derive.test_spatial import disc

    d = derive(disc(), samples=24)
    worst = {(r.pair, r.quantity): r.residual for r in d.residuals}
    assert worst[("articulated_body~lagrange", "qdd")] < 1e-11
    assert np.isfinite(worst[("articulated_body~lagrange", "lambda")])


def test_a_body_without_a_coordinate_of_its_own_is_no_tree():
    """A body welded to the ground (no joint, no coordinate): the flat routes derive the model."""
    md = _two_links(absolute=False)
    N, O = md.inertial, md.origin
    md.body("stator", O.locatenew("G_stator", 0.1 * N.x), N, 2.0, inertia_dyadic=inertia(N, 0.01, 0.01, 0.01))
    sig = spatial.Signals.of(md, ["torque"])
    trees, why = tree.build_all(md, sig, ["torque"])
    assert not trees and "body 'stator' moves with no coordinate of its own relative to the ground" in why["torque"]
