"""runtime.interop against python-control's and do-mpc's own results.

Each python-control check compares their algorithm on our ``StateSpace`` with an
independent route on the generated matrices (the runtime's dlqr / Kalman filter, scipy's
Riccati solvers, the resolvent ``C (sI - A)^-1 B`` by a linear solve).
"""

from __future__ import annotations

import builtins
import sys
import warnings

import casadi as ca
import control
import numpy as np
import pytest
import scipy.linalg

from runtime import interop, lti
from runtime.control import dlqr
from runtime.estimation import steady_state_kalman
from runtime.model import load
from runtime.mpc import LTVMPC, MPCSettings

Q1 = np.diag([0.0, 50.0, 400.0, 0.01, 100.0])  # Leonard's LQR weights (eq. 96)
Q2 = np.diag([0.0017, 0.0017])
TS = 0.2
LINEAR = ["linear_model", "linear_model_motor"]


@pytest.fixture(scope="module")
def leo():
    return load("leonard")


def _resolvent(A: np.ndarray, B: np.ndarray, C: np.ndarray, s: complex) -> np.ndarray:
    return C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B)


# --------------------------------------------------------------------------- python-control
@pytest.mark.parametrize("function", LINEAR)
def test_statespace_carries_the_generated_matrices_and_manifest_names(leo, function):
    assert interop.linear_models(leo) == {"linear_model": "torque", "linear_model_motor": "motor"}
    F, G = leo.function(function)(p={"V": -2.0})
    sys_ = interop.to_statespace(leo, function, p={"V": -2.0})
    np.testing.assert_array_equal(sys_.A, F)
    np.testing.assert_array_equal(sys_.B, G)
    np.testing.assert_array_equal(sys_.C, np.eye(5))
    assert sys_.dt == 0 and sys_.name == f"leonard_{function}"
    mode = "motor" if function.endswith("motor") else "torque"
    assert sys_.state_labels == ["y_d", "phi_d", "x", "y", "phi"] == sys_.output_labels
    assert sys_.input_labels == leo.manifest["inputs"][mode]


def _linear_functions() -> list[tuple[str, str]]:
    from runtime.model import GENERATED

    names = sorted(f.parent.name for f in GENERATED.glob("*/manifest.json"))
    return [(m, f) for m in names for f in interop.linear_models(m)]


@pytest.mark.parametrize("model, function", _linear_functions())
def test_every_linear_model_of_every_generated_model_converts(model, function):
    md = load(model)
    mode = interop.linear_models(md)[function]
    F, G = md.function(function)()
    for Ts in (None, 0.05):
        ss = interop.to_statespace(md, function, Ts=Ts)
        A, B = (F, G) if Ts is None else lti.c2d(F, G, Ts)
        np.testing.assert_array_equal(ss.A, A)
        np.testing.assert_array_equal(ss.B, B)
        assert ss.state_labels == md.manifest["linearization"][mode]["states"]
        assert ss.input_labels == md.manifest["inputs"][mode]


def test_output_groups_take_their_rows_and_names(leo):
    H_gps, H_enc = leo.output_matrix()
    gps = interop.to_statespace("leonard", outputs="H_gps")
    enc = interop.to_statespace("leonard", outputs="H_enc")
    np.testing.assert_array_equal(gps.C, H_gps)
    np.testing.assert_array_equal(enc.C, H_enc)
    assert gps.output_labels == ["x_s", "y_s"]
    assert enc.output_labels == ["x_s", "y_s", "omega_L", "omega_R"]
    # the GPS row reads x + L_S phi (eqs. 45-48): the names match the rows
    assert gps.C[0, 2] == 1.0 and gps.C[0, 4] == pytest.approx(leo.param("L_S"))


@pytest.mark.parametrize("function", LINEAR)
def test_discrete_is_the_runtime_zoh_and_python_controls_c2d(leo, function):
    cont = interop.to_statespace(leo, function)
    disc = interop.to_statespace(leo, function, Ts=TS)
    Phi, Gamma = lti.c2d(cont.A, cont.B, TS)
    np.testing.assert_array_equal(disc.A, Phi)
    np.testing.assert_array_equal(disc.B, Gamma)
    assert disc.dt == TS and disc.state_labels == cont.state_labels
    theirs = control.c2d(cont, TS, method="zoh")  # scipy's cont2discrete: another implementation
    np.testing.assert_allclose(theirs.A, disc.A, rtol=0, atol=1e-13 * np.abs(disc.A).max())
    np.testing.assert_allclose(theirs.B, disc.B, rtol=0, atol=1e-13 * np.abs(disc.B).max())


