"""MPC on the generated models (runtime.studies.mpc) against independent routes.

Oracles: the generated linear model (derive's own linearization) for the Leonard wrapper,
python-control (c2d + dlqr) for the unconstrained MPC, an exact bounded least-squares solve
(scipy's BVLS) of the condensed QP for the constrained first move, numpy evaluations of the
generated HOMER functions for the reduced model, and the generated motor model for the
voltage limits.
"""

from __future__ import annotations

import casadi as ca
import control
import numpy as np
import osqp
import pytest
import scipy.linalg
import scipy.optimize

import runtime
from runtime import trajectories as tr
from runtime.mpc import LTVMPC, MPCSettings, rk4_step, status_name
from runtime.studies import mpc as S
from runtime.studies.homer.setup import LIMITS

SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
TIGHT = dict(eps_abs=1e-11, eps_rel=1e-11, polish=True, max_iter=50000, jit=False)


@pytest.fixture(scope="module")
def leonard():
    return runtime.load("leonard")


@pytest.fixture(scope="module")
def homer():
    return runtime.load("homer")


def linear_function(F, G) -> ca.Function:
    x, u = ca.SX.sym("x", F.shape[0]), ca.SX.sym("u", G.shape[1])
    return ca.Function("lin", [x, u], [ca.mtimes(ca.DM(F), x) + ca.mtimes(ca.DM(G), u)])


def condensed(Phi, Gam, Q, R, P, N, x0):
    """1/2 U'HU + g'U of the horizon-N problem (Q on x_0..x_{N-1}, P on x_N)."""
    nx, nu = Gam.shape
    Sx = np.vstack([np.linalg.matrix_power(Phi, k) for k in range(N + 1)])
    Su = np.zeros(((N + 1) * nx, N * nu))
    for k in range(1, N + 1):
        for j in range(k):
            Su[k * nx:(k + 1) * nx, j * nu:(j + 1) * nu] = np.linalg.matrix_power(Phi, k - 1 - j) @ Gam
    Qb = scipy.linalg.block_diag(*([Q] * N + [P]))
    Rb = scipy.linalg.block_diag(*([R] * N))
    return 2 * (Su.T @ Qb @ Su + Rb), 2 * Su.T @ Qb @ Sx @ x0


# --------------------------------------------------------------------------- Leonard model
def test_leonard_wrapper_linearizes_to_generated_linear_model(leonard):
    f = S.leonard_dynamics(leonard)
    u0 = S.leonard_nominal_voltage(leonard)
    z, u = ca.SX.sym("z", 5), ca.SX.sym("u", 2)
    jac = ca.Function("j", [z, u], [ca.jacobian(f(z, u), z), ca.jacobian(f(z, u), u), f(z, u)])
    V = leonard.param("V")
    A, B, f0 = (np.asarray(a) for a in jac([V, 0, 0, 0, 0], u0))
    F, G = leonard.linear_model_motor()
    np.testing.assert_allclose(A, F, atol=1e-11)
    np.testing.assert_allclose(B, G, atol=1e-13)
    np.testing.assert_allclose(f0.ravel(), [0, 0, 0, V, 0], atol=1e-10)  # u0 holds V
    # off the line: the speeds of C satisfy the no-side-slip constraint (spec eq. 21)
    zr = np.array([3.9, 0.4, 1.0, 2.0, 0.7])
    zd = np.asarray(f(zr, u0 + [5.0, -3.0])).ravel()
    LA = leonard.param("L_A")
    assert abs(zd[2] * np.cos(zr[4]) - zd[3] * np.sin(zr[4]) + LA * zr[1]) < 1e-14
    qdd = leonard.forward_dynamics_motor(zr[2:], zd[2:], u0 + [5.0, -3.0])
    np.testing.assert_allclose(zd[1], qdd[2], atol=1e-12)


def test_leonard_lane_change_reference_is_a_trajectory(leonard):
    n, Ts = 701, 0.01  # fine sampling so central differences are an accurate oracle
    ref = S.leonard_reference(leonard, "lane_change", n, Ts=Ts)
    f = S.leonard_dynamics(leonard).map(n)
    zd = np.asarray(f(ref.x.T, ref.u.T)).T
    # every rate of the model at (z_ref, u_ref) is the derivative of the sampled reference:
    # positions and heading through the constraint, speed and yaw rate through the
    # feed-forward voltages
    num = np.gradient(ref.x, Ts, axis=0, edge_order=2)
    scale = np.abs(num).max(axis=0)
    # away from the step's ends, where higher derivatives jump (differences are poor there)
    t0, t1 = ref.info["start"], ref.info["start"] + ref.info["duration"]
    ok = (np.abs(ref.t - t0) > 0.05) & (np.abs(ref.t - t1) > 0.05)
    ok[[0, -1]] = False
    np.testing.assert_allclose(zd[ok] / scale, num[ok] / scale, atol=1e-3)
    assert abs(ref.x[-1, 2] - (3.5 - 0.0)) < 1e-9 and abs(ref.x[-1, 4]) < 1e-12
    assert np.degrees(ref.x[:, 4].max()) > 20  # it really changes lanes


