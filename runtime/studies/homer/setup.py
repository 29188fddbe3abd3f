"""HOMER study setup: the thesis' cases, loop settings and the compiled closed loop."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from runtime import trajectories as tr
from runtime.closed_loop import Backend, ClosedLoop, Results, Run
from runtime.model import GeneratedModel, load

from .plant import SIMULATION, PlantOptions, disturbance_function

if TYPE_CHECKING:
    from runtime.parallel import Parallel

THESIS_FILE = Path(__file__).resolve().parent / "thesis.json"
PARTS = ("robustness", "pd", "pid", "tuning", "frequency", "ekf", "plant_options")
GROUPS = ((0, 1), (2,))          # position (x, y) and orientation (psi) error norms
MASS_KEYS = ("m1", "m2", "I", "J")
WORKSPACE = 0.1                  # m / rad: a larger true error (10x the targets) leaves the workspace
SATURATION_TIME = 1.0            # s on the voltage limit in a row: sits on the limit
TUNING_WORKSPACE = 2.0           # P-only tuning runs lag far behind while stable
GROUP_OF = {"fig10": "experiments", "fig12": "experiments", "fig14": "experiments", "fig15": "experiments",
            "fig16": "experiments", "pid": "experiments"}  # report groups (one variant per group)
SETTLE = 2.0                     # s simulated at rest after the reference ends


def thesis_value(key: str) -> float:
    """A thesis number of ``thesis.json`` by id (without the ``homer.`` prefix)."""
    from runtime.report import load_thesis

    return float(load_thesis(THESIS_FILE)[f"homer.{key}"]["value"])


def table2_sigma() -> np.ndarray:
    """Table II noise stds of [x, y, psi, x_d, y_d, psi_d]."""
    xy, psi, xy_d, psi_d = (thesis_value(f"table2.{k}") for k in ("xy", "psi", "xy_rate", "psi_rate"))
    return np.array([xy, xy, psi, xy_d, xy_d, psi_d])


def table3_gains(latency: float) -> tuple[float, float]:
    """(K_P, K_D) of Table III for the latency (0 or 0.24 s)."""
    col = "zero_latency" if latency == 0 else "latency_0_24"
    return thesis_value(f"table3.{col}.Kp"), thesis_value(f"table3.{col}.Kd")


def kinematic_limits() -> tr.Limits:
    """HOMER's kinematic limits, Table I (KWC = 1)."""
    v, a, w, alpha = (thesis_value(f"table1.{k}") for k in
                      ("velocity", "acceleration", "angular_velocity", "angular_acceleration"))
    return tr.Limits(v=v, a=a, w=w, alpha=alpha)


LIMITS = kinematic_limits()


ASSUMPTIONS = """\
* Plant and controller: generated HOMER model; plant integrated with 4 RK4 substeps per control
  period, input held; state [q, x_d, y_d, psi_d], caster rates from A(q) qd = 0.
* The true mass *and* inertia (m1, m2, I, J) are scaled together by the mass/inertia factor; the
  controller keeps the nominal values.
* Measurements: the external pose and its rates (x, y, psi, x_d, y_d, psi_d) with Table II noise,
  white per control period; caster angles and rates from the onboard encoders, noise-free and
  current (not derived from the late pose rates through the constraint, which would mix a
  0.24 s old velocity with current caster angles). Latency (default model ``stamped``): the pose
  reaches the controller 0.24 s late and is compared with the reference at its own time stamp;
  the feedforward q1dd_r is the current one.
* Drive: the commanded wheel forces act, limited by the voltage limiter at the true speeds
  (Ch. III.C). A run that leaves a 0.1 m / 0.1 rad error band (ten times the targets) or sits on
  the voltage limit for 1 s in a row is counted as diverged; its errors still enter the means.
* Start: at rest on the reference's first pose, casters aligned with the initial acceleration of
  their pivots; 2 s simulated at rest after the reference ends.
* Ch. V-VII experiments (simulated): 50 Hz controller (the hardware's f), Table II noise, no
  latency (the onboard EKF predicts to the control time; the EKF part tests that), nominal plant;
  the motors get the voltages of eq. 2.43 at the speeds the controller knows (the hardware's
  drive, Ch. II.D, VI.B). Friction, floor slope and encoder resolution, which the thesis names
  but does not quantify, are plant options (runtime.studies.homer.plant), off in the scored runs.
  The integral of the PID law is the sum of the 50 Hz samples (K_I as in eq. 6.11).
"""


