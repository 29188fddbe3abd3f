"""HOMER's robustness Monte Carlo at scale: in process and on a Dask LocalCluster, side by side.

    python bench/robustness_scale.py [--runs 3000 30000] [--layouts process dask1 dask2] [--chunk 250]

For each run count (the total over the 30 combinations of Figs. 5-6) and layout, one fresh
process runs the study exactly as ``python -m runtime report homer --only robustness --runs N
[--workers W]`` computes it (:meth:`runtime.closed_loop.ClosedLoop.simulate_chunks`, chunks
kept on disk) and reports:

* wall time of the chunks (cluster start-up and compilation apart) and time per run;
* CPU time per run of the chunks, driver and workers together: on a shared machine wall times
  follow the load, CPU time much less so;
* the Dask overhead: wall and CPU time per run against the in-process run at the same run
  count (every layout uses both cores: in process one CasADi map over two threads, ``dask1``
  one worker with two map threads, ``dask2`` two single-threaded workers);
* peak resident memory of the driver and of the largest worker (flat in the run count when
  only the per-run outcomes are kept);
* whether the robustness table equals the in-process one bit for bit.

Timings only; nothing here asserts. The machine is shared: repeat for stable numbers.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

LAYOUTS = {"process": None, "dask1": 1, "dask2": 2}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _cluster_cpu_s(executor) -> float:
    """CPU seconds of this process and, on a cluster, of every worker process."""
    workers = executor.client.run(_cpu_s).values() if hasattr(executor, "client") else ()
    return _cpu_s() + sum(workers)


def one(runs: int, layout: str, chunk: int) -> dict:
    """One measurement in this process; a JSON-able dict."""
    from runtime.parallel import DaskExecutor, InProcess, Parallel
    from runtime.studies.homer import HomerStudy, robustness_grid, robustness_rows, robustness_run
    from runtime.studies.homer.robustness import runs_per_combination

    st, T = HomerStudy(), 0.04
    combos, _ = robustness_grid(quick=False)
    n = runs_per_combination(runs, combos, 0)
    traj = st.circle(st.value("robustness.circle_radius"), 1.0, T)
    st.loop.compiled_step()
    t0 = time.perf_counter()
    workers = LAYOUTS[layout]
    executor = InProcess() if workers is None else DaskExecutor(workers=workers, quiet=True, dashboard=False)
    startup = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp, Parallel(executor, folder=tmp, progress=False) as par:
        cpu0 = _cluster_cpu_s(executor)
        res = st.loop.simulate_chunks(st.start(traj), st.stack(traj), lambda i: robustness_run(st, combos, n, i, T),
                                      runs, Ts=T, parallel=par, name="robustness", chunk_size=chunk,
                                      workspace=0.1, saturation_time=1.0)
        cpu = _cluster_cpu_s(executor) - cpu0
        worker_mb = 0.0
        if workers is not None:
            peaks = executor.client.run(_peak_rss_mb)
            worker_mb = max(peaks.values())
    rows = robustness_rows(combos, n, res)
    digest = hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()[:16]
    return {"runs": runs, "layout": layout, "seconds": res.seconds, "cpu": cpu, "startup": startup,
            "driver_mb": _peak_rss_mb(), "worker_mb": worker_mb, "digest": digest,
            "diverged": sum(r["diverged"] for r in rows)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, nargs="+", default=[3000, 30000], help="total runs (multiples of 30)")
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=list(LAYOUTS))
    ap.add_argument("--chunk", type=int, default=250, help="runs per chunk")
    ap.add_argument("--json", type=Path, default=None, help="also write the measurements here")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # a single measurement (child)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(args.runs[0], args.layouts[0], args.chunk)))
        return 0

    print(f"{'runs':>7} {'layout':>8} {'chunks s':>9} {'ms/run':>7} {'vs process':>10} {'CPU ms/run':>10} "
          f"{'vs process':>10} {'start s':>7} {'driver MB':>9} {'worker MB':>9}  table")
    results = []
    for runs in args.runs:
        for layout in args.layouts:
            cmd = [sys.executable, __file__, "--one", "--runs", str(runs), "--layouts", layout,
                   "--chunk", str(args.chunk)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True)
            results.append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(_row(results[-1], results), flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


def _row(r: dict, done: list[dict]) -> str:
    base = next((b for b in done if b["runs"] == r["runs"] and b["layout"] == "process"), None)
    rel = lambda k: "" if base is None or r is base else f"{100 * (r[k] / base[k] - 1):+6.1f} %"  # noqa: E731
    same = "" if base is None or r is base else ("equal" if r["digest"] == base["digest"] else "DIFFERENT")
    return (f"{r['runs']:>7} {r['layout']:>8} {r['seconds']:9.1f} {1e3 * r['seconds'] / r['runs']:7.2f} "
            f"{rel('seconds'):>10} {1e3 * r['cpu'] / r['runs']:10.2f} {rel('cpu'):>10} {r['startup']:7.1f} "
            f"{r['driver_mb']:9.0f} {r['worker_mb'] or float('nan'):9.0f}  {same}")


if __name__ == "__main__":
    raise SystemExit(main())
