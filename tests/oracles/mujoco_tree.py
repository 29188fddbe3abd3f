"""Independent oracle: a kinematic tree described by numbers, built as MuJoCo's MJCF and simulated there.

A tree is a list of :class:`Body` (parents before children), each with its placement in the
parent's frame, its mass, mass centre and central inertia in its own frame, and the joints
that move it relative to the parent (several joints in one body apply in order, as in MJCF: a
planar base is slide x, slide z, hinge y of one body). Only these numbers are shared with a
test; the kinematics and dynamics are MuJoCo's (``mj_forward``, ``mj_fullM``, ``mj_inverse``).

MuJoCo's conventions (MJCF reference, "Joint"; the state vectors ``qpos`` and ``qvel``):

* ``hinge``: one angle; ``slide``: one displacement, both about / along ``axis`` in the body's
  frame (at the joint's position, here the body's origin);
* ``ball``: ``qpos`` a unit quaternion ``(w, x, y, z)``, the body's orientation relative to its
  parent; ``qvel`` the angular velocity **in the body's frame** (3 entries: nq = 4, nv = 3);
* ``free``: ``qpos`` = position of the body's origin in the world frame (3) then the
  orientation quaternion ``(w, x, y, z)`` (4); ``qvel`` = the linear velocity of the body's
  origin **in the world frame** (3) then the angular velocity **in the body's frame** (3);
  a free joint belongs to a body whose parent is the world;
* ``qfrc_applied`` is a generalized force in ``qvel``'s space (our input torques, when the
  joints are ours), ``qfrc_bias`` = ``C(q, qd) qd + g(q)`` (gravity as a generalized force
  opposing it), so ``M qacc + qfrc_bias = qfrc_applied`` without constraints;
* quaternions are not normalized by ``mj_forward``: pass unit ones.

The model switches off everything that would make MuJoCo's dynamics differ from the rigid
equations of motion: contacts and every other constraint (``<flag contact="disable"
constraint="disable"/>``), and joint armature, damping, stiffness and friction loss stay at
their zero defaults; the integrator is irrelevant (only ``mj_forward`` and ``mj_inverse`` run).
The comparison is then exact to round-off.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

JOINT_TYPES = ("hinge", "slide", "ball", "free")


@dataclass(frozen=True)
class Joint:
    """One joint of a body: ``kind`` one of :data:`JOINT_TYPES`, ``axis`` (hinge, slide) in the body's frame."""

    name: str
    kind: str
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Body:
    """A body of the tree: placement in the parent's frame (``pos``, ``quat`` w x y z), mass,
    mass centre ``com`` and central inertia ``inertia`` (3 x 3) in its own frame. A body of zero
    mass is a massless frame (MuJoCo requires mass on the moving bodies below it)."""

    name: str
    parent: str | None  # None: the world
    pos: tuple[float, float, float]
    mass: float
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    joints: tuple[Joint, ...] = ()
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


def _numbers(v) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(v))


def mjcf(bodies: list[Body], gravity: tuple[float, float, float] = (0.0, 0.0, -9.81), name: str = "tree") -> str:
    """The MJCF text of the tree (see the module docstring for what is switched off)."""
    known = {None}
    children: dict = {}
    for b in bodies:
        if b.parent not in known:
            raise ValueError(f"body {b.name!r}: parent {b.parent!r} is not declared before it")
        known.add(b.name)
        children.setdefault(b.parent, []).append(b)
        for j in b.joints:
            if j.kind not in JOINT_TYPES:
                raise ValueError(f"body {b.name!r}: joint {j.name!r} of kind {j.kind!r}; kinds: {JOINT_TYPES}")
            if b.mass <= 0:
                raise ValueError(f"body {b.name!r} has joints but no mass, which MuJoCo refuses; give its joints "
                                 "to the next body with mass (several joints of one body apply in order)")
            if j.kind == "free" and (b.parent is not None or len(b.joints) != 1):
                raise ValueError(f"body {b.name!r}: a free joint is the only joint of a child of the world")

    def body_xml(b: Body, indent: str) -> str:
        I = np.asarray(b.inertia, dtype=float)
        full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]  # MJCF's fullinertia order
        lines = [f'{indent}<body name="{b.name}" pos="{_numbers(b.pos)}" quat="{_numbers(b.quat)}">']
        for j in b.joints:
            axis = "" if j.kind in ("ball", "free") else f' axis="{_numbers(j.axis)}"'
            lines.append(f'{indent}  <joint name="{j.name}" type="{j.kind}"{axis}/>')
        if b.mass > 0:
            lines.append(f'{indent}  <inertial pos="{_numbers(b.com)}" mass="{float(b.mass)!r}" '
                         f'fullinertia="{_numbers(full)}"/>')
        lines += [body_xml(c, indent + "  ") for c in children.get(b.name, [])]
        lines.append(f"{indent}</body>")
        return "\n".join(lines)

    world = "\n".join(body_xml(b, "    ") for b in children.get(None, []))
    return f"""<mujoco model="{name}">
  <compiler angle="radian" inertiafromgeom="false" boundmass="0" boundinertia="0"/>
  <option gravity="{_numbers(gravity)}">
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody>
{world}
  </worldbody>
</mujoco>
"""


class Tree:
    """A compiled MuJoCo model of the tree and its data, with the quantities the tests compare."""

    def __init__(self, bodies: list[Body], gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)) -> None:
        self.xml = mjcf(bodies, gravity)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        return int(self.model.nv)

    def _forward(self, qpos, qvel, tau=None) -> None:
        d = self.data
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        d.qfrc_applied[:] = 0 if tau is None else tau
        d.ctrl[:] = 0
        mujoco.mj_forward(self.model, d)

    def mass_matrix(self, qpos) -> np.ndarray:
        """M(q) (``mj_fullM`` of the factorized inertia after ``mj_forward``), nv x nv."""
        self._forward(qpos, np.zeros(self.nv))
        M = np.zeros((self.nv, self.nv))
        mujoco.mj_fullM(self.model, self.data, M)
        return M

    def forward_dynamics(self, qpos, qvel, tau) -> np.ndarray:
        """qacc of ``mj_forward`` with ``tau`` as ``qfrc_applied``."""
        self._forward(qpos, qvel, tau)
        return self.data.qacc.copy()

    def bias(self, qpos, qvel) -> np.ndarray:
        """``qfrc_bias`` = C(q, qd) qd + g(q)."""
        self._forward(qpos, qvel)
        return self.data.qfrc_bias.copy()

    def inverse_dynamics(self, qpos, qvel, qacc) -> np.ndarray:
        """``qfrc_inverse`` of ``mj_inverse``: M qacc + C qd + g."""
        d = self.data
        d.qpos[:], d.qvel[:], d.qacc[:] = qpos, qvel, qacc
        d.qfrc_applied[:] = 0
        mujoco.mj_inverse(self.model, d)
        return d.qfrc_inverse.copy()
