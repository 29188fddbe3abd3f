"""Trim against closed forms: quadrotor hover, the Whipple bicycle's straight run, HOMER at rest and cruising.

Closed forms (independent of the solver): a hovering quadrotor's four thrusts are ``m g / 4``
each; the upright bicycle running straight at speed ``v`` has pitch ``theta = lambda`` (its steer
axis tilt), forward speed ``x_d = v``, front wheel rate ``-v / r_F`` and no torque; HOMER rolling
at constant velocity has every caster aligned with the velocity and, with no dissipation in the
model, zero wheel forces (any combination that sums to no net force holds it, so the forces are
undetermined unless the minimum-norm solution is asked for).
"""

from __future__ import annotations

import numpy as np
import pytest

import runtime
from runtime.trim import TrimError, trim

COORDS = ["x", "y", "z", "psi", "theta", "phi"]
REST = {**{c: 0.0 for c in COORDS}, **{c + "_d": 0.0 for c in COORDS}}


def test_hover_thrust_is_mg_over_four(quadrotor):
    m, g = quadrotor.param("m"), quadrotor.param("g")
    res = trim(quadrotor, REST, guess={"T1": 1.0})
    np.testing.assert_allclose(res.u, np.full(4, m * g / 4), rtol=1e-12)
    assert res.rank == 4 and res.undetermined == [] and res.residual_max < 1e-12
    heavy = trim(quadrotor, REST, p={"m": 2.0})
    np.testing.assert_allclose(heavy.u, np.full(4, 2.0 * g / 4), rtol=1e-12)


def test_hover_height_from_a_target_output(quadrotor):
    fixed = {k: v for k, v in REST.items() if k != "z"}
    res = trim(quadrotor, fixed, outputs={"position": [None, None, 1.5]})
    assert res.values["z"] == pytest.approx(1.5, abs=1e-12)
    assert "output position[2]" in res.equations


def test_tilted_hover_has_no_solution_and_names_the_worst_equation(quadrotor):
    with pytest.raises(TrimError, match=r"no solution .* acceleration x_d"):
        trim(quadrotor, {**REST, "theta": 0.1})


def test_target_acceleration_climb(quadrotor):
    m, g = quadrotor.param("m"), quadrotor.param("g")
    res = trim(quadrotor, REST, accelerations={"z_d": 2.0})
    np.testing.assert_allclose(res.u, np.full(4, m * (g + 2.0) / 4), rtol=1e-12)


def test_undetermined_unknowns_are_named(quadrotor):
    fixed = {k: v for k, v in REST.items() if k not in ("x", "y")}
    with pytest.raises(TrimError, match=r"undetermined.*: x, y\. Fix"):
        trim(quadrotor, fixed)
    res = trim(quadrotor, fixed, guess={"x": 0.3, "y": -0.2}, solution="min_norm")
    assert (res.values["x"], res.values["y"]) == (0.3, -0.2)  # the nearest solution to the guess
    assert res.undetermined == ["x", "y"]


def test_bad_names_are_refused(quadrotor):
    with pytest.raises(TrimError, match="'zz'.*coordinates, speeds and inputs"):
        trim(quadrotor, {"zz": 0.0})
    with pytest.raises(TrimError, match="both fixed and free"):
        trim(quadrotor, REST, free=["x", "T1"])
    with pytest.raises(TrimError, match="speeds"):
        trim(quadrotor, REST, accelerations={"T1": 1.0})


def test_whipple_straight_run():
    bike = runtime.load("whipple")
    v = 4.0
    r_R, r_F, lam = bike.param("r_R"), bike.param("r_F"), bike.param("lambda")
    fixed = {"x": 0.0, "y": 0.0, "psi": 0.0, "phi": 0.0, "th_R": 0.0, "delta": 0.0, "th_F": 0.0,
             "phi_d": 0.0, "delta_d": 0.0, "th_R_d": -v / r_R}
    res = trim(bike, fixed, guess={"theta": 0.2})
    val = res.values
    assert val["theta"] == pytest.approx(lam, abs=1e-12)
    assert val["x_d"] == pytest.approx(v, rel=1e-12)
    assert val["th_F_d"] == pytest.approx(-v / r_F, rel=1e-12)
    np.testing.assert_allclose(res.u, 0.0, atol=1e-10)  # upright straight run: no steer or roll torque
    A = bike.constraint_matrix(res.q)
    np.testing.assert_allclose(A @ res.qd, 0.0, atol=1e-12)  # the steady motion respects A(q) qd = 0


