"""The constrained plant in the reduced state ``z = [q; nu]`` and the one integrator family.

State: ``z = [q; nu]`` with ``nu`` the model's independent speeds (manifest
``independent_speeds``). The dependent speeds are recovered from ``A(q) qd = 0`` at every
evaluation (:func:`full_speeds`), so the constraints hold by construction along any
integration; ``|A(q) qd|`` is still measured (:meth:`ConstrainedPlant.residual`).

Integration: :func:`rk4` is the classical fourth-order Runge-Kutta step, written once and
generic over what it integrates: CasADi SX or MX expressions (unrolled into the graph),
numpy arrays, or a tuple of them integrated together (the EKF's mean and covariance).
:func:`discrete_step` turns a rate function ``f(x, u)`` into the step ``F(x, u)`` over one
period: RK4 substeps, or, where stiffness or accuracy asks for it, one of CasADi's
integrators (``casadi.integrator``: ``cvodes``, ``idas``, ``collocation``, ...) behind the
same ``F(x, u) -> x_next`` interface.

Generic: nothing here knows a particular model.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from runtime.casadi_tools import compile_c, function_dims, mapaccum_nested, symbol_type
from runtime.model import GeneratedModel, ParamsLike
from runtime.validation import as_samples, as_vector, period

__all__ = [
    "rk4",
    "discrete_step",
    "full_speeds",
    "reduced_rates",
    "reduced_state_dynamics",
    "ConstrainedPlant",
]

Backend = Literal["c", "sx"]
# The plant's expressions: casadi SX, MX or DM, or numpy arrays (CasADi's stubs type them apart)
Symbolic = Any


# =========================================================================== integration
def rk4(rate: Callable, x: Symbolic, h: Symbolic, steps: int = 1, *, t: Symbolic = None) -> Symbolic:
    """``steps`` classical RK4 steps of size ``h`` of ``dx/dt = rate(x)``.

    Parameters
    ----------
    rate : callable
        ``rate(x) -> x_dot``; with ``t`` given, ``rate(t, x)``. When ``x`` is a tuple the
        state parts are integrated together: ``rate(*x)`` (or ``rate(t, *x)``) returns one
        rate per part.
    x : casadi.SX, casadi.MX, numpy.ndarray or tuple of them
        Initial state.
    h : float or symbolic scalar
        Step size.
    steps : int
        Number of steps (unrolled).
    t : float, optional
        Time at ``x``, for a rate that depends on time.

    Returns
    -------
    Same type as ``x``
        The state after ``steps`` steps.
    """
    single = not isinstance(x, tuple)
    parts = (x,) if single else x
    timed = t is not None

    def f(tt, s):
        k = rate(tt, *s) if timed else rate(*s)
        return (k,) if single else k

    def shift(s, k, c):
        return tuple(a + c * b for a, b in zip(s, k))

    for i in range(int(steps)):
        t0 = t + i * h if timed else None
        k1 = f(t0, parts)
        k2 = f(t0 + h / 2 if timed else None, shift(parts, k1, h / 2))
        k3 = f(t0 + h / 2 if timed else None, shift(parts, k2, h / 2))
        k4 = f(t0 + h if timed else None, shift(parts, k3, h))
        parts = tuple(a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                      for a, b1, b2, b3, b4 in zip(parts, k1, k2, k3, k4))
    return parts[0] if single else parts


def discrete_step(f: ca.Function, Ts: float, substeps: int = 1, *, method: str = "rk4",
                  options: dict | None = None) -> ca.Function:
    """Discrete step ``F(x, u) -> x_next`` of ``x_dot = f(x, u)`` over ``Ts``, ``u`` held.

    Parameters
    ----------
    f : casadi.Function
        ``f(x, u) -> x_dot`` (column vectors).
    Ts : float
        Period in seconds.
    substeps : int
        RK4 steps per period (``method='rk4'``).
    method : str
        ``'rk4'`` (classical RK4, SX when ``f`` evaluates on SX, else MX), or the name of a
        CasADi integrator plugin (``'cvodes'``, ``'idas'``, ``'collocation'``, ``'rk'``) for
        stiff models or where an error-controlled step is wanted.
    options : dict, optional
        Options of the CasADi integrator.

    Returns
    -------
    casadi.Function
        ``F(x, u) -> x_next``.
    """
    nx, nu = function_dims(f)
    Ts = period(Ts, substeps)
    if method == "rk4":
        sym = symbol_type(f)
        x, u = sym.sym("x", nx), sym.sym("u", nu)
        xn = rk4(lambda z: f(z, u), x, Ts / int(substeps), int(substeps))
        return ca.Function("rk4_step", [x, u], [xn], ["x", "u"], ["x_next"])
    x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
    integ = ca.integrator(f"{method}_step_integrator", method, {"x": x, "u": u, "ode": f(x, u)},
                          0.0, Ts, dict(options or {}))
    return ca.Function(f"{method}_step", [x, u], [integ(x0=x, u=u)["xf"]], ["x", "u"], ["x_next"])


# =========================================================================== constrained model
def full_speeds(A: Symbolic, nu: Symbolic, independent: Sequence[int], dependent: Sequence[int]) -> Symbolic:
    """All speeds ``qd`` from the independent ones ``nu``: ``A qd = 0`` solved for the rest.

    ``A`` is the constraint matrix evaluated at the configuration (CasADi SX/MX, or a numpy
    array for a numeric ``nu``; ``None`` without constraints). This is the one place the
    dependent speeds are recovered; plant, EKF, MPC and simulations all use it.
    """
    ind, dep = list(independent), list(dependent)
    if isinstance(nu, np.ndarray):
        qd = np.empty(len(ind) + len(dep))
        qd[ind] = nu
        if dep:
            qd[dep] = -np.linalg.solve(A[:, dep], A[:, ind] @ nu)
        return qd
    parts: list = [None] * (len(ind) + len(dep))
    for j, i in enumerate(ind):
        parts[i] = nu[j]
    if dep:
        w = -ca.solve(A[:, dep], A[:, ind] @ nu)
        for j, i in enumerate(dep):
            parts[i] = w[j]
    return ca.vertcat(*parts)


def reduced_rates(forward_dynamics: Callable, constraint_matrix: Callable | None, z: Symbolic, u: Symbolic,
                  p: Symbolic, independent: Sequence[int], dependent: Sequence[int]) -> tuple:
    """``(z_dot, qd)`` of the reduced state ``z = [q; nu]``: ``z_dot = [qd; qdd[independent]]``.

    ``forward_dynamics(q, qd, u, p)`` and ``constraint_matrix(q, p)`` (``None`` without
    constraints) are CasADi functions, or numpy callables for a numeric ``z``.
    """
    n_q = z.shape[0] - len(independent)
    q, nu = z[:n_q], z[n_q:]
    A = constraint_matrix(q, p) if constraint_matrix is not None else None
    qd = full_speeds(A, nu, independent, dependent)
    qdd = forward_dynamics(q, qd, u, p)
    if isinstance(z, np.ndarray):
        return np.r_[qd, qdd[list(independent)]], qd
    return ca.vertcat(qd, qdd[list(independent)]), qd


def reduced_state_dynamics(forward_dynamics: ca.Function, constraint_matrix: ca.Function,
                           params: np.ndarray, independent: Sequence[int]) -> tuple[ca.Function, ca.Function]:
    """State-space form ``x = [q, nu]`` of a constrained model, parameters bound.

    With ``A(q) qd = 0`` split as ``A_i qd_i + A_d qd_d = 0`` over the independent speeds
    ``qd_i = nu`` and the dependent rest, ``qd_d = -A_d^-1 A_i nu`` and
    ``x_dot = [qd(q, nu), qdd_i(q, qd, u)]``, with ``qdd`` from the generated forward dynamics.
    The constraint holds by construction (no drift), and the state has ``n + n - m`` entries.

    Parameters
    ----------
    forward_dynamics : casadi.Function
        ``(q, qd, u, p) -> qdd`` (SX, e.g. ``model.function("forward_dynamics").sx``).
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
    p = as_vector("params", np.asarray(params, dtype=float).ravel(), forward_dynamics.size1_in(3))
    dep = [i for i in range(n) if i not in ind]
    x = ca.SX.sym("x", n + len(ind))
    u = ca.SX.sym("u", forward_dynamics.size1_in(2))
    xdot, qd = reduced_rates(forward_dynamics, constraint_matrix, x, u, p, ind, dep)
    return (ca.Function("reduced_dynamics", [x, u], [xdot], ["x", "u"], ["x_dot"]),
            ca.Function("speeds", [x], [qd], ["x"], ["qd"]))


