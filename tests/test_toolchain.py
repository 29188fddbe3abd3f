"""Without a C toolchain the suite fails at once and says what to install, unless asked not to."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests import toolchain

REPO = Path(__file__).resolve().parents[1]
PROBE = "tests/runtime/test_parallel.py::test_chunks_cover_the_runs_in_order"  # quick, needs no compiler


def _pytest(env_changes: dict) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != toolchain.OPT_OUT}
    env.update(env_changes)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", PROBE], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("how", ["CC names a missing compiler", "PATH without gcc and make"])
def test_missing_compiler_fails_the_run_and_says_what_to_install(tmp_path, how):
    env = {"CC": str(tmp_path / "no-such-cc")} if how.startswith("CC") else {"PATH": str(tmp_path)}
    res = _pytest(env)
    out = res.stdout + res.stderr
    assert res.returncode != 0 and "passed" not in out, out
    assert "the compiled tests need a C compiler and make; not found:" in out and "apt-get install gcc make" in out
    assert ("no-such-cc" in out) if how.startswith("CC") else ("gcc, make" in out)


def test_the_explicit_opt_out_runs_without_them(tmp_path):
    res = _pytest({"CC": str(tmp_path / "no-such-cc"), toolchain.OPT_OUT: "1"})
    assert res.returncode == 0 and "1 passed" in res.stdout, res.stdout + res.stderr
