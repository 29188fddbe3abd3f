"""Emission to ``generated/<model>/``: CasADi functions, C source and header, manifest.

Everything is written to a staging folder beside the target and swapped in only when the
whole model succeeded, so a failure (or a kill) leaves ``generated/`` as it was.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import sympy as sp

from . import domains, laws, partition
from .equations import Symbols, solve_kkt  # noqa: F401 (solve_kkt re-exported)
from .pipeline import Derivation
from .sym2casadi import SympyToCasADi

MANIFEST_VERSION = 1
RESIDUAL_FLOOR = 1e-12
SCALAR_OUTPUTS = {"T", "V_gravity", "cond"}  # kinetic and potential energy, condition number
DERIVE_DIR = Path(__file__).parent
TIMINGS = "timings.json"  # per-stage seconds of the last derivation (not committed, not in the manifest)


@dataclass
class Emitted:
    function: ca.Function
    doc: str


class _Signals:
    """The CasADi symbols every function draws its inputs from."""

    def __init__(self, d: Derivation) -> None:
        md = d.model
        n = len(md.q)
        self.q = ca.SX.sym("q", n)
        self.qd = ca.SX.sym("qd", n)
        self.p = ca.SX.sym("p", len(md.parameters))
        self.u = {mode: ca.SX.sym("u", len(e.inputs)) for (meth, mode), e in d.equations.items() if meth == "lagrange"}
        sym = Symbols.of(md)
        self.base = {s: self.q[i] for i, s in enumerate(sym.q)}
        self.base.update({s: self.qd[i] for i, s in enumerate(sym.qd)})
        self.base.update({s: self.p[i] for i, s in enumerate(md.param_symbols)})

    def converter(self, d: Derivation, mode: str) -> SympyToCasADi:
        mapping = dict(self.base)
        mapping.update({s: self.u[mode][i] for i, s in enumerate(d.lagrange(mode).inputs)})
        return SympyToCasADi(mapping)


def build_functions(d: Derivation) -> list[Emitted]:
    """All functions of a model, in a fixed order."""
    md = d.model
    sig = d.signals if d.signals is not None else _Signals(d)
    q, qd, p = sig.q, sig.qd, sig.p
    lag = d.lagrange("torque")
    n, m = lag.n, lag.m
    names = ("M", "G", "Mdot_qd", "Q0", "D", "A", "Adot_qd", "T")
    if lag.sx is not None:  # the CasADi route: already SX in the signals
        M, G, Mdot_qd, Q0, D, A, Adot_qd, Tk = (lag.sx[k] for k in names)
    else:
        pc = lag.pieces
        M, G, Mdot_qd, Q0, D, A, Adot_qd, Tk = sig.converter(d, "torque").matrices(
            [pc[k] for k in names[:-1]] + [sp.Matrix([pc["T"]])])
    out: list[Emitted] = []

    def add(name, ins, outs, doc):
        # outputs dense: the runtime's buffers and the C callers read full column-major arrays
        f = ca.Function(name, [v for _, v in ins], [ca.densify(v) for _, v in outs], [k for k, _ in ins],
                        [k for k, _ in outs], {"cse": True})
        out.append(Emitted(f, doc))

    add("mass_matrix", [("q", q), ("p", p)], [("M", M)], "Mass matrix M(q) of the generalized coordinates.")
    if m:
        add("constraint_matrix", [("q", q), ("p", p)], [("A", A)], "Constraint matrix A(q): A qd = 0.")
        add("constraint_bias", [("q", q), ("qd", qd), ("p", p)], [("Adot_qd", Adot_qd)], "Adot qd.")
    add("input_matrix", [("q", q), ("p", p)], [("D", D)], "Input matrix D(q): generalized force Q = D u.")
    add("kinetic_gradient", [("q", q), ("qd", qd), ("p", p)], [("G", G)], "G = dT/dq.")
    add("mass_matrix_dot_qd", [("q", q), ("qd", qd), ("p", p)], [("Mdot_qd", Mdot_qd)], "Mdot qd.")
    add("kinetic_energy", [("q", q), ("qd", qd), ("p", p)], [("T", Tk)], "Kinetic energy T(q, qd).")
    if lag.sx is not None and md.gravity_field is not None:
        add("potential_energy", [("q", q), ("p", p)], [("V_gravity", lag.sx["V"])], "Potential energy of gravity V(q).")
    if md.holonomic_constraints:
        add("holonomic_residual", [("q", q), ("p", p)], [("f", lag.casadi["f"])],
            f"Residuals f(q) of the holonomic constraints {[h.name for h in md.holonomic_constraints]} (zero on the "
            "constraint manifold).")
    for mode, suffix in (("torque", ""), ("motor", "_motor")):
        if ("lagrange", mode) not in d.equations:
            continue
        e = d.lagrange(mode)
        K, r = (e.sx["matrix"], e.sx["rhs"]) if e.sx is not None else sig.converter(d, mode).matrices([e.matrix, e.rhs])
        z = solve_kkt(K, r, n, m)
        um = sig.u[mode]
        what = "input torques/forces" if mode == "torque" else "motor voltages"
        kane = d.equations.get(("kane", mode))
        if kane is not None and kane.sx is not None and "qdd" in kane.sx:
            # Kane's reduced form (p x p solve) is the cheaper graph; the cross-check proves it equal to the KKT's
            add(f"forward_dynamics{suffix}", [("q", q), ("qd", qd), ("u", um), ("p", p)], [("qdd", kane.sx["qdd"])],
                f"Constrained accelerations qdd from Kane's reduced equations, {what} u.")
        else:
            add(f"forward_dynamics{suffix}", [("q", q), ("qd", qd), ("u", um), ("p", p)], [("qdd", z[:n])],
                f"Constrained accelerations qdd from the KKT system, {what} u.")
        if m:
            add(f"multipliers{suffix}", [("q", q), ("qd", qd), ("u", um), ("p", p)], [("lam", z[n:n + m])],
                f"Reaction forces of the {'' if md.holonomic_constraints else 'no-slip '}constraints along their "
                f"directions [N], {what} u.")
    h = Mdot_qd - G - Q0
    if md.partition is not None:
        _partition_functions(md, sig, M, h, D, A, Adot_qd, add)
    if md.motors:
        _motor_functions(d, sig, add)
    _output_functions(d, sig, add)
    for mode, suffix in (("torque", ""), ("motor", "_motor")):
        if mode in d.linear:
            lin = d.linear[mode]
            Fm, Gm = _as_sx(sig, [lin.F, lin.G])
            add(f"linear_model{suffix}", [("p", p)], [("F", Fm), ("G", Gm)],
                f"Linearization about the nominal trajectory, states {[str(s) for s in lin.states]}.")
            (u0,) = SympyToCasADi(sig.base).matrices([sp.Matrix(lin.nominal_inputs)])
            add(f"nominal_input{suffix}", [("p", p)], [("u0", u0)],
                "Inputs that hold the nominal trajectory steady (the linearization point).")
            so = lin.second_order
            if so is not None and mode == "torque":
                add(so["name"], [("p", p)], [(k, so[k]) for k in ("M", "C1", "K0", "K2")],
                    f"M qdd + s C1 qd + (g K0 + s^2 K2) q = u of the linear model, q = "
                    f"{[str(s) for s in lin.states[:len(lin.states) // 2]]}.")
    if "torque" in d.linear and d.linear["torque"].outputs:
        lin = d.linear["torque"]
        groups = list(lin.outputs)
        mats = _as_sx(sig, [lin.outputs[k] for k in groups])
        add("output_matrix", [("p", p)], list(zip(groups, mats)), "Linearized output matrices per sensor set.")
    dom, _, _ = domains.build(md, p)
    out.append(Emitted(dom, "Parameter domains: inside = 1 when every margin holds (>= 0, > 0 where strict: "
                            "parameter bounds, body masses, physical inertias); the bodies' inertias side by side."))
    for alias, target in md.aliases.items():
        f = next(e.function for e in out if e.function.name() == target)
        ins = [(f.name_in(i), _sym_like(f, i)) for i in range(f.n_in())]
        res = f(*[v for _, v in ins])
        outs = list(res) if isinstance(res, (list, tuple)) else [res]
        add(alias, ins, list(zip([f.name_out(i) for i in range(f.n_out())], outs)), f"Alias of {target}.")
    return out


def _as_sx(sig, mats: list) -> list:
    """Matrices that are already SX pass; SymPy ones are converted jointly."""
    if all(isinstance(mt, ca.SX) for mt in mats):
        return mats
    return SympyToCasADi(sig.base).matrices(mats)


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
    conv = sig.converter(d, "torque")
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
def source_hashes(model_name: str) -> dict:
    """Hashes of the model file and of the derive/ core (every .py outside derive/models/).

    Other models' files are left out, so adding a model does not make the others stale.
    """
    src = DERIVE_DIR / "models" / f"{model_name}.py"
    model_src = src.read_bytes() if src.exists() else b""  # a model built in code (tests) has no file
    h = hashlib.sha256()
    for f in sorted(DERIVE_DIR.rglob("*.py")):
        rel = f.relative_to(DERIVE_DIR).as_posix()
        if not rel.startswith("models/"):
            h.update(rel.encode())
            h.update(f.read_bytes())
    return {"model_sha256": hashlib.sha256(model_src).hexdigest(), "derive_sha256": h.hexdigest()}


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


def manifest(d: Derivation, funcs: list[Emitted], c_sha: str) -> dict:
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
        "coordinates": [str(c.func) for c in md.q],
        "independent_speeds": [str(v.args[0].func) + "_d" for v in md.independent_speeds],
        "inputs": {mode: [str(s) for s in e.inputs] for (meth, mode), e in sorted(d.equations.items())
                   if meth == "lagrange"},
        "constraints": [c.name for c in md.constraints] + [h.name for h in md.holonomic_constraints],
        **({"partition": {"q1": [str(c.func) for c in md.partition.q1], "q2": [str(c.func) for c in md.partition.q2]}}
           if md.partition is not None else {}),
        **({"holonomic": [{"name": h.name, "dependent": str(h.dependent.func)} for h in md.holonomic_constraints]}
           if md.holonomic_constraints else {}),
        "parameters": [domains.parameter_entry(p) for p in md.parameters],
        "parameter_domain": domains.manifest_entry(*domains.build(md, ca.SX.sym("p", len(md.parameters)))[1:]),
        "functions": [{"name": e.function.name(), "doc": e.doc,
                       "inputs": [sig(e.function, i, False) for i in range(e.function.n_in())],
                       "outputs": [sig(e.function, i, True) for i in range(e.function.n_out())],
                       "file": f"{e.function.name()}.casadi"} for e in funcs],
        "linearization": {mode: _linearization_entry(md, mode, lin) for mode, lin in sorted(d.linear.items())},
        "methods": sorted({meth for meth, _ in d.equations}),
        "methods_skipped": d.skipped,
        "crosscheck": [{"mode": r.mode, "pair": r.pair, "quantity": r.quantity,
                        "residual_below": _residual_bound(r.residual)}
                       for r in d.residuals],
        "c_source": f"{md.name}.c",
        "c_sha256": c_sha,
        "sources": source_hashes(md.name),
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
    init = out_root / "__init__.py"  # generated/ is an import package holding data
    if not init.exists() or init.read_text() != PACKAGE_INIT:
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
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": True, "casadi_real": "double",
                                            "casadi_int": "long long int"})
        for e in funcs:
            cg.add(e.function)
        cg.generate(str(stage) + os.sep)
        c_sha = hashlib.sha256((stage / f"{name}.c").read_bytes()).hexdigest()
        man = manifest(d, funcs, c_sha)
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
    """A compiled library built from the same C source stays valid: carry it over."""
    name = target.name
    stamp = target / f"lib{name}.so.sha256"
    new_sha = hashlib.sha256((stage / f"{name}.c").read_bytes()).hexdigest()
    if stamp.exists() and (target / f"lib{name}.so").exists() and stamp.read_text().split()[0] == new_sha:
        for f in (f"lib{name}.so", f"lib{name}.so.sha256"):
            shutil.copy2(target / f, stage / f)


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
