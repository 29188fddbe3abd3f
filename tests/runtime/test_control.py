"""Tests for runtime.control: dlqr/dlyap against python-control and series sums, LQG
covariance against the separation principle and a direct Monte Carlo, Ziegler-Nichols
against HOMER's Table IV."""

import control
import numpy as np
import pytest
import scipy.signal

from runtime.control import (
    dlqr,
    dlyap,
    lqg_closed_loop,
    lqg_covariance,
    simulate_lqg,
    ziegler_nichols,
)
from runtime.estimation import steady_state_kalman


def random_plant(seed, n=4, p=2, m=2, radius=1.1):
    rng = np.random.default_rng(seed)
    Phi = rng.standard_normal((n, n))
    Phi *= radius / np.max(np.abs(np.linalg.eigvals(Phi)))
    Gamma, H = rng.standard_normal((n, p)), rng.standard_normal((m, n))
    G = rng.standard_normal((n, n))
    return Phi, Gamma, H, 0.1 * G @ G.T, 0.5 * np.eye(m)


# ------------------------------------------------------------------ dlqr / dlyap
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dlqr_matches_python_control(seed):
    Phi, Gamma, *_ = random_plant(seed)
    rng = np.random.default_rng(seed + 10)
    Qx = np.diag(rng.uniform(0.1, 2.0, 4))
    Ru = np.diag(rng.uniform(0.1, 2.0, 2))
    N = 0.05 * rng.standard_normal((4, 2))
    for cross in (None, N):
        K, S, E = dlqr(Phi, Gamma, Qx, Ru, cross)
        args = (Phi, Gamma, Qx, Ru) if cross is None else (Phi, Gamma, Qx, Ru, N)
        K2, S2, E2 = control.dlqr(*args)
        np.testing.assert_allclose(K, K2, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(S, S2, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.sort_complex(E), np.sort_complex(E2), atol=1e-10)
        assert np.max(np.abs(E)) < 1.0


def test_dlqr_is_optimal_against_perturbed_gains():
    # The cost x0^T S x0 of u = -K x is lower than for nearby gains (independent route).
    Phi, Gamma, *_ = random_plant(4)
    Qx, Ru = np.eye(4), np.eye(2)
    K, S, _ = dlqr(Phi, Gamma, Qx, Ru)
    cost = lambda G: np.trace(dlyap((Phi - Gamma @ G).T, Qx + G.T @ Ru @ G))
    np.testing.assert_allclose(cost(K), np.trace(S), rtol=1e-9)
    rng = np.random.default_rng(0)
    for _ in range(5):
        assert cost(K + 1e-3 * rng.standard_normal(K.shape)) > cost(K)


def test_dlyap_matches_python_control_and_series():
    Phi, *_ = random_plant(5, radius=0.9)
    W = np.diag([1.0, 2.0, 0.5, 0.1])
    X = dlyap(Phi, W)
    np.testing.assert_allclose(X, control.dlyap(Phi, W), rtol=1e-10, atol=1e-12)
    series, term = np.zeros((4, 4)), W.copy()
    for _ in range(2000):
        series += term
        term = Phi @ term @ Phi.T
    np.testing.assert_allclose(X, series, rtol=1e-9)


def test_dlyap_rejects_unstable():
    with pytest.raises(ValueError, match="stable"):
        dlyap(np.diag([1.0, 0.5]), np.eye(2))


# ------------------------------------------------------------------ LQG covariance
@pytest.mark.parametrize("form", ["current", "predictor"])
def test_lqg_closed_loop_poles_separate(form):
    Phi, Gamma, H, Q, R = random_plant(6)
    K, _, E_ctrl = dlqr(Phi, Gamma, np.eye(4), np.eye(2))
    kf = steady_state_kalman(Phi, H, Q, R)
    L = kf.K_filter if form == "current" else kf.K_predictor
    A_cl, _, _ = lqg_closed_loop(Phi, Gamma, H, K, L, form)
    expected = np.concatenate([E_ctrl, kf.poles])
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(A_cl)),
                               np.sort_complex(expected), atol=1e-9)


