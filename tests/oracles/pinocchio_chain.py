"""Independent oracle for the spatial chain of :mod:`tests.models.chain`: the same links in Pinocchio.

Only the drawn numbers (:func:`tests.models.chain.links`) are shared; the kinematics and
dynamics are Pinocchio's own (``pin.crba``, ``pin.aba``, ``pin.rnea``,
``pin.computeGeneralizedGravity``). Joint i is a ``JointModelRZ``/``JointModelRY`` placed at the
link offset (no rotation) in joint i-1's frame, so Pinocchio's q and v are our q and qd, and its
joint torques are our inputs tau.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from tests.models.chain import G, Link, links

JOINTS = {"z": pin.JointModelRZ, "y": pin.JointModelRY}


def pinocchio_model(n: int, seed: int = 0) -> pin.Model:
    """The n-link chain (seed ``seed``) as a Pinocchio model, gravity ``G`` along -z."""
    return from_links(links(n, seed))


def from_links(chain: list[Link], g: float = G) -> pin.Model:
    """A Pinocchio model of the chain with the numbers ``chain``, gravity ``g`` along -z."""
    model = pin.Model()
    parent = 0  # the universe
    for i, lk in enumerate(chain, start=1):
        placement = pin.SE3(np.eye(3), np.asarray(lk.offset, dtype=float))
        jid = model.addJoint(parent, JOINTS[lk.axis](), placement, f"j{i}")
        model.appendBodyToJoint(jid, pin.Inertia(lk.mass, np.asarray(lk.com, dtype=float), lk.inertia),
                                pin.SE3.Identity())
        parent = jid
    model.gravity.linear = np.array([0.0, 0.0, -g])
    return model
