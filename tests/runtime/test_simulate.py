"""runtime.plant and runtime.closed_loop on HOMER, each piece against an independent route.

* plant: the [q, nu] RK4 rollout against scipy's solve_ivp on the full [q, qd] system (same
  generated forward dynamics, speeds from the SymPy oracle), asymmetric pivots;
* constraints and energy: |A q'| at rounding level, kinetic energy conserved without input with
  RK4's fourth-order error;
* closed loop: the PD law without latency or noise gives the sampled e'' + Kd e' + Kp e = 0
  (python-control's zero-order-hold discretization as the oracle, and the continuous solution
  for a short period); the delay line gives the delayed discrete loop; the current-reference
  latency model leads by v x delay; the compiled assembly equals the Python step-by-step loop;
* the C backend equals the SX virtual machine; seeds and chunking do not change results.
"""

from __future__ import annotations

import casadi as ca
import control
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import runtime
from runtime.casadi_tools import CHUNK, compile_c, mapaccum_nested, threaded_map
from runtime.closed_loop import ClosedLoop, Run
from runtime.plant import ConstrainedPlant
from tests.oracles import homer_thesis as ho

ASYM = {"phi1": 0.2, "phi2": 2.3, "phi3": 4.0}
SIGMA = np.array([3e-4, 3e-4, 2.9e-4, 1.5e-4, 1.5e-4, 1.45e-4])


@pytest.fixture(scope="module")
def homer():
    return runtime.load("homer")


@pytest.fixture(scope="module")
def loop(homer):
    return ClosedLoop(homer, max_latency_steps=4, law="pid", error_groups=((0, 1), (2,)), backend="sx")


@pytest.fixture(scope="module")
def pd_loop(homer):
    return ClosedLoop(homer, max_latency_steps=3, law="pd", backend="sx")


def _rest_reference(K: int, pose=(0.3, -0.2, 0.4)) -> np.ndarray:
    return np.tile(np.r_[pose, np.zeros(6)], (K, 1))


def _start(pose, offset, theta=(0.3, 1.2, -0.7)) -> np.ndarray:
    return np.r_[np.asarray(pose) + np.asarray(offset, dtype=float), theta]


# --------------------------------------------------------------------------- plant
def test_rollout_matches_solve_ivp(homer):
    """Random forces swing the casters (rates up to 4 rad/s); RK4 converges at fourth order to scipy."""
    plant = ConstrainedPlant(homer)
    p = homer.param_vector(ASYM)
    q0 = np.array([0.1, -0.2, 0.7, 0.4, -1.0, 2.0])
    qd0 = ho.manifold_velocity(q0, [0.15, -0.08, 0.3], ASYM)
    T, K = 0.04, 25
    U = np.random.default_rng(0).normal(scale=20.0, size=(K, 6))
    Y = [np.r_[q0, qd0]]
    for k in range(K):
        sol = solve_ivp(lambda t, s: np.r_[s[6:], homer.forward_dynamics(s[:6], s[6:], U[k], p)],
                        (0.0, T), Y[-1], method="DOP853", rtol=1e-12, atol=1e-13)
        Y.append(sol.y[:, -1])
    Y = np.array(Y)
    err = {}
    for n in (4, 8):
        z = plant.rollout(np.r_[q0, qd0[:3]], U, ASYM, Ts=T, substeps=n)["z"]
        err[n] = max(np.abs(z[:, :6] - Y[:, :6]).max(), np.abs(z[:, 6:] - Y[:, 6:9]).max())
    assert err[8] < 1e-8
    assert 12.0 < err[4] / err[8] < 20.0  # 16 for a fourth-order method
    # the caster rates recovered from A(q) qd = 0 are those the full system integrated
    qd_end = np.asarray(plant.speeds_function()(z[-1, :6], z[-1, 6:], p)).ravel()
    np.testing.assert_allclose(qd_end, Y[-1, 6:], atol=1e-8)


