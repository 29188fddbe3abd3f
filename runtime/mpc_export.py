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
    the heap allocations made inside ``mpc_step`` (``-Wl,--wrap=malloc``; GNU ld).

``ref`` is the reference window of one step, ``x_ref`` (N + 1 rows of nx) followed by
``u_ref`` (N rows of nu), row after row: the ``x_ref``/``u_ref`` arguments of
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

import importlib.metadata
import re
import shutil
from pathlib import Path

import casadi as ca
import numpy as np

from runtime.mpc import LTVMPC

__all__ = ["export_c", "CONTROLLER_FILES"]

CONTROLLER_FILES = ("mpc.h", "mpc.c", "mpc_data.h", "mpc_stage.c", "mpc_stage.h",
                    "mpc_replay.c", "Makefile")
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
    (out / "mpc.c").write_text(_CONTROLLER_C)
    (out / "mpc_replay.c").write_text(_REPLAY_C)
    (out / "Makefile").write_text(_MAKEFILE)
    return out


def _fresh_folder(out: Path) -> Path:
    """Create ``out``, or empty it when it holds an earlier export."""
    if out.exists():
        if not (out / "mpc.h").is_file() or not (out / "osqp").is_dir():
            raise FileExistsError(f"export_c: {out} exists and is not an MPC export; "
                                  "choose a new folder")
        shutil.rmtree(out)
    out.mkdir(parents=True)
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
    try:  # OSQP is Apache-2.0: its licence goes with its code
        lic = importlib.metadata.distribution("osqp").locate_file("")
        found = sorted(Path(str(lic)).glob("osqp-*.dist-info/licenses/LICENSE*"))
        if found:
            shutil.copyfile(found[0], folder / "LICENSE")
    except importlib.metadata.PackageNotFoundError:
        pass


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
        "N": L.N, "NX": L.nx, "NU": L.nu, "NG": L.ng, "NZ": L.n, "NY": L.m, "UCOL": L.ucol,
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
    return _HEADER_H.format(
        N=L.N, NX=L.nx, NU=L.nu, NG=L.ng, TS=_c_double(s.Ts), ts=f"{s.Ts:g}",
        disc=disc, lin=s.linearize_about, eps_abs=f"{s.eps_abs:g}", eps_rel=f"{s.eps_rel:g}",
        max_iter=int(s.max_iter), check=int(s.check_termination), eq=s.equilibration,
        nz=L.n, ny=L.m)


# --------------------------------------------------------------------------- C sources

_HEADER_H = """\
/* MPC controller exported by eomc (runtime.mpc_export): linear time-varying MPC on OSQP.
 *
 * Horizon N = {N}, nx = {NX}, nu = {NU}, ng = {NG} constraint rows per stage, Ts = {ts} s;
 * discretization {disc}, linearization about "{lin}"; OSQP eps_abs {eps_abs}, eps_rel
 * {eps_rel}, max_iter {max_iter}, termination checked every {check} iterations; equilibration
 * "{eq}". QP: {nz} variables, {ny} constraint rows.
 *
 * One call per control period; no heap allocation, all memory is static (one controller per
 * program, not reentrant).
 */
#ifndef MPC_H
#define MPC_H

#ifdef __cplusplus
extern "C" {{
#endif

#define MPC_N {N}
#define MPC_NX {NX}
#define MPC_NU {NU}
#define MPC_NG {NG}
#define MPC_TS {TS} /* sampling period, s */
/* ref of mpc_step: x_ref (N + 1 rows of NX) then u_ref (N rows of NU), row after row */
#define MPC_REF_SIZE ((MPC_N + 1) * MPC_NX + MPC_N * MPC_NU)

/* mpc_info.status: OSQP's status (1 solved, 2 solved inaccurate, 3 primal infeasible,
 * 4 primal infeasible inaccurate, 5 dual infeasible, 6 dual infeasible inaccurate,
 * 7 maximum iterations reached, ...) or one of these: */
#define MPC_STATUS_NONFINITE_MODEL (-1) /* stage models not finite; OSQP not called */
#define MPC_STATUS_BAD_INPUT (-2)       /* x or ref not finite; nothing done */
#define MPC_STATUS_UPDATE_FAILED (-3)   /* OSQP refused the data update */

typedef struct {{
    int status;             /* see above */
    int iterations;         /* OSQP ADMM iterations */
    int fallback;           /* 1: u is the fallback input (QP result not accepted) */
    int expm_norm_exceeded; /* 1: ZOH argument beyond the range chosen at setup */
    int plan_age;           /* steps since the plan in use was computed */
    long bad_input;         /* MPC_STATUS_BAD_INPUT: index of the entry (x, then ref) */
    double obj_val;         /* OSQP objective of the equilibrated QP */
    double prim_res;        /* OSQP primal residual (equilibrated QP) */
    double dual_res;        /* OSQP dual residual (equilibrated QP) */
}} mpc_info;

/* One MPC step at the measured state x[MPC_NX] with the reference window ref[MPC_REF_SIZE]:
 * writes the input to apply into u[MPC_NU] and the step's info (info may be NULL).
 * Returns 0 when u is the QP's first move, 1 when it is the fallback (the shifted last
 * accepted plan while it has moves left, else u_ref[0]; clipped to the input bounds),
 * -1 when x or ref has a non-finite entry (u and the controller are left unchanged). */
int mpc_step(const double *x, const double *ref, double *u, mpc_info *info);

/* Forget the plan and the warm start (the QP data stay). */
void mpc_reset(void);

/* Name of a status value, e.g. "OSQP_SOLVED". */
const char *mpc_status_name(int status);

/* Input bounds of the controller (-INFINITY/INFINITY where none). */
extern const double mpc_u_min[MPC_NU];
extern const double mpc_u_max[MPC_NU];

#ifdef __cplusplus
}}
#endif

#endif /* MPC_H */
"""

