"""Every command answers --help; `info` shows the manifest; bad arguments fail cleanly."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import runtime
from runtime import interop

REPO = Path(__file__).resolve().parents[1]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("args", [["-m", "runtime", "--help"], ["-m", "runtime", "demo", "--help"],
                                  ["-m", "runtime", "report", "--help"], ["-m", "runtime", "info", "--help"],
                                  ["-m", "runtime", "bench", "mpc", "--help"], ["-m", "derive", "--help"],
                                  ["bench/calls.py", "--help"], ["bench/robots.py", "--help"]])
def test_help(args):
    res = run(*args)
    assert res.returncode == 0 and "usage" in res.stdout.lower(), res.stderr


def test_info_lists_functions_and_crosscheck():
    res = run("-m", "runtime", "info", "homer")
    assert res.returncode == 0, res.stderr
    assert "pd_control(q, qd, q1dd_r, e, ed, Kp, Kd, p) -> u(6, 1)" in res.stdout
    assert "kane~lagrange" in res.stdout


def test_bad_arguments():
    assert run("-m", "runtime", "report", "nothing").returncode == 2
    res = run("-m", "derive", "nothing", "--out", "/tmp/eomc-nothing")
    assert res.returncode == 1 and "no model 'nothing'" in res.stderr


# --------------------------------------------------------------------------- derive / new
@pytest.mark.parametrize("cmd", ["derive", "new", "build"])
def test_derive_and_new_have_help(cmd):
    res = run("-m", "runtime", cmd, "--help")
    assert res.returncode == 0 and "usage" in res.stdout.lower(), res.stderr


def test_derive_is_python_m_derive():
    res = run("-m", "runtime", "derive", "leonard")
    assert res.returncode == 0, res.stderr
    assert "leonard: up to date with derive/" in res.stdout
    # a shipped model's file by path is the shipped model: the same manifest, in generated/ (the default
    # for files in the source tree)
    res = run("-m", "runtime", "derive", "derive/models/leonard.py")
    assert res.returncode == 0 and "leonard: up to date with derive/ and leonard.py" in res.stdout, res.stderr
    res = run("-m", "runtime", "derive", "nothing", "--out", "/tmp/eomc-nothing")
    assert res.returncode == 1 and "no model 'nothing'" in res.stderr


def test_new_writes_a_skeleton_that_derives(tmp_path):
    """The skeleton goes into a copy of derive/ (the repository's derive/models stays as it is)."""
    shutil.copytree(REPO / "derive", tmp_path / "derive", ignore=shutil.ignore_patterns("__pycache__"))
    models = tmp_path / "derive" / "models"
    res = run("-m", "runtime", "new", "hover", "--dir", str(models))
    assert res.returncode == 0, res.stderr
    text = (models / "hover.py").read_text()
    assert 'Model("hover"' in text and "$" not in text
    again = run("-m", "runtime", "new", "hover", "--dir", str(models))
    assert again.returncode == 1 and "exists" in again.stderr and (models / "hover.py").read_text() == text
    assert run("-m", "runtime", "new", "Hover-1", "--dir", str(models)).returncode == 2
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    res = subprocess.run([sys.executable, "-m", "derive", "hover", "--out", str(tmp_path / "gen")],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    hover = runtime.load("hover", root=tmp_path / "gen", check_stale=False)
    m, c, V = (hover.param(k) for k in ("m", "c", "V"))
    # steady motion along n1: thrust c V balances the drag, nothing accelerates
    np.testing.assert_allclose(hover.forward_dynamics([0.3, 0, 0], [V, 0, 0], [c * V, 0]), 0, atol=1e-14)
    F, G = hover.linear_model()
    assert F[0, 0] == pytest.approx(-c / m) and G[0, 0] == pytest.approx(1 / m)
    ss = interop.to_statespace(hover, outputs="H_S")
    assert ss.state_labels == ["x_d", "y_d", "theta_d", "x", "y", "theta"] and ss.input_labels == ["F", "tau"]


def test_new_takes_a_path_or_a_name_with_dir(tmp_path, capsys):
    from runtime import cli

    assert cli.main(["new", str(tmp_path / "boat.py"), "--dir", str(tmp_path)]) == 2
    assert "give a path, or a NAME with --dir, not both" in capsys.readouterr().err
    assert cli.main(["new", str(tmp_path / "boat.txt")]) == 2
    assert "a model file ends in .py" in capsys.readouterr().err
    assert cli.main(["new", "boat", "--dir", str(tmp_path)]) == 0
    assert cli.main(["new", str(tmp_path / "sub" / "raft.py")]) == 2
    assert f"{tmp_path / 'sub'} is not a folder" in capsys.readouterr().err
    assert (tmp_path / "boat.py").read_text() == cli.model_skeleton("boat")


def test_outside_a_source_checkout_new_wants_a_path_and_derive_wants_sympy(tmp_path, capsys, monkeypatch):
    import importlib.util

    import runtime.model
    from runtime import cli

    monkeypatch.setattr(runtime.model, "SOURCE_TREE", False)  # an installed wheel: derive/models is no place to write
    assert cli.main(["new", "boat"]) == 2
    assert "give the model file's path (eomc new boat.py)" in capsys.readouterr().err
    assert not (REPO / "derive" / "models" / "boat.py").exists()
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "sympy" else find_spec(name, *a))
    assert cli.main(["derive", "boat.py"]) == 2
    assert "derive needs the derive extra (SymPy): pip install 'eomc[derive]'" in capsys.readouterr().err


def test_build_of_a_folder_without_a_model_is_one_line(tmp_path, capsys):
    from runtime import cli

    assert cli.main(["build", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"eomc: error: {tmp_path} is not a generated model (no manifest.json)"


def test_make_lib_runs_eomc_build():
    """One implementation: the Makefile's lib target is `python -m runtime build` on every model of GENERATED."""
    res = subprocess.run(["make", "-C", str(REPO), "--no-print-directory", "-n", "lib"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    line = next(x for x in res.stdout.splitlines() if "-m runtime build" in x)
    assert line.split()[-3:] == ["generated/homer", "generated/leonard", "generated/whipple"] and "--dry-run" in line


def test_study_options_reach_only_the_studies_that_declare_them(tmp_path):
    res = run("-m", "runtime", "report", "--help")
    assert "--workers N" in res.stdout and "--scheduler ADDRESS" in res.stdout and "--resume" in res.stdout
    res = run("-m", "runtime", "report", "mpc", "--workers", "2", "--out", str(tmp_path))
    assert res.returncode == 2 and "--workers: not an option of mpc" in res.stderr
    res = run("-m", "runtime", "report", "homer", "--only", "robustness", "--runs", "31", "--out", str(tmp_path))
    assert res.returncode == 2 and "--runs 31: the robustness table has 30 combinations" in res.stderr
    assert not (tmp_path / "report.json").exists()


def test_info_says_which_methods_ran_and_which_route_each_function_takes(tmp_path, capsys):
    """A model whose Newton-Euler lacks its joints: the summary names the skipped method and why."""
    from sympy.physics.mechanics import inertia

    from derive.emit import write
    from derive.model import Model
    from derive.pipeline import derive
    from runtime.demo import summary

    md = Model("spinner")
    a, b = md.coordinates("a b")
    N, O = md.inertial_frame("N")
    A = N.orientnew("A", "Axis", [a, N.z])
    B = A.orientnew("B", "Axis", [b, A.x])
    md.body("disc", O, B, md.parameter("m", 2.0, "kg", "mass"), inertia_dyadic=inertia(B, 0.2, 0.1, 0.3))
    (tau,) = md.input("tau")
    md.torque(tau * B.x, "disc")
    write(derive(md, samples=20), tmp_path)
    summary(runtime.load("spinner", root=tmp_path))
    out = capsys.readouterr().out
    assert "methods run: kane, lagrange" in out
    assert "method skipped: newton_euler: model 'spinner': Newton-Euler has" in out
    assert "kinematic tree: 1 bodies, depth 1" in out  # one body on a two-coordinate joint to the ground
    assert "forward_dynamics(q, qd, u, p) -> qdd(2, 1)  [articulated_body]" in out


# --------------------------------------------------------------------------- bad input, one line each
@pytest.mark.parametrize("args, expect", [
    (["info", "homr"], r"^eomc: error: no generated model 'homr' in .*generated; models there: homer, leonard, whipple$"),
    (["report", "homr"], r"^eomc: error: report: no study 'homr'; studies: leonard, homer, mpc"),
])
def test_unknown_model_is_one_line_naming_the_models(capsys, args, expect):
    from runtime import cli

    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and re.match(expect, err.strip()), err


def test_unknown_model_from_the_console_has_no_traceback():
    res = run("-m", "runtime", "info", "homr")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().endswith("models there: homer, leonard, whipple")


@pytest.mark.parametrize("option, value, says", [("--runs", "0", "must be at least 1, got 0"),
                                                 ("--runs", "-30", "must be at least 1, got -30"),
                                                 ("--runs", "3.5", "'3.5' is not an integer"),
                                                 ("--workers", "0", "must be at least 1, got 0")])
def test_counts_below_one_are_usage_errors(capsys, tmp_path, option, value, says):
    from runtime import cli

    with pytest.raises(SystemExit) as exc:
        cli.main(["report", "homer", "--only", "robustness", option, value, "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert f"argument {option}: {says}" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing ran


def test_bad_parameters_and_stale_models_exit_non_zero(capsys, monkeypatch):
    from runtime import cli, demo

    def summary(model):
        model.param_vector({"m1": -1.0})

    monkeypatch.setattr(demo, "summary", summary)
    assert cli.main(["info", "homer"]) == 1
    assert "parameter 'm1' = -1 kg lies outside its domain (0, inf)" in capsys.readouterr().err
    import runtime.model as rm

    monkeypatch.setattr(rm, "derive_sources_hash", lambda *a: "0" * 64)
    assert cli.main(["info", "homer"]) == 1
    assert "stale" in capsys.readouterr().err
