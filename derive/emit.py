"""Emission to ``generated/<model>/``: CasADi functions, C sources and headers, manifest.

Everything is written to a staging folder beside the target and swapped in only when the
whole model succeeded, so a failure (or a kill) leaves ``generated/`` as it was.
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import sympy as sp

from . import codegen, domains, laws, lie, partition
from .equations import Symbols, solve_kkt  # noqa: F401 (solve_kkt re-exported)
from .model import Model
from .pipeline import Derivation
from .sym2casadi import SympyToCasADi

MANIFEST_VERSION = 1
RESIDUAL_FLOOR = 1e-12
SCALAR_OUTPUTS = {"T", "V_gravity", "cond"}  # kinetic and potential energy, condition number
DERIVE_DIR = Path(__file__).parent
SHIPPED = DERIVE_DIR.resolve().parent / "generated"  # the shipped models' folder (the `generated` package)
TIMINGS = "timings.json"  # per-stage seconds of the last derivation (not committed, not in the manifest)


@dataclass
class Emitted:
    function: ca.Function
    doc: str
    route: str = "lagrange"  # the derivation the function's graph comes from (see ROUTES)


ROUTES = {
    "lagrange": "Lagrange's equations (energy derivatives by AD; KKT system solved by the Schur complement)",
    "kane": "Kane's reduced equations (independent speeds)",
    "kinematics": "the model's kinematics (no dynamics)",
    "parameters": "the model's declared parameter domains (no dynamics)",
    "articulated_body": "articulated-body algorithm on the kinematic tree, constraints by the Schur complement",
    "composite_rigid_body": "composite-rigid-body algorithm on the kinematic tree",
    "recursive_newton_euler": "recursive Newton-Euler on the kinematic tree",
    "partitioned": "the partitioned (reduced) dynamics and control laws built from the emitted M, h, D and A",
    "tree_energy": "Lagrange's terms of the kinetic energy built over the kinematic tree (derivatives by AD)",
}


def build_functions(d: Derivation) -> list[Emitted]:
    """All functions of a model, in a fixed order."""
    md = d.model
    sig = d.signals
    q, qd, p = sig.q, sig.qd, sig.p
    lag = d.lagrange("torque")
    n, m = lag.n, lag.m
    M, G, Mdot_qd, Q0, D, A, Adot_qd, Tk = (lag.sx[k] for k in ("M", "G", "Mdot_qd", "Q0", "D", "A", "Adot_qd", "T"))
    routes = {k: "lagrange" for k in ("M", "G", "Mdot_qd", "T")}
    if "torque" in d.trees:
        # CRBA's mass matrix and the tree's O(n) energy graph (O(n) derivatives by AD) against
        # Lagrange's flat ones, all proven equal by the cross-check: each function the smaller graph
        pc = d.trees["torque"].pieces(sig, "torque")
        tree_route = {"M": "composite_rigid_body", "G": "tree_energy", "Mdot_qd": "tree_energy", "T": "tree_energy"}
        signature = {"M": [q, p], "G": [q, qd, p], "Mdot_qd": [q, qd, p], "T": [q, qd, p]}
        flat = {"M": M, "G": G, "Mdot_qd": Mdot_qd, "T": Tk}
        for k in flat:
            routes[k] = _smallest([("", v) for v in signature[k]], {"lagrange": flat[k], tree_route[k]: pc[k]}, sig)
            flat[k] = pc[k] if routes[k] != "lagrange" else flat[k]
        M, G, Mdot_qd, Tk = flat["M"], flat["G"], flat["Mdot_qd"], flat["T"]
    out: list[Emitted] = []

    def add(name, ins, outs, doc, route="lagrange"):
        # outputs dense: the runtime's buffers and the C callers read full column-major arrays
        syms, exprs = _at_configuration(sig, ins, [v for _, v in outs])
        f = ca.Function(name, syms, [ca.densify(v) for v in exprs], [k for k, _ in ins],
                        [k for k, _ in outs], {"cse": True})
        out.append(Emitted(f, doc, route))

    trees = d.trees
    add("mass_matrix", [("q", q), ("p", p)], [("M", M)], "Mass matrix M(q) of the generalized coordinates.",
        routes["M"])
    if m:
        add("constraint_matrix", [("q", q), ("p", p)], [("A", A)], "Constraint matrix A(q): A qd = 0.", "kinematics")
        add("constraint_bias", [("q", q), ("qd", qd), ("p", p)], [("Adot_qd", Adot_qd)], "Adot qd.", "kinematics")
    add("input_matrix", [("q", q), ("p", p)], [("D", D)], "Input matrix D(q): generalized force Q = D u.")
    add("kinetic_gradient", [("q", q), ("qd", qd), ("p", p)], [("G", G)], "G = dT/dq.", routes["G"])
    add("mass_matrix_dot_qd", [("q", q), ("qd", qd), ("p", p)], [("Mdot_qd", Mdot_qd)], "Mdot qd.",
        routes["Mdot_qd"])
    add("kinetic_energy", [("q", q), ("qd", qd), ("p", p)], [("T", Tk)], "Kinetic energy T(q, qd).",
        routes["T"])
    if md.gravity_field is not None:
        add("potential_energy", [("q", q), ("p", p)], [("V_gravity", lag.sx["V"])], "Potential energy of gravity V(q).")
    if md.holonomic_constraints:
        add("holonomic_residual", [("q", q), ("p", p)], [("f", lag.sx["f"])],
            f"Residuals f(q) of the holonomic constraints {[h.name for h in md.holonomic_constraints]} (zero on the "
            "constraint manifold).", "kinematics")
    for mode, suffix in (("torque", ""), ("motor", "_motor")):
        if ("lagrange", mode) not in d.equations:
            continue
        e = d.lagrange(mode)
        K, r = e.sx["matrix"], e.sx["rhs"]
        um = sig.u[mode]
        what = "input torques/forces" if mode == "torque" else "motor voltages"
        ins = [("q", q), ("qd", qd), ("u", um), ("p", p)]
        # every route's accelerations are proven equal by the cross-check: emit the smallest graph
        # (the KKT solve of the whole mass matrix only when it may be: without Kane's reduced form
        # or the tree, or for the multipliers of small models)
        qdd_routes, lam_routes = {}, {}
        kane = d.equations.get(("kane", mode))
        if kane is not None and (m or mode not in trees):  # without constraints Kane's is a flat n x n solve
            kane_qdd = kane.explicit_qdd()
            if kane_qdd is not None:
                qdd_routes["kane"] = kane_qdd
        if mode in trees:
            pc = trees[mode].pieces(sig, mode)
            qdd_routes["articulated_body"], lam_routes["articulated_body"] = pc["qdd"], pc["lam"]
        if not qdd_routes or (m and mode not in trees):
            z = solve_kkt(K, r, n, m)
            qdd_routes.setdefault("lagrange", z[:n])
            lam_routes["lagrange"] = z[n:n + m]
        route = _smallest(ins, qdd_routes, sig)
        add(f"forward_dynamics{suffix}", ins, [("qdd", qdd_routes[route])],
            f"Constrained accelerations qdd ({ROUTES[route]}), {what} u.", route)
        if m:
            route = _smallest(ins, lam_routes, sig)
            add(f"multipliers{suffix}", ins, [("lam", lam_routes[route])],
                f"Reaction forces of the {_constraint_kinds(md)} along their directions [N] ({ROUTES[route]}), "
                f"{what} u.", route)
    h = Mdot_qd - G - Q0
    _inverse_dynamics_functions(d, sig, M, h, add)
    if md.partition is not None:
        _partition_functions(md, sig, M, h, D, A, Adot_qd, functools.partial(add, route="partitioned"))
    if md.motors:
        _motor_functions(d, sig, add)
    _output_functions(d, sig, add)
    _configuration_functions(md, add)
    for mode, suffix in (("torque", ""), ("motor", "_motor")):
        if mode in d.linear:
            lin = d.linear[mode]
            add(f"linear_model{suffix}", [("p", p)], [("F", lin.F), ("G", lin.G)],
                f"Linearization about the nominal trajectory, states {[str(s) for s in lin.states]}.")
            add(f"nominal_input{suffix}", [("p", p)], [("u0", lin.nominal_inputs)],
                "Inputs that hold the nominal trajectory steady (the linearization point).")
            so = lin.second_order
            if so is not None and mode == "torque":
                add(so["name"], [("p", p)], [(k, so[k]) for k in ("M", "C1", "K0", "K2")],
                    f"M qdd + s C1 qd + (g K0 + s^2 K2) q = u of the linear model, q = "
                    f"{[str(s) for s in lin.states[:len(lin.states) // 2]]}.")
    if "torque" in d.linear and d.linear["torque"].outputs:
        lin = d.linear["torque"]
        add("output_matrix", [("p", p)], list(lin.outputs.items()), "Linearized output matrices per sensor set.")
    dom, _, _ = domains.build(md, p)
    out.append(Emitted(dom, "Parameter domains: inside = 1 when every margin holds (>= 0, > 0 where strict: "
                            "parameter bounds, body masses, physical inertias); the bodies' inertias side by side.",
                       "parameters"))
    for alias, target in md.aliases.items():
        f = next(e.function for e in out if e.function.name() == target)
        ins = [(f.name_in(i), _sym_like(f, i)) for i in range(f.n_in())]
        res = f(*[v for _, v in ins])
        outs = list(res) if isinstance(res, (list, tuple)) else [res]
        add(alias, ins, list(zip([f.name_out(i) for i in range(f.n_out())], outs)), f"Alias of {target}.")
    return out


def _constraint_kinds(md) -> str:
    """How the multipliers' doc names the constraints."""
    if md.holonomic_constraints:
        return "constraints"
    return "point contacts and no-slip constraints" if md.contacts else "no-slip constraints"


