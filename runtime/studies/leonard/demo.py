"""The Leonard part of ``make demo``: linear model, poles, the antenna's unobservability point."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime import lti
from runtime.demo import section
from runtime.model import GeneratedModel, load

DEMO_OUT = Path("reports") / "demo" / "leonard"


def unobservable_antenna(model: GeneratedModel, Ts: float = 0.5, motor: bool = False,
                         lo: float = -1.0, hi: float = 2.0) -> list:
    """Antenna positions L_S where GPS-only observability of the discretized model is lost.

    Found numerically from the smallest singular value of the observability matrix along
    L_S (no closed form used), for the torque or the motor model.
    """
    F, G = (model.linear_model_motor if motor else model.linear_model)()
    Phi, _ = lti.c2d(F, G, Ts)

    def obs(ls: float) -> np.ndarray:
        H_gps, _ = model.output_matrix({"L_S": ls})
        return lti.obsv(Phi, H_gps)

    return lti.rank_drop_scan(obs, lo, hi)


def demo() -> None:
    """Linear models and poles, the unobservability points, then the quick study."""
    from .report import run_report

    model = load("leonard")
    F, G = model.linear_model()
    section("linear model about the straight line at V (states [ydot, phidot, x, y, phi])")
    with np.printoptions(precision=5, suppress=True, linewidth=120):
        print("F =\n", F, "\nG =\n", G)
        Fm, Gm = model.linear_model_motor()
        print("motor model F =\n", Fm, "\nG =\n", Gm)
        print("poles, torque model (Fig. 3.7):", np.sort(np.linalg.eigvals(F).real))
    section("GPS-antenna unobservability (rank drop of the observability matrix, Ts = 0.5 s)")
    for motor in (False, True):
        drops = unobservable_antenna(model, motor=motor)
        where = ", ".join(f"L_S = {d.param:.4f} m" for d in drops) or "none"
        label = "motor model (erratum L7)" if motor else "torque model (thesis eq. 92: 0.8297 m)"
        print(f"  {label}: {where}")
    section("Leonard navigation study, quick version (python -m runtime report leonard --quick)")
    run_report(out=DEMO_OUT, quick=True, only=None)
