"""Load a generated model and call its functions from numpy, fast, without SymPy.

``load(name)`` reads ``generated/<name>/manifest.json`` (``load("gen/chain12")``: any generated
folder), checks it (format version, CasADi version, file hashes, and staleness against
``derive/``, the model file and the helper modules it imported, when they are present) and
returns a :class:`GeneratedModel` whose methods are the generated functions::

    model = runtime.load(name)                          # a folder of generated/, or a folder's path
    qdd = model.forward_dynamics(q, qd, u)              # p omitted: defaults
    qdd = model.forward_dynamics(q, qd, u, {"m": 90.0})  # overrides by name
    F, G = model.linear_model()                          # several outputs: a tuple
    qdd = model.forward_dynamics.batch(Q, QD, U)         # (N, n) stacked, one compiled call

On a compiled library, a call of float64 vectors with the default parameters (or the last ones
checked) goes straight to the C function through :mod:`runtime.fastcall`. Other single calls go
through CasADi's ``Function.buffer()`` with preallocated numpy arrays, which
skips CasADi's argument conversion (the bulk of a small call's cost). Native float64 vectors of
the right shapes are copied in as they are; anything else (lists, other dtypes, columns, rows)
is converted on a slower path; both check shapes, NaN/Inf and the parameter domains with the
same errors, and the domain check runs only when the parameters' bytes change. The compiled
shared library (``eomc build FOLDER``, ``make lib`` for generated/) is used when present and
built from the manifest's C sources.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.util
import json
import math
import os
import shlex
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from runtime.casadi_tools import bind, bind_buffers


def _generated_root() -> Path:
    """The ``generated`` data package beside ``runtime`` (installed or in the source tree).

    Looked up beside this package first: a user's own ``./generated`` (what ``eomc derive FILE``
    writes by default) must not stand in for the shipped models when the working directory is on
    ``sys.path``.
    """
    beside = Path(__file__).resolve().parent.parent / "generated"
    if (beside / "__init__.py").is_file():
        return beside
    spec = importlib.util.find_spec("generated")
    if spec is not None and spec.origin:
        return Path(spec.origin).resolve().parent
    return beside


GENERATED = _generated_root()
DERIVE = Path(__file__).resolve().parent.parent / "derive"
SOURCE_TREE = (DERIVE.parent / "Makefile").is_file() and (DERIVE.parent / "pyproject.toml").is_file()
MANIFEST_VERSION = 1
REGENERATE = "run `make models` to regenerate"  # the shipped models of a source checkout


class GeneratedModelError(RuntimeError):
    """The generated files are missing, tampered with, stale or incompatible."""


class UnknownModelError(GeneratedModelError, KeyError):
    """No generated model of that name; the message names the ones there are."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class ParameterDomainError(ValueError):
    """Parameters outside their declared domains (or bodies that no mass distribution has)."""


DOMAIN_FUNCTION = "parameter_domain"  # emitted by derive/domains.py: (p) -> (inside, margins, inertia)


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


def load(name: str | Path, root: Path | str | None = None, backend: str = "auto",
         check_stale: bool = True) -> GeneratedModel:
    """Load a generated model: ``generated/<name>``, or the generated folder at a path.

    Parameters
    ----------
    name : str or Path
        A model name (a folder of ``root``), or the path of a generated folder (a ``Path``, or a
        string with a ``/`` or starting with ``.``: ``"gen/chain12"``, ``"./mymodel"``).
    root : path, optional
        Folder holding the generated models named by ``name`` (default: the repository's
        ``generated/``); not with a path.
    backend : {'auto', 'lib', 'casadi'}
        'lib' requires the compiled shared library, 'casadi' uses the serialized functions,
        'auto' takes the library when it is present and current.
    check_stale : bool
        Compare the manifest's source hashes (derive/, the model file and its helper modules)
        with the sources, when they are present.
    """
    if is_folder_path(name):
        if root is not None:
            raise ValueError(f"load({str(name)!r}, root=...): give a generated folder's path or a name with root, "
                             "not both")
        folder = Path(name)
        if not (folder / "manifest.json").exists():
            raise UnknownModelError(f"no generated model at {folder} (no manifest.json); `eomc derive MODEL.py "
                                    f"--out {_shown(folder.parent)}` writes {_shown(folder.parent)}/<name>/")
        return GeneratedModel(folder, backend=backend, check_stale=check_stale)
    folder = Path(root) if root is not None else GENERATED
    if not (folder / str(name) / "manifest.json").exists():
        raise UnknownModelError(unknown_model_message(str(name), folder))
    return GeneratedModel(folder / str(name), backend=backend, check_stale=check_stale)


