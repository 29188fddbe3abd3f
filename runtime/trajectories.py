"""Reference trajectories for a planar base, pose ``q1 = [x, y, psi]``.

Everything is evaluated in closed form on a whole array of times at once; the
generators return a :class:`Trajectory` (samples of ``q1``, ``q1d``, ``q1dd``)
that can be re-sampled at arbitrary times, e.g. at a measurement's own time
stamp for latency compensation.

Conventions
-----------
- Heading on a circle: ``psi`` is the angle (from ``n1``, counter-clockwise) of
  the vector from the robot to the centre, so ``psi = phi + pi`` where ``phi``
  is the polar angle of the robot about the centre. ``psi`` is kept continuous
  (unwrapped): after one revolution it ends at ``psi0 +- 2 pi``.
- Acceleration limit on a circle (HOMER thesis Ch. IV: "the maximum acceleration
  was applied until the maximum velocity was reached"): by default the limit
  bounds the *tangential* (path) acceleration, as in the thesis; the centripetal
  part ``v^2 / r`` then comes on top (``accel="tangential"``). ``accel="total"``
  bounds the magnitude of the whole translational acceleration instead.
- Kinematic Workspace Coefficient (KWC, thesis Ch. V): every limit is multiplied
  by it; values above 1 give deliberately aggressive references.
- Sinusoid of eq. 7.1: ``x_r = x_n - A cos(w tau) + A`` with ``tau`` the time
  since the perturbation started (the end of the acceleration phase), so
  position and velocity are continuous at the onset. It lasts a whole number
  of periods, after which it has returned to zero and the nominal resumes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from runtime.validation import finite_array, positive

__all__ = [
    "Limits",
    "TrapezoidProfile",
    "trapezoid_profile",
    "Sinusoid",
    "Trajectory",
    "circle",
    "line",
    "spin",
]

FloatArray = NDArray[np.float64]
Truncation = Literal["consistent", "naive", "none"]


# --------------------------------------------------------------------------- checks


def _time_grid(duration: float, Ts: float | None, t: ArrayLike | None) -> FloatArray:
    """Explicit times ``t``, or a uniform grid ``0, Ts, ..`` reaching ``duration``."""
    if t is not None:
        if Ts is not None:
            raise ValueError("give either Ts or t, not both")
        tt = finite_array("t", t)
        if tt.ndim != 1 or tt.size == 0:
            raise ValueError(f"t must be a non-empty 1-D array, got shape {tt.shape}")
        if np.any(np.diff(tt) <= 0.0):
            raise ValueError("t must be strictly increasing")
        return tt
    step = positive("Ts", 0.01 if Ts is None else Ts)
    n = int(np.ceil(duration / step - 1e-9))
    return np.arange(n + 1, dtype=np.float64) * np.float64(step)


# --------------------------------------------------------------------------- limits


@dataclass(frozen=True)
class Limits:
    """Kinematic limits of a planar base.

    Parameters
    ----------
    v : float
        Translational speed limit, m/s.
    a : float
        Translational acceleration limit, m/s^2.
    w : float
        Angular speed limit, rad/s.
    alpha : float
        Angular acceleration limit, rad/s^2.
    """

    v: float
    a: float
    w: float
    alpha: float

    def __post_init__(self) -> None:
        for name in ("v", "a", "w", "alpha"):
            object.__setattr__(self, name, positive(f"Limits.{name}", getattr(self, name)))

    def scaled(self, kwc: float) -> Limits:
        """All limits multiplied by the Kinematic Workspace Coefficient ``kwc`` (> 0)."""
        k = positive("kwc", kwc)
        return Limits(k * self.v, k * self.a, k * self.w, k * self.alpha)




# --------------------------------------------------------------------------- trapezoid


@dataclass(frozen=True)
class TrapezoidProfile:
    """Rest-to-rest trapezoidal profile of a path parameter ``s`` over ``[0, distance]``.

    Accelerate at ``accel`` for ``t_acc``, hold ``v_peak`` for ``t_cruise``,
    decelerate at ``accel`` for ``t_acc``. In the triangular case (path too short
    to reach the speed limit) ``t_cruise = 0`` and ``v_peak`` is below the limit.
    Build it with :func:`trapezoid_profile`.
    """

    distance: float
    v_peak: float
    accel: float
    t_acc: float
    t_cruise: float

    @property
    def duration(self) -> float:
        """Time from start to rest at the end, s."""
        return 2.0 * self.t_acc + self.t_cruise

    @property
    def triangular(self) -> bool:
        """True when the speed limit is never reached."""
        return self.t_cruise == 0.0

    def evaluate(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``s, sd, sdd`` at times ``t`` (at rest before 0 and after the end).

        Phases are half-open, ``[0, t_acc)`` accelerates, so ``sdd(0) = accel``.
        """
        t = finite_array("t", t)
        a, vp, t1 = self.accel, self.v_peak, self.t_acc
        t2, tf, d = t1 + self.t_cruise, self.duration, self.distance
        tc = np.clip(t, 0.0, tf)
        td = tf - tc
        phase = [tc < t1, tc < t2, t < tf]
        s = np.select(phase, [0.5 * a * tc**2, 0.5 * a * t1**2 + vp * (tc - t1), d - 0.5 * a * td**2], d)
        sd = np.select(phase, [a * tc, np.full_like(tc, vp), a * td], 0.0)
        sdd = np.select(phase, [np.full_like(tc, a), np.zeros_like(tc), np.full_like(tc, -a)], 0.0)
        rest = t < 0.0
        return np.where(rest, 0.0, s), np.where(rest, 0.0, sd), np.where(rest, 0.0, sdd)


