/* Leonard's 3.5 m lane change, closed loop in plain C: the exported MPC controller (mpc.h)
 * against the generated nonlinear model (forward_dynamics_motor of generated/leonard, RK4).
 *
 * usage: lane_change
 *
 * State z = [v, phid, x, y, phi] (forward speed of the axle midpoint A, heading rate, pose of
 * C; phi clockwise from north), inputs the motor voltages [u_R, u_L]. The speeds of C follow
 * from the no-side-slip constraint: xd = v sin phi - L_A phid cos phi, yd = v cos phi +
 * L_A phid sin phi; vd = xdd sin phi + ydd cos phi - L_A phid^2 (runtime.studies.mpc).
 * One line per step,
 *
 *   step k t z[5] u[2] status iterations fallback cross_track_m step_us
 *
 * then the final state "step K t z[5]", then one JSON line
 *   {"median_us": ..., "p99_us": ..., "max_cross_track_m": ..., "steps": ...}
 * (wall time of mpc_step, CLOCK_MONOTONIC; percentiles interpolated as numpy's default).
 * Exit status 1 when a generated function fails.
 */
#ifndef _POSIX_C_SOURCE
#define _POSIX_C_SOURCE 199309L /* clock_gettime */
#endif
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "lane_change.h"
#include "leonard.h"
#include "mpc.h"

#define NZ 5

/* zdot = f(z, u) through the generated forward dynamics; 0 on success. */
static int dynamics(const double *z, const double *u, double *zdot) {
    static casadi_real w[forward_dynamics_motor_SZ_W + 1];
    static casadi_int iw[forward_dynamics_motor_SZ_IW + 1];
    double v = z[0], phid = z[1], phi = z[4], s = sin(phi), c = cos(phi);
    double qd[3] = {v * s - LC_L_A * phid * c, v * c + LC_L_A * phid * s, phid}, qdd[3];
    const casadi_real *arg[forward_dynamics_motor_SZ_ARG] = {z + 2, qd, u, LC_P};
    casadi_real *res[forward_dynamics_motor_SZ_RES] = {qdd};
    if (forward_dynamics_motor(arg, res, iw, w, 0)) return 1;
    zdot[0] = qdd[0] * s + qdd[1] * c - LC_L_A * phid * phid;
    zdot[1] = qdd[2];
    memcpy(zdot + 2, qd, sizeof qd);
    return 0;
}

/* One period: LC_SUBSTEPS classical RK4 steps, input held; 0 on success. */
static int plant_step(double *z, const double *u) {
    const double h = MPC_TS / LC_SUBSTEPS;
    for (int s = 0; s < LC_SUBSTEPS; s++) {
        double k1[NZ], k2[NZ], k3[NZ], k4[NZ], t[NZ];
        int err = dynamics(z, u, k1);
        for (int i = 0; i < NZ; i++) t[i] = z[i] + 0.5 * h * k1[i];
        err |= dynamics(t, u, k2);
        for (int i = 0; i < NZ; i++) t[i] = z[i] + 0.5 * h * k2[i];
        err |= dynamics(t, u, k3);
        for (int i = 0; i < NZ; i++) t[i] = z[i] + h * k3[i];
        err |= dynamics(t, u, k4);
        if (err) return 1;
        for (int i = 0; i < NZ; i++) z[i] += (h / 6.0) * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]);
    }
    return 0;
}

/* Signed lateral error of C against the reference pose of step k (along s1). */
static double cross_track(const double *z, int k) {
    const double *r = LC_XREF + (size_t)k * NZ;
    return (z[2] - r[2]) * cos(r[4]) - (z[3] - r[3]) * sin(r[4]);
}

/* Reference window of step k: x_ref rows k..k+horizon, then u_ref rows k..k+horizon-1. */
static void window(int k, double *ref) {
    memcpy(ref, LC_XREF + (size_t)k * MPC_NX, (MPC_HORIZON + 1) * MPC_NX * sizeof *ref);
    memcpy(ref + (MPC_HORIZON + 1) * MPC_NX, LC_UREF + (size_t)k * MPC_NU, MPC_HORIZON * MPC_NU * sizeof *ref);
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* Percentile of sorted data, linear interpolation between order statistics. */
static double percentile(const double *sorted, int n, double p) {
    double pos = p / 100.0 * (n - 1);
    int i = (int)pos;
    return i + 1 < n ? sorted[i] + (pos - i) * (sorted[i + 1] - sorted[i]) : sorted[n - 1];
}

static void print_state(int k, const double *z) {
    printf("step %d %.17g", k, k * MPC_TS);
    for (int i = 0; i < NZ; i++) printf(" %.17g", z[i]);
}

int main(void) {
    static double ref[MPC_REF_SIZE], times_us[LC_STEPS];
    double z[NZ], u[MPC_NU];
    if (MPC_NX != NZ || LC_ROWS < LC_STEPS + MPC_HORIZON + 1) {
        fprintf(stderr, "controller and reference do not fit (nx %d, %d rows)\n", MPC_NX, LC_ROWS);
        return 1;
    }
    memcpy(z, LC_XREF, sizeof z);
    double max_ct = fabs(cross_track(z, 0));
    for (int k = 0; k < LC_STEPS; k++) {
        mpc_info info;
        struct timespec t0, t1;
        window(k, ref);
        clock_gettime(CLOCK_MONOTONIC, &t0);
        mpc_step(z, ref, u, &info);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        times_us[k] = (t1.tv_sec - t0.tv_sec) * 1e6 + (t1.tv_nsec - t0.tv_nsec) * 1e-3;
        print_state(k, z);
        printf(" %.17g %.17g %s %d %d %.17g %.3f\n", u[0], u[1], mpc_status_name(info.status),
               info.iterations, info.fallback, cross_track(z, k), times_us[k]);
        if (plant_step(z, u)) {
            fprintf(stderr, "forward_dynamics_motor failed at step %d\n", k);
            return 1;
        }
        max_ct = fmax(max_ct, fabs(cross_track(z, k + 1)));
    }
    print_state(LC_STEPS, z);
    printf("\n");
    qsort(times_us, LC_STEPS, sizeof *times_us, cmp_double);
    printf("{\"median_us\": %.3f, \"p99_us\": %.3f, \"max_cross_track_m\": %.17g, "
           "\"steps\": %d}\n", percentile(times_us, LC_STEPS, 50),
           percentile(times_us, LC_STEPS, 99), max_ct, LC_STEPS);
    return 0;
}
