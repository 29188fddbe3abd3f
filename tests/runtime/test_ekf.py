"""Tests for runtime.ekf: prediction against solve_ivp and Van Loan, updates against the Joseph
form of runtime.estimation, late measurements against in-order processing, NEES over Monte
Carlo runs of HOMER (truth by solve_ivp), and the zero-jerk filter against python-control.

HOMER runs with the asymmetric pivot set phi = 0.2, 2.3, 4.0 rad (spec: with equal spacing
M is constant and sign errors hide)."""

from __future__ import annotations

import casadi as ca
import control
import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from scipy.integrate import solve_ivp

from runtime import ekf as E
from runtime.estimation import kalman_update
from runtime.studies.homer import ekf as H
from runtime.studies.homer.setup import LIMITS
from runtime.trajectories import circle

ASYM = {"phi1": 0.2, "phi2": 2.3, "phi3": 4.0}
GRID, TICK, VIC, LAT = 600, 24, 5, 144          # 600 Hz grid: 25 Hz control, 120 Hz poses, 0.24 s
QC = np.diag([1e-5, 1e-5, 4e-5])                # acceleration PSD of truth and filter
SENSING = H.Sensing(accel_psd=tuple(np.diag(QC)))


@pytest.fixture(scope="module")
def homer():
    return H.model_pieces(ASYM)


@pytest.fixture(scope="module")
def filt(homer):
    return H.build_filter(SENSING, model=homer, jit=True)


def cruise_state(homer, t0=10.0):
    """A state on the 1.5 m circle at cruise speed, casters trailing."""
    ref = circle(1.5, t=[t0], limits=LIMITS)
    th = H.aligned_casters(ref.q1[0], ref.q1d[0], homer.p, homer.sx.param_names)
    return np.r_[ref.q1[0], th, ref.q1d[0]]


