"""Emission: generated CasADi functions and compiled C equal the derivation's pieces; generated/ is current and atomic."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from derive.emit import TIMINGS
from derive.equations import sample_states, system_function

REPO = Path(__file__).resolve().parents[2]
RNG = np.random.default_rng(3)


def _derived_piece(d, name: str) -> ca.Function:
    """The derivation's Lagrange piece (SX) behind a generated function, as a function of (q, qd, p)."""
    key = {"mass_matrix": "M", "constraint_matrix": "A", "constraint_bias": "Adot_qd", "input_matrix": "D",
           "kinetic_gradient": "G", "mass_matrix_dot_qd": "Mdot_qd", "kinetic_energy": "T"}[name]
    sig = d.signals
    return ca.Function(name, [sig.q, sig.qd, sig.p], [d.lagrange("torque").sx[key]])


PIECES = ["mass_matrix", "constraint_matrix", "constraint_bias", "input_matrix", "kinetic_gradient",
          "mass_matrix_dot_qd", "kinetic_energy"]


@pytest.mark.parametrize("name", PIECES)
def test_generated_pieces_equal_the_derivation(leonard_derivation, leonard, name):
    """The committed function (loaded by the runtime) is the derivation's piece, inputs in the right order."""
    f, ref = leonard.function(name), _derived_piece(leonard_derivation, name)
    for s in sample_states(leonard_derivation.model, RNG, 20, leonard_derivation.signals):
        p = np.array([s["p"][k] for k in leonard_derivation.model.param_symbols])
        qd = RNG.normal(size=3)  # any speeds: the pieces are defined off the manifold too
        args = [s["q"]] + ([qd] if "qd" in f.in_names else []) + [p]
        ours = np.asarray(f(*args), dtype=float)
        theirs = np.asarray(ref(s["q"], qd, p), dtype=float).reshape(np.shape(ours))
        np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(theirs).max()))


