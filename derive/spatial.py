"""The three methods, for every model (planar or 3-D): kinematics in SymPy, everything else in CasADi SX.

SymPy is good at kinematics and bad at large expressions, so it only builds the small pieces:
each frame's rotation relative to its parent, each point's offset, each relative angular
velocity. These go to CasADi SX at once (through the CSE converter); frames are composed,
velocities and accelerations differentiated (``jacobian``/``jtimes``: exact algorithmic
derivatives) and the equations assembled there. Nothing is ever expanded or simplified.

Per body, with ``J`` the Jacobians with respect to the speeds (the partial velocities):

* Lagrange: ``T = sum 1/2 m vG.vG + 1/2 w.I w``; ``M = d2T/dqd2``, ``Mdot qd``, ``G = dT/dq``,
  generalized forces ``Q = sum J^T F`` (gravity included), multipliers on the constraint rows.
* Kane: generalized active and inertia forces ``Fr + Fr* = sum J_G^T (F - m aG) + J_w^T (M - I alpha
  - w x I w)`` for all speeds, projected on the independent ones with the nonholonomic partial
  velocities ``S = [I; -A_d^-1 A_i]``, closed by the constraint accelerations.
* Newton-Euler: ``F = m aG`` and ``M_G = I alpha + w x I w`` per body with the reactions as
  unknowns: one per constraint (along its direction, at its material point), five per spatial
  revolute joint (force and the moment normal to the axis), one per support. Planar models get
  the three in-plane rows per body and two reactions per pin.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
import sympy as sp
from sympy.physics.mechanics import Point, ReferenceFrame
from sympy.physics.vector import Dyadic, Vector

from . import lie
from .equations import Equations, Symbols, mode_inputs, mode_loads
from .model import GROUND, Model, ModelError, T
from .sym2casadi import SympyToCasADi


class NotApplicable(ModelError):
    """A method cannot derive the model (a joint or reaction it needs is not declared); others still can."""


@dataclass
class Signals:
    """The CasADi symbols every derived and emitted function draws its inputs from.

    For a model with quaternion (or ``cos, sin``) coordinates, ``q`` holds the *tangent*
    coordinates the methods differentiate in (one per speed: the plain coordinates themselves and
    each joint's chart offsets, :mod:`derive.lie`), ``qconf`` the configuration an emitted function
    takes (the plain coordinates are the same symbols), and :meth:`emitted` sets the offsets to
    zero; derive-time checks evaluate the chart centred at the identity (:meth:`internal`).
    """

    q: ca.SX
    qd: ca.SX
    qdd: ca.SX
    p: ca.SX
    u: dict  # mode -> SX
    base: dict  # plain SymPy symbol -> SX entry (q, qd, p)
    inputs: dict = field(default_factory=dict)  # mode -> list of SymPy input symbols
    A: ca.SX | None = None  # constraint rows, Adot qd and holonomic residuals (set by derive_all)
    Adot_qd: ca.SX | None = None
    holonomic: ca.SX | None = None
    qconf: ca.SX | None = None  # the configuration (nq), when it is not q
    delta: ca.SX | None = None  # the charts' offsets (part of q), zero in every emitted function
    qc: ca.SX | None = None  # the charts' centres (part of qconf)
    qc_neutral: list = field(default_factory=list)  # the identity configuration of qc

    @classmethod
    def of(cls, model: Model, modes: list[str]) -> Signals:
        inputs = {mode: mode_inputs(model, mode) for mode in modes}
        u = {mode: ca.SX.sym("u", len(ins)) for mode, ins in inputs.items()}
        p = ca.SX.sym("p", len(model.parameters))
        sym = Symbols.of(model)
        if not model.groups:
            n = len(model.q)
            q, qd, qdd = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("qdd", n)
            base = {s: q[i] for i, s in enumerate(sym.q)}
            base.update({s: qd[i] for i, s in enumerate(sym.qd)})
            base.update({s: p[i] for i, s in enumerate(model.param_symbols)})
            return cls(q, qd, qdd, p, u, base, inputs)
        nv = model.nv
        qd, qdd = ca.SX.sym("qd", nv), ca.SX.sym("qdd", nv)
        xs: list = [None] * nv
        conf: list = [None] * len(model.q)
        deltas, centres, neutral = [], [], []
        base = {s: p[i] for i, s in enumerate(model.param_symbols)}
        for g, qi, vi in model.layout():
            if g is None:
                s = ca.SX.sym(f"q_{qi[0]}")
                xs[vi[0]], conf[qi[0]] = s, s
                base[sym.q[qi[0]]], base[sym.qd[qi[0]]] = s, qd[vi[0]]
                continue
            c = ca.vertcat(*[ca.SX.sym(f"q_{i}") for i in qi])
            d = ca.vertcat(*[ca.SX.sym(f"dq_{i}") for i in vi])
            at = lie.chart(g.kind, c, d)
            rate = ca.jtimes(at, d, qd[vi[0]:vi[-1] + 1])  # exact along the chart, at any offset
            for k, i in enumerate(qi):
                conf[i] = c[k]
                base[sym.q[i]], base[sym.qd[i]] = at[k], rate[k]
            for k, i in enumerate(vi):
                xs[i] = d[k]
            deltas.append(d)
            centres.append(c)
            neutral += lie.neutral(g.kind)
        return cls(ca.vertcat(*xs), qd, qdd, p, u, base, inputs, qconf=ca.vertcat(*conf), delta=ca.vertcat(*deltas),
                   qc=ca.vertcat(*centres), qc_neutral=neutral)

    @property
    def q_in(self) -> ca.SX:
        """The configuration an emitted function takes (``q`` unless the model has quaternions)."""
        return self.q if self.qconf is None else self.qconf

    def emitted(self, exprs: list) -> list:
        """The expressions at the charts' centres (offsets zero): functions of ``q_in``."""
        if self.delta is None:
            return exprs
        return ca.substitute(exprs, [self.delta], [ca.SX.zeros(self.delta.shape)])

    def internal(self, exprs: list) -> list:
        """The expressions in the chart centred at the identity: functions of ``q`` alone (derive-time checks)."""
        if self.qc is None:
            return exprs
        return ca.substitute(exprs, [self.qc], [ca.SX(ca.DM(self.qc_neutral))])

    def function(self, name: str, ins: list, outs: list, *args: Any) -> ca.Function:
        """A derive-time function of the signals (the chart centred at the identity)."""
        return ca.Function(name, ins, self.internal(list(outs)), *args)

    def converter(self, d_or_mode: Any, mode: str | None = None) -> SympyToCasADi:
        """Converter for plain-symbol expressions of a mode (``converter(d, mode)`` also accepted)."""
        mode = d_or_mode if mode is None else mode
        mapping = dict(self.base)
        mapping.update({s: self.u[mode][i] for i, s in enumerate(self.inputs[mode])})
        return SympyToCasADi(mapping)


class Lowering:
    """SymPy vectors and scalars of a model as SX, in inertial components."""

    def __init__(self, model: Model, sig: Signals, mode: str) -> None:
        self.model, self.sig, self.mode = model, sig, mode
        self.sym = Symbols.of(model)
        n = len(model.q)
        self.plain = {model.q[i].diff(T, 2): self.sym.qdd[i] for i in range(n)}
        self.plain.update({model.q[i].diff(T): self.sym.qd[i] for i in range(n)})
        self.plain.update({model.q[i]: self.sym.q[i] for i in range(n)})
        conv = sig.converter(mode)
        # second derivatives of plain coordinates only (a quaternion's are not signals)
        conv.mapping.update({self.sym.qdd[qi[0]]: sig.qdd[vi[0]] for g, qi, vi in model.layout() if g is None})
        self.conv = conv
        self._rot: dict = {model.frame: ca.SX.eye(3)}

    def scalars(self, exprs: list) -> ca.SX:
        if not exprs:
            return ca.SX(0, 1)
        mat = sp.Matrix([sp.sympify(e).xreplace(self.plain) for e in exprs])
        return self.conv.matrices([mat])[0]

    def rotation(self, frame: ReferenceFrame) -> ca.SX:
        """R with inertial components = R @ components in ``frame``, composed along the frame tree
        from the elementary rotations between adjacent frames (SymPy never multiplies them)."""
        if frame not in self._rot:
            parent = frame._dict_list(self.model.frame, 0)[1]  # the adjacent frame towards N
            # parent.dcm(frame) maps components in frame to components in parent
            self._rot[frame] = self.rotation(parent) @ self._mat(parent.dcm(frame))
        return self._rot[frame]

    def _mat(self, m: sp.Matrix) -> ca.SX:
        flat = self.scalars(list(m))
        return ca.reshape(flat, m.cols, m.rows).T  # row-major flat -> matrix

    def vector(self, vec: Vector) -> ca.SX:
        """Inertial components of a SymPy vector: each frame's part rotated and summed."""
        out = ca.SX.zeros(3, 1)
        for comps, frame in vec.args:
            out += self.rotation(frame) @ self.scalars(list(comps))
        return out

    def dyadic(self, dy: Dyadic, frame: ReferenceFrame | None = None) -> ca.SX:
        """Inertial components of a dyadic, dyad by dyad (SymPy's ``to_matrix`` re-expresses every
        basis vector through the frames' cosines and is slow for many bodies)."""
        out = ca.SX.zeros(3, 3)
        for coef, a, b in dy.args:
            out += self.scalars([coef]) * (self.vector(a) @ self.vector(b).T)
        return out


@dataclass
class BodyKin:
    name: str
    m: ca.SX
    I: ca.SX  # central inertia, inertial components
    rG: ca.SX
    vG: ca.SX
    aG: ca.SX
    w: ca.SX
    alpha: ca.SX
    frame: ReferenceFrame
    aG0: ca.SX  # aG and alpha at qdd = 0
    alpha0: ca.SX

    @property
    def hdot(self) -> ca.SX:
        return self.I @ self.alpha + ca.cross(self.w, self.I @ self.w)


class Kinematics:
    """Bodies, points, constraint rows and loads of a model in SX, for one input mode."""

    def __init__(self, model: Model, sig: Signals, mode: str) -> None:
        self.model, self.sig, self.mode = model, sig, mode
        self.low = Lowering(model, sig, mode)
        q, qd, qdd = sig.q, sig.qd, sig.qdd
        self._jac: dict = {}
        self.bodies: dict[str, BodyKin] = {}
        for b in model.bodies:
            rG = self.position(b.masscenter)
            vG = ca.jtimes(rG, q, qd)
            w = self.low.vector(b.frame.ang_vel_in(model.frame))
            aG0, alpha0 = ca.jtimes(vG, q, qd), ca.jtimes(w, q, qd)  # the parts without qdd
            self.bodies[b.name] = BodyKin(b.name, self.low.scalars([b.mass]), self.low.dyadic(b.inertia, b.frame),
                                          rG, vG, aG0 + ca.jtimes(vG, qd, qdd), w, alpha0 + ca.jtimes(w, qd, qdd),
                                          b.frame, aG0, alpha0)
        self.gravity = self.low.vector(model.gravity_field) if model.gravity_field is not None else None
        self.A, self.Adot_qd = self._constraints()
        self.loads = [(body, None if kind == "torque" else self.position(point), self.low.vector(vec))
                      for kind, point, vec, body in mode_loads(model, mode)]

    def position(self, point: Point) -> ca.SX:
        return self.low.vector(point.pos_from(self.model.origin))

    def material_velocity(self, rP: ca.SX, body: str) -> ca.SX:
        bk = self.bodies[body]
        return bk.vG + ca.cross(bk.w, rP - bk.rG)

    def _constraints(self) -> tuple[ca.SX, ca.SX]:
        """A(q) (no-slip rows, then holonomic gradients) and Adot qd.

        A material no-slip row is ``d . (vG + w x r)`` with ``r = P(q) - G(q)``; its bias (the row's
        time derivative at qdd = 0) is ``d' . v + d . (aG0 + alpha0 x r + w x r')``, reusing the bodies'
        accelerations. ``r'`` is the derivative of the offset, not ``w x r``: a contact point moves
        along the rim, so the material point's acceleration would be the wrong bias. Other rows
        are differentiated along qd by ``jtimes``.
        """
        md, q, qd = self.model, self.sig.q, self.sig.qd
        rows, bias = [], []
        for c in md.constraints:
            rP = self.position(c.point)
            d = self.low.vector(c.direction)
            if c.geometric:
                v = ca.jtimes(rP, q, qd)
                rows.append(ca.dot(d, v))
                bias.append(ca.jtimes(rows[-1], q, qd))  # the row is linear in qd
                continue
            bk = self.bodies[c.body]
            r = rP - bk.rG
            v = bk.vG + ca.cross(bk.w, r)
            a0 = bk.aG0 + ca.cross(bk.alpha0, r) + ca.cross(bk.w, ca.jtimes(r, q, qd))
            rows.append(ca.dot(d, v))
            bias.append(ca.dot(ca.jtimes(d, q, qd), v) + ca.dot(d, a0))
        n = md.nv
        if md.holonomic_constraints:
            f = self.holonomic()
            for i in range(f.shape[0]):
                rows.append(ca.jtimes(f[i], q, qd))
                bias.append(ca.jtimes(rows[-1], q, qd))
        if not rows:
            return ca.SX(0, n), ca.SX(0, 1)
        return ca.jacobian(ca.vertcat(*rows), qd), ca.vertcat(*bias)

    def holonomic(self) -> ca.SX:
        return self.low.scalars([h.expr for h in self.model.holonomic_constraints])

    # ---- generalized quantities -----------------------------------------------------
    def jac_w(self, body: str) -> ca.SX:
        """Partial angular velocities of a body, d w / d qd (cached: every method and load uses them)."""
        key = ("w", body)
        if key not in self._jac:
            self._jac[key] = ca.jacobian(self.bodies[body].w, self.sig.qd)
        return self._jac[key]

    def jac_G(self, body: str) -> ca.SX:
        """Partial velocities of a body's mass centre, d vG / d qd (cached)."""
        key = ("G", body)
        if key not in self._jac:
            self._jac[key] = ca.jacobian(self.bodies[body].vG, self.sig.qd)
        return self._jac[key]

    def point_jacobian(self, rP: ca.SX, body: str) -> ca.SX:
        """Partial velocities of the body's material point at rP: J_G + [r x] J_w, from the cached ones."""
        return self.jac_G(body) - ca.skew(rP - self.bodies[body].rG) @ self.jac_w(body)

    def generalized_loads(self) -> ca.SX:
        """Q = sum J_P^T F + J_w^T M over the loads, plus gravity on every mass centre."""
        qd = self.sig.qd
        Q = ca.SX.zeros(qd.shape[0], 1)
        for body, rP, vec in self.loads:
            if rP is None:
                Q += self.jac_w(body).T @ vec
            else:
                Q += self.point_jacobian(rP, body).T @ vec
        if self.gravity is not None:
            for bk in self.bodies.values():
                Q += self.jac_G(bk.name).T @ (bk.m * self.gravity)
        return Q

    def kinetic_energy(self) -> ca.SX:
        return sum((0.5 * bk.m * ca.dot(bk.vG, bk.vG) + 0.5 * ca.dot(bk.w, bk.I @ bk.w)
                    for bk in self.bodies.values()), ca.SX(0))

    def potential_energy(self) -> ca.SX:
        if self.gravity is None:
            return ca.SX(0)
        return sum((-bk.m * ca.dot(self.gravity, bk.rG) for bk in self.bodies.values()), ca.SX(0))


def sparse_solve(A: ca.SX, B: ca.SX) -> ca.SX:
    """Solve ``A X = B`` through A's block triangular form (Dulmage-Mendelsohn): one small dense
    solve per diagonal block, back-substituted. Constraint matrices are sparse; a dense symbolic
    QR of the whole matrix would cost several times the instructions."""
    nb, rowperm, colperm, rowblock, colblock, _, _ = A.sparsity().btf()
    if nb <= 1:
        return ca.solve(A, B)
    Ap, Bp = A[rowperm, colperm], B[rowperm, :]
    rows = [slice(rowblock[k], rowblock[k + 1]) for k in range(nb)]
    cols = [slice(colblock[k], colblock[k + 1]) for k in range(nb)]
    below = any(Ap[rows[k], cols[j]].nnz() for k in range(nb) for j in range(k))
    above = any(Ap[rows[k], cols[j]].nnz() for k in range(nb) for j in range(k + 1, nb))
    if below and above:
        return ca.solve(A, B)
    order = range(nb) if below else reversed(range(nb))  # triangular either way: solve the free end first
    X: list = [None] * nb
    for k in order:
        rhs = Bp[rows[k], :]
        for j in range(nb):
            if X[j] is not None and j != k:
                rhs = rhs - Ap[rows[k], cols[j]] @ X[j]
        blk = Ap[rows[k], cols[k]]
        X[k] = rhs / blk if blk.shape == (1, 1) else ca.solve(blk, rhs)
    Xp = ca.vertcat(*X)
    out = ca.SX.zeros(Xp.shape)
    for i, c in enumerate(colperm):
        out[c, :] = Xp[i, :]
    return out


def projection(A: ca.SX, ind: list[int], dep: list[int]) -> ca.SX:
    """S with qd = S nu: identity rows for the independent speeds, -A_d^-1 A_i for the dependent ones."""
    n, p = A.shape[1], len(ind)
    S = ca.SX.zeros(n, p)
    for j, i in enumerate(ind):
        S[i, j] = 1
    if dep:
        Sd = -sparse_solve(A[:, dep], A[:, ind])
        for r, i in enumerate(dep):
            S[i, :] = Sd[r, :]
    return S


def _split(rows: ca.SX, unknowns: ca.SX) -> tuple[ca.SX, ca.SX]:
    """rows(z) = K z + rows(0) (affine in z): K and rhs = -rows(0)."""
    K = ca.jacobian(rows, unknowns)
    if ca.depends_on(K, unknowns):
        raise ModelError("equations are not linear in the accelerations and reactions")
    return K, -ca.substitute(rows, unknowns, ca.DM.zeros(unknowns.shape))


# ---- the three methods --------------------------------------------------------------------
def lagrange(kin: Kinematics) -> Equations:
    md, sig = kin.model, kin.sig
    q, qd, qdd, u = sig.q, sig.qd, sig.qdd, sig.u[kin.mode]
    n, m = md.nv, kin.A.shape[0]
    Tk = kin.kinetic_energy()
    M, grad_qd = ca.hessian(Tk, qd)
    G = ca.gradient(Tk, q)
    Mdot_qd = ca.jtimes(grad_qd, q, qd)
    Q = kin.generalized_loads()
    D = ca.jacobian(Q, u)
    if ca.depends_on(D, u):
        raise ModelError(f"model {md.name!r}: the generalized forces are not affine in the inputs; "
                         "the input matrix D(q) would depend on u")
    M_eff = M - ca.jacobian(Q, qdd)  # reflected motor inertia (motor mode) lands in the matrix
    Q0 = ca.substitute(Q, ca.vertcat(u, qdd), ca.DM.zeros(u.shape[0] + n, 1))
    K = ca.blockcat([[M_eff, -kin.A.T], [kin.A, ca.SX.zeros(m, m)]]) if m else M_eff
    rhs = ca.vertcat(Q0 + D @ u + G - Mdot_qd, -kin.Adot_qd) if m else Q0 + D @ u + G - Mdot_qd
    pieces = {"T": Tk, "V": kin.potential_energy(), "M": M, "M_eff": M_eff, "G": G, "Mdot_qd": Mdot_qd,
              "Q0": Q0, "D": D, "A": kin.A, "Adot_qd": kin.Adot_qd}
    if md.holonomic_constraints:
        pieces["f"] = kin.holonomic()
    return Equations("lagrange", kin.mode, n, m, sig.inputs[kin.mode], {"matrix": K, "rhs": rhs, **pieces})


def kane(kin: Kinematics) -> Equations:
    md, sig = kin.model, kin.sig
    qdd = sig.qdd
    n, m = md.nv, kin.A.shape[0]
    Fr = kin.generalized_loads()
    Frs = ca.SX.zeros(n, 1)
    for bk in kin.bodies.values():
        Frs -= kin.jac_G(bk.name).T @ (bk.m * bk.aG) + kin.jac_w(bk.name).T @ bk.hdot
    ind, dep = md.speed_indices()
    S = projection(kin.A, ind, dep)
    rows = S.T @ (Fr + Frs)
    if m:
        rows = ca.vertcat(rows, kin.A @ qdd + kin.Adot_qd)
    K, rhs = _split(-rows, qdd)
    # Kane's explicit accelerations are built on demand: emission may not need them (O(n^3) for a chain)
    return Equations("kane", kin.mode, n, m, sig.inputs[kin.mode], {"matrix": K, "rhs": rhs},
                     explicit=lambda: _explicit(kin, S, ind, dep).get("qdd"))


def _explicit(kin: Kinematics, S: ca.SX, ind: list[int], dep: list[int]) -> dict:
    """The explicit accelerations, unless a load depends on them (reflected motor inertia)."""
    if any(ca.depends_on(vec, kin.sig.qdd) for _, _, vec in kin.loads):
        return {}
    return {"qdd": _reduced_accelerations(kin, S, ind, dep)}


def _reduced_accelerations(kin: Kinematics, S: ca.SX, ind: list[int], dep: list[int]) -> ca.SX:
    """Explicit qdd by Kane's method with the nonholonomic partial velocities ``J S``.

    ``qdd = S a + c`` with ``A c = -Adot qd`` (``c_ind = 0``); every body's accelerations are
    ``J S a`` plus a known part, so only the p x p system ``(sum (JS)^T m (JS)) a = sum (JS)^T (F - ...)``
    is formed and solved (never the n x n mass matrix).
    """
    sig = kin.sig
    qd = sig.qd
    n = qd.shape[0]
    c = ca.SX.zeros(n, 1)
    if dep:
        cd = -sparse_solve(kin.A[:, dep], kin.Adot_qd)
        for r, i in enumerate(dep):
            c[i] = cd[r]
    p = len(ind)
    Mt, ft = ca.SX.zeros(p, p), ca.SX.zeros(p, 1)
    for bk in kin.bodies.values():
        JG, Jw = kin.jac_G(bk.name), kin.jac_w(bk.name)
        VG, Vw = JG @ S, Jw @ S
        aG0 = JG @ c + bk.aG0
        al0 = Jw @ c + bk.alpha0
        Iw = bk.I @ Vw
        Mt += bk.m * (VG.T @ VG) + Vw.T @ Iw
        F = -bk.m * aG0 + (bk.m * kin.gravity if kin.gravity is not None else 0)
        ft += VG.T @ F - Vw.T @ (bk.I @ al0 + ca.cross(bk.w, bk.I @ bk.w))
    for body, rP, vec in kin.loads:
        J = kin.jac_w(body) if rP is None else kin.point_jacobian(rP, body)
        ft += (J @ S).T @ vec
    D, Lt, perm = ca.ldl(Mt)  # Mt is symmetric positive definite
    return S @ ca.ldl_solve(ft, D, Lt, perm) + c


def _is_planar(md: Model, kin: Kinematics, rng: np.random.Generator) -> bool:
    """Every body turns about z only and moves in the xy plane (checked at random states)."""
    sig = kin.sig
    off = ca.vertcat(*[ca.vertcat(bk.w[0], bk.w[1], bk.vG[2]) for bk in kin.bodies.values()])
    f = sig.function("off_plane", [sig.q, sig.qd, sig.p], [off])
    pv = np.array([p.default for p in md.parameters]) * rng.uniform(0.6, 1.4, len(md.parameters))
    for _ in range(3):
        val = np.asarray(f(rng.uniform(-3, 3, md.nv), rng.normal(size=md.nv), pv))
        if np.max(np.abs(val), initial=0.0) > 1e-12:
            return False
    return True


def newton_euler(kin: Kinematics) -> Equations:
    """Newton-Euler with the reactions as unknowns (see the module docstring)."""
    md, sig = kin.model, kin.sig
    qdd = sig.qdd
    n, m = md.nv, kin.A.shape[0]
    planar = not md.is_spatial and _is_planar(md, kin, np.random.default_rng(3))
    lam = ca.SX.sym("lam", m)
    loads = [(body, rP, vec) for body, rP, vec in kin.loads]
    k = 0
    for c in md.constraints:
        loads.append((c.body, kin.position(c.point), lam[k] * kin.low.vector(c.direction)))
        k += 1
    for h in md.holonomic_constraints:
        if h.reaction is None:
            raise NotApplicable(f"model {md.name!r}: holonomic constraint {h.name!r} declares no reaction "
                                "(point, direction, body), so Newton-Euler cannot place its force")
        point, direction, body, *other = h.reaction
        force = lam[k] * kin.low.vector(direction)
        loads.append((body, kin.position(point), force))
        if other:  # a loop closure: the opposite force on the other body
            loads.append((other[1], kin.position(other[0]), -force))
        k += 1
    extra = []
    for j in md.joints:
        if j.kind == "free":
            continue  # transmits nothing
        rJ = kin.position(j.point)
        if j.kind == "spherical":  # the force only
            R = ca.SX.sym(f"{j.name}_R", 3)
            extra.append(R)
            loads += [(j.child, rJ, R), (j.parent, rJ, -R)]
            continue
        if planar:
            if j.kind == "prismatic":
                raise NotApplicable(f"model {md.name!r}: prismatic joint {j.name!r} in a planar model: planar "
                                    "Newton-Euler takes pins only")
            R = ca.SX.sym(f"{j.name}_R", 2)
            force, moment = ca.vertcat(R, 0), None
            extra.append(R)
        else:
            if j.axis is None:
                raise NotApplicable(f"model {md.name!r}: joint {j.name!r} has no axis; a spatial model needs "
                                    "revolute joints with an axis")
            e1, e2 = _normal_pair(kin, j)
            if j.kind == "prismatic":  # free along the axis: the force normal to it and the whole moment
                R, Mj = ca.SX.sym(f"{j.name}_R", 2), ca.SX.sym(f"{j.name}_M", 3)
                force, moment = R[0] * e1 + R[1] * e2, Mj
            else:
                R, Mj = ca.SX.sym(f"{j.name}_R", 3), ca.SX.sym(f"{j.name}_M", 2)
                force, moment = R, Mj[0] * e1 + Mj[1] * e2
            extra += [R, Mj]
        loads.append((j.child, rJ, force))
        loads.append((j.parent, rJ, -force))
        if moment is not None:
            loads += [(j.child, None, moment), (j.parent, None, -moment)]
    for s in md.supports:
        R = ca.SX.sym(s.name, 1)
        loads.append((s.body, kin.position(s.point), R * kin.low.vector(s.direction)))
        extra.append(R)
    rows = []
    for bk in kin.bodies.values():
        F, Mo = ca.SX.zeros(3, 1), ca.SX.zeros(3, 1)
        for body, rP, vec in loads:
            if body != bk.name:
                continue  # ground reactions take no equation
            if rP is None:
                Mo += vec
            else:
                F += vec
                Mo += ca.cross(rP - bk.rG, vec)
        if kin.gravity is not None:
            F += bk.m * kin.gravity
        fr, mr = F - bk.m * bk.aG, Mo - bk.hdot
        rows += [fr[0], fr[1], mr[2]] if planar else [fr, mr]
    if m:
        rows.append(kin.A @ qdd + kin.Adot_qd)
    stacked = ca.vertcat(*rows)
    # rows that vanish identically (a body that cannot turn or leave the plane, with nothing acting
    # there: a particle's moment rows) carry no information
    eqs = ca.vertcat(*[stacked[i] for i in range(stacked.shape[0]) if not stacked[i].is_zero()])
    z = ca.vertcat(qdd, lam, *extra)
    if eqs.shape[0] != z.shape[0]:
        per = "3 per planar body" if planar else "6 per body"
        raise NotApplicable(f"model {md.name!r}: Newton-Euler has {eqs.shape[0]} non-trivial equations (up to "
                            f"{per}, + {m} constraints) for {z.shape[0]} unknowns ({n} accelerations, {m} constraint reactions, "
                            f"{z.shape[0] - n - m} joint and support reactions); declare the joints (with axes) "
                            "and supports that hold each body")
    K, rhs = _split(-eqs, z)
    return Equations("newton_euler", kin.mode, n, m, sig.inputs[kin.mode], {"matrix": K, "rhs": rhs})


def _normal_pair(kin: Kinematics, j) -> tuple[ca.SX, ca.SX]:
    """Two unit vectors normal to a joint axis (inertial components), fixed in the parent body."""
    md = kin.model
    frame = md.frame if j.parent == GROUND else md.body_named(j.parent).frame
    a = sp.Matrix(j.axis.to_matrix(frame))
    axis_dir = a / sp.sqrt(sum(x**2 for x in a))
    pick = min(range(3), key=lambda i: abs(float(sp.sympify(axis_dir[i]).subs(md.defaults))))
    e = sp.zeros(3, 1)
    e[pick] = 1
    e1 = axis_dir.cross(e)
    e1 = e1 / sp.sqrt(sum(x**2 for x in e1))
    e2 = axis_dir.cross(e1)
    R = kin.low.rotation(frame)
    return R @ kin.low.scalars(list(e1)), R @ kin.low.scalars(list(e2))


METHODS = {"newton_euler": newton_euler, "lagrange": lagrange, "kane": kane}


def _check_dependents(model: Model, kin: Kinematics) -> None:
    """The constraints must determine the dependent coordinates and speeds (structurally)."""
    if model.holonomic_constraints:
        qdep = [model.speed_index(c) for c in model.dependent_coordinates]
        J = ca.jacobian(kin.holonomic(), kin.sig.q)[:, qdep]
        if ca.sprank(J.sparsity()) < len(qdep):
            raise ModelError(f"model {model.name!r}: the holonomic constraints "
                             f"{[h.name for h in model.holonomic_constraints]} do not determine the dependent "
                             f"coordinates {[str(c.func) for c in model.dependent_coordinates]} (singular Jacobian "
                             "df/dq_dep); name the coordinates each constraint fixes")
    ind, dep = model.speed_indices()
    if dep and ca.sprank(kin.A[:, dep].sparsity()) < len(dep):
        raise ModelError(f"model {model.name!r}: the constraints do not determine the dependent speeds "
                         f"{[str(model.q[i].func) + '_d' for i in dep]} (their block of A(q) is singular); choose "
                         "other independent speeds")


def derive_all(model: Model, modes: list[str], timings: dict) -> tuple[dict, dict, Signals]:
    """Every method in every mode; returns ({(method, mode): Equations}, skipped, signals)."""
    import time

    sig = Signals.of(model, modes)
    equations, skipped = {}, {}
    for mode in modes:
        t0 = time.perf_counter()
        kin = Kinematics(model, sig, mode)
        _check_dependents(model, kin)
        if sig.A is None:
            sig.A, sig.Adot_qd, sig.holonomic = kin.A, kin.Adot_qd, kin.holonomic()
        timings[f"kinematics ({mode})"] = time.perf_counter() - t0
        for name, method in METHODS.items():
            if name in skipped:
                continue
            t0 = time.perf_counter()
            try:
                equations[(name, mode)] = method(kin)
            except NotApplicable as exc:
                skipped[name] = str(exc)
            timings[f"{name} ({mode})"] = time.perf_counter() - t0
    return equations, skipped, sig