def _at_configuration(sig, ins: list, outs: list) -> tuple[list, list]:
    """Inputs and outputs of an emitted function: the configuration in place of the tangent
    coordinates (every chart at its centre) when the model has quaternions."""
    syms = [sig.q_in if v is sig.q else v for _, v in ins]
    return syms, sig.emitted(list(outs))


def _smallest(ins: list, routes: dict, sig) -> str:
    """The route whose expression compiles to the fewest instructions (ties: the first listed).

    A graph with more than four times the nodes of the smallest never wins after common
    subexpressions are merged, so only the others are compiled to count (a 40-link chain's
    flat mass matrix has over a million nodes, its composite-rigid-body one some twenty thousand).
    """
    nodes = {r: ca.n_nodes(ca.densify(e)) for r, e in routes.items()}
    near = [r for r in routes if nodes[r] <= 4 * min(nodes.values())]

    def size(expr):
        syms, exprs = _at_configuration(sig, ins, [expr])
        return ca.Function("size", syms, [ca.densify(exprs[0])], {"cse": True}).n_instructions()

    return min(near, key=lambda r: (size(routes[r]), list(routes).index(r)))


def _inverse_dynamics_functions(d: Derivation, sig, M, h, add) -> None:
    """Inverse dynamics and its gravity form: recursive Newton-Euler on a tree, else Lagrange's terms."""
    md = d.model
    q, qd, qdd, p = sig.q, sig.qd, sig.qdd, sig.p
    doc = ("Inverse dynamics: the generalized forces D u + A^T lam that produce the accelerations qdd, i.e. "
           "M qdd + h(q, qd) less the generalized forces of gravity and of the loads that do not depend on u.")
    gdoc = "Generalized gravity: the generalized forces that hold the model still against gravity, dV/dq."
    if "torque" in d.trees:
        pc = d.trees["torque"].pieces(sig, "torque")
        add("inverse_dynamics", [("q", q), ("qd", qd), ("qdd", qdd), ("p", p)], [("tau", pc["tau"])], doc,
            "recursive_newton_euler")
        if "tau_g" in pc:
            add("generalized_gravity", [("q", q), ("p", p)], [("tau_g", pc["tau_g"])], gdoc, "recursive_newton_euler")
        return
    add("inverse_dynamics", [("q", q), ("qd", qd), ("qdd", qdd), ("p", p)], [("tau", M @ qdd + h)], doc)
    lag = d.lagrange("torque")
    if md.gravity_field is not None:
        add("generalized_gravity", [("q", q), ("p", p)], [("tau_g", ca.gradient(lag.sx["V"], q))], gdoc)


