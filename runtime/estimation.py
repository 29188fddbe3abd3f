"""Discrete Kalman filtering: steady state (single and batched) and time-varying Joseph form.

Model and timing (shared with :mod:`runtime.control`)::

    x(k+1) = Phi x(k) + Gamma u(k) + w(k),   E[w w^T] = QN
    y(k)   = H x(k) + v(k),                  E[v v^T] = RN

Per step the measurement update turns the a-priori estimate ``x(k|k-1)`` (covariance
``P_prior``, Leonard's ``P-bar``, eq. 89) into the a-posteriori ``x(k|k)`` (``P_post``,
``P-hat``, eq. 88); the time update propagates ``x(k|k)`` to ``x(k+1|k)``::

    K_filter    = P_prior H^T (H P_prior H^T + RN)^-1
    x(k|k)      = x(k|k-1) + K_filter (y(k) - H x(k|k-1))
    x(k+1|k)    = Phi x(k|k) + Gamma u(k)
                = Phi x(k|k-1) + Gamma u(k) + K_predictor (y(k) - H x(k|k-1)),
    K_predictor = Phi K_filter   (python-control's ``dlqe`` gain L).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from runtime.validation import as_matrix, as_vector

__all__ = [
    "SteadyStateKalman",
    "steady_state_kalman",
    "SteadyStateKalmanBatch",
    "steady_state_kalman_batch",
    "kalman_predict",
    "kalman_update",
    "CovarianceHistory",
    "covariance_history",
]

# A closed-loop estimator pole this close to the unit circle counts as not stabilizing.
_STABILITY_MARGIN = 1e-9
# Norm beyond which a doubling iterate is taken as diverging.
_DIVERGED = 1e100


def _check_system(Phi, H, QN, RN) -> tuple[np.ndarray, ...]:
    Phi = as_matrix("Phi", Phi, square=True)
    n = Phi.shape[0]
    H = as_matrix("H", H, cols=n)
    QN = as_matrix("QN", QN, rows=n, psd=True)
    RN = as_matrix("RN", RN, rows=H.shape[0], pd=True)
    return Phi, H, QN, RN


def _filter_gain(P_prior: np.ndarray, H: np.ndarray, RN: np.ndarray) -> np.ndarray:
    """``P H^T (H P H^T + RN)^-1`` through a Cholesky solve of the innovation covariance."""
    S = H @ P_prior @ H.T + RN
    return scipy.linalg.cho_solve(scipy.linalg.cho_factor(0.5 * (S + S.T)), H @ P_prior).T


def _joseph(P: np.ndarray, K: np.ndarray, H: np.ndarray, RN: np.ndarray) -> np.ndarray:
    """Joseph-form update ``(I-KH) P (I-KH)^T + K RN K^T``: PSD for any gain ``K``."""
    IKH = np.eye(P.shape[-1]) - K @ H
    P_new = IKH @ P @ np.swapaxes(IKH, -1, -2) + K @ RN @ np.swapaxes(K, -1, -2)
    return 0.5 * (P_new + np.swapaxes(P_new, -1, -2))


# --------------------------------------------------------------------------- steady state
@dataclass(frozen=True)
class SteadyStateKalman:
    """Steady-state discrete Kalman filter.

    Attributes
    ----------
    P_prior : (n, n) numpy.ndarray
        A-priori covariance of ``x(k|k-1)``, the DARE solution (eq. 89).
    P_post : (n, n) numpy.ndarray
        A-posteriori covariance of ``x(k|k)`` (eq. 88).
    K_filter : (n, m) numpy.ndarray
        Measurement-update gain ``P_prior H^T (H P_prior H^T + RN)^-1``.
    K_predictor : (n, m) numpy.ndarray
        One-step predictor gain ``Phi K_filter``.
    poles : (n,) numpy.ndarray
        Estimator poles ``eig(Phi - K_predictor H)``.
    """

    P_prior: np.ndarray
    P_post: np.ndarray
    K_filter: np.ndarray
    K_predictor: np.ndarray
    poles: np.ndarray


def steady_state_kalman(Phi: np.ndarray, H: np.ndarray, QN: np.ndarray,
                        RN: np.ndarray) -> SteadyStateKalman:
    """Steady-state Kalman filter from ``scipy.linalg.solve_discrete_are``.

    Parameters
    ----------
    Phi : (n, n) array_like
        State transition matrix.
    H : (m, n) array_like
        Measurement matrix.
    QN : (n, n) array_like
        Process-noise covariance (symmetric PSD).
    RN : (m, m) array_like
        Measurement-noise covariance (symmetric PD).

    Returns
    -------
    SteadyStateKalman

    Raises
    ------
    numpy.linalg.LinAlgError
        When no stabilizing solution exists (``(Phi, H)`` not detectable, or a unit-circle
        mode not excited by ``QN``).

    See Also
    --------
    steady_state_kalman_batch : the same for a stack of systems, vectorized.
    """
    Phi, H, QN, RN = _check_system(Phi, H, QN, RN)
    try:
        P = scipy.linalg.solve_discrete_are(Phi.T, H.T, QN, RN)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise np.linalg.LinAlgError(
            f"steady-state Kalman filter: no stabilizing DARE solution ({exc}); "
            "is (Phi, H) detectable?") from None
    return _assemble(Phi, H, RN, 0.5 * (P + P.T))


def _assemble(Phi, H, RN, P) -> SteadyStateKalman:
    K = _filter_gain(P, H, RN)
    poles = np.linalg.eigvals(Phi - Phi @ K @ H)
    if np.max(np.abs(poles)) >= 1.0 - _STABILITY_MARGIN:
        raise np.linalg.LinAlgError(
            f"steady-state Kalman filter is not stabilizing (|pole| = {np.max(np.abs(poles)):.6g});"
            " (Phi, H) is not detectable or a unit-circle mode is not excited by QN")
    return SteadyStateKalman(P, _joseph(P, K, H, RN), K, Phi @ K, poles)


# --------------------------------------------------------------------------- batched steady state
@dataclass(frozen=True)
class SteadyStateKalmanBatch:
    """Steady-state Kalman filters for a stack of ``b`` systems.

    Attributes
    ----------
    P_prior, P_post : (b, n, n) numpy.ndarray
        As in :class:`SteadyStateKalman`; NaN for failed items.
    K_filter, K_predictor : (b, n, m) numpy.ndarray
        As in :class:`SteadyStateKalman`; NaN for failed items.
    spectral_radius : (b,) numpy.ndarray
        ``max |eig(Phi - K_predictor H)|`` per item (Inf when no solution was found).
    residual : (b,) numpy.ndarray
        Relative DARE residual ``||Phi P_post Phi^T + QN - P_prior||_F / ||P_prior||_F``.
    iterations : int
        Doubling iterations used.
    fallback : numpy.ndarray of int
        Items whose result came from ``scipy.linalg.solve_discrete_are``.
    failed : numpy.ndarray of int
        Items with no stabilizing solution (not detectable, or unexcited unit-circle modes).
    """

    P_prior: np.ndarray
    P_post: np.ndarray
    K_filter: np.ndarray
    K_predictor: np.ndarray
    spectral_radius: np.ndarray
    residual: np.ndarray
    iterations: int
    fallback: np.ndarray
    failed: np.ndarray


def _check_batch(Phi, H, QN, RN) -> tuple[np.ndarray, ...]:
    """Validate and broadcast to stacks (b, ., .)."""
    arrs = {}
    for name, val in (("Phi", Phi), ("H", H), ("QN", QN), ("RN", RN)):
        try:
            a = np.asarray(val, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be numeric: {exc}") from None
        if a.ndim not in (2, 3):
            raise ValueError(f"{name} must be 2-D or a 3-D stack, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or Inf")
        arrs[name] = a if a.ndim == 3 else a[None]
    Phi, H, QN, RN = arrs["Phi"], arrs["H"], arrs["QN"], arrs["RN"]
    n, m = Phi.shape[-1], H.shape[-2]
    for name, a, shape in (("Phi", Phi, (n, n)), ("H", H, (m, n)), ("QN", QN, (n, n)),
                           ("RN", RN, (m, m))):
        if a.shape[1:] != shape:
            raise ValueError(f"{name} must have trailing shape {shape}, got {a.shape[1:]}")
    sizes = {a.shape[0] for a in (Phi, H, QN, RN)} - {1}
    if len(sizes) > 1:
        raise ValueError(f"batch sizes of Phi, H, QN, RN disagree: {sorted(sizes)}")
    b = sizes.pop() if sizes else 1
    for name, a in (("QN", QN), ("RN", RN)):
        if np.abs(a - np.swapaxes(a, 1, 2)).max() > 1e-10 * max(np.abs(a).max(), 1e-300):
            raise ValueError(f"{name} must be symmetric")
    if np.min(np.linalg.eigvalsh(RN)) <= 0.0:
        raise ValueError("RN must be positive definite")
    if np.min(np.linalg.eigvalsh(QN)) < -1e-12 * max(np.abs(QN).max(), 1.0):
        raise ValueError("QN must be positive semi-definite")
    return tuple(np.broadcast_to(a, (b,) + a.shape[1:]) for a in (Phi, H, QN, RN))


def _sda(A, G, X, tol: float, max_iter: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Structure-preserving doubling for ``X = A^T X (I + G X)^-1 A + X0`` on stacks.

    Chu, Fan & Lin (2005): with ``W = I + G_k X_k``,
    ``A+ = A W^-1 A``, ``G+ = G + A W^-1 G A^T``, ``X+ = X + A^T X W^-1 A``.
    Step ``k`` sums the Riccati recursion over ``2^k`` periods, so convergence is quadratic
    whenever the closed loop is strictly stable, open-loop poles on the unit circle included.
    Converged and diverging items are frozen.  Arrays are updated in place.

    Returns the iterates, a converged mask and the iteration count.
    """
    b, n = X.shape[0], X.shape[-1]
    eye = np.eye(n)
    done = np.zeros(b, dtype=bool)
    active = np.arange(b)
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (the count is returned)
        a, g, x = A[active], G[active], X[active]
        sol = np.linalg.solve(eye + g @ x, np.concatenate([a, g], axis=-1))
        inv_a, inv_g = sol[..., :n], sol[..., n:]
        at = np.swapaxes(a, 1, 2)
        x_new = _sym(x + at @ x @ inv_a)
        A[active] = a @ inv_a
        G[active] = _sym(g + a @ inv_g @ at)
        X[active] = x_new
        change = np.linalg.norm(x_new - x, axis=(1, 2))
        scale = np.linalg.norm(x_new, axis=(1, 2))
        # Undetectable modes grow the iterate like 2^k or faster: drop such items long
        # before overflow, so the stacked solve never meets Inf.
        diverged = ~np.isfinite(scale) | (scale > _DIVERGED)
        converged = (change <= tol * scale) & ~diverged
        done[active[converged]] = True
        active = active[~(converged | diverged)]
        if active.size == 0:
            break
    return X, done, it