def is_folder_path(name: str | Path) -> bool:
    """A ``Path``, or a string that reads as one (a separator, or a leading ``.``), not a model name."""
    text = str(name)
    return isinstance(name, Path) or "/" in text or os.sep in text or text.startswith(".")


def unknown_model_message(name: str, root: Path | str | None = None) -> str:
    """One line: no model ``name`` under ``root``, the models there are, and what to run if its
    description exists in ``derive/models/`` but was not generated."""
    folder = Path(root) if root is not None else GENERATED
    there = available_models(folder)
    msg = f"no generated model {name!r} in {folder}; models there: {', '.join(there) or 'none'}"
    if (DERIVE / "models" / f"{name}.py").exists() and folder.resolve() == GENERATED.resolve():
        msg += f" (derive/models/{name}.py exists: run `eomc derive {name}`)"
    elif (Path(name) / "manifest.json").is_file():
        msg += f" (the folder {name} holds a generated model: load('./{name}'))"
    return msg


def regenerate_command(folder: Path, man: dict | None = None) -> str:
    """What regenerates the generated model in ``folder``, as an instruction ("run `...` to regenerate").

    ``man`` is its manifest, when it could be read: it records the model file and the options.
    """
    shipped = _shipped(folder)
    if man is None:
        return REGENERATE if shipped and SOURCE_TREE else \
            f"regenerate it: `eomc derive MODEL.py --out {_shown(folder.parent)}`"
    src, name = man["sources"], man["model"]
    sets = "".join(f" --set {shlex.quote(f'{k}={v!r}')}" for k, v in man.get("options", {}).items())
    out = "" if shipped else f" --out {_shown(folder.parent)}"
    if src.get("model_file"):  # a model file anywhere (a URDF's robot may have been renamed)
        named = f" --name {name}" if src["model_file"].endswith(".urdf") else ""
        return f"run `eomc derive {_shown(folder / src['model_file'])}{named}{sets}{out}` to regenerate"
    if model_source_hash(name) is None:
        return f"re-emit the model {name!r} the way it was made (no model file is recorded)"
    return REGENERATE if shipped and SOURCE_TREE and not sets else \
        f"run `eomc derive {name}{sets}{out}` to regenerate"


def build_command(folder: Path) -> str:
    """The command that compiles ``folder``'s C into the library the runtime checks."""
    return "`make lib`" if _shipped(folder) and SOURCE_TREE else f"`eomc build {_shown(folder)}`"


def _shipped(folder: Path) -> bool:
    return folder.parent.resolve() == GENERATED.resolve()


