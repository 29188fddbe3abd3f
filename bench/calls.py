"""Per-call and per-sample cost of a generated function through the runtime, beside the floor.

    make bench                 (builds the shared libraries first)
    python bench/calls.py [--model leonard] [--function forward_dynamics] [--chains 6 12] [--samples 20000]

Per model and function, one table: the floor (the generated C called in a C loop,
``bench/c_floor.c``); the runtime's single call on the compiled library with p omitted, with the
same p vector every call, and with a new p every call (the parameter-domain check runs each
time); the runtime's call on CasADi's VM; a CasADi Function called with numpy; the runtime's
batch per sample on both backends; and, for the spatial chains of ``tests/models/chain.py``
(derived into a temporary folder and compiled as ``make lib`` does), ``pin.aba`` from Python on
one state. Every time is the best of many short timings, the single-call routes taking
turns, so that a shared machine's other processes count as little and as alike as they can.
Ratios and differences are against the floor; the last table holds the targets. Timings only;
nothing here asserts.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import itertools  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import timeit  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import runtime  # noqa: E402
from bench.scaling import c_floor, compile_all, derive_in_subprocess  # noqa: E402

DEFAULT = {"leonard": ["forward_dynamics"], "homer": ["forward_dynamics", "pd_control"], "whipple": ["forward_dynamics"]}
CHAINS = [6, 12]
TARGET_OVER_FLOOR, TARGET_HOMER_FD = 1e-6, 2e-6  # seconds: runtime call - floor; HOMER's forward dynamics per call


def best(fn, repeat: int, seconds: float = 0.0) -> float:
    """Seconds per call of ``fn``: the best of ``repeat`` timings of about ``seconds`` each (one call at least)."""
    number = max(1, int(seconds / (timeit.timeit(fn, number=3) / 3)))
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number


def best_in_turns(routes: dict[str, Callable[[], object]], rounds: int = 1000,
                  seconds: float = 3e-4) -> dict[str, float]:
    """Seconds per call of every route: timings of about ``seconds`` each, the routes in turn for
    ``rounds`` rounds, the best per route. Taking turns spreads every route over the whole
    measurement, so a phase when the machine's other processes share the core slows all alike."""
    timers = {name: timeit.Timer(fn) for name, fn in routes.items()}
    numbers = {name: max(1, int(seconds / (t.timeit(20) / 20))) for name, t in timers.items()}
    out = dict.fromkeys(routes, float("inf"))
    for _ in range(rounds):
        for name, t in timers.items():
            out[name] = min(out[name], t.timeit(numbers[name]) / numbers[name])
    return out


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


def call_routes(f, vals) -> dict[str, Callable[[], object]]:
    """The single-call routes of one function: p omitted, the same p, a new p every call (two valid
    vectors alternate: each call runs the domain check), a dict of one override."""
    if f.in_names[-1] != "p" or vals[-1].size == 0:  # no parameters (or none left: literals baked in)
        return {"runtime call": lambda: f(*vals)}
    sig, pa = vals[:-1], vals[-1]
    pb = pa.copy()
    pb[0] *= 1 + 1e-9  # still inside its domain: every shipped domain is open or closed at 0
    one = {f.model.param_names[0]: float(pa[0])}
    alternate = itertools.cycle([pa, pb]).__next__
    return {"runtime call, p omitted": lambda: f(*sig),
            "runtime call, the same p vector": lambda: f(*sig, p=pa),
            "runtime call, a new p every call": lambda: f(*sig, p=alternate()),
            "runtime call, p a dict of one override": lambda: f(*sig, p=one)}


def bench(folder: Path, fname: str, samples: int, exe: Path, pin_n: int | None = None) -> list[tuple[str, float]]:
    """(route, seconds per call or per sample) of ``fname`` of the model in ``folder``."""
    rng = np.random.default_rng(0)
    m_vm = runtime.load(folder.name, root=folder.parent, backend="casadi")
    vals = sample_inputs(m_vm, fname, rng)
    try:
        m_lib = runtime.load(folder.name, root=folder.parent, backend="lib")
    except runtime.GeneratedModelError:
        print(f"  ({folder.name}: no compiled library: run `make lib` for the compiled rows)")
        m_lib = None
    f_vm = m_vm.function(fname)
    routes = {} if m_lib is None else {f"{name} (compiled C)": fn
                                       for name, fn in call_routes(m_lib.function(fname), vals).items()}
    routes["runtime call, CasADi VM backend"] = lambda: f_vm(*vals)
    if pin_n is not None:
        routes["pin.aba from Python, one state"] = pin_aba(pin_n, vals)
    rows = list(best_in_turns(routes).items())
    rows.append(("CasADi Function called with numpy", best(lambda: f_vm.casadi(*vals), repeat=200)))
    stacked = [np.tile(v, (samples, 1)) for v in vals]
    if m_lib is not None:
        f_lib = m_lib.function(fname)
        rows.append((f"runtime batch per sample, compiled C (N={samples})", best(lambda: f_lib.batch(*stacked), 5) / samples))
        rows.insert(0, ("floor: generated C in a C loop",
                        c_floor(exe, folder / f"lib{m_lib.name}.so", fname, vals, 2000, 100)))
    rows.append((f"runtime batch per sample, CasADi VM (N={samples})", best(lambda: f_vm.batch(*stacked), 3) / samples))
    return rows