@pytest.mark.parametrize("form", ["current", "predictor"])
def test_lqg_covariance_separation_identities(form):
    Phi, Gamma, H, Q, R = random_plant(7)
    K, _, _ = dlqr(Phi, Gamma, np.eye(4), np.eye(2))
    cov = lqg_covariance(Phi, Gamma, H, K, Q, R, form=form)
    kf = steady_state_kalman(Phi, H, Q, R)
    # The optimal estimation error is independent of control and orthogonal to the estimate.
    np.testing.assert_allclose(cov.P, kf.P_post if form == "current" else kf.P_prior,
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(cov.X, cov.X_hat + cov.P, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(cov.U, K @ cov.X_hat @ K.T, rtol=1e-12)


def test_current_form_beats_predictor_on_lqr_cost():
    # Feeding back x(k|k) uses y(k) one step earlier: lower steady LQG cost.
    Phi, Gamma, H, Q, R = random_plant(8)
    Qx, Ru = np.eye(4), np.eye(2)
    K, _, _ = dlqr(Phi, Gamma, Qx, Ru)
    cost = lambda c: np.trace(Qx @ c.X) + np.trace(Ru @ c.U)
    assert cost(lqg_covariance(Phi, Gamma, H, K, Q, R, form="current")) < cost(
        lqg_covariance(Phi, Gamma, H, K, Q, R, form="predictor"))


def _assert_cov_close(sample, exact, rel):
    scale = np.sqrt(np.outer(np.diag(exact), np.diag(exact)))
    assert np.max(np.abs(sample - exact) / scale) < rel


@pytest.mark.parametrize("form", ["current", "predictor"])
def test_lyapunov_covariance_matches_monte_carlo(form):
    Phi, Gamma, H, Q, R = random_plant(9)
    K, _, _ = dlqr(Phi, Gamma, np.eye(4), np.eye(2))
    cov = lqg_covariance(Phi, Gamma, H, K, Q, R, form=form)
    sim = simulate_lqg(Phi, Gamma, H, K, Q, R, form=form, n_runs=2000, n_steps=250,
                       burn_in=50, seed=42)
    _assert_cov_close(sim.X, cov.X, 0.03)
    _assert_cov_close(sim.X_hat, cov.X_hat, 0.03)
    _assert_cov_close(sim.U, cov.U, 0.03)


@pytest.mark.parametrize("form", ["current", "predictor"])
def test_monte_carlo_with_suboptimal_gain_and_singular_q(form):
    # Rank-1 process noise and a pole-placement estimator gain (not the Kalman gain).
    Phi, Gamma, H, _, R = random_plant(10)
    g = np.array([[1.0], [0.5], [-0.3], [0.2]])
    Q = 0.2 * g @ g.T
    K, _, _ = dlqr(Phi, Gamma, np.eye(4), np.eye(2))
    Lp = scipy.signal.place_poles(Phi.T, H.T, [0.3, 0.4, -0.2, 0.1]).gain_matrix.T
    L = Lp if form == "predictor" else np.linalg.solve(Phi, Lp)  # L_p = Phi L_f
    cov = lqg_covariance(Phi, Gamma, H, K, Q, R, form=form, L=L)
    sim = simulate_lqg(Phi, Gamma, H, K, Q, R, form=form, L=L, n_runs=2000, n_steps=250,
                       burn_in=50, seed=7)
    _assert_cov_close(sim.X, cov.X, 0.03)
    assert not np.allclose(cov.X, cov.X_hat + cov.P, rtol=1e-3)  # suboptimal: no orthogonality


# ------------------------------------------------------------------ Ziegler-Nichols
def test_ziegler_nichols_classic_table():
    Kp, Ki, Kd = ziegler_nichols(10.0, 2.0)
    np.testing.assert_allclose([Kp, Ki, Kd], [6.0, 6.0 / 1.0, 6.0 * 0.25])
    assert ziegler_nichols(10.0, 2.0, rule="p") == (5.0, 0.0, 0.0)
    np.testing.assert_allclose(ziegler_nichols(10.0, 2.0, rule="pi"), [4.5, 4.5 * 1.2 / 2.0, 0.0])


# Table IV as printed: (value, decimals shown).
@pytest.mark.parametrize("K_U, printed", [
    (88.0, ((53, 0), (3.5, 1), (4, 0))),
    (110.0, ((66, 0), (4.4, 1), (5.0, 1))),
])
def test_ziegler_nichols_reproduces_homer_table_iv(K_U, printed):
    gains = ziegler_nichols(K_U, 0.6, f=50.0)  # eq. 6.11, P_U about 0.6 s, f = 50 Hz
    np.testing.assert_allclose(gains.Ki, 2 * gains.Kp / (0.6 * 50.0))
    for value, (shown, decimals) in zip(gains, printed):
        assert abs(value - shown) <= 0.5 * 10.0**-decimals + 1e-9


# ------------------------------------------------------------------ bad inputs
_P = random_plant(0)


@pytest.mark.parametrize("call, name", [
    (lambda: dlqr(np.ones((2, 3)), np.ones((2, 1)), np.eye(2), np.eye(1)), "Phi"),
    (lambda: dlqr(np.eye(2), np.ones((3, 1)), np.eye(2), np.eye(1)), "Gamma"),
    (lambda: dlqr(np.eye(2), np.ones((2, 1)), [[1, 0], [0, np.nan]], np.eye(1)), "Q"),
    (lambda: dlqr(np.eye(2), np.ones((2, 1)), np.eye(2), [[-1.0]]), "R"),
    (lambda: dlqr(np.eye(2), np.ones((2, 1)), np.eye(2), np.eye(1), np.ones((1, 1))), "N"),
    (lambda: lqg_covariance(*_P[:3], np.ones((2, 3)), *_P[3:]), "K"),
    (lambda: lqg_covariance(*_P[:3], np.ones((2, 4)), *_P[3:], form="filtered"), "form"),
    (lambda: lqg_covariance(*_P[:3], np.ones((2, 4)), *_P[3:], L=np.ones((4, 3))), "L"),
    (lambda: simulate_lqg(*_P[:3], np.zeros((2, 4)), *_P[3:], n_steps=10, burn_in=10), "burn_in"),
    (lambda: ziegler_nichols(-1.0, 0.6), "K_U"),
    (lambda: ziegler_nichols(1.0, np.nan), "P_U"),
    (lambda: ziegler_nichols(1.0, 0.6, rule="tyreus"), "rule"),
])
def test_bad_inputs_name_the_argument(call, name):
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        call()
