"""MPC per-step cost, side by side: ours (:mod:`runtime.mpc`), CasADi ``qpsol`` + osqp, do-mpc.

    python -m runtime bench mpc [--horizons 10 20 50 100] [--steps 200] [--json FILE]

The problem (all three solve it, in one run):

* plant and prediction model: Leonard's generated linear motor model ``linear_model_motor``
  (states ``[ydot, phidot, x, y, phi]`` as deviations from the straight line at ``V``,
  inputs the voltage corrections ``[u_R, u_L]`` about the nominal voltage), discretized by
  zero-order hold at ``Ts = 0.2 s``; the closed loop is ``x+ = Phi x + Gamma u``;
* cost: the thesis' LQR weights (eq. 96) ``Q1 = diag(0, 50, 400, 0.01, 100)``,
  ``Q2 = diag(0.0017, 0.0017)`` on every stage, terminal weight the DARE solution;
* limits: ``|u_R|, |u_L| <= 24 V`` (a correction of at most the supply voltage; they bind in
  the first steps from the start state ``x = 1 m`` cross-track, ``phi = 0.1 rad``);
* 200 closed-loop steps per horizon ``N``.

Routes:

``ours``
    :class:`runtime.mpc.LTVMPC` on the *continuous* generated model (``F x + G u`` as a
    CasADi function): every step includes the horizon linearization (one compiled CasADi
    call), the QP update in place and the OSQP solve, timed around :meth:`LTVMPC.step`.
``casadi_osqp``
    The same QP (same variables, rows and weights) built symbolically and solved through
    ``casadi.qpsol(..., "osqp")`` with the same tolerances, warm started with the shifted
    previous primal and dual solution; timed around the solver call.
``do_mpc``
    do-mpc (a benchmark dependency only: ``pip install do-mpc``, the ``bench`` extra) with a
    discrete model ``x+ = Phi x + Gamma u``, ``lterm = x'Q1x + u'Q2u``, ``mterm = x'Px``,
    box bounds on ``u`` and its default solver (IPOPT), timed around ``make_step``. Missing
    or failing, its column says so and the rest still runs.

The first step of every route (setup, compilation) is left out of the statistics. Each
closed loop is repeated ``--repeat`` times (the per-step times are pooled) because this is
a shared 2-core machine. The largest difference between the routes' closed-loop states and
inputs is printed: they must agree to within the solvers' tolerances. Nothing asserts on
the timings.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg

from runtime import lti
from runtime.model import load
from runtime.mpc import LTVMPC, MPCSettings, status_name
from runtime.studies.leonard.setup import Q1, Q2

__all__ = ["BenchProblem", "RouteResult", "leonard_problem", "run_ours", "run_casadi_osqp",
           "run_do_mpc", "do_mpc_available", "compare", "main", "HORIZONS"]

HORIZONS = (10, 20, 50, 100)
EPS = 1e-6  # OSQP tolerance of both OSQP routes
TARGET_MEDIAN_S = 0.3e-3  # target for ours at N = 50, linearization and QP assembly included
TARGET_SPEEDUP = 20.0  # ... and at least this much faster than do-mpc


@dataclass(frozen=True)
class BenchProblem:
    """One linear MPC problem every route solves.

    Attributes
    ----------
    F, G : ndarray
        Continuous model ``xdot = F x + G u`` (what ours linearizes and discretizes).
    Phi, Gamma : ndarray
        Its zero-order hold at ``Ts`` (the plant, and the model of the other routes).
    Q, R, P : ndarray
        Stage and terminal weights (``P`` from the DARE).
    u_max : float
        Symmetric input bound.
    Ts : float
    x0 : ndarray
        Start state of the closed loop.
    """

    F: np.ndarray
    G: np.ndarray
    Phi: np.ndarray
    Gamma: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    u_max: float
    Ts: float
    x0: np.ndarray

    @property
    def nx(self) -> int:
        return self.Phi.shape[0]

    @property
    def nu(self) -> int:
        return self.Gamma.shape[1]


@dataclass
class RouteResult:
    """Closed loop of one route.

    Attributes
    ----------
    x : ndarray, shape (n_steps + 1, nx)
    u : ndarray, shape (n_steps, nu)
    step_time : ndarray, shape (repeats, n_steps)
        Wall time of each controller step, seconds (column 0 includes the setup).
    failures : int
        Steps whose solver did not report success (ours: OSQP fallbacks).
    """

    x: np.ndarray
    u: np.ndarray
    step_time: np.ndarray
    failures: int = 0

    @property
    def times(self) -> np.ndarray:
        """Pooled per-step times without each repeat's first (setup) step."""
        return self.step_time[:, 1:].ravel()

    @property
    def median(self) -> float:
        return float(np.median(self.times))

    @property
    def p95(self) -> float:
        return float(np.percentile(self.times, 95))


