"""runtime.plot: labels from the manifest's names and units, figures drawn (Agg), caller's axes used."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

import runtime
import runtime.plot
from runtime.closed_loop import ClosedLoopRun


def fake_run(K: int = 20) -> ClosedLoopRun:
    t = 0.01 * np.arange(K + 1)
    x = np.outer(np.exp(-t), np.linspace(1.0, 2.0, 12))
    u = np.tile([1.0, 2.0, 3.0, 4.0], (K, 1))
    return ClosedLoopRun(t, x, u)


def test_labels_come_from_the_manifest(quadrotor):
    lab = runtime.plot.labels(quadrotor)
    assert quadrotor.manifest["units"]["coordinates"]["theta"] == "rad"
    assert lab["x"] == "x [m]" and lab["theta"] == "theta [rad]" and lab["theta_d"] == "theta_d [rad/s]"
    assert lab["T3"] == "T3 [N]"
    assert runtime.plot.labels(quadrotor, units={"x": "ft"})["x"] == "x [ft]"
    whipple = runtime.plot.labels(runtime.load("whipple"))
    assert whipple["T_delta"] == "T_delta [N m]" and whipple["delta_d"] == "delta_d [rad/s]"


def test_run_draws_states_and_inputs(quadrotor):
    fig, axes = runtime.plot.run(fake_run(), model=quadrotor, states=["x", "z", "theta_d"], reference=np.zeros(12))
    assert isinstance(fig, Figure) and len(axes) == 4
    assert [a.get_ylabel() for a in axes] == ["x [m]", "z [m]", "theta_d [rad/s]", "input [N]"]
    assert axes[-1].get_xlabel() == "t [s]"
    np.testing.assert_allclose(axes[0].lines[0].get_ydata(), fake_run().x[:, 0])
    assert [t.get_text() for t in axes[3].get_legend().get_texts()] == ["T1 [N]", "T2 [N]", "T3 [N]", "T4 [N]"]
    FigureCanvasAgg(fig).draw()  # renders


def test_run_into_the_callers_axes_and_all_runs(quadrotor):
    fig = Figure()
    ax = fig.subplots(1, 1)
    out_fig, axes = runtime.plot.run(fake_run(), model=quadrotor, states=["y"], inputs=False, ax=ax, color="k")
    assert out_fig is fig and axes[0] is ax and ax.get_ylabel() == "y [m]"
    both = {"t": fake_run().t, "z": np.stack([fake_run().x, 2 * fake_run().x]), "u": np.stack([fake_run().u] * 2)}
    _, axes = runtime.plot.run(both, model=quadrotor, run=None)
    assert len(axes[0].lines) == 2 and len(axes) == 7
    with pytest.raises(ValueError, match="2 panels to draw, got 3 axes"):
        runtime.plot.run(fake_run(), model=quadrotor, states=["x"], ax=[ax, ax, ax])
    with pytest.raises(ValueError, match=r"\['w'\] are not plant states"):
        runtime.plot.run(fake_run(), model=quadrotor, states=["w"])
