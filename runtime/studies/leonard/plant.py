"""Leonard's vehicle in the forward-speed chart, the one implementation used by the LQG Monte
Carlo and the MPC study.

State ``[v, phid, x, y, phi]``: ``v`` is the forward speed of the axle midpoint A (and of C)
along the body axis, ``(x, y, phi)`` the pose of C. The speeds of C follow from the
no-side-slip constraint (eq. 21), ``xdot = v sin phi - L_A phidot cos phi``,
``ydot = v cos phi + L_A phidot sin phi``, without a singularity at ``phi = +-90 deg`` (the
generated model's independent speeds ``y_d, phi_d`` would have one there), so a run that
spins out stays finite. ``v`` obeys ``vdot = xdd sin phi + ydd cos phi - L_A phidot^2`` with
``qdd`` from the generated ``forward_dynamics_motor`` (voltages in).
"""

from __future__ import annotations

from typing import Any

import casadi as ca

__all__ = ["speeds_of_C", "forward_speed_rates"]


def speeds_of_C(v: Any, phid: Any, phi: Any, LA: Any) -> tuple[Any, Any, Any]:
    """``(xdot, ydot, phidot)`` of C from the forward speed and the turn rate (eq. 21)."""
    s, c = ca.sin(phi), ca.cos(phi)
    return v * s - LA * phid * c, v * c + LA * phid * s, phid


def forward_speed_rates(forward_dynamics: ca.Function, q: Any, v: Any, phid: Any, u: Any, p: Any,
                        LA: Any) -> tuple[Any, Any, Any]:
    """``(vdot, phiddot, qd)``: rates of the forward-speed state at the pose ``q = [x, y, phi]``.

    ``forward_dynamics`` is the generated ``forward_dynamics_motor`` (SX), ``p`` its parameter
    vector (symbolic or numeric) and ``LA`` its ``L_A`` entry.
    """
    phi = q[2]
    qd = ca.vertcat(*speeds_of_C(v, phid, phi, LA))
    qdd = forward_dynamics(q, qd, u, p)
    vd = qdd[0] * ca.sin(phi) + qdd[1] * ca.cos(phi) - LA * phid**2
    return vd, qdd[2], qd