# --------------------------------------------------------------------------- model and prediction
def test_reduced_dynamics_respect_constraint_and_forward_dynamics(homer):
    rng = np.random.default_rng(0)
    A_f, fd = homer.sx.constraint_matrix.casadi, homer.sx.forward_dynamics.casadi
    for _ in range(5):
        x, u = rng.standard_normal(9), 20 * rng.standard_normal(6)
        qd = homer.speeds(x)[0]
        A = np.array(A_f(x[:6], homer.p))
        # the dependent speeds come from a backward-stable 3x3 solve: |A qd| is rounding of
        # size eps cond(A_d) |A| |qd| (constant 32 for the solve, products and sums)
        bound = 32 * np.finfo(float).eps * np.linalg.cond(A[:, 3:]) * (np.abs(A) @ np.abs(qd))
        assert np.all(np.abs(A @ qd) <= bound)
        np.testing.assert_array_equal(qd[:3], x[6:])
        xdot = np.array(homer.f(x, u)).ravel()
        np.testing.assert_allclose(xdot[:6], qd, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(xdot[6:], np.array(fd(x[:6], qd, u, homer.p)).ravel()[:3], rtol=1e-12)


def test_predicted_mean_matches_solve_ivp(homer, filt):
    x0, u = cruise_state(homer), np.array([5.0, -3.0, 2.0, 4.0, 1.0, -2.0])
    sol = solve_ivp(lambda t, y: np.array(homer.f(y, u)).ravel(), (0, 0.1), x0, method="DOP853",
                    rtol=1e-12, atol=1e-14)
    x1, _ = filt.predict(x0, np.eye(9) * 1e-6, u, 0.1)
    np.testing.assert_allclose(x1, sol.y[:, -1], rtol=0, atol=1e-9)


def test_predicted_covariance_matches_finite_difference_riccati(homer, filt):
    """P_dot = F P + P F^T + G Qc G^T with F by central differences, integrated by solve_ivp."""
    x0, u = cruise_state(homer), np.array([5.0, -3.0, 2.0, 4.0, 1.0, -2.0])
    rng = np.random.default_rng(1)
    B = rng.standard_normal((9, 9)) * 1e-3
    P0 = B @ B.T + 1e-7 * np.eye(9)
    G = np.vstack([np.zeros((6, 3)), np.eye(3)])
    fx = lambda x: np.array(homer.f(x, u)).ravel()

    def rhs(t, z):
        x, P = z[:9], z[9:].reshape(9, 9)
        h = 1e-6
        F = np.column_stack([(fx(x + h * e) - fx(x - h * e)) / (2 * h) for e in np.eye(9)])
        return np.r_[fx(x), (F @ P + P @ F.T + G @ QC @ G.T).ravel()]

    sol = solve_ivp(rhs, (0, 0.2), np.r_[x0, P0.ravel()], method="DOP853", rtol=1e-10, atol=1e-16)
    _, P1 = filt.predict(x0, P0, u, 0.2)
    P_ref = sol.y[9:, -1].reshape(9, 9)
    np.testing.assert_allclose(P1, P_ref, rtol=0, atol=1e-6 * np.abs(P_ref).max())
    assert np.abs(P1 - P0).max() > 1e-3 * np.abs(P0).max()  # the prediction did change P


def test_linear_model_prediction_matches_van_loan():
    """For x_dot = A x + B u the prediction is expm (mean) and Van Loan's formula (covariance)."""
    rng = np.random.default_rng(2)
    A, Bu, G = rng.standard_normal((4, 4)), rng.standard_normal((4, 2)), rng.standard_normal((4, 2))
    Qc = np.array([[2.0, 0.3], [0.3, 1.0]])
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    f = ca.Function("f", [x, u], [ca.DM(A) @ x + ca.DM(Bu) @ u])
    h = ca.Function("h", [x], [x[:2]])
    kf = E.ContinuousDiscreteEKF(f, Qc, [E.Sensor("y", h, np.eye(2))], G=G, max_step=1e-3)
    x0, u0, P0, T = rng.standard_normal(4), rng.standard_normal(2), np.eye(4), 0.3
    x1, P1 = kf.predict(x0, P0, u0, T)
    M = scipy.linalg.expm(np.block([[A, Bu], [np.zeros((2, 6))]]) * T)
    np.testing.assert_allclose(x1, M[:4, :4] @ x0 + M[:4, 4:] @ u0, rtol=1e-10)
    V = scipy.linalg.expm(np.block([[-A, G @ Qc @ G.T], [np.zeros((4, 4)), A.T]]) * T)
    Phi = V[4:, 4:].T
    np.testing.assert_allclose(P1, Phi @ P0 @ Phi.T + Phi @ V[:4, 4:], rtol=1e-9)
    np.testing.assert_allclose(kf.jacobian(x0, u0), A, rtol=1e-14)


# --------------------------------------------------------------------------- updates
def test_pose_update_equals_joseph_form_of_estimation(homer, filt):
    rng = np.random.default_rng(3)
    x = cruise_state(homer)
    B = rng.standard_normal((9, 9)) * 1e-3
    P = B @ B.T + 1e-8 * np.eye(9)
    y = x[:3] + rng.standard_normal(3) * 1e-3
    up = filt.update(x, P, "vicon", y)
    Hm = np.eye(9)[:3]
    Rm = np.diag(np.square(SENSING.vicon_sigma))
    x_ref, P_ref, _ = kalman_update(x, P, y, Hm, Rm)
    np.testing.assert_allclose(up.x, x_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(up.P, P_ref, rtol=1e-9, atol=1e-12 * np.abs(P).max())
    S = Hm @ P @ Hm.T + Rm
    np.testing.assert_allclose(up.nis, (y - x[:3]) @ np.linalg.solve(S, y - x[:3]), rtol=1e-10)


def test_encoder_update_linearizes_like_finite_differences(homer, filt):
    """Nonlinear h (caster angles, wheel rates D^T qd / r): EKF update = linear update with H
    by central differences on the innovation y - h(x)."""
    rng = np.random.default_rng(4)
    x = cruise_state(homer)
    P = np.diag(np.square([1e-3, 1e-3, 2e-3, 1e-2, 1e-2, 1e-2, 1e-3, 1e-3, 2e-3]))
    hx = lambda z: np.r_[z[3:6], homer.wheel_fast(z)[0]]
    y = hx(x) + rng.standard_normal(9) * 1e-3
    d = 1e-6
    Hm = np.column_stack([(hx(x + d * e) - hx(x - d * e)) / (2 * d) for e in np.eye(9)])
    Rm = np.diag([SENSING.caster_sigma**2] * 3 + [SENSING.wheel_sigma**2] * 6)
    x_ref, P_ref, _ = kalman_update(x, P, y - hx(x) + Hm @ x, Hm, Rm)
    up = filt.update(x, P, "encoders", y)
    np.testing.assert_allclose(up.x, x_ref, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(up.P, P_ref, rtol=1e-5, atol=1e-6 * np.abs(P).max())
    assert np.abs(up.x - x).max() > 1e-5  # the measurement moved the estimate


def test_angle_innovation_is_wrapped(homer, filt):
    x = cruise_state(homer)
    P = np.eye(9) * 1e-6
    y = x[:3] + np.array([1e-3, 0.0, 2e-3])
    a = filt.update(x, P, "vicon", y)
    b = filt.update(x, P, "vicon", y + np.array([0.0, 0.0, 2 * np.pi]))
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.innovation, a.innovation, atol=1e-12)


def test_bad_inputs_raise(homer, filt):
    x = cruise_state(homer)
    with pytest.raises(ValueError, match="shape"):
        filt.predict(x[:8], np.eye(9), np.zeros(6), 0.1)
    with pytest.raises(ValueError, match="NaN"):
        filt.update(x, np.eye(9), "vicon", [np.nan, 0, 0])
    with pytest.raises(ValueError, match="unknown sensor"):
        filt.update(x, np.eye(9), "lidar", [0, 0, 0])
    with pytest.raises(ValueError, match="dt"):
        filt.predict(x, np.eye(9), np.zeros(6), -1.0)
    xs = ca.SX.sym("x", 9)
    s = E.Sensor("a", ca.Function("h", [xs], [xs[0]]), np.eye(1))
    with pytest.raises(ValueError, match="duplicate"):
        E.ContinuousDiscreteEKF(homer.f, QC, [s, s], G=np.vstack([np.zeros((6, 3)), np.eye(3)]))
    with pytest.raises(ValueError, match="older than the retained history"):
        t = E.TimestampedEKF(filt, 1.0, x, np.eye(9) * 1e-6, np.zeros(6), horizon=0.5)
        t.add_measurement(0.5, "vicon", x[:3])


# --------------------------------------------------------------------------- truth and Monte Carlo
def simulate_truth(homer, runs: int, n_ticks: int, seed: int) -> dict:
    """Closed-loop HOMER truth by solve_ivp, stacked over runs: PD on the true state at 25 Hz
    (zero-order hold), white-ish acceleration disturbance held per 1/120 s (PSD QC), states at
    every 1/120 s and every control time, and the inputs applied."""
    rng = np.random.default_rng(seed)
    t0 = 10.0
    ref = circle(1.5, t=t0 + np.arange(n_ticks * TICK + 1) / GRID, limits=LIMITS)
    x0 = cruise_state(homer, t0)
    X = np.tile(x0, (runs, 1))
    fmap = homer.f.map(runs)
    G = np.vstack([np.zeros((6, 3)), np.eye(3)])
    bounds = sorted(set(range(0, n_ticks * TICK + 1, VIC)) | set(range(0, n_ticks * TICK + 1, TICK)))
    states, inputs = {0: X.copy()}, {}
    U = W = None
    for a, b in zip(bounds[:-1], bounds[1:]):
        if a % TICK == 0:
            U = np.array([homer.fast.pd_control(x[:6], homer.speeds(x)[0], ref.q1dd[a], x[:3] - ref.q1[a],
                                                x[6:] - ref.q1d[a], np.full(3, 5.0), np.full(3, 4.5),
                                                p=homer.p) for x in X])
            inputs[a] = U
        if a % VIC == 0:
            W = rng.standard_normal((runs, 3)) * np.sqrt(np.diag(QC) * GRID / VIC)

        def rhs(t, y, U=U, W=W):
            Xs = y.reshape(runs, 9)
            return (np.array(fmap(Xs.T, U.T)).T + W @ G.T).ravel()

        sol = solve_ivp(rhs, (a / GRID, b / GRID), X.ravel(), method="DOP853", rtol=1e-10, atol=1e-13)
        X = sol.y[:, -1].reshape(runs, 9)
        states[b] = X.copy()
    return {"states": states, "inputs": inputs, "n_ticks": n_ticks, "runs": runs, "rng": rng, "x0": x0}


def measurement_events(homer, truth, run: int, rng) -> list[tuple[int, int, str, np.ndarray]]:
    """(arrival, stamp, sensor, y) on the grid: VICON 0.24 s late, encoders current."""
    ev = []
    for k, X in truth["states"].items():
        x = X[run]
        if k % VIC == 0:
            ev.append((k + LAT, k, "vicon", x[:3] + rng.standard_normal(3) * SENSING.vicon_sigma))
        if k % TICK == 0:
            y = np.r_[x[3:6] + rng.standard_normal(3) * SENSING.caster_sigma,
                      homer.wheel_fast(x)[0] + rng.standard_normal(6) * SENSING.wheel_sigma]
            ev.append((k, k, "encoders", y))
    return sorted(ev, key=lambda e: (e[0], e[1]))


P0 = np.diag(np.square([1e-3, 1e-3, 2e-3, 2e-3, 2e-3, 2e-3, 1e-3, 1e-3, 2e-3]))


def run_late_filter(filt, truth, run, events, x_hat0, queries=None):
    """Feed events in arrival order, estimate at every control time, set the input there."""
    tekf = E.TimestampedEKF(filt, 0.0, x_hat0, P0, truth["inputs"][0][run], horizon=0.5)
    out, i = [], 0
    for k in range(0, truth["n_ticks"] * TICK + 1, TICK):
        while i < len(events) and events[i][0] <= k:
            tekf.add_measurement(events[i][1] / GRID, events[i][2], events[i][3])
            i += 1
        est = tekf.estimate(k / GRID)
        out.append(est)
        if k in truth["inputs"]:
            tekf.set_input(k / GRID, truth["inputs"][k][run])
    return tekf, out


@pytest.fixture(scope="module")
def monte_carlo(homer):
    return simulate_truth(homer, runs=16, n_ticks=60, seed=11)


def test_nees_over_monte_carlo_within_chi2_bounds(homer, filt, monte_carlo):
    """Estimate at the control time (poses 0.24 s late): NEES averaged over 16 runs inside the
    two-sided 95 % chi-square bounds at (nearly) every control time."""
    truth, M = monte_carlo, monte_carlo["runs"]
    rng = np.random.default_rng(5)
    nees, nis = [], []
    for r in range(M):
        x_hat0 = truth["x0"] + rng.multivariate_normal(np.zeros(9), P0)
        tekf, est = run_late_filter(filt, truth, r, measurement_events(homer, truth, r, rng), x_hat0)
        ticks = range(0, truth["n_ticks"] * TICK + 1, TICK)
        err = np.array([truth["states"][k][r] - e.x for k, e in zip(ticks, est)])
        nees.append(E.nees(err, np.array([e.P for e in est])))
        nis += list(tekf.stats.nis["vicon"].values())
    nees = np.array(nees)
    lo, hi = E.chi2_bounds(9, M)
    mean_t = nees.mean(axis=0)
    inside = np.mean((mean_t >= lo) & (mean_t <= hi))
    assert inside >= 0.85, f"only {inside:.0%} of the times inside [{lo:.2f}, {hi:.2f}]"
    assert lo <= nees.mean() <= hi
    # the test has power: a covariance twice too large (or half) leaves the bounds
    assert not lo <= nees.mean() / 2 <= hi and not lo <= nees.mean() * 2 <= hi
    # innovations of the late pose updates: NIS averages the measurement dimension
    assert abs(np.mean(nis) / 3 - 1) < 0.1


def test_late_measurements_equal_in_order_processing(homer, filt, monte_carlo):
    """Arrival order with rollbacks gives what an in-order filter gives, to round-off, both at
    the control times (from what had arrived) and afterwards (from everything)."""
    truth, rng = monte_carlo, np.random.default_rng(6)
    events = measurement_events(homer, truth, 0, rng)
    x_hat0 = truth["x0"] + 1e-3
    late, est = run_late_filter(filt, truth, 0, events, x_hat0)
    assert late.stats.rollbacks > 20
    inputs = [(k, "u", u[0]) for k, u in truth["inputs"].items()]

    def in_order(arrived_by: int) -> E.TimestampedEKF:
        f = E.TimestampedEKF(filt, 0.0, x_hat0, P0, truth["inputs"][0][0], horizon=100.0)
        items = [(s, name, y) for (a, s, name, y) in events if a <= arrived_by]
        items += [(k, None, u) for (k, _, u) in inputs if k < arrived_by]
        for s, name, y in sorted(items, key=lambda e: (e[0], e[1] is None)):
            if name is None:
                f.set_input(s / GRID, y)
            else:
                f.add_measurement(s / GRID, name, y)
        return f

    for tick in (12, 30, 59):
        k = tick * TICK
        ref = in_order(k).estimate(k / GRID)
        np.testing.assert_allclose(est[tick].x, ref.x, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(est[tick].P, ref.P, rtol=1e-11, atol=1e-20)
    # once the rest has arrived, the late filter's history is the in-order filter's
    k_end = truth["n_ticks"] * TICK
    for a, stamp, name, y in events:
        if a > k_end:
            late.add_measurement(stamp / GRID, name, y)
    full = in_order(10**9)
    t_end = k_end / GRID
    for t in np.linspace(max(late.history_start, t_end - 0.4), t_end, 7):
        np.testing.assert_allclose(late.estimate(t).x, full.estimate(t).x, rtol=1e-13, atol=1e-15)


def test_stale_measurements_dropped_or_raised(homer, filt):
    x = cruise_state(homer)
    t = E.TimestampedEKF(filt, 0.0, x, P0, np.zeros(6), horizon=0.1, on_stale="drop")
    for k in range(1, 11):
        t.add_measurement(0.04 * k, "vicon", x[:3])
        t.estimate(0.04 * k)
    assert t.history_start > 0.2
    assert t.add_measurement(0.05, "vicon", x[:3]) is False and t.stats.stale == 1
    with pytest.raises(ValueError, match="precedes"):
        t.estimate(0.01)


# --------------------------------------------------------------------------- zero-jerk filter
def test_zero_jerk_covariance_matches_van_loan():
    T, q, s = 0.01, 3.0, 1e-3
    Phi, Hm, Q, R = E.zero_jerk_model(T, q, s)
    A = np.diag([1.0, 1.0], 1)
    Gq = np.diag([0.0, 0.0, q])
    V = scipy.linalg.expm(np.block([[-A, Gq], [np.zeros((3, 3)), A.T]]) * T)
    np.testing.assert_allclose(Phi, V[3:, 3:].T, rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(Q, Phi @ V[:3, 3:], rtol=1e-9, atol=1e-22)
    np.testing.assert_array_equal(Hm, [[1.0, 0.0, 0.0]])
    assert R[0, 0] == s * s


@pytest.mark.parametrize("T, q, s", [(1 / 120, 0.9, 1e-3), (1 / 40, 1e-3, 5e-4), (0.01, 50.0, 2e-3)])
def test_zero_jerk_steady_state_gain_matches_dlqe(T, q, s):
    zj = E.ZeroJerkFilter(T, q, s)
    Phi, Hm, Q, R = zj.models[0]
    L, P, _ = control.dlqe(Phi, np.eye(3), Hm, Q, R)
    np.testing.assert_allclose(zj.kalman[0].K_predictor, L, rtol=1e-8)
    np.testing.assert_allclose(zj.K[:, 0], np.linalg.solve(Phi, L)[:, 0], rtol=1e-8)
    np.testing.assert_allclose(zj.kalman[0].P_prior, P, rtol=1e-8)


def _lfilter_rounding_bound(zj, axis: int, row: int, y: np.ndarray, out: np.ndarray) -> float:
    """First-order worst-case rounding error of one output row of ``ZeroJerkFilter.run``.

    ``run`` evaluates ``num(z) / den(z)`` with ``scipy.signal.lfilter`` (direct form II
    transposed, ``n = 3`` states). Per sample each of the ``n + 1`` state updates rounds at
    most ``eps`` times what it adds up, ``|num|_1 max|y| + |den|_1 max|out|``, and the
    recursion carries an error into the output with gain at most ``|g|_1``, ``g`` the impulse
    response of ``1 / den``. The poles sit near ``z = 1`` (slow filter), so ``|g|_1`` is large
    (about 230 here) and so is the acceleration row's ``|num|_1`` (about 1/T^2 scale): that
    conditioning, not the arithmetic of one machine, sets the tolerance.
    """
    num, den = scipy.signal.ss2tf(zj.A[axis], zj.K[:, axis:axis + 1], zj.A[axis], zj.K[:, axis:axis + 1])
    impulse = np.zeros(4000)
    impulse[0] = 1.0
    g1 = np.abs(scipy.signal.lfilter([1.0], den, impulse)).sum()
    size = np.abs(num[row]).sum() * np.abs(y).max() + np.abs(den).sum() * np.abs(out).max()
    return float((len(den)) * np.finfo(float).eps * size * g1)


def test_zero_jerk_tracks_constant_acceleration_without_bias():
    """A quadratic position is inside the model: after the transient the velocity and
    acceleration estimates are exact (no lag); a cubic leaves a constant velocity bias."""
    T = 1 / 120
    zj = E.ZeroJerkFilter(T, [1.0, 1.0], [1e-3, 1e-3], n_axes=2)
    t = np.arange(3000) * T
    c = np.array([0.3, -0.2, 0.05])
    y = np.column_stack([c[0] + c[1] * t + c[2] * t**2, 0.01 * t**3])
    out = zj.run(y)
    tail = slice(2000, None)
    exact = [y[:, 0], c[1] + 2 * c[2] * t, np.full_like(t, 2 * c[2])]
    for row in range(3):
        tol = _lfilter_rounding_bound(zj, 0, row, y[:, 0], exact[row])
        np.testing.assert_allclose(out[tail, row, 0], exact[row][tail], rtol=0, atol=tol)
    # constant jerk j: error e = x - x_hat obeys e_k = A e_(k-1) + (I - K H) d, so it settles at
    # (I - A)^-1 (I - K H) d with d the jerk's increment of [p, v, a] over one period
    j = 0.06
    d = j * np.array([T**3 / 6, T**2 / 2, T])
    IKH = np.eye(3) - np.outer(zj.K[:, 1], [1.0, 0.0, 0.0])
    e_ss = np.linalg.solve(np.eye(3) - zj.A[1], IKH @ d)
    bias = out[tail, 1, 1] - 0.03 * t[tail] ** 2
    np.testing.assert_allclose(bias, -e_ss[1], rtol=1e-6)
    assert abs(e_ss[1]) > 1e-5


def test_zero_jerk_run_equals_recursion_and_frequency_response():
    rng = np.random.default_rng(7)
    zj = E.ZeroJerkFilter(0.01, 2.0, 1e-3)
    y, x0 = rng.standard_normal(400) * 1e-3, np.array([0.1, 0.2, -0.3])
    K, Phi, Hm = zj.kalman[0].K_filter[:, 0], zj.models[0][0], zj.models[0][1]
    x, ref = x0.copy(), []
    for v in y:  # textbook filter: predict, then correct with the steady-state gain
        xp = Phi @ x
        x = xp + K * (v - Hm[0] @ xp)
        ref.append(x)
    np.testing.assert_allclose(zj.run(y, x0)[:, :, 0], np.array(ref), rtol=1e-8, atol=1e-12)
    zj.reset(x0)
    np.testing.assert_allclose(np.array([zj.step(v)[:, 0] for v in y]), np.array(ref), rtol=1e-12, atol=1e-15)
    w = np.array([0.5, 5.0, 50.0])
    z = np.exp(1j * w * zj.Ts)
    A = zj.A[0]
    direct = np.array([zi * np.linalg.solve(zi * np.eye(3) - A, K) for zi in z])
    np.testing.assert_allclose(zj.frequency_response(w)[:, :, 0], direct, rtol=1e-9)
    slow = zj.frequency_response([1e-3])[0, :, 0]  # no lag at low frequency: p -> 1, v -> j w
    assert abs(slow[0] - 1) < 1e-6 and abs(slow[1] / 1e-3j - 1) < 1e-4


def test_zero_jerk_psd_hits_its_target():
    T, s = 1 / 120, 1e-3
    for which, target in ((0, 3e-4), (1, 2e-3)):
        q = E.zero_jerk_psd(T, s, target, which)
        assert np.sqrt(E.ZeroJerkFilter(T, q, s).kalman[0].P_post[which, which]) == pytest.approx(target, rel=1e-8)
    with pytest.raises(ValueError, match="no jerk PSD"):
        E.zero_jerk_psd(T, s, 2e-3, 0)  # the filtered position std never exceeds sigma


def test_nees_and_chi2_helpers():
    rng = np.random.default_rng(8)
    B = rng.standard_normal((5, 4, 4))
    P = B @ np.swapaxes(B, 1, 2) + np.eye(4)
    e = rng.standard_normal((5, 4))
    np.testing.assert_allclose(E.nees(e, P), [v @ np.linalg.solve(p, v) for v, p in zip(e, P)], rtol=1e-12)
    lo, hi = E.chi2_bounds(9, 1)
    assert lo == pytest.approx(2.7004, abs=1e-4) and hi == pytest.approx(19.0228, abs=1e-4)


# --------------------------------------------------------------------------- the study
@pytest.mark.slow
def test_homer_ekf_study_quick(tmp_path):
    res = H.run(tmp_path, quick=True)
    by_id = {e.id: e for e in res["entries"]}
    for g, ok in (("Kp5_Kd4_5", "reproduced"), ("Kp10_Kd10", "holds")):   # no claim for Kp10: a check
        by_id[f"homer.ekf_latency.{g}.ekf_better"].finalize()
        assert by_id[f"homer.ekf_latency.{g}.ekf_better"].verdict == ok
        assert by_id[f"homer.ekf_latency.{g}.position"].ours() < 0.01
    assert all((tmp_path / f"{f['name']}.png").exists() for f in res["figures"])
    assert 7.0 < res["meta"]["nees"]["mean"] < 11.0