# =========================================================================== the study setup
@dataclass
class HomerStudy:
    """The model, the compiled loop and the thesis' constants.

    Parameters
    ----------
    backend : {'c', 'sx'}
        Compiled loop (default) or the SX virtual machine (tests).
    cache : path, optional
        Folder of compiled functions.
    options : PlantOptions
        What the plant adds to the simulation model (:mod:`runtime.studies.homer.plant`); the
        drive is applied by :meth:`run`.
    """

    backend: Backend = "c"
    cache: Path | str | None = None
    options: PlantOptions = SIMULATION
    model: GeneratedModel = field(init=False)
    loop: ClosedLoop = field(init=False)
    thesis: dict = field(init=False)

    def __post_init__(self) -> None:
        from runtime.report import load_thesis

        self.model = load("homer")
        self.loop = ClosedLoop(self.model, substeps=4, max_latency_steps=12, law="pid",
                               error_groups=GROUPS, backend=self.backend, cache=self.cache,
                               disturbance=disturbance_function(self.model, self.options),
                               encoder_quantum=self.options.encoder_quantum)
        self.thesis = load_thesis(THESIS_FILE)

    def with_options(self, options: PlantOptions) -> HomerStudy:
        """The same study on a plant with other options (shares the loop when it can)."""
        if options == self.options:
            return self
        other = HomerStudy(backend=self.backend, cache=self.cache, options=options)
        same_loop = (not options.needs_disturbance and not self.options.needs_disturbance
                     and options.encoder_quantum == self.options.encoder_quantum)
        if same_loop:  # the drive is a run constant: one compiled step serves both
            other.loop = self.loop
        return other

    def run(self, **kw: Any) -> Run:
        """A :class:`Run` with this plant's drive (unless given)."""
        kw.setdefault("drive", self.options.drive)
        return Run(**kw)

    def value(self, key: str) -> float:
        """A thesis number by id (without the ``homer.`` prefix)."""
        return float(self.thesis[f"homer.{key}"]["value"])

    # ---- constants ---------------------------------------------------------------------
    @property
    def sigma(self) -> np.ndarray:
        """Table II noise stds of [x, y, psi, x_d, y_d, psi_d]."""
        return table2_sigma()

    def gains_table3(self, latency: float) -> tuple[float, float]:
        """(K_P, K_D) of Table III for the latency (0 or 0.24 s)."""
        return table3_gains(latency)

    def gains_pid(self) -> dict[str, Any]:
        """Table IV PID gains as [xy, xy, psi] vectors."""
        v = self.value
        return {g: np.array([v(f"table4.xy.{g}"), v(f"table4.xy.{g}"), v(f"table4.psi.{g}")])
                for g in ("Kp", "Ki", "Kd")}

    def scaled(self, scale: float) -> dict[str, float]:
        """Plant parameters with mass and inertia scaled by ``scale``."""
        return {n: scale * self.model.param(n) for n in MASS_KEYS}

    # ---- references --------------------------------------------------------------------
    @staticmethod
    def grid(duration: float, Ts: float) -> np.ndarray:
        """Control instants covering the reference and the settling time at rest."""
        return Ts * np.arange(int(math.ceil((duration + SETTLE) / Ts - 1e-9)) + 1)

    @staticmethod
    def stack(traj: tr.Trajectory) -> np.ndarray:
        """``[q1, q1d, q1dd]`` rows of a trajectory (the loop's reference input)."""
        return np.hstack([traj.q1, traj.q1d, traj.q1dd])

    def start(self, traj: tr.Trajectory) -> np.ndarray:
        """Initial q: the first reference pose, casters trailing their pivots' first motion."""
        q1, a = traj.q1[0], traj.q1dd[0]
        R = self.model.param("R")
        phis = np.array([self.model.param(f"phi{i}") for i in (1, 2, 3)])
        ang = q1[2] + phis
        vx, vy = a[0] - a[2] * R * np.sin(ang), a[1] + a[2] * R * np.cos(ang)
        return np.r_[q1, np.arctan2(vy, vx) - q1[2]]

    def circle(self, radius: float, kwc: float, Ts: float, horizon: float | None = None) -> tr.Trajectory:
        """Circle with heading to the centre; sampled at the control instants (plus settling)."""
        T_end = tr.circle(radius, kwc, Ts=1.0, limits=LIMITS).info["t_end"]
        return tr.circle(radius, kwc, t=self.grid(horizon or T_end, Ts), limits=LIMITS)

    def simulate_chunks(self, traj: tr.Trajectory, run_at: Callable[[int], Run], n_runs: int, Ts: float, *,
                        parallel: Parallel | None = None, name: str = "runs",
                        workspace: float = WORKSPACE) -> Results:
        """``run_at(0 .. n_runs - 1)`` on one reference in chunks (:meth:`ClosedLoop.simulate_chunks`)."""
        return self.loop.simulate_chunks(self.start(traj), self.stack(traj), run_at, n_runs, Ts=Ts,
                                         parallel=parallel, name=name, workspace=workspace,
                                         saturation_time=SATURATION_TIME)

    def simulate(self, traj: tr.Trajectory | Sequence[tr.Trajectory], runs: Sequence[Run], Ts: float,
                 trace: bool = False, workspace: float = WORKSPACE) -> Results:
        """Runs on one reference (or one per run, same grid), from its start at rest."""
        trajs = [traj] if isinstance(traj, tr.Trajectory) else list(traj)
        ref = self.stack(trajs[0]) if len(trajs) == 1 else np.stack([self.stack(t) for t in trajs])
        return self.loop.simulate(self.start(trajs[0]), ref, runs, Ts=Ts, workspace=workspace,
                                  saturation_time=SATURATION_TIME, trace=trace)

