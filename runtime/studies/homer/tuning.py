"""Ziegler-Nichols tuning in simulation: growth rate, oscillation period, ultimate gain."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np


# =========================================================================== Ziegler-Nichols
def _extrema(e: np.ndarray) -> list[int]:
    """Indices of the largest deviation from the mean between consecutive mean-crossings."""
    x = np.asarray(e, float) - np.mean(e)
    cross = np.nonzero(np.signbit(x[1:]) != np.signbit(x[:-1]))[0] + 1
    return [a + int(np.argmax(np.abs(x[a:b]))) for a, b in zip(cross[:-1], cross[1:])]


def _swings(t: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times and half peak-to-peak amplitudes of consecutive extrema of an oscillation.

    Extrema are taken between crossings of the mean; the difference of consecutive extrema
    cancels any offset, so a decaying mean does not bias the amplitudes.
    """
    idx = _extrema(e)
    if len(idx) < 2:
        return np.zeros(0), np.zeros(0)
    ext, te = e[idx], t[idx]
    return 0.5 * (te[1:] + te[:-1]), 0.5 * np.abs(np.diff(ext))


def growth_rate(t: np.ndarray, e: np.ndarray) -> float:
    """Exponential growth rate [1/s] of an oscillation: slope of its log swing amplitude vs time.

    > 0 grows (unstable), < 0 decays. Non-finite samples give ``+inf``; fewer than three swings
    above rounding level (no oscillation, or one slower than the record) give NaN.
    """
    t, e = np.asarray(t, float), np.asarray(e, float)
    if not np.all(np.isfinite(e)):
        return math.inf
    times, amps = _swings(t, e)
    keep = amps > 1e-9 * amps.max(initial=0.0)  # below that: rounding noise, not the oscillation
    times, amps = times[keep], amps[keep]
    if times.size < 3:
        return math.nan
    return float(np.polyfit(times, np.log(amps), 1)[0])


def oscillation_period(t: np.ndarray, e: np.ndarray) -> float:
    """Mean period of an oscillation: twice the mean spacing of its extrema (NaN below 3 extrema)."""
    t, e = np.asarray(t, float), np.asarray(e, float)
    idx = _extrema(e)
    if len(idx) < 3:
        return math.nan
    return float(2.0 * (t[idx[-1]] - t[idx[0]]) / (len(idx) - 1))


def ultimate_gain(rate: Callable[[np.ndarray], np.ndarray], lo: float, hi: float, n: int = 24,
                  rounds: int = 3) -> tuple[float | None, np.ndarray, np.ndarray]:
    """Smallest gain where the growth rate turns positive, by nested grids.

    Parameters
    ----------
    rate : callable
        Gains (array) -> growth rates (array), one batch per call; NaN (no oscillation left)
        counts as stable, ``+inf`` as unstable.
    lo, hi : float
        Search range (log-spaced grids).
    n, rounds : int
        Grid size and refinements (each round searches the bracket found by the last one).

    Returns
    -------
    (K_U or None, gains, rates)
        ``None`` when the loop is unstable already at ``lo`` or stable up to ``hi``; the first
        grid and its rates (for a figure).
    """
    def evaluate(g: np.ndarray) -> np.ndarray:
        r = np.asarray(rate(g), float)
        return np.where(np.isnan(r), -np.inf, r)  # no oscillation left: stable

    gains = np.geomspace(lo, hi, n)
    rates = evaluate(gains)
    first = (gains, rates)
    for level in range(rounds + 1):
        up = np.nonzero(rates > 0)[0]
        if up.size == 0 or up[0] == 0:
            return None, *first
        a, b, ra, rb = gains[up[0] - 1], gains[up[0]], rates[up[0] - 1], rates[up[0]]
        if level < rounds:
            inner = np.linspace(a, b, n)[1:-1]
            gains, rates = np.r_[a, inner, b], np.r_[ra, evaluate(inner), rb]
    if np.isfinite(ra) and np.isfinite(rb):
        return float(a + (b - a) * (-ra) / (rb - ra)), *first
    return float(0.5 * (a + b)), *first


