"""HOMER onboard estimation (thesis 001, Ch. V): EKF with late poses against raw late feedback.

What is computed:

* the 0.24 s latency closed loop on the 1.5 m circle of Ch. IV (KWC 1, heading to the centre),
  computed-torque PD (eq. 3.25-3.26) with the Table III latency gains (K_P 5, K_D 4.5) and the
  zero-latency gains (10, 10), fed by

  - ``late_state``: the thesis' Ch. IV latency model, the whole measured state (pose,
    velocity, casters) 0.24 s old, Table II noise on pose and velocity;
  - ``late_errors``: the same late, noisy errors, but the law's model terms (``Mt``, ``ft``,
    ``B``) evaluated at the true current state: a latency on the error signals only, not
    realizable, the reading under which the thesis' Fig. 6 claim holds (see the report);
  - ``late_zero_jerk``: what the laboratory's sensing framework broadcasts, 0.24 s late:
    VICON poses through the framework's zero-jerk Kalman filter (position and velocity, tuned
    for at most ``ZJ_PHASE_DEG`` of velocity phase lag at ``ZJ_FREQ_HZ``), with the caster
    encoders current;
  - ``ekf``: the onboard continuous-discrete EKF (:mod:`runtime.ekf`) on the generated model,
    fusing VICON and indoor-GPS poses at their time stamps (0.24 s late) with the current
    caster and wheel encoders, predicted to the time the control is applied;
  - ``zero_latency``: Table II noise on the current state (the reference of Fig. 5);

  late feedback is compared with the reference at its own time stamp (comparing a 0.24 s old
  pose with the current reference would add a bias of speed x latency, 5.5 cm at cruise) and
  the feedforward acceleration is the current one.  Reported: the per-run maximum position and
  heading errors (mean over runs);
* the EKF's consistency in that loop: NEES of the estimate at the control time;
* the zero-jerk filter of the sensing framework: steady-state stds when tuned to Table II's
  position std, against Table II's velocity std.

Assumptions (not in the thesis): VICON 120 Hz with 1 mm and 2 mrad std (1 mm markers over a
~0.5 m pattern), indoor GPS 40 Hz with 0.5 mm and 1 mrad; encoders at the 25 Hz control rate,
caster angles 1 mrad, wheel rates 5 mrad/s (quantized counts over a period); the plant is
driven by a white acceleration disturbance of spectral density ``ACCEL_PSD`` (unmodelled
forces), which is also the EKF's process noise; the motor limiter acts on the true speeds.
Control and plant are the generated functions; the plant is integrated by RK4 on the 600 Hz
grid common to the 25 Hz controller and the 120/40 Hz pose sensors.

:func:`run` returns report material for :mod:`runtime.studies.homer` (layout in its docstring).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import scipy.optimize

from runtime import ekf as E
from runtime.casadi_tools import BufferedFunction, make_function
from runtime.closed_loop import ClosedLoopRun
from runtime.model import GeneratedModel, load
from runtime.plant import reduced_state_dynamics, rk4
from runtime.report import Computation, Entry, load_thesis, new_figure, thesis_entry
from runtime.trajectories import circle

from .setup import LIMITS, THESIS_FILE, table2_sigma, table3_gains

__all__ = ["Sensing", "Gains", "ModelPieces", "model_pieces", "build_filter", "closed_loop", "run"]

GRID = 600            # Hz, common grid of the controller (25 Hz) and pose sensors (120, 40 Hz)
TICK = GRID // 25     # grid units per control period
VICON_EVERY = GRID // 120
IGPS_EVERY = GRID // 40
TABLE_II = table2_sigma()[:3]       # x, y, psi std
TABLE_II_RATE = table2_sigma()[3:]  # their rates
ACCEL_PSD = np.array([1e-6, 1e-6, 4e-6])  # (m/s^2)^2/Hz, (rad/s^2)^2/Hz
DIVERGED = 0.5        # m or rad: a tracking error this large ends a run as diverged
SETTLE = 2.0          # s simulated after the reference has come to rest


@dataclass(frozen=True)
class Sensing:
    """Sensor rates, noise and latency (module docstring: assumptions)."""

    vicon_sigma: tuple[float, float, float] = (1e-3, 1e-3, 2e-3)
    igps_sigma: tuple[float, float, float] = (0.5e-3, 0.5e-3, 1e-3)
    caster_sigma: float = 1e-3
    wheel_sigma: float = 5e-3
    latency: float = 0.24
    accel_psd: tuple[float, float, float] = tuple(ACCEL_PSD)

    @property
    def latency_units(self) -> int:
        units = self.latency * GRID
        if abs(units - round(units)) > 1e-9 or units < 0:
            raise ValueError(f"latency must be a non-negative multiple of 1/{GRID} s, got {self.latency}")
        return int(round(units))


@dataclass(frozen=True)
class Gains:
    """PD gains of eq. 4.1."""

    Kp: float
    Kd: float

    @property
    def label(self) -> str:
        return f"Kp{self.Kp:g}_Kd{self.Kd:g}".replace(".", "_")


LATENCY_GAINS, ZERO_LATENCY_GAINS = Gains(*table3_gains(0.24)), Gains(*table3_gains(0.0))
FEEDBACKS = ("late_state", "late_errors", "late_zero_jerk", "ekf", "zero_latency")
ZJ_FREQ_HZ, ZJ_PHASE_DEG = 2.0, 20.0  # zero-jerk tuning of late_zero_jerk (module docstring)


# --------------------------------------------------------------------------- model pieces
@dataclass
class ModelPieces:
    """Compiled pieces of HOMER used by the loop and the filter."""

    fast: GeneratedModel
    sx: GeneratedModel
    p: np.ndarray
    f: ca.Function
    speeds: BufferedFunction
    plant_step: BufferedFunction
    wheel_rates: ca.Function
    wheel_fast: BufferedFunction


def model_pieces(params: Mapping[str, float] | np.ndarray | None = None) -> ModelPieces:
    """HOMER's reduced state-space model ``x = [q, x_d, y_d, psi_d]`` and compiled helpers
    (speeds from the state, one RK4 plant step with an acceleration disturbance, wheel rates)."""
    sx = load("homer", backend="casadi")
    p = sx.param_vector(params)
    f, speeds = reduced_state_dynamics(sx.forward_dynamics.casadi, sx.constraint_matrix.casadi, p, [0, 1, 2])
    x, u, w, h = ca.SX.sym("x", 9), ca.SX.sym("u", 6), ca.SX.sym("w", 3), ca.SX.sym("h")
    step = make_function("plant_rk4", [x, u, w, h], [rk4(lambda z: f(z, u) + ca.vertcat(ca.SX.zeros(6), w), x, h)])
    D = sx.input_matrix.casadi(x[:6], p)
    r = p[sx.param_names.index("r")]
    wheel = ca.Function("wheel_rates", [x], [D.T @ speeds(x) / r])  # wheel spin rates, u order
    return ModelPieces(load("homer"), sx, p, f, BufferedFunction(speeds), BufferedFunction(step),
                       wheel, BufferedFunction(wheel))


def build_filter(sensing: Sensing = Sensing(), params: Mapping[str, float] | np.ndarray | None = None, *,
                 jit: bool = True, model: ModelPieces | None = None) -> E.ContinuousDiscreteEKF:
    """The onboard EKF: state ``[q, x_d, y_d, psi_d]``, sensors ``vicon``, ``igps``, ``encoders``.

    ``encoders`` measures the three caster angles and the six wheel spin rates
    (``D^T qd / r``, in the order of ``u``); the poses are ``[x, y, psi]`` (psi wrapped).
    """
    mdl = model or model_pieces(params)
    x = ca.SX.sym("x", 9)
    pose = ca.Function("pose", [x], [x[:3]])
    enc = ca.Function("encoders", [x], [ca.vertcat(x[3:6], mdl.wheel_rates(x))])
    sensors = [
        E.Sensor("vicon", pose, np.diag(np.square(sensing.vicon_sigma)), (2,)),
        E.Sensor("igps", pose, np.diag(np.square(sensing.igps_sigma)), (2,)),
        E.Sensor("encoders", enc, np.diag([sensing.caster_sigma**2] * 3 + [sensing.wheel_sigma**2] * 6)),
    ]
    G = np.vstack([np.zeros((6, 3)), np.eye(3)])
    return E.ContinuousDiscreteEKF(mdl.f, np.diag(sensing.accel_psd), sensors, G=G, max_step=0.01, jit=jit)


def aligned_casters(q1: np.ndarray, motion: np.ndarray, p: np.ndarray, names: list[str]) -> np.ndarray:
    """Caster angles trailing a body motion ``motion = [x_d, y_d, psi_d]`` (or, for a start
    from rest, the initial acceleration, which sets the direction of the first motion): each
    caster's ``c1`` along its pivot's velocity, the axle behind the pivot."""
    R = p[names.index("R")]
    phis = np.array([p[names.index(f"phi{i}")] for i in (1, 2, 3)])
    ang = q1[2] + phis
    vx = motion[0] - motion[2] * R * np.sin(ang)
    vy = motion[1] + motion[2] * R * np.cos(ang)
    return np.arctan2(vy, vx) - q1[2]


def zero_jerk_psd_for_lag(Ts: float, sigma: float, freq_hz: float | None = None,
                          phase_deg: float | None = None) -> float:
    """Jerk PSD for which the zero-jerk velocity estimate lags an ideal differentiator by
    ``phase_deg`` at ``freq_hz`` (defaults ``ZJ_PHASE_DEG``, ``ZJ_FREQ_HZ``); the lag falls
    monotonically as the PSD grows."""
    w = 2.0 * math.pi * (ZJ_FREQ_HZ if freq_hz is None else freq_hz)
    phase_deg = ZJ_PHASE_DEG if phase_deg is None else phase_deg

    def gap(log_q: float) -> float:
        h = E.ZeroJerkFilter(Ts, math.exp(log_q), sigma).frequency_response(np.array([w]))[0, 1, 0]
        return math.degrees(-np.angle(h / (1j * w))) - phase_deg

    return math.exp(scipy.optimize.brentq(gap, math.log(1e-8), math.log(1e8), xtol=1e-10))


# --------------------------------------------------------------------------- closed loop
@dataclass
class _Seen:
    """What the controller uses at a tick: model terms at ``(q, qd)``; errors from ``pose``,
    ``rate`` against the reference at grid time ``stamp``."""

    q: np.ndarray
    qd: np.ndarray
    pose: np.ndarray
    rate: np.ndarray
    stamp: int
    est: E.Estimate | None = None


class _Feedback:
    """The sensing chain of one feedback kind (module docstring)."""

    def __init__(self, kind: str, mdl: ModelPieces, sensing: Sensing, rng: np.random.Generator,
                 x0: np.ndarray, ekf: E.ContinuousDiscreteEKF | None) -> None:
        self.kind, self.mdl, self.sensing, self.rng = kind, mdl, sensing, rng
        self.lag = sensing.latency_units if kind != "zero_latency" else 0
        self.history: dict[int, np.ndarray] = {}   # grid time -> true state (Table II kinds)
        self.zj_out: list[tuple[int, np.ndarray]] = []
        self.pending: list[tuple[int, int, str, np.ndarray]] = []  # (arrival, stamp, sensor, y)
        self.z0 = np.vstack([x0[:3], np.zeros((2, 3))])
        if kind == "late_zero_jerk":
            T = VICON_EVERY / GRID
            q = [zero_jerk_psd_for_lag(T, sig) for sig in sensing.vicon_sigma]
            self.zj = E.ZeroJerkFilter(T, q, sensing.vicon_sigma, n_axes=3)
            self.zj.reset(self.z0)
        if kind == "ekf":
            if ekf is None:
                raise ValueError("feedback kind 'ekf' needs an EKF")
            P0 = np.diag(np.square([1e-3, 1e-3, 2e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 2e-3]))
            xh0 = x0 + rng.multivariate_normal(np.zeros(9), P0)
            self.tekf = E.TimestampedEKF(ekf, 0.0, xh0, P0, np.zeros(6), horizon=sensing.latency + 0.2)

    def pose_sample(self, k: int, x: np.ndarray) -> None:
        """A pose sensor sample of the true state at grid time ``k``."""
        s = self.sensing
        if self.kind == "late_zero_jerk" and k % VICON_EVERY == 0:
            y = x[:3] + self.rng.standard_normal(3) * s.vicon_sigma
            self.zj_out.append((k, self.zj.step(y)))
        if self.kind == "ekf":
            for name, every, sig in (("vicon", VICON_EVERY, s.vicon_sigma), ("igps", IGPS_EVERY, s.igps_sigma)):
                if k % every == 0:
                    self.pending.append((k + self.lag, k, name, x[:3] + self.rng.standard_normal(3) * sig))

    def at_tick(self, k: int, x: np.ndarray) -> _Seen:
        """What the controller sees at tick ``k`` (grid units) when the true state is ``x``."""
        casters = x[3:6] + self.rng.standard_normal(3) * self.sensing.caster_sigma
        if self.kind == "ekf":
            return self._ekf(k, x, casters)
        if self.kind == "late_zero_jerk":
            out = [o for (stamp, o) in self.zj_out if stamp <= k - self.lag]
            self.zj_out = self.zj_out[max(0, len(out) - 1):]
            stamp, z = self.zj_out[0] if out else (0, self.z0)
            xm = np.r_[z[0], casters, z[1]]
            return _Seen(xm[:6], self.mdl.speeds(xm)[0], z[0], z[1], stamp)
        return self._table2(k, x)

    def _ekf(self, k: int, x: np.ndarray, casters: np.ndarray) -> _Seen:
        while self.pending and self.pending[0][0] <= k:
            _, stamp, name, y = self.pending.pop(0)
            self.tekf.add_measurement(stamp / GRID, name, y)
        wheels = self.mdl.wheel_fast(x)[0] + self.rng.standard_normal(6) * self.sensing.wheel_sigma
        self.tekf.add_measurement(k / GRID, "encoders", np.r_[casters, wheels])
        est = self.tekf.estimate(k / GRID)
        qd = self.mdl.speeds(est.x)[0]
        return _Seen(est.x[:6], qd, est.x[:3], est.x[6:], k, est)

    def _table2(self, k: int, x: np.ndarray) -> _Seen:
        """Table II noise on the true state ``lag`` old (``late_errors``: model terms current)."""
        self.history[k] = x
        old = self.history.get(k - self.lag, self.history[min(self.history)])
        for key in [kk for kk in self.history if kk < k - self.lag]:
            del self.history[key]
        pose = old[:3] + self.rng.standard_normal(3) * TABLE_II
        rate = old[6:] + self.rng.standard_normal(3) * TABLE_II_RATE
        stamp = max(k - self.lag, 0)
        if self.kind == "late_errors":
            return _Seen(x[:6], self.mdl.speeds(x)[0], pose, rate, stamp)
        xm = np.r_[pose, old[3:6], rate]
        return _Seen(xm[:6], self.mdl.speeds(xm)[0], pose, rate, stamp)


def closed_loop(feedback: str, gains: Gains, seed: int = 0, *, sensing: Sensing = Sensing(),
                mdl: ModelPieces | None = None, ekf: E.ContinuousDiscreteEKF | None = None,
                radius: float = 1.5, kwc: float = 1.0, duration: float | None = None) -> ClosedLoopRun:
    """One closed-loop run on the circle (module docstring).

    Parameters
    ----------
    feedback : {'late_state', 'late_errors', 'late_zero_jerk', 'ekf', 'zero_latency'}
    gains : Gains
    seed : int
        Noise seed (measurement noise, disturbance, EKF initial error).
    sensing : Sensing
    mdl, ekf : optional
        Prebuilt model pieces and filter (``build_filter``), reused across runs.
    radius, kwc : float
        Circle and Kinematic Workspace Coefficient.
    duration : float, optional
        Simulated time; default the manoeuvre plus ``SETTLE`` s.

    Returns
    -------
    ClosedLoopRun
        ``x``: the true state at the control ticks ``t`` (and after the last period unless the
        run diverged), ``u``: the forces applied after the limiter; ``metrics``: ``max_pos``
        (m), ``max_psi`` (rad), ``diverged``; ``extra``: ``feedback``, ``gains``, ``seed``,
        ``err_pos``, ``err_psi`` (tracking errors at the ticks), ``est_err`` (truth - estimate
        at the control time, EKF runs) and ``est_P`` (its covariance), ``stats`` (replay).
    """
    if feedback not in FEEDBACKS:
        raise ValueError(f"feedback must be one of {FEEDBACKS}, got {feedback!r}")
    mdl = mdl or model_pieces()
    if feedback == "ekf" and ekf is None:
        ekf = build_filter(sensing, model=mdl)
    rng = np.random.default_rng(seed)
    ref0 = circle(radius, kwc, limits=LIMITS)
    t_end = ref0.info["t_end"] + SETTLE if duration is None else float(duration)
    n_ticks = int(math.ceil(t_end * GRID / TICK)) + 1
    ref = circle(radius, kwc, t=np.arange((n_ticks - 1) * TICK + 1) / GRID, limits=LIMITS)  # on the grid
    q1, q1d, q1dd = ref.q1, ref.q1d, ref.q1dd
    x = np.r_[q1[0], aligned_casters(q1[0], ref0.q1dd[0], mdl.p, mdl.sx.param_names), q1d[0]]
    fb = _Feedback(feedback, mdl, sensing, rng, x, ekf)
    Kp, Kd = np.full(3, gains.Kp), np.full(3, gains.Kd)
    err = np.zeros((n_ticks, 2))
    est_err, est_P = [], []
    w_std = np.sqrt(np.asarray(sensing.accel_psd) * GRID)  # per grid interval, white in the limit
    n_done = n_ticks
    xs, us = [], []
    fb.pose_sample(0, x)
    for i in range(n_ticks):
        k = i * TICK
        xs.append(x)
        err[i] = math.hypot(x[0] - q1[k, 0], x[1] - q1[k, 1]), abs(x[2] - q1[k, 2])
        if err[i].max() > DIVERGED or not np.all(np.isfinite(x)):
            n_done = i + 1
            break
        seen = fb.at_tick(k, x)
        if seen.est is not None:
            est_err.append(x - seen.est.x)
            est_P.append(seen.est.P)
        # errors against the reference at the time the feedback describes; feedforward now
        u = mdl.fast.pd_control(seen.q, seen.qd, q1dd[k], seen.pose - q1[seen.stamp],
                                seen.rate - q1d[seen.stamp], Kp, Kd, p=mdl.p)
        if feedback == "ekf":
            fb.tekf.set_input(k / GRID, mdl.fast.limit_forces(seen.q, seen.qd, u, p=mdl.p))
        u_plant = mdl.fast.limit_forces(x[:6], mdl.speeds(x)[0], u, p=mdl.p)
        us.append(u_plant)
        x = _integrate_tick(mdl, fb, x, u_plant, k, w_std, rng)
    else:
        xs.append(x)  # the state after the last period
    e_pos, e_psi = err[:n_done, 0], err[:n_done, 1]
    extra = {"feedback": feedback, "gains": gains, "seed": seed, "err_pos": e_pos, "err_psi": e_psi,
             "est_err": None, "est_P": None, "stats": {}}
    if est_err:
        st = fb.tekf.stats
        extra.update(est_err=np.array(est_err), est_P=np.array(est_P),
                     stats={"events": st.events, "processed": st.processed, "rollbacks": st.rollbacks})
    metrics = {"max_pos": float(np.max(e_pos)), "max_psi": float(np.max(e_psi)), "diverged": n_done < n_ticks}
    return ClosedLoopRun(np.arange(len(xs)) * TICK / GRID, np.array(xs), np.array(us).reshape(-1, 6),
                         metrics=metrics, extra=extra)


def _integrate_tick(mdl: ModelPieces, fb: _Feedback, x: np.ndarray, u: np.ndarray, k: int,
                    w_std: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Plant over one control period: one RK4 step per grid interval (1/600 s), disturbance
    held per interval, pose samples at their grid times."""
    for j in range(k + 1, k + TICK + 1):
        x = mdl.plant_step(x, u, w_std * rng.standard_normal(3), 1.0 / GRID)[0]
        if j % VICON_EVERY == 0:
            fb.pose_sample(j, x)
    return x


