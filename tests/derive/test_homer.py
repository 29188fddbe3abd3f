"""HOMER through the compiler: derivation, cross-check, the derived pieces against the thesis, and
every emitted function against the thesis' closed forms (tests/oracles/homer_thesis.py).

The derived Lagrange pieces (SX) are compared with eqs. 2.10, 2.31-2.33, 2.20 and 2.24-2.29 at
random states (any speeds: these identities do not need the constraint manifold). The checks run at random states on the constraint manifold, for the symmetric pivot
layout (where alpha = beta = 0, G = Mdot qd = 0) and an asymmetric one (which exercises the
terms that vanish by symmetry), with the other parameters perturbed so that a parameter mix-up
cannot hide.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import sympy as sp
from scipy.integrate import solve_ivp

import runtime
from derive.equations import solve_numeric
from tests.conftest import derivation as cached_derivation
from tests.oracles import homer_thesis as ho

LAYOUTS = {"symmetric": {}, "asymmetric": {"phi1": 0.2, "phi2": 2.3, "phi3": 4.0}}
PERTURBED = ("m1", "m2", "I", "J", "R", "rho", "d", "r", "K_e", "K_t", "R_c")


# ---- fixtures and helpers --------------------------------------------------------------------
@pytest.fixture(scope="module")
def derivation():
    """The full derivation (three methods + cross-check), cached for the session (~7 s)."""
    return cached_derivation("homer")


@pytest.fixture(scope="module")
def model():
    return runtime.load("homer")


def _piece(d, name: str) -> ca.Function:
    """A Lagrange piece of the derivation (SX) as a function of (q, qd, p)."""
    sig = d.signals
    return ca.Function(name, [sig.q, sig.qd, sig.p], [d.lagrange("torque").sx[name]])


def _derived_states(d, count: int = 4):
    """(q, random qd, p dict, p vector in the model's order) for both pivot layouts."""
    rng = np.random.default_rng(13)
    names = [p.name for p in d.model.parameters]
    for layout in LAYOUTS:
        for q, _, _, p in _states(layout, count, seed=int(rng.integers(1000))):
            yield q, rng.normal(size=6), p, np.array([p[k] for k in names])


def _params(layout: str, rng: np.random.Generator) -> dict:
    """Thesis defaults with a pivot layout and the other physical parameters scaled by U(0.8, 1.2)."""
    p = ho.defaults()
    p.update(LAYOUTS[layout])
    for k in PERTURBED:
        p[k] *= rng.uniform(0.8, 1.2)
    return p


def _states(layout: str, count: int, seed: int = 7):
    """(q, qd on the manifold, u, params) samples."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        p = _params(layout, rng)
        q = rng.uniform(-np.pi, np.pi, 6)
        qd = ho.manifold_velocity(q, rng.normal(size=3) * [0.3, 0.3, 0.6], p)
        out.append((q, qd, rng.normal(scale=30.0, size=6), p))
    return out


def _close(a, b, rtol: float = 1e-9, atol: float = 1e-12, what: str = "") -> None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape, f"{what}: shapes {a.shape} vs {b.shape}"
    err, scale = np.linalg.norm(a - b), np.linalg.norm(b)
    assert err <= rtol * scale + atol, f"{what}: |diff| = {err:.3e}, |ref| = {scale:.3e}"


# ---- derivation and cross-check --------------------------------------------------------------
def test_crosscheck_covers_every_pair(derivation):
    """Three methods, all pairs on qdd, NE~Lagrange on the multipliers, Kane's reduced equations."""
    got = {(r.pair, r.quantity): r.residual for r in derivation.residuals}
    needed = [("kane~lagrange", "qdd"), ("kane~newton_euler", "qdd"), ("lagrange~newton_euler", "qdd"),
              ("lagrange~newton_euler", "lambda"), ("kane~lagrange", "reduced mass matrix S^T M S"),
              ("kane~lagrange", "reduced forcing S^T (Q - h)")]
    for key in needed:
        assert got[key] <= 1e-10, key
    ne = derivation.equations[("newton_euler", "torque")]
    # 4 planar bodies x 3 + 3 constraint rows; unknowns 6 qdd + 3 lateral forces + 3 x 2 pivot reactions
    assert ne.sx["matrix"].shape == (15, 15) and ne.m == 3


@pytest.mark.parametrize("layout", LAYOUTS)
def test_methods_and_thesis_route_agree(derivation, layout):
    """At exact nominal/asymmetric layouts: NE, Lagrange, Kane and eq. 2.39 give the same qdd and lambda,
    and NE's pivot reactions satisfy Newton's second law for the main body and caster 1."""
    md = derivation.model
    states = _states(layout, 3)
    samples, us, ref = [], [], []
    for q, qd, u, p in states:
        samples.append({"q": q, "qd": qd, "p": {s: p[s.name] for s in md.param_symbols}})
        us.append(u)
        ref.append(ho.thesis_qdd(q, qd, u, p))
    sol = {meth: solve_numeric(md, derivation.equations[(meth, "torque")], samples, us, derivation.signals)
           for meth in ("newton_euler", "lagrange", "kane")}
    for k, (qdd, lam) in enumerate(ref):
        for meth, z in sol.items():
            _close(z[k][:6], qdd, what=f"{meth} qdd")
        for meth in ("newton_euler", "lagrange"):
            _close(sol[meth][k][6:9], lam, what=f"{meth} lambda")
        q, qd, u, p = states[k]
        reactions = sol["newton_euler"][k][9:15].reshape(3, 2)  # on caster i at P_i, inertial x/y
        _close(p["m1"] * qdd[:2], -reactions.sum(axis=0), what="main body F = m a")
        # caster 1: m2 a_P1 = R_1 + lam_1 c2_1 + (F_R1 + F_L1) c1_1
        a, ph, R = q[2] + q[3], p["phi1"], p["R"]
        psi, psid, psidd = q[2], qd[2], qdd[2]
        e = np.array([np.cos(psi + ph), np.sin(psi + ph)])
        a_P = qdd[:2] + R * psidd * np.array([-e[1], e[0]]) - R * psid**2 * e
        c1, c2 = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
        _close(p["m2"] * a_P, reactions[0] + lam[0] * c2 + (u[0] + u[3]) * c1, what="caster 1 F = m a")


# ---- the derived pieces against the thesis ---------------------------------------------------
def _compare_piece(d, name: str, index: int, atol: float = 1e-12) -> None:
    f = _piece(d, name)
    for q, qd, p, pv in _derived_states(d):
        ref = ho.evaluate_pieces(q, qd, p)[index]
        _close(np.asarray(f(q, qd, pv)).reshape(ref.shape), ref, rtol=1e-12, atol=atol, what=name)


def test_constraint_matrix_is_eq_2_10(derivation):
    _compare_piece(derivation, "A", 0)


def test_mass_matrix_is_eqs_2_31_to_2_33(derivation):
    _compare_piece(derivation, "M", 1)


def test_input_matrix_is_eq_2_20_term_by_term(derivation):
    """(D u)_j equals the coefficient of qd_j in the printed wheel power sum_i W_i (eq. 2.20)."""
    xd, yd, psid = ho.qd[0], ho.qd[1], ho.qd[2]
    W = 0
    for i in range(3):
        FR, FL, th, ph = ho.u[i], ho.u[3 + i], ho.q[3 + i], ho.SYMBOLS[f"phi{i + 1}"]
        a, R, d = ho.psi + th, ho.R, ho.d
        W += ((FR + FL) * sp.cos(a) * xd + (FR + FL) * sp.sin(a) * yd
              + ((FR + FL) * R * sp.sin(th - ph) + (FR - FL) * d) * psid + (FR - FL) * d * ho.qd[3 + i])
    params = [ho.SYMBOLS[k] for k in ho.PARAM_NAMES]
    dW = sp.lambdify([list(ho.q), list(ho.u), params], [sp.diff(W, v) for v in ho.qd], "numpy")
    D = _piece(derivation, "D")
    rng = np.random.default_rng(17)
    for q, qd, p, pv in _derived_states(derivation):
        u = rng.normal(scale=30.0, size=6)
        Du = np.asarray(D(q, qd, pv)) @ u
        _close(Du, np.array(dW(q, u, [p[k] for k in ho.PARAM_NAMES]), dtype=float), rtol=1e-12, what="D u vs eq. 2.20")
    _compare_piece(derivation, "D", 2)


def test_energy_pieces_match_the_kinematics(derivation):
    """T (eqs. 2.24-2.29), G = dT/dq, Mdot qd, Adot qd; no generalized force besides D u."""
    params = [ho.SYMBOLS[k] for k in ho.PARAM_NAMES]
    T_ref = sp.lambdify([list(ho.q), list(ho.qd), params], ho.kinetic_energy(), "numpy")
    T, Q0 = _piece(derivation, "T"), _piece(derivation, "Q0")
    for q, qd, p, pv in _derived_states(derivation):
        ref = float(T_ref(q, qd, [p[k] for k in ho.PARAM_NAMES]))
        assert float(T(q, qd, pv)) == pytest.approx(ref, rel=1e-12)
        assert np.all(np.asarray(Q0(q, qd, pv)) == 0)
    for name, index in (("G", 3), ("Mdot_qd", 4), ("Adot_qd", 5)):
        _compare_piece(derivation, name, index, atol=1e-10)


# ---- emitted functions against the closed forms ----------------------------------------------
def test_parameters_and_signals(model):
    assert model.param_names == list(ho.PARAM_NAMES)
    for k, v in ho.defaults().items():
        assert model.param(k) == pytest.approx(v, rel=1e-15, abs=1e-15), k
    assert model.manifest["inputs"]["torque"] == [str(s) for s in ho.u]
    assert model.manifest["coordinates"] == ["x", "y", "psi", "theta1", "theta2", "theta3"]
    assert model.manifest["independent_speeds"] == ["x_d", "y_d", "psi_d"]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_emitted_functions_match_oracle(model, layout):
    for q, qd, u, p in _states(layout, 4):
        A, M, D, G, Mdq, Adq = ho.evaluate_pieces(q, qd, p)
        assert np.linalg.norm(A @ qd) < 1e-12
        _close(model.mass_matrix(q, p), M, what="M")
        _close(model.constraint_matrix(q, p), A, what="A")
        _close(model.constraint_bias(q, qd, p), Adq, what="Adot qd")
        _close(model.input_matrix(q, p), D, what="D")
        _close(model.kinetic_gradient(q, qd, p), G, atol=1e-10, what="G")
        _close(model.mass_matrix_dot_qd(q, qd, p), Mdq, atol=1e-10, what="Mdot qd")
        assert model.kinetic_energy(q, qd, p) == pytest.approx(0.5 * qd @ M @ qd, rel=1e-12)
        qdd, lam = ho.thesis_qdd(q, qd, u, p)
        _close(model.forward_dynamics(q, qd, u, p), qdd, what="qdd")
        _close(model.multipliers(q, qd, u, p), lam, what="lambda")
        P = ho.partitioned(q, qd, p)
        _close(model.projected_bias(q, qd, p), P["f"], atol=1e-9, what="f")
        _close(model.projected_input(q, p), P["H"], what="H")
        _close(model.reduced_mass(q, p), P["Mt"], what="Mt")
        _close(model.reduced_bias(q, qd, p), P["ft"], atol=1e-9, what="ft")
        _close(model.reduced_input(q, p), P["Ht"], what="Ht")
        _close(ho.q1dd_partitioned(q, qd, u, p), qdd[:3], what="eq. 3.15 vs KKT")
        B = np.linalg.solve(P["Mt"], P["Ht"])
        _close(model.control_gram(q, p), B @ B.T, what="B B^T")
        assert model.control_conditioning(q, p) == pytest.approx(np.linalg.cond(B @ B.T), rel=1e-8)
        _close(model.motor_voltage(q, qd, u, p), ho.motor_voltage(q, qd, u, p), what="V")
        big = 40 * u
        _close(model.limit_forces(q, qd, big, p), ho.limit_forces(q, qd, big, p)[0], what="limit_forces")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_pd_and_pid_laws(model, layout):
    """Match eqs. 3.25-3.26 / 6.10, and the closed loop gives q1dd = q1dd_r - Kp e - Kd ed."""
    rng = np.random.default_rng(3)
    for q, qd, _, p in _states(layout, 3, seed=11):
        r, e, ei, ed = (rng.normal(size=3) for _ in range(4))
        Kp, Ki, Kd = rng.uniform(1, 60, 3), rng.uniform(0.5, 5, 3), rng.uniform(1, 10, 3)
        u = model.pd_control(q, qd, r, e, ed, Kp, Kd, p)
        _close(u, ho.pd_force(q, qd, e, ed, r, np.diag(Kp), np.diag(Kd), p), what="PD")
        _close(model.forward_dynamics(q, qd, u, p)[:3], r - Kp * e - Kd * ed, what="PD closed loop")
        upid = model.pid_control(q, qd, r, e, ei, ed, Kp, Ki, Kd, p)
        _close(upid, ho.pid_force(q, qd, e, ei, ed, r, np.diag(Kp), np.diag(Ki), np.diag(Kd), p), what="PID")
        _close(model.forward_dynamics(q, qd, upid, p)[:3], r - Kp * e - Ki * ei - Kd * ed, what="PID loop")
        # minimum norm: u lies in the row space of B = Mt^-1 Ht
        B = np.linalg.solve(model.reduced_mass(q, p), model.reduced_input(q, p))
        _close(B.T @ np.linalg.lstsq(B.T, u, rcond=None)[0], u, what="u in range(B^T)")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_power_balance_on_manifold(model, layout):
    """dT/dt = (D u) . qd: analytically from M, G, qdd, and by differencing T along a trajectory."""
    for q, qd, u, p in _states(layout, 3, seed=5):
        qdd = model.forward_dynamics(q, qd, u, p)
        M, G, D = model.mass_matrix(q, p), model.kinetic_gradient(q, qd, p), model.input_matrix(q, p)
        power = (D @ u) @ qd
        assert G @ qd + qd @ M @ qdd == pytest.approx(power, rel=1e-9, abs=1e-9)

        def rhs(_t, s, u=u, p=p):
            return np.r_[s[6:], model.forward_dynamics(s[:6], s[6:], u, p)]

        h = 1e-3
        ends = [solve_ivp(rhs, (0, t), np.r_[q, qd], method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
                for t in (h, -h)]
        dT = (model.kinetic_energy(ends[0][:6], ends[0][6:], p) - model.kinetic_energy(ends[1][:6], ends[1][6:], p))
        assert dT / (2 * h) == pytest.approx(power, rel=1e-5, abs=1e-6)


def test_motor_model_eqs_2_40_to_2_43(model):
    """V = K_e gear v_w / r + R_c (F r / gear) / K_t with v_w = D^T qd (H3, H5)."""
    for q, qd, u, p in _states("asymmetric", 3, seed=9):
        v_w = model.input_matrix(q, p).T @ qd
        V = p["K_e"] * p["gear"] * v_w / p["r"] + p["R_c"] * (u * p["r"] / p["gear"]) / p["K_t"]
        _close(model.motor_voltage(q, qd, u, p), V, what="eq. 2.43")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_limit_forces_clips(model, layout):
    for q, qd, u, p in _states(layout, 3, seed=13):
        small = 0.3 * u  # tens of newtons at < 1 m/s: well inside +-24 V
        assert np.all(np.abs(model.motor_voltage(q, qd, small, p)) < p["V_max"])
        _close(model.limit_forces(q, qd, small, p), small, rtol=1e-13, what="unchanged within the limit")
        big = 50 * u
        V_cmd = model.motor_voltage(q, qd, big, p)
        lim = model.limit_forces(q, qd, big, p)
        V_lim = model.motor_voltage(q, qd, lim, p)
        clipped = np.abs(V_cmd) > p["V_max"]
        assert clipped.any() and np.all(np.abs(V_lim) <= p["V_max"] * (1 + 1e-12))
        _close(V_lim[clipped], np.sign(V_cmd[clipped]) * p["V_max"], what="clipped to +-V_max")
        _close(lim[~clipped], big[~clipped], rtol=1e-12, what="unclipped unchanged")