def test_constraints_and_energy_without_input(homer):
    plant = ConstrainedPlant(homer)
    z0 = np.r_[0.0, 0.0, 0.2, 0.5, -0.3, 1.1, 0.2, -0.1, 0.4]
    drift = {}
    for T in (0.08, 0.04):
        K = int(round(20.0 / T))
        out = plant.rollout(z0, np.zeros((K, 6)), ASYM, Ts=T, substeps=4)
        assert np.max(out["residual"]) < 1e-13
        E = out["energy"]
        drift[T] = np.max(np.abs(E - E[0])) / E[0]
    assert drift[0.04] < 3e-7
    assert drift[0.08] / drift[0.04] > 8.0  # fourth order: 16 in the limit


def test_initial_energy_matches_oracle(homer):
    plant = ConstrainedPlant(homer)
    q0 = np.array([0.0, 0.0, 0.2, 0.5, -0.3, 1.1])
    out = plant.rollout(np.r_[q0, 0.2, -0.1, 0.4], np.zeros((1, 6)), ASYM, Ts=0.01, substeps=1)
    qd = ho.manifold_velocity(q0, [0.2, -0.1, 0.4], ASYM)
    _, M, *_ = ho.evaluate_pieces(q0, qd, ASYM)
    assert out["energy"][0] == pytest.approx(0.5 * qd @ M @ qd, rel=1e-12)


# --------------------------------------------------------------------------- closed loop
POSE = np.array([0.3, -0.2, 0.4])
PHI = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])


def _aligned(q1, a) -> np.ndarray:
    """q with the casters trailing the motion of their pivots for a body acceleration a."""
    ang = q1[2] + PHI
    vx, vy = a[0] - a[2] * 0.5 * np.sin(ang), a[1] + a[2] * 0.5 * np.cos(ang)
    return np.r_[q1, np.arctan2(vy, vx) - q1[2]]


def _offset_starts(off: float) -> np.ndarray:
    """One start per tracked coordinate, offset by ``off`` from POSE, casters along the correction."""
    rows = []
    for i in range(3):
        d = np.zeros(3)
        d[i] = off
        rows.append(_aligned(POSE + d, -d))
    return np.array(rows)


def _ct_loop(Kp: float, Kd: float, T: float, L: int = 0) -> np.ndarray:
    """Discrete closed loop of the ZOH double integrator with delayed PD: state [e, ed, history]."""
    sys = control.c2d(control.ss([[0, 1], [0, 0]], [[0], [1]], np.eye(2), 0), T, method="zoh")
    Phi, Gam = np.asarray(sys.A), np.asarray(sys.B)
    K = np.array([[Kp, Kd]])
    n = 2 * (L + 1)
    A = np.zeros((n, n))
    A[:2, :2] = Phi
    A[:2, 2 * L:2 * L + 2] -= Gam @ K  # the law acts on the state L periods old
    for j in range(L):
        A[2 * j + 2:2 * j + 4, 2 * j:2 * j + 2] = np.eye(2)
    return A


def _lti_response(A: np.ndarray, e0: float, K: int, L: int = 0) -> np.ndarray:
    s, out = np.tile(np.r_[e0, 0.0], L + 1), []  # at rest at the offset before t = 0
    for _ in range(K):
        out.append(s[0])
        s = A @ s
    return np.array(out)


