"""runtime.load: parameters, batches, backends, and clear errors for bad inputs and bad generated files."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import runtime
from runtime.model import GeneratedModelError

REPO = Path(__file__).resolve().parents[2]
Q = np.array([0.1, -0.2, 0.3])
QD = np.array([(1.0 * np.sin(0.3) - 0.2032 * 0.2) / np.cos(0.3), 1.0, 0.2])
U = np.array([1.5, -0.5])


def test_runtime_does_not_import_sympy_or_derive():
    code = ("import sys, runtime, runtime.model; m = runtime.load('leonard'); m.forward_dynamics([0,0,0],[0,1,0],[0,0]);"
            "import runtime.lti, runtime.estimation, runtime.control, runtime.trajectories;"
            "bad = [k for k in sys.modules if k.split('.')[0] in ('sympy', 'derive')]; print(bad); assert not bad")
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def test_parameters_default_dict_and_vector(leonard):
    assert leonard.param_names[:4] == ["m", "L", "W", "R"]
    assert leonard.param("m") == 82.74 and leonard.param_units["m"] == "kg"
    base = leonard.forward_dynamics(Q, QD, U)
    assert np.array_equal(base, leonard.forward_dynamics(Q, QD, U, None))
    heavier = leonard.forward_dynamics(Q, QD, U, {"m": 2 * 82.74})
    vec = leonard.params.copy()
    vec[0] = 2 * 82.74
    np.testing.assert_array_equal(heavier, leonard.forward_dynamics(Q, QD, U, vec))
    np.testing.assert_array_equal(heavier, leonard.forward_dynamics(Q, QD, U, p={"m": 2 * 82.74}))
    assert not np.allclose(base, heavier)


def test_outputs_are_fresh_arrays_in_natural_shapes(leonard):
    M = leonard.mass_matrix(Q)
    assert M.shape == (3, 3) and np.allclose(M, M.T)
    a = leonard.forward_dynamics(Q, QD, U)
    b = leonard.forward_dynamics(Q, QD, 2 * U)
    assert a.shape == (3,) and not np.allclose(a, b)  # the first result was not overwritten
    F, G = leonard.linear_model()
    assert F.shape == (5, 5) and G.shape == (2 * 0 + 5, 2)
    assert isinstance(leonard.kinetic_energy(Q, QD), float)
    # the row-major numpy matrix reaches CasADi in the right order: A qd = 0 on the manifold, to
    # the rounding of QD[0] (five operations, <= 5 eps relative) and of the 3-term dot product
    # (<= 3 eps of sum |A_j qd_j|); a transposed or misordered A misses by O(1)
    A = leonard.constraint_matrix(Q)
    assert np.all(np.abs(A @ QD) <= 8 * np.finfo(float).eps * (np.abs(A) @ np.abs(QD)))


def test_batch_equals_single_calls(leonard):
    rng = np.random.default_rng(0)
    Qs = rng.normal(size=(50, 3))
    QDs = rng.normal(size=(50, 3))
    Us = rng.normal(size=(50, 2))
    P = np.tile(leonard.params, (50, 1)) * rng.uniform(0.9, 1.1, size=(50, len(leonard.params)))
    out = leonard.forward_dynamics.batch(Qs, QDs, Us, P)
    ref = np.array([leonard.forward_dynamics(a, b, c, d) for a, b, c, d in zip(Qs, QDs, Us, P)])
    np.testing.assert_allclose(out, ref, rtol=1e-14, atol=1e-14)
    Ms = leonard.mass_matrix.batch(Qs)
    assert Ms.shape == (50, 3, 3)
    np.testing.assert_allclose(Ms[7], leonard.mass_matrix(Qs[7]), rtol=1e-14)
    F, G = leonard.linear_model.batch(P)
    assert F.shape == (50, 5, 5)
    np.testing.assert_allclose(G[3], leonard.linear_model(P[3])[1], rtol=1e-14)


@pytest.mark.parametrize("args, match", [
    ((Q[:2], QD, U), r"input 'q' must have shape \(3,\), got \(2,\)"),
    ((Q, QD, np.ones((2, 2))), r"input 'u' must have shape \(2,\)"),
    ((Q, [np.nan, 0, 0], U), r"input 'qd' contains NaN or Inf"),
    ((Q, QD, [np.inf, 0]), r"input 'u' contains NaN or Inf"),
])
def test_bad_inputs(leonard, args, match):
    with pytest.raises(ValueError, match=match):
        leonard.forward_dynamics(*args)


def test_bad_parameters(leonard):
    with pytest.raises(KeyError, match=r"no parameter 'mass'.*m, L, W"):
        leonard.forward_dynamics(Q, QD, U, {"mass": 1.0})
    with pytest.raises(ValueError, match=r"parameter vector must have shape \(14,\)"):
        leonard.forward_dynamics(Q, QD, U, np.ones(3))
    with pytest.raises(ValueError, match=r"parameters contains NaN"):
        leonard.forward_dynamics(Q, QD, U, {"m": np.nan})
    with pytest.raises(TypeError, match=r"takes 3 signals"):
        leonard.forward_dynamics(Q, QD)
    with pytest.raises(AttributeError, match=r"no function 'nope'.*mass_matrix"):
        _ = leonard.nope
    with pytest.raises(ValueError, match=r"inconsistent sample counts"):
        leonard.forward_dynamics.batch(np.zeros((4, 3)), np.zeros((5, 3)), np.zeros((4, 2)))


@pytest.fixture()
def copy(tmp_path):
    dst = tmp_path / "leonard"
    shutil.copytree(REPO / "generated" / "leonard", dst, ignore=shutil.ignore_patterns("lib*", "*.o"))
    return dst


def _edit_manifest(folder: Path, **changes):
    man = json.loads((folder / "manifest.json").read_text())
    for k, v in changes.items():
        man[k] = v(man) if callable(v) else v
    (folder / "manifest.json").write_text(json.dumps(man))


def test_copy_loads(copy):
    m = runtime.load("leonard", root=copy.parent)
    assert m.backend == "casadi" and "forward_dynamics" in m.functions


def test_tampered_function_file(copy):
    (copy / "mass_matrix.casadi").write_bytes((copy / "sensor.casadi").read_bytes())
    with pytest.raises(GeneratedModelError, match=r"mass_matrix.casadi does not match its manifest hash.*run `eomc derive leonard --out .*` to regenerate"):
        runtime.load("leonard", root=copy.parent)


def test_missing_file(copy):
    (copy / "sensor.casadi").unlink()
    with pytest.raises(GeneratedModelError, match=r"sensor.casadi .*missing.*eomc derive leonard --out"):
        runtime.load("leonard", root=copy.parent)


def test_casadi_version_mismatch(copy):
    _edit_manifest(copy, versions=lambda m: {**m["versions"], "casadi": "3.0.0"})
    with pytest.raises(GeneratedModelError, match=r"generated with CasADi 3.0.0.*eomc derive leonard --out"):
        runtime.load("leonard", root=copy.parent)


def test_manifest_version_and_garbage(copy):
    _edit_manifest(copy, manifest_version=99)
    with pytest.raises(GeneratedModelError, match=r"manifest version 99"):
        runtime.load("leonard", root=copy.parent)
    (copy / "manifest.json").write_text("{not json")
    with pytest.raises(GeneratedModelError, match=r"not valid JSON.*`eomc derive MODEL.py --out .*`"):
        runtime.load("leonard", root=copy.parent)


def test_missing_model(tmp_path, copy):
    with pytest.raises(GeneratedModelError, match=r"no generated model 'nothing' in .*; models there: none$"):
        runtime.load("nothing", root=tmp_path / "empty")
    with pytest.raises(runtime.UnknownModelError, match=r"no generated model 'homr' in .*; models there: leonard$"):
        runtime.load("homr", root=copy.parent)
    with pytest.raises(KeyError, match=r"models there: homer, leonard, whipple$"):  # the repository's
        runtime.load("homr")
    with pytest.raises(GeneratedModelError, match=r"missing manifest.json.*eomc derive MODEL.py --out"):  # the folder
        runtime.GeneratedModel(tmp_path / "nothing")
    with pytest.raises(GeneratedModelError, match=r"missing manifest.json.*make models"):  # in generated/
        runtime.GeneratedModel(runtime.model.GENERATED / "nothing")


def test_stale_generated_files(monkeypatch):
    import runtime.model as rm

    monkeypatch.setattr(rm, "derive_sources_hash", lambda *a: "0" * 64)
    with pytest.raises(GeneratedModelError, match=r"stale.*make models"):
        runtime.load("leonard")
    assert runtime.load("leonard", check_stale=False).name == "leonard"


def test_manifest_records_what_it_should(leonard):
    man = leonard.manifest
    assert man["versions"]["casadi"] and man["versions"]["sympy"]
    assert len(man["sources"]["model_sha256"]) == 64 and len(man["sources"]["derive_sha256"]) == 64
    fd = next(f for f in man["functions"] if f["name"] == "forward_dynamics")
    assert [i["name"] for i in fd["inputs"]] == ["q", "qd", "u", "p"] and fd["outputs"][0]["shape"] == [3, 1]
    assert {(c["pair"], c["quantity"]) for c in man["crosscheck"]} >= {("kane~lagrange", "qdd"),
                                                                     ("lagrange~newton_euler", "lambda")}
    assert all(float(c["residual_below"]) <= 1e-10 for c in man["crosscheck"])
    assert [p["name"] for p in man["parameters"]] == ["m", "L", "W", "R", "L_A", "L_B", "L_S", "V", "R_a", "k_T",
                                                      "k_E", "J", "f_V", "N"]


def _make_lib(folder: Path, *flags: str) -> str:
    """``make lib`` on the generated models in ``folder``'s parent; returns what make printed."""
    res = subprocess.run(["make", "-C", str(REPO), "--no-print-directory", "lib", f"GENERATED={folder.parent}",
                          *flags], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


def _compiled(make_output: str) -> list[str]:
    """The C files make compiled (its ``gcc ... -c -o x.o x.c`` lines)."""
    return sorted(Path(line.split()[-1]).name for line in make_output.splitlines() if " -c -o " in line)


def _regenerate_one(folder: Path, c_file: str) -> None:
    """What a regeneration that changes one function's C does: new bytes, new hashes in the manifest."""
    src = folder / c_file
    src.write_text(src.read_text() + "/* regenerated */\n")
    sha = hashlib.sha256(src.read_bytes()).hexdigest()
    _edit_manifest(folder, files=lambda m: {**m["files"], c_file: sha},
                   c_sources=lambda m: {**m["c_sources"], c_file: sha})


@pytest.mark.skipif(shutil.which("gcc") is None or shutil.which("make") is None, reason="needs gcc and make")
def test_compiled_library_backend(copy):
    m_casadi = runtime.load("leonard", root=copy.parent)  # nothing compiled yet
    assert m_casadi.backend == "casadi"
    with pytest.raises(GeneratedModelError, match=r"no compiled library libleonard.so.*; run `eomc build .*/leonard`$"):
        runtime.load("leonard", root=copy.parent, backend="lib")
    out = _make_lib(copy)
    assert _compiled(out) == sorted(json.loads((copy / "manifest.json").read_text())["c_sources"])  # one per function
    m_lib = runtime.load("leonard", root=copy.parent)
    assert m_lib.backend == "lib"
    np.testing.assert_allclose(m_lib.forward_dynamics(Q, QD, U), m_casadi.forward_dynamics(Q, QD, U), rtol=1e-13)
    F1, _ = m_lib.linear_model()
    np.testing.assert_allclose(F1, m_casadi.linear_model()[0], rtol=1e-13)
    # built once, nothing to do the second time
    dry = _make_lib(copy, "-n")
    assert _compiled(dry) == [] and "libleonard.so is current" in dry

    # one function's C changes: the library is stale, and make recompiles that file only
    _regenerate_one(copy, "mass_matrix.c")
    with pytest.raises(GeneratedModelError, match=r"not built from the current mass_matrix.c; run `eomc build .*/leonard`"):
        runtime.load("leonard", root=copy.parent, backend="lib")
    assert runtime.load("leonard", root=copy.parent).backend == "casadi"
    assert _compiled(_make_lib(copy)) == ["mass_matrix.c"]
    assert runtime.load("leonard", root=copy.parent, backend="lib").backend == "lib"

    (copy / "libleonard.so.sha256").write_text("0" * 64 + "  other.c\n")  # built from other C sources: ignored
    assert runtime.load("leonard", root=copy.parent).backend == "casadi"
    with pytest.raises(GeneratedModelError,
                       match=r"not built from the current configuration_rates.c, constraint_bias.c, .* and \d+ more"):
        runtime.load("leonard", root=copy.parent, backend="lib")
    out = _make_lib(copy)  # the objects are current: relinked and stamped, nothing compiled
    n_c = len(json.loads((copy / "manifest.json").read_text())["c_sources"])
    assert _compiled(out) == [] and "built" in out and f"(0 of {n_c} objects compiled)" in out
    assert runtime.load("leonard", root=copy.parent).backend == "lib"


def test_manifest_without_c_sources_asks_for_regeneration(copy):
    man = json.loads((copy / "manifest.json").read_text())
    del man["c_sources"]  # what a derive before per-function C wrote (it had one <model>.c)
    (copy / "manifest.json").write_text(json.dumps(man))
    assert runtime.load("leonard", root=copy.parent).backend == "casadi"
    with pytest.raises(GeneratedModelError, match=r"lists no C sources.*run `eomc derive leonard --out .*`, then `eomc build .*/leonard`"):
        runtime.load("leonard", root=copy.parent, backend="lib")


def test_concurrent_calls_are_correct(leonard):
    """The buffers are shared per function; threads must still get their own results."""
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(1)
    Qs, QDs, Us = rng.normal(size=(400, 3)), rng.normal(size=(400, 3)), rng.normal(size=(400, 2))
    ref = leonard.forward_dynamics.batch(Qs, QDs, Us)
    with ThreadPoolExecutor(4) as ex:
        out = list(ex.map(lambda k: leonard.forward_dynamics(Qs[k], QDs[k], Us[k]), range(400)))
    np.testing.assert_allclose(np.array(out), ref, rtol=1e-14, atol=1e-14)


def test_complex_and_empty_inputs_are_refused(leonard):
    with pytest.raises(ValueError, match="complex"):
        leonard.forward_dynamics(Q, QD, U + 1j)
    with pytest.raises(ValueError, match="complex"):
        leonard.forward_dynamics.batch(np.zeros((3, 3)) + 0j, np.zeros((3, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="no samples"):
        leonard.forward_dynamics.batch(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 2)))
    with pytest.raises(ValueError, match=r"must be \(N, 3\) or \(3,\)"):
        leonard.forward_dynamics.batch(np.float64(1.0), np.zeros((2, 3)), np.zeros((2, 2)))


def test_scalar_and_size_one_outputs(leonard):
    assert isinstance(leonard.kinetic_energy(Q, QD), float)
    lam = leonard.constraint_force(Q, QD, U)
    assert isinstance(lam, np.ndarray) and lam.shape == (1,)  # a vector of one multiplier, not a scalar
    T = leonard.kinetic_energy.batch(np.tile(Q, (5, 1)), np.tile(QD, (5, 1)))
    assert T.shape == (5,) and T[0] == pytest.approx(leonard.kinetic_energy(Q, QD), rel=1e-14)
