"""CasADi helpers shared by the runtime: functions (JIT or not), buffered calls, C compilation
with a cache, nested ``mapaccum``.

Two ways to get C speed, named for what they do:

:func:`make_function`
    builds a ``casadi.Function`` from symbolic expressions and, with ``jit=True``, lets CasADi
    JIT-compile it (its ``shell`` compiler, gcc; temporary files in one private folder per
    process, :func:`jit_options`). Falls back to CasADi's virtual machine, with a warning,
    when compilation fails or the graph calls compiled ``casadi.external`` functions (the JIT
    object could not link against them).
:func:`compile_c`
    generates C for an existing function, compiles it once into a cache folder keyed by the
    hash of its source and flags (:func:`cache_folder`) and loads it with
    ``casadi.external``; later processes reuse the library.

:class:`BufferedFunction` calls a dense function through preallocated numpy buffers
(``Function.buffer()``), which skips CasADi's argument conversion; :func:`bind_buffers` is the
binding step itself, for callers that own their buffers (the MPC's horizon call, the
generated-model calls). :func:`mapaccum_nested` rolls a step function out over long horizons;
:func:`threaded_map` maps a function over many columns on a bounded number of threads.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from runtime.build import run_compiler

__all__ = [
    "JIT_FLAGS",
    "CHUNK",
    "jit_directory",
    "jit_options",
    "make_function",
    "symbol_type",
    "function_dims",
    "bind_buffers",
    "BufferedFunction",
    "cache_folder",
    "compile_c",
    "mapaccum_nested",
    "threaded_map",
]

JIT_FLAGS = ("-O2",)
CHUNK = 128  # steps per inner mapaccum of long horizons


# --------------------------------------------------------------------------- JIT
@functools.lru_cache(maxsize=1)
def jit_directory() -> str:
    """One private temporary folder per process for CasADi's JIT files."""
    return tempfile.mkdtemp(prefix="eomc_jit_") + os.sep


def jit_options(flags: Sequence[str] = JIT_FLAGS) -> dict:
    """Options for ``casadi.Function(..., opts)`` that JIT-compile with gcc out of the way.

    CasADi's shell compiler writes its temporary C and shared objects into the current folder
    unless told otherwise; these options send them to :func:`jit_directory`.
    """
    return {"jit": True, "compiler": "shell",
            "jit_options": {"flags": list(flags), "verbose": False, "directory": jit_directory()}}


def make_function(name: str, inputs: Sequence, outputs: Sequence, *, jit: bool = False,
                  flags: Sequence[str] = JIT_FLAGS, dense: bool = True,
                  in_names: Sequence[str] | None = None,
                  out_names: Sequence[str] | None = None) -> ca.Function:
    """A ``casadi.Function`` of symbolic ``inputs`` and ``outputs``, JIT-compiled when asked.

    Parameters
    ----------
    name : str
        Function name.
    inputs, outputs : sequence of casadi.SX or casadi.MX
        Purely symbolic inputs and the expressions.
    jit : bool
        Compile through CasADi's JIT (module docstring); on failure, or when the graph calls
        ``casadi.external`` functions, the virtual machine is used with a ``RuntimeWarning``.
    flags : sequence of str
        Compiler flags of the JIT.
    dense : bool
        Densify the outputs (what :class:`BufferedFunction` needs).
    in_names, out_names : sequence of str, optional
        Input and output names.

    Returns
    -------
    casadi.Function
    """
    outs = [ca.densify(o) for o in outputs] if dense else list(outputs)
    named = in_names is not None and out_names is not None
    ins, n_in, n_out = list(inputs), list(in_names or ()), list(out_names or ())
    plain = ca.Function(name, ins, outs, n_in, n_out) if named else ca.Function(name, ins, outs)
    if not jit:
        return plain
    external = [g.name() for g in plain.find_functions() if g.class_name() == "External"]
    if external:  # the JIT object would not link against them (the process dies, no exception)
        warnings.warn(f"{name}: JIT skipped, the graph calls compiled external functions {external}; "
                      "using CasADi's virtual machine", RuntimeWarning, stacklevel=2)
        return plain
    try:
        opts = jit_options(tuple(flags))
        return ca.Function(name, ins, outs, n_in, n_out, opts) if named else ca.Function(name, ins, outs, opts)
    except RuntimeError as exc:  # no compiler: the VM gives the same numbers, slower
        warnings.warn(f"{name}: JIT compilation failed ({exc}); using CasADi's virtual machine",
                      RuntimeWarning, stacklevel=2)
        return plain


