"""Recursive dynamics of a model's kinematic tree, built as CasADi SX over the tree.

The bodies of a model form a tree when every body hangs from at most one joint
(:meth:`Model.joint`; a body without one hangs from the ground) and every coordinate moves
exactly one body relative to its parent. On such a tree the classic recursive algorithms
(Featherstone, *Rigid Body Dynamics Algorithms*, 2008) give graphs whose size grows like the
algorithms' work, where the flattened closed forms grow as n^2 to n^3:

* articulated-body algorithm (forward dynamics): O(n);
* composite-rigid-body algorithm (mass matrix): O(n d), d the depth of the tree;
* recursive Newton-Euler (inverse dynamics, generalized gravity): O(n).

Constraints (loops, rolling contacts, no-slip rows) sit on top as multipliers through the
Schur complement: ``qdd = qdd_free + M^-1 A^T lam`` with ``(A M^-1 A^T) lam = -Adot qd - A qdd_free``,
each column of ``M^-1 A^T`` one articulated-body pass that reuses the articulated inertias.

Every body gets a spatial frame: its own reference frame, with origin at its joint's point
(the body's mass centre when it hangs from the ground or its joint has no point). Spatial
vectors are [angular; linear] in that frame. The joint between a body and its parent is read
off the model: the rotation ``E`` (child components from parent components) and the offset
``r`` of the child's origin from the parent's (parent components) are composed in SX from the
adjacent frames' direction cosines and the points' offsets (SymPy never multiplies them); the
motion subspace ``S`` is the Jacobian of the relative spatial velocity with respect to the
joint's speeds (exact, by AD), made structurally constant in every coordinate it does not
depend on (a revolute joint's ``S`` is a constant axis).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np
from sympy.physics.mechanics import Point, ReferenceFrame
from sympy.physics.vector import Vector

from .equations import mode_loads
from .model import GROUND, Model

if TYPE_CHECKING:
    from .spatial import Signals


class NotATree(Exception):
    """The model's bodies and coordinates do not form a kinematic tree (the reason says why)."""


@dataclass
class RigidInertia:
    """A rigid body's spatial inertia about a point: mass ``m``, first moment ``h = m c`` (c: mass
    centre from the point) and the rotational inertia ``Ibar`` about the point (3x3 symmetric).

    Kept as these ten numbers rather than a 6x6 matrix: products with motion vectors and the
    change of frame cost about a third (composite inertias stay rigid-body inertias)."""

    m: ca.SX
    h: ca.SX
    Ibar: ca.SX

    def matrix(self) -> ca.SX:
        """[[Ibar, h~], [h~^T, m 1]]."""
        hx = ca.skew(self.h)
        out = ca.SX.zeros(6, 6)
        out[:3, :3] = self.Ibar
        out[:3, 3:] = hx
        out[3:, :3] = -hx
        out[3:, 3:] = self.m * ca.SX.eye(3)
        return out

    def times(self, v: ca.SX) -> ca.SX:
        """I v for a motion vector (the momentum)."""
        w, lin = v[:3], v[3:]
        return ca.vertcat(self.Ibar @ w + ca.cross(self.h, lin), self.m * lin - ca.cross(self.h, w))

    def __add__(self, other: RigidInertia) -> RigidInertia:
        return RigidInertia(self.m + other.m, self.h + other.h, self.Ibar + other.Ibar)

    def up(self, link: Link) -> RigidInertia:
        """X^T I X: the same body's inertia about the parent's origin, in the parent's components."""
        E, r = link.E, link.r
        h1 = E.T @ self.h
        I1 = _sym(E.T @ (self.Ibar @ E))
        # moving the reference point by r: Ibar + m r~ r~^T + r~ h~^T + h~ r~^T,
        # with r~ h~ = h r^T - (r . h) 1 and r~ r~^T = (r . r) 1 - r r^T
        rh = ca.dot(r, h1)
        rr = ca.dot(r, r)
        out = ca.SX.zeros(3, 3)
        for i in range(3):
            for j in range(i, 3):
                shift = -(h1[i] * r[j] + r[i] * h1[j]) - self.m * r[i] * r[j]
                if i == j:
                    shift = shift + 2 * rh + self.m * rr
                out[i, j] = out[j, i] = I1[i, j] + shift
        return RigidInertia(self.m, h1 + self.m * r, out)