@pytest.mark.parametrize("function", LINEAR)
def test_lqr_and_dlqr_of_python_control_match_the_runtime_and_scipy(leo, function):
    cont = interop.to_statespace(leo, function)
    K, S, E = control.lqr(cont, Q1, Q2)
    S_ref = scipy.linalg.solve_continuous_are(cont.A, cont.B, Q1, Q2)
    np.testing.assert_allclose(S, S_ref, rtol=1e-8, atol=1e-10 * np.abs(S_ref).max())
    np.testing.assert_allclose(K, np.linalg.solve(Q2, cont.B.T @ S_ref), rtol=1e-8)
    assert np.all(E.real < 0)
    disc = interop.to_statespace(leo, function, Ts=TS)
    Kd, Sd, Ed = control.dlqr(disc, Q1, Q2)
    Kr, Sr, Er = dlqr(*lti.c2d(*leo.function(function)(), TS), Q1, Q2)
    np.testing.assert_allclose(Kd, Kr, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(Sd, Sr, rtol=1e-8, atol=1e-10 * np.abs(Sr).max())
    assert np.all(np.abs(Ed) < 1)


def test_dlqe_matches_the_runtime_kalman_filter(leo):
    disc = interop.to_statespace(leo, "linear_model_motor", Ts=TS, outputs="H_enc")
    Qn = np.diag([1e-2, 1e-2, 1e-6, 1e-6, 1e-6])
    Rn = np.diag([0.02**2, 0.02**2, 0.05**2, 0.05**2])
    L, P, E = control.dlqe(disc.A, np.eye(5), disc.C, Qn, Rn)  # noise on every state
    kf = steady_state_kalman(disc.A, disc.C, Qn, Rn)
    np.testing.assert_allclose(L, kf.K_predictor, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(P, kf.P_prior, rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(np.sort_complex(E), np.sort_complex(kf.poles), rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("dt", [None, TS])
def test_ss2tf_and_bode_equal_the_resolvent(leo, dt):
    sys_ = interop.to_statespace(leo, "linear_model_motor", Ts=dt, outputs="H_gps")
    omega = np.array([0.05, 0.3, 1.0, 4.0, 12.0])  # rad/s, below the Nyquist 15.7 rad/s
    s = 1j * omega if dt is None else np.exp(1j * omega * dt)
    ref = np.stack([_resolvent(sys_.A, sys_.B, sys_.C, z) for z in s], axis=-1)
    tf = control.ss2tf(sys_)
    got = np.stack([tf(z) for z in s], axis=-1)
    # polynomial coefficients of a model with poles at z = 1 (s = 0): ~1e-12 relative per entry
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
    bode = control.frequency_response(sys_, omega)  # the data of control.bode_plot
    np.testing.assert_allclose(bode.magnitude, np.abs(ref), rtol=1e-9)
    np.testing.assert_allclose(np.exp(1j * bode.phase), ref / np.abs(ref), atol=1e-9)


def test_models_without_linearization_and_bad_names_say_so():
    assert interop.linear_models("homer") == {}
    with pytest.raises(ValueError, match=r"'linear_model' is not a linear-model function of 'homer'.*none"):
        interop.to_statespace("homer")
    with pytest.raises(ValueError, match="it has: linear_model, linear_model_motor"):
        interop.to_statespace("leonard", "forward_dynamics")
    with pytest.raises(ValueError, match="no output group 'H_imu'.*H_gps, H_enc"):
        interop.to_statespace("leonard", outputs="H_imu")


@pytest.mark.parametrize("module, caller", [("control", "to_statespace"), ("do_mpc", "to_do_mpc_model")])
def test_missing_optional_dependency_is_a_clear_error(monkeypatch, module, caller):
    real_import = builtins.__import__

    def refuse(name, *args, **kwargs):
        if name == module or name.startswith(module + "."):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    for key in [k for k in sys.modules if k == module or k.startswith(module + ".")]:
        monkeypatch.delitem(sys.modules, key)
    monkeypatch.setattr(builtins, "__import__", refuse)
    with pytest.raises(ImportError, match=rf"runtime.interop.{caller} needs the .* package: pip install"):
        getattr(interop, caller)("leonard")


# --------------------------------------------------------------------------- do-mpc
def test_do_mpc_model_is_the_generated_dynamics(leo):
    dm = interop.to_do_mpc_model(leo, free=["m", "V"])
    assert dm.model_type == "continuous"
    assert dm.x.keys() == ["x", "y", "phi", "x_d", "y_d", "phi_d"]
    assert dm.u.keys()[1:] == ["C_R", "C_L"] and dm.p.keys()[1:] == ["m", "V"]  # [0] is do-mpc's 'default'
    rhs = ca.Function("rhs", [dm.x, dm.u, dm.p], [dm._rhs])
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd, u = rng.normal(size=3), rng.normal(size=3), rng.normal(size=2)
        m, V = 60 + 40 * rng.random(), rng.normal()
        got = np.asarray(rhs(np.r_[q, qd], u, [m, V])).ravel()
        want = leo.forward_dynamics(q, qd, u, {"m": m, "V": V})
        np.testing.assert_allclose(got[:3], qd, rtol=0, atol=0)
        np.testing.assert_allclose(got[3:], want, rtol=1e-13, atol=1e-13 * np.abs(want).max())


def test_do_mpc_linear_models_continuous_and_discrete(leo):
    F, G = leo.linear_model_motor(p={"V": 3.0})
    Phi, Gamma = lti.c2d(F, G, TS)
    rng = np.random.default_rng(4)
    x, u = rng.normal(size=5), rng.normal(size=2)
    cont = interop.to_do_mpc_model(leo, "linear_model_motor", free=["V"])
    disc = interop.to_do_mpc_model(leo, "linear_model_motor", p={"V": 3.0}, Ts=TS)
    assert cont.x.keys() == ["y_d", "phi_d", "x", "y", "phi"] and cont.u.keys()[1:] == ["u_R", "u_L"]
    assert disc.model_type == "discrete"
    f_c = ca.Function("c", [cont.x, cont.u, cont.p], [cont._rhs])
    f_d = ca.Function("d", [disc.x, disc.u], [disc._rhs])
    np.testing.assert_allclose(np.asarray(f_c(x, u, 3.0)).ravel(), F @ x + G @ u, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(np.asarray(f_d(x, u)).ravel(), Phi @ x + Gamma @ u, rtol=1e-14, atol=1e-14)
    with pytest.raises(ValueError, match="Ts .* needs a linear model with every parameter fixed"):
        interop.to_do_mpc_model(leo, "forward_dynamics", Ts=TS)
    with pytest.raises(ValueError, match="has no parameters \\['mass'\\]"):
        interop.to_do_mpc_model(leo, free=["mass"])


def _do_mpc_loop(x0: np.ndarray, N: int, P: np.ndarray, u_max: float, steps: int) -> np.ndarray:
    import do_mpc

    dm = interop.to_do_mpc_model("leonard", "linear_model_motor", Ts=TS)
    mpc = do_mpc.controller.MPC(dm)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = TS
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.tol": 1e-12, "ipopt.print_level": 0, "print_time": False,
                                "ipopt.sb": "yes"}
    x = dm.x.cat
    mpc.set_objective(mterm=ca.bilin(ca.DM(P), x, x),
                      lterm=ca.bilin(ca.DM(Q1), x, x) + ca.bilin(ca.DM(Q2), dm.u.cat, dm.u.cat))
    mpc.set_rterm(u_R=0.0, u_L=0.0)
    for name in ("u_R", "u_L"):
        mpc.bounds["lower", "_u", name] = -u_max
        mpc.bounds["upper", "_u", name] = u_max
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mpc.setup()
        mpc.x0 = x0
        mpc.set_initial_guess()
        return _closed_loop(x0, steps, lambda xk: np.asarray(mpc.make_step(xk.reshape(-1, 1))).ravel())


def _closed_loop(x0: np.ndarray, steps: int, controller) -> np.ndarray:
    Phi, Gamma = lti.c2d(*load("leonard").linear_model_motor(), TS)
    X, U = [np.asarray(x0, dtype=float)], []
    for _ in range(steps):
        U.append(controller(X[-1]))
        X.append(Phi @ X[-1] + Gamma @ U[-1])
    return np.hstack([np.array(X[:-1]), np.array(U)])


def test_do_mpc_closes_the_same_loop_as_runtime_mpc(leo):
    """Leonard's linear motor model, thesis weights, DARE terminal weight, |u| <= 24 V.

    From this start the bounds stay inactive (asserted), so both MPCs solve one strictly
    convex equality-constrained QP per step: IPOPT converges to its tolerance (1e-12 on the
    scaled KKT residual) and OSQP, polished, solves the reduced KKT system directly. Each
    first move then equals the LQR move to roughly cond(KKT) * 1e-12 (cond(KKT) is below
    1e3 here); the closed loop is contracting, so those errors do not accumulate. Compared
    to 1e-9 of the trajectory's largest value, and both against the LQR law (a third route).
    """
    F, G = leo.linear_model_motor()
    Phi, Gamma = lti.c2d(F, G, TS)
    P = scipy.linalg.solve_discrete_are(Phi, Gamma, Q1, Q2)
    N, u_max, steps = 15, 24.0, 25
    x0 = np.array([0.0, 0.0, 0.2, 0.0, 0.02])
    s = MPCSettings(horizon=N, Ts=TS, Q=Q1, R=Q2, P=P, u_min=-u_max, u_max=u_max,
                    eps_abs=1e-10, eps_rel=1e-10, polish=True, jit=False)
    x_, u_ = ca.SX.sym("x", 5), ca.SX.sym("u", 2)
    ours = LTVMPC(ca.Function("f", [x_, u_], [ca.mtimes(ca.DM(F), x_) + ca.mtimes(ca.DM(G), u_)]), s)
    ref = np.zeros(5)
    got_ours = _closed_loop(x0, steps, lambda xk: ours.step(xk, ref))
    got_dompc = _do_mpc_loop(x0, N, P, u_max, steps)
    K = np.linalg.solve(Q2 + Gamma.T @ P @ Gamma, Gamma.T @ P @ Phi)
    lqr = _closed_loop(x0, steps, lambda xk: -K @ xk)
    scale = np.abs(lqr).max()
    assert np.abs(lqr[:, 5:]).max() < 0.9 * u_max  # bounds inactive: the MPC law is the LQR law
    np.testing.assert_allclose(got_dompc, got_ours, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(got_ours, lqr, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(got_dompc, lqr, rtol=0, atol=1e-9 * scale)