def _sym(A: np.ndarray) -> np.ndarray:
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def _riccati(Phi, H, QN, RN, P) -> tuple[np.ndarray, ...]:
    """Filter gain, Joseph-form ``P_post`` and relative residual of the filter DARE (stacks)."""
    HP = H @ P
    K = np.swapaxes(np.linalg.solve(H @ np.swapaxes(HP, 1, 2) + RN, HP), 1, 2)
    P_post = _joseph(P, K, H, RN)
    res = _sym(Phi @ P_post @ np.swapaxes(Phi, 1, 2) + QN) - P
    rel = np.linalg.norm(res, axis=(1, 2)) / np.maximum(
        np.linalg.norm(P, axis=(1, 2)), np.finfo(float).tiny)
    return K, P_post, res, rel


def _newton(Phi, H, QN, RN, P, steps: int = 2) -> np.ndarray:
    """Polish DARE solutions by Newton (Hewer) steps on the residual, vectorized.

    Solves the Stein equation ``D = Acl D Acl^T + Res(P)`` (``Acl = Phi (I - K H)``) through
    its Kronecker form on the stack and keeps each step only where the residual drops.
    Cheap for small ``n`` (an ``n^2``-square solve per item).
    """
    b, n = P.shape[0], P.shape[-1]
    eye = np.eye(n)
    for _ in range(steps):
        K, _, res, rel = _riccati(Phi, H, QN, RN, P)
        Acl = Phi @ (eye - K @ H)
        kron = np.einsum("bij,bkl->bikjl", Acl, Acl).reshape(b, n * n, n * n)
        try:
            D = np.linalg.solve(np.eye(n * n) - kron, res.reshape(b, n * n, 1))
        except np.linalg.LinAlgError:
            break
        P_new = P + _sym(D.reshape(b, n, n))
        better = _riccati(Phi, H, QN, RN, P_new)[3] < rel
        P = np.where(better[:, None, None], P_new, P)
    return P