def trapezoid_profile(distance: float, v_max: float, a_max: float) -> TrapezoidProfile:
    """Time-optimal rest-to-rest profile under speed and acceleration bounds.

    Parameters
    ----------
    distance : float
        Path length (> 0), in the units of ``s``.
    v_max, a_max : float
        Bounds on ``|sd|`` and ``|sdd|`` (> 0).

    Returns
    -------
    TrapezoidProfile
        Triangular when ``distance < v_max**2 / a_max``.
    """
    d = positive("distance", distance)
    v = positive("v_max", v_max)
    a = positive("a_max", a_max)
    if d * a <= v * v:  # both ramps together cover v^2/a: no room to cruise
        vp = float(np.sqrt(a * d))
        return TrapezoidProfile(d, vp, a, vp / a, 0.0)
    return TrapezoidProfile(d, v, a, v / a, d / v - v / a)


# --------------------------------------------------------------------------- sinusoid (eq. 7.1)


@dataclass(frozen=True)
class Sinusoid:
    """Eq. 7.1 perturbation added on the constant-velocity part of a profile.

    Parameters
    ----------
    frequency : float
        ``f`` in Hz (``omega = 2 pi f``).
    amplitude : float
        ``A`` in the units of the path (m for a line, rad for a spin).
    truncation : {"consistent", "naive", "none"}
        What to do where ``A omega^2`` exceeds the acceleration limit.
        ``"consistent"`` clips the acceleration and integrates it in closed form
        (piecewise constant / cosine) for velocity and position, the fix the
        thesis proposes in Ch. VII; the offsets still vanish after each period;
        ``"naive"`` clips only the acceleration (what the thesis ran, whose
        position and velocity no longer match it); ``"none"`` is eq. 7.1 as is.
    periods : int, optional
        Number of whole periods; default as many as fit in the cruise.
    accel_limit : float, optional
        Truncation level. Default: the *unscaled* limit (the thesis truncates
        "at the robot's physical capabilities", not at the KWC-scaled value).
    """

    frequency: float
    amplitude: float
    truncation: Truncation = "consistent"
    periods: int | None = None
    accel_limit: float | None = None

    def __post_init__(self) -> None:
        positive("Sinusoid.frequency", self.frequency)
        positive("Sinusoid.amplitude", self.amplitude)
        if self.truncation not in ("consistent", "naive", "none"):
            raise ValueError(f"Sinusoid.truncation must be consistent/naive/none, got {self.truncation!r}")
        if self.periods is not None and (int(self.periods) != self.periods or self.periods < 1):
            raise ValueError(f"Sinusoid.periods must be a positive integer, got {self.periods!r}")
        if self.accel_limit is not None:
            positive("Sinusoid.accel_limit", self.accel_limit)


def _clipped_cosine_segments(b: float, a: float) -> list[tuple[float, float, float]]:
    """Segments ``(theta_start, theta_end, kind)`` of ``clip(b cos theta, -a, a)`` on one period.

    ``kind`` is the constant value on a clipped segment, NaN on a cosine one.
    """
    if b <= a:
        return [(0.0, 2.0 * np.pi, np.nan)]
    th0 = float(np.arccos(a / b))
    pi = np.pi
    edges = [0.0, th0, pi - th0, pi + th0, 2.0 * pi - th0, 2.0 * pi]
    kinds = [a, np.nan, -a, np.nan, a]
    return [(edges[i], edges[i + 1], kinds[i]) for i in range(5)]


