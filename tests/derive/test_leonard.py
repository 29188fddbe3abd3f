"""Leonard: the three derivations against each other and against the thesis (eqs. 12-14, 21, 37-42, 69-72)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import sympy as sp

from derive.crosscheck import CrossCheckError, crosscheck
from derive.equations import sample_states, solve_numeric
from tests.oracles import leonard_thesis as th

RNG = np.random.default_rng(7)


def by_name(values: dict) -> dict:
    """Model symbol -> value dict to oracle-symbol substitutions (the oracle has its own symbols)."""
    return {th.SYMBOLS[s.name]: v for s, v in values.items() if s.name in th.SYMBOLS}


def test_all_method_pairs_agree_to_1e_10(leonard_derivation):
    res = leonard_derivation.residuals
    pairs = {(r.mode, r.pair, r.quantity) for r in res}
    for mode in ("torque", "motor"):
        for pair in ("kane~lagrange", "kane~newton_euler", "lagrange~newton_euler"):
            assert (mode, pair, "qdd") in pairs
        assert (mode, "lagrange~newton_euler", "lambda") in pairs
        assert (mode, "kane~lagrange", "reduced mass matrix S^T M S") in pairs
    assert max(r.residual for r in res) <= 1e-10


def _with(eqs, **sx):
    """A copy of ``eqs`` with some SX pieces replaced."""
    return type(eqs)(eqs.method, eqs.mode, eqs.n, eqs.m, eqs.inputs, {**eqs.sx, **sx})


def test_crosscheck_fails_loudly_on_a_wrong_method(leonard_derivation):
    d = leonard_derivation
    eqs = dict(d.equations)
    bad = eqs[("kane", "torque")]
    # a sign error in one entry of Kane's mass matrix, as a derivation bug would make
    wrong = ca.SX(bad.sx["matrix"])
    wrong[0, 1] = -wrong[0, 1] + 1
    eqs[("kane", "torque")] = _with(bad, matrix=wrong)
    with pytest.raises(CrossCheckError, match=r"leonard.*torque.*kane~lagrange.*qdd.*residual"):
        crosscheck(d.model, eqs, d.signals, samples=20)


def test_power_balance_catches_a_wrong_method_alone(leonard_derivation):
    """A bias error in one method breaks its own power balance dT/dt = P (T and P from the kinematics,
    not from the method's equations), while A qdd + Adot qd (the same appended rows in every
    method) still holds."""
    from derive.crosscheck import _constraint_functions, _constraint_residual, _power_function, _power_residual

    d = leonard_derivation
    md, sig = d.model, d.signals
    good = d.equations[("kane", "torque")]
    rhs = ca.SX(good.sx["rhs"])
    rhs[0] = rhs[0] + sig.qd[0]  # a stray velocity term in one row
    bad = _with(good, rhs=rhs)
    states = sample_states(md, np.random.default_rng(3), 20, sig)
    u = [np.random.default_rng(4).normal(scale=3, size=len(good.inputs)) for _ in states]
    f = _power_function("torque", {"lagrange": d.lagrange("torque")}, sig)
    ok, wrong = (solve_numeric(md, e, states, u, sig) for e in (good, bad))
    one = [1.0] * len(states)  # no allowance for conditioning
    assert _power_residual(md, f, states, u, ok, one) < 1e-12
    assert _power_residual(md, f, states, u, wrong, one) > 1e-3
    assert _constraint_residual(md, states, wrong, _constraint_functions(sig), one) < 1e-12


def test_accelerations_and_constraint_force_equal_eqs_12_13_14(leonard_derivation):
    """Each method's qdd and its multiplier (F_N of eq. 13 = C.29) equal the thesis' closed form."""
    d = leonard_derivation
    md = d.model
    states = sample_states(md, RNG, 20, d.signals)
    u = [RNG.normal(scale=3, size=2) for _ in states]
    qv, qdv = sp.symbols("q0:3"), sp.symbols("qd0:3")
    xdd, ydd, phidd, F_N = th.accelerations(qv, qdv, th.C_R, th.C_L)
    names = [p.name for p in md.parameters]
    f = sp.lambdify([qv, qdv, (th.C_R, th.C_L), [th.SYMBOLS[n] for n in names]], [xdd, ydd, phidd, F_N])
    for meth in ("newton_euler", "lagrange"):
        sols = solve_numeric(md, d.equations[(meth, "torque")], states, u, d.signals)
        for s, uu, z in zip(states, u, sols):
            args = [s["p"][sym] for sym in md.param_symbols]
            ref = np.array(f(s["q"], s["qd"], uu, args), dtype=float)
            np.testing.assert_allclose(z, ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())


def test_constraint_row_is_eq_21(leonard_derivation):
    d = leonard_derivation
    sig, names = d.signals, [p.name for p in d.model.parameters]
    A = ca.Function("A", [sig.q, sig.p], [d.lagrange("torque").sx["A"]])
    for s in sample_states(d.model, RNG, 20, sig):
        x, y, phi = s["q"]
        pv = [s["p"][k] for k in d.model.param_symbols]
        L_A = pv[names.index("L_A")]
        np.testing.assert_allclose(np.asarray(A(s["q"], pv)), [[np.cos(phi), -np.sin(phi), L_A]],
                                   rtol=1e-14, atol=1e-15)


def _subs_names(expr, values: dict):
    return expr.subs({s: values[s.name] for s in expr.free_symbols if s.name in values})


@pytest.mark.parametrize("mode", ["torque", "motor"])
def test_linearization_equals_thesis_closed_forms(leonard_derivation, mode):
    """F, G (SX functions of the parameters) equal eqs. 37-42 (torque) and 69-72 (motor) at random parameters."""
    d = leonard_derivation
    lin = d.linear[mode]
    f = ca.Function("lin", [d.signals.p], [lin.F, lin.G])
    F_th, G_th = th.linear_torque() if mode == "torque" else th.linear_motor()
    for _ in range(5):
        vals = {k: v * RNG.uniform(0.6, 1.4) for k, v in th.defaults().items()}
        vals["V"] *= RNG.choice([-1, 1])
        ours = f([vals[p.name] for p in d.model.parameters])
        for a, theirs in zip(ours, (F_th, G_th)):
            b = np.array(_subs_names(theirs, vals), dtype=float)
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-12, atol=1e-12)


def test_poles_of_fig_3_7(leonard):
    F, _ = leonard.linear_model()
    alpha = th.alpha().subs({th.SYMBOLS[k]: leonard.param(k) for k in ("m", "L_A", "L_B", "V", "L", "W")})
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(F).real), np.sort([float(alpha), 0, 0, 0, 0]), atol=1e-12)
    Fm, _ = leonard.linear_model_motor()
    vals = {th.SYMBOLS[k]: leonard.param(k) for k in leonard.param_names}
    expect = sorted([float(th.alpha_p().subs(vals)), float(th.gamma().subs(vals)), 0, 0, 0])
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(Fm).real), expect, atol=1e-12)
    assert float(alpha) < 0 and max(expect) == 0  # forward motion stable (thesis), printed k_E


def _state_derivative(model, X, u, motor: bool, p=None):
    """Nonlinear xdot for the linearization states [ydot, phidot, x, y, phi] through generated functions."""
    yd, phid, x, y, phi = X
    L_A = model.param_vector(p)[model.param_names.index("L_A")]
    xd = (yd * np.sin(phi) - L_A * phid) / np.cos(phi)  # eq. 21 solved for xdot
    q, qd = np.array([x, y, phi]), np.array([xd, yd, phid])
    f = model.forward_dynamics_motor if motor else model.forward_dynamics
    qdd = f(q, qd, u, p)
    return np.array([qdd[1], qdd[2], xd, yd, phid])


@pytest.mark.parametrize("motor", [False, True])
def test_linear_model_equals_finite_differences_of_generated_nonlinear_model(leonard, motor):
    V = leonard.param("V")
    F, G = leonard.linear_model_motor() if motor else leonard.linear_model()
    X0 = np.array([V, 0, 0, 0, 0])
    if motor:  # nominal voltage balancing back-EMF and friction (both motors equal)
        u0 = np.zeros(2)
        for _ in range(3):  # Newton on ydd(u0) = 0 along u_R = u_L
            r = _state_derivative(leonard, X0, u0, True)[0]
            u0 -= r / (2 * G[0, 0])
    else:
        u0 = np.zeros(2)
    h = 1e-6
    Jx = np.column_stack([(_state_derivative(leonard, X0 + h * e, u0, motor)
                           - _state_derivative(leonard, X0 - h * e, u0, motor)) / (2 * h) for e in np.eye(5)])
    Ju = np.column_stack([(_state_derivative(leonard, X0, u0 + h * e, motor)
                           - _state_derivative(leonard, X0, u0 - h * e, motor)) / (2 * h) for e in np.eye(2)])
    Jx[2, 0] = Jx[3, 0] = 0.0  # y-rate row: the nominal y-velocity V itself is not a deviation
    Jx[3, 0] = 1.0
    np.testing.assert_allclose(Jx, F, atol=1e-6)
    np.testing.assert_allclose(Ju, G, atol=1e-6)


@pytest.mark.parametrize("mode", ["torque", "motor"])
def test_nominal_input_holds_the_straight_line(mode):
    """The emitted nominal input keeps the straight line at V steady (zero accelerations),
    for the defaults and for other parameters, and is what the manifest names."""
    import runtime

    m = runtime.load("leonard")
    suffix = "" if mode == "torque" else "_motor"
    assert m.manifest["linearization"][mode]["nominal_input"] == "nominal_input" + suffix
    for over in ({}, {"V": 2.0, "m": 70.0, "k_E": 0.5}):
        p = m.param_vector(over)
        V = p[m.param_names.index("V")]
        u0 = getattr(m, "nominal_input" + suffix)(p)
        qdd = getattr(m, "forward_dynamics" + suffix)(np.zeros(3), [0.0, V, 0.0], u0, p)
        scale = np.abs(getattr(m, "forward_dynamics" + suffix)(np.zeros(3), [0.0, V, 0.0], u0 + 1.0, p)).max()
        assert np.abs(qdd).max() <= 1e-12 * max(scale, 1.0)
        if mode == "torque":
            assert np.all(u0 == 0)  # no friction in the torque model: coasting holds V
