"""State feedback on any generated model: LQR about a trim, and a compiled closed loop for any law.

The plant state is ``z = [q; nu]`` of :class:`runtime.plant.ConstrainedPlant` (``nu``: the
independent speeds; the dependent ones follow from ``A(q) qd = 0``). :func:`linearize` gives
``dz/dt ~ F (z - z0) + G (u - u0)`` about a trim (:func:`runtime.trim.trim`) by CasADi's
algorithmic differentiation of the generated functions' SX, :func:`lqr` the discrete LQR gain
of its zero-order-hold discretization (:func:`runtime.lti.c2d`, :func:`runtime.control.dlqr`).

:class:`StateFeedbackLoop` is the closed loop in the compiled style of
:mod:`runtime.closed_loop`: one controller period is one CasADi SX function

1. the state ``z`` is measured with additive Gaussian noise (``sigma`` per entry) and enters a
   delay line (:func:`runtime.closed_loop.delay_line`); the law sees the measurement
   ``latency_steps`` periods old;
2. the law ``u = law(z_measured, z_ref, u_ref, theta)`` runs (default: the linear law
   ``u = u_ref - K (z_measured - z_ref)`` with ``theta`` the gain ``K``, column-major), and the
   input is clipped to ``[u_min, u_max]`` (the limiter flag is recorded);
3. the plant is integrated over the period with ``substeps`` RK4 steps, input held;

iterated with ``mapaccum`` over the horizon and mapped over runs by the same machinery as the
computed-torque loop (:func:`runtime.closed_loop.batch_function`, :func:`runtime.casadi_tools.compile_c`):
no Python runs per period, and everything that varies between runs (plant parameters, the
law's ``theta``, noise level, latency, limits, period) is an input of the one compiled function.

Sizes come from the plant (``n_z = n_q + n_nu``), never from ``len(q) == len(qd)``. With
coordinates on a manifold (unit quaternions: ``n_q > n_v``) errors, noise, linearizations and
gains live in the tangent space (``n_e = n_v + n_nu`` entries, :func:`error_names`): the error is
``[difference(q_ref, q); nu - nu_ref]`` and noise enters through ``integrate``
(:meth:`runtime.plant.ConstrainedPlant.error`, ``perturb``); for plain coordinates these are
``z - z_ref`` and ``z + noise``.

Any law that is a CasADi function fits (``law=``). A controller that is not, such as the OSQP
MPC of :mod:`runtime.mpc`, runs in :meth:`StateFeedbackLoop.simulate_python`: the same period
(noise, delay line, limits, the same RK4 plant step compiled) with the controller called from
Python once per period; its cost is the controller's own step time plus one compiled plant
call, per period and run.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from runtime.casadi_tools import compile_c
from runtime.closed_loop import ClosedLoopRun, CompiledStep, batch_function, delay_line, noise_draws
from runtime.control import dlqr
from runtime.lti import c2d
from runtime.model import GeneratedModel, ParamsLike
from runtime.plant import ConstrainedPlant
from runtime.trim import TrimResult
from runtime.validation import as_bound, as_gain, as_matrix, as_samples, as_vector
from runtime.validation import period as check_period

__all__ = ["plant_dynamics", "linearize", "LQRDesign", "lqr", "mpc_law", "FeedbackRun", "FeedbackResults", "StateFeedbackLoop",
           "state_names", "error_names"]

Backend = Literal["c", "sx"]


def state_names(model: GeneratedModel) -> list[str]:
    """Names of the plant state ``z = [q; nu]``: the coordinates, then the independent speeds."""
    pl = ConstrainedPlant(model)
    coords = list(model.manifest["coordinates"])
    speeds = list(model.manifest.get("speeds") or [c + "_d" for c in coords])
    return coords + [speeds[i] for i in pl.independent]


def error_names(model: GeneratedModel) -> list[str]:
    """Names of the tangent-space state (errors, gains, linearizations): :func:`state_names` for plain
    coordinates; ``delta_<speed>`` in place of a joint's quaternion block."""
    return ConstrainedPlant(model).tangent_names()