@dataclass
class Link:
    """One body of the tree and the joint that connects it to its parent."""

    name: str
    parent: int  # index into Tree.links; -1 for the ground
    coords: list[int]  # indices into q of the joint's coordinates
    E: ca.SX  # 3x3, child components from parent components
    r: ca.SX  # 3x1, child origin from parent origin, parent components
    S: ca.SX  # 6 x k motion subspace, child components
    cJ: ca.SX | None  # 6x1 velocity product S' qd of the joint (None when S is constant)
    inertia: RigidInertia  # about the child origin, child components
    fext: ca.SX | None  # 6x1 spatial force of the mode's loads on the body, child components (None: no load)


@dataclass
class Tree:
    """A model's kinematic tree in one input mode, with its recursive algorithms."""

    links: list[Link]
    n: int
    gravity: ca.SX | None  # 3x1 gravity acceleration, inertial components
    q: ca.SX
    qd: ca.SX
    depth: int = 0
    _pieces: dict | None = None
    _pieces_key: tuple = ()

    def pieces(self, sig: Signals, mode: str) -> dict:
        """The emitted expressions (built once): constrained ``qdd`` and ``lam`` (signals' constraint
        rows), ``M``, inverse dynamics ``tau(q, qd, qdd)`` and, with gravity, ``tau_g(q)``; the
        loads that depend on the inputs are left out of the inverse dynamics (u = 0)."""
        if self._pieces is None or self._pieces_key != (id(sig), mode):
            self._pieces_key = (id(sig), mode)
            u = sig.u[mode]
            A = sig.A if sig.A is not None else ca.SX(0, self.n)
            Adot_qd = sig.Adot_qd if sig.Adot_qd is not None else ca.SX(0, 1)
            qdd, lam = self.constrained(sig.qd, A, Adot_qd)
            tau = ca.substitute(self.inverse_dynamics(sig.qd, sig.qdd), u, ca.DM.zeros(u.shape))
            T = self.kinetic_energy(sig.qd)
            out = {"qdd": qdd, "lam": lam, "M": self.mass_matrix(), "tau": tau, "T": T,
                   "G": ca.gradient(T, sig.q), "Mdot_qd": ca.jtimes(ca.gradient(T, sig.qd), sig.q, sig.qd)}
            if self.gravity is not None:
                out["tau_g"] = self.inverse_dynamics(None, None, loads=False)
            self._pieces = out
        return self._pieces

    # ---- spatial algebra (6-vectors [angular; linear]) ------------------------------------
    @staticmethod
    def motion(link: Link, v: ca.SX) -> ca.SX:
        """X v: a motion vector of the parent in the child's frame."""
        w, lin = v[:3], v[3:]
        return ca.vertcat(link.E @ w, link.E @ (lin - ca.cross(link.r, w)))

    @staticmethod
    def force_up(link: Link, f: ca.SX) -> ca.SX:
        """X^T f: a force of the child's frame in the parent's (columns of a 6 x k matrix)."""
        cols = []
        for j in range(f.shape[1]):
            n, fl = f[:3, j], f[3:, j]
            fp = link.E.T @ fl
            cols.append(ca.vertcat(link.E.T @ n + ca.cross(link.r, fp), fp))
        return ca.horzcat(*cols)

    @staticmethod
    def inertia_up(link: Link, Ia: ca.SX) -> ca.SX:
        """X^T Ia X for a symmetric 6x6 ``Ia``: only the upper triangle is computed."""
        E, r = link.E, link.r
        A, B, C = Ia[:3, :3], Ia[:3, 3:], Ia[3:, 3:]
        A1, B1, C1 = _sym(E.T @ (A @ E)), E.T @ (B @ E), _sym(E.T @ (C @ E))
        rx = ca.skew(r)
        Cr = C1 @ rx
        top = B1 - Cr.T  # B1 + r~ C1 (C1 symmetric)
        K = B1 @ rx
        L = rx @ Cr
        out = ca.SX.zeros(6, 6)
        for i in range(3):
            for j in range(i, 3):
                out[i, j] = out[j, i] = A1[i, j] - K[i, j] - K[j, i] - L[i, j]
                out[3 + i, 3 + j] = out[3 + j, 3 + i] = C1[i, j]
            for j in range(3):
                out[i, 3 + j] = out[3 + j, i] = top[i, j]
        return out

    @staticmethod
    def cross_motion(v: ca.SX, u: ca.SX) -> ca.SX:
        """v x u for motion vectors."""
        w, lin = v[:3], v[3:]
        return ca.vertcat(ca.cross(w, u[:3]), ca.cross(w, u[3:]) + ca.cross(lin, u[:3]))

    @staticmethod
    def cross_force(v: ca.SX, f: ca.SX) -> ca.SX:
        """v x* f for a motion vector v and a force f."""
        w, lin = v[:3], v[3:]
        return ca.vertcat(ca.cross(w, f[:3]) + ca.cross(lin, f[3:]), ca.cross(w, f[3:]))

    def base_acceleration(self) -> ca.SX:
        """Gravity as an upward acceleration of the ground (Featherstone's trick)."""
        return ca.vertcat(ca.SX.zeros(3, 1), -self.gravity) if self.gravity is not None else ca.SX.zeros(6, 1)

    def _velocities(self, qd: ca.SX | None) -> list:
        """Spatial velocities and velocity-product accelerations per link (zero without qd)."""
        v: list = [None] * len(self.links)
        c: list = [None] * len(self.links)
        for i, lk in enumerate(self.links):
            if qd is None:
                v[i], c[i] = ca.SX.zeros(6, 1), ca.SX.zeros(6, 1)
                continue
            vJ = lk.S @ qd[lk.coords]
            v[i] = vJ if lk.parent < 0 else self.motion(lk, v[lk.parent]) + vJ
            cJ = 0 if lk.cJ is None else lk.cJ if qd is self.qd else ca.substitute(lk.cJ, self.qd, qd)
            c[i] = self.cross_motion(v[i], vJ) + cJ
        return [v, c]

    # ---- the algorithms -----------------------------------------------------------------
    def articulated(self) -> list:
        """Articulated inertias (q only): per link (U, Dinv, Ia) with Ia the inertia passed to the parent."""
        IA = [lk.inertia.matrix() for lk in self.links]
        out: list = [None] * len(self.links)
        for i in reversed(range(len(self.links))):
            lk = self.links[i]
            U = IA[i] @ lk.S
            Dinv = _inverse_spd(lk.S.T @ U)
            Ia = None
            if lk.parent >= 0:
                Ia = _sym(IA[i] - U @ (Dinv @ U.T))
                IA[lk.parent] = IA[lk.parent] + self.inertia_up(lk, Ia)
            out[i] = (U, Dinv, Ia)
        return out

    def forward_dynamics(self, qd: ca.SX | None, tau: ca.SX | None = None, *, loads: bool = True,
                         gravity: bool = True, art: list | None = None) -> ca.SX:
        """Accelerations by the articulated-body algorithm.

        ``tau`` is a generalized force in coordinate order (added to the loads'); ``qd = None``
        drops every velocity term and ``gravity=False`` / ``loads=False`` the gravity and the
        loads, so that ``forward_dynamics(None, x, loads=False, gravity=False)`` is ``M^-1 x``.
        """
        art = art if art is not None else self.articulated()
        v, c = self._velocities(qd)
        pA = []
        for i, lk in enumerate(self.links):
            p = self.cross_force(v[i], lk.inertia.times(v[i])) if qd is not None else ca.SX.zeros(6, 1)
            if loads and lk.fext is not None:
                p = p - lk.fext
            pA.append(p)
        u: list = [None] * len(self.links)
        for i in reversed(range(len(self.links))):
            lk = self.links[i]
            U, Dinv, Ia = art[i]
            ti = tau[lk.coords] if tau is not None else 0
            u[i] = ti - lk.S.T @ pA[i]
            if lk.parent >= 0:
                pa = pA[i] + U @ (Dinv @ u[i])
                if qd is not None:
                    pa = pa + Ia @ c[i]
                pA[lk.parent] = pA[lk.parent] + self.force_up(lk, pa)
        qdd = ca.SX.zeros(self.n, 1)
        a: list = [None] * len(self.links)
        a0 = self.base_acceleration() if gravity else ca.SX.zeros(6, 1)
        for i, lk in enumerate(self.links):
            U, Dinv, _ = art[i]
            ap = self.motion(lk, a0 if lk.parent < 0 else a[lk.parent]) + c[i]
            qi = Dinv @ (u[i] - U.T @ ap)
            qdd[lk.coords] = qi
            a[i] = ap + lk.S @ qi
        return qdd

    def kinetic_energy(self, qd: ca.SX) -> ca.SX:
        """T = sum 1/2 v^T I v over the bodies (an O(n) graph, so its AD derivatives are O(n) too)."""
        v, _ = self._velocities(qd)
        return sum((0.5 * ca.dot(v[i], lk.inertia.times(v[i])) for i, lk in enumerate(self.links)), ca.SX(0))

    def mass_matrix(self) -> ca.SX:
        """M(q) by the composite-rigid-body algorithm."""
        Ic = [lk.inertia for lk in self.links]
        for i in reversed(range(len(self.links))):
            lk = self.links[i]
            if lk.parent >= 0:
                Ic[lk.parent] = Ic[lk.parent] + Ic[i].up(lk)
        M = ca.SX.zeros(self.n, self.n)
        for i, lk in enumerate(self.links):
            F = ca.horzcat(*[Ic[i].times(lk.S[:, j]) for j in range(lk.S.shape[1])])
            M[lk.coords, lk.coords] = _sym(lk.S.T @ F)
            j = i
            while self.links[j].parent >= 0:
                F = self.force_up(self.links[j], F)
                j = self.links[j].parent
                blk = self.links[j].S.T @ F
                M[self.links[j].coords, lk.coords] = blk
                M[lk.coords, self.links[j].coords] = blk.T
        return M

    def inverse_dynamics(self, qd: ca.SX | None, qdd: ca.SX | None, *, loads: bool = True) -> ca.SX:
        """Generalized forces M qdd + h - Q_loads by recursive Newton-Euler (gravity included)."""
        v, c = self._velocities(qd)
        a: list = [None] * len(self.links)
        f: list = [None] * len(self.links)
        a0 = self.base_acceleration()
        for i, lk in enumerate(self.links):
            a[i] = self.motion(lk, a0 if lk.parent < 0 else a[lk.parent]) + c[i]
            if qdd is not None:
                a[i] = a[i] + lk.S @ qdd[lk.coords]
            f[i] = lk.inertia.times(a[i])
            if qd is not None:
                f[i] = f[i] + self.cross_force(v[i], lk.inertia.times(v[i]))
            if loads and lk.fext is not None:
                f[i] = f[i] - lk.fext
        tau = ca.SX.zeros(self.n, 1)
        for i in reversed(range(len(self.links))):
            lk = self.links[i]
            tau[lk.coords] = lk.S.T @ f[i]
            if lk.parent >= 0:
                f[lk.parent] = f[lk.parent] + self.force_up(lk, f[i])
        return tau

    def constrained(self, qd: ca.SX, A: ca.SX, Adot_qd: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Constrained accelerations and multipliers: M qdd = Q + A^T lam, A qdd + Adot qd = 0."""
        art = self.articulated()
        free = self.forward_dynamics(qd, art=art)
        m = A.shape[0]
        if m == 0:
            return free, ca.SX(0, 1)
        MiAt = ca.horzcat(*[self.forward_dynamics(None, A[k, :].T, loads=False, gravity=False, art=art)
                            for k in range(m)])
        lam = ca.solve(A @ MiAt, -Adot_qd - A @ free)
        return free + MiAt @ lam, lam


def _sym(M: ca.SX) -> ca.SX:
    """The symmetric matrix of M's upper triangle (one expression per pair of entries)."""
    out = ca.SX.zeros(M.shape)
    for i in range(M.shape[0]):
        for j in range(i, M.shape[1]):
            out[i, j] = out[j, i] = M[i, j]
    return out


def _inverse_spd(D: ca.SX) -> ca.SX:
    """Inverse of a small symmetric positive definite joint inertia."""
    if D.shape == (1, 1):
        return 1 / D
    d, Lt, perm = ca.ldl(D)  # symmetric positive definite: LDL^T is stable without pivoting
    return _sym(ca.ldl_solve(ca.SX.eye(D.shape[0]), d, Lt, perm))


# ---- reading the tree off a model ---------------------------------------------------------
class _Frames:
    """Rotations between any two frames, composed in SX along the frame tree (cached)."""

    def __init__(self, low) -> None:
        self.low = low
        self._cache: dict = {}

    def rot(self, target: ReferenceFrame, source: ReferenceFrame) -> ca.SX:
        """Components in ``target`` from components in ``source``."""
        if target is source:
            return ca.SX.eye(3)
        key = (target, source)
        if key not in self._cache:
            path = target._dict_list(source, 0)
            R = self.low._mat(path[0]._dcm_dict[path[1]])
            for a, b in zip(path[1:], path[2:]):
                R = R @ self.low._mat(a._dcm_dict[b])
            self._cache[key] = R
        return self._cache[key]

    def vector(self, vec: Vector, target: ReferenceFrame) -> ca.SX:
        out = ca.SX.zeros(3, 1)
        for comps, frame in vec.args:
            out += self.rot(target, frame) @ self.low.scalars(list(comps))
        return out

    def dyadic(self, dy, target: ReferenceFrame) -> ca.SX:
        """Components of a dyadic in ``target``, dyad by dyad."""
        out = ca.SX.zeros(3, 3)
        for coef, a, b in dy.args:
            out += self.low.scalars([coef]) * (self.vector(a, target) @ self.vector(b, target).T)
        return out

    def offset(self, point: Point, base: Point, target: ReferenceFrame) -> ca.SX:
        """Position of ``point`` from ``base`` along the points' tree, in ``target`` components."""
        if point is base:
            return ca.SX.zeros(3, 1)
        path = point._pdict_list(base, 0)
        out = ca.SX.zeros(3, 1)
        for a, b in zip(path, path[1:]):
            out += self.vector(a._pos_dict[b], target)
        return out


def _topological(model: Model) -> tuple[list[str], dict, dict]:
    """Bodies parents first, each body's parent name and its joint (None for the ground's)."""
    names = [b.name for b in model.bodies]
    joint_of: dict = {}
    for j in model.joints:
        if j.child in joint_of:
            raise NotATree(f"body {j.child!r} hangs from two joints ({joint_of[j.child].name!r}, {j.name!r}): "
                           "a closed loop")
        joint_of[j.child] = j
    parent = {b: (joint_of[b].parent if b in joint_of else GROUND) for b in names}
    order: list[str] = []
    placed = {GROUND}
    while len(order) < len(names):
        ready = [b for b in names if b not in placed and parent[b] in placed]
        if not ready:
            raise NotATree("the joints form a cycle: " + ", ".join(b for b in names if b not in placed))
        for b in ready:
            order.append(b)
            placed.add(b)
    return order, parent, joint_of


def build(model: Model, sig: Signals, mode: str) -> Tree:
    """The model's kinematic tree in ``mode`` (raises :class:`NotATree` with the reason)."""
    from .spatial import Lowering

    low = Lowering(model, sig, mode)
    frames = _Frames(low)
    q, qd = sig.q, sig.qd
    n = q.shape[0]
    order, parent, joint_of = _topological(model)
    index = {b: i for i, b in enumerate(order)}
    origin = {b: (joint_of[b].point if b in joint_of and joint_of[b].point is not None
                  else model.body_named(b).masscenter) for b in order}
    origin[GROUND] = model.origin
    frame_of = {b: model.body_named(b).frame for b in order}
    frame_of[GROUND] = model.frame
    owner: dict[int, str] = {}
    links: list[Link] = []
    loads = _loads(model, mode, frames, origin, frame_of)
    for b in order:
        pb = parent[b]
        E = frames.rot(frame_of[b], frame_of[pb])
        r = frames.offset(origin[b], origin[pb], frame_of[pb])
        coords = [k for k in range(n) if ca.depends_on(ca.vertcat(ca.vec(E), r), q[k])]
        if not coords:
            raise NotATree(f"body {b!r} moves with no coordinate of its own relative to "
                           f"{'the ground' if pb == GROUND else repr(pb)}")
        for k in coords:
            if k in owner:
                raise NotATree(f"coordinate {model.tangent_names[k]} moves both body {owner[k]!r} and body {b!r} relative to "
                               "their parents")
            owner[k] = b
        vJ = ca.vertcat(_angular(E, q, qd), E @ ca.jtimes(r, q, qd))
        S = ca.jacobian(vJ, qd[coords]) if coords else ca.SX(6, 0)
        S = _constant_in(S, q, coords, sig, model)
        cJ = ca.jtimes(S @ qd[coords], q, qd) if ca.depends_on(S, q) else None
        inertia = _spatial_inertia(model, b, origin[b], frames)
        if ca.depends_on(inertia.h, q):
            raise NotATree(f"the origin of body {b!r} (its joint's point) is not fixed in it: a revolute joint's point "
                           "lies on its axis, a prismatic joint's moves with the child")
        links.append(Link(b, index[pb] if pb != GROUND else -1, coords, E, r, S, cJ, inertia, loads.get(b)))
    missing = [model.tangent_names[k] for k in range(n) if k not in owner]
    if missing:
        raise NotATree(f"coordinates {missing} move no body relative to its parent")
    g = low.vector(model.gravity_field) if model.gravity_field is not None else None
    return Tree(links, n, g, q, qd, depth=_depth(links))


def _depth(links: list[Link]) -> int:
    d = [0] * len(links)
    for i, lk in enumerate(links):
        d[i] = 1 + (d[lk.parent] if lk.parent >= 0 else 0)
    return max(d, default=0)


def _angular(E: ca.SX, q: ca.SX, qd: ca.SX) -> ca.SX:
    """Relative angular velocity in child components: vee(E dE^T/dt)."""
    W = E @ ca.jtimes(E, q, qd).T
    return ca.vertcat(W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]) / 2


