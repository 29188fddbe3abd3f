"""The Whipple bicycle benchmark through the compiler: published numbers and an independent route.

The matrices come out of the derivation (generated ``benchmark_matrices`` / ``linear_model``,
parameters at runtime); the references are the paper's printed values and, at other
parameter sets, the Appendix A closed forms in ``tests/oracles/whipple_benchmark.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

import runtime
from derive.model import ModelError, T
from derive.pipeline import derive, load_model
from tests.oracles import whipple_benchmark as oracle

PINNED = ["w", "c", "lambda", "g", "r_R", "m_R", "I_Rxx", "I_Ryy", "x_B", "z_B", "m_B", "I_Bxx", "I_Byy", "I_Bzz",
          "I_Bxz", "x_H", "z_H", "m_H", "I_Hxx", "I_Hyy", "I_Hzz", "I_Hxz", "r_F", "m_F", "I_Fxx", "I_Fyy", "v"]


@pytest.fixture(scope="module")
def bike():
    return runtime.load("whipple")


def _rel(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


def test_pinned_names_and_defaults(bike):
    man = bike.manifest
    names = [p["name"] for p in man["parameters"]]
    assert sorted(names) == sorted(PINNED)
    for name in PINNED:
        assert bike.param(name) == pytest.approx(oracle.BENCHMARK[name], rel=1e-15)
    for f in ("benchmark_matrices", "linear_model", "mass_matrix", "constraint_matrix", "forward_dynamics",
              "multipliers"):
        assert f in bike.functions
    assert man["methods"] == ["kane", "lagrange", "newton_euler"] and not man["methods_skipped"]
    assert man["inputs"]["torque"] == ["T_phi", "T_delta"]
    assert man["linearization"]["torque"]["states"] == ["phi", "delta", "phi_d", "delta_d"]


def test_benchmark_matrices_equal_the_published_ones(bike):
    """Relative to each matrix's largest entry (the zero entries come out at round-off)."""
    M, C1, K0, K2 = bike.benchmark_matrices()
    for name, ours in (("M", M), ("C1", C1), ("K0", K0), ("K2", K2)):
        assert _rel(ours, oracle.PUBLISHED[name]) <= 1e-12, name


def test_self_stable_speed_range(bike):
    def eig(v):
        F, _ = bike.linear_model(p={"v": v})
        return np.linalg.eigvals(F)

    weave, capsize = oracle.stability_bounds(eig)
    assert weave == pytest.approx(oracle.WEAVE_SPEED, rel=1e-8, abs=0)
    assert capsize == pytest.approx(oracle.CAPSIZE_SPEED, rel=1e-8, abs=0)


def _physical(p: dict) -> bool:
    """Every body's inertia (the paper's axes) positive semi-definite with the triangle inequality."""
    tensors = [np.diag([p["I_Rxx"], p["I_Ryy"], p["I_Rxx"]]), np.diag([p["I_Fxx"], p["I_Fyy"], p["I_Fxx"]])]
    tensors += [np.array([[p[f"I_{b}xx"], 0, p[f"I_{b}xz"]], [0, p[f"I_{b}yy"], 0], [p[f"I_{b}xz"], 0, p[f"I_{b}zz"]]])
                for b in "BH"]
    moments = [np.linalg.eigvalsh(t) for t in tensors]
    return all(e[0] >= 0 and e[2] <= e[0] + e[1] for e in moments)


def _perturbed(rng) -> dict:
    """Benchmark parameters moved by up to 20 % each (products of inertia of either sign), drawn
    again until every body is one a mass distribution can have (the runtime refuses others)."""
    while True:
        p = {k: v * rng.uniform(0.8, 1.2) for k, v in oracle.BENCHMARK.items()}
        p["I_Bxz"], p["I_Hxz"] = rng.uniform(-1.0, 2.5), rng.uniform(-0.02, 0.01)  # either sign
        if _physical(p):
            return p


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_matrices_at_other_parameters_match_appendix_a(bike, seed):
    p = _perturbed(np.random.default_rng(seed))
    ours = dict(zip(("M", "C1", "K0", "K2"), bike.benchmark_matrices(p=p)))
    ref = oracle.canonical(p)
    for name in ref:
        assert _rel(ours[name], ref[name]) <= 1e-11, (name, seed)


@pytest.mark.parametrize("v", [0.5, 3.0, 7.5])
def test_linear_model_is_the_second_order_form(bike, v):
    """A(v) and B of linear_model against the oracle's state-space form, and B = [0; M^-1]."""
    p = _perturbed(np.random.default_rng(11))
    p["v"] = v
    F, G = bike.linear_model(p=p)
    ref = oracle.canonical(p)
    assert _rel(F, oracle.state_matrix(ref, v, p["g"])) <= 1e-10
    assert _rel(G, np.vstack([np.zeros((2, 2)), np.linalg.inv(ref["M"])])) <= 1e-10


def test_forward_dynamics_is_the_kkt_solution(bike):
    """forward_dynamics (Kane's reduced form) against the multipliers' KKT system built from the
    emitted pieces: M qdd + Mdot qd - G - D u - Q0 = A^T lam, A qdd = -Adot qd."""
    rng = np.random.default_rng(5)
    q = np.zeros(8)
    q[[2, 3, 6]] = rng.uniform(-0.4, 0.4, 3)
    q[4] = np.pi / 10
    for _ in range(30):  # the pitch from the front contact
        f = bike.holonomic_residual(q)[0]
        h = 1e-7
        dq = np.zeros(8)
        dq[4] = h
        q[4] -= f / ((bike.holonomic_residual(q + dq)[0] - f) / h)
    A = bike.constraint_matrix(q)
    ind, dep = [3, 5, 6], [0, 1, 2, 4, 7]
    qd = np.zeros(8)
    qd[ind] = rng.normal(size=3)
    qd[dep] = np.linalg.solve(A[:, dep], -A[:, ind] @ qd[ind])
    u = rng.normal(size=2)
    qdd = bike.forward_dynamics(q, qd, u)
    lam = bike.multipliers(q, qd, u)
    M = bike.mass_matrix(q)
    lhs = M @ qdd + bike.mass_matrix_dot_qd(q, qd) - bike.kinetic_gradient(q, qd) - bike.input_matrix(q) @ u
    # gravity is the only u-free generalized force: -dV/dq by central differences
    grad_V = np.array([(bike.potential_energy(q + e) - bike.potential_energy(q - e)) / 2e-6 for e in 1e-6 * np.eye(8)])
    assert _rel(lhs + grad_V, A.T @ lam) <= 1e-6  # finite-difference gravity: 1e-6 is its accuracy
    assert _rel(A @ qdd, -bike.constraint_bias(q, qd)) <= 1e-10


def test_nominal_violating_the_holonomic_constraint_is_refused():
    md = load_model("whipple")
    theta = md.q[4]
    md.linearization.nominal[theta] = 0  # the pitch must be lambda for the front wheel to touch the ground
    with pytest.raises(ModelError, match=r"model 'whipple': the nominal trajectory violates holonomic constraint "
                                         r"'front_height'.*fix the nominal value of theta"):
        derive(md, samples=20)


def test_nominal_rates_must_match():
    md = load_model("whipple")
    th_R = md.q[5]
    md.linearization.nominal[th_R.diff(T)] = 0
    with pytest.raises(ModelError, match=r"model 'whipple': nominal Derivative\(th_R\(t\), t\) = 0 is not the rate"):
        derive(md, samples=20)
