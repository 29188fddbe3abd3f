"""The single-call path in C (``fastcall.c``), for functions of a compiled model library.

A Python call of a small generated function costs microseconds of argument handling, against
a fraction of a microsecond for the compiled evaluation. :class:`Caller` (a small CPython
extension, compiled once per Python and numpy into the cache folder) takes the common case,
float64 vectors of the right sizes, finite, with the default parameters or the last ones the
Python path checked, and calls the library's C function directly; everything else returns
``NotImplemented`` and the Python path converts, checks and raises as before.

The extension needs a C compiler and Python's headers, as ``eomc build`` does; without them
(or with ``EOMC_NO_FASTCALL=1``) the Python path serves every call.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.util
import os
import sysconfig
import threading
from pathlib import Path
from typing import Any

import numpy as np

from runtime.build import BuildError, run_compiler
from runtime.casadi_tools import cache_folder

SOURCE = Path(__file__).with_name("fastcall.c")
_lock = threading.Lock()
_module: Any = None
_tried = False


def extension() -> Any:
    """The compiled extension module, or None where it cannot be built (or is switched off)."""
    global _module, _tried
    if os.environ.get("EOMC_NO_FASTCALL"):
        return None
    with _lock:
        if not _tried:
            _tried = True
            try:
                _module = _build()
            except (BuildError, OSError, ImportError):
                _module = None  # no compiler or headers: the Python path serves every call
        return _module


def _build() -> Any:
    include, numpy_include = sysconfig.get_paths()["include"], np.get_include()
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    key = hashlib.sha256(SOURCE.read_bytes() + f"{include}|{numpy_include}|{np.__version__}".encode()).hexdigest()
    folder = cache_folder() / "fastcall" / key[:16]
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"eomc_fastcall{suffix}"
    if not path.exists():
        cc = os.environ.get("CC", "gcc")
        run_compiler([cc, "-O2", "-shared", "-fPIC", f"-I{include}", f"-I{numpy_include}", str(SOURCE), "-o",
                      str(path)], "the runtime's C call path")
    spec = importlib.util.spec_from_file_location("eomc_fastcall", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def caller(library: ctypes.CDLL, name: str, signal_sizes: list[int], has_p: bool, defaults: np.ndarray,
           out_shapes: list[tuple], out_scalar: list[bool]) -> Any:
    """A :class:`Caller` of the library's function ``name`` (None without the extension).

    Parameters
    ----------
    library : ctypes.CDLL
        The model's compiled library (kept alive by the caller's owner).
    name : str
        The function's C name.
    signal_sizes : list of int
        Sizes of the vector inputs before ``p``.
    has_p : bool
        The function's last input is the parameter vector.
    defaults : ndarray
        The default parameters (used when a call gives none).
    out_shapes, out_scalar : list
        Output shapes ``(rows, cols)`` and which outputs are returned as floats.
    """
    ext = extension()
    if ext is None or any(r * c == 0 for r, c in out_shapes) or len(out_shapes) > 16:
        return None
    try:
        fn, work = getattr(library, name), getattr(library, f"{name}_work")
    except AttributeError:  # not in this library: the Python path serves the function
        return None
    sizes = [ctypes.c_longlong() for _ in range(4)]
    if work(*[ctypes.byref(s) for s in sizes]) != 0:
        return None
    address = ctypes.cast(fn, ctypes.c_void_p).value
    outs = tuple((int(r), int(c), bool(s)) for (r, c), s in zip(out_shapes, out_scalar))
    return ext.Caller(address, tuple(int(n) for n in signal_sizes), bool(has_p), np.asarray(defaults, dtype=float),
                      outs, *[s.value for s in sizes])
