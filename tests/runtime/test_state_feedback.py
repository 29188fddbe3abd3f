"""LQR about a trim and the compiled state-feedback loop, on the test quadrotor and the Whipple bicycle.

Oracles: python-control's ``dlqr`` for the gain, the emitted linear model for the Jacobians
(derived symbolically about the declared nominal, an independent route from the runtime's AD of
the forward dynamics), SciPy's ``solve_ivp`` (adaptive, tight tolerances) for the closed loop
with the input held over each period, and the loop written in Python for the assembly (noise,
delay line, limits). RK4 with 2.5 ms substeps is accurate to about ``h^4`` times the state's
fourth derivative, well below the 1e-7 the trajectories are compared at.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import runtime
from runtime.state_feedback import FeedbackRun, StateFeedbackLoop, linearize, lqr, state_names
from runtime.trim import trim

control = pytest.importorskip("control")

COORDS = ["x", "y", "z", "psi", "theta", "phi"]
REST = {**{c: 0.0 for c in COORDS}, **{c + "_d": 0.0 for c in COORDS}}
Q = np.r_[np.full(6, 10.0), np.ones(6)]
R = np.ones(4)
TS, STEPS = 0.01, 400


@pytest.fixture(scope="module")
def design(quadrotor):
    return lqr(quadrotor, trim(quadrotor, REST), Q, R, TS)


@pytest.fixture(scope="module")
def loop(quadrotor, tmp_path_factory):
    return StateFeedbackLoop(quadrotor, cache=tmp_path_factory.mktemp("feedback_cache"))


def offset(dx: float = 0.3) -> np.ndarray:
    z0 = np.zeros(12)
    z0[0] = dx
    return z0


def test_linearization_matches_the_emitted_linear_model(quadrotor):
    F, G = linearize(quadrotor, trim(quadrotor, REST))
    F_emitted, G_emitted = quadrotor.linear_model()
    np.testing.assert_allclose(F, F_emitted, atol=1e-12)
    np.testing.assert_allclose(G, G_emitted, atol=1e-12)
    assert state_names(quadrotor) == COORDS + [c + "_d" for c in COORDS]


def test_gains_equal_python_control(design):
    K, S, E = control.dlqr(design.Phi, design.Gamma, np.diag(Q), np.diag(R))
    np.testing.assert_allclose(design.K, K, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(design.S, S, rtol=1e-9)
    assert np.max(np.abs(design.poles)) < 1.0


def test_lqr_loop_converges_to_hover_as_solve_ivp_does(quadrotor, design, loop):
    reference = np.r_[design.z0, design.u0]
    res = loop.simulate(offset(), reference, [FeedbackRun(design.K)], Ts=TS, steps=STEPS, trace=True)
    Z, U = res.trace["z"][0], res.trace["u"][0]
    assert np.max(np.abs(Z[-1] - design.z0)) < 1e-3  # back at hover
    assert abs(Z[0, 0] - 0.3) == 0.0 and np.max(np.abs(Z[:, 0])) <= 0.3 + 1e-9

    def rate(_t, z, u):
        return np.r_[z[6:], quadrotor.forward_dynamics(z[:6], z[6:], u)]

    z = offset()
    for k in range(STEPS):
        u = design.u0 - design.K @ (z - design.z0)
        np.testing.assert_allclose(U[k], u, atol=1e-7)
        z = solve_ivp(rate, (0.0, TS), z, args=(u,), rtol=1e-12, atol=1e-12, method="DOP853").y[:, -1]
        np.testing.assert_allclose(Z[k + 1], z, atol=1e-7, err_msg=f"period {k}")


def test_noise_latency_and_limits_match_the_python_loop_and_act(design, loop):
    reference = np.r_[design.z0, design.u0]
    plain = FeedbackRun(design.K)
    noisy = FeedbackRun(design.K, sigma=0.002, seed=3)
    late = FeedbackRun(design.K, latency_steps=3)
    limited = FeedbackRun(design.K, u_min=2.5, u_max=3.3)
    runs = [plain, noisy, late, limited]
    res = loop.simulate(offset(), reference, runs, Ts=TS, steps=STEPS, trace=True)
    for i, run in enumerate(runs):
        py = loop.simulate_python(offset(), reference, run, Ts=TS, steps=STEPS)
        np.testing.assert_allclose(res.trace["z"][i], py.x, atol=1e-12, err_msg=f"run {i}")
        np.testing.assert_allclose(res.trace["u"][i], py.u, atol=1e-12, err_msg=f"run {i}")
    U = res.trace["u"]
    assert np.min(U[3]) >= 2.5 and np.max(U[3]) <= 3.3  # the limits hold
    assert res.saturated_fraction[3] > 0 and res.saturated_fraction[0] == 0
    assert np.max(U[0]) > 3.3 or np.min(U[0]) < 2.5  # the unlimited law asks for more
    assert not np.allclose(U[1], U[0], atol=1e-6)  # noise enters the law
    # latency: the late law acts on the initial state (the line holds the rest before t = 0) for four periods
    np.testing.assert_allclose(U[2, :4], np.tile(design.u0 - design.K @ (offset() - design.z0), (4, 1)), atol=1e-12)
    assert np.max(np.abs(U[0, 1] - U[0, 0])) > 1e-6
    assert res.error_max[2] > res.error_max[0]
    np.testing.assert_allclose(res.final[[0, 2, 3]], np.tile(design.z0, (3, 1)), atol=5e-3)


def test_bad_runs_are_refused(design, loop):
    with pytest.raises(ValueError, match="latency_steps = 9 exceeds"):
        loop.run_constants(FeedbackRun(design.K, latency_steps=9), TS)
    with pytest.raises(ValueError, match="u_min > u_max"):
        loop.run_constants(FeedbackRun(design.K, u_min=4.0, u_max=3.0), TS)
    with pytest.raises(ValueError, match="theta"):
        loop.run_constants(FeedbackRun(design.K[:, :6]), TS)


def test_whipple_lean_recovery_with_constraints():
    """A constrained model in the loop: the bicycle's lean and steer stabilized about its straight run."""
    bike = runtime.load("whipple")
    v = 3.0  # below the self-stable speeds: the loop must do the work
    fixed = {"x": 0.0, "y": 0.0, "psi": 0.0, "phi": 0.0, "th_R": 0.0, "delta": 0.0, "th_F": 0.0,
             "phi_d": 0.0, "delta_d": 0.0, "th_R_d": -v / bike.param("r_R")}
    point = trim(bike, fixed, guess={"theta": 0.3})
    d = lqr(bike, point, [10.0, 10.0, 1.0, 1.0], [1.0, 1.0], 0.01, states=["phi", "delta", "phi_d", "delta_d"])
    loop = StateFeedbackLoop(bike, backend="sx")
    z0 = d.z0.copy()
    z0[state_names(bike).index("phi")] = 0.05
    res = loop.simulate(z0, np.r_[d.z0, d.u0], [FeedbackRun(d.K), FeedbackRun(np.zeros_like(d.K))],
                        Ts=0.01, steps=300, trace=True)
    phi = res.trace["z"][:, :, state_names(bike).index("phi")]
    assert abs(phi[0, -1]) < 1e-3 and abs(phi[1, -1]) > 0.1  # stabilized, and falls without the law
    q = res.trace["z"][0, -1, :8]
    qd = loop.plant.speeds_numeric(q, res.trace["z"][0, -1, 8:], bike.params)
    np.testing.assert_allclose(bike.constraint_matrix(q) @ qd, 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="enters the rate"):
        lqr(bike, point, [1.0], [1.0, 1.0], 0.01, states=["phi"])


