"""The robots people already have: example-robot-data's URDFs through the compiler, beside Pinocchio.

    python bench/robots.py [--robots ur5 panda solo12 talos_reduced] [--samples 1000] [--states 20]
                           [--timeout 600]

Per robot, in one run:

- derive time: ``python -m derive ROBOT.urdf --name ROBOT --out TMP`` (wall, a fresh process,
  imports included), then ``make lib`` on it (wall);
- errors against Pinocchio (``buildModelFromUrdf``) at ``--states`` random states within the
  joint limits: the largest relative error of the mass matrix (``pin.crba``), and of the forward
  dynamics (``pin.aba``) divided by ``cond(M)`` (what round-off allows; both in units of eps);
- forward dynamics per sample in one batch of ``--samples`` states (the runtime's ``batch``) on
  the compiled library and on the CasADi VM (the serialized functions), beside ``pin.aba`` per
  call from Python on one state (timeit, best of 5);
- the targets: derive <= 60 s, batch per sample (library) <= ``pin.aba`` per call.

Floating-base robots (solo12, and Talos from ``talos_reduced.urdf`` with all its 32 joints) are
derived with ``--floating`` and compared with ``buildModelFromUrdf(path, JointModelFreeFlyer())``
(random unit quaternions, the base unactuated).
Timings only; nothing here asserts.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from scaling import best, compile_all, fmt, table, us, verdict  # noqa: E402

from tests.models.example_robots import robot_file  # noqa: E402

EPS = float(np.finfo(float).eps)
TARGET_DERIVE_S = 60.0


@dataclass(frozen=True)
class Robot:
    """A robot of example-robot-data: its URDF (path inside the package), on a free flyer or not, and
    why it is skipped, if it is."""

    urdf: str
    floating: bool = False
    skip: str = ""


ROBOTS = {
    "ur5": Robot("ur_description/urdf/ur5_robot.urdf"),
    "panda": Robot("panda_description/urdf/panda.urdf"),
    "solo12": Robot("solo_description/robots/solo12.urdf", floating=True),
    "talos_reduced": Robot("talos_data/robots/talos_reduced.urdf", floating=True),
}


def derive_robot(name: str, path: Path, out: Path, timeout: float, floating: bool = False) -> float | str:
    """Wall seconds of ``python -m derive`` on the URDF (or why it failed)."""
    t0 = time.perf_counter()
    try:
        res = subprocess.run([sys.executable, "-m", "derive", str(path), "--name", name, "--mimic", "independent",
                              "--out", str(out), *(["--floating"] if floating else [])],
                             cwd=REPO, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout"
    if res.returncode != 0:
        return "failed: " + (res.stderr.strip().splitlines() or ["?"])[-1]
    return time.perf_counter() - t0


def states(pmodel, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random positions within the joint limits (clipped to +-3; unit quaternions), speeds and efforts
    (none on a free flyer)."""
    lo, hi = np.maximum(pmodel.lowerPositionLimit, -3), np.minimum(pmodel.upperPositionLimit, 3)
    Q = rng.uniform(lo, hi, (count, pmodel.nq))
    TAU = rng.normal(size=(count, pmodel.nv))
    if pmodel.nq != pmodel.nv:  # a free flyer first: normalize its quaternion, leave the base unactuated
        Q[:, 3:7] = rng.normal(size=(count, 4))
        Q[:, 3:7] /= np.linalg.norm(Q[:, 3:7], axis=1, keepdims=True)
        TAU[:, :6] = 0.0
    return Q, rng.normal(size=(count, pmodel.nv)), TAU


def efforts(pmodel, tau: np.ndarray) -> np.ndarray:
    """Our input: the actuated joints' efforts (a free flyer's six entries dropped)."""
    return tau[..., 6:] if pmodel.nq != pmodel.nv else tau


