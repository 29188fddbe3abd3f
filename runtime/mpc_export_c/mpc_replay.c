/* Replay states and references through the exported controller.
 *
 * usage: mpc_replay < steps.txt
 *
 * Each step is MPC_NX + MPC_REF_SIZE numbers (x, then ref as in mpc_step), whitespace
 * separated. Prints one line per step:
 *
 *   u[MPC_NU] return status iterations fallback expm_norm_exceeded plan_age bad_input ns
 *   linearize_ns update_ns solve_ns
 *
 * (%.17g; ns: wall time of mpc_step, CLOCK_MONOTONIC; the phase times of mpc_info, 0 unless
 * the controller was compiled with -DMPC_PROFILE), then "steps K" and
 * "allocations A": malloc/calloc/realloc/aligned_alloc/posix_memalign calls made inside
 * mpc_step (the program is linked with -Wl,--wrap=malloc,... for each). Exit status 2 on a
 * truncated step.
 */
#ifndef _POSIX_C_SOURCE
#define _POSIX_C_SOURCE 199309L /* clock_gettime */
#endif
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
void *__wrap_calloc(size_t n, size_t size) {
    allocations += in_step;
    return __real_calloc(n, size);
}
void *__wrap_realloc(void *p, size_t n) { allocations += in_step; return __real_realloc(p, n); }
void *__real_aligned_alloc(size_t alignment, size_t n);
int __real_posix_memalign(void **p, size_t alignment, size_t n);
void *__wrap_aligned_alloc(size_t alignment, size_t n) {
    allocations += in_step;
    return __real_aligned_alloc(alignment, n);
}
int __wrap_posix_memalign(void **p, size_t alignment, size_t n) {
    allocations += in_step;
    return __real_posix_memalign(p, alignment, n);
}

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
        printf("%d %d %d %d %d %d %ld %ld %.0f %.0f %.0f\n", ret, info.status, info.iterations,
               info.fallback, info.expm_norm_exceeded, info.plan_age, info.bad_input, ns,
               1e3 * info.t_linearize_us, 1e3 * info.t_update_us, 1e3 * info.t_solve_us);
        steps++;
    }
    printf("steps %ld\nallocations %ld\n", steps, allocations);
    return 0;
}
