"""Tests for runtime.estimation: steady-state Kalman vs python-control's dlqe, time-varying
Joseph form vs the DARE and the information form, batched doubling vs scipy per item."""

import control
import numpy as np
import pytest
import scipy.linalg

from runtime.estimation import (
    covariance_history,
    kalman_predict,
    kalman_update,
    steady_state_kalman,
    steady_state_kalman_batch,
)
from runtime.lti import c2d


def random_system(rng, n=4, m=2, radius=1.1):
    Phi = rng.standard_normal((n, n))
    Phi *= radius / np.max(np.abs(np.linalg.eigvals(Phi)))
    H = rng.standard_normal((m, n))
    G = rng.standard_normal((n, n))
    B = rng.standard_normal((m, m))
    return Phi, H, 0.1 * G @ G.T, 0.05 * B @ B.T + 0.01 * np.eye(m)


def vehicle_system(alpha, V, L_A, L_S, Ts, rng):
    """Eqs. 39-41 pair ([ydot, phidot, x, y, phi], GPS x_s, y_s) with a rank-2 Q."""
    F = np.zeros((5, 5))
    F[1, 1], F[2, 4], F[2, 1], F[3, 0], F[4, 1] = alpha, V, -L_A, 1.0, 1.0
    Phi, _ = c2d(F, np.zeros((5, 0)), Ts)
    H = np.array([[0, 0, 1, 0, L_S], [0, 0, 0, 1, 0.0]])
    Gd = rng.standard_normal((5, 2))
    return Phi, H, Gd @ np.diag([1e-2, 3e-2]) @ Gd.T


