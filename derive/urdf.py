"""A model from a URDF file, with Pinocchio's conventions, so results compare without remapping.

The file is read by ``yourdfpy`` (a maintained URDF parser; meshes are not loaded). The robot
becomes an ordinary :class:`~derive.model.Model`, so a user can add loads, sensors, constraints
or a linearization before deriving it:

* **bodies**: every link that a movable joint moves, with the inertias of the links fixed to it
  (``fixed`` joints) merged in; links fixed to the root are the ground (a fixed base); a moving
  link without ``<inertial>`` (nor any link fixed to it) is a massless frame between joints,
  refused as a leaf (its joint would carry no inertia);
* **coordinates and inputs** in Pinocchio's ``buildModelFromUrdf`` order (depth first from the
  root, siblings by joint name): one coordinate per ``revolute`` (angle) or ``prismatic``
  (displacement) joint, named after the joint, and its effort ``tau_<joint>`` (a torque about the
  axis, or a force along it, on the child and its reaction on the parent);
* **frames**: each link's frame is its URDF frame (joint origin, then the joint's motion);
  Newton-Euler gets the joints' reactions (revolute: force and the moment normal to the axis;
  prismatic: the force normal to the axis and the whole moment);
* **gravity** ``g`` (a parameter, 9.81 m/s^2) along -z of the root frame;
* limits, efforts and velocity bounds go to the manifest (``joints``);
* ``model.links`` gives each link's frame, origin point and carrying body, to place contacts,
  loads and sensors on it (e.g. ``md.contact("FL", *md.links["FL_FOOT"][1:])``).

Geometry and inertias are numbers (baked in, as in Pinocchio's model). Direction-cosine entries
within 1e-12 of 0 or +-1 are snapped (``rpy`` of +-pi/2 prints cos as 6e-17), so the graphs keep
their structural zeros.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import sympy as sp
from sympy.physics.mechanics import Point, ReferenceFrame, inertia

from .model import GROUND, Model, ModelError

MIMIC = ("error", "independent")
ROOT = "root_joint"  # the free-flyer's name in Pinocchio's buildModelFromUrdf
SNAP = 1e-12


def load(path: str | Path, name: str | None = None, mimic: str = "error", floating: bool = False) -> Model:
    """The model of a URDF robot, on a fixed base or (``floating``) a free-flying one.

    Parameters
    ----------
    path : str or Path
        The URDF file.
    name : str, optional
        Model name (default: the robot's name), a Python identifier.
    mimic : {"error", "independent"}
        What to do with ``<mimic>`` joints: refuse them (default), or derive them as independent
        joints, as Pinocchio's ``buildModelFromUrdf`` does by default.
    floating : bool
        Give the root link a free joint ``root_joint`` first (Pinocchio's free-flyer: position,
        then the unit quaternion x y z w; linear then angular velocity in the root link's frame).

    Returns
    -------
    Model
        The description; call :func:`derive.pipeline.derive` on it (``python -m derive ROBOT.urdf``
        does all of it).
    """
    import yourdfpy

    path = Path(path)
    if mimic not in MIMIC:
        raise ModelError(f"{path.name}: mimic={mimic!r}; choose one of {', '.join(MIMIC)}")
    try:
        urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    except Exception as exc:  # the parser's own errors name the XML problem
        raise ModelError(f"{path}: not a readable URDF ({type(exc).__name__}: {exc})") from exc
    model = _Builder(urdf.robot, name or _identifier(urdf.robot.name), path.name, mimic, floating).model
    model.source_file = path
    return model


def _identifier(text: str) -> str:
    out = re.sub(r"\W", "_", text)
    return out if out and not out[0].isdigit() else f"robot_{out}"


def _snap(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    for target in (0.0, 1.0, -1.0):
        a[np.abs(a - target) < SNAP] = target
    return a


class _Builder:
    """Walks the URDF tree once, declaring frames, points, bodies, joints and inputs."""

    def __init__(self, robot, name: str, file: str, mimic: str, floating: bool = False) -> None:
        self.robot, self.file, self.mimic = robot, file, mimic
        self.links = {lk.name: lk for lk in robot.links}
        self.children: dict[str, list] = {}
        child_links = set()
        for j in robot.joints:
            self.children.setdefault(j.parent, []).append(j)
            child_links.add(j.child)
        roots = [lk for lk in self.links if lk not in child_links]
        if len(roots) != 1:
            raise ModelError(f"{file}: a URDF tree has one root link, found {roots}")
        self.md = Model(name, f"{robot.name} (from {file})")
        self.movable = [j for j in self._dfs(roots[0]) if j.type != "fixed"]
        self._check_joints()
        seen: dict[str, str] = {}
        for j in self.movable:  # coordinates and inputs are named after the joints
            ident = _identifier(j.name)
            if ident in seen or ident == "g" or (floating and ident == ROOT):
                raise ModelError(f"{file}: joints {seen.get(ident, 'g (gravity)' if ident == 'g' else ROOT)!r} and "
                                 f"{j.name!r} both name the coordinate {ident!r}; rename one of them")
            seen[ident] = j.name
        self.g = self.md.parameter("g", 9.81, "m/s^2", "gravity (along -z of the root frame)")
        N, O = self.md.inertial_frame("N")
        self.md.gravity(-self.g * N.z)
        # per link: its frame, its origin point, the body that carries it (GROUND for the base)
        self.frame: dict[str, ReferenceFrame] = {roots[0]: N}
        self.origin: dict[str, Point] = {roots[0]: O}
        self.carrier: dict[str, str] = {roots[0]: GROUND}
        self.merged: dict[str, list] = {}  # body -> [(link, R link->body, p link origin in body)]
        self.pose: dict[str, tuple] = {roots[0]: (np.eye(3), np.zeros(3))}
        if floating:  # the root link flies: Pinocchio's free-flyer, first
            root = roots[0]
            self.frame[root], self.origin[root] = self.md.free(ROOT, root)
            self.carrier[root] = root
            self.merged[root] = [root]
        for j in self._dfs(roots[0]):
            self._joint(j)
        for body in [c for c in self.merged]:
            self._body(body)
        self.md.joint_info = {j.name: _limits(j) for j in self.movable}
        self.md.links = {lk: (self.frame[lk], self.origin[lk], self.carrier[lk]) for lk in self.frame}

    @property
    def model(self) -> Model:
        return self.md

    def _dfs(self, link: str) -> list:
        out = []
        for j in sorted(self.children.get(link, []), key=lambda j: j.name):  # Pinocchio: siblings by name
            out.append(j)
            out += self._dfs(j.child)
        return out

    def _check_joints(self) -> None:
        for j in self.movable:
            if j.type == "floating" or j.type == "planar":
                raise ModelError(f"{self.file}: joint {j.name!r} is {j.type}; joints with several coordinates "
                                 "(a floating base) are not supported by the URDF import yet")
            if j.type not in ("revolute", "prismatic", "continuous"):
                raise ModelError(f"{self.file}: joint {j.name!r} has the unknown type {j.type!r}")
            if j.mimic is not None and self.mimic == "error":
                raise ModelError(f"{self.file}: joint {j.name!r} mimics {j.mimic.joint!r}; pass mimic='independent' "
                                 "(--mimic independent) to derive it as an independent joint, as Pinocchio's "
                                 "buildModelFromUrdf does by default")

    def _joint(self, j) -> None:
        parent_frame, parent_origin = self.frame[j.parent], self.origin[j.parent]
        T = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
        R, p = _snap(T[:3, :3]), _snap(T[:3, 3])
        jf = parent_frame if np.array_equal(R, np.eye(3)) else parent_frame.orientnew(
            f"{j.child}_joint", "DCM", sp.Matrix(R.tolist()).applyfunc(sp.Float))
        jp = parent_origin.locatenew(f"{j.name}_origin", _vector(p, parent_frame))
        pose_R, pose_p = self.pose[j.parent]
        if j.type == "fixed":
            self.frame[j.child], self.origin[j.child] = jf, jp
            self.carrier[j.child] = self.carrier[j.parent]
            self.pose[j.child] = (pose_R @ R, pose_p + pose_R @ p)
            self._merge(self.carrier[j.child], j.child)
            return
        axis = _snap(np.asarray(j.axis if j.axis is not None else [1.0, 0.0, 0.0], dtype=float))
        if np.linalg.norm(axis) < SNAP:
            raise ModelError(f"{self.file}: joint {j.name!r} has the zero axis")
        axis = axis / np.linalg.norm(axis)
        a = _vector(axis, jf)
        parent_body, ident = self.carrier[j.parent], _identifier(j.name)
        if j.type == "continuous":  # Pinocchio's unbounded revolute joint: cos and sin of the angle
            child_frame = self.md.continuous(ident, parent_body, j.child, jf, jp, a)
            child_origin = jp
        elif j.type == "revolute":
            child_frame = self.md.revolute(ident, parent_body, j.child, jf, jp, a, self.md.coordinates(ident)[0])
            child_origin = jp
        else:
            qi = self.md.coordinates(ident)[0]
            child_frame, child_origin = self.md.prismatic(_identifier(j.name), parent_body, j.child, jf, jp, a, qi)
        self.frame[j.child], self.origin[j.child], self.carrier[j.child] = child_frame, child_origin, j.child
        self.pose[j.child] = (np.eye(3), np.zeros(3))
        self.merged[j.child] = []
        self._merge(j.child, j.child)

    def _merge(self, body: str, link: str) -> None:
        if body == GROUND:
            return
        self.merged[body].append(link)

    def _body(self, body: str) -> None:
        """One body for a moving link and the links fixed to it: total mass, mass centre, inertia."""
        mass, first, parts = 0.0, np.zeros(3), []
        for link in self.merged[body]:
            inert = self.links[link].inertial
            if inert is None:
                continue
            if not inert.mass:
                if np.any(np.asarray(inert.inertia, dtype=float) != 0):
                    raise ModelError(f"{self.file}: link {link!r} has rotational inertia but no mass")
                continue
            R, p = self.pose[link]
            To = np.eye(4) if inert.origin is None else np.asarray(inert.origin, dtype=float)
            Rc, c = R @ To[:3, :3], p + R @ To[:3, 3]
            I = Rc @ np.asarray(inert.inertia, dtype=float) @ Rc.T
            mass += inert.mass
            first += inert.mass * c
            parts.append((inert.mass, c, I))
        F, O = self.frame[body], self.origin[body]
        if mass <= 0:  # a frame between joints (validation refuses it as a leaf: M would be singular)
            self.md.body(body, O, F, sp.Integer(0))
            return
        com = first / mass
        Ic = sum((I + m * (np.dot(c - com, c - com) * np.eye(3) - np.outer(c - com, c - com)) for m, c, I in parts),
                 np.zeros((3, 3)))
        centre = O.locatenew(f"{body}_com", _vector(com, F))
        f = sp.Float
        self.md.body(body, centre, F, f(mass), inertia_dyadic=inertia(
            F, f(Ic[0, 0]), f(Ic[1, 1]), f(Ic[2, 2]), f(Ic[0, 1]), f(Ic[1, 2]), f(Ic[2, 0])))


def _vector(v: np.ndarray, frame: ReferenceFrame):
    return sum((sp.Float(x) * e for x, e in zip(v, (frame.x, frame.y, frame.z)) if x != 0), 0 * frame.x)


def _limits(j) -> dict:
    lim = j.limit
    out: dict = {"type": j.type}
    if lim is not None:
        for key in ("lower", "upper", "effort", "velocity"):
            val = getattr(lim, key, None)
            if val is not None:
                out[key] = float(val)
    if j.mimic is not None:
        out["mimics"] = {"joint": j.mimic.joint, "multiplier": float(j.mimic.multiplier or 1.0),
                         "offset": float(j.mimic.offset or 0.0), "derived": "independent"}
    return out