def _stable_radius(Phi, H, K) -> np.ndarray:
    return np.max(np.abs(np.linalg.eigvals(Phi - Phi @ K @ H)), axis=-1)


def steady_state_kalman_batch(
    Phi: np.ndarray,
    H: np.ndarray,
    QN: np.ndarray,
    RN: np.ndarray,
    *,
    tol: float = 1e-14,
    max_iter: int = 80,
    polish_above: float = 1e-12,
    fallback_above: float = 1e-9,
    accept_below: float = 1e-6,
    on_failure: str = "raise",
) -> SteadyStateKalmanBatch:
    """Steady-state Kalman filters for many systems at once (structure-preserving doubling).

    Solves the filter DARE ``P = Phi P Phi^T - Phi P H^T (H P H^T + RN)^-1 H P Phi^T + QN``
    for every item of a stack:

    1. doubling (:func:`_sda`) vectorized over the stack with ``numpy.linalg.solve``;
    2. items with relative residual above ``polish_above`` get up to two Newton steps;
    3. items not converged, not stabilizing, or still above ``fallback_above`` are retried
       with ``scipy.linalg.solve_discrete_are``, keeping whichever answer has the smaller
       residual;
    4. an item fails when its best answer is not finite, not stabilizing (an estimator pole
       within 1e-9 of the unit circle) or has residual above ``accept_below``.

    Parameters
    ----------
    Phi : (b, n, n) or (n, n) array_like
        State transition matrices.
    H : (b, m, n) or (m, n) array_like
        Measurement matrices.
    QN : (b, n, n) or (n, n) array_like
        Process-noise covariances (symmetric PSD).
    RN : (b, m, m) or (m, m) array_like
        Measurement-noise covariances (symmetric PD).
    tol : float
        Relative change of the doubling iterate at which an item counts as converged.
    max_iter : int
        Maximum doubling steps (step ``k`` spans ``2^k`` periods).
    polish_above, fallback_above, accept_below : float
        Relative-residual thresholds of steps 2, 3 and 4.
    on_failure : {'raise', 'flag'}
        ``'raise'``: ``numpy.linalg.LinAlgError`` listing the failed items; ``'flag'``: NaN
        results for them and their indices in ``failed``.

    Returns
    -------
    SteadyStateKalmanBatch

    Notes
    -----
    Ill-conditioned items (a nearly unobservable mode, ``cond(P)`` ~ 1e10) are limited by the
    problem, not the method: doubling + Newton and scipy then agree only to ~1e-6.
    """
    if on_failure not in ("raise", "flag"):
        raise ValueError(f"on_failure must be 'raise' or 'flag', got {on_failure!r}")
    Phi, H, QN, RN = _check_batch(Phi, H, QN, RN)
    b = Phi.shape[0]
    G = np.swapaxes(H, 1, 2) @ np.linalg.solve(RN, H)
    P, done, iterations = _sda(np.swapaxes(Phi, 1, 2).copy(), G, QN.copy(), tol, max_iter)
    P[~done] = 0.0  # placeholders, retried below
    rel = np.full(b, np.inf)
    rel[done] = _riccati(Phi[done], H[done], QN[done], RN[done], P[done])[3]
    polish = np.flatnonzero(done & (rel > polish_above))
    if polish.size:
        P[polish] = _newton(Phi[polish], H[polish], QN[polish], RN[polish], P[polish])
        rel[polish] = _riccati(Phi[polish], H[polish], QN[polish], RN[polish], P[polish])[3]
    K = _riccati(Phi, H, QN, RN, P)[0]
    rho = _stable_radius(Phi, H, K)
    rho[~done] = np.inf
    retry = np.flatnonzero((rho >= 1.0 - _STABILITY_MARGIN) | (rel > fallback_above))
    used = [i for i in retry if _try_scipy(Phi[i], H[i], QN[i], RN[i], P, rel, rho, i)]
    failed = np.flatnonzero(~((rho < 1.0 - _STABILITY_MARGIN) & (rel <= accept_below)))
    if failed.size and on_failure == "raise":
        raise np.linalg.LinAlgError(
            f"no stabilizing steady-state Kalman filter for {failed.size} of {b} items "
            f"(first: {failed[:10].tolist()}); not detectable or unit-circle modes not excited")
    P[failed] = 0.0
    K, P_post, _, _ = _riccati(Phi, H, QN, RN, P)
    for arr in (P, P_post, K):
        arr[failed] = np.nan
    return SteadyStateKalmanBatch(
        P_prior=P, P_post=P_post, K_filter=K, K_predictor=Phi @ K, spectral_radius=rho,
        residual=rel, iterations=iterations,
        fallback=np.setdiff1d(np.array(used, dtype=int), failed), failed=failed)


