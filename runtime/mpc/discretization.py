"""Stage models of the LTV-MPC: the zero-order-hold exponential, RK4 or a given discrete
step, and the horizon linearization as one compiled CasADi function."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from runtime.casadi_tools import make_function
from runtime.plant import discrete_step

__all__ = ["rk4_step"]

_EXPM_TOL = 1e-15  # truncation bound the automatic (order, squarings) must meet
_EXPM_HEADROOM = 4.0  # Jacobian growth along the run that keeps that bound
_EXPM_MIN_NORM = 0.05  # nominal |Ac Ts|_1 assumed at least this (Ac may be 0 at setup)


def rk4_step(f: ca.Function, Ts: float, substeps: int = 1) -> ca.Function:
    """Discrete step ``F(x, u)`` of ``substeps`` classical RK4 steps of ``f``
    (:func:`runtime.plant.discrete_step`).

    Parameters
    ----------
    f : casadi.Function
        ``f(x, u) -> xdot``, input held constant over the period.
    Ts : float
        Period in seconds.
    substeps : int
        RK4 steps per period.

    Returns
    -------
    casadi.Function
        ``F(x, u) -> x_next`` (SX when ``f`` can be evaluated in SX, else MX).
    """
    return discrete_step(f, Ts, substeps)


def _constraint_dims(g: ca.Function, nx: int, nu: int) -> int:
    """``ng`` of ``g(x[nx], u[nu]) -> (ng,)``; ValueError otherwise."""
    if not isinstance(g, ca.Function):
        raise ValueError(f"constraint: expected a casadi.Function g(x, u), got {type(g).__name__}")
    ok = (g.n_in() == 2 and g.n_out() == 1 and g.size_in(0) == (nx, 1)
          and g.size_in(1) == (nu, 1) and g.size_out(0)[1] == 1)
    if not ok:
        raise ValueError(f"constraint {g.name()}: expected g(x[{nx}], u[{nu}]) -> column, got {g}")
    return g.numel_out(0)


def _expm_plan(norm: float, order: int | None, squarings: int | None) -> tuple[int, int]:
    """Cheapest ``(order, squarings)`` with ``2**s theta**(p+1)/(p+1)! <= _EXPM_TOL``.

    ``theta = norm / 2**s``; given values are kept fixed. When no pair meets
    the bound (both fixed, or a small fixed order), the most accurate is used.
    """
    orders = range(1, 31) if order is None else [int(order)]
    squares = range(0, 64) if squarings is None else [int(squarings)]
    best, best_key = None, None
    for s in squares:
        theta = norm / 2.0**s
        for p in orders:
            err = 2.0**s * np.exp((p + 1) * np.log(max(theta, 1e-300)) - math.lgamma(p + 2))
            key = (err > _EXPM_TOL, p + 2 * s if err <= _EXPM_TOL else err)
            if best_key is None or key < best_key:
                best, best_key = (p, s), key
    if best is None:
        raise ValueError("_expm_plan: no order and number of squarings to choose from")
    return best


def _compiled_map(stage: ca.Function, N: int, jit: bool) -> ca.Function:
    """``stage`` mapped over ``N`` columns, JIT-compiled to C when asked
    (:func:`runtime.casadi_tools.make_function`: the virtual machine when that fails)."""
    mapped = stage.map(N)
    if not jit:
        return mapped
    X = ca.MX.sym("X", stage.size_in(0)[0], N)
    U = ca.MX.sym("U", stage.size_in(1)[0], N)
    return make_function("mpc_horizon", [X, U], mapped.call([X, U]), jit=True, dense=False)


def _zoh_blocks(Ac, Bc, f0, Ts: float, order: int, squarings: int):
    """Symbolic ZOH of ``xdot = f0 + Ac dx + Bc du``: ``(Phi, Gamma Bc, Gamma f0, norm)``.

    ``norm`` is the 1-norm of ``Ac Ts / 2**squarings`` (the Taylor argument).
    """
    nx = Ac.shape[0]
    h = Ts / 2.0**squarings
    M = Ac * h
    eye = ca.DM.eye(nx)
    # Horner: T = sum_{k<order} M^k / (k+1)!, then Gamma = h T, Phi = I + M T.
    fact = [1.0]
    for k in range(1, order + 1):
        fact.append(fact[-1] * k)
    T = eye / fact[order]
    for j in range(order - 1, 0, -1):
        T = eye / fact[j] + ca.mtimes(M, T)
    Gamma = h * T
    Phi = eye + ca.mtimes(M, T)
    for _ in range(squarings):
        Gamma = Gamma + ca.mtimes(Phi, Gamma)
        Phi = ca.mtimes(Phi, Phi)
    norm = ca.mmax(ca.sum1(ca.fabs(M)))
    return Phi, ca.mtimes(Gamma, Bc), ca.mtimes(Gamma, f0), norm
