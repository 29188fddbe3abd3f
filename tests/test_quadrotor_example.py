"""The quadrotor-hover page's example (docs/examples/quadrotor/) runs, with fewer runs and a shorter horizon.

The model file is derived from its own folder as a user's would be; the script's functions run on
it. Checked: the hover thrusts against the closed form ``(m + m_L) g / 4``, the LQR's
nominal run back at hover, the limited runs inside the thrust range (and on it for a while),
the MPC inside its bounds and back at hover.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

import runtime
from derive.emit import write
from derive.pipeline import derive

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "quadrotor"


def _module(name: str):
    spec = importlib.util.spec_from_file_location(f"quadrotor_example_{name}", EXAMPLE / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    root = tmp_path_factory.mktemp("quadrotor_example")
    model = runtime.load(write(derive(_module("quadrotor_slung").build()), root).name, root=root)
    return model, _module("hover")


def test_hover_lqr_and_mpc(example):
    model, hover = example
    point = hover.hover(model)
    mass = sum(model.param(k) for k in ("m", "m_L"))
    np.testing.assert_allclose(point.u, np.full(4, mass * model.param("g") / 4), rtol=1e-12)
    np.testing.assert_allclose(model.nominal_input(), point.u, rtol=1e-12)
    design, loop, res = hover.lqr_runs(model, point, runs=6, steps=250, backend="sx")
    z = res.trace["z"]
    x, alpha = state_names_index(model, "x"), state_names_index(model, "alpha")
    assert z[0, 0, x] == pytest.approx(0.3) and z[0, 0, alpha] == pytest.approx(np.radians(10.0))
    np.testing.assert_allclose(res.final[0], design.z0, atol=1e-2)  # the nominal run is back at hover (0.3 m -> 1 mm)
    assert abs(res.final[0, x]) < 2e-3
    lo, hi = (f * point.u[0] for f in hover.THRUST_RANGE)
    U = res.trace["u"]
    assert U[0].max() > hi and U[0].min() < lo  # unlimited, the law asks for more than the rotors give
    assert U[1:].max() <= hi + 1e-12 and U[1:].min() >= lo - 1e-12
    assert np.all(res.saturated_fraction[1:] > 0) and res.saturated_fraction[0] == 0
    assert np.all(np.abs(res.final[1:, [x, alpha]]) < 0.05)  # noisy, late and limited, still near hover
    mpc, run = hover.mpc_run(model, point, loop, steps=150)
    assert run.u.max() <= hi + 1e-5 and run.u.min() >= lo - 1e-5 and mpc.stats.fallbacks == 0
    assert abs(run.x[-1, x]) < 0.02 and abs(run.x[-1, alpha]) < 0.02


def state_names_index(model, name: str) -> int:
    from runtime.state_feedback import state_names

    return state_names(model).index(name)


def test_the_page_as_a_user_follows_it(tmp_path):
    """In a folder of one's own, the page's commands: eomc derive, eomc build, python hover.py (short)."""
    import os
    import shutil
    import subprocess

    from tests.test_project import eomc, ok

    for name in ("quadrotor_slung.py", "hover.py"):
        shutil.copy(EXAMPLE / name, tmp_path / name)
    ok(eomc(tmp_path, "derive", "quadrotor_slung.py", "--out", "build"))
    ok(eomc(tmp_path, "build", "build/quadrotor_slung"))
    env = dict(os.environ, PYTHONPATH=str(EXAMPLE.parents[2]), OPENBLAS_NUM_THREADS="1", MPLBACKEND="Agg")
    res = subprocess.run([sys.executable, "hover.py", "--runs", "3", "--steps", "150", "--backend", "sx"], cwd=tmp_path,
                         env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "LQR: 3 runs of" in res.stdout and "fallbacks 0" in res.stdout
    assert runtime.load(tmp_path / "build" / "quadrotor_slung").backend == "lib"  # eomc build's library is taken
    assert (tmp_path / "hover_lqr.png").stat().st_size > 10_000 and (tmp_path / "hover_mpc.png").stat().st_size > 10_000
