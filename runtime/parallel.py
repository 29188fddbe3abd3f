"""Embarrassingly parallel studies: blocks of runs in process or on a Dask cluster.

A study of ``n`` independent runs (Monte Carlo runs, sweep grid points, variants) is cut into
chunks of consecutive run indices (:func:`chunks`). A chunk is computed by a *task*: a
module-level function ``compute(shared, chunk, payload) -> {name: array}`` whose arrays have one
row per run of the chunk. ``shared`` travels once per worker (compiled functions in portable
form, :class:`PortableFunction`, and small constants); ``payload`` is the chunk's parameter
block and seeds, made by the driver just before the chunk is sent (so memory does not grow with
the number of runs). Nothing else is shipped: no closure over the driver's state.

Results do not depend on the layout:

* each run draws from its own stream, a function of the study's root seed and the run index
  only (:func:`run_rng`: ``SeedSequence(root, spawn_key=(index,))``, the same stream as
  ``SeedSequence(root).spawn(index + 1)[index]``);
* chunk boundaries depend on the chunk size only, never on the number of workers;
* every chunk result carries the run indices it covers, and :func:`merge` checks that each
  index appears exactly once before the rows are put in index order.

Executors (:func:`make_executor`): :class:`InProcess` (default, chunks one after the other) or
:class:`DaskExecutor` (``dask.distributed``: a ``LocalCluster`` of ``workers`` processes, or an
existing scheduler by address). Dask is optional (``pip install eomc[dask]``). A worker that dies
has its chunks recomputed by Dask elsewhere; a result arrives once per chunk.

:class:`ChunkStore` keeps finished chunks on disk (atomic writes), so an interrupted study
continues where it stopped (``resume=True``); :func:`run_chunks` drives it all, with one
progress bar over chunks (runs per second), and reports a failing chunk with the run index and
its input.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import casadi as ca

__all__ = [
    "Chunk", "Block", "ChunkResult", "StudyResult", "chunks", "merge", "run_seed", "run_rng", "PortableFunction",
    "ChunkStore", "ChunkFailed", "DaskMissing", "InProcess", "DaskExecutor", "make_executor",
    "run_chunks", "Parallel", "DASK_HINT",
]

DASK_HINT = "pip install 'eomc[dask]'"
LOST_RETRIES = 3  # times a chunk is sent again when the worker holding its payload died
Task = Callable[[Any, "Chunk", Any], "Block | Mapping[str, np.ndarray]"]


# =========================================================================== chunks and streams
@dataclass(frozen=True, order=True)
class Chunk:
    """Consecutive run indices ``start .. stop - 1`` of a study."""

    start: int
    stop: int

    def __post_init__(self) -> None:
        if not (0 <= self.start < self.stop):
            raise ValueError(f"Chunk: need 0 <= start < stop, got {self.start}, {self.stop}")

    def __len__(self) -> int:
        return self.stop - self.start

    @property
    def indices(self) -> np.ndarray:
        """The run indices, in order."""
        return np.arange(self.start, self.stop)

    def __str__(self) -> str:
        return f"runs {self.start}..{self.stop - 1}"


def chunks(n_runs: int, size: int) -> list[Chunk]:
    """``n_runs`` indices cut into chunks of ``size`` (the last may be shorter)."""
    if int(n_runs) != n_runs or n_runs < 1 or int(size) != size or size < 1:
        raise ValueError(f"chunks: need integers n_runs >= 1 and size >= 1, got {n_runs!r}, {size!r}")
    return [Chunk(i, min(i + int(size), int(n_runs))) for i in range(0, int(n_runs), int(size))]


def run_seed(root: int | Sequence[int], index: int) -> np.random.SeedSequence:
    """The seed sequence of run ``index``: ``SeedSequence(root).spawn(...)[index]`` in O(1)."""
    return np.random.SeedSequence(root, spawn_key=(int(index),))


def run_rng(root: int | Sequence[int], index: int) -> np.random.Generator:
    """Run ``index``'s random generator (depends on ``root`` and ``index`` only)."""
    return np.random.default_rng(run_seed(root, index))