def test_unconstrained_mpc_with_dare_terminal_cost_is_the_lqr(leonard):
    F, G, _, _ = S.leonard_linear(leonard)
    Ts, N = S.LEONARD_TS, 15
    sys_d = control.c2d(control.ss(F, G, np.eye(5), np.zeros((5, 2))), Ts, method="zoh")
    K, _, _ = control.dlqr(sys_d.A, sys_d.B, S.LEONARD_Q, S.LEONARD_R)
    mpc = LTVMPC(linear_function(F, G), MPCSettings(horizon=N, Ts=Ts, Q=S.LEONARD_Q,
                                                        R=S.LEONARD_R, **TIGHT))
    rng = np.random.default_rng(0)
    for _ in range(3):
        x0 = rng.normal(size=5) * [0.1, 0.05, 0.3, 0.3, 0.05]
        mpc.reset()
        u = mpc.step(x0, np.zeros(5))
        assert mpc.last_status == SOLVED
        np.testing.assert_allclose(u, -K @ x0, atol=1e-8)


def test_constrained_first_move_matches_exact_bounded_least_squares(leonard):
    F, G, Phi, Gam = S.leonard_linear(leonard)
    N, lim = 12, S.LEONARD_LIMIT
    mpc = LTVMPC(linear_function(F, G), MPCSettings(
        horizon=N, Ts=S.LEONARD_TS, Q=S.LEONARD_Q, R=S.LEONARD_R, u_min=-lim, u_max=lim,
        **TIGHT))
    x0 = np.array([0.0, 0.1, 1.5, 0.0, 0.15])
    u = mpc.step(x0, np.zeros(5))
    assert mpc.last_status == SOLVED
    P = scipy.linalg.solve_discrete_are(Phi, Gam, S.LEONARD_Q, S.LEONARD_R)
    H, g = condensed(Phi, Gam, S.LEONARD_Q, S.LEONARD_R, P, N, x0)
    L = np.linalg.cholesky(H)  # 1/2 U'HU + g'U = 1/2 |L'U + L^-1 g|^2 + const
    ref = scipy.optimize.lsq_linear(L.T, -np.linalg.solve(L, g), bounds=(-lim, lim),
                                    method="bvls", tol=1e-14)
    assert np.sum(np.isclose(np.abs(ref.x), lim, atol=1e-9)) >= 3  # limits really bind
    np.testing.assert_allclose(u, ref.x[:2], atol=1e-6)
    np.testing.assert_allclose(mpc.plan[1].ravel(), ref.x, atol=1e-6)


def test_leonard_mpc_respects_limits_and_beats_clipped_lqr_on_lane_change(leonard):
    ref = S.leonard_reference(leonard, "lane_change", 60)
    mpc = S.leonard_mpc(leonard, 15, jit=False)
    r = S.leonard_loop(leonard, ref, 40, "mpc", horizon=15, mpc=mpc)
    q = S.leonard_loop(leonard, ref, 40, "lqr", horizon=15)
    assert r.metrics["fallbacks"] == 0 and set(r.status) == {"OSQP_SOLVED"}
    assert r.metrics["max_abs_correction_V"] <= S.LEONARD_LIMIT + 1e-6
    assert q.metrics["limit_active_steps"] > 0  # the limits bind for the LQR
    assert r.metrics["max_abs_cross_track_m"] < 0.6 * q.metrics["max_abs_cross_track_m"]


def test_infeasible_state_bound_falls_back_and_is_counted(leonard):
    u0 = S.leonard_nominal_voltage(leonard)
    V = leonard.param("V")
    mpc = S.leonard_mpc(leonard, 10, jit=False, x_min=[-np.inf, -np.inf, -0.05, -np.inf, -np.inf],
                        x_max=[np.inf, np.inf, 0.05, np.inf, np.inf], max_iter=20000)
    T = 11
    xr = np.zeros((T, 5))
    xr[:, 0], xr[:, 3] = V, V * S.LEONARD_TS * np.arange(T)
    ur = np.tile(u0, (T - 1, 1))
    # 1 m off a +-5 cm corridor: no input can bring x back by the next sample
    u = mpc.step(xr[0] + [0, 0, 1.0, 0, 0], xr, ur)
    assert mpc.last_fallback and mpc.stats.fallbacks == 1
    assert "INFEASIBLE" in status_name(mpc.last_status)
    np.testing.assert_array_equal(u, u0)  # no plan yet: the (clipped) reference input
    u = mpc.step(xr[0] + [0, 0, 0.01, 0, 0], xr, ur)  # inside the corridor: solved again
    assert mpc.last_status == SOLVED and not mpc.last_fallback and mpc.stats.fallbacks == 1
    assert sum(mpc.stats.status_counts.values()) == 2