def plant_dynamics(model: GeneratedModel, p: ParamsLike = None, about: ArrayLike | None = None) -> ca.Function:
    """``(x, u) -> dx/dt`` of the plant state, parameters bound (SX): the continuous dynamics an
    :class:`runtime.mpc.LTVMPC` takes (``MPCSettings.discretization`` ``"zoh"`` or ``"rk4"``).

    For plain coordinates ``x = z = [q; nu]``. With quaternion coordinates the MPC's state must be a
    vector: ``x = error(z, about)`` (``n_e`` entries), the coordinates of the chart
    ``q = integrate(q_about, x_q)`` centred at ``about`` (a plant state, e.g. the reference), whose
    rates are exact there (``x_q' = J^+ q'``, ``J = d integrate / d x_q`` of full column rank for
    rotations below pi): call the MPC with ``pl.error(z, about)`` and a reference in the same chart.
    """
    pl = ConstrainedPlant(model)
    pv = ca.DM(model.param_vector(p))
    if pl.n_e == pl.n_z:
        z, u = ca.SX.sym("z", pl.n_z), ca.SX.sym("u", pl.n_u)
        return ca.Function(f"{model.name}_dynamics", [z, u], [pl.rhs(z, u, pv)], ["x", "u"], ["x_dot"])
    if about is None:
        raise ValueError(f"plant_dynamics({model.name}): the model has quaternion coordinates "
                         f"({[g['joint'] for g in model.manifest['configuration']]}); the MPC's state is the "
                         "chart's tangent vector error(z, about): give about= (the reference state)")
    z0 = as_vector("plant_dynamics: about", about, pl.n_z)
    e, u = ca.SX.sym("e", pl.n_e), ca.SX.sym("u", pl.n_u)
    return ca.Function(f"{model.name}_chart_dynamics", [e, u], [pl.chart_rates(ca.DM(z0), e, u, pv)],
                       ["x", "u"], ["x_dot"])


def linearize(model: GeneratedModel, point: TrimResult) -> tuple[np.ndarray, np.ndarray]:
    """``(F, G)``: the Jacobians of the state's rate with respect to the state and ``u`` at a trim.

    The state is the tangent one (:func:`error_names`): ``z`` itself for plain coordinates, and
    ``[q_e; nu]`` with ``q = integrate(q0, q_e)`` for quaternion coordinates (``n_e = n_v + n_nu``).

    Parameters
    ----------
    model : GeneratedModel
    point : TrimResult
        The linearization point (its parameters are used).

    Returns
    -------
    F : (n_e, n_e) ndarray
    G : (n_e, n_u) ndarray
    """
    pl = ConstrainedPlant(model)
    e, u = ca.SX.sym("e", pl.n_e), ca.SX.sym("u", pl.n_u)
    z0 = ca.DM(point.state(model))
    rate = pl.chart_rates(z0, e, u, ca.DM(model.param_vector(point.p)))
    f = ca.Function("jacobians", [e, u], [ca.jacobian(rate, e), ca.jacobian(rate, u)])
    F, G = f(np.zeros(pl.n_e), point.u)
    return np.asarray(F, dtype=float), np.asarray(G, dtype=float)


@dataclass
class LQRDesign:
    """A discrete LQR about a trim.

    Attributes
    ----------
    K : (n_u, n_e) ndarray
        The gain on the whole (tangent) plant state (zero columns for states left out of the design).
    S : ndarray
        The DARE solution of the designed states.
    poles : ndarray
        Closed-loop eigenvalues of the designed states, ``eig(Phi - Gamma K)``.
    Phi, Gamma : ndarray
        The ZOH discretization of the designed states.
    z0, u0 : ndarray
        The trim state and input (the loop's reference).
    states : list of str
        The designed states.
    Ts : float
    """

    K: np.ndarray
    S: np.ndarray
    poles: np.ndarray
    Phi: np.ndarray
    Gamma: np.ndarray
    z0: np.ndarray
    u0: np.ndarray
    states: list
    Ts: float