def _try_scipy(Phi, H, QN, RN, P, rel, rho, i) -> bool:
    """Replace item ``i`` by scipy's DARE solution when that one is better; True if replaced."""
    try:
        Pi = _sym(scipy.linalg.solve_discrete_are(Phi.T, H.T, QN, RN))[None]
    except (np.linalg.LinAlgError, ValueError):
        return False
    if not np.all(np.isfinite(Pi)):
        return False
    K, _, _, rel_i = _riccati(Phi[None], H[None], QN[None], RN[None], Pi)
    rho_i = _stable_radius(Phi[None], H[None], K)[0]
    old_ok = rho[i] < 1.0 - _STABILITY_MARGIN
    new_ok = rho_i < 1.0 - _STABILITY_MARGIN
    if (new_ok and not old_ok) or (new_ok == old_ok and rel_i[0] < rel[i]):
        P[i], rel[i], rho[i] = Pi[0], rel_i[0], rho_i
        return True
    return False


# --------------------------------------------------------------------------- time-varying
def kalman_predict(x: np.ndarray, P: np.ndarray, Phi: np.ndarray, QN: np.ndarray,
                   Gamma: np.ndarray | None = None,
                   u: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Time update ``x(k+1|k) = Phi x(k|k) + Gamma u(k)``, ``P = Phi P Phi^T + QN``.

    Parameters
    ----------
    x : (n,) array_like
        A-posteriori estimate ``x(k|k)``.
    P : (n, n) array_like
        Its covariance.
    Phi, QN : (n, n) array_like
        Transition matrix and process-noise covariance.
    Gamma : (n, p) array_like, optional
        Input matrix (with ``u``).
    u : (p,) array_like, optional
        Input applied over the period.

    Returns
    -------
    x_prior : (n,) numpy.ndarray
    P_prior : (n, n) numpy.ndarray
        Symmetrized.
    """
    Phi = as_matrix("Phi", Phi, square=True)
    n = Phi.shape[0]
    P = as_matrix("P", P, rows=n, symmetric=True)
    QN = as_matrix("QN", QN, rows=n, symmetric=True)
    x = as_vector("x", x, n)
    x_new = Phi @ x
    if (Gamma is None) != (u is None):
        raise ValueError("Gamma and u must be given together")
    if Gamma is not None:
        Gamma = as_matrix("Gamma", Gamma, rows=n)
        x_new = x_new + Gamma @ as_vector("u", u, Gamma.shape[1])
    P_new = Phi @ P @ Phi.T + QN
    return x_new, 0.5 * (P_new + P_new.T)


def kalman_update(x: np.ndarray, P: np.ndarray, y: np.ndarray, H: np.ndarray,
                  RN: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measurement update in Joseph form, ``(I-KH) P (I-KH)^T + K RN K^T``.

    The Joseph form keeps ``P`` symmetric positive definite under round-off where the short
    form ``(I - K H) P`` can lose definiteness (small ``RN``, large ``P``).

    Parameters
    ----------
    x : (n,) array_like
        A-priori estimate ``x(k|k-1)``.
    P : (n, n) array_like
        Its covariance.
    y : (m,) array_like
        Measurement ``y(k)``.
    H : (m, n) array_like
        Measurement matrix.
    RN : (m, m) array_like
        Measurement-noise covariance (PD).

    Returns
    -------
    x_post : (n,) numpy.ndarray
    P_post : (n, n) numpy.ndarray
    K_filter : (n, m) numpy.ndarray
    """
    P = as_matrix("P", P, square=True, symmetric=True)
    n = P.shape[0]
    H = as_matrix("H", H, cols=n)
    RN = as_matrix("RN", RN, rows=H.shape[0], pd=True)
    x = as_vector("x", x, n)
    y = as_vector("y", y, H.shape[0])
    K = _filter_gain(P, H, RN)
    return x + K @ (y - H @ x), _joseph(P, K, H, RN), K


@dataclass(frozen=True)
class CovarianceHistory:
    """Covariance history of the time-varying Kalman filter from ``P0``.

    Row ``k`` of each array belongs to step ``k = 0 .. n_steps-1``.

    Attributes
    ----------
    P_prior : (N, n, n) numpy.ndarray
        ``P(k|k-1)``; ``P_prior[0] = P0``.
    P_post : (N, n, n) numpy.ndarray
        ``P(k|k)``.
    K_filter : (N, n, m) numpy.ndarray
        Gain used at step ``k``.
    std_prior, std_post : (N, n) numpy.ndarray
        Standard deviations (square roots of the diagonals).
    """

    P_prior: np.ndarray
    P_post: np.ndarray
    K_filter: np.ndarray
    std_prior: np.ndarray
    std_post: np.ndarray


def covariance_history(Phi: np.ndarray, H: np.ndarray, QN: np.ndarray, RN: np.ndarray,
                       P0: np.ndarray, n_steps: int) -> CovarianceHistory:
    """Run the covariance recursion (eqs. 88-89) from ``P0 = P(0|-1)`` for ``n_steps``.

    Each step: Joseph-form measurement update, then time update.  The measurement sequence
    does not enter the covariances, so no data are needed (cf. Leonard Fig. 4.5).

    Parameters
    ----------
    Phi : (n, n) array_like
    H : (m, n) array_like
    QN : (n, n) array_like
    RN : (m, m) array_like
    P0 : (n, n) array_like
        Initial a-priori covariance (symmetric PSD).
    n_steps : int
        Number of measurement updates (>= 1).

    Returns
    -------
    CovarianceHistory
    """
    Phi, H, QN, RN = _check_system(Phi, H, QN, RN)
    n, m = Phi.shape[0], H.shape[0]
    P = as_matrix("P0", P0, rows=n, psd=True)
    if int(n_steps) < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    N = int(n_steps)
    prior, post, gains = np.empty((N, n, n)), np.empty((N, n, n)), np.empty((N, n, m))
    for k in range(N):
        prior[k] = P
        gains[k] = _filter_gain(P, H, RN)
        post[k] = _joseph(P, gains[k], H, RN)
        P = Phi @ post[k] @ Phi.T + QN
        P = 0.5 * (P + P.T)
    diag = lambda A: np.sqrt(np.clip(np.diagonal(A, axis1=1, axis2=2), 0.0, None))
    return CovarianceHistory(prior, post, gains, diag(prior), diag(post))
