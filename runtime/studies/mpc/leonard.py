"""Leonard path following: LTV-MPC on the motor-driven generated model, against the clipped LQR and the LQG loop."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Literal

import casadi as ca
import numpy as np

from runtime import lti
from runtime.closed_loop import ClosedLoopRun
from runtime.control import dlqr, lqg_covariance
from runtime.model import GeneratedModel, ParamsLike
from runtime.mpc import LTVMPC, MPCSettings, rk4_step, status_name
from runtime.studies.leonard import SIGMA_THETA, Case, Leonard, MonteCarlo
from runtime.studies.leonard.plant import forward_speed_rates

from .setup import (
    LEONARD_LIMIT,
    LEONARD_Q,
    LEONARD_R,
    LEONARD_STATES,
    LEONARD_TS,
    Reference,
    _mpc_stats,
    _timing,
)


# =========================================================================== Leonard
def _leonard_params(model: GeneratedModel, p) -> np.ndarray:
    return model.param_vector(p)


def leonard_dynamics(model: GeneratedModel, p: ParamsLike = None) -> ca.Function:
    """``f(z, u) -> zdot`` on ``z = [v, phid, x, y, phi]``, voltages ``u = [u_R, u_L]``.

    Parameters
    ----------
    model : GeneratedModel
        ``runtime.load("leonard")``.
    p : dict or array_like, optional
        Parameter overrides (bound into the function).

    Returns
    -------
    casadi.Function
        SX function (module docstring for the speeds of C).
    """
    pv = ca.DM(_leonard_params(model, p))
    LA = float(pv[model.param_names.index("L_A")])
    fd = model.function("forward_dynamics_motor").sx
    z, u = ca.SX.sym("z", 5), ca.SX.sym("u", 2)
    vd, phidd, qd = forward_speed_rates(fd, z[2:5], z[0], z[1], u, pv, LA)
    return ca.Function("leonard_z", [z, u], [ca.vertcat(vd, phidd, qd)], ["z", "u"], ["zdot"])


def leonard_linear(model: GeneratedModel, Ts: float = LEONARD_TS,
                   p: ParamsLike = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Generated linear motor model about the straight line and its ZOH: ``F, G, Phi, Gamma``."""
    F, G = model.linear_model_motor(p=p)
    Phi, Gamma = lti.c2d(F, G, Ts)
    return F, G, Phi, Gamma


def leonard_nominal_voltage(model: GeneratedModel, p: ParamsLike = None) -> np.ndarray:
    """Equal voltages that hold the nominal speed ``V`` on the straight line (generated)."""
    return model.nominal_input_motor(_leonard_params(model, p))


def _smooth_step(tau: np.ndarray) -> tuple[np.ndarray, ...]:
    """C^3 step ``35 t^4 - 84 t^5 + 70 t^6 - 20 t^7`` on [0, 1] and 3 derivatives (in tau)."""
    poly = np.polynomial.Polynomial([0, 0, 0, 0, 35, -84, 70, -20])
    inside = (tau > 0) & (tau < 1)
    out = []
    for k in range(4):
        d = poly.deriv(k) if k else poly
        val = np.where(inside, d(np.clip(tau, 0, 1)), 0.0)
        if k == 0:
            val = np.where(tau >= 1, 1.0, val)
        out.append(val)
    return tuple(out)