def _shown(path: Path) -> str:
    """``path`` for a command line: relative to the working directory when inside it."""
    path = Path(os.path.normpath(path.absolute()))
    try:
        rel = path.relative_to(Path.cwd())
        text = rel.as_posix() if rel.parts else "."
    except ValueError:
        text = path.as_posix()
    return shlex.quote(text)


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
        self.param_domains: dict[str, str] = {p["name"]: p["domain"] for p in self.manifest["parameters"]}
        self.backend = _choose_backend(self.folder, self.manifest, backend)
        # the library once more through ctypes: its C functions for the single-call path in C
        self._library = ctypes.CDLL(str(self.folder / f"lib{self.name}.so")) if self.backend == "lib" else None
        self._functions: dict[str, GeneratedFunction] = {}
        for entry in self.manifest["functions"]:
            self._functions[entry["name"]] = GeneratedFunction(self, entry, self._load_function(entry))
        self._domain = self._functions[DOMAIN_FUNCTION]
        self._domain_ok = b""  # bytes of the last parameter vector that passed the domain check
        self.check_params(self.params)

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
        fn = self.function(name)
        self.__dict__[name] = fn  # found directly from now on: __getattr__ runs after a failed lookup
        return fn

    def __dir__(self):
        return list(super().__dir__()) + list(self._functions)

    # -- parameters ------------------------------------------------------------------
    def param_vector(self, p: ParamsLike = None, check: bool = True) -> np.ndarray:
        """Full parameter vector from None (defaults), a dict of overrides, or a full vector.

        Raises :class:`ParameterDomainError` for values outside the declared domains (unless
        ``check`` is false: the domain function's own calls).
        """
        if p is None:
            return self.params.copy()
        if isinstance(p, Mapping):
            vec = self.params.copy()
            for key, val in p.items():
                if key not in self.param_names:
                    raise KeyError(f"model {self.name!r} has no parameter {key!r}; parameters: "
                                   f"{', '.join(self.param_names)}")
                vec[self.param_names.index(key)] = float(val)
            if not math.isfinite(sum(vec.data)):  # (cheaper than numpy for a short vector; an overflow is looked at)
                _finite(vec, f"{self.name}: parameters")
            if check:
                self.check_params(vec)
            return vec
        if np.iscomplexobj(p):
            raise ValueError(f"model {self.name!r}: the parameter vector is complex; parameters are real")
        vec = np.asarray(p, dtype=float)
        if vec.shape != self.params.shape:
            raise ValueError(f"model {self.name!r}: parameter vector must have shape {self.params.shape} "
                             f"(in the order {self.param_names}), got {vec.shape}")
        if not math.isfinite(sum(vec.data)):
            _finite(vec, f"{self.name}: parameters")
        if check:
            self.check_params(vec)
        return vec

    def check_params(self, p: np.ndarray) -> None:
        """Raise :class:`ParameterDomainError` when the finite vector ``p`` leaves the domains.

        One call of the compiled ``parameter_domain`` function; the last vector that passed is
        remembered, so calls with unchanged parameters cost a byte comparison.
        """
        key = p.tobytes()
        if key == self._domain_ok:
            return
        f = self._domain
        with f._lock:
            f._inbufs[0][:] = p
            f._pkey = None
            f._eval()
            inside = f._outbufs[0][0] == 1.0
        if not inside:
            raise ParameterDomainError(f"model {self.name!r}: {self.domain_violations(p)}")
        self._domain_ok = key

    def check_param_rows(self, P: np.ndarray) -> None:
        """The domain check of every row of ``P`` (N, n_p) in one mapped call; names the first bad row."""
        inside = self._domain.batch(P)[0]
        if not np.all(inside == 1.0):
            row = int(np.flatnonzero(inside != 1.0)[0])
            raise ParameterDomainError(f"model {self.name!r}: parameter row {row} of {P.shape[0]}: "
                                       f"{self.domain_violations(P[row])}")

    def domain_violations(self, p: np.ndarray) -> str:
        """What in ``p`` lies outside the domains, one clause per parameter or body ('' if nothing)."""
        _, margins, inertia = self._domain(p)
        spec = self.manifest["parameter_domain"]
        bodies = spec["inertia_bodies"]
        said, out = set(), []
        for m, v in zip(spec["margins"], np.atleast_1d(margins)):
            if (v > 0 if m["strict"] else v >= 0) or (m["kind"], m["name"]) in said:
                continue
            said.add((m["kind"], m["name"]))
            uses = ", ".join(f"{n} = {p[self.param_names.index(n)]:g}" for n in m["parameters"])
            if m["kind"] == "parameter":
                name = m["name"]
                out.append(f"parameter {name!r} = {p[self.param_names.index(name)]:g} "
                           f"{self.param_units[name]} lies outside its domain {self.param_domains[name]}")
            elif m["kind"] == "mass":
                out.append(f"body {m['name']!r} has mass {v:g} (must be > 0) at {uses}")
            else:
                k = bodies.index(m["name"])
                I = np.asarray(inertia)[:, 3 * k:3 * k + 3]
                planar = m["what"] == "zz"  # only I_zz given
                rule = "I_zz must be >= 0" if planar else "each must be >= 0 and at most the sum of the other two"
                moments = [I[2, 2]] if planar else np.linalg.eigvalsh((I + I.T) / 2)
                out.append(f"the inertia of body {m['name']!r} is not physical at {uses} (principal moments "
                           f"{', '.join(f'{e:.4g}' for e in moments)}: {rule})")
        return "; ".join(out)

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
        self._check_p = self._has_p and self.name != DOMAIN_FUNCTION
        # bytes of the parameter buffer when they are known finite and inside the domains (None: unknown);
        # the defaults' own bytes object when it holds the defaults
        self._default_key = model.params.tobytes()
        self._pkey: bytes | None = None
        self._domain_eval: Any = None  # the domain function bound to this function's parameter buffer
        self._sx: ca.Function | None = None
        self._lock = threading.Lock()  # the buffers are shared: one call at a time per function
        self._sig_shapes = self._flat_shapes[:self._nsig]
        self._sigbufs = self._inbufs[:self._nsig]
        self._sigbuf = self._inall[:sum(s[0] for s in self._sig_shapes)]  # the signals lead, p is last
        self._pbuf = self._inbufs[-1] if self._has_p else np.zeros(0)
        self._pshape = self._pbuf.shape
        # the fast path copies through memoryviews of the signal buffers; not when a signal is a
        # matrix (those arrive row-major and are transposed on the slow path)
        self._fast = all(c == 1 for _, c in self.in_shapes)
        self._sigviews = [b.data for b in self._sigbufs]
        self._signals_finite = _finiteness_test(self._sigbuf)
        self._params_finite = _finiteness_test(self._pbuf)
        self._out0 = self._outbufs[0] if self._outbufs else np.zeros(0)  # the one vector output, when so
        self._caller: Any = None  # the single-call path in C (runtime.fastcall), on a compiled library
        if model._library is not None and self._fast:
            from runtime import fastcall

            self._caller = fastcall.caller(model._library, self.name, sizes[:self._nsig], self._has_p, model.params,
                                           [(s[0], s[1]) for s in self.out_shapes], self.out_scalar)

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

        Outputs are fresh arrays: a result kept by the caller is never overwritten by a later call.
        Thread-safe: the preallocated buffers are shared, so calls of one function are serialized.
        """
        c = self._caller
        if c is not None:  # the C path first: plain vectors, known parameters
            out = c.call(args, p)
            if out is not NotImplemented:
                return out
        n = self._nsig
        if len(args) != n:
            args, p = (args[:n], args[n]) if len(args) == n + 1 and p is None and self._has_p \
                else self._split_p(args, p, self.name)
        if p is not None and not self._has_p:
            raise TypeError(f"{self.model.name}.{self.name}({', '.join(self.in_names)}) takes no parameters p")
        lock = self._lock
        lock.acquire()  # (cheaper than a with-block)
        try:
            if not self._fast or not self._fill_fast(args, p):
                self._fill(args, p)
            self._eval()
            if c is not None and type(p) is np.ndarray and self._pkey is not None:
                c.accept(self._pbuf)  # the copy checked here: the C path may take these parameters next time
            if self._one_vector:
                return self._out0.copy()
            outs = [float(b[0]) if sc else _shape_out(b, s)
                    for b, s, sc in zip(self._outbufs, self.out_shapes, self.out_scalar)]
        finally:
            lock.release()
        return outs[0] if len(outs) == 1 else tuple(outs)

    def _fill_fast(self, args: tuple, p: ParamsLike) -> bool:
        """Fill the input buffers from native float64 arrays of exactly the vector shapes (p None, a
        dict of overrides or such a vector), all finite: what most calls pass. False, with nothing
        raised, otherwise (:meth:`_fill` then converts, checks and names what is wrong); raises
        what :meth:`GeneratedModel.param_vector` raises for a dict, and :class:`ParameterDomainError`.

        A memoryview assignment copies only between buffers of one format ('d') and one shape:
        the dtype and shape checks and the copy in one C call.
        """
        try:
            for view, a in zip(self._sigviews, args):
                view[:] = a
        except (TypeError, ValueError):  # not a buffer, or another format or shape
            return False
        if not self._signals_finite():
            return False
        if not self._has_p:  # a function of the signals alone (integrate, difference, ...)
            return p is None
        if p is None:
            if self._pkey is not self._default_key:
                self._pbuf[...] = self.model.params
                self._pkey = self._default_key
            return True
        if type(p) is not np.ndarray:
            if not isinstance(p, Mapping):
                return False
            p = self.model.param_vector(p, check=self._check_p)  # overrides by name: known, finite, inside
        if p.shape != self._pshape or p.dtype is not _FLOAT:
            return False
        self._pbuf[...] = p  # copied once: the check, the key and the evaluation all read this copy
        key = self._pbuf.tobytes()
        if key != self._pkey:  # new parameters: finite, then inside the domains
            self._pkey = None
            if not self._params_finite():
                return False
            self._check_domain()
            self._pkey = key
        return True

    def _fill(self, args: tuple, p: ParamsLike) -> None:
        """Any accepted input (lists, other dtypes, (n, 1) columns, row-major matrices, dicts of
        parameters): converted, shape-checked, checked finite and the parameters checked against
        their domains, each with a clear error."""
        bufs = self._inbufs
        for k, (buf, a) in enumerate(zip(bufs, args)):
            buf[:] = self._slow_input(a, k)
        checked = True  # the parameter buffer holds parameters known inside the domains
        if self._has_p:
            if p is None:
                if self._pkey is not self._default_key:
                    bufs[-1][:] = self.model.params
                    self._pkey = self._default_key
            else:
                self._pkey = None
                if type(p) is np.ndarray and p.shape == self._pshape and p.dtype.kind != "c":
                    bufs[-1][:] = p  # a full vector goes straight in (the reduction below checks it is finite)
                    checked = False
                else:
                    bufs[-1][:] = self.model.param_vector(p, check=self._check_p)
        with np.errstate(over="ignore"):  # a sum that overflows is looked at entry by entry
            total = np.add.reduce(self._inall)
        if not math.isfinite(total):
            self._report_nonfinite()
        if not checked:
            self._check_domain()
        if self._has_p and self._pkey is None:
            self._pkey = bufs[-1].tobytes()

    def _check_domain(self) -> None:
        """The domain check of the parameter buffer, in place: the domain function reads it directly."""
        if not self._check_p:
            return
        if self._domain_eval is None:
            dom = self.model._domain
            self._domain_out = [np.zeros(int(np.prod(s))) for s in dom.out_shapes]
            self._domain_buf, self._domain_eval = bind_buffers(dom.casadi, [self._inbufs[-1]], self._domain_out)
            self._domain_inside = self._domain_out[0].data  # (indexing a memoryview gives a float, cheaply)
        self._domain_eval()
        if self._domain_inside[0] != 1.0:
            p = self._inbufs[-1].copy()
            raise ParameterDomainError(f"model {self.model.name!r}: {self.model.domain_violations(p)}")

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
        if any(np.iscomplexobj(a) for a in (*args, p) if not isinstance(a, Mapping)):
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
                cols.append(self.model.param_vector(p, check=self._check_p))
        for name, c in zip(self.in_names, cols):
            if not math.isfinite(np.add.reduce(c, axis=None)):
                _finite(c, f"{self.model.name}.{self.name}.batch: input {name!r}")
        if self._check_p and p_rows is not None:
            self.model.check_param_rows(cols[-1])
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
_FLOAT = np.dtype(float)  # native float64: the one dtype the fast path copies without conversion


def _finiteness_test(x: np.ndarray) -> Callable[[], bool]:
    """A cheap, silent test that the float64 vector ``x`` (a buffer, read at each test) is finite:
    up to some 150 entries, their sum as Python floats (an overflowing sum says no: callers then
    look entry by entry); beyond, numpy's entrywise test, which costs more for short vectors."""
    if x.size <= 150:
        view = x.data
        return lambda: math.isfinite(sum(view))
    return lambda: bool(np.isfinite(x).all())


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
        raise GeneratedModelError(f"no generated model at {folder} (missing manifest.json); "
                                  f"{regenerate_command(folder)}")
    try:
        man = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise GeneratedModelError(f"{path} is not valid JSON ({exc}); {regenerate_command(folder)}") from None
    if man.get("manifest_version") != MANIFEST_VERSION:
        raise GeneratedModelError(f"{path}: manifest version {man.get('manifest_version')} is not the supported "
                                  f"{MANIFEST_VERSION}; {regenerate_command(folder)}")
    return man


