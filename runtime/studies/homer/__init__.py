"""HOMER's closed loop (thesis 001, Chapters IV-VII) in simulation, beside the thesis' claims.

Parts (``python -m runtime report homer [--quick] [--only PART] [--runs N] [--workers N |
--scheduler ADDRESS] [--resume]``; ``--runs`` is the robustness runs in total over the table,
the Monte Carlo runs in chunks on :mod:`runtime.parallel`'s executor):

=============== ================================================================================
``robustness``  Figs. 5 and 6: the 1.5 m circle (KWC 1, heading to the centre), true mass and
                inertia 80..120 % of the controller's, Table II noise x0/1/2, latency 0 and
                0.24 s (six periods of the 25 Hz controller), Table III gains, 100 runs per
                combination; the latency models compared; constraint and energy drift over
                one simulated hour; timings (compile, per run, all runs, the same loop in
                Python step by step).
``pd``, ``pid`` Figs. 10-17 simulated: the 1 m circle at KWC 0.5/0.75/1.0, 10 runs each, 50 Hz,
                hardware PD gains (K_P 28, K_D 1) and Table IV PID gains.
``tuning``      Ch. VI, Table IV: Ziegler-Nichols automated, ultimate gain K_U and period P_U of
                the straight line and the spin found by simulation, then eq. 6.11.
``frequency``   Ch. VII, Figs. 20 and 21: eq. 7.1 sinusoids on the line and the spin at KWC
                0.75, acceleration truncated naively (as the thesis' experiments, scored) or
                consistently (the fix the thesis proposes).
``ekf``         :mod:`runtime.studies.homer.ekf`: the EKF against late, time-stamped measurements.
=============== ================================================================================

``plant_options`` (full report only): :mod:`runtime.studies.homer.plant`, what the drive, rolling
resistance, a floor slope and caster-encoder counts do to each number of Chs. V-VII.

All numerics are :mod:`runtime.closed_loop` (one compiled closed-loop period, mapaccum over the
horizon, map over runs), :mod:`runtime.trajectories` and :mod:`runtime.control`; this package
sets up the thesis' cases and reads the results. Choices not fixed by the thesis are listed in
:data:`ASSUMPTIONS` and in the report.
"""

from .report import run_report
from .robustness import (
    Combination,
    robustness_grid,
    robustness_rows,
    robustness_run,
    robustness_runs,
    runs_per_combination,
)
from .setup import ASSUMPTIONS, PARTS, HomerStudy
from .tuning import growth_rate, oscillation_period, ultimate_gain

__all__ = ["HomerStudy", "PARTS", "ASSUMPTIONS", "run_report", "Combination", "robustness_grid",
           "robustness_rows", "robustness_run", "robustness_runs", "runs_per_combination", "growth_rate",
           "oscillation_period", "ultimate_gain"]

from pathlib import Path

from runtime.studies import PARALLEL_OPTIONS, Study, register


def demo() -> None:
    """The reduced HOMER study (``--quick``)."""
    run_report(out=Path("reports") / "demo" / "homer", quick=True, only=None)


register(Study("homer", "HOMER: closed-loop simulation study (thesis 001, Chapters IV-VII)", run_report,
               parts=PARTS, options=PARALLEL_OPTIONS, demo=demo, order=20))