def _constant_in(S: ca.SX, q: ca.SX, coords: list[int], sig: Signals, model: Model) -> ca.SX:
    """S with every coordinate it does not depend on set to zero (exact then: e.g. cos^2 + sin^2 folds).

    Independence is tested numerically at random configurations and parameters; the
    cross-check against Lagrange's equations then proves the algorithms at sample states.
    """
    if not ca.depends_on(S, q):
        return S
    f = sig.function("S", [q, sig.p], [S])
    rng = np.random.default_rng(11)
    base = np.array([prm.default for prm in model.parameters])
    fixed = []
    for k in range(q.shape[0]):
        if not ca.depends_on(S, q[k]):
            continue
        same = True
        for _ in range(3):
            qv = rng.uniform(-3, 3, q.shape[0])
            # as the cross-check's samples: non-zero parameters scaled, zero ones (offsets) drawn
            pv = np.where(base != 0, base * rng.uniform(0.7, 1.3, base.shape), rng.uniform(-0.5, 0.5, base.shape))
            q2 = qv.copy()
            q2[k] = rng.uniform(-3, 3)
            s1, s2 = np.asarray(f(qv, pv)), np.asarray(f(q2, pv))
            if not (np.all(np.isfinite(s1)) and np.all(np.isfinite(s2))) or \
                    np.max(np.abs(s1 - s2)) > 1e-12 * max(1.0, np.max(np.abs(s1))):
                same = False
                break
        if same:
            fixed.append(k)
    if fixed:
        S = ca.substitute(S, ca.vertcat(*[q[k] for k in fixed]), ca.DM.zeros(len(fixed), 1))
    return S


