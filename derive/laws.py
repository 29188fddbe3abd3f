"""Control laws built from a partition: minimum-norm computed-torque PD and PID (HOMER Ch. III, VI).

    v = q1dd_r + Mt^-1 ft - Kp e - Kd edot            (3.25 with erratum H2: Kp on e, Kd on edot)
    v = q1dd_r + Mt^-1 ft - Kp e - Ki int(e) - Kd edot (6.10)
    u = B^T (B B^T)^-1 v,   B = Mt^-1 Ht             (3.26, minimum-norm, rank-k pseudo-inverse)

With that u, the reduced dynamics give q1dd = B u - Mt^-1 ft = q1dd_r - Kp e - Kd edot.
"""

from __future__ import annotations

import casadi as ca

from .partition import Reduced


def min_norm_input(red: Reduced, v: ca.SX) -> ca.SX:
    """Minimum-norm input with ``B u = v``."""
    B = ca.solve(red.Mt, red.Ht)
    return B.T @ ca.solve(B @ B.T, v)


def feedforward(red: Reduced) -> ca.SX:
    return ca.solve(red.Mt, red.ft)


def gram(red: Reduced) -> ca.SX:
    """B B^T, whose conditioning measures how close the configuration is to singular."""
    B = ca.solve(red.Mt, red.Ht)
    return B @ B.T


def condition_number_spd(S: ca.SX) -> ca.SX:
    """Condition number of a symmetric positive definite 1x1, 2x2 or 3x3 matrix in closed form.

    3x3 uses the trigonometric eigenvalue formula (Smith 1961), so the result is one SX
    expression with no iteration.
    """
    k = S.shape[0]
    if k == 1:
        return ca.SX(1.0)
    if k == 2:
        tr, det = S[0, 0] + S[1, 1], S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        disc = ca.sqrt(ca.fmax((tr / 2) ** 2 - det, 0))
        return (tr / 2 + disc) / ca.fmax(tr / 2 - disc, 0)  # a rounded e_min <= 0 is singular: +inf
    if k != 3:
        raise NotImplementedError("closed-form conditioning is implemented for up to 3 controlled coordinates")
    qm = ca.trace(S) / 3
    p1 = S[0, 1] ** 2 + S[0, 2] ** 2 + S[1, 2] ** 2
    p2 = (S[0, 0] - qm) ** 2 + (S[1, 1] - qm) ** 2 + (S[2, 2] - qm) ** 2 + 2 * p1
    p = ca.sqrt(p2 / 6)
    spread = p > 1e-14 * ca.fabs(qm)  # a multiple of the identity has condition number 1
    p = ca.if_else(spread, p, 1)
    Bm = (S - qm * ca.SX.eye(3)) / p
    r = ca.fmin(ca.fmax(ca.det(Bm) / 2, -1), 1)
    phi = ca.acos(r) / 3
    e_max = qm + 2 * p * ca.cos(phi)
    e_min = ca.fmax(qm + 2 * p * ca.cos(phi + 2 * ca.pi / 3), 0)  # a rounded e_min <= 0 is singular: +inf
    return ca.if_else(spread, e_max / e_min, 1)
