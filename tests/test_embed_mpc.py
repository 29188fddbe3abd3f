"""The exported C controller (runtime.mpc_export) takes the Python controller's steps.

* examples/embed_mpc (built with -Wall -Werror): Leonard's 3.5 m lane change closed loop in C
  against the generated model; the trajectory, statuses and OSQP iterations equal those of
  ``runtime.mpc`` on the same settings and warm start.
* The generic replay tool of an export feeds the Python run's states and references to
  ``mpc_step``: HOMER's circle with the voltage rows, the infeasible and the max-iterations
  cases (fallbacks and statuses as in Python), a rejected non-finite input; no heap
  allocation inside ``mpc_step`` (every allocator counted through ``-Wl,--wrap``) and none
  referenced by the controller library at all (``nm``); a build that allocates on purpose
  proves both checks fail.

Rounding tolerance. Both sides run OSQP's same iterations (asserted: equal status and
iteration count at every step), so only rounding separates them: the same operations in
another order (CasADi's virtual machine against its generated C, numpy against C loops).
Each ADMM iteration solves OSQP's KKT system K = [[P_h + sigma I, A_h^T], [A_h, -diag(1/rho)]]
of the equilibrated problem by an LDL^T factorization, whose backward error is at most
``n eps`` relative (``n`` its dimension; Higham's ``gamma_n``), hence a forward error of at
most ``kappa(K) n eps`` relative; the iteration is nonexpansive, so these add up at most
linearly over the step's iterations. The inputs must agree to ``iterations kappa(K) n eps``
of their scale (1e-10 to 3e-7 of it in these tests, where OSQP's eps would allow volts;
they differ by 50 to 1e4 times less). The lane change also holds them to half the digits of
a double.
States: each period the plant moves by at most ``|B|_inf`` times the input difference (``B``
the stage input matrices), summed over the run.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import runtime
from runtime import trajectories as tr
from runtime.mpc import LTVMPC, MPCSettings, rk4_step, run_closed_loop, status_name
from runtime.mpc_export import export_c
from runtime.studies import mpc as S
from runtime.studies.homer.setup import LIMITS
from tests.toolchain import needs_c

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "embed_mpc"
CFLAGS = "-O2 -std=c99 -Wall -Werror"
# replay tools: -O0 compiles in half the time and does the same IEEE arithmetic (SSE2, no
# contraction into FMA, no reassociation), so the comparison does not depend on it
REPLAY_CFLAGS = "-O0 -std=c99 -Wall -Werror"
HORIZON, STEPS = 50, 60  # the lane change runs from 2 s to 5 s; 60 steps = 12 s
pytestmark = needs_c


def rounding_tolerance(mpc: LTVMPC, iterations: int, scale: float) -> float:
    """``|u_C - u_Python|`` bound for steps of at most ``iterations`` OSQP iterations on inputs of
    size ``scale`` (module docstring), from OSQP's KKT matrix of the set-up problem."""
    Ph, Ah = mpc._Ph.toarray(), mpc._Ah.toarray()
    Ph = np.triu(Ph) + np.triu(Ph, 1).T  # OSQP holds the upper triangle
    opts = {"rho": 0.1, "sigma": 1e-6, **mpc.settings.osqp_options}
    rho = np.where(np.isclose(mpc._lh, mpc._uh), 1e3, 1.0) * opts["rho"]  # OSQP's equality rows
    K = np.block([[Ph + opts["sigma"] * np.eye(Ph.shape[0]), Ah.T], [Ah, -np.diag(1.0 / rho)]])
    return max(iterations, 1) * np.linalg.cond(K) * K.shape[0] * np.finfo(float).eps * scale


def stage_input_gain(mpc: LTVMPC) -> float:
    """``|B|_inf`` over the horizon's stages: how far one period moves the state per unit input."""
    return float(np.abs(mpc.current_stage_data().B).sum(axis=2).max())


