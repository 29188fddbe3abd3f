"""Late, time-stamped measurements: an event buffer with rollback and replay around a
:class:`~runtime.ekf.ContinuousDiscreteEKF` (package docstring: why a buffer and replay)."""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from runtime.validation import as_matrix, as_vector, finite, positive

from .filter import ContinuousDiscreteEKF

__all__ = ["Estimate", "ReplayStats", "TimestampedEKF"]


@dataclass(frozen=True)
class Estimate:
    """Filter estimate at time ``t`` from every measurement stamped at or before ``t``."""

    t: float
    x: np.ndarray
    P: np.ndarray


@dataclass(frozen=True)
class _Event:
    t: float
    rank: int          # ties: sensors in construction order, then inputs
    seq: int           # then arrival order
    sensor: str | None  # None: an input event
    value: np.ndarray

    @property
    def key(self) -> tuple[float, int, int]:
        return (self.t, self.rank, self.seq)


@dataclass
class _State:
    t: float
    x: np.ndarray
    P: np.ndarray
    u: np.ndarray


@dataclass
class ReplayStats:
    """Bookkeeping of a :class:`TimestampedEKF` (for reports and tests)."""

    events: int = 0      # events received
    processed: int = 0   # event applications, replays included
    rollbacks: int = 0   # late arrivals that undid processed events
    stale: int = 0       # measurements older than the history, dropped
    nis: dict[str, dict[int, float]] = field(default_factory=dict)  # sensor -> {event seq: NIS}, last pass


class TimestampedEKF:
    """Every input and measurement at its time stamp, however late it arrives (module docstring).

    Inputs are zero-order held from their stamp on.  :meth:`estimate` returns the estimate
    at any time from the retained history onwards: the filter first processes the events
    stamped at or before it (rolling back and re-running when a late measurement was
    inserted among processed ones) and then predicts, without committing, to that time.
    The result equals that of a filter that received the same measurements in stamp order.
    Events with equal stamps are ordered sensors first (in the filter's construction order),
    then inputs, then by arrival, whatever order they arrived in.

    Parameters
    ----------
    ekf : ContinuousDiscreteEKF
        The filter (model, sensors, prediction step).
    t0 : float
        Time of the initial estimate.
    x0 : (n,) array_like
        Initial mean.
    P0 : (n, n) array_like
        Initial covariance.
    u0 : (n_u,) array_like
        Input held from ``t0`` until the first input event.
    horizon : float
        History kept behind the newest processed event, s: the largest latency that can be
        handled.  Older states are dropped.
    on_stale : {'raise', 'drop'}
        What to do with a measurement stamped before the retained history.
    """

    def __init__(self, ekf: ContinuousDiscreteEKF, t0: float, x0: np.ndarray, P0: np.ndarray,
                 u0: np.ndarray, *, horizon: float, on_stale: Literal["raise", "drop"] = "raise") -> None:
        self.ekf = ekf
        n = ekf.n
        self._base = _State(finite("t0", t0), as_vector("x0", x0, n),
                            as_matrix("P0", P0, rows=n, cols=n, psd=True), as_vector("u0", u0, ekf.n_u))
        self.horizon = positive("horizon", horizon)
        if on_stale not in ("raise", "drop"):
            raise ValueError(f"on_stale must be 'raise' or 'drop', got {on_stale!r}")
        self.on_stale = on_stale
        self._events: list[_Event] = []
        self._keys: list[tuple[float, int, int]] = []
        self._states: list[_State] = []  # _states[i]: after _events[i]; len = number processed
        self._seq = 0
        self.stats = ReplayStats(nis={name: {} for name in ekf.sensors})

    # -- events ----------------------------------------------------------------------
    def set_input(self, t: float, u: np.ndarray) -> None:
        """Hold input ``u`` from time ``t`` on (until the next input event)."""
        self._insert(finite("t", t), len(self.ekf.sensors), None, as_vector("u", u, self.ekf.n_u))

    def add_measurement(self, t: float, sensor: str, y: np.ndarray) -> bool:
        """Add a measurement stamped ``t`` (possibly in the past).

        Returns
        -------
        bool
            False when the measurement was older than the history and dropped (``on_stale='drop'``).

        Raises
        ------
        ValueError
            Unknown sensor, bad shape, NaN/Inf, or (``on_stale='raise'``) a stamp before the
            retained history.
        """
        s = self.ekf._sensor(sensor)
        y = as_vector(f"y ({sensor})", y, s.h.size1_out(0))
        t = finite("t", t)
        if t < self._base.t:
            if self.on_stale == "raise":
                raise ValueError(f"measurement {sensor!r} stamped {t} is older than the retained history "
                                 f"(starts at {self._base.t}); increase horizon (now {self.horizon} s)")
            self.stats.stale += 1
            return False
        self._insert(t, self.ekf._order[sensor], sensor, y)
        return True

    def _insert(self, t: float, rank: int, sensor: str | None, value: np.ndarray) -> None:
        if t < self._base.t:
            raise ValueError(f"event at t={t} precedes the retained history (starts at {self._base.t})")
        ev = _Event(t, rank, self._seq, sensor, value)
        self._seq += 1
        self.stats.events += 1
        i = bisect.bisect_right(self._keys, ev.key)
        self._keys.insert(i, ev.key)
        self._events.insert(i, ev)
        if i < len(self._states):  # late: undo what came after its stamp
            del self._states[i:]
            self.stats.rollbacks += 1

    # -- estimates -------------------------------------------------------------------
    def estimate(self, t: float) -> Estimate:
        """Estimate at ``t`` from all measurements stamped at or before ``t`` received so far.

        Raises
        ------
        ValueError
            When ``t`` precedes the retained history.
        """
        t = finite("t", t)
        if t < self._base.t:
            raise ValueError(f"estimate at t={t} precedes the retained history (starts at {self._base.t})")
        self._advance(t)
        j = bisect.bisect_right(self._keys, (t, math.inf, math.inf), hi=len(self._states))
        s = self._states[j - 1] if j > 0 else self._base
        x, P = self.ekf._predict(s.x, s.P, s.u, t - s.t)
        self._prune()
        return Estimate(t, x, P)

    def _advance(self, t: float) -> None:
        """Process the pending events stamped at or before ``t``."""
        s = self._states[-1] if self._states else self._base
        while len(self._states) < len(self._events) and self._events[len(self._states)].t <= t:
            ev = self._events[len(self._states)]
            x, P = self.ekf._predict(s.x, s.P, s.u, ev.t - s.t)
            u = s.u
            if ev.sensor is None:
                u = ev.value
            else:
                up = self.ekf._update(x, P, ev.sensor, ev.value)
                x, P = up.x, up.P
                self.stats.nis[ev.sensor][ev.seq] = up.nis
            s = _State(ev.t, x, P, u)
            self._states.append(s)
            self.stats.processed += 1

    def _prune(self) -> None:
        """Drop processed events older than ``horizon`` behind the newest processed one."""
        if not self._states:
            return
        cutoff = self._states[-1].t - self.horizon
        k = bisect.bisect_left(self._keys, (cutoff, -1, -1), hi=len(self._states))
        if k > 0:  # the state after event k-1 becomes the base
            self._base = self._states[k - 1]
            del self._states[:k], self._events[:k], self._keys[:k]

    @property
    def history_start(self) -> float:
        """Oldest time stamp that can still be processed."""
        return self._base.t

    @property
    def pending(self) -> int:
        """Events received but not yet processed."""
        return len(self._events) - len(self._states)