def _verify(folder: Path, man: dict, check_stale: bool) -> None:
    have = man["versions"]["casadi"]
    installed = ca.__version__  # type: ignore[attr-defined]  # (missing from CasADi's stubs)
    if have != installed:
        raise GeneratedModelError(f"{folder.name}: generated with CasADi {have}, but CasADi {installed} "
                                  f"is installed; {regenerate_command(folder, man)} (or install casadi=={have})")
    for fname, sha in man.get("files", {}).items():
        f = folder / fname
        if not f.exists():
            raise GeneratedModelError(f"{folder.name}: file {fname} listed in the manifest is missing; "
                                      f"{regenerate_command(folder, man)}")
        if hashlib.sha256(f.read_bytes()).hexdigest() != sha:
            raise GeneratedModelError(f"{folder.name}: {fname} does not match its manifest hash (edited by hand?); "
                                      f"{regenerate_command(folder, man)}")
    for entry in man["functions"]:
        if not (folder / entry["file"]).exists():
            raise GeneratedModelError(f"{folder.name}: missing {entry['file']}; {regenerate_command(folder, man)}")
    why = _stale_sources(folder, man) if check_stale and DERIVE.is_dir() else ""
    if why:
        raise GeneratedModelError(f"{folder.name}: generated files are stale ({why}); "
                                  f"{regenerate_command(folder, man)}, or load(..., check_stale=False)")


