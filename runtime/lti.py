"""Linear time-invariant helpers: discretization, noise, controllability, rank-drop scans.

Everything here is generic: matrices in, matrices out, no model names.  The discrete-time
convention used throughout ``runtime`` is

    x(k+1) = Phi x(k) + Gamma u(k) + w(k),   E[w w^T] = QN,
    y(k)   = H x(k) + v(k),                  E[v v^T] = RN,

with ``Phi, Gamma`` from a zero-order hold over the sample period ``Ts`` (Matlab ``c2d``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from runtime.validation import as_matrix, period

__all__ = [
    "c2d",
    "discretize_noise",
    "process_noise",
    "ctrb",
    "obsv",
    "RankInfo",
    "rank_info",
    "RankDrop",
    "rank_drop_scan",
]


# --------------------------------------------------------------------------- discretization
def c2d(F: np.ndarray, G: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization of ``xdot = F x + G u``.

    Uses ``expm([[F, G], [0, 0]] Ts) = [[Phi, Gamma], [0, I]]``, exact for piecewise-constant
    inputs (Matlab ``c2d(..., 'zoh')``).

    Parameters
    ----------
    F : (n, n) array_like
        Continuous state matrix.
    G : (n, m) array_like
        Continuous input matrix (``m`` may be 0).
    Ts : float
        Sample period [s].

    Returns
    -------
    Phi : (n, n) numpy.ndarray
        ``expm(F Ts)``.
    Gamma : (n, m) numpy.ndarray
        ``int_0^Ts expm(F s) ds G``.
    """
    F = as_matrix("F", F, square=True)
    n = F.shape[0]
    G = np.zeros((n, 0)) if np.size(G) == 0 else as_matrix("G", G, rows=n)
    Ts = period(Ts)
    m = G.shape[1]
    block = np.zeros((n + m, n + m))
    block[:n, :n] = F
    block[:n, n:] = G
    E = scipy.linalg.expm(block * Ts)
    return E[:n, :n], E[:n, n:]


def discretize_noise(F: np.ndarray, Qc: np.ndarray, Ts: float) -> np.ndarray:
    """Discrete covariance of continuous white noise over one period (Van Loan, 1978).

    For ``xdot = F x + w`` with ``E[w(t) w(s)^T] = Qc delta(t - s)`` returns
    ``Qd = int_0^Ts expm(F s) Qc expm(F s)^T ds``, from
    ``expm([[-F, Qc], [0, F^T]] Ts) = [[., Phi^-1 Qd], [0, Phi^T]]``.

    Parameters
    ----------
    F : (n, n) array_like
        Continuous state matrix.
    Qc : (n, n) array_like
        Power spectral density of the white noise (already mapped into state space, e.g.
        ``G Qw G^T``), symmetric positive semi-definite.
    Ts : float
        Sample period [s].

    Returns
    -------
    (n, n) numpy.ndarray
        Symmetric ``Qd``.
    """
    F = as_matrix("F", F, square=True)
    n = F.shape[0]
    Qc = as_matrix("Qc", Qc, rows=n, psd=True)
    Ts = period(Ts)
    block = np.zeros((2 * n, 2 * n))
    block[:n, :n] = -F
    block[:n, n:] = Qc
    block[n:, n:] = F.T
    E = scipy.linalg.expm(block * Ts)
    Qd = E[n:, n:].T @ E[:n, n:]
    return 0.5 * (Qd + Qd.T)


def process_noise(Gamma_d: np.ndarray, W: np.ndarray, T: np.ndarray | None = None) -> np.ndarray:
    """Discrete process-noise covariance ``Q = T Gamma_d W Gamma_d^T T^T``.

    ``Gamma_d`` maps the physical disturbances ``w`` (covariance ``W``) into the state
    increment ``delta x(k+1) = Gamma_d w``.  ``T`` re-expresses the state at another
    reference point (``x_C = T x_A``), so the covariance moves as ``T Q T^T``.

    Parameters
    ----------
    Gamma_d : (n, p) or (N, n, p) array_like
        Disturbance input matrix, or a stack of them (a sweep).
    W : (p, p) or (p,) array_like
        Disturbance covariance, or its diagonal (variances).
    T : (n, n) or (N, n, n) array_like, optional
        State transform (one, or one per stacked ``Gamma_d``); identity when omitted.

    Returns
    -------
    (n, n) or (N, n, n) numpy.ndarray
        Symmetric positive semi-definite ``Q``.
    """
    G = np.asarray(Gamma_d, dtype=float)
    if G.ndim == 3:
        Gs = G
    else:
        Gs = as_matrix("Gamma_d", G)[None]
    if not np.all(np.isfinite(Gs)):
        raise ValueError("Gamma_d contains NaN or Inf")
    n, p = Gs.shape[1:]
    W_arr = np.asarray(W, dtype=float)
    if W_arr.ndim == 1:
        W_arr = np.diag(W_arr)
    W_arr = as_matrix("W", W_arr, rows=p, psd=True)
    if T is not None:
        Ta = np.asarray(T, dtype=float)
        Ta = as_matrix("T", Ta, rows=n, cols=n)[None] if Ta.ndim != 3 else Ta
        if Ta.shape[1:] != (n, n) or Ta.shape[0] not in (1, len(Gs)) or not np.all(np.isfinite(Ta)):
            raise ValueError(f"T must be ({n}, {n}) or ({len(Gs)}, {n}, {n}) and finite, got {Ta.shape}")
        Gs = Ta @ Gs
    Q = Gs @ W_arr @ np.swapaxes(Gs, 1, 2)
    Q = 0.5 * (Q + np.swapaxes(Q, 1, 2))
    return Q if G.ndim == 3 else Q[0]


