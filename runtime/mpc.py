"""Linear time-varying MPC on OSQP, real-time-iteration style.

The plant is a CasADi ``Function`` ``f(x, u) -> xdot`` (continuous time) or
``F(x, u) -> x_next`` (discrete step), with parameters already bound. At every
step the controller

1. picks the linearization points: the previous accepted plan shifted by one
   stage with the measured state as its first point (real-time iteration, the
   default), or the reference window itself (classical LTV MPC; on a
   reference along which the model is time-invariant, e.g. a straight line at
   constant speed, the stage matrices then repeat bit for bit and the matrix
   update and OSQP refactorization are skipped);
2. makes ONE call of a compiled CasADi function (the stage linearization mapped
   over the horizon, evaluated through ``Function.buffer`` so no argument
   conversion happens) that returns every stage's ``A_k``, ``B_k``, ``c_k`` and
   the linearized constraint rows;
3. scatters those values into the CSC data array of the QP constraint matrix
   through positions computed once at setup (only the structural nonzeros of
   the stage matrices, as CasADi proves them, are in the pattern), updates
   ``q``, ``l``, ``u`` and ``Ax`` of the OSQP problem in place (the pattern
   never changes, so OSQP keeps its symbolic factorization; the
   equilibration is fixed at setup, see ``MPCSettings.equilibration``), warm
   starts from the shifted previous primal/dual solution and solves;
4. returns the first move, or a documented fallback when OSQP did not solve.

QP (variables ``z = [x_0, ..., x_N, u_0, ..., u_{N-1}]``)::

    min  sum_{k<N} |x_k - xr_k|_Q^2 + |u_k - ur_k|_R^2  +  |x_N - xr_N|_P^2
    s.t. x_0 = x_measured
         x_{k+1} = A_k x_k + B_k u_k + c_k                     k = 0..N-1
         u_min <= u_k <= u_max                                   k = 0..N-1
         x_min <= x_k <= x_max                                   k = 1..N
         lg - g_off_k <= Gx_k x_k + Gu_k u_k <= ug - g_off_k     k = 0..N-1

where ``g(x, u) ~ g(xb, ub) + Gx (x - xb) + Gu (u - ub)`` is the stage
linearization of the optional constraint function (``g_off = g(xb, ub) -
Gx xb - Gu ub``). OSQP minimises ``1/2 z'Pz + q'z``; ``P`` holds twice the
weights so that the OSQP objective plus a constant equals the cost above.
The initial state is an equality row (not a substitution), so the matrix
pattern does not depend on the data. Constraint rows, in this order: ``x_0``
(nx), dynamics (N blocks of nx), input bounds (N blocks, components with a
finite bound only), state bounds (N blocks for ``x_1..x_N``, components with
a finite bound only), constraint function (N blocks of ng). State bounds start at ``k = 1`` because
``x_0`` is measured, not decided. The terminal weight ``P`` is the stabilizing
solution of the discrete algebraic Riccati equation (``scipy.linalg.
solve_discrete_are``) of the linearization at the reference end (or at a given
point), unless ``MPCSettings.P`` provides it. With that ``P`` and no active
constraint, the MPC law of a linear plant is exactly the LQR law.

Discretization (``MPCSettings.discretization``):

``"zoh"`` (default)
    Exact zero-order hold of the stage linearization ``xdot ~ f0 + Ac dx +
    Bc du``: ``A = exp(Ac Ts)``, ``B = Gamma Bc``, ``c = xb + Gamma f0 - A xb -
    B ub`` with ``Gamma = int_0^Ts exp(Ac s) ds``; this is the top block row of
    the exponential of the augmented matrix ``[[Ac, Bc, f0], [0, 0, 0]]``
    computed without the zero rows. The exponential is built symbolically in
    CasADi by a degree-``p`` Taylor series (Horner form) of both ``exp`` and
    ``Gamma`` at ``Ts / 2**s``, followed by ``s`` squarings (``Phi(2h) =
    Phi(h)^2``, ``Gamma(2h) = (I + Phi(h)) Gamma(h)``). Unless given, ``p``
    and ``s`` are chosen at setup as the cheapest pair (``p + 2 s`` matrix
    products) whose truncation bound ``2**s theta**(p+1) / (p+1)!`` is below
    1e-15 for ``theta`` = four times the largest 1-norm of ``Ac Ts / 2**s``
    along the first linearization (at least 0.05 before the factor): the
    Jacobian may grow fourfold along the run before accuracy drops below
    ~1e-15. The scaled norm is an output of the compiled function; steps past
    that range are counted in ``MPCStats.expm_norm_exceeded`` and warned about
    once. For a linear plant this is the same matrix as ``scipy.linalg.expm``
    of the augmented matrix (Matlab's ``c2d``), which is why the MPC-equals-LQR
    test can hold to 1e-8 against a ZOH-discretized LQR. It is also cheap: one
    Jacobian of ``f`` and ``p + 2 s`` small matrix products per stage.
``"rk4"``
    The plant step is ``rk4_substeps`` classical RK4 steps (see
    :func:`rk4_step`); ``A``, ``B`` are its exact Jacobians (CasADi AD) and
    ``c = F(xb, ub) - A xb - B ub``. Use it when the plant simulator is the
    same RK4 map and the predicted model should match it exactly.
``"discrete"``
    The given function already is the step ``F``; linearized as for ``"rk4"``.

Fallback (never silently use an unsolved result): a solve is accepted when
OSQP reports ``solved`` (or ``solved inaccurate`` when ``accept_inaccurate``)
with a finite solution. Otherwise, and when the stage models come out
non-finite (status :data:`STATUS_NONFINITE_MODEL`, OSQP is then not called),
the controller applies, clipped to the input bounds,

1. the next input of the last accepted plan, shifted by the number of steps
   since that plan was computed, while the plan still has moves left
   (``N - 1`` steps at most);
2. otherwise the reference input ``u_ref[0]`` (zero when no reference input
   was given).

Each fallback is counted in ``MPCStats.fallbacks``; the OSQP status of every
step is recorded. After a failure the warm start drops the dual variables.

Cost per step (2-vCPU machine, N = 50, eps 1e-6, ``jit=True``, medians of
closed-loop runs): double integrator ~0.1 ms, unicycle ~0.12-0.14 ms, a
5-state 2-input differential-drive model ~0.17-0.19 ms (``"previous"``) or
~0.15 ms (``"reference"`` on a straight line, no refactorization); OSQP's
5-10 ADMM iterations are about 60 us of that, the matrix refactorization
about 40 us, the CasADi call 5 us. Without ``jit`` the 5-state linearization
alone is ~0.2 ms.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable, Literal

import casadi as ca
import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from .jit import jit_options

__all__ = [
    "MPCSettings",
    "MPCStats",
    "StageData",
    "ClosedLoopResult",
    "LTVMPC",
    "rk4_step",
    "run_closed_loop",
    "status_name",
    "STATUS_NONFINITE_MODEL",
]

STATUS_NONFINITE_MODEL = -1  # our status: stage models not finite, OSQP not called
_ACCEPT = int(osqp.SolverStatus.OSQP_SOLVED)
_INACCURATE = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_EXPM_TOL = 1e-15  # truncation bound the automatic (order, squarings) must meet
_EXPM_HEADROOM = 4.0  # Jacobian growth along the run that keeps that bound
_EXPM_MIN_NORM = 0.05  # nominal |Ac Ts|_1 assumed at least this (Ac may be 0 at setup)


def status_name(status_val: int) -> str:
    """Name of an OSQP status value, e.g. ``1 -> "OSQP_SOLVED"``."""
    if status_val == STATUS_NONFINITE_MODEL:
        return "NONFINITE_MODEL"
    try:
        return osqp.SolverStatus(int(status_val)).name
    except ValueError:
        return f"UNKNOWN_{int(status_val)}"


# --------------------------------------------------------------------------- settings


def _as_matrix(name: str, value, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A finite float matrix, with a clear error naming the field."""
    arr = np.array(value, dtype=float, ndmin=2)
    if arr.ndim != 2 or (shape is not None and arr.shape != shape):
        want = shape if shape is not None else "2-D"
        raise ValueError(f"MPCSettings.{name}: expected shape {want}, got {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"MPCSettings.{name}: contains NaN or Inf")
    return arr


def _as_bound(name: str, value, n: int, fill: float) -> np.ndarray:
    """A bound vector of length ``n`` (``None`` -> all ``fill``); NaN rejected."""
    if value is None:
        return np.full(n, fill)
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, arr[0])
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected {n} entries, got shape {np.shape(value)}")
    if np.any(np.isnan(arr)):
        raise ValueError(f"{name}: contains NaN")
    return arr