def leonard_reference(model: GeneratedModel, kind: Literal["line", "lane_change"], n: int,
                      Ts: float = LEONARD_TS, p: ParamsLike = None, offset: float = 3.5,
                      duration: float = 3.0, start: float = 2.0) -> Reference:
    """Flat reference of the axle point A at the nominal speed ``V`` along north.

    Parameters
    ----------
    model : GeneratedModel
    kind : {"line", "lane_change"}
        Straight line ``x = 0``, or a lateral move of the axle path by ``offset`` metres
        (C^3 seventh-degree step in time) from ``start`` over ``duration`` seconds.
    n : int
        Number of samples (``t = 0, Ts, ..``).
    Ts : float
    p : optional
        Parameter overrides.
    offset, duration, start : float
        Lane change geometry (m, s, s).

    Returns
    -------
    Reference
        ``x`` rows ``[v, phid, x, y, phi]`` of C, ``u`` the feed-forward voltages.
    """
    if kind not in ("line", "lane_change"):
        raise ValueError(f"leonard_reference: kind must be 'line' or 'lane_change', got {kind!r}")
    if int(n) < 2 or not (duration > 0 and np.isfinite(offset)):
        raise ValueError("leonard_reference: need n >= 2, duration > 0, finite offset")
    pv = _leonard_params(model, p)
    V, LA = (pv[model.param_names.index(k)] for k in ("V", "L_A"))
    t = np.arange(int(n)) * Ts
    if kind == "line":
        h = [np.zeros_like(t)] * 4
    else:
        h0, h1, h2, h3 = _smooth_step((t - start) / duration)
        h = [offset * h0, offset * h1 / duration, offset * h2 / duration**2,
             offset * h3 / duration**3]
    xa, xa1, xa2, xa3 = h
    ya = V * t
    D = xa1**2 + V**2
    phi = np.arctan2(xa1, V)
    phid = xa2 * V / D
    phidd = (xa3 * V * D - xa2 * V * 2 * xa1 * xa2) / D**2
    v = np.sqrt(D)
    vd = xa1 * xa2 / v
    z = np.column_stack([v, phid, xa - LA * np.sin(phi), ya - LA * np.cos(phi), phi])
    u = _feed_forward(leonard_dynamics(model, pv), z, np.column_stack([vd, phidd]))
    return Reference(t, z, u, {"kind": kind, "V": float(V), "offset": offset if kind != "line"
                                else 0.0, "duration": duration, "start": start})