def _sym_like(f: ca.Function, i: int) -> ca.SX:
    return ca.SX.sym(f.name_in(i), f.size1_in(i), f.size2_in(i))


def _partition_functions(md, sig, M, h, D, A, Adot_qd, add) -> None:
    q, qd, p = sig.q, sig.qd, sig.p
    names = [str(c.func) for c in md.q]
    i1 = [names.index(str(c.func)) for c in md.partition.q1]
    i2 = [names.index(str(c.func)) for c in md.partition.q2]
    proj = partition.project(M, h, D, A, Adot_qd)
    red = partition.reduce(M, proj, i1, i2)
    add("projected_bias", [("q", q), ("qd", qd), ("p", p)], [("f", proj.f)], "f of M qdd + f = H u (eqs. 3.3-3.8).")
    add("projected_input", [("q", q), ("p", p)], [("H", proj.H)], "H of M qdd + f = H u (eq. 3.8).")
    add("reduced_mass", [("q", q), ("p", p)], [("Mt", red.Mt)], "Mt = M11 - M12 M22^-1 M21 (eq. 3.16).")
    add("reduced_bias", [("q", q), ("qd", qd), ("p", p)], [("ft", red.ft)], "ft = f1 - M12 M22^-1 f2 (eq. 3.17).")
    add("reduced_input", [("q", q), ("p", p)], [("Ht", red.Ht)], "Ht = H1 - M12 M22^-1 H2 (eq. 3.18).")
    k = len(i1)
    q1dd_r, e, ei, ed = (ca.SX.sym(nm, k) for nm in ("q1dd_r", "e", "ei", "ed"))
    Kp, Ki, Kd = (ca.SX.sym(nm, k) for nm in ("Kp", "Ki", "Kd"))
    ff = laws.feedforward(red)
    v_pd = q1dd_r + ff - Kp * e - Kd * ed
    v_pid = q1dd_r + ff - Kp * e - Ki * ei - Kd * ed
    add("pd_control", [("q", q), ("qd", qd), ("q1dd_r", q1dd_r), ("e", e), ("ed", ed), ("Kp", Kp), ("Kd", Kd),
                       ("p", p)], [("u", laws.min_norm_input(red, v_pd))],
        "Minimum-norm computed-torque PD (eqs. 3.25-3.26, erratum H2: Kp on e, Kd on ed).")
    add("pid_control", [("q", q), ("qd", qd), ("q1dd_r", q1dd_r), ("e", e), ("ei", ei), ("ed", ed), ("Kp", Kp),
                        ("Ki", Ki), ("Kd", Kd), ("p", p)], [("u", laws.min_norm_input(red, v_pid))],
        "Minimum-norm computed-torque PID (eq. 6.10).")
    add("control_conditioning", [("q", q), ("p", p)], [("cond", laws.condition_number_spd(laws.gram(red)))],
        "Condition number of B B^T, B = Mt^-1 Ht: large near singular configurations.")
    add("control_gram", [("q", q), ("p", p)], [("BBt", laws.gram(red))], "B B^T, B = Mt^-1 Ht.")