@dataclass
class MPCSettings:
    """Settings of :class:`LTVMPC`.

    Parameters
    ----------
    horizon : int
        Number of stages ``N`` (``N >= 1``).
    Ts : float
        Sampling period in seconds.
    Q, R : array_like
        Stage weights, ``(nx, nx)`` symmetric positive semidefinite and
        ``(nu, nu)`` symmetric positive definite. They fix ``nx`` and ``nu``.
    P : array_like, optional
        Terminal weight ``(nx, nx)``. ``None``: DARE solution of the
        linearization at ``terminal_point`` or at the reference end.
    terminal_point : tuple of array_like, optional
        ``(x, u)`` where the DARE linearization is taken; ``None``: the last
        state and input of the first reference window.
    u_min, u_max, x_min, x_max : array_like, optional
        Box bounds (scalars broadcast; ``-inf``/``inf`` entries mean none).
        Input bounds hold on ``u_0..u_{N-1}``, state bounds on ``x_1..x_N``.
    discretization : {"zoh", "rk4", "discrete"}
        How the plant function is turned into stage models (module docstring).
    rk4_substeps : int
        RK4 substeps per period for ``"rk4"``.
    expm_order, expm_squarings : int, optional
        Taylor degree and number of squarings of the ZOH exponential;
        ``None`` chooses them at setup from the first linearization.
    linearize_about : {"previous", "reference"}
        ``"previous"``: the last accepted plan shifted by one stage, with the
        measured state as first point (the reference when there is no plan);
        ``"reference"``: the reference window, all stages.
    eps_abs, eps_rel, max_iter, warm_start, polish, check_termination
        OSQP settings (``warm_start`` also switches the shifted warm start).
        ``check_termination`` defaults to 5 rather than OSQP's 25: with the
        shifted warm start most steps converge in 5-10 iterations.
    equilibration : {"setup", "osqp"}
        ``"setup"``: ``scaling`` Ruiz passes (OSQP's algorithm: KKT column
        and row infinity norms, then a cost factor) are computed once on the
        first QP and applied by the controller, with OSQP's own scaling off.
        OSQP re-runs its equilibration on every matrix update; skipping that
        cuts a 5-state, N = 50 matrix update from ~125 us to ~40 us (the
        numeric refactorization alone). OSQP's tolerances then apply to the
        equilibrated problem. ``"osqp"``: leave the scaling to OSQP.
    scaling : int
        Number of Ruiz passes (OSQP's ``scaling``; 0 disables scaling).
    jit : bool
        Compile the horizon linearization to C with the system compiler
        (CasADi ``jit``, ``gcc -O2``; ~0.5 s at setup). About 8x faster than
        CasADi's virtual machine (measured 26 us vs 214 us for a 5-state
        model at N = 50), which is what keeps such a model within a 0.3 ms
        step. Falls back to the virtual machine, with a warning, when
        compilation fails or the model calls ``casadi.external`` functions
        (already compiled; the JIT object could not link against them).
    accept_inaccurate : bool
        Accept OSQP's ``solved inaccurate`` (counted in ``MPCStats.inaccurate``).
    osqp_options : dict
        Further OSQP settings passed to ``setup`` (e.g. ``rho``,
        ``adaptive_rho``); ``scaling`` goes through the field above.
    """

    horizon: int
    Ts: float
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray | None = None
    terminal_point: tuple[np.ndarray, np.ndarray] | None = None
    u_min: np.ndarray | float | None = None
    u_max: np.ndarray | float | None = None
    x_min: np.ndarray | float | None = None
    x_max: np.ndarray | float | None = None
    discretization: Literal["zoh", "rk4", "discrete"] = "zoh"
    rk4_substeps: int = 1
    expm_order: int | None = None
    expm_squarings: int | None = None
    linearize_about: Literal["previous", "reference"] = "previous"
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    max_iter: int = 4000
    warm_start: bool = True
    polish: bool = False
    check_termination: int = 5
    equilibration: Literal["setup", "osqp"] = "setup"
    scaling: int = 10
    jit: bool = False
    accept_inaccurate: bool = True
    osqp_options: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"MPCSettings.horizon: expected an integer >= 1, got {self.horizon!r}")
        if not (np.isfinite(self.Ts) and self.Ts > 0):
            raise ValueError(f"MPCSettings.Ts: expected a finite positive period, got {self.Ts!r}")
        self.Q = _as_matrix("Q", self.Q)
        nx = self.Q.shape[0]
        self.Q = _as_matrix("Q", self.Q, (nx, nx))
        self.R = _as_matrix("R", self.R)
        nu = self.R.shape[0]
        self.R = _as_matrix("R", self.R, (nu, nu))
        _check_weight("Q", self.Q, definite=False)
        _check_weight("R", self.R, definite=True)
        if self.P is not None:
            self.P = _as_matrix("P", self.P, (nx, nx))
            _check_weight("P", self.P, definite=False)
        self.u_min = _as_bound("MPCSettings.u_min", self.u_min, nu, -np.inf)
        self.u_max = _as_bound("MPCSettings.u_max", self.u_max, nu, np.inf)
        self.x_min = _as_bound("MPCSettings.x_min", self.x_min, nx, -np.inf)
        self.x_max = _as_bound("MPCSettings.x_max", self.x_max, nx, np.inf)
        for lo, hi, what in ((self.u_min, self.u_max, "u"), (self.x_min, self.x_max, "x")):
            if np.any(lo > hi):
                bad = np.flatnonzero(lo > hi)
                raise ValueError(f"MPCSettings.{what}_min > {what}_max at {bad}")
        if self.terminal_point is not None:
            xt, ut = self.terminal_point
            xt = _as_bound("MPCSettings.terminal_point[0]", xt, nx, np.nan)
            ut = _as_bound("MPCSettings.terminal_point[1]", ut, nu, np.nan)
            if not (np.isfinite(xt).all() and np.isfinite(ut).all()):
                raise ValueError("MPCSettings.terminal_point: must be finite")
            self.terminal_point = (xt, ut)
        if self.discretization not in ("zoh", "rk4", "discrete"):
            raise ValueError(f"MPCSettings.discretization: unknown {self.discretization!r}")
        if self.linearize_about not in ("previous", "reference"):
            raise ValueError(f"MPCSettings.linearize_about: unknown {self.linearize_about!r}")
        for name in ("rk4_substeps", "max_iter", "check_termination"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MPCSettings.{name}: expected >= 1, got {getattr(self, name)!r}")
        if self.expm_order is not None and self.expm_order < 1:
            raise ValueError(f"MPCSettings.expm_order: expected >= 1, got {self.expm_order}")
        if self.expm_squarings is not None and self.expm_squarings < 0:
            raise ValueError(
                f"MPCSettings.expm_squarings: expected >= 0, got {self.expm_squarings}")
        if self.equilibration not in ("setup", "osqp"):
            raise ValueError(f"MPCSettings.equilibration: unknown {self.equilibration!r}")
        if int(self.scaling) < 0:
            raise ValueError(f"MPCSettings.scaling: expected >= 0, got {self.scaling!r}")
        if "scaling" in self.osqp_options:
            raise ValueError("MPCSettings.osqp_options: set 'scaling' through MPCSettings.scaling")
        if not (self.eps_abs >= 0 and self.eps_rel >= 0):
            raise ValueError("MPCSettings.eps_abs/eps_rel: expected non-negative tolerances")

    @property
    def nx(self) -> int:
        """State dimension (from ``Q``)."""
        return self.Q.shape[0]

    @property
    def nu(self) -> int:
        """Input dimension (from ``R``)."""
        return self.R.shape[0]


def _check_weight(name: str, W: np.ndarray, definite: bool) -> None:
    """Symmetric and positive (semi)definite, else ValueError."""
    if not np.allclose(W, W.T, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(W).max())):
        raise ValueError(f"MPCSettings.{name}: must be symmetric")
    low = np.linalg.eigvalsh(0.5 * (W + W.T)).min()
    tol = 1e-12 * max(1.0, np.abs(W).max())
    if (definite and low <= 0) or low < -tol:
        kind = "positive definite" if definite else "positive semidefinite"
        raise ValueError(f"MPCSettings.{name}: must be {kind} (min eigenvalue {low:.3g})")