def errors(ours, pmodel, count: int) -> dict[str, float]:
    """Largest relative error of M, and of qdd over cond(M), against Pinocchio, in units of eps."""
    import pinocchio as pin

    data = pmodel.createData()
    e_m, e_fd = 0.0, 0.0
    for q, v, tau in zip(*states(pmodel, count, np.random.default_rng(1))):
        M = pin.crba(pmodel, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        e_m = max(e_m, np.linalg.norm(ours.mass_matrix(q) - M) / np.linalg.norm(M))
        qdd = pin.aba(pmodel, data, q, v, tau)
        rel = np.linalg.norm(ours.forward_dynamics(q, v, efforts(pmodel, tau)) - qdd) / max(np.linalg.norm(qdd), 1.0)
        e_fd = max(e_fd, rel / np.linalg.cond(M))
    return {"M": e_m / EPS, "fd/cond": e_fd / EPS}


def timings(folder: Path, name: str, pmodel, samples: int) -> dict[str, float]:
    """Seconds per sample of the batched forward dynamics (library, CasADi VM) and per pin.aba call."""
    import pinocchio as pin

    import runtime

    Q, QD, TAU = states(pmodel, samples, np.random.default_rng(2))
    out = {}
    for backend in ("lib", "casadi"):
        fd = runtime.load(name, root=folder, backend=backend).forward_dynamics
        U = efforts(pmodel, TAU)
        out[f"batch ({backend})"] = best(lambda fd=fd, U=U: fd.batch(Q, QD, U), 1) / samples
    data = pmodel.createData()
    q, v, tau = Q[0], QD[0], TAU[0]
    out["pin.aba call"] = best(lambda: pin.aba(pmodel, data, q, v, tau), 2000)
    return out


def run(name: str, robot: Robot, out: Path, args) -> dict:
    """Everything measured for one robot (or the reason it was skipped or failed)."""
    import pinocchio as pin

    import runtime

    if robot.skip:
        print(f"{name}: skipped ({robot.skip})", file=sys.stderr, flush=True)
        return {"skipped": robot.skip}
    path = robot_file(robot.urdf)
    print(f"{name}: deriving {path.name} ...", file=sys.stderr, flush=True)
    r: dict = {"derive": derive_robot(name, path, out, args.timeout, robot.floating)}
    if isinstance(r["derive"], str):
        return r
    r["lib"] = compile_all(out / name, args.timeout)
    pmodel = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer()) if robot.floating else \
        pin.buildModelFromUrdf(str(path))
    r["nv"] = pmodel.nv
    r["errors"] = errors(runtime.load(name, root=out, backend="lib"), pmodel, args.states)
    r["calls"] = timings(out, name, pmodel, args.samples)
    return r


def print_tables(res: dict[str, dict], samples: int) -> None:
    done = {n: r for n, r in res.items() if "calls" in r}
    for n, r in res.items():
        if "skipped" in r:
            print(f"\n{n}: skipped: {r['skipped']}")
        elif "calls" not in r:
            print(f"\n{n}: derivation {r['derive']}")
    table("Derivation (wall s: python -m derive ROBOT.urdf in a fresh process; make lib)",
          ["robot", "nv", "derive", "make lib"],
          [[n, r["nv"], fmt(r["derive"], ".1f"), fmt(r["lib"], ".1f")] for n, r in done.items()])
    table("Errors against Pinocchio (largest over the states, units of eps)",
          ["robot", "M relative (crba)", "qdd relative / cond(M) (aba)"],
          [[n, fmt(r["errors"]["M"], ".1f"), fmt(r["errors"]["fd/cond"], ".2f")] for n, r in done.items()])
    table(f"Forward dynamics, us (batch: per sample over N = {samples} states)",
          ["robot", "batch (lib)", "batch (CasADi VM)", "pin.aba call (Python)"],
          [[n, us(r["calls"]["batch (lib)"]), us(r["calls"]["batch (casadi)"]), us(r["calls"]["pin.aba call"])]
           for n, r in done.items()])
    rows = []
    for n, r in res.items():
        if "skipped" in r:
            rows += [[f"{n}: derive <= 60 s", "skipped", verdict(None)],
                     [f"{n}: batch per sample (lib) <= pin.aba per call", "skipped", verdict(None)]]
            continue
        d = r["derive"]
        rows.append([f"{n}: derive <= 60 s", fmt(d, ".1f") + ("" if isinstance(d, str) else " s"),
                     verdict(not isinstance(d, str) and d <= TARGET_DERIVE_S)])
        if "calls" in r:
            c = r["calls"]
            rows.append([f"{n}: batch per sample (lib) <= pin.aba per call",
                         f"{us(c['batch (lib)'])} vs {us(c['pin.aba call'])} us",
                         verdict(c["batch (lib)"] <= c["pin.aba call"])])
    table("Targets", ["target", "measured", "verdict"], rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=list(ROBOTS), help="robots to run")
    ap.add_argument("--samples", type=int, default=1000, help="states per batch")
    ap.add_argument("--states", type=int, default=20, help="random states of the comparison with Pinocchio")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per derivation and per compilation")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        res = {n: run(n, ROBOTS[n], Path(tmp), args) for n in args.robots}
    print_tables(res, args.samples)


if __name__ == "__main__":
    main()