@pytest.mark.parametrize("L", [0, 3])
def test_pd_gives_sampled_error_dynamics(pd_loop, L):
    """Offsets in x, y, psi decay as the ZOH-sampled e'' + Kd e' + Kp e = 0 (delayed by L periods).

    Translations with trailing casters are exactly linear; the spin turns the casters within a
    held period, an O(T) effect (checked separately)."""
    Kp, Kd, T, off = 10.0, 6.0, 0.02, 0.01
    K = 150
    runs = [Run(Kp=Kp, Kd=Kd, latency_steps=L)] * 3
    res = pd_loop.simulate(_offset_starts(off), _rest_reference(K, POSE), runs, Ts=T, trace=True)
    pred = _lti_response(_ct_loop(Kp, Kd, T, L), off, K, L)
    for i, tol in ((0, 1e-12), (1, 1e-12), (2, 2e-6)):
        e = res.trace["e"][i]
        np.testing.assert_allclose(e[:, i], pred, atol=tol * off)
        assert np.abs(np.delete(e, i, axis=1)).max() < 1e-12
    assert not res.diverged.any() and res.saturation_max.max() == 0.0
    swapped = _lti_response(_ct_loop(Kd, Kp, T, L), off, K, L)  # gains on the wrong errors (erratum H2)
    assert np.abs(swapped - pred).max() > 1e-3 * off


def test_pd_approaches_continuous_solution(pd_loop):
    """Short period: the error follows the continuous e'' + Kd e' + Kp e = 0 to O(T)."""
    Kp, Kd, off = 10.0, 4.0, 0.01
    dev = {}
    for T in (0.005, 0.0025):
        K = int(round(3.0 / T))
        res = pd_loop.simulate(_offset_starts(off), _rest_reference(K, POSE), [Run(Kp=Kp, Kd=Kd)] * 3,
                               Ts=T, trace=True)
        sys = control.ss([[0, 1], [-Kp, -Kd]], np.zeros((2, 1)), [[1, 0]], 0)
        ref = control.initial_response(sys, T=res.trace["t"], X0=[off, 0.0]).outputs
        dev[T] = max(float(np.abs(res.trace["e"][i, :, i] - np.ravel(ref)).max()) for i in range(3))
    assert dev[0.0025] < 3e-3 * off
    assert 1.7 < dev[0.005] / dev[0.0025] < 2.3  # first order in T (the zero-order hold)


def test_pd_on_a_moving_reference(pd_loop):
    """The feedforward cancels the motion: an accelerating line keeps the error dynamics exact."""
    T, K, a = 0.02, 150, np.array([0.05, 0.0, 0.0])
    t = T * np.arange(K)
    ref = np.column_stack([POSE + 0.5 * np.outer(t ** 2, a), np.outer(t, a), np.tile(a, (K, 1))])
    off = -0.004  # behind the reference: the base never reverses, the casters keep trailing
    q0 = _aligned(POSE + [off, 0.0, 0.0], a)
    res = pd_loop.simulate(q0, ref, [Run(Kp=10.0, Kd=6.0)], Ts=T, trace=True)
    pred = _lti_response(_ct_loop(10.0, 6.0, T), off, K)
    np.testing.assert_allclose(res.trace["e"][0, :, 0], pred, atol=1e-12)


def test_pd_with_rotation_converges_with_the_period(pd_loop):
    """Spinning and translating: the sampled law matches the linear prediction to O(T)."""
    dev = {}
    for T in (0.02, 0.01):
        K = int(round(3.0 / T))
        t = T * np.arange(K)
        a = np.array([0.05, -0.03, 0.1])
        ref = np.column_stack([POSE + 0.5 * np.outer(t ** 2, a), np.outer(t, a), np.tile(a, (K, 1))])
        off = np.array([-0.004, 0.002, -0.003])
        res = pd_loop.simulate(_aligned(POSE + off, a), ref, [Run(Kp=10.0, Kd=6.0)], Ts=T, trace=True)
        A = _ct_loop(10.0, 6.0, T)
        dev[T] = max(np.abs(res.trace["e"][0, :, i] - _lti_response(A, off[i], K)).max() for i in range(3))
    assert dev[0.01] < 2e-5
    assert 1.6 < dev[0.02] / dev[0.01] < 2.5


