"""Load a generated model and call its functions from numpy, fast, without SymPy.

``load(name)`` reads ``generated/<name>/manifest.json``, checks it (format version, CasADi
version, file hashes, and staleness against ``derive/`` when the sources are present) and
returns a :class:`GeneratedModel` whose methods are the generated functions::

    model = runtime.load(name)                          # a folder of generated/
    qdd = model.forward_dynamics(q, qd, u)              # p omitted: defaults
    qdd = model.forward_dynamics(q, qd, u, {"m": 90.0})  # overrides by name
    F, G = model.linear_model()                          # several outputs: a tuple
    qdd = model.forward_dynamics.batch(Q, QD, U)         # (N, n) stacked, one compiled call

Single calls go through CasADi's ``Function.buffer()`` with preallocated numpy arrays, which
skips CasADi's argument conversion (the bulk of a small call's cost). The compiled shared
library (``make lib``) is used when present and built from the manifest's C sources.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from runtime.casadi_tools import bind, bind_buffers


def _generated_root() -> Path:
    """The ``generated`` data package (installed or in the source tree)."""
    spec = importlib.util.find_spec("generated")
    if spec is not None and spec.origin:
        return Path(spec.origin).resolve().parent
    return Path(__file__).resolve().parent.parent / "generated"


GENERATED = _generated_root()
DERIVE = Path(__file__).resolve().parent.parent / "derive"
MANIFEST_VERSION = 1
REGENERATE = "run `make models` to regenerate"


class GeneratedModelError(RuntimeError):
    """The generated files are missing, tampered with, stale or incompatible."""


ParamsLike = None | Mapping[str, float] | Sequence[float] | np.ndarray


def derive_sources_hash(derive_dir: Path = DERIVE) -> str:
    """Hash of the derive/ core as recorded in manifests (same rule as derive.emit.source_hashes)."""
    h = hashlib.sha256()
    for f in sorted(derive_dir.rglob("*.py")):
        rel = f.relative_to(derive_dir).as_posix()
        if not rel.startswith("models/"):
            h.update(rel.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def model_source_hash(name: str, derive_dir: Path = DERIVE) -> str | None:
    f = derive_dir / "models" / f"{name}.py"
    return hashlib.sha256(f.read_bytes()).hexdigest() if f.exists() else None


def available_models(root: Path | str | None = None) -> list[str]:
    """Names of the generated models under ``root`` (default: the repository's ``generated/``)."""
    folder = Path(root) if root is not None else GENERATED
    return sorted(m.parent.name for m in folder.glob("*/manifest.json"))


def load(name: str, root: Path | str | None = None, backend: str = "auto", check_stale: bool = True) -> GeneratedModel:
    """Load ``generated/<name>``.

    Parameters
    ----------
    name : str
        Model name (a folder of ``generated/``).
    root : path, optional
        Folder holding the generated models (default: the repository's ``generated/``).
    backend : {'auto', 'lib', 'casadi'}
        'lib' requires the compiled shared library, 'casadi' uses the serialized functions,
        'auto' takes the library when it is present and current.
    check_stale : bool
        Compare the manifest's derive/ hash with the sources, when they are present.
    """
    folder = Path(root) if root is not None else GENERATED
    return GeneratedModel(folder / name, backend=backend, check_stale=check_stale)


class GeneratedModel:
    """A generated model: its manifest, parameters and callable functions."""

    def __init__(self, folder: Path, backend: str = "auto", check_stale: bool = True) -> None:
        self.folder = Path(folder)
        self.manifest = _read_manifest(self.folder)
        self.name: str = self.manifest["model"]
        try:
            _verify(self.folder, self.manifest, check_stale)
        except GeneratedModelError:  # a regeneration may have swapped the folder while we read it
            time.sleep(0.5)
            self.manifest = _read_manifest(self.folder)
            _verify(self.folder, self.manifest, check_stale)
        self.param_names: list[str] = [p["name"] for p in self.manifest["parameters"]]
        self.param_units: dict[str, str] = {p["name"]: p["unit"] for p in self.manifest["parameters"]}
        self.params: np.ndarray = np.array([p["default"] for p in self.manifest["parameters"]], dtype=float)
        self.params.setflags(write=False)
        self.backend = _choose_backend(self.folder, self.manifest, backend)
        self._functions: dict[str, GeneratedFunction] = {}
        for entry in self.manifest["functions"]:
            self._functions[entry["name"]] = GeneratedFunction(self, entry, self._load_function(entry))

    # -- functions -------------------------------------------------------------------
    def _load_function(self, entry: dict) -> ca.Function:
        if self.backend == "lib":
            return ca.external(entry["name"], str(self.folder / f"lib{self.name}.so"))
        return ca.Function.load(str(self.folder / entry["file"]))

    @property
    def functions(self) -> list[str]:
        """Names of the generated functions."""
        return list(self._functions)

    def function(self, name: str) -> GeneratedFunction:
        try:
            return self._functions[name]
        except KeyError:
            raise AttributeError(f"model {self.name!r} has no function {name!r}; it has: "
                                 f"{', '.join(self._functions)}") from None

    def __getattr__(self, name: str) -> GeneratedFunction:
        if name.startswith("_"):
            raise AttributeError(name)
        return self.function(name)

    def __dir__(self):
        return list(super().__dir__()) + list(self._functions)

    # -- parameters ------------------------------------------------------------------
    def param_vector(self, p: ParamsLike = None) -> np.ndarray:
        """Full parameter vector from None (defaults), a dict of overrides, or a full vector."""
        if p is None:
            return self.params.copy()
        if isinstance(p, Mapping):
            vec = self.params.copy()
            for key, val in p.items():
                if key not in self.param_names:
                    raise KeyError(f"model {self.name!r} has no parameter {key!r}; parameters: "
                                   f"{', '.join(self.param_names)}")
                vec[self.param_names.index(key)] = float(val)
            _finite(vec, f"{self.name}: parameters")
            return vec
        vec = np.asarray(p, dtype=float)
        if vec.shape != self.params.shape:
            raise ValueError(f"model {self.name!r}: parameter vector must have shape {self.params.shape} "
                             f"(in the order {self.param_names}), got {vec.shape}")
        _finite(vec, f"{self.name}: parameters")
        return vec

    def param(self, name: str) -> float:
        """Default value of one parameter."""
        if name not in self.param_names:
            raise KeyError(f"model {self.name!r} has no parameter {name!r}; parameters: {', '.join(self.param_names)}")
        return float(self.params[self.param_names.index(name)])

    def __repr__(self) -> str:
        return f"<GeneratedModel {self.name!r}: {len(self._functions)} functions, backend {self.backend}>"


class GeneratedFunction:
    """One generated function: positional signals then ``p``; fast single calls and batches."""

    def __init__(self, model: GeneratedModel, entry: dict, f: ca.Function) -> None:
        self.model = model
        self.name: str = entry["name"]
        self.__doc__ = entry.get("doc", "")
        self.casadi = f
        self.in_names = [i["name"] for i in entry["inputs"]]
        self.in_shapes = [tuple(i["shape"]) for i in entry["inputs"]]
        self.out_names = [o["name"] for o in entry["outputs"]]
        self.out_shapes = [tuple(o["shape"]) for o in entry["outputs"]]
        self.out_scalar = [bool(o.get("scalar")) for o in entry["outputs"]]
        self._has_p = bool(self.in_names) and self.in_names[-1] == "p"
        sizes = [int(np.prod(s)) for s in self.in_shapes]
        # one contiguous input buffer (views per input) so a single reduction checks all for NaN/Inf
        self._inall = np.zeros(sum(sizes))
        offsets = np.cumsum([0] + sizes)
        self._inbufs = [self._inall[a:b] for a, b in zip(offsets[:-1], offsets[1:])]
        self._flat_shapes = [(n,) for n in sizes]
        self._outbufs = [np.zeros(int(np.prod(s))) for s in self.out_shapes]
        self._buf, self._eval = bind_buffers(f, self._inbufs, self._outbufs)
        self._maps: dict[tuple, tuple] = {}
        self._nsig = len(self.in_names) - self._has_p
        self._one_vector = len(self.out_shapes) == 1 and self.out_shapes[0][1] == 1 and not self.out_scalar[0]
        self._p_custom = True  # parameter buffer not yet filled
        self._sx: ca.Function | None = None
        self._lock = threading.Lock()  # the buffers are shared: one call at a time per function
        self._sig_shapes = self._flat_shapes[:self._nsig]
        self._sigbuf = self._inall[:sum(s[0] for s in self._sig_shapes)]  # the signals lead, p is last

    @property
    def sx(self) -> ca.Function:
        """The function as CasADi SX, to inline into larger graphs (differentiate, map, compile).

        With the compiled-library backend ``casadi`` is an external; the serialized SX
        function is loaded instead (same expressions, verified by the manifest hashes).
        """
        if self._sx is None:
            self._sx = self.casadi if self.casadi.is_a("SXFunction") else \
                ca.Function.load(str(self.model.folder / f"{self.name}.casadi"))
        return self._sx

    @property
    def signals(self) -> list[str]:
        """Input names without the trailing parameter vector."""
        return self.in_names[:-1] if self._has_p else list(self.in_names)

    def _split_p(self, args: tuple, p: ParamsLike, what: str) -> tuple[tuple, ParamsLike]:
        nsig = len(self.in_names) - self._has_p
        if len(args) == nsig + 1 and self._has_p and p is None:
            args, p = args[:-1], args[-1]
        if len(args) != nsig:
            raise TypeError(f"{self.model.name}.{what}({', '.join(self.in_names)}) takes {nsig} signals "
                            f"and optional p, got {len(args)}")
        return args, p

    def _slow_input(self, a, k: int) -> np.ndarray:
        """Shape check with a clear error; accepts (n,), (n, 1) and row-major matrices."""
        shape = self.in_shapes[k]
        if np.iscomplexobj(a):
            raise ValueError(f"{self.model.name}.{self.name}: input {self.in_names[k]!r} is complex; inputs are real")
        arr = np.asarray(a, dtype=float)
        ok = arr.shape == shape or (shape[1] == 1 and arr.shape in ((shape[0],), (1, shape[0]))) \
            or (shape == (1, 1) and arr.shape == ())
        if not ok:
            raise ValueError(f"{self.model.name}.{self.name}: input {self.in_names[k]!r} must have shape "
                             f"{_shape_str(shape)}, got {arr.shape}")
        # CasADi stores column-major; matrices arrive row-major
        return arr.ravel(order="F") if shape[1] > 1 else arr.ravel()

    def __call__(self, *args, p: ParamsLike = None):
        """Evaluate once. Vectors come back 1-D, matrices 2-D, scalars as float; several outputs as a tuple.

        Thread-safe: the preallocated buffers are shared, so calls of one function are serialized.
        """
        if len(args) != self._nsig:
            args, p = self._split_p(args, p, self.name)
        bufs, shapes = self._inbufs, self._flat_shapes
        with self._lock:
            try:  # fast path: 1-D float arrays of the right sizes, one copy into the signal buffer
                if [a.shape for a in args] != self._sig_shapes:
                    raise ValueError
                np.concatenate(args, out=self._sigbuf, casting="same_kind")  # refuses complex
            except (AttributeError, TypeError, ValueError):
                for k, (buf, a) in enumerate(zip(bufs, args)):
                    buf[:] = self._slow_input(a, k)
            if self._has_p:
                if p is None:
                    if self._p_custom:  # the buffer holds defaults unless the last call overrode them
                        bufs[-1][:] = self.model.params
                        self._p_custom = False
                else:  # a full vector goes straight in (the reduction below checks it is finite)
                    if type(p) is np.ndarray and p.shape == shapes[-1] and p.dtype.kind != "c":
                        bufs[-1][:] = p
                    else:
                        bufs[-1][:] = self.model.param_vector(p)
                    self._p_custom = True
            if not math.isfinite(np.add.reduce(self._inall)):
                self._report_nonfinite()
            self._eval()
            if self._one_vector:
                return self._outbufs[0].copy()
            outs = [float(b[0]) if sc else _shape_out(b, s)
                    for b, s, sc in zip(self._outbufs, self.out_shapes, self.out_scalar)]
        return outs[0] if len(outs) == 1 else tuple(outs)

    def _report_nonfinite(self) -> None:
        """Name the non-finite input; a sum that merely overflowed (all entries finite) is fine."""
        for name, b in zip(self.in_names, self._inbufs):
            _finite(b, f"{self.model.name}.{self.name}: input {name!r}")

    def batch(self, *args: Any, p: ParamsLike = None) -> Any:
        """Evaluate over many samples in one compiled call (CasADi map through a buffer).

        Each signal is ``(N, size)`` (or ``(size,)`` to share it); ``p`` is one parameter set
        (None, dict or vector: shared, not copied N times) or ``(N, n_p)``. Outputs are stacked
        on the first axis: ``(N, size)`` for vectors, ``(N, rows, cols)`` for matrices. A
        C-contiguous ``(N, size)`` array is exactly CasADi's column-major ``(size, N)``, so
        inputs are passed without copies.
        """
        args, p = self._split_p(args, p, self.name + ".batch")
        if any(np.iscomplexobj(a) for a in args):
            raise ValueError(f"{self.name}.batch: complex input; inputs are real")
        arrays = [np.asarray(a, dtype=float) for a in args]
        p_rows = None
        if self._has_p and p is not None and not isinstance(p, Mapping) and np.ndim(p) == 2:
            p_rows = np.asarray(p, dtype=float)
            if p_rows.shape[1] != len(self.model.params):
                raise ValueError(f"{self.name}.batch: p must be (N, {len(self.model.params)}), got {p_rows.shape}")
        counts = {a.shape[0] for a in arrays if a.ndim == 2} | ({p_rows.shape[0]} if p_rows is not None else set())
        if len(counts) > 1:
            raise ValueError(f"{self.name}.batch: inconsistent sample counts {sorted(counts)}")
        N = counts.pop() if counts else 1
        if N < 1:
            raise ValueError(f"{self.name}.batch: no samples (N = 0)")
        cols, shared = [], []
        for k, a in enumerate(arrays):
            size = self._flat_shapes[k][0]
            if self.in_shapes[k][1] != 1:
                raise ValueError(f"{self.name}.batch supports vector inputs only ({self.in_names[k]!r} is a matrix)")
            if a.ndim == 2 and a.shape[1] != size or a.ndim == 1 and a.shape != (size,) or a.ndim not in (1, 2):
                raise ValueError(f"{self.name}.batch: input {self.in_names[k]!r} must be (N, {size}) or ({size},), "
                                 f"got {a.shape}")
            shared.append(a.ndim == 1)
            cols.append(np.ascontiguousarray(a))
        if self._has_p:
            if p_rows is not None:
                shared.append(False)
                cols.append(np.ascontiguousarray(p_rows))
            else:
                shared.append(True)
                cols.append(self.model.param_vector(p))
        for name, c in zip(self.in_names, cols):
            if not math.isfinite(np.add.reduce(c, axis=None)):
                _finite(c, f"{self.model.name}.{self.name}.batch: input {name!r}")
        with self._lock:
            buf, ev, outs = self._mapped(N, tuple(shared))
            for i, c in enumerate(cols):
                bind(buf.set_arg, i, c)
            ev()
            res = [o.copy() for o in outs]
        res = [r[:, 0] if sc else r if s[1] == 1 else r.transpose(0, 2, 1)
               for r, s, sc in zip(res, self.out_shapes, self.out_scalar)]
        return res[0] if len(res) == 1 else tuple(res)

    def _mapped(self, N: int, shared: tuple) -> tuple:
        """Mapped function (shared inputs not repeated), its buffer and preallocated outputs."""
        key = (N, shared)
        if key not in self._maps:
            if len(self._maps) >= 16:  # keep the cache bounded: drop the oldest mapping
                self._maps.pop(next(iter(self._maps)))
            reduce_in = [i for i, sh in enumerate(shared) if sh]
            F = self.casadi.map(f"{self.name}_map{N}", "serial", N, reduce_in, [])
            buf, ev = F.buffer()
            outs = []
            for i, (r, c) in enumerate(self.out_shapes):
                o = np.zeros((N, r) if c == 1 else (N, c, r))  # column-major (r, c*N) as sample-major
                bind(buf.set_res, i, o)
                outs.append(o)
            self._maps[key] = (buf, ev, outs)
        return self._maps[key]

    def __repr__(self) -> str:
        return f"<{self.model.name}.{self.name}({', '.join(self.in_names)}) -> {', '.join(self.out_names)}>"


# ---- helpers ---------------------------------------------------------------------------
def _shape_str(shape: tuple) -> str:
    return f"({shape[0]},)" if shape[1] == 1 else str(shape)


def _shape_out(flat: np.ndarray, shape: tuple):
    """A fresh array (never the internal buffer): 1-D for vectors, 2-D for matrices."""
    if shape[1] == 1:
        return flat.copy()
    return flat.reshape(shape[::-1]).T.copy()


def _finite(a: np.ndarray, where: str) -> None:
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(np.atleast_1d(a)))[0].tolist()
        raise ValueError(f"{where} contains NaN or Inf (first at index {bad})")


