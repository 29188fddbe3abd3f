"""MPC studies on the generated models: Leonard path following, HOMER tracking.

Both controllers are :class:`runtime.mpc.LTVMPC` (OSQP, real-time iteration, terminal weight
from the discrete Riccati equation of the linearization at the end of the first reference
window) on a CasADi wrapper of the generated dynamics; this module only builds the wrappers,
the references and the closed loops, and reads the results.

Leonard (``generated/leonard``, motor voltages as inputs)
    State ``z = [v, phid, x, y, phi]``: ``v`` is the forward speed of the axle midpoint A (and
    of C) along ``s2``, ``(x, y, phi)`` the pose of C, ``phi`` clockwise from north. The
    speeds of C follow from the no-side-slip constraint (spec eq. 21) without a singularity:
    ``xd = v sin phi - L_A phid cos phi``, ``yd = v cos phi + L_A phid sin phi``; the
    accelerations come from ``forward_dynamics_motor`` and ``vd = xdd sin phi + ydd cos phi
    - L_A phid^2``. At ``phi = 0`` the state is the linear model's ``[ydot, phidot, x, y,
    phi]``, and the Jacobians of the wrapper at the straight line are exactly
    ``linear_model_motor`` (tested). Weights: the thesis' LQR weights (eq. 96) ``Q1, Q2``,
    ``Ts = 0.2 s``.

    **Voltage limits.** With the printed back-EMF constant (erratum L1, the study's default)
    the voltage that holds ``V = 4.3542 m/s`` is 151 V per motor (24.4 V with the SI value),
    so an absolute +-24 V bound cannot even hold the nominal speed. The limit is therefore
    applied, as in the LQG loop, to the *correction* about that nominal voltage:
    ``u0 - 24 <= u <= u0 + 24`` (``LEONARD_LIMIT``). Path: a straight line from a 1 m
    cross-track offset (rotated 0.1 rad), and a 3.5 m lane change (a C^3 seventh-degree step
    of the axle path over 3 s, whose feed-forward alone needs 26 V of correction). The reference is flat in the axle point A: ``phi`` is the
    direction of A's velocity, C trails it by ``L_A``, and the feed-forward voltages solve
    the (affine in ``u``) dynamics for the reference accelerations.

    Comparison: the LQR of the same weights on the generated linear model (the regulator of
    the Leonard LQG study) with the same reference and feed-forward, its correction clipped
    to the same +-24 V (an LQR knows no limits); and, in the Leonard study's nonlinear noise
    loop (:class:`runtime.studies.leonard.MonteCarlo`: eq. 87 jumps, 2 cm GPS, wheel encoders
    as in the thesis' Fig. 4.25) with its steady-state Kalman predictor, the LQG against the
    same estimator feeding the MPC (Monte Carlo over runs, same noise draws for all).

HOMER (``generated/homer``, wheel forces as inputs)
    State ``[q, nu]`` with ``q = [x, y, psi, theta1..3]`` and ``nu = [xd, yd, psid]`` (the
    independent speeds): the caster rates are recovered from the constraint ``A(q) qd = 0``
    as ``thd = -A2^-1 A1 nu`` (``A2`` is the caster block of ``constraint_matrix``), so every
    speed the wrapper produces satisfies the constraint to rounding; accelerations from
    ``forward_dynamics``. Voltage limits: the generated motor model ``motor_voltage(q, qd,
    u)`` is the MPC's constraint function, ``|V| <= V_max = 24 V`` on all six motors,
    linearized per stage (exact at stage 0, where it is affine in ``u`` at the measured
    state). The plant is the full ``[q, qd]`` system (12 states, ``forward_dynamics``, RK4,
    4 substeps per 40 ms period) so the measured drift ``max |A(q) qd|`` is that of an
    independent integration; the applied forces go through the generated ``limit_forces``
    (the motors cannot exceed 24 V; steps where it changed the MPC's forces are counted).
    References: the 1 m circle of Chapter V (heading to the centre) at KWC 1 and an
    aggressive KWC above 1 where the PD law's commanded voltages exceed 24 V; the reference
    caster angles are integrated along the reference with the same constraint, and the
    feed-forward forces are the generated minimum-norm ``pd_control`` at the reference with
    zero error. Comparison: that PD law (zero-latency gains K_P = K_D = 10, Table III) with
    the generated limiter, 25 Hz.

Fallback (:mod:`runtime.mpc`): an OSQP status other than solved (or solved inaccurate)
applies the shifted last accepted plan, else the reference input, clipped to the bounds;
every such step is counted and every step's status is recorded (``status_counts``).

:func:`run` writes the figures and returns the report entries; :func:`demo` prints one short
MPC run for ``make demo``.
"""

from .homer import (
                    HomerFunctions,
                    homer_functions,
                    homer_loop,
                    homer_mpc,
                    homer_reference,
)
from .leonard import (
                    NOISE_LAWS,
                    cross_track,
                    leonard_dynamics,
                    leonard_linear,
                    leonard_loop,
                    leonard_lqg_design,
                    leonard_lqg_monte_carlo,
                    leonard_mpc,
                    leonard_noise_input,
                    leonard_nominal_voltage,
                    leonard_reference,
)
from .report import AGGRESSIVE_KWC, demo, run, run_report
from .setup import (
                    HOMER_GAINS,
                    HOMER_TS,
                    LEONARD_LIMIT,
                    LEONARD_Q,
                    LEONARD_R,
                    LEONARD_TS,
                    Reference,
)

__all__ = [
    "LEONARD_TS", "LEONARD_LIMIT", "LEONARD_Q", "LEONARD_R", "HOMER_TS", "HOMER_GAINS",
    "Reference", "leonard_dynamics", "leonard_linear", "leonard_nominal_voltage",
    "leonard_reference", "leonard_mpc", "leonard_loop", "leonard_noise_input",
    "leonard_lqg_design", "leonard_lqg_monte_carlo",
    "cross_track", "HomerFunctions", "homer_functions", "homer_reference", "homer_mpc",
    "homer_loop", "AGGRESSIVE_KWC", "NOISE_LAWS",
    "run", "run_report", "demo",
]

from runtime.studies import Study, register

register(Study("mpc", "Model predictive control with OSQP on the generated models", run_report,
               parts=("mpc",), demo=demo, order=30))