def test_current_reference_leads_by_v_times_delay(loop):
    T, K, L, v = 0.04, 400, 4, 0.2
    t = T * np.arange(K)
    ref = np.column_stack([v * t, np.zeros(K), np.zeros(K), np.full(K, v), np.zeros((K, 5))])
    q0 = np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    runs = [Run(Kp=5.0, Kd=4.5, latency_steps=L, latency_model=m) for m in ("stamped", "current_reference")]
    res = loop.simulate(q0, ref, runs, Ts=T, nu0=[v, 0.0, 0.0], trace=True)
    e = res.trace["e"][:, -1, 0]
    assert abs(e[0]) < 1e-9
    assert e[1] == pytest.approx(v * L * T, rel=1e-6)


@pytest.mark.parametrize("run", [
    Run(Kp=5.0, Kd=4.5, Ki=0.02, latency_steps=3, sigma=SIGMA, seed=3, plant={"m1": 150.0, "I": 30.0}),
    Run(Kp=5.0, Kd=4.5, latency_steps=4, latency_model="all_late", controller=ASYM, plant=ASYM),
    Run(Kp=5.0, Kd=4.5, latency_steps=2, latency_model="current_reference", drive="voltage", sigma=SIGMA),
    Run(Kp=400.0, Kd=1.0, drive="voltage_open"),
    Run(Kp=80.0, Kd=15.0, plant={"m1": 120.0}),
], ids=["pid-noise-mass", "all-late", "current-ref-voltage", "backemf", "saturating"])
def test_assembly_equals_python_loop(homer, loop, run):
    T, K = 0.04, 60
    t = T * np.arange(K)
    ref = np.column_stack([0.3 + 0.02 * t ** 2, -0.01 * t ** 2, 0.05 * t ** 2, 0.04 * t, -0.02 * t, 0.1 * t,
                           np.full(K, 0.04), np.full(K, -0.02), np.full(K, 0.1)])
    q0 = np.r_[0.31 if run.Kp < 80 else 0.8, 0.0, 0.0, 0.3, 1.0, -0.5]
    res = loop.simulate(q0, ref, [run], Ts=T, trace=True)
    py = loop.simulate_python(q0, ref, run, Ts=T)
    np.testing.assert_allclose(res.trace["u"][0], py.u, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(res.trace["e"][0], py.extra["e"], atol=1e-12)
    np.testing.assert_array_equal(res.trace["saturated"][0], py.extra["saturated"])
    np.testing.assert_allclose(res.final[0, :9], py.x[-1], atol=1e-12)
    V = np.array([homer.motor_voltage(q, qd, u) for q, qd, u in zip(py.extra["q"], py.extra["qd"], py.u)])
    vmax = homer.param("V_max")
    on = py.extra["saturated"]
    assert np.all(np.abs(V) <= vmax * (1 + 1e-12))
    np.testing.assert_allclose(np.abs(V[on]).max(axis=1), vmax, rtol=1e-12)  # on the limit when flagged
    if run.Kp == 80.0:
        assert on.sum() > 5


def test_drives(homer, loop):
    """Voltage drive = force drive when the controller knows the speeds; without back-EMF
    compensation the motors add the drag -K_e K_t gear^2 / (R_c r^2) x wheel speed (D^T qd)."""
    T, K = 0.04, 20
    q0, nu0 = np.r_[0.0, 0.0, 0.3, 0.2, -0.4, 1.0], np.array([0.1, -0.05, 0.2])
    ref = np.tile(np.r_[0.01, 0.0, 0.3, nu0, np.zeros(3)], (K, 1))
    runs = [Run(Kp=5.0, Kd=4.5, drive=d) for d in ("force", "voltage", "voltage_open")]
    res = loop.simulate(q0, ref, runs, Ts=T, nu0=nu0, trace=True)
    np.testing.assert_allclose(res.trace["u"][1], res.trace["u"][0], rtol=1e-12, atol=1e-9)
    qd0 = ho.manifold_velocity(q0, nu0)
    _, _, D, *_ = ho.evaluate_pieces(q0, qd0)
    P = {n: homer.param(n) for n in ("K_e", "K_t", "gear", "R_c", "r")}
    c = P["K_e"] * P["K_t"] * P["gear"] ** 2 / (P["R_c"] * P["r"] ** 2)
    np.testing.assert_allclose(res.trace["u"][2, 0] - res.trace["u"][0, 0], -c * (D.T @ qd0), rtol=1e-9)


def test_divergence_and_workspace(loop):
    T, K = 0.04, 400
    pose = np.array([0.0, 0.0, 0.0])
    runs = [Run(Kp=5.0, Kd=4.5, latency_steps=4), Run(Kp=60.0, Kd=2.0, latency_steps=4)]
    res = loop.simulate(_start(pose, [0.01, 0, 0]), _rest_reference(K, pose), runs, Ts=T, workspace=0.1)
    assert not res.diverged[0] and res.error_max[0, 0] == pytest.approx(0.01, rel=1e-9)
    assert res.diverged[1] and (res.left_workspace[1] or res.saturation_max[1] >= 1.0)
    assert res.constraint_max.max() < 1e-12


def test_seeds_and_chunks_do_not_change_results(loop):
    T, K = 0.04, 50
    pose = np.array([0.0, 0.0, 0.0])
    runs = [Run(Kp=5.0, Kd=4.5, sigma=SIGMA, seed=(9, i), latency_steps=2) for i in range(5)]
    a = loop.simulate(_start(pose, [0.0, 0, 0]), _rest_reference(K, pose), runs, Ts=T, chunk=5)
    b = loop.simulate(_start(pose, [0.0, 0, 0]), _rest_reference(K, pose), runs[::-1], Ts=T, chunk=2)
    np.testing.assert_array_equal(a.error_max, b.error_max[::-1])
    assert len(set(np.round(a.error_max[:, 0], 15))) == 5  # different seeds, different noise


def test_per_run_references(loop):
    T, K = 0.04, 40
    poses = [np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0])]
    refs = np.stack([_rest_reference(K, poses[0]), _rest_reference(K, poses[1]) + np.r_[0.01, 0, 0, np.zeros(6)]])
    res = loop.simulate(_start(poses[0], 0.0), refs, [Run(Kp=5.0, Kd=4.5)] * 2, Ts=T)
    assert res.error_max[0, 0] == 0.0 and res.error_max[1, 0] == pytest.approx(0.01)


