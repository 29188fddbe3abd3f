"""Tests of runtime.mpc against independent routes.

Oracles: python-control (c2d + dlqr), closed-form RK4 matrices, a condensed
QP solved by an exact active-set KKT solve, finite differences, scipy's expm,
and a QP rebuilt from scratch with scipy.sparse.bmat.
"""

from __future__ import annotations

import math
import warnings

import casadi as ca
import control
import numpy as np
import osqp
import pytest
import scipy.linalg
import scipy.optimize
import scipy.sparse as sp

from runtime.mpc import (
    LTVMPC,
    STATUS_NONFINITE_MODEL,
    MPCSettings,
    rk4_step,
    run_closed_loop,
)
from tests.toolchain import needs_c

SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
TIGHT = dict(eps_abs=1e-11, eps_rel=1e-11, polish=True, max_iter=50000)


# --------------------------------------------------------------------------- toy models


def linear_function(A: np.ndarray, B: np.ndarray) -> ca.Function:
    """xdot = A x + B u as a CasADi Function."""
    x, u = ca.SX.sym("x", A.shape[0]), ca.SX.sym("u", B.shape[1])
    return ca.Function("lin", [x, u], [ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)])


DI_A = np.array([[0.0, 1.0], [0.0, 0.0]])
DI_B = np.array([[0.0], [1.0]])
# Unstable, non-nilpotent, two inputs: exercises the exponential, not just Ts*A.
UNST_A = np.array([[0.0, 1.0, 0.0], [2.0, 0.0, 1.0], [0.0, 0.0, -3.0]])
UNST_B = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]])


def unicycle() -> ca.Function:
    """Kinematic unicycle, x = [px, py, heading], u = [speed, turn rate]."""
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    xdot = ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])
    return ca.Function("unicycle", [x, u], [xdot])


