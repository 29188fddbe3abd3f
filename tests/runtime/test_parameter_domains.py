"""Parameter domains at run time: every route that takes parameters refuses values outside
them, naming the parameter, its value and its domain; inertias are judged as numpy's
eigenvalues judge them; unchanged parameters are not checked again."""

from __future__ import annotations

import json

import numpy as np
import pytest

import runtime
from runtime import ParameterDomainError


@pytest.fixture(scope="module")
def homer():
    return runtime.load("homer")


@pytest.fixture(scope="module")
def whipple():
    return runtime.load("whipple")


def _homer_args(homer):
    return np.zeros(6), np.zeros(6), np.zeros(6)


def test_manifest_records_every_domain():
    expect = {"homer": {"m1": "(0, inf)", "rho": "[0, inf)", "phi1": "(-inf, inf)"},
              "leonard": {"m": "(0, inf)", "J": "[0, inf)", "L_A": "(-inf, inf)", "V": "(-inf, inf)"},
              "whipple": {"I_Bxx": "(0, inf)", "I_Bxz": "(-inf, inf)", "lambda": "(-inf, inf)"}}
    for name, some in expect.items():
        man = json.loads((runtime.model.GENERATED / name / "manifest.json").read_text())
        domains = {p["name"]: p["domain"] for p in man["parameters"]}
        assert set(domains) == {p["name"] for p in man["parameters"]}
        assert some.items() <= domains.items()
        kinds = {(m["kind"], m["name"]) for m in man["parameter_domain"]["margins"]}
        bodies = man["parameter_domain"]["inertia_bodies"]
        assert {("mass", b) for b in bodies} | {("inertia", b) for b in bodies} <= kinds


@pytest.mark.parametrize("route", ["dict", "vector", "param_vector", "batch shared", "batch rows"])
def test_the_audits_negative_mass_is_refused_on_every_route(homer, route):
    q, qd, u = _homer_args(homer)
    bad = homer.param_vector().copy()
    bad[homer.param_names.index("m1")] = -10.0
    calls = {"dict": lambda: homer.forward_dynamics(q, qd, u, {"m1": -10}),
             "vector": lambda: homer.forward_dynamics(q, qd, u, bad),
             "param_vector": lambda: homer.param_vector({"m1": -10}),
             "batch shared": lambda: homer.forward_dynamics.batch(np.tile(q, (4, 1)), qd, u, {"m1": -10}),
             "batch rows": lambda: homer.forward_dynamics.batch(q, qd, u, np.vstack([homer.params] * 2 + [bad])),
             }
    with pytest.raises(ParameterDomainError, match=r"model 'homer': .*parameter 'm1' = -10 kg lies outside its "
                                                   r"domain \(0, inf\)"):
        calls[route]()
    if route == "batch rows":
        with pytest.raises(ParameterDomainError, match=r"parameter row 2 of 3"):
            calls[route]()
    assert np.all(np.isfinite(homer.forward_dynamics(q, qd, u)))  # defaults still fine afterwards


def test_every_declared_bound_is_enforced(homer):
    q, qd, u = _homer_args(homer)
    for name, dom in homer.param_domains.items():
        if dom == "(-inf, inf)":
            continue
        edge = 0.0  # every bounded domain of the shipped models starts at 0
        if dom.startswith("("):
            with pytest.raises(ParameterDomainError, match=rf"parameter '{name}' = 0 .*domain \(0, inf\)"):
                homer.forward_dynamics(q, qd, u, {name: edge})
        else:
            homer.param_vector({name: edge})  # closed at 0: allowed
        with pytest.raises(ParameterDomainError, match=rf"parameter '{name}' = -1e-09"):
            homer.forward_dynamics(q, qd, u, {name: -1e-9})


def test_a_triangle_violating_inertia_is_refused(whipple):
    q = np.zeros(8)
    with pytest.raises(ParameterDomainError, match=r"the inertia of body 'rear_frame' is not physical at "
                                                   r"I_Bxx = 9.2, I_Bxz = 2.4, I_Byy = 11, I_Bzz = 30\b.*principal "
                                                   r"moments 8.9.*at most the sum of the other two"):
        whipple.mass_matrix(q, {"I_Bzz": 30.0})  # every entry positive, the tensor positive definite
    # a thin wheel given exactly (axle = 2 x diameter) is on the edge and passes; beyond it, not
    whipple.mass_matrix(q, {"I_Rxx": 0.06, "I_Ryy": 0.12})
    with pytest.raises(ParameterDomainError, match=r"body 'rear_wheel'"):
        whipple.mass_matrix(q, {"I_Rxx": 0.06, "I_Ryy": 0.12 * (1 + 1e-9)})


def test_inertia_verdicts_agree_with_numpy_eigenvalues(whipple):
    """The compiled minors against an independent route: the eigenvalues of the rear frame's
    tensor (turned into the body frame by lambda, which the verdict must not depend on)."""
    rng = np.random.default_rng(5)
    names = ["I_Bxx", "I_Byy", "I_Bzz", "I_Bxz"]
    idx = [whipple.param_names.index(n) for n in names]
    P = np.tile(whipple.params, (400, 1))
    P[:, idx[:3]] = rng.uniform(0.5, 12.0, (400, 3))
    P[:, idx[3]] = rng.uniform(-4.0, 4.0, 400)
    P[:, whipple.param_names.index("lambda")] = rng.uniform(-1.5, 1.5, 400)
    inside = whipple.parameter_domain.batch(P)[0]
    for row, ok in zip(P, inside):
        Ixx, Iyy, Izz, Ixz = row[idx]
        e = np.linalg.eigvalsh(np.array([[Ixx, 0, Ixz], [0, Iyy, 0], [Ixz, 0, Izz]]))
        physical = e[0] >= 0 and e[2] <= e[0] + e[1]
        assert bool(ok) == physical, (row[idx], e)
    assert 50 < inside.sum() < 350  # both verdicts occur


def test_changed_parameters_are_checked_again(homer):
    """The remembered vector is compared by content: the same array edited in place is checked."""
    q, qd, u = _homer_args(homer)
    p = homer.params.copy()
    homer.forward_dynamics(q, qd, u, p)
    p[homer.param_names.index("J")] = -0.1
    with pytest.raises(ParameterDomainError, match=r"parameter 'J' = -0.1"):
        homer.forward_dynamics(q, qd, u, p)
    with pytest.raises(ParameterDomainError, match=r"parameter 'J' = -0.1"):  # and again: nothing remembered
        homer.forward_dynamics(q, qd, u, p)
    p[homer.param_names.index("J")] = 0.2
    assert np.all(np.isfinite(homer.forward_dynamics(q, qd, u, p)))


def test_the_domain_function_itself_reports_instead_of_raising(whipple):
    inside, margins, inertia = whipple.parameter_domain({"m_R": -1.0, "I_Bzz": 30.0})
    assert inside == 0.0
    spec = whipple.manifest["parameter_domain"]
    bad = {(m["kind"], m["name"]) for m, v in zip(spec["margins"], margins) if v < 0}
    assert bad == {("parameter", "m_R"), ("mass", "rear_wheel"), ("inertia", "rear_frame")}
    assert inertia.shape == (3, 3 * len(spec["inertia_bodies"]))
