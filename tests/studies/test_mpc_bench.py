"""The MPC bench (runtime.studies.mpc.bench): JSON schema and equal closed loops; never timings."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg

from runtime.studies.mpc import bench as B

KEYS = {"N", "ours_median_s", "ours_p95_s", "casadi_osqp_median_s", "do_mpc_median_s",
        "max_trajectory_difference"}


def test_main_writes_schema_and_routes_agree(tmp_path, capsys):
    out = tmp_path / "bench.json"
    argv = ["--horizons", "6", "--steps", "6", "--repeat", "1", "--no-jit", "--json",
            str(out)]
    if not B.do_mpc_available():
        argv.append("--no-do-mpc")
    assert B.main(argv) == 0
    rows = json.loads(out.read_text())
    assert isinstance(rows, list) and len(rows) == 1
    row = rows[0]
    assert KEYS <= set(row) and row["N"] == 6
    for k in KEYS - {"N", "do_mpc_median_s"}:
        assert isinstance(row[k], float) and np.isfinite(row[k]) and row[k] >= 0
    assert row["failures"]["ours"] == 0 and row["failures"]["casadi_osqp"] == 0
    # the same QP solved three ways: the closed loops agree to the solvers' tolerance
    assert row["max_trajectory_difference"] < 1e-3
    assert row["diff_casadi_osqp"] < 1e-3
    if B.do_mpc_available():
        assert row["do_mpc_median_s"] > 0 and row["diff_do_mpc"] < 1e-3
    else:
        assert row["do_mpc_median_s"] is None
        assert "do-mpc skipped" in capsys.readouterr().out
    assert row["u_limit_active_steps"] >= 1  # the +-24 V limits bind, so the QP is not trivial


def test_problem_is_the_thesis_lqr_setting():
    p = B.leonard_problem()
    assert p.Ts == 0.2 and p.u_max == 24.0
    np.testing.assert_array_equal(np.diag(p.Q), [0, 50, 400, 0.01, 100])
    # P solves the DARE of (Phi, Gamma, Q, R)
    A, G, Q, R, P = p.Phi, p.Gamma, p.Q, p.R, p.P
    res = A.T @ P @ A - P - A.T @ P @ G @ np.linalg.solve(R + G.T @ P @ G, G.T @ P @ A) + Q
    assert np.abs(res).max() < 1e-9 * np.abs(P).max()
    np.testing.assert_allclose(A, scipy.linalg.expm(p.F * p.Ts), atol=1e-12)


def test_bad_arguments_exit():
    with pytest.raises(SystemExit):
        B.main(["--steps", "1", "--no-do-mpc"])
    with pytest.raises(ValueError, match="x0"):
        B.leonard_problem(x0=[0.0, np.nan, 0.0, 0.0, 0.0])
