"""Tests for runtime.lti: discretization against closed forms and quadrature, structure
matrices against python-control, rank-drop scans against known drops (incl. eq. 92)."""

import control
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from runtime.lti import (
    c2d,
    ctrb,
    discretize_noise,
    obsv,
    process_noise,
    rank_drop_scan,
    rank_info,
)


def vehicle_F(alpha: float, V: float, L_A: float) -> np.ndarray:
    """States [ydot, phidot, x, y, phi]; eqs. 39-41 without inputs."""
    F = np.zeros((5, 5))
    F[1, 1] = alpha          # phidd = alpha phid
    F[2, 4] = V              # xd = V phi - L_A phid
    F[2, 1] = -L_A
    F[3, 0] = 1.0            # yd = ydot
    F[4, 1] = 1.0            # phid
    return F


def gps_H(L_S: float) -> np.ndarray:
    """x_s = x + L_S phi, y_s = y."""
    return np.array([[0, 0, 1, 0, L_S], [0, 0, 0, 1, 0.0]])


# ------------------------------------------------------------------ c2d / noise
def test_c2d_double_integrator_closed_form():
    Ts = 0.3
    Phi, Gamma = c2d([[0, 1], [0, 0]], [[0], [1]], Ts)
    np.testing.assert_allclose(Phi, [[1, Ts], [0, 1]], atol=1e-15)
    np.testing.assert_allclose(Gamma, [[Ts**2 / 2], [Ts]], atol=1e-15)


def test_c2d_matches_python_control_zoh():
    rng = np.random.default_rng(3)
    F, G = rng.standard_normal((4, 4)), rng.standard_normal((4, 2))
    Phi, Gamma = c2d(F, G, 0.2)
    sysd = control.sample_system(control.ss(F, G, np.eye(4), 0), 0.2, method="zoh")
    np.testing.assert_allclose(Phi, sysd.A, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(Gamma, sysd.B, rtol=1e-12, atol=1e-13)


def test_c2d_without_inputs():
    Phi, Gamma = c2d(vehicle_F(-2.1, 1.35, 0.2), np.zeros((5, 0)), 0.5)
    assert Gamma.shape == (5, 0)
    np.testing.assert_allclose(Phi[1, 1], np.exp(-2.1 * 0.5), rtol=1e-14)


def test_discretize_noise_double_integrator_closed_form():
    q, Ts = 2.5, 0.4
    Qd = discretize_noise([[0, 1], [0, 0]], [[0, 0], [0, q]], Ts)
    expected = q * np.array([[Ts**3 / 3, Ts**2 / 2], [Ts**2 / 2, Ts]])
    np.testing.assert_allclose(Qd, expected, rtol=1e-13)


def test_discretize_noise_matches_quadrature():
    rng = np.random.default_rng(5)
    F = rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 2))
    Qc = B @ B.T
    Ts = 0.7
    integrand = lambda s: scipy.linalg.expm(F * s) @ Qc @ scipy.linalg.expm(F * s).T
    ref, _ = scipy.integrate.quad_vec(integrand, 0.0, Ts, epsabs=1e-13, epsrel=1e-12)
    np.testing.assert_allclose(discretize_noise(F, Qc, Ts), ref, rtol=1e-10)


def test_process_noise_transform_equals_transformed_input():
    rng = np.random.default_rng(1)
    Gd = rng.standard_normal((5, 2))
    W = np.radians([5.0, 10.0]) ** 2
    T = np.eye(5)
    T[2, 4] = -0.2
    # Moving Q (T Q T^T) equals transforming the disturbance input first (T Gamma_d).
    np.testing.assert_allclose(process_noise(Gd, W, T), process_noise(T @ Gd, np.diag(W)),
                               rtol=1e-14, atol=1e-16)
    Q = process_noise(Gd, W)
    np.testing.assert_allclose(Q, (Gd * W) @ Gd.T, rtol=1e-14)


# ------------------------------------------------------------------ structure
def test_ctrb_obsv_match_python_control():
    rng = np.random.default_rng(7)
    A, B, C = rng.standard_normal((4, 4)), rng.standard_normal((4, 2)), rng.standard_normal((3, 4))
    np.testing.assert_allclose(ctrb(A, B), control.ctrb(A, B), rtol=1e-14)
    np.testing.assert_allclose(obsv(A, C), control.obsv(A, C), rtol=1e-14)


