"""Continuous-discrete extended Kalman filter with late, time-stamped measurements; zero-jerk filter.

Model (continuous time, inputs held constant between input events)::

    x_dot = f(x, u) + G(x) w,    E[w(t) w(s)^T] = Qc delta(t - s)
    y_j   = h_j(x(t_j)) + v_j,   E[v_j v_j^T]  = R_j      (sensor j, stamped t_j)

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
"""

from __future__ import annotations

import bisect
import math
import warnings
from dataclasses import dataclass, field
from typing import Literal, Sequence

import casadi as ca
import numpy as np
import scipy.optimize
import scipy.signal

from runtime.estimation import SteadyStateKalman, steady_state_kalman
from runtime.lti import as_matrix, as_vector

from .jit import jit_options
from .simulate import full_speeds

__all__ = [
    "CompiledFunction",
    "compile_function",
    "reduced_state_dynamics",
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

JIT_FLAGS = ("-O0",)  # -O0 compiles a 24k-instruction RK4 step in ~1 s; -O1 takes ~5 s


# --------------------------------------------------------------------------- compiled calls
def compile_function(name: str, inputs: Sequence[ca.SX], outputs: Sequence[ca.SX], *,
                     jit: bool = False, flags: Sequence[str] = JIT_FLAGS) -> ca.Function:
    """An SX ``casadi.Function`` with dense outputs, optionally JIT-compiled to C.

    Parameters
    ----------
    name : str
        Function name.
    inputs, outputs : sequence of casadi.SX
        Symbolic inputs (purely symbolic, dense) and expressions.
    jit : bool
        Compile through CasADi's ``shell`` compiler (gcc); falls back to the SX virtual
        machine with a warning when compilation fails.
    flags : sequence of str
        Compiler flags for the JIT.

    Returns
    -------
    casadi.Function
    """
    outs = [ca.densify(o) for o in outputs]
    if jit:
        opts = jit_options(tuple(flags))
        try:
            return ca.Function(name, list(inputs), outs, opts)
        except RuntimeError as exc:  # no compiler: the VM gives the same numbers, slower
            warnings.warn(f"{name}: JIT compilation failed ({exc}); using the SX virtual machine",
                          RuntimeWarning, stacklevel=2)
    return ca.Function(name, list(inputs), outs)


class CompiledFunction:
    """A dense ``casadi.Function`` called through preallocated buffers.

    ``Function.buffer()`` skips CasADi's argument conversion (75-100 us per call from numpy);
    a call then costs the evaluation plus ~1 us.  Inputs are not validated here (callers do).

    Parameters
    ----------
    f : casadi.Function
        All inputs and outputs dense.

    Raises
    ------
    ValueError
        When an input or output is not dense.
    """

    def __init__(self, f: ca.Function) -> None:
        self.function = f
        for kind, n, sp in (("input", f.n_in(), f.sparsity_in), ("output", f.n_out(), f.sparsity_out)):
            for i in range(n):
                if not sp(i).is_dense():
                    raise ValueError(f"CompiledFunction {f.name()}: {kind} {i} is not dense")
        self._in = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._out = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._shapes = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
        self._buf, self._eval = f.buffer()
        for i, b in enumerate(self._in):
            self._buf.set_arg(i, memoryview(b))
        for i, b in enumerate(self._out):
            self._buf.set_res(i, memoryview(b))

    def __call__(self, *args: np.ndarray | float) -> tuple[np.ndarray, ...]:
        """Evaluate; vectors come back 1-D, matrices 2-D (fresh arrays)."""
        for b, a in zip(self._in, args):
            b[:] = np.ravel(a, order="F")  # CasADi is column-major
        self._eval()
        return tuple(o.copy() if s[1] == 1 else o.reshape(s, order="F").copy()
                     for o, s in zip(self._out, self._shapes))


# --------------------------------------------------------------------------- model reduction
def reduced_state_dynamics(forward_dynamics: ca.Function, constraint_matrix: ca.Function,
                           params: np.ndarray, independent: Sequence[int]) -> tuple[ca.Function, ca.Function]:
    """State-space form ``x = [q, nu]`` of a nonholonomic model with independent speeds ``nu``.

    With ``A(q) qd = 0`` split as ``A_i qd_i + A_d qd_d = 0`` over the independent speeds
    ``qd_i = nu`` and the dependent rest, ``qd_d = -A_d^-1 A_i nu`` and
    ``x_dot = [qd(q, nu), qdd_i(q, qd, u)]``, with ``qdd`` from the generated forward dynamics.
    The constraint holds by construction (no drift), and the state has ``n + n - m`` entries.

    Parameters
    ----------
    forward_dynamics : casadi.Function
        ``(q, qd, u, p) -> qdd`` (SX, as from ``load(name, backend="casadi")``).
    constraint_matrix : casadi.Function
        ``(q, p) -> A`` with ``A qd = 0``, ``A`` of shape ``(m, n)``.
    params : (n_p,) array_like
        Parameter vector, embedded as constants.
    independent : sequence of int
        Indices of the independent speeds in ``qd`` (``n - m`` of them).

    Returns
    -------
    f : casadi.Function
        ``(x, u) -> x_dot``.
    speeds : casadi.Function
        ``(x) -> qd``, all generalized speeds.

    Raises
    ------
    ValueError
        On inconsistent sizes or indices.
    """
    n = forward_dynamics.size1_in(0)
    m = constraint_matrix.size1_out(0)
    ind = [int(i) for i in independent]
    if len(ind) != n - m or len(set(ind)) != len(ind) or not all(0 <= i < n for i in ind):
        raise ValueError(f"independent must hold {n - m} distinct indices in [0, {n}), got {list(independent)}")
    p = np.asarray(params, dtype=float).ravel()
    if p.size != forward_dynamics.size1_in(3) or not np.all(np.isfinite(p)):
        raise ValueError(f"params must be {forward_dynamics.size1_in(3)} finite numbers, got shape {p.shape}")
    dep = [i for i in range(n) if i not in ind]
    x = ca.SX.sym("x", n + len(ind))
    u = ca.SX.sym("u", forward_dynamics.size1_in(2))
    q, nu = x[:n], x[n:]
    qd = full_speeds(constraint_matrix(q, p), nu, ind, dep)
    qdd = forward_dynamics(q, qd, u, p)
    xdot = ca.vertcat(qd, qdd[ind])
    return (ca.Function("reduced_dynamics", [x, u], [xdot], ["x", "u"], ["x_dot"]),
            ca.Function("speeds", [x], [qd], ["x"], ["qd"]))


# --------------------------------------------------------------------------- the filter
@dataclass(frozen=True)
class Sensor:
    """One measurement channel ``y = h(x) + v``, ``E[v v^T] = R``.

    Attributes
    ----------
    name : str
        Name used in :meth:`ContinuousDiscreteEKF.update` and :meth:`TimestampedEKF.add_measurement`.
    h : casadi.Function
        ``(x) -> y`` (SX-expandable).
    R : (m, m) array_like
        Measurement-noise covariance (symmetric positive definite).
    wrap : tuple of int
        Innovation components that are angles, wrapped to ``(-pi, pi]``.
    """

    name: str
    h: ca.Function
    R: np.ndarray
    wrap: tuple[int, ...] = ()


@dataclass(frozen=True)
class Update:
    """Result of one measurement update.

    Attributes
    ----------
    x, P : numpy.ndarray
        A-posteriori mean and covariance (Joseph form).
    innovation : (m,) numpy.ndarray
        ``y - h(x_prior)`` (angles wrapped).
    S : (m, m) numpy.ndarray
        Innovation covariance ``H P H^T + R``.
    nis : float
        Normalized innovation squared ``innovation^T S^-1 innovation``.
    """

    x: np.ndarray
    P: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    nis: float


def _as_sx_function(f: ca.Function) -> ca.Function:
    return f.expand() if f.is_a("MXFunction") else f


class ContinuousDiscreteEKF:
    """Continuous-discrete EKF on ``x_dot = f(x, u) + G(x) w`` (module docstring).

    Parameters
    ----------
    f : casadi.Function
        ``(x, u) -> x_dot``, SX or expandable MX.
    Qc : (n_w, n_w) array_like
        Spectral density of the white process noise ``w`` (symmetric PSD).
    sensors : sequence of Sensor
        Measurement channels; names must be unique.
    G : (n, n_w) array_like or casadi.Function, optional
        Noise input matrix, constant or ``(x) -> G``; default identity (``n_w = n``).
    max_step : float
        Largest RK4 step of the prediction, s.
    jit : bool
        JIT-compile the prediction and updates (gcc, ``-O0``): ~1 s once, then ~5x faster.

    Attributes
    ----------
    n, n_u : int
        State and input sizes.
    sensors : dict
        Name -> :class:`Sensor`.
    """

    def __init__(self, f: ca.Function, Qc: np.ndarray, sensors: Sequence[Sensor], *,
                 G: np.ndarray | ca.Function | None = None, max_step: float = 0.01,
                 jit: bool = False) -> None:
        f = _as_sx_function(f)
        if f.n_in() != 2 or f.n_out() != 1:
            raise ValueError(f"f must map (x, u) -> x_dot, got {f.n_in()} inputs, {f.n_out()} outputs")
        self.n, self.n_u = f.size1_in(0), f.size1_in(1)
        if f.size1_out(0) != self.n:
            raise ValueError(f"f returns {f.size1_out(0)} rates for a state of size {self.n}")
        self.max_step = float(max_step)
        if not (math.isfinite(self.max_step) and self.max_step > 0.0):
            raise ValueError(f"max_step must be finite and > 0, got {max_step!r}")
        x, u = ca.SX.sym("x", self.n), ca.SX.sym("u", self.n_u)
        Gx = self._noise_input(G, x)
        self.Qc = as_matrix("Qc", Qc, rows=Gx.shape[1], cols=Gx.shape[1], psd=True)
        self.f = f
        self.sensors: dict[str, Sensor] = {}
        self._order: dict[str, int] = {}
        for s in sensors:
            self._add_sensor(s)
        self._step = CompiledFunction(self._rk4_step(f, x, u, Gx, jit))
        self._updates = {name: CompiledFunction(self._update_function(s, jit))
                         for name, s in self.sensors.items()}
        self._jacobian = ca.Function("F", [x, u], [ca.densify(ca.jacobian(f(x, u), x))])

    # -- construction ----------------------------------------------------------------
    def _noise_input(self, G, x: ca.SX) -> ca.SX:
        if G is None:
            return ca.SX.eye(self.n)
        if isinstance(G, ca.Function):
            Gx = _as_sx_function(G)(x)
            if Gx.shape[0] != self.n:
                raise ValueError(f"G(x) must have {self.n} rows, got {Gx.shape}")
            return Gx
        return ca.SX(as_matrix("G", G, rows=self.n))

    def _add_sensor(self, s: Sensor) -> None:
        if s.name in self.sensors:
            raise ValueError(f"duplicate sensor name {s.name!r}")
        h = _as_sx_function(s.h)
        if h.n_in() != 1 or h.size1_in(0) != self.n or h.size2_out(0) != 1:
            raise ValueError(f"sensor {s.name!r}: h must map x ({self.n},) -> y (m,)")
        m = h.size1_out(0)
        R = as_matrix(f"sensor {s.name!r} R", s.R, rows=m, cols=m, pd=True)
        if any(not 0 <= i < m for i in s.wrap):
            raise ValueError(f"sensor {s.name!r}: wrap indices must lie in [0, {m}), got {s.wrap}")
        self._order[s.name] = len(self.sensors)
        self.sensors[s.name] = Sensor(s.name, h, R, tuple(int(i) for i in s.wrap))

    def _rk4_step(self, f: ca.Function, x: ca.SX, u: ca.SX, Gx: ca.SX, jit: bool) -> ca.Function:
        """One RK4 step of ``(x, P)`` over ``h``: ``P_dot = F P + P F^T + G Qc G^T``."""
        P, h = ca.SX.sym("P", self.n, self.n), ca.SX.sym("h")
        Qc = ca.SX(self.Qc)
        xs = ca.SX.sym("xs", self.n)
        fx = f(xs, u)
        F = ca.jacobian(fx, xs)
        G = ca.substitute(Gx, x, xs)
        rates = ca.Function("rates", [xs, P, u], [fx, F @ P + P @ F.T + G @ Qc @ G.T])
        k1 = rates(x, P, u)
        k2 = rates(x + h / 2 * k1[0], P + h / 2 * k1[1], u)
        k3 = rates(x + h / 2 * k2[0], P + h / 2 * k2[1], u)
        k4 = rates(x + h * k3[0], P + h * k3[1], u)
        x1 = x + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        P1 = P + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return compile_function("ekf_rk4", [x, P, u, h], [x1, 0.5 * (P1 + P1.T)], jit=jit)

    def _update_function(self, s: Sensor, jit: bool) -> ca.Function:
        """Joseph-form EKF update for sensor ``s``: ``(x, P, y) -> (x+, P+, nu, S, nis)``."""
        x, P = ca.SX.sym("x", self.n), ca.SX.sym("P", self.n, self.n)
        m = s.h.size1_out(0)
        y = ca.SX.sym("y", m)
        hx = s.h(x)
        H = ca.jacobian(hx, x)
        nu = y - hx
        for i in s.wrap:
            nu[i] = ca.atan2(ca.sin(nu[i]), ca.cos(nu[i]))
        R = ca.SX(s.R)
        S = H @ P @ H.T + R
        S = 0.5 * (S + S.T)
        Kt = ca.solve(S, H @ P)  # K^T = S^-1 H P
        K = Kt.T
        IKH = ca.SX.eye(self.n) - K @ H
        P1 = IKH @ P @ IKH.T + K @ R @ K.T
        nis = nu.T @ ca.solve(S, nu)
        return compile_function(f"ekf_update_{s.name}", [x, P, y],
                                [x + K @ nu, 0.5 * (P1 + P1.T), nu, S, nis], jit=jit)

    # -- numerics --------------------------------------------------------------------
    def jacobian(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``F = df/dx`` at ``(x, u)`` (for analysis and tests)."""
        return np.array(self._jacobian(as_vector("x", x, self.n), as_vector("u", u, self.n_u)))

    def predict(self, x: np.ndarray, P: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance ``dt`` later with ``u`` held (``ceil(dt / max_step)`` RK4 steps).

        Parameters
        ----------
        x : (n,) array_like
        P : (n, n) array_like
            Symmetric PSD.
        u : (n_u,) array_like
        dt : float
            Horizon, s (>= 0).

        Returns
        -------
        x, P : numpy.ndarray
        """
        x = as_vector("x", x, self.n)
        P = as_matrix("P", P, rows=self.n, cols=self.n, symmetric=True)
        u = as_vector("u", u, self.n_u)
        dt = float(dt)
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        return self._predict(x, P, u, dt)

    def _predict(self, x, P, u, dt):
        """:meth:`predict` without input checks (the event loop's hot path)."""
        if dt <= 0.0:
            return x, P
        steps = max(1, math.ceil(dt / self.max_step - 1e-9))
        h = dt / steps
        for _ in range(steps):
            x, P = self._step(x, P, u, h)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            raise FloatingPointError(f"EKF prediction over {dt} s produced NaN/Inf")
        return x, P

    def update(self, x: np.ndarray, P: np.ndarray, sensor: str, y: np.ndarray) -> Update:
        """Measurement update of sensor ``sensor`` with ``y`` (Joseph form).

        Parameters
        ----------
        x : (n,) array_like
            A-priori mean.
        P : (n, n) array_like
            A-priori covariance.
        sensor : str
            A sensor name given at construction.
        y : (m,) array_like
            Measurement.

        Returns
        -------
        Update
        """
        s = self._sensor(sensor)
        x = as_vector("x", x, self.n)
        P = as_matrix("P", P, rows=self.n, cols=self.n, symmetric=True)
        y = as_vector(f"y ({sensor})", y, s.h.size1_out(0))
        return self._update(x, P, sensor, y)

    def _update(self, x, P, sensor, y) -> Update:
        x1, P1, nu, S, nis = self._updates[sensor](x, P, y)
        return Update(x1, P1, nu, S, float(nis[0]))

    def _sensor(self, name: str) -> Sensor:
        try:
            return self.sensors[name]
        except KeyError:
            raise ValueError(f"unknown sensor {name!r}; sensors: {', '.join(self.sensors)}") from None


# --------------------------------------------------------------------------- late measurements
@dataclass(frozen=True)
class Estimate:
    """Filter estimate at time ``t`` from every measurement stamped at or before ``t``."""

    t: float
    x: np.ndarray
    P: np.ndarray


@dataclass(frozen=True)
class _Event:
    t: float
    rank: int          # ties: sensors in construction order, then inputs
    seq: int           # then arrival order
    sensor: str | None  # None: an input event
    value: np.ndarray

    @property
    def key(self) -> tuple[float, int, int]:
        return (self.t, self.rank, self.seq)


@dataclass
class _State:
    t: float
    x: np.ndarray
    P: np.ndarray
    u: np.ndarray


@dataclass
class ReplayStats:
    """Bookkeeping of a :class:`TimestampedEKF` (for reports and tests)."""

    events: int = 0      # events received
    processed: int = 0   # event applications, replays included
    rollbacks: int = 0   # late arrivals that undid processed events
    stale: int = 0       # measurements older than the history, dropped
    nis: dict[str, dict[int, float]] = field(default_factory=dict)  # sensor -> {event seq: NIS}, last pass


class TimestampedEKF:
    """Every input and measurement at its time stamp, however late it arrives (module docstring).

    Inputs are zero-order held from their stamp on.  :meth:`estimate` returns the estimate
    at any time from the retained history onwards: the filter first processes the events
    stamped at or before it (rolling back and re-running when a late measurement was
    inserted among processed ones) and then predicts, without committing, to that time.
    The result equals that of a filter that received the same measurements in stamp order.
    Events with equal stamps are ordered sensors first (in the filter's construction order),
    then inputs, then by arrival, whatever order they arrived in.

    Parameters
    ----------
    ekf : ContinuousDiscreteEKF
        The filter (model, sensors, prediction step).
    t0 : float
        Time of the initial estimate.
    x0 : (n,) array_like
        Initial mean.
    P0 : (n, n) array_like
        Initial covariance.
    u0 : (n_u,) array_like
        Input held from ``t0`` until the first input event.
    horizon : float
        History kept behind the newest processed event, s: the largest latency that can be
        handled.  Older states are dropped.
    on_stale : {'raise', 'drop'}
        What to do with a measurement stamped before the retained history.
    """

    def __init__(self, ekf: ContinuousDiscreteEKF, t0: float, x0: np.ndarray, P0: np.ndarray,
                 u0: np.ndarray, *, horizon: float, on_stale: Literal["raise", "drop"] = "raise") -> None:
        self.ekf = ekf
        n = ekf.n
        self._base = _State(_time("t0", t0), as_vector("x0", x0, n),
                            as_matrix("P0", P0, rows=n, cols=n, psd=True), as_vector("u0", u0, ekf.n_u))
        self.horizon = _time("horizon", horizon)
        if self.horizon <= 0.0:
            raise ValueError(f"horizon must be > 0, got {horizon!r}")
        if on_stale not in ("raise", "drop"):
            raise ValueError(f"on_stale must be 'raise' or 'drop', got {on_stale!r}")
        self.on_stale = on_stale
        self._events: list[_Event] = []
        self._keys: list[tuple[float, int, int]] = []
        self._states: list[_State] = []  # _states[i]: after _events[i]; len = number processed
        self._seq = 0
        self.stats = ReplayStats(nis={name: {} for name in ekf.sensors})

    # -- events ----------------------------------------------------------------------
    def set_input(self, t: float, u: np.ndarray) -> None:
        """Hold input ``u`` from time ``t`` on (until the next input event)."""
        self._insert(_time("t", t), len(self.ekf.sensors), None, as_vector("u", u, self.ekf.n_u))

    def add_measurement(self, t: float, sensor: str, y: np.ndarray) -> bool:
        """Add a measurement stamped ``t`` (possibly in the past).

        Returns
        -------
        bool
            False when the measurement was older than the history and dropped (``on_stale='drop'``).

        Raises
        ------
        ValueError
            Unknown sensor, bad shape, NaN/Inf, or (``on_stale='raise'``) a stamp before the
            retained history.
        """
        s = self.ekf._sensor(sensor)
        y = as_vector(f"y ({sensor})", y, s.h.size1_out(0))
        t = _time("t", t)
        if t < self._base.t:
            if self.on_stale == "raise":
                raise ValueError(f"measurement {sensor!r} stamped {t} is older than the retained history "
                                 f"(starts at {self._base.t}); increase horizon (now {self.horizon} s)")
            self.stats.stale += 1
            return False
        self._insert(t, self.ekf._order[sensor], sensor, y)
        return True

    def _insert(self, t: float, rank: int, sensor: str | None, value: np.ndarray) -> None:
        if t < self._base.t:
            raise ValueError(f"event at t={t} precedes the retained history (starts at {self._base.t})")
        ev = _Event(t, rank, self._seq, sensor, value)
        self._seq += 1
        self.stats.events += 1
        i = bisect.bisect_right(self._keys, ev.key)
        self._keys.insert(i, ev.key)
        self._events.insert(i, ev)
        if i < len(self._states):  # late: undo what came after its stamp
            del self._states[i:]
            self.stats.rollbacks += 1

    # -- estimates -------------------------------------------------------------------
    def estimate(self, t: float) -> Estimate:
        """Estimate at ``t`` from all measurements stamped at or before ``t`` received so far.

        Raises
        ------
        ValueError
            When ``t`` precedes the retained history.
        """
        t = _time("t", t)
        if t < self._base.t:
            raise ValueError(f"estimate at t={t} precedes the retained history (starts at {self._base.t})")
        self._advance(t)
        j = bisect.bisect_right(self._keys, (t, math.inf, math.inf), hi=len(self._states))
        s = self._states[j - 1] if j > 0 else self._base
        x, P = self.ekf._predict(s.x, s.P, s.u, t - s.t)
        self._prune()
        return Estimate(t, x, P)

    def _advance(self, t: float) -> None:
        """Process the pending events stamped at or before ``t``."""
        s = self._states[-1] if self._states else self._base
        while len(self._states) < len(self._events) and self._events[len(self._states)].t <= t:
            ev = self._events[len(self._states)]
            x, P = self.ekf._predict(s.x, s.P, s.u, ev.t - s.t)
            u = s.u
            if ev.sensor is None:
                u = ev.value
            else:
                up = self.ekf._update(x, P, ev.sensor, ev.value)
                x, P = up.x, up.P
                self.stats.nis[ev.sensor][ev.seq] = up.nis
            s = _State(ev.t, x, P, u)
            self._states.append(s)
            self.stats.processed += 1

    def _prune(self) -> None:
        """Drop processed events older than ``horizon`` behind the newest processed one."""
        if not self._states:
            return
        cutoff = self._states[-1].t - self.horizon
        k = bisect.bisect_left(self._keys, (cutoff, -1, -1), hi=len(self._states))
        if k > 0:  # the state after event k-1 becomes the base
            self._base = self._states[k - 1]
            del self._states[:k], self._events[:k], self._keys[:k]

    @property
    def history_start(self) -> float:
        """Oldest time stamp that can still be processed."""
        return self._base.t

    @property
    def pending(self) -> int:
        """Events received but not yet processed."""
        return len(self._events) - len(self._states)


def _time(name: str, t: float) -> float:
    v = float(t)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {t!r}")
    return v


# --------------------------------------------------------------------------- consistency
def nees(err: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Normalized estimation error squared ``e^T P^-1 e`` over stacks.

    Parameters
    ----------
    err : (..., n) array_like
        Estimation errors.
    P : (..., n, n) array_like
        Their covariances (positive definite).

    Returns
    -------
    numpy.ndarray
        Shape ``err.shape[:-1]``.
    """
    e = np.asarray(err, dtype=float)
    P = np.asarray(P, dtype=float)
    if P.shape != e.shape + e.shape[-1:]:
        raise ValueError(f"P must have shape {e.shape + e.shape[-1:]}, got {P.shape}")
    L = np.linalg.cholesky(P)
    z = np.linalg.solve(L, e[..., None])[..., 0]
    return np.sum(z * z, axis=-1)


def chi2_bounds(dof: int, runs: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided ``level`` bounds of the mean of ``runs`` independent chi-square(``dof``) draws."""
    from scipy.stats import chi2

    a = 0.5 * (1.0 - level)
    return (float(chi2.ppf(a, dof * runs) / runs), float(chi2.ppf(1.0 - a, dof * runs) / runs))


# --------------------------------------------------------------------------- zero-jerk filter
def zero_jerk_model(T: float, jerk_psd: float, sigma: float) -> tuple[np.ndarray, ...]:
    """Discrete constant-acceleration model of one axis, state ``[p, v, a]``, white jerk.

    ``Phi = expm(A T)`` with ``A`` the triple integrator; the exact discrete covariance of
    white jerk with spectral density ``q``::

        Q = q [[T^5/20, T^4/8, T^3/6], [T^4/8, T^3/3, T^2/2], [T^3/6, T^2/2, T]]

    Parameters
    ----------
    T : float
        Sample period, s.
    jerk_psd : float
        ``q``, units^2 / s^5 (> 0).
    sigma : float
        Position measurement noise std (> 0).

    Returns
    -------
    Phi, H, Q, R : numpy.ndarray
        ``(3, 3)``, ``(1, 3)``, ``(3, 3)``, ``(1, 1)``.
    """
    T = _pos("T", T)
    q, s = _pos("jerk_psd", jerk_psd), _pos("sigma", sigma)
    Phi = np.array([[1.0, T, 0.5 * T * T], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
    Q = q * np.array([[T**5 / 20, T**4 / 8, T**3 / 6], [T**4 / 8, T**3 / 3, T**2 / 2],
                      [T**3 / 6, T**2 / 2, T]])
    return Phi, np.array([[1.0, 0.0, 0.0]]), Q, np.array([[s * s]])


def zero_jerk_psd(T: float, sigma: float, target_std: float, which: int = 0) -> float:
    """Jerk spectral density for which the steady-state a-posteriori std of ``[p, v, a][which]``
    equals ``target_std`` (root of a monotone function in ``log q``, by Brent's method).

    Raises
    ------
    ValueError
        When ``target_std`` is not reachable (the position std is below ``sigma`` for any ``q``).
    """
    if which not in (0, 1, 2):
        raise ValueError(f"which must be 0 (position), 1 (velocity) or 2 (acceleration), got {which!r}")
    target = _pos("target_std", target_std)

    def gap(log_q: float) -> float:
        kf = steady_state_kalman(*zero_jerk_model(T, math.exp(log_q), sigma))
        return math.log(math.sqrt(kf.P_post[which, which]) / target)

    lo, hi = math.log(1e-30), math.log(1e30)
    if gap(lo) * gap(hi) > 0.0:
        raise ValueError(f"no jerk PSD gives std {target_std} for state {which} (T={T}, sigma={sigma})")
    return math.exp(scipy.optimize.brentq(gap, lo, hi, xtol=1e-12))


def _pos(name: str, v: float) -> float:
    f = float(v)
    if not (math.isfinite(f) and f > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    return f


class ZeroJerkFilter:
    """Steady-state zero-jerk (constant-acceleration) Kalman filter on ``n_axes`` positions.

    Per axis ``x(k|k) = A x(k-1|k-1) + K y(k)``, ``A = (I - K H) Phi``: positions in,
    filtered position, velocity and acceleration out.  A constant acceleration (a quadratic
    position) is inside the model, so it is followed with zero steady-state bias.

    Parameters
    ----------
    T : float
        Sample period, s.
    jerk_psd : float or (n_axes,) array_like
        White-jerk spectral density per axis.
    sigma : float or (n_axes,) array_like
        Position noise std per axis.
    n_axes : int
        Number of independent axes.

    Attributes
    ----------
    kalman : list of SteadyStateKalman
        Per axis (DARE solution, gains, poles).
    K : (3, n_axes) numpy.ndarray
        Filter gains ``K_filter``.
    A : (n_axes, 3, 3) numpy.ndarray
        Filter transition ``(I - K H) Phi``.
    """

    def __init__(self, T: float, jerk_psd: float | Sequence[float], sigma: float | Sequence[float],
                 n_axes: int = 1) -> None:
        if int(n_axes) != n_axes or n_axes < 1:
            raise ValueError(f"n_axes must be a positive integer, got {n_axes!r}")
        self.T, self.n_axes = _pos("T", T), int(n_axes)
        q = np.broadcast_to(np.asarray(jerk_psd, dtype=float), (self.n_axes,))
        s = np.broadcast_to(np.asarray(sigma, dtype=float), (self.n_axes,))
        self.models = [zero_jerk_model(self.T, qi, si) for qi, si in zip(q, s)]
        self.kalman: list[SteadyStateKalman] = [steady_state_kalman(*m) for m in self.models]
        self.K = np.column_stack([kf.K_filter[:, 0] for kf in self.kalman])
        H = self.models[0][1]
        self.A = np.stack([(np.eye(3) - kf.K_filter @ H) @ m[0] for kf, m in zip(self.kalman, self.models)])
        self.state = np.zeros((3, self.n_axes))

    @property
    def std(self) -> np.ndarray:
        """Steady-state a-posteriori std of ``[p, v, a]`` per axis, ``(3, n_axes)``."""
        return np.column_stack([np.sqrt(np.diag(kf.P_post)) for kf in self.kalman])

    def reset(self, x0: np.ndarray) -> None:
        """Set the state ``x(-1|-1)``, ``(3, n_axes)`` (rows p, v, a)."""
        self.state = self._state0(x0)

    def step(self, y: np.ndarray) -> np.ndarray:
        """Process one sample ``y`` (``(n_axes,)``); returns ``x(k|k)``, ``(3, n_axes)``."""
        y = np.asarray(y, dtype=float).reshape(self.n_axes)
        if not np.all(np.isfinite(y)):
            raise ValueError("ZeroJerkFilter.step: y contains NaN or Inf")
        self.state = np.einsum("aij,ja->ia", self.A, self.state) + self.K * y
        return self.state.copy()

    def run(self, y: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """Filter a whole sequence at once (``scipy.signal.lfilter`` per state and axis).

        Parameters
        ----------
        y : (N,) or (N, n_axes) array_like
            Position samples.
        x0 : (3, n_axes) array_like, optional
            ``x(-1|-1)``; default zeros.  Does not touch :attr:`state`.

        Returns
        -------
        (N, 3, n_axes) numpy.ndarray
            ``x(k|k)`` for every sample.
        """
        Y = np.asarray(y, dtype=float)
        if Y.ndim == 1 and self.n_axes == 1:
            Y = Y[:, None]
        if Y.ndim != 2 or Y.shape[1] != self.n_axes or not np.all(np.isfinite(Y)):
            raise ValueError(f"y must be finite with shape (N, {self.n_axes}), got {np.shape(y)}")
        X0 = self._state0(np.zeros((3, self.n_axes)) if x0 is None else x0)
        out = np.empty((Y.shape[0], 3, self.n_axes))
        for a in range(self.n_axes):
            out[:, :, a] = _lti_response(self.A[a], self.K[:, a], Y[:, a], X0[:, a])
        return out

    def frequency_response(self, w: np.ndarray) -> np.ndarray:
        """Response of the estimates ``[p, v, a]`` to the measured position at ``w`` rad/s.

        Parameters
        ----------
        w : (F,) array_like
            Angular frequencies, rad/s, below the Nyquist frequency ``pi / T``.

        Returns
        -------
        (F, 3, n_axes) numpy.ndarray of complex
            ``z (z I - A)^-1 K`` at ``z = exp(j w T)``; an ideal filter would give
            ``[1, j w, -w^2]``.
        """
        w = np.atleast_1d(np.asarray(w, dtype=float))
        if w.ndim != 1 or not np.all(np.isfinite(w)) or np.any(np.abs(w) * self.T >= np.pi):
            raise ValueError(f"w must be finite frequencies below pi/T = {np.pi / self.T:.6g} rad/s")
        out = np.empty((w.size, 3, self.n_axes), dtype=complex)
        for a in range(self.n_axes):
            num, den = scipy.signal.ss2tf(self.A[a], self.K[:, a:a + 1], self.A[a], self.K[:, a:a + 1])
            for i in range(3):
                out[:, i, a] = scipy.signal.freqz(num[i], den, worN=w * self.T)[1]
        return out

    def _state0(self, x0: np.ndarray) -> np.ndarray:
        X0 = np.asarray(x0, dtype=float)
        if X0.shape == (3,) and self.n_axes == 1:
            X0 = X0[:, None]
        if X0.shape != (3, self.n_axes) or not np.all(np.isfinite(X0)):
            raise ValueError(f"x0 must be finite with shape (3, {self.n_axes}), got {np.shape(x0)}")
        return X0.copy()


def _lti_response(A: np.ndarray, K: np.ndarray, y: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """``x_k = A x_{k-1} + K y_k`` from ``x_{-1} = x0``, each component through ``lfilter``.

    As a transfer function in ``z^-1``: ``X = (I - A z^-1)^-1 K Y``, denominator
    ``det(I - A z^-1)``; the initial state enters as the past outputs ``x_{-1}, x_{-2} = A^-1
    x_{-1}, ...`` with zero past inputs (``A`` is invertible: ``det A = 1 - K_0 > 0``).
    """
    n = A.shape[0]
    num, den = scipy.signal.ss2tf(A, K[:, None], A, K[:, None])
    past = [x0]
    Ainv = np.linalg.inv(A)
    for _ in range(n - 1):
        past.append(Ainv @ past[-1])
    out = np.empty((y.size, n))
    for i in range(n):
        zi = scipy.signal.lfiltic(num[i], den, [p[i] for p in past], np.zeros(n))
        out[:, i] = scipy.signal.lfilter(num[i], den, y, zi=zi)[0]
    return out
