"""runtime.plant's integrators and speed recovery, against closed forms and independent routes."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from runtime.plant import discrete_step, full_speeds, rk4

EPS = np.finfo(float).eps
A_LIN = np.array([[0.0, 1.0], [-4.0, -0.4]])  # lightly damped oscillator
B_LIN = np.array([[0.0], [1.0]])


def _linear() -> ca.Function:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    return ca.Function("lin", [x, u], [ca.DM(A_LIN) @ x + ca.DM(B_LIN) @ u])


def _zoh(Ts: float) -> tuple[np.ndarray, np.ndarray]:
    E = scipy.linalg.expm(np.block([[A_LIN, B_LIN], [np.zeros((1, 3))]]) * Ts)
    return E[:2, :2], E[:2, 2:]


def test_rk4_is_fourth_order():
    """Global error over a fixed time falls by 2^4 when the step halves."""
    f = lambda x: A_LIN @ x  # noqa: E731
    x0, T = np.array([1.0, 0.0]), 1.0
    exact = scipy.linalg.expm(A_LIN * T) @ x0
    errs = [np.abs(rk4(f, x0, T / n, n) - exact).max() for n in (20, 40, 80)]
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all(np.abs(ratios - 16.0) < 1.0), ratios


def test_rk4_is_exact_on_quartic_time_dependence():
    """x' = t^3 (Simpson weights integrate cubics exactly): x(h) = h^4 / 4 to rounding."""
    h = 0.7
    x = rk4(lambda t, x: np.array([t**3]), np.zeros(1), h, 1, t=0.0)
    assert abs(x[0] - h**4 / 4) <= 8 * EPS * h**4


def test_rk4_symbolic_numeric_and_tuple_states_agree():
    """The same step unrolled in SX, in numpy, and as a (x, P) pair gives the same numbers."""
    f = lambda x: A_LIN @ x if isinstance(x, np.ndarray) else ca.DM(A_LIN) @ x  # noqa: E731
    x0, h = np.array([0.3, -1.2]), 0.05
    xs = ca.SX.sym("x", 2)
    sym = np.asarray(ca.Function("s", [xs], [rk4(f, xs, h, 3)])(x0)).ravel()
    num = rk4(f, x0, h, 3)
    pair = rk4(lambda a, b: (f(a), f(b)), (x0, 2 * x0), h, 3)
    np.testing.assert_allclose(sym, num, rtol=0, atol=16 * EPS * np.abs(x0).max())
    np.testing.assert_array_equal(pair[0], num)
    np.testing.assert_allclose(pair[1], 2 * num, rtol=4 * EPS)


@pytest.mark.parametrize("method, kw, tol", [
    ("rk4", dict(substeps=50), 1e-9),   # RK4 error ~ (Ts/50)^4 |A|^5 Ts / 120 << 1e-9
    ("cvodes", dict(options={"abstol": 1e-12, "reltol": 1e-12}), 1e-9),
    ("collocation", dict(options={"number_of_finite_elements": 20, "interpolation_order": 4}), 1e-9),
])
def test_discrete_step_matches_the_exact_zero_order_hold(method, kw, tol):
    Ts = 0.4
    F = discrete_step(_linear(), Ts, method=method, **kw)
    Phi, Gamma = _zoh(Ts)
    for x0, u in ((np.array([1.0, -0.5]), 0.3), (np.array([-0.2, 2.0]), -1.0)):
        np.testing.assert_allclose(np.asarray(F(x0, u)).ravel(), Phi @ x0 + Gamma[:, 0] * u,
                                   rtol=0, atol=tol)


def test_discrete_step_rejects_bad_periods():
    with pytest.raises(ValueError, match="Ts"):
        discrete_step(_linear(), -0.1)
    with pytest.raises(ValueError, match="substeps"):
        discrete_step(_linear(), 0.1, 0)


def test_full_speeds_numeric_and_symbolic_agree_and_satisfy_the_constraint():
    rng = np.random.default_rng(4)
    A = rng.standard_normal((2, 5))
    nu = rng.standard_normal(3)
    ind, dep = [0, 2, 4], [1, 3]
    qd = full_speeds(A, nu, ind, dep)
    np.testing.assert_array_equal(qd[ind], nu)
    # residual of a 2x2 solve: backward stable, so |A qd| <= c eps cond(A_d) |A| |qd|
    bound = 32 * EPS * np.linalg.cond(A[:, dep]) * (np.abs(A) @ np.abs(qd))
    assert np.all(np.abs(A @ qd) <= bound)
    nus = ca.SX.sym("nu", 3)
    sym = np.asarray(ca.Function("f", [nus], [full_speeds(ca.DM(A), nus, ind, dep)])(nu)).ravel()
    np.testing.assert_allclose(sym, qd, rtol=0, atol=16 * EPS * np.linalg.cond(A[:, dep]) * np.abs(qd).max())