def pin_aba(n: int, vals: list[np.ndarray]) -> Callable[[], object]:
    """A ``pin.aba`` call on the n-link chain (the same links, built by the oracle) at the state ``vals``."""
    import pinocchio as pin

    from tests.oracles.pinocchio_chain import pinocchio_model

    model = pinocchio_model(n)
    data = model.createData()
    q, qd, tau = vals[:3]
    return lambda: pin.aba(model, data, q, qd, tau)


def derive_chains(sizes: list[int], out: Path) -> dict[int, Path]:
    """The chains derived and written into ``out`` (each in a fresh interpreter, so that this
    process times calls without SymPy's heap) and compiled (``make lib``); the ones that failed
    are left out with a message."""
    folders = {}
    for n in sizes:
        print(f"chain n={n}: deriving ...", file=sys.stderr, flush=True)
        r = derive_in_subprocess(n, out, timeout=600, memory_gb=6)
        if "failed" in r:
            print(f"  chain n={n}: {r['failed']}", file=sys.stderr)
        else:
            folders[n] = Path(r["folder"])
    if folders:
        print("compiling the chains (make lib) ...", file=sys.stderr, flush=True)
        compile_all(next(iter(folders.values())), timeout=600)
    return folders


def print_table(title: str, rows: list[tuple[str, float]]) -> float | None:
    floor = next((t for name, t in rows if name.startswith("floor")), None)
    print(f"\n### {title}\n")
    print("| route | per call | x floor | - floor |")
    print("|---|---:|---:|---:|")
    for name, t in rows:
        ratio = f"{t / floor:.1f}" if floor else "-"
        over = f"{(t - floor) * 1e6:+.3f} us" if floor and not name.startswith(("floor", "runtime batch")) else "-"
        print(f"| {name} | {t * 1e6:.3f} us | {ratio} | {over} |")
    return floor


def print_targets(results: dict[str, list[tuple[str, float]]]) -> None:
    print("\n### Targets (compiled C: runtime call - floor <= 1 us; HOMER's forward dynamics <= 2 us per call)\n")
    print("| target | measured | verdict |")
    print("|---|---:|---|")
    for title, rows in results.items():
        t = dict(rows)
        floor = t.get("floor: generated C in a C loop")
        calls = {name: v for name, v in t.items() if name.startswith("runtime call") and "compiled" in name
                 and "new p" not in name and "dict" not in name}
        if floor is None or not calls:
            print(f"| {title}: runtime call - floor <= 1 us | not measured (no library) | - |")
            continue
        worst = max(calls.values())
        print(f"| {title}: runtime call - floor <= 1 us (p omitted and the same p) | {(worst - floor) * 1e6:+.3f} us"
              f" | {'met' if worst - floor <= TARGET_OVER_FLOOR else 'missed'} |")
        if title == "homer.forward_dynamics":
            print(f"| homer.forward_dynamics per call <= 2 us (p omitted and the same p) | {worst * 1e6:.3f} us "
                  f"| {'met' if worst <= TARGET_HOMER_FD else 'missed'} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", help="model(s) (default: all generated)")
    ap.add_argument("--function", action="append", help="function(s) (default: per model)")
    ap.add_argument("--chains", type=int, nargs="*", default=CHAINS, help="chain sizes (none: skip the chains)")
    ap.add_argument("--samples", type=int, default=20000)
    args = ap.parse_args()
    models = args.model or [m for m in DEFAULT if (REPO / "generated" / m / "manifest.json").exists()]
    results: dict[str, list[tuple[str, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        exe = Path(tmp) / "c_floor"
        for mname in models:
            for fname in args.function or DEFAULT.get(mname, ["forward_dynamics"]):
                results[f"{mname}.{fname}"] = bench(REPO / "generated" / mname, fname, args.samples, exe)
        for n, folder in derive_chains(args.chains, Path(tmp)).items():
            results[f"chain n={n}.forward_dynamics"] = bench(folder, "forward_dynamics", args.samples, exe, n)
    for title, rows in results.items():
        print_table(title, rows)
    print("\nfloor: the generated C from C. runtime call: one Python call of the compiled library through "
          "preallocated buffers (inputs checked: shapes, NaN/Inf, parameter domains). A new p every call: two "
          "valid vectors alternate. pin.aba: Pinocchio's C++ ABA from Python (numpy -> Eigen included).")
    print_targets(results)


if __name__ == "__main__":
    main()
