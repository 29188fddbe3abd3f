"""Discrete LQR, the LQG loop in both estimator forms, closed-loop covariance, Ziegler-Nichols.

Timing convention of the LQG loop (plant as in :mod:`runtime.estimation`)::

    x(k+1) = Phi x(k) + Gamma u(k) + w(k),   E[w w^T] = Q   (w added to x(k+1))
    y(k)   = H x(k) + v(k),                  E[v v^T] = R

The estimator state is the one-step prediction ``x(k|k-1)`` in both forms.

``form='current'`` (control from the filtered estimate)::

    x(k|k)   = x(k|k-1) + L_f (y(k) - H x(k|k-1)),   L_f = K_filter
    u(k)     = -K x(k|k)
    x(k+1|k) = Phi x(k|k) + Gamma u(k)

``form='predictor'`` (control from the prediction; Matlab's discrete ``lqgreg`` default)::

    u(k)     = -K x(k|k-1)
    x(k+1|k) = Phi x(k|k-1) + Gamma u(k) + L_p (y(k) - H x(k|k-1)),   L_p = K_predictor

With ``e(k) = x(k) - x(k|k-1)`` the loop is linear in ``z = [x; e]``:
``z(k+1) = A_cl z(k) + B_w w(k) + B_v v(k)`` (see :func:`lqg_closed_loop`), and its steady
covariance solves ``Z = A_cl Z A_cl^T + B_w Q B_w^T + B_v R B_v^T``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.linalg

from runtime.estimation import steady_state_kalman
from runtime.validation import as_matrix

__all__ = [
    "dlqr",
    "dlyap",
    "lqg_closed_loop",
    "LQGCovariance",
    "lqg_covariance",
    "LQGSimulation",
    "simulate_lqg",
    "PIDGains",
    "ziegler_nichols",
]

_FORMS = ("current", "predictor")


def dlqr(Phi: np.ndarray, Gamma: np.ndarray, Q: np.ndarray, R: np.ndarray,
         N: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete linear-quadratic regulator, ``u(k) = -K x(k)``.

    Minimizes ``sum x^T Q x + u^T R u + 2 x^T N u`` subject to
    ``x(k+1) = Phi x(k) + Gamma u(k)`` (python-control's ``dlqr`` convention).

    Parameters
    ----------
    Phi : (n, n) array_like
    Gamma : (n, p) array_like
    Q : (n, n) array_like
        State weight (symmetric PSD).
    R : (p, p) array_like
        Input weight (symmetric PD).
    N : (n, p) array_like, optional
        Cross weight.

    Returns
    -------
    K : (p, n) numpy.ndarray
        ``(R + Gamma^T S Gamma)^-1 (Gamma^T S Phi + N^T)``.
    S : (n, n) numpy.ndarray
        DARE solution (cost-to-go matrix).
    E : (n,) numpy.ndarray
        Closed-loop eigenvalues ``eig(Phi - Gamma K)``.

    Raises
    ------
    numpy.linalg.LinAlgError
        When no stabilizing solution exists.
    """
    Phi = as_matrix("Phi", Phi, square=True)
    n = Phi.shape[0]
    Gamma = as_matrix("Gamma", Gamma, rows=n)
    p = Gamma.shape[1]
    Q = as_matrix("Q", Q, rows=n, psd=True)
    R = as_matrix("R", R, rows=p, pd=True)
    N = np.zeros((n, p)) if N is None else as_matrix("N", N, rows=n, cols=p)
    try:
        S = scipy.linalg.solve_discrete_are(Phi, Gamma, Q, R, s=N)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise np.linalg.LinAlgError(
            f"dlqr: no stabilizing DARE solution ({exc}); is (Phi, Gamma) stabilizable?") from None
    S = 0.5 * (S + S.T)
    K = np.linalg.solve(R + Gamma.T @ S @ Gamma, Gamma.T @ S @ Phi + N.T)
    return K, S, np.linalg.eigvals(Phi - Gamma @ K)


