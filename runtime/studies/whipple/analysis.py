"""Linear analysis of the generated bicycle: benchmark matrices, eigenvalues, self-stable range."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import brentq

from runtime.model import GeneratedModel, ParamsLike

# Published values (Meijaard et al. 2007, section 4): the targets the report compares against.
PUBLISHED = {
    "M": np.array([[80.81722, 2.31941332208709], [2.31941332208709, 0.29784188199686]]),
    "C1": np.array([[0.0, 33.86641391492494], [-0.85035641456978, 1.68540397397560]]),
    "K0": np.array([[-80.95, -2.59951685249872], [-2.59951685249872, -0.80329488458618]]),
    "K2": np.array([[0.0, 76.59734589573222], [0.0, 2.65431523794604]]),
}


def benchmark(model: GeneratedModel, p: ParamsLike = None) -> dict:
    """``{"M", "C1", "K0", "K2"}`` from the generated ``benchmark_matrices`` (parameters: None, dict or vector)."""
    return dict(zip(("M", "C1", "K0", "K2"), model.benchmark_matrices(p=p)))


def eigenvalues(model: GeneratedModel, speeds: ArrayLike, p: dict | None = None) -> np.ndarray:
    """Eigenvalues of ``linear_model`` (states [phi, delta, phidot, deltadot]) at each speed: (len, 4) complex."""
    out = []
    for v in np.atleast_1d(speeds):
        F, _ = model.linear_model(p={**(p or {}), "v": float(v)})
        out.append(np.sort_complex(np.linalg.eigvals(F)))
    return np.array(out)


def stability_bounds(model: GeneratedModel, p: dict | None = None) -> tuple[float, float]:
    """Weave and capsize speeds: zero crossings of the weave pair's real part and of the capsize eigenvalue.

    Brackets: weave between 2 and 5.5 m/s, capsize between 5.5 and 9 m/s (where the benchmark
    bicycle has them; another bicycle may need others).
    """

    def weave(v: float) -> float:
        ev = eigenvalues(model, [v], p)[0]
        cplx = ev[np.abs(ev.imag) > 1e-9]
        return float(cplx.real.max())

    def capsize(v: float) -> float:
        ev = eigenvalues(model, [v], p)[0]
        return float(ev[np.abs(ev.imag) <= 1e-9].real.max())

    return (brentq(weave, 2.0, 5.5, xtol=1e-13, rtol=1e-15),
            brentq(capsize, 5.5, 9.0, xtol=1e-13, rtol=1e-15))