# --------------------------------------------------------------------------- report
LATE = ("late_state", "late_errors", "late_zero_jerk", "ekf")
LABELS = {"late_state": "whole state 0.24 s old + Table II noise (thesis Ch. IV model)",
          "late_errors": "as late_state, but the model terms of the law at the true current state",
          "late_zero_jerk": "sensing-framework zero-jerk output 0.24 s old, encoders current",
          "ekf": "EKF predicted to the control time (poses 0.24 s late)",
          "zero_latency": "current state + Table II noise"}


DELAY_NOTE = (
    "Why `late_state` fails with the latency gains: the decoupled loop e'' = -K_P e(t-L) - K_D e'(t-L) "
    "with a 25 Hz zero-order hold and six periods of delay is stable (spectral radius 0.987 for K_P 5, "
    "K_D 4.5; 1.071 for 10, 10), and so is the HOMER loop when only the errors are late "
    "(`late_errors`). With the whole state late the law also evaluates its model terms "
    "(Mt^-1 ft, B) at the 0.24 s old state, which costs the little margin left. The EKF's "
    "prediction to the control time removes the delay from both.")


def _summary(runs: list[ClosedLoopRun]) -> dict[str, float]:
    pos = np.array([r.metrics["max_pos"] for r in runs])
    psi = np.array([r.metrics["max_psi"] for r in runs])
    return {"pos_mean": float(pos.mean()), "pos_std": float(pos.std()), "psi_mean": float(psi.mean()),
            "psi_std": float(psi.std()), "diverged": int(sum(r.metrics["diverged"] for r in runs)), "runs": len(runs)}


