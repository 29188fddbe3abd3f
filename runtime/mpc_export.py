"""Export an :class:`runtime.mpc.LTVMPC` as a self-contained C controller.

    from runtime.mpc_export import export_c
    export_c(mpc, "build/controller")   # mpc set up (setup() or one step())

The folder holds everything the controller needs and nothing that needs Python, CasADi or
OSQP installed (only libc and libm):

``mpc.h``
    The interface: one call per control period ``mpc_step(x, ref, u, info)``, sizes as
    macros, the ``mpc_info`` of a step, status values, ``mpc_reset``.
``mpc.c``, ``mpc_data.h``
    The per-step logic of :meth:`LTVMPC.step` in C (plan shift, linearization points,
    stage-model roll, ``q``/``l``/``u`` and the scatter of the stage values into the CSC data
    of the constraint matrix, the fixed equilibration, shifted warm start, acceptance and
    fallback), with the controller's own constant data: the scatter positions, shift maps,
    weights and scale factors are those the Python controller computed at setup, written
    exactly (hexadecimal floating point).
``mpc_stage.c``, ``mpc_stage.h``
    CasADi's C code of the controller's stage function (linearization and discretization)
    mapped over the horizon, the function the Python controller evaluates each step.
``osqp/``
    OSQP's generated embedded solver (``OSQP.codegen(..., parameters="matrices")``) of the
    controller's own OSQP problem as set up: statically allocated, matrices and vectors
    updatable, its settings (tolerances, iterations, rho adaptation) as in Python; OSQP's
    licence (Apache-2.0) beside it.
``mpc_replay.c``, ``Makefile``
    ``make`` builds ``libmpc.a``; ``make mpc_replay`` a tool that reads states and
    references from standard input, prints each step's input, status and time, and counts
    the heap allocations made inside ``mpc_step`` (``-Wl,--wrap=malloc`` and the other allocators; GNU ld).
    ``make CPPFLAGS=-DMPC_PROFILE`` builds both with per-step phase times in ``mpc_info``
    (linearization, OSQP data update with its refactorization, OSQP solve; POSIX
    ``clock_gettime``), which show where a step's time goes on the target machine.
``manifest.json``
    Tool versions, sizes, settings and the SHA-256 of every file of the export.

The fixed C sources (``mpc.c``, ``mpc_replay.c``, the Makefile, the header template) are data
files in ``runtime/mpc_export_c/``; the export writes the same bytes for the same controller.

``ref`` is the reference window of one step, ``x_ref`` (horizon + 1 rows of nx) followed by
``u_ref`` (horizon rows of nu), row after row: the ``x_ref``/``u_ref`` arguments of
:meth:`LTVMPC.step` as full windows. The C controller starts without a plan, as the Python
controller after :meth:`LTVMPC.setup` (or :meth:`LTVMPC.reset`); from the same start, state
and references it takes the same steps (same OSQP iterations, results equal to rounding).

Status values (``mpc_info.status``): OSQP's (``1`` solved, ``2`` solved inaccurate, ``3``
primal infeasible, ``7`` maximum iterations, ... as :func:`runtime.mpc.status_name`),
``-1`` the stage models are not finite (OSQP not called; as
:data:`runtime.mpc.STATUS_NONFINITE_MODEL`), ``-2`` a non-finite ``x`` or ``ref`` entry
(nothing done, ``mpc_info.bad_input`` is its index; Python raises ``ValueError`` there),
``-3`` OSQP refused a data update. The fallback is the Python controller's: the shifted last
accepted plan while it has moves, else ``u_ref[0]``, clipped to the input bounds.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import re
import shutil
import string
from pathlib import Path

import casadi as ca
import numpy as np

from runtime.mpc import LTVMPC

__all__ = ["export_c", "CONTROLLER_FILES"]

CONTROLLER_FILES = ("mpc.h", "mpc.c", "mpc_data.h", "mpc_stage.c", "mpc_stage.h",
                    "mpc_replay.c", "Makefile", "manifest.json")
TEMPLATES = Path(__file__).resolve().parent / "mpc_export_c"  # the fixed C sources
_QP_PREFIX = "mpc_qp_"
_STAGE_NAME = "mpc_horizon"


def export_c(mpc: LTVMPC, folder: str | Path) -> Path:
    """Write the C controller of ``mpc`` into ``folder`` (module docstring).

    Parameters
    ----------
    mpc : LTVMPC
        A controller whose QP is set up (:meth:`LTVMPC.setup` or a first
        :meth:`LTVMPC.step`); its current OSQP problem, stage function, scatter positions,
        equilibration and settings are exported. Export right after ``setup`` to start
        the C controller where the Python one starts.
    folder : str or Path
        Output folder; created, and replaced when it holds an earlier export (a folder
        with other content is refused).

    Returns
    -------
    Path
        The folder.

    Raises
    ------
    ValueError
        When ``mpc`` is not set up, or its model calls compiled ``casadi.external``
        functions (their C is not available to embed).
    FileExistsError
        When ``folder`` exists and is not an earlier export.
    """
    if mpc._prob is None:
        raise ValueError("export_c: the controller is not set up; call mpc.setup(x0, x_ref, "
                         "u_ref) (or one mpc.step) first")
    external = [g.name() for g in mpc._stage.find_functions() if g.class_name() == "External"]
    if external:
        raise ValueError(f"export_c: the model calls compiled external functions {external}; "
                         "build the MPC from the generated model's CasADi expressions")
    out = _fresh_folder(Path(folder))
    stage = mpc._stage.map(_STAGE_NAME, "serial", mpc.layout.N, [], [])
    cg = ca.CodeGenerator("mpc_stage.c", {"with_header": True, "casadi_real": "double"})
    cg.add(stage)
    cg.generate(str(out) + "/")
    _export_qp(mpc, out / "osqp")
    (out / "mpc_data.h").write_text(_data_header(mpc, stage))
    (out / "mpc.h").write_text(_public_header(mpc))
    for name in ("mpc.c", "mpc_replay.c", "Makefile"):
        shutil.copyfile(TEMPLATES / name, out / name)
    _write_manifest(mpc, out)
    return out


def _fresh_folder(out: Path) -> Path:
    """Create ``out``, or empty it when it holds an earlier export."""
    if out.exists() and not (out.is_dir() and not any(out.iterdir())):
        if not (out / "mpc.h").is_file() or not (out / "osqp").is_dir():
            raise FileExistsError(f"export_c: {out} exists and is not an MPC export; "
                                  "choose a new folder")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def _export_qp(mpc: LTVMPC, folder: Path) -> None:
    """OSQP's embedded code of the controller's own problem (matrices updatable)."""
    mpc._prob.codegen(str(folder), parameters="matrices", extension_name=None,
                      force_rewrite=True, prefix=_QP_PREFIX)
    for extra in ("emosqp.c", "Makefile"):  # OSQP's demo program; our Makefile builds the lib
        (folder / extra).unlink(missing_ok=True)
    for path in folder.glob("*.[ch]"):  # no build date: the same controller, the same bytes
        text = path.read_text()
        path.write_text(re.sub(r"autogenerated by OSQP on [^\n]*", "autogenerated by OSQP", text))
    dist = importlib.metadata.distribution("osqp")  # Apache-2.0: its licence goes with its code
    licences = sorted(str(f) for f in dist.files or () if f.name.startswith("LICENSE"))
    if licences:
        shutil.copyfile(str(dist.locate_file(licences[0])), folder / "LICENSE")


# --------------------------------------------------------------------------- data


def _c_double(v: float) -> str:
    """Exact C literal of a double (hexadecimal), INFINITY for infinities."""
    v = float(v)
    if np.isinf(v):
        return "INFINITY" if v > 0 else "-INFINITY"
    if not np.isfinite(v):
        raise ValueError("export_c: NaN in the controller data")
    return v.hex()


def _array(ctype: str, name: str, values) -> str:
    """``static const`` C array (one dummy element when empty: C has no empty arrays)."""
    vals = np.asarray(values).ravel()
    fmt = _c_double if ctype == "double" else (lambda v: str(int(v)))
    items = [fmt(v) for v in vals] or ["0"]
    lines = [", ".join(items[i:i + 6]) for i in range(0, len(items), 6)]
    body = ",\n    ".join(lines)
    return f"static const {ctype} {name}[{max(vals.size, 1)}] = {{\n    {body}\n}};\n"


def _data_header(mpc: LTVMPC, stage: ca.Function) -> str:
    """``mpc_data.h``: sizes, flags and the controller's constant arrays."""
    s, L = mpc.settings, mpc.layout
    off = L.block_offsets
    sizes = {
        "HORIZON": L.N, "NX": L.nx, "NU": L.nu, "NG": L.ng, "NZ": L.n, "NY": L.m, "UCOL": L.ucol,
        "ROW_DYN": L.row_dyn, "ROW_G": L.row_g, "STAGE_LEN": L.stage_len,
        "NV": L.N * L.stage_len,
        "NA_PAT": off[1] - off[0], "NB_PAT": off[2] - off[1], "B_OFF": off[1],
        "LIN_PREVIOUS": int(s.linearize_about == "previous"),
        "WARM_START": int(bool(s.warm_start)), "ACCEPT_INACCURATE": int(bool(s.accept_inaccurate)),
        "SZ_ARG": stage.sz_arg(), "SZ_RES": stage.sz_res(), "SZ_IW": stage.sz_iw(),
        "SZ_W": stage.sz_w(),
    }
    parts = ["/* Constant data of the exported MPC controller (eomc runtime.mpc_export). */",
             "#ifndef MPC_DATA_H", "#define MPC_DATA_H", "#include <math.h>", ""]
    parts += [f"#define {k} {int(v)}" for k, v in sizes.items()]
    parts += [f"#define EXPM_GUARD {_c_double(mpc._expm_guard)}", ""]
    doubles = {
        "WAV": mpc._wA[mpc._Apos], "VALS0": mpc._vals_osqp,
        "SD": mpc._D, "SINVD": mpc._invD, "SCD": mpc._cD,
        "SE": mpc._E, "SEC": mpc._Ec, "SCE": mpc._cE, "YSIGN": mpc._ysign,
        "QM2": mpc._Qm2, "PM2": mpc._Pm2, "RM2": mpc._Rm2,
        "GMIN": mpc._gmin_tiled, "GMAX": mpc._gmax_tiled, "L0": mpc._l, "U0": mpc._u,
    }
    ints = {"ZMAP": mpc._zmap, "YMAP": mpc._ymap, "A_ROW": L.pat[0][0], "A_COL": L.pat[0][1],
            "B_ROW": L.pat[1][0], "B_COL": L.pat[1][1]}
    parts += [_array("double", k, v) for k, v in doubles.items()]
    parts += [_array("long", k, v) for k, v in ints.items()]
    parts += [_array("OSQPInt", "APOS", mpc._Apos)]  # slots of the stage values in A's data
    bounds = [f"const double mpc_u_{k}[MPC_NU] = {{{', '.join(_c_double(v) for v in b)}}};"
              for k, b in (("min", s.u_min), ("max", s.u_max))]
    parts += bounds + ["#define UMIN mpc_u_min", "#define UMAX mpc_u_max", "#endif", ""]
    return "\n".join(parts)


