"""examples/casadi_interop.py (shown in docs/casadi.md) against the runtime and scipy."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import runtime

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "casadi_interop.py"


@pytest.fixture(scope="module")
def ex():
    spec = importlib.util.spec_from_file_location("casadi_interop", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def leo():
    return runtime.load("leonard")


def _rhs(leo, u, p):
    return lambda t, x: np.concatenate([x[3:], leo.forward_dynamics(x[:3], x[3:], u, p)])


def test_acados_style_expressions_are_the_generated_dynamics(ex, leo):
    m = ex.leonard_ode()
    f = ca.Function("f", [m["x"], m["u"], m["p"]], [m["f_expl_expr"]])
    assert f.is_a("SXFunction") and m["f_impl_expr"].shape == (6, 1)
    rng = np.random.default_rng(5)
    for _ in range(5):
        x, u = rng.normal(size=6), rng.normal(size=2)
        p = leo.param_vector({"m": 70 + 20 * rng.random()})
        want = _rhs(leo, u, p)(0.0, x)
        np.testing.assert_allclose(np.asarray(f(x, u, p)).ravel(), want, rtol=1e-13, atol=1e-13)


def test_cvodes_integration_matches_scipy_on_the_runtime_function(ex, leo):
    x0 = np.array([0.1, -0.2, 0.3, 0.5, 1.0, 0.2])
    u, p = np.array([2.0, -1.0]), leo.params
    got = ex.simulate(x0, u, p, 1.5)
    ref = solve_ivp(_rhs(leo, u, p), (0, 1.5), x0, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
    # both integrate to 1e-12 tolerances over 1.5 s of mildly varying dynamics
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-9)


def _rk4(f, x, h):
    k1 = f(0, x)
    k2 = f(0, x + h / 2 * k1)
    k3 = f(0, x + h / 2 * k2)
    k4 = f(0, x + h * k3)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_opti_plan_reaches_its_targets_under_cvodes(ex, leo):
    p = leo.params
    U, X = ex.plan_turn(p, speed=1.0, yaw_rate=0.3, t_end=2.0, steps=20)
    h = 2.0 / 20
    x_exact, x_half = X[0].copy(), X[0].copy()
    for k in range(20):
        x_exact = ex.simulate(x_exact, U[k], p, h)
        f = _rhs(leo, U[k], p)
        x_half = _rk4(f, _rk4(f, x_half, h / 2), h / 2)
    # the plan is RK4 at h; its global error is about 16/15 of |RK4(h) - RK4(h/2)| (Richardson)
    rk4_error = 16 / 15 * np.abs(X[-1] - x_half).max()
    assert np.abs(x_exact - X[-1]).max() <= 2 * rk4_error + 1e-10
    speed = x_exact[3] * np.sin(x_exact[2]) + x_exact[4] * np.cos(x_exact[2])
    assert speed == pytest.approx(1.0, abs=4 * rk4_error + 1e-9)
    assert x_exact[5] == pytest.approx(0.3, abs=4 * rk4_error + 1e-9)
    assert U[:, 1].mean() > U[:, 0].mean()  # clockwise turn: the left wheel pushes harder (eq. 28)
