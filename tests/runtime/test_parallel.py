"""The parallel executor: streams by run index, merge checks, portable functions, Dask layouts,
a killed worker, resume after an interruption, a failing run named."""

from __future__ import annotations

import os
import pickle
import signal
import sys

import numpy as np
import pytest

from runtime import parallel as par
from runtime.parallel import Chunk, ChunkResult, ChunkStore

from . import parallel_tasks as tasks

N = 60


def reference_values(n: int = N, root: int = 2024) -> dict:
    """The walk computed run by run in plain numpy (no chunks, no CasADi)."""
    peak, final = np.zeros(n), np.zeros(n)
    for i in range(n):
        a, x, m = 0.5 + 0.4 * np.sin(i), 0.0, 0.0
        for w in par.run_rng(root, i).standard_normal(tasks.STEPS):
            x = a * x + w
            m = max(m, abs(x))
        peak[i], final[i] = m, x
    return {"peak": peak, "final": final}


def study(executor=None, chunk_size=7, task=tasks.walk, **kw) -> dict:
    sh = kw.pop("shared", None) or tasks.shared()
    return par.run_chunks(task, N, chunk_size=chunk_size, shared=sh, prepare=tasks.prepare,
                          executor=executor, progress=False, **kw).rows


# ------------------------------------------------------------------------------ streams, chunks
def test_run_stream_is_the_spawned_child_of_its_index():
    children = np.random.SeedSequence(99).spawn(12)
    for i in (0, 5, 11):
        assert np.array_equal(par.run_seed(99, i).generate_state(4), children[i].generate_state(4))
        assert np.array_equal(par.run_rng(99, i).standard_normal(3),
                              np.random.default_rng(children[i]).standard_normal(3))
    assert not np.array_equal(par.run_rng(99, 1).standard_normal(3), par.run_rng(99, 2).standard_normal(3))


def test_chunks_cover_the_runs_in_order():
    assert par.chunks(10, 4) == [Chunk(0, 4), Chunk(4, 8), Chunk(8, 10)]
    assert par.chunks(3, 10) == [Chunk(0, 3)]
    for bad in ((0, 3), (5, 0), (5, 1.5)):
        with pytest.raises(ValueError):
            par.chunks(*bad)


def test_merge_orders_rows_and_names_missing_and_duplicated_runs():
    parts = [ChunkResult(Chunk(4, 8), {"v": np.arange(4, 8)}, {"s": 2}), ChunkResult(Chunk(0, 4), {"v": np.arange(4)}, {"s": 1})]
    merged = par.merge(parts, 8)
    assert np.array_equal(merged.rows["v"], np.arange(8))
    assert [t["s"] for t in merged.totals] == [1, 2] and merged.chunks == [Chunk(0, 4), Chunk(4, 8)]
    with pytest.raises(ValueError, match=r"missing: 8\.\.9"):
        par.merge(parts, 10)
    with pytest.raises(ValueError, match=r"more than once: 2\.\.3"):
        par.merge(parts + [ChunkResult(Chunk(2, 4), {"v": np.arange(2)}, {"s": 3})], 8)
    with pytest.raises(ValueError, match="expected 4 rows"):
        ChunkResult(Chunk(0, 4), {"v": np.arange(3)})


# ------------------------------------------------------------------------------ in process
def test_values_do_not_depend_on_the_chunk_size():
    ref = reference_values()
    for size in (1, 7, N):
        out = study(chunk_size=size)
        np.testing.assert_allclose(out["peak"], ref["peak"], rtol=1e-12)
        np.testing.assert_allclose(out["final"], ref["final"], rtol=1e-12, atol=1e-12)
        assert np.array_equal(out["index"], np.arange(N))
        assert np.array_equal(out["peak"], study(chunk_size=7)["peak"])


def test_portable_function_pickles_as_its_serialization_and_compiles(tmp_path):
    f = tasks.walk_function()
    pf = par.PortableFunction(f, compile=True, cache=str(tmp_path))
    blob = pickle.dumps(pf)
    assert len(blob) < len(pf.text) + 500
    back = pickle.loads(blob)
    W = np.linspace(-1, 1, tasks.STEPS)[None, :]
    compiled = back.load()
    assert compiled.class_name() != f.class_name()  # an external, not the MX function
    assert list(tmp_path.glob("*.so"))
    np.testing.assert_allclose(np.asarray(compiled(0.7, W)[0]), np.asarray(f(0.7, W)[0]), rtol=1e-14)
    assert back.load() is compiled  # once per process


def test_a_failing_run_is_named_with_its_input():
    def prepare(chunk):
        a = tasks.prepare(chunk)
        a[chunk.indices == 37] = np.nan
        return a

    with pytest.raises(par.ChunkFailed) as info:
        par.run_chunks(tasks.walk, N, chunk_size=10, shared=tasks.shared(), prepare=prepare,
                       describe=lambda i: f"coefficient {prepare(Chunk(i, i + 1))[0]}", progress=False)
    assert info.value.index == 37 and info.value.chunk == Chunk(30, 40)
    assert "run 37 (runs 30..39)" in str(info.value) and "coefficient nan" in str(info.value)


def test_a_run_whose_input_cannot_be_made_is_named():
    def prepare(chunk):
        if 23 in chunk.indices:
            raise ValueError("negative noise level")
        return tasks.prepare(chunk)

    with pytest.raises(par.ChunkFailed, match=r"run 23 \(runs 20\.\.29\) failed: ValueError: negative noise"):
        par.run_chunks(tasks.walk, N, chunk_size=10, shared=tasks.shared(), prepare=prepare, progress=False)


