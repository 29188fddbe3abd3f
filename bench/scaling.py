"""How derivation, generated code and calls scale with the number of links: the spatial chain
(``tests/models/chain.py``, literals baked in) beside Pinocchio.

    python bench/scaling.py [--sizes 2 5 10 15 20 25 30 40] [--timeout 300] [--samples 1000]
                            [--no-models]

Per size n, in a fresh process each (so wall time and peak RSS belong to one derivation):
the chain is built, derived and written into a temporary folder, under ``--timeout`` seconds
and ``--memory-limit`` GB of address space ("timeout" / "out of memory" otherwise). Then:

- the stage times of the derivation (``timings.json``, as ``python -m derive`` prints them);
- the SX instruction count of every emitted function, forward dynamics beside Pinocchio's ABA
  on SX (published figures: the PyPI wheel has no CasADi bindings) and the mass matrix beside
  n^2 and Pinocchio's CRBA on SX, inverse dynamics beside its RNEA (figures measured with
  casadi_kin_dyn, see ``PIN_CRBA_SX``);
- gcc -O3 time of all the model's generated C (each .c compiled on its own, 2 in parallel,
  then linked) and of forward_dynamics alone (its own C file when the emission writes one,
  else CasADi's C of that one function);
- forward dynamics per call: the generated C in a C loop (``bench/c_floor.c``), the runtime's
  single call on the compiled library (Python, buffers) and per sample in its batch; beside
  ``pin.aba`` from Python on one state (timeit, best of 5) and over N states in a Python loop.

The last table holds the project's targets, met or missed. Timings only; nothing here asserts.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import timeit  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

SIZES = [2, 5, 10, 15, 20, 25, 30, 40]
PIN_ABA_SX = {10: 4368, 25: 12143, 40: 19897}  # Pinocchio's ABA on CasADi SX, instructions (published)
# Pinocchio 2.6.20's CRBA and RNEA templated on casadi::SX (cmeel-casadi-kin-dyn 1.6.14, CasADi 3.6.3),
# for this chain written as a URDF, instructions after CSE; measured once outside this repository,
# since that package pins other Pinocchio and CasADi builds than the project's
PIN_CRBA_SX = {10: 1870, 25: 9739, 40: 23456}
PIN_RNEA_SX = {10: 2006, 25: 5410, 40: 8815}
CFLAGS = ["-O3", "-fPIC"]
TARGET_DERIVE_S, TARGET_DERIVE_GB, TARGET_MODELS_S, TARGET_COMPILE_S = 60.0, 1.0, 15.0, 60.0


# ---- the derivation, one process per size ----------------------------------------------
def worker(n: int, out: Path) -> None:
    """Build, derive and write chain n into ``out``; print a JSON line of times and peak RSS."""
    from derive.emit import write
    from derive.pipeline import derive
    from tests.models.chain import build

    t0 = time.perf_counter()
    md = build(n)
    t_build = time.perf_counter() - t0
    d = derive(md)
    d.timings = {"model description": t_build, **d.timings}
    folder = write(d, out)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"folder": str(folder), "timings": d.timings, "rss_mb": rss,
                      "seconds": time.perf_counter() - t0}))


def derive_in_subprocess(n: int, out: Path, timeout: float, memory_gb: float) -> dict:
    """The worker in a fresh interpreter: its result, or {"failed": why}."""
    def limit() -> None:
        cap = int(memory_gb * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    env = dict(os.environ, PYTHONHASHSEED="0")
    t0 = time.perf_counter()
    try:
        res = subprocess.run([sys.executable, __file__, "--worker", str(n), "--out", str(out)], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=timeout, preexec_fn=limit)
    except subprocess.TimeoutExpired:
        return {"failed": "timeout", "wall": timeout}
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        oom = "MemoryError" in res.stderr or "bad_alloc" in res.stderr
        last = res.stderr.strip().splitlines()[-1:] or [f"exit status {res.returncode}"]
        return {"failed": "out of memory" if oom else f"failed: {last[0][:80]}", "wall": wall}
    return {**json.loads(res.stdout.strip().splitlines()[-1]), "wall": wall}


def time_models_derive(timeout: float) -> float | str:
    """Wall seconds of ``python -m derive --force`` for the three shipped models (or why not)."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        try:
            res = subprocess.run([sys.executable, "-m", "derive", "--force", "--out", tmp, "leonard", "homer",
                                  "whipple"], cwd=REPO, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return "timeout"
        return time.perf_counter() - t0 if res.returncode == 0 else "failed"


# ---- generated code ------------------------------------------------------------------------
def instructions(folder: Path) -> dict[str, int]:
    import casadi as ca

    man = json.loads((folder / "manifest.json").read_text())
    return {e["name"]: ca.Function.load(str(folder / e["file"])).n_instructions() for e in man["functions"]}


def gcc(args: list[str], cwd: Path, timeout: float) -> None:
    subprocess.run(["gcc", *args], cwd=cwd, check=True, capture_output=True, timeout=timeout)


def compile_all(folder: Path, timeout: float) -> float:
    """``make lib`` on the model folder, as a user builds it: one object per function (in
    parallel on the machine's cores), linked into lib<model>.so with the stamp the runtime
    checks, so ``runtime.load(..., backend="lib")`` takes the library."""
    t0 = time.perf_counter()
    subprocess.run(["make", "-C", str(REPO), "--no-print-directory", "lib", f"GENERATED={folder.parent}"],
                   check=True, capture_output=True, timeout=timeout)
    return time.perf_counter() - t0


def compile_one(folder: Path, name: str, timeout: float) -> float:
    """gcc time of one function: its own C file when the emission writes one, else CasADi's C of it."""
    import casadi as ca

    with tempfile.TemporaryDirectory() as tmp:
        src = folder / f"{name}.c"
        if src.exists():
            shutil.copy(src, tmp)
            for h in folder.glob("*.h"):
                shutil.copy(h, tmp)
        else:
            cg = ca.CodeGenerator(f"{name}.c", {"casadi_real": "double", "casadi_int": "long long int"})
            cg.add(ca.Function.load(str(folder / f"{name}.casadi")))
            cg.generate(tmp + os.sep)
        t0 = time.perf_counter()
        gcc([*CFLAGS, "-shared", "-o", f"{name}.so", f"{name}.c", "-lm"], Path(tmp), timeout)
        return time.perf_counter() - t0


# ---- calls ------------------------------------------------------------------------------
def best(fn, number: int) -> float:
    fn()
    return min(timeit.repeat(fn, number=number, repeat=5)) / number


def c_floor(exe: Path, lib: Path, name: str, vals: list[np.ndarray], calls: int, repeats: int = 1) -> float:
    """Seconds per call of ``name`` in ``lib`` from a C loop (``bench/c_floor.c`` built as ``exe``): best of 3
    runs, each the best of ``repeats`` loops of ``calls`` calls."""
    if not exe.exists():
        subprocess.run(["gcc", "-O2", "-o", str(exe), str(REPO / "bench" / "c_floor.c"), "-ldl"], check=True)
    data = " ".join(f"{x:.17g}" for v in vals for x in np.ravel(v))
    runs = [subprocess.run([str(exe), str(lib), name, str(calls), str(repeats)], input=data, capture_output=True,
                           text=True, check=True) for _ in range(3)]
    return min(float(r.stdout.split()[0]) for r in runs) * 1e-9  # best of 3, as timeit's best of 5


def calls(folder: Path, n: int, samples: int, instructions: int, exe: Path) -> dict[str, float]:
    """Seconds per forward-dynamics call (or per sample) on every route."""
    import pinocchio as pin

    import runtime
    from tests.oracles.pinocchio_chain import pinocchio_model

    rng = np.random.default_rng(0)
    q, qd, tau = rng.uniform(-np.pi, np.pi, n), rng.normal(size=n), rng.normal(size=n)
    Q, QD, TAU = rng.uniform(-np.pi, np.pi, (samples, n)), rng.normal(size=(samples, n)), rng.normal(size=(samples, n))
    model = runtime.load(folder.name, root=folder.parent, backend="lib")
    fd = model.forward_dynamics
    number = max(20, int(2e6 / instructions))  # about 10 ms per timing at ~5 ns per instruction
    out = {"C loop": c_floor(exe, folder / f"lib{model.name}.so", "forward_dynamics", [q, qd, tau, model.params],
                             50 * number),
           "runtime call": best(lambda: fd(q, qd, tau), number),
           "runtime batch": best(lambda: fd.batch(Q, QD, TAU), 1) / samples}
    pm = pinocchio_model(n)
    data = pm.createData()
    out["pin.aba call"] = best(lambda: pin.aba(pm, data, q, qd, tau), number)

    def loop() -> None:
        for k in range(samples):
            pin.aba(pm, data, Q[k], QD[k], TAU[k])

    out["pin.aba loop"] = best(loop, 1) / samples
    return out


# ---- printing ---------------------------------------------------------------------------
def table(title: str, headers: list[str], rows: list[list]) -> None:
    print(f"\n### {title}\n")
    print("| " + " | ".join(headers) + " |")
    print("|" + "|".join("---" if k == 0 else "---:" for k in range(len(headers))) + "|")
    for r in rows:
        print("| " + " | ".join(str(c) for c in r) + " |")


def fmt(x, spec: str = ".2f") -> str:
    return x if isinstance(x, str) else "-" if x is None else format(x, spec)


def us(x) -> str:
    return fmt(None if x is None else x * 1e6, ".2f")


def print_tables(res: dict[int, dict], models_s: float | str | None, samples: int) -> None:
    ok = {n: r for n, r in res.items() if "failed" not in r}
    table("Derivation (one process per size: wall time with the imports, peak RSS of that process)",
          ["n", "wall s", "peak RSS MB", "status"],
          [[n, fmt(r["wall"], ".1f"), fmt(r.get("rss_mb"), ".0f"), r.get("failed", "ok")] for n, r in res.items()])
    stages = list(dict.fromkeys(k for r in ok.values() for k in r["timings"]))
    if stages:
        table("Derivation stages, s", ["stage", *(f"n={n}" for n in ok)],
              [[s, *(fmt(r["timings"].get(s)) for r in ok.values())] for s in stages])
    funcs = list(dict.fromkeys(k for r in ok.values() for k in r["instructions"]))
    if funcs:
        table("SX instructions of every emitted function", ["function", *(f"n={n}" for n in ok)],
              [[f, *(fmt(r["instructions"].get(f), "d") for r in ok.values())] for f in funcs])
        table("Forward dynamics against Pinocchio's ABA on SX (published figures at 10, 25, 40 links)",
              ["n", "forward_dynamics", "Pinocchio ABA", "ours / ABA"],
              [[n, r["instructions"]["forward_dynamics"], PIN_ABA_SX.get(n, "-"),
                fmt(r["instructions"]["forward_dynamics"] / PIN_ABA_SX[n] if n in PIN_ABA_SX else None)]
               for n, r in ok.items()])
        rows = []
        for n, r in ok.items():
            ins = r["instructions"]
            rows.append([n, ins["mass_matrix"], PIN_CRBA_SX.get(n, "-"), fmt(ins["mass_matrix"] / n**2, ".0f"),
                         fmt(ins.get("inverse_dynamics"), "d"), PIN_RNEA_SX.get(n, "-"),
                         fmt(ins.get("generalized_gravity"), "d")])
        table("Mass matrix beside Pinocchio's CRBA on SX (M / n^2 flat: CRBA's growth on a chain); inverse "
              "dynamics beside its RNEA; generalized gravity",
              ["n", "mass_matrix", "Pinocchio CRBA", "M / n^2", "inverse_dynamics", "Pinocchio RNEA",
               "generalized_gravity"], rows)
    table("gcc -O3 -fPIC, wall s (all of the model's C: `make lib`, one object per function in parallel, then linked)",
          ["n", "all C files", "files", "forward_dynamics alone"],
          [[n, fmt(r.get("compile_all")), r.get("c_files", "-"), fmt(r.get("compile_fd"))] for n, r in ok.items()])
    table(f"Forward dynamics per call, us (batch and loop: per sample over N = {samples} states)",
          ["n", "C loop (floor)", "runtime call (lib)", "runtime batch (lib)", "pin.aba call (Python)",
           "pin.aba Python loop", "runtime call / pin.aba"],
          [[n, us(c.get("C loop")), us(c.get("runtime call")), us(c.get("runtime batch")), us(c.get("pin.aba call")),
            us(c.get("pin.aba loop")),
            fmt(c["runtime call"] / c["pin.aba call"] if "runtime call" in c else None)]
           for n, c in ((n, r.get("calls", {})) for n, r in ok.items())])
    print("\nC loop: the generated C called from C (bench/c_floor.c). runtime call: one Python call through "
          "preallocated buffers into the compiled library. pin.aba call: one Python call of Pinocchio's C++ ABA "
          "(numpy -> Eigen conversion included), best of 5 on one state. pin.aba Python loop: the same over N "
          "distinct states, Python loop and row indexing included.")
    print_targets(res, models_s)


def verdict(met: bool | None) -> str:
    return "not measured" if met is None else "met" if met else "missed"


def print_targets(res: dict[int, dict], models_s: float | str | None) -> None:
    rows = []
    r40 = res.get(40)
    if r40 is None:
        rows.append(["40-link derive <= 60 s and <= 1 GB", "not run", verdict(None)])
    elif "failed" in r40:
        rows.append(["40-link derive <= 60 s and <= 1 GB", f"{r40['failed']} ({r40['wall']:.0f} s)", verdict(False)])
    else:
        rows.append(["40-link derive <= 60 s and <= 1 GB", f"{r40['wall']:.1f} s, {r40['rss_mb']:.0f} MB",
                     verdict(r40["wall"] <= TARGET_DERIVE_S and r40["rss_mb"] <= TARGET_DERIVE_GB * 1024)])
    if models_s is None:
        rows.append(["Leonard+HOMER+Whipple derive <= 15 s", "not run (--no-models)", verdict(None)])
    else:
        rows.append(["Leonard+HOMER+Whipple derive <= 15 s", fmt(models_s, ".1f") + ("" if isinstance(models_s, str)
                     else " s"), verdict(not isinstance(models_s, str) and models_s <= TARGET_MODELS_S)])
    for n in sorted(PIN_ABA_SX):
        r = res.get(n)
        what = f"forward-dynamics instructions <= Pinocchio ABA's at n={n} ({PIN_ABA_SX[n]})"
        if r is None or "failed" in r:
            rows.append([what, "not run" if r is None else f"derivation: {r['failed']}", verdict(None)])
        else:
            fd = r["instructions"]["forward_dynamics"]
            rows.append([what, fd, verdict(fd <= PIN_ABA_SX[n])])
    ok = {n: r for n, r in res.items() if "failed" not in r}
    for n in sorted(PIN_CRBA_SX):
        r = ok.get(n)
        what = f"mass-matrix instructions <= Pinocchio CRBA's at n={n} ({PIN_CRBA_SX[n]})"
        if r is None:
            rows.append([what, "not run", verdict(None)])
        else:
            rows.append([what, r["instructions"]["mass_matrix"], verdict(r["instructions"]["mass_matrix"]
                                                                          <= PIN_CRBA_SX[n])])
    timed = {n: r["calls"] for n, r in ok.items() if "runtime call" in r.get("calls", {})}
    slower = [n for n, c in timed.items() if c["runtime call"] >= c["pin.aba call"]]
    rows.append(["compiled forward dynamics per call (runtime, lib) faster than pin.aba at every n",
                 f"slower at n = {slower}" if slower else f"faster at n = {sorted(timed)}",
                 verdict(not slower if timed and len(timed) == len(res) else False if slower else None)])
    floor_slower = [n for n, c in timed.items() if c["C loop"] >= c["pin.aba call"]]
    rows.append(["  the same, generated C in a C loop against pin.aba from Python (no Python on our side)",
                 f"slower at n = {floor_slower}" if floor_slower else f"faster at n = {sorted(timed)}",
                 verdict(not floor_slower if timed and len(timed) == len(res) else False if floor_slower else None)])
    c40 = ok.get(40, {}).get("compile_all")
    rows.append(["40-link generated C compiles in < 60 s", fmt(c40, ".1f") if c40 is not None else
                 ("not run" if 40 not in res else "no C (derivation did not finish)"),
                 verdict(None if c40 is None and 40 not in res else c40 is not None and c40 < TARGET_COMPILE_S)])
    table("Targets", ["target", "measured", "verdict"], rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=SIZES, help="numbers of links")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per derivation (and per compilation)")
    ap.add_argument("--memory-limit", type=float, default=6.0, help="GB of address space per derivation")
    ap.add_argument("--samples", type=int, default=1000, help="states per batch and per Pinocchio loop")
    ap.add_argument("--no-models", action="store_true", help="skip timing the shipped models' derivation")
    ap.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker is not None:
        worker(args.worker, args.out)
        return
    res: dict[int, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            print(f"chain n={n}: deriving ...", file=sys.stderr, flush=True)
            r = res[n] = derive_in_subprocess(n, Path(tmp), args.timeout, args.memory_limit)
            if "failed" in r:
                continue
            folder = Path(r["folder"])
            r["instructions"] = instructions(folder)
            r["c_files"] = len(list(folder.glob("*.c")))
            try:
                r["compile_all"] = compile_all(folder, args.timeout)
                r["compile_fd"] = compile_one(folder, "forward_dynamics", args.timeout)
            except subprocess.TimeoutExpired:
                r["compile_all"] = r.get("compile_all", "timeout")
                r["compile_fd"] = "timeout"
            if isinstance(r["compile_all"], float):
                r["calls"] = calls(folder, n, args.samples, r["instructions"]["forward_dynamics"],
                                   Path(tmp) / "c_floor")
        models_s = None if args.no_models else time_models_derive(args.timeout)
    print_tables(res, models_s, args.samples)


if __name__ == "__main__":
    main()