def lqr(model: GeneratedModel, point: TrimResult, Q: ArrayLike, R: ArrayLike, Ts: float,
        states: Sequence[str] | None = None) -> LQRDesign:
    """Discrete LQR gain about a trim, on all plant states or the named ones.

    Parameters
    ----------
    model : GeneratedModel
    point : TrimResult
    Q : (n, n) or (n,) array_like
        State weight (a vector: its diagonal) over ``states``.
    R : (n_u, n_u) or (n_u,) array_like
        Input weight.
    Ts : float
        Sample period [s].
    states : sequence of str, optional
        Plant states to design on (:func:`error_names`); default all. The others must not
        enter the designed states' rates (checked), since the gain ignores them.

    Returns
    -------
    LQRDesign
    """
    Ts = check_period(Ts)
    names = error_names(model)
    chosen = list(names if states is None else states)
    bad = [s for s in chosen if s not in names]
    if bad:
        raise ValueError(f"lqr({model.name}): states {bad} are not plant states; they are {', '.join(names)}")
    idx = [names.index(s) for s in chosen]
    F, G = linearize(model, point)
    rest = [i for i in range(len(names)) if i not in idx]
    if rest:
        block = np.abs(F[np.ix_(idx, rest)])
        if block.size and block.max() > 1e-9 * max(1.0, np.abs(F).max()):
            i, j = np.unravel_index(np.argmax(block), block.shape)
            raise ValueError(f"lqr({model.name}): {names[rest[j]]} is left out of the design but enters the rate "
                             f"of {chosen[i]} ({block[i, j]:.3e}); design on it too")
    n, n_u = len(idx), G.shape[1]
    Qm = np.diag(as_vector("lqr: Q", Q, n)) if np.ndim(Q) == 1 else as_matrix("lqr: Q", Q, rows=n, cols=n)
    Rm = np.diag(as_vector("lqr: R", R, n_u)) if np.ndim(R) == 1 else as_matrix("lqr: R", R, rows=n_u, cols=n_u)
    Phi, Gamma = c2d(F[np.ix_(idx, idx)], G[idx], Ts)
    Ks, S, E = dlqr(Phi, Gamma, Qm, Rm)
    K = np.zeros((n_u, len(names)))
    K[:, idx] = Ks
    return LQRDesign(K, S, E, Phi, Gamma, point.state(model), point.u.copy(), chosen, Ts)


def mpc_law(model: GeneratedModel, design: LQRDesign, Q: ArrayLike, R: ArrayLike, horizon: int,
            u_min: ArrayLike | None = None, u_max: ArrayLike | None = None) -> ca.Function:
    """A linear MPC with input bounds as a law of :class:`StateFeedbackLoop`, compiled into the loop.

    On the design's ZOH model (``Phi``, ``Gamma`` over ``design.states``, in the tangent space) over
    ``horizon`` periods, stage weights ``Q``, ``R`` (as in :func:`lqr`) and the DARE terminal weight
    ``design.S``: the condensed QP in the input deviations from ``u_ref``, bounded by ``u_min``,
    ``u_max``, solved to optimality by CasADi's active-set ``qrqp`` (generated as C with the loop, so
    many runs still go in one compiled call). Without an active bound its first input is the LQR
    law's. ``theta`` (one entry) is unused.

    Returns
    -------
    casadi.Function
        ``(z, z_ref, u_ref, theta) -> u`` (MX).
    """
    pl = ConstrainedPlant(model)
    names = error_names(model)
    idx = [names.index(s) for s in design.states]
    n, n_u, N = len(idx), pl.n_u, int(horizon)
    if N < 1:
        raise ValueError(f"mpc_law: horizon must be >= 1, got {horizon!r}")
    Qm = np.diag(as_vector("mpc_law: Q", Q, n)) if np.ndim(Q) == 1 else as_matrix("mpc_law: Q", Q, rows=n, cols=n)
    Rm = np.diag(as_vector("mpc_law: R", R, n_u)) if np.ndim(R) == 1 else as_matrix("mpc_law: R", R, rows=n_u, cols=n_u)
    Phi, Gam = design.Phi, design.Gamma
    Sx = np.zeros((N * n, n))
    Su = np.zeros((N * n, N * n_u))
    A = np.eye(n)
    for k in range(N):  # x_{k+1} = Phi^(k+1) x_0 + sum_j Phi^(k-j) Gamma du_j
        A = Phi @ A
        Sx[k * n:(k + 1) * n] = A
        for j in range(k + 1):
            Su[k * n:(k + 1) * n, j * n_u:(j + 1) * n_u] = np.linalg.matrix_power(Phi, k - j) @ Gam
    Qbar = np.kron(np.eye(N), Qm)
    Qbar[-n:, -n:] = design.S
    H = 2 * (Su.T @ Qbar @ Su + np.kron(np.eye(N), Rm))
    G = 2 * Su.T @ Qbar @ Sx
    H = (H + H.T) / 2
    lo = np.tile(as_bound("mpc_law: u_min", u_min, n_u, -np.inf), N)
    hi = np.tile(as_bound("mpc_law: u_max", u_max, n_u, np.inf), N)
    solver = ca.conic("mpc_qp", "qrqp", {"h": ca.DM(H).sparsity(), "a": ca.Sparsity(0, N * n_u)},
                      {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False})
    z, zr, ur, th = ca.MX.sym("z", pl.n_z), ca.MX.sym("z_ref", pl.n_z), ca.MX.sym("u_ref", n_u), ca.MX.sym("theta")
    e = pl.error(z, zr)[idx]
    U_ref = ca.repmat(ur, N, 1)
    sol = solver(h=ca.DM(H), g=ca.DM(G) @ e, lbx=ca.DM(lo) - U_ref, ubx=ca.DM(hi) - U_ref)
    return ca.Function("mpc_law", [z, zr, ur, th], [ur + sol["x"][:n_u]], ["z", "z_ref", "u_ref", "theta"], ["u"])