def _stale_sources(folder: Path, man: dict) -> str:
    """Which recorded source changed since ``folder`` was generated ('' when none did, or when the
    model file is not where the manifest says: moved away, or a model built in code)."""
    src = man["sources"]
    if derive_sources_hash() != src["derive_sha256"]:
        return "derive/ changed since they were generated"
    if src.get("model_file"):
        model = folder / src["model_file"]
    else:  # a shipped model, found by name (a manifest of an older derive records no "files")
        model = DERIVE / "models" / f"{man['model']}.py"
    files = src.get("files") or {model.name: src["model_sha256"]}
    if not model.is_file():
        return ""
    for rel, sha in files.items():
        f = model.parent / rel
        if not f.is_file():
            return f"{_shown(f)}, recorded in the manifest, is missing"
        if hashlib.sha256(f.read_bytes()).hexdigest() != sha:
            return f"{_shown(f)} changed since they were generated"
    return ""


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

    ``eomc build`` (:mod:`runtime.build`) stamps the library with the ``sha256sum`` of the C files it
    compiled; every C source the manifest lists must be there with its hash, and nothing else.
    """
    name = man["model"]
    lib, stamp = folder / f"lib{name}.so", folder / f"lib{name}.so.sha256"
    build = build_command(folder)
    if "c_sources" not in man:
        return (f"its manifest lists no C sources (written by an older derive); "
                f"{regenerate_command(folder, man).removesuffix(' to regenerate')}, then {build}")
    if not lib.exists() or not stamp.exists():
        return f"no compiled library lib{name}.so (with its stamp); run {build}"
    built = {f: sha for sha, _, f in (line.partition("  ") for line in stamp.read_text().splitlines())}
    stale = sorted(f for f, sha in man["c_sources"].items() if built.get(f) != sha)
    extra = sorted(set(built) - set(man["c_sources"]))
    if stale:
        return (f"lib{name}.so was not built from the current {', '.join(stale[:5])}"
                f"{f' and {len(stale) - 5} more C files' if len(stale) > 5 else ''}; run {build}")
    if extra:
        return (f"lib{name}.so was built from C files the manifest does not list ({', '.join(extra)}); "
                f"run {build}")
    return ""