def _build(folder: Path, target: str = "mpc_replay", cppflags: str = "") -> Path:
    res = subprocess.run(["make", "-s", "-C", str(folder), f"CFLAGS={REPLAY_CFLAGS}",
                          f"CPPFLAGS={cppflags}", target], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return folder / target


# --------------------------------------------------------------------------- lane change


@pytest.fixture(scope="module")
def leonard():
    return runtime.load("leonard")


@pytest.fixture(scope="module")
def lane_change(tmp_path_factory, leonard):
    """The example's C run and the Python run of the same controller."""
    build = tmp_path_factory.mktemp("embed_mpc")
    out = build / "lane_change"
    res = subprocess.run(["make", "-s", "-C", str(EXAMPLE), f"PY={sys.executable}",
                          f"BUILD={build}", f"OUT={out}", f"HORIZON={HORIZON}",
                          f"STEPS={STEPS}", f"CFLAGS={CFLAGS}", "build"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "warning" not in res.stderr, res.stderr
    run = subprocess.run([str(out)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.strip().splitlines()
    ref = S.leonard_reference(leonard, "lane_change", STEPS + HORIZON + 1)
    mpc = S.leonard_mpc(leonard, HORIZON, jit=False)
    plant = rk4_step(S.leonard_dynamics(leonard), S.LEONARD_TS, 10)
    py = run_closed_loop(mpc, plant, ref.x[0], STEPS, ref.x, ref.u)
    return lines, py, mpc, ref, build


def test_example_prints_trajectory_and_one_json_line(lane_change):
    lines, py, _, ref, _ = lane_change
    assert len(lines) == STEPS + 2 and all(l.startswith("step ") for l in lines[:-1])
    summary = json.loads(lines[-1])
    assert list(summary) == ["median_us", "p99_us", "max_cross_track_m", "steps"]
    assert summary["steps"] == STEPS
    assert 0 < summary["median_us"] <= summary["p99_us"]
    assert summary["max_cross_track_m"] == pytest.approx(
        np.abs(S.cross_track(py.x, ref)).max(), abs=1e-6)


def test_example_matches_python_controller(lane_change):
    lines, py, mpc, ref, _ = lane_change
    rows = [l.split() for l in lines[:-1]]
    z = np.array([[float(v) for v in r[3:8]] for r in rows])
    u = np.array([[float(v) for v in r[8:10]] for r in rows[:-1]])
    assert [r[10] for r in rows[:-1]] == py.status
    assert [int(r[11]) for r in rows[:-1]] == py.extra["iterations"].tolist()  # the same OSQP path
    assert not py.fallback.any() and all(r[12] == "0" for r in rows[:-1])
    tol_u = rounding_tolerance(mpc, int(py.extra["iterations"].max()), np.abs(py.u).max())
    assert tol_u < 1e-6 * np.abs(py.u).max()  # rounding, not OSQP's eps (volts against +-24 V)
    np.testing.assert_allclose(u, py.u, rtol=0, atol=tol_u)
    np.testing.assert_allclose(z, py.x, rtol=0, atol=tol_u * stage_input_gain(mpc) * STEPS)
    # and to half the digits of a double, of each signal's scale (tighter here than the bound)
    half = np.sqrt(np.finfo(float).eps)
    assert np.all(np.abs(u - py.u) <= half * np.abs(py.u).max(axis=0))
    assert np.all(np.abs(z - py.x) <= half * np.maximum(np.abs(py.x).max(axis=0), 1.0))
    # the lane change really happened in C: the car ends 3.5 m over, on the reference
    ct = np.array([float(r[13]) for r in rows[:-1]])
    assert abs(z[-1, 2] - ref.x[STEPS, 2]) < 0.01 and np.abs(ct).max() > 0.01


# --------------------------------------------------------------------------- replay


def _replay(mpc: LTVMPC, folder: Path, X: np.ndarray, xr: np.ndarray, ur: np.ndarray,
            bad_step: int | None = None) -> tuple[np.ndarray, list[list[str]], int]:
    """Export ``mpc`` (set up at step 0's data), replay the states, parse the output."""
    horizon = mpc.layout.N
    mpc.setup(X[0], xr[:horizon + 1], ur[:horizon])
    export_c(mpc, folder)
    tool = _build(folder)
    lines = []
    for k in range(X.shape[0]):
        row = np.concatenate([X[k], xr[k:k + horizon + 1].ravel(), ur[k:k + horizon].ravel()])
        if k == bad_step:
            row = row.copy()
            row[mpc.layout.nx + 3] = np.nan
        lines.append(" ".join(repr(float(v)) for v in row))
    res = subprocess.run([str(tool)], input="\n".join(lines) + "\n", capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    out = [l.split() for l in res.stdout.strip().splitlines()]
    assert out[-2] == ["steps", str(X.shape[0])]
    assert out[-1][0] == "allocations"
    nu = mpc.layout.nu
    u = np.array([[float(v) for v in r[:nu]] for r in out[:-2]])
    return u, [r[nu:] for r in out[:-2]], int(out[-1][1])


def _python_steps(make_mpc, X, xr, ur):
    """Inputs, statuses, iterations, fallback flags of a fresh controller on the states X."""
    mpc = make_mpc()
    horizon = mpc.layout.N
    u, info = [], []
    for k in range(X.shape[0]):
        u.append(mpc.step(X[k], xr[k:k + horizon + 1], ur[k:k + horizon]))
        info.append((mpc.last_status, mpc.last_iterations, int(mpc.last_fallback)))
    return np.array(u), info


def _assert_same_steps(u_c, info_c, u_py, info_py, mpc: LTVMPC | None):
    """Same statuses, iterations and fallbacks; inputs equal to rounding (exactly without ``mpc``)."""
    assert [(int(r[1]), int(r[2]), int(r[3])) for r in info_c] == info_py
    assert [int(r[0]) for r in info_c] == [f for _, _, f in info_py]  # return: 1 = fallback
    tol_u = 0.0 if mpc is None else rounding_tolerance(mpc, max(i for _, i, _ in info_py), np.abs(u_py).max())
    np.testing.assert_allclose(u_c, u_py, rtol=0, atol=tol_u)


def test_homer_voltage_rows_replay(tmp_path):
    homer = runtime.load("homer")
    hf = S.homer_functions(homer)
    horizon = 8
    traj = tr.circle(1.0, S.AGGRESSIVE_KWC, Ts=S.HOMER_TS, limits=LIMITS)
    traj = traj.sample(traj.t[:115])  # the acceleration: the voltage rows bind
    ref = S.homer_reference(homer, traj, hf, extra=horizon + 1)
    n = traj.t.size

    def make():
        return S.homer_mpc(hf, horizon, jit=False)

    py = run_closed_loop(make(), rk4_step(hf.f, S.HOMER_TS, 4), ref.x[0], n, ref.x, ref.u)
    mpc = make()
    u_c, info_c, allocs = _replay(mpc, tmp_path / "homer", py.x[:n], ref.x, ref.u)
    info_py = list(zip(py.extra["status_val"].tolist(), py.extra["iterations"].tolist(), py.fallback.astype(int)))
    _assert_same_steps(u_c, info_c, py.u, info_py, mpc)
    volts = np.array([np.asarray(hf.voltage(x, u)).ravel() for x, u in zip(py.x, py.u)])
    assert np.abs(volts).max() > hf.V_max - 1e-3  # the constraint rows were active
    assert allocs == 0


def _double_integrator(**kw) -> LTVMPC:
    import casadi as ca

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("dint", [x, u], [ca.vertcat(x[1], u)])
    s = MPCSettings(horizon=5, Ts=0.1, Q=np.diag([1.0, 0.1]), R=[[0.01]], u_min=-1.0,
                    u_max=1.0, jit=False, **kw)
    return LTVMPC(f, s)


def test_infeasible_steps_fall_back_as_python(tmp_path):
    """Feasible, then infeasible (speed bound out of reach: the shifted plan, then u_ref),
    then feasible again; one step with a NaN reference entry is rejected in between."""
    kw = dict(x_min=[-np.inf, 2.0])
    T, horizon = 14, 5
    X = np.tile([0.0, 2.5], (T, 1))
    X[3:11, 1] = 0.0  # v = 0 cannot reach v >= 2 within one period at |a| <= 1
    xr = np.tile([1.0, 2.5], (T + horizon + 1, 1))
    ur = np.full((T + horizon, 1), 0.3)
    with pytest.raises(ValueError, match="NaN"):  # what Python does with such a step
        _double_integrator(**kw).step(X[0], np.where(np.arange(2) == 1, np.nan, xr[:horizon + 1]))
    u_c, info_c, allocs = _replay(_double_integrator(**kw), tmp_path / "dint", X, xr, ur,
                                  bad_step=7)
    bad = info_c.pop(7)
    assert bad[0] == "-1" and bad[1] == "-2" and bad[6] == str(2 + 3)  # x has 2 entries
    u_c = np.delete(u_c, 7, axis=0)
    # the rejected step changed nothing in C: Python takes the other steps, same windows
    mpc = _double_integrator(**kw)
    u_py, info_py = [], []
    for k in (k for k in range(T) if k != 7):
        u_py.append(mpc.step(X[k], xr[k:k + horizon + 1], ur[k:k + horizon]))
        info_py.append((mpc.last_status, mpc.last_iterations, int(mpc.last_fallback)))
    statuses = {s for s, _, _ in info_py}
    assert status_name(3) == "OSQP_PRIMAL_INFEASIBLE" and 3 in statuses and 1 in statuses
    fb = [k for k, (_, _, f) in enumerate(info_py) if f]
    assert len(fb) >= horizon  # beyond the plan's moves: the reference input
    assert np.isclose(u_py[fb[-1]][0], 0.3)
    _assert_same_steps(u_c, info_c, np.array(u_py), info_py, mpc)
    assert allocs == 0


def test_max_iterations_fall_back_as_python(tmp_path):
    kw = dict(max_iter=3)
    T, horizon = 6, 5
    X = np.array([[0.0, 0.0], [0.1, 0.2], [0.3, 0.1], [0.2, -0.1], [0.0, 0.0], [0.5, 0.5]])
    xr = np.tile([1.0, 0.0], (T + horizon + 1, 1))
    ur = np.full((T + horizon, 1), 2.0)  # beyond the bound: the fallback is clipped to 1
    u_py, info_py = _python_steps(lambda: _double_integrator(**kw), X, xr, ur)
    assert all(s == 7 and f == 1 for s, _, f in info_py)  # OSQP_MAX_ITER_REACHED
    np.testing.assert_array_equal(u_py, 1.0)
    u_c, info_c, allocs = _replay(_double_integrator(**kw), tmp_path / "maxit", X, xr, ur)
    _assert_same_steps(u_c, info_c, u_py, info_py, None)  # every step falls back: exactly the clipped u_ref
    assert allocs == 0


ALLOCATORS = {"malloc", "calloc", "realloc", "aligned_alloc", "posix_memalign", "free"}


def _allocators_referenced(lib: Path) -> set[str]:
    nm = subprocess.run(["nm", "-u", str(lib)], capture_output=True, text=True)
    assert nm.returncode == 0, nm.stderr
    return {l.split()[-1] for l in nm.stdout.splitlines() if l.strip() and ":" not in l} & ALLOCATORS


def test_controller_library_references_no_allocator(lane_change):
    """No heap allocator anywhere in libmpc.a (OSQP's embedded code included)."""
    *_, build = lane_change
    assert _allocators_referenced(build / "controller" / "libmpc.a") == set()


def test_the_allocation_checks_catch_an_allocating_controller(lane_change, tmp_path):
    """Built with -DMPC_TEST_ALLOCATE (tests only), every step calls malloc, calloc, realloc,
    aligned_alloc and posix_memalign once: the replay tool counts 5 per step (a counter blind
    to one of them would say 4), and nm finds them all in the library."""
    lines, _, _, ref, build = lane_change
    z = np.array([[float(v) for v in l.split()[3:8]] for l in lines[:3]])
    text = "\n".join(" ".join(repr(float(v)) for v in np.concatenate(
        [z[k], ref.x[k:k + HORIZON + 1].ravel(), ref.u[k:k + HORIZON].ravel()])) for k in range(3))
    folder = tmp_path / "allocating"
    shutil.copytree(build / "controller", folder)
    tool = _build(folder, cppflags="-DMPC_TEST_ALLOCATE")
    res = subprocess.run([str(tool)], input=text, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == f"allocations {5 * 3}"
    assert _allocators_referenced(folder / "libmpc.a") == ALLOCATORS


def test_export_refuses_unset_controller_and_foreign_folder(tmp_path):
    with pytest.raises(ValueError, match="not set up"):
        export_c(_double_integrator(), tmp_path / "x")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    mpc = _double_integrator()
    mpc.setup(np.zeros(2), np.zeros(2))
    with pytest.raises(FileExistsError, match="not an MPC export"):
        export_c(mpc, tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
    (tmp_path / "empty").mkdir()
    assert (export_c(mpc, tmp_path / "empty") / "mpc.h").is_file()  # an empty folder is fine


def test_other_settings_replay(tmp_path):
    """OSQP's own scaling, linearization about the reference, RK4 stages, no warm start."""
    kw = dict(equilibration="osqp", linearize_about="reference", discretization="rk4",
              warm_start=False, x_max=[np.inf, 1.5])
    T, horizon = 12, 5
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(-1, 1, T), rng.uniform(-1, 1, T)])
    xr = np.column_stack([np.linspace(0, 1, T + horizon + 1), np.full(T + horizon + 1, 0.5)])
    ur = np.zeros((T + horizon, 1))
    u_py, info_py = _python_steps(lambda: _double_integrator(**kw), X, xr, ur)
    assert all(f == 0 for _, _, f in info_py)
    mpc = _double_integrator(**kw)
    u_c, info_c, allocs = _replay(mpc, tmp_path / "other", X, xr, ur)
    _assert_same_steps(u_c, info_c, u_py, info_py, mpc)
    assert allocs == 0


def test_zoh_range_guard_is_reported(lane_change, leonard):
    """A heading rate far outside the setup's range: Python warns and counts, C flags it."""
    *_, ref, build = lane_change
    tool = _build(build / "controller")
    X = np.array([ref.x[0], ref.x[1] + [0.0, 50.0, 0.0, 0.0, 0.0], ref.x[2]])
    horizon = HORIZON
    lines = [" ".join(repr(float(v)) for v in np.concatenate(
        [X[k], ref.x[k:k + horizon + 1].ravel(), ref.u[k:k + horizon].ravel()])) for k in range(3)]
    out = subprocess.run([str(tool)], input="\n".join(lines), capture_output=True, text=True,
                         timeout=60).stdout.split("\n")[:3]
    flags = [int(line.split()[6]) for line in out]
    mpc = S.leonard_mpc(leonard, horizon, jit=False)
    with pytest.warns(RuntimeWarning, match="ZOH exponential"):
        u_py, info_py = [], []
        for k in range(3):
            u_py.append(mpc.step(X[k], ref.x[k:k + horizon + 1], ref.u[k:k + horizon]))
            info_py.append((mpc.last_status, mpc.last_iterations, int(mpc.last_fallback)))
    assert flags == [0, 1, 0] and mpc.stats.expm_norm_exceeded == 1
    u_c = np.array([[float(v) for v in line.split()[:2]] for line in out])
    _assert_same_steps(u_c, [line.split()[2:] for line in out], np.array(u_py), info_py, mpc)


def test_profiled_build_times_its_phases(lane_change, tmp_path):
    """-DMPC_PROFILE: the three phase times of every step are positive and fit inside the
    step's wall time measured around mpc_step; the steps themselves are unchanged; without
    the flag the phase times are 0. (Which phase is which is not asserted: any ordering
    check would rest on timings.)"""
    lines, py, _, ref, build = lane_change
    z = np.array([[float(v) for v in l.split()[3:8]] for l in lines[:-2]])[:12]
    text = "\n".join(" ".join(repr(float(v)) for v in np.concatenate(
        [z[k], ref.x[k:k + HORIZON + 1].ravel(), ref.u[k:k + HORIZON].ravel()]))
        for k in range(len(z)))
    outputs = {}
    for name, flags in (("plain", ""), ("profiled", "-DMPC_PROFILE")):
        folder = tmp_path / name
        shutil.copytree(build / "controller", folder)
        tool = _build(folder, cppflags=flags)
        res = subprocess.run([str(tool)], input=text, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        outputs[name] = np.array([[float(v) for v in l.split()]
                                  for l in res.stdout.strip().splitlines()[:-2]])
    plain, prof = outputs["plain"], outputs["profiled"]
    nu = 2
    same = [c for c in range(plain.shape[1]) if c != nu + 7 and c < nu + 8]  # all but times
    np.testing.assert_array_equal(prof[:, same], plain[:, same])
    assert (plain[:, nu + 8:] == 0).all()
    phases, wall = prof[:, nu + 8:], prof[:, nu + 7]
    assert (phases > 0).all()
    assert (phases.sum(axis=1) <= wall + 2).all()  # nested in the outer timing; %.0f rounding


def test_export_is_byte_stable_and_manifest_hashes_every_file(tmp_path):
    import hashlib

    trees = []
    for name in ("a", "b"):
        mpc = _double_integrator()
        mpc.setup(np.zeros(2), np.ones(2))
        out = export_c(mpc, tmp_path / name)
        trees.append({str(f.relative_to(out)): f.read_bytes() for f in out.rglob("*")
                      if f.is_file()})
    assert trees[0] == trees[1]
    manifest = json.loads(trees[0].pop("manifest.json"))
    assert manifest["sha256"] == {k: hashlib.sha256(v).hexdigest() for k, v in trees[0].items()}
    assert manifest["sizes"]["horizon"] == 5 and manifest["settings"]["eps_abs"] == 1e-6
    assert {"mpc.h", "mpc.c", "mpc_stage.c", "osqp/mpc_qp_workspace.c",
            "osqp/LICENSE"} <= set(trees[0])