@dataclass
class MPCStats:
    """Counters kept by :class:`LTVMPC` over its lifetime.

    Attributes
    ----------
    steps : int
        Calls of :meth:`LTVMPC.step`.
    fallbacks : int
        Steps whose input came from the fallback (OSQP result not accepted).
    inaccurate : int
        Accepted steps that OSQP reported as ``solved inaccurate``.
    expm_norm_exceeded : int
        ZOH steps whose scaled Jacobian norm left the range chosen at setup
        (see module docstring).
    status_counts : dict
        OSQP ``status_val`` (or :data:`STATUS_NONFINITE_MODEL`) -> number of steps.
    """

    steps: int = 0
    fallbacks: int = 0
    inaccurate: int = 0
    expm_norm_exceeded: int = 0
    status_counts: dict[int, int] = field(default_factory=dict)

    @property
    def status_names(self) -> dict[str, int]:
        """``status_counts`` keyed by status name."""
        return {status_name(k): v for k, v in self.status_counts.items()}


@dataclass
class StageData:
    """Stage models of one horizon, ``x_{k+1} = A[k] x_k + B[k] u_k + c[k]``.

    Attributes
    ----------
    A : ndarray, shape (N, nx, nx)
    B : ndarray, shape (N, nx, nu)
    c : ndarray, shape (N, nx)
    Gx : ndarray, shape (N, ng, nx)
        Constraint Jacobians (``ng = 0`` without a constraint function).
    Gu : ndarray, shape (N, ng, nu)
    g_off : ndarray, shape (N, ng)
        ``g(xb, ub) - Gx xb - Gu ub``, so ``g ~ Gx x + Gu u + g_off``.
    """

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    Gx: np.ndarray
    Gu: np.ndarray
    g_off: np.ndarray


# --------------------------------------------------------------------------- CasADi pieces