def test_interrupted_study_resumes_from_the_chunks_on_disk(tmp_path):
    sig = {"study": "walk", "runs": N, "chunk": 7}
    seen = []

    def stop_after_two(res):
        seen.append(res)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        study(task=tasks.walk_with_total, store=ChunkStore(tmp_path, sig), on_result=stop_after_two)
    assert len(list(tmp_path.glob("chunk-*.npz"))) == 2
    assert not list(tmp_path.glob(".*"))  # no temporary file left

    computed = []
    res = par.run_chunks(tasks.walk_with_total, N, chunk_size=7, shared=tasks.shared(), prepare=tasks.prepare,
                         store=ChunkStore(tmp_path, sig, resume=True), on_result=computed.append, progress=False)
    assert len(computed) == res.computed == len(par.chunks(N, 7)) - 2
    out = res.rows
    assert [float(t["sum"]) for t in res.totals] == [float(out["peak"][c.start:c.stop].sum()) for c in res.chunks]
    assert all(np.array_equal(out[k], v) for k, v in study().items())
    with pytest.raises(ValueError, match=r"another study .*'runs'"):
        ChunkStore(tmp_path, {**sig, "runs": N + 1}, resume=True)
    ChunkStore(tmp_path, sig)  # without resume: afresh
    assert not list(tmp_path.glob("chunk-*.npz"))


def test_without_dask_the_options_say_what_to_install(monkeypatch):
    assert isinstance(par.make_executor(), par.InProcess)
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(par.DaskMissing, match=r"pip install 'eomc\[dask\]'"):
        par.make_executor(workers=2)


# ------------------------------------------------------------------------------ Dask
@pytest.fixture
def cluster2(dask_cluster):
    dask_cluster.client.wait_for_workers(2, timeout=60)
    return dask_cluster


def test_one_process_two_and_four_workers_are_bit_identical(cluster2, tmp_path):
    sh = tasks.shared(compile=True, cache=str(tmp_path))
    one = study(shared=sh)
    two = study(cluster2, shared=sh)
    with par.DaskExecutor(workers=4, dashboard=False, quiet=True) as ex4:
        assert ex4.workers == 4
        four = study(ex4, shared=sh)
    for name in ("peak", "final", "index"):
        assert np.array_equal(one[name], two[name]) and np.array_equal(one[name], four[name])
    np.testing.assert_allclose(one["peak"], reference_values()["peak"], rtol=1e-12)


def test_a_killed_worker_has_its_chunks_recomputed_once(tmp_path):
    """On a cluster of its own: the killed worker's restart must not race the shared cluster's other tests."""
    with par.DaskExecutor(workers=2, dashboard=False, quiet=True) as ex:
        ex.client.wait_for_workers(2, timeout=60)
        _killed_worker_study(ex, tmp_path)


def _killed_worker_study(cluster, tmp_path) -> None:
    sh = tasks.shared(log=str(tmp_path))
    killed = []

    def kill_the_sender(res):
        if not killed:
            pid = int(res.rows["pid"][0])
            assert pid != os.getpid()
            os.kill(pid, signal.SIGKILL)  # it has already started its next chunk
            killed.append(pid)

    arrived: dict[int, int] = {}

    def count_and_kill(res):
        arrived[res.chunk.start] = arrived.get(res.chunk.start, 0) + 1
        kill_the_sender(res)

    out = study(cluster, task=tasks.slow_walk, chunk_size=5, shared=sh, on_result=count_and_kill)
    ref = study(shared=tasks.shared())
    assert all(np.array_equal(out[k], ref[k]) for k in ("peak", "final", "index"))
    starts = [p.name.split("-") for p in tmp_path.iterdir()]
    on_killed = {int(c) for c, pid in starts if int(pid) == killed[0]}
    finished_elsewhere = {int(c) for c, pid in zip(out["index"][::5], out["pid"][::5]) if pid != killed[0]}
    assert on_killed & finished_elsewhere, "no chunk was running on the killed worker"
    ran = {c: sum(int(s) == c for s, _ in starts) for c in range(0, N, 5)}
    assert all(n >= 1 for n in ran.values()) and any(ran[c] >= 2 for c in on_killed & finished_elsewhere)
    assert arrived == {c: 1 for c in range(0, N, 5)}  # started twice, delivered and merged once


class _Twice(par.InProcess):
    """An executor that delivers one chunk twice (as a lost result resent by a cluster might)."""

    def imap(self, task, shared, jobs, window=None):
        for chunk, values, err in super().imap(task, shared, jobs, window):
            yield chunk, values, err
            if chunk.start == 14:
                yield chunk, values, err


def test_a_chunk_delivered_twice_fails_the_merge():
    with pytest.raises(ValueError, match=r"merge: 7 run\(s\) counted more than once: 14\.\.20"):
        study(_Twice())


def test_a_failing_run_on_a_worker_is_named(cluster2):
    def prepare(chunk):
        a = tasks.prepare(chunk)
        a[chunk.indices == 12] = np.inf
        return a

    with pytest.raises(par.ChunkFailed, match=r"run 12 \(runs 10\.\.19\) failed: ValueError"):
        par.run_chunks(tasks.walk, N, chunk_size=10, shared=tasks.shared(), prepare=prepare,
                       executor=cluster2, progress=False)


def test_a_running_scheduler_by_address(cluster2, capsys):
    address = cluster2.cluster.scheduler_address
    with par.make_executor(scheduler=address) as ex:
        assert ex.task_threads == 1
        out = study(ex)
    err = capsys.readouterr().err
    assert f"Dask scheduler {address}; dashboard: " in err
    assert all(np.array_equal(out[k], v) for k, v in study().items())
