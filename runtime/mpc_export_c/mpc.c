/* MPC controller exported by eomc (runtime.mpc_export): the steps of runtime.mpc.LTVMPC.step
 * in C. Every array is static; the constant data (scatter positions, shift maps, weights,
 * equilibration) come from the Python controller's setup (mpc_data.h).
 *
 * Compiled with -DMPC_PROFILE, each step also times its phases (mpc_info.t_*_us) with the
 * POSIX clock_gettime; without it the controller needs nothing beyond libc and libm and the
 * phase times are 0. */
#ifdef MPC_PROFILE
#ifndef _POSIX_C_SOURCE
#define _POSIX_C_SOURCE 199309L /* clock_gettime */
#endif
#include <time.h>
#endif
#include <math.h>
#include <string.h>

#include "mpc.h"
#include "mpc_stage.h"
#include "osqp.h"
#include "mpc_qp_workspace.h"
#include "mpc_data.h" /* last: its short macro names stay out of the other headers */

#ifdef MPC_TEST_ALLOCATE
/* Tests only (never in a real build): every step calls each heap allocator once, so a test can
 * prove that the replay tool's allocation counter sees malloc, calloc, realloc, aligned_alloc
 * and posix_memalign. Declared here: -std=c99 headers leave the last two out. */
#include <stdlib.h>
void *aligned_alloc(size_t alignment, size_t size);
int posix_memalign(void **block, size_t alignment, size_t size);
static void *volatile test_block; /* volatile: the compiler may not drop an unused allocation */
static void test_allocate(void) {
    void *p = NULL;
    test_block = malloc(16);
    free(test_block = realloc(test_block, 32)); /* realloc(NULL, n) would be folded into malloc */
    free(test_block = calloc(2, 8));
    free(test_block = aligned_alloc(16, 16));
    if (posix_memalign(&p, 16, 16) == 0) free(test_block = p);
}
#endif

#define ONE(n) ((n) > 0 ? (n) : 1)
#define SOLVER (&mpc_qp_solver)

static double xref[(HORIZON + 1) * NX], uref[HORIZON * NU];
static double z[NZ], zws[NZ], zh[NZ], y[NY], yws[NY];
static double xbar[HORIZON * NX], ubar[HORIZON * NU];
static double vals[NV], vals_osqp[NV], cvec[HORIZON * NX], goff[ONE(HORIZON * NG)], norm[HORIZON];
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

#ifdef MPC_PROFILE
static double now_us(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e6 + (double)t.tv_nsec * 1e-3;
}
#else
static double now_us(void) { return 0.0; }
#endif

static double clip(double v, double lo, double hi) { return fmin(fmax(v, lo), hi); }

static void clip_input(const double *src, double *u) {
    for (int i = 0; i < NU; i++) u[i] = clip(src[i], UMIN[i], UMAX[i]);
}

/* Shift the last plan one stage (or restart from the reference); x_0 = measured state. */
static void prepare_plan(const double *x0) {
    if (have_plan && plan_age + 1 < HORIZON) {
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
    for (int k = 0; k < HORIZON; k++)
        if (norm[k] > EXPM_GUARD) *expm_exceeded = 1;
    if (first_nonfinite(vals, NV) >= 0 || first_nonfinite(cvec, HORIZON * NX) >= 0 ||
        first_nonfinite(goff, HORIZON * NG) >= 0)
        return 0;
    if (have_plan) { /* the shift repeated x_N: roll the last stage model instead */
        const double *last = vals + (HORIZON - 1) * STAGE_LEN;
        for (long e = 0; e < NA_PAT; e++) A_last[A_ROW[e] * NX + A_COL[e]] = last[e];
        for (long e = 0; e < NB_PAT; e++) B_last[B_ROW[e] * NU + B_COL[e]] = last[B_OFF + e];
        double xn[NX];
        for (int i = 0; i < NX; i++) {
            double a = 0.0, b = 0.0;
            for (int j = 0; j < NX; j++) a += A_last[i * NX + j] * X_(HORIZON - 1)[j];
            for (int j = 0; j < NU; j++) b += B_last[i * NU + j] * U_(HORIZON - 1)[j];
            xn[i] = a + b + cvec[(HORIZON - 1) * NX + i];
        }
        memcpy(X_(HORIZON), xn, sizeof xn);
    }
    return 1;
}

/* q, l, u of this step from the measured state, references and stage outputs. */
static void fill_step_data(const double *x0) {
    memcpy(l, x0, NX * sizeof *l);
    memcpy(uu, x0, NX * sizeof *uu);
    for (long i = 0; i < HORIZON * NX; i++) l[ROW_DYN + i] = uu[ROW_DYN + i] = -cvec[i];
    for (long i = 0; i < HORIZON * NG; i++) {
        l[ROW_G + i] = GMIN[i] - goff[i];
        uu[ROW_G + i] = GMAX[i] - goff[i];
    }
    for (int k = 0; k <= HORIZON; k++) {
        const double *W = k < HORIZON ? QM2 : PM2;
        for (int j = 0; j < NX; j++) {
            double s = 0.0;
            for (int i = 0; i < NX; i++) s += xref[k * NX + i] * W[i * NX + j];
            q[k * NX + j] = s;
        }
    }
    for (int k = 0; k < HORIZON; k++)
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
#ifdef MPC_TEST_ALLOCATE
    test_allocate();
#endif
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
    memcpy(uref, ref + (HORIZON + 1) * NX, sizeof uref);
    double t0 = now_us();
    prepare_plan(x);
    int ret;
    if (!linearize(x, &info->expm_norm_exceeded)) {
        ret = fallback(MPC_STATUS_NONFINITE_MODEL, info, u);
        info->t_linearize_us = now_us() - t0;
    } else {
        fill_step_data(x);
        double t1 = now_us();
        int updated = update_qp();
        double t2 = now_us();
        ret = updated ? solve(info, u) : fallback(MPC_STATUS_UPDATE_FAILED, info, u);
        info->t_linearize_us = t1 - t0;
        info->t_update_us = t2 - t1;
        info->t_solve_us = now_us() - t2;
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