@dataclass(frozen=True)
class FeedbackRun:
    """One run of :class:`StateFeedbackLoop`.

    Parameters
    ----------
    theta : array_like
        The law's parameters (the default linear law: the gain ``K``, ``(n_u, n_e)``).
    plant : parameters
        None (defaults), a dict of overrides by name, or a full vector.
    sigma : float or (n_e,) array_like
        Standard deviations of the measurement noise on the (tangent) state.
    seed : int or tuple of int
        Seed of this run's noise (``numpy.random.default_rng(seed)``).
    latency_steps : int
        Age of the measurement the law sees, in periods.
    u_min, u_max : float or (n_u,) array_like, optional
        Input limits (None: none).
    """

    theta: ArrayLike
    plant: ParamsLike = None
    sigma: float | Sequence[float] | np.ndarray = 0.0
    seed: int | tuple[int, ...] = 0
    latency_steps: int = 0
    u_min: float | Sequence[float] | np.ndarray | None = None
    u_max: float | Sequence[float] | np.ndarray | None = None

    def __post_init__(self) -> None:
        if int(self.latency_steps) != self.latency_steps or self.latency_steps < 0:
            raise ValueError(f"FeedbackRun.latency_steps must be an integer >= 0, got {self.latency_steps!r}")


@dataclass
class FeedbackResults:
    """Outcomes of :meth:`StateFeedbackLoop.simulate` (first axis: runs, in input order).

    Attributes
    ----------
    final : (R, n_z) ndarray
        Plant state after the horizon.
    error_max : (R,) ndarray
        Largest ``|z - z_ref|_2`` (in the tangent space) at the instants ``t_k``.
    saturated_fraction : (R,) ndarray
        Share of periods with the input on a limit.
    trace : dict or None
        With ``trace=True``: ``t`` (K + 1,), ``z`` (R, K + 1, n_z), ``u`` (R, K, n_u), ``saturated`` (R, K).
    seconds : float
        Wall time of the simulation calls (compilation excluded).
    compile_info : dict
    """

    final: np.ndarray
    error_max: np.ndarray
    saturated_fraction: np.ndarray
    trace: dict | None = None
    seconds: float = 0.0
    compile_info: dict = field(default_factory=dict)