def dlyap(A: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Steady covariance of ``z(k+1) = A z(k) + noise``: ``X = A X A^T + W``.

    Parameters
    ----------
    A : (n, n) array_like
        Strictly stable (spectral radius < 1).
    W : (n, n) array_like
        Noise covariance entering per step (symmetric PSD).

    Returns
    -------
    (n, n) numpy.ndarray
        Symmetric ``X`` (``scipy.linalg.solve_discrete_lyapunov``).

    Raises
    ------
    ValueError
        If ``A`` is not strictly stable (no steady covariance exists).
    """
    A = as_matrix("A", A, square=True)
    W = as_matrix("W", W, rows=A.shape[0], psd=True)
    rho = np.max(np.abs(np.linalg.eigvals(A))) if A.size else 0.0
    if rho >= 1.0:
        raise ValueError(f"A must be strictly stable for a steady covariance (|eig| = {rho:.6g})")
    X = scipy.linalg.solve_discrete_lyapunov(A, W)
    return 0.5 * (X + X.T)


def _check_loop(Phi, Gamma, H, K, QN, RN) -> tuple[np.ndarray, ...]:
    Phi = as_matrix("Phi", Phi, square=True)
    n = Phi.shape[0]
    Gamma = as_matrix("Gamma", Gamma, rows=n)
    H = as_matrix("H", H, cols=n)
    K = as_matrix("K", K, rows=Gamma.shape[1], cols=n)
    QN = as_matrix("QN", QN, rows=n, psd=True)
    RN = as_matrix("RN", RN, rows=H.shape[0], pd=True)
    return Phi, Gamma, H, K, QN, RN


def _check_form(form: str) -> None:
    if form not in _FORMS:
        raise ValueError(f"form must be one of {_FORMS}, got {form!r}")


def _estimator_gain(Phi, H, QN, RN, L, form: str) -> np.ndarray:
    """The gain the form uses: given ``L`` or the steady-state Kalman filter's."""
    if L is not None:
        return as_matrix("L", L, rows=Phi.shape[0], cols=H.shape[0])
    kf = steady_state_kalman(Phi, H, QN, RN)
    return kf.K_filter if form == "current" else kf.K_predictor


def lqg_closed_loop(Phi: np.ndarray, Gamma: np.ndarray, H: np.ndarray, K: np.ndarray,
                    L: np.ndarray, form: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-loop LQG matrices on ``z = [x; e]``, ``e = x - x(k|k-1)``.

    ``current`` (``L`` = filter gain ``L_f``)::

        A_cl = [[Phi - Gamma K, Gamma K (I - L_f H)], [0, Phi (I - L_f H)]]
        B_w  = [[I], [I]],   B_v = [[-Gamma K L_f], [-Phi L_f]]

    ``predictor`` (``L`` = predictor gain ``L_p``)::

        A_cl = [[Phi - Gamma K, Gamma K], [0, Phi - L_p H]]
        B_w  = [[I], [I]],   B_v = [[0], [-L_p]]

    Parameters
    ----------
    Phi : (n, n) array_like
    Gamma : (n, p) array_like
    H : (m, n) array_like
    K : (p, n) array_like
        Regulator gain, ``u = -K x_hat``.
    L : (n, m) array_like
        Estimator gain of the chosen form.
    form : {'current', 'predictor'}

    Returns
    -------
    A_cl : (2n, 2n) numpy.ndarray
    B_w : (2n, n) numpy.ndarray
    B_v : (2n, m) numpy.ndarray
    """
    _check_form(form)
    Phi = as_matrix("Phi", Phi, square=True)
    n = Phi.shape[0]
    Gamma = as_matrix("Gamma", Gamma, rows=n)
    H = as_matrix("H", H, cols=n)
    K = as_matrix("K", K, rows=Gamma.shape[1], cols=n)
    L = as_matrix("L", L, rows=n, cols=H.shape[0])
    GK, eye = Gamma @ K, np.eye(n)
    if form == "current":
        IKH = eye - L @ H
        A_cl = np.block([[Phi - GK, GK @ IKH], [np.zeros((n, n)), Phi @ IKH]])
        B_v = np.vstack([-GK @ L, -Phi @ L])
    else:
        A_cl = np.block([[Phi - GK, GK], [np.zeros((n, n)), Phi - L @ H]])
        B_v = np.vstack([np.zeros((n, H.shape[0])), -L])
    return A_cl, np.vstack([eye, eye]), B_v


def _estimate_map(H: np.ndarray, L: np.ndarray, form: str) -> tuple[np.ndarray, np.ndarray]:
    """``x_hat = M z + N v`` for the estimate the control law uses."""
    n = H.shape[1]
    if form == "current":  # x(k|k) = x - (I - L_f H) e + L_f v
        return np.hstack([np.eye(n), -(np.eye(n) - L @ H)]), L
    return np.hstack([np.eye(n), -np.eye(n)]), np.zeros((n, H.shape[0]))


@dataclass(frozen=True)
class LQGCovariance:
    """Steady-state covariances of the LQG loop.

    Attributes
    ----------
    X : (n, n) numpy.ndarray
        State covariance ``E[x x^T]``.
    X_hat : (n, n) numpy.ndarray
        Covariance of the estimate the control law uses (``x(k|k)`` or ``x(k|k-1)``).
    P : (n, n) numpy.ndarray
        Covariance of that estimate's error ``x - x_hat``.
    U : (p, p) numpy.ndarray
        Control covariance ``K X_hat K^T``.
    Z : (2n, 2n) numpy.ndarray
        Covariance of ``[x; x - x(k|k-1)]``.
    A_cl : (2n, 2n) numpy.ndarray
        Closed-loop matrix on that state.
    L : (n, m) numpy.ndarray
        Estimator gain used.
    form : str
        ``'current'`` or ``'predictor'``.
    """

    X: np.ndarray
    X_hat: np.ndarray
    P: np.ndarray
    U: np.ndarray
    Z: np.ndarray
    A_cl: np.ndarray
    L: np.ndarray
    form: str


def lqg_covariance(Phi: np.ndarray, Gamma: np.ndarray, H: np.ndarray, K: np.ndarray,
                   QN: np.ndarray, RN: np.ndarray, *, form: str = "predictor",
                   L: np.ndarray | None = None) -> LQGCovariance:
    """Steady-state covariance of the LQG loop from a discrete Lyapunov equation.

    Parameters
    ----------
    Phi : (n, n) array_like
    Gamma : (n, p) array_like
    H : (m, n) array_like
    K : (p, n) array_like
        Regulator gain (``u = -K x_hat``), e.g. from :func:`dlqr`.
    QN : (n, n) array_like
        Process-noise covariance (``w`` added to ``x(k+1)``).
    RN : (m, m) array_like
        Measurement-noise covariance.
    form : {'current', 'predictor'}
        Which estimate feeds the regulator (module docstring).
    L : (n, m) array_like, optional
        Estimator gain of that form (filter gain for ``'current'``, predictor gain for
        ``'predictor'``); default: the steady-state Kalman gain for ``QN`` and ``RN``.

    Returns
    -------
    LQGCovariance

    Raises
    ------
    ValueError
        Bad inputs, or a closed loop that is not strictly stable.
    """
    _check_form(form)
    Phi, Gamma, H, K, QN, RN = _check_loop(Phi, Gamma, H, K, QN, RN)
    n = Phi.shape[0]
    L = _estimator_gain(Phi, H, QN, RN, L, form)
    A_cl, B_w, B_v = lqg_closed_loop(Phi, Gamma, H, K, L, form)
    Z = dlyap(A_cl, B_w @ QN @ B_w.T + B_v @ RN @ B_v.T)
    M, Nv = _estimate_map(H, L, form)
    # v(k) is independent of z(k) (z(k) holds noise up to k-1 only).
    X_hat = M @ Z @ M.T + Nv @ RN @ Nv.T
    # Error of the used estimate: x - x_hat = -M_e e - Nv v with M = [I, M_e].
    M_e = M[:, n:]
    P = M_e @ Z[n:, n:] @ M_e.T + Nv @ RN @ Nv.T
    sym = lambda A: 0.5 * (A + A.T)
    return LQGCovariance(Z[:n, :n], sym(X_hat), sym(P), sym(K @ X_hat @ K.T), Z, A_cl, L, form)


@dataclass(frozen=True)
class LQGSimulation:
    """Sample statistics of a Monte Carlo run of the LQG loop.

    Attributes
    ----------
    X : (n, n) numpy.ndarray
        Sample state covariance, pooled over runs and the steps after ``burn_in``.
    X_hat : (n, n) numpy.ndarray
        Sample covariance of the estimate the control law used.
    U : (p, p) numpy.ndarray
        Sample control covariance.
    n_samples : int
        Number of pooled samples (runs x kept steps; they are correlated in time).
    x_final : (n_runs, n) numpy.ndarray
        States at the last step (independent across runs).
    """

    X: np.ndarray
    X_hat: np.ndarray
    U: np.ndarray
    n_samples: int
    x_final: np.ndarray


def _psd_factor(name: str, C: np.ndarray) -> np.ndarray:
    """``F`` with ``F F^T = C`` for a PSD ``C`` (eigen-factor: works when singular)."""
    w, V = np.linalg.eigh(C)
    if w.size and w[0] < -1e-10 * max(w[-1], 1.0):
        raise ValueError(f"{name} must be positive semi-definite")
    return V * np.sqrt(np.clip(w, 0.0, None))


def simulate_lqg(Phi: np.ndarray, Gamma: np.ndarray, H: np.ndarray, K: np.ndarray,
                 QN: np.ndarray, RN: np.ndarray, *, form: str = "predictor",
                 L: np.ndarray | None = None, n_runs: int = 1000, n_steps: int = 500,
                 burn_in: int = 100, seed: int | None = 0) -> LQGSimulation:
    """Direct simulation of the linear LQG loop with Gaussian noise, vectorized over runs.

    Runs the plant and estimator equations of the module docstring (not the augmented
    matrices), all runs at once, from ``x = x_hat = 0``; a Python loop runs over time only.

    Parameters
    ----------
    Phi, Gamma, H, K, QN, RN, form, L
        As in :func:`lqg_covariance`.
    n_runs : int
        Independent runs.
    n_steps : int
        Steps per run, including ``burn_in``.
    burn_in : int
        Initial steps left out of the statistics (transient from zero).
    seed : int or None
        Seed of ``numpy.random.default_rng``.

    Returns
    -------
    LQGSimulation
    """
    _check_form(form)
    Phi, Gamma, H, K, QN, RN = _check_loop(Phi, Gamma, H, K, QN, RN)
    if not (int(n_runs) >= 1 and 0 <= int(burn_in) < int(n_steps)):
        raise ValueError(f"need n_runs >= 1 and 0 <= burn_in < n_steps, got "
                         f"n_runs={n_runs}, n_steps={n_steps}, burn_in={burn_in}")
    L = _estimator_gain(Phi, H, QN, RN, L, form)
    n, m, p = Phi.shape[0], H.shape[0], Gamma.shape[1]
    Fw, Fv = _psd_factor("QN", QN), _psd_factor("RN", RN)
    rng = np.random.default_rng(seed)
    x, xp = np.zeros((n_runs, n)), np.zeros((n_runs, n))
    sums = {"x": np.zeros((n, n)), "xh": np.zeros((n, n)), "u": np.zeros((p, p))}
    for k in range(int(n_steps)):
        w = rng.standard_normal((n_runs, n)) @ Fw.T
        v = rng.standard_normal((n_runs, m)) @ Fv.T
        innov = x @ H.T + v - xp @ H.T
        if form == "current":
            x_hat = xp + innov @ L.T
            u = -x_hat @ K.T
            xp = x_hat @ Phi.T + u @ Gamma.T
        else:
            x_hat = xp
            u = -x_hat @ K.T
            xp = xp @ Phi.T + u @ Gamma.T + innov @ L.T
        if k >= burn_in:
            sums["x"] += x.T @ x
            sums["xh"] += x_hat.T @ x_hat
            sums["u"] += u.T @ u
        x = x @ Phi.T + u @ Gamma.T + w
    count = int(n_runs) * (int(n_steps) - int(burn_in))
    return LQGSimulation(sums["x"] / count, sums["xh"] / count, sums["u"] / count, count, x)


# --------------------------------------------------------------------------- Ziegler-Nichols
class PIDGains(NamedTuple):
    """PID gains ``u = Kp e + Ki I(e) + Kd de/dt`` (``I`` as documented by the producer)."""

    Kp: float
    Ki: float
    Kd: float


# Ultimate-gain (closed-loop) Ziegler-Nichols family: (Kp / K_U, Ti / P_U, Td / P_U).
# Classic rows from Ziegler & Nichols (1942); 'pessen', 'some_overshoot', 'no_overshoot'
# are the usual later variants (Pessen 1954 and the overshoot-limited rules).
_ZN_RULES: dict[str, tuple[float, float | None, float]] = {
    "p": (0.5, None, 0.0),
    "pi": (0.45, 1 / 1.2, 0.0),
    "pd": (0.8, None, 1 / 8),
    "classic_pid": (0.6, 1 / 2, 1 / 8),
    "pessen": (0.7, 1 / 2.5, 3 / 20),
    "some_overshoot": (1 / 3, 1 / 2, 1 / 3),
    "no_overshoot": (0.2, 1 / 2, 1 / 3),
}


def ziegler_nichols(K_U: float, P_U: float, rule: str = "classic_pid",
                    f: float | None = None) -> PIDGains:
    """PID gains from the ultimate gain ``K_U`` and ultimate period ``P_U``.

    ``Kp = a K_U``, ``Ti = b P_U``, ``Td = c P_U`` with ``(a, b, c)`` from the rule table
    (``classic_pid``: 0.6, 1/2, 1/8); ``Ki = Kp / Ti`` and ``Kd = Kp Td`` (parallel form).

    With a sampling frequency ``f`` the integral gain is returned per sample,
    ``Ki = Kp / (Ti f)``, for an integral term accumulated as the plain sum of sampled errors
    ``sum_j e(j)``; ``Kd`` stays a continuous-time gain on ``de/dt``.  That is HOMER's
    eq. 6.11, ``K_P = 0.6 K_U, K_I = 2 K_P / (P_U f), K_D = K_P P_U / 8`` at ``f = 50`` Hz,
    which reproduces Table IV (K_U 88 / 110, P_U 0.6 s -> 52.8/3.52/3.96 and 66/4.4/4.95,
    printed 53/3.5/4 and 66/4.4/5.0).

    Parameters
    ----------
    K_U : float
        Ultimate (marginally stable proportional) gain, > 0.
    P_U : float
        Ultimate oscillation period [s], > 0.
    rule : str
        One of ``'p', 'pi', 'pd', 'classic_pid', 'pessen', 'some_overshoot', 'no_overshoot'``.
    f : float, optional
        Sampling frequency [Hz] of the error sum; ``None`` for the continuous ``Ki``.

    Returns
    -------
    PIDGains
        ``(Kp, Ki, Kd)``; ``Ki = 0`` for rules without integral action.
    """
    if rule not in _ZN_RULES:
        raise ValueError(f"rule must be one of {sorted(_ZN_RULES)}, got {rule!r}")
    for name, val in (("K_U", K_U), ("P_U", P_U)) + ((("f", f),) if f is not None else ()):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be finite and positive, got {val}")
    a, b, c = _ZN_RULES[rule]
    Kp = a * K_U
    Ki = 0.0 if b is None else Kp / (b * P_U)
    if f is not None:
        Ki /= f
    return PIDGains(float(Kp), float(Ki), float(Kp * c * P_U))
