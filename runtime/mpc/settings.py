"""Settings of the LTV-MPC: horizon, weights, bounds, discretization, OSQP options."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from runtime.validation import as_bound, as_matrix

__all__ = ["MPCSettings"]


def _weight(name: str, value, size: int | None = None, definite: bool = False) -> np.ndarray:
    """A weight matrix (scalars and vectors become ``1 x 1``/rows), checked symmetric PSD/PD."""
    return as_matrix(f"MPCSettings.{name}", np.array(value, dtype=float, ndmin=2), rows=size,
                     psd=not definite, pd=definite)


@dataclass
class MPCSettings:
    """Settings of :class:`LTVMPC`.

    Parameters
    ----------
    horizon : int
        Number of stages ``N`` (``N >= 1``).
    Ts : float
        Sampling period in seconds.
    Q, R : array_like
        Stage weights, ``(nx, nx)`` symmetric positive semidefinite and
        ``(nu, nu)`` symmetric positive definite. They fix ``nx`` and ``nu``.
    P : array_like, optional
        Terminal weight ``(nx, nx)``. ``None``: DARE solution of the
        linearization at ``terminal_point`` or at the reference end.
    terminal_point : tuple of array_like, optional
        ``(x, u)`` where the DARE linearization is taken; ``None``: the last
        state and input of the first reference window.
    u_min, u_max, x_min, x_max : array_like, optional
        Box bounds (scalars broadcast; ``-inf``/``inf`` entries mean none).
        Input bounds hold on ``u_0..u_{N-1}``, state bounds on ``x_1..x_N``.
    discretization : {"zoh", "rk4", "discrete"}
        How the plant function is turned into stage models (module docstring).
    rk4_substeps : int
        RK4 substeps per period for ``"rk4"``.
    expm_order, expm_squarings : int, optional
        Taylor degree and number of squarings of the ZOH exponential;
        ``None`` chooses them at setup from the first linearization.
    linearize_about : {"previous", "reference"}
        ``"previous"``: the last accepted plan shifted by one stage, with the
        measured state as first point (the reference when there is no plan);
        ``"reference"``: the reference window, all stages.
    eps_abs, eps_rel, max_iter, warm_start, polish, check_termination
        OSQP settings (``warm_start`` also switches the shifted warm start).
        ``check_termination`` defaults to 5 rather than OSQP's 25: with the
        shifted warm start most steps converge in 5-10 iterations.
    equilibration : {"setup", "osqp"}
        ``"setup"``: ``scaling`` Ruiz passes (OSQP's algorithm: KKT column
        and row infinity norms, then a cost factor) are computed once on the
        first QP and applied by the controller, with OSQP's own scaling off.
        OSQP re-runs its equilibration on every matrix update; skipping that
        leaves the numeric refactorization alone (``bench/mpc.py`` measures
        it). OSQP's tolerances then apply to the
        equilibrated problem. ``"osqp"``: leave the scaling to OSQP.
    scaling : int
        Number of Ruiz passes (OSQP's ``scaling``; 0 disables scaling).
    jit : bool
        Compile the horizon linearization to C with the system compiler
        (CasADi ``jit``, ``gcc -O2``, once at setup): several times faster
        than CasADi's virtual machine per step (``bench/mpc.py`` compares
        both). Falls back to the virtual machine, with a warning, when
        compilation fails or the model calls ``casadi.external`` functions
        (already compiled; the JIT object could not link against them).
    accept_inaccurate : bool
        Accept OSQP's ``solved inaccurate`` (counted in ``MPCStats.inaccurate``).
    osqp_options : dict
        Further OSQP settings passed to ``setup`` (e.g. ``rho``,
        ``adaptive_rho``); ``scaling`` goes through the field above.
    """

    horizon: int
    Ts: float
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray | None = None
    terminal_point: tuple[np.ndarray, np.ndarray] | None = None
    # bounds: a scalar, an array or None when given; (nu,) / (nx,) float arrays after construction
    u_min: Any = None
    u_max: Any = None
    x_min: Any = None
    x_max: Any = None
    discretization: Literal["zoh", "rk4", "discrete"] = "zoh"
    rk4_substeps: int = 1
    expm_order: int | None = None
    expm_squarings: int | None = None
    linearize_about: Literal["previous", "reference"] = "previous"
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    max_iter: int = 4000
    warm_start: bool = True
    polish: bool = False
    check_termination: int = 5
    equilibration: Literal["setup", "osqp"] = "setup"
    scaling: int = 10
    jit: bool = False
    accept_inaccurate: bool = True
    osqp_options: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"MPCSettings.horizon: expected an integer >= 1, got {self.horizon!r}")
        if not (np.isfinite(self.Ts) and self.Ts > 0):
            raise ValueError(f"MPCSettings.Ts: expected a finite positive period, got {self.Ts!r}")
        self.Q = _weight("Q", self.Q)
        nx = self.Q.shape[0]
        self.R = _weight("R", self.R, definite=True)
        nu = self.R.shape[0]
        if self.P is not None:
            self.P = _weight("P", self.P, nx)
        self.u_min = as_bound("MPCSettings.u_min", self.u_min, nu, -np.inf)
        self.u_max = as_bound("MPCSettings.u_max", self.u_max, nu, np.inf)
        self.x_min = as_bound("MPCSettings.x_min", self.x_min, nx, -np.inf)
        self.x_max = as_bound("MPCSettings.x_max", self.x_max, nx, np.inf)
        for lo, hi, what in ((self.u_min, self.u_max, "u"), (self.x_min, self.x_max, "x")):
            if np.any(lo > hi):
                bad = np.flatnonzero(lo > hi)
                raise ValueError(f"MPCSettings.{what}_min > {what}_max at {bad}")
        if self.terminal_point is not None:
            xt, ut = self.terminal_point
            xt = as_bound("MPCSettings.terminal_point[0]", xt, nx, np.nan)
            ut = as_bound("MPCSettings.terminal_point[1]", ut, nu, np.nan)
            if not (np.isfinite(xt).all() and np.isfinite(ut).all()):
                raise ValueError("MPCSettings.terminal_point: must be finite")
            self.terminal_point = (xt, ut)
        if self.discretization not in ("zoh", "rk4", "discrete"):
            raise ValueError(f"MPCSettings.discretization: unknown {self.discretization!r}")
        if self.linearize_about not in ("previous", "reference"):
            raise ValueError(f"MPCSettings.linearize_about: unknown {self.linearize_about!r}")
        for name in ("rk4_substeps", "max_iter", "check_termination"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MPCSettings.{name}: expected >= 1, got {getattr(self, name)!r}")
        if self.expm_order is not None and self.expm_order < 1:
            raise ValueError(f"MPCSettings.expm_order: expected >= 1, got {self.expm_order}")
        if self.expm_squarings is not None and self.expm_squarings < 0:
            raise ValueError(
                f"MPCSettings.expm_squarings: expected >= 0, got {self.expm_squarings}")
        if self.equilibration not in ("setup", "osqp"):
            raise ValueError(f"MPCSettings.equilibration: unknown {self.equilibration!r}")
        if int(self.scaling) < 0:
            raise ValueError(f"MPCSettings.scaling: expected >= 0, got {self.scaling!r}")
        if "scaling" in self.osqp_options:
            raise ValueError("MPCSettings.osqp_options: set 'scaling' through MPCSettings.scaling")
        if not (self.eps_abs >= 0 and self.eps_rel >= 0):
            raise ValueError("MPCSettings.eps_abs/eps_rel: expected non-negative tolerances")

    @property
    def nx(self) -> int:
        """State dimension (from ``Q``)."""
        return self.Q.shape[0]

    @property
    def nu(self) -> int:
        """Input dimension (from ``R``)."""
        return self.R.shape[0]
