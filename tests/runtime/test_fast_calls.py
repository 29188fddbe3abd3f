"""The runtime's single-call paths: native float64 vectors take the fast path, everything else the
slow one; both give CasADi's own numbers, fresh outputs, and the same errors, on both backends."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

import runtime
from runtime import ParameterDomainError
from runtime.model import GENERATED, GeneratedModelError

REPO = Path(__file__).resolve().parents[2]
MODELS = ["leonard", "homer", "whipple"]


def _lib_model(name: str, tmp: Path) -> runtime.GeneratedModel:
    """The compiled-library backend: the repository's library when it is current, else one built
    from a copy of the generated folder (``make lib``)."""
    try:
        return runtime.load(name, backend="lib")
    except GeneratedModelError:
        dst = tmp / name
        shutil.copytree(GENERATED / name, dst, ignore=shutil.ignore_patterns("lib*", "*.o"))
        res = subprocess.run(["make", "-C", str(REPO), "--no-print-directory", "lib", f"GENERATED={tmp}"],
                             capture_output=True, text=True)
        assert res.returncode == 0, res.stdout + res.stderr
        return runtime.load(name, root=tmp, backend="lib")


@pytest.fixture(scope="module", params=["casadi", "lib"])
def backend(request, tmp_path_factory):
    """name -> model on one backend."""
    tmp = tmp_path_factory.mktemp(request.param)
    if request.param == "casadi":
        return {name: runtime.load(name, backend="casadi") for name in MODELS}
    return {name: _lib_model(name, tmp) for name in MODELS}


def _inputs(f, rng) -> list[np.ndarray]:
    """Random signals (float64, 1-D) and the default parameters scaled a little (all by one factor:
    the thin wheels' inertias stay on the physical side of their triangle inequality)."""
    sig = [rng.normal(scale=0.3, size=shape[0]) for shape in f.in_shapes[:len(f.signals)]]
    return sig + ([f.model.params * rng.uniform(0.99, 1.01)] if f.signals != f.in_names else [])


def _casadi_reference(f, args: list[np.ndarray]):
    """CasADi's own call of the same function object (its argument conversion, no buffers)."""
    res = f.casadi(*args)
    res = res if isinstance(res, (list, tuple)) else [res]
    return [float(r) if scalar else np.array(r).ravel() if shape[1] == 1 else np.array(r)
            for r, shape, scalar in zip(res, f.out_shapes, f.out_scalar)]


def _as_list(out) -> list:
    return list(out) if isinstance(out, tuple) else [out]


@pytest.mark.parametrize("name", MODELS)
def test_every_function_equals_casadis_own_call_bit_for_bit(backend, name):
    """Every function, fast path (p omitted and given) against CasADi evaluating the same function
    object: the same compiled code or VM on the same numbers, so the same bits; a misplaced buffer
    offset or a stale parameter buffer would differ."""
    model = backend[name]
    rng = np.random.default_rng(3)
    for fname in model.functions:
        f = model.function(fname)
        args = _inputs(f, rng)
        out = f(*args)
        ref = _casadi_reference(f, args)
        for got, want in zip(_as_list(out), ref, strict=True):
            assert type(got) is type(want), f"{name}.{fname}"
            np.testing.assert_array_equal(got, want, err_msg=f"{name}.{fname}")
        if f.signals != f.in_names:  # p omitted after a custom p: the defaults are back in the buffer
            want = _casadi_reference(f, args[:-1] + [model.params])
            for got, w in zip(_as_list(f(*args[:-1])), want, strict=True):
                np.testing.assert_array_equal(got, w, err_msg=f"{name}.{fname} defaults")


def test_backends_agree_to_round_off(backend):
    """The compiled C (-O3) and CasADi's VM evaluate the same expressions in the same order;
    contraction into fused multiply-adds may move the last bits."""
    other = {name: runtime.load(name, backend="casadi") for name in MODELS}
    rng = np.random.default_rng(4)
    for name in MODELS:
        f, g = backend[name].forward_dynamics, other[name].forward_dynamics
        args = _inputs(f, rng)
        np.testing.assert_allclose(f(*args), g(*args), rtol=1e-12, atol=1e-12)


def test_slow_path_inputs_give_the_fast_paths_numbers(backend):
    """Lists, ints, float32, (n, 1) columns, (1, n) rows, strided views, big-endian and read-only
    arrays are converted on the slow path: the same bits as float64 vectors of the same values."""
    f = backend["homer"].forward_dynamics
    rng = np.random.default_rng(5)
    q, qd, u, p = _inputs(f, rng)
    q32 = q.astype(np.float32)
    wide = np.zeros((6, 3))
    wide[:, 1] = qd
    readonly = u.copy()
    readonly.setflags(write=False)
    cases = {
        "lists": ((q.tolist(), qd.tolist(), u.tolist()), q, qd, u),
        "ints": ((np.arange(6), [0, 1, 0, 1, 0, 1], u), np.arange(6.0), np.array([0.0, 1, 0, 1, 0, 1]), u),
        "float32": ((q32, qd, u), q32.astype(float), qd, u),
        "columns and rows": ((q[:, None], qd[None, :], u), q, qd, u),
        "strided": ((q, wide[:, 1], u), q, qd, u),
        "big-endian": ((q.astype(">f8"), qd, u), q, qd, u),
        "read-only": ((q, qd, readonly), q, qd, u),
    }
    for what, (args, *plain) in cases.items():
        for pp in (None, p, p.tolist(), dict(zip(f.model.param_names, p))):
            want = f(*plain) if pp is None else f(*plain, p=p)
            np.testing.assert_array_equal(f(*args, p=pp), want, err_msg=f"{what}, p {type(pp).__name__}")


def test_outputs_are_fresh_and_not_aliased(backend):
    """A kept result is never overwritten by the next call, and never the internal buffer."""
    model = backend["whipple"]
    rng = np.random.default_rng(6)
    for fname in ("forward_dynamics", "mass_matrix", "linear_model", "kinetic_energy"):
        f = model.function(fname)
        a_args, b_args = _inputs(f, rng), _inputs(f, rng)
        a = _as_list(f(*a_args))
        kept = [np.copy(x) for x in a]
        b = _as_list(f(*b_args))
        for x, k, y in zip(a, kept, b):
            np.testing.assert_array_equal(x, k, err_msg=fname)
            assert not np.array_equal(x, y), fname
            if isinstance(x, np.ndarray):
                assert not any(np.shares_memory(x, buf) for buf in f._outbufs), fname
                x[...] = 0  # the caller owns it: writing into it does not reach the next call
        for x, k in zip(_as_list(f(*a_args)), kept):
            np.testing.assert_array_equal(x, k, err_msg=fname)


ERRORS = [
    (lambda q, qd, u, p: ((q[:2], qd, u), None), ValueError, r"input 'q' must have shape \(3,\), got \(2,\)"),
    (lambda q, qd, u, p: ((q, np.zeros(1), u), None), ValueError, r"input 'qd' must have shape \(3,\), got \(1,\)"),
    (lambda q, qd, u, p: ((q, qd, np.float64(1.0)), None), ValueError, r"input 'u' must have shape \(2,\), got \(\)"),
    (lambda q, qd, u, p: ((q, np.array([np.nan, 0, 0]), u), None), ValueError,
     r"leonard.forward_dynamics: input 'qd' contains NaN or Inf \(first at index \[0\]\)"),
    (lambda q, qd, u, p: ((q, qd, np.array([0, -np.inf])), p), ValueError,
     r"input 'u' contains NaN or Inf \(first at index \[1\]\)"),
    (lambda q, qd, u, p: ((q, qd, u), np.where(np.arange(p.size) == 3, np.nan, p)), ValueError,
     r"input 'p' contains NaN or Inf \(first at index \[3\]\)"),
    (lambda q, qd, u, p: ((q, qd, u), p[:5]), ValueError, r"parameter vector must have shape \(14,\).*got \(5,\)"),
    (lambda q, qd, u, p: ((q, qd, u), p[:, None]), ValueError, r"parameter vector must have shape \(14,\)"),
    (lambda q, qd, u, p: ((q, qd, u), {"mass": 1.0}), KeyError, r"no parameter 'mass'.*m, L, W"),
    (lambda q, qd, u, p: ((q, qd, u + 1j), None), ValueError, r"input 'u' is complex"),
    (lambda q, qd, u, p: ((q, qd, u), p + 0j), ValueError, r"complex"),
    (lambda q, qd, u, p: ((q, qd, u), np.where(np.arange(p.size) == 0, -1.0, p)), ParameterDomainError,
     r"model 'leonard': parameter 'm' = -1 kg lies outside its domain \(0, inf\)"),
]


@pytest.mark.parametrize("make, error, match", ERRORS)
def test_bad_inputs_raise_the_same_errors_and_leave_nothing_behind(backend, make, error, match):
    """Inputs the fast path would take but for their values (NaN, a domain violation) and ones it
    never takes raise what they always raised; the next good call gives the right numbers."""
    f = backend["leonard"].forward_dynamics
    q, qd, u = np.array([0.1, -0.2, 0.3]), np.array([0.4, 1.0, 0.2]), np.array([1.5, -0.5])
    p = f.model.params.copy()
    args, pp = make(q, qd, u, p)
    for _ in range(2):  # twice: a failed call remembers nothing
        with pytest.raises(error, match=match):
            f(*args, p=pp)
    np.testing.assert_array_equal(f(q, qd, u), _casadi_reference(f, [q, qd, u, f.model.params])[0])
    p2 = p * 1.01
    np.testing.assert_array_equal(f(q, qd, u, p2), _casadi_reference(f, [q, qd, u, p2])[0])


def test_parameters_are_checked_whenever_their_bytes_change(backend):
    """The domain check is skipped only for the bytes that passed last; the domain function's own
    buffer, written by the model's checks, does not leak into its next call."""
    model = backend["homer"]
    f = model.forward_dynamics
    q = qd = u = np.zeros(6)
    p = model.params.copy()
    f(q, qd, u, p)
    p[model.param_names.index("m1")] = -2.0
    with pytest.raises(ParameterDomainError, match=r"parameter 'm1' = -2 kg"):
        f(q, qd, u, p=p)
    f(q, qd, u)  # defaults in between
    with pytest.raises(ParameterDomainError, match=r"parameter 'm1' = -2 kg"):
        f(q, qd, u, p)
    first = model.parameter_domain()
    model.param_vector({"m1": 3.0})  # runs the domain function on other parameters
    np.testing.assert_array_equal(model.parameter_domain()[1], first[1])


def test_sums_that_overflow_are_not_mistaken_for_non_finite_inputs(backend):
    """The fast path's finiteness test sums; a finite input whose sum overflows takes the slow path,
    which looks entry by entry and evaluates."""
    f = backend["leonard"].kinetic_energy
    q, qd = np.zeros(3), np.array([1e308, 1e308, 0.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the overflowing sums are silent
        value = f(q, qd)
    assert value == _casadi_reference(f, [q, qd, f.model.params])[0]



def test_threads_get_their_own_results_with_changing_parameters(backend):
    """Signals and parameters differ per call on four threads: the shared buffers are serialized."""
    model = backend["leonard"]
    f = model.forward_dynamics
    rng = np.random.default_rng(7)
    n = 300
    Q, QD, U = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 2))
    P = model.params * rng.uniform(0.9, 1.1, (n, model.params.size))
    ref = f.batch(Q, QD, U, P)
    with ThreadPoolExecutor(4) as ex:
        out = list(ex.map(lambda k: f(Q[k], QD[k], U[k], P[k] if k % 3 else None), range(n)))
    defaults = f.batch(Q, QD, U)
    want = np.array([ref[k] if k % 3 else defaults[k] for k in range(n)])
    np.testing.assert_allclose(np.array(out), want, rtol=1e-14, atol=1e-14)


def test_functions_are_attributes_once_found(backend):
    model = backend["leonard"]
    assert model.forward_dynamics is model.function("forward_dynamics")
    assert "forward_dynamics" in vars(model)  # found directly from now on
    with pytest.raises(AttributeError, match=r"no function 'nope'.*mass_matrix"):
        _ = model.nope


def test_non_finite_inputs_are_named_silently_on_long_buffers(backend):
    """HOMER's PID law has a long signal buffer (33 entries); an Inf or NaN anywhere is named,
    with no floating-point warning on the way (warnings are errors here)."""
    f = backend["homer"].pid_control
    args = [np.zeros(shape[0]) for shape in f.in_shapes[:-1]]
    for k, name in enumerate(f.signals):
        for bad in (np.inf, -np.inf, np.nan):
            broken = [a.copy() for a in args]
            broken[k][-1] = bad
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                with pytest.raises(ValueError, match=rf"input '{name}' contains NaN or Inf"):
                    f(*broken)
    np.testing.assert_array_equal(f(*args), _casadi_reference(f, args + [f.model.params])[0])


def test_the_c_path_serves_plain_calls_on_the_library(tmp_path):
    """On a compiled library the plain calls go through the C caller (runtime.fastcall): the same
    bits as the Python path (given a list, which the C path declines), parameters taken without a
    check only when they are the bytes last checked; EOMC_NO_FASTCALL=1 switches it off."""
    model = _lib_model("homer", tmp_path)
    f = model.forward_dynamics
    assert f._caller is not None
    rng = np.random.default_rng(7)
    q, qd, u = (rng.normal(size=6) for _ in range(3))
    p = model.params * 1.01
    assert f._caller.call((q, qd, u), None) is not NotImplemented  # the defaults: served in C
    assert f._caller.call((q, qd, u), p) is NotImplemented  # unchecked parameters: declined
    np.testing.assert_array_equal(f(q, qd, u, p), f(list(q), list(qd), list(u), list(p)))
    assert f._caller.call((q, qd, u, p), None) is not NotImplemented  # now checked: served, p positional too
    np.testing.assert_array_equal(f(q, qd, u, p), f(list(q), list(qd), list(u), list(p)))
    p[0] = -1.0  # changed in place: declined, then the domain check raises
    with pytest.raises(ParameterDomainError):
        f(q, qd, u, p)
    for bad in (np.r_[q[:5], np.nan], q.astype(np.float32), q[::-1][::-1].reshape(6, 1), q[:5]):
        assert f._caller.call((bad, qd, u), None) is NotImplemented
    code = (f"import runtime; f = runtime.load('homer', root={str(model.folder.parent)!r}, backend='lib')"
            ".forward_dynamics; print(f._caller is None)")
    off = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                         env={**os.environ, "EOMC_NO_FASTCALL": "1"})
    assert off.stdout.strip() == "True", off.stderr