# ------------------------------------------------------------------ steady state
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_steady_state_matches_python_control_dlqe(seed):
    Phi, H, Q, Rm = random_system(np.random.default_rng(seed))
    kf = steady_state_kalman(Phi, H, Q, Rm)
    L, P, E = control.dlqe(Phi, np.eye(4), H, Q, Rm)  # predictor gain, a-priori P
    np.testing.assert_allclose(kf.K_predictor, L, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(kf.P_prior, P, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.sort_complex(kf.poles), np.sort_complex(E), atol=1e-10)


def test_steady_state_relations_eqs_88_89():
    Phi, H, Q, Rm = random_system(np.random.default_rng(9))
    kf = steady_state_kalman(Phi, H, Q, Rm)
    P = kf.P_prior
    post = P - P @ H.T @ np.linalg.solve(Rm + H @ P @ H.T, H @ P)          # eq. 88
    np.testing.assert_allclose(kf.P_post, post, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(Phi @ post @ Phi.T + Q, P, rtol=1e-10, atol=1e-13)  # eq. 89
    np.testing.assert_allclose(kf.K_filter, P @ H.T @ np.linalg.inv(H @ P @ H.T + Rm),
                               rtol=1e-10)
    np.testing.assert_allclose(kf.K_predictor, Phi @ kf.K_filter, rtol=1e-12)


def test_steady_state_undetectable_raises():
    Phi = np.diag([1.0, 0.5])  # integrator not seen by H but driven by Q
    with pytest.raises(np.linalg.LinAlgError):
        steady_state_kalman(Phi, [[0.0, 1.0]], np.eye(2), [[1.0]])


# ------------------------------------------------------------------ time-varying
def test_kalman_update_scalar_closed_form():
    x, P = kalman_update([1.0], [[4.0]], [3.0], [[1.0]], [[1.0]])[:2]
    np.testing.assert_allclose(x, [1.0 + 4.0 / 5.0 * 2.0])
    np.testing.assert_allclose(P, [[4.0 / 5.0]])


def test_kalman_update_information_form():
    rng = np.random.default_rng(4)
    Phi, H, Q, Rm = random_system(rng)
    P = Q + np.eye(4)
    _, P_post, _ = kalman_update(np.zeros(4), P, np.zeros(2), H, Rm)
    info = np.linalg.inv(P) + H.T @ np.linalg.solve(Rm, H)
    np.testing.assert_allclose(np.linalg.inv(P_post), info, rtol=1e-10)


def test_kalman_predict_with_input():
    x, P = kalman_predict([1.0, 2.0], np.eye(2), [[1, 1], [0, 1]], 0.1 * np.eye(2),
                          Gamma=[[0.5], [1.0]], u=[2.0])
    np.testing.assert_allclose(x, [4.0, 4.0])
    np.testing.assert_allclose(P, [[2.1, 1.0], [1.0, 1.1]])


def test_covariance_history_converges_to_dare():
    Phi, H, Q, Rm = random_system(np.random.default_rng(11))
    hist = covariance_history(Phi, H, Q, Rm, 100 * np.eye(4), 400)
    kf = steady_state_kalman(Phi, H, Q, Rm)
    np.testing.assert_allclose(hist.P_prior[0], 100 * np.eye(4))
    np.testing.assert_allclose(hist.P_prior[-1], kf.P_prior, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(hist.P_post[-1], kf.P_post, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(hist.std_post, np.sqrt(np.diagonal(hist.P_post, 0, 1, 2)))
    # First step against the textbook update (eq. 88), then eq. 89.
    P0 = 100 * np.eye(4)
    post0 = P0 - P0 @ H.T @ np.linalg.solve(H @ P0 @ H.T + Rm, H @ P0)
    np.testing.assert_allclose(hist.P_post[0], post0, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(hist.P_prior[1], Phi @ post0 @ Phi.T + Q, rtol=1e-9, atol=1e-11)


def test_joseph_stays_spd_on_long_ill_conditioned_run():
    # Huge initial uncertainty, near-perfect GPS, marginally stable plant: the short form
    # (I - K H) P loses definiteness here; the Joseph form must not.
    Gd = np.random.default_rng(0).standard_normal((5, 2))
    Phi, H, _ = vehicle_system(-2.1, 1.35, 0.2, 0.4, 0.5, np.random.default_rng(1))
    Q = Gd @ np.diag([1e-2, 1e-4]) @ Gd.T
    Rm = 1e-10 * np.eye(2)
    hist = covariance_history(Phi, H, Q, Rm, 1e6 * np.eye(5), 2000)
    kf = steady_state_kalman(Phi, H, Q, Rm)
    assert np.linalg.cond(kf.P_post) > 1e8
    for P in np.concatenate([hist.P_prior, hist.P_post]):
        assert np.array_equal(P, P.T)
        scipy.linalg.cholesky(P)  # raises unless numerically positive definite
    np.testing.assert_allclose(hist.P_post[-1], kf.P_post, rtol=1e-9,
                               atol=1e-9 * np.abs(kf.P_post).max())


# ------------------------------------------------------------------ batched
def vehicle_batch(b, seed):
    rng = np.random.default_rng(seed)
    Phis, Hs, Qs = [], [], []
    for i in range(b):
        sign = 1.0 if i % 2 else -1.0  # forward / backward: alpha flips with V
        L_A = rng.uniform(-0.4, 0.4)
        L_S = L_A - 1.35 / 2.1 + rng.choice([-1, 1]) * rng.uniform(0.2, 1.0)  # away from eq. 92
        Phi, H, Q = vehicle_system(-2.1 * sign, 1.35 * sign, L_A, L_S, 0.5, rng)
        Phis.append(Phi), Hs.append(H), Qs.append(Q)
    return np.array(Phis), np.array(Hs), np.array(Qs), 4e-4 * np.eye(2)


def assert_matches_scipy(res, Phi, H, Q, R, items):
    for i in items:
        Hi = H[i] if H.ndim == 3 else H
        P = scipy.linalg.solve_discrete_are(Phi[i].T, Hi.T, Q[i], R)
        assert np.linalg.norm(res.P_prior[i] - P) <= 1e-9 * np.linalg.norm(P)
        kf = steady_state_kalman(Phi[i], Hi, Q[i], R)
        np.testing.assert_allclose(res.K_filter[i], kf.K_filter, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(res.P_post[i], kf.P_post, rtol=1e-8,
                                   atol=1e-9 * np.abs(kf.P_post).max())


def test_batch_marginal_systems_match_scipy_per_item():
    # Four poles at 1 (pure integrators), detectable through GPS only.
    Phi, H, Q, R = vehicle_batch(400, seed=5)
    res = steady_state_kalman_batch(Phi, H, Q, R)
    assert res.failed.size == 0
    assert np.all(res.spectral_radius < 1.0)
    assert res.residual.max() < 1e-10
    assert_matches_scipy(res, Phi, H, Q, R, range(0, 400, 7))


def test_batch_random_systems_and_broadcast_H():
    rng = np.random.default_rng(8)
    b, n = 200, 4
    Phi = rng.standard_normal((b, n, n))
    Phi *= 1.2 / np.max(np.abs(np.linalg.eigvals(Phi)), axis=1)[:, None, None]
    H = rng.standard_normal((2, n))
    G = rng.standard_normal((b, n, n))
    Q = 0.1 * G @ np.swapaxes(G, 1, 2)
    res = steady_state_kalman_batch(Phi, H, Q, 0.3 * np.eye(2))
    assert res.failed.size == 0
    assert_matches_scipy(res, Phi, H, Q, 0.3 * np.eye(2), range(0, b, 5))


def test_batch_flags_undetectable_items():
    Phi, H, Q, R = vehicle_batch(30, seed=2)
    H = H.copy()
    bad_driven = [3, 17]   # y never measured: integrator chain driven by Q -> diverges
    H[bad_driven, 1, :] = 0.0
    Phi = Phi.copy()
    Q = Q.copy()
    bad_silent = [8]       # unmeasured, undriven extra integrator -> not stabilizing
    Phi[8] = np.diag([1.0, 0.5, 0.5, 0.5, 0.5])
    H[8] = [[0, 1.0, 0, 0, 0], [0, 0, 1.0, 0, 0]]
    Q[8] = np.diag([0.0, 1, 1, 1, 1])
    res = steady_state_kalman_batch(Phi, H, Q, R, on_failure="flag")
    assert res.failed.tolist() == sorted(bad_driven + bad_silent)
    assert np.all(np.isnan(res.P_prior[res.failed]))
    good = np.setdiff1d(np.arange(30), res.failed)
    assert np.all(np.isfinite(res.P_prior[good]))
    assert_matches_scipy(res, Phi, H, Q, R, good[::3])
    with pytest.raises(np.linalg.LinAlgError, match=r"\[3, 8, 17\]"):
        steady_state_kalman_batch(Phi, H, Q, R)


def test_batch_stable_unobservable_mode_is_fine():
    # Detectable but not observable: the unseen mode is stable (cf. erratum L7).
    Phi = np.diag([1.0, 0.6])
    H = np.array([[1.0, 0.0]])
    Q = np.eye(2)
    res = steady_state_kalman_batch(Phi, H, Q, [[0.5]])
    assert res.failed.size == 0
    P = scipy.linalg.solve_discrete_are(Phi.T, H.T, Q, [[0.5]])
    np.testing.assert_allclose(res.P_prior[0], P, rtol=1e-12)
    np.testing.assert_allclose(res.P_prior[0, 1, 1], 1 / (1 - 0.36), rtol=1e-12)


@pytest.mark.slow
def test_batch_full_size_grid():
    Phi, H, Q, R = vehicle_batch(101 * 101 * 2, seed=1)
    res = steady_state_kalman_batch(Phi, H, Q, R)
    assert res.failed.size == 0
    assert_matches_scipy(res, Phi, H, Q, R, range(0, Phi.shape[0], 401))


# ------------------------------------------------------------------ bad inputs
@pytest.mark.parametrize("call, name", [
    (lambda: steady_state_kalman(np.eye(2), np.ones((1, 3)), np.eye(2), [[1.0]]), "H"),
    (lambda: steady_state_kalman(np.eye(2), np.ones((1, 2)), [[1, 0], [0, np.nan]], [[1.0]]), "QN"),
    (lambda: steady_state_kalman(np.eye(2), np.ones((1, 2)), np.eye(2), [[0.0]]), "RN"),
    (lambda: steady_state_kalman(np.ones((2, 3)), np.ones((1, 3)), np.eye(2), [[1.0]]), "Phi"),
    (lambda: kalman_update([0.0, 0.0], np.eye(2), [0.0, 1.0], np.ones((1, 2)), [[1.0]]), "y"),
    (lambda: kalman_predict([0.0], np.eye(1), np.eye(1), np.eye(1), Gamma=np.eye(1)), "u"),
    (lambda: covariance_history(np.eye(2), np.ones((1, 2)), np.eye(2), [[1.0]],
                                [[1.0, 0], [0, -1.0]], 5), "P0"),
    (lambda: steady_state_kalman_batch(np.ones((3, 2, 2)), np.ones((4, 1, 2)),
                                       np.eye(2), [[1.0]]), "batch"),
    (lambda: steady_state_kalman_batch(np.eye(2)[None], np.ones((1, 2)), np.eye(2),
                                       [[np.inf]]), "RN"),
    (lambda: steady_state_kalman_batch(np.eye(2), np.ones((1, 3)), np.eye(2), [[1.0]]), "H"),
])
def test_bad_inputs_name_the_argument(call, name):
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        call()
