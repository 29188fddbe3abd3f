"""Input checks shared by the whole runtime: one clear ``ValueError`` per bad argument.

Every function takes the argument's ``name`` first (used verbatim in the message, so callers
pass ``"Run.Kp"`` or ``"rollout: z0"`` to say where), converts the value to float and returns
it, or raises ``ValueError`` saying what is wrong and where. Nothing else in ``runtime``
checks shapes, finiteness or definiteness by hand.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "as_matrix",
    "as_vector",
    "as_samples",
    "as_gain",
    "as_bound",
    "finite",
    "finite_array",
    "positive",
    "period",
]

SYMMETRY_RTOL = 1e-10  # relative asymmetry accepted (rounding of a computed covariance)
DEFINITE_RTOL = 1e-12  # eigenvalue floor of a PSD check, relative to the largest one


def as_matrix(name: str, value: Any, *, rows: int | None = None, cols: int | None = None,
              square: bool = False, symmetric: bool = False, psd: bool = False,
              pd: bool = False) -> np.ndarray:
    """``value`` as a finite 2-D float array, or ``ValueError`` naming it.

    Parameters
    ----------
    name : str
        Argument name used in error messages.
    value : array_like
        The matrix.
    rows, cols : int, optional
        Required number of rows / columns.
    square : bool
        Require a square matrix.
    symmetric : bool
        Require symmetry (to ``SYMMETRY_RTOL`` relative); the result is symmetrized exactly.
    psd, pd : bool
        Require positive semi-definite / positive definite (implies ``symmetric``).

    Returns
    -------
    numpy.ndarray
        A float64 view of ``value`` when possible (a symmetrized copy when checked).

    Raises
    ------
    ValueError
        On wrong dimensionality, shape, NaN/Inf, asymmetry or definiteness.
    """
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric matrix: {exc}") from None
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or Inf")
    if rows is not None and a.shape[0] != rows:
        raise ValueError(f"{name} must have {rows} rows, got shape {a.shape}")
    if cols is not None and a.shape[1] != cols:
        raise ValueError(f"{name} must have {cols} columns, got shape {a.shape}")
    symmetric = symmetric or psd or pd
    if (square or symmetric) and a.shape[0] != a.shape[1]:
        raise ValueError(f"{name} must be square, got shape {a.shape}")
    if symmetric:
        a = _symmetric(name, a)
    if psd or pd:
        _definite(name, a, strict=pd)
    return a


def _symmetric(name: str, a: np.ndarray) -> np.ndarray:
    scale = max(np.abs(a).max(initial=0.0), np.finfo(float).tiny)
    if np.abs(a - a.T).max(initial=0.0) > SYMMETRY_RTOL * scale:
        raise ValueError(f"{name} must be symmetric")
    return 0.5 * (a + a.T)


def _definite(name: str, a: np.ndarray, strict: bool) -> None:
    if a.size == 0:
        return
    eig = np.linalg.eigvalsh(a)
    if strict and eig[0] <= 0.0:
        raise ValueError(f"{name} must be positive definite (min eigenvalue {eig[0]:.3g})")
    if not strict and eig[0] < -DEFINITE_RTOL * max(abs(eig[-1]), 1.0):
        raise ValueError(f"{name} must be positive semi-definite (min eigenvalue {eig[0]:.3g})")


def as_vector(name: str, value: Any, size: int, *, column: bool = False) -> np.ndarray:
    """``value`` as a finite 1-D float array of ``size`` entries, or ``ValueError`` naming it.

    ``column=True`` also accepts an ``(size, 1)`` column (returned flat).
    """
    v = np.asarray(value, dtype=float)
    if v.shape != (size,) and not (column and v.shape == (size, 1)):
        raise ValueError(f"{name} must have shape ({size},), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} contains NaN or Inf")
    return v.reshape(size)


def as_samples(name: str, value: Any, cols: int) -> np.ndarray:
    """``value`` as finite ``(K, cols)`` samples with ``K >= 1``, or ``ValueError`` naming it."""
    m = np.asarray(value, dtype=float)
    if m.ndim != 2 or m.shape[1] != cols or m.shape[0] < 1:
        raise ValueError(f"{name} must have shape (K, {cols}) with K >= 1, got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} contains NaN or Inf")
    return m


def as_gain(name: str, value: Any, size: int) -> np.ndarray:
    """A scalar (broadcast) or ``(size,)`` finite vector, e.g. a diagonal gain."""
    v = np.asarray(value, dtype=float)
    if v.ndim == 0:
        v = np.full(size, float(v))
    if v.shape != (size,) and v.shape != (size, 1):
        raise ValueError(f"{name} must have shape ({size},) (or be a scalar), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} contains NaN or Inf")
    return v.reshape(size)


def as_bound(name: str, value: Any, size: int, fill: float) -> np.ndarray:
    """A bound vector of ``size`` entries (``None``: all ``fill``; a scalar broadcasts); ``+-inf``
    means no bound, NaN is rejected."""
    if value is None:
        return np.full(size, fill)
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.full(size, arr[0])
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected {size} entries, got shape {np.shape(value)}")
    if np.any(np.isnan(arr)):
        raise ValueError(f"{name}: contains NaN")
    return arr


def finite(name: str, value: Any) -> float:
    """``value`` as a finite float."""
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def finite_array(name: str, value: Any) -> np.ndarray:
    """``value`` as a float array without NaN or Inf (any shape)."""
    a = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return a


def positive(name: str, value: Any) -> float:
    """``value`` as a finite float ``> 0``."""
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def period(Ts: Any, substeps: Any = 1, name: str = "Ts") -> float:
    """A sample period ``Ts`` (finite, ``> 0``) and an integer number of substeps ``>= 1``."""
    if isinstance(Ts, bool) or not isinstance(Ts, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a finite number > 0, got {Ts!r}")
    Ts = positive(name, Ts)
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    return Ts
