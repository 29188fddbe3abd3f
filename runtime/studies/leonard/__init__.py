"""Leonard's navigation study (thesis 000, Chapter 4) reproduced beside the thesis' numbers.

What is computed (spec/leonard.md; thesis figure and table numbers):

* steady-state Kalman covariances (eqs. 88-89) over the positions of the control point C and
  the GPS antenna S along the body, forward and backward, torque model (Figs. 4.6-4.17) and
  motor model (Figs. 4.19-4.22, Table 4.1), encoder resolutions 500/1000/2000 (Fig. 4.20);
* the GPS-antenna unobservability point (eq. 92, 0.8297 m) and the motor-model observability
  loss of erratum L7, both from a rank-drop scan of the observability matrix;
* the LQG loop (LQR eq. 96 with the thesis' Q1, Q2, steady-state Kalman filter): closed-loop
  covariance from the Lyapunov equation (Table 4.2, Fig. 4.24) and a Monte Carlo of the
  **nonlinear** generated model in closed loop (Fig. 4.25);
* the AHP design choice (Table 2.1).

Geometry: positions are abscissae from the back edge of the body (Table 3.4: axle A at
0.2032 m, mass centre B* and antenna S at 0.4064 m, length 0.8128 m).  With C at ``c``,
the model's signed distances are ``L_A = a - c``, ``L_B = b - c``, ``L_S = s - c``.

Interpretation options (errata; a variant is named by all five, e.g.
``ke=printed,process_noise=printed,encoder_noise=wheel,estimator=predictor,covariance=posterior``):

================= ==============================================================================
``ke``            L1: ``printed`` k_E = 1.344 (default, as the thesis computed), ``si`` 0.2139 V s/rad.
``process_noise`` L3: ``printed`` Gamma_d of eq. 87 (default), ``physical`` x-row sign of eq. 84.
``encoder_noise`` L4: ``wheel`` sigma_ENC on the wheel rate, as the vehicle-only output eq. 47
                  (default: it is the reading Table 4.1's numbers follow), ``shaft`` on the motor
                  shaft rate N omega (eqs. 61, 73 read literally).
``estimator``     L5: ``predictor`` control from x(k|k-1) (default: Matlab's discrete ``lqgreg``
                  default of the time), ``current`` from x(k|k).  Closed loop only.
``covariance``    L5: ``posterior`` P-hat of eq. 88 (default: the estimate-error covariance the
                  text describes), ``prior`` P-bar of eq. 89.  Kalman tables only.
================= ==============================================================================

Everything numeric comes from the generated model and the generic runtime modules
(:mod:`runtime.lti`, :mod:`runtime.estimation`, :mod:`runtime.control`, :mod:`runtime.ahp`);
this package only sets up the thesis' cases, noise models (eq. 87, Section 4.1.1) and reads
the results.  :func:`run_report` writes the report (``python -m runtime report leonard``).
"""

from __future__ import annotations

from .monte_carlo import MonteCarlo
from .navigation import Leonard
from .report import PARTS, run_report
from .setup import (
                    BODY,
                    DEFAULT,
                    IX,
                    K_E_SI,
                    OPTIONS,
                    POS_A,
                    POS_B,
                    POS_S,
                    Q1,
                    Q2,
                    SIGMA_THETA,
                    STATES,
                    V_NOMINAL,
                    Case,
                    Sweep,
                    Variant,
)

__all__ = [
    "POS_A", "POS_B", "POS_S", "BODY", "V_NOMINAL", "STATES", "OPTIONS", "Variant", "DEFAULT",
    "Case", "Sweep", "Leonard", "MonteCarlo", "K_E_SI", "Q1", "Q2", "IX", "SIGMA_THETA", "PARTS", "run_report",
]

from runtime.studies import PARALLEL_OPTIONS, Study, register

from .demo import demo

register(Study("leonard", "Leonard: GPS navigation study (thesis 000, Chapters 2 and 4)", run_report,
               parts=PARTS, options=PARALLEL_OPTIONS, demo=demo, order=10))