def _nees_stats(runs: list[ClosedLoopRun]) -> dict[str, float]:
    """NEES of the estimate at the control time, pooled over ticks and runs."""
    err = np.concatenate([r.extra["est_err"] for r in runs])
    e = E.nees(err, np.concatenate([r.extra["est_P"] for r in runs]))
    lo, hi = E.chi2_bounds(9, 1)
    return {"mean": float(e.mean()), "inside": float(np.mean((e >= lo) & (e <= hi))), "lo": lo, "hi": hi,
            "samples": int(e.size), "pos_rms_mm": float(1e3 * np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1)))),
            "psi_rms_mrad": float(1e3 * np.sqrt(np.mean(err[:, 2] ** 2)))}


def _zero_jerk_table(sensing: Sensing) -> tuple[dict[str, dict[str, dict[str, float]]], str]:
    """Zero-jerk filter on 120 Hz VICON: tuned to Table II's position std, to its rate std,
    and for the loop (lag criterion)."""
    T = VICON_EVERY / GRID
    out: dict[str, dict[str, dict[str, float]]] = {}
    rows: list[str] = []
    for axis, sig, tgt, tgt_rate in (("xy", sensing.vicon_sigma[0], TABLE_II[0], TABLE_II_RATE[0]),
                                     ("psi", sensing.vicon_sigma[2], TABLE_II[2], TABLE_II_RATE[2])):
        tunings = {"pos_matched": E.zero_jerk_psd(T, sig, tgt, 0), "rate_matched": E.zero_jerk_psd(T, sig, tgt_rate, 1),
                   "loop_tuned": zero_jerk_psd_for_lag(T, sig)}
        out[axis] = {}
        for name, q in tunings.items():
            zj = E.ZeroJerkFilter(T, q, sig)
            w = 2.0 * math.pi * ZJ_FREQ_HZ
            lag = math.degrees(-np.angle(zj.frequency_response(np.array([w]))[0, 1, 0] / (1j * w)))
            std = zj.std[:, 0]
            out[axis][name] = {"q": q, "pos_std": float(std[0]), "rate_std": float(std[1]), "lag_deg": lag}
            rows.append(f"| {axis} | {name} | {sig:g} | {q:.3g} | {std[0]:.3g} ({tgt:.3g}) | {std[1]:.3g} "
                        f"({tgt_rate:.3g}) | {lag:.1f} |")
    head = (f"| axis | tuning | VICON std | jerk PSD | position std (Table II) | rate std (Table II) | "
            f"velocity phase lag at {ZJ_FREQ_HZ:g} Hz, deg |\n|---|---|---|---|---|---|---|")
    return out, head + "\n" + "\n".join(rows)


