"""A floating body with a spherical pendulum hanging from it: free and spherical joints (quaternions).

Built in code for the tests (oracles: Pinocchio's free-flyer and spherical joints, MuJoCo's free
and ball joints). The inertias are full (products of inertia) and the mass centres off the joint
points, so every term of the spatial inertia is exercised.
"""

from __future__ import annotations

import numpy as np

from derive.model import Model

BODY = {"mass": 1.3, "com": [0.1, 0.05, -0.02],
        "inertia": [[0.1, 0.01, 0.015], [0.01, 0.2, -0.02], [0.015, -0.02, 0.25]]}
LINK = {"mass": 0.4, "com": [0.01, 0.0, -0.3], "inertia": [[0.01, 0.0, 0.0], [0.0, 0.012, 0.0], [0.0, 0.0, 0.003]]}
BALL = [0.2, 0.0, 0.0]  # the spherical joint's centre in the body's frame
GRAVITY = 9.81


def build(pendulum: bool = True) -> Model:
    md = Model("free_body" if pendulum else "free_body_alone", "a floating body (and a spherical pendulum)")
    N, _ = md.inertial_frame()
    g = md.parameter("g", GRAVITY, "m/s^2", "gravity along -z")
    B, origin = md.free("base", "body")
    I = np.array(BODY["inertia"])
    md.body("body", origin.locatenew("G", sum((c * e for c, e in zip(BODY["com"], (B.x, B.y, B.z))), 0 * B.x)), B,
            BODY["mass"], ixx=I[0, 0], iyy=I[1, 1], izz=I[2, 2], ixy=I[0, 1], iyz=I[1, 2], izx=I[2, 0])
    md.gravity(-g * N.z)
    if pendulum:
        J = origin.locatenew("J", BALL[0] * B.x + BALL[1] * B.y + BALL[2] * B.z)
        L = md.spherical("ball", "body", "link", B, J, actuated=True)
        c = LINK["com"]
        Il = np.array(LINK["inertia"])
        md.body("link", J.locatenew("Gl", c[0] * L.x + c[1] * L.y + c[2] * L.z), L, LINK["mass"],
                ixx=Il[0, 0], iyy=Il[1, 1], izz=Il[2, 2])
    return md


def mjcf(pendulum: bool = True) -> str:
    """The same model for MuJoCo (free joint, ball joint; no contacts, armature or damping)."""
    def inertial(b):
        I = np.array(b["inertia"])
        full = " ".join(f"{v:.17g}" for v in (I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]))
        pos = " ".join(f"{v:.17g}" for v in b["com"])
        return f'<inertial pos="{pos}" mass="{b["mass"]:.17g}" fullinertia="{full}"/>'
    link = (f'<body name="link" pos="{" ".join(map(str, BALL))}"><joint name="ball" type="ball"/>{inertial(LINK)}'
            "</body>") if pendulum else ""
    return (f'<mujoco><option gravity="0 0 -{GRAVITY}"><flag contact="disable"/></option><worldbody>'
            f'<body name="body"><freejoint name="base"/>{inertial(BODY)}{link}</body></worldbody></mujoco>')
