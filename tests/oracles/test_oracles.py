"""Self-consistency of the thesis oracles against independent routes.

Each check would fail on a transcription typo: the closed forms are compared with the printed
equations, with Lagrange's equations rebuilt from the kinematics, with finite-difference
Jacobians of the nonlinear model, with Newton's second law, energy balance along integrated
trajectories, and with python-control's observability matrix.
"""

from __future__ import annotations

import control
import numpy as np
import pytest
import sympy as sp
from scipy.integrate import solve_ivp

from tests.oracles import align_symbols
from tests.oracles import homer_thesis as ho
from tests.oracles import leonard_thesis as lt

RNG_SEED = 20240611


def _trig_zero(expr: sp.Expr) -> bool:
    """Exact zero test for rational expressions in sin/cos (faster than sp.simplify).

    Expands sums of angles, takes the numerator, rewrites cos^k as powers of 1 - sin^2 and
    expands: the result is 0 iff the expression vanishes identically.
    """
    num = sp.expand(sp.numer(sp.together(sp.expand_trig(sp.expand(expr)))))

    def is_cos_pow(t):
        return t.is_Pow and isinstance(t.base, sp.cos) and t.exp.is_Integer and t.exp >= 2

    def reduce(t):
        a = t.base.args[0]
        return (1 - sp.sin(a) ** 2) ** (t.exp // 2) * sp.cos(a) ** (t.exp % 2)

    return sp.expand(num.replace(is_cos_pow, reduce)) == 0


# =============================================================================================
# Leonard
# =============================================================================================
def _leonard_values(**over: float) -> dict[sp.Symbol, float]:
    """Table 3.4 (+ overrides) keyed by oracle symbols."""
    vals = lt.defaults()
    vals.update(over)
    return {lt.SYMBOLS[k]: v for k, v in vals.items()}


LEONARD_CASES = [
    pytest.param({}, id="forward"),
    pytest.param({"V": -1.3542}, id="backward"),
    pytest.param({"L_A": -0.3, "L_B": -0.1, "L_S": 0.25}, id="C-forward-of-B"),
    pytest.param({"k_E": lt.K_E_SI}, id="kE-SI"),
]


def test_accelerations_satisfy_printed_equations():
    """The closed-form solution makes eqs. 12, 13, 14 and 23 vanish identically."""
    s = lt.SYMBOLS
    q, qd = (s["x"], s["y"], s["phi"]), (s["xd"], s["yd"], s["phid"])
    xdd, ydd, phidd, F_N = lt.accelerations(q, qd, s["C_R"], s["C_L"])
    ph, w = s["phi"], s["phid"]
    m, L_A, L_B, W, R = s["m"], s["L_A"], s["L_B"], s["W"], s["R"]
    F_R, F_L = s["C_R"] / R, s["C_L"] / R
    c, sn = sp.cos(ph), sp.sin(ph)
    eq12 = m * (xdd * sn + ydd * c - w**2 * L_B) - (F_R + F_L)
    eq13 = m * (xdd * c - ydd * sn + phidd * L_B) - F_N
    eq14 = (phidd * (lt.Jzz() - m * L_B * (L_A - L_B))
            - m * (L_A - L_B) * (xdd * c - ydd * sn) + W / 2 * (F_R - F_L))
    eq23 = xdd * c - ydd * sn - s["xd"] * w * sn - s["yd"] * w * c + L_A * phidd
    for name, res in (("12", eq12), ("13", eq13), ("14", eq14), ("23", eq23)):
        assert _trig_zero(res), f"eq. {name} residual {res}"


def _leonard_lagrange():
    """KKT pieces of Lagrange's equations built from the kinematics (Appendix C route).

    T from the velocity of B* = C + L_B s2 and the yaw rate; generalized forces from the
    virtual power of F_R s2 at A + (W/2) s1 and F_L s2 at A - (W/2) s1; the constraint is
    v_A . s1 = 0 whose coefficients are a = [cos phi, -sin phi, L_A] (eq. 21).
    """
    s = lt.SYMBOLS
    qv = sp.Matrix([s["x"], s["y"], s["phi"]])
    qdv = sp.Matrix([s["xd"], s["yd"], s["phid"]])
    ph = s["phi"]
    s1 = sp.Matrix([sp.cos(ph), -sp.sin(ph)])
    s2 = sp.Matrix([sp.sin(ph), sp.cos(ph)])
    C = sp.Matrix([s["x"], s["y"]])
    vel = lambda P: P.jacobian(qv) * qdv  # noqa: E731
    vB = vel(C + s["L_B"] * s2)
    T = s["m"] * (vB.T * vB)[0, 0] / 2 + lt.Jzz() * s["phid"] ** 2 / 2
    A_pt = C + s["L_A"] * s2
    F_R, F_L = s["C_R"] / s["R"], s["C_L"] / s["R"]
    power = (F_R * (s2.T * vel(A_pt + s["W"] / 2 * s1))[0, 0]
             + F_L * (s2.T * vel(A_pt - s["W"] / 2 * s1))[0, 0])
    Q = sp.Matrix([sp.diff(power, v) for v in qdv])
    a = sp.Matrix([[sp.diff((s1.T * vel(A_pt))[0, 0], v) for v in qdv]])
    Mq = sp.hessian(T, qdv)
    pT = sp.Matrix([sp.diff(T, v) for v in qdv])
    h = pT.jacobian(qv) * qdv - sp.Matrix([sp.diff(T, c) for c in qv])
    adot_qd = (a.jacobian(qv) * qdv).T * qdv
    return a, Mq, h, Q, adot_qd


def test_constraint_coefficients_match_appendix_c():
    """v_A . s1 from the kinematics gives a = [cos phi, -sin phi, L_A] (eq. 21, App. C)."""
    a, *_ = _leonard_lagrange()
    s = lt.SYMBOLS
    expected = sp.Matrix([[sp.cos(s["phi"]), -sp.sin(s["phi"]), s["L_A"]]])
    assert sp.simplify(a - expected) == sp.zeros(1, 3)


def test_multiplier_equals_constraint_force_and_accelerations_match():
    """Lagrange with a multiplier (C.4) gives the same qdd and lambda = F_N (eq. 13, C.29)."""
    s = lt.SYMBOLS
    a, Mq, h, Q, adq = _leonard_lagrange()
    args = [s[k] for k in ("x", "y", "phi", "xd", "yd", "phid", "C_R", "C_L",
                           "m", "L", "W", "R", "L_A", "L_B")]
    kkt = sp.lambdify(args, [Mq, h, Q, a, adq], modules="numpy")
    oracle = sp.lambdify(args, list(lt.accelerations(
        (s["x"], s["y"], s["phi"]), (s["xd"], s["yd"], s["phid"]), s["C_R"], s["C_L"])))
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(20):
        ph, ydv, w = rng.uniform(-1.2, 1.2), rng.uniform(-2, 2), rng.uniform(-1, 1)
        par = [rng.uniform(50, 120), rng.uniform(0.5, 1), rng.uniform(0.4, 0.8),
               rng.uniform(0.1, 0.2), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)]
        L_A = par[4]
        xdv = (ydv * np.sin(ph) - L_A * w) / np.cos(ph)   # eq. 21
        st = [rng.uniform(-3, 3), rng.uniform(-3, 3), ph, xdv, ydv, w, *rng.uniform(-20, 20, 2)]
        M_, h_, Q_, a_, adq_ = (np.asarray(v, float) for v in kkt(*st, *par))
        K = np.block([[M_, -a_.T], [a_, np.zeros((1, 1))]])
        rhs = np.concatenate([Q_.ravel() - h_.ravel(), -adq_.ravel()])
        sol = np.linalg.solve(K, rhs)
        np.testing.assert_allclose(oracle(*st, *par), sol, rtol=1e-9, atol=1e-9)


