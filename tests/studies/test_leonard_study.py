"""Leonard study (runtime/studies/leonard.py) against the thesis and independent routes.

Independent routes: the thesis' closed forms in tests/oracles/leonard_thesis.py (SymPy, from the
printed equations), the printed transition matrix of Section 4.2.2.2, scipy's DARE per item
against the batched solver, and the nonlinear Monte Carlo against the linear Lyapunov
covariance.  Thesis numbers are asserted where they reproduce; where they do not, the test
pins the documented discrepancy so a silent change shows.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg

from runtime.report import Report
from runtime.studies import leonard as L
from runtime.studies.leonard import (
    BODY,
    DEFAULT,
    POS_A,
    POS_B,
    POS_S,
    Case,
    Leonard,
    MonteCarlo,
    Variant,
)
from runtime.studies.leonard import report as LR
from tests.oracles import leonard_thesis as lt

V = L.V_NOMINAL


@pytest.fixture(scope="module")
def st(leonard) -> Leonard:
    return Leonard(leonard)


@pytest.fixture(scope="module")
def table4_1(st) -> dict:
    c = np.linspace(0.0, BODY, 41)
    return {enc: st.kalman(c, POS_S, case=Case(encoders=enc)) for enc in (False, True)}


# ------------------------------------------------------------------ options
def test_variant_names_round_trip_and_validate():
    assert DEFAULT.name == ("ke=printed,process_noise=printed,encoder_noise=wheel,"
                            "estimator=predictor,covariance=posterior")
    v = Variant(ke="si", estimator="current")
    assert Variant.parse(v.name) == v and Variant.parse("ke=si") == Variant(ke="si")
    grid = Variant.grid("ke", "covariance")
    assert len(grid) == 4 and grid[0] == DEFAULT and len({g.name for g in grid}) == 4
    with pytest.raises(ValueError, match="encoder_noise"):
        Variant(encoder_noise="motor")
    with pytest.raises(ValueError, match="bad option"):
        Variant.parse("speed=fast")
    with pytest.raises(ValueError, match="unknown option"):
        Variant.grid("speed")
    with pytest.raises(ValueError, match="Ts must be"):
        Case(Ts=0.0)
    with pytest.raises(ValueError, match="resolution"):
        Case(resolution=float("nan"))


def test_bad_positions_and_options_raise(st):
    with pytest.raises(ValueError, match="finite"):
        st.params([0.0, np.nan], POS_S)
    with pytest.raises(ValueError, match="want"):
        st.kalman(0.0, POS_S, case=Case(), want="filtered")


# ------------------------------------------------------------------ models and noise
@pytest.mark.parametrize("variant", ["printed", "physical"])
@pytest.mark.parametrize("c, speed", [(0.0, V), (BODY, V), (0.3, -V)])
def test_process_noise_matches_eq_87_oracle(st, variant, c, speed):
    Ts = 0.5
    P = st.params(c, POS_S, V=speed, variant=Variant(process_noise=variant))
    over = {"V": speed, "L_A": POS_A - c, "L_B": POS_B - c}
    Gd = lt.numeric(lt.gamma_d(Ts, variant), over)
    T = lt.numeric(lt.point_transfer_matrix(), over)
    np.testing.assert_allclose(st.gamma_d(P, Ts, Variant(process_noise=variant))[0], Gd, rtol=1e-12)
    Q = T @ Gd @ np.diag(L.SIGMA_THETA**2) @ Gd.T @ T.T
    np.testing.assert_allclose(st.process_noise(P, Ts, Variant(process_noise=variant))[0], Q,
                               rtol=1e-12, atol=1e-15)


def test_discrete_torque_model_matches_printed_transition_matrix(st):
    # Section 4.2.2.2 prints Phi = expm(F Ts) in closed form.
    Ts, c = 0.5, 0.2
    P = st.params(c, POS_S)
    Phi, _ = st.discrete(P, Ts, motor=False)
    a = lt.numeric(lt.alpha(), {"V": V, "L_A": POS_A - c, "L_B": POS_B - c})
    e, LA = np.exp(a * Ts), POS_A - c
    expect = np.eye(5)
    expect[1, 1] = e
    expect[2, 1] = -LA * (e - 1) / a + V * (e - 1 - a * Ts) / a**2
    expect[2, 4] = V * Ts
    expect[3, 0] = Ts
    expect[4, 1] = (e - 1) / a
    np.testing.assert_allclose(Phi[0], expect, rtol=1e-12, atol=1e-14)


def test_encoder_noise_options(st):
    P = st.params(0.0, POS_S)
    H_w, R_w = st.sensors(P, Case(encoders=True), Variant(encoder_noise="wheel"))
    H_s, R_s = st.sensors(P, Case(encoders=True), Variant(encoder_noise="shaft"))
    N = st.model.param("N")
    np.testing.assert_allclose(H_s[0, 2:], N * H_w[0, 2:])
    np.testing.assert_allclose(R_w, R_s)
    assert R_w[2, 2] == pytest.approx((3 * 2 * np.pi / (1000 * 0.5)) ** 2)   # Section 4.1.1
    H_g, R_g = st.sensors(P, Case(encoders=False))
    assert H_g.shape == (1, 2, 5) and R_g.shape == (2, 2)


def test_batched_kalman_matches_scipy_dare_per_item(st):
    c = np.array([0.0, 0.3, BODY])
    s = np.array([0.1, POS_S, 0.7])
    case = Case(motor=True, encoders=True)
    sw = st.kalman(c, s, case=case)
    P = st.params(c, s)
    Phi, _ = st.discrete(P, case.Ts, True)
    H, Rm = st.sensors(P, case)
    Q = st.process_noise(P, case.Ts)
    for k in range(3):
        Pp = scipy.linalg.solve_discrete_are(Phi[k].T, H[k].T, Q[k], Rm)
        post = Pp - Pp @ H[k].T @ np.linalg.solve(Rm + H[k] @ Pp @ H[k].T, H[k] @ Pp)   # eq. 88
        np.testing.assert_allclose(sw.std[k], np.sqrt(np.diag(post)), rtol=1e-7)


# ------------------------------------------------------------------ Table 4.1
TABLE4_1 = {  # (encoders, state, min/max): printed value
    (False, "xdot", "min"): 0.2205, (False, "xdot", "max"): 0.3252, (False, "ydot", "max"): 0.0572,
    (False, "phidot", "max"): 0.1289, (False, "x", "min"): 0.02, (False, "x", "max"): 0.0305,
    (False, "y", "max"): 0.0183, (False, "phi", "max"): 0.0566,
    (True, "xdot", "min"): 0.0878, (True, "xdot", "max"): 0.0953, (True, "ydot", "max"): 0.003146,
    (True, "phidot", "max"): 0.009232, (True, "x", "min"): 0.0185, (True, "x", "max"): 0.0222,
    (True, "phi", "max"): 0.0206,
}


@pytest.mark.parametrize("key", sorted(TABLE4_1, key=str))
def test_table4_1_default_variant_reproduces(table4_1, key):
    enc, state, mm = key
    values = table4_1[enc][state]
    ours = values.min() if mm == "min" else values.max()
    assert ours == pytest.approx(TABLE4_1[key], rel=0.02)


def test_table4_1_y_with_encoders_does_not_reproduce(table4_1):
    # Documented in the report: no option reaches 0.007363 m (ours 0.00529 m).
    assert table4_1[True]["y"].max() == pytest.approx(0.00529, rel=0.01)


def test_table4_1_improvement_rates(table4_1):
    mean = lambda enc, st_: np.mean([table4_1[enc][st_].min(), table4_1[enc][st_].max()])
    for state, printed in (("ydot", 94.50), ("phidot", 92.84), ("x", 19.41), ("phi", 63.60)):
        rate = 100 * (1 - mean(True, state) / mean(False, state))
        assert rate == pytest.approx(printed, rel=0.02), state


# ------------------------------------------------------------------ observability
@pytest.mark.parametrize("forward", [True, False])
def test_unobservability_point_0_8297(st, forward):
    drops = st.observability_drops(case=Case(motor=False, forward=forward))
    assert len(drops) == 1
    assert drops[0] == pytest.approx(0.8297, abs=1e-4)                     # eq. 92 as printed
    closed = lt.numeric(lt.unobservable_antenna(), {"V": V if forward else -V})
    assert drops[0] == pytest.approx(closed, abs=1e-9)


def test_motor_model_observability_loss_erratum_L7(st):
    fwd = st.observability_drops(case=Case(motor=True))
    assert len(fwd) == 1 and 0.0 < fwd[0] < BODY                           # on the body
    assert fwd[0] == pytest.approx(lt.numeric(lt.unobservable_antenna(motor=True), {"V": V}), abs=1e-9)
    assert st.observability_drops(case=Case(motor=True), discrete=True)[0] == pytest.approx(fwd[0], abs=1e-8)
    bwd = st.observability_drops(case=Case(motor=True, forward=False))
    assert len(bwd) == 1 and bwd[0] < 0.0                                  # behind the body


def test_poles_signs_and_k_e_erratum(st):
    F_fwd, _ = st.continuous(st.params(0.0, POS_S), motor=True)
    F_bwd, _ = st.continuous(st.params(0.0, POS_S, V=-V), motor=True)
    F_si, _ = st.continuous(st.params(0.0, POS_S, V=-V, variant=Variant(ke="si")), motor=True)
    assert F_fwd[0, 0, 0] < 0 and F_fwd[0, 1, 1] < 0 and F_bwd[0, 1, 1] < 0
    assert F_si[0, 1, 1] > 0          # erratum L1: backward motion unstable with k_E in SI
    expect = lt.numeric(lt.alpha_p(), {"V": -V, "k_E": L.K_E_SI})
    assert F_si[0, 1, 1] == pytest.approx(expect, rel=1e-10)


# ------------------------------------------------------------------ sweeps
def test_optimal_antenna_forward_torque_model(st):
    b = LR._Builder(st, LR._Grids.make(True), Report("leonard", "t"))
    cross, argmin, env = b.optimal_antenna(Case(motor=False))
    assert cross == pytest.approx(0.4, rel=0.10)        # Section 4.2.3: 'abscissa 0.4m'
    assert abs(argmin - cross) < BODY / 40 + 1e-9
    assert env[0] == pytest.approx(0.07, rel=0.10)      # S in the back: ~7 cm
    assert np.interp(POS_S, b.s, env) == pytest.approx(0.04, rel=0.10)   # middle: ~4 cm


def test_fig4_6_and_4_7(st):
    s = np.linspace(0.0, BODY, 41)
    x = st.kalman(0.0, s, case=Case(motor=False))["x"]
    assert x.max() < 0.1 and x.min() == pytest.approx(0.02, rel=0.02)
    s_fine = np.linspace(0.7, 1.0, 301)
    sw = st.kalman(0.0, s_fine, case=Case(motor=False, forward=False))
    peak = s_fine[np.argmax(np.where(sw.failed, np.inf, sw["x"]))]
    assert peak == pytest.approx(0.8297, abs=2e-3)


# ------------------------------------------------------------------ closed loop
@pytest.fixture(scope="module")
def loop(st) -> dict:
    c = np.array([0.0, POS_S, BODY])
    return {(Ts, form): st.closed_loop(c, case=Case(encoders=True, Ts=Ts),
                                       variant=DEFAULT.replace(estimator=form))
            for Ts in (0.5, 0.2) for form in ("predictor", "current")}


@pytest.mark.parametrize("Ts, state, printed", [
    (0.5, "ydot", 0.3045), (0.5, "y", 0.4397), (0.5, "phi", 0.301),
    (0.2, "ydot", 0.1336), (0.2, "y", 0.1707), (0.2, "phi", 0.092)])
def test_table4_2_cells_that_reproduce(loop, Ts, state, printed):
    assert loop[(Ts, "predictor")][state].max() == pytest.approx(printed, rel=0.05)


def test_table4_2_cross_track_below_10_cm_at_0_2_s(loop):
    # "Taking Ts = 0.2 s results in an average cross track error less than 10 cm": holds with
    # the current-estimate regulator, not with the predictor (the report shows both).
    assert loop[(0.2, "current")]["x"].max() < 0.1
    assert loop[(0.2, "predictor")]["x"].min() > 0.1
    assert loop[(0.5, "current")]["x"].mean() == pytest.approx(0.4, rel=0.10)   # 'about 40 cm'


# ------------------------------------------------------------------ nonlinear Monte Carlo
def test_monte_carlo_step_linearizes_to_the_discrete_model(st):
    case = Case(encoders=True, Ts=0.2)
    mc = MonteCarlo(st, case, jit=False)
    cfg, d = mc.config(0.0)
    z = np.zeros(10)
    z[:5] = 1e-4 * np.array([1.0, -2.0, 3.0, 1.0, -1.0])
    z[5:] = 1e-4 * np.array([0.5, 1.0, -1.0, 2.0, 0.5])
    zn, du = mc.step_function()(z, np.zeros(6), cfg)
    lin_u = -d["K"] @ z[5:]
    lin_x = d["Phi"] @ z[:5] + d["Gamma"] @ lin_u
    np.testing.assert_allclose(np.asarray(du).ravel(), lin_u, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(zn).ravel()[:5], lin_x, atol=1e-3 * np.abs(lin_x).max())
    # the nominal voltage holds the speed: zero state, zero noise stays at zero
    zn0, _ = mc.step_function()(np.zeros(10), np.zeros(6), cfg)
    assert np.abs(np.asarray(zn0)).max() < 1e-9


def test_monte_carlo_small_noise_matches_lyapunov(st, loop):
    mc = MonteCarlo(st, Case(encoders=True, Ts=0.2), jit=False)
    r = mc.run([0.0], n_runs=64, n_steps=320, burn_in=120, noise_scale=0.01, seed=1)
    lyap = loop[(0.2, "predictor")].std[0]
    for state in ("ydot", "phidot", "x", "y", "phi"):
        i = L.IX[state]
        assert r["std"][0, i] / 0.01 == pytest.approx(lyap[i], rel=0.08), state


def test_monte_carlo_cross_track_below_10_cm_current_estimator(st):
    # Fig. 4.25: "the cross track standard deviation remains below 10cm" (nonlinear plant).
    mc = MonteCarlo(st, Case(encoders=True, Ts=0.2), DEFAULT.replace(estimator="current"), jit=False)
    r = mc.run([POS_S], n_runs=64, n_steps=320, burn_in=120, seed=2)
    assert r["std"][0, L.IX["x"]] < 0.09
    assert r["u0"][0] == pytest.approx(np.full(2, 151.24), rel=1e-3)   # back-EMF, k_E printed


def test_monte_carlo_statistics_leave_out_spun_out_runs():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(5, 2, 6, 40)) * 0.1
    X[4, 0, 2, 30] = 2.0            # C 0, run 2 turned beyond 90 deg
    X[0, 1, 4, 10] = np.nan         # C 1, run 4 not finite
    r = MonteCarlo.statistics(X, burn_in=5)
    assert list(r["diverged"]) == [1, 1]
    for k, bad in ((0, 2), (1, 4)):
        ok = np.delete(X[:, k], bad, axis=1)[..., 5:]            # (5, runs, steps)
        var = ok.var(axis=1, ddof=1).mean(axis=-1)                # about the ensemble mean
        np.testing.assert_allclose(r["std"][k], np.sqrt(var), rtol=1e-12)
        np.testing.assert_allclose(r["mean"][k], ok.mean(axis=(1, 2)), rtol=1e-12)
        np.testing.assert_allclose(r["rms"][k], np.sqrt((ok**2).mean(axis=(1, 2))), rtol=1e-12)


def test_monte_carlo_limit_clips_and_draws_are_the_rollouts(st):
    mc = MonteCarlo(st, Case(encoders=False, Ts=0.2), jit=False, limit=5.0)
    X, DU, (d,) = mc.simulate([0.0], n_runs=2, n_steps=30, seed=4)
    assert np.abs(DU).max() == pytest.approx(5.0)           # full noise: the clip binds
    # the same period by hand from the public pieces and the same draws
    E = mc.draws(2, 30, seed=4)
    cfg, _ = mc.config(0.0)
    plant, meas = mc.plant_function(), mc.measurement_function()
    x, xh = np.zeros(5), np.zeros(5)
    for k in range(30):
        y = np.asarray(meas(x, E[2:, 30 + k], cfg)).ravel()
        du = np.clip(-d["K"] @ xh, -5.0, 5.0)
        xh = d["Phi"] @ xh + d["Gamma"] @ du + d["L"] @ (y - d["H"] @ xh)
        x = np.asarray(plant(x, du, E[:2, 30 + k], cfg)).ravel()
        np.testing.assert_allclose(x, X[:, 0, 1, k], atol=1e-12)
    with pytest.raises(ValueError, match="limit"):
        MonteCarlo(st, Case(Ts=0.2), limit=-1.0)


def test_monte_carlo_rejects_bad_input(st):
    with pytest.raises(ValueError, match="motor"):
        MonteCarlo(st, Case(motor=False))
    mc = MonteCarlo(st, Case(encoders=True, Ts=0.2), jit=False)
    with pytest.raises(ValueError, match="burn_in"):
        mc.run([0.0], n_runs=4, n_steps=10, burn_in=10)
    with pytest.raises(ValueError, match="noise_scale"):
        mc.run([0.0], n_runs=4, n_steps=10, burn_in=1, noise_scale=float("nan"))


# ------------------------------------------------------------------ report parts and CLI
def test_cli_ahp_part_writes_report(tmp_path, capsys):
    from runtime.cli import main

    assert main(["report", "leonard", "--quick", "--only", "ahp", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "report.json").read_text())
    assert doc["model"] == "leonard" and (tmp_path / "report.md").exists()
    by = {e["id"]: e for e in doc["entries"]}
    assert by["ahp.differential"]["values"]["synthesis=raw"] == pytest.approx(0.676, abs=5e-4)
    assert by["ahp.car_like"]["values"]["synthesis=raw"] == pytest.approx(0.324, abs=5e-4)
    assert by["ahp.car_like"]["values"]["synthesis=distributive"] == pytest.approx(0.303, abs=5e-4)
    assert all(e["verdict"] == "reproduced" for e in doc["entries"])
    assert "ahp.differential" in capsys.readouterr().out


def test_structure_part_verdicts(tmp_path):
    rep = L.run_report(tmp_path, quick=True, only="structure")
    by = {e.id: e for e in rep.entries}
    assert by["singularity.L_S"].ours() == pytest.approx(0.8297, abs=1e-4)
    assert by["singularity.L_S"].verdict == "reproduced"
    loss = by["observability_loss.motor_gps.forward"]
    # the claim 'fully observable': no rank drop with the antenna on the body; one at S = 0.4321 m
    assert loss.verdict == "differs" and loss.ours() == 1 and "`ke=printed`: 0.4321" in loss.note
    assert loss.values[Variant(ke="si").name] == 1 and "`ke=si`: 0.6933" in loss.note
    back = by["observability_loss.motor_gps.backward"]   # the drop lies behind the body
    assert back.verdict == "reproduced" and back.ours() == 0 and "`ke=printed`: -0.6407" in back.note
    assert by["poles.motors.alpha_prime.backward"].values[Variant(ke="si").name] > 0
    assert by["poles.motors.alpha_prime.backward_C21_H_400"].verdict == "not reproducible"
    assert (tmp_path / "fig4_11.png").exists() and (tmp_path / "fig4_18.png").exists()


def test_run_report_rejects_unknown_part(tmp_path):
    with pytest.raises(ValueError, match="only must be one of"):
        L.run_report(tmp_path, quick=True, only="everything")


@pytest.mark.slow
def test_quick_report_end_to_end(tmp_path):
    rep = L.run_report(tmp_path, quick=True)
    doc = json.loads((tmp_path / "report.json").read_text())
    ids = {e["id"]: e for e in doc["entries"]}
    for key in ("table4_1.no_encoders.x.min", "table4_1.encoders.phi.max", "table4_2.ts0_2.x.max",
                "singularity.L_S", "optimal_S.forward", "observability_loss.motor_gps.forward",
                "fig4_25.ts0_2.x", "ahp.differential"):
        assert key in ids, key
    for e in doc["entries"]:
        assert e["default"] in e["values"]
        assert e["verdict"] in ("reproduced", "differs", "not reproducible")
        if e["verdict"] == "not reproducible":
            assert e["reason"]
    assert ids["table4_2.ts0_2.xdot.max"]["verdict"] == "not reproducible"    # erratum L6
    # the filter's encoder reading was chosen by fitting Table 4.1: its reproductions are not independent
    # and so are those of the loop that reuses that reading (Table 4.2) and of the AHP's overall scores
    assert ids["table4_1.encoders.phi.max"]["count"] == "reproduced (fitted)"
    assert ids["table4_2.ts0_2.phi.max"]["count"] == "reproduced (fitted)"
    assert ids["table4_2.ts0_2.x.max"]["fitted_by"] == ["encoder_noise=wheel"]
    assert ids["ahp.car_like"]["fitted_by"] == ["synthesis=raw"]
    assert ids["optimal_S.forward"]["count"] == "reproduced (independent)"
    # Fig. 4.25 is scored on the LQG loop's declared variant (the predictor), as an error about zero
    fig = ids["fig4_25.ts0_2.x"]
    assert fig["computation"] == ids["table4_2.ts0_2.x.max"]["computation"] == "lqg_loop"
    assert fig["verdict"] == "differs" and "RMS cross-track error about zero" in fig["note"]
    assert len(doc["figures"]) >= 15 and all((tmp_path / f["file"]).exists() for f in doc["figures"])
    assert sum(rep.counts().values()) == len(rep.entries)


def test_monte_carlo_chunks_equal_one_batch_and_any_executor(st, dask_cluster):
    from runtime.parallel import Parallel

    mc = MonteCarlo(st, Case(encoders=True, Ts=0.2), jit=False)
    c, n, T, b = [0.0, POS_S], 9, 40, 10
    X, DU, _ = mc.simulate(c, n_runs=n, n_steps=T, seed=3)   # the same draws in one call
    ref = MonteCarlo.statistics(X, b)
    one = mc.run(c, n_runs=n, n_steps=T, burn_in=b, seed=3, chunk_size=4)
    for key in ("std", "mean", "rms", "x_std_t"):
        np.testing.assert_allclose(one[key], ref[key], rtol=1e-12, atol=1e-15)
    assert np.array_equal(one["diverged"], ref["diverged"])
    np.testing.assert_array_equal(one["x_traj"], X[L.IX["x"], :, :5])
    u_rms = [np.sqrt(np.mean(DU[:, k][:, ref["keep"][k], b:] ** 2)) for k in range(2)]
    np.testing.assert_allclose(one["u_rms"], u_rms, rtol=1e-12)
    two = mc.run(c, n_runs=n, n_steps=T, burn_in=b, seed=3, chunk_size=4,
                 parallel=Parallel(dask_cluster, progress=False))
    for key in ("std", "mean", "rms", "x_std_t", "u_rms", "diverged", "x_traj"):
        assert np.array_equal(one[key], two[key]), key


def test_kalman_sweep_in_blocks_equals_one_batch_on_any_executor(st, dask_cluster, monkeypatch, tmp_path):
    from runtime.parallel import Parallel
    from runtime.studies.leonard import navigation

    monkeypatch.setattr(navigation, "SWEEP_CHUNK", 20)
    c, s = np.linspace(0.0, BODY, 9)[:, None], np.linspace(0.0, BODY, 7)[None, :]
    case = Case(motor=False)
    whole = st.kalman(c, s, case=case)
    local = st.kalman(c, s, case=case, parallel=Parallel(folder=tmp_path, progress=False))
    assert len(list(tmp_path.glob("kalman-*/chunk-*.npz"))) == 4   # 63 points in blocks of 20
    np.testing.assert_allclose(local.std, whole.std, rtol=1e-12)
    assert np.array_equal(local.failed, whole.failed)
    far = st.kalman(c, s, case=case, parallel=Parallel(dask_cluster, progress=False))
    assert np.array_equal(far.std, local.std) and np.array_equal(far.xdot, local.xdot)


def test_singularity_is_the_scans_drop_not_the_one_nearest_the_answer(tmp_path, monkeypatch):
    """With two rank drops in the scan, none is picked (the thesis' 0.8297 m must not choose)."""
    monkeypatch.setattr(L.Leonard, "observability_drops", lambda self, *a, **kw: [0.5, 0.8297])
    rep = L.run_report(tmp_path, quick=True, only="structure")
    e = {x.id: x for x in rep.entries}["singularity.L_S"]
    assert e.ours() is None and e.verdict == "differs" and "2 drops in the scan: 0.5000, 0.8297" in e.note