def unicycle_np(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.array([u[0] * np.cos(x[2]), u[0] * np.sin(x[2]), u[1]])


def rk4_np(f, x, u, Ts, substeps):
    h = Ts / substeps
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def rk4_matrices(A, B, Ts):
    """One RK4 step of xdot = Ax + Bu in closed form (Taylor polynomials of degree 4)."""
    M = A * Ts
    Ad = sum(np.linalg.matrix_power(M, j) / math.factorial(j) for j in range(5))
    Gam = sum(np.linalg.matrix_power(M, j) / math.factorial(j + 1) for j in range(4))
    return Ad, Ts * Gam @ B


def central_jacobian(fun, z, h=1e-6):
    """Central finite differences of a vector function."""
    cols = []
    for i in range(z.size):
        e = np.zeros(z.size)
        e[i] = h
        cols.append((fun(z + e) - fun(z - e)) / (2 * h))
    return np.column_stack(cols)


def casadi_np(F: ca.Function):
    return lambda x, u: np.asarray(F(x, u)).ravel()


# --------------------------------------------------------------------------- oracles


def condensed_qp(Ad, Bd, Q, R, P, N, x0):
    """Cost 1/2 U'HU + g'U (+ const) and the prediction X = Sx x0 + Su U."""
    nx, nu = Bd.shape
    Sx = np.vstack([np.linalg.matrix_power(Ad, k) for k in range(N + 1)])
    Su = np.zeros(((N + 1) * nx, N * nu))
    for k in range(1, N + 1):
        for j in range(k):
            Su[k * nx:(k + 1) * nx, j * nu:(j + 1) * nu] = (
                np.linalg.matrix_power(Ad, k - 1 - j) @ Bd)
    Qbar = scipy.linalg.block_diag(*([Q] * N + [P]))
    Rbar = scipy.linalg.block_diag(*([R] * N))
    H = 2 * (Su.T @ Qbar @ Su + Rbar)
    g = 2 * Su.T @ Qbar @ Sx @ x0
    return H, g, Sx, Su


def active_set_qp(H, g, G, lo, hi):
    """Exact solution of min 1/2 U'HU + g'U s.t. lo <= G U <= hi.

    SLSQP finds the active set; the equality-constrained KKT system on that
    set is then solved exactly and the KKT conditions are verified.
    """
    cons = [{"type": "ineq", "fun": lambda U: hi - G @ U, "jac": lambda U: -G},
            {"type": "ineq", "fun": lambda U: G @ U - lo, "jac": lambda U: G}]
    sol = scipy.optimize.minimize(lambda U: 0.5 * U @ H @ U + g @ U, np.zeros(H.shape[0]),
                                  jac=lambda U: H @ U + g, constraints=cons, method="SLSQP",
                                  options={"ftol": 1e-15, "maxiter": 1000})
    GU = G @ sol.x
    upper = np.abs(GU - hi) < 1e-6
    lower = np.abs(GU - lo) < 1e-6
    act = np.flatnonzero(upper | lower)
    Ga = G[act]
    K = np.block([[H, Ga.T], [Ga, np.zeros((act.size, act.size))]])
    rhs = np.concatenate([-g, np.where(upper[act], hi[act], lo[act])])
    z = np.linalg.solve(K, rhs)
    U, lam = z[: H.shape[0]], z[H.shape[0]:]
    # KKT with H U + g + Ga' lam = 0: lam >= 0 on upper bounds, <= 0 on lower bounds.
    assert np.all(G @ U <= hi + 1e-9) and np.all(G @ U >= lo - 1e-9)
    assert np.all(lam[upper[act]] >= -1e-9) and np.all(lam[lower[act]] <= 1e-9)
    return U, act


def fresh_qp(sd, x0, xref, uref, Q, R, P, s: MPCSettings, g_min, g_max):
    """The documented QP built from scratch (bmat), row order as in LTVMPC."""
    N, nx, nu = sd.B.shape[0], sd.B.shape[1], sd.B.shape[2]
    Pm = sp.block_diag([2 * Q] * N + [2 * P] + [2 * R] * N)
    q = np.concatenate([(-2 * Q @ xref[:N].T).T.ravel(), -2 * P @ xref[N],
                        (-2 * R @ uref.T).T.ravel()])
    Ax = [[None] * (N + 1) for _ in range(N + 1)]
    Au = [[None] * N for _ in range(N + 1)]
    Ax[0][0] = sp.eye(nx)
    for k in range(N):
        Ax[k + 1][k] = sp.csr_matrix(sd.A[k])
        Ax[k + 1][k + 1] = -sp.eye(nx)
        Au[k + 1][k] = sp.csr_matrix(sd.B[k])
    Au[0][0] = sp.csr_matrix((nx, nu))
    A_eq = sp.hstack([sp.bmat(Ax), sp.bmat(Au)])
    l_eq = np.concatenate([x0, -sd.c.ravel()])
    ui = np.flatnonzero(np.isfinite(s.u_min) | np.isfinite(s.u_max))
    xi = np.flatnonzero(np.isfinite(s.x_min) | np.isfinite(s.x_max))
    n_x = (N + 1) * nx
    Su = sp.eye(nu, format="csr")[ui]
    A_ub = sp.hstack([sp.csr_matrix((N * ui.size, n_x)), sp.kron(sp.eye(N), Su)])
    Sx = sp.eye(nx, format="csr")[xi]
    A_xb = sp.hstack([sp.csr_matrix((N * xi.size, nx)), sp.kron(sp.eye(N), Sx),
                      sp.csr_matrix((N * xi.size, N * nu))])
    A_g = sp.hstack([sp.block_diag(list(sd.Gx)), sp.csr_matrix((N * sd.Gx.shape[1], nx)),
                     sp.block_diag(list(sd.Gu))])
    A = sp.vstack([A_eq, A_ub, A_xb, A_g]).tocsc()
    lo = np.concatenate([l_eq, np.tile(s.u_min[ui], N), np.tile(s.x_min[xi], N),
                         (g_min - sd.g_off).ravel()])
    hi = np.concatenate([l_eq, np.tile(s.u_max[ui], N), np.tile(s.x_max[xi], N),
                         (g_max - sd.g_off).ravel()])
    return sp.triu(Pm).tocsc(), q, A, lo, hi


# --------------------------------------------------------------------------- LQR equivalence


@pytest.mark.parametrize("A, B", [(DI_A, DI_B), (UNST_A, UNST_B)], ids=["double-int", "unstable3"])
@pytest.mark.parametrize("disc", ["zoh", "rk4"])
def test_unconstrained_mpc_equals_lqr(A, B, disc):
    nx, nu = B.shape
    Ts, N = 0.1, 25
    Q = np.diag(np.arange(1.0, nx + 1))
    R = 0.1 * np.eye(nu) + 0.02 * np.ones((nu, nu))
    if disc == "zoh":
        sysd = control.c2d(control.ss(A, B, np.eye(nx), np.zeros((nx, nu))), Ts, "zoh")
        Ad, Bd = sysd.A, sysd.B
    else:
        Ad, Bd = rk4_matrices(A, B, Ts)
    K, S, _ = control.dlqr(Ad, Bd, Q, R)
    mpc = LTVMPC(linear_function(A, B), MPCSettings(horizon=N, Ts=Ts, Q=Q, R=R, discretization=disc,
                                                    **TIGHT))
    rng = np.random.default_rng(1)
    for _ in range(3):  # later steps go through the in-place update path
        x0 = rng.normal(size=nx)
        u0 = mpc.step(x0, np.zeros(nx))
        assert mpc.last_status == SOLVED
        np.testing.assert_allclose(u0, -K @ x0, atol=1e-8, rtol=0)
        X, U = mpc.plan
        Acl = Ad - Bd @ K
        for k in range(N):  # the whole plan is the LQR trajectory (terminal cost = DARE)
            np.testing.assert_allclose(U[k], -K @ X[k], atol=1e-8)
            np.testing.assert_allclose(X[k + 1], Acl @ X[k], atol=1e-8)
    np.testing.assert_allclose(mpc.P_terminal, S, rtol=1e-9, atol=1e-9)


def test_terminal_weight_update_matches_riccati_recursion():
    """set_terminal_weight(0) turns the law into the finite-horizon Riccati gain."""
    Ts, N = 0.1, 10
    Q, R = np.diag([1.0, 2.0, 0.5]), 0.3 * np.eye(2)
    Ad = scipy.linalg.expm(UNST_A * Ts)
    aug = scipy.linalg.expm(np.block([[UNST_A, UNST_B], [np.zeros((2, 5))]]) * Ts)
    Bd = aug[:3, 3:]
    np.testing.assert_allclose(aug[:3, :3], Ad, atol=1e-14)
    mpc = LTVMPC(linear_function(UNST_A, UNST_B), MPCSettings(horizon=N, Ts=Ts, Q=Q, R=R, **TIGHT))
    x0 = np.array([0.3, -0.2, 0.5])
    mpc.step(x0, np.zeros(3))
    mpc.set_terminal_weight(np.zeros((3, 3)))
    u0 = mpc.step(x0, np.zeros(3))
    assert mpc.last_status == SOLVED
    Pk = np.zeros((3, 3))
    for _ in range(N):
        K = np.linalg.solve(R + Bd.T @ Pk @ Bd, Bd.T @ Pk @ Ad)
        Pk = Q + Ad.T @ Pk @ (Ad - Bd @ K)
    np.testing.assert_allclose(u0, -K @ x0, atol=1e-8)


# --------------------------------------------------------------------------- active constraints


def test_input_limits_first_move_matches_active_set_solution():
    Ts, N = 0.1, 20
    Q, R = np.diag([10.0, 1.0]), np.array([[0.1]])
    s = MPCSettings(horizon=N, Ts=Ts, Q=Q, R=R, u_min=-1.0, u_max=0.8, **TIGHT)
    mpc = LTVMPC(linear_function(DI_A, DI_B), s)
    x0 = np.array([3.0, 0.5])
    u0 = mpc.step(x0, np.zeros(2))
    assert mpc.last_status == SOLVED
    Ad, Bd = np.array([[1, Ts], [0, 1]]), np.array([[Ts**2 / 2], [Ts]])
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    H, g, _, _ = condensed_qp(Ad, Bd, Q, R, P, N, x0)
    U, act = active_set_qp(H, g, np.eye(N), np.full(N, -1.0), np.full(N, 0.8))
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    assert act.size >= 3 and abs((K @ x0)[0]) > 1.0  # limits really bind
    np.testing.assert_allclose(u0, U[:1], atol=1e-7)
    np.testing.assert_allclose(mpc.plan[1].ravel(), U, atol=1e-7)


def test_generic_constraint_matches_active_set_solution():
    """A 'voltage' row g = u + 0.8 v (motor back-EMF like) bounded in [-1, 1]."""
    Ts, N = 0.1, 15
    Q, R = np.diag([10.0, 1.0]), np.array([[0.05]])
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    g = ca.Function("volt", [x, u], [u + 0.8 * x[1]])
    s = MPCSettings(horizon=N, Ts=Ts, Q=Q, R=R, **TIGHT)
    mpc = LTVMPC(linear_function(DI_A, DI_B), s, constraint=g, g_min=-1.0, g_max=1.0)
    x0 = np.array([2.0, -0.5])
    u0 = mpc.step(x0, np.zeros(2))
    assert mpc.last_status == SOLVED
    Ad, Bd = np.array([[1, Ts], [0, 1]]), np.array([[Ts**2 / 2], [Ts]])
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    H, gq, Sx, Su = condensed_qp(Ad, Bd, Q, R, P, N, x0)
    Vsel = np.kron(np.eye(N, N + 1), np.array([[0.0, 0.8]]))  # 0.8 v_k for k < N
    G = np.eye(N) + Vsel @ Su
    off = Vsel @ Sx @ x0
    U, act = active_set_qp(H, gq, G, -1.0 - off, 1.0 - off)
    assert act.size >= 2
    np.testing.assert_allclose(u0, U[:1], atol=1e-7)


# --------------------------------------------------------------------------- nonlinear model


def test_rk4_step_matches_numpy_rk4():
    F = rk4_step(unicycle(), 0.1, 3)
    x, u = np.array([0.3, -1.0, 0.7]), np.array([1.2, -0.4])
    np.testing.assert_allclose(casadi_np(F)(x, u), rk4_np(unicycle_np, x, u, 0.1, 3), atol=1e-14)


@pytest.mark.parametrize("disc", ["rk4", "discrete", "zoh"])
def test_linearization_matches_finite_differences(disc):
    Ts, N, M = 0.1, 4, 2
    f = unicycle()
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    g = ca.Function("g", [x, u], [ca.vertcat(u[0] * ca.cos(x[2]) + u[1] ** 2, x[0] * u[1])])
    plant = rk4_step(f, Ts, M) if disc == "discrete" else f
    s = MPCSettings(horizon=N, Ts=Ts, Q=np.eye(3), R=np.eye(2), discretization=disc, rk4_substeps=M)
    mpc = LTVMPC(plant, s, constraint=g, g_min=[-5, -5], g_max=[5, 5])
    mpc.step(np.zeros(3), np.zeros(3), np.array([1.0, 0.0]))
    rng = np.random.default_rng(3)
    Xb, Ub = rng.normal(size=(N, 3)), rng.normal(size=(N, 2))
    sd = mpc.linearize(Xb, Ub)
    f_np, g_np = casadi_np(f), casadi_np(g)
    for k in range(N):
        xb, ub = Xb[k], Ub[k]
        if disc == "zoh":  # exact ZOH of the finite-difference linearization (scipy expm)
            Ac = central_jacobian(lambda z: f_np(z, ub), xb)
            Bc = central_jacobian(lambda v: f_np(xb, v), ub)
            aug = np.zeros((6, 6))
            aug[:3, :3], aug[:3, 3:5], aug[:3, 5] = Ac, Bc, f_np(xb, ub)
            E = scipy.linalg.expm(aug * Ts)
            A_ref, B_ref, x_next = E[:3, :3], E[:3, 3:5], xb + E[:3, 5]
        else:
            step = lambda z, v: rk4_np(unicycle_np, z, v, Ts, M)  # noqa: E731
            A_ref = central_jacobian(lambda z: step(z, ub), xb)
            B_ref = central_jacobian(lambda v: step(xb, v), ub)
            x_next = step(xb, ub)
        np.testing.assert_allclose(sd.A[k], A_ref, atol=1e-8)
        np.testing.assert_allclose(sd.B[k], B_ref, atol=1e-8)
        np.testing.assert_allclose(sd.A[k] @ xb + sd.B[k] @ ub + sd.c[k], x_next, atol=1e-12)
        np.testing.assert_allclose(sd.Gx[k], central_jacobian(lambda z: g_np(z, ub), xb), atol=1e-8)
        np.testing.assert_allclose(sd.Gu[k], central_jacobian(lambda v: g_np(xb, v), ub), atol=1e-8)
        np.testing.assert_allclose(sd.Gx[k] @ xb + sd.Gu[k] @ ub + sd.g_off[k], g_np(xb, ub),
                                   atol=1e-12)


def test_zoh_exponential_matches_scipy_for_large_norm():
    """Automatic order/squarings keep 1e-12 accuracy for |A Ts| ~ 10."""
    rng = np.random.default_rng(7)
    A, B = 4.0 * rng.normal(size=(4, 4)), rng.normal(size=(4, 2))
    Ts, N = 0.5, 3
    mpc = LTVMPC(linear_function(A, B), MPCSettings(horizon=N, Ts=Ts, Q=np.eye(4), R=np.eye(2),
                                                    P=np.eye(4)))
    mpc.step(np.zeros(4), np.zeros(4))
    E = scipy.linalg.expm(np.block([[A, B], [np.zeros((2, 6))]]) * Ts)
    sd = mpc.current_stage_data()
    scale = np.abs(E[:4]).max()
    np.testing.assert_allclose(sd.A[0] / scale, E[:4, :4] / scale, atol=1e-12)
    np.testing.assert_allclose(sd.B[0] / scale, E[:4, 4:] / scale, atol=1e-12)
    assert mpc.expm_squarings >= 3


def test_expm_guard_counts_norm_growth():
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    f = ca.Function("quad", [x, u], [x**2 + u])
    mpc = LTVMPC(f, MPCSettings(horizon=3, Ts=0.1, Q=np.eye(1), R=np.eye(1), P=np.eye(1)))
    mpc.step([0.01], [0.0])
    assert mpc.stats.expm_norm_exceeded == 0
    with pytest.warns(RuntimeWarning, match="ZOH exponential"):
        mpc.step([500.0], [0.0])
    assert mpc.stats.expm_norm_exceeded == 1


def test_unicycle_tracks_a_line():
    f, Ts, N, T = unicycle(), 0.05, 30, 160
    psi, v = np.pi / 6, 1.0
    t = np.arange(T + N + 1) * Ts
    xr = np.column_stack([v * t * np.cos(psi), v * t * np.sin(psi), np.full_like(t, psi)])
    ur = np.column_stack([np.full_like(t, v), np.zeros_like(t)])
    s = MPCSettings(horizon=N, Ts=Ts, Q=np.diag([20.0, 20.0, 1.0]), R=np.diag([0.1, 0.1]),
                    u_min=[0.0, -1.5], u_max=[2.0, 1.5])
    mpc = LTVMPC(f, s)
    plant = rk4_step(f, Ts, 8)
    res = run_closed_loop(mpc, plant, [0.0, 1.0, 0.0], T, xr, ur)
    assert res.x.shape == (T + 1, 3) and res.u.shape == (T, 2) and res.step_time.shape == (T,)
    assert np.all(res.extra["status_val"] == SOLVED) and not res.fallback.any() and mpc.stats.fallbacks == 0
    assert np.all(res.u >= s.u_min - 1e-9) and np.all(res.u <= s.u_max + 1e-9)
    assert np.isclose(res.u[:, 1].min(), -1.5, atol=1e-4)  # turn-rate limit was active
    normal = np.array([-np.sin(psi), np.cos(psi)])
    cross = (res.x[:, :2] - xr[: T + 1, :2]) @ normal
    assert abs(cross[0]) > 0.8 and np.abs(cross[-20:]).max() < 1e-3
    np.testing.assert_allclose(res.x[-1], xr[T], atol=1e-3)
    assert np.median(res.extra["iterations"][-50:]) <= 10  # the shifted warm start works


# --------------------------------------------------------------------------- failures


def test_infeasible_state_bounds_fall_back_to_shifted_plan():
    Ts, N = 0.1, 10
    s = MPCSettings(horizon=N, Ts=Ts, Q=np.diag([1.0, 0.1]), R=np.array([[0.1]]), u_min=-1.0,
                    u_max=1.0, x_min=[-0.1, -np.inf], max_iter=20000)
    mpc = LTVMPC(linear_function(DI_A, DI_B), s)
    mpc.step([0.5, 0.0], np.zeros(2))
    assert mpc.last_status == SOLVED and not mpc.last_fallback
    U_plan = mpc.plan[1].copy()
    # Moving at -5 m/s, |u| <= 1 cannot keep position >= -0.1 next step: infeasible.
    for j in (1, 2):
        u = mpc.step([0.0, -5.0], np.zeros(2))
        assert mpc.last_fallback and mpc.stats.fallbacks == j
        assert mpc.last_status in (int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE),
                                   int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE))
        np.testing.assert_array_equal(u, np.clip(U_plan[j], -1, 1))
    assert sum(v for k, v in mpc.stats.status_counts.items() if k != SOLVED) == 2
    assert any("INFEASIBLE" in k for k in mpc.stats.status_names)
    mpc.step([0.5, 0.0], np.zeros(2))  # recovers once feasible again
    assert mpc.last_status == SOLVED and mpc.stats.fallbacks == 2


