"""Hand generated models to python-control and do-mpc.

Both libraries are optional: they are imported by the function that needs them, and a
missing one raises an ``ImportError`` that says what to install (``pip install
'eomc[test]'`` brings both).

:func:`to_statespace`
    A linear-model function of a generated model (``linear_model``, ``linear_model_motor``,
    ...: see :func:`linear_models`) as a ``control.StateSpace``, continuous or, with ``Ts``,
    discretized by zero-order hold (:func:`runtime.lti.c2d`). States, inputs and outputs are
    named as in the manifest.
:func:`to_do_mpc_model`
    A ``do_mpc.model.Model`` built from the generated CasADi functions: either a linear
    model (continuous, or discrete with ``Ts``) or the nonlinear forward dynamics
    ``[q, qd]' = [qd, qdd(q, qd, u, p)]``. Parameters named in ``free`` become do-mpc
    parameters (``_p``, for robust or multi-stage MPC and estimation); the others take
    their values from ``p``.

Using a generated function directly in your own CasADi code (``casadi.Opti``,
integrators, acados-style OCPs) needs nothing from this module: see ``docs/interop.md`` and
``examples/casadi_interop.py``.
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from . import lti
from .model import GeneratedModel, ParamsLike, load

if TYPE_CHECKING:  # optional dependencies: only their types are needed here
    import control
    import do_mpc

__all__ = ["linear_models", "to_statespace", "to_do_mpc_model", "dynamics_functions"]

_INSTALL = {"control": "control", "do_mpc": "do-mpc"}


def _optional(module: str, caller: str) -> Any:
    """Import an optional dependency, or say which package ``caller`` needs."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # do-mpc warns about its own optional features
            return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"runtime.interop.{caller} needs the {_INSTALL[module]!r} package: "
                          f"pip install {_INSTALL[module]} (or pip install 'eomc[test]')") from exc


def _model(model: GeneratedModel | str) -> GeneratedModel:
    return load(model) if isinstance(model, str) else model


def linear_models(model: GeneratedModel | str) -> dict[str, str]:
    """Linear-model functions of a generated model and their input mode.

    Parameters
    ----------
    model : GeneratedModel or str
        A loaded model or the name of one in ``generated/``.

    Returns
    -------
    dict
        Function name (e.g. ``'linear_model_motor'``) to the input mode of the manifest
        (e.g. ``'motor'``), whose inputs the function's ``G`` multiplies.
    """
    md = _model(model)
    entries = md.manifest.get("linearization", {}).items()
    return dict(sorted((entry["function"], mode) for mode, entry in entries))


def _linear_entry(md: GeneratedModel, function: str, caller: str) -> tuple[str, dict]:
    funcs = linear_models(md)
    if function not in funcs:
        have = ", ".join(funcs) or "none (the model declares no nominal trajectory)"
        raise ValueError(f"runtime.interop.{caller}: {function!r} is not a linear-model function of "
                         f"{md.name!r}; it has: {have}")
    mode = funcs[function]
    return mode, md.manifest["linearization"][mode]


def _output_rows(md: GeneratedModel, entry: dict, outputs: str | None, p: ParamsLike,
                 n: int) -> tuple[np.ndarray, list[str]]:
    """``C`` and output names: the states themselves, or one group of ``output_matrix``."""
    if outputs is None:
        return np.eye(n), list(entry["states"])
    groups = entry.get("outputs", {})
    if outputs not in groups:
        raise ValueError(f"runtime.interop.to_statespace: {md.name!r} has no output group {outputs!r}; "
                         f"it has: {', '.join(groups) or 'none'} (or outputs=None for the states)")
    H = md.output_matrix(p=p)
    H = H if isinstance(H, tuple) else (H,)
    C = H[md.output_matrix.out_names.index(outputs)]
    return np.atleast_2d(np.asarray(C, dtype=float)), list(groups[outputs])


def to_statespace(model: GeneratedModel | str, function: str = "linear_model", p: ParamsLike = None,
                  Ts: float | None = None, outputs: str | None = None) -> control.StateSpace:
    """A linear-model function as a python-control ``StateSpace``.

    Parameters
    ----------
    model : GeneratedModel or str
        A loaded model or the name of one in ``generated/``.
    function : str
        One of :func:`linear_models` (``xdot = F(p) x + G(p) u`` about the nominal trajectory).
    p : dict, array_like or None
        Parameters: ``None`` for the manifest defaults, a dict of overrides by name, or the
        full vector.
    Ts : float, optional
        Sample period [s]: the zero-order hold of :func:`runtime.lti.c2d` (Matlab's
        ``c2d(..., 'zoh')``) with ``dt = Ts``. ``None``: continuous time.
    outputs : str, optional
        An output group of the linearization (``'H_gps'``, ``'H_enc'`` for Leonard), whose
        rows of ``output_matrix`` become ``C``; ``None``: ``C = I``, the outputs are the states.

    Returns
    -------
    control.StateSpace
        Named ``'<model>_<function>'`` (python-control forbids dots); states, inputs and
        outputs named as in the manifest (``D = 0``).

    Raises
    ------
    ImportError
        python-control is not installed.
    ValueError
        ``function`` is not a linear model of ``model``, or ``outputs`` is not one of its groups.
    """
    ct = _optional("control", "to_statespace")
    md = _model(model)
    mode, entry = _linear_entry(md, function, "to_statespace")
    F, G = md.function(function)(p=p)
    A, B = np.asarray(F, dtype=float), np.asarray(G, dtype=float).reshape(F.shape[0], -1)
    C, out_names = _output_rows(md, entry, outputs, p, A.shape[0])
    if Ts is not None:
        A, B = lti.c2d(A, B, Ts)
    D = np.zeros((C.shape[0], B.shape[1]))
    kwargs = {} if Ts is None else {"dt": float(Ts)}
    return ct.ss(A, B, C, D, states=list(entry["states"]), inputs=list(md.manifest["inputs"][mode]),
                 outputs=out_names, name=f"{md.name}_{function}", **kwargs)


