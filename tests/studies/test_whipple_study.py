"""The Whipple study: the nonlinear generated model simulated, and the report's numbers."""

from __future__ import annotations

import json

import numpy as np
import pytest

import runtime
from runtime.studies import whipple as study


@pytest.fixture(scope="module")
def bike():
    return runtime.load("whipple")


@pytest.fixture(scope="module")
def runs(bike):
    return {5.0: study.lean_run(bike, 5.0, duration=6.0, lean_rate=0.5),
            3.0: study.lean_run(bike, 3.0, duration=2.5, lean_rate=0.05),
            "coast": study.lean_run(bike, 5.0, duration=6.0, lean_rate=0.0)}


def test_self_stable_at_5_and_weave_unstable_at_3(runs):
    assert study.envelope_ratio(runs[5.0]) < 0.2  # the weave decays (real part -0.78/s at 5 m/s)
    assert study.envelope_ratio(runs[3.0]) > 3.0  # and grows at 3 m/s (+1.7/s)


def test_constraint_residuals_stay_below_1e_9(runs):
    for r in runs.values():
        assert np.all(np.isfinite(r["holonomic"])) and r["holonomic"].max() < 1e-9
        assert r["nonholonomic"].max() < 1e-9


def test_energy_is_conserved_when_coasting(runs):
    for key in (5.0, "coast"):
        e = runs[key]["energy"]
        assert np.max(np.abs(e - e[0])) / abs(e[0]) < 1e-9
    # a real check: the kick carries kinetic energy, and an upright coast keeps its speed
    assert runs[5.0]["energy"][0] > runs["coast"]["energy"][0]
    x = runs["coast"]["q"][:, 0]
    assert (x[-1] - x[0]) / (runs["coast"]["t"][-1]) == pytest.approx(5.0, rel=1e-9)


def test_stability_bounds_from_the_generated_linear_model(bike):
    weave, capsize = study.stability_bounds(bike)
    assert weave == pytest.approx(4.292382536, rel=1e-8) and capsize == pytest.approx(6.024262015, rel=1e-8)


def test_report_matrices_part(tmp_path):
    study.run_report(tmp_path, quick=True, only="matrices")
    doc = json.loads((tmp_path / "report.json").read_text())
    assert len(doc["entries"]) == 16 and all(e["verdict"] == "reproduced" for e in doc["entries"])
    assert "| M | 12 | 2.3194133220871 |" in (tmp_path / "report.md").read_text()


def test_report_rejects_unknown_part(tmp_path):
    with pytest.raises(ValueError, match="only must be one of"):
        study.run_report(tmp_path, only="nope")