def _segment_offsets(
    theta: FloatArray, th_s: float, kind: float, vs: float, xs: float, b: float, w: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Acceleration, velocity, position offsets at phases ``theta`` of a segment starting at ``th_s``.

    ``vs, xs`` are the velocity and position offsets at ``th_s``; ``d tau = d theta / w``.
    """
    dth = theta - th_s
    if np.isnan(kind):
        g = b * np.cos(theta)
        v = vs + b * (np.sin(theta) - np.sin(th_s)) / w
        x = xs + vs * dth / w + b * (np.cos(th_s) - np.cos(theta) - np.sin(th_s) * dth) / w**2
    else:
        g = np.full_like(theta, kind)
        v = vs + kind * dth / w
        x = xs + vs * dth / w + 0.5 * kind * dth**2 / w**2
    return g, v, x


def _clipped_sinusoid(
    tau: FloatArray, b: float, a: float, w: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Exact integrals of ``g(tau) = clip(b cos(w tau), -a, a)`` from rest at ``tau = 0``.

    Returns ``(g, v, x)`` with ``v = int g``, ``x = int v``. Both integrals
    return to zero after each whole period (``g`` is odd about a quarter period),
    so only the phase within the period matters.
    """
    theta = np.mod(w * tau, 2.0 * np.pi)
    g, v, x = (np.zeros_like(tau) for _ in range(3))
    vs = xs = 0.0
    for th_s, th_e, kind in _clipped_cosine_segments(b, a):  # at most 5 segments
        inside = (theta >= th_s) & (theta <= th_e)
        g[inside], v[inside], x[inside] = _segment_offsets(theta[inside], th_s, kind, vs, xs, b, w)
        _, ve, xe = _segment_offsets(np.array([th_e]), th_s, kind, vs, xs, b, w)
        vs, xs = float(ve[0]), float(xe[0])
    return g, v, x


def _perturbed_profile(
    prof: TrapezoidProfile, t: FloatArray, sin: Sinusoid, accel_limit: float
) -> tuple[FloatArray, FloatArray, FloatArray, dict[str, float]]:
    """``s, sd, sdd`` of ``prof`` with the eq. 7.1 sinusoid on its cruise.

    The speed is not checked: the thesis picked combinations "that did not
    violate the maximum velocity", yet its own Fig. 19 (KWC 0.75, f = 0.5 Hz,
    A = 0.02 m) peaks at 0.234 m/s > 0.228 m/s; ``info["v_max_perturbed"]``
    reports the peak so a study can filter its grid.
    """
    s, sd, sdd = prof.evaluate(t)
    period = 1.0 / sin.frequency
    fit = int(np.floor(prof.t_cruise / period))
    n = fit if sin.periods is None else int(sin.periods)
    if n < 1 or n > fit:
        raise ValueError(
            f"cruise of {prof.t_cruise:.4g} s holds {fit} whole period(s) of {period:.4g} s; asked for {n}"
        )
    t_on, t_off = prof.t_acc, prof.t_acc + n * period
    w, amp = 2.0 * np.pi * sin.frequency, sin.amplitude
    b = amp * w**2
    on = (t >= t_on) & (t < t_off)  # offsets are back to zero at t_off
    tau = t[on] - t_on
    if sin.truncation == "consistent":
        g, dv, dx = _clipped_sinusoid(tau, b, accel_limit, w)
        v_amp = float(_clipped_sinusoid(np.array([0.25 * period]), b, accel_limit, w)[1][0])
    else:
        g = b * np.cos(w * tau)
        if sin.truncation == "naive":
            g = np.clip(g, -accel_limit, accel_limit)
        dv, dx, v_amp = amp * w * np.sin(w * tau), amp * (1.0 - np.cos(w * tau)), amp * w
    s[on] += dx
    sd[on] += dv
    sdd[on] += g  # the nominal acceleration is zero on the cruise
    return s, sd, sdd, {"t_on": t_on, "t_off": t_off, "v_max_perturbed": prof.v_peak + v_amp}


# --------------------------------------------------------------------------- trajectory


# Quintic Hermite: rows are basis polynomials for [p0, h v0, h^2 a0, p1, h v1, h^2 a1],
# columns the coefficients of tau^0..tau^5 on the unit interval.
_QUINTIC = np.array(
    [
        [1, 0, 0, -10, 15, -6],
        [0, 1, 0, -6, 8, -3],
        [0, 0, 0.5, -1.5, 1.5, -0.5],
        [0, 0, 0, 10, -15, 6],
        [0, 0, 0, -4, 7, -3],
        [0, 0, 0, 0.5, -1, 0.5],
    ]
)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Samples of a planar reference ``q1 = [x, y, psi]`` and its derivatives.

    Parameters
    ----------
    t : (T,) array
        Strictly increasing times, s.
    q1, q1d, q1dd : (T, 3) arrays
        Pose, velocity and acceleration at ``t``.
    info : dict
        Generator facts (profile timing, limits used); not compared.

    Notes
    -----
    Arrays are copied and made read-only; equality is identity (arrays inside).
    """

    t: FloatArray
    q1: FloatArray
    q1d: FloatArray
    q1dd: FloatArray
    info: dict[str, float] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        t = finite_array("Trajectory.t", self.t).copy()
        if t.ndim != 1 or t.size == 0 or np.any(np.diff(t) <= 0.0):
            raise ValueError(
                f"Trajectory.t must be a non-empty, strictly increasing 1-D array, got shape {t.shape}"
            )
        t.setflags(write=False)
        object.__setattr__(self, "t", t)
        for name in ("q1", "q1d", "q1dd"):
            a = finite_array(f"Trajectory.{name}", getattr(self, name)).copy()
            if a.shape != (t.size, 3):
                raise ValueError(f"Trajectory.{name} must have shape ({t.size}, 3), got {a.shape}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @property
    def duration(self) -> float:
        """``t[-1] - t[0]``, s."""
        return float(self.t[-1] - self.t[0])

    def peaks(self) -> dict[str, float]:
        """Largest sampled ``|v|`` (speed), ``|a|`` (translational), ``|psid|``, ``|psidd|``."""
        return {
            "v": float(np.max(np.hypot(self.q1d[:, 0], self.q1d[:, 1]))),
            "a": float(np.max(np.hypot(self.q1dd[:, 0], self.q1dd[:, 1]))),
            "w": float(np.max(np.abs(self.q1d[:, 2]))),
            "alpha": float(np.max(np.abs(self.q1dd[:, 2]))),
        }

    def sample(self, times: ArrayLike, extrapolate: Literal["raise", "hold"] = "raise") -> Trajectory:
        """The reference at arbitrary ``times``.

        Inside the samples: quintic Hermite interpolation of ``(q1, q1d, q1dd)``,
        exact at the samples, C2, and exact in between whenever the motion is a
        cubic per interval (e.g. a piecewise-linear acceleration).

        Parameters
        ----------
        times : float or (N,) array
            Increasing query times.
        extrapolate : {"raise", "hold"}
            Outside ``[t[0], t[-1]]``: raise, or continue from the boundary sample
            at its velocity with zero acceleration (a pose hold at rest).

        Returns
        -------
        Trajectory
        """
        tq = np.atleast_1d(finite_array("times", times))
        if tq.ndim != 1:
            raise ValueError(f"times must be scalar or 1-D, got shape {tq.shape}")
        if extrapolate not in ("raise", "hold"):
            raise ValueError(f"extrapolate must be 'raise' or 'hold', got {extrapolate!r}")
        lo, hi = tq < self.t[0], tq > self.t[-1]
        if extrapolate == "raise" and (lo.any() or hi.any()):
            raise ValueError(f"times outside [{self.t[0]}, {self.t[-1]}]; pass extrapolate='hold'")
        q, qd, qdd = self._interpolate(np.clip(tq, self.t[0], self.t[-1]))
        for mask, k in ((lo, 0), (hi, -1)):
            dt = (tq[mask] - self.t[k])[:, None]
            q[mask] = self.q1[k] + self.q1d[k] * dt
            qd[mask], qdd[mask] = self.q1d[k], 0.0
        return Trajectory(tq, q, qd, qdd, dict(self.info))

    def _interpolate(self, tq: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Quintic Hermite at ``tq`` inside the sample range (vectorized)."""
        if self.t.size == 1:
            n = tq.size
            return np.tile(self.q1[0], (n, 1)), np.tile(self.q1d[0], (n, 1)), np.tile(self.q1dd[0], (n, 1))
        k = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, self.t.size - 2)
        h = (self.t[k + 1] - self.t[k])[:, None]
        tau = (tq - self.t[k])[:, None] / h
        p, v, a = self.q1, self.q1d, self.q1dd
        ends = np.stack([p[k], h * v[k], h**2 * a[k], p[k + 1], h * v[k + 1], h**2 * a[k + 1]], axis=1)
        c = np.einsum("ij,nik->njk", _QUINTIC, ends)  # (N, 6, 3) data -> monomial coefficients
        j = np.arange(6)
        p0 = tau**j
        p1 = np.where(j >= 1, j * tau ** np.maximum(j - 1, 0), 0.0)
        p2 = np.where(j >= 2, j * (j - 1) * tau ** np.maximum(j - 2, 0), 0.0)
        q = np.einsum("nj,njk->nk", p0, c)
        qd = np.einsum("nj,njk->nk", p1, c) / h
        qdd = np.einsum("nj,njk->nk", p2, c) / h**2
        # at the samples themselves return them bit for bit (the 1/h^2 above amplifies rounding)
        i = np.minimum(np.searchsorted(self.t, tq), self.t.size - 1)
        hit = self.t[i] == tq
        q[hit], qd[hit], qdd[hit] = self.q1[i[hit]], self.q1d[i[hit]], self.q1dd[i[hit]]
        return q, qd, qdd