def test_rank_info_matches_numpy():
    rng = np.random.default_rng(2)
    M = rng.standard_normal((6, 2)) @ rng.standard_normal((2, 5))
    info = rank_info(M)
    assert info.rank == np.linalg.matrix_rank(M) == 2
    np.testing.assert_allclose(info.singular_values, np.linalg.svd(M, compute_uv=False))
    assert rank_info(M, tol=0.0).rank == 5  # round-off singular values are positive


# ------------------------------------------------------------------ rank-drop scan
def test_scan_simple_drop_off_grid():
    a, b = 0.123456789, 0.987654321
    # det = s - (b - a): the drop sits between grid points.
    drops = rank_drop_scan(lambda s: np.array([[1.0, s - a], [1.0, 2 * s - b]]), -1, 2, n=101)
    assert len(drops) == 1
    assert abs(drops[0].param - (b - a)) < 1e-12
    assert drops[0].sigma_rel < 1e-12


def test_scan_two_drops_and_endpoint():
    a, b = 0.3, 1.7
    fam = lambda s: np.array([[1.0, s - a], [0.0, (s - a) * (s - b)]])
    drops = rank_drop_scan(fam, 0.0, 2.0, n=57)
    np.testing.assert_allclose([d.param for d in drops], [a, b], atol=1e-10)
    edge = rank_drop_scan(lambda s: np.diag([1.0, s]), 0.0, 1.0)
    assert len(edge) == 1 and abs(edge[0].param) < 1e-12


def test_scan_no_drop_returns_empty():
    fam = lambda s: np.array([[1.0, s], [2.0, 2 * s + 1.0]])  # det = 1
    assert rank_drop_scan(fam, -5, 5) == []
    # Its local minima exist but stay far from zero.
    assert all(d.sigma_rel > 1e-3 for d in rank_drop_scan(fam, -5, 5, threshold=None))


def test_scan_uses_generic_rank_of_deficient_family():
    c = 0.4
    # Rank 2 everywhere except s = c (3x3, never full rank): sigma_3 == 0 throughout,
    # the watched value must be sigma_2.
    fam = lambda s: (np.outer([1, 2, 3], [1, s - 0.9, 0])
                     + np.outer([0, 1, 0], [0, 0, s - c]))
    drops = rank_drop_scan(fam, -1, 1)
    assert len(drops) == 1
    assert abs(drops[0].param - c) < 1e-10


@pytest.mark.parametrize("Ts", [0.5, 0.2])
@pytest.mark.parametrize("alpha, V", [(-2.1, 1.35), (2.1, -1.35)])
def test_scan_gps_antenna_unobservability_eq92(Ts, alpha, V):
    L_A = 0.2
    Phi, _ = c2d(vehicle_F(alpha, V, L_A), np.zeros((5, 0)), Ts)
    drops = rank_drop_scan(lambda L_S: obsv(Phi, gps_H(L_S)), -1.0, 3.0)
    expected = L_A - V / alpha  # eq. 92, same for both senses of motion
    assert len(drops) == 1
    assert abs(drops[0].param - expected) < 1e-8
    assert rank_info(obsv(Phi, gps_H(expected))).rank == 4
    assert rank_info(obsv(Phi, gps_H(expected + 0.01))).rank == 5


# ------------------------------------------------------------------ bad inputs
@pytest.mark.parametrize("call, name", [
    (lambda: c2d(np.ones((2, 3)), np.ones((2, 1)), 0.1), "F"),
    (lambda: c2d(np.eye(2), [[np.nan], [0]], 0.1), "G"),
    (lambda: c2d(np.eye(2), np.ones((3, 1)), 0.1), "G"),
    (lambda: c2d(np.eye(2), np.ones((2, 1)), -0.1), "Ts"),
    (lambda: discretize_noise(np.eye(2), [[1, 2], [0, 1]], 0.1), "Qc"),
    (lambda: process_noise(np.ones((3, 2)), [1.0, -1.0]), "W"),
    (lambda: process_noise(np.ones((3, 2)), [1.0, 1.0], np.eye(2)), "T"),
    (lambda: obsv(np.eye(3), np.ones((1, 2))), "C"),
    (lambda: ctrb(np.eye(3), [[np.inf], [0], [0]]), "B"),
    (lambda: rank_drop_scan(lambda s: np.eye(2), 1.0, 0.0), "lo"),
])
def test_bad_inputs_name_the_argument(call, name):
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        call()