class StateFeedbackLoop(CompiledStep):
    """A compiled closed loop of a generated model under a state-feedback law (module docstring).

    Parameters
    ----------
    model : GeneratedModel
    law : casadi.Function, optional
        ``(z_measured (n_z,), z_ref (n_z,), u_ref (n_u,), theta (n_theta,)) -> u (n_u,)``;
        default the linear law with ``theta = vec(K)`` (column-major, ``n_u n_e`` entries).
    substeps : int
        RK4 substeps per period.
    max_latency_steps : int
        Length of the delay line.
    backend : {'c', 'sx'}
        Compiled C through ``casadi.external`` (default) or CasADi's virtual machine.
    cache : path, optional
        Folder of compiled functions.
    threads : int
        Threads of the map over runs.
    """

    def __init__(self, model: GeneratedModel, law: ca.Function | None = None, *, substeps: int = 4,
                 max_latency_steps: int = 4, backend: Backend = "c", cache: Path | str | None = None,
                 threads: int = 2) -> None:
        if backend not in ("c", "sx"):
            raise ValueError(f"backend must be 'c' or 'sx', got {backend!r}")
        check_period(1.0, substeps)
        if int(max_latency_steps) != max_latency_steps or max_latency_steps < 0:
            raise ValueError(f"max_latency_steps must be an integer >= 0, got {max_latency_steps!r}")
        self.model, self.backend, self.cache = model, backend, cache
        self.substeps, self.max_latency, self.threads = int(substeps), int(max_latency_steps), max(1, int(threads))
        self.plant = pl = ConstrainedPlant(model)
        self.law = self._check_law(law) if law is not None else self._linear_law()
        self.n_theta = self.law.size1_in(3)
        self._step: ca.Function | None = None
        self._compiled: ca.Function | None = None
        self._batches: dict[tuple, ca.Function] = {}
        self.compile_info: dict = {}
        self.n_z, self.n_u, self.n_p = pl.n_z, pl.n_u, pl.n_p

    def _linear_law(self) -> ca.Function:
        pl = self.plant
        n_z, n_u, n_e = pl.n_z, pl.n_u, pl.n_e
        zm, zr, ur, th = ca.SX.sym("z", n_z), ca.SX.sym("z_ref", n_z), ca.SX.sym("u_ref", n_u), ca.SX.sym("K", n_u * n_e)
        return ca.Function("linear_law", [zm, zr, ur, th], [ur - ca.reshape(th, n_u, n_e) @ pl.error(zm, zr)],
                           ["z", "z_ref", "u_ref", "theta"], ["u"])

    def _check_law(self, law: ca.Function) -> ca.Function:
        n_z, n_u = self.plant.n_z, self.plant.n_u
        shapes = [law.size_in(i) for i in range(law.n_in())]
        if law.n_in() != 4 or shapes[:3] != [(n_z, 1), (n_z, 1), (n_u, 1)] or law.size2_in(3) != 1 \
                or law.n_out() != 1 or law.size_out(0) != (n_u, 1):
            raise ValueError(f"law must map (z ({n_z},), z_ref ({n_z},), u_ref ({n_u},), theta (n,)) to u ({n_u},); "
                             f"got inputs {shapes}, outputs {[law.size_out(i) for i in range(law.n_out())]}")
        return law

    # ------------------------------------------------------------------ layout
    def _layout(self) -> dict[str, int]:
        return {"z": self.plant.n_z, "buf": self.max_latency * self.plant.n_z, "err": 1, "sat": 1}

    def _cfg_layout(self) -> dict[str, int]:
        pl = self.plant
        return {"p": pl.n_p, "theta": self.n_theta, "sigma": pl.n_e, "Ts": 1, "latency": 1,
                "u_min": pl.n_u, "u_max": pl.n_u}

    # ------------------------------------------------------------------ the step
    def _build_step(self) -> ca.Function:
        """``(x, ref [z_ref; u_ref], noise (n_z,), cfg) -> (x_next, y [z; u; saturated])`` (SX; MX when
        the law is not an SX function, e.g. :func:`mpc_law`'s QP solver)."""
        pl, n_z, n_u = self.plant, self.plant.n_z, self.plant.n_u
        sym: Any = ca.SX if self.law.is_a("SXFunction") else ca.MX  # (CasADi's stubs type the two apart)
        x, ref = sym.sym("x", sum(self._layout().values())), sym.sym("ref", n_z + n_u)
        w, cfg = sym.sym("noise", pl.n_e), sym.sym("cfg", sum(self._cfg_layout().values()))
        X, C = self._split(x, self._layout()), self._split(cfg, self._cfg_layout())
        z, zr, ur = X["z"], ref[:n_z], ref[n_z:]
        late, buf = delay_line(X["buf"], pl.perturb(z, C["sigma"] * w), C["latency"][0], self.max_latency)
        u = self.law(late, zr, ur, C["theta"])
        u_act = ca.fmin(ca.fmax(u, C["u_min"]), C["u_max"])
        sat = ca.norm_inf(u_act - u) > 1e-12 * (1 + ca.norm_inf(u))
        z_next = pl.rk4(z, u_act, C["p"], C["Ts"][0] / self.substeps, self.substeps)
        err = ca.norm_2(pl.error(z, zr))
        stats = ca.vertcat(ca.fmax(X["err"], ca.if_else(err == err, err, ca.inf)), X["sat"] + sat)
        return ca.Function("feedback_step", [x, ref, w, cfg], [ca.vertcat(z_next, buf, stats), ca.vertcat(z, u_act, sat)],
                           ["x", "ref", "noise", "cfg"], ["x_next", "y"])

    # ------------------------------------------------------------------ inputs
    def run_constants(self, run: FeedbackRun, Ts: float) -> np.ndarray:
        """Packed per-run constants (the compiled step's ``cfg``)."""
        n_e, n_u = self.plant.n_e, self.plant.n_u
        if run.latency_steps > self.max_latency:
            raise ValueError(f"FeedbackRun.latency_steps = {run.latency_steps} exceeds max_latency_steps = "
                             f"{self.max_latency}")
        theta = np.asarray(run.theta, dtype=float)
        theta = theta.ravel(order="F") if theta.ndim == 2 else theta.ravel()
        theta = as_vector("FeedbackRun.theta", theta, self.n_theta)
        sigma = as_gain("FeedbackRun.sigma", run.sigma, n_e)
        if np.any(sigma < 0):
            raise ValueError(f"FeedbackRun.sigma must be >= 0, got {sigma}")
        lo = as_bound("FeedbackRun.u_min", run.u_min, n_u, -np.inf)
        hi = as_bound("FeedbackRun.u_max", run.u_max, n_u, np.inf)
        if np.any(lo > hi):
            raise ValueError(f"FeedbackRun: u_min > u_max at {np.flatnonzero(lo > hi).tolist()}")
        return np.concatenate([self.model.param_vector(run.plant), theta, sigma, [Ts, run.latency_steps], lo, hi])

    def initial_state(self, z0: ArrayLike) -> np.ndarray:
        """Loop state at ``t = 0``: the delay line as if the plant had rested at ``z0`` before."""
        z0 = as_vector("initial_state: z0", z0, self.plant.n_z)
        return np.concatenate([z0, np.tile(z0, self.max_latency), [0.0, 0.0]])

    def _reference(self, reference, K: int | None) -> np.ndarray:
        """The reference as (K, n_z + n_u): a constant row repeated, or per period."""
        ref = np.asarray(reference, dtype=float)
        width = self.plant.n_z + self.plant.n_u
        if ref.ndim == 1:
            if K is None:
                raise ValueError("simulate: a constant reference needs steps=K")
            ref = np.tile(as_vector("simulate: reference", ref, width), (int(K), 1))
        return as_samples("simulate: reference", ref, width)

    # ------------------------------------------------------------------ simulate
    def simulate(self, z0: ArrayLike, reference: ArrayLike, runs: Sequence[FeedbackRun], *, Ts: float,
                 steps: int | None = None, trace: bool = False) -> FeedbackResults:
        """Every run over the reference's horizon in one compiled call.

        Parameters
        ----------
        z0 : (n_z,) or (R, n_z) array_like
            Initial plant state (shared or per run).
        reference : (n_z + n_u,) or (K, n_z + n_u) array_like
            ``[z_ref; u_ref]``, constant (with ``steps``) or per period.
        runs : sequence of FeedbackRun
        Ts : float
            Controller period [s].
        steps : int, optional
            Horizon ``K`` for a constant reference.
        trace : bool
            Also return the per-period histories.

        Returns
        -------
        FeedbackResults
        """
        runs = list(runs)
        if not runs:
            raise ValueError("simulate: need at least one run")
        Ts = check_period(Ts)
        ref = self._reference(reference, steps)
        K, n, n_z = ref.shape[0], len(runs), self.plant.n_z
        Z0 = np.asarray(z0, dtype=float)
        Z0 = np.tile(Z0, (n, 1)) if Z0.ndim == 1 else Z0
        if Z0.shape != (n, n_z):
            raise ValueError(f"simulate: z0 must be ({n_z},) or ({n}, {n_z}), got {np.shape(z0)}")
        X0 = np.stack([self.initial_state(z) for z in Z0], axis=1)
        cfgs = np.stack([self.run_constants(r, Ts) for r in runs], axis=1)
        key = (K, n, trace)
        if key not in self._batches:
            self._batches[key] = batch_function(self.compiled_step(), K, n, trace=trace, threads=self.threads)
        t0 = time.perf_counter()
        out = self._batches[key](X0, ref.T, noise_draws([r.seed for r in runs], K, self.plant.n_e), cfgs)
        seconds = time.perf_counter() - t0
        final = np.asarray(out[0] if trace else out).T
        S = self._split(final.T, self._layout())
        res = FeedbackResults(final=S["z"].T.copy(), error_max=S["err"][0].copy(), saturated_fraction=S["sat"][0] / K,
                              seconds=seconds, compile_info=dict(self.compile_info))
        if trace:
            Y = np.asarray(out[1]).reshape(n_z + self.plant.n_u + 1, n, K).transpose(1, 2, 0)
            Z = np.concatenate([Y[:, :, :n_z], res.final[:, None, :]], axis=1)
            res.trace = {"t": Ts * np.arange(K + 1), "z": Z, "u": Y[:, :, n_z:n_z + self.plant.n_u],
                         "saturated": Y[:, :, -1] > 0.5}
        return res

    def simulate_python(self, z0: ArrayLike, reference: ArrayLike, run: FeedbackRun, *, Ts: float,
                        steps: int | None = None,
                        controller: Callable[[int, np.ndarray], ArrayLike] | None = None) -> ClosedLoopRun:
        """The same loop with the controller called from Python once per period.

        The noise, delay line, limits and plant step are those of :meth:`simulate` (the plant
        step is the compiled RK4 period). With ``controller=None`` the law runs (the oracle
        of the compiled loop's assembly); otherwise ``controller(k, z_measured) -> u`` is called,
        e.g. ``lambda k, z: mpc.step(z, x_ref, u_ref)`` for :class:`runtime.mpc.LTVMPC`.

        Returns
        -------
        ClosedLoopRun
            ``x`` the plant state (K + 1, n_z), ``u`` the input that acted (K, n_u),
            ``step_time`` the controller's wall time per period; ``extra``: ``saturated`` (K,).
        """
        Ts = check_period(Ts)
        ref = self._reference(reference, steps)
        K, n_z, n_u = ref.shape[0], self.plant.n_z, self.plant.n_u
        C = self._split(self.run_constants(run, Ts), self._cfg_layout())
        step = self._plant_step(Ts)
        z = as_vector("simulate_python: z0", z0, n_z)
        line = [z.copy() for _ in range(self.max_latency)]
        W = noise_draws([run.seed], K, self.plant.n_e).T
        L = run.latency_steps
        Z, U, sat, times = [z], np.zeros((K, n_u)), np.zeros(K, bool), np.zeros(K)
        for k in range(K):
            sample = self.plant.perturb(z, C["sigma"] * W[k])
            late = sample if L == 0 else line[self.max_latency - L]
            if self.max_latency:
                line = line[1:] + [sample]
            t0 = time.perf_counter()
            if controller is None:
                u = np.asarray(self.law(late, ref[k, :n_z], ref[k, n_z:], C["theta"]), dtype=float).ravel()
            else:
                u = np.asarray(controller(k, late), dtype=float).ravel()
            times[k] = time.perf_counter() - t0
            u_act = np.minimum(np.maximum(u, C["u_min"]), C["u_max"])
            sat[k] = np.max(np.abs(u_act - u)) > 1e-12 * (1 + np.max(np.abs(u)))
            U[k] = u_act
            z = np.asarray(step(z, u_act, C["p"]), dtype=float).ravel()
            Z.append(z)
        return ClosedLoopRun(Ts * np.arange(K + 1), np.array(Z), U, step_time=times,
                             status=["law" if controller is None else "controller"] * K,
                             fallback=np.zeros(K, bool), extra={"saturated": sat})

    def _plant_step(self, Ts: float) -> ca.Function:
        """``(z, u, p) -> z_next`` over one period, compiled like the loop (cached per period)."""
        key = ("plant", Ts)
        if key not in self._batches:
            pl = self.plant
            z, u, p = ca.SX.sym("z", pl.n_z), ca.SX.sym("u", pl.n_u), ca.SX.sym("p", pl.n_p)
            f = ca.Function("plant_period", [z, u, p], [pl.rk4(z, u, p, Ts / self.substeps, self.substeps)])
            self._batches[key] = compile_c(f, self.cache)[0] if self.backend == "c" else f
        return self._batches[key]