COMPUTATIONS = (
    Computation("onboard_feedback", "ekf", "Ch. V: the onboard computer feeds the controller the EKF's "
                "estimate, propagated from each measurement's time stamp to the time the control is applied"),
    Computation("zero_jerk", "pos_matched", "Sec. IV.A.2: Table II is the noise after the framework's "
                "zero-jerk filter; its position std fixes the filter's tuning"),
)


def _entries(summ: dict, zj: dict) -> list[Entry]:
    """The latency loop's errors (one entry per gain set and error, the feedbacks as variants), the
    EKF-is-better claim and the zero-jerk filter's rate stds; thesis numbers from the thesis file."""
    targets = load_thesis(THESIS_FILE)
    out = []
    for g in (LATENCY_GAINS, ZERO_LATENCY_GAINS):
        for what, key, unit in (("position", "pos", "m"), ("orientation", "psi", "rad")):
            vals = {f: summ[(f, g)][f"{key}_mean"] for f in ("ekf",) + tuple(x for x in LATE if x != "ekf")}
            s = summ[("ekf", g)]
            note = (f"K_P={g.Kp:g}, K_D={g.Kd:g}; mean over {s['runs']} run(s) of the per-run maximum (std "
                    f"{s[f'{key}_std']:.2g}); {s['diverged']} EKF run(s) stopped as diverged (error > {DIVERGED}); "
                    + "; ".join(f"`{f}`: {LABELS[f]}" for f in LATE))
            ident = f"homer.ekf_latency.{g.label}.{what}"
            if g is ZERO_LATENCY_GAINS:  # the thesis retuned the gains for latency: no claim for these
                out.append(Entry(id=ident, values=vals, default="ekf", computation="onboard_feedback", unit=unit,
                                 note=note, group="ekf_latency", kind="check", baseline=0.01, relation="<",
                                 where="the 1 cm / 0.01 rad target with the zero-latency gains under 0.24 s "
                                       "latency (the thesis retuned the gains for latency and claims nothing "
                                       "for these)"))
            else:
                out.append(thesis_entry(targets, ident, vals, "ekf", computation="onboard_feedback", note=note,
                                        group="ekf_latency"))
    for g in (LATENCY_GAINS, ZERO_LATENCY_GAINS):
        out.append(_ekf_better(targets, summ, g))
    for axis in ("xy", "psi"):
        z = zj[axis]
        out.append(thesis_entry(
            targets, f"homer.table2.{axis}_rate", {k: z[k]["rate_std"] for k in ("pos_matched", "loop_tuned")},
            "pos_matched", computation="zero_jerk", group="zero_jerk",
            where="Table II with Sec. IV.A.2 (noise after the framework's zero-jerk Kalman filter)",
            note=(f"steady-state rate std of a zero-jerk filter on 120 Hz VICON (std "
                  f"{'1 mm' if axis == 'xy' else '2 mrad'}, assumed); pos_matched: tuned to Table II's position "
                  f"std; loop_tuned: {ZJ_PHASE_DEG:g} deg velocity lag at {ZJ_FREQ_HZ:g} Hz; matching Table II's "
                  f"rate std instead gives position std {z['rate_matched']['pos_std']:.3g} and "
                  f"{z['rate_matched']['lag_deg']:.0f} deg lag")))
    return out