def _motor_functions(d: Derivation, sig, add) -> None:
    """Inverse motor model (voltage for commanded inputs) and the voltage limiter."""
    md = d.model
    q, qd, p, u = sig.q, sig.qd, sig.p, sig.u["torque"]
    sym = Symbols.of(md)
    conv = sig.converter("torque")
    by_input = {mt.drives: mt for mt in md.motors}
    motors = [by_input[ui] for ui in md.inputs if ui in by_input]
    rates = conv.matrices([sp.Matrix([sym.plain(md, mt.rate) for mt in motors])])[0]
    volts = []
    lim = [u[k] for k in range(u.shape[0])]  # inputs without a motor pass the limiter unchanged
    for i, mt in enumerate(motors):
        k = md.inputs.index(mt.drives)
        subs = {s: sig.base[s] for s in md.param_symbols}
        tpi = SympyToCasADi(subs).matrices([sp.Matrix([mt.torque_per_input])])[0]
        wt_sym, rate_sym, volt_sym = sp.symbols("wt_ rate_ volt_", real=True)
        vexpr = mt.voltage_for(wt_sym, rate_sym)
        texpr = mt.wheel_torque(volt_sym, rate_sym, 0)
        cmap = dict(subs)
        cmap.update({wt_sym: tpi[0] * u[k], rate_sym: rates[i]})
        volts.append(SympyToCasADi(cmap).matrices([sp.Matrix([vexpr])])[0])
        if md.voltage_limit is not None:
            vmax = sig.base[md.voltage_limit]
            clipped = ca.fmin(ca.fmax(volts[-1], -vmax), vmax)
            cmap2 = dict(subs)
            cmap2.update({volt_sym: clipped, rate_sym: rates[i]})
            lim[k] = SympyToCasADi(cmap2).matrices([sp.Matrix([texpr])])[0] / tpi[0]
    driven = [str(mt.drives) for mt in motors]
    add("motor_voltage", [("q", q), ("qd", qd), ("u", u), ("p", p)], [("V", ca.vertcat(*volts))],
        f"Motor voltages that produce the commanded inputs u at the current speeds (inverse motor model), "
        f"one per motor-driven input: {driven}.")
    if md.voltage_limit is not None:
        add("limit_forces", [("q", q), ("qd", qd), ("u", u), ("p", p)], [("u_lim", ca.vertcat(*lim))],
            "Inputs the motors can exert: voltages clipped to +-V_max, back through the motor model "
            "(inputs without a motor unchanged).")


