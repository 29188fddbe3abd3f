"""Compiled closed-loop simulation of a generated constrained model, many runs in one call.

The plant state is ``z = [q; nu]``, with ``nu`` the model's independent speeds (manifest
``independent_speeds``); the dependent speeds are recovered from ``A(q) qd = 0`` at every
evaluation, so the constraints hold by construction along any integration (``|A(q) qd|`` is
still measured and reported). One controller period is one CasADi SX function:

1. the true tracking errors at ``t_k`` are recorded (running maxima kept in the loop state);
2. the external measurement ``[q1, q1d]`` (tracked coordinates and their rates) gets additive
   Gaussian noise and enters a delay line together with the reference of that instant and the
   onboard readings (the other coordinates ``q2`` and their rates, e.g. the encoders);
3. the computed-torque law of the generated model (``pid_control`` or ``pd_control``) runs on
   the controller's parameters (which may differ from the plant's) with the measurement
   ``latency_steps`` periods old;
4. the drive turns the command into the forces that act: ``limit_forces`` at the true speeds,
   or (voltage drives) the motor voltages the controller computes, applied at the true speeds;
5. the plant is integrated over the period with ``substeps`` RK4 steps, input held.

That step is iterated with ``mapaccum`` over the horizon and mapped over Monte Carlo runs; with
``backend='c'`` it is generated as C, compiled with ``gcc -O2`` once into a cache folder keyed by
the hash of its source (:func:`runtime.casadi_tools.compile_c`) and called through ``casadi.external``: no
Python runs per time step. Everything that varies between runs (plant and controller
parameters, gains, noise level, period, latency, latency model, drive) is an input of that one
compiled function, so a whole study compiles once.

Latency models (how the controller uses a late measurement):

===================== =====================================================================
``stamped``           against the reference at the measurement's own time stamp (default);
``current_reference`` against the current reference (a lead error of about velocity x delay);
``all_late``          as ``stamped``, with the onboard readings delayed too (the input
                      allocation then uses stale caster configurations).
===================== =====================================================================

A run is *diverged* when a true tracking-error group leaves the workspace bound (or the state
turns non-finite) or when the limiter acts for ``saturation_time`` seconds in a row.

Generic: the model needs ``forward_dynamics``, ``constraint_matrix`` (when it has constraints),
the partition law with the tracked coordinates ``q1`` first in ``q``, and optionally
``limit_forces`` and ``motor_voltage`` (affine in the input). ``q2`` may hold dependent
coordinates (whose rates follow from the constraints, as a wheeled base's casters) and free
ones (an unactuated link of a chain).
:meth:`ClosedLoop.simulate_python` is the same loop step by step in Python (the benchmark's
comparison and the tests' oracle for the assembly).

:class:`ClosedLoopRun` is the result type of every closed-loop runner that records one run's
trajectory (MPC, LQR and PD loops, the EKF-fed loop of a study).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from runtime.casadi_tools import compile_c, mapaccum_nested, threaded_map
from runtime.control_laws import computed_torque
from runtime.model import GeneratedModel, ParamsLike
from runtime.plant import ConstrainedPlant
from runtime.validation import as_gain, as_samples, as_vector, finite, positive
from runtime.validation import period as check_period

if TYPE_CHECKING:  # runtime.parallel is imported where chunks run
    from runtime.parallel import Chunk, Parallel

__all__ = ["ClosedLoopRun", "Run", "Results", "CompiledStep", "ClosedLoop", "LATENCY_MODELS", "DRIVES", "batch_function",
           "summarize", "loop_chunk", "LoopChunks", "run_noise",
           "noise_draws", "delay_line"]

LATENCY_MODELS = ("stamped", "current_reference", "all_late")
DRIVES = ("force", "voltage", "voltage_open")
Backend = Literal["c", "sx"]


# =========================================================================== the result of a run
@dataclass
class ClosedLoopRun:
    """One closed-loop run, whatever ran it (MPC, LQR, PD, an EKF-fed law, ...).

    Attributes
    ----------
    t : (K + 1,) ndarray
        Sample times of ``x``.
    x : (K + 1, nx) ndarray
        State at ``t`` (the runner's state: the controller's model state, or the plant's).
    u : (K, nu) ndarray
        Input applied over ``[t_k, t_{k+1})``.
    step_time : (K,) ndarray
        Controller wall time per step, seconds (empty when the runner does not time it).
    status : list of str
        Controller status per step (solver status names; the law's name for fixed laws).
    fallback : (K,) ndarray of bool
        Steps whose input came from a fallback rather than the controller's solution.
    metrics : dict
        Scalar results of the run, named by the runner.
    extra : dict
        Further per-step data of the runner (arrays named in its docstring).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    step_time: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status: list = field(default_factory=list)
    fallback: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    metrics: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)


# =========================================================================== the closed loop
@dataclass(frozen=True)
class Run:
    """One Monte Carlo run: gains, parameters, noise, latency and drive model.

    Parameters
    ----------
    Kp, Kd, Ki : float or (k,) array_like
        Diagonal gains on ``e``, ``ed`` and the error sum (``Ki`` needs ``law='pid'``).
    plant, controller : parameters
        None (defaults), a dict of overrides by name, or a full vector.
    sigma : float or (2k,) array_like
        Standard deviations of the noise on the external measurement ``[q1, q1d]``.
    seed : int or tuple of int
        Seed of this run's noise (``numpy.random.default_rng(seed)``): a run's noise does not
        depend on the chunk it is simulated in.
    latency_steps : int
        Delay of the external measurement, in controller periods.
    latency_model : {'stamped', 'current_reference', 'all_late'}
        See the module docstring.
    drive : {'force', 'voltage', 'voltage_open'}
        ``force``: the commanded forces act, limited at the true speeds (``limit_forces``);
        ``voltage``: the controller sends the voltages of its command at the speeds it
        measured, the motors turn them into force at the true speeds; ``voltage_open``: the
        same without back-EMF compensation (voltages computed at zero speed), so the
        back-EMF acts as a viscous drag.
    """

    Kp: float | Sequence[float] | np.ndarray
    Kd: float | Sequence[float] | np.ndarray
    Ki: float | Sequence[float] | np.ndarray = 0.0
    plant: ParamsLike = None
    controller: ParamsLike = None
    sigma: float | Sequence[float] | np.ndarray = 0.0
    seed: int | tuple[int, ...] = 0
    latency_steps: int = 0
    latency_model: str = "stamped"
    drive: str = "force"

    def __post_init__(self) -> None:
        if int(self.latency_steps) != self.latency_steps or self.latency_steps < 0:
            raise ValueError(f"Run.latency_steps must be an integer >= 0, got {self.latency_steps!r}")
        if self.latency_model not in LATENCY_MODELS:
            raise ValueError(f"Run.latency_model must be one of {LATENCY_MODELS}, got {self.latency_model!r}")
        if self.drive not in DRIVES:
            raise ValueError(f"Run.drive must be one of {DRIVES}, got {self.drive!r}")


@dataclass
class Results:
    """Per-run outcomes of :meth:`ClosedLoop.simulate` (first axis: runs, in input order).

    Attributes
    ----------
    error_max, rate_error_max : (R, groups) arrays
        Largest true error norm per group, of ``q1 - q1_ref`` and of ``q1d - q1d_ref``, over
        the instants ``t_k``.
    constraint_max : (R,) array
        Largest ``|A(q) qd|`` met.
    saturation_max : (R,) array
        Longest stretch on the limiter [s]; ``saturated_fraction``: share of periods on it.
    left_workspace, diverged : (R,) bool arrays
        ``diverged = left_workspace or saturation_max >= saturation_time``.
    final : (R, n_x) array or None
        Final loop state (plant state ``[q; nu]`` first); None from :meth:`ClosedLoop.simulate_chunks`.
    trace : dict or None
        With ``trace=True``: ``t`` (K,), ``e``, ``ed`` (R, K, k), ``u`` (R, K, n_u),
        ``saturated`` and ``residual`` (R, K), ``q`` (R, K, n_q).
    seconds : float
        Wall time of the simulation calls (compilation excluded: ``compile_info``).
    """

    error_max: np.ndarray
    rate_error_max: np.ndarray
    constraint_max: np.ndarray
    saturation_max: np.ndarray
    saturated_fraction: np.ndarray
    left_workspace: np.ndarray
    diverged: np.ndarray
    final: np.ndarray | None
    trace: dict | None = None
    seconds: float = 0.0
    compile_info: dict = field(default_factory=dict)


class CompiledStep:
    """What every compiled closed loop shares: the period as an SX function, built once, and its
    compiled form; the packed layouts of loop state and run constants.

    Subclasses set ``backend`` ('c' or 'sx'), ``cache``, ``_step = _compiled = None``,
    ``compile_info = {}`` and implement ``_build_step``: ``(x, ref, noise, cfg) -> (x_next, y)``.
    """

    backend: str
    cache: Path | str | None
    compile_info: dict
    _step: ca.Function | None
    _compiled: ca.Function | None

    def _build_step(self) -> ca.Function:
        raise NotImplementedError

    def step_function(self) -> ca.Function:
        """``(x, ref, noise, cfg) -> (x_next, y)``: one closed-loop period (SX)."""
        if self._step is None:
            self._step = self._build_step()
        return self._step

    def compiled_step(self) -> ca.Function:
        """The step as called in the hot loop: compiled C (cached) or the SX function."""
        if self._compiled is None:
            step = self.step_function()
            if self.backend == "c":
                self._compiled, self.compile_info = compile_c(step, self.cache)
            else:
                self._compiled, self.compile_info = step, {"seconds": 0.0, "cached": True, "path": None}
            self.compile_info["instructions"] = step.n_instructions()
        return self._compiled

    @staticmethod
    def _split(v, layout: Mapping[str, int]) -> dict:
        """``v`` cut into the named consecutive parts of ``layout``."""
        out, i = {}, 0
        for name, n in layout.items():
            out[name] = v[i:i + n]
            i += n
        return out


class ClosedLoop(CompiledStep):
    """One compiled closed-loop period of a generated model, run over horizons and Monte Carlo runs.

    Parameters
    ----------
    model : GeneratedModel
        With ``forward_dynamics``, ``constraint_matrix``, the partition law, and optionally
        ``limit_forces`` and ``motor_voltage`` (limiter and voltage drives).
    substeps : int
        RK4 substeps per controller period.
    max_latency_steps : int
        Length of the delay line (a run's ``latency_steps`` may be anything up to it).
    law : {'pid', 'pd'}
        ``pid_control`` (``Ki = 0`` gives exactly the PD law) or ``pd_control``. The
        integral is the running *sum* of sampled errors, ``ei_k = sum_{j<=k} e_j``, so ``Ki``
        is a per-sample gain as in HOMER's eq. 6.11 (continuous equivalent ``Ki / Ts``).
    limiter : bool
        Pass commands through ``limit_forces`` when the model has it.
    error_groups : sequence of sequences of int, optional
        Tracked-coordinate indices whose error norm is recorded together (e.g.
        ``((0, 1), (2,))``: position, orientation). Default: one group per coordinate.
    backend : {'c', 'sx'}
        Compiled C through ``casadi.external`` (default) or the SX virtual machine.
    cache : path, optional
        Folder of compiled functions (:func:`cache_folder`).
    threads : int
        Threads of the map over runs (two threads on two cores gain about 1.3x).
    disturbance : casadi.Function, optional
        ``(q, qd, p) -> u_d``: input-space forces the model leaves out (friction, a floor
        slope), added to the input that acts, evaluated at the true state and plant parameters.
    encoder_quantum : float
        Quantum of the onboard readings of the dependent coordinates (0: exact); their rates
        are count differences over one period, so they come in steps of ``quantum / Ts``.

    Notes
    -----
    Everything that varies between runs (parameters, gains, noise level, period, latency,
    latency model, drive, workspace bound) is an input of the compiled step, so one
    compilation serves every study. Loop state: ``x = [z; ei; delay line; statistics]``. The
    delay line carries, per period, the noisy external measurement ``[q1, q1d]``, the
    reference ``[q1r, q1dr]`` of that instant (the stamped reference) and the onboard
    ``[q2, q2d]``.
    """

    def __init__(self, model: GeneratedModel, *, substeps: int = 4, max_latency_steps: int = 12,
                 law: Literal["pid", "pd"] = "pid", limiter: bool = True,
                 error_groups: Sequence[Sequence[int]] | None = None, backend: Backend = "c",
                 cache: Path | str | None = None, threads: int = 2,
                 disturbance: ca.Function | None = None, encoder_quantum: float = 0.0) -> None:
        if backend not in ("c", "sx"):
            raise ValueError(f"backend must be 'c' or 'sx', got {backend!r}")
        if law not in ("pd", "pid"):
            raise ValueError(f"law must be 'pd' or 'pid', got {law!r}")
        check_period(1.0, substeps)
        if int(max_latency_steps) != max_latency_steps or max_latency_steps < 0:
            raise ValueError(f"max_latency_steps must be an integer >= 0, got {max_latency_steps!r}")
        self.model, self.backend, self.cache, self.law = model, backend, cache, law
        self.substeps, self.max_latency = int(substeps), int(max_latency_steps)
        self.threads = max(1, int(threads))
        self.plant = ConstrainedPlant(model)
        need = ("pid_control" if law == "pid" else "pd_control", "reduced_mass")
        missing = [f for f in need if f not in model.functions]
        if missing:
            raise ValueError(f"{model.name}: the closed loop needs the generated functions {missing} "
                             f"(a model with a partition)")
        self.k = model.reduced_mass.out_shapes[0][0]
        coords = list(model.manifest["coordinates"])
        q1 = model.manifest.get("partition", {}).get("q1", coords[:self.k])
        if list(q1) != coords[:self.k]:
            raise ValueError(f"{model.name}: the closed loop needs the tracked coordinates first in q; the "
                             f"partition tracks {list(q1)} of {coords}: reorder the model's coordinates")
        self.groups = self._groups(error_groups)
        self._law = model.function(need[0]).sx
        has = set(model.functions)
        self._limit = model.function("limit_forces").sx if limiter and "limit_forces" in has else None
        self._volt = model.function("motor_voltage").sx if "motor_voltage" in has else None
        self._disturbance = self._check_disturbance(disturbance)
        self.encoder_quantum = finite("encoder_quantum", encoder_quantum)
        if self.encoder_quantum < 0.0:
            raise ValueError(f"encoder_quantum must be >= 0, got {encoder_quantum!r}")
        self._step: ca.Function | None = None
        self._compiled: ca.Function | None = None
        self.compile_info: dict = {}
        self._batches: dict[tuple, ca.Function] = {}

    def _check_disturbance(self, f: ca.Function | None) -> ca.Function | None:
        if f is None:
            return None
        n_q, n_u, n_p = self.plant.n_q, self.plant.n_u, len(self.model.param_names)
        shapes = [f.size_in(i) for i in range(f.n_in())] if f.n_in() == 3 else None
        if shapes != [(n_q, 1), (n_q, 1), (n_p, 1)] or f.n_out() != 1 or f.size_out(0) != (n_u, 1):
            raise ValueError(f"disturbance must map (q ({n_q},), qd ({n_q},), p ({n_p},)) to u_d ({n_u},); "
                             f"got inputs {[f.size_in(i) for i in range(f.n_in())]}, outputs "
                             f"{[f.size_out(i) for i in range(f.n_out())]}")
        return f

    def _encoders(self, q, qd, Ts):
        """Onboard readings of the dependent coordinates and rates (quantized when asked)."""
        k, d = self.k, self.encoder_quantum
        if not d:
            return ca.vertcat(q[k:], qd[k:])
        return ca.vertcat(ca.floor(q[k:] / d + 0.5) * d, ca.floor(qd[k:] * Ts / d + 0.5) * d / Ts)

    def _groups(self, error_groups) -> tuple[tuple[int, ...], ...]:
        if error_groups is None:
            return tuple((i,) for i in range(self.k))
        groups = tuple(tuple(int(i) for i in g) for g in error_groups)
        if not groups or any(not g or min(g) < 0 or max(g) >= self.k for g in groups):
            raise ValueError(f"error_groups must be non-empty groups of indices below {self.k}, got {error_groups!r}")
        return groups

    # ------------------------------------------------------------------ layout
    @property
    def n_dependent(self) -> int:
        return self.plant.n_q - self.k

    @property
    def n_sample(self) -> int:
        """Values per period in the delay line: measurement, reference, onboard."""
        return 4 * self.k + 2 * self.n_dependent

    def _layout(self) -> dict[str, int]:
        g = len(self.groups)
        return {"z": self.plant.n_z, "ei": self.k, "buf": self.max_latency * self.n_sample,
                "err": g, "rate": g, "res": 1, "streak": 1, "streak_max": 1, "sat": 1, "bad": 1}

    def _cfg_layout(self) -> dict[str, int]:
        k, n_p = self.k, self.plant.n_p
        return {"p_plant": n_p, "p_ctrl": n_p, "Kp": k, "Ki": k, "Kd": k, "sigma": 2 * k,
                "Ts": 1, "latency": 1, "current_ref": 1, "all_late": 1, "drive": 1, "workspace": 1}

    @property
    def n_x(self) -> int:
        """Size of the loop state."""
        return sum(self._layout().values())

    @property
    def n_y(self) -> int:
        """Size of the per-period trace."""
        return 2 * self.k + self.plant.n_u + 2 + self.plant.n_q

    # ------------------------------------------------------------------ the step
    def _build_step(self) -> ca.Function:
        k, pl = self.k, self.plant
        x, ref = ca.SX.sym("x", self.n_x), ca.SX.sym("ref", 3 * k)
        w, cfg = ca.SX.sym("noise", 2 * k), ca.SX.sym("cfg", sum(self._cfg_layout().values()))
        X, C = self._split(x, self._layout()), self._split(cfg, self._cfg_layout())
        z, pp, pc = X["z"], C["p_plant"], C["p_ctrl"]
        q, nu = z[:pl.n_q], z[pl.n_q:]
        qd = pl.speeds(q, nu, pp)
        onboard = self._encoders(q, qd, C["Ts"][0])  # dependent coordinates and rates, current
        meas = ca.vertcat(q[:k] + C["sigma"][:k] * w[:k], qd[:k] + C["sigma"][k:] * w[k:])
        sample = ca.vertcat(meas, ref[:2 * k], onboard)
        late, buf_next = self._delay(X["buf"], sample, C["latency"])
        cur = C["current_ref"][0]
        ob = ca.if_else(C["all_late"][0], late[4 * k:], onboard)
        e = late[:k] - ca.if_else(cur, ref[:k], late[2 * k:3 * k])
        ed = late[k:2 * k] - ca.if_else(cur, ref[k:2 * k], late[3 * k:4 * k])
        n2 = self.n_dependent
        qc, qdc = ca.vertcat(late[:k], ob[:n2]), ca.vertcat(late[k:2 * k], ob[n2:])
        if self.law == "pid":
            ei = X["ei"] + e
            u = self._law(qc, qdc, ref[2 * k:], e, ei, ed, C["Kp"], C["Ki"], C["Kd"], pc)
        else:
            ei = X["ei"]
            u = self._law(qc, qdc, ref[2 * k:], e, ed, C["Kp"], C["Kd"], pc)
        u_act, sat = self._drive(q, qd, qc, qdc, u, pp, pc, C["drive"][0])
        if self._disturbance is not None:
            u_act = u_act + self._disturbance(q, qd, pp)
        h = C["Ts"][0] / self.substeps
        z_next = pl.rk4(z, u_act, pp, h, self.substeps)
        stats = self._statistics(X, q[:k] - ref[:k], qd[:k] - ref[k:2 * k], pl.residual(z, pp), sat,
                                 C["workspace"][0])
        y = ca.vertcat(q[:k] - ref[:k], qd[:k] - ref[k:2 * k], u_act, sat, pl.residual(z, pp), q)
        return ca.Function("closed_loop_step", [x, ref, w, cfg], [ca.vertcat(z_next, ei, buf_next, stats), y],
                           ["x", "ref", "noise", "cfg"], ["x_next", "y"])

    def _delay(self, buf, sample, latency):
        """The sample ``latency`` periods old (0: this one); the line shifts by one period."""
        return delay_line(buf, sample, latency[0], self.max_latency)

    def _drive(self, q, qd, qc, qdc, u, pp, pc, drive):
        """Input that acts and the limiter flag, for the drive code (0 force, 1 voltage, 2 open)."""
        lim = self._limit
        u_f = lim(q, qd, u, pp) if lim is not None else u
        sat_f = ca.norm_inf(u_f - u) > 1e-9 * (1 + ca.norm_inf(u))
        if self._volt is None:
            return u_f, sat_f
        qd_used = ca.if_else(drive == 2, ca.SX.zeros(qdc.shape), qdc)
        u_c = lim(qc, qd_used, u, pc) if lim is not None else u
        V = self._volt(qc, qd_used, u_c, pc)
        us = ca.SX.sym("u_lin", u.shape[0])
        G = ca.jacobian(self._volt(q, qd, us, pp), us)  # the motor model is affine in u
        G = ca.substitute(G, us, ca.SX.zeros(us.shape))
        u_v = ca.solve(G, V - self._volt(q, qd, ca.SX.zeros(us.shape), pp))
        sat_v = ca.norm_inf(u_c - u) > 1e-9 * (1 + ca.norm_inf(u))
        return ca.if_else(drive == 0, u_f, u_v), ca.if_else(drive == 0, sat_f, sat_v)

    def _statistics(self, X: dict, et, edt, res, sat, workspace):
        """Running maxima, limiter streaks and the workspace flag (NaN-safe: NaN leaves it)."""
        en = ca.vertcat(*[ca.norm_2(et[list(g)]) for g in self.groups])
        rn = ca.vertcat(*[ca.norm_2(edt[list(g)]) for g in self.groups])
        inside = ca.SX(1)
        for i in range(en.numel()):
            inside = ca.logic_and(inside, en[i] <= workspace)
        streak = ca.if_else(sat, X["streak"] + 1, 0)
        return ca.vertcat(ca.fmax(X["err"], en), ca.fmax(X["rate"], rn), ca.fmax(X["res"], res),
                          streak, ca.fmax(X["streak_max"], streak), X["sat"] + sat,
                          ca.fmax(X["bad"], ca.logic_not(inside)))

    def _batch(self, K: int, n: int, trace: bool, shared: bool = True) -> ca.Function:
        """:func:`batch_function` of the compiled step (cached)."""
        key = (K, n, trace, shared)
        if key not in self._batches:
            self._batches[key] = batch_function(self.compiled_step(), K, n, trace=trace,
                                                shared_reference=shared, threads=self.threads)
        return self._batches[key]

    # ------------------------------------------------------------------ inputs
    def initial_state(self, q0: ArrayLike, reference_row: ArrayLike, Ts: float, nu0: ArrayLike | None = None,
                      p: ParamsLike = None) -> np.ndarray:
        """Loop state at ``t = 0`` with a delay line as if the plant had rested at ``q0`` before.

        Parameters
        ----------
        q0 : (n_q,) array_like
        reference_row : (3k,) array_like
            The reference ``[q1r, q1dr, q1ddr]`` at ``t = 0``; before it the reference is
            extrapolated at its velocity (exact for a reference that starts at rest).
        Ts : float
        nu0 : (n_nu,) array_like, optional
        p : plant parameters (to compute the initial dependent speeds)
        """
        pl, k = self.plant, self.k
        q0 = as_vector("initial_state: q0", q0, pl.n_q, column=True)
        r0 = as_vector("initial_state: reference_row", reference_row, 3 * k, column=True)
        nu0 = np.zeros(pl.n_nu) if nu0 is None else as_vector("initial_state: nu0", nu0, pl.n_nu, column=True)
        qd0 = np.asarray(pl.speeds_function()(q0, nu0, self.model.param_vector(p))).ravel()
        taps = []
        for j in range(self.max_latency, 0, -1):  # oldest first
            taps.append(np.r_[q0[:k], qd0[:k], r0[:k] - j * Ts * r0[k:2 * k], r0[k:2 * k], q0[k:], qd0[k:]])
        L = self._layout()
        stats = [np.zeros(L[n]) for n in ("err", "rate", "res", "streak", "streak_max", "sat", "bad")]
        return np.concatenate([q0, nu0, np.zeros(k), *taps, *stats])

    def run_constants(self, run: Run, Ts: float, workspace: float) -> np.ndarray:
        """Packed per-run constants (layout of the compiled step's ``cfg``)."""
        k = self.k
        if run.latency_steps > self.max_latency:
            raise ValueError(f"Run.latency_steps = {run.latency_steps} exceeds max_latency_steps = {self.max_latency}")
        if run.drive != "force" and self._volt is None:
            raise ValueError(f"Run.drive = {run.drive!r} needs the generated function motor_voltage")
        if self.law == "pd" and np.any(np.asarray(run.Ki) != 0):
            raise ValueError("Run.Ki is not zero but the loop was built with law='pd'")
        gains = [as_gain(f"Run.{g}", getattr(run, g), k) for g in ("Kp", "Ki", "Kd")]
        sigma = as_gain("Run.sigma", run.sigma, 2 * k)
        if np.any(sigma < 0):
            raise ValueError(f"Run.sigma must be >= 0, got {sigma}")
        flags = [Ts, run.latency_steps, run.latency_model == "current_reference",
                 run.latency_model == "all_late", DRIVES.index(run.drive), workspace]
        return np.concatenate([self.model.param_vector(run.plant), self.model.param_vector(run.controller),
                               *gains, sigma, np.asarray(flags, dtype=float)])

    # ------------------------------------------------------------------ simulate
    def simulate(self, q0: ArrayLike, reference: ArrayLike, runs: Sequence[Run], *, Ts: float,
                 nu0: ArrayLike | None = None,
                 workspace: float = 0.5, saturation_time: float = 1.0, trace: bool = False,
                 chunk: int = 250) -> Results:
        """Simulate every run over the reference's horizon, ``K`` controller periods.

        Parameters
        ----------
        q0 : (n_q,) or (R, n_q) array_like
            Initial coordinates (shared, or per run); the plant starts at the speeds ``nu0``.
        reference : (K, 3k) or (R, K, 3k) array_like
            ``[q1r, q1dr, q1ddr]`` at ``t_k = k T``, ``k = 0..K-1``: one for every run, or one
            per run (same horizon).
        runs : sequence of Run
        Ts : float
            Controller sample period [s].
        nu0 : (n_nu,) or (R, n_nu) array_like, optional
            Initial independent speeds (default zero).
        workspace : float
            Bound on every true error-group norm; beyond it (or non-finite) a run left the workspace.
        saturation_time : float
            A run on the limiter this long in a row [s] sits on the limit (diverged).
        trace : bool
            Also return the per-period histories (``R K n_y`` doubles).
        chunk : int
            Runs per compiled call (bounds the memory of the noise arrays).

        Returns
        -------
        Results

        See Also
        --------
        simulate_chunks : the same runs, made one chunk at a time, on a Dask cluster or in process.
        """
        runs = list(runs)
        check_period(Ts)
        for name, v in (("workspace", workspace), ("saturation_time", saturation_time)):
            positive(f"simulate: {name}", v)
        if not runs or int(chunk) < 1:
            raise ValueError(f"simulate: need at least one run and chunk >= 1 (got {len(runs)} runs, chunk {chunk})")
        refs = self._reference_stack(reference, len(runs))
        K, shared = refs.shape[1], refs.shape[0] == 1
        Q0 = self._per_run(q0, self.plant.n_q, len(runs), "q0")
        NU0 = self._per_run(nu0, self.plant.n_nu, len(runs), "nu0")
        X0 = np.stack([self.initial_state(Q0[i], refs[0 if shared else i, 0], Ts, NU0[i], r.plant)
                       for i, r in enumerate(runs)], axis=1)
        cfgs = np.stack([self.run_constants(r, Ts, workspace) for r in runs], axis=1)
        self.compiled_step()
        blocks = [list(range(i, min(i + int(chunk), len(runs)))) for i in range(0, len(runs), int(chunk))]
        for b in blocks:  # build the mapped functions here, not in worker threads
            self._batch(K, len(b), trace, shared)
        t0 = time.perf_counter()
        outs = [_run_block(self, X0[:, b], refs[0].T if shared else np.hstack([refs[i].T for i in b]), K,
                           [runs[i].seed for i in b], cfgs[:, b], trace, shared) for b in blocks]
        seconds = time.perf_counter() - t0
        final = np.vstack([o[0] for o in outs])
        Y = np.concatenate([o[1] for o in outs]) if trace else None
        return self._results(final, Y, K, Ts, saturation_time, seconds)

    def simulate_chunks(self, q0: ArrayLike, reference: ArrayLike, run_at: Callable[[int], Run], n_runs: int, *,
                        Ts: float, parallel: Parallel | None = None, name: str = "runs", chunk_size: int = 250,
                        nu0: ArrayLike | None = None,
                        workspace: float = 0.5, saturation_time: float = 1.0,
                        signature: Mapping | None = None) -> Results:
        """``n_runs`` runs ``run_at(0) .. run_at(n_runs - 1)`` in chunks: in process or on Dask.

        The runs of a chunk are made just before it is sent and only the per-run outcomes come
        back (no final states, no traces), so memory stays flat in the number of runs. What
        travels to a worker: the closed-loop period as a serialized CasADi function (compiled
        there once into its own cache with ``backend='c'``), the reference, and per chunk
        the initial states, packed run constants and seeds. The outcomes equal
        :meth:`simulate`'s for the same runs, whatever the executor.

        Parameters
        ----------
        q0 : (n_q,) array_like
            Initial coordinates (shared by every run).
        reference : (K, 3k) array_like
            Shared reference (see :meth:`simulate`).
        run_at : callable
            ``run_at(index) -> Run``; its seed makes the run's noise.
        n_runs : int
        Ts, nu0, workspace, saturation_time
            As in :meth:`simulate`.
        parallel : runtime.parallel.Parallel, optional
            Executor, chunk folder and resume (default: in process, nothing kept).
        name : str
            Folder of this study's chunks under ``parallel.folder``.
        chunk_size : int
            Runs per chunk (part of the result's identity, not of its values).
        signature : mapping, optional
            What else the runs depend on (for ``--resume``: a different study is never mixed in).

        Returns
        -------
        Results
            With ``final = None``; ``seconds``: wall time of all chunks.
        """
        from runtime.parallel import Parallel, PortableFunction

        check_period(Ts)
        for what, v in (("workspace", workspace), ("saturation_time", saturation_time)):
            positive(f"simulate_chunks: {what}", v)
        ref = self._reference_stack(reference, 1)[0]
        parallel = parallel or Parallel()
        self.compiled_step()  # compiled once here: workers on this machine find it in the cache
        cache = None if self.cache is None else str(self.cache)
        shared = LoopChunks(PortableFunction(self.step_function(), compile=self.backend == "c", cache=cache),
                            ref.T.copy(), ref.shape[0], float(Ts), float(saturation_time), self._layout(),
                            parallel.task_threads or self.threads)
        X0_of = self._initial_states(q0, ref[0], Ts, nu0)

        def prepare(chunk) -> tuple:
            runs = [run_at(i) for i in chunk.indices]
            cfgs = np.stack([self.run_constants(r, Ts, workspace) for r in runs], axis=1)
            return np.stack([X0_of(r.plant) for r in runs], axis=1), cfgs, [r.seed for r in runs]

        sig = {"model": self.model.name, "step": shared.step.key, "reference": _digest(ref), "Ts": Ts,
               "workspace": workspace, "saturation_time": saturation_time, **(signature or {})}
        res = parallel.run(name, loop_chunk, n_runs, chunk_size=chunk_size, shared=shared, prepare=prepare,
                           describe=lambda i: repr(run_at(i)), signature=sig, label=f"{name}: {n_runs} runs")
        rows = res.rows
        return Results(error_max=rows["error_max"], rate_error_max=rows["rate_error_max"],
                       constraint_max=rows["constraint_max"], saturation_max=rows["saturation_max"],
                       saturated_fraction=rows["saturated_fraction"], left_workspace=rows["left_workspace"],
                       diverged=rows["diverged"], final=None, seconds=res.seconds,
                       compile_info=dict(self.compile_info))

    def _initial_states(self, q0, reference_row, Ts: float, nu0) -> Callable[[ParamsLike], np.ndarray]:
        """``plant parameters -> initial loop state``, memoized (runs often share their plant)."""
        memo: dict = {}

        def at(p: ParamsLike) -> np.ndarray:
            key = _digest(self.model.param_vector(p))
            if key not in memo:
                if len(memo) > 64:
                    memo.clear()
                memo[key] = self.initial_state(q0, reference_row, Ts, nu0, p)
            return memo[key]

        return at

    @staticmethod
    def _per_run(v, n: int, n_runs: int, what: str) -> np.ndarray:
        """A shared (n,) vector or one row per run, as (n_runs, n); None gives zeros."""
        if v is None:
            return np.zeros((n_runs, n))
        a = np.asarray(v, dtype=float)
        if a.shape == (n,):
            return np.tile(a, (n_runs, 1))
        if a.shape != (n_runs, n):
            raise ValueError(f"simulate: {what} must be ({n},) or ({n_runs}, {n}), got {a.shape}")
        return a

    def _reference_stack(self, reference, n_runs: int) -> np.ndarray:
        """References as (1 or R, K, 3k), checked."""
        ref = np.asarray(reference, dtype=float)
        if ref.ndim == 2:
            return as_samples("simulate: reference", ref, 3 * self.k)[None]
        if ref.ndim != 3 or ref.shape[0] != n_runs or ref.shape[2] != 3 * self.k or ref.shape[1] < 1:
            raise ValueError(f"simulate: reference must be (K, {3 * self.k}) or ({n_runs}, K, {3 * self.k}), "
                             f"got {ref.shape}")
        if not np.all(np.isfinite(ref)):
            raise ValueError("simulate: reference contains NaN or Inf")
        return ref

    def _results(self, final: np.ndarray, Y: np.ndarray | None, K: int, Ts: float,
                 saturation_time: float, seconds: float) -> Results:
        res = Results(**summarize(final, self._layout(), K, Ts, saturation_time), final=final,
                      seconds=seconds, compile_info=dict(self.compile_info))
        if Y is not None:
            k, n_u = self.k, self.plant.n_u
            res.trace = {"t": Ts * np.arange(K), "e": Y[:, :, :k], "ed": Y[:, :, k:2 * k],
                         "u": Y[:, :, 2 * k:2 * k + n_u], "saturated": Y[:, :, 2 * k + n_u] > 0.5,
                         "residual": Y[:, :, 2 * k + n_u + 1], "q": Y[:, :, 2 * k + n_u + 2:]}
        return res


    # ------------------------------------------------------------------ reference implementation
    def simulate_python(self, q0: ArrayLike, reference: ArrayLike, run: Run, *, Ts: float,
                        nu0: ArrayLike | None = None) -> ClosedLoopRun:
        """The same loop written step by step in Python over the runtime's API (slow).

        Every period calls the generated functions one at a time through
        :class:`runtime.model.GeneratedFunction` (buffers, numpy arrays): the comparison for
        the compiled loop's speed, and an oracle for its assembly (delay line, drives, law).
        The noise is drawn as in :meth:`simulate`. The PD law goes through
        :func:`runtime.control_laws.computed_torque`, which refuses a singular configuration.

        Returns
        -------
        ClosedLoopRun
            ``t`` (K + 1,), ``x`` the plant state ``[q; nu]`` (K + 1, n_z), ``u`` the input that
            acted (K, n_u); ``extra``: ``e``, ``ed`` (K, k) true errors, ``saturated`` (K,),
            ``q``, ``qd`` (K, n_q) at the instants ``t_k``, ``k < K``.

        Raises
        ------
        runtime.control_laws.SingularConfigurationError
            With ``law='pd'``, where the inputs cannot produce every ``q1`` acceleration.
        """
        m, pl, k = self.model, self.plant, self.k
        R = as_samples("simulate_python: reference", reference, 3 * k)
        cfg = self._split(self.run_constants(run, Ts, 1.0), self._cfg_layout())
        pp, pc = cfg["p_plant"], cfg["p_ctrl"]
        x0 = self._split(self.initial_state(q0, R[0], Ts, nu0, pp), self._layout())
        z = x0["z"].copy()
        line = [x0["buf"][i * self.n_sample:(i + 1) * self.n_sample] for i in range(self.max_latency)]
        W = np.random.default_rng(run.seed).standard_normal((R.shape[0], 2 * k))
        ei, L, h = np.zeros(k), run.latency_steps, Ts / self.substeps
        log: dict[str, list] = {n: [] for n in ("e", "ed", "u", "saturated", "q", "qd")}
        zs = []
        for j, r in enumerate(R):
            zs.append(z)
            q, nu = z[:pl.n_q], z[pl.n_q:]
            qd = pl.speeds_numeric(q, nu, pp)
            onboard = np.asarray(self._encoders(q, qd, Ts), dtype=float).ravel()
            sample = np.r_[q[:k] + cfg["sigma"][:k] * W[j, :k], qd[:k] + cfg["sigma"][k:] * W[j, k:], r[:2 * k],
                           onboard]
            late = sample if L == 0 else line[self.max_latency - L]
            if self.max_latency:
                line = line[1:] + [sample]
            ob = late[4 * k:] if run.latency_model == "all_late" else onboard
            rr = r if run.latency_model == "current_reference" else late[2 * k:4 * k]
            e, ed = late[:k] - rr[:k], late[k:2 * k] - rr[k:2 * k]
            qc, qdc = np.r_[late[:k], ob[:self.n_dependent]], np.r_[late[k:2 * k], ob[self.n_dependent:]]
            if self.law == "pid":
                ei = ei + e
                u = m.pid_control(qc, qdc, r[2 * k:], e, ei, ed, cfg["Kp"], cfg["Ki"], cfg["Kd"], pc)
            else:  # the guarded law: a singular configuration is an error naming q, not a huge input
                u = computed_torque(m, qc, qdc, r[2 * k:], e, ed, cfg["Kp"], cfg["Kd"], pc)
            u_act, sat = self._drive_np(run.drive, q, qd, qc, qdc, u, pp, pc)
            if self._disturbance is not None:
                u_act = u_act + np.asarray(self._disturbance(q, qd, pp), dtype=float).ravel()
            for name, v in (("e", q[:k] - r[:k]), ("ed", qd[:k] - r[k:2 * k]), ("u", u_act), ("saturated", sat),
                            ("q", q), ("qd", qd)):
                log[name].append(v)
            z = pl.rk4(z, u_act, pp, h, self.substeps)
        out = {n: np.array(v) for n, v in log.items()}
        u_act = out.pop("u")
        return ClosedLoopRun(Ts * np.arange(R.shape[0] + 1), np.array(zs + [z]), u_act, extra=out)

    def _drive_np(self, drive, q, qd, qc, qdc, u, pp, pc):
        m, lim = self.model, self._limit is not None
        tol = 1e-9 * (1 + np.abs(u).max())
        if drive == "force":
            u_f = m.limit_forces(q, qd, u, pp) if lim else u
            return u_f, bool(np.abs(u_f - u).max() > tol)
        qd_used = np.zeros_like(qdc) if drive == "voltage_open" else qdc
        u_c = m.limit_forces(qc, qd_used, u, pc) if lim else u
        V = m.motor_voltage(qc, qd_used, u_c, pc)
        zero = np.zeros_like(u)
        V0 = m.motor_voltage(q, qd, zero, pp)
        G = np.column_stack([m.motor_voltage(q, qd, e, pp) - V0 for e in np.eye(u.size)])
        return np.linalg.solve(G, V - V0), bool(np.abs(u_c - u).max() > tol)


def _run_block(loop: ClosedLoop, X0: np.ndarray, REF: np.ndarray, K: int, seeds: list,
               cfgs: np.ndarray, trace: bool, shared: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """One chunk of runs in one compiled call; each run's noise drawn from its own seed."""
    n = cfgs.shape[1]
    out = loop._batch(K, n, trace, shared)(X0, REF, run_noise(seeds, K, loop.k), cfgs)
    if not trace:
        return np.asarray(out).T, None
    final, Y = out
    Y = np.asarray(Y).reshape(loop.n_y, n, K).transpose(1, 2, 0)
    return np.asarray(final).T, Y


def run_noise(seeds: Sequence, K: int, k: int) -> np.ndarray:
    """Standard-normal draws ``(2k, K n)``: run ``j``'s ``K`` columns from ``default_rng(seeds[j])``."""
    return noise_draws(seeds, K, 2 * k)


def noise_draws(seeds: Sequence, K: int, rows: int) -> np.ndarray:
    """Standard-normal draws ``(rows, K n)``: run ``j``'s ``K`` columns from ``default_rng(seeds[j])``."""
    W = np.empty((rows, K * len(seeds)))
    for j, s in enumerate(seeds):
        W[:, j * K:(j + 1) * K] = np.random.default_rng(s).standard_normal((K, rows)).T
    return W


def delay_line(buf: ca.SX, sample: ca.SX, latency: ca.SX, length: int) -> tuple[ca.SX, ca.SX]:
    """The sample ``latency`` periods old (0: this one) and the line shifted by one period (SX).

    ``buf`` holds the last ``length`` samples, oldest first; ``latency`` is a symbolic integer
    in ``0..length``.
    """
    nb = sample.shape[0]
    if length == 0:
        return sample, buf
    late = sample
    for j in range(1, length + 1):  # tap j = sample of period k - j, oldest first in buf
        late = ca.if_else(latency == j, buf[(length - j) * nb:(length - j + 1) * nb], late)
    return late, ca.vertcat(buf[nb:], sample)


def batch_function(step: ca.Function, K: int, n: int, *, trace: bool = False, shared_reference: bool = True,
                   threads: int = 1) -> ca.Function:
    """``n`` runs of ``K`` periods of the closed-loop ``step`` in one call.

    ``(X0 (n_x, n), REF (3k, K) or (3k, K n), NOISE (2k, K n), CFG (n_cfg, n))`` -> final states
    ``(n_x, n)`` [and the trace ``Y``]; long horizons nest mapaccums
    (:func:`runtime.casadi_tools.mapaccum_nested`), the runs are a map on at most ``threads`` threads (:func:`runtime.casadi_tools.threaded_map`).
    """
    run = mapaccum_nested(step, K, constant=(3,), final_only=True)
    if not trace:
        x0, R, W, cfg = (ca.MX.sym(run.name_in(i), run.sparsity_in(i)) for i in range(4))
        run = ca.Function("run_final", [x0, R, W, cfg], [run(x0, R, W, cfg)[0]])
    return threaded_map(run, f"runs{n}", n, threads, [1] if shared_reference else [])


def summarize(final: np.ndarray, layout: Mapping[str, int], K: int, Ts: float, saturation_time: float) -> dict:
    """Per-run outcomes (the :class:`Results` fields but ``final``) from final loop states ``(R, n_x)``."""
    S = ClosedLoop._split(np.asarray(final).T, layout)
    streak_max = S["streak_max"][0] * Ts
    left = S["bad"][0] > 0.5
    return {"error_max": S["err"].T.copy(), "rate_error_max": S["rate"].T.copy(),
            "constraint_max": S["res"][0].copy(), "saturation_max": streak_max,
            "saturated_fraction": S["sat"][0] / K, "left_workspace": left,
            "diverged": left | (streak_max >= saturation_time - 1e-12)}


@dataclass(frozen=True)
class LoopChunks:
    """What every worker gets once for :meth:`ClosedLoop.simulate_chunks` (small and portable)."""

    step: Any            # runtime.parallel.PortableFunction of the closed-loop period
    reference: np.ndarray  # (3k, K)
    K: int
    Ts: float
    saturation_time: float
    layout: dict
    threads: int


_CHUNK_BATCHES: dict[tuple, ca.Function] = {}


def loop_chunk(shared: LoopChunks, chunk: Chunk, payload: tuple) -> dict:
    """One chunk of :meth:`ClosedLoop.simulate_chunks` (on a worker, or in process).

    ``payload = (X0 (n_x, n), CFG (n_cfg, n), seeds)``; returns the per-run outcomes.
    """
    X0, cfgs, seeds = payload
    n, key = cfgs.shape[1], (shared.step.key, shared.K, cfgs.shape[1], shared.threads)
    if key not in _CHUNK_BATCHES:
        if len(_CHUNK_BATCHES) > 8:
            _CHUNK_BATCHES.clear()
        _CHUNK_BATCHES[key] = batch_function(shared.step.load(), shared.K, n, threads=shared.threads)
    k = shared.layout["ei"]
    final = _CHUNK_BATCHES[key](X0, shared.reference, run_noise(seeds, shared.K, k), cfgs)
    return summarize(np.asarray(final).T, shared.layout, shared.K, shared.Ts, shared.saturation_time)


def _digest(a: np.ndarray) -> str:
    import hashlib

    return hashlib.sha256(np.ascontiguousarray(a, dtype=float).tobytes()).hexdigest()[:16]