def test_homer_at_rest_and_cruising():
    homer = runtime.load("homer")
    casters = ["theta1", "theta2", "theta3"]
    rest = {"x": 0.0, "y": 0.0, "psi": 0.0, "x_d": 0.0, "y_d": 0.0, "psi_d": 0.0,
            **{c: a for c, a in zip(casters, (0.3, -1.0, 2.0))}, **{c + "_d": 0.0 for c in casters}}
    res = trim(homer, rest, solution="min_norm")
    np.testing.assert_allclose(res.u, 0.0, atol=1e-12)
    cruise = {"x": 0.0, "y": 0.0, "psi": 0.4, "x_d": 0.5, "y_d": 0.2, "psi_d": 0.0,
              **{c + "_d": 0.0 for c in casters}}
    guess = {"theta1": 0.2, "theta2": -0.3, "theta3": 0.1}
    with pytest.raises(TrimError, match="undetermined.*F_R1"):
        trim(homer, cruise, guess=guess)
    res = trim(homer, cruise, guess=guess, solution="min_norm")
    heading = np.arctan2(0.2, 0.5)
    for c in casters:  # each caster's wheel plane along the velocity (psi + theta_i = heading mod pi)
        assert np.sin(cruise["psi"] + res.values[c] - heading) == pytest.approx(0.0, abs=1e-10)
    np.testing.assert_allclose(res.u, 0.0, atol=1e-10)
    np.testing.assert_allclose(homer.constraint_matrix(res.q) @ res.qd, 0.0, atol=1e-12)


def test_least_squares_accepts_the_best_fit(quadrotor):
    """Tilted by theta with level thrust: no exact hover; the best fit cancels gravity along the body
    axis, ``4 T cos(theta) = m g`` (least squares over x and z accelerations), and reports the rest."""
    m, g, th = quadrotor.param("m"), quadrotor.param("g"), 0.1
    res = trim(quadrotor, {**REST, "theta": th}, solution="least_squares")
    total = m * g * np.cos(th)  # minimizes (4T sin/m)^2 + (4T cos/m - g)^2
    np.testing.assert_allclose(res.u, np.full(4, total / 4), rtol=1e-10)
    assert res.residual_max == pytest.approx(g * np.sin(th) * np.cos(th), rel=1e-10)  # the x acceleration left


def test_free_attitude_leaves_yaw_undetermined(quadrotor):
    """Hover with the attitude free: roll and pitch come out level, yaw is any (named as undetermined)."""
    fixed = {k: v for k, v in REST.items() if k not in ("psi", "theta", "phi")}
    guess = {"psi": 0.4, "theta": 0.2, "phi": -0.3, "T1": 1.0}
    with pytest.raises(TrimError, match=r"1 of 7 free unknowns undetermined.*: psi\. Fix"):
        trim(quadrotor, fixed, guess=guess)
    res = trim(quadrotor, fixed, guess=guess, solution="min_norm")
    assert res.undetermined == ["psi"] and res.rank == 6
    assert abs(res.values["theta"]) < 1e-12 and abs(res.values["phi"]) < 1e-12
    m, g = quadrotor.param("m"), quadrotor.param("g")
    np.testing.assert_allclose(res.u, np.full(4, m * g / 4), rtol=1e-10)


def test_bicycle_trim_from_a_poor_guess():
    bike = runtime.load("whipple")
    fixed = {"x": 0.0, "y": 0.0, "psi": 0.0, "phi": 0.0, "th_R": 0.0, "delta": 0.0, "th_F": 0.0,
             "phi_d": 0.0, "delta_d": 0.0, "th_R_d": -5.0 / bike.param("r_R")}
    res = trim(bike, fixed, guess={"theta": 1.0, "x_d": -3.0, "T_delta": 5.0})
    assert res.values["theta"] == pytest.approx(bike.param("lambda"), abs=1e-12)
    assert res.values["x_d"] == pytest.approx(5.0, rel=1e-12)


@pytest.mark.parametrize("mode", ["torque", "motor"])
def test_leonard_straight_line(mode):
    """Straight along y at V: no lateral speed (the no-slip constraint), no wheel torque without drag;
    with the motors, each voltage covers the back-EMF and the shaft's viscous friction at the motor rate
    ``N V / R``: ``u = k_E N w + R_a f_V N w / k_T`` (and equals the emitted nominal input)."""
    leo = runtime.load("leonard")
    V = leo.param("V")
    res = trim(leo, {"x": 0.0, "y": 0.0, "phi": 0.0, "y_d": V, "phi_d": 0.0}, mode=mode)
    assert res.values["x_d"] == pytest.approx(0.0, abs=1e-12)
    if mode == "torque":
        np.testing.assert_allclose(res.u, 0.0, atol=1e-12)
        return
    k_E, N, R_a, f_V, k_T = (leo.param(k) for k in ("k_E", "N", "R_a", "f_V", "k_T"))
    w = N * V / leo.param("R")
    np.testing.assert_allclose(res.u, np.full(2, k_E * w + R_a * f_V * w / k_T), rtol=1e-12)
    np.testing.assert_allclose(res.u, leo.nominal_input_motor(), rtol=1e-12)


def test_free_list_holds_the_rest_at_the_guess(quadrotor):
    """With ``free`` given, unknowns neither fixed nor free stay at their guess (here z at 2 m)."""
    res = trim(quadrotor, {}, free=["T1", "T2", "T3", "T4"], guess={"z": 2.0})
    assert res.values["z"] == 2.0 and res.free == ["T1", "T2", "T3", "T4"]
    np.testing.assert_allclose(res.u, np.full(4, quadrotor.param("m") * quadrotor.param("g") / 4), rtol=1e-12)
    with pytest.raises(TrimError, match="nothing is free"):
        trim(quadrotor, {}, free=[])
