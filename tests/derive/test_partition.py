"""Partitioned dynamics is generic: any split of any model reproduces the full constrained accelerations."""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np
import pytest

from derive import partition
from derive.emit import solve_kkt
from derive.equations import sample_states
from tests.conftest import derivation


def _pieces(name: str):
    d = derivation(name)
    pc = d.lagrange("torque").sx
    return d, d.signals, pc["M"], pc["Mdot_qd"] - pc["G"] - pc["Q0"], pc["D"], pc["A"], pc["Adot_qd"]


@pytest.mark.parametrize("name", ["leonard", "homer"])
def test_every_split_reproduces_forward_dynamics(name):
    d, sig, M, h, D, A, Adot_qd = _pieces(name)
    n, m = A.shape[1], A.shape[0]
    e = d.lagrange("torque")
    qdd = solve_kkt(e.sx["matrix"], e.sx["rhs"], n, m)[:n]
    proj = partition.project(M, h, D, A, Adot_qd)
    u = sig.u["torque"]
    splits = [list(c) for k in range(1, n) for c in itertools.combinations(range(n), k)]
    rng = np.random.default_rng(5)
    states = sample_states(d.model, rng, 3, d.signals)
    for i1 in splits[:: max(1, len(splits) // 12)]:
        i2 = [i for i in range(n) if i not in i1]
        red = partition.reduce(M, proj, i1, i2)
        q1dd = ca.solve(red.Mt, red.Ht @ u - red.ft)
        f = ca.Function("f", [sig.q, sig.qd, u, sig.p], [q1dd, qdd[i1], proj.H @ u - proj.f - M @ qdd])
        for s in states:
            p = [s["p"][k] for k in d.model.param_symbols]
            uu = rng.normal(size=u.shape[0])
            a, b, resid = (np.array(v).ravel() for v in f(s["q"], s["qd"], uu, p))
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * max(1, np.abs(b).max()))
            assert np.abs(resid).max() < 1e-8 * max(1, np.abs(b).max())  # M qdd + f = H u (eq. 3.8)
