/* The floor for a generated function: call it from C in a tight loop.
 * usage: c_floor LIB.so FUNCTION N [REPEATS] < inputs   (inputs: all input entries, whitespace separated)
 * prints nanoseconds per call: the best of REPEATS (default 1) loops of N calls, so that a loop the
 * scheduler interrupted does not count on a shared machine. */
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

typedef long long int casadi_int;
typedef int (*fun_t)(const double **, double **, casadi_int *, double *, int);
typedef int (*work_t)(casadi_int *, casadi_int *, casadi_int *, casadi_int *);
typedef casadi_int (*count_t)(void);
typedef const casadi_int *(*sp_t)(casadi_int);

static void *sym(void *lib, const char *fn, const char *suffix) {
  char name[256];
  snprintf(name, sizeof name, "%s%s", fn, suffix);
  void *p = dlsym(lib, name);
  if (!p) { fprintf(stderr, "missing symbol %s\n", name); exit(2); }
  return p;
}

/* CasADi's compact sparsity: {nrow, ncol, 1} marks a dense matrix, else {nrow, ncol, colind..., row...} */
static casadi_int nnz(const casadi_int *sp) { return sp[2] == 1 ? sp[0] * sp[1] : sp[2 + sp[1]]; }

int main(int argc, char **argv) {
  if (argc != 4 && argc != 5) { fprintf(stderr, "usage: %s LIB FUNCTION N [REPEATS] < inputs\n", argv[0]); return 2; }
  void *lib = dlopen(argv[1], RTLD_NOW);
  if (!lib) { fprintf(stderr, "%s\n", dlerror()); return 2; }
  const char *fn = argv[2];
  long n = atol(argv[3]), repeats = argc == 5 ? atol(argv[4]) : 1;
  fun_t f = (fun_t)sym(lib, fn, "");
  casadi_int sz_arg, sz_res, sz_iw, sz_w, n_in = ((count_t)sym(lib, fn, "_n_in"))(),
             n_out = ((count_t)sym(lib, fn, "_n_out"))();
  ((work_t)sym(lib, fn, "_work"))(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const double **arg = calloc(sz_arg, sizeof *arg);
  double **res = calloc(sz_res, sizeof *res);
  casadi_int *iw = calloc(sz_iw + 1, sizeof *iw);
  double *w = calloc(sz_w + 1, sizeof *w);
  sp_t spi = (sp_t)sym(lib, fn, "_sparsity_in"), spo = (sp_t)sym(lib, fn, "_sparsity_out");
  double *first = NULL;
  for (casadi_int i = 0; i < n_in; i++) {
    double *a = malloc(nnz(spi(i)) * sizeof *a);
    for (casadi_int k = 0; k < nnz(spi(i)); k++)
      if (scanf("%lf", &a[k]) != 1) { fprintf(stderr, "not enough inputs\n"); return 2; }
    arg[i] = a;
    if (!first) first = a;
  }
  for (casadi_int i = 0; i < n_out; i++) res[i] = malloc(nnz(spo(i)) * sizeof(double));
  double sink = 0, base = first[0], ns = -1;
  for (long r = 0; r < repeats; r++) {
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < n; k++) {
      first[0] = base + 1e-9 * (k & 7); /* a changing input: nothing can be hoisted */
      f(arg, res, iw, w, 0);
      sink += res[0][0];
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double t = ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec)) / n;
    if (ns < 0 || t < ns) ns = t;
  }
  printf("%.3f %g\n", ns, sink);
  return 0;
}