def test_fallback_without_plan_is_clipped_reference_input():
    s = MPCSettings(horizon=10, Ts=0.1, Q=np.eye(2), R=np.eye(1), u_min=-1.0, u_max=1.0,
                    x_min=[-0.1, -np.inf])
    mpc = LTVMPC(linear_function(DI_A, DI_B), s)
    u = mpc.step([0.0, -5.0], np.zeros(2), np.array([3.0]))
    assert mpc.last_fallback and mpc.stats.fallbacks == 1 and mpc.last_status != SOLVED
    np.testing.assert_array_equal(u, [1.0])


def test_max_iter_is_not_accepted():
    s = MPCSettings(horizon=10, Ts=0.1, Q=np.eye(2), R=np.eye(1), max_iter=1, check_termination=1,
                    accept_inaccurate=False)
    mpc = LTVMPC(linear_function(DI_A, DI_B), s)
    u = mpc.step([1.0, 0.0], np.zeros(2))
    assert mpc.last_status in (int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED), 2)
    assert mpc.last_fallback and mpc.stats.fallbacks == 1
    np.testing.assert_array_equal(u, [0.0])


def test_nonfinite_model_falls_back_without_calling_osqp():
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    f = ca.Function("sqrt_plant", [x, u], [-ca.sqrt(x) + u])  # NaN Jacobian for x < 0
    s = MPCSettings(horizon=5, Ts=0.1, Q=np.eye(1), R=np.eye(1), u_min=-2.0, u_max=2.0)
    mpc = LTVMPC(f, s)
    mpc.step([1.0], [1.0], [1.0])
    assert mpc.last_status == SOLVED
    U_plan = mpc.plan[1].copy()
    u = mpc.step([-1.0], [1.0], [1.0])
    assert mpc.last_status == STATUS_NONFINITE_MODEL and mpc.last_fallback
    assert mpc.stats.fallbacks == 1 and "NONFINITE_MODEL" in mpc.stats.status_names
    np.testing.assert_array_equal(u, U_plan[1])
    with pytest.raises(ValueError, match="not finite"):
        LTVMPC(f, s).step([-1.0], [1.0], [1.0])


