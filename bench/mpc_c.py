"""MPC per-step time in C (the exported controller) beside the Python routes.

    python bench/mpc_c.py [--horizons 10 20 50] [--repeat 5] [--cflags "-O3 -std=c99"]
                          [--no-do-mpc] [--json FILE]

Two problems, each timed per step over the whole closed loop (median and p99; the Python
routes and the phase medians leave out the first step: the cold start, and for the linear
problem's Python routes also setup and compilation):

Lane change (Leonard's nonlinear generated model, 3.5 m, 150 steps, LTV: the stage models
and so the QP matrix change every step)
    ``C``: examples/embed_mpc (``mpc_step`` timed with ``clock_gettime(CLOCK_MONOTONIC)`` in
    C; the program's JSON line); ``Python``: the same :class:`runtime.mpc.LTVMPC` (``jit``)
    through :func:`runtime.mpc.run_closed_loop`.
Linear bench problem (:mod:`runtime.studies.mpc.bench`: Leonard's linear motor model, +-24 V, 200
steps; LTI stages, so no refactorization)
    ``C``: the export of the same controller, fed the Python closed loop's states through
    the export's ``mpc_replay`` (C timing around ``mpc_step`` only); ``Python`` (ours),
    CasADi ``qpsol`` + osqp and do-mpc (IPOPT) as in ``bench/mpc.py``.

Each C run is repeated ``--repeat`` times (times pooled: this is a shared machine; the lane
change also shows each step's fastest repeat, i.e. the time without preemption). The
largest input difference of C against Python is printed (both take the same OSQP steps).

Where the time goes (both problems): the export compiled with ``-DMPC_PROFILE`` replays the
same steps and reports its phases per step (``mpc_info.t_*_us``: linearization and the
step's QP vectors; OSQP's data update, which refactorizes when the stage values changed;
OSQP's solve), medians over the steps with the median ADMM iterations and the time per
iteration. Beside them, OSQP's own timers in the Python run (the pip ``osqp`` library's
``info.update_time`` and ``info.solve_time`` for the same QPs): an estimate, independent
of the export, of what the solver alone needs per step. The target line compares the
C median with the 60 us target and with that solver-only figure.
Timings only; nothing here asserts.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from runtime.model import load  # noqa: E402
from runtime.mpc import LTVMPC, MPCSettings, rk4_step, run_closed_loop  # noqa: E402
from runtime.mpc_export import export_c  # noqa: E402
from runtime.studies import mpc as S  # noqa: E402
from runtime.studies.mpc import bench as B  # noqa: E402

EXAMPLE = REPO / "examples" / "embed_mpc"
LANE_STEPS = 150


def _stats(us: np.ndarray) -> dict:
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99))}


def _osqp_timer_hook(mpc: LTVMPC) -> list:
    """Record OSQP's own ``(update_time, solve_time, iter)`` of every solve of ``mpc``."""
    record: list = []
    solve = mpc._prob.solve

    def timed(*args, **kwargs):
        res = solve(*args, **kwargs)
        record.append((res.info.update_time, res.info.solve_time, res.info.iter))
        return res

    mpc._prob.solve = timed
    return record


def _osqp_stats(record: list) -> dict:
    """Medians of OSQP's own timers, first solve (setup, cold start) left out."""
    a = np.array(record[1:], float)
    upd, sol = 1e6 * a[:, 0], 1e6 * a[:, 1]
    return {"update_us": float(np.median(upd)), "solve_us": float(np.median(sol)),
            "total": _stats(upd + sol), "iterations": float(np.median(a[:, 2])),
            "us_per_iteration": float(np.median(sol / np.maximum(a[:, 2], 1)))}


def _phase_stats(phases: np.ndarray, iterations: np.ndarray) -> dict:
    """Medians of the profiled phases (us) over the steps after the first."""
    lin, upd, sol = phases[1:].T
    return {"linearize_us": float(np.median(lin)), "update_us": float(np.median(upd)),
            "solve_us": float(np.median(sol)), "update_solve": _stats(upd + sol),
            "iterations": float(np.median(iterations[1:])),
            "us_per_iteration": float(np.median(sol / np.maximum(iterations[1:], 1)))}