def _torque_state_fn(vals: dict[sp.Symbol, float]):
    """Nonlinear f(state, input) for states [ydot, phidot, x, y, phi] (xd from eq. 21)."""
    s = lt.SYMBOLS
    ydv, w, xv, yv, ph = s["yd"], s["phid"], s["x"], s["y"], s["phi"]
    xdv = (ydv * sp.sin(ph) - s["L_A"] * w) / sp.cos(ph)
    xdd, ydd, phidd, _ = lt.accelerations((xv, yv, ph), (xdv, ydv, w), s["C_R"], s["C_L"])
    rhs = sp.Matrix([ydd, phidd, xdv, ydv, w]).xreplace(vals)
    f = sp.lambdify([[ydv, w, xv, yv, ph], [s["C_R"], s["C_L"]]], rhs, modules="numpy")
    return lambda z, uu: np.asarray(f(z, uu), float).ravel()


def _fd_jacobians(f, z0, u0, h=1e-6):
    """Central-difference Jacobians of f wrt its state and input."""
    def jac(fun, p0):
        cols = []
        for k in range(p0.size):
            e = np.zeros_like(p0)
            e[k] = h
            cols.append((fun(p0 + e) - fun(p0 - e)) / (2 * h))
        return np.column_stack(cols)
    return jac(lambda z: f(z, u0), z0), jac(lambda uu: f(z0, uu), u0)


