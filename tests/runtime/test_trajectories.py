"""Tests for runtime.trajectories: closed forms, finite differences, scipy oracles."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import cumulative_simpson
from scipy.interpolate import BPoly

from runtime import trajectories as tr
from runtime.trajectories import Limits, Sinusoid, Trajectory

# A planar base's kinematic limits (HOMER's Table I values; any positive limits would do)
TABLE_I = Limits(v=0.228, a=0.0571, w=0.596, alpha=0.149)

EPS = 1e-5  # finite-difference half step, s
TINY = 1e-12


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


def _random_times(t_end, n=400, seed=0):
    return np.sort(np.random.default_rng(seed).uniform(0.0, t_end, n))


def _switches(info):
    """Times where the reference acceleration may jump."""
    keys = ("t_acc", "t_on", "t_off", "t_end")
    times = [info[k] for k in keys if k in info]
    return np.array(times + [info["t_acc"] + info["t_cruise"]])


def _fd_errors(make, t_end, info):
    """Max |central difference - derivative| for q1 -> q1d and q1d -> q1dd, away from jumps."""
    t = _random_times(t_end)
    t = t[np.min(np.abs(t[:, None] - _switches(info)[None]), axis=1) > 10 * EPS]
    mid, up, dn = make(t), make(t + EPS), make(t - EPS)
    e1 = np.abs((up.q1 - dn.q1) / (2 * EPS) - mid.q1d).max()
    e2 = np.abs((up.q1d - dn.q1d) / (2 * EPS) - mid.q1dd).max()
    return e1, e2


# --------------------------------------------------------------------------- trapezoid


def test_trapezoid_closed_form_timing_and_integrals():
    d, v, a = 3.0, 0.228, 0.0571
    p = tr.trapezoid_profile(d, v, a)
    assert not p.triangular
    assert p.duration == pytest.approx(d / v + v / a, rel=1e-14)  # time-optimal rest-to-rest
    t = np.linspace(-1.0, p.duration + 1.0, 200001)
    s, sd, sdd = p.evaluate(t)
    # independent route: integrate the acceleration twice
    sd_int = cumulative_simpson(sdd, x=t, initial=0.0)
    s_int = cumulative_simpson(sd_int, x=t, initial=0.0)
    tol = 4 * (t[1] - t[0]) * a  # Simpson across the acceleration jumps is first order there
    assert np.abs(sd_int - sd).max() < tol
    assert np.abs(s_int - s).max() < tol * p.duration
    assert s[-1] == pytest.approx(d, abs=TINY) and sd[-1] == 0.0 and sdd[-1] == 0.0
    assert np.abs(sd).max() <= v + TINY and np.abs(sdd).max() <= a + TINY
    assert s[0] == sd[0] == sdd[0] == 0.0


def test_trapezoid_triangular_case():
    d, v, a = 0.5, 0.228, 0.0571  # v^2 / a = 0.91 m > 0.5 m
    p = tr.trapezoid_profile(d, v, a)
    assert p.triangular and p.t_cruise == 0.0
    assert p.v_peak == pytest.approx(np.sqrt(a * d)) and p.v_peak < v
    assert p.duration == pytest.approx(2.0 * np.sqrt(d / a))
    t = np.linspace(0.0, p.duration, 100001)
    s, sd, _ = p.evaluate(t)
    assert sd.max() == pytest.approx(p.v_peak, rel=1e-6)
    assert s[-1] == pytest.approx(d)
    # the line built on it reports the same peak speed
    assert tr.line(d, limits=TABLE_I).peaks()["v"] == pytest.approx(np.sqrt(a * d), rel=1e-3)


def test_trapezoid_boundary_between_cases_is_continuous():
    v, a = 0.2, 0.05
    d0 = v * v / a
    lo, hi = tr.trapezoid_profile(d0 * (1 - 1e-9), v, a), tr.trapezoid_profile(d0 * (1 + 1e-9), v, a)
    assert lo.triangular and not hi.triangular
    assert lo.duration == pytest.approx(hi.duration, rel=1e-8)


# --------------------------------------------------------------------------- circle


@pytest.mark.parametrize("kwc", [0.5, 0.75, 1.0, 1.4])
@pytest.mark.parametrize("radius", [1.5, 1.0, 0.2])  # 0.2 m: the angular limits bind
def test_circle_respects_scaled_limits(kwc, radius):
    c = tr.circle(radius, kwc, Ts=0.005, limits=TABLE_I)
    lim = TABLE_I.scaled(kwc)
    pk = c.peaks()
    assert pk["v"] <= lim.v + TINY and pk["w"] <= lim.w + TINY and pk["alpha"] <= lim.alpha + TINY
    # tangential acceleration from the pose geometry (unit tangent of the polar angle)
    phi = np.arctan2(c.q1[:, 1], c.q1[:, 0])
    a_tan = -np.sin(phi) * c.q1dd[:, 0] + np.cos(phi) * c.q1dd[:, 1]
    assert np.abs(a_tan).max() <= lim.a + TINY
    # one of the bounds is attained (the profile is at the limit, not below it)
    v_bound = min(lim.v, lim.w * radius)
    assert pk["v"] == pytest.approx(v_bound, rel=1e-9) or c.info["t_cruise"] == 0.0


def test_circle_total_acceleration_mode():
    c = tr.circle(1.0, 1.0, accel="total", Ts=0.005, limits=TABLE_I)
    pk = c.peaks()
    assert pk["a"] <= TABLE_I.a + TINY
    # the tangential mode at r = 1 m exceeds the total bound (centripetal on top)
    assert tr.circle(1.0, 1.0, Ts=0.005, limits=TABLE_I).peaks()["a"] > 1.1 * TABLE_I.a


def test_circle_thesis_case_duration():
    # r = 1.5 m at Table I: 2 pi r / v + v / a
    c = tr.circle(1.5, limits=TABLE_I)
    expected = 2 * np.pi * 1.5 / 0.228 + 0.228 / 0.0571
    assert c.info["t_end"] == pytest.approx(expected, rel=1e-12)
    assert c.duration == pytest.approx(45.33, abs=1e-9)  # 0.01 s grid reaching the end


@pytest.mark.parametrize("direction", [1, -1])
def test_circle_closes_at_rest_heading_at_centre(direction):
    centre, phi0, r = np.array([0.3, -0.7]), 2.5, 1.0
    c = tr.circle(r, 0.75, centre=centre, start_angle=phi0, direction=direction, limits=TABLE_I)
    start = centre + r * np.array([np.cos(phi0), np.sin(phi0)])
    np.testing.assert_allclose(c.q1[0, :2], start, atol=1e-14)
    np.testing.assert_allclose(c.q1[-1, :2], start, atol=1e-12)
    assert np.abs(c.q1d[[0, -1]]).max() == 0.0 and np.abs(c.q1dd[-1]).max() == 0.0
    # heading unwrapped: one full turn in the travel direction, same orientation
    assert c.q1[-1, 2] - c.q1[0, 2] == pytest.approx(2 * np.pi * direction, abs=1e-12)
    # the heading points from the robot at the centre everywhere
    to_centre = np.arctan2(centre[1] - c.q1[:, 1], centre[0] - c.q1[:, 0])
    assert np.abs(_wrap(c.q1[:, 2] - to_centre)).max() < 1e-12
    assert np.all(np.abs(np.hypot(*(c.q1[:, :2] - centre).T) - r) < 1e-12)
    # travel direction: angular momentum about the centre has the sign of `direction`
    rel = c.q1[:, :2] - centre
    assert np.all(direction * (rel[:, 0] * c.q1d[:, 1] - rel[:, 1] * c.q1d[:, 0]) >= 0.0)


@pytest.mark.parametrize("accel", ["tangential", "total"])
def test_circle_derivative_relations(accel):
    info = tr.circle(1.0, accel=accel, limits=TABLE_I).info
    e1, e2 = _fd_errors(lambda t: tr.circle(1.0, accel=accel, t=t, limits=TABLE_I), info["t_end"], info)
    assert e1 < 1e-8 and e2 < 1e-8


# --------------------------------------------------------------------------- line and spin


def test_line_and_spin_limits_and_endpoints():
    start = np.array([1.0, 2.0, 0.3])
    ln = tr.line(3.0, 1.3, angle=0.4, start=start, limits=TABLE_I)  # KWC > 1 allowed
    pk = ln.peaks()
    assert pk["v"] == pytest.approx(1.3 * TABLE_I.v) and pk["a"] <= 1.3 * TABLE_I.a + TINY
    assert pk["w"] == 0.0 and np.all(ln.q1[:, 2] == 0.3)
    np.testing.assert_allclose(ln.q1[-1], start + 3.0 * np.array([np.cos(0.4), np.sin(0.4), 0.0]), atol=1e-12)
    sp = tr.spin(-2 * np.pi, 0.5, start=start, limits=TABLE_I)
    pk = sp.peaks()
    assert pk["w"] == pytest.approx(0.5 * TABLE_I.w) and pk["alpha"] <= 0.5 * TABLE_I.alpha + TINY
    assert pk["v"] == 0.0 and sp.q1d[:, 2].max() <= 0.0  # negative angle: spins clockwise
    np.testing.assert_allclose(sp.q1[-1], start - [0, 0, 2 * np.pi], atol=1e-12)


def test_line_and_spin_derivative_relations():
    for make in (lambda t: tr.line(2.0, 0.75, angle=1.0, t=t, limits=TABLE_I), lambda t: tr.spin(3.0, 0.75, t=t, limits=TABLE_I)):
        info = make(np.array([0.0])).info
        e1, e2 = _fd_errors(make, info["t_end"] + 1.0, info)
        assert e1 < 1e-8 and e2 < 1e-8


# --------------------------------------------------------------------------- eq. 7.1 sinusoid

F, A = 0.5, 0.02  # Fig. 19: A omega^2 = 0.197 m/s^2, well above the 0.0571 limit


def _line(sin=None, **kw):
    return tr.line(12.0, 0.75, perturbation=sin, **kw, limits=TABLE_I)


def test_sinusoid_frequency_and_amplitude_before_truncation():
    ref = _line(Sinusoid(F, A, "none"))
    t_on, t_off = ref.info["t_on"], ref.info["t_off"]
    dt = 0.01
    t = t_on + dt * np.arange(int(round((t_off - t_on) / dt)))  # whole periods, uniform grid
    off = _line(Sinusoid(F, A, "none"), t=t).q1[:, 0] - _line(t=t).q1[:, 0]
    spec = np.fft.rfft(off - off.mean())
    freqs = np.fft.rfftfreq(t.size, dt)
    k = np.argmax(np.abs(spec))
    assert freqs[k] == pytest.approx(F, abs=1e-12)
    assert 2 * np.abs(spec[k]) / t.size == pytest.approx(A, rel=1e-9)
    assert off.mean() == pytest.approx(A, rel=1e-9)  # x_r = x_n + A - A cos(w tau)
    # untruncated, eq. 7.1 exceeds the acceleration limit by A w^2
    assert ref.peaks()["a"] == pytest.approx(A * (2 * np.pi * F) ** 2, rel=1e-3)


def test_consistent_truncation_is_the_double_integral_of_its_acceleration():
    dt = 1e-3
    cons, naive = _line(Sinusoid(F, A, "consistent"), Ts=dt), _line(Sinusoid(F, A, "naive"), Ts=dt)
    # both carry the same truncated acceleration, within the physical limit
    np.testing.assert_allclose(cons.q1dd, naive.q1dd, rtol=0.0, atol=1e-13)
    assert cons.peaks()["a"] == pytest.approx(TABLE_I.a, rel=1e-12)

    # integrate over the perturbed window, where the truncated acceleration is continuous
    win = (cons.t >= cons.info["t_on"]) & (cons.t < cons.info["t_off"])

    def double_integral(traj):
        t, a = traj.t[win], traj.q1dd[win, 0]
        v = traj.q1d[win][0, 0] + cumulative_simpson(a, x=t, initial=0.0)
        return v, traj.q1[win][0, 0] + cumulative_simpson(v, x=t, initial=0.0)

    v_c, x_c = double_integral(cons)
    assert np.abs(v_c - cons.q1d[win, 0]).max() < 1e-6
    assert np.abs(x_c - cons.q1[win, 0]).max() < 1e-6
    v_n, x_n = double_integral(naive)
    assert np.abs(v_n - naive.q1d[win, 0]).max() > 1e-2
    assert np.abs(x_n - naive.q1[win, 0]).max() > 5e-3
    # the consistent reference rejoins the nominal after whole periods and ends at rest
    nominal = _line(Ts=dt)
    after = cons.t >= cons.info["t_off"]
    np.testing.assert_allclose(cons.q1[after], nominal.q1[after], atol=1e-12)
    assert cons.q1[-1, 0] == pytest.approx(12.0) and cons.q1d[-1, 0] == 0.0


def test_consistent_truncation_derivatives_and_naive_mismatch():
    info = _line(Sinusoid(F, A)).info
    e1, e2 = _fd_errors(lambda t: _line(Sinusoid(F, A), t=t), info["t_end"], info)
    assert e1 < 1e-8 and e2 < 1e-8
    _, e2n = _fd_errors(lambda t: _line(Sinusoid(F, A, "naive"), t=t), info["t_end"], info)
    assert e2n > 0.1  # velocity slope A w^2 cos vs clipped acceleration


def test_consistent_matches_plain_sinusoid_when_nothing_is_clipped():
    small = Sinusoid(0.2, 0.005)  # A w^2 = 0.0079 < limit
    np.testing.assert_allclose(_line(small).q1, _line(Sinusoid(0.2, 0.005, "none")).q1, atol=1e-13)


def test_spin_perturbation_uses_angular_limits():
    sp = tr.spin(20.0, 0.75, perturbation=Sinusoid(0.5, 0.1, periods=3), Ts=1e-3, limits=TABLE_I)
    assert sp.peaks()["alpha"] == pytest.approx(TABLE_I.alpha, rel=1e-12)
    assert sp.info["t_off"] - sp.info["t_on"] == pytest.approx(6.0)
    assert sp.peaks()["w"] <= TABLE_I.w


def test_sinusoid_reports_peak_speed():
    # Fig. 19 itself goes above the speed limit untruncated: 0.171 + A w = 0.2338 m/s
    assert _line(Sinusoid(F, A, "naive")).info["v_max_perturbed"] == pytest.approx(0.171 + A * np.pi)
    cons = _line(Sinusoid(F, A), Ts=1e-3)
    assert cons.info["v_max_perturbed"] == pytest.approx(cons.peaks()["v"], rel=1e-6)
    assert cons.peaks()["v"] < 0.171 + A * np.pi - 0.03  # clipping cuts the velocity swing


def test_sinusoid_rejections():
    with pytest.raises(ValueError, match="period"):
        tr.line(1.0, perturbation=Sinusoid(0.01, 0.001), limits=TABLE_I)  # cruise shorter than 100 s
    with pytest.raises(ValueError, match="period"):
        _line(Sinusoid(F, A, periods=1000))
    bads = (
        dict(frequency=0.0, amplitude=A),
        dict(frequency=F, amplitude=np.nan),
        dict(frequency=F, amplitude=A, truncation="clip"),
        dict(frequency=F, amplitude=A, periods=1.5),
    )
    for bad in bads:
        with pytest.raises(ValueError):
            Sinusoid(**bad)


# --------------------------------------------------------------------------- Trajectory.sample


def test_sample_against_scipy_bpoly_oracle():
    c = tr.circle(1.0, Ts=0.2, limits=TABLE_I)  # coarse, so the interpolant really interpolates
    tq = _random_times(c.t[-1], 300, seed=3)
    s = c.sample(tq)
    for k in range(3):
        oracle = BPoly.from_derivatives(c.t, np.stack([c.q1[:, k], c.q1d[:, k], c.q1dd[:, k]], axis=1))
        np.testing.assert_allclose(s.q1[:, k], oracle(tq), atol=1e-12)
        np.testing.assert_allclose(s.q1d[:, k], oracle(tq, 1), atol=1e-12)
        np.testing.assert_allclose(s.q1dd[:, k], oracle(tq, 2), atol=1e-11)


def test_sample_is_exact_at_knots_and_close_to_closed_form():
    c = tr.circle(1.5, Ts=0.04, limits=TABLE_I)  # 25 Hz grid
    s = c.sample(c.t)
    for a, b in ((s.q1, c.q1), (s.q1d, c.q1d), (s.q1dd, c.q1dd)):
        np.testing.assert_array_equal(a, b)
    tq = _random_times(c.info["t_end"], 500, seed=4)
    exact = tr.circle(1.5, t=tq, limits=TABLE_I)
    assert np.abs(c.sample(tq).q1 - exact.q1).max() < 1e-6  # 1e-6 m: far below 0.3 mm noise
    assert np.abs(c.sample(tq).q1d - exact.q1d).max() < 1e-4


def test_sample_reproduces_cubic_motion_exactly():
    t = np.array([0.0, 0.3, 1.0, 1.1, 2.0])
    # q = sum_j cf[j] t^j
    cf = np.array([[0.1, -0.2, 0.3], [1.0, 0.5, -0.4], [0.2, -0.7, 0.9], [-0.3, 0.4, 0.05]])
    q = sum(np.outer(t**j, cf[j]) for j in range(4))
    qd = sum(j * np.outer(t ** (j - 1), cf[j]) for j in range(1, 4))
    qdd = sum(j * (j - 1) * np.outer(t ** (j - 2), cf[j]) for j in range(2, 4))
    tq = np.linspace(0.0, 2.0, 57)
    s = Trajectory(t, q, qd, qdd).sample(tq)
    np.testing.assert_allclose(s.q1, sum(np.outer(tq**j, cf[j]) for j in range(4)), atol=1e-13)
    np.testing.assert_allclose(s.q1dd, 2 * cf[2] + 6 * np.outer(tq, cf[3]), atol=1e-12)


def test_sample_extrapolation():
    c = tr.line(1.0, Ts=0.05, limits=TABLE_I)
    with pytest.raises(ValueError, match="outside"):
        c.sample([-0.1])
    out = c.sample([-0.5, c.t[-1] + 3.0], extrapolate="hold")
    np.testing.assert_allclose(out.q1, [c.q1[0], c.q1[-1]], atol=1e-15)
    assert np.abs(out.q1d).max() == 0.0 and np.abs(out.q1dd).max() == 0.0
    # moving boundary: continues at constant velocity, consistent with its derivatives
    moving = Trajectory([0.0, 1.0], [[0, 0, 0], [1, 0, 0]], [[1, 0, 0], [1, 0, 0]], np.zeros((2, 3)))
    np.testing.assert_allclose(moving.sample(2.5, extrapolate="hold").q1, [[2.5, 0, 0]])
    assert moving.sample(0.5).duration == 0.0 and moving.duration == 1.0


# --------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "call",
    [
        lambda: tr.circle(-1.0, limits=TABLE_I),
        lambda: tr.circle(0.0, limits=TABLE_I),
        lambda: tr.circle(np.nan, limits=TABLE_I),
        lambda: tr.circle(1.0, kwc=0.0, limits=TABLE_I),
        lambda: tr.circle(1.0, kwc=np.nan, limits=TABLE_I),
        lambda: tr.circle(1.0, centre=(0.0, np.inf), limits=TABLE_I),
        lambda: tr.circle(1.0, direction=0, limits=TABLE_I),
        lambda: tr.circle(1.0, accel="radial", limits=TABLE_I),
        lambda: tr.circle(1.0, Ts=-0.01, limits=TABLE_I),
        lambda: tr.circle(1.0, t=[0.0, 0.0, 1.0], limits=TABLE_I),
        lambda: tr.circle(1.0, Ts=0.01, t=[0.0, 1.0], limits=TABLE_I),
        lambda: tr.line(-1.0, limits=TABLE_I),
        lambda: tr.line(1.0, start=(0.0, 0.0), limits=TABLE_I),
        lambda: tr.spin(0.0, limits=TABLE_I),
        lambda: tr.spin(np.nan, limits=TABLE_I),
        lambda: tr.trapezoid_profile(1.0, 0.0, 1.0),
        lambda: tr.trapezoid_profile(1.0, 1.0, -1.0),
        lambda: Limits(0.2, 0.05, -0.5, 0.1),
        lambda: Limits(0.2, np.nan, 0.5, 0.1),
        lambda: Trajectory([0.0, 1.0], np.zeros((2, 2)), np.zeros((2, 3)), np.zeros((2, 3))),
        lambda: Trajectory([0.0, 1.0], [[0, 0, np.nan], [0, 0, 0]], np.zeros((2, 3)), np.zeros((2, 3))),
        lambda: Trajectory([1.0, 0.0], np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3))),
        lambda: tr.line(1.0, limits=TABLE_I).sample([np.nan]),
        lambda: tr.line(1.0, limits=TABLE_I).sample([0.1], extrapolate="linear"),
    ],
)
def test_bad_inputs_raise_value_error(call):
    with pytest.raises(ValueError):
        call()


def test_trajectory_arrays_are_read_only():
    c = tr.line(1.0, limits=TABLE_I)
    with pytest.raises(ValueError):
        c.q1[0, 0] = 1.0