@dataclass
class Block:
    """What a task may return: per-run ``rows`` and per-chunk ``totals`` (partial sums).

    A task that has only rows may return the ``rows`` dict itself. Totals are handed back in
    chunk order, so a reduction over them does not depend on the order chunks finish in.
    """

    rows: dict[str, np.ndarray]
    totals: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class ChunkResult:
    """A chunk's values: ``rows`` arrays have ``len(chunk)`` rows (run ``chunk.start`` first)."""

    chunk: Chunk
    rows: dict[str, np.ndarray]
    totals: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, v in self.rows.items():
            if np.ndim(v) < 1 or np.shape(v)[0] != len(self.chunk):
                raise ValueError(f"chunk {self.chunk}: result {name!r} has shape {np.shape(v)}, "
                                 f"expected {len(self.chunk)} rows (one per run)")

    @classmethod
    def of(cls, chunk: Chunk, out: Block | Mapping[str, Any]) -> ChunkResult:
        """From a task's return value."""
        if not isinstance(out, Block):
            out = Block(dict(out))
        as_arrays = lambda d: {k: np.asarray(v) for k, v in d.items()}  # noqa: E731
        return cls(chunk, as_arrays(out.rows), as_arrays(out.totals))


@dataclass
class StudyResult:
    """Every chunk of a study, checked and in run-index order.

    Attributes
    ----------
    rows : dict of arrays
        Per-run values, ``n_runs`` rows each, run 0 first.
    totals : list of dict
        Per-chunk totals, in chunk order.
    chunks : list of Chunk
    computed : int
        Chunks computed by this call (the others came from the store).
    seconds : float
        Wall time of the call.
    """

    rows: dict[str, np.ndarray]
    totals: list[dict[str, np.ndarray]]
    chunks: list[Chunk]
    computed: int = 0
    seconds: float = 0.0


def merge(results: Sequence[ChunkResult], n_runs: int) -> StudyResult:
    """Rows of every chunk in run-index order, after checking each index occurs exactly once.

    Raises
    ------
    ValueError
        Naming the missing or duplicated run indices, or differing result names.
    """
    if not results:
        raise ValueError(f"merge: no chunk results for {n_runs} runs")
    seen = np.zeros(int(n_runs), dtype=np.int64)
    for r in results:
        if r.chunk.stop > n_runs:
            raise ValueError(f"merge: chunk {r.chunk} lies beyond the study's {n_runs} runs")
        seen[r.chunk.start:r.chunk.stop] += 1
    for what, bad in (("missing", seen == 0), ("counted more than once", seen > 1)):
        if bad.any():
            idx = np.flatnonzero(bad)
            raise ValueError(f"merge: {idx.size} run(s) {what}: {_ranges(idx)}")
    names = (set(results[0].rows), set(results[0].totals))
    for r in results:
        if (set(r.rows), set(r.totals)) != names:
            raise ValueError(f"merge: chunk {r.chunk} has results {sorted(r.rows)} + {sorted(r.totals)}, "
                             f"others {sorted(names[0])} + {sorted(names[1])}")
    ordered = sorted(results, key=lambda r: r.chunk)
    rows = {n: np.concatenate([r.rows[n] for r in ordered]) for n in sorted(names[0])}
    return StudyResult(rows, [r.totals for r in ordered], [r.chunk for r in ordered])


def _ranges(idx: np.ndarray, most: int = 5) -> str:
    """``0..9, 20..29`` for sorted indices (the first ``most`` ranges)."""
    cuts = np.flatnonzero(np.diff(idx) != 1) + 1
    parts = [f"{g[0]}..{g[-1]}" if len(g) > 1 else f"{g[0]}" for g in np.split(idx, cuts)]
    return ", ".join(parts[:most]) + (f", ... ({len(parts)} ranges)" if len(parts) > most else "")


# =========================================================================== portable functions
_LOADED: dict[tuple, Any] = {}
_LOAD_LOCK = threading.Lock()