@pytest.mark.parametrize("mode", ["torque", "motor"])
def test_forward_dynamics_equals_a_numeric_kkt_solve(leonard_derivation, leonard, mode):
    """forward_dynamics (Kane's reduced form where it applies) and multipliers equal a numpy solve of
    Lagrange's KKT system."""
    d = leonard_derivation
    K = system_function(d.lagrange(mode), d.signals)
    suffix = "" if mode == "torque" else "_motor"
    for s in sample_states(d.model, RNG, 20, d.signals):
        p = np.array([s["p"][k] for k in d.model.param_symbols])
        u = RNG.normal(size=2) * 5
        Km, r = K(s["q"], s["qd"], u, p)
        z = np.linalg.solve(Km, r.ravel())
        np.testing.assert_allclose(leonard.function("forward_dynamics" + suffix)(s["q"], s["qd"], u, p), z[:3],
                                   rtol=1e-12, atol=1e-12)
        lam = leonard.function("multipliers" + suffix)(s["q"], s["qd"], u, p)
        assert lam == pytest.approx(z[3], rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("name", ["leonard", "homer", "whipple"])
def test_regeneration_is_deterministic_and_generated_is_current(tmp_path, name):
    """What `make check-generated` does: regenerate in a fresh process and compare byte for byte
    (the stage timings beside the manifest are machine timings, never compared)."""
    out = tmp_path / "gen"
    subprocess.run([sys.executable, "-m", "derive", name, "--force", "--out", str(out)], check=True,
                   cwd=REPO, capture_output=True)
    ours = REPO / "generated" / name
    fresh = [f for f in sorted((out / name).iterdir()) if f.name != TIMINGS]
    for f in fresh:
        assert f.read_bytes() == (ours / f.name).read_bytes(), f"generated/{name}/{f.name} is not current"
    listed = {f.name for f in ours.iterdir() if not f.name.startswith("lib") and f.suffix != ".o" and f.name != TIMINGS}
    assert listed == {f.name for f in fresh}
    assert set(json.loads((out / name / TIMINGS).read_text())["seconds"]) >= {"cross-check", "emission: functions"}


def _tree_hash(folder: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            h.update(f.relative_to(folder).as_posix().encode() + f.read_bytes())
    return h.hexdigest()


def test_killed_regeneration_leaves_generated_unchanged(tmp_path):
    out = tmp_path / "gen"
    shutil.copytree(REPO / "generated" / "leonard", out / "leonard")
    (out / "leonard" / "marker.txt").write_text("old tree")  # a regeneration would drop it
    before = _tree_hash(out / "leonard")
    env = dict(os.environ, EOMC_TEST_STALL_BEFORE_SWAP="60", PYTHONHASHSEED="0")
    proc = subprocess.Popen([sys.executable, "-m", "derive", "leonard", "--force", "--out", str(out)], cwd=REPO,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not list(out.glob(".staging-leonard-*/manifest.json")) and time.time() < deadline:
        time.sleep(0.1)
    assert list(out.glob(".staging-leonard-*")), "regeneration never reached the staging step"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (out / "leonard" / "marker.txt").read_text() == "old tree"
    assert _tree_hash(out / "leonard") == before
    # beside the untouched tree the kill leaves only its staging folder and what the writer puts
    # at the root first (its lock file, the package marker)
    beside = {p.name for p in out.iterdir() if not p.name.startswith(".staging-leonard-")}
    assert "leonard" in beside and beside <= {"leonard", ".lock-leonard", "__init__.py"}, beside
    # the next run cleans the leftovers and swaps in a complete tree
    subprocess.run([sys.executable, "-m", "derive", "leonard", "--force", "--out", str(out)], cwd=REPO, check=True,
                   capture_output=True)
    assert not list(out.glob(".staging-*")) and not (out / "leonard" / "marker.txt").exists()


LEONARD = REPO / "generated" / "leonard"


def _c_sources(folder: Path) -> list[Path]:
    return [folder / f for f in json.loads((folder / "manifest.json").read_text())["c_sources"]]


def _make_lib(root: Path, *flags: str) -> list[str]:
    """``make lib`` on the models in ``root``; returns the C files it compiled."""
    res = subprocess.run(["make", "-C", str(REPO), "--no-print-directory", "lib", f"GENERATED={root}", *flags],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    return sorted(Path(line.split()[-1]).name for line in res.stdout.splitlines() if " -c -o " in line)


def _older_derive(folder: Path, c_file: str) -> None:
    """What an older derive wrote: other bytes of one C file, with its hash in the manifest."""
    man = json.loads((folder / "manifest.json").read_text())
    sha = hashlib.sha256((folder / c_file).read_bytes()).hexdigest()
    man["c_sources"][c_file] = man["files"][c_file] = sha
    (folder / "manifest.json").write_text(json.dumps(man))


@pytest.mark.skipif(shutil.which("gcc") is None or shutil.which("make") is None, reason="needs gcc and make")
def test_regeneration_keeps_what_make_lib_built_from_unchanged_c(tmp_path):
    """A regeneration keeps the objects (and modification times) of unchanged C: make recompiles only the rest."""
    import runtime

    out = tmp_path / "gen"
    shutil.copytree(REPO / "generated" / "leonard", out / "leonard", ignore=shutil.ignore_patterns("lib*", "*.o"))
    assert _make_lib(out) == sorted(json.loads((out / "leonard" / "manifest.json").read_text())["c_sources"])
    src = out / "leonard" / "mass_matrix.c"
    src.write_text(src.read_text() + "/* an older derive */\n")
    res = subprocess.run(["make", "-C", str(REPO), "--no-print-directory", "lib", f"GENERATED={out}"],
                         capture_output=True, text=True)  # C that is not the manifest's is refused
    assert res.returncode != 0 and "mass_matrix.c does not match its manifest hash" in res.stderr
    _older_derive(out / "leonard", "mass_matrix.c")
    assert _make_lib(out) == ["mass_matrix.c"]
    subprocess.run([sys.executable, "-m", "derive", "leonard", "--force", "--out", str(out)], check=True, cwd=REPO,
                   capture_output=True)
    with pytest.raises(runtime.GeneratedModelError, match=r"run `eomc build .*gen/leonard`"):  # other mass_matrix.c
        runtime.load("leonard", root=out, backend="lib")
    assert _make_lib(out, "-n") == ["mass_matrix.c"]
    assert _make_lib(out) == ["mass_matrix.c"] and _make_lib(out, "-n") == []
    assert runtime.load("leonard", root=out, backend="lib").backend == "lib"


@pytest.fixture(scope="module")
def compiled_leonard(tmp_path_factory):
    """All of Leonard's C files (one per function) linked into one library, warnings as errors."""
    so = tmp_path_factory.mktemp("lib") / "libleonard.so"
    res = subprocess.run(["gcc", "-O2", "-fPIC", "-shared", "-Wall", "-Werror", "-o", str(so),
                          *map(str, _c_sources(LEONARD)), "-lm"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return so


def test_c_sources_are_one_per_function_and_compile_without_warnings(tmp_path, leonard):
    man = leonard.manifest
    assert [f["c_source"] for f in man["functions"]] == [f"{f}.c" for f in leonard.functions]
    assert sorted(man["c_sources"]) == sorted(f["c_source"] for f in man["functions"])
    for src in _c_sources(LEONARD):
        assert hashlib.sha256(src.read_bytes()).hexdigest() == man["c_sources"][src.name] == man["files"][src.name]
        res = subprocess.run(["gcc", "-c", "-Wall", "-o", str(tmp_path / "f.o"), str(src)], capture_output=True,
                             text=True)
        assert res.returncode == 0 and res.stderr == "", (src.name, res.stderr)


def test_c_symbols_are_unique_across_files(tmp_path, leonard):
    """Every global symbol is defined by one file only, and each function's entry points by its own."""
    owner: dict[str, str] = {}
    for src in _c_sources(LEONARD):
        obj = tmp_path / f"{src.stem}.o"
        subprocess.run(["gcc", "-c", "-o", str(obj), str(src)], check=True)
        nm = subprocess.run(["nm", "-g", "--defined-only", str(obj)], capture_output=True, text=True, check=True)
        for sym in (line.split()[-1] for line in nm.stdout.splitlines()):
            assert sym not in owner, f"{sym} defined by {owner.get(sym)} and {src.name}"
            owner[sym] = src.name
    for name in leonard.functions:
        for entry in ("", "_work", "_n_in", "_sparsity_out", "_checkout", "_release"):
            assert owner[name + entry] == f"{name}.c"


def test_model_header_declares_every_function(tmp_path, leonard):
    """One header for the C user: a program calling every function's size query compiles and links."""
    main = tmp_path / "main.c"
    calls = "".join(f"  n += {f}_n_in() + {f}_SZ_ARG;\n" for f in leonard.functions)
    main.write_text(f'#include "leonard.h"\nint main(void) {{\n  long long n = 0;\n{calls}  return n < 0;\n}}\n')
    res = subprocess.run(["gcc", "-std=c99", "-Wall", "-Werror", f"-I{LEONARD}", "-o", str(tmp_path / "main"),
                          str(main), *map(str, _c_sources(LEONARD)), "-lm"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert subprocess.run([str(tmp_path / "main")]).returncode == 0


def test_clashing_c_symbols_are_refused(tmp_path):
    from derive import codegen

    x = ca.SX.sym("x")
    f = ca.Function("a", [x], [ca.sin(x) ** 2])  # its C has a helper a_sq
    g = ca.Function("a_sq", [x], [x])
    with pytest.raises(ValueError, match=r"'a_sq' is defined by both a.c and a_sq.c"):
        codegen.write_c([f, g], "m", tmp_path)
    with pytest.raises(ValueError, match=r"model 'a' has a function of the same name"):
        codegen.write_c([f], "a", tmp_path)


def test_compiled_c_equals_casadi_functions(compiled_leonard, leonard):
    for name in leonard.functions:
        ref = leonard.function(name).casadi
        ext = ca.external(name, str(compiled_leonard))
        for _ in range(20):
            args = [RNG.normal(size=(ref.size1_in(i), ref.size2_in(i))) + (1.0 if ref.name_in(i) == "p" else 0.0)
                    for i in range(ref.n_in())]
            a, b = ref.call(args), ext.call(args)
            for x, y in zip(a, b):
                x, y = np.asarray(x), np.asarray(y)
                np.testing.assert_allclose(y, x, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(x).max()))