def _ekf_better(targets: Mapping[str, Any], summ: dict, g: Gains) -> Entry:
    """EKF against the better realizable raw late feedback: the larger of the position and heading
    ratios of their mean maximum errors (no value when an EKF run diverged). A thesis number for the
    latency gains; for the zero-latency gains, which the thesis claims nothing for, a check."""
    ekf = summ[("ekf", g)]
    raws = [summ[(f, g)] for f in ("late_state", "late_zero_jerk")]  # realizable ones
    ratio = max(ekf[k] / min(r[k] for r in raws) for k in ("pos_mean", "psi_mean"))
    kw: dict[str, Any] = dict(
        values={"ours": ratio if ekf["diverged"] == 0 else None}, group="ekf_latency",
        note=(f"value: the larger of EKF / better raw-late over the mean maximum errors; position EKF "
              f"{1e3 * ekf['pos_mean']:.3g} mm, late state {1e3 * raws[0]['pos_mean']:.3g} mm, late zero-jerk "
              f"{1e3 * raws[1]['pos_mean']:.3g} mm; heading {1e3 * ekf['psi_mean']:.3g} / "
              f"{1e3 * raws[0]['psi_mean']:.3g} / {1e3 * raws[1]['psi_mean']:.3g} mrad; "
              f"{ekf['diverged']} EKF run(s) diverged"))
    ident = f"homer.ekf_latency.{g.label}.ekf_better"
    if g is ZERO_LATENCY_GAINS:
        return Entry(id=ident, default="ours", kind="check", baseline=1.0, relation="<", unit="1",
                     where="EKF against raw late feedback with the zero-latency gains (the thesis claims "
                           "nothing for these gains)", **kw)
    return thesis_entry(targets, ident, default="ours", **kw)


