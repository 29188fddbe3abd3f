"""Continuous-discrete extended Kalman filter with late, time-stamped measurements; zero-jerk filter.

Model (continuous time, inputs held constant between input events)::

    x_dot = f(x, u) + G(x) w,    E[w(t) w(s)^T] = Qc delta(t - s)
    y_j   = h_j(x(t_j)) + v_j,   E[v_j v_j^T]  = RN_j     (sensor j, stamped t_j)

Prediction integrates the mean and the covariance together,
``x_dot = f``, ``P_dot = F P + P F^T + G Qc G^T`` (``F = df/dx`` by CasADi's AD), with classic
RK4 steps of at most ``max_step``; one step is one compiled CasADi function.  Updates are the
EKF's Joseph form, also compiled (one function per sensor), with optional wrapping of angle
innovations.

Late measurements (:class:`TimestampedEKF`): every input and measurement is an *event* kept,
sorted by its time stamp, together with the filter state after it.  A measurement stamped
before the newest processed event rolls the filter back to the state just before its stamp
and the events after it are re-run in order.  Why a buffer and replay rather than state
augmentation or Larsen's method: it is exact for a nonlinear model (the EKF linearizes at the
state of the stamp, as an in-order filter would, and re-linearizes everything after it), it
handles any mix of latencies, rates and out-of-order arrivals without knowing them in advance,
and the result is the in-order filter's, bit for bit, which makes it testable.  Larsen's
extrapolation assumes a linear model and one known delay; augmenting the state with the
delayed copies grows the state by ``n`` per delay step (0.24 s at 120 Hz: 29 copies).  The
cost of the replay is bounded by the history ``horizon``.

The zero-jerk filter (:class:`ZeroJerkFilter`) is the constant-acceleration Kalman filter of
a motion-capture system: per axis ``[p, v, a]`` driven by white jerk, position measured; its
steady-state gain comes from the DARE (:func:`runtime.estimation.steady_state_kalman`).

Generic: nothing here knows a particular model.

Package layout: :mod:`.filter` (:class:`ContinuousDiscreteEKF`, sensors, NEES),
:mod:`.replay` (:class:`TimestampedEKF`), :mod:`.zero_jerk` (:class:`ZeroJerkFilter`).
"""

from __future__ import annotations

from .filter import JIT_FLAGS, ContinuousDiscreteEKF, Sensor, Update, chi2_bounds, nees
from .replay import Estimate, ReplayStats, TimestampedEKF
from .zero_jerk import ZeroJerkFilter, zero_jerk_model, zero_jerk_psd

__all__ = [
    "JIT_FLAGS",
    "Sensor",
    "Update",
    "ContinuousDiscreteEKF",
    "Estimate",
    "TimestampedEKF",
    "ReplayStats",
    "nees",
    "chi2_bounds",
    "zero_jerk_model",
    "zero_jerk_psd",
    "ZeroJerkFilter",
]