# --------------------------------------------------------------------------- structure
def ctrb(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Controllability matrix ``[B, A B, ..., A^(n-1) B]``.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like

    Returns
    -------
    (n, n m) numpy.ndarray
    """
    A = as_matrix("A", A, square=True)
    B = as_matrix("B", B, rows=A.shape[0])
    blocks = [B]
    for _ in range(A.shape[0] - 1):
        blocks.append(A @ blocks[-1])
    return np.hstack(blocks)


def obsv(A: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Observability matrix ``[C; C A; ...; C A^(n-1)]``.

    Parameters
    ----------
    A : (n, n) array_like
    C : (p, n) array_like

    Returns
    -------
    (n p, n) numpy.ndarray
    """
    A = as_matrix("A", A, square=True)
    C = as_matrix("C", C, cols=A.shape[0])
    return ctrb(A.T, C.T).T  # duality: (A, C) observable iff (A^T, C^T) controllable


@dataclass(frozen=True)
class RankInfo:
    """Numerical rank of a matrix.

    Attributes
    ----------
    rank : int
        Number of singular values above ``tol``.
    singular_values : numpy.ndarray
        All singular values, descending.
    tol : float
        Threshold used.
    """

    rank: int
    singular_values: np.ndarray
    tol: float


def rank_info(M: np.ndarray, tol: float | None = None) -> RankInfo:
    """Rank and singular values of ``M``.

    Parameters
    ----------
    M : (p, q) array_like
    tol : float, optional
        Absolute threshold; default ``max(p, q) * eps * sigma_max`` (numpy's convention).

    Returns
    -------
    RankInfo
    """
    M = as_matrix("M", M)
    s = np.linalg.svd(M, compute_uv=False)
    if tol is None:
        tol = max(M.shape) * np.finfo(float).eps * (s[0] if s.size else 0.0)
    elif not np.isfinite(tol) or tol < 0:
        raise ValueError(f"tol must be a finite non-negative number, got {tol}")
    return RankInfo(int(np.sum(s > tol)), s, float(tol))


# --------------------------------------------------------------------------- rank-drop scan
@dataclass(frozen=True)
class RankDrop:
    """A parameter value where a matrix family loses rank.

    Attributes
    ----------
    param : float
        Location of the local minimum of the watched singular value.
    sigma : float
        The watched singular value ``sigma_r`` there (``r`` = generic rank of the family).
    sigma_rel : float
        ``sigma_r / sigma_1`` there.
    """

    param: float
    sigma: float
    sigma_rel: float


def _svals(matrix_fn: Callable[[float], np.ndarray], s: float) -> np.ndarray:
    return np.linalg.svd(as_matrix("matrix_fn(s)", matrix_fn(float(s))), compute_uv=False)


def _watched_sigma(matrix_fn: Callable[[float], np.ndarray], s: float, r: int,
                   normalize: bool) -> tuple[float, np.ndarray]:
    """``sigma_r`` (relative to ``sigma_1`` when ``normalize``) and all singular values."""
    sv = _svals(matrix_fn, s)
    return (sv[r - 1] / sv[0] if normalize else sv[r - 1]), sv


def _local_minima(g: np.ndarray) -> list[int]:
    """Indices of sampled local minima; an endpoint counts when below its neighbour."""
    idx = [i for i in range(1, g.size - 1) if g[i] <= g[i - 1] and g[i] < g[i + 1]]
    if g[0] < g[1]:
        idx.insert(0, 0)
    if g[-1] < g[-2]:
        idx.append(g.size - 1)
    return idx


def _polish(matrix_fn, s0: float, g0: float, r: int, normalize: bool,
            bounds: tuple[float, float]) -> tuple[float, float]:
    """Sharpen a minimum of ``sigma_r`` by root finding on a signed surrogate.

    Brent's bounded minimizer stops at about ``sqrt(eps) |s|``.  Near a simple drop
    ``f(s) = u^T M(s) v`` (``u, v`` the r-th singular vectors at the current estimate) is the
    analytic, sign-changing continuation of ``sigma_r``, so ``brentq`` pins the zero to
    round-off.  Tangential zeros (no sign change) keep the minimizer's estimate.
    """
    s_best, g_best = s0, g0
    for _ in range(3):
        U, _, Vt = np.linalg.svd(as_matrix("matrix_fn(s)", matrix_fn(float(s_best))))
        u, v = U[:, r - 1], Vt[r - 1]
        f = lambda s, u=u, v=v: float(u @ as_matrix("matrix_fn(s)", matrix_fn(float(s))) @ v)
        h = 1e-7 * max(abs(s_best), bounds[1] - bounds[0], 1e-300)
        a, b = max(s_best - h, bounds[0]), min(s_best + h, bounds[1])
        if not f(a) * f(b) < 0.0:
            break
        s_new = scipy.optimize.brentq(f, a, b, xtol=1e-15, rtol=4 * np.finfo(float).eps)
        g_new = _watched_sigma(matrix_fn, s_new, r, normalize)[0]
        if g_new > g_best:
            break
        converged = abs(s_new - s_best) <= 4 * np.finfo(float).eps * max(abs(s_new), 1.0)
        s_best, g_best = s_new, g_new
        if converged:
            break
    return s_best, g_best


def rank_drop_scan(
    matrix_fn: Callable[[float], np.ndarray],
    lo: float,
    hi: float,
    n: int = 401,
    *,
    normalize: bool = True,
    threshold: float | None = 1e-6,
    xtol: float = 1e-12,
    rank_rtol: float = 1e-9,
) -> list[RankDrop]:
    """Locate parameter values where the rank of ``matrix_fn(s)`` drops, ``s`` in ``[lo, hi]``.

    The family's generic rank ``r`` is the largest rank over the ``n`` samples (singular
    values above ``rank_rtol * sigma_1``, loose enough to ignore round-off zeros); the
    watched quantity is ``sigma_r(s)`` (divided by ``sigma_1(s)`` when ``normalize``), which
    vanishes exactly where the rank drops below ``r``.  Every sampled local minimum is refined
    by bounded Brent minimization (``scipy.optimize.minimize_scalar``) inside its two
    neighbouring grid cells, which stops near ``sqrt(eps) |s|``; a simple (sign-changing)
    drop is then pinned to round-off by ``scipy.optimize.brentq`` on the signed singular
    value (:func:`_polish`).  Tangential zeros keep the Brent estimate (~1e-8).

    Parameters
    ----------
    matrix_fn : callable
        ``s -> (p, q) array``; same shape for all ``s``.  Example: the observability matrix
        as a function of an antenna position.
    lo, hi : float
        Scan interval, ``lo < hi``.
    n : int
        Number of samples; two drops closer than ``(hi - lo) / (n - 1)`` may merge.
    normalize : bool
        Watch ``sigma_r / sigma_1`` instead of ``sigma_r`` (scale-free).
    threshold : float or None
        Report only minima whose watched value is at most this; ``None`` reports every local
        minimum (useful to see near-drops).
    xtol : float
        Absolute tolerance of the refinement.
    rank_rtol : float
        Relative singular-value threshold for the generic rank (keep below ``threshold``).

    Returns
    -------
    list of RankDrop
        Sorted by ``param``.  Empty when the family never loses rank in the interval.
    """
    lo, hi = float(lo), float(hi)
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ValueError(f"need finite lo < hi, got lo={lo}, hi={hi}")
    if int(n) < 3:
        raise ValueError(f"n must be at least 3, got {n}")
    grid = np.linspace(lo, hi, int(n))
    svals = [_svals(matrix_fn, s) for s in grid]
    if len({sv.size for sv in svals}) != 1:
        raise ValueError("matrix_fn must return matrices of one shape over [lo, hi]")
    r = max(int(np.sum(sv > rank_rtol * sv[0])) if sv.size else 0 for sv in svals)
    if r == 0:
        return []
    g = np.array([sv[r - 1] / sv[0] if normalize else sv[r - 1] for sv in svals])
    drops: list[RankDrop] = []
    for i in _local_minima(g):
        a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
        res = scipy.optimize.minimize_scalar(
            lambda s: _watched_sigma(matrix_fn, s, r, normalize)[0],
            bounds=(a, b), method="bounded", options={"xatol": xtol, "maxiter": 500})
        s_best, g_best = (res.x, res.fun) if res.fun <= g[i] else (grid[i], g[i])
        s_best, g_best = _polish(matrix_fn, s_best, g_best, r, normalize, (a, b))
        sv = _watched_sigma(matrix_fn, s_best, r, normalize)[1]
        if threshold is not None and g_best > threshold:
            continue
        if drops and abs(s_best - drops[-1].param) <= 10 * xtol:
            continue
        drops.append(RankDrop(float(s_best), float(sv[r - 1]), float(sv[r - 1] / sv[0])))
    return drops