class PortableFunction:
    """A CasADi function in the form that travels to workers: ``Function.serialize()``.

    Pickles as that text only. :meth:`load` rebuilds it once per process; with
    ``compile=True`` the worker generates its C and compiles it once into its own cache
    folder (:func:`runtime.casadi_tools.compile_c`: keyed by the source's hash, so
    processes sharing a folder compile once).

    Parameters
    ----------
    f : casadi.Function
        A function CasADi can serialize (SX or MX; not a ``casadi.external``).
    compile : bool
        Load it on the worker as compiled C (``True``) or CasADi's virtual machine.
    cache : path, optional
        Compile cache folder on the worker (default: the runtime's cache folder there).
    """

    def __init__(self, f: ca.Function, compile: bool = True, cache: str | None = None) -> None:
        self.name = f.name()
        self.text = f.serialize()
        self.compile = bool(compile)
        self.cache = None if cache is None else str(cache)
        self.key = hashlib.sha256(self.text.encode()).hexdigest()[:20]

    def __getstate__(self) -> dict:
        return {"name": self.name, "text": self.text, "compile": self.compile, "cache": self.cache,
                "key": self.key}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    def __repr__(self) -> str:
        return f"PortableFunction({self.name!r}, {'C' if self.compile else 'VM'}, {len(self.text)} chars)"

    def load(self) -> ca.Function:
        """The function, ready to call (built once per process)."""
        key = (self.key, self.compile, self.cache)
        with _LOAD_LOCK:
            if key not in _LOADED:
                import casadi as ca

                f = ca.Function.deserialize(self.text)
                if self.compile:
                    from runtime.casadi_tools import compile_c

                    f, _ = compile_c(f, self.cache)
                _LOADED[key] = f
            return _LOADED[key]


# =========================================================================== on-disk chunks
class ChunkStore:
    """Finished chunks of one study in a folder, for ``--resume``.

    Each chunk is one ``.npz`` written to a temporary name and renamed (an interrupted write
    leaves no partial chunk). ``study.json`` holds the study's signature; chunks of a study
    with another signature are never mixed in.

    Parameters
    ----------
    folder : path
    signature : mapping
        JSON-serializable description of everything the results depend on (study, run
        count, chunk size, root seed, settings).
    resume : bool
        Keep the chunks already there (if the signature matches); otherwise start afresh.
    """

    def __init__(self, folder: Path | str, signature: Mapping[str, Any], resume: bool = False) -> None:
        self.folder = Path(folder)
        self.signature = json.loads(json.dumps(signature, sort_keys=True, default=_jsonable))
        self.folder.mkdir(parents=True, exist_ok=True)
        meta = self.folder / "study.json"
        if resume and meta.exists():
            old = json.loads(meta.read_text())
            if old != self.signature:
                diff = sorted(k for k in set(old) | set(self.signature) if old.get(k) != self.signature.get(k))
                raise ValueError(f"--resume: {self.folder} holds chunks of another study (differs in {diff}); "
                                 f"drop --resume to start afresh or use another output folder")
        else:
            for p in self.folder.glob("chunk-*.npz"):
                p.unlink()
            _atomic_write(meta, json.dumps(self.signature, indent=1, sort_keys=True).encode())

    def _path(self, chunk: Chunk) -> Path:
        return self.folder / f"chunk-{chunk.start:010d}-{chunk.stop:010d}.npz"

    def save(self, result: ChunkResult) -> None:
        """Write one chunk's result atomically."""
        import io

        buf = io.BytesIO()
        # allow_pickle is the default, named so that the type checker matches no array to it
        np.savez(buf, allow_pickle=True, **{f"rows.{k}": v for k, v in result.rows.items()},
                 **{f"totals.{k}": v for k, v in result.totals.items()})
        _atomic_write(self._path(result.chunk), buf.getvalue())

    def load(self, wanted: Sequence[Chunk]) -> dict[Chunk, ChunkResult]:
        """The stored results among ``wanted`` (chunks stored with other bounds are ignored)."""
        out = {}
        for c in wanted:
            p = self._path(c)
            if p.exists():
                with np.load(p) as z:
                    part: dict[str, dict[str, np.ndarray]] = {"rows": {}, "totals": {}}
                    for k in z.files:
                        kind, name = k.split(".", 1)
                        part[kind][name] = z[k]
                out[c] = ChunkResult(c, part["rows"], part["totals"])
        return out


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return repr(v)


# =========================================================================== executors
class DaskMissing(RuntimeError):
    """Dask was asked for but is not installed."""


