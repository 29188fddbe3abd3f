"""State feedback on a model with a quaternion: the quadrotor on a free joint.

The linearization is in the tangent space (12 states for 13 coordinates and speeds), checked
against its closed form at hover and against the nonlinear flow (perturbed through ``integrate``,
measured through ``difference``); the compiled LQR loop brings the quadrotor back from an offset
and a tilt with its quaternion unit, and equals the Python loop.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

import runtime
from derive.emit import write
from derive.pipeline import derive
from runtime.plant import ConstrainedPlant
from runtime.state_feedback import FeedbackRun, StateFeedbackLoop, error_names, linearize, lqr, state_names
from runtime.trim import trim
from tests.models import quadrotor

HOVER = {"base_x": 0.0, "base_y": 0.0, "base_z": 0.0, "base_qx": 0.0, "base_qy": 0.0, "base_qz": 0.0, "base_qw": 1.0,
         **{f"base_{c}": 0.0 for c in ("vx", "vy", "vz", "wx", "wy", "wz")}}


@pytest.fixture(scope="module")
def quad(tmp_path_factory):
    root = tmp_path_factory.mktemp("quad_free")
    write(derive(quadrotor.build_free(), samples=8), root)
    model = runtime.load("quadrotor_free", root=root)
    return model, trim(model, HOVER)


def test_hover_and_its_tangent_linearization_in_closed_form(quad):
    model, point = quad
    np.testing.assert_allclose(point.u, 1.2 * 9.81 / 4, rtol=1e-12)
    speeds = [f"base_{c}" for c in ("vx", "vy", "vz", "wx", "wy", "wz")]
    assert error_names(model) == [f"delta_{s}" for s in speeds] + speeds
    assert state_names(model) == model.manifest["coordinates"] + speeds
    F, G = linearize(model, point)
    assert F.shape == (12, 12) and G.shape == (12, 4)
    want = np.zeros((12, 12))
    want[:6, 6:] = np.eye(6)  # the tangent coordinates' rates are the speeds
    want[6, 4], want[7, 3] = 9.81, -9.81  # a tilt turns gravity into the body's x and y
    np.testing.assert_allclose(F, want, atol=1e-12)
    l, k = 0.2, 0.016
    np.testing.assert_allclose(G[8], np.full(4, 1 / 1.2), rtol=1e-12)  # thrust along body z
    np.testing.assert_allclose(G[9], [0, l / 0.012, 0, -l / 0.012], atol=1e-12)  # roll from rotors 2 and 4
    np.testing.assert_allclose(G[11], -np.array(quadrotor.SPIN) * k / 0.022, atol=1e-12)


def test_the_linearization_is_the_flow_of_small_perturbations(quad):
    """error(flow(perturb(z0, eps e)), z0) / eps = expm(F t) e + O(eps): an independent route."""
    model, point = quad
    pl = ConstrainedPlant(model)
    F, _ = linearize(model, point)
    z0, tau, eps = point.state(model), 0.2, 1e-6
    rng = np.random.default_rng(0)
    for _ in range(3):
        e = rng.normal(size=12)
        z1 = pl.rollout(pl.perturb(z0, eps * e), point.u[None, :], Ts=tau, substeps=40)["z"][-1]
        np.testing.assert_allclose(pl.error(z1, z0) / eps, expm(F * tau) @ e, rtol=0, atol=1e-5 * np.linalg.norm(e))


def test_lqr_brings_it_back_with_unit_quaternions(quad):
    model, point = quad
    design = lqr(model, point, Q=np.r_[np.full(6, 10.0), np.ones(6)], R=np.full(4, 0.1), Ts=0.01)
    assert design.K.shape == (4, 12) and np.all(np.abs(design.poles) < 1)
    pl = ConstrainedPlant(model)
    tilt = np.r_[0.3, -0.2, 0.1, np.deg2rad(10), 0.0, 0.0, np.zeros(6)]
    z0 = pl.perturb(design.z0, tilt)
    loop = StateFeedbackLoop(model, backend="sx")
    ref = np.r_[design.z0, design.u0]
    runs = [FeedbackRun(theta=design.K), FeedbackRun(theta=design.K, sigma=1e-3, seed=1, latency_steps=1)]
    res = loop.simulate(z0, ref, runs, Ts=0.01, steps=400, trace=True)
    for r in range(2):
        assert np.linalg.norm(pl.error(res.final[r], design.z0)) < 0.02
        assert np.max(np.abs(np.linalg.norm(res.trace["z"][r, :, 3:7], axis=1) - 1)) < 1e-12
    py = loop.simulate_python(z0, ref, runs[1], Ts=0.01, steps=400)
    np.testing.assert_allclose(py.x, res.trace["z"][1], rtol=0, atol=1e-10)


def test_mpc_in_the_chart_equals_lqr(quad):
    """The MPC on the chart about hover (x = difference-based error): while no bound is active its
    law is the tangent-space LQR's (same linear model, DARE terminal weight); the difference is
    OSQP's tolerance. Its chart dynamics are exact: they equal the flow's through integrate."""
    from runtime.mpc import LTVMPC, MPCSettings
    from runtime.state_feedback import plant_dynamics

    model, point = quad
    pl = ConstrainedPlant(model)
    design = lqr(model, point, Q=np.r_[np.full(6, 10.0), np.ones(6)], R=np.full(4, 0.1), Ts=0.01)
    f = plant_dynamics(model, about=design.z0)
    rng = np.random.default_rng(5)
    e, u = rng.normal(size=12) * 0.3, design.u0 + rng.normal(size=4)
    z = pl.perturb(design.z0, e)

    def slope(h):  # d/dt error(flow(perturb(z0, e)), z0) by a forward difference, error O(h)
        return (pl.error(pl.rollout(z, u[None, :], Ts=h, substeps=1)["z"][-1], design.z0) - e) / h
    h = 1e-4
    richardson = 2 * slope(h / 2) - slope(h)  # error O(h^2)
    np.testing.assert_allclose(np.asarray(f(e, u)).ravel(), richardson, rtol=0, atol=1e-6)
    settings = MPCSettings(horizon=20, Ts=0.01, Q=np.diag(np.r_[np.full(6, 10.0), np.ones(6)]), R=np.diag(np.full(4, 0.1)),
                           linearize_about="reference", eps_abs=1e-9, eps_rel=1e-9, check_termination=25)
    mpc = LTVMPC(f, settings)
    loop = StateFeedbackLoop(model, backend="sx")
    ref = np.r_[design.z0, design.u0]
    z0 = pl.perturb(design.z0, np.r_[0.05, -0.03, 0.02, 0.05, 0.0, 0.0, np.zeros(6)])
    zero = np.zeros(12)
    run = loop.simulate_python(z0, ref, FeedbackRun(design.K), Ts=0.01, steps=60,
                               controller=lambda k, zm: mpc.step(pl.error(zm, design.z0), zero, design.u0))
    lqr_run = loop.simulate(z0, ref, [FeedbackRun(design.K)], Ts=0.01, steps=60, trace=True)
    np.testing.assert_allclose(run.u, lqr_run.trace["u"][0], atol=1e-6)


def test_the_mpc_compiled_in_the_loop_equals_osqps(quad):
    """mpc_law (qrqp, generated as C inside the loop): many bounded runs in one compiled call; its
    inputs equal the OSQP MPC's (the same QP: ZOH model, DARE terminal weight, input bounds) while a
    bound is active, and the LQR's while none is."""
    from runtime.mpc import LTVMPC, MPCSettings
    from runtime.state_feedback import mpc_law, plant_dynamics

    model, point = quad
    pl = ConstrainedPlant(model)
    Qd, Rd = np.r_[np.full(6, 10.0), np.ones(6)], np.full(4, 0.1)
    design = lqr(model, point, Q=Qd, R=Rd, Ts=0.01)
    lo, hi = 0.8 * design.u0, 1.25 * design.u0
    law = mpc_law(model, design, Qd, Rd, horizon=15, u_min=lo, u_max=hi)
    loop = StateFeedbackLoop(model, law=law, backend="c")
    ref = np.r_[design.z0, design.u0]
    z0 = pl.perturb(design.z0, np.r_[0.3, -0.2, 0.1, np.deg2rad(10), 0.0, 0.0, np.zeros(6)])
    runs = [FeedbackRun(theta=[0.0]), FeedbackRun(theta=[0.0], sigma=1e-3, seed=2, latency_steps=1)]
    res = loop.simulate(z0, ref, runs, Ts=0.01, steps=300, trace=True)
    U = res.trace["u"]
    assert U.min() >= lo.min() - 1e-9 and U.max() <= hi.max() + 1e-9 and res.saturated_fraction.max() == 0
    assert np.any(np.isclose(U[0], hi) | np.isclose(U[0], lo))  # the bounds are active at the start
    assert np.linalg.norm(pl.error(res.final[0], design.z0)) < 0.02
    settings = MPCSettings(horizon=15, Ts=0.01, Q=np.diag(Qd), R=np.diag(Rd), u_min=lo, u_max=hi,
                           linearize_about="reference", eps_abs=1e-10, eps_rel=1e-10, check_termination=25)
    osqp = LTVMPC(plant_dynamics(model, about=design.z0), settings)
    zero = np.zeros(12)
    py = StateFeedbackLoop(model, backend="sx").simulate_python(
        z0, ref, FeedbackRun(theta=design.K), Ts=0.01, steps=60,
        controller=lambda k, z: osqp.step(pl.error(z, design.z0), zero, design.u0))
    np.testing.assert_allclose(U[0, :60], py.u, atol=1e-5)
    free = mpc_law(model, design, Qd, Rd, horizon=15)  # no bounds: the LQR law
    e = np.r_[0.01, -0.02, 0.01, 0.02, 0.0, 0.01, np.zeros(6)]
    z = pl.perturb(design.z0, e)
    np.testing.assert_allclose(np.asarray(free(z, design.z0, design.u0, 0.0)).ravel(),
                               design.u0 - design.K @ pl.error(z, design.z0), atol=1e-9)
