"""A spatial serial chain of n revolute links, the scaling test model (Pinocchio is its oracle).

Conventions (the same in :mod:`tests.oracles.pinocchio_chain`): N is the inertial frame, gravity
``g`` along -N.z. Joint i (i = 1..n) sits at ``offset[i]`` from joint i-1 (from the origin for
i = 1), expressed in link i-1's frame (N for i = 1); its axis is z, y, y, z, z, y, y, z, ...
(the pattern z y y z repeats) of link i-1's frame, and link i's frame is link i-1's turned by
``q_i`` about that axis (no constant rotation between links: q = 0 puts every frame parallel to
N). Link i has mass ``mass[i]``, its mass centre at ``com[i]`` from joint i in its own frame, and
a full central inertia ``inertia[i]`` in its own frame (a box's principal moments turned by a
random rotation: all six entries nonzero, positive definite, triangle inequality). The input
``tau_i`` acts on link i about the joint axis and its reaction on link i-1 (Pinocchio's joint
torque). The numbers are drawn once from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sympy as sp
from scipy.spatial.transform import Rotation
from sympy.physics.mechanics import inertia

from derive.model import GROUND, Model

AXES = "zyyz"  # joint i turns about AXES[(i - 1) % 4] of its parent's frame
G = 9.81  # m/s^2
DECIMALS = 6  # the drawn numbers are rounded, so literals read the same in every language


@dataclass(frozen=True)
class Link:
    """One link's numbers (SI): joint offset from the previous joint, mass, mass centre, inertia."""

    axis: str  # "z" or "y"
    offset: np.ndarray  # (3,) in the parent's frame, m
    mass: float  # kg
    com: np.ndarray  # (3,) from the joint, in the link's frame, m
    inertia: np.ndarray  # (3, 3) central, in the link's frame, kg m^2


def links(n: int, seed: int = 0) -> list[Link]:
    """The chain's numbers: links 0.1-0.5 m long, masses 0.5-5 kg, every component nonzero."""
    if n < 1:
        raise ValueError(f"a chain needs at least one link, got n = {n}")
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        direction = rng.choice([-1.0, 1.0], 3) * rng.uniform(0.3, 1.0, 3)
        offset = rng.uniform(0.1, 0.5) * direction / np.linalg.norm(direction)
        mass = rng.uniform(0.5, 5.0)
        com = rng.choice([-1.0, 1.0], 3) * rng.uniform(0.02, 0.15, 3)
        lx, ly, lz = rng.uniform(0.05, 0.4, 3)  # a box of these sides: its moments obey the triangle inequality
        principal = mass / 12 * np.diag([ly**2 + lz**2, lx**2 + lz**2, lx**2 + ly**2])
        R = Rotation.random(random_state=rng).as_matrix()
        out.append(Link(AXES[i % 4], offset.round(DECIMALS), round(mass, DECIMALS), com.round(DECIMALS),
                        (R @ principal @ R.T).round(DECIMALS)))
    return out


INERTIA_ENTRIES = (("xx", (0, 0)), ("yy", (1, 1)), ("zz", (2, 2)), ("xy", (0, 1)), ("yz", (1, 2)), ("zx", (2, 0)))


def parameter_values(chain: list[Link], g: float = G) -> dict[str, float]:
    """The symbolic model's parameters (by name) for the numbers ``chain``, e.g. of another seed."""
    vals = {"g": g}
    for i, lk in enumerate(chain, start=1):
        vals.update({f"a{i}_{k}": float(v) for k, v in zip("xyz", lk.offset)})
        vals.update({f"c{i}_{k}": float(v) for k, v in zip("xyz", lk.com)})
        vals[f"m{i}"] = lk.mass
        vals.update({f"I{i}_{k}": float(lk.inertia[rc]) for k, rc in INERTIA_ENTRIES})
    return vals


def build(n: int, *, symbolic: bool = False, seed: int = 0) -> Model:
    """The n-link chain as a model description.

    Parameters
    ----------
    n : int
        Number of links (and joints, coordinates ``q1..qn``, inputs ``tau1..taun``).
    symbolic : bool
        Declare the geometry, masses, inertias and ``g`` as model parameters (defaults: the drawn
        numbers), so random-parameter cross-checks exercise them; otherwise they are literals.
    seed : int
        Seed of the drawn numbers.

    Returns
    -------
    Model
        Named ``chain<n>`` (``chain<n>_sym`` when symbolic).
    """
    md = Model(f"chain{n}{'_sym' if symbolic else ''}", f"{n}-link spatial revolute chain (seed {seed})")

    def number(name: str, value: float, unit: str, doc: str) -> sp.Expr:
        return md.parameter(name, value, unit, doc) if symbolic else sp.Float(value)

    g = number("g", G, "m/s^2", "gravity (along -N.z)")
    qs = md.coordinates(" ".join(f"q{i}" for i in range(1, n + 1)))
    taus = md.input(" ".join(f"tau{i}" for i in range(1, n + 1)))
    N, O = md.inertial_frame("N")
    md.gravity(-g * N.z)
    parent_frame, parent_joint, parent = N, O, GROUND
    for i, (lk, qi, tau) in enumerate(zip(links(n, seed), qs, taus), start=1):
        a = [number(f"a{i}_{k}", v, "m", f"joint {i} offset from joint {i - 1}, {k} in link {i - 1}'s frame")
             for k, v in zip("xyz", lk.offset)]
        c = [number(f"c{i}_{k}", v, "m", f"link {i} mass centre from joint {i}, {k} in its frame")
             for k, v in zip("xyz", lk.com)]
        m = number(f"m{i}", lk.mass, "kg", f"link {i} mass")
        I6 = [number(f"I{i}_{k}", float(lk.inertia[rc]), "kg m^2", f"link {i} central inertia entry {k} in its frame")
              for k, rc in INERTIA_ENTRIES]
        axis = getattr(parent_frame, lk.axis)
        F = parent_frame.orientnew(f"L{i}", "Axis", [qi, axis])
        joint = parent_joint.locatenew(f"J{i}", a[0] * parent_frame.x + a[1] * parent_frame.y + a[2] * parent_frame.z)
        centre = joint.locatenew(f"G{i}", c[0] * F.x + c[1] * F.y + c[2] * F.z)
        md.body(f"link{i}", centre, F, m, inertia_dyadic=inertia(F, *I6))
        md.joint(f"j{i}", parent, f"link{i}", joint, axis=axis)
        md.torque(tau * axis, f"link{i}")
        if parent != GROUND:
            md.torque(-tau * axis, parent)
        parent_frame, parent_joint, parent = F, joint, f"link{i}"
    return md
