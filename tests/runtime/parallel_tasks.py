"""Small chunk tasks for the parallel tests (module level: Dask workers import them by name)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import casadi as ca
import numpy as np

from runtime.parallel import Block, Chunk, PortableFunction, run_rng

STEPS = 40


def walk_function(steps: int = STEPS) -> ca.Function:
    """``(a, W (1, steps)) -> [max |x|, x_final]`` of ``x+ = a x + w`` from 0 (one run)."""
    x, w, a = ca.SX.sym("x", 2), ca.SX.sym("w"), ca.SX.sym("a")
    xn = a * x[0] + w
    step = ca.Function("walk_step", [x, w, a], [ca.vertcat(xn, ca.fmax(x[1], ca.fabs(xn)))])
    acc = step.mapaccum("walk", steps, [0], [0])
    A, W = ca.MX.sym("a"), ca.MX.sym("W", 1, steps)
    X = acc(ca.MX.zeros(2), W, ca.repmat(A, 1, steps))
    return ca.Function("walk", [A, W], [X[1, -1], X[0, -1]])


def shared(compile: bool = False, cache: str | None = None, root: int = 2024, log: str | None = None) -> dict:
    return {"f": PortableFunction(walk_function(), compile=compile, cache=cache), "root": root, "log": log}


def prepare(chunk: Chunk) -> np.ndarray:
    """The chunk's parameter block: the walk's coefficient per run."""
    return 0.5 + 0.4 * np.sin(chunk.indices)


def walk(shared: dict, chunk: Chunk, a: np.ndarray) -> dict:
    """One compiled call for the chunk; run ``i`` draws from its own stream."""
    if not np.all(np.isfinite(a)):
        raise ValueError("walk: coefficient is not finite")
    W = np.concatenate([run_rng(shared["root"], i).standard_normal(STEPS) for i in chunk.indices])
    f = shared["f"].load().map(len(chunk))
    peak, final = f(a[None, :], W[None, :])
    return {"peak": np.asarray(peak).ravel(), "final": np.asarray(final).ravel(), "index": chunk.indices}


def slow_walk(shared: dict, chunk: Chunk, a: np.ndarray) -> dict:
    """:func:`walk` after a pause (so a worker can be killed in the middle), with its pid.

    Each start is marked in the folder ``shared['log']`` as ``<chunk start>-<pid>``.
    """
    (Path(shared["log"]) / f"{chunk.start}-{os.getpid()}").touch()
    time.sleep(0.4)
    out = walk(shared, chunk, a)
    out["pid"] = np.full(len(chunk), os.getpid())
    return out


def walk_with_total(shared: dict, chunk: Chunk, a: np.ndarray) -> Block:
    """:func:`walk` with the chunk's sum of peaks as a per-chunk total."""
    rows = walk(shared, chunk, a)
    return Block(rows, {"sum": rows["peak"].sum()})