def dynamics_functions(model: GeneratedModel | str) -> dict[str, str]:
    """Forward-dynamics functions ``qdd(q, qd, u, p)`` of a generated model and their input mode."""
    md = _model(model)
    out = {}
    for mode in md.manifest["inputs"]:
        name = "forward_dynamics" + ("" if mode == "torque" else f"_{mode}")
        if name in md.functions:
            out[name] = mode
    return out


def _free_names(md: GeneratedModel, free: str | Iterable[str]) -> list[str]:
    names = list(md.param_names) if free == "all" else list(free)
    unknown = [n for n in names if n not in md.param_names]
    if unknown:
        raise ValueError(f"runtime.interop.to_do_mpc_model: {md.name!r} has no parameters {unknown}; "
                         f"it has: {', '.join(md.param_names)}")
    return names


def _declare(dm: do_mpc.model.Model, kind: str, names: Sequence[str]) -> ca.SX:
    """One scalar do-mpc variable per name, stacked in that order."""
    return ca.vertcat(*[dm.set_variable(kind, n) for n in names]) if names else ca.SX(0, 1)


def to_do_mpc_model(model: GeneratedModel | str, function: str = "forward_dynamics",
                    p: ParamsLike = None, Ts: float | None = None,
                    free: str | Iterable[str] = ()) -> do_mpc.model.Model:
    """A do-mpc model (set up, ready for ``do_mpc.controller.MPC``) from generated functions.

    Parameters
    ----------
    model : GeneratedModel or str
        A loaded model or the name of one in ``generated/``.
    function : str
        A forward-dynamics function (:func:`dynamics_functions`: states ``q`` named by the
        coordinates and ``qd`` named ``<coordinate>_d``, continuous time; for a model with
        no-slip constraints ``A(q) qd = 0`` holds along the solution when the initial speeds
        satisfy it, up to integration drift) or a linear model
        (:func:`linear_models`: states named as in its linearization, deviations from the
        nominal trajectory).
    p : dict, array_like or None
        Values of the parameters that are not ``free`` (defaults, overrides or full vector).
    Ts : float, optional
        Linear models only: a discrete model ``x+ = Phi x + Gamma u`` (zero-order hold,
        :func:`runtime.lti.c2d`); needs every parameter fixed. ``None``: continuous time
        (do-mpc discretizes by orthogonal collocation).
    free : 'all' or iterable of str
        Parameters that become do-mpc parameters (``_p``, named as in the manifest; give
        their values with ``MPC.set_uncertainty_values``).

    Returns
    -------
    do_mpc.model.Model
        Variables ``_x``, ``_u`` and ``_p`` are scalars named from the manifest, so
        ``model.x['phi']`` or ``model.u['u_R']`` work in objectives and bounds.

    Raises
    ------
    ImportError
        do-mpc is not installed.
    ValueError
        Unknown function or parameter names, or ``Ts`` with a nonlinear model or free parameters.
    """
    dmpc = _optional("do_mpc", "to_do_mpc_model")
    md = _model(model)
    dyn, lin = dynamics_functions(md), linear_models(md)
    if function not in dyn and function not in lin:
        raise ValueError(f"runtime.interop.to_do_mpc_model: {function!r} is neither a forward-dynamics "
                         f"nor a linear-model function of {md.name!r}; it has: {', '.join([*dyn, *lin])}")
    free_names = _free_names(md, free)
    if Ts is not None and (function in dyn or free_names):
        raise ValueError("runtime.interop.to_do_mpc_model: Ts (a zero-order hold) needs a linear model "
                         "with every parameter fixed; give a continuous model to do-mpc otherwise")
    dm = dmpc.model.Model("continuous" if Ts is None else "discrete", "SX")
    mode = dyn.get(function) or lin[function]
    coords = md.manifest["coordinates"]
    states = ([*coords, *md.manifest.get("speeds", [f"{c}_d" for c in coords])]
              if function in dyn else list(md.manifest["linearization"][mode]["states"]))
    x = _declare(dm, "_x", states)
    u = _declare(dm, "_u", md.manifest["inputs"][mode])
    pv = ca.SX(md.param_vector(p))
    for name in free_names:
        pv[md.param_names.index(name)] = dm.set_variable("_p", name)
    rhs = _rhs(md, function, function in dyn, x, u, pv, p, Ts)
    for k, name in enumerate(states):
        dm.set_rhs(name, rhs[k])
    dm.setup()
    return dm


def _rhs(md: GeneratedModel, function: str, nonlinear: bool, x: ca.SX, u: ca.SX, pv: ca.SX,
         p: ParamsLike, Ts: float | None) -> ca.SX:
    """Right-hand side (or next state) as CasADi expressions of the generated functions."""
    f = md.function(function).sx
    if nonlinear:  # x = [q; v]: the coordinates' rates through the kinematic map (quaternions: q' = q v / 2)
        n = len(md.manifest["coordinates"])
        q, v = x[:n], x[n:]
        rates = md.function("configuration_rates").sx(q, v) if md.manifest.get("configuration") else v
        return ca.vertcat(rates, f(q, v, u, pv))
    if Ts is None:
        F, G = f(pv)
        return ca.mtimes(F, x) + ca.mtimes(G, u)
    F, G = md.function(function)(p=p)
    Phi, Gamma = lti.c2d(F, G, Ts)
    return ca.mtimes(ca.DM(Phi), x) + ca.mtimes(ca.DM(Gamma), u)