def _read_manifest(folder: Path) -> dict:
    path = folder / "manifest.json"
    if not path.exists():
        raise GeneratedModelError(f"no generated model at {folder} (missing manifest.json); {REGENERATE}")
    try:
        man = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise GeneratedModelError(f"{path} is not valid JSON ({exc}); {REGENERATE}") from None
    if man.get("manifest_version") != MANIFEST_VERSION:
        raise GeneratedModelError(f"{path}: manifest version {man.get('manifest_version')} is not the supported "
                                  f"{MANIFEST_VERSION}; {REGENERATE}")
    return man


def _verify(folder: Path, man: dict, check_stale: bool) -> None:
    have = man["versions"]["casadi"]
    installed = ca.__version__  # type: ignore[attr-defined]  # (missing from CasADi's stubs)
    if have != installed:
        raise GeneratedModelError(f"{folder.name}: generated with CasADi {have}, but CasADi {installed} "
                                  f"is installed; {REGENERATE} (or install casadi=={have})")
    for fname, sha in man.get("files", {}).items():
        f = folder / fname
        if not f.exists():
            raise GeneratedModelError(f"{folder.name}: file {fname} listed in the manifest is missing; {REGENERATE}")
        if hashlib.sha256(f.read_bytes()).hexdigest() != sha:
            raise GeneratedModelError(f"{folder.name}: {fname} does not match its manifest hash (edited by hand?); "
                                      f"{REGENERATE}")
    for entry in man["functions"]:
        if not (folder / entry["file"]).exists():
            raise GeneratedModelError(f"{folder.name}: missing {entry['file']}; {REGENERATE}")
    if check_stale and DERIVE.is_dir() and folder.parent.resolve() == GENERATED.resolve():
        if (derive_sources_hash() != man["sources"]["derive_sha256"]
                or model_source_hash(man["model"]) not in (None, man["sources"]["model_sha256"])):
            raise GeneratedModelError(f"{folder.name}: generated files are stale (derive/ changed since they were "
                                      f"generated); {REGENERATE}, or load(..., check_stale=False)")


