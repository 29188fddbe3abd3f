"""Cross-check of the three derivations: method against method on the constraint manifold.

For every input mode, at random states (on the constraint manifold), random inputs and
random parameter sets, the constrained accelerations of every pair of methods, the
reaction forces of Newton-Euler and Lagrange, and Kane's reduced (independent-speed)
equations against Lagrange's projected onto the same speeds must agree to ``tol``
(relative). Each method's accelerations must also satisfy the power balance
``dT/dt = P``, with ``T`` the bodies' kinetic energy and ``P`` the power of the loads (and
gravity) at their points (the constraint forces do no work on the manifold): a check per method
that goes through no other method's equations. (``A qdd + Adot qd = 0`` is recorded too, but
every method appends the same differentiated constraint rows, so it only checks the linear
solve.) A failure raises :class:`CrossCheckError` naming the model, the pair, the quantity and
the residual.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from .equations import Equations, sample_states, solve_numeric, system_function
from .model import Model, ModelError

if TYPE_CHECKING:
    from .spatial import Signals

DEFAULT_TOL = 1e-10
EPS = float(np.finfo(float).eps)
ALLOWANCE_CAP = 1e3  # at most this factor over tol for a method whose system is ill-conditioned


class CrossCheckError(ModelError):
    """Two derivation methods disagree."""


@dataclass
class PairResult:
    mode: str
    pair: str
    quantity: str
    residual: float


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    scale = max(float(np.linalg.norm(a)), float(np.linalg.norm(b)), 1.0)
    return float(np.linalg.norm(a - b) / scale)


def crosscheck(model: Model, equations: dict[tuple[str, str], Equations], signals: Signals, samples: int = 24,
               seed: int = 0, tol: float = DEFAULT_TOL) -> list[PairResult]:
    """Compare every method pair per mode; returns the worst residual of each comparison.

    Parameters
    ----------
    model : Model
    equations : dict
        ``{(method, mode): Equations}`` from the three methods.
    signals : spatial.Signals
        The SX symbols the equations are written in (evaluated as SX functions).
    samples : int
        Number of random states/parameter sets (at least 20).
    seed : int
        Seed of the random generator (fixed, so the manifest is reproducible).
    tol : float
        Largest accepted relative residual.
    """
    rng = np.random.default_rng(seed)
    states = sample_states(model, rng, samples, signals=signals)
    cfun = _constraint_functions(signals) if model.n_constraints else None
    results: list[PairResult] = []
    for mode in sorted({mode for _, mode in equations}):
        eqs = {meth: e for (meth, md), e in equations.items() if md == mode}
        ninp = len(next(iter(eqs.values())).inputs)
        u_values = [rng.normal(scale=5.0, size=ninp) for _ in states]
        sol = {meth: solve_numeric(model, e, states, u_values, signals) for meth, e in eqs.items()}
        n, m = model_dims(model)
        allow = {meth: _allowances(model, e, states, u_values, signals, tol) for meth, e in eqs.items()}
        for a, b in combinations(sorted(eqs), 2):
            both = np.maximum(allow[a], allow[b])
            res = max(_rel(x[:n], y[:n]) / al for x, y, al in zip(sol[a], sol[b], both))
            results.append(PairResult(mode, f"{a}~{b}", "qdd", res))
            if m and "kane" not in (a, b):
                res = max(_rel(x[n:n + m], y[n:n + m]) / al for x, y, al in zip(sol[a], sol[b], both))
                results.append(PairResult(mode, f"{a}~{b}", "lambda", res))
        if m and "kane" in eqs and "lagrange" in eqs:
            results += _reduced_check(model, eqs["lagrange"], eqs["kane"], states, u_values, mode, signals, cfun)
        power = _power_function(mode, eqs, signals)
        for meth in eqs:
            results.append(PairResult(mode, f"{meth}~constraint", "A qdd + Adot qd",
                                      _constraint_residual(model, states, sol[meth], cfun, allow[meth])))
            results.append(PairResult(mode, f"{meth}~energy", "power balance dT/dt = P",
                                      _power_residual(model, power, states, u_values, sol[meth], allow[meth])))
    _raise_above(model, results, tol)
    return results


def _allowances(model: Model, eqs: Equations, states: list[dict], u_values: list, signals: Signals,
                tol: float) -> list:
    """Per sample, ``max(1, N eps kappa / tol)`` of a method's system matrix (size N, condition number
    kappa): a stable solution is accurate to about ``N eps kappa``, so that method's residuals are
    divided by it (a pair's by the larger of the two) and an ill-conditioned system (Newton-Euler's
    reactions of a robot standing on its feet) does not fail a right model. The allowance is capped
    (``ALLOWANCE_CAP``): a near-singular system never excuses more than that factor."""
    f = system_function(eqs, signals)
    out = []
    for s, u in zip(states, u_values):
        K, _ = f(s["q"], s["qd"], u, [s["p"][p] for p in model.param_symbols])
        out.append(min(ALLOWANCE_CAP, max(1.0, K.shape[0] * EPS * np.linalg.cond(K) / tol)))
    return out


def model_dims(model: Model) -> tuple[int, int]:
    return model.nv, model.n_constraints


def _constraint_functions(signals: Signals):
    """(q, qd, p) -> (A, Adot qd) as numpy arrays."""
    if signals.A is None or signals.Adot_qd is None:
        raise ValueError("the signals carry no constraint rows (spatial.derive_all sets them)")
    f = signals.function("A_Adot", [signals.q, signals.qd, signals.p], [signals.A, signals.Adot_qd])
    return lambda q, qd, p: [v.full() for v in f(q, qd, p)]


def _constraint_residual(model: Model, states: list[dict], sol: list[np.ndarray], f, allow: list) -> float:
    """|A qdd + Adot qd| relative to |Adot qd| (over the sample's allowance): each method must satisfy
    the constraints."""
    if f is None:
        return 0.0
    worst = 0.0
    for s, z, al in zip(states, sol, allow):
        Am, b = (np.asarray(v, dtype=float) for v in f(s["q"], s["qd"], [s["p"][p] for p in model.param_symbols]))
        worst = max(worst, _rel(Am @ z[:model.nv], -b.ravel()) / al)
    return worst


def _power_function(mode: str, eqs: dict[str, Equations], sig: Signals):
    """``(q, qd, qdd, u, p) -> (dT/dq, dT/dqd, Q)``: kinetic energy gradients and the loads' generalized forces.

    ``T`` of the kinematics and the power ``P = qd . Q`` with the loads' and gravity's generalized forces
    (a load may depend on the accelerations, e.g. a motor's rotor inertia: ``(M - M_eff) qdd``),
    shared by the methods, so the balance tests each method's inertial side against ``T``.
    """
    sx: dict = next(e.sx for e in eqs.values() if "T" in e.sx)
    u = sig.u[mode]
    Q = sx["Q0"] + sx["D"] @ u + (sx["M"] - sx["M_eff"]) @ sig.qdd
    f = sig.function("power", [sig.q, sig.qd, sig.qdd, u, sig.p],
                    [ca.gradient(sx["T"], sig.q), ca.gradient(sx["T"], sig.qd), Q])
    return lambda *args: [v.full() for v in f(*args)]


def _power_residual(model: Model, f, states: list[dict], u_values: list, sol: list[np.ndarray],
                    allow: list) -> float:
    """|dT/dq qd + dT/dqd qdd - qd Q| over the sample's allowance, relative to its conditioning
    ``|dT/dq| |qd| + |dT/dqd| |qdd| + |qd| |Q|`` (at least 1): vectors accurate to a relative
    error e give dot products accurate to e times those norms, however the terms cancel."""
    n, worst = model.nv, 0.0
    for s, u, z, al in zip(states, u_values, sol, allow):
        gq, gqd, Q = (np.asarray(v, dtype=float).ravel()
                      for v in f(s["q"], s["qd"], z[:n], u, [s["p"][p] for p in model.param_symbols]))
        qd, qdd = np.asarray(s["qd"], dtype=float).ravel(), z[:n]
        scale = (np.linalg.norm(gq) * np.linalg.norm(qd) + np.linalg.norm(gqd) * np.linalg.norm(qdd)
                 + np.linalg.norm(qd) * np.linalg.norm(Q))
        worst = max(worst, abs(gq @ qd + gqd @ qdd - qd @ Q) / max(scale, 1.0) / al)
    return worst


def _reduced_check(model: Model, lag: Equations, kane: Equations, states: list[dict], u_values: list,
                   mode: str, signals, fA) -> list[PairResult]:
    """Kane's p reduced equations equal Lagrange's projected on the independent speeds.

    With qd = S nu (S = [I; -A_d^-1 A_i] in coordinate order), Kane's rows are
    S^T (M qdd + h - Q) = 0; compare the reduced mass matrix S^T M S and the rest.
    """
    n, m = model_dims(model)
    p = n - m
    ind, dep = model.speed_indices()
    fl, fk = system_function(lag, signals), system_function(kane, signals)
    worst_m, worst_f = 0.0, 0.0
    for s, u in zip(states, u_values):
        pv = [s["p"][k] for k in model.param_symbols]
        A = np.asarray(fA(s["q"], s["qd"], pv)[0], dtype=float)
        S = np.zeros((n, p))
        S[ind, :] = np.eye(p)
        S[dep, :] = -np.linalg.solve(A[:, dep], A[:, ind])
        KL, rL = fl(s["q"], s["qd"], u, pv)
        KK, rK = fk(s["q"], s["qd"], u, pv)
        ML, bL = KL[:n, :n], rL[:n]
        MK, bK = KK[:p, :], rK[:p]
        worst_m = max(worst_m, _rel(MK @ S, S.T @ ML @ S))
        worst_f = max(worst_f, _rel(bK.ravel(), S.T @ bL.ravel()))
    return [PairResult(mode, "kane~lagrange", "reduced mass matrix S^T M S", worst_m),
            PairResult(mode, "kane~lagrange", "reduced forcing S^T (Q - h)", worst_f)]


def crosscheck_tree(model: Model, equations: dict[tuple[str, str], Equations], trees: dict, signals: Signals,
                    samples: int = 24, seed: int = 1, tol: float = DEFAULT_TOL) -> list[PairResult]:
    """The recursive algorithms on the kinematic tree against Lagrange's equations.

    Per mode with a tree, at random states on the constraint manifold, random inputs and random
    parameter sets: the articulated-body accelerations and multipliers against the KKT solution
    of Lagrange's system, the composite-rigid-body mass matrix against the Hessian of the kinetic
    energy, the recursive Newton-Euler inverse dynamics at random accelerations against
    ``M qdd + Mdot qd - dT/dq - Q(u = 0)`` and its gravity form against ``dV/dq``.

    The accelerations and multipliers are two stable solutions of the same constrained system,
    which agree to about ``N eps kappa`` (``N`` and ``kappa`` the size and condition number of
    Lagrange's KKT matrix at the sample): their relative differences are divided by
    ``max(1, N eps kappa / tol)``, so an ill-conditioned sample state does not fail a right model.
    """
    rng = np.random.default_rng(seed)
    states = sample_states(model, rng, samples, signals=signals)
    sig = signals
    n, m = model_dims(model)
    results: list[PairResult] = []
    for mode, tr in sorted(trees.items()):
        lag = equations[("lagrange", mode)].sx
        pc = tr.pieces(sig, mode)
        u = sig.u[mode]
        zero_u = ca.DM.zeros(u.shape)
        id_lag = ca.substitute(lag["M_eff"] @ sig.qdd + lag["Mdot_qd"] - lag["G"] - lag["Q0"], u, zero_u)
        outs = [pc["qdd"], pc["lam"], lag["matrix"], lag["rhs"], pc["M"], lag["M"], pc["tau"], id_lag,
                ca.vertcat(pc["T"], pc["G"], pc["Mdot_qd"]), ca.vertcat(lag["T"], lag["G"], lag["Mdot_qd"])]
        if "tau_g" in pc:
            outs += [pc["tau_g"], ca.gradient(lag["V"], sig.q)]
        worst_T = 0.0
        f = sig.function("tree_check", [sig.q, sig.qd, sig.qdd, u, sig.p], outs)
        worst = {k: 0.0 for k in ("qdd", "lam", "M", "tau", "tau_g")}
        for s in states:
            pv = [s["p"][k] for k in model.param_symbols]
            uv = rng.normal(scale=5.0, size=u.shape[0])
            qdd_r = rng.normal(size=n)
            v = [np.asarray(x, dtype=float) for x in f(s["q"], s["qd"], qdd_r, uv, pv)]
            z = np.linalg.solve(v[2], v[3].ravel())
            allowed = max(1.0, v[2].shape[0] * EPS * np.linalg.cond(v[2]) / tol)
            worst["qdd"] = max(worst["qdd"], _rel(v[0].ravel(), z[:n]) / allowed)
            if m:
                worst["lam"] = max(worst["lam"], _rel(v[1].ravel(), z[n:n + m]) / allowed)
            worst["M"] = max(worst["M"], _rel(v[4], v[5]))
            worst["tau"] = max(worst["tau"], _rel(v[6].ravel(), v[7].ravel()))
            worst_T = max(worst_T, _rel(v[8].ravel(), v[9].ravel()))
            if "tau_g" in pc:
                worst["tau_g"] = max(worst["tau_g"], _rel(v[10].ravel(), v[11].ravel()))
        results.append(PairResult(mode, "articulated_body~lagrange", "qdd", worst["qdd"]))
        if m:
            results.append(PairResult(mode, "articulated_body~lagrange", "lambda", worst["lam"]))
        results.append(PairResult(mode, "composite_rigid_body~lagrange", "mass matrix", worst["M"]))
        results.append(PairResult(mode, "recursive_newton_euler~lagrange", "inverse dynamics", worst["tau"]))
        results.append(PairResult(mode, "tree_energy~lagrange", "T, dT/dq, Mdot qd", worst_T))
        if "tau_g" in pc:
            results.append(PairResult(mode, "recursive_newton_euler~lagrange", "generalized gravity dV/dq",
                                      worst["tau_g"]))
    _raise_above(model, results, tol)
    return results


def _raise_above(model: Model, results: list[PairResult], tol: float) -> None:
    for r in results:
        if not r.residual <= tol:
            raise CrossCheckError(f"cross-check failed for model {model.name!r}, mode {r.mode!r}: "
                                  f"{r.pair} disagree on {r.quantity}, relative residual {r.residual:.3e} "
                                  f"> {tol:.0e}")
