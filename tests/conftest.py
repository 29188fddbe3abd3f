"""Shared fixtures: derivations are cached per session (they take seconds)."""

from __future__ import annotations

import functools
import os

import pytest

from . import toolchain


def pytest_configure(config) -> None:
    """Fail early without a C toolchain, unless the run opted out explicitly."""
    absent = toolchain.missing()
    if absent and os.environ.get(toolchain.OPT_OUT) != "1":
        raise pytest.UsageError(toolchain.message(absent))


@functools.cache
def derivation(name: str):
    from derive.pipeline import derive, load_model

    return derive(load_model(name))


@pytest.fixture(scope="session")
def leonard_derivation():
    return derivation("leonard")


@pytest.fixture(scope="session")
def leonard():
    import runtime

    return runtime.load("leonard")


@pytest.fixture(scope="session")
def dask_cluster():
    """One Dask LocalCluster of two worker processes for the whole session (skipped without Dask)."""
    pytest.importorskip("distributed")
    from runtime.parallel import DaskExecutor

    with DaskExecutor(workers=2, dashboard=False, quiet=True) as ex:
        yield ex


@pytest.fixture(scope="session")
def quadrotor(tmp_path_factory):
    """The test quadrotor (tests/models/quadrotor.py) derived, emitted into a temporary folder and loaded."""
    import runtime
    from derive.emit import write
    from derive.pipeline import derive

    from .models import quadrotor as description

    root = tmp_path_factory.mktemp("quadrotor")
    return runtime.load(write(derive(description.build()), root).name, root=root)
