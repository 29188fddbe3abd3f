"""Per-call and per-sample cost of a generated function, every route side by side.

    make bench                 (builds the shared libraries first)
    python bench/calls.py [--model leonard] [--function forward_dynamics] [--samples 20000]

Routes: a CasADi Function called with numpy arrays, the runtime's call
path (buffers) on the CasADi VM and on the compiled library, the runtime's batch (map) on
both, and the floor: the generated C called in a C loop. Ratios are against the floor.
Timings only; nothing here asserts.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import timeit  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import runtime  # noqa: E402

DEFAULT = {"leonard": ["forward_dynamics"], "homer": ["forward_dynamics", "pd_control"], "whipple": ["forward_dynamics"]}


def per_call(fn, number: int) -> float:
    fn()
    return min(timeit.repeat(fn, number=number, repeat=5)) / number


def sample_inputs(model, fname: str, rng) -> list[np.ndarray]:
    f = model.function(fname)
    vals = []
    for name, shape in zip(f.in_names, f.in_shapes):
        if name == "p":
            vals.append(model.params.copy())
        elif name.startswith("K"):
            vals.append(np.full(shape[0], 5.0))
        else:
            vals.append(rng.normal(scale=0.3, size=shape[0]))
    if "qd" in f.in_names and "constraint_matrix" in model.functions:  # put qd on the constraint manifold
        q, qd = vals[f.in_names.index("q")], vals[f.in_names.index("qd")]
        A = model.constraint_matrix(q)
        qd -= np.linalg.pinv(A) @ (A @ qd)
    return vals


def c_floor(model, fname: str, vals, calls: int) -> float | None:
    lib = model.folder / f"lib{model.name}.so"
    if not lib.exists():
        return None
    exe = Path(tempfile.gettempdir()) / "eomc_c_floor"
    subprocess.run(["gcc", "-O2", "-o", str(exe), str(REPO / "bench" / "c_floor.c"), "-ldl"], check=True)
    data = " ".join(f"{x:.17g}" for v in vals for x in np.ravel(v))
    out = subprocess.run([str(exe), str(lib), fname, str(calls)], input=data, capture_output=True, text=True,
                         check=True)
    return float(out.stdout.split()[0]) * 1e-9


def domain_check_rows(f, vals) -> list[tuple[str, float, float]]:
    """Two calls with the same full parameter vector against two that alternate between two
    valid vectors, so every call of the second pair runs the parameter-domain check."""
    if f.in_names[-1] != "p":
        return []
    sig, pa = vals[:-1], vals[-1]
    pb = pa.copy()
    pb[f.model.param_names.index(f.model.param_names[0])] *= 1 + 1e-9  # still inside its domain
    same = per_call(lambda: (f(*sig, pa), f(*sig, pa)), 10000) / 2
    changed = per_call(lambda: (f(*sig, pa), f(*sig, pb)), 10000) / 2
    return [("  same p every call (domain check skipped)", same, same),
            ("  p changed every call (domain check runs)", changed, changed)]


def bench(model_name: str, fname: str, samples: int) -> list[tuple[str, float, float]]:
    rng = np.random.default_rng(0)
    rows = []
    m_vm = runtime.load(model_name, backend="casadi")
    vals = sample_inputs(m_vm, fname, rng)
    f_vm = m_vm.function(fname)
    t = per_call(lambda: f_vm.casadi(*vals), 5000)
    rows.append(("CasADi Function called with numpy", t, t))
    t = per_call(lambda: f_vm(*vals), 20000)
    rows.append(("runtime call (buffers, CasADi VM)", t, t))
    rows += domain_check_rows(f_vm, vals)
    stacked = [np.tile(v, (samples, 1)) for v in vals]
    t = per_call(lambda: f_vm.batch(*stacked), 3) / samples
    rows.append((f"runtime batch, CasADi VM (N={samples})", float("nan"), t))
    try:
        m_lib = runtime.load(model_name, backend="lib")
    except runtime.GeneratedModelError:
        print("  (no compiled library: run `make lib` for the compiled rows)")
        return rows
    f_lib = m_lib.function(fname)
    t = per_call(lambda: f_lib(*vals), 20000)
    rows.append(("runtime call (buffers, compiled C)", t, t))
    rows += domain_check_rows(f_lib, vals)
    if f_lib.in_names[-1] == "p":
        t = per_call(lambda: f_lib(*vals[:-1]), 20000)
        rows.append(("  same, p omitted (defaults)", t, t))
    t = per_call(lambda: f_lib.batch(*stacked), 3) / samples
    rows.append((f"runtime batch, compiled C (N={samples})", float("nan"), t))
    floor = c_floor(m_lib, fname, vals, 200000)
    if floor is not None:
        rows.append(("floor: generated C in a C loop", floor, floor))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", help="model(s) (default: all generated)")
    ap.add_argument("--function", action="append", help="function(s) (default: per model)")
    ap.add_argument("--samples", type=int, default=20000)
    args = ap.parse_args()
    models = args.model or [m for m in DEFAULT if (REPO / "generated" / m / "manifest.json").exists()]
    for mname in models:
        for fname in args.function or DEFAULT.get(mname, ["forward_dynamics"]):
            rows = bench(mname, fname, args.samples)
            floor = next((r[2] for r in rows if r[0].startswith("floor")), None)
            print(f"\n{mname}.{fname}")
            print(f"  {'route':44s} {'per call':>12s} {'per sample':>12s} {'x floor':>9s}")
            for name, call, sample in rows:
                ratio = f"{sample / floor:9.1f}" if floor else "        -"
                c = "           -" if np.isnan(call) else f"{call * 1e6:9.3f} us"
                print(f"  {name:44s} {c} {sample * 1e6:9.3f} us {ratio}")


if __name__ == "__main__":
    main()