def leonard_problem(Ts: float = 0.2, u_max: float = 24.0,
                    x0: Sequence[float] = (0.0, 0.0, 1.0, 0.0, 0.1)) -> BenchProblem:
    """The bench problem on Leonard's generated linear motor model (module docstring)."""
    F, G = load("leonard").linear_model_motor()
    Phi, Gamma = lti.c2d(F, G, Ts)
    P = scipy.linalg.solve_discrete_are(Phi, Gamma, Q1, Q2)
    start = np.asarray(x0, dtype=float)
    if start.shape != (F.shape[0],) or not np.all(np.isfinite(start)):
        raise ValueError(f"leonard_problem: x0 must be {F.shape[0]} finite values, got {x0}")
    return BenchProblem(F, G, Phi, Gamma, Q1.copy(), Q2.copy(), 0.5 * (P + P.T), float(u_max),
                        float(Ts), start)


def _linear_function(F: np.ndarray, G: np.ndarray) -> ca.Function:
    x, u = ca.SX.sym("x", F.shape[0]), ca.SX.sym("u", G.shape[1])
    return ca.Function("leonard_linear", [x, u], [ca.mtimes(ca.DM(F), x) + ca.mtimes(ca.DM(G), u)])


def _closed_loop(prob: BenchProblem, n_steps: int, repeats: int,
                 make: Callable[[], Callable[[np.ndarray], np.ndarray]]) -> RouteResult:
    """Run ``repeats`` closed loops of a controller factory; keep the last trajectory."""
    times = np.zeros((repeats, n_steps))
    for r in range(repeats):
        ctrl = make()
        X = np.zeros((n_steps + 1, prob.nx))
        U = np.zeros((n_steps, prob.nu))
        X[0] = prob.x0
        for k in range(n_steps):
            t0 = time.perf_counter()
            U[k] = ctrl(X[k])
            times[r, k] = time.perf_counter() - t0
            X[k + 1] = prob.Phi @ X[k] + prob.Gamma @ U[k]
    return RouteResult(X, U, times, getattr(ctrl, "failures", 0))


# --------------------------------------------------------------------------- ours
def run_ours(prob: BenchProblem, N: int, n_steps: int = 200, repeats: int = 3,
             jit: bool = True) -> RouteResult:
    """Closed loop with :class:`runtime.mpc.LTVMPC` (ZOH of the continuous model each step)."""
    f = _linear_function(prob.F, prob.G)
    x_ref = np.zeros(prob.nx)
    mpcs: list[LTVMPC] = []

    def make():
        s = MPCSettings(horizon=int(N), Ts=prob.Ts, Q=prob.Q, R=prob.R, u_min=-prob.u_max,
                        u_max=prob.u_max, eps_abs=EPS, eps_rel=EPS, jit=jit)
        mpc = LTVMPC(f, s)
        mpcs.append(mpc)
        return lambda x: mpc.step(x, x_ref)

    res = _closed_loop(prob, n_steps, repeats, make)
    res.failures = mpcs[-1].stats.fallbacks
    P_used = mpcs[-1].P_terminal
    if P_used is None or not np.allclose(P_used, prob.P, rtol=1e-9, atol=1e-9 * np.abs(prob.P).max()):
        raise RuntimeError("bench: our terminal weight differs from the DARE solution")
    return res


