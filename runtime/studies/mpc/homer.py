"""HOMER tracking: LTV-MPC on the partitioned generated model with the linearized voltage rows."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np

from runtime import trajectories as tr
from runtime.closed_loop import ClosedLoopRun
from runtime.model import GeneratedModel, ParamsLike
from runtime.mpc import LTVMPC, MPCSettings, rk4_step, status_name
from runtime.plant import ConstrainedPlant, rk4
from runtime.studies.homer.setup import LIMITS

from .setup import (
    HOMER_GAINS,
    HOMER_Q,
    HOMER_R,
    HOMER_SUBSTEPS,
    HOMER_TS,
    Reference,
    _mpc_stats,
    _timing,
)


# =========================================================================== HOMER
@dataclass
class HomerFunctions:
    """CasADi pieces of the HOMER MPC and plant (parameters bound).

    Attributes
    ----------
    f : casadi.Function
        ``f(x, u) -> xdot`` on ``x = [q, nu]`` (9), forces ``u`` (6).
    qd : casadi.Function
        ``qd(x) -> (6,)``: the full speeds with the caster rates from the constraint.
    voltage : casadi.Function
        ``g(x, u) -> (6,)``: ``motor_voltage(q, qd(x), u)``.
    plant : casadi.Function
        ``F(s, u) -> s_next`` on the full state ``s = [q, qd]`` (12), one period.
    drift : casadi.Function
        ``A(q) qd`` on the full state.
    p : ndarray
    V_max : float
    """

    f: ca.Function
    qd: ca.Function
    voltage: ca.Function
    plant: ca.Function
    drift: ca.Function
    p: np.ndarray
    V_max: float


def homer_functions(model: GeneratedModel, p: ParamsLike = None, Ts: float = HOMER_TS,
                    substeps: int = HOMER_SUBSTEPS) -> HomerFunctions:
    """The reduced MPC model, voltage constraint and full plant of HOMER (module docstring)."""
    pv = model.param_vector(p)
    P = ca.DM(pv)
    fd, Am, mv = (model.function(n).sx for n in ("forward_dynamics", "constraint_matrix",
                                          "motor_voltage"))
    plant_z = ConstrainedPlant(model)  # state [q, nu]; caster rates from A(q) qd = 0
    x, u = ca.SX.sym("x", plant_z.n_z), ca.SX.sym("u", plant_z.n_u)
    q, nu = x[:plant_z.n_q], x[plant_z.n_q:]
    qd = plant_z.speeds(q, nu, P)
    f = ca.Function("homer_reduced", [x, u], [plant_z.rhs(x, u, P)], ["x", "u"], ["xdot"])
    qd_f = ca.Function("homer_qd", [x], [qd])
    volt = ca.Function("homer_voltage", [x, u], [mv(q, qd, u, P)])
    s = ca.SX.sym("s", 12)
    full = ca.Function("homer_full", [s, u], [ca.vertcat(s[6:], fd(s[:6], s[6:], u, P))])
    plant = rk4_step(full, Ts, substeps)
    drift = ca.Function("homer_drift", [s], [ca.mtimes(Am(s[:6], P), s[6:])])
    return HomerFunctions(f, qd_f, volt, plant, drift, pv,
                          float(pv[model.param_names.index("V_max")]))


def homer_reference(model: GeneratedModel, traj: tr.Trajectory, hf: HomerFunctions,
                    theta0: Sequence[float] = (0.0, 0.0, 0.0), extra: int = 0) -> Reference:
    """State and feed-forward reference along a pose trajectory.

    The caster angles are integrated along the reference (RK4 per period, midpoints from
    :meth:`Trajectory.sample`) with the caster rates of the constraint; the feed-forward
    forces are the generated minimum-norm ``pd_control`` at the reference state with zero
    error (they produce ``q1dd_ref`` there). ``extra`` samples past the end hold the final
    pose at rest (the MPC window needs them).

    Returns
    -------
    Reference
        ``x`` rows ``[q, nu]`` (9), ``u`` forces (6), at the trajectory's own times.
    """
    t = np.asarray(traj.t)
    Ts = float(t[1] - t[0])
    if not np.allclose(np.diff(t), Ts, rtol=1e-9, atol=1e-12):
        raise ValueError("homer_reference: the trajectory must be sampled uniformly")
    T = t.size + int(extra)
    tt = np.arange(T) * Ts + t[0]
    full = traj.sample(tt, extrapolate="hold")
    half = traj.sample(tt[:-1] + Ts / 2, extrapolate="hold")
    qdf = hf.qd

    def th_rate(q1, th, nu):
        return np.asarray(qdf(np.concatenate([q1, th, nu]))).ravel()[3:]

    theta = np.zeros((T, 3))
    theta[0] = theta0
    for k in range(T - 1):  # RK4 of the caster angles driven by the reference
        at = {0.0: (full.q1[k], full.q1d[k]), Ts / 2: (half.q1[k], half.q1d[k]),
              Ts: (full.q1[k + 1], full.q1d[k + 1])}  # the reference at the RK4 nodes
        theta[k + 1] = rk4(lambda s, th, at=at: th_rate(at[s][0], th, at[s][1]), theta[k], Ts, t=0.0)
    X = np.column_stack([full.q1, theta, full.q1d])
    qd = np.asarray(qdf.map(T)(X.T)).T
    z3 = np.zeros((T, 3))
    Kp = np.zeros((T, 3))
    U = np.asarray(model.function("pd_control").sx.map(T)(
        X[:, :6].T, qd.T, full.q1dd.T, z3.T, z3.T, Kp.T, Kp.T, np.tile(hf.p, (T, 1)).T)).T
    return Reference(tt, X, U, {"q1dd": full.q1dd, "duration": traj.duration})


def homer_mpc(hf: HomerFunctions, horizon: int = 25, Ts: float = HOMER_TS, jit: bool = True,
              **settings: Any) -> LTVMPC:
    """LTV-MPC on the reduced HOMER model with ``|motor_voltage| <= V_max`` on every stage.

    Extra keyword arguments go to :class:`runtime.mpc.MPCSettings` (e.g. ``x_min``/``x_max``
    for optional state bounds).
    """
    s = MPCSettings(horizon=int(horizon), Ts=Ts, Q=HOMER_Q, R=HOMER_R, jit=jit, **settings)
    return LTVMPC(hf.f, s, constraint=hf.voltage, g_min=-hf.V_max, g_max=hf.V_max)


def homer_loop(model: GeneratedModel, ref: Reference, n_steps: int, hf: HomerFunctions,
               controller: Literal["mpc", "pd"] = "mpc", horizon: int = 25,
               mpc: LTVMPC | None = None, gains: tuple[float, float] = HOMER_GAINS,
               ) -> ClosedLoopRun:
    """Closed loop on the full 12-state plant; forces through the generated limiter.

    Parameters
    ----------
    model : GeneratedModel
    ref : Reference
        From :func:`homer_reference`, at least ``n_steps + horizon + 1`` samples.
    n_steps : int
    hf : HomerFunctions
    controller : {"mpc", "pd"}
        :func:`homer_mpc`, or the generated ``pd_control`` (gains ``K_P, K_D``) with the
        reference acceleration as feed-forward.
    horizon : int
    mpc : LTVMPC, optional
    gains : (float, float)

    Returns
    -------
    ClosedLoopRun
        ``metrics``: ``max_pos_error_m``, ``max_heading_error_rad``, ``max_abs_voltage_V``
        (generated motor model at every sample, applied forces), ``commanded_max_voltage_V``
        (before the limiter), ``max_voltage_excess_V`` (commanded beyond ``V_max``),
        ``limiter_active_steps`` (commanded beyond ``V_max`` + 1 mV), ``max_constraint_drift`` (plant's
        ``max |A(q) qd|``), ``wrapper_drift`` (``A qd`` of the MPC's caster-rate recovery at
        the measured states), timing and solver counters. ``extra``: ``voltage`` (T, 6),
        ``pos_error`` (T,), ``drift`` (T + 1,).
    """
    n_steps = int(n_steps)
    if ref.x.shape[0] < n_steps + horizon + 1:
        raise ValueError(f"homer_loop: reference has {ref.x.shape[0]} samples, need "
                         f"{n_steps + horizon + 1}")
    limit = model.limit_forces
    mv = model.motor_voltage
    Am = model.constraint_matrix
    if controller == "mpc":
        mpc = mpc or homer_mpc(hf, horizon, HOMER_TS)
    elif controller == "pd":
        pd = model.pd_control
        Kp, Kd = np.full(3, gains[0]), np.full(3, gains[1])
        q1dd = ref.info["q1dd"]
    else:
        raise ValueError(f"homer_loop: controller must be 'mpc' or 'pd', got {controller!r}")
    S = np.zeros((n_steps + 1, 12))
    S[0, :6] = ref.x[0, :6]
    S[0, 6:] = np.asarray(hf.qd(ref.x[0])).ravel()
    X = np.zeros((n_steps + 1, 9))
    U, times = np.zeros((n_steps, 6)), np.zeros(n_steps)
    volt, cmd_volt = np.zeros((n_steps, 6)), np.zeros((n_steps, 6))
    wrap_drift, limited = 0.0, 0
    status, fb = [], np.zeros(n_steps, bool)
    for k in range(n_steps):
        q, qd = S[k, :6], S[k, 6:]
        X[k] = np.concatenate([q, qd[:3]])
        t0 = time.perf_counter()
        if controller == "mpc":
            assert mpc is not None  # built above
            u = mpc.step(X[k], ref.x[k:k + horizon + 1], ref.u[k:k + horizon])
            status.append(status_name(mpc.last_status))
            fb[k] = mpc.last_fallback
        else:
            e = q[:3] - ref.x[k, :3]
            ed = qd[:3] - ref.x[k, 6:]
            u = pd(q, qd, q1dd[k], e, ed, Kp, Kd)
            status.append("PD")
        times[k] = time.perf_counter() - t0
        cmd_volt[k] = mv(q, qd, u)
        # the motors cannot exceed V_max: the generated limiter is the actuator; it only
        # counts as active beyond the QP tolerance (1 mV)
        U[k] = limit(q, qd, u)
        limited += bool(np.abs(cmd_volt[k]).max() > hf.V_max + 1e-3)
        volt[k] = mv(q, qd, U[k])
        if controller == "mpc":
            qd_w = np.asarray(hf.qd(X[k])).ravel()
            wrap_drift = max(wrap_drift, float(np.abs(Am(q) @ qd_w).max()))
        S[k + 1] = np.asarray(hf.plant(S[k], U[k])).ravel()
    X[-1] = np.concatenate([S[-1, :6], S[-1, 6:9]])
    drift = np.array([np.abs(Am(s[:6]) @ s[6:]).max() for s in S])
    pos_err = np.hypot(X[:, 0] - ref.x[: n_steps + 1, 0], X[:, 1] - ref.x[: n_steps + 1, 1])
    head_err = np.abs(X[:, 2] - ref.x[: n_steps + 1, 2])
    met = {"max_pos_error_m": float(pos_err.max()),
           "rms_pos_error_m": float(np.sqrt(np.mean(pos_err**2))),
           "max_heading_error_rad": float(head_err.max()),
           "max_abs_voltage_V": float(np.abs(volt).max()),
           "commanded_max_voltage_V": float(np.abs(cmd_volt).max()),
           "max_voltage_excess_V": float(max(np.abs(cmd_volt).max() - hf.V_max, 0.0)),
           "limiter_active_steps": int(limited),
           "voltage_at_limit_steps": int(np.sum(np.abs(volt).max(axis=1) >= hf.V_max - 1e-3)),
           "max_constraint_drift": float(drift.max()),
           "max_force_N": float(np.abs(U).max()), **_timing(times)}
    if controller == "mpc":
        assert mpc is not None
        met["wrapper_drift"] = wrap_drift
        met.update(_mpc_stats(mpc))
    return ClosedLoopRun(ref.t[: n_steps + 1], X, U, times, status, fb, met,
                      {"voltage": volt, "pos_error": pos_err, "heading_error": head_err,
                       "drift": drift})


def _homer_case(model: GeneratedModel, hf: HomerFunctions, kwc: float, horizon: int,
                fraction: float = 1.0) -> tuple[Reference, int]:
    """Reference and step count for the 1 m circle at ``kwc`` (its first ``fraction``)."""
    traj = tr.circle(1.0, kwc, Ts=HOMER_TS, limits=LIMITS)
    if fraction < 1.0:  # e.g. the first quarter turn: acceleration and part of the cruise
        traj = traj.sample(traj.t[: max(60, int(traj.t.size * fraction))])
    n = traj.t.size + 10  # past the end: the final pose held at rest
    return homer_reference(model, traj, hf, extra=10 + horizon + 1), n