_CONTROLLER_C = r"""/* MPC controller exported by eomc (runtime.mpc_export): the steps of runtime.mpc.LTVMPC.step
 * in C. Every array is static; the constant data (scatter positions, shift maps, weights,
 * equilibration) come from the Python controller's setup (mpc_data.h). */
#include <math.h>
#include <string.h>

#include "mpc.h"
#include "mpc_stage.h"
#include "osqp.h"
#include "mpc_qp_workspace.h"
#include "mpc_data.h" /* last: its short macro names stay out of the other headers */

#define ONE(n) ((n) > 0 ? (n) : 1)
#define SOLVER (&mpc_qp_solver)

static double xref[(N + 1) * NX], uref[N * NU];
static double z[NZ], zws[NZ], zh[NZ], y[NY], yws[NY];
static double xbar[N * NX], ubar[N * NU];
static double vals[NV], vals_osqp[NV], cvec[N * NX], goff[ONE(N * NG)], norm[N];
static double q[NZ], l[NY], uu[NY], qh[NZ], lh[NY], uh[NY], vals_h[NV];
static double A_last[NX * NX], B_last[NX * NU];
static int have_plan, plan_age, dual_valid, initialized;

/* CasADi work arrays of the horizon function */
static const casadi_real *c_arg[ONE(SZ_ARG)];
static casadi_real *c_res[ONE(SZ_RES)];
static casadi_int c_iw[ONE(SZ_IW)];
static casadi_real c_w[ONE(SZ_W)];

#define X_(k) (z + (k) * NX)
#define U_(k) (z + UCOL + (k) * NU)

static void init_once(void) {
    memcpy(vals_osqp, VALS0, sizeof vals_osqp);
    memcpy(l, L0, sizeof l);
    memcpy(uu, U0, sizeof uu);
    initialized = 1;
}

static long first_nonfinite(const double *v, long n) {
    for (long i = 0; i < n; i++)
        if (!isfinite(v[i])) return i;
    return -1;
}

static double clip(double v, double lo, double hi) { return fmin(fmax(v, lo), hi); }

static void clip_input(const double *src, double *u) {
    for (int i = 0; i < NU; i++) u[i] = clip(src[i], UMIN[i], UMAX[i]);
}

/* Shift the last plan one stage (or restart from the reference); x_0 = measured state. */
static void prepare_plan(const double *x0) {
    if (have_plan && plan_age + 1 < N) {
        for (long i = 0; i < NZ; i++) zws[i] = z[ZMAP[i]];
        memcpy(z, zws, sizeof z);
        plan_age++;
    } else {
        have_plan = 0;
        dual_valid = 0;
        memcpy(z, xref, sizeof xref);
        memcpy(z + UCOL, uref, sizeof uref);
    }
    memcpy(z, x0, NX * sizeof *z);
}

/* The stage models at this step's points (one call of the generated horizon function);
 * returns 0 when they are not finite. */
static int linearize(const double *x0, int *expm_exceeded) {
    if (LIN_PREVIOUS && have_plan) {
        memcpy(xbar, z, sizeof xbar);
        memcpy(ubar, z + UCOL, sizeof ubar);
    } else {
        memcpy(xbar, xref, sizeof xbar);
        if (LIN_PREVIOUS) memcpy(xbar, x0, NX * sizeof *xbar);
        memcpy(ubar, uref, sizeof ubar);
    }
    c_arg[0] = xbar;
    c_arg[1] = ubar;
    c_res[0] = vals;
    c_res[1] = cvec;
    c_res[2] = norm;
    if (NG) c_res[3] = goff;
    if (mpc_horizon(c_arg, c_res, c_iw, c_w, 0)) return 0;
    *expm_exceeded = 0;
    for (int k = 0; k < N; k++)
        if (norm[k] > EXPM_GUARD) *expm_exceeded = 1;
    if (first_nonfinite(vals, NV) >= 0 || first_nonfinite(cvec, N * NX) >= 0 ||
        first_nonfinite(goff, N * NG) >= 0)
        return 0;
    if (have_plan) { /* the shift repeated x_N: roll the last stage model instead */
        const double *last = vals + (N - 1) * STAGE_LEN;
        for (long e = 0; e < NA_PAT; e++) A_last[A_ROW[e] * NX + A_COL[e]] = last[e];
        for (long e = 0; e < NB_PAT; e++) B_last[B_ROW[e] * NU + B_COL[e]] = last[B_OFF + e];
        double xn[NX];
        for (int i = 0; i < NX; i++) {
            double a = 0.0, b = 0.0;
            for (int j = 0; j < NX; j++) a += A_last[i * NX + j] * X_(N - 1)[j];
            for (int j = 0; j < NU; j++) b += B_last[i * NU + j] * U_(N - 1)[j];
            xn[i] = a + b + cvec[(N - 1) * NX + i];
        }
        memcpy(X_(N), xn, sizeof xn);
    }
    return 1;
}

/* q, l, u of this step from the measured state, references and stage outputs. */
static void fill_step_data(const double *x0) {
    memcpy(l, x0, NX * sizeof *l);
    memcpy(uu, x0, NX * sizeof *uu);
    for (long i = 0; i < N * NX; i++) l[ROW_DYN + i] = uu[ROW_DYN + i] = -cvec[i];
    for (long i = 0; i < N * NG; i++) {
        l[ROW_G + i] = GMIN[i] - goff[i];
        uu[ROW_G + i] = GMAX[i] - goff[i];
    }
    for (int k = 0; k <= N; k++) {
        const double *W = k < N ? QM2 : PM2;
        for (int j = 0; j < NX; j++) {
            double s = 0.0;
            for (int i = 0; i < NX; i++) s += xref[k * NX + i] * W[i * NX + j];
            q[k * NX + j] = s;
        }
    }
    for (int k = 0; k < N; k++)
        for (int j = 0; j < NU; j++) {
            double s = 0.0;
            for (int i = 0; i < NU; i++) s += uref[k * NU + i] * RM2[i * NU + j];
            q[UCOL + k * NU + j] = s;
        }
}

/* Equilibrate, scatter the stage values into OSQP's constraint matrix in place (at the
 * controller's positions of the stage values in its CSC data; the matrix only when they
 * changed: LTI stages keep the factorization), update q, l, u. */
static int update_qp(void) {
    for (long i = 0; i < NZ; i++) qh[i] = q[i] * SCD[i];
    for (long i = 0; i < NY; i++) {
        lh[i] = fmax(l[i] * SE[i], -OSQP_INFTY);
        uh[i] = fmin(uu[i] * SE[i], OSQP_INFTY);
    }
    int same = 1;
    for (long i = 0; i < NV && same; i++) same = vals[i] == vals_osqp[i];
    if (osqp_update_data_vec(SOLVER, qh, lh, uh)) return 0;
    if (same) return 1;
    memcpy(vals_osqp, vals, sizeof vals);
    for (long i = 0; i < NV; i++) vals_h[i] = vals[i] * WAV[i];
    return osqp_update_data_mat(SOLVER, OSQP_NULL, OSQP_NULL, 0, vals_h, APOS, NV) == 0;
}

static int fallback(int status, mpc_info *info, double *u) {
    info->status = status;
    info->fallback = 1;
    dual_valid = 0;
    clip_input(have_plan ? U_(0) : uref, u);
    return 1;
}

/* Warm start, solve, accept or fall back. */
static int solve(mpc_info *info, double *u) {
    if (WARM_START) {
        for (long i = 0; i < NY; i++) yws[i] = dual_valid ? y[YMAP[i]] * YSIGN[i] * SCE[i] : 0.0;
        for (long i = 0; i < NZ; i++) zh[i] = z[i] * SINVD[i];
        osqp_warm_start(SOLVER, zh, yws);
    }
    osqp_solve(SOLVER);
    const OSQPInfo *oi = SOLVER->info;
    int status = (int)oi->status_val;
    info->iterations = (int)oi->iter;
    info->obj_val = oi->obj_val;
    info->prim_res = oi->prim_res;
    info->dual_res = oi->dual_res;
    int ok = status == OSQP_SOLVED || (status == OSQP_SOLVED_INACCURATE && ACCEPT_INACCURATE);
    const double *xs = SOLVER->solution->x, *ys = SOLVER->solution->y;
    if (!ok || first_nonfinite(xs, NZ) >= 0) return fallback(status, info, u);
    info->status = status;
    for (long i = 0; i < NZ; i++) z[i] = xs[i] * SD[i];
    for (long i = 0; i < NY; i++) y[i] = ys[i] * SEC[i];
    have_plan = 1;
    plan_age = 0;
    dual_valid = 1;
    clip_input(U_(0), u);
    return 0;
}

int mpc_step(const double *x, const double *ref, double *u, mpc_info *info) {
    mpc_info scratch;
    if (!info) info = &scratch;
    memset(info, 0, sizeof *info);
    info->bad_input = -1;
    long bad = first_nonfinite(x, NX);
    if (bad < 0 && (bad = first_nonfinite(ref, MPC_REF_SIZE)) >= 0) bad += NX;
    if (bad >= 0) {
        info->status = MPC_STATUS_BAD_INPUT;
        info->bad_input = bad;
        return -1;
    }
    if (!initialized) init_once();
    memcpy(xref, ref, sizeof xref);
    memcpy(uref, ref + (N + 1) * NX, sizeof uref);
    prepare_plan(x);
    int ret;
    if (!linearize(x, &info->expm_norm_exceeded)) {
        ret = fallback(MPC_STATUS_NONFINITE_MODEL, info, u);
    } else {
        fill_step_data(x);
        ret = update_qp() ? solve(info, u) : fallback(MPC_STATUS_UPDATE_FAILED, info, u);
    }
    info->plan_age = plan_age;
    return ret;
}

void mpc_reset(void) {
    have_plan = 0;
    dual_valid = 0;
    plan_age = 0;
}

const char *mpc_status_name(int status) {
    static const char *const osqp_names[] = {
        "OSQP_SOLVED", "OSQP_SOLVED_INACCURATE", "OSQP_PRIMAL_INFEASIBLE",
        "OSQP_PRIMAL_INFEASIBLE_INACCURATE", "OSQP_DUAL_INFEASIBLE",
        "OSQP_DUAL_INFEASIBLE_INACCURATE", "OSQP_MAX_ITER_REACHED", "OSQP_TIME_LIMIT_REACHED",
        "OSQP_NON_CVX", "OSQP_SIGINT", "OSQP_UNSOLVED"};
    switch (status) {
    case MPC_STATUS_NONFINITE_MODEL: return "NONFINITE_MODEL";
    case MPC_STATUS_BAD_INPUT: return "BAD_INPUT";
    case MPC_STATUS_UPDATE_FAILED: return "UPDATE_FAILED";
    default:
        if (status >= 1 && status <= (int)(sizeof osqp_names / sizeof *osqp_names))
            return osqp_names[status - 1];
        return "UNKNOWN";
    }
}
"""

