"""Configuration spaces of joints whose coordinates are not integrals of their speeds (CasADi SX).

A continuous revolute joint (``cos, sin``), a spherical joint (a unit quaternion ``x y z w``) and
a free joint (position and unit quaternion, Pinocchio's free-flyer) have more coordinates than
speeds. The speeds are body-frame velocities, and the configuration moves on a Lie group:
``integrate(q, v) = q exp(v)`` and ``difference(q0, q1) = log(q0^-1 q1)``, as Pinocchio's
``integrate`` and ``difference``.

The derivation never differentiates with respect to a quaternion. It works in a *chart*
``q = q0 * c(delta)`` centred at the evaluation point, with ``delta`` as many tangent coordinates as
the joint has speeds, and evaluates everything at ``delta = 0``. The chart is smooth (no division
by an angle) and agrees with the exponential map to second order, so at ``delta = 0`` the chart's
rates are the body-frame speeds and its accelerations are the speeds' rates: Lagrange's, Kane's and
Newton-Euler's equations in the chart are the equations in the speeds, and their Jacobians with
respect to ``(delta, v)`` are the linearization in the tangent space.
"""

from __future__ import annotations

import casadi as ca

KINDS = ("circle", "quaternion", "free")
NQ = {"circle": 2, "quaternion": 4, "free": 7}
NV = {"circle": 1, "quaternion": 3, "free": 6}
SMALL = 1e-4  # angle squared below which the series replace sin/cos ratios (their error is far below eps)
CANCELS = 1e-2  # the same for the ratios that cancel (t - sin t): four terms, error below eps there


def quat_mul(a: ca.SX, b: ca.SX) -> ca.SX:
    """Hamilton product of quaternions stored x y z w."""
    av, aw, bv, bw = a[:3], a[3], b[:3], b[3]
    return ca.vertcat(aw * bv + bw * av + ca.cross(av, bv), aw * bw - ca.dot(av, bv))


def quat_conj(a: ca.SX) -> ca.SX:
    return ca.vertcat(-a[:3], a[3])


def quat_matrix(a: ca.SX) -> ca.SX:
    """Rotation matrix of a unit quaternion (x y z w): components in the rotated frame to the reference's."""
    x, y, z, w = a[0], a[1], a[2], a[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        ca.horzcat(2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        ca.horzcat(2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)))


def _series(t2: ca.SX, exact: ca.SX, coefs: tuple[float, ...], below: float = SMALL) -> ca.SX:
    """``exact`` (a function of the angle squared ``t2``), its series ``sum c_k t2^k`` below ``below``."""
    approx = ca.SX(coefs[-1])
    for c in reversed(coefs[:-1]):
        approx = c + t2 * approx
    return ca.if_else(t2 < below, approx, exact)


def exp3(w: ca.SX) -> ca.SX:
    """The unit quaternion of the rotation vector ``w``."""
    t2 = ca.dot(w, w)
    t = ca.sqrt(t2 + (t2 < SMALL))  # never 0 where the exact branch is taken
    s = _series(t2, ca.sin(t / 2) / t, (0.5, -1 / 48, 1 / 3840))
    c = _series(t2, ca.cos(t / 2), (1.0, -1 / 8, 1 / 384))
    return ca.vertcat(s * w, c)


def log3(a: ca.SX) -> ca.SX:
    """The rotation vector (angle at most pi) of a unit quaternion."""
    a = ca.if_else(a[3] < 0, -a, a)  # q and -q are the same rotation: take the short way
    v, w = a[:3], a[3]
    s2 = ca.dot(v, v)
    s = ca.sqrt(s2 + (s2 < SMALL * 1e-4))
    # angle / sin(angle / 2) = 2 atan2(s, w) / s; near zero 2 / w (1 - s^2 / (3 w^2)) is the series
    exact = 2 * ca.atan2(s, w) / s
    approx = 2 / w * (1 - s2 / (3 * w * w))
    return ca.if_else(s2 < SMALL * 1e-4, approx, exact) * v


def _V(w: ca.SX) -> ca.SX:
    """The left Jacobian of SO(3): the translation of exp6 is ``V(w) v``."""
    t2 = ca.dot(w, w)
    t = ca.sqrt(t2 + (t2 < CANCELS))
    a = _series(t2, 2 * ca.sin(t / 2) ** 2 / t2, (1 / 2, -1 / 24, 1 / 720, -1 / 40320), CANCELS)
    b = _series(t2, (t - ca.sin(t)) / (t2 * t), (1 / 6, -1 / 120, 1 / 5040, -1 / 362880), CANCELS)
    W = ca.skew(w)
    return ca.SX.eye(3) + a * W + b * (W @ W)