def _figures(out_dir: Path, runs: dict, nees_run: ClosedLoopRun) -> list[dict[str, Any]]:
    figs = []
    fig, ax = new_figure(2, 2, width=5.6, height=3.4)
    for col, g in enumerate((LATENCY_GAINS, ZERO_LATENCY_GAINS)):
        for fbk, style in (("late_state", "-"), ("late_errors", "-."), ("late_zero_jerk", "-"), ("ekf", "-"),
                           ("zero_latency", ":")):
            r = runs[(fbk, g)][0]
            e_pos, e_psi = r.extra["err_pos"], r.extra["err_psi"]
            ax[0, col].semilogy(r.t[:e_pos.size], np.maximum(1e3 * e_pos, 1e-3), style, lw=0.8, label=fbk)
            ax[1, col].semilogy(r.t[:e_psi.size], np.maximum(1e3 * e_psi, 1e-3), style, lw=0.8, label=fbk)
        ax[0, col].set_title(f"K_P={g.Kp:g}, K_D={g.Kd:g}, 0.24 s latency")
        for row, name in ((0, "position error, mm"), (1, "heading error, mrad")):
            ax[row, col].axhline(10.0, color="k", lw=0.6)
            ax[row, col].set_ylabel(name)
            ax[row, col].set_ylim(1e-3, 1e3)
        ax[1, col].set_xlabel("t, s")
        ax[0, col].legend(fontsize=7)
    figs.append(_save(out_dir, "ekf_latency_errors", fig,
                      "Tracking error on the 1.5 m circle with 0.24 s latency: late state (thesis model), late "
                      "errors only (dash-dot, not realizable), late zero-jerk framework output, and the EKF "
                      "predicted to the control time; the zero-latency run dotted; line at 1 cm / 10 mrad; a "
                      "run stops when an error exceeds 0.5."))
    r, est_err, est_P = nees_run, nees_run.extra["est_err"], nees_run.extra["est_P"]
    fig, ax = new_figure(3, 1, width=5.0, height=3.4)
    sd = np.sqrt(np.einsum("kii->ki", est_P))
    t = r.t[: len(sd)]
    for a, (i, name) in zip(ax[:2], ((0, "x error, mm"), (2, "psi error, mrad"))):
        a.plot(t, 1e3 * est_err[:, i], lw=0.6, label="truth - estimate")
        a.plot(t, 2e3 * sd[:, i], "k", lw=0.6, label="+-2 sigma")
        a.plot(t, -2e3 * sd[:, i], "k", lw=0.6)
        a.set_ylim(-8e3 * np.median(sd[:, i]), 8e3 * np.median(sd[:, i]))  # the start is off scale
        a.set_xlabel("t, s")
        a.set_ylabel(name)
        a.legend(fontsize=7)
    e = E.nees(est_err, est_P)
    lo, hi = E.chi2_bounds(9, 1)
    ax[2].semilogy(t, e, lw=0.5)
    for v, c in ((lo, "k"), (hi, "k"), (9.0, "r")):
        ax[2].axhline(v, color=c, lw=0.6)
    ax[2].set_xlabel("t, s")
    ax[2].set_ylabel("NEES (9 states)")
    figs.append(_save(out_dir, "ekf_consistency", fig,
                      f"EKF estimate at the control time (poses 0.24 s late, K_P={r.extra['gains'].Kp:g}, K_D={r.extra['gains'].Kd:g}): "
                      "error with its 2-sigma band, and NEES with the chi-square(9) 95 % interval."))
    return figs