_REPLAY_C = r"""/* Replay states and references through the exported controller.
 *
 * usage: mpc_replay < steps.txt
 *
 * Each step is MPC_NX + MPC_REF_SIZE numbers (x, then ref as in mpc_step), whitespace
 * separated. Prints one line per step:
 *
 *   u[MPC_NU] return status iterations fallback expm_norm_exceeded plan_age bad_input ns
 *
 * (%.17g; ns: wall time of mpc_step, CLOCK_MONOTONIC), then "steps K" and
 * "allocations A": malloc/calloc/realloc calls made inside mpc_step (the program is linked
 * with -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc). Exit status 2 on a truncated step.
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "mpc.h"

static int in_step;
static long allocations;

void *__real_malloc(size_t n);
void *__real_calloc(size_t n, size_t size);
void *__real_realloc(void *p, size_t n);
void *__wrap_malloc(size_t n) { allocations += in_step; return __real_malloc(n); }
void *__wrap_calloc(size_t n, size_t size) { allocations += in_step; return __real_calloc(n, size); }
void *__wrap_realloc(void *p, size_t n) { allocations += in_step; return __real_realloc(p, n); }

static double values[MPC_NX + MPC_REF_SIZE];

int main(void) {
    long steps = 0;
    for (;;) {
        int got = 0;
        while (got < MPC_NX + MPC_REF_SIZE && scanf("%lf", &values[got]) == 1) got++;
        if (got == 0) break;
        if (got < MPC_NX + MPC_REF_SIZE) {
            fprintf(stderr, "step %ld: expected %d numbers, got %d\n", steps,
                    MPC_NX + MPC_REF_SIZE, got);
            return 2;
        }
        double u[MPC_NU] = {0};
        mpc_info info;
        struct timespec t0, t1;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        in_step = 1;
        int ret = mpc_step(values, values + MPC_NX, u, &info);
        in_step = 0;
        clock_gettime(CLOCK_MONOTONIC, &t1);
        long ns = (long)(t1.tv_sec - t0.tv_sec) * 1000000000L + (t1.tv_nsec - t0.tv_nsec);
        for (int i = 0; i < MPC_NU; i++) printf("%.17g ", u[i]);
        printf("%d %d %d %d %d %d %ld %ld\n", ret, info.status, info.iterations, info.fallback,
               info.expm_norm_exceeded, info.plan_age, info.bad_input, ns);
        steps++;
    }
    printf("steps %ld\nallocations %ld\n", steps, allocations);
    return 0;
}
"""