def _V_inv(w: ca.SX) -> ca.SX:
    t2 = ca.dot(w, w)
    t = ca.sqrt(t2 + (t2 < CANCELS))
    # 1 - t sin t / (2 (1 - cos t)) = 1 - (t / 2) cot(t / 2)
    c = _series(t2, (1 - t / 2 * ca.cos(t / 2) / ca.sin(t / 2)) / t2, (1 / 12, 1 / 720, 1 / 30240, 1 / 1209600),
                CANCELS)
    W = ca.skew(w)
    return ca.SX.eye(3) - 0.5 * W + c * (W @ W)


def _unit(a: ca.SX) -> ca.SX:
    return a / ca.norm_2(a)


def _chart_rotation(d: ca.SX) -> ca.SX:
    """The chart's quaternion: ``[d / 2; 1]`` normalized, an angle of 2 atan(|d| / 2) = |d| + O(|d|^3)."""
    return ca.vertcat(d / 2, 1) / ca.sqrt(1 + ca.dot(d, d) / 4)


def chart(kind: str, q0: ca.SX, d: ca.SX) -> ca.SX:
    """The configuration ``q0 * c(d)`` of a joint's chart centred at ``q0`` (normalized there)."""
    if kind == "circle":
        z0 = _unit(q0)
        dz = ca.vertcat(1, d[0]) / ca.sqrt(1 + d[0] * d[0])  # an angle of atan(d) = d + O(d^3)
        return ca.vertcat(z0[0] * dz[0] - z0[1] * dz[1], z0[1] * dz[0] + z0[0] * dz[1])
    if kind == "quaternion":
        return quat_mul(_unit(q0), _chart_rotation(d))
    if kind == "free":
        r0 = _unit(q0[3:])
        dl, dw = d[:3], d[3:]
        # the second-order term makes the chart's accelerations the body-frame ones (as exp6's V)
        p = q0[:3] + quat_matrix(r0) @ (dl + ca.cross(dw, dl) / 2)
        return ca.vertcat(p, quat_mul(r0, _chart_rotation(dw)))
    raise ValueError(f"unknown configuration space {kind!r}; kinds: {', '.join(KINDS)}")


def integrate(kind: str, q: ca.SX, v: ca.SX) -> ca.SX:
    """``q exp(v)``: the configuration reached from ``q`` with the constant body-frame speeds ``v`` in unit time."""
    if kind == "circle":
        c, s = ca.cos(v[0]), ca.sin(v[0])
        return ca.vertcat(q[0] * c - q[1] * s, q[1] * c + q[0] * s)
    if kind == "quaternion":
        return quat_mul(q, exp3(v))
    if kind == "free":
        return ca.vertcat(q[:3] + quat_matrix(q[3:]) @ (_V(v[3:]) @ v[:3]), quat_mul(q[3:], exp3(v[3:])))
    raise ValueError(f"unknown configuration space {kind!r}; kinds: {', '.join(KINDS)}")


def difference(kind: str, q0: ca.SX, q1: ca.SX) -> ca.SX:
    """``log(q0^-1 q1)``: the body-frame speeds that take ``q0`` to ``q1`` in unit time."""
    if kind == "circle":
        return ca.atan2(q0[0] * q1[1] - q0[1] * q1[0], q0[0] * q1[0] + q0[1] * q1[1])
    if kind == "quaternion":
        return log3(quat_mul(quat_conj(q0), q1))
    if kind == "free":
        w = log3(quat_mul(quat_conj(q0[3:]), q1[3:]))
        return ca.vertcat(_V_inv(w) @ (quat_matrix(q0[3:]).T @ (q1[:3] - q0[:3])), w)
    raise ValueError(f"unknown configuration space {kind!r}; kinds: {', '.join(KINDS)}")


def bracket(kind: str, a: ca.SX, b: ca.SX) -> ca.SX:
    """The Lie bracket ``[a, b]`` of two tangent vectors (zero for the circle and for plain coordinates)."""
    if kind == "circle":
        return ca.SX.zeros(1, 1)
    if kind == "quaternion":
        return ca.cross(a, b)
    if kind == "free":
        return ca.vertcat(ca.cross(a[3:], b[:3]) - ca.cross(b[3:], a[:3]), ca.cross(a[3:], b[3:]))
    raise ValueError(f"unknown configuration space {kind!r}; kinds: {', '.join(KINDS)}")


def rates(kind: str, q: ca.SX, v: ca.SX) -> ca.SX:
    """The coordinates' time derivatives for the body-frame speeds ``v`` (the kinematic map)."""
    if kind == "circle":
        return ca.vertcat(-q[1], q[0]) * v[0]
    if kind == "quaternion":
        return quat_mul(q, ca.vertcat(v, 0)) / 2
    if kind == "free":
        return ca.vertcat(quat_matrix(q[3:]) @ v[:3], quat_mul(q[3:], ca.vertcat(v[3:], 0)) / 2)
    raise ValueError(f"unknown configuration space {kind!r}; kinds: {', '.join(KINDS)}")


def neutral(kind: str) -> list[float]:
    """The identity configuration."""
    return {"circle": [1.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0], "free": [0.0] * 6 + [1.0]}[kind]