def symbol_type(f: ca.Function) -> Any:
    """``casadi.SX`` when ``f`` can be evaluated on SX symbols (fast VM), else ``casadi.MX``."""
    try:
        f(*[ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())])
        return ca.SX
    except (RuntimeError, NotImplementedError):  # e.g. casadi.external: no SX evaluation
        return ca.MX


def function_dims(f: ca.Function) -> tuple[int, int]:
    """``(nx, nu)`` of ``f(x, u) -> (nx,)``; ValueError when it is not that shape."""
    if not isinstance(f, ca.Function):
        raise ValueError(f"expected a casadi.Function f(x, u), got {type(f).__name__}")
    if f.n_in() != 2 or f.n_out() != 1:
        raise ValueError(f"{f.name()}: expected 2 inputs (x, u) and 1 output, "
                         f"got {f.n_in()} inputs and {f.n_out()} outputs")
    nx, nu = f.numel_in(0), f.numel_in(1)
    for i, n in ((0, nx), (1, nu)):
        if f.size_in(i) != (n, 1):
            raise ValueError(f"{f.name()}: input {i} must be a column vector, got {f.size_in(i)}")
    if f.size_out(0) != (nx, 1):
        raise ValueError(f"{f.name()}: output must have shape ({nx}, 1), got {f.size_out(0)}")
    return nx, nu


# --------------------------------------------------------------------------- buffered calls
def bind_buffers(f: ca.Function, inputs: Sequence[np.ndarray],
                 outputs: Sequence[np.ndarray]) -> tuple[Any, Callable[[], None]]:
    """``f.buffer()`` bound to caller-owned contiguous float arrays: ``(buffer, evaluate)``.

    Calling ``evaluate()`` reads ``inputs`` and writes ``outputs`` in place (column-major
    CasADi layout); keep the returned buffer alive as long as ``evaluate`` is used.
    """
    buf, evaluate = f.buffer()
    for i, b in enumerate(inputs):
        bind(buf.set_arg, i, b)
    for i, b in enumerate(outputs):
        bind(buf.set_res, i, b)
    return buf, evaluate


def bind(setter: Callable[..., None], i: int, array: np.ndarray) -> None:
    """Bind the memory of ``array`` as argument or result ``i`` of a ``casadi.FunctionBuffer``.

    ``setter`` is the buffer's ``set_arg`` or ``set_res``. CasADi's wrapper takes the byte
    size from the buffer itself; its type stub lists it as a separate argument, hence the
    untyped ``setter``.
    """
    setter(i, array.data)


class BufferedFunction:
    """A dense ``casadi.Function`` called through preallocated buffers.

    ``Function.buffer()`` skips CasADi's argument conversion; a call then costs the evaluation
    plus about a microsecond. Inputs are not validated here (callers do).

    Parameters
    ----------
    f : casadi.Function
        All inputs and outputs dense.

    Raises
    ------
    ValueError
        When an input or output is not dense.
    """

    def __init__(self, f: ca.Function) -> None:
        self.function = f
        for kind, n, sp in (("input", f.n_in(), f.sparsity_in), ("output", f.n_out(), f.sparsity_out)):
            for i in range(n):
                if not sp(i).is_dense():
                    raise ValueError(f"BufferedFunction {f.name()}: {kind} {i} is not dense")
        self._in = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._out = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._shapes = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
        self._buf, self._eval = bind_buffers(f, self._in, self._out)

    def __call__(self, *args: np.ndarray | float) -> tuple[np.ndarray, ...]:
        """Evaluate; vectors come back 1-D, matrices 2-D (fresh arrays)."""
        for b, a in zip(self._in, args):
            b[:] = np.ravel(a, order="F")  # CasADi is column-major
        self._eval()
        return tuple(o.copy() if s[1] == 1 else o.reshape(s, order="F").copy()
                     for o, s in zip(self._out, self._shapes))