class InProcess:
    """Chunks one after the other in this process (the default)."""

    workers = 1
    description = "in process"
    task_threads: int | None = None  # the study's own default

    def imap(self, task: Task, shared: Any, jobs: Iterator[tuple[Chunk, Any]], window: int | None = None
             ) -> Iterator[tuple[Chunk, Any, BaseException | None]]:
        """``(chunk, values, error)`` per job, as they finish."""
        for chunk, payload in jobs:
            try:
                yield chunk, task(shared, chunk, payload), None
            except Exception as exc:  # reported with the run index by run_chunks
                yield chunk, None, exc

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DaskExecutor:
    """Chunks as tasks on a ``dask.distributed`` cluster.

    Parameters
    ----------
    workers : int, optional
        Start a ``LocalCluster`` of this many worker processes (one thread each).
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``) instead.
    dashboard : bool
        Serve the dashboard (its address is printed).
    quiet : bool
        Print nothing (tests).

    Notes
    -----
    ``shared`` is scattered once to every worker, each chunk's payload to one worker; at most
    ``window`` chunks are in flight (default: two per worker thread), so the driver prepares
    payloads as the study advances. Dask reschedules the tasks of a worker that dies; a chunk
    whose payload died with it is sent again. A result arrives once per chunk.
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None, dashboard: bool = True,
                 quiet: bool = False) -> None:
        if (workers is None) == (scheduler is None):
            raise ValueError("DaskExecutor: give either workers (a LocalCluster) or scheduler (an address)")
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise DaskMissing(f"--workers/--scheduler need Dask: {DASK_HINT}") from exc
        self.cluster, self._dashboard = None, dashboard
        if scheduler is not None:
            self.client = Client(scheduler)
            self.description = f"Dask scheduler {scheduler}"
        else:
            assert workers is not None  # exactly one of workers and scheduler (checked above)
            if int(workers) != workers or workers < 1:
                raise ValueError(f"--workers must be an integer >= 1, got {workers!r}")
            import dask

            # a free port either way (the scheduler's HTTP server runs even without a dashboard); a
            # task is one compiled call, so the workers' statistical Python profiler only costs CPU
            with dask.config.set({"distributed.worker.profile.enabled": False}):
                self.cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                                            dashboard_address=":0",
                                            scheduler_kwargs={"dashboard": dashboard and _has_bokeh()})
            self.client = Client(self.cluster)
            self.description = f"Dask LocalCluster, {workers} worker process(es)"
        if not quiet:
            print(f"{self.description}; dashboard: {self.dashboard_link}", file=sys.stderr)

    @property
    def task_threads(self) -> int:
        """Threads a task may use: the cores a LocalCluster worker has to itself, else 1."""
        if self.cluster is None:
            return 1
        return max(1, (os.cpu_count() or 1) // max(1, len(self.cluster.workers)))

    @property
    def dashboard_link(self) -> str:
        """Address of the Dask dashboard (or why there is none)."""
        if not _has_bokeh():
            return "not served (pip install bokeh)"
        if not self._dashboard:
            return "off"
        return self.client.dashboard_link

    @property
    def workers(self) -> int:
        """Worker threads now in the cluster (at least 1)."""
        info = self.client.scheduler_info(n_workers=-1) if _accepts_n_workers(self.client) else \
            self.client.scheduler_info()
        return max(1, sum(w.get("nthreads", 1) for w in info.get("workers", {}).values()))

    def imap(self, task: Task, shared: Any, jobs: Iterator[tuple[Chunk, Any]], window: int | None = None
             ) -> Iterator[tuple[Chunk, Any, BaseException | None]]:
        """``(chunk, values, error)`` per job, as they finish; ``window`` chunks in flight at most."""
        from distributed import as_completed

        [shared_f] = self.client.scatter([shared], broadcast=True, hash=False)  # one object, not per key
        token = os.urandom(4).hex()
        pending: dict = {}  # key -> (chunk, payload, payload future, task future, attempt)
        jobs = iter(jobs)
        ac = as_completed([], with_results=False)

        def submit(chunk: Chunk, payload: Any, attempt: int = 0) -> None:
            # payloads go by scatter: passed inline, the scheduler process keeps every task's
            # arguments (dask/distributed#8859) and the driver's memory grows with the chunks
            [data] = self.client.scatter([payload], hash=False)
            fut = self.client.submit(task, shared_f, chunk, data, pure=False,
                                     key=f"chunk-{chunk.start}-{chunk.stop}-{token}-{attempt}")
            pending[fut.key] = (chunk, payload, data, fut, attempt)
            ac.add(fut)

        def top_up() -> None:
            """Submit until ``window`` chunks (default two per worker thread now) are in flight."""
            limit = window or 2 * self.workers
            while len(pending) < limit:
                job = next(jobs, None)
                if job is None:
                    return
                submit(*job)

        try:
            top_up()
            for fut in ac:
                chunk, payload, data, _, attempt = pending.pop(fut.key)
                try:
                    values, err = fut.result(), None
                except Exception as exc:  # the task's own error, or the cluster's (KilledWorker)
                    values, err = None, exc
                fut.release()
                data.release()
                if err is not None and _is_lost_data(err) and attempt < LOST_RETRIES:
                    submit(chunk, payload, attempt + 1)  # its payload died with a worker: send it again
                    continue
                top_up()
                yield chunk, values, err
        finally:
            self.client.cancel([p[3] for p in pending.values()], force=True)
            shared_f.release()

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _has_bokeh() -> bool:
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


def _accepts_n_workers(client) -> bool:
    import inspect

    return "n_workers" in inspect.signature(client.scheduler_info).parameters


def make_executor(workers: int | None = None, scheduler: str | None = None,
                  quiet: bool = False) -> InProcess | DaskExecutor:
    """The executor the options ask for: in process (neither), a LocalCluster or a scheduler.

    Raises
    ------
    DaskMissing
        When Dask is asked for but not installed (the message says what to install).
    """
    if workers is None and scheduler is None:
        return InProcess()
    if workers is not None and scheduler is not None:
        raise ValueError("give --workers (start a LocalCluster) or --scheduler (use a running one), not both")
    return DaskExecutor(workers=workers, scheduler=scheduler, quiet=quiet)


# =========================================================================== the driver
class ChunkFailed(RuntimeError):
    """A chunk failed; names the run index (when found), its input and the cause."""

    def __init__(self, chunk: Chunk, index: int | None, run_input: str | None, cause: BaseException) -> None:
        self.chunk, self.index, self.run_input, self.cause = chunk, index, run_input, cause
        where = f"run {index} ({chunk})" if index is not None else str(chunk)
        what = f"; input: {run_input}" if run_input else ""
        super().__init__(f"{where} failed: {type(cause).__name__}: {cause}{what}")


def run_chunks(task: Task, n_runs: int, *, chunk_size: int, shared: Any = None,
               prepare: Callable[[Chunk], Any] | None = None, describe: Callable[[int], str] | None = None,
               executor: InProcess | DaskExecutor | None = None, store: ChunkStore | None = None,
               progress: bool = True,
               label: str = "chunks", unit: str = "runs",
               on_result: Callable[[ChunkResult], None] | None = None) -> StudyResult:
    """Compute every chunk of a study: per-run rows in run-index order, totals in chunk order.

    Parameters
    ----------
    task : callable
        Module-level ``task(shared, chunk, payload)`` returning ``{name: (len(chunk), ...) array}``
        or a :class:`Block` (rows and per-chunk totals).
    n_runs, chunk_size : int
        Runs of the study and runs per chunk (the chunk bounds depend on these only).
    shared : object
        Sent once to every worker (portable functions, small constants).
    prepare : callable, optional
        ``prepare(chunk) -> payload`` in the driver, just before the chunk is sent (default:
        ``None`` payload).
    describe : callable, optional
        ``describe(index) -> str``: the input of run ``index``, for error messages.
    executor : InProcess or DaskExecutor, optional
        Default :class:`InProcess`.
    store : ChunkStore, optional
        Chunks already there are not recomputed; new ones are written as they finish.
    progress : bool
        One tqdm bar over chunks with runs per second (on stderr).
    label, unit : str
        The bar's title and what a run is called in its rate (``runs``, ``points``).
    on_result : callable, optional
        Called with each new chunk result as it arrives (tests use it to inject faults).

    Returns
    -------
    StudyResult

    Raises
    ------
    ChunkFailed
        The first chunk that fails, with the failing run's index and input when the failure
        can be narrowed to one run (the chunk is re-run here, bisected).
    KeyboardInterrupt
        After saying how many chunks are on disk (``--resume`` continues from them).
    """
    executor = executor or InProcess()
    prepare = prepare or (lambda chunk: None)
    todo = chunks(n_runs, chunk_size)
    done = store.load(todo) if store is not None else {}
    left = [c for c in todo if c not in done]
    results = list(done.values())  # every arrival kept: a chunk delivered twice fails the merge
    bar = _progress(len(todo), len(done), label, progress)
    t0, runs_now = time.perf_counter(), 0

    def jobs():
        for c in left:
            try:
                payload = prepare(c)
            except Exception as exc:
                raise _narrow(lambda sub: prepare(sub), describe, c, exc) from exc
            yield c, payload

    try:
        for chunk, values, err in executor.imap(task, shared, jobs()):
            if err is not None:
                raise _narrow(lambda sub: task(shared, sub, prepare(sub)), describe, chunk, err) from err
            res = ChunkResult.of(chunk, values)
            done[chunk] = res
            results.append(res)
            if store is not None:
                store.save(res)
            runs_now += len(chunk)
            bar.update(1)
            bar.set_postfix_str(f"{runs_now / max(time.perf_counter() - t0, 1e-9):.1f} {unit}/s")
            if on_result is not None:
                on_result(res)
    except KeyboardInterrupt:
        if store is not None:
            print(f"\ninterrupted: {len(done)} of {len(todo)} chunks saved in {store.folder}; "
                  f"run again with --resume to continue", file=sys.stderr)
        raise
    finally:
        bar.close()
    out = merge(results, n_runs)
    out.computed, out.seconds = len(left), time.perf_counter() - t0
    return out


def _progress(total: int, initial: int, label: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="chunk", desc=label, disable=not enabled,
                file=sys.stderr, dynamic_ncols=True)


def _narrow(attempt: Callable[[Chunk], Any], describe, chunk: Chunk, err: BaseException) -> ChunkFailed:
    """The failure as a ChunkFailed, bisected here to the first failing run when it reproduces."""
    if _is_worker_loss(err):
        return ChunkFailed(chunk, None, None, err)
    index = _first_failing(attempt, chunk)
    run_input = describe(index) if (describe is not None and index is not None) else None
    return ChunkFailed(chunk, index, run_input, err)


def _first_failing(attempt: Callable[[Chunk], Any], chunk: Chunk) -> int | None:
    """Smallest run index whose one-run chunk fails ``attempt`` here (bisection), or None."""

    def fails(c: Chunk) -> bool:
        try:
            attempt(c)
            return False
        except Exception:
            return True

    if not fails(chunk):
        return None
    lo, hi = chunk.start, chunk.stop  # a failure lies in [lo, hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if fails(Chunk(lo, mid)):
            hi = mid
        else:
            lo = mid
    return lo if fails(Chunk(lo, lo + 1)) else None


def _is_worker_loss(err: BaseException) -> bool:
    return type(err).__name__ in ("KilledWorker", "CancelledError", "FutureCancelledError")


def _is_lost_data(err: BaseException) -> bool:
    """The task could not run because a worker holding its input died (not the task's fault)."""
    return type(err).__name__ in ("CancelledError", "FutureCancelledError") or "lost" in str(err).lower()


# =========================================================================== a study's settings
class Parallel:
    """Where a study's chunks run and where they are kept: executor, chunk folder, resume.

    Parameters
    ----------
    executor : InProcess or DaskExecutor, optional
        Default :class:`InProcess`.
    folder : path, optional
        Chunks of each part go to ``folder / name`` (none kept when omitted).
    resume : bool
        Reuse the chunks found there (:class:`ChunkStore`).
    progress : bool
        Show the progress bar.
    """

    def __init__(self, executor: InProcess | DaskExecutor | None = None, folder: Path | str | None = None,
                 resume: bool = False, progress: bool = True) -> None:
        self.executor = executor or InProcess()
        self.folder = None if folder is None else Path(folder)
        self.resume, self.progress = bool(resume), bool(progress)

    @classmethod
    def from_options(cls, folder: Path | str | None = None, workers: int | None = None,
                     scheduler: str | None = None, resume: bool = False, progress: bool = True) -> Parallel:
        """From the CLI options (``--workers``, ``--scheduler``, ``--resume``)."""
        return cls(make_executor(workers, scheduler), folder, resume, progress)

    @property
    def task_threads(self) -> int | None:
        """Threads one task may use (None: the study's default)."""
        return self.executor.task_threads

    def run(self, name: str, task: Task, n_runs: int, *, chunk_size: int, signature: Mapping[str, Any],
            shared: Any = None, prepare: Callable[[Chunk], Any] | None = None,
            describe: Callable[[int], str] | None = None, label: str | None = None,
            unit: str = "runs") -> StudyResult:
        """:func:`run_chunks` for one part of a study, its chunks kept under ``folder / name``."""
        store = None
        if self.folder is not None:
            sig = {"name": name, "runs": int(n_runs), "chunk_size": int(chunk_size), **signature}
            store = ChunkStore(self.folder / name, sig, resume=self.resume)
        return run_chunks(task, n_runs, chunk_size=chunk_size, shared=shared, prepare=prepare,
                          describe=describe, executor=self.executor, store=store, progress=self.progress,
                          label=label or name, unit=unit)

    def close(self) -> None:
        self.executor.close()

    def __enter__(self) -> Parallel:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