def _save(out_dir: Path, name: str, fig, caption: str) -> dict[str, Any]:
    path = out_dir / f"{name}.png"
    fig.savefig(path, dpi=110)
    return {"name": name, "file": str(path), "caption": caption, "figure": fig}


def _results_table(summ: dict, nees: dict, replay: dict) -> str:
    lines = ["| feedback | K_P | K_D | runs | max position error, mm | max heading error, mrad | diverged |",
             "|---|---|---|---|---|---|---|"]
    for (fbk, g), s in summ.items():
        lines.append(f"| {fbk} | {g.Kp:g} | {g.Kd:g} | {s['runs']} | {1e3 * s['pos_mean']:.3g} +- "
                     f"{1e3 * s['pos_std']:.2g} | {1e3 * s['psi_mean']:.3g} +- {1e3 * s['psi_std']:.2g} "
                     f"| {s['diverged']} |")
    lines += ["", DELAY_NOTE, "", "Feedbacks: " + "; ".join(f"`{k}`: {v}" for k, v in LABELS.items()) + ". Mean +- std over runs "
              "of the per-run maximum; a run stops as diverged when an error exceeds "
              f"{DIVERGED} m or rad (its maximum is then that error).", "",
              f"EKF consistency at the control time ({nees['samples']} ticks of the EKF runs): mean NEES "
              f"{nees['mean']:.2f} for 9 states; {100 * nees['inside']:.1f} % of the ticks inside the chi-square(9) "
              f"95 % interval [{nees['lo']:.2f}, {nees['hi']:.2f}]; RMS error {nees['pos_rms_mm']:.3g} mm, "
              f"{nees['psi_rms_mrad']:.3g} mrad.", "",
              f"Late-measurement replay per EKF run: {replay.get('events', 0)} events, {replay.get('rollbacks', 0)} "
              f"rollbacks, {replay.get('processed', 0)} event applications (replays included)."]
    return "\n".join(lines)