def _spatial_inertia(model: Model, body: str, origin: Point, frames: _Frames) -> RigidInertia:
    """The body's inertia about ``origin`` in its frame: Ibar = Ic + m c~ c~^T, h = m c (c: mass centre from origin)."""
    b = model.body_named(body)
    m = frames.low.scalars([b.mass])
    c = frames.offset(b.masscenter, origin, b.frame)
    Ic = _sym(frames.dyadic(b.inertia, b.frame))
    cx = ca.skew(c)
    return RigidInertia(m, m * c, _sym(Ic - m * (cx @ cx)))


def _loads(model: Model, mode: str, frames: _Frames, origin: dict, frame_of: dict) -> dict:
    """The mode's loads per body as spatial forces about the body's origin, in its frame."""
    out: dict = {}
    qdd = frames.low.sig.qdd
    for kind, point, vec, body in mode_loads(model, mode):
        fb = frame_of[body]
        f = frames.vector(vec, fb)
        if ca.depends_on(f, qdd):
            raise NotATree(f"a load on body {body!r} depends on the accelerations (a motor's reflected inertia) in "
                           f"the {mode!r} mode")
        if kind == "torque":
            w = ca.vertcat(f, ca.SX.zeros(3, 1))
        else:
            w = ca.vertcat(ca.cross(frames.offset(point, origin[body], fb), f), f)
        out[body] = out[body] + w if body in out else w
    return out


def build_all(model: Model, sig: Signals, modes: list[str]) -> tuple[dict, dict]:
    """Trees per mode where the model has one: ({mode: Tree}, {mode: reason it has none})."""
    trees, why = {}, {}
    for mode in modes:
        try:
            trees[mode] = build(model, sig, mode)
        except NotATree as exc:
            why[mode] = str(exc)
    return trees, why


__all__ = ["Tree", "Link", "NotATree", "build", "build_all"]