def test_c_backend_equals_sx(homer, loop, tmp_path):
    c_loop = ClosedLoop(homer, max_latency_steps=4, law="pid", error_groups=((0, 1), (2,)), backend="c")
    T, K = 0.04, 80
    pose = np.array([0.3, -0.2, 0.4])
    runs = [Run(Kp=5.0, Kd=4.5, sigma=SIGMA, seed=1, latency_steps=3, latency_model=m, drive=d)
            for m, d in (("stamped", "force"), ("all_late", "voltage"))]
    a = loop.simulate(_start(pose, [0.01, 0, 0]), _rest_reference(K, pose), runs, Ts=T, trace=True)
    b = c_loop.simulate(_start(pose, [0.01, 0, 0]), _rest_reference(K, pose), runs, Ts=T, trace=True)
    np.testing.assert_allclose(a.trace["u"], b.trace["u"], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(a.final, b.final, rtol=1e-10, atol=1e-12)
    assert b.compile_info["path"].endswith(".so")


def test_compile_c_caches(tmp_path):
    import casadi as ca

    x = ca.SX.sym("x", 2)
    f = ca.Function("sq_test", [x], [ca.vertcat(x[0] * x[1], ca.sin(x[0]))])
    g, info = compile_c(f, tmp_path)
    g2, info2 = compile_c(f, tmp_path)
    assert not info["cached"] and info2["cached"] and info["path"] == info2["path"]
    np.testing.assert_allclose(np.asarray(g([0.3, 2.0])).ravel(), [0.6, np.sin(0.3)], rtol=1e-15)


# --------------------------------------------------------------------------- errors
def test_bad_inputs(homer, loop):
    ref = _rest_reference(10, (0.0, 0.0, 0.0))
    q0 = np.zeros(6)
    with pytest.raises(ValueError, match="reference"):
        loop.simulate(q0, ref[:, :8], [Run(Kp=1, Kd=1)], Ts=0.04)
    bad = ref.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        loop.simulate(q0, bad, [Run(Kp=1, Kd=1)], Ts=0.04)
    with pytest.raises(ValueError, match="max_latency_steps"):
        loop.simulate(q0, ref, [Run(Kp=1, Kd=1, latency_steps=9)], Ts=0.04)
    with pytest.raises(ValueError, match="latency_model"):
        Run(Kp=1, Kd=1, latency_model="late")
    with pytest.raises(ValueError, match="drive"):
        Run(Kp=1, Kd=1, drive="torque")
    with pytest.raises(ValueError, match="Kp"):
        loop.simulate(q0, ref, [Run(Kp=[1, 2], Kd=1)], Ts=0.04)
    with pytest.raises(ValueError, match="Ts"):
        loop.simulate(q0, ref, [Run(Kp=1, Kd=1)], Ts=-1.0)
    with pytest.raises(ValueError, match="q0"):
        loop.simulate(np.zeros(5), ref, [Run(Kp=1, Kd=1)], Ts=0.04)
    with pytest.raises(ValueError, match="law='pd'"):
        ClosedLoop(homer, law="pd", backend="sx").simulate(q0, ref, [Run(Kp=1, Kd=1, Ki=1)], Ts=0.04)
    with pytest.raises(ValueError, match="law"):
        ClosedLoop(homer, law="lqr", backend="sx")


def test_long_horizons_nest_the_mapaccum(loop):
    """Horizons beyond one chunk (and a remainder) give the step-by-step result."""

    T, K = 0.04, 2 * CHUNK + 37
    t = T * np.arange(K)
    ref = np.column_stack([0.02 * t, 0.01 * t, 0.03 * t, np.full(K, 0.02), np.full(K, 0.01), np.full(K, 0.03),
                           np.zeros((K, 3))])
    run = Run(Kp=5.0, Kd=4.5, Ki=0.01, latency_steps=2, sigma=SIGMA, seed=5)
    q0 = np.r_[0.005, 0.0, 0.0, 0.2, 0.4, -0.3]
    res = loop.simulate(q0, ref, [run], Ts=T, trace=True)
    py = loop.simulate_python(q0, ref, run, Ts=T)
    assert res.trace["e"].shape == (1, K, 3)
    np.testing.assert_allclose(res.trace["e"][0], py.extra["e"], atol=1e-12)
    np.testing.assert_allclose(res.final[0, :9], py.x[-1], atol=1e-12)
    assert res.error_max[0, 0] == pytest.approx(np.hypot(py.extra["e"][:, 0], py.extra["e"][:, 1]).max(), rel=1e-12)


def _chunk_runs(i: int) -> Run:
    """Runs that differ in plant, latency and noise, so a misplaced run would show."""
    return Run(Kp=5.0, Kd=4.5, sigma=SIGMA * (i % 3), seed=(7, i), latency_steps=i % 4,
               plant={"m1": 20.0 + i} if i % 2 else None)


def test_chunks_equal_one_simulate_call_in_process_and_on_dask(loop, tmp_path, dask_cluster):
    from runtime.parallel import Parallel

    T, K, n = 0.04, 30, 7
    ref, q0 = _rest_reference(K, POSE), _start(POSE, 0.02)
    a = loop.simulate(q0, ref, [_chunk_runs(i) for i in range(n)], Ts=T)
    b = loop.simulate_chunks(q0, ref, _chunk_runs, n, Ts=T, chunk_size=3,
                             parallel=Parallel(folder=tmp_path / "in", progress=False))
    assert b.final is None and len(list((tmp_path / "in" / "runs").glob("chunk-*.npz"))) == 3
    c = loop.simulate_chunks(q0, ref, _chunk_runs, n, Ts=T, chunk_size=2,
                             parallel=Parallel(dask_cluster, progress=False))
    for f in ("error_max", "rate_error_max", "constraint_max", "saturation_max", "saturated_fraction",
              "left_workspace", "diverged"):
        assert np.array_equal(getattr(a, f), getattr(b, f)) and np.array_equal(getattr(a, f), getattr(c, f)), f
    assert len(set(a.rate_error_max[:, 0])) == n  # every run differs: a misplaced one would show


def test_nested_mapaccum_equals_flat(homer):

    step = ConstrainedPlant(homer).step_function(0.04, 1)
    K = 2 * CHUNK + 5
    rng = np.random.default_rng(1)
    z0, U = np.r_[0.0, 0.0, 0.2, 0.5, -0.3, 1.1, 0.1, 0.0, 0.2], rng.normal(scale=5.0, size=(6, K))
    P = np.repeat(homer.params[:, None], K, axis=1)
    flat, nested = step.mapaccum("flat", K)(z0, U, P), mapaccum_nested(step, K)(z0, U, P)
    for a, b in zip(flat, nested):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _thread_counts(F: ca.Function) -> list[int]:
    """Columns each thread map inside ``F`` splits its call into (its threads per call)."""
    counts = []
    for g in [F, *F.find_functions()]:
        if g.class_name() == "ThreadMap":
            inner = g.get_function("f")
            counts.append(g.size2_in(0) // inner.size2_in(0))
    return counts


@pytest.mark.parametrize("n, threads, used", [(7, 2, 2), (8, 2, 2), (9, 3, 3), (7, 4, 4),
                                               (5, 1, 1), (2, 4, 2), (10, 4, 4), (9, 4, 3)])
def test_threaded_map_bounds_its_threads_and_equals_the_serial_map(n, threads, used):
    """Columns of several entries per run (as the closed loop's reference and noise), a
    reduced input, a remainder padded: the serial map's results, on at most ``threads``."""
    x, r = ca.SX.sym("x", 2, 3), ca.SX.sym("r", 3)
    f = ca.Function("f", [x, r], [ca.sin(x * r[0]) + r[1], ca.sum1(x) * r[2]])
    F = threaded_map(f, "runs", n, threads, reduce_in=[1])
    assert _thread_counts(F) == ([used] if used > 1 else [])
    # CasADi's own thread map starts one thread per column, whatever its option says
    assert _thread_counts(f.map("m", "thread", n, [1], [], {"max_num_threads": 2})) == [n]
    X, R = np.random.default_rng(n).normal(size=(2, 3 * n)), np.array([0.7, -0.2, 1.3])
    ref = f.map("m", "serial", n, [1], [])(X, R)
    for a, b in zip(F(X, R), ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="threads >= 1"):
        threaded_map(f, "runs", n, 0)


def test_one_hour_run_keeps_the_constraints(homer, tmp_path):
    """A simulated hour (90,000 periods of 40 ms, casters turning) keeps |A q'| below 1e-9."""
    plant = ConstrainedPlant(homer)
    z0 = np.r_[0.0, 0.0, 0.2, 0.5, -0.3, 1.1, 0.05, -0.02, 0.3]
    K = 90_000
    out = plant.rollout(z0, np.zeros((K, 6)), ASYM, Ts=0.04, substeps=4, backend="c", cache=tmp_path)
    assert out["t"][-1] == pytest.approx(3600.0)
    assert np.all(np.isfinite(out["z"])) and np.max(out["residual"]) < 1e-9
    E = out["energy"]
    assert np.max(np.abs(E - E[0])) / E[0] < 1e-5  # coasting: kinetic energy conserved up to RK4 error