def _choose_backend(folder: Path, man: dict, backend: str) -> str:
    if backend not in ("auto", "lib", "casadi"):
        raise ValueError(f"backend must be 'auto', 'lib' or 'casadi', got {backend!r}")
    why_not = _library_mismatch(folder, man)
    if backend == "lib" and why_not:
        raise GeneratedModelError(f"{folder.name}: {why_not}")
    if backend == "auto":
        return "casadi" if why_not else "lib"
    return backend


def _library_mismatch(folder: Path, man: dict) -> str:
    """Why ``lib<model>.so`` cannot stand in for the manifest's functions ('' when it can).

    ``make lib`` stamps the library with the ``sha256sum`` of the C files it compiled; every C source
    the manifest lists must be there with its hash, and nothing else.
    """
    name = man["model"]
    lib, stamp = folder / f"lib{name}.so", folder / f"lib{name}.so.sha256"
    if "c_sources" not in man:
        return "its manifest lists no C sources (written by an older derive); run `make models`, then `make lib`"
    if not lib.exists() or not stamp.exists():
        return f"no compiled library lib{name}.so (with its stamp); run `make lib`"
    built = {f: sha for sha, _, f in (line.partition("  ") for line in stamp.read_text().splitlines())}
    stale = sorted(f for f, sha in man["c_sources"].items() if built.get(f) != sha)
    extra = sorted(set(built) - set(man["c_sources"]))
    if stale:
        return (f"lib{name}.so was not built from the current {', '.join(stale[:5])}"
                f"{f' and {len(stale) - 5} more C files' if len(stale) > 5 else ''}; run `make lib`")
    if extra:
        return (f"lib{name}.so was built from C files the manifest does not list ({', '.join(extra)}): remove "
                f"them from {folder} and run `make lib`")
    return ""