# --------------------------------------------------------------------------- in-place updates


@pytest.mark.parametrize("equilibration", ["setup", "osqp"])
def test_in_place_update_equals_fresh_qp(equilibration):
    f, Ts, N = unicycle(), 0.1, 8
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    g = ca.Function("g", [x, u], [ca.vertcat(u[0] + 0.3 * u[1] * ca.cos(x[2]), u[0] - 0.3 * u[1])])
    s = MPCSettings(horizon=N, Ts=Ts, Q=np.diag([5.0, 5.0, 1.0]), R=np.diag([0.2, 0.1]),
                    u_min=[0.0, -np.inf], u_max=[2.0, np.inf], x_min=[-np.inf, -0.5, -np.inf],
                    x_max=[np.inf, 0.5, np.inf], equilibration=equilibration, **TIGHT)
    gmin, gmax = np.array([-0.2, -0.2]), np.array([1.3, 1.3])
    mpc = LTVMPC(f, s, constraint=g, g_min=gmin, g_max=gmax)
    t = np.arange(N + 2) * Ts
    xr = np.column_stack([t, 0.1 * t, np.full_like(t, 0.1)])
    ur = np.tile([1.0, 0.0], (N + 1, 1))
    mpc.step([0.0, 0.2, 0.0], xr[:-1], ur[:-1])
    P1, _, A1, _, _ = mpc.qp_data()
    x0 = np.array([-0.3, 0.15, 0.3])  # behind the reference: must speed up into g_max
    mpc.step(x0, xr[1:], ur[1:])
    assert mpc.last_status == SOLVED
    Pm, q, A, lo, hi = mpc.qp_data()
    sd = mpc.current_stage_data()
    Pf, qf, Af, lf, hf = fresh_qp(sd, x0, xr[1:], ur[1:], s.Q, s.R, mpc.P_terminal, s, gmin, gmax)
    np.testing.assert_array_equal(A.indptr, A1.indptr)  # pattern fixed at setup
    np.testing.assert_array_equal(A.indices, A1.indices)
    assert np.abs(A.data - A1.data).max() > 1e-3  # the update did change the values
    np.testing.assert_allclose(A.toarray(), Af.toarray(), atol=1e-14)
    np.testing.assert_allclose(Pm.toarray(), Pf.toarray(), atol=1e-14)
    np.testing.assert_allclose(q, qf, atol=1e-14)
    lf, hf = np.maximum(lf, -1e30), np.minimum(hf, 1e30)
    np.testing.assert_allclose(np.maximum(lo, -1e30), lf, atol=1e-14)
    np.testing.assert_allclose(np.minimum(hi, 1e30), hf, atol=1e-14)
    # OSQP itself holds the updated data: a freshly set-up solver gives the same optimum.
    fresh = osqp.OSQP()
    fresh.setup(Pf, qf, Af, lf, hf, verbose=False, eps_abs=1e-11, eps_rel=1e-11, polishing=True,
                max_iter=50000)
    sol = fresh.solve(raise_error=False)
    X, U = mpc.plan
    np.testing.assert_allclose(np.concatenate([X.ravel(), U.ravel()]), sol.x, atol=1e-7)
    active = np.minimum(np.abs(Af @ sol.x - lf), np.abs(Af @ sol.x - hf))[(N + 1) * 3:] < 1e-7
    assert active.any()  # some inequality binds, so the comparison covers those rows too


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs, match", [
    (dict(Q=np.eye(3)), "has \\(nx, nu\\)"),
    (dict(R=np.array([[0.0]])), "positive definite"),
    (dict(Q=np.array([[1.0, np.nan], [0, 1]])), "NaN"),
    (dict(u_min=1.0, u_max=-1.0), "u_min > u_max"),
    (dict(x_min=[0, 0, 0]), "expected 2 entries"),
    (dict(horizon=0), "horizon"),
    (dict(Ts=-0.1), "Ts"),
])
def test_bad_settings_raise(kwargs, match):
    base = dict(horizon=5, Ts=0.1, Q=np.eye(2), R=np.eye(1))
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        LTVMPC(linear_function(DI_A, DI_B), MPCSettings(**base))