@pytest.mark.parametrize("over", LEONARD_CASES)
def test_linear_torque_is_jacobian_of_nonlinear_model(over):
    """F, G of eqs. 39-42 equal the Jacobian of eqs. 12-14 + 21 on the straight line along y."""
    vals = _leonard_values(**over)
    f = _torque_state_fn(vals)
    z0 = np.array([vals[lt.SYMBOLS["V"]], 0, 0, 0, 0])
    u0 = np.zeros(2)
    assert np.allclose(f(z0, u0), [0, 0, 0, z0[0], 0])      # the nominal is a trajectory
    Fn, Gn = _fd_jacobians(f, z0, u0)
    F, G = (lt.numeric(M, {k.name: v for k, v in vals.items()}) for M in lt.linear_torque())
    np.testing.assert_allclose(F, Fn, atol=1e-7)
    np.testing.assert_allclose(G, Gn, rtol=1e-7, atol=1e-10)


def _motor_state_fn(p: dict[str, float]):
    """Nonlinear model with DC motors, solved numerically from the printed equations.

    Unknowns [xdd, ydd, phidd, F_N, C_R, C_L]; eqs. 12, 13, 14, 23 plus, for each wheel,
    C = N (k_T i - J omegad_M - f_V omega_M), i = (u - k_E omega_M)/R_a, omega_M = N omega
    (eqs. 55, 58-59), wheel rates from eqs. 22 and 28.
    """
    m, L_A, L_B, W, R, N = (p[k] for k in ("m", "L_A", "L_B", "W", "R", "N"))
    Jzz = m * (p["L"] ** 2 + W**2) / 12
    Jm, fV, kT, kE, Ra = p["J"], p["f_V"], p["k_T"], p["k_E"], p["R_a"]

    def f(z, volts):
        ydv, w, _, _, ph = z
        sn, c = np.sin(ph), np.cos(ph)
        xdv = (ydv * sn - L_A * w) / c
        v_f = xdv * sn + ydv * c
        omega = {"R": (v_f - W / 2 * w) / R, "L": (v_f + W / 2 * w) / R}
        # d/dt v_f = xdd s + ydd c + phid (xd c - yd s); omega-dot rows in z.
        vdot = np.array([sn, c, 0, 0, 0, 0])
        vdot0 = w * (xdv * c - ydv * sn)
        K = np.zeros((6, 6))
        b = np.zeros(6)
        K[0] = [m * sn, m * c, 0, 0, -1 / R, -1 / R]
        b[0] = m * w**2 * L_B
        K[1] = [m * c, -m * sn, m * L_B, -1, 0, 0]
        K[2] = [-m * (L_A - L_B) * c, m * (L_A - L_B) * sn,
                Jzz - m * L_B * (L_A - L_B), 0, W / (2 * R), -W / (2 * R)]
        K[3] = [c, -sn, L_A, 0, 0, 0]
        b[3] = w * v_f
        for row, side, sgn, uu, col in ((4, "R", -1, volts[0], 4), (5, "L", 1, volts[1], 5)):
            wdot = (vdot + sgn * W / 2 * np.array([0, 0, 1, 0, 0, 0])) / R
            K[row] = N**2 * Jm * wdot
            K[row, col] += 1
            om = N * omega[side]
            b[row] = N * (kT * (uu - kE * om) / Ra - fV * om) - N**2 * Jm * vdot0 / R
        xdd, ydd, phidd, *_ = np.linalg.solve(K, b)
        return np.array([ydd, phidd, xdv, ydv, w])

    omega0 = p["V"] / R                                   # C = 0 on the nominal
    u_nom = N * omega0 * (kE + Ra * fV / kT)
    return f, u_nom