def rk4_step(f: ca.Function, Ts: float, substeps: int = 1) -> ca.Function:
    """Discrete step ``F(x, u)`` of ``substeps`` classical RK4 steps of ``f``.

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
    nx, nu = _function_dims(f)
    if not (np.isfinite(Ts) and Ts > 0) or int(substeps) < 1:
        raise ValueError(f"rk4_step: need Ts > 0 and substeps >= 1, got {Ts!r}, {substeps!r}")
    sym = _symbol_type(f)
    x, u = sym.sym("x", nx), sym.sym("u", nu)
    h = Ts / int(substeps)
    xk = x
    for _ in range(int(substeps)):
        k1 = f(xk, u)
        k2 = f(xk + 0.5 * h * k1, u)
        k3 = f(xk + 0.5 * h * k2, u)
        k4 = f(xk + h * k3, u)
        xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4_step", [x, u], [xk], ["x", "u"], ["x_next"])


def _function_dims(f: ca.Function) -> tuple[int, int]:
    """``(nx, nu)`` of ``f(x, u) -> (nx,)``; ValueError when it is not that shape."""
    if not isinstance(f, ca.Function):
        raise ValueError(f"expected a casadi.Function f(x, u), got {type(f).__name__}")
    if f.n_in() != 2 or f.n_out() != 1:
        raise ValueError(f"{f.name()}: expected 2 inputs (x, u) and 1 output, "
                         f"got {f.n_in()} inputs and {f.n_out()} outputs")
    nx, nu = f.numel_in(0), f.numel_in(1)
    for i, n in ((0, nx), (1, nu)):
        if f.size_in(i) != (n, 1):
            raise ValueError(f"{f.name()}: input {i} must be a column vector, got {f.size_in(i)}")
    if f.size_out(0) != (nx, 1):
        raise ValueError(f"{f.name()}: output must have shape ({nx}, 1), got {f.size_out(0)}")
    return nx, nu


def _constraint_dims(g: ca.Function, nx: int, nu: int) -> int:
    """``ng`` of ``g(x[nx], u[nu]) -> (ng,)``; ValueError otherwise."""
    if not isinstance(g, ca.Function):
        raise ValueError(f"constraint: expected a casadi.Function g(x, u), got {type(g).__name__}")
    ok = (g.n_in() == 2 and g.n_out() == 1 and g.size_in(0) == (nx, 1)
          and g.size_in(1) == (nu, 1) and g.size_out(0)[1] == 1)
    if not ok:
        raise ValueError(f"constraint {g.name()}: expected g(x[{nx}], u[{nu}]) -> column, got {g}")
    return g.numel_out(0)


def _symbol_type(f: ca.Function):
    """SX when ``f`` can be evaluated on SX symbols (fast VM), else MX."""
    try:
        f(ca.SX.sym("x", f.size_in(0)), ca.SX.sym("u", f.size_in(1)))
        return ca.SX
    except (RuntimeError, NotImplementedError):  # e.g. casadi.external: no SX evaluation
        return ca.MX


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
    return best


def _compiled_map(stage: ca.Function, N: int, jit: bool) -> ca.Function:
    """``stage`` mapped over ``N`` columns, JIT-compiled to C when asked."""
    mapped = stage.map(N)
    if not jit:
        return mapped
    external = [g.name() for g in stage.find_functions() if g.class_name() == "External"]
    if external:  # the JIT object would not link against them (the process dies, no exception)
        warnings.warn(f"MPC JIT skipped: the model calls compiled external functions {external}; "
                      "using CasADi's virtual machine", RuntimeWarning, stacklevel=3)
        return mapped
    X = ca.MX.sym("X", stage.size_in(0)[0], N)
    U = ca.MX.sym("U", stage.size_in(1)[0], N)
    opts = jit_options()
    try:
        return ca.Function("mpc_horizon", [X, U], mapped(X, U), opts)
    except RuntimeError as err:
        warnings.warn(f"MPC JIT compilation failed, using CasADi's virtual machine: {err}",
                      RuntimeWarning, stacklevel=3)
        return mapped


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


def _pattern(m) -> tuple[np.ndarray, np.ndarray]:
    """Structural (row, col) of a CasADi matrix, in its nonzero order (by column)."""
    sparsity = m.sparsity()
    return np.array(sparsity.row(), np.int64), np.array(sparsity.get_col(), np.int64)


# --------------------------------------------------------------------------- QP pattern


def _blocks(N: int, pattern, row0: int, row_step: int, col0: int, col_step: int):
    """Rows/cols of a block pattern repeated over N stages, ordered stage, nonzero."""
    r, c = pattern
    k = np.arange(N)[:, None]
    return (row0 + k * row_step + r).ravel(), (col0 + k * col_step + c).ravel()


def _csc_from_entries(rows, cols, vals, tags, shape):
    """CSC matrix keeping every listed entry (zeros included) and tag -> slot map.

    ``tags[e] >= 0`` marks entry ``e`` as variable number ``tags[e]``; the
    returned ``pos`` gives the data-array slot of each variable.
    """
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    order = np.lexsort((rows, cols))
    r, c = rows[order], cols[order]
    dup = (np.diff(r) == 0) & (np.diff(c) == 0)
    if np.any(dup):
        raise RuntimeError("internal: duplicate QP matrix entry")
    indptr = np.zeros(shape[1] + 1, np.int64)
    np.cumsum(np.bincount(c, minlength=shape[1]), out=indptr[1:])
    mat = sp.csc_matrix((np.asarray(vals, float)[order], r, indptr), shape=shape)
    t = np.asarray(tags)[order]
    pos = np.empty(int(t.max()) + 1 if t.size and t.max() >= 0 else 0, np.int64)
    pos[t[t >= 0]] = np.flatnonzero(t >= 0)
    return mat, pos


@dataclass(frozen=True)
class _Layout:
    """Row and column offsets of the QP (derived values cached: read every step)."""

    N: int
    nx: int
    nu: int
    ng: int
    u_idx: np.ndarray  # input components with a finite bound
    x_idx: np.ndarray  # state components with a finite bound
    # Structural (rows, cols) of A_k, B_k, Gx_k, Gu_k, known once the stage function is built.
    pat: tuple = ()

    @cached_property
    def n(self) -> int:
        return (self.N + 1) * self.nx + self.N * self.nu

    @cached_property
    def ucol(self) -> int:
        return (self.N + 1) * self.nx

    @cached_property
    def row_dyn(self) -> int:
        return self.nx

    @cached_property
    def row_ub(self) -> int:
        return self.nx + self.N * self.nx

    @cached_property
    def row_xb(self) -> int:
        return self.row_ub + self.N * self.u_idx.size

    @cached_property
    def row_g(self) -> int:
        return self.row_xb + self.N * self.x_idx.size

    @cached_property
    def m(self) -> int:
        return self.row_g + self.N * self.ng

    @cached_property
    def block_offsets(self) -> list[int]:
        """Start of each block's nonzeros within a stage's values (and the end)."""
        return [0] + list(np.cumsum([p[0].size for p in self.pat]))

    @cached_property
    def stage_len(self) -> int:
        """Structural nonzeros per stage of A_k, B_k, Gx_k, Gu_k (in that order)."""
        return int(self.block_offsets[-1])


def _dense_blocks(V: np.ndarray, L: _Layout, shapes) -> list[np.ndarray]:
    """Stage values ``V`` (stages, stage_len) -> dense blocks, one (stages, r, c) per shape."""
    off, out = L.block_offsets, []
    for b, shape in enumerate(shapes):
        M = np.zeros((V.shape[0], *shape))
        M[:, L.pat[b][0], L.pat[b][1]] = V[:, off[b]:off[b + 1]]
        out.append(M)
    return out


def _constraint_pattern(L: _Layout):
    """Constraint matrix pattern (constant entries filled) and variable slots."""
    N, nx, nu, ng, S = L.N, L.nx, L.nu, L.ng, L.stage_len
    off = L.block_offsets
    ent = []  # (rows, cols, vals, tags)

    def var(b, row0, row_step, col0, col_step):
        r, c = _blocks(N, L.pat[b], row0, row_step, col0, col_step)
        tags = (np.arange(N)[:, None] * S + off[b] + np.arange(L.pat[b][0].size)).ravel()
        ent.append((r, c, np.zeros(r.size), tags))

    def const(r, c, v):
        ent.append((r, c, np.full(np.size(r), float(v)), np.full(np.size(r), -1)))

    const(np.arange(nx), np.arange(nx), 1.0)  # x_0 = x_measured
    var(0, L.row_dyn, nx, 0, nx)  # A_k on x_k
    var(1, L.row_dyn, nx, L.ucol, nu)  # B_k on u_k
    k, i = np.meshgrid(np.arange(N), np.arange(nx), indexing="ij")
    const((L.row_dyn + k * nx + i).ravel(), ((k + 1) * nx + i).ravel(), -1.0)  # -x_{k+1}
    nb = L.u_idx.size
    k, i = np.meshgrid(np.arange(N), np.arange(nb), indexing="ij")
    const((L.row_ub + k * nb + i).ravel(), (L.ucol + k * nu + L.u_idx[i]).ravel(), 1.0)
    nb = L.x_idx.size
    k, i = np.meshgrid(np.arange(N), np.arange(nb), indexing="ij")
    const((L.row_xb + k * nb + i).ravel(), ((k + 1) * nx + L.x_idx[i]).ravel(), 1.0)
    if ng:
        var(2, L.row_g, ng, 0, nx)
        var(3, L.row_g, ng, L.ucol, nu)
    rows, cols, vals, tags = (np.concatenate(p) for p in zip(*ent))
    return _csc_from_entries(rows, cols, vals, tags, (L.m, L.n))


def _cost_pattern(L: _Layout, Q: np.ndarray, R: np.ndarray, P: np.ndarray):
    """Upper-triangular cost matrix ``2 blkdiag(Q,..,Q,P,R,..,R)`` and slots of P.

    Q and R blocks keep their own nonzero pattern; the terminal block is a
    dense upper triangle so :meth:`LTVMPC.set_terminal_weight` can change it.
    """
    N, nx, nu = L.N, L.nx, L.nu
    qi, qj = np.nonzero(np.triu(Q) != 0)
    ri, rj = np.nonzero(np.triu(R) != 0)
    pi, pj = np.triu_indices(nx)
    k = np.arange(N)[:, None]
    rows = [(k * nx + qi).ravel(), N * nx + pi, (L.ucol + k * nu + ri).ravel()]
    cols = [(k * nx + qj).ravel(), N * nx + pj, (L.ucol + k * nu + rj).ravel()]
    vals = [np.tile(2 * Q[qi, qj], N), 2 * P[pi, pj], np.tile(2 * R[ri, rj], N)]
    tags = [np.full(N * qi.size, -1), np.arange(pi.size), np.full(N * ri.size, -1)]
    mat, pos = _csc_from_entries(*(np.concatenate(a) for a in (rows, cols, vals, tags)), (L.n, L.n))
    return mat, pos, (pi, pj)


def _shift_maps(L: _Layout):
    """Gather indices (and signs) that shift a primal/dual solution by one stage."""
    N, nx, nu = L.N, L.nx, L.nu
    xs = (np.minimum(np.arange(N + 1) + 1, N)[:, None] * nx + np.arange(nx)).ravel()
    us = L.ucol + (np.minimum(np.arange(N) + 1, N - 1)[:, None] * nu + np.arange(nu)).ravel()
    zmap = np.concatenate([xs, us])

    def stage_rows(row0, width):
        nxt = np.minimum(np.arange(N) + 1, N - 1)
        return (row0 + nxt[:, None] * width + np.arange(width)).ravel()

    # The new initial-state multiplier is minus the old first dynamics multiplier
    # (stationarity in x_1 of the old problem, which becomes x_0).
    ymap = np.concatenate([np.arange(nx) + L.row_dyn, stage_rows(L.row_dyn, nx),
                           stage_rows(L.row_ub, L.u_idx.size), stage_rows(L.row_xb, L.x_idx.size),
                           stage_rows(L.row_g, L.ng)]).astype(np.int64)
    ysign = np.ones(L.m)
    ysign[:nx] = -1.0
    return zmap, ymap, ysign


def _limit_scaling(v: np.ndarray) -> np.ndarray:
    """OSQP's limits: tiny norms are left alone, huge ones are capped."""
    v = np.where(v < 1e-4, 1.0, v)
    return np.minimum(v, 1e4)


