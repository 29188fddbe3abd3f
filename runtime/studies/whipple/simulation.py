"""Nonlinear runs of the generated bicycle: RK4 of the full state [q; qd] in one compiled mapaccum.

The accelerations come from ``forward_dynamics`` (they satisfy the differentiated constraints),
so the holonomic residual ``f(q)`` and the nonholonomic ``A(q) qd`` only drift by integration
error; both are monitored, with the total energy ``T + V``. The integrator is
:func:`runtime.plant.rk4`, the dependent speeds of the start :func:`runtime.plant.full_speeds`.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from runtime.model import GeneratedModel
from runtime.plant import full_speeds, rk4


def _step(model, h: float, substeps: int) -> ca.Function:
    """``(x, u, p) -> (x_next, [|f(q)|, |A qd|, T + V])`` over ``substeps`` RK4 steps of size ``h``."""
    fd = model.function("forward_dynamics").sx
    A = model.function("constraint_matrix").sx
    f = model.function("holonomic_residual").sx
    T = model.function("kinetic_energy").sx
    V = model.function("potential_energy").sx
    n = fd.size1_in(0)
    x, u, p = ca.SX.sym("x", 2 * n), ca.SX.sym("u", fd.size1_in(2)), ca.SX.sym("p", fd.size1_in(3))

    def rhs(xx):
        return ca.vertcat(xx[n:], fd(xx[:n], xx[n:], u, p))

    xn = rk4(rhs, x, h, substeps)
    q, qd = xn[:n], xn[n:]
    monitor = ca.vertcat(ca.norm_inf(f(q, p)), ca.norm_inf(A(q, p) @ qd), T(q, qd, p) + V(q, p))
    return ca.Function("bicycle_step", [x, u, p], [xn, monitor])


def initial_state(model: GeneratedModel, v: float, lean: float = 0.0, lean_rate: float = 0.5, steer_rate: float = 0.0,
                  p: dict | None = None) -> np.ndarray:
    """[q; qd] at forward speed ``v`` with a lean and lean-rate perturbation, on the constraint manifold.

    The pitch solves the holonomic constraint (Newton), the dependent speeds ``A(q) qd = 0``.
    """
    man = model.manifest
    coords = man["coordinates"]
    pv = model.param_vector({**(p or {}), "v": v})
    par = dict(zip([e["name"] for e in man["parameters"]], pv))
    q = np.zeros(len(coords))
    q[coords.index("phi")] = lean
    dep = [coords.index(h["dependent"]) for h in man.get("holonomic", [])]
    q[dep] = par["lambda"]
    fsx = model.function("holonomic_residual").sx
    qs = ca.SX.sym("q", len(coords))
    jac = ca.Function("jf", [qs], [fsx(qs, pv), ca.jacobian(fsx(qs, pv), qs)[:, dep]])
    for _ in range(30):
        r, J = (np.asarray(a) for a in jac(q))
        if np.max(np.abs(r)) < 1e-15:
            break
        q[dep] -= np.linalg.solve(J, r.ravel())
    ind = [coords.index(s[:-2]) for s in man["independent_speeds"]]
    rest = [i for i in range(len(coords)) if i not in ind]
    qd = np.zeros(len(coords))
    qd[ind] = [{"phi": lean_rate, "th_R": -v / par["r_R"], "delta": steer_rate}[coords[i]] for i in ind]
    Am = model.constraint_matrix(q, p=pv)
    qd = full_speeds(Am, qd[ind], ind, rest)
    return np.r_[q, qd]


def lean_run(model: GeneratedModel, v: float, duration: float = 8.0, Ts: float = 0.01, substeps: int = 5,
             lean: float = 0.0, lean_rate: float = 0.5, steer_rate: float = 0.0, p: dict | None = None) -> dict:
    """Coast (no inputs) from a perturbed upright state at speed ``v``.

    Returns
    -------
    dict
        ``t``, ``q``, ``qd``, ``phi``, ``delta``, ``holonomic`` = ``|f(q)|``, ``nonholonomic`` = ``|A qd|``,
        ``energy`` = T + V, sampled every ``Ts``.
    """
    x0 = initial_state(model, v, lean, lean_rate, steer_rate, p)
    pv = model.param_vector({**(p or {}), "v": v})
    K = int(round(duration / Ts))
    step = _step(model, Ts / substeps, substeps)
    X, M = step.mapaccum(K)(x0, ca.DM.zeros(step.size1_in(1), K), ca.repmat(ca.DM(pv), 1, K))
    X = np.hstack([x0[:, None], np.asarray(X)]).T
    M = np.hstack([np.asarray(_monitor0(model, x0, pv))[:, None], np.asarray(M)]).T
    n = len(x0) // 2
    coords = model.manifest["coordinates"]
    return {"t": Ts * np.arange(K + 1), "q": X[:, :n], "qd": X[:, n:], "phi": X[:, coords.index("phi")],
            "delta": X[:, coords.index("delta")], "holonomic": M[:, 0], "nonholonomic": M[:, 1],
            "energy": M[:, 2]}


def _monitor0(model, x0: np.ndarray, pv: np.ndarray) -> np.ndarray:
    n = len(x0) // 2
    q, qd = x0[:n], x0[n:]
    return np.array([np.max(np.abs(model.holonomic_residual(q, p=pv))),
                     np.max(np.abs(model.constraint_matrix(q, p=pv) @ qd)),
                     model.kinetic_energy(q, qd, p=pv) + model.potential_energy(q, p=pv)])
