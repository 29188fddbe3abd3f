"""runtime.studies.homer: the Ziegler-Nichols helpers against closed forms, the study's set-up
against the thesis file and the generated constraints, and the report's layout."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from runtime.closed_loop import Results, Run
from runtime.studies import homer as H
from runtime.studies.homer import setup as HS

ROW_KEYS = {"latency_s", "noise_scale", "mass_scale", "runs", "position_max_m_mean", "position_max_m_std",
            "orientation_max_rad_mean", "orientation_max_rad_std", "diverged"}


@pytest.fixture(scope="module")
def study():
    return H.HomerStudy(backend="sx")


# --------------------------------------------------------------------------- helpers
@pytest.mark.parametrize("sigma", [-0.5, 0.2])
def test_growth_rate_and_period_of_a_damped_cosine(sigma):
    t = np.arange(0.0, 12.0, 0.02)
    w = 9.0
    e = 0.3 + 1e-3 * np.exp(sigma * t) * np.cos(w * t + 0.4)
    assert H.growth_rate(t, e) == pytest.approx(sigma, abs=0.02)
    assert H.oscillation_period(t, e) == pytest.approx(2 * np.pi / w, rel=5e-3)


def test_growth_rate_edge_cases():
    t = np.linspace(0.0, 5.0, 251)
    assert math.isnan(H.growth_rate(t, np.exp(-t)))          # no oscillation
    assert H.growth_rate(t, np.r_[np.ones(250), np.nan]) == math.inf
    assert math.isnan(H.oscillation_period(t, t))


def test_ultimate_gain_finds_the_sign_change():
    calls = []

    def rate(g):
        calls.append(len(g))
        return (np.asarray(g) - 37.0) / 10.0

    K, g0, r0 = H.ultimate_gain(rate, 5.0, 500.0, n=12, rounds=2)
    assert K == pytest.approx(37.0, rel=1e-9)
    assert len(g0) == 12 and calls == [12, 10, 10]
    assert H.ultimate_gain(lambda g: np.ones(len(g)), 5.0, 500.0)[0] is None     # unstable at once
    assert H.ultimate_gain(lambda g: -np.ones(len(g)), 5.0, 500.0)[0] is None    # never unstable
    nan_low = H.ultimate_gain(lambda g: np.where(np.asarray(g) < 20, np.nan, np.asarray(g) - 50.0), 5.0, 500.0)[0]
    assert nan_low == pytest.approx(50.0, rel=1e-9)  # no oscillation counts as stable


def test_proportional_loop_is_a_sampled_double_integrator(study):
    """Force drive, K_D = 0: the offset oscillates with growth ln(1 + K_P T^2 / 2) / (2 T)."""
    T, K = 0.02, 400
    pose = np.array([0.0, 0.0, 0.0])
    q0 = np.r_[pose + [0.005, 0.0, 0.0], np.pi, np.pi, np.pi]  # casters trailing the correction (-x)
    ref = np.tile(np.r_[pose, np.zeros(6)], (K, 1))
    gains = (20.0, 60.0)
    res = study.loop.simulate(q0, ref, [Run(Kp=g, Kd=0.0) for g in gains], Ts=T, trace=True, workspace=1.0)
    for i, g in enumerate(gains):
        rate = H.growth_rate(res.trace["t"], res.trace["e"][i, :, 0])
        assert rate == pytest.approx(math.log1p(g * T * T / 2) / (2 * T), rel=0.02)
        assert H.oscillation_period(res.trace["t"], res.trace["e"][i, :, 0]) == pytest.approx(
            2 * np.pi / math.sqrt(g), rel=0.01)


# --------------------------------------------------------------------------- set-up
def test_constants_from_the_thesis_file(study):
    np.testing.assert_allclose(study.sigma, [3e-4, 3e-4, math.radians(0.0167), 1.5e-4, 1.5e-4,
                                             math.radians(0.0083)], rtol=1e-6)
    assert study.gains_table3(0.0) == (10.0, 10.0) and study.gains_table3(0.24) == (5.0, 4.5)
    g = study.gains_pid()
    np.testing.assert_array_equal(g["Kp"], [53, 53, 66])
    np.testing.assert_array_equal(g["Ki"], [3.5, 3.5, 4.4])
    assert study.scaled(1.2)["I"] == pytest.approx(1.2 * study.model.param("I"))


def test_start_aligns_the_casters(study):
    """Trailing casters: the pivot's lateral velocity is zero, A(q) [a; -alpha 1] = 0, c1 . v_P > 0."""
    traj = study.circle(1.5, 1.0, 0.04)
    q0, a = study.start(traj), traj.q1dd[0]
    A = study.model.constraint_matrix(q0)
    np.testing.assert_allclose(A @ np.r_[a, -a[2] * np.ones(3)], 0.0, atol=1e-15)
    c1 = np.column_stack([np.cos(q0[2] + q0[3:]), np.sin(q0[2] + q0[3:])])
    assert np.all(c1 @ a[:2] > 0)  # no rotation at the start of the circle: v_P along a