def _ruiz(P_upper: sp.csc_matrix, A: sp.csc_matrix, q: np.ndarray, passes: int):
    """Ruiz equilibration as in OSQP: ``(D, E, c)`` with the scaled QP
    ``c D P D``, ``c D q``, ``E A D``, ``E l``, ``E u``."""
    n, m = A.shape[1], A.shape[0]
    Ps = (P_upper + sp.triu(P_upper, 1).T).tocsc()
    As, qs = A.tocsc(copy=True), np.array(q, float)
    D, E, c = np.ones(n), np.ones(m), 1.0
    for _ in range(passes):
        col = np.maximum(abs(Ps).max(axis=0).toarray().ravel(),
                         abs(As).max(axis=0).toarray().ravel())
        dt = 1.0 / np.sqrt(_limit_scaling(col))
        et = 1.0 / np.sqrt(_limit_scaling(abs(As).max(axis=1).toarray().ravel()))
        Ps = sp.diags(dt) @ Ps @ sp.diags(dt)
        As = sp.diags(et) @ As @ sp.diags(dt)
        qs, D, E = dt * qs, D * dt, E * et
        mean_col = abs(Ps).max(axis=0).toarray().mean() if n else 0.0
        ct = 1.0 / float(_limit_scaling(np.array([max(mean_col, np.abs(qs).max(initial=0.0))]))[0])
        Ps, qs, c = Ps * ct, qs * ct, c * ct
    return D, E, c


