"""eomc in a user's own folder: model files anywhere, options, helper modules, build, load, the wheel.

Each command runs as a user runs it: a subprocess in a folder outside the repository (the
repository on PYTHONPATH, as an installed eomc would be on sys.path).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import runtime
from runtime import GeneratedModelError, cli
from runtime.model import UnknownModelError

REPO = Path(__file__).resolve().parents[1]
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")

LINKS = '''"""Link numbers shared by the chain models of this folder."""
MASS = 1.5  # kg
LENGTH = 0.5  # m
'''

CHAIN = '''"""chain: a planar pendulum of n rods hanging from revolute joints (a model with options)."""

from __future__ import annotations

import links

from derive.model import Model


def build(n: int = 2, length: float = links.LENGTH) -> Model:
    md = Model(f"chain{n}", __doc__.splitlines()[0])
    g = md.parameter("g", 9.81, "m/s^2", "gravity", "positive")
    N, O = md.inertial_frame("N")
    md.gravity(-g * N.y)
    frame, joint, parent = N, O, "ground"
    for i, q in enumerate(md.coordinates(" ".join(f"q{i}" for i in range(1, n + 1))), 1):
        B = md.revolute(f"j{i}", parent, f"rod{i}", frame, joint, frame.z, q)
        md.body(f"rod{i}", joint.locatenew(f"G{i}", length / 2 * B.x), B, links.MASS,
                izz=links.MASS * length**2 / 12)
        frame, joint, parent = B, joint.locatenew(f"P{i}", length * B.x), f"rod{i}"
    return md
'''


def eomc(cwd: Path, *args: str, python: str = sys.executable, env: dict | None = None) -> subprocess.CompletedProcess:
    """``eomc ARGS`` (``python -m runtime``) in ``cwd``."""
    if env is None:
        env = dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1")
    return subprocess.run([python, "-m", "runtime", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def ok(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    """A user's folder: models/chain.py (options n, length) importing models/links.py, derived with n=3
    into ./generated (the default outside the repository)."""
    root = tmp_path_factory.mktemp("project")
    (root / "models").mkdir()
    (root / "models" / "links.py").write_text(LINKS)
    (root / "models" / "chain.py").write_text(CHAIN)
    out = ok(eomc(root, "derive", "models/chain.py", "--set", "n=3"))
    assert f"wrote {root / 'generated' / 'chain3'} (options n=3, length=0.5)" in out
    return root


@pytest.fixture
def copy(project, tmp_path) -> Path:
    """The project copied as a whole (the manifest's paths are relative: they survive the move)."""
    dst = tmp_path / "project"
    shutil.copytree(project, dst, ignore=shutil.ignore_patterns("lib*", "*.o", "__pycache__"))
    return dst


# --------------------------------------------------------------------------- new
def test_new_writes_the_skeleton_at_a_path_anywhere(tmp_path):
    out = ok(eomc(tmp_path, "new", "hover.py"))
    text = (tmp_path / "hover.py").read_text()
    assert 'Model("hover"' in text and "$" not in text and "eomc derive hover.py" in out
    assert text == cli.model_skeleton("hover")
    (tmp_path / "sub").mkdir()
    ok(eomc(tmp_path, "new", "sub/boat.py"))
    assert 'Model("boat"' in (tmp_path / "sub" / "boat.py").read_text()
    again = eomc(tmp_path, "new", "hover.py")
    assert again.returncode == 1 and "exists" in again.stderr and (tmp_path / "hover.py").read_text() == text
    bad = eomc(tmp_path, "new", "Hover-1.py")
    assert bad.returncode == 2 and "model name 'Hover-1'" in bad.stderr and not (tmp_path / "Hover-1.py").exists()
    nowhere = eomc(tmp_path, "new", "no/such/folder/m.py")
    assert nowhere.returncode == 2 and "no/such/folder is not a folder" in nowhere.stderr


# --------------------------------------------------------------------------- derive, options, manifest
def test_derive_writes_the_named_folder_with_its_options_and_sources(project):
    man = json.loads((project / "generated" / "chain3" / "manifest.json").read_text())
    assert man["model"] == "chain3" and man["options"] == {"n": 3, "length": 0.5}  # the default filled in
    assert man["coordinates"] == ["q1", "q2", "q3"]
    src = man["sources"]
    assert src["model_file"] == "../../models/chain.py"  # relative to the generated folder
    assert sorted(src["files"]) == ["chain.py", "links.py"]  # the model file and the helper it imports
    assert src["files"]["links.py"] == runtime.model.hashlib.sha256(LINKS.encode()).hexdigest()
    assert src["files"]["chain.py"] == src["model_sha256"]
    assert not (project / "generated" / "__init__.py").exists()  # a user's folder is no `generated` package
    info = ok(eomc(project, "info", "generated/chain3"))
    assert "options: n=3, length=0.5" in info and "forward_dynamics(q, qd, u, p) -> qdd(3, 1)" in info


def test_an_option_changes_the_model(project, tmp_path):
    """length=1 doubles every rod: each mass-matrix entry is m L^2 times a function of q, so M grows 4-fold."""
    ok(eomc(project, "derive", "models/chain.py", "--set", "n=3", "--set", "length=1.0", "--out", str(tmp_path)))
    long = runtime.load(tmp_path / "chain3")
    assert long.manifest["options"] == {"n": 3, "length": 1.0}
    short = runtime.load(project / "generated" / "chain3")
    q = np.array([0.3, -1.1, 2.0])
    np.testing.assert_allclose(long.mass_matrix(q), 4 * short.mass_matrix(q), rtol=1e-13)


def test_derive_again_is_up_to_date_until_an_option_or_source_changes(copy):
    folder = copy / "generated" / "chain3"
    stamp = (folder / "manifest.json").stat().st_mtime_ns
    out = ok(eomc(copy, "derive", "models/chain.py", "--set", "n=3"))
    assert "chain3: up to date with derive/ and chain.py, links.py (options n=3, length=0.5)" in out
    assert (folder / "manifest.json").stat().st_mtime_ns == stamp
    out = ok(eomc(copy, "derive", "models/chain.py", "--set", "n=3", "--set", "length=0.7"))
    assert "wrote" in out and runtime.load(folder).manifest["options"]["length"] == 0.7


@pytest.mark.parametrize("args, status, says", [
    (["--set", "m=3"], 1, "build() has no option 'm'; its options: n=2, length=0.5"),
    (["--set", "n=abc"], 2, "--set n=abc: 'abc' is not a Python literal"),
    (["--set", "n"], 2, "--set n: give NAME=VALUE"),
    (["--set", "n=2", "--set", "n=3"], 2, "--set n: given twice"),
])
def test_bad_options_are_refused_naming_the_accepted_ones(project, args, status, says):
    res = eomc(project, "derive", "models/chain.py", *args, "--out", "elsewhere")
    assert res.returncode == status and says in res.stderr, res.stderr
    assert not (project / "elsewhere").exists()


def test_a_required_option_and_a_missing_file(tmp_path):
    (tmp_path / "links.py").write_text(LINKS)
    (tmp_path / "chain.py").write_text(CHAIN.replace("n: int = 2", "n: int"))
    res = eomc(tmp_path, "derive", "chain.py")
    assert res.returncode == 1 and "build() needs the option 'n' (give --set n=VALUE); its options: n, length" \
        in res.stderr
    res = eomc(tmp_path, "derive", "nothing.py")
    assert res.returncode == 1 and f"no model file {tmp_path / 'nothing.py'}" in res.stderr


def test_python_m_derive_takes_a_path_and_out(project, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    res = subprocess.run([sys.executable, "-m", "derive", str(project / "models" / "chain.py"), "--set", "n=2",
                          "--out", str(tmp_path / "gen")], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert runtime.load(tmp_path / "gen" / "chain2").manifest["coordinates"] == ["q1", "q2"]
    assert not (tmp_path / "generated").exists()


# --------------------------------------------------------------------------- staleness
def test_an_edited_helper_module_makes_the_model_stale(copy, monkeypatch):
    monkeypatch.chdir(copy)
    assert runtime.load("generated/chain3").name == "chain3"
    (copy / "models" / "links.py").write_text(LINKS.replace("1.5", "2.5"))
    with pytest.raises(GeneratedModelError) as exc:
        runtime.load("generated/chain3")
    assert str(exc.value) == ("chain3: generated files are stale (models/links.py changed since they were generated); "
                              "run `eomc derive models/chain.py --set n=3 --set length=0.5 --out generated` to "
                              "regenerate, or load(..., check_stale=False)")
    assert runtime.load("generated/chain3", check_stale=False).name == "chain3"
    res = eomc(copy, "info", "generated/chain3")
    assert res.returncode == 1 and "models/links.py changed" in res.stderr
    ok(eomc(copy, "derive", "models/chain.py", "--set", "n=3", "--set", "length=0.5"))  # what the message says
    assert runtime.load("generated/chain3").param("g") == 9.81


def test_an_edited_model_file_or_a_removed_helper_is_stale(copy, monkeypatch):
    monkeypatch.chdir(copy)
    chain = copy / "models" / "chain.py"
    chain.write_text(chain.read_text() + "# a comment changes the file\n")
    with pytest.raises(GeneratedModelError, match=r"stale \(models/chain.py changed"):
        runtime.load("generated/chain3")
    chain.write_text(CHAIN)
    (copy / "models" / "links.py").unlink()
    with pytest.raises(GeneratedModelError, match=r"stale \(models/links.py, recorded in the manifest, is missing\)"):
        runtime.load("generated/chain3")


def test_a_generated_folder_moved_away_from_its_sources_loads(copy, tmp_path):
    """The sources are not where the manifest says: nothing to compare with, so nothing is stale."""
    shutil.move(copy / "generated" / "chain3", tmp_path / "chain3")
    assert runtime.load(tmp_path / "chain3").name == "chain3"


# --------------------------------------------------------------------------- load
def test_load_takes_a_folder_path_or_a_name(project, monkeypatch):
    monkeypatch.chdir(project)
    for how in ("generated/chain3", Path("generated/chain3"), str(project / "generated" / "chain3"),
                "./generated/chain3"):
        assert runtime.load(how).name == "chain3"
    assert runtime.load("chain3", root="generated").name == "chain3"
    assert runtime.load("leonard").folder == runtime.model.GENERATED / "leonard"  # a name: the shipped models
    with pytest.raises(ValueError, match="a generated folder's path or a name with root, not both"):
        runtime.load("generated/chain3", root="generated")
    with pytest.raises(UnknownModelError, match=r"no generated model at gen/chain9 \(no manifest.json\); "
                                                r"`eomc derive MODEL.py --out gen`"):
        runtime.load("gen/chain9")
    monkeypatch.chdir(project / "generated")
    with pytest.raises(UnknownModelError, match=r"no generated model 'chain3' in .*generated; models there: homer, "
                                                r"leonard, whipple \(the folder chain3 holds a generated model: "
                                                r"load\('./chain3'\)\)$"):
        runtime.load("chain3")


# --------------------------------------------------------------------------- build
@needs_gcc
def test_build_compiles_what_changed_and_the_runtime_takes_the_library(copy, monkeypatch):
    monkeypatch.chdir(copy)
    with pytest.raises(GeneratedModelError, match=r"no compiled library libchain3.so \(with its stamp\); "
                                                  r"run `eomc build generated/chain3`$"):
        runtime.load("generated/chain3", backend="lib")
    out = ok(eomc(copy, "build", "generated/chain3"))
    c_files = sorted(json.loads((copy / "generated" / "chain3" / "manifest.json").read_text())["c_sources"])
    assert sorted(Path(line.split()[-1]).name for line in out.splitlines() if " -c -o " in line) == c_files
    lib, cas = runtime.load("generated/chain3"), runtime.load("generated/chain3", backend="casadi")
    assert lib.backend == "lib" and cas.backend == "casadi"
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd, u = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(lib.forward_dynamics(q, qd, u), cas.forward_dynamics(q, qd, u), rtol=1e-12,
                                   atol=1e-12)
    assert "libchain3.so is current" in ok(eomc(copy, "build", "generated/chain3"))  # nothing to do
    # a new length: exactly the C files whose bytes changed are compiled again
    folder = copy / "generated" / "chain3"
    before = {c: (folder / c).read_bytes() for c in c_files}
    ok(eomc(copy, "derive", "models/chain.py", "--set", "n=3", "--set", "length=0.7"))
    with pytest.raises(GeneratedModelError, match=r"run `eomc build generated/chain3`"):
        runtime.load("generated/chain3", backend="lib")
    changed = sorted(c for c in c_files if (folder / c).read_bytes() != before[c])
    assert 0 < len(changed) < len(c_files)  # the input matrix, for one, does not depend on the length
    out = ok(eomc(copy, "build", "generated/chain3", "--dry-run"))
    assert sorted(Path(line.split()[-1]).name for line in out.splitlines() if " -c -o " in line) == changed
    assert f"({len(changed)} of {len(c_files)} objects compiled)" in ok(eomc(copy, "build", "generated/chain3"))
    assert runtime.load("generated/chain3").backend == "lib"


def test_build_refuses_what_is_no_generated_model_or_was_edited(copy):
    res = eomc(copy, "build", "models")
    assert res.returncode == 1 and "models is not a generated model (no manifest.json)" in res.stderr
    c = copy / "generated" / "chain3" / "mass_matrix.c"
    c.write_text(c.read_text() + "/* edited */\n")
    res = eomc(copy, "build", "generated/chain3")
    assert res.returncode == 1 and "mass_matrix.c does not match its manifest hash (edited by hand?); run " \
        "`eomc derive models/chain.py --set n=3 --set length=0.5 --out generated` to regenerate" in res.stderr
    assert not (copy / "generated" / "chain3" / "libchain3.so").exists()


@needs_gcc
def test_a_compiler_error_is_reported_and_leaves_no_library(copy):
    res = eomc(copy, "build", "generated/chain3", "--cflags", "-fPIC --no-such-flag")
    assert res.returncode == 1 and "eomc build: gcc -fPIC --no-such-flag -c -o" in res.stderr
    assert not list((copy / "generated" / "chain3").glob("*.o")) and not list((copy / "generated").rglob("*.tmp"))
    res = eomc(copy, "build", "generated/chain3", "--cc", "no-such-cc")
    assert res.returncode == 1 and "C compiler 'no-such-cc' not found" in res.stderr


# --------------------------------------------------------------------------- the wheel
WHEEL_SNIPPET = '''
import sys
import numpy as np
import runtime
assert runtime.__file__.startswith(sys.prefix), runtime.__file__  # the installed package, not the repository
lib, cas = runtime.load("gen/mymodel"), runtime.load("gen/mymodel", backend="casadi")
assert (lib.backend, cas.backend) == ("lib", "casadi")
assert lib.forward_dynamics._caller is not None  # the C call path, built from the wheel's fastcall.c
rng = np.random.default_rng(0)
for _ in range(5):
    q, qd, u = rng.normal(size=3), rng.normal(size=3), rng.normal(size=2)
    np.testing.assert_allclose(lib.forward_dynamics(q, qd, u), cas.forward_dynamics(q, qd, u), rtol=1e-12, atol=1e-12)
chain = runtime.load("gen/chain4")
assert chain.manifest["options"] == {"n": 4, "length": 0.5} and chain.manifest["coordinates"] == ["q1", "q2", "q3", "q4"]
leo = runtime.load("leonard")  # a shipped model, from the wheel's generated/
assert leo.folder.is_relative_to(sys.prefix) and leo.forward_dynamics(np.zeros(3), np.zeros(3), np.zeros(2)).shape == (3,)
print("wheel ok")
'''


def _wheel_source(dst: Path) -> Path:
    """What the wheel is built from, copied out of the worktree (a build writes build/ and egg-info)."""
    skip = shutil.ignore_patterns("__pycache__", "lib*.so*", "*.o", "timings.json", ".lock-*", "*.tmp")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, dst / name)
    for pkg in ("derive", "runtime", "generated"):
        shutil.copytree(REPO / pkg, dst / pkg, ignore=skip)
    return dst


@needs_gcc
def test_the_wheel_gives_eomc_the_runtime_the_shipped_models_and_the_workflow(tmp_path):
    """Build the wheel, install it into a fresh venv outside the repository (its dependencies seen from
    the test's own environment), and run the whole workflow there."""
    src = tmp_path / "src"
    src.mkdir()
    _wheel_source(src)
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path / "dist"),
                          str(src)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    (wheel,) = (tmp_path / "dist").glob("eomc-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    import sysconfig

    # the dependencies (casadi, numpy, sympy, ...) from this environment, after the venv's own packages;
    # a path in a .pth file does not run that folder's .pth files, so the repository's editable install stays out
    (Path(purelib) / "eomc-test-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    res = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
                          "--no-index", str(wheel)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"OPENBLAS_NUM_THREADS": "1"}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env['PATH']}"

    def run(*args: str) -> str:
        res = subprocess.run(list(args), cwd=work, env=env, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, f"{' '.join(args)}:\n{res.stdout}{res.stderr}"
        return res.stdout

    eomc_bin = str(venv / "bin" / "eomc")
    run(eomc_bin, "new", "mymodel.py")
    assert "wrote" in run(eomc_bin, "derive", "mymodel.py", "--out", "gen")
    assert "built" in run(eomc_bin, "build", "gen/mymodel")
    (work / "links.py").write_text(LINKS)
    (work / "chain.py").write_text(CHAIN)
    run(eomc_bin, "derive", "chain.py", "--set", "n=4", "--out", "gen")
    assert "options: n=4, length=0.5" in run(eomc_bin, "info", "gen/chain4")
    assert "wheel ok" in run(str(py), "-c", WHEEL_SNIPPET)