def eq87_at_C(leonard, Ts):
    """Eq. 87 (printed signs) transcribed from the thesis, moved to C, times the sigmas."""
    m, L, W, R, LA, LB, V = (leonard.param(k) for k in ("m", "L", "W", "R", "L_A", "L_B", "V"))
    beta = W / (2.0 * (m * (L**2 + W**2) / 12.0 + m * (LA - LB) ** 2))  # eqs. 9-10, 38
    sy, sp = 9.81 * np.cos(np.pi / 4), beta * m * 9.81 * np.sin(np.pi / 4)
    Gd = np.array([[-Ts * sy, -R / (2 * Ts)], [Ts * sp, R / (W * Ts)],
                   [-V * Ts**3 / 2 * sp, -V * Ts * R / W], [-Ts**2 / 2 * sy, -R / 2],
                   [Ts**2 / 2 * sp, R / W]])
    T = np.eye(5)
    T[2, 4] = -LA
    return T @ Gd * np.deg2rad([5.0, 10.0])


@pytest.mark.parametrize("encoders", [False, True])
def test_lqg_design_against_python_control(leonard, encoders):
    d = S.leonard_lqg_design(leonard, encoders=encoders)
    Ts = S.LEONARD_TS
    np.testing.assert_allclose(d["Gd"], eq87_at_C(leonard, Ts), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(S.leonard_noise_input(leonard), d["Gd"], rtol=1e-12, atol=1e-15)
    F, G = leonard.linear_model_motor()
    sys_d = control.c2d(control.ss(F, G, np.eye(5), np.zeros((5, 2))), Ts, method="zoh")
    K, _, _ = control.dlqr(sys_d.A, sys_d.B, S.LEONARD_Q, S.LEONARD_R)
    np.testing.assert_allclose(d["K"], K, rtol=1e-8)
    assert d["H"].shape == ((4, 5) if encoders else (2, 5))
    sig = [0.02, 0.02] + ([3 * 2 * np.pi / (1000 * Ts)] * 2 if encoders else [])  # Section 4.1.1
    np.testing.assert_allclose(np.sqrt(np.diag(d["R"])), sig, rtol=1e-12)
    L, _, _ = control.dlqe(sys_d.A, np.eye(5), d["H"], d["Gd"] @ d["Gd"].T, d["R"])
    np.testing.assert_allclose(d["L"], L, rtol=1e-6, atol=1e-9)  # the predictor gain


def test_noise_plant_is_the_mpc_wrapper_plus_the_jump(leonard):
    # the Leonard study's plant (deviation state, its own right-hand side) against this
    # module's wrapper on absolute coordinates: the same state [v, phid, x, y, phi]
    from runtime.studies.leonard import Case, Leonard, MonteCarlo

    mc = MonteCarlo(Leonard(leonard), Case(encoders=True, Ts=S.LEONARD_TS))
    cfg, d = mc.config(0.0, p=leonard.params)
    F = rk4_step(S.leonard_dynamics(leonard), S.LEONARD_TS, 10)
    V = leonard.param("V")
    x = np.array([0.3, -0.4, 0.5, -0.2, 0.6])  # far from the line: nonlinear terms matter
    du, w = np.array([7.0, -3.0]), np.array([0.8, -1.3])
    got = np.asarray(mc.plant_function()(x, du, w, cfg)).ravel()
    ref = np.asarray(F(x + [V, 0, 0, 0, 0], d["u0"] + du)).ravel() - [V, 0, 0, V * S.LEONARD_TS, 0]
    np.testing.assert_allclose(got, ref + d["Gd"] @ w, atol=1e-10)


@pytest.fixture(scope="module")
def small_noise(leonard):
    return S.leonard_lqg_monte_carlo(leonard, n_runs=4, n_steps=60, burn_in=20, noise_scale=0.01,
                                     laws=("lqg", "mpc_linear"), seed=3)


def test_mpc_linear_in_the_noise_loop_is_the_compiled_lqg(small_noise):
    # Python loop with OSQP (unconstrained here: it is the LQR) against the study's compiled
    # rollout of -K x_hat, same draws: the two loops are the same loop
    a, b = small_noise["lqg"], small_noise["mpc_linear"]
    assert b["saturated_fraction"] == 0.0 and b["fallbacks"] == 0
    scale = np.abs(a["x_traj"]).max()
    np.testing.assert_allclose(b["x_traj"], a["x_traj"], atol=1e-5 * scale)


def test_noise_loop_at_small_noise_matches_lyapunov_both_sensor_sets(leonard):
    for enc in (True, False):
        r = S.leonard_lqg_monte_carlo(leonard, n_runs=64, n_steps=320, burn_in=80,
                                      noise_scale=0.01, laws=("lqg",), seed=1, encoders=enc)
        assert r["lqg"]["diverged_runs"] == 0
        assert r["lqg"]["sigma_x_m"] == pytest.approx(r["lyapunov_sigma_x_m"], rel=0.08), enc
    with pytest.raises(ValueError, match="laws"):
        S.leonard_lqg_monte_carlo(leonard, laws=("pid",))


# --------------------------------------------------------------------------- HOMER
def test_homer_reduced_model_recovers_caster_rates(homer):
    hf = S.homer_functions(homer, {"phi1": 0.2, "phi2": 2.3, "phi3": 4.0})
    p = hf.p
    rng = np.random.default_rng(4)
    for _ in range(3):
        x, u = rng.normal(size=9), rng.normal(size=6) * 20
        qd = np.asarray(hf.qd(x)).ravel()
        A = homer.constraint_matrix(x[:6], p)
        np.testing.assert_allclose(qd[:3], x[6:], atol=0)
        assert np.abs(A @ qd).max() < 1e-13
        qdd = homer.forward_dynamics(x[:6], qd, u, p)
        xd = np.asarray(hf.f(x, u)).ravel()
        np.testing.assert_allclose(xd, np.concatenate([qd, qdd[:3]]), atol=1e-12)
        np.testing.assert_allclose(np.asarray(hf.voltage(x, u)).ravel(),
                                   homer.motor_voltage(x[:6], qd, u, p), atol=1e-12)


def test_homer_mpc_keeps_voltage_limits_and_constraint_drift(homer):
    hf = S.homer_functions(homer)
    N = 8
    traj = tr.circle(1.0, S.AGGRESSIVE_KWC, Ts=S.HOMER_TS, limits=LIMITS)
    traj = traj.sample(traj.t[:115])  # acceleration to the cruise speed: the limits bind
    ref = S.homer_reference(homer, traj, hf, extra=N + 1)
    n = traj.t.size
    mpc = S.homer_mpc(hf, N, jit=False)
    r = S.homer_loop(homer, ref, n, hf, "mpc", N, mpc=mpc)
    pd = S.homer_loop(homer, ref, n, hf, "pd", N)
    m = r.metrics
    assert pd.metrics["commanded_max_voltage_V"] > 25.0  # the PD law asks for more than 24 V
    assert m["fallbacks"] == 0
    assert m["commanded_max_voltage_V"] <= hf.V_max + 1e-3  # the QP itself keeps the limit
    assert m["voltage_at_limit_steps"] > 0  # ... and it is active
    assert m["limiter_active_steps"] == 0
    assert m["max_constraint_drift"] < 1e-7 and m["wrapper_drift"] < 1e-13
    assert m["max_pos_error_m"] < pd.metrics["max_pos_error_m"]


def test_bad_arguments_raise(leonard):
    with pytest.raises(ValueError, match="kind"):
        S.leonard_reference(leonard, "spiral", 10)
    ref = S.leonard_reference(leonard, "line", 10)
    with pytest.raises(ValueError, match="samples"):
        S.leonard_loop(leonard, ref, 20, "mpc", horizon=5)
    with pytest.raises(ValueError, match="controller"):
        S.leonard_loop(leonard, ref, 2, "pid", horizon=5)


def test_demo_prints_one_mpc_run(capsys):
    S.demo()
    out = capsys.readouterr().out
    assert "MPC" in out and "LQR" in out and "OSQP_SOLVED" in out and "fallbacks 0" in out


@pytest.mark.slow
def test_run_quick_writes_figures_and_entries(tmp_path):
    from runtime.report import Entry

    res = S.run(tmp_path, quick=True)
    assert all((tmp_path / f["file"]).stat().st_size > 10_000 for f in res["figures"])
    assert res["entries"] and all(isinstance(e, Entry) for e in res["entries"])
    m = res["metrics"]
    assert m["homer"]["circle_kwc8"]["mpc"]["max_abs_voltage_V"] <= 24.0 + 1e-6
    assert m["leonard"]["line"]["mpc"]["fallbacks"] == 0
