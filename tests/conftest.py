"""Shared fixtures: derivations are cached per session (they take seconds)."""

from __future__ import annotations

import functools

import pytest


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
