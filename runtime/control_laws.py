"""Guarded computed-torque control for generated models with a partition (HOMER Ch. III, VI).

A model emitted with a partition ``q = [q1, q2]`` has ``pd_control`` (the minimum-norm law
``u = B^T (B B^T)^-1 v``, ``B = Mt^-1 Ht``, ``v = q1dd_r + Mt^-1 ft - Kp e - Kd ed``) and
``control_conditioning`` (the condition number of ``B B^T``). The compiled law divides by
``B B^T`` without looking; :func:`computed_torque` looks first. Where the inputs cannot produce
every ``q1`` acceleration (``B`` loses rank) it raises :class:`SingularConfigurationError`, or,
when asked, returns the damped least-squares input

    u = B^T (B B^T + damping^2 I)^-1 v,

which minimizes ``|B u - v|^2 + damping^2 |u|^2`` and stays bounded (``|u| <= |v| / (2 damping)``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from runtime.model import GeneratedModel, ParamsLike

from runtime.validation import as_gain, as_vector, positive

__all__ = ["SingularConfigurationError", "computed_torque", "damped_least_squares", "REQUIRED_FUNCTIONS"]

#: generated functions :func:`computed_torque` uses (emitted for models with a partition)
REQUIRED_FUNCTIONS = ("control_conditioning", "pd_control", "reduced_mass", "reduced_bias", "reduced_input")


class SingularConfigurationError(np.linalg.LinAlgError):
    """The computed-torque law is (nearly) singular at this configuration.

    Attributes
    ----------
    model : str
        Name of the generated model.
    cond : float
        Condition number of ``B B^T`` (``inf`` or ``nan`` when exactly singular).
    cond_max : float
        The threshold it exceeded.
    q : numpy.ndarray
        The configuration.
    """

    def __init__(self, model: str, cond: float, cond_max: float, q: np.ndarray) -> None:
        self.model, self.cond, self.cond_max, self.q = model, float(cond), float(cond_max), np.array(q, dtype=float)
        qs = "[" + ", ".join(f"{v:.6g}" for v in self.q) + "]"
        super().__init__(
            f"{model}: computed-torque law is singular at q = {qs}: condition number of B B^T "
            f"(B = Mt^-1 Ht) is {self.cond:.3e} > cond_max = {self.cond_max:.1e}, so the inputs cannot "
            f"produce every q1 acceleration here; pass damping=... for a damped least-squares input")


def damped_least_squares(B: np.ndarray, v: np.ndarray, damping: float) -> np.ndarray:
    """``u = B^T (B B^T + damping^2 I)^-1 v`` (Levenberg-Marquardt / Nakamura-Hanafusa).

    Parameters
    ----------
    B : numpy.ndarray, (k, m)
        Input-to-acceleration map.
    v : numpy.ndarray, (k,)
        Demanded acceleration.
    damping : float
        Positive damping, in the units of B's singular values.

    Returns
    -------
    numpy.ndarray, (m,)
    """
    B = np.asarray(B, dtype=float)
    v = as_vector("computed_torque: v", v, B.shape[0], column=True)
    damping = positive("damping", damping)
    gram = B @ B.T + damping**2 * np.eye(B.shape[0])
    return B.T @ scipy.linalg.solve(gram, v, assume_a="pos")


def computed_torque(model: GeneratedModel, q: ArrayLike, qd: ArrayLike, q1dd_r: ArrayLike, e: ArrayLike,
                    ed: ArrayLike, Kp: ArrayLike, Kd: ArrayLike, p: ParamsLike = None, cond_max: float = 1e8,
                    damping: float | None = None) -> np.ndarray:
    """Minimum-norm computed-torque PD input, guarded against singular configurations.

    Parameters
    ----------
    model : runtime.model.GeneratedModel
        A generated model with a partition (it has the functions in ``REQUIRED_FUNCTIONS``).
    q, qd : array_like, (n,)
        Coordinates and speeds (speeds on the constraint manifold).
    q1dd_r, e, ed : array_like, (k,)
        Reference acceleration of q1, tracking error ``e = q1 - q1_ref`` and its rate.
    Kp, Kd : float or array_like, (k,)
        Diagonal gains on ``e`` and ``ed``.
    p : dict, array_like or None
        Parameters (overrides by name, a full vector, or None for the defaults).
    cond_max : float
        Largest accepted condition number of ``B B^T``.
    damping : float, optional
        When given and the condition number exceeds ``cond_max``, return the damped
        least-squares input instead of raising. Below ``cond_max`` the exact law is used
        either way, so damping never biases the tracking away from singularities.

    Returns
    -------
    numpy.ndarray, (m,)
        The input u.

    Raises
    ------
    SingularConfigurationError
        Condition number above ``cond_max`` (or not finite) and no ``damping``.
    ValueError
        Wrong shapes, NaN/Inf, a model without a partition, bad ``cond_max``/``damping``.
    """
    _require(model)
    n = model.pd_control.in_shapes[0][0]
    k = model.reduced_mass.out_shapes[0][0]
    q = as_vector("computed_torque: q", q, n, column=True)
    qd = as_vector("computed_torque: qd", qd, n, column=True)
    q1dd_r = as_vector("computed_torque: q1dd_r", q1dd_r, k, column=True)
    e, ed = as_vector("computed_torque: e", e, k, column=True), as_vector("computed_torque: ed", ed, k, column=True)
    Kp, Kd = as_gain("computed_torque: Kp", Kp, k), as_gain("computed_torque: Kd", Kd, k)
    if not (np.isfinite(cond_max) and cond_max >= 1):
        raise ValueError(f"computed_torque: cond_max must be a finite number >= 1, got {cond_max!r}")
    if damping is not None:
        damping = positive("damping", damping)
    cond = model.control_conditioning(q, p)
    if np.isfinite(cond) and 0 < cond <= cond_max:  # a rounded e_min <= 0 (cond <= 0) is singular too
        return model.pd_control(q, qd, q1dd_r, e, ed, Kp, Kd, p)
    if damping is None:
        raise SingularConfigurationError(model.name, cond, cond_max, q)
    Mt, ft, Ht = model.reduced_mass(q, p), model.reduced_bias(q, qd, p), model.reduced_input(q, p)
    v = q1dd_r + np.linalg.solve(Mt, ft) - Kp * e - Kd * ed
    return damped_least_squares(np.linalg.solve(Mt, Ht), v, damping)


# ---- checks ----------------------------------------------------------------------------------
def _require(model) -> None:
    have = set(getattr(model, "functions", ()))
    missing = [f for f in REQUIRED_FUNCTIONS if f not in have]
    if missing:
        raise ValueError(f"computed_torque: model {getattr(model, 'name', model)!r} lacks {', '.join(missing)}; "
                         "only models emitted with a partition (md.partition) have the computed-torque law")
