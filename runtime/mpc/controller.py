"""The LTV-MPC controller: setup, one compiled linearization per step, in-place OSQP updates,
warm start and the documented fallback."""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp
from numpy.typing import ArrayLike

from runtime.casadi_tools import bind_buffers
from runtime.casadi_tools import function_dims as _function_dims
from runtime.casadi_tools import symbol_type as _symbol_type
from runtime.validation import as_bound, as_matrix

from .discretization import (
    _EXPM_HEADROOM,
    _EXPM_MIN_NORM,
    _compiled_map,
    _constraint_dims,
    _expm_plan,
    _zoh_blocks,
    rk4_step,
)
from .layout import (
    _constraint_pattern,
    _cost_pattern,
    _dense_blocks,
    _entry_weights,
    _Layout,
    _pattern,
    _ruiz,
    _shift_maps,
)
from .settings import MPCSettings

__all__ = ["MPCStats", "StageData", "LTVMPC", "status_name", "STATUS_NONFINITE_MODEL"]

STATUS_NONFINITE_MODEL = -1  # our status: stage models not finite, OSQP not called
_ACCEPT = int(osqp.SolverStatus.OSQP_SOLVED)
_INACCURATE = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)


def status_name(status_val: int) -> str:
    """Name of an OSQP status value, e.g. ``1 -> "OSQP_SOLVED"``."""
    if status_val == STATUS_NONFINITE_MODEL:
        return "NONFINITE_MODEL"
    try:
        return osqp.SolverStatus(int(status_val)).name
    except ValueError:
        return f"UNKNOWN_{int(status_val)}"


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
                 constraint: ca.Function | None = None, g_min: ArrayLike | None = None,
                 g_max: ArrayLike | None = None) -> None:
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
        self.g_min = as_bound("g_min", g_min, ng, -np.inf)
        self.g_max = as_bound("g_max", g_max, ng, np.inf)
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
        self._prob: Any = None  # osqp.OSQP after setup (osqp ships no type information)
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

    def setup(self, x0: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike | None = None) -> None:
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
        outs = [self._vals, self._c, self._norm] + ([self._goff] if L.ng else [])
        self._buf, self._eval = bind_buffers(self._mapped, [self._xbar, self._ubar], outs)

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
            if self.expm_order is None or self.expm_squarings is None:
                raise RuntimeError("LTVMPC: the exponential's order and squarings are chosen at setup")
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
        if L.ng and self.constraint is not None:  # ng > 0 only with a constraint function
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
        if self.P_terminal is None:
            raise RuntimeError("LTVMPC: the terminal weight is set at setup, before the bounds")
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

    def step(self, x: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike | None = None) -> np.ndarray:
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

    def linearize(self, x_bar: ArrayLike, u_bar: ArrayLike) -> StageData:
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

    def set_terminal_weight(self, P: ArrayLike) -> None:
        """Replace the terminal weight (updates ``Px`` in place; refactorizes)."""
        if self._prob is None:
            raise RuntimeError("LTVMPC.set_terminal_weight: call setup() or step() first")
        n = self.layout.nx
        P = as_matrix("LTVMPC.set_terminal_weight: P", P, rows=n, cols=n, psd=True)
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