# --------------------------------------------------------------------------- C, cached
def cache_folder(path: Path | str | None = None) -> Path:
    """Folder for compiled functions: ``path``, ``$EOMC_CACHE`` or ``~/.cache/eomc/sim``.

    Falls back to a folder in the system's temp directory when the home cache is not writable.
    """
    if path is not None:
        folder = Path(path)
    elif os.environ.get("EOMC_CACHE"):
        folder = Path(os.environ["EOMC_CACHE"])
    else:
        folder = Path.home() / ".cache" / "eomc" / "sim"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".probe{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError:
        folder = Path(tempfile.gettempdir()) / "eomc-sim-cache"
        folder.mkdir(parents=True, exist_ok=True)
    return folder


def compile_c(f: ca.Function, cache: Path | str | None = None, flags: Sequence[str] = ("-O2",),
              compiler: str = "gcc") -> tuple[ca.Function, dict]:
    """``f`` generated as C, compiled into a shared library (cached by hash) and loaded.

    Parameters
    ----------
    f : casadi.Function
        Any function CasADi can generate code for (SX functions, maps of them, ...).
    cache : path, optional
        Cache folder (default :func:`cache_folder`).
    flags : sequence of str
        Compiler flags (``-shared -fPIC`` and ``-lm`` are added).
    compiler : str
        C compiler executable.

    Returns
    -------
    (casadi.Function, dict)
        The ``casadi.external`` and facts: ``path``, ``cached`` (bool), ``seconds`` spent
        generating and compiling, ``source_bytes``.

    Raises
    ------
    RuntimeError
        When the compiler is missing or fails (its message is included).
    """
    t0 = time.perf_counter()
    name = f.name()
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    gen.add(f)
    source = gen.dump()
    version = ca.__version__  # type: ignore[attr-defined]  # (missing from CasADi's stubs)
    key = hashlib.sha256("\0".join([source, " ".join(flags), compiler, version]).encode()).hexdigest()[:20]
    folder = cache_folder(cache)
    lib = folder / f"{name}_{key}.so"
    cached = lib.exists()
    if not cached:
        _build(source, lib, flags, compiler)
    ext = ca.external(name, str(lib))
    return ext, {"path": str(lib), "cached": cached, "seconds": time.perf_counter() - t0,
                 "source_bytes": len(source)}


def _build(source: str, lib: Path, flags: Sequence[str], compiler: str) -> None:
    """Compile ``source`` into ``lib`` atomically (a concurrent build of the same key is harmless)."""
    if shutil.which(compiler) is None:
        raise RuntimeError(f"compile_c: C compiler {compiler!r} not found; use backend='sx'")
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        src = Path(tmp) / "f.c"
        src.write_text(source)
        run_compiler([compiler, *flags, "-shared", "-fPIC", "-o", str(lib), str(src), "-lm"], "compile_c")


# --------------------------------------------------------------------------- horizons
def mapaccum_nested(f: ca.Function, K: int, *, constant: Sequence[int] = (),
                    final_only: bool = False) -> ca.Function:
    """``f(x, *inputs) -> (x_next, *outputs)`` rolled out over ``K`` steps (as ``f.mapaccum``).

    The result maps ``(x0, *inputs)`` to the accumulated first output (``(n_x, K)``, or only
    ``x_K`` with ``final_only``) and the other outputs stacked over time ``(., K)``. Inputs
    whose index is in ``constant`` are one column held over all steps; the others are
    ``(., K)``. Horizons longer than :data:`CHUNK` nest a mapaccum of ``CHUNK`` steps inside
    a mapaccum over the chunks: CasADi's flat mapaccum takes a construction time that grows
    quickly with ``K``, the nested one builds in milliseconds and runs as fast, with the same
    arithmetic.
    """
    const = {int(i) for i in constant}
    if K <= CHUNK:
        return _flat(f, K, const, final_only)
    m, r = divmod(K, CHUNK)
    inner = _flat(f, CHUNK, const, final_only)
    if final_only:
        chunk = inner
    else:  # the chunk's last state is what the outer mapaccum carries
        ins = [ca.MX.sym(inner.name_in(i), inner.sparsity_in(i)) for i in range(inner.n_in())]
        outs = inner(*ins)
        chunk = ca.Function("chunk", ins, [outs[0][:, CHUNK - 1], *outs])
    x0 = ca.MX.sym("x0", f.sparsity_in(0))
    seq = [ca.MX.sym(f.name_in(i), f.size1_in(i), 1 if i in const else K) for i in range(1, f.n_in())]
    whole = [s if i + 1 in const else s[:, :m * CHUNK] for i, s in enumerate(seq)]
    res = chunk.mapaccum("chunks", m)(x0, *[ca.repmat(s, 1, m) if i + 1 in const else s
                                            for i, s in enumerate(whole)])
    parts = [[o] for o in res[1:]]
    x_end = res[0][:, m - 1]
    if r:
        tail = _flat(f, r, const, final_only)(x_end, *[s if i + 1 in const else s[:, m * CHUNK:]
                                                      for i, s in enumerate(seq)])
        if final_only:
            x_end = tail[0]
            tail = tail[1:]
        for p, o in zip(parts, tail):
            p.append(o)
    if final_only:
        return ca.Function(f"{f.name()}_acc{K}", [x0, *seq], [x_end, *[ca.horzcat(*p) for p in parts]])
    return ca.Function(f"{f.name()}_acc{K}", [x0, *seq], [ca.horzcat(*p) for p in parts])