def test_robustness_runs_and_rows(study):
    combos, n = H.robustness_grid(quick=False)
    assert len(combos) == 30 and n == 100
    assert {c.mass for c in combos} == {0.8, 0.9, 1.0, 1.1, 1.2} and {c.noise for c in combos} == {0.0, 1.0, 2.0}
    runs = H.robustness_runs(study, combos[:2] + combos[-1:], 3)
    assert [r.latency_steps for r in runs] == [0] * 6 + [6] * 3
    assert runs[-1].Kp == 5.0 and runs[-1].Kd == 4.5 and runs[0].Kp == 10.0
    np.testing.assert_allclose(runs[-1].sigma, 2.0 * study.sigma)
    assert len({r.seed for r in runs}) == len(runs)
    err = np.arange(18, dtype=float).reshape(9, 2)
    fake = Results(err, err, np.zeros(9), np.zeros(9), np.zeros(9), np.zeros(9, bool),
                   np.array([0, 0, 1, 0, 0, 0, 0, 0, 0], bool), np.zeros((9, 1)))
    rows = H.robustness_rows(combos[:2] + combos[-1:], 3, fake)
    assert all(set(r) == ROW_KEYS for r in rows)
    assert rows[0]["position_max_m_mean"] == 2.0 and rows[0]["orientation_max_rad_std"] == pytest.approx(2.0)
    assert [r["diverged"] for r in rows] == [1, 0, 0] and rows[2]["latency_s"] == 0.24


# --------------------------------------------------------------------------- report
def test_report_part_writes_json(tmp_path):
    rep = H.run_report(tmp_path, quick=True, only="pid")
    doc = json.loads((tmp_path / "report.json").read_text())
    assert doc["robustness"] == [] and doc["model"] == "homer"
    ids = {e["id"] for e in doc["entries"]}
    thesis = json.loads(HS.THESIS_FILE.read_text())
    assert ids <= {e["id"] for e in thesis["entries"]}
    assert {"homer.fig14.pid_over_pd.position", "homer.pid.position_error.max"} <= ids
    for e in doc["entries"]:
        assert e["default"] in e["values"] and e["count"] in ("reproduced (independent)", "reproduced (fitted)",
                                                              "differs", "not reproducible", "holds", "fails")
    assert (tmp_path / "fig14_17.png").stat().st_size > 0
    assert rep.meta["only"] == "pid"
    with pytest.raises(ValueError, match="only"):
        H.run_report(tmp_path, quick=True, only="nope")


@pytest.mark.slow
def test_quick_report_end_to_end(tmp_path):
    H.run_report(tmp_path, quick=True)
    doc = json.loads((tmp_path / "report.json").read_text())
    assert len(doc["robustness"]) == 30 and all(set(r) == ROW_KEYS for r in doc["robustness"])
    assert {f["file"] for f in doc["figures"]} >= {"fig5.png", "fig6.png", "tuning.png", "fig20.png", "fig21.png"}
    drift = doc["meta"]["drift"]
    assert drift["closed_loop_constraint_max"] < 1e-9 and drift["coasting_energy_rel_drift"] < 1e-6


def test_robustness_runs_by_index_and_the_total_over_the_table(study):
    combos, _ = H.robustness_grid(quick=True)
    runs = H.robustness_runs(study, combos, 3)
    for i in (0, 4, 89):
        a, b = H.robustness_run(study, combos, 3, i), runs[i]
        assert (a.seed, a.plant, a.latency_steps, a.Kp) == (b.seed, b.plant, b.latency_steps, b.Kp)
        assert np.array_equal(a.sigma, b.sigma)
    assert runs[4].seed == (0, 1, 1) and runs[4].plant == study.scaled(combos[1].mass)
    assert H.runs_per_combination(None, combos, 7) == 7 and H.runs_per_combination(60, combos, 7) == 2
    for bad in (31, 0, 45):
        with pytest.raises(ValueError, match="multiple of 30"):
            H.runs_per_combination(bad, combos, 7)
    with pytest.raises(IndexError):
        H.robustness_run(study, combos, 3, 90)


def test_robustness_chunks_on_two_workers_equal_the_in_process_table(study, dask_cluster):
    from runtime.parallel import Parallel

    T, n = 0.04, 2
    combos = [H.Combination(lat, 2.0, m) for lat in (0.0, 0.24) for m in (0.8, 1.2)]
    traj = study.circle(1.5, 1.0, T, horizon=1.0)
    run_at = lambda i: H.robustness_run(study, combos, n, i, T)  # noqa: E731
    ref = study.simulate(traj, [run_at(i) for i in range(len(combos) * n)], T)
    far = study.simulate_chunks(traj, run_at, len(combos) * n, T, parallel=Parallel(dask_cluster, progress=False))
    assert H.robustness_rows(combos, n, far) == H.robustness_rows(combos, n, ref)