def _feed_forward(f: ca.Function, z: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """Inputs giving the first two state rates ``acc`` (the model is affine in ``u``)."""
    zs, us = ca.SX.sym("z", z.shape[1]), ca.SX.sym("u", 2)
    out = f(zs, us)[:2]
    aff = ca.Function("aff", [zs, us], [ca.substitute(out, us, ca.DM.zeros(2)),
                                        ca.jacobian(out, us)]).map(z.shape[0])
    a0, B = aff(z.T, np.zeros((2, z.shape[0])))
    a0 = np.asarray(a0).T
    B = np.asarray(B).reshape(2, z.shape[0], 2).transpose(1, 0, 2)  # (T, 2, 2)
    return np.linalg.solve(B, (acc - a0)[..., None])[..., 0]


def cross_track(z: np.ndarray, ref: Reference) -> np.ndarray:
    """Signed lateral error of C against the reference pose at the same time (along ``s1``)."""
    T = z.shape[0]
    r = ref.x[:T]
    dx, dy = z[:, 2] - r[:, 2], z[:, 3] - r[:, 3]
    return dx * np.cos(r[:, 4]) - dy * np.sin(r[:, 4])


def leonard_mpc(model: GeneratedModel, horizon: int = 20, Ts: float = LEONARD_TS, p: ParamsLike = None,
                limit: float = LEONARD_LIMIT, jit: bool = True, **settings: Any) -> LTVMPC:
    """LTV-MPC on :func:`leonard_dynamics`, ``Q1, Q2``, inputs within ``u0 +- limit``.

    Extra keyword arguments go to :class:`runtime.mpc.MPCSettings` (e.g. ``x_min``).
    """
    u0 = leonard_nominal_voltage(model, p)
    s = MPCSettings(horizon=int(horizon), Ts=Ts, Q=LEONARD_Q, R=LEONARD_R, u_min=u0 - limit,
                    u_max=u0 + limit, jit=jit, **settings)
    return LTVMPC(leonard_dynamics(model, p), s)


def _leonard_plant(model: GeneratedModel, Ts: float, p, substeps: int = 10) -> Callable:
    F = rk4_step(leonard_dynamics(model, p), Ts, substeps)
    return lambda z, u: np.asarray(F(z, u)).ravel()


def leonard_loop(model: GeneratedModel, ref: Reference, n_steps: int,
                 controller: Literal["mpc", "lqr"] = "mpc", z0: np.ndarray | None = None,
                 horizon: int = 20, p: ParamsLike = None, mpc: LTVMPC | None = None) -> ClosedLoopRun:
    """Noise-free closed loop on the nonlinear generated plant (RK4, 10 substeps).

    Parameters
    ----------
    model : GeneratedModel
    ref : Reference
        Must hold at least ``n_steps + horizon + 1`` samples.
    n_steps : int
    controller : {"mpc", "lqr"}
        MPC of :func:`leonard_mpc`, or ``u = u_ref - K (z - z_ref)`` with the DLQR gain of
        the linear model (eq. 96 weights), correction clipped to +-``LEONARD_LIMIT``.
    z0 : ndarray, optional
        Start state (default the reference's first).
    horizon : int
    p : optional
    mpc : LTVMPC, optional
        A controller to use instead of a new one.

    Returns
    -------
    ClosedLoopRun
        ``metrics``: ``max_abs_cross_track_m``, ``rms_cross_track_m``,
        ``final_abs_cross_track_m`` (last 10 steps), ``max_abs_correction_V``,
        ``limit_active_steps``, timing and (MPC) solver counters.
    """
    n_steps = int(n_steps)
    if ref.x.shape[0] < n_steps + horizon + 1:
        raise ValueError(f"leonard_loop: reference has {ref.x.shape[0]} samples, need "
                         f"{n_steps + horizon + 1}")
    pv = _leonard_params(model, p)
    Ts = float(ref.t[1] - ref.t[0])
    plant = _leonard_plant(model, Ts, pv)
    u0 = leonard_nominal_voltage(model, pv)
    lo, hi = u0 - LEONARD_LIMIT, u0 + LEONARD_LIMIT
    if controller == "mpc":
        mpc = mpc or leonard_mpc(model, horizon, Ts, pv)
        law = lambda k, z: mpc.step(z, ref.x[k:k + horizon + 1], ref.u[k:k + horizon])  # noqa: E731
    elif controller == "lqr":
        _, _, Phi, Gamma = leonard_linear(model, Ts, pv)
        K, _, _ = dlqr(Phi, Gamma, LEONARD_Q, LEONARD_R)
        law = lambda k, z: np.clip(ref.u[k] - K @ (z - ref.x[k]), lo, hi)  # noqa: E731
    else:
        raise ValueError(f"leonard_loop: controller must be 'mpc' or 'lqr', got {controller!r}")
    Z = np.zeros((n_steps + 1, 5))
    Z[0] = ref.x[0] if z0 is None else np.asarray(z0, float)
    U, times = np.zeros((n_steps, 2)), np.zeros(n_steps)
    status, fb = [], np.zeros(n_steps, bool)
    for k in range(n_steps):
        t0 = time.perf_counter()
        U[k] = law(k, Z[k])
        times[k] = time.perf_counter() - t0
        if controller == "mpc":
            assert mpc is not None  # built above
            status.append(status_name(mpc.last_status))
            fb[k] = mpc.last_fallback
        else:
            status.append("LQR")
        Z[k + 1] = plant(Z[k], U[k])
    e = cross_track(Z, ref)
    corr = U - u0
    met = {"max_abs_cross_track_m": float(np.abs(e).max()),
           "rms_cross_track_m": float(np.sqrt(np.mean(e**2))),
           "final_abs_cross_track_m": float(np.abs(e[-10:]).max()),
           "max_abs_correction_V": float(np.abs(corr).max()),
           "limit_active_steps": int(np.sum(np.any(np.abs(corr) >= LEONARD_LIMIT - 1e-4, axis=1))),
           "nominal_voltage_V": float(u0[0]), **_timing(times)}
    if controller == "mpc":
        assert mpc is not None
        met.update(_mpc_stats(mpc))
    return ClosedLoopRun(ref.t[: n_steps + 1], Z, U, times, status, fb, met, {"cross_track": e})


def _leonard_study(model: GeneratedModel, encoders: bool, Ts: float = LEONARD_TS,
                   limit: float | None = None) -> MonteCarlo:
    """The Leonard study's nonlinear closed loop (plant, noise, sensors) for ``model``."""
    return MonteCarlo(Leonard(model), Case(motor=True, encoders=bool(encoders), Ts=Ts),
                      limit=limit)


def leonard_noise_input(model: GeneratedModel, Ts: float = LEONARD_TS, p: ParamsLike = None) -> np.ndarray:
    """Process-noise input ``Gd`` (5, 2) at C, scaled by the noise sigmas (eq. 87, printed).

    The Leonard study's :meth:`Leonard.gamma_d` (the thesis' jump ``delta_x = Gamma_d w`` at
    the axle A, ``w = [theta_G, theta_s]`` with sigmas 5 and 10 deg) moved to C by
    :meth:`Leonard.transfer` (``T[2, 4] = -L_A``); the x-row sign as printed (erratum L3, the
    study's default reading). ``Q = Gd Gd^T``.
    """
    st = Leonard(model)
    P = _leonard_params(model, p)[None, :]
    return (st.transfer(P) @ st.gamma_d(P, float(Ts)))[0] * SIGMA_THETA


def leonard_lqg_design(model: GeneratedModel, Ts: float = LEONARD_TS, p: ParamsLike = None,
                       encoders: bool = True) -> dict:
    """The LQG of the Leonard study (motor model, Kalman predictor form), from the study.

    :meth:`runtime.studies.leonard.Leonard.lqg_design` at the model's parameters: LQR
    :func:`runtime.control.dlqr` with eq. 96's ``Q1, Q2`` on the ZOH of the generated
    ``linear_model_motor``; steady-state Kalman predictor gain (Matlab's ``lqgreg`` default,
    erratum L5) with ``Q = Gd Gd^T`` (:func:`leonard_noise_input`), 2 cm GPS noise and, with
    ``encoders`` (the thesis' final configuration of Fig. 4.25), the wheel-rate rows with
    ``sigma_ENC = 3 * 2 pi / (1000 Ts)``.

    Returns
    -------
    dict
        ``p, Phi, Gamma, H, R, Q, K, L, Gd``.
    """
    case = Case(motor=True, encoders=bool(encoders), Ts=float(Ts))
    return Leonard(model).lqg_design(0.0, case=case, p=_leonard_params(model, p))


NOISE_LAWS = ("lqg", "mpc", "mpc_linear")
SMALL_NOISE = 0.25  # a noise level at which the LQG loop stays near its linear regime


def _noise_law(ctrl: str, model: GeneratedModel, pv: np.ndarray, horizon: int,
               nominal: np.ndarray, u_ref: np.ndarray, u0: np.ndarray):
    """``(law(k, x_hat) -> du, mpc)`` for the two MPC controllers of the noise study."""
    lim = LEONARD_LIMIT
    if ctrl == "mpc":  # the nonlinear generated model, absolute coordinates
        mpc = leonard_mpc(model, horizon, LEONARD_TS, pv)
        return (lambda k, xh: mpc.step(xh + nominal[k], nominal[k:k + horizon + 1],
                                       u_ref[k:k + horizon]) - u0), mpc
    # the LQG's own linear model in deviation coordinates: unconstrained, it is the LQR
    F, G, _, _ = leonard_linear(model, LEONARD_TS, pv)
    x, u = ca.SX.sym("x", 5), ca.SX.sym("u", 2)
    lin = ca.Function("leonard_lin", [x, u], [ca.mtimes(ca.DM(F), x) + ca.mtimes(ca.DM(G), u)])
    mpc = LTVMPC(lin, MPCSettings(horizon=int(horizon), Ts=LEONARD_TS, Q=LEONARD_Q, R=LEONARD_R,
                                  u_min=-lim, u_max=lim, jit=True))
    zero = np.zeros(5)
    return (lambda k, xh: mpc.step(xh, zero)), mpc


def _mpc_noise_runs(mc: MonteCarlo, cfg: np.ndarray, d: dict, law: Callable, mpc: LTVMPC,
                    E: np.ndarray, n_runs: int, n_steps: int):
    """The study's period (measure, predictor, plant + jump) with ``law`` as the regulator.

    Same order as :meth:`MonteCarlo.step_function`; ``E`` from :meth:`MonteCarlo.draws`.
    Returns ``X (5, 1, runs, steps)`` after each period, ``DU (2, 1, runs, steps)`` and the
    law's wall times ``(runs, steps)``.
    """
    plant, meas = mc.plant_function(), mc.measurement_function()
    X, DU = np.zeros((5, 1, n_runs, n_steps)), np.zeros((2, 1, n_runs, n_steps))
    times = np.zeros((n_runs, n_steps))
    Phi, Gam, L, H = d["Phi"], d["Gamma"], d["L"], d["H"]
    for r in range(n_runs):
        mpc.reset()  # a new run: no plan, no warm start (the QP stays set up)
        x, xh = np.zeros(5), np.zeros(5)
        for k in range(n_steps):
            e = E[:, r * n_steps + k]
            y = np.asarray(meas(x, e[2:], cfg)).ravel()
            t0 = time.perf_counter()
            du = law(k, xh)
            times[r, k] = time.perf_counter() - t0
            xh = Phi @ xh + Gam @ du + L @ (y - H @ xh)
            x = np.asarray(plant(x, du, e[:2], cfg)).ravel()
            X[:, 0, r, k], DU[:, 0, r, k] = x, du
    return X, DU, times


def _noise_metrics(X: np.ndarray, DU: np.ndarray, burn_in: int) -> dict:
    """Cross-track statistics of one law (:meth:`MonteCarlo.statistics`) and its voltages."""
    st = MonteCarlo.statistics(X, burn_in)
    keep = st["keep"][0]
    x = X[:, 0, keep, burn_in:]
    du = DU[:, 0, keep, burn_in:]
    ix = LEONARD_STATES.index("x")
    res: dict[str, Any] = {"sigma_x_m": float(st["std"][0, ix]), "mean_x_m": float(st["mean"][0, ix]),
           "rms_x_m": float(st["rms"][0, ix]), "diverged_runs": int(st["diverged"][0])}
    if keep.any():
        res.update({"max_abs_x_m": float(np.abs(x[ix]).max()),
                    "rms_correction_V": float(np.sqrt(np.mean(du**2))),
                    "max_abs_correction_V": float(np.abs(du).max()),
                    "mean_common_mode_V": float(du.mean()),  # < 0: braking
                    "mean_speed_error_mps": float(x[0].mean()),
                    "saturated_fraction": float(np.mean(np.abs(du) >= LEONARD_LIMIT - 1e-4))})
    else:
        res.update(dict.fromkeys(("max_abs_x_m", "rms_correction_V", "max_abs_correction_V",
                                  "mean_common_mode_V", "mean_speed_error_mps",
                                  "saturated_fraction"), float("nan")))
    res["x_traj"] = X[ix, 0, :3]
    return res


def leonard_lqg_monte_carlo(model: GeneratedModel, n_runs: int = 20, n_steps: int = 300,
                            burn_in: int = 50, horizon: int = 20, seed: int = 0,
                            noise_scale: float = 1.0, encoders: bool = True,
                            laws: tuple[str, ...] = NOISE_LAWS) -> dict:
    """LQG of the Leonard study against Kalman + MPC under the study's noise, straight line.

    The loop is the Leonard study's nonlinear Monte Carlo
    (:class:`runtime.studies.leonard.MonteCarlo`: its plant, eq. 87 jumps, sensors, draws and
    statistics), C at the model's ``L_A`` (the back edge), ``Ts = 0.2``, GPS and (default, the
    thesis' Fig. 4.25 configuration) wheel encoders. Three regulators on the same estimate
    ``x(k|k-1)`` of the study's Kalman predictor: ``lqg`` (``-K x_hat`` clipped to +-24 V, the
    study's compiled rollout), ``mpc`` (the nonlinear generated model, in which the speed
    moves the cross-track error through ``v sin phi``; the linear model and so the Kalman
    predictor do not have that coupling) and ``mpc_linear`` (the LQG's own linear model; equal
    to the LQR while no limit binds). All laws see the same draws (``seed``); controls are
    ``u0 + du`` within ``u0 +- 24 V``. ``noise_scale`` multiplies every draw (the estimator
    keeps the study's covariances).

    Parameters
    ----------
    model : GeneratedModel
    n_runs, n_steps, burn_in, horizon, seed : int
    noise_scale : float
    encoders : bool
        Wheel encoders besides the GPS (the study's Fig. 4.25 loop); ``False``: GPS only.
    laws : tuple of str
        Subset of :data:`NOISE_LAWS` to run.

    Returns
    -------
    dict
        Per law: ``sigma_x_m`` (cross-track sigma about the ensemble mean, pooled after
        ``burn_in``, as the Leonard study), ``mean_x_m``, ``rms_x_m`` (about zero),
        ``diverged_runs`` (runs that turned more than 90 deg off the line, left out of the
        statistics), ``max_abs_x_m``, ``rms_correction_V``, ``max_abs_correction_V``,
        ``mean_common_mode_V`` (mean of both corrections; negative is braking),
        ``mean_speed_error_mps``, ``saturated_fraction``, MPC timing and solver counters,
        ``x_traj`` (three runs); plus the sizes, ``encoders`` and ``lyapunov_sigma_x_m`` (the
        linear LQG's steady sigma from :func:`runtime.control.lqg_covariance`).
    """
    if not (n_runs >= 2 and 0 <= burn_in < n_steps):
        raise ValueError(f"leonard_lqg_monte_carlo: need n_runs >= 2 and 0 <= burn_in < "
                         f"n_steps, got {n_runs}, {n_steps}, {burn_in}")
    if not set(laws) <= set(NOISE_LAWS) or not laws:
        raise ValueError(f"leonard_lqg_monte_carlo: laws must be a non-empty subset of "
                         f"{NOISE_LAWS}, got {laws!r}")
    mc = _leonard_study(model, encoders, limit=LEONARD_LIMIT)
    pv = _leonard_params(model, None)
    cfg, d = mc.config(0.0, p=pv)
    V = pv[model.param_names.index("V")]
    T = n_steps + horizon + 1
    nominal = np.zeros((T, 5))
    nominal[:, 0], nominal[:, 3] = V, V * np.arange(T) * LEONARD_TS
    u_ref = np.tile(d["u0"], (T, 1))
    out: dict[str, Any] = {}
    for ctrl in laws:
        if ctrl == "lqg":  # the study's compiled rollout, one CasADi call
            X, DU, _ = mc.simulate([0.0], n_runs=n_runs, n_steps=n_steps, seed=seed,
                                   noise_scale=noise_scale, p=pv)
            out[ctrl] = _noise_metrics(X, DU, burn_in)
            continue
        law, mpc = _noise_law(ctrl, model, pv, horizon, nominal, u_ref, d["u0"])
        E = mc.draws(n_runs, n_steps, seed, noise_scale)
        X, DU, times = _mpc_noise_runs(mc, cfg, d, law, mpc, E, n_runs, n_steps)
        out[ctrl] = {**_noise_metrics(X, DU, burn_in), **_timing(times[:, 1:].ravel()),
                     **_mpc_stats(mpc)}
    cov = lqg_covariance(d["Phi"], d["Gamma"], d["H"], d["K"], d["Q"], d["R"], form="predictor",
                         L=d["L"])
    out.update({"n_runs": n_runs, "n_steps": n_steps, "burn_in": burn_in, "horizon": horizon,
                "noise_scale": float(noise_scale), "encoders": bool(encoders),
                "laws": tuple(laws),
                "lyapunov_sigma_x_m": float(noise_scale * np.sqrt(cov.X[2, 2]))})
    return out