def test_bad_step_arguments_raise():
    s = MPCSettings(horizon=5, Ts=0.1, Q=np.eye(2), R=np.eye(1))
    mpc = LTVMPC(linear_function(DI_A, DI_B), s)
    with pytest.raises(ValueError, match="finite"):
        mpc.step([np.nan, 0.0], np.zeros(2))
    with pytest.raises(ValueError, match="x_ref must be"):
        mpc.step([0.0, 0.0], np.zeros((3, 2)))
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 1)
    with pytest.raises(ValueError, match="output must have shape"):
        LTVMPC(ca.Function("bad", [x, u], [x[:2]]), MPCSettings(horizon=5, Ts=0.1, Q=np.eye(3),
                                                                R=np.eye(1)))


@needs_c
def test_jit_matches_virtual_machine():
    f, N = unicycle(), 6
    base = dict(horizon=N, Ts=0.1, Q=np.eye(3), R=np.eye(2))
    vm, jit = LTVMPC(f, MPCSettings(**base)), LTVMPC(f, MPCSettings(**base, jit=True))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a silent fallback to the VM would hide a JIT failure
        for m in (vm, jit):
            m.step([0.0, 0.1, 0.2], np.zeros(3), np.array([1.0, 0.0]))
    Xb = np.random.default_rng(0).normal(size=(N, 3))
    a, b = vm.linearize(Xb, np.ones((N, 2))), jit.linearize(Xb, np.ones((N, 2)))
    np.testing.assert_allclose(a.A, b.A, atol=1e-13)
    np.testing.assert_allclose(a.c, b.c, atol=1e-13)
