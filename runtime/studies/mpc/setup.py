"""MPC study setup: periods, weights, limits and the reference type (loops return
:class:`runtime.closed_loop.ClosedLoopRun`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from runtime.mpc import LTVMPC
from runtime.studies.homer.setup import table3_gains
from runtime.studies.leonard.setup import Q1, Q2

LEONARD_TS = 0.2
LEONARD_LIMIT = 24.0  # V, correction about the nominal voltage (module docstring)
LEONARD_Q, LEONARD_R = Q1, Q2  # the LQR weights of eq. 96, as in the navigation study
LEONARD_STATES = ("v", "phid", "x", "y", "phi")
HOMER_TS = 0.04  # 25 Hz, the thesis' controller rate
HOMER_SUBSTEPS = 4
HOMER_GAINS = table3_gains(0.0)  # K_P, K_D of the zero-latency simulation (Table III)
# HOMER MPC weights on [x, y, psi, theta1..3, xd, yd, psid] and the six wheel forces:
# 1 mm / 1 mrad of pose error cost about as much as 3 N of force.
HOMER_Q = np.diag([1e4, 1e4, 1e4, 0.0, 0.0, 0.0, 1e2, 1e2, 1e2])
HOMER_R = np.eye(6) * 1e-3


# =========================================================================== data
@dataclass
class Reference:
    """A state and input reference sampled at ``Ts``.

    Attributes
    ----------
    t : ndarray, shape (T,)
    x : ndarray, shape (T, nx)
    u : ndarray, shape (T, nu)
        Feed-forward input that makes ``x`` a trajectory of the model.
    info : dict
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    info: dict = field(default_factory=dict)


def _timing(times: np.ndarray) -> dict:
    """Median, p95 and max of the per-step times without the first (setup) step."""
    t = times[1:] if times.size > 1 else times
    return {"median_step_s": float(np.median(t)), "p95_step_s": float(np.percentile(t, 95)),
            "max_step_s": float(t.max()), "setup_step_s": float(times[0])}


def _mpc_stats(mpc: LTVMPC) -> dict:
    st = mpc.stats
    return {"fallbacks": int(st.fallbacks), "inaccurate": int(st.inaccurate),
            "status_counts": dict(st.status_names), "steps": int(st.steps)}


