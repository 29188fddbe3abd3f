"""HOMER plant options: the disturbance forces, the quantized encoders, and the loop hooks that
carry them (compiled step against the step-by-step Python loop)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.closed_loop import ClosedLoop, Run
from runtime.model import load
from runtime.studies.homer.plant import HARDWARE, G, PlantOptions, disturbance_function
from runtime.studies.homer.setup import GROUPS

Q = np.r_[0.1, -0.2, 0.3, 0.4, 1.0, 2.0]


@pytest.fixture(scope="module")
def homer():
    return load("homer")


def _p(m):
    return np.array([m.param(n) for n in m.param_names])


def test_options_validation_and_labels():
    with pytest.raises(ValueError, match="drive"):
        PlantOptions(drive="hydraulic")
    with pytest.raises(ValueError, match="rolling_resistance"):
        PlantOptions(rolling_resistance=-0.1)
    with pytest.raises(ValueError, match="caster_counts"):
        PlantOptions(caster_counts=10.5)
    assert PlantOptions().label == "simulation model" and HARDWARE.label == "drive=voltage"
    assert HARDWARE.replace(rolling_resistance=0.01).label == "drive=voltage,mu=0.01"
    assert PlantOptions(caster_counts=4096).encoder_quantum == pytest.approx(2 * math.pi / 4096)


def test_slope_force_is_the_tilted_gravity_modulo_constraint_forces(homer):
    p = _p(homer)
    f = disturbance_function(homer, PlantOptions(floor_slope_deg=1.0, slope_direction_deg=30.0))
    u = np.asarray(f(Q, np.zeros(6), p), dtype=float).ravel()
    D, A = np.asarray(homer.input_matrix(Q, p)), np.asarray(homer.constraint_matrix(Q, p))
    mass = homer.param("m1") + 3 * homer.param("m2")
    F = mass * G * math.sin(math.radians(1.0))
    target = np.r_[F * math.cos(math.radians(30)), F * math.sin(math.radians(30)), 0, 0, 0, 0]
    r = D @ u - target                        # must be a constraint force A^T lambda
    lam = np.linalg.lstsq(A.T, r, rcond=None)[0]
    assert np.linalg.norm(A.T @ lam - r) < 1e-12 * np.linalg.norm(target)
    assert np.linalg.norm(r) > 1e-3 * F       # (the least-norm forces are not Q itself)


def test_rolling_resistance_opposes_each_wheel(homer):
    p = _p(homer)
    mu = 0.01
    f = disturbance_function(homer, PlantOptions(rolling_resistance=mu))
    qd = np.r_[0.1, 0.05, 0.2, 0.3, -0.1, 0.2]
    u = np.asarray(f(Q, qd, p), dtype=float).ravel()
    v = np.asarray(homer.input_matrix(Q, p)).T @ qd          # wheel speeds (spec: D^T qd)
    N = (homer.param("m1") + 3 * homer.param("m2")) * G / 6
    np.testing.assert_allclose(u, -mu * N * np.tanh(v / 1e-3), rtol=1e-12)
    assert np.all(u * v < 0)
    assert disturbance_function(homer, PlantOptions()) is None


def test_loop_hooks_compiled_equal_python(homer):
    """Disturbance and quantized encoders act the same in the compiled step and the Python loop,
    and they change the motion (the hooks are not ignored)."""
    opts = HARDWARE.replace(rolling_resistance=0.02, floor_slope_deg=0.5, caster_counts=512)
    kw = dict(substeps=2, max_latency_steps=1, law="pid", error_groups=GROUPS, backend="sx")
    loop = ClosedLoop(homer, disturbance=disturbance_function(homer, opts),
                      encoder_quantum=opts.encoder_quantum, **kw)
    plain = ClosedLoop(homer, **kw)
    T, K = 0.04, 40
    t = T * np.arange(K)
    ref = np.column_stack([0.3 + 0.02 * t ** 2, -0.01 * t ** 2, 0.05 * t ** 2, 0.04 * t, -0.02 * t, 0.1 * t,
                           np.full(K, 0.04), np.full(K, -0.02), np.full(K, 0.1)])
    q0 = np.r_[0.31, 0.0, 0.0, 0.3, 1.0, -0.5]
    run = Run(Kp=10.0, Kd=5.0, Ki=0.1, drive="voltage")
    res = loop.simulate(q0, ref, [run], Ts=T, trace=True)
    py = loop.simulate_python(q0, ref, run, Ts=T)
    np.testing.assert_allclose(res.trace["u"][0], py.u, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(res.final[0, :9], py.x[-1], atol=1e-12)
    base = plain.simulate(q0, ref, [run], Ts=T, trace=True)
    assert np.abs(base.trace["e"][0] - res.trace["e"][0]).max() > 1e-5


def test_quantized_encoders_are_on_the_grid(homer):
    d = 2 * math.pi / 256
    loop = ClosedLoop(homer, substeps=1, max_latency_steps=0, law="pid", backend="sx", encoder_quantum=d)
    qd = np.r_[0.1, 0.0, 0.2, 0.33, -0.71, 0.05]
    out = np.asarray(loop._encoders(Q, qd, 0.02), dtype=float).ravel()
    assert np.allclose(out[:3] / d, np.round(out[:3] / d)) and np.all(np.abs(out[:3] - Q[3:]) <= d / 2)
    assert np.allclose(out[3:] * 0.02 / d, np.round(out[3:] * 0.02 / d))
    with pytest.raises(ValueError, match="encoder_quantum"):
        ClosedLoop(homer, backend="sx", encoder_quantum=-1.0)


@pytest.mark.slow
def test_plant_options_part_shows_each_option_without_scoring(tmp_path):
    import runtime.studies.homer.report as HR
    from runtime.report import Report
    from runtime.studies.homer.setup import HomerStudy

    rep = Report("homer", "t")
    b = HR._Builder(HomerStudy(backend="sx"), True, rep, tmp_path)
    opts = (HARDWARE, HARDWARE.replace(rolling_resistance=0.01))
    table = b.plant_options(options=opts, parts=("pd",))
    assert not rep.entries                                  # shown, not scored
    a, f = (table[o.label]["homer.fig10.pd.position_error.max"].ours() for o in opts)
    assert f > 2 * a                                        # the friction force shows in the error
    assert rep.sections[-1][0] == "Plant options (not scored)" and "mu=0.01" in rep.sections[-1][1]
    b.quick = True
    assert b.plant_options() == {} and "Not run in the quick report" in rep.sections[-1][1]
