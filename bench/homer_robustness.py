"""HOMER's robustness study (3000 closed-loop runs, thesis Figs. 5-6): compiled loop vs Python.

    python bench/homer_robustness.py [--runs 100] [--threads 2] [--python-runs 1] [--cold]

Times, side by side:

* code generation + ``gcc -O2`` of the closed-loop period (``--cold``: in a fresh cache folder;
  otherwise the cached library is loaded);
* the full study: 30 combinations x ``--runs`` runs, the compiled period iterated with
  ``mapaccum`` over the 45-s horizon and mapped over runs (``--threads``);
* the same loop written step by step in Python over the runtime's API
  (:meth:`runtime.closed_loop.ClosedLoop.simulate_python`) on ``--python-runs`` runs, scaled to
  the study's run count.

Timings only; nothing here asserts. The machine is shared: repeat for stable numbers.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from runtime.studies.homer import HomerStudy, robustness_grid, robustness_rows, robustness_runs  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100, help="runs per combination (thesis: 100)")
    ap.add_argument("--threads", type=int, default=2, help="threads of the map over runs")
    ap.add_argument("--python-runs", type=int, default=1, help="runs timed in the Python loop")
    ap.add_argument("--cold", action="store_true", help="compile into a fresh cache folder")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        study = HomerStudy(cache=tmp if args.cold else None)
        study.loop.threads = max(1, args.threads)
        t0 = time.perf_counter()
        study.loop.compiled_step()
        t_compile = time.perf_counter() - t0
        info = study.loop.compile_info

        combos, _ = robustness_grid(quick=False)
        T = 0.04
        traj = study.circle(study.value("robustness.circle_radius"), 1.0, T)
        runs = robustness_runs(study, combos, args.runs, T)
        t0 = time.perf_counter()
        res = study.simulate(traj, runs, T)
        t_all = time.perf_counter() - t0
        rows = robustness_rows(combos, args.runs, res)

        t_py = None
        if args.python_runs > 0:
            t0 = time.perf_counter()
            for run in runs[:: max(1, len(runs) // args.python_runs)][: args.python_runs]:
                study.loop.simulate_python(study.start(traj), study.stack(traj), run, Ts=T)
            t_py = (time.perf_counter() - t0) / args.python_runs

    n, K = len(runs), len(traj.t)
    print(f"HOMER robustness study: {len(combos)} combinations x {args.runs} runs = {n} runs, {K} periods of 40 ms "
          f"({K * T:.1f} s simulated each), 4 RK4 substeps per period")
    print(f"  closed-loop period: {info['instructions']} SX instructions, "
          f"{'cached library loaded' if info['cached'] else 'generated + gcc -O2'} in {t_compile:.2f} s")
    print(f"  compiled (mapaccum + map, {args.threads} thread(s)): {t_all:8.2f} s total, "
          f"{1e3 * t_all / n:7.2f} ms per run, "
          f"{1e6 * t_all / (n * K):6.2f} us per period")
    if t_py is not None:
        print(f"  Python step by step ({args.python_runs} run(s) timed): {t_py:8.2f} s per run -> {t_py * n:9.0f} s "
              f"({t_py * n / 3600:.2f} h) for {n} runs, {t_py * n / t_all:.0f}x the compiled loop")
    worst = max(rows, key=lambda r: r["position_max_m_mean"])
    print(f"  diverged runs: {sum(r['diverged'] for r in rows)}; worst mean max position error "
          f"{1e3 * worst['position_max_m_mean']:.3g} mm at latency {worst['latency_s']} s, mass x{worst['mass_scale']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