# --------------------------------------------------------------------------- generators


def circle(
    radius: float,
    kwc: float = 1.0,
    *,
    limits: Limits,
    centre: ArrayLike = (0.0, 0.0),
    start_angle: float = 0.0,
    direction: int = 1,
    accel: Literal["tangential", "total"] = "tangential",
    Ts: float | None = None,
    t: ArrayLike | None = None,
) -> Trajectory:
    """One revolution on a circle, heading toward the centre, rest to rest.

    The arc length follows a trapezoidal profile whose speed and acceleration
    bounds respect both the translational limits and the angular ones (the
    heading turns at ``sd / r``), all scaled by ``kwc``.

    Parameters
    ----------
    radius : float
        Circle radius, m (> 0).
    kwc : float
        Kinematic Workspace Coefficient (> 0; > 1 allowed).
    limits : Limits
        Unscaled limits of the vehicle (required: a trajectory is only meaningful for one).
    centre : (2,) array_like
        Centre of the circle, m.
    start_angle : float
        Polar angle ``phi0`` of the start point about the centre, rad.
    direction : {1, -1}
        Counter-clockwise (1) or clockwise (-1).
    accel : {"tangential", "total"}
        Whether ``kwc * limits.a`` bounds the tangential acceleration (thesis)
        or the total translational acceleration. For "total" the cruise speed is
        capped so the centripetal part uses at most ``a / sqrt(2)`` and the
        tangential acceleration gets what is left, ``sqrt(a^2 - v^4 / r^2)``.
    Ts, t : optional
        Uniform step of a grid from 0 past the end (default 0.01 s), or explicit times.

    Returns
    -------
    Trajectory
        ``psi`` unwrapped, from ``wrap(phi0 + pi)`` to that ``+ 2 pi direction``.
    """
    r = positive("radius", radius)
    lim = limits.scaled(kwc)
    c = finite_array("centre", centre)
    if c.shape != (2,):
        raise ValueError(f"centre must have shape (2,), got {c.shape}")
    phi0 = float(finite_array("start_angle", start_angle))
    if direction not in (1, -1):
        raise ValueError(f"direction must be 1 or -1, got {direction!r}")
    v_max, a_max = min(lim.v, lim.w * r), min(lim.a, lim.alpha * r)
    if accel == "total":
        v_max = min(v_max, float(np.sqrt(lim.a * r / np.sqrt(2.0))))
        a_max = min(lim.alpha * r, float(np.sqrt(lim.a**2 - v_max**4 / r**2)))
    elif accel != "tangential":
        raise ValueError(f"accel must be 'tangential' or 'total', got {accel!r}")
    prof = trapezoid_profile(2.0 * np.pi * r, v_max, a_max)
    tt = _time_grid(prof.duration, Ts, t)
    s, sd, sdd = prof.evaluate(tt)
    phi, phid, phidd = phi0 + direction * s / r, direction * sd / r, direction * sdd / r
    cp, sp = np.cos(phi), np.sin(phi)
    psi0 = float(np.angle(np.exp(1j * (phi0 + np.pi))))
    q1 = np.column_stack([c[0] + r * cp, c[1] + r * sp, psi0 + (phi - phi0)])
    q1d = np.column_stack([-r * sp * phid, r * cp * phid, phid])
    q1dd = np.column_stack(
        [-r * cp * phid**2 - r * sp * phidd, -r * sp * phid**2 + r * cp * phidd, phidd]
    )
    return Trajectory(tt, q1, q1d, q1dd, _profile_info(prof))


