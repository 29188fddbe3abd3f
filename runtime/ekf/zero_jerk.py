"""The zero-jerk (constant-acceleration) Kalman filter of a motion-capture system."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.optimize
import scipy.signal

from runtime.estimation import SteadyStateKalman, steady_state_kalman
from runtime.validation import positive

__all__ = ["zero_jerk_model", "zero_jerk_psd", "ZeroJerkFilter"]


def zero_jerk_model(Ts: float, jerk_psd: float, sigma: float) -> tuple[np.ndarray, ...]:
    """Discrete constant-acceleration model of one axis, state ``[p, v, a]``, white jerk.

    ``Phi = expm(A Ts)`` with ``A`` the triple integrator; the exact discrete covariance of
    white jerk with spectral density ``q``::

        QN = q [[Ts^5/20, Ts^4/8, Ts^3/6], [Ts^4/8, Ts^3/3, Ts^2/2], [Ts^3/6, Ts^2/2, Ts]]

    Parameters
    ----------
    Ts : float
        Sample period, s.
    jerk_psd : float
        ``q``, units^2 / s^5 (> 0).
    sigma : float
        Position measurement noise std (> 0).

    Returns
    -------
    Phi, H, QN, RN : numpy.ndarray
        ``(3, 3)``, ``(1, 3)``, ``(3, 3)``, ``(1, 1)``: transition, measurement, process- and
        measurement-noise covariances.
    """
    T = positive("Ts", Ts)
    q, s = positive("jerk_psd", jerk_psd), positive("sigma", sigma)
    Phi = np.array([[1.0, T, 0.5 * T * T], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
    Q = q * np.array([[T**5 / 20, T**4 / 8, T**3 / 6], [T**4 / 8, T**3 / 3, T**2 / 2],
                      [T**3 / 6, T**2 / 2, T]])
    return Phi, np.array([[1.0, 0.0, 0.0]]), Q, np.array([[s * s]])


def zero_jerk_psd(Ts: float, sigma: float, target_std: float, which: int = 0) -> float:
    """Jerk spectral density for which the steady-state a-posteriori std of ``[p, v, a][which]``
    equals ``target_std`` (root of a monotone function in ``log q``, by Brent's method).

    Raises
    ------
    ValueError
        When ``target_std`` is not reachable (the position std is below ``sigma`` for any ``q``).
    """
    if which not in (0, 1, 2):
        raise ValueError(f"which must be 0 (position), 1 (velocity) or 2 (acceleration), got {which!r}")
    target = positive("target_std", target_std)

    def gap(log_q: float) -> float:
        kf = steady_state_kalman(*zero_jerk_model(Ts, math.exp(log_q), sigma))
        return math.log(math.sqrt(kf.P_post[which, which]) / target)

    lo, hi = math.log(1e-30), math.log(1e30)
    if gap(lo) * gap(hi) > 0.0:
        raise ValueError(f"no jerk PSD gives std {target_std} for state {which} (Ts={Ts}, sigma={sigma})")
    return math.exp(scipy.optimize.brentq(gap, lo, hi, xtol=1e-12))


class ZeroJerkFilter:
    """Steady-state zero-jerk (constant-acceleration) Kalman filter on ``n_axes`` positions.

    Per axis ``x(k|k) = A x(k-1|k-1) + K y(k)``, ``A = (I - K H) Phi``: positions in,
    filtered position, velocity and acceleration out.  A constant acceleration (a quadratic
    position) is inside the model, so it is followed with zero steady-state bias.

    Parameters
    ----------
    Ts : float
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

    def __init__(self, Ts: float, jerk_psd: float | Sequence[float], sigma: float | Sequence[float],
                 n_axes: int = 1) -> None:
        if int(n_axes) != n_axes or n_axes < 1:
            raise ValueError(f"n_axes must be a positive integer, got {n_axes!r}")
        self.Ts, self.n_axes = positive("Ts", Ts), int(n_axes)
        q = np.broadcast_to(np.asarray(jerk_psd, dtype=float), (self.n_axes,))
        s = np.broadcast_to(np.asarray(sigma, dtype=float), (self.n_axes,))
        self.models = [zero_jerk_model(self.Ts, qi, si) for qi, si in zip(q, s)]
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
            Angular frequencies, rad/s, below the Nyquist frequency ``pi / Ts``.

        Returns
        -------
        (F, 3, n_axes) numpy.ndarray of complex
            ``z (z I - A)^-1 K`` at ``z = exp(j w Ts)``; an ideal filter would give
            ``[1, j w, -w^2]``.
        """
        w = np.atleast_1d(np.asarray(w, dtype=float))
        if w.ndim != 1 or not np.all(np.isfinite(w)) or np.any(np.abs(w) * self.Ts >= np.pi):
            raise ValueError(f"w must be finite frequencies below pi/Ts = {np.pi / self.Ts:.6g} rad/s")
        out = np.empty((w.size, 3, self.n_axes), dtype=complex)
        for a in range(self.n_axes):
            num, den = scipy.signal.ss2tf(self.A[a], self.K[:, a:a + 1], self.A[a], self.K[:, a:a + 1])
            for i in range(3):
                out[:, i, a] = scipy.signal.freqz(num[i], den, worN=w * self.Ts)[1]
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
