"""The continuous-discrete EKF: compiled RK4 prediction of ``(x, P)``, Joseph-form updates;
filter consistency checks (NEES, chi-square bounds)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from runtime.casadi_tools import BufferedFunction, make_function
from runtime.plant import rk4
from runtime.validation import as_matrix, as_vector, finite, positive

__all__ = ["Sensor", "Update", "ContinuousDiscreteEKF", "nees", "chi2_bounds", "JIT_FLAGS"]

JIT_FLAGS = ("-O0",)  # the RK4 step of (x, P) is a large function: -O0 compiles it much faster than -O1


@dataclass(frozen=True)
class Sensor:
    """One measurement channel ``y = h(x) + v``, ``E[v v^T] = RN``.

    Attributes
    ----------
    name : str
        Name used in :meth:`ContinuousDiscreteEKF.update` and :meth:`TimestampedEKF.add_measurement`.
    h : casadi.Function
        ``(x) -> y`` (SX-expandable).
    RN : (m, m) array_like
        Measurement-noise covariance (symmetric positive definite).
    wrap : tuple of int
        Innovation components that are angles, wrapped to ``(-pi, pi]``.
    """

    name: str
    h: ca.Function
    RN: np.ndarray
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
        Innovation covariance ``H P H^T + RN``.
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
        JIT-compile the prediction and updates (gcc, ``-O0``): a compilation once, then
        several times faster calls.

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
        self.max_step = positive("max_step", max_step)
        x, u = ca.SX.sym("x", self.n), ca.SX.sym("u", self.n_u)
        Gx = self._noise_input(G, x)
        self.Qc = as_matrix("Qc", Qc, rows=Gx.shape[1], cols=Gx.shape[1], psd=True)
        self.f = f
        self.sensors: dict[str, Sensor] = {}
        self._order: dict[str, int] = {}
        for s in sensors:
            self._add_sensor(s)
        self._step = BufferedFunction(self._rk4_step(f, x, u, Gx, jit))
        self._updates = {name: BufferedFunction(self._update_function(s, jit))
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
        RN = as_matrix(f"sensor {s.name!r} RN", s.RN, rows=m, cols=m, pd=True)
        if any(not 0 <= i < m for i in s.wrap):
            raise ValueError(f"sensor {s.name!r}: wrap indices must lie in [0, {m}), got {s.wrap}")
        self._order[s.name] = len(self.sensors)
        self.sensors[s.name] = Sensor(s.name, h, RN, tuple(int(i) for i in s.wrap))

    def _rk4_step(self, f: ca.Function, x: ca.SX, u: ca.SX, Gx: ca.SX, jit: bool) -> ca.Function:
        """One RK4 step of ``(x, P)`` over ``h``: ``P_dot = F P + P F^T + G Qc G^T``."""
        P, h = ca.SX.sym("P", self.n, self.n), ca.SX.sym("h")
        Qc = ca.SX(self.Qc)
        xs = ca.SX.sym("xs", self.n)
        fx = f(xs, u)
        F = ca.jacobian(fx, xs)
        G = ca.substitute(Gx, x, xs)
        rates = ca.Function("rates", [xs, P, u], [fx, F @ P + P @ F.T + G @ Qc @ G.T])
        x1, P1 = rk4(lambda xx, PP: rates(xx, PP, u), (x, P), h)
        return make_function("ekf_rk4", [x, P, u, h], [x1, 0.5 * (P1 + P1.T)], jit=jit, flags=JIT_FLAGS)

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
        RN = ca.SX(s.RN)
        S = H @ P @ H.T + RN
        S = 0.5 * (S + S.T)
        Kt = ca.solve(S, H @ P)  # K^T = S^-1 H P
        K = Kt.T
        IKH = ca.SX.eye(self.n) - K @ H
        P1 = IKH @ P @ IKH.T + K @ RN @ K.T
        nis = nu.T @ ca.solve(S, nu)
        return make_function(f"ekf_update_{s.name}", [x, P, y],
                             [x + K @ nu, 0.5 * (P1 + P1.T), nu, S, nis], jit=jit, flags=JIT_FLAGS)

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
        dt = finite("dt", dt)
        if dt < 0.0:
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