def _flat(f: ca.Function, K: int, const: set, final_only: bool) -> ca.Function:
    """One mapaccum over ``K`` steps, constant inputs repeated inside."""
    x0 = ca.MX.sym("x0", f.sparsity_in(0))
    ins = [ca.MX.sym(f.name_in(i), f.size1_in(i), 1 if i in const else K) for i in range(1, f.n_in())]
    args = [ca.repmat(a, 1, K) if i + 1 in const else a for i, a in enumerate(ins)]
    outs = f.mapaccum("acc", K)(x0, *args)
    first = outs[0][:, K - 1] if final_only else outs[0]
    return ca.Function(f"{f.name()}_flat{K}", [x0, *ins], [first, *outs[1:]],
                       ["x0", *[f.name_in(i) for i in range(1, f.n_in())]],
                       ["x_final" if final_only else "x", *[f.name_out(i) for i in range(1, f.n_out())]])


# --------------------------------------------------------------------------- maps
def threaded_map(f: ca.Function, name: str, n: int, threads: int,
                 reduce_in: Sequence[int] = ()) -> ca.Function:
    """``f`` mapped over ``n`` columns, evaluated on at most ``threads`` threads.

    CasADi's ``"thread"`` map ignores its ``max_num_threads`` option and starts one thread
    per column at every call: a chunk of 250 runs on two cores ran 250 threads, which then
    competed for the cores. Here the columns are cut into at most ``threads`` equal serial
    maps that one thread map runs side by side; when ``threads`` does not divide ``n``, the
    last part is padded with copies of the last column, whose results are dropped. Each
    column is computed by the same arithmetic as in a serial map, so the results are
    identical.

    Parameters
    ----------
    f : casadi.Function
    name : str
        Name of the mapped function.
    n : int
        Number of columns (``n >= 1``).
    threads : int
        Largest number of threads a call uses (``1``: a serial map).
    reduce_in : sequence of int
        Inputs given once for all columns (``Function.map``'s ``reduce_in``).

    Returns
    -------
    casadi.Function
        The inputs and outputs of ``f.map(name, "serial", n, reduce_in, [])``.
    """
    if n < 1 or threads < 1:
        raise ValueError(f"threaded_map: expected n >= 1 and threads >= 1, got {n}, {threads}")
    red = sorted({int(i) for i in reduce_in})
    serial = f.map(name, "serial", n, red, [])
    per = -(-n // min(int(threads), n))  # columns per thread
    t = -(-n // per)  # threads needed
    if t == 1:
        return serial
    pad = t * per - n
    parts = f.map(f"{name}_part", "serial", per, red, []).map(f"{name}_threads", "thread", t, red, [])
    ins = [ca.MX.sym(serial.name_in(i), serial.sparsity_in(i)) for i in range(serial.n_in())]
    padded = [a if i in red or not pad else
              ca.horzcat(a, ca.repmat(a[:, (n - 1) * f.size2_in(i):], 1, pad))
              for i, a in enumerate(ins)]
    outs = [o[:, :n * f.size2_out(j)] for j, o in enumerate(parts.call(padded))]
    return ca.Function(name, ins, outs, serial.name_in(), serial.name_out())