def _configuration_functions(md, add) -> None:
    """integrate, difference, the kinematic map and the Lie bracket, joint by joint (plain
    coordinates: q + v dt, q1 - q0, qd, 0)."""
    nq, nv = len(md.q), md.nv
    q, q1, v, w = ca.SX.sym("q", nq), ca.SX.sym("q1", nq), ca.SX.sym("v", nv), ca.SX.sym("w", nv)
    dt = ca.SX.sym("dt")
    parts: dict = {"integrate": [], "difference": [], "rates": [], "bracket": []}
    for g, qi, vi in md.layout():
        a, b = slice(qi[0], qi[-1] + 1), slice(vi[0], vi[-1] + 1)
        if g is None:
            parts["integrate"].append(q[a] + v[b] * dt)
            parts["difference"].append(q1[a] - q[a])
            parts["rates"].append(v[b])
            parts["bracket"].append(ca.SX.zeros(1, 1))
            continue
        parts["integrate"].append(lie.integrate(g.kind, q[a], v[b] * dt))
        parts["difference"].append(lie.difference(g.kind, q[a], q1[a]))
        parts["rates"].append(lie.rates(g.kind, q[a], v[b]))
        parts["bracket"].append(lie.bracket(g.kind, v[b], w[b]))
    kinds = "plain" if not md.groups else ", ".join(sorted({g.kind for g in md.groups}))
    add("integrate", [("q", q), ("v", v), ("dt", dt)], [("q_next", ca.vertcat(*parts["integrate"]))],
        f"The configuration reached from q with the constant speeds v over dt: q exp(v dt) on each joint's "
        f"group ({kinds}; unit quaternions stay unit), as Pinocchio's integrate.", "kinematics")
    add("difference", [("q", q), ("q1", q1)], [("v", ca.vertcat(*parts["difference"]))],
        "The speeds that take q to q1 in unit time: log(q^-1 q1) on each joint's group, as Pinocchio's difference.",
        "kinematics")
    add("configuration_rates", [("q", q), ("v", v)], [("q_dot", ca.vertcat(*parts["rates"]))],
        "The coordinates' time derivatives for the speeds v (the kinematic map; v itself for plain coordinates).",
        "kinematics")
    add("lie_bracket", [("v", v), ("w", w)], [("vw", ca.vertcat(*parts["bracket"]))],
        "The Lie bracket [v, w] of two speed vectors, joint by joint (zero for plain coordinates): the "
        "commutator terms of Lie-group integrators.", "kinematics")