def _public_header(mpc: LTVMPC) -> str:
    """``mpc.h`` with this controller's sizes and settings in its comment."""
    s, L = mpc.settings, mpc.layout
    disc = s.discretization + (f" (order {mpc.expm_order}, {mpc.expm_squarings} squarings)"
                               if s.discretization == "zoh" else "")
    template = string.Template((TEMPLATES / "mpc.h.in").read_text())
    return template.substitute(
        horizon=L.N, NX=L.nx, NU=L.nu, NG=L.ng, TS=_c_double(s.Ts), ts=f"{s.Ts:g}",
        disc=disc, lin=s.linearize_about, eps_abs=f"{s.eps_abs:g}", eps_rel=f"{s.eps_rel:g}",
        max_iter=int(s.max_iter), check=int(s.check_termination), eq=s.equilibration,
        nz=L.n, ny=L.m)


def _write_manifest(mpc: LTVMPC, out: Path) -> None:
    """``manifest.json``: what produced the export, and a hash of every file in it."""
    s, L = mpc.settings, mpc.layout
    files = sorted(f for f in out.rglob("*") if f.is_file())
    info = {
        "producer": "eomc runtime.mpc_export",
        "versions": {k: importlib.metadata.version(k) for k in ("casadi", "osqp", "numpy")},
        "sizes": {"horizon": L.N, "nx": L.nx, "nu": L.nu, "ng": L.ng, "qp_variables": L.n,
                  "qp_rows": L.m},
        "settings": {"Ts": s.Ts, "discretization": s.discretization,
                     "linearize_about": s.linearize_about, "eps_abs": s.eps_abs,
                     "eps_rel": s.eps_rel, "max_iter": int(s.max_iter),
                     "check_termination": int(s.check_termination),
                     "equilibration": s.equilibration, "warm_start": bool(s.warm_start),
                     "accept_inaccurate": bool(s.accept_inaccurate)},
        "sha256": {str(f.relative_to(out)): hashlib.sha256(f.read_bytes()).hexdigest()
                   for f in files},
    }
    (out / "manifest.json").write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