class ConstrainedPlant:
    """Constrained dynamics of a generated model in the state ``z = [q; nu]``.

    A model with quaternion (or ``cos, sin``) coordinates has fewer speeds than coordinates
    (manifest ``speeds``, ``configuration``): its RK4 step is the Runge-Kutta-Munthe-Kaas one on
    the configuration's Lie group (the generated ``integrate`` and ``lie_bracket``), fourth order,
    with unit quaternions kept unit.

    Parameters
    ----------
    model : GeneratedModel
        Needs ``forward_dynamics`` and, when the manifest lists constraints,
        ``constraint_matrix``. Independent speeds are named as in the manifest's ``speeds``.

    Attributes
    ----------
    n_q, n_v, n_nu, n_u, n_p : int
        Sizes of ``q``, of all speeds, of ``nu``, of the input and of the parameter vector.
    independent, dependent : list of int
        Indices in the speeds of the independent / dependent ones.
    """

    def __init__(self, model: GeneratedModel) -> None:
        man = model.manifest
        self.model = model
        coords = list(man["coordinates"])
        all_speeds = list(man.get("speeds") or [c + "_d" for c in coords])
        speeds = list(man.get("independent_speeds") or all_speeds)
        unknown = [s for s in speeds if s not in all_speeds]
        if unknown:
            raise ValueError(f"{model.name}: independent speeds {unknown} are not among the speeds {all_speeds}")
        self.independent = [all_speeds.index(s) for s in speeds]
        self.dependent = [i for i in range(len(all_speeds)) if i not in self.independent]
        self.n_q, self.n_v, self.n_nu = len(coords), len(all_speeds), len(speeds)
        self._group = bool(man.get("configuration"))
        self._integrate = model.function("integrate").sx if self._group else None
        self._bracket = model.function("lie_bracket").sx if self._group else None
        self.n_p = len(model.params)
        self._fd = model.function("forward_dynamics").sx
        self.n_u = self._fd.size1_in(2)
        n_c = len(man.get("constraints", []))
        if n_c != len(self.dependent):
            raise ValueError(f"{model.name}: {n_c} constraints but {len(self.dependent)} dependent speeds; "
                             f"the speeds cannot be recovered from A(q) qd = 0")
        self._A = model.function("constraint_matrix").sx if n_c else None
        self._ke = model.function("kinetic_energy").sx if "kinetic_energy" in model.functions else None
        self._speeds_f: ca.Function | None = None

    @property
    def n_z(self) -> int:
        """Size of the integrated state ``[q; nu]``."""
        return self.n_q + self.n_nu

    @property
    def n_e(self) -> int:
        """Size of the state's tangent space (errors, linearizations): ``n_v + n_nu`` (``n_z`` unless
        the model has quaternion coordinates)."""
        return self.n_v + self.n_nu

    def error(self, z: Symbolic, z_ref: Symbolic) -> Symbolic:
        """``z - z_ref`` in the tangent space: ``[difference(q_ref, q); nu - nu_ref]``."""
        if not self._group:
            return z - z_ref
        q, nu, qr, nur = z[:self.n_q], z[self.n_q:], z_ref[:self.n_q], z_ref[self.n_q:]
        if isinstance(z, np.ndarray):
            return np.r_[np.asarray(self.model.difference(qr, q)).ravel(), nu - nur]
        return ca.vertcat(self.model.function("difference").sx(qr, q), nu - nur)

    def perturb(self, z: Symbolic, e: Symbolic) -> Symbolic:
        """``z + e`` for a tangent vector ``e``: ``[integrate(q, e_q); nu + e_nu]`` (the inverse of :meth:`error`)."""
        if not self._group:
            return z + e
        q, nu = z[:self.n_q], z[self.n_q:]
        if isinstance(z, np.ndarray):
            return np.r_[np.asarray(self.model.integrate(q, e[:self.n_v], 1.0)).ravel(), nu + e[self.n_v:]]
        assert self._integrate is not None
        return ca.vertcat(self._integrate(q, e[:self.n_v], 1.0), nu + e[self.n_v:])

    def chart_rates(self, z0: Symbolic, e: Symbolic, u: Symbolic, p: Symbolic) -> Symbolic:
        """``de/dt`` of the chart ``z = perturb(z0, e)``, exact at any ``e`` (not only at 0; its Jacobians
        at ``e = 0`` are the linearization in the tangent space):
        ``e_q' = J^+ q'`` with ``J = d integrate(q0, e_q) / d e_q`` (full column rank for rotations
        below pi) and ``q'`` the kinematic map of the speeds (symbolic ``e``)."""
        z = self.perturb(z0, e)
        rate, qd = reduced_rates(self._fd, self._A, z, u, p, self.independent, self.dependent)
        if not self._group:
            return rate
        q = z[:self.n_q]
        J = ca.jacobian(q, e[:self.n_v])
        q_dot = self.model.function("configuration_rates").sx(q, qd)
        return ca.vertcat(ca.solve(J.T @ J, J.T @ q_dot), rate[self.n_v:])

    def tangent_names(self) -> list[str]:
        """Names of the tangent coordinates ``[q_e; nu]``: a plain coordinate's own, ``delta_<speed>``
        for a joint's quaternion block, then the independent speeds."""
        man = self.model.manifest
        coords, speeds = list(man["coordinates"]), list(man.get("speeds") or [c + "_d" for c in man["coordinates"]])
        names: list[str] = []
        blocks = {g["q"][0]: g for g in man.get("configuration", [])}
        i = 0
        while i < len(coords):
            g = blocks.get(i)
            if g is None:
                names.append(coords[i])
                i += 1
            else:
                names += [f"delta_{speeds[v]}" for v in g["v"]]
                i += len(g["q"])
        return names + [speeds[i] for i in self.independent]

    def speeds(self, q: Symbolic, nu: Symbolic, p: Symbolic) -> Symbolic:
        """All speeds ``qd`` from the independent ones: ``A(q) qd = 0`` solved for the rest."""
        A = self._A(q, p) if self._A is not None else None
        return full_speeds(A, nu, self.independent, self.dependent)

    def speeds_numeric(self, q: np.ndarray, nu: np.ndarray, p: np.ndarray) -> np.ndarray:
        """:meth:`speeds` on numbers, through the model's compiled calls."""
        A = self.model.constraint_matrix(q, p) if self._A is not None else None
        return full_speeds(A, np.asarray(nu, dtype=float), self.independent, self.dependent)

    def speeds_function(self) -> ca.Function:
        """:meth:`speeds` as a function ``(q, nu, p) -> qd``."""
        if self._speeds_f is None:
            q, nu, p = ca.SX.sym("q", self.n_q), ca.SX.sym("nu", self.n_nu), ca.SX.sym("p", self.n_p)
            self._speeds_f = ca.Function("speeds", [q, nu, p], [self.speeds(q, nu, p)])
        return self._speeds_f

    def rhs(self, z: Symbolic, u: Symbolic, p: Symbolic) -> Symbolic:
        """``dz/dt = [qd; nu_dot]`` from the constrained accelerations (symbolic ``z``)."""
        return reduced_rates(self._fd, self._A, z, u, p, self.independent, self.dependent)[0]

    def rhs_numeric(self, z: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
        """:meth:`rhs` on numbers, through the model's compiled calls (one call per function)."""
        A = self.model.constraint_matrix if self._A is not None else None
        return reduced_rates(self.model.forward_dynamics, A, z, u, p, self.independent, self.dependent)[0]

    def rk4(self, z: Symbolic, u: Symbolic, p: Symbolic, h: float, n: int) -> Symbolic:
        """``n`` RK4 steps of size ``h`` with the input held (symbolic or numeric ``z``)."""
        rate = self.rhs_numeric if isinstance(z, np.ndarray) else self.rhs
        if not self._group:
            return rk4(lambda zz: rate(zz, u, p), z, h, n)
        numeric = isinstance(z, np.ndarray)
        z = ca.DM(z) if numeric else z
        for _ in range(int(n)):
            z = self._munthe_kaas(z, u, p, h)
        return np.asarray(z).ravel() if numeric else z

    def _munthe_kaas(self, z, u, p, h):
        """One RKMK4 step: the classical tableau in the Lie algebra at ``q``, ``q exp(theta)``.

        With ``q(t) = q exp(theta(t))`` and body-frame speeds ``v``, ``theta' = dexp^-1(v) = v +
        [theta, v] / 2 + [theta, [theta, v]] / 12 + O(theta^4)``: enough for order four.
        """
        q, nu = z[:self.n_q], z[self.n_q:]
        br, integrate = self._bracket, self._integrate
        assert br is not None and integrate is not None  # models with configuration groups only
        ks: list = []
        accs: list = []
        theta = ca.DM.zeros(self.n_v)  # (combines with SX, MX or DM states)
        for c, prev in ((0.0, None), (0.5, 0), (0.5, 1), (1.0, 2)):
            if prev is not None:
                theta = c * h * ks[prev]
            qs = integrate(q, theta, 1.0) if prev is not None else q
            nus = nu + c * h * accs[prev] if prev is not None else nu
            rate, v = reduced_rates(self._fd, self._A, ca.vertcat(qs, nus), u, p, self.independent, self.dependent)
            b = br(theta, v)
            ks.append(v + b / 2 + br(theta, b) / 12)
            accs.append(rate[self.n_v:])
        step = h / 6 * (ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3])
        return ca.vertcat(integrate(q, step, 1.0), nu + h / 6 * (accs[0] + 2 * accs[1] + 2 * accs[2] + accs[3]))

    def residual(self, z: Symbolic, p: Symbolic) -> Symbolic:
        """``max |A(q) qd|`` at the state (exactly 0 without constraints)."""
        if self._A is None:
            return ca.SX(0)
        q, nu = z[:self.n_q], z[self.n_q:]
        return ca.norm_inf(self._A(q, p) @ self.speeds(q, nu, p))

    def _monitor(self, z, p):
        """``[residual, kinetic energy]`` at a symbolic state (NaN energy without the function)."""
        q, nu = z[:self.n_q], z[self.n_q:]
        energy = self._ke(q, self.speeds(q, nu, p), p) if self._ke is not None else ca.SX(np.nan)
        return ca.vertcat(self.residual(z, p), energy)

    def step_function(self, Ts: float, substeps: int = 4) -> ca.Function:
        """``(z, u, p) -> (z_next, [residual(z_next), kinetic energy(z_next)])`` over one period."""
        Ts = period(Ts, substeps)
        z, u, p = ca.SX.sym("z", self.n_z), ca.SX.sym("u", self.n_u), ca.SX.sym("p", self.n_p)
        zn = self.rk4(z, u, p, Ts / substeps, substeps)
        return ca.Function("plant_step", [z, u, p], [zn, self._monitor(zn, p)],
                           ["z", "u", "p"], ["z_next", "monitor"])

    def rollout(self, z0: ArrayLike, inputs: ArrayLike, p: ParamsLike = None, *, Ts: float, substeps: int = 4,
                backend: Backend = "sx", cache: Path | str | None = None) -> dict:
        """Open-loop trajectory under inputs held over each period.

        Parameters
        ----------
        z0 : (n_z,) array_like
            Initial ``[q; nu]``.
        inputs : (K, n_u) array_like
            Input of each period.
        p : parameters (None, dict of overrides, or full vector)
        Ts, substeps : float, int
            Sample period and RK4 substeps per period.
        backend : {'sx', 'c'}
            SX virtual machine, or compiled C (cached).

        Returns
        -------
        dict
            ``t`` (K+1,), ``z`` (K+1, n_z), ``residual`` (K+1,) = ``|A q'|``, ``energy`` (K+1,).
        """
        z0 = as_vector("rollout: z0", z0, self.n_z, column=True)
        U = as_samples("rollout: inputs", inputs, self.n_u)
        pv = self.model.param_vector(p)
        step = self.step_function(Ts, substeps)
        if backend == "c":
            step, _ = compile_c(step, cache)
        elif backend != "sx":
            raise ValueError(f"backend must be 'c' or 'sx', got {backend!r}")
        K = U.shape[0]
        Z, M = mapaccum_nested(step, K)(z0, U.T, ca.repmat(ca.DM(pv), 1, K))
        Z, M = np.asarray(Z).T, np.asarray(M).T
        zs, ps = ca.SX.sym("z", self.n_z), ca.SX.sym("p", self.n_p)
        monitor0 = np.asarray(ca.Function("monitor", [zs, ps], [self._monitor(zs, ps)])(z0, pv)).ravel()
        return {"t": Ts * np.arange(K + 1), "z": np.vstack([z0, Z]),
                "residual": np.r_[monitor0[0], M[:, 0]], "energy": np.r_[monitor0[1], M[:, 1]]}
