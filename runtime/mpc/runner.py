"""Closed loop of an :class:`~runtime.mpc.LTVMPC` against a plant step function."""

from __future__ import annotations

import time
from collections.abc import Callable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from runtime.closed_loop import ClosedLoopRun

from .controller import LTVMPC, status_name

__all__ = ["run_closed_loop"]


def _padded(ref, rows: int, width: int, name: str) -> np.ndarray:
    """Reference as ``(rows, width)``: a constant row, or a trajectory padded with its last row."""
    arr = np.asarray(ref, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width or arr.shape[0] == 0:
        raise ValueError(f"run_closed_loop: {name} must be ({width},) or (T, {width}), "
                         f"got {np.shape(ref)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"run_closed_loop: {name} contains NaN or Inf")
    if arr.shape[0] >= rows:
        return arr[:rows].copy()
    return np.vstack([arr, np.repeat(arr[-1:], rows - arr.shape[0], axis=0)])


def run_closed_loop(mpc: LTVMPC, plant: Callable | ca.Function, x0: ArrayLike, n_steps: int,
                    x_ref: ArrayLike, u_ref: ArrayLike | None = None) -> ClosedLoopRun:
    """Run ``n_steps`` MPC steps against a plant step function.

    Parameters
    ----------
    mpc : LTVMPC
    plant : callable or casadi.Function
        ``plant(x, u) -> x_next`` over one period ``Ts`` (e.g. :func:`rk4_step`
        with several substeps, or a CasADi integrator wrapped as a step).
    x0 : array_like, shape (nx,)
    n_steps : int
    x_ref : array_like, shape (nx,) or (T, nx)
        Reference sampled at ``Ts`` from step 0; the window of step ``t`` is
        rows ``t..t+N``, padded with the last row past the end.
    u_ref : array_like, shape (nu,) or (T, nu), optional
        Input reference, same convention (zero if omitted).

    Returns
    -------
    ClosedLoopRun
        ``step_time``: wall time of each :meth:`LTVMPC.step` (linearization, QP update and
        solve; the first includes setup); ``status``: OSQP status names; ``extra``:
        ``status_val`` (OSQP status values) and ``iterations`` (ADMM iterations) per step;
        ``metrics``: ``median_step_s`` (without the first step).
    """
    L = mpc.layout
    N, nx, nu = L.N, L.nx, L.nu
    if int(n_steps) < 1:
        raise ValueError(f"run_closed_loop: n_steps must be >= 1, got {n_steps}")
    n_steps = int(n_steps)
    xr = _padded(x_ref, n_steps + N + 1, nx, "x_ref")
    ur = _padded(np.zeros(nu) if u_ref is None else u_ref, n_steps + N, nu, "u_ref")
    X = np.zeros((n_steps + 1, nx))
    X[0] = mpc._check_state(x0)
    U = np.zeros((n_steps, nu))
    times = np.zeros(n_steps)
    status = np.zeros(n_steps, dtype=int)
    iters = np.zeros(n_steps, dtype=int)
    fb = np.zeros(n_steps, dtype=bool)
    for t in range(n_steps):
        t0 = time.perf_counter()
        U[t] = mpc.step(X[t], xr[t:t + N + 1], ur[t:t + N])
        times[t] = time.perf_counter() - t0
        status[t], iters[t], fb[t] = mpc.last_status, mpc.last_iterations, mpc.last_fallback
        X[t + 1] = np.asarray(plant(X[t], U[t]), dtype=float).reshape(nx)
        if not np.all(np.isfinite(X[t + 1])):
            raise ValueError(f"run_closed_loop: plant returned a non-finite state at step {t}")
    median = float(np.median(times[1:] if n_steps > 1 else times))
    return ClosedLoopRun(t=np.arange(n_steps + 1) * mpc.settings.Ts, x=X, u=U, step_time=times,
                         status=[status_name(v) for v in status], fallback=fb,
                         metrics={"median_step_s": median},
                         extra={"status_val": status, "iterations": iters})