def _output_functions(d: Derivation, sig, add) -> None:
    md = d.model
    sym = Symbols.of(md)
    conv = SympyToCasADi(sig.base)
    for group, names in md.output_groups.items():
        exprs = sp.Matrix([sym.plain(md, md.outputs[k]) for k in names])
        uses_qd = bool(exprs.free_symbols & set(sym.qd))
        val = conv.matrices([exprs])[0]
        ins = [("q", sig.q)] + ([("qd", sig.qd)] if uses_qd else []) + [("p", sig.p)]
        add(group, ins, [(group, val)], f"Outputs {names}.")


# ---------------------------------------------------------------------------------------
def derive_hash() -> str:
    """Hash of the derive/ core: every .py outside derive/models/ (other models' files are left out,
    so adding a model does not make the others stale)."""
    h = hashlib.sha256()
    for f in sorted(DERIVE_DIR.rglob("*.py")):
        rel = f.relative_to(DERIVE_DIR).as_posix()
        if not rel.startswith("models/"):
            h.update(rel.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def source_hashes(md: Model, folder: Path) -> dict:
    """What ``folder`` (the model's generated folder) was made from, for the runtime's staleness check.

    ``model_sha256`` is the hash of the model file (of nothing for a model built in code),
    ``files`` the hashes of it and of the helper modules it imported from its folder, by path
    relative to that folder, and ``model_file`` the model file's path relative to ``folder``
    (None for the models of derive/models/, which are found there by name).
    """
    src = md.source_file if md.source_file is not None else DERIVE_DIR / "models" / f"{md.name}.py"
    files = md.source_files or ({src.name: src} if src.exists() else {})
    shipped = src.resolve().parent == (DERIVE_DIR / "models").resolve()
    return {"model_sha256": hashlib.sha256(src.read_bytes() if src.exists() else b"").hexdigest(),
            "derive_sha256": derive_hash(),
            "model_file": None if shipped or not src.exists() else
            Path(os.path.relpath(src.resolve(), folder.resolve())).as_posix(),
            "files": {rel: hashlib.sha256(Path(f).read_bytes()).hexdigest() for rel, f in sorted(files.items())}}


def _linearization_entry(md, mode: str, lin) -> dict:
    """Manifest entry of one linearization: states, its functions and the output groups."""
    suffix = "" if mode == "torque" else f"_{mode}"
    entry: dict[str, object] = {"states": [str(s) for s in lin.states],
                                "function": f"linear_model{suffix}",
                                "nominal_input": f"nominal_input{suffix}"}
    if lin.outputs:  # output_matrix holds one H per group (same for every mode), rows as listed
        entry["outputs"] = {name: list(md.linearization.outputs[name]) for name in lin.outputs}
    return entry


def _residual_bound(r: float) -> str:
    """Residuals as a power-of-ten bound, floored at 1e-12.

    Round-off residuals (1e-16..1e-13) differ between machines and BLAS builds; a decade bound
    of them would flip bytes in the manifest. Everything at round-off level reads "1e-12".
    """
    import math

    if r <= RESIDUAL_FLOOR:
        return f"{RESIDUAL_FLOOR:.0e}"
    return f"1e{math.ceil(math.log10(r))}"


def _units_entry(md) -> dict:
    """Units of the coordinates and inputs that declare them (names as in the manifest)."""
    coords = [str(c.func) for c in md.q]
    inputs = {str(u): md.units[str(u)] for u in md.inputs if str(u) in md.units}
    inputs.update({str(m.voltage): "V" for m in md.motors})  # the motor mode's inputs
    return {"coordinates": {c: md.units[c] for c in coords if c in md.units}, "inputs": inputs}


def manifest(d: Derivation, funcs: list[Emitted], c_sources: dict[str, str], folder: Path) -> dict:
    """The manifest of ``d`` emitted into ``folder`` (the model's final folder, not the staging one)."""
    md = d.model

    def sig(f, i, out):
        entry = {"name": f.name_out(i) if out else f.name_in(i),
                 "shape": list(f.size_out(i) if out else f.size_in(i))}
        if out and entry["name"] in SCALAR_OUTPUTS:
            entry["scalar"] = True  # returned as a float; every other output is an array
        return entry

    return {
        "manifest_version": MANIFEST_VERSION,
        "model": md.name,
        "doc": md.doc,
        "options": md.options,  # the keyword options build() was called with
        "coordinates": [str(c.func) for c in md.q],
        "speeds": md.speed_names,
        "independent_speeds": [md.speed_name(v) for v in md.independent_speeds],
        "configuration": [{"joint": g.joint, "kind": g.kind, "q": qi, "v": vi} for g, qi, vi in md.layout()
                          if g is not None],
        "inputs": {mode: [str(s) for s in e.inputs] for (meth, mode), e in sorted(d.equations.items())
                   if meth == "lagrange"},
        "constraints": [c.name for c in md.constraints] + [h.name for h in md.holonomic_constraints],
        **({"units": _units_entry(md)} if md.units else {}),
        **({"partition": {"q1": [str(c.func) for c in md.partition.q1], "q2": [str(c.func) for c in md.partition.q2]}}
           if md.partition is not None else {}),
        **({"contacts": {c: {"body": next(k.body for k in md.constraints if k.name == names[0]),
                             "multipliers": names} for c, names in md.contacts.items()}}
           if md.contacts else {}),
        **({"holonomic": [{"name": h.name, "dependent": str(h.dependent.func)} for h in md.holonomic_constraints]}
           if md.holonomic_constraints else {}),
        "parameters": [domains.parameter_entry(p) for p in md.parameters],
        "parameter_domain": domains.manifest_entry(*domains.build(md, ca.SX.sym("p", len(md.parameters)))[1:]),
        **({"joints": md.joint_info} if md.joint_info else {}),
        "functions": [{"name": e.function.name(), "doc": e.doc,
                       "inputs": [sig(e.function, i, False) for i in range(e.function.n_in())],
                       "outputs": [sig(e.function, i, True) for i in range(e.function.n_out())],
                       "route": e.route,
                       "file": f"{e.function.name()}.casadi", "c_source": f"{e.function.name()}.c"}
                      for e in funcs],
        "routes": {r: ROUTES[r] for r in sorted({e.route for e in funcs})},
        "kinematic_tree": {"modes": sorted(d.trees), "skipped": dict(sorted(d.tree_skipped.items())),
                           **({"bodies": len(next(iter(d.trees.values())).links),
                               "depth": next(iter(d.trees.values())).depth} if d.trees else {})},
        "linearization": {mode: _linearization_entry(md, mode, lin) for mode, lin in sorted(d.linear.items())},
        "methods": sorted({meth for meth, _ in d.equations}),
        "methods_skipped": d.skipped,
        "crosscheck": [{"mode": r.mode, "pair": r.pair, "quantity": r.quantity,
                        "residual_below": _residual_bound(r.residual)}
                       for r in d.residuals],
        "c_header": f"{md.name}.h",
        "c_sources": c_sources,  # what lib<model>.so is built from (`make lib` stamps it with these hashes)
        "sources": source_hashes(md, folder),
        "versions": {"casadi": ca.__version__, "sympy": sp.__version__},  # type: ignore[attr-defined]
    }


PACKAGE_INIT = '''"""Generated models (data only): one folder per model, written by ``python -m derive``.

Load them with ``runtime.load("<name>")``. Never edit these files by hand; run ``make models``.
"""
'''


def write(d: Derivation, out_root: Path) -> Path:
    """Emit ``d`` into ``out_root/<model>`` atomically; returns the final folder."""
    name = d.model.name
    out_root.mkdir(parents=True, exist_ok=True)
    init = out_root / "__init__.py"  # the shipped generated/ is an import package holding data (a user's is not)
    if out_root.resolve() == SHIPPED and (not init.exists() or init.read_text() != PACKAGE_INIT):
        init.write_text(PACKAGE_INIT)
    with open(out_root / f".lock-{name}", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one writer per model at a time; the next waits
        return _write_locked(d, out_root, name)


def _write_locked(d: Derivation, out_root: Path, name: str) -> Path:
    _recover(out_root, name)
    t0 = time.perf_counter()
    funcs = build_functions(d)
    d.timings["emission: functions"] = time.perf_counter() - t0
    stage = out_root / f".staging-{name}-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    try:
        t0 = time.perf_counter()
        for e in funcs:
            e.function.save(str(stage / f"{e.function.name()}.casadi"))
        c_sources = codegen.write_c([e.function for e in funcs], name, stage)
        man = manifest(d, funcs, c_sources, out_root / name)
        man["files"] = {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(stage.iterdir())}
        (stage / "manifest.json").write_text(json.dumps(man, indent=2, sort_keys=False) + "\n")
        d.timings["emission: files and C code"] = time.perf_counter() - t0
        write_timings(d, stage)
        if os.environ.get("EOMC_TEST_STALL_BEFORE_SWAP"):  # lets a test kill us mid-regeneration
            time.sleep(float(os.environ["EOMC_TEST_STALL_BEFORE_SWAP"]))
        _swap(stage, out_root / name)
    finally:
        if stage.exists():
            shutil.rmtree(stage)
    return out_root / name


def write_timings(d: Derivation, folder: Path) -> None:
    """Seconds per derivation stage, beside the manifest (machine timings are not byte-stable, so
    they stay out of the manifest and out of version control)."""
    doc = {"model": d.model.name, "seconds": {k: round(v, 3) for k, v in d.timings.items()},
           "total_seconds": round(sum(d.timings.values()), 3)}
    (folder / TIMINGS).write_text(json.dumps(doc, indent=2) + "\n")


def _keep_current_library(stage: Path, target: Path) -> None:
    """Keep what ``make lib`` built from C that did not change, so it recompiles only the rest.

    A C file or header with the same bytes keeps its old modification time and its object file;
    the library and its stamp are kept when the stamp lists exactly the new C sources.
    """
    if not target.is_dir():
        return
    for new in sorted([*stage.glob("*.c"), *stage.glob("*.h")]):
        old = target / new.name
        if old.is_file() and old.read_bytes() == new.read_bytes():
            st = old.stat()
            os.utime(new, ns=(st.st_atime_ns, st.st_mtime_ns))
            obj = old.with_suffix(".o")
            if new.suffix == ".c" and obj.is_file():
                shutil.copy2(obj, stage / obj.name)
    name = target.name
    lib, stamp = target / f"lib{name}.so", target / f"lib{name}.so.sha256"
    sources = json.loads((stage / "manifest.json").read_text())["c_sources"]
    if lib.is_file() and stamp.is_file() and stamp.read_text() == _library_stamp(sources):
        for f in (lib, stamp):
            shutil.copy2(f, stage / f.name)


def _library_stamp(c_sources: dict[str, str]) -> str:
    """The stamp ``make lib`` writes beside ``lib<model>.so``: ``sha256sum`` of its C sources by name."""
    return "".join(f"{sha}  {f}\n" for f, sha in sorted(c_sources.items()))


def _swap(stage: Path, target: Path) -> None:
    _keep_current_library(stage, target)
    old = target.parent / f".old-{target.name}"
    if old.exists():
        shutil.rmtree(old)
    if target.exists():
        os.replace(target, old)
    os.replace(stage, target)
    if old.exists():
        shutil.rmtree(old)


def _recover(out_root: Path, name: str) -> None:
    """Undo a swap interrupted between its two renames; drop stale staging folders."""
    old, target = out_root / f".old-{name}", out_root / name
    if old.exists() and not target.exists():
        os.replace(old, target)
    elif old.exists():
        shutil.rmtree(old)
    for st in out_root.glob(f".staging-{name}-*"):
        shutil.rmtree(st, ignore_errors=True)