def test_mpc_in_the_loop_equals_lqr_and_respects_its_limits(quadrotor, design, loop):
    """The OSQP MPC on the generated quadrotor, called once per period by the Python loop.

    Linearized about the (constant) hover reference with the DARE terminal weight, the MPC's
    stage models are the LQR's ZOH model and, while no bound is active, its law is the LQR law;
    the difference is OSQP's tolerance. With thrust bounds the MPC keeps them itself.
    """
    from runtime.mpc import LTVMPC, MPCSettings
    from runtime.state_feedback import plant_dynamics

    reference = np.r_[design.z0, design.u0]
    settings = MPCSettings(horizon=20, Ts=TS, Q=np.diag(Q), R=np.diag(R), linearize_about="reference",
                           eps_abs=1e-9, eps_rel=1e-9, check_termination=25)
    mpc = LTVMPC(plant_dynamics(quadrotor), settings)
    small = offset(0.05)
    run = loop.simulate_python(small, reference, FeedbackRun(design.K), Ts=TS, steps=100,
                               controller=lambda k, z: mpc.step(z, design.z0, design.u0))
    lqr_run = loop.simulate(small, reference, [FeedbackRun(design.K)], Ts=TS, steps=100, trace=True)
    np.testing.assert_allclose(run.u, lqr_run.trace["u"][0], atol=1e-6)
    np.testing.assert_allclose(run.x, lqr_run.trace["z"][0], atol=1e-7)
    bounded = LTVMPC(plant_dynamics(quadrotor), MPCSettings(horizon=20, Ts=TS, Q=np.diag(Q), R=np.diag(R),
                                                            u_min=2.5, u_max=3.3))
    run = loop.simulate_python(offset(), reference, FeedbackRun(design.K), Ts=TS, steps=STEPS,
                               controller=lambda k, z: bounded.step(z, design.z0, design.u0))
    assert np.min(run.u) >= 2.5 - 1e-6 and np.max(run.u) <= 3.3 + 1e-6
    assert bounded.stats.fallbacks == 0
    np.testing.assert_allclose(run.x[-1], design.z0, atol=5e-3)