def _profile_info(prof: TrapezoidProfile) -> dict[str, float]:
    """Timing facts of a profile for ``Trajectory.info``."""
    return {
        "v_peak": prof.v_peak,
        "accel": prof.accel,
        "t_acc": prof.t_acc,
        "t_cruise": prof.t_cruise,
        "t_end": prof.duration,
    }


def _affine(
    t: FloatArray,
    s: FloatArray,
    sd: FloatArray,
    sdd: FloatArray,
    start: FloatArray,
    e: FloatArray,
    info: dict[str, float],
) -> Trajectory:
    """Trajectory ``q1 = start + e s`` for a fixed direction ``e`` in pose space."""
    return Trajectory(t, start + np.outer(s, e), np.outer(sd, e), np.outer(sdd, e), info)


def _start_pose(start: ArrayLike) -> FloatArray:
    """Validated start pose ``[x, y, psi]``."""
    p = finite_array("start", start)
    if p.shape != (3,):
        raise ValueError(f"start must have shape (3,), got {p.shape}")
    return p


def _one_axis(
    length: float,
    v_lim: float,
    a_lim: float,
    a_phys: float,
    perturbation: Sinusoid | None,
    Ts: float | None,
    t: ArrayLike | None,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, dict[str, float]]:
    """Samples of a (possibly perturbed) trapezoid of ``length``; ``a_phys`` is unscaled."""
    prof = trapezoid_profile(length, v_lim, a_lim)
    tt = _time_grid(prof.duration, Ts, t)
    info = _profile_info(prof)
    if perturbation is None:
        return (tt, *prof.evaluate(tt), info)
    a_trunc = a_phys if perturbation.accel_limit is None else perturbation.accel_limit
    s, sd, sdd, extra = _perturbed_profile(prof, tt, perturbation, a_trunc)
    return tt, s, sd, sdd, {**info, **extra}