@pytest.mark.parametrize("over", LEONARD_CASES)
def test_linear_motor_is_jacobian_of_motor_physics(over):
    """gamma, zeta, alpha', beta' (eqs. 69-71) from the motor + vehicle physics."""
    p = lt.defaults()
    p.update(over)
    f, u_nom = _motor_state_fn(p)
    z0 = np.array([p["V"], 0, 0, 0, 0])
    u0 = np.full(2, u_nom)
    np.testing.assert_allclose(f(z0, u0), [0, 0, 0, p["V"], 0], atol=1e-12)
    Fn, Gn = _fd_jacobians(f, z0, u0)
    F, G = (lt.numeric(M, p) for M in lt.linear_motor())
    np.testing.assert_allclose(F, Fn, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(G, Gn, rtol=1e-7, atol=1e-10)
    # the nominal voltages cancel gamma V in eq. 69
    assert lt.numeric(2 * lt.zeta() * u_nom + lt.gamma() * lt.V, p) == pytest.approx(0, abs=1e-9)


def test_motor_coefficients_from_eqs_67_68():
    """Substituting eqs. 67-68 into eqs. 39-40 and solving gives eqs. 69-71 exactly."""
    s = lt.SYMBOLS
    ydd, phidd, ydv, w = sp.symbols("ydd phidd ydv w")
    N, kT, Ra, J, R, W, fV = (s[k] for k in ("N", "k_T", "R_a", "J", "R", "W", "f_V"))
    common = N * kT * lt.chi() + N**2 * fV / R
    CR = (N * kT / Ra * s["u_R"] - N**2 * J / R * (ydd - W / 2 * phidd)
          - common * (s["V"] + ydv - W / 2 * w))
    CL = (N * kT / Ra * s["u_L"] - N**2 * J / R * (ydd + W / 2 * phidd)
          - common * (s["V"] + ydv + W / 2 * w))
    sol = sp.solve([ydd - (CR + CL) / (s["m"] * R),
                    phidd - (lt.alpha() * w - lt.beta() / R * CR + lt.beta() / R * CL)],
                   [ydd, phidd], dict=True)[0]
    exp_y = lt.zeta() * (s["u_R"] + s["u_L"]) + lt.gamma() * (s["V"] + ydv)
    exp_p = lt.beta_p() * (s["u_L"] - s["u_R"]) + lt.alpha_p() * w
    assert sp.simplify(sol[ydd] - exp_y) == 0
    assert sp.simplify(sol[phidd] - exp_p) == 0


def test_poles_match_fig_3_7():
    """Characteristic polynomials: s^4 (s - alpha) and s^3 (s - alpha')(s - gamma)."""
    s_ = sp.Symbol("s")
    F_t, _ = lt.linear_torque()
    F_m, _ = lt.linear_motor()
    cp_t = F_t.charpoly(s_).as_expr()
    cp_m = F_m.charpoly(s_).as_expr()
    assert sp.cancel(cp_t - s_**4 * (s_ - lt.alpha())) == 0
    assert sp.cancel(cp_m - s_**3 * (s_ - lt.alpha_p()) * (s_ - lt.gamma())) == 0
    for kE in (1.344, lt.K_E_SI):
        p = {"k_E": kE}
        ev_t = np.sort_complex(np.linalg.eigvals(lt.numeric(F_t, p)))
        ev_m = np.sort_complex(np.linalg.eigvals(lt.numeric(F_m, p)))
        np.testing.assert_allclose(ev_t, np.sort_complex([lt.numeric(lt.alpha(), p), 0, 0, 0, 0]),
                                   atol=1e-9)
        want = [lt.numeric(lt.alpha_p(), p), lt.numeric(lt.gamma(), p), 0, 0, 0]
        np.testing.assert_allclose(ev_m, np.sort_complex(want), atol=1e-9)
    assert lt.numeric(lt.alpha()) < 0 and lt.numeric(lt.gamma()) < 0
    # erratum L1: with the SI k_E, backward motion has alpha' > 0
    assert lt.numeric(lt.alpha_p(), {"k_E": lt.K_E_SI, "V": -1.3542}) > 0
    assert lt.numeric(lt.alpha_p(), {"V": -1.3542}) < 0


def test_output_matrix_is_jacobian_of_sensor_equations():
    """H rows equal the Jacobians of eqs. 29-32 (and N times the wheel rates, eq. 61)."""
    s = lt.SYMBOLS
    ydv, w, xv, yv, ph = s["yd"], s["phid"], s["x"], s["y"], s["phi"]
    z = sp.Matrix([ydv, w, xv, yv, ph])
    xdv = (ydv * sp.sin(ph) - s["L_A"] * w) / sp.cos(ph)
    v_f = xdv * sp.sin(ph) + ydv * sp.cos(ph)
    om_L = (v_f + w * s["W"] / 2) / s["R"]           # eq. 29
    om_R = (v_f - w * s["W"] / 2) / s["R"]           # eq. 30
    x_s = xv + s["L_S"] * sp.sin(ph)                 # eq. 31
    y_s = yv + s["L_S"] * sp.cos(ph)                 # eq. 32
    nominal = {ydv: s["V"], w: 0, xv: 0, yv: 0, ph: 0}
    for motor in (False, True):
        k = s["N"] if motor else 1
        for enc in (False, True):
            rows = ([k * om_L, k * om_R] if enc else []) + [x_s, y_s]
            Hj = sp.Matrix(rows).jacobian(z).subs(nominal)
            H = lt.output_matrix(encoders=enc, motor=motor)
            assert sp.simplify(H - Hj) == sp.zeros(*H.shape)
            assert H.shape[0] == len(lt.output_names(enc))
    assert lt.output_names(True) == ("omega_L", "omega_R", "x_s", "y_s")


def test_unobservable_antenna_eq_92():
    """L_S = L_A - V/alpha = 0.8297 m at Table 3.4, and GPS-only observability drops there."""
    assert lt.numeric(lt.unobservable_antenna()) == pytest.approx(0.8297, abs=5e-5)
    assert lt.numeric(lt.unobservable_antenna(motor=True)) == pytest.approx(0.2983, abs=5e-4)

    def smallest_sv(F, LS):
        H = lt.numeric(lt.output_matrix(), {"L_S": LS})
        sv = np.linalg.svd(control.obsv(F, H), compute_uv=False)
        return sv[-1] / sv[0]

    for motor in (False, True):
        F = lt.numeric((lt.linear_motor() if motor else lt.linear_torque())[0])
        LS_bad = lt.numeric(lt.unobservable_antenna(motor=motor))
        assert smallest_sv(F, LS_bad) < 1e-12
        assert smallest_sv(F, 0.4064) > 1e-6


def test_gamma_d_structure_and_values():
    """Eq. 87 rows follow eqs. 77-86; the physical x-row is +V Ts times the phi-row (L3)."""
    Ts = sp.Symbol("T_s", positive=True)
    Gp = lt.gamma_d(Ts)
    Gf = lt.gamma_d(Ts, variant="physical")
    V = lt.SYMBOLS["V"]
    assert sp.simplify(Gf[2, :] - V * Ts * Gf[4, :]) == sp.zeros(1, 2)     # eqs. 81, 84
    assert sp.simplify(Gp[2, :] + Gf[2, :]) == sp.zeros(1, 2)             # printed sign
    keep = [0, 1, 3, 4]
    assert sp.simplify(Gp.extract(keep, [0, 1]) - Gf.extract(keep, [0, 1])) == sp.zeros(4, 2)
    assert sp.simplify(Gp[3, 0] - Ts / 2 * Gp[0, 0]) == 0                 # eqs. 77, 79
    assert sp.simplify(Gp[4, 0] - Ts / 2 * Gp[1, 0]) == 0                 # eqs. 78, 80
    assert sp.simplify(Gp[0, 1] - Gp[3, 1] / Ts) == 0                     # eqs. 82, 85
    assert sp.simplify(Gp[1, 1] - Gp[4, 1] / Ts) == 0                     # eqs. 83, 86
    G5 = lt.numeric(lt.gamma_d(0.5))
    p = lt.defaults()
    beta = p["W"] / (2 * lt.numeric(lt.J_A()))
    c45 = np.cos(np.pi / 4)
    np.testing.assert_allclose(G5[:, 0], [-0.5 * 9.81 * c45, 0.5 * beta * p["m"] * 9.81 * c45,
                                          -p["V"] * 0.125 / 2 * beta * p["m"] * 9.81 * c45,
                                          -0.125 * 9.81 * c45, 0.125 * beta * p["m"] * 9.81 * c45])
    RW = p["R"] / p["W"]
    np.testing.assert_allclose(G5[:, 1], [-p["R"], 2 * RW, -p["V"] * 0.5 * RW, -p["R"] / 2, RW])
    offdiag = lt.point_transfer_matrix() - sp.eye(5)
    assert offdiag[2, 4] == -lt.SYMBOLS["L_A"] and len(offdiag.atoms(sp.Symbol)) == 1


def test_defaults_and_errors():
    """Table 3.4 values, the SI k_E of erratum L1, and clear errors on bad input."""
    p = lt.defaults()
    assert p["k_E"] == 1.344 and p["N"] == 3.2727 and p["V"] == 1.3542
    si = lt.defaults("si")["k_E"]
    assert si == pytest.approx(0.2139, abs=1e-4) and si == pytest.approx(p["k_T"], rel=0.01)
    assert si * 2 * np.pi == pytest.approx(1.344, rel=1e-9)     # 1.344 is per rev/s
    with pytest.raises(ValueError, match="q must have 3"):
        lt.accelerations([0, 0], [0, 0, 0], 0, 0)
    with pytest.raises(ValueError, match="variant"):
        lt.gamma_d(0.5, variant="other")
    with pytest.raises(ValueError, match="unknown"):
        lt.numeric(lt.alpha(), {"mass": 1.0})
    with pytest.raises(ValueError, match="no value"):
        lt.numeric(lt.alpha() * sp.Symbol("zz"))
    # align_symbols maps foreign symbols of the same name onto the oracle's
    foreign = sp.Symbol("m") * sp.Symbol("V")
    assert align_symbols(foreign, lt.SYMBOLS) == lt.SYMBOLS["m"] * lt.SYMBOLS["V"]


# =============================================================================================
# HOMER
# =============================================================================================
LAYOUTS = [pytest.param(ho.defaults(), id="symmetric"), pytest.param(ho.asymmetric(), id="asym")]


def _random_states(params, n, seed=RNG_SEED):
    """n random (q, qd, u) with qd on the constraint manifold."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        qv = np.concatenate([rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi, 4)])
        qdv = ho.manifold_velocity(qv, rng.uniform(-0.3, 0.3, 3) * [1, 1, 2], params)
        out.append((qv, qdv, rng.uniform(-60, 60, 6)))
    return out


def _c_frames(i):
    a = ho.psi + (ho.th1, ho.th2, ho.th3)[i]
    return sp.Matrix([sp.cos(a), sp.sin(a)]), sp.Matrix([-sp.sin(a), sp.cos(a)])


def _vel(P):
    return P.jacobian(ho.q) * ho.qd


def test_hessian_of_kinetic_energy_is_mass_matrix():
    """T written from the pivot kinematics (eqs. 2.24-2.28) has Hessian M (eqs. 2.30-2.33)."""
    T = ho.kinetic_energy()
    diff = sp.hessian(T, ho.qd) - ho.mass_matrix()
    for e in diff:
        assert _trig_zero(e), e
    assert _trig_zero(T - (ho.qd.T * ho.mass_matrix() * ho.qd)[0, 0] / 2)


def test_constraint_and_input_matrix_from_kinematics():
    """A (eq. 2.10) is v_star . c2; D (eq. 2.20) is the power of F c1 at the wheel centres."""
    A, D = ho.constraint_matrix(), ho.input_matrix()
    power = 0
    for i, P in enumerate(ho.pivot_positions()):
        c1, c2 = _c_frames(i)
        star = P - ho.rho * c1
        assert _trig_zero((c2.T * _vel(star))[0, 0] - (A[i, :] * ho.qd)[0, 0])
        v_R, v_L = _vel(star - ho.d * c2), _vel(star + ho.d * c2)
        power += ho.u[i] * (c1.T * v_R)[0, 0] + ho.u[3 + i] * (c1.T * v_L)[0, 0]
    assert _trig_zero(power - (ho.qd.T * D * ho.u)[0, 0])


@pytest.mark.parametrize("params", LAYOUTS)
def test_qdd_satisfies_differentiated_constraint(params):
    """A qdd + Adot qd = 0 (eq. 2.38 corrected) with qdd from eq. 2.39."""
    for qv, qdv, uv in _random_states(params, 10):
        qdd, _ = ho.thesis_qdd(qv, qdv, uv, params)
        A, _, _, _, _, Adq = ho.evaluate_pieces(qv, qdv, params)
        assert np.abs(A @ qdv).max() < 1e-12
        np.testing.assert_allclose(A @ qdd + Adq, 0, atol=1e-10)


@pytest.mark.parametrize("params", LAYOUTS)
def test_newton_second_law_for_the_whole_base(params):
    """m1 a_O + m2 sum a_Pi = sum (F_Ri + F_Li) c1_i + lambda_i c2_i (lambda in N along c2)."""
    qdds = sp.symbols("qdd0:6")
    qddv = sp.Matrix(qdds)
    acc = lambda P: P.jacobian(ho.q) * qddv + _vel(P).jacobian(ho.q) * ho.qd  # noqa: E731
    momentum_rate = ho.m1 * sp.Matrix([qdds[0], qdds[1]])
    force = sp.zeros(2, 1)
    lam = sp.symbols("lam0:3")
    for i, P in enumerate(ho.pivot_positions()):
        c1, c2 = _c_frames(i)
        momentum_rate += ho.m2 * acc(P)
        force += (ho.u[i] + ho.u[3 + i]) * c1 + lam[i] * c2
    params_sym = [ho.SYMBOLS[k] for k in ho.PARAM_NAMES]
    fn = sp.lambdify([list(ho.q), list(ho.qd), list(ho.u), list(qdds), list(lam), params_sym],
                     momentum_rate - force, modules="numpy")
    pv = [params[k] for k in ho.PARAM_NAMES]
    for qv, qdv, uv in _random_states(params, 10):
        qdd, lam_v = ho.thesis_qdd(qv, qdv, uv, params)
        res = np.asarray(fn(qv, qdv, uv, qdd, lam_v, pv), float).ravel()
        assert np.abs(res).max() < 1e-9 * (1 + np.abs(uv).sum() + np.abs(lam_v).sum())
        assert np.abs(lam_v).max() > 1.0          # the lateral forces are not trivially zero


@pytest.mark.parametrize("params", LAYOUTS)
def test_power_balance_along_trajectory(params):
    """T(t1) - T(t0) = int (D u) . qd dt along a solve_ivp trajectory; A qd stays 0."""
    Tf = sp.lambdify([list(ho.q), list(ho.qd), [ho.SYMBOLS[k] for k in ho.PARAM_NAMES]],
                     ho.kinetic_energy(), modules="numpy")
    pv = [params[k] for k in ho.PARAM_NAMES]
    for qv, qdv, uv in _random_states(params, 2, seed=7):
        def rhs(_t, z, uv=uv):
            qdd, _ = ho.thesis_qdd(z[:6], z[6:12], uv, params)
            _, _, D, *_ = ho.evaluate_pieces(z[:6], z[6:12], params)
            return np.concatenate([z[6:12], qdd, [(D @ uv) @ z[6:12]]])
        sol = solve_ivp(rhs, (0, 0.4), np.concatenate([qv, qdv, [0]]), rtol=1e-11, atol=1e-12)
        zf = sol.y[:, -1]
        dT = Tf(zf[:6], zf[6:12], pv) - Tf(qv, qdv, pv)
        assert abs(zf[12]) > 1e-2                   # the forces did work
        assert dT == pytest.approx(zf[12], rel=1e-7, abs=1e-9)
        A, *_ = ho.evaluate_pieces(zf[:6], zf[6:12], params)
        assert np.abs(A @ zf[6:12]).max() < 1e-8


@pytest.mark.parametrize("params", LAYOUTS)
def test_partitioned_dynamics(params):
    """M qdd + f = H u (eq. 3.8) and q1dd = Mt^-1 (Ht u - ft) (eq. 3.15) equals qdd[:3]."""
    for qv, qdv, uv in _random_states(params, 10):
        qdd, _ = ho.thesis_qdd(qv, qdv, uv, params)
        P = ho.partitioned(qv, qdv, params)
        np.testing.assert_allclose(P["M"] @ qdd + P["f"], P["H"] @ uv, atol=1e-9)
        np.testing.assert_allclose(ho.q1dd_partitioned(qv, qdv, uv, params), qdd[:3],
                                   rtol=1e-9, atol=1e-12)
        assert np.linalg.matrix_rank(P["Ht"]) == 3


@pytest.mark.parametrize("params", LAYOUTS)
def test_pd_and_pid_closed_loops(params):
    """With the law's u, qdd (eq. 2.39) gives e_dd = -K1 e - K2 e_d (PD) / 6.8 (PID)."""
    rng = np.random.default_rng(3)
    K1, K2 = 10.0, np.diag([10.0, 8.0, 4.5])
    KP, KI, KD = np.diag([53, 53, 66.0]), np.diag([3.5, 3.5, 4.4]), np.diag([4, 4, 5.0])
    for qv, qdv, _ in _random_states(params, 8):
        e, ed, ei, q1dd_r = (rng.uniform(-0.1, 0.1, 3) for _ in range(4))
        for ref in (np.zeros(3), q1dd_r):
            u_pd = ho.pd_force(qv, qdv, e, ed, ref, K1, K2, params)
            qdd, _ = ho.thesis_qdd(qv, qdv, u_pd, params)
            np.testing.assert_allclose(qdd[:3] - ref, -K1 * e - K2 @ ed, rtol=1e-8, atol=1e-10)
            u_pid = ho.pid_force(qv, qdv, e, ei, ed, ref, KP, KI, KD, params)
            qdd, _ = ho.thesis_qdd(qv, qdv, u_pid, params)
            np.testing.assert_allclose(qdd[:3] - ref, -KP @ e - KI @ ei - KD @ ed,
                                       rtol=1e-8, atol=1e-10)
        # minimum norm: any null-space addition of B increases |u|
        P = ho.partitioned(qv, qdv, params)
        B = np.linalg.solve(P["Mt"], P["Ht"])
        null = np.linalg.svd(B)[2][3:]
        assert np.abs(null @ u_pd).max() < 1e-9 * np.abs(u_pd).max()


@pytest.mark.parametrize("params", LAYOUTS)
def test_motor_model_and_limiter(params):
    """v_w = D^T qd are the wheel-centre speeds along c1; V(F) inverts; clipping at V_max."""
    fn = []
    for i, P in enumerate(ho.pivot_positions()):
        c1, c2 = _c_frames(i)
        star = P - ho.rho * c1
        fn.append((c1.T * _vel(star - ho.d * c2))[0, 0])
    for i, P in enumerate(ho.pivot_positions()):
        c1, c2 = _c_frames(i)
        fn.append((c1.T * _vel(P - ho.rho * c1 + ho.d * c2))[0, 0])
    speeds = sp.lambdify([list(ho.q), list(ho.qd), [ho.SYMBOLS[k] for k in ho.PARAM_NAMES]],
                         fn, modules="numpy")
    pv = [params[k] for k in ho.PARAM_NAMES]
    for qv, qdv, uv in _random_states(params, 5):
        vw = ho.wheel_speeds(qv, qdv, params)
        np.testing.assert_allclose(vw, speeds(qv, qdv, pv), atol=1e-12)
        volts = ho.motor_voltage(qv, qdv, uv, params)
        # eq. 2.43 by hand for wheel 0 (omega_m = 7 v / r, tau_m = F r / 7)
        om, tau = 7 * vw[0] / 0.0762, uv[0] * 0.0762 / 7
        assert volts[0] == pytest.approx(0.08671 * om + 0.74 * tau / 0.08672, rel=1e-12)
        np.testing.assert_allclose(ho.motor_force(qv, qdv, volts, params), uv, rtol=1e-10)
        F_act, V_cl = ho.limit_forces(qv, qdv, uv, params)
        assert np.all(np.abs(volts) < 24)               # moderate forces: untouched
        np.testing.assert_allclose(F_act, uv, rtol=1e-10)
        big = 40 * uv
        F_act, V_cl = ho.limit_forces(qv, qdv, big, params)
        v_big = ho.motor_voltage(qv, qdv, big, params)
        assert np.abs(V_cl).max() == pytest.approx(24.0)
        np.testing.assert_allclose(V_cl, np.clip(v_big, -24, 24))
        np.testing.assert_allclose(ho.motor_voltage(qv, qdv, F_act, params), V_cl, atol=1e-9)
        assert np.all(np.abs(F_act) <= np.abs(big) + 1e-9)


def test_homer_defaults_and_errors():
    """Parameter table values, the symmetric layout's vanishing alpha, beta, and bad input."""
    p = ho.defaults()
    assert p["m1"] + 3 * p["m2"] == pytest.approx(500 * 0.45359237)
    assert p["I"] == pytest.approx(p["m1"] * 0.6**2 / 2)
    assert p["J"] == pytest.approx(p["m2"] * (0.25**2 + 0.30**2) / 12)
    M = ho.mass_matrix()
    sym = {ho.SYMBOLS[k]: v for k, v in p.items()}
    assert abs(float(M[0, 2].subs(sym).subs(ho.psi, 0.7))) < 1e-12
    asym = {ho.SYMBOLS[k]: v for k, v in ho.asymmetric().items()}
    assert abs(float(M[0, 2].subs(asym).subs(ho.psi, 0.7))) > 0.1
    qv, qdv, uv = _random_states(p, 1)[0]
    with pytest.raises(ValueError, match="q must have 6"):
        ho.thesis_qdd(qv[:5], qdv, uv)
    with pytest.raises(ValueError, match="NaN"):
        ho.thesis_qdd(qv, qdv, np.full(6, np.nan))
    with pytest.raises(ValueError, match="unknown"):
        ho.thesis_qdd(qv, qdv, uv, {"mass": 1.0})
    with pytest.raises(ValueError, match="gain"):
        ho.pd_force(qv, qdv, np.zeros(3), np.zeros(3), np.zeros(3), np.eye(2), 1.0)