def _replay_rows(folder: Path, rows: np.ndarray, repeat: int, cflags: str,
                 profile: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Build the export's ``mpc_replay`` and feed it ``rows`` (x then ref, one step a row)
    ``repeat`` times: per-step times (us, pooled), the last run's inputs, iterations and
    phase times (us; zero unless ``profile``)."""
    cpp = "-DMPC_PROFILE" if profile else ""
    subprocess.run(["make", "-s", "-C", str(folder), f"CFLAGS={cflags}", f"CPPFLAGS={cpp}",
                    "mpc_replay"], check=True, capture_output=True, text=True)
    nu = int(re.search(r"#define MPC_NU (\d+)", (folder / "mpc.h").read_text()).group(1))
    text = "\n".join(" ".join(repr(float(v)) for v in row) for row in rows)
    us = []
    for _ in range(repeat):
        out = subprocess.run([str(folder / "mpc_replay")], input=text, check=True,
                             capture_output=True, text=True).stdout.strip().splitlines()[:-2]
        cols = np.array([[float(v) for v in line.split()] for line in out])
        us += list(1e-3 * cols[:, nu + 7])
    return (np.array(us), cols[:, :nu], cols[:, nu + 2].astype(int),
            1e-3 * cols[:, nu + 8:nu + 11])


def lane_change(horizon: int, repeat: int, cflags: str, work: Path) -> dict:
    """C example and Python controller on the lane change with ``horizon`` stages."""
    build = work / f"lane_h{horizon}"
    out = build / "lane_change"
    subprocess.run(["make", "-s", "-C", str(EXAMPLE), f"PY={sys.executable}", f"BUILD={build}",
                    f"OUT={out}", f"HORIZON={horizon}", f"STEPS={LANE_STEPS}", f"CFLAGS={cflags}",
                    "build"], check=True, capture_output=True, text=True)
    c_us, u_c = [], None
    for _ in range(repeat):
        lines = subprocess.run([str(out)], check=True, capture_output=True,
                               text=True).stdout.strip().splitlines()
        rows = [line.split() for line in lines[:-2]]
        c_us.append([float(r[-1]) for r in rows])
        u_c = np.array([[float(v) for v in r[8:10]] for r in rows])
        z_c = np.array([[float(v) for v in r[3:8]] for r in rows])
        summary = json.loads(lines[-1])
    model = load("leonard")
    ref = S.leonard_reference(model, "lane_change", LANE_STEPS + horizon + 1)
    plant = rk4_step(S.leonard_dynamics(model), S.LEONARD_TS, 10)
    py_us: list = []
    for _ in range(max(1, repeat // 2)):
        mpc = S.leonard_mpc(model, horizon, jit=True)
        mpc.setup(ref.x[0], ref.x[:horizon + 1], ref.u[:horizon])
        record = _osqp_timer_hook(mpc)
        res = run_closed_loop(mpc, plant, ref.x[0], LANE_STEPS, ref.x, ref.u)
        py_us += list(1e6 * res.step_time[1:])
    # the same steps again through the profiled replay of a copy of the example's export
    profiled = work / f"lane_h{horizon}_profiled"
    shutil.copytree(build / "controller", profiled, dirs_exist_ok=True)
    windows = np.array([np.concatenate([ref.x[k:k + horizon + 1].ravel(),
                                        ref.u[k:k + horizon].ravel()]) for k in range(LANE_STEPS)])
    _, _, iters, phases = _replay_rows(profiled, np.hstack([z_c, windows]), 1, cflags,
                                       profile=True)
    c_us = np.array(c_us)  # (repeat, steps)
    return {"horizon": horizon, "c": _stats(c_us.ravel()), "c_min": _stats(c_us.min(axis=0)),
            "python": _stats(np.array(py_us)), "c_phases": _phase_stats(phases, iters),
            "osqp_library": _osqp_stats(record),
            "max_cross_track_m": summary["max_cross_track_m"],
            "max_u_difference": float(np.abs(u_c - res.u).max())}


def _replay_times(mpc: LTVMPC, X: np.ndarray, x_ref: np.ndarray, folder: Path, repeat: int,
                  cflags: str) -> tuple[np.ndarray, np.ndarray, dict]:
    """Export ``mpc`` (set up at ``X[0]``), replay the states ``repeat`` times: (us, u,
    phases of a profiled replay)."""
    horizon, nu = mpc.layout.N, mpc.layout.nu
    mpc.setup(X[0], x_ref)
    export_c(mpc, folder)
    ref = np.concatenate([np.tile(x_ref, horizon + 1), np.zeros(horizon * nu)])
    rows = np.hstack([X, np.tile(ref, (len(X), 1))])
    us, u, _, _ = _replay_rows(folder, rows, repeat, cflags)
    _, _, iters, phases = _replay_rows(folder, rows, 1, cflags, profile=True)
    return us, u, _phase_stats(phases, iters)


def linear_problem(horizon: int, repeat: int, cflags: str, work: Path, with_do_mpc: bool) -> dict:
    """The bench_mpc problem: C replay beside ours, qpsol and do-mpc."""
    prob = B.leonard_problem()
    steps = 200
    ours = B.run_ours(prob, horizon, steps, max(1, repeat // 2), jit=True)
    cas = B.run_casadi_osqp(prob, horizon, steps, max(1, repeat // 2))
    dmp = B.run_do_mpc(prob, horizon, steps, 1) if with_do_mpc else None
    import casadi as ca

    x, u = ca.SX.sym("x", prob.nx), ca.SX.sym("u", prob.nu)
    f = ca.Function("leonard_linear", [x, u], [ca.mtimes(ca.DM(prob.F), x)
                                               + ca.mtimes(ca.DM(prob.G), u)])
    s = MPCSettings(horizon=int(horizon), Ts=prob.Ts, Q=prob.Q, R=prob.R, u_min=-prob.u_max,
                    u_max=prob.u_max, eps_abs=B.EPS, eps_rel=B.EPS, jit=False)
    c_us, u_c, phases = _replay_times(LTVMPC(f, s), ours.x[:-1], np.zeros(prob.nx),
                                      work / f"linear_h{horizon}", repeat, cflags)
    return {"horizon": horizon, "c": _stats(c_us), "c_phases": phases,
            "python": _stats(1e6 * ours.times),
            "casadi_osqp": _stats(1e6 * cas.times),
            "do_mpc": _stats(1e6 * dmp.times) if dmp else None,
            "max_u_difference": float(np.abs(u_c - ours.u).max())}


def _cell(st: dict | None) -> str:
    return "      n/a        " if st is None else f"{st['median_us']:8.1f} {st['p99_us']:8.1f}"


def _print(lane: list[dict], lin: list[dict]) -> None:
    print(f"\nLane change (nonlinear model, LTV, {LANE_STEPS} steps)  [us: median p99]")
    print(f"{'horizon':>7} | {'C':^17} | {'C per-step min':^17} | {'Python':^17} | "
          f"{'x faster':>8} | {'max|du| C-Py':>12} | max cross-track")
    for r in lane:
        sp = r["python"]["median_us"] / r["c"]["median_us"]
        print(f"{r['horizon']:>7} | {_cell(r['c'])} | {_cell(r['c_min'])} | "
              f"{_cell(r['python'])} | {sp:7.1f}x | {r['max_u_difference']:12.2e} | "
              f"{r['max_cross_track_m']:.4f} m")
    print("(C per-step min: each step's fastest of the repeats, then median and p99 over the "
          "steps: the time without the other processes of a shared machine)")
    print("\nLinear bench problem (LTI, 200 steps)  [us: median p99]")
    print(f"{'horizon':>7} | {'C (replay)':^17} | {'Python (ours)':^17} | {'qpsol+osqp':^17} | "
          f"{'do-mpc':^17} | {'max|du| C-Py':>12}")
    for r in lin:
        print(f"{r['horizon']:>7} | {_cell(r['c'])} | {_cell(r['python'])} | "
              f"{_cell(r['casadi_osqp'])} | {_cell(r['do_mpc'])} | {r['max_u_difference']:12.2e}")
    _print_phases(lane, lin)
    row = next((r for r in lane if r["horizon"] == 50), None)
    for key, label in (("c", "pooled"), ("c_min", "per-step min")) if row else ():
        med, p99 = row[key]["median_us"], row[key]["p99_us"]
        print(f"target (horizon 50, lane change, C, {label}): median {med:.1f} us ("
              f"{'under' if med < 60 else 'OVER'} 60 us), p99 {p99 / med:.2f}x the median ("
              f"{'under' if p99 < 2 * med else 'OVER'} 2x)")
    if row:
        c_qp = row["c_phases"]["update_solve"]["median_us"]
        lib = row["osqp_library"]["total"]["median_us"]
        print(f"solver alone at horizon 50 (lane change, median per step): OSQP update + solve "
              f"{c_qp:.1f} us in the exported C, {lib:.1f} us in OSQP's own library timers "
              f"({'under' if max(c_qp, lib) < 60 else 'already over'} the 60 us target "
              "before any linearization)")


def _print_phases(lane: list[dict], lin: list[dict]) -> None:
    print("\nWhere the time goes (profiled C replay, medians over the steps, us)")
    print(f"{'problem':>12} {'horizon':>7} | {'linearize':>9} | {'update':>8} | {'solve':>8} | "
          f"{'iterations':>10} | {'us/iter':>7} | OSQP library: update + solve (us/iter)")
    for name, rows in (("lane change", lane), ("linear", lin)):
        for r in rows:
            ph, lib = r["c_phases"], r.get("osqp_library")
            tail = (f"{lib['update_us']:7.1f} + {lib['solve_us']:7.1f} "
                    f"({lib['us_per_iteration']:.1f})" if lib else "n/a")
            print(f"{name:>12} {r['horizon']:>7} | {ph['linearize_us']:9.1f} | "
                  f"{ph['update_us']:8.1f} | {ph['solve_us']:8.1f} | {ph['iterations']:10.0f} | "
                  f"{ph['us_per_iteration']:7.2f} | {tail}")
    print("(update: equilibration and OSQP's data update, which refactorizes the KKT matrix "
          "when the stage values changed: every step of the lane change, never in the LTI "
          "problem)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="MPC per-step time: the exported C controller "
                                             "beside Python, CasADi qpsol and do-mpc")
    ap.add_argument("--horizons", type=int, nargs="+", default=[10, 20, 50])
    ap.add_argument("--repeat", type=int, default=5, help="C runs per case (times pooled)")
    ap.add_argument("--cflags", default="-O3 -std=c99 -Wall", help="C flags of the builds")
    ap.add_argument("--no-do-mpc", action="store_true", help="skip the do-mpc column")
    ap.add_argument("--json", type=Path, default=None, help="write the rows to FILE")
    args = ap.parse_args(argv)
    if args.repeat < 1 or any(n < 1 for n in args.horizons):
        ap.error("--repeat and horizons must be >= 1")
    with_do_mpc = not args.no_do_mpc and B.do_mpc_available()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="eomc-mpc-c-") as tmp:
        work = Path(tmp)
        lane = [lane_change(horizon, args.repeat, args.cflags, work) for horizon in args.horizons]
        lin = [linear_problem(horizon, args.repeat, args.cflags, work, with_do_mpc)
               for horizon in args.horizons]
    print(f"C flags: {args.cflags}; do-mpc: {'IPOPT' if with_do_mpc else 'skipped'}; "
          f"{time.perf_counter() - t0:.0f} s")
    _print(lane, lin)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"lane_change": lane, "linear": lin}, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