def line(
    distance: float,
    kwc: float = 1.0,
    *,
    limits: Limits,
    angle: float = 0.0,
    start: ArrayLike = (0.0, 0.0, 0.0),
    perturbation: Sinusoid | None = None,
    Ts: float | None = None,
    t: ArrayLike | None = None,
) -> Trajectory:
    """Straight line at constant heading, trapezoidal speed (translational tuning, Ch. VI).

    Parameters
    ----------
    distance : float
        Length, m (> 0).
    kwc : float
        Kinematic Workspace Coefficient scaling ``limits.v`` and ``limits.a``.
    limits : Limits
        Unscaled limits of the vehicle (required).
    angle : float
        Direction of travel from ``n1``, rad.
    start : (3,) array_like
        Start pose ``[x, y, psi]``; ``psi`` stays constant.
    perturbation : Sinusoid, optional
        Eq. 7.1 sinusoid along the path on the cruise (Ch. VII).
    Ts, t : optional
        Uniform step of a grid from 0 past the end (default 0.01 s), or explicit times.

    Returns
    -------
    Trajectory

    Raises
    ------
    ValueError
        Bad inputs, or a cruise shorter than the sinusoid's periods.
    """
    lim = limits.scaled(kwc)
    th = float(finite_array("angle", angle))
    e = np.array([np.cos(th), np.sin(th), 0.0])
    tt, s, sd, sdd, info = _one_axis(distance, lim.v, lim.a, limits.a, perturbation, Ts, t)
    return _affine(tt, s, sd, sdd, _start_pose(start), e, info)


def spin(
    angle: float,
    kwc: float = 1.0,
    *,
    limits: Limits,
    start: ArrayLike = (0.0, 0.0, 0.0),
    perturbation: Sinusoid | None = None,
    Ts: float | None = None,
    t: ArrayLike | None = None,
) -> Trajectory:
    """Pure spin in place by ``angle`` (rad, either sign), trapezoidal rate (Ch. VI).

    Same parameters as :func:`line`, with ``limits.w`` and ``limits.alpha``
    instead of ``v`` and ``a``; a perturbation's amplitude is in rad.
    """
    ang = float(finite_array("angle", angle))
    if ang == 0.0:
        raise ValueError("spin angle must be non-zero")
    lim = limits.scaled(kwc)
    e = np.array([0.0, 0.0, np.sign(ang)])
    tt, s, sd, sdd, info = _one_axis(abs(ang), lim.w, lim.alpha, limits.alpha, perturbation, Ts, t)
    return _affine(tt, s, sd, sdd, _start_pose(start), e, info)