# --------------------------------------------------------------------------- CasADi qpsol
class _CasadiQP:
    """The same QP through ``casadi.qpsol`` with the osqp plugin, warm started."""

    def __init__(self, prob: BenchProblem, N: int) -> None:
        nx, nu = prob.nx, prob.nu
        X = ca.SX.sym("X", nx, N + 1)
        U = ca.SX.sym("U", nu, N)
        Q, R, P = (ca.DM(a) for a in (prob.Q, prob.R, prob.P))
        J = ca.bilin(P, X[:, N], X[:, N])
        g = [X[:, 0]]
        for k in range(N):
            J += ca.bilin(Q, X[:, k], X[:, k]) + ca.bilin(R, U[:, k], U[:, k])
            g.append(ca.mtimes(ca.DM(prob.Phi), X[:, k]) + ca.mtimes(ca.DM(prob.Gamma), U[:, k])
                     - X[:, k + 1])
        z = ca.vertcat(ca.vec(X), ca.vec(U))
        opts: dict[str, Any] = {"osqp": {"eps_abs": EPS, "eps_rel": EPS, "verbose": False},
                "warm_start_primal": True, "warm_start_dual": True, "error_on_fail": False}
        self.solver = ca.qpsol("bench_qp", "osqp", {"x": z, "f": J, "g": ca.vertcat(*g)}, opts)
        n, m = z.numel(), (N + 1) * nx
        self.nx, self.N, self.nu = nx, N, nu
        self.lbx = np.full(n, -np.inf)
        self.ubx = np.full(n, np.inf)
        self.lbx[(N + 1) * nx:] = -prob.u_max
        self.ubx[(N + 1) * nx:] = prob.u_max
        self.lbg = np.zeros(m)
        self.z, self.lam_x, self.lam_g = np.zeros(n), np.zeros(n), np.zeros(m)
        self.zmap, self.gmap = self._shift_maps(n)
        self.failures = 0
        self.first = True

    def _shift_maps(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        nx, nu, N = self.nx, self.nu, self.N
        xs = (np.minimum(np.arange(N + 1) + 1, N)[:, None] * nx + np.arange(nx)).ravel()
        us = (N + 1) * nx + (np.minimum(np.arange(N) + 1, N - 1)[:, None] * nu
                             + np.arange(nu)).ravel()
        gs = (np.minimum(np.arange(N + 1) + 1, N)[:, None] * nx + np.arange(nx)).ravel()
        return np.concatenate([xs, us]), gs

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.lbg[: self.nx] = x
        if not self.first:  # shifted previous solution, as ours does
            self.z, self.lam_x, self.lam_g = (self.z[self.zmap], self.lam_x[self.zmap],
                                              self.lam_g[self.gmap])
        self.first = False
        self.z[: self.nx] = x
        sol = self.solver(x0=self.z, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.lbg,
                          lam_x0=self.lam_x, lam_g0=self.lam_g)
        if not self.solver.stats()["success"]:
            self.failures += 1
        self.z = np.asarray(sol["x"]).ravel()
        self.lam_x = np.asarray(sol["lam_x"]).ravel()
        self.lam_g = np.asarray(sol["lam_g"]).ravel()
        i = (self.N + 1) * self.nx
        return self.z[i:i + self.nu].copy()


def run_casadi_osqp(prob: BenchProblem, N: int, n_steps: int = 200,
                    repeats: int = 3) -> RouteResult:
    """Closed loop with the same QP through ``casadi.qpsol`` and its osqp plugin."""
    return _route(prob, n_steps, repeats, lambda: _CasadiQP(prob, int(N)))


def _route(prob: BenchProblem, n_steps: int, repeats: int, factory: Callable) -> RouteResult:
    """:func:`_closed_loop` over fresh controllers from ``factory``; failures of the last one."""
    ctrls: list = []

    def make():
        ctrls.append(factory())
        return ctrls[-1]

    res = _closed_loop(prob, n_steps, repeats, make)
    res.failures = ctrls[-1].failures
    return res


# --------------------------------------------------------------------------- do-mpc
def do_mpc_available() -> bool:
    """Whether ``do_mpc`` imports (it is a benchmark dependency only)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its optional features warn at import
            import do_mpc  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return False
    return True


def _do_mpc_controller(prob: BenchProblem, N: int) -> _DoMPCStep:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import do_mpc
    model = do_mpc.model.Model("discrete")
    x = model.set_variable("_x", "x", (prob.nx, 1))
    u = model.set_variable("_u", "u", (prob.nu, 1))
    model.set_rhs("x", ca.mtimes(ca.DM(prob.Phi), x) + ca.mtimes(ca.DM(prob.Gamma), u))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = int(N)
    mpc.settings.t_step = prob.Ts
    mpc.settings.store_full_solution = False
    mpc.settings.store_lagr_multiplier = False
    mpc.settings.store_solver_stats = ["success"]
    mpc.settings.supress_ipopt_output()
    lterm = ca.bilin(ca.DM(prob.Q), x, x) + ca.bilin(ca.DM(prob.R), u, u)
    mpc.set_objective(mterm=ca.bilin(ca.DM(prob.P), x, x), lterm=lterm)
    mpc.set_rterm(u=0.0)  # no input-rate penalty, as in ours
    mpc.bounds["lower", "_u", "u"] = -prob.u_max * np.ones((prob.nu, 1))
    mpc.bounds["upper", "_u", "u"] = prob.u_max * np.ones((prob.nu, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        mpc.setup()
    mpc.x0 = prob.x0.reshape(-1, 1)
    mpc.set_initial_guess()

    return _DoMPCStep(mpc)


class _DoMPCStep:
    """One do-mpc controller step, counting the steps IPOPT did not report success."""

    def __init__(self, mpc: Any) -> None:
        self.mpc, self.failures = mpc, 0

    def __call__(self, xk: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():  # do-mpc calls numpy on casadi values (FutureWarning)
            warnings.simplefilter("ignore", FutureWarning)
            u0 = self.mpc.make_step(xk.reshape(-1, 1)).ravel()
        self.failures += not bool(self.mpc.solver_stats.get("success", False))
        return u0


def run_do_mpc(prob: BenchProblem, N: int, n_steps: int = 200,
               repeats: int = 1) -> RouteResult | None:
    """Closed loop with do-mpc (IPOPT); None when do-mpc is not installed."""
    if not do_mpc_available():
        return None
    return _route(prob, n_steps, repeats, lambda: _do_mpc_controller(prob, int(N)))


# --------------------------------------------------------------------------- comparison
def _difference(a: RouteResult, b: RouteResult | None) -> float | None:
    """Largest absolute difference of the closed-loop states and inputs."""
    if b is None:
        return None
    return float(max(np.abs(a.x - b.x).max(), np.abs(a.u - b.u).max()))


def compare(prob: BenchProblem, N: int, n_steps: int = 200, repeats: int = 3,
            with_do_mpc: bool = True, jit: bool = True) -> dict:
    """One horizon, all routes: the JSON row (module docstring) and a few extras.

    ``jit`` compiles our horizon linearization to C (the default; what the target is about).

    Returns
    -------
    dict
        ``N``, ``ours_median_s``, ``ours_p95_s``, ``casadi_osqp_median_s``,
        ``casadi_osqp_p95_s``, ``do_mpc_median_s`` (None when unavailable), ``do_mpc_p95_s``,
        ``max_trajectory_difference`` (largest over the other routes against ours),
        ``diff_casadi_osqp``, ``diff_do_mpc``, ``failures`` per route, ``steps``, ``repeats``.
    """
    ours = run_ours(prob, N, n_steps, repeats, jit=jit)
    cas = run_casadi_osqp(prob, N, n_steps, repeats)
    dmp = None
    if with_do_mpc:
        try:
            dmp = run_do_mpc(prob, N, n_steps, 1)
        except Exception as exc:  # noqa: BLE001 - a benchmark dependency failing is reported
            print(f"do-mpc not available (failed at N = {N}: {type(exc).__name__}: {exc})")
    d_cas, d_dmp = _difference(ours, cas), _difference(ours, dmp)
    return {
        "N": int(N),
        "ours_median_s": ours.median,
        "ours_p95_s": ours.p95,
        "casadi_osqp_median_s": cas.median,
        "casadi_osqp_p95_s": cas.p95,
        "do_mpc_median_s": dmp.median if dmp else None,
        "do_mpc_p95_s": dmp.p95 if dmp else None,
        "max_trajectory_difference": max(d for d in (d_cas, d_dmp) if d is not None),
        "diff_casadi_osqp": d_cas,
        "diff_do_mpc": d_dmp,
        "failures": {"ours": ours.failures, "casadi_osqp": cas.failures,
                     "do_mpc": dmp.failures if dmp else None},
        "u_limit_active_steps": int(np.sum(np.any(np.abs(ours.u) >= prob.u_max - 1e-6, axis=1))),
        "steps": int(n_steps),
        "repeats": int(repeats),
    }


def _ms(v: float | None) -> str:
    return "   n/a" if v is None else f"{1e3 * v:7.3f}"


def _print_table(rows: list[dict], have_do_mpc: bool, skipped: bool = False) -> None:
    print(f"{'N':>4} | {'ours med':>8} {'p95':>7} | {'qpsol+osqp':>10} {'p95':>7} | "
          f"{'do-mpc':>8} {'p95':>7} | {'x qpsol':>7} {'x do-mpc':>8} | max |diff|  [ms]")
    for r in rows:
        cas_x = r["casadi_osqp_median_s"] / r["ours_median_s"]
        dmp_x = (f"{r['do_mpc_median_s'] / r['ours_median_s']:7.1f}x" if r["do_mpc_median_s"]
                 else "     n/a")
        print(f"{r['N']:>4} | {_ms(r['ours_median_s'])}  {_ms(r['ours_p95_s'])} | "
              f"{_ms(r['casadi_osqp_median_s'])}    {_ms(r['casadi_osqp_p95_s'])} | "
              f"{_ms(r['do_mpc_median_s'])}  {_ms(r['do_mpc_p95_s'])} | {cas_x:6.1f}x {dmp_x} | "
              f"{r['max_trajectory_difference']:.2e}")
    if skipped:
        print("do-mpc skipped (--no-do-mpc)")
    elif not have_do_mpc:
        print("do-mpc not available (pip install do-mpc, the `bench` extra): column skipped")


def _print_verdict(rows: list[dict]) -> None:
    row = next((r for r in rows if r["N"] == 50), None)
    if row is None:
        return
    med = row["ours_median_s"]
    ok = med < TARGET_MEDIAN_S
    print(f"target N=50: ours median {1e3 * med:.3f} ms "
          f"({'under' if ok else 'OVER'} {1e3 * TARGET_MEDIAN_S:.1f} ms)", end="")
    if row["do_mpc_median_s"]:
        sp = row["do_mpc_median_s"] / med
        print(f", {sp:.0f}x faster than do-mpc ({'>=' if sp >= TARGET_SPEEDUP else 'BELOW'} "
              f"{TARGET_SPEEDUP:.0f}x)")
    else:
        print(", do-mpc not available")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m runtime bench mpc",
                                 description="MPC per-step time: ours vs CasADi qpsol+osqp vs "
                                             "do-mpc on Leonard's linear model")
    ap.add_argument("--horizons", type=int, nargs="+", default=list(HORIZONS))
    ap.add_argument("--steps", type=int, default=200, help="closed-loop steps (default 200)")
    ap.add_argument("--repeat", type=int, default=3,
                    help="closed loops per OSQP route, per-step times pooled (default 3)")
    ap.add_argument("--no-do-mpc", action="store_true", help="skip the do-mpc column")
    ap.add_argument("--no-jit", action="store_true",
                    help="ours on CasADi's virtual machine (no C compilation; slower steps)")
    ap.add_argument("--json", type=Path, default=None, help="write the rows to FILE")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Run the comparison and print the table; ``--json FILE`` writes the rows.

    Returns
    -------
    int
        0 (timings are reported, never judged by the exit code).
    """
    args = _parser().parse_args(list(argv) if argv is not None else None)
    if args.steps < 2 or args.repeat < 1 or any(n < 1 for n in args.horizons):
        raise SystemExit("bench mpc: need --steps >= 2, --repeat >= 1 and horizons >= 1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    prob = leonard_problem()
    have = not args.no_do_mpc and do_mpc_available()
    dmp = "IPOPT" if have else ("skipped" if args.no_do_mpc else "not available")
    print(f"Leonard linear motor model, Ts = {prob.Ts} s, |u| <= {prob.u_max} V, "
          f"{args.steps} closed-loop steps, OSQP eps {EPS:g}; do-mpc: {dmp}")
    rows = []
    for N in args.horizons:
        rows.append(compare(prob, N, args.steps, args.repeat, with_do_mpc=have,
                            jit=not args.no_jit))
        print(f"  N = {N}: done", flush=True)
    _print_table(rows, have, skipped=args.no_do_mpc)
    _print_verdict(rows)
    fails = {k: sum((r["failures"][k] or 0) for r in rows) for k in rows[0]["failures"]}
    print(f"solver failures (all horizons): {fails}; status names as in "
          f"runtime.mpc.status_name, e.g. {status_name(1)}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