def _entry_weights(M: sp.csc_matrix, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``left[i] * right[j]`` for every stored entry (i, j) of a CSC matrix."""
    cols = np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))
    return left[M.indices] * right[cols]


# --------------------------------------------------------------------------- controller


class LTVMPC:
    """Linear time-varying MPC solved by OSQP with in-place updates.

    Parameters
    ----------
    dynamics : casadi.Function
        ``f(x, u) -> xdot`` (``"zoh"``, ``"rk4"``) or ``F(x, u) -> x_next``
        (``"discrete"``), column-vector input and output, parameters bound.
    settings : MPCSettings
        Horizon, weights, bounds and solver options; ``Q``/``R`` fix ``nx``/``nu``.
    constraint : casadi.Function, optional
        ``g(x, u) -> (ng,)`` with ``g_min <= g <= g_max`` on every stage
        ``k = 0..N-1``, linearized at the stage's linearization point.
    g_min, g_max : array_like, optional
        Bounds of ``constraint`` (``-inf``/``inf`` where one-sided).

    Attributes
    ----------
    stats : MPCStats
        Lifetime counters (steps, fallbacks, statuses).
    last_status, last_iterations, last_solve_time, last_fallback
        OSQP status value, ADMM iterations, OSQP run time (s) and fallback
        flag of the last step.
    P_terminal : ndarray
        Terminal weight in use (after setup).
    expm_order, expm_squarings : int
        ZOH exponential parameters in use (after setup, ``"zoh"`` only).
    plan : tuple of ndarray
        Last accepted plan ``(X, U)``.

    Notes
    -----
    The OSQP problem and the compiled linearization are built on the first
    :meth:`step` (or an explicit :meth:`setup`), from the first real data,
    because OSQP's scaling and the ZOH squaring count are chosen there. After
    that the pattern is fixed: every step is one CasADi call, a few numpy
    slice copies, one scatter, ``OSQP.update``, ``warm_start`` and ``solve``.
    """

    def __init__(self, dynamics: ca.Function, settings: MPCSettings,
                 constraint: ca.Function | None = None, g_min=None, g_max=None) -> None:
        self.settings = s = settings
        nx, nu = _function_dims(dynamics)
        if (nx, nu) != (s.nx, s.nu):
            raise ValueError(f"dynamics {dynamics.name()} has (nx, nu) = ({nx}, {nu}) but "
                             f"Q, R give ({s.nx}, {s.nu})")
        self.dynamics = dynamics
        self.constraint = constraint
        ng = 0
        if constraint is not None:
            ng = _constraint_dims(constraint, nx, nu)
        elif g_min is not None or g_max is not None:
            raise ValueError("g_min/g_max given without a constraint function")
        self.g_min = _as_bound("g_min", g_min, ng, -np.inf)
        self.g_max = _as_bound("g_max", g_max, ng, np.inf)
        if np.any(self.g_min > self.g_max):
            raise ValueError(f"g_min > g_max at {np.flatnonzero(self.g_min > self.g_max)}")
        self.layout = _Layout(s.horizon, nx, nu, ng,
                              np.flatnonzero(np.isfinite(s.u_min) | np.isfinite(s.u_max)),
                              np.flatnonzero(np.isfinite(s.x_min) | np.isfinite(s.x_max)))
        self.stats = MPCStats()
        self.P_terminal: np.ndarray | None = None
        self.expm_order: int | None = None
        self.expm_squarings: int | None = None
        self._expm_guard = np.inf
        self._prob: osqp.OSQP | None = None
        self._alloc_buffers()
        self.last_status = 0
        self.last_iterations = 0
        self.last_fallback = False
        self.last_solve_time = 0.0

    # ------------------------------------------------------------------ setup

    def _alloc_buffers(self) -> None:
        """Preallocate every array touched per step."""
        L = self.layout
        N, nx, nu = L.N, L.nx, L.nu
        self._xref = np.zeros((N + 1, nx))
        self._uref = np.zeros((N, nu))
        self._z = np.zeros(L.n)  # plan / warm start; X, U are views
        self._X = self._z[: L.ucol].reshape(N + 1, nx)
        self._U = self._z[L.ucol:].reshape(N, nu)
        self._y = np.zeros(L.m)
        self._zws = np.zeros(L.n)
        self._yws = np.zeros(L.m)
        self._xbar = np.zeros((N, nx))  # linearization point (CasADi (nx, N), col-major)
        self._ubar = np.zeros((N, nu))
        self._c = np.zeros(N * nx)
        self._goff = np.zeros(N * L.ng)
        self._norm = np.zeros(N)
        self._q = np.zeros(L.n)
        self._l = np.zeros(L.m)
        self._u = np.zeros(L.m)
        self._have_plan = False
        self._plan_age = 0
        self._dual_valid = False

    def setup(self, x0, x_ref, u_ref=None) -> None:
        """Compile the linearization and build/factorize the OSQP problem once.

        Called by the first :meth:`step`; arguments as there. Linearizes at
        the reference window (first point ``x0`` for ``"previous"``).

        Raises
        ------
        ValueError
            When the stage models are not finite there, or the DARE for the
            terminal weight has no stabilizing solution.
        """
        s, L = self.settings, self.layout
        x0 = self._check_state(x0)
        self._set_refs(x_ref, u_ref)
        self._xbar[:] = self._xref[:-1]
        if s.linearize_about == "previous":
            self._xbar[0] = x0
        self._ubar[:] = self._uref
        self._compile()
        L = self.layout  # now with the stage matrices' structural patterns
        self._evaluate()
        if not (np.isfinite(self._vals).all() and np.isfinite(self._c).all()
                and np.isfinite(self._goff).all()):
            raise ValueError("LTVMPC.setup: stage models are not finite at the reference window")
        if s.P is not None:
            self.P_terminal = s.P.copy()
        else:
            xt, ut = s.terminal_point or (self._xref[-1], self._uref[-1])
            self.P_terminal = self._dare(xt, ut)
        self._A, self._Apos = _constraint_pattern(L)
        self._Ax = self._A.data  # same memory: updates go straight into it
        self._Pm, self._Ppos, self._Pij = _cost_pattern(L, s.Q, s.R, self.P_terminal)
        self._zmap, self._ymap, self._ysign = _shift_maps(L)
        self._fill_constant_bounds()
        self._fill_step_data(x0)
        self._Ax[self._Apos] = self._vals
        self._vals_osqp = self._vals.copy()  # stage values OSQP holds
        self._setup_scaling()
        self._prob = osqp.OSQP()
        opts = dict(eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=int(s.max_iter),
                    warm_starting=bool(s.warm_start), polishing=bool(s.polish),
                    check_termination=int(s.check_termination), verbose=False,
                    scaling=int(s.scaling) if s.equilibration == "osqp" else 0)
        opts.update(s.osqp_options)
        self._prob.setup(self._Ph, self._qh, self._Ah, self._lh, self._uh, **opts)

    def _setup_scaling(self) -> None:
        """Fixed equilibration (identity for ``"osqp"``) and scaled copies for OSQP."""
        s = self.settings
        if s.equilibration == "setup":
            D, E, c = _ruiz(self._Pm, self._A, self._q, int(s.scaling))
        else:
            D, E, c = np.ones(self.layout.n), np.ones(self.layout.m), 1.0
        self._D, self._invD, self._cD = D, 1.0 / D, c * D
        self._E, self._Ec, self._cE = E, E / c, c / E  # y = (E/c) yh, yh = (c/E) y
        self._wA = _entry_weights(self._A, E, D)
        self._wP = c * _entry_weights(self._Pm, D, D)
        self._Ah = self._A.copy()
        self._Ah.data *= self._wA
        self._Ph = self._Pm.copy()
        self._Ph.data *= self._wP
        self._qh, self._lh, self._uh = self._q * self._cD, self._l * E, self._u * E
        self._zh = np.zeros(self.layout.n)

    def _compile(self) -> None:
        """Build the stage linearization, map it over the horizon, bind buffers."""
        s, L = self.settings, self.layout
        if s.discretization == "zoh":
            norm = max(self._nominal_norm(), _EXPM_MIN_NORM) * _EXPM_HEADROOM
            self.expm_order, self.expm_squarings = _expm_plan(norm, s.expm_order, s.expm_squarings)
            self._expm_guard = norm / 2.0**self.expm_squarings
        self._stage, patterns = self._stage_function()
        self.layout = L = dataclasses.replace(L, pat=patterns)
        self._vals = np.zeros(L.N * L.stage_len)
        self._A_last, self._B_last = np.zeros((L.nx, L.nx)), np.zeros((L.nx, L.nu))
        self._mapped = _compiled_map(self._stage, L.N, s.jit)
        self._buf, self._eval = self._mapped.buffer()
        self._buf.set_arg(0, memoryview(self._xbar))
        self._buf.set_arg(1, memoryview(self._ubar))
        outs = [self._vals, self._c, self._norm] + ([self._goff] if L.ng else [])
        for i, arr in enumerate(outs):
            self._buf.set_res(i, memoryview(arr))

    def _nominal_norm(self) -> float:
        """Largest ``|Ac Ts|_1`` over the first linearization points."""
        sym = _symbol_type(self.dynamics)
        x, u = sym.sym("x", self.layout.nx), sym.sym("u", self.layout.nu)
        jac = ca.Function("mpc_plant_jac", [x, u], [ca.jacobian(self.dynamics(x, u), x)])
        jm = jac.map(self.layout.N)(self._xbar.T, self._ubar.T)
        Ac = np.asarray(ca.densify(jm)).reshape(self.layout.nx, self.layout.N, self.layout.nx)
        norm = np.abs(Ac).sum(axis=0).max() * self.settings.Ts
        if not np.isfinite(norm):
            raise ValueError("dynamics Jacobian is not finite at the first linearization point")
        return float(norm)

    def _stage_function(self) -> tuple[ca.Function, tuple]:
        """``(xb, ub) -> (vals, c, expm_norm[, g_off])`` for one stage, and the
        structural (rows, cols) of A, B, Gx, Gu whose nonzeros ``vals`` stacks."""
        s, L = self.settings, self.layout
        sym = _symbol_type(self.dynamics)
        if self.constraint is not None and sym is ca.SX:
            sym = _symbol_type(self.constraint)
        xb, ub = sym.sym("xb", L.nx), sym.sym("ub", L.nu)
        if s.discretization == "zoh":
            f0 = self.dynamics(xb, ub)
            A, Bd, cd, norm = _zoh_blocks(ca.jacobian(f0, xb), ca.jacobian(f0, ub), f0,
                                          s.Ts, self.expm_order, self.expm_squarings)
            c = xb + cd - ca.mtimes(A, xb) - ca.mtimes(Bd, ub)
        else:
            F = (rk4_step(self.dynamics, s.Ts, s.rk4_substeps) if s.discretization == "rk4"
                 else self.dynamics)
            xn = F(xb, ub)
            A, Bd, norm = ca.jacobian(xn, xb), ca.jacobian(xn, ub), sym(0.0)
            c = xn - ca.mtimes(A, xb) - ca.mtimes(Bd, ub)
        blocks = [A, Bd]
        outs = [c, norm]
        if L.ng:
            g0 = self.constraint(xb, ub)
            Gx, Gu = ca.jacobian(g0, xb), ca.jacobian(g0, ub)
            blocks += [Gx, Gu]
            outs.append(g0 - ca.mtimes(Gx, xb) - ca.mtimes(Gu, ub))
        else:
            blocks += [sym(0, L.nx), sym(0, L.nu)]
        # Only structural nonzeros enter the QP: zeros CasADi can prove stay out of the KKT.
        vals = ca.vertcat(*[b.nz[:] for b in blocks])
        fun = ca.Function("mpc_stage", [xb, ub], [ca.densify(vals)] + [ca.densify(o) for o in outs])
        return fun, tuple(_pattern(b) for b in blocks)

    def _dare(self, xt, ut) -> np.ndarray:
        """Stabilizing DARE solution of the stage model at ``(xt, ut)``."""
        L = self.layout
        out = self._stage(np.asarray(xt, float), np.asarray(ut, float))
        A, B = _dense_blocks(np.asarray(out[0]).reshape(1, -1), L, [(L.nx, L.nx), (L.nx, L.nu)])
        A, B = A[0], B[0]
        try:
            P = scipy.linalg.solve_discrete_are(A, B, self.settings.Q, self.settings.R)
        except (np.linalg.LinAlgError, ValueError) as err:
            raise ValueError(f"terminal weight: DARE at x={xt}, u={ut} has no stabilizing "
                             f"solution ({err}); give MPCSettings.P") from err
        return 0.5 * (P + P.T)

    def _fill_constant_bounds(self) -> None:
        """Bound rows that never change: input and state boxes."""
        s, L = self.settings, self.layout
        ub = slice(L.row_ub, L.row_xb)
        self._l[ub] = np.tile(s.u_min[L.u_idx], L.N)
        self._u[ub] = np.tile(s.u_max[L.u_idx], L.N)
        xb = slice(L.row_xb, L.row_g)
        self._l[xb] = np.tile(s.x_min[L.x_idx], L.N)
        self._u[xb] = np.tile(s.x_max[L.x_idx], L.N)
        self._gmin_tiled = np.tile(self.g_min, L.N)
        self._gmax_tiled = np.tile(self.g_max, L.N)
        Q2, R2 = -2.0 * self.settings.Q, -2.0 * self.settings.R
        self._Qm2, self._Rm2, self._Pm2 = Q2, R2, -2.0 * self.P_terminal

    # ------------------------------------------------------------------ per step

    def _check_state(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (self.layout.nx,) or not np.all(np.isfinite(x)):
            raise ValueError(f"LTVMPC.step: state must be {self.layout.nx} finite values, got {x}")
        return x

    def _set_refs(self, x_ref, u_ref) -> None:
        """Broadcast references ((nx,) or (N+1, nx); (nu,) or (N, nu)) into buffers."""
        try:
            self._xref[...] = x_ref
            self._uref[...] = 0.0 if u_ref is None else u_ref
        except ValueError as err:
            N, nx, nu = self.layout.N, self.layout.nx, self.layout.nu
            raise ValueError(f"LTVMPC.step: x_ref must be ({nx},) or ({N + 1}, {nx}), u_ref "
                             f"({nu},) or ({N}, {nu}); got {np.shape(x_ref)}, "
                             f"{np.shape(u_ref)}") from err
        if not (np.isfinite(self._xref).all() and np.isfinite(self._uref).all()):
            raise ValueError("LTVMPC.step: references contain NaN or Inf")

    def _evaluate(self) -> None:
        """The one compiled CasADi call; checks the ZOH norm guard."""
        self._eval()
        if self._norm.max() > self._expm_guard:
            if self.stats.expm_norm_exceeded == 0:
                warnings.warn(f"ZOH exponential: scaled Jacobian norm {self._norm.max():.3g} "
                              f"beyond the setup range {self._expm_guard:.3g}; accuracy may drop "
                              "below 1e-15, raise MPCSettings.expm_squarings", RuntimeWarning,
                              stacklevel=3)
            self.stats.expm_norm_exceeded += 1

    def _fill_step_data(self, x0: np.ndarray) -> None:
        """Write q, l, u from the measured state, references and stage outputs."""
        L = self.layout
        self._l[: L.nx] = x0
        self._u[: L.nx] = x0
        dyn = slice(L.row_dyn, L.row_ub)
        np.negative(self._c, out=self._l[dyn])
        self._u[dyn] = self._l[dyn]
        if L.ng:
            g = slice(L.row_g, L.m)
            np.subtract(self._gmin_tiled, self._goff, out=self._l[g])
            np.subtract(self._gmax_tiled, self._goff, out=self._u[g])
        qx = self._q[: L.ucol].reshape(L.N + 1, L.nx)
        np.matmul(self._xref[:-1], self._Qm2, out=qx[:-1])
        np.matmul(self._xref[-1], self._Pm2, out=qx[-1])
        np.matmul(self._uref, self._Rm2, out=self._q[L.ucol:].reshape(L.N, L.nu))

    def _prepare_plan(self, x0: np.ndarray) -> None:
        """Shift the last plan one stage (or restart from the reference)."""
        if self._have_plan and self._plan_age + 1 < self.layout.N:
            np.take(self._z, self._zmap, out=self._zws)
            self._z[:] = self._zws
            self._plan_age += 1
        else:
            self._have_plan = False
            self._dual_valid = False
            self._X[:] = self._xref
            self._U[:] = self._uref
        self._X[0] = x0

    def step(self, x, x_ref, u_ref=None) -> np.ndarray:
        """One MPC step: linearize, update the QP in place, solve, return ``u_0``.

        Parameters
        ----------
        x : array_like, shape (nx,)
            Measured state.
        x_ref : array_like, shape (nx,) or (N+1, nx)
            State reference over the horizon (a constant row broadcasts).
        u_ref : array_like, shape (nu,) or (N, nu), optional
            Input reference (zero if omitted).

        Returns
        -------
        ndarray, shape (nu,)
            The input to apply (the fallback input when OSQP did not solve;
            see the module docstring). Status, iterations and the fallback
            flag are in ``last_status``, ``last_iterations``,
            ``last_fallback``; counters in ``stats``.
        """
        x0 = self._check_state(x)
        if self._prob is None:  # setup already linearized at this step's points
            self.setup(x0, x_ref, u_ref)
            self._prepare_plan(x0)
        else:
            self._set_refs(x_ref, u_ref)
            self._prepare_plan(x0)
            if not self._linearize_current(x0):
                return self._fallback(STATUS_NONFINITE_MODEL)
        return self._solve_and_pick()

    def _linearize_current(self, x0: np.ndarray) -> bool:
        """Evaluate the stage models at this step's points and update OSQP.

        Returns False (OSQP untouched) when the stage models are not finite.
        """
        if self.settings.linearize_about == "previous" and self._have_plan:
            self._xbar[:] = self._X[:-1]
            self._ubar[:] = self._U
        else:
            self._xbar[:] = self._xref[:-1]
            if self.settings.linearize_about == "previous":
                self._xbar[0] = x0
            self._ubar[:] = self._uref
        self._evaluate()
        if not (np.isfinite(self._vals).all() and np.isfinite(self._c).all()
                and np.isfinite(self._goff).all()):
            return False
        if self._have_plan:  # the shift repeated x_N; roll the last stage model instead
            L, X, U = self.layout, self._X, self._U
            last, off = self._vals[(L.N - 1) * L.stage_len:], L.block_offsets
            self._A_last[L.pat[0]] = last[off[0]:off[1]]
            self._B_last[L.pat[1]] = last[off[1]:off[2]]
            X[-1] = self._A_last @ X[-2] + self._B_last @ U[-1] + self._c[-L.nx:]
        self._fill_step_data(x0)
        np.multiply(self._q, self._cD, out=self._qh)
        np.multiply(self._l, self._E, out=self._lh)
        np.multiply(self._u, self._E, out=self._uh)
        if np.array_equal(self._vals, self._vals_osqp):  # LTI stage models: keep the factorization
            self._prob.update(q=self._qh, l=self._lh, u=self._uh)
        else:
            self._vals_osqp[:] = self._vals
            self._Ax[self._Apos] = self._vals
            np.multiply(self._Ax, self._wA, out=self._Ah.data)
            self._prob.update(q=self._qh, l=self._lh, u=self._uh, Ax=self._Ah.data)
        return True

    def _solve_and_pick(self) -> np.ndarray:
        """Warm start, solve, accept or fall back; update plan and counters."""
        s, st = self.settings, self.stats
        if s.warm_start:
            if self._dual_valid:
                np.multiply(self._y[self._ymap], self._ysign, out=self._yws)
                self._yws *= self._cE
            else:
                self._yws[:] = 0.0
            np.multiply(self._z, self._invD, out=self._zh)
            self._prob.warm_start(x=self._zh, y=self._yws)
        res = self._prob.solve(raise_error=False)
        status = int(res.info.status_val)
        ok = status == _ACCEPT or (status == _INACCURATE and s.accept_inaccurate)
        if not (ok and np.all(np.isfinite(res.x))):
            return self._fallback(status, int(res.info.iter), float(res.info.run_time))
        self._record(status, int(res.info.iter), float(res.info.run_time), fallback=False)
        st.inaccurate += status == _INACCURATE
        np.multiply(res.x, self._D, out=self._z)
        np.multiply(res.y, self._Ec, out=self._y)
        self._have_plan, self._plan_age, self._dual_valid = True, 0, True
        return np.clip(self._U[0], s.u_min, s.u_max)

    def _record(self, status: int, iterations: int, run_time: float, fallback: bool) -> None:
        """Per-step status and counters."""
        st = self.stats
        self.last_status, self.last_iterations = status, iterations
        self.last_solve_time, self.last_fallback = run_time, fallback
        st.steps += 1
        st.status_counts[status] = st.status_counts.get(status, 0) + 1
        st.fallbacks += fallback

    def _fallback(self, status: int, iterations: int = 0, run_time: float = 0.0) -> np.ndarray:
        """The documented safe input when the QP result is not usable."""
        self._record(status, iterations, run_time, fallback=True)
        self._dual_valid = False
        u = self._U[0] if self._have_plan else self._uref[0]
        return np.clip(u, self.settings.u_min, self.settings.u_max)

    # ------------------------------------------------------------------ inspection

    def linearize(self, x_bar, u_bar) -> StageData:
        """Stage models at the given points, through the compiled step function.

        Parameters
        ----------
        x_bar : array_like, shape (N, nx)
        u_bar : array_like, shape (N, nu)

        Returns
        -------
        StageData
            Copies; the controller's own buffers are left as they were.
        """
        if self._prob is None:
            raise RuntimeError("LTVMPC.linearize: call setup() or step() first")
        L = self.layout
        xb, ub = np.asarray(x_bar, float), np.asarray(u_bar, float)
        if xb.shape != (L.N, L.nx) or ub.shape != (L.N, L.nu):
            raise ValueError(f"linearize: expected ({L.N}, {L.nx}) and ({L.N}, {L.nu}), "
                             f"got {xb.shape}, {ub.shape}")
        out = [np.asarray(o) for o in self._mapped(xb.T, ub.T)]
        return self._stage_data(out[0].T.ravel(), out[1].T.ravel(),
                                out[3].T.ravel() if L.ng else np.zeros(0))

    def _stage_data(self, vals: np.ndarray, c: np.ndarray, goff: np.ndarray) -> StageData:
        """Unpack stage-major flat outputs into arrays."""
        L = self.layout
        N, nx, nu, ng = L.N, L.nx, L.nu, L.ng
        shapes = [(nx, nx), (nx, nu), (ng, nx), (ng, nu)]
        mats = _dense_blocks(vals.reshape(N, L.stage_len), L, shapes)
        return StageData(A=mats[0], B=mats[1], c=c.reshape(N, nx).copy(), Gx=mats[2], Gu=mats[3],
                         g_off=goff.reshape(N, ng).copy())

    def current_stage_data(self) -> StageData:
        """Stage models used by the last step (copies)."""
        return self._stage_data(self._vals, self._c, self._goff)

    def linearization_point(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x_bar (N, nx), u_bar (N, nu))`` used by the last step (copies)."""
        return self._xbar.copy(), self._ubar.copy()

    def qp_data(self) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """Copies of the QP ``(P, q, A, l, u)`` of the last step, as documented in
        the module docstring (P upper triangular; before the equilibration that
        OSQP receives)."""
        if self._prob is None:
            raise RuntimeError("LTVMPC.qp_data: call setup() or step() first")
        return self._Pm.copy(), self._q.copy(), self._A.copy(), self._l.copy(), self._u.copy()

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        """Last accepted plan ``(X (N+1, nx), U (N, nu))`` shifted to now (copies)."""
        return self._X.copy(), self._U.copy()

    def set_terminal_weight(self, P) -> None:
        """Replace the terminal weight (updates ``Px`` in place; refactorizes)."""
        if self._prob is None:
            raise RuntimeError("LTVMPC.set_terminal_weight: call setup() or step() first")
        P = _as_matrix("P", P, (self.layout.nx, self.layout.nx))
        _check_weight("P", P, definite=False)
        self.P_terminal = P.copy()
        self._Pm2 = -2.0 * P
        self._Pm.data[self._Ppos] = 2.0 * P[self._Pij]
        np.multiply(self._Pm.data, self._wP, out=self._Ph.data)
        self._prob.update(Px=self._Ph.data)

    def reset(self) -> None:
        """Forget the plan and the warm start (the QP stays set up)."""
        self._have_plan = False
        self._dual_valid = False
        self._plan_age = 0


# --------------------------------------------------------------------------- closed loop


@dataclass
class ClosedLoopResult:
    """Trajectories of :func:`run_closed_loop`.

    Attributes
    ----------
    t : ndarray, shape (n_steps + 1,)
    x : ndarray, shape (n_steps + 1, nx)
    u : ndarray, shape (n_steps, nu)
    step_time : ndarray, shape (n_steps,)
        Wall time of each :meth:`LTVMPC.step` (``time.perf_counter``), i.e.
        linearization, QP update and solve; the first includes setup.
    status : ndarray of int, shape (n_steps,)
        OSQP ``status_val`` per step.
    iterations : ndarray of int, shape (n_steps,)
    fallback : ndarray of bool, shape (n_steps,)
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    step_time: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    fallback: np.ndarray

    @property
    def status_names(self) -> list[str]:
        """OSQP status names per step."""
        return [status_name(v) for v in self.status]

    @property
    def median_step_time(self) -> float:
        """Median step time, excluding the first step (setup and compilation)."""
        return float(np.median(self.step_time[1:] if self.step_time.size > 1 else self.step_time))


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


def run_closed_loop(mpc: LTVMPC, plant: Callable | ca.Function, x0, n_steps: int,
                    x_ref, u_ref=None) -> ClosedLoopResult:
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
    ClosedLoopResult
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
    return ClosedLoopResult(t=np.arange(n_steps + 1) * mpc.settings.Ts, x=X, u=U, step_time=times,
                            status=status, iterations=iters, fallback=fb)