def run(out_dir: Path | str, quick: bool = False) -> dict[str, Any]:
    """The EKF part of the HOMER study; writes PNGs into ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Folder for the figures (created).
    quick : bool
        One run per configuration (about 10 s) instead of five.

    Returns
    -------
    dict
        ``entries``: list of :class:`runtime.report.Entry` (add each with ``Report.add``);
        ``figures``: list of ``{"name", "file", "caption", "figure"}`` (PNG already written to
        ``file``; ``figure`` is the matplotlib Figure for ``Report.add_figure(name, figure, caption)``);
        ``tables``: ``{section title: markdown}`` (for ``Report.add_section``);
        ``meta``: settings, timings and the numbers behind the entries (JSON-serializable).
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sensing = Sensing()
    mdl = model_pieces()
    ekf = build_filter(sensing, model=mdl)
    seeds = range(1 if quick else 5)
    configs = [(f, g) for g in (LATENCY_GAINS, ZERO_LATENCY_GAINS) for f in FEEDBACKS]
    runs = {c: [closed_loop(c[0], c[1], s, sensing=sensing, mdl=mdl, ekf=ekf) for s in seeds] for c in configs}
    summ = {c: _summary(r) for c, r in runs.items()}
    ekf_runs = [r for c, rs in runs.items() if c[0] == "ekf" for r in rs if r.extra["est_err"] is not None]
    nees = _nees_stats(ekf_runs)
    zj, zj_md = _zero_jerk_table(sensing)
    replay = ekf_runs[0].extra["stats"] if ekf_runs else {}
    figures = _figures(out, runs, runs[("ekf", LATENCY_GAINS)][0])
    tables = {"EKF latency compensation (0.24 s), 1.5 m circle": _results_table(summ, nees, replay),
              "Zero-jerk filter of the sensing framework vs Table II": zj_md}
    meta = {"runs_per_config": len(seeds), "sensing": dict(sensing.__dict__), "grid_hz": GRID,
            "zero_jerk_loop_tuning": {"freq_hz": ZJ_FREQ_HZ, "phase_deg": ZJ_PHASE_DEG},
            "summary": {f"{f}.{g.label}": s for (f, g), s in summ.items()}, "nees": nees, "zero_jerk": zj,
            "replay": replay, "seconds": time.perf_counter() - t_start}
    return {"entries": _entries(summ, zj), "computations": COMPUTATIONS, "figures": figures, "tables": tables,
            "meta": meta}