_MAKEFILE = """\
# Exported MPC controller (eomc runtime.mpc_export); needs only a C99 compiler, libc, libm.
#   make              -> libmpc.a (link it with -lm; include mpc.h)
#   make mpc_replay   -> replay tool (reads steps from stdin; counts allocations; GNU ld)
CC     ?= gcc
CFLAGS ?= -O3 -std=c99 -Wall
OSQP_INC := -Iosqp/inc/public -Iosqp/inc/private -Iosqp
SRCS := mpc.c mpc_stage.c $(wildcard osqp/src/*.c) osqp/mpc_qp_workspace.c
OBJS := $(SRCS:.c=.o)
HDRS := mpc.h mpc_data.h mpc_stage.h $(wildcard osqp/*.h osqp/inc/*/*.h)

.PHONY: all clean
all: libmpc.a

# OSQP's own sources: two known -Wall findings of theirs (an &&/|| without parentheses,
# helpers the embedded build does not use) are silenced so that -Werror judges our code.
OSQP_QUIET := -Wno-parentheses -Wno-unused-function

%.o: %.c $(HDRS)
\t$(CC) $(CFLAGS) -I. $(OSQP_INC) -c $< -o $@

osqp/%.o: osqp/%.c $(HDRS)
\t$(CC) $(CFLAGS) $(OSQP_QUIET) -I. $(OSQP_INC) -c $< -o $@

libmpc.a: $(OBJS)
\tar rcs $@ $^

mpc_replay: mpc_replay.c mpc.h libmpc.a
\t$(CC) $(CFLAGS) -I. -o $@ mpc_replay.c libmpc.a -lm \\
\t  -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc

clean:
\trm -f $(OBJS) libmpc.a mpc_replay
"""
