"""examples/embed: the generated C, compiled by gcc without CasADi, agrees with the runtime.

The example program evaluates pd_control and forward_dynamics (with the pd_control input) at
a state from its command line; its printed results must match ``runtime.load("homer")`` to
1e-12 relative at random states on the constraint manifold (both pivot layouts, perturbed
parameters).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

import runtime
from tests.oracles import homer_thesis as ho
from tests.toolchain import needs_c

EMBED = Path(__file__).resolve().parent.parent / "examples" / "embed"
pytestmark = needs_c


@pytest.fixture(scope="module")
def program(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("embed") / "homer_embed"
    build = subprocess.run(["make", "-s", "-C", str(EMBED), f"OUT={out}"], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    assert "warning" not in build.stderr, build.stderr  # compiles cleanly with -Wall
    return out


@pytest.fixture(scope="module")
def homer():
    return runtime.load("homer")


def _run(program: Path, values) -> dict[str, np.ndarray]:
    res = subprocess.run([str(program), *(repr(float(v)) for v in values)], capture_output=True, text=True,
                         timeout=30)
    assert res.returncode == 0, res.stderr
    lines = dict(line.split(maxsplit=1) for line in res.stdout.strip().splitlines())
    return {k: np.array(v.split(), dtype=float) for k, v in lines.items()}


@pytest.mark.parametrize("layout", [{}, {"phi1": 0.2, "phi2": 2.3, "phi3": 4.0}], ids=["symmetric", "asymmetric"])
def test_c_program_matches_runtime(program, homer, layout):
    rng = np.random.default_rng(17)
    for _ in range(3):
        params = dict(layout, m1=ho.defaults()["m1"] * rng.uniform(0.8, 1.2), J=0.2 * rng.uniform(0.8, 1.2))
        p = homer.param_vector(params)
        q = rng.uniform(-np.pi, np.pi, 6)
        qd = ho.manifold_velocity(q, rng.normal(size=3) * [0.3, 0.3, 0.5], params)
        r, e, ed = rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.05
        Kp, Kd = rng.uniform(5, 30, 3), rng.uniform(1, 10, 3)
        got = _run(program, np.concatenate([q, qd, r, e, ed, Kp, Kd, p]))
        u = homer.pd_control(q, qd, r, e, ed, Kp, Kd, p)
        qdd = homer.forward_dynamics(q, qd, u, p)
        for name, ref in (("u", u), ("qdd", qdd)):
            assert got[name].shape == ref.shape
            assert np.linalg.norm(got[name] - ref) <= 1e-12 * np.linalg.norm(ref), name
        np.testing.assert_allclose(got["qdd"][:3], r - Kp * e - Kd * ed, rtol=1e-9, atol=1e-12)


def test_c_program_rejects_bad_arguments(program):
    short = subprocess.run([str(program), "1", "2"], capture_output=True, text=True)
    assert short.returncode == 2 and "expected 43 numbers" in short.stderr and "p[16]" in short.stderr
    bad = subprocess.run([str(program), *["0"] * 42, "nan"], capture_output=True, text=True)
    assert bad.returncode == 2 and "argument 43" in bad.stderr
