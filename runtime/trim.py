"""Trim: the equilibria and steady motions of any generated model, by name.

The unknowns are the model's coordinates ``q``, speeds ``qd`` and inputs ``u``, each named as in
the manifest (coordinates, ``<coordinate>_d`` for speeds, the input names of the mode). The user
fixes some of them to values and leaves the others free; the equations are

* the accelerations: ``qdd_i(q, qd, u) = a_i`` for the independent speeds (targets ``a_i``
  default zero: steady motion) and for any other speed the user gives a target for;
* the constraints: ``A(q) qd = 0`` (one row per constraint of the manifest) and the
  holonomic residuals ``f(q) = 0`` when the model has them, so a steady motion of a rolling
  model respects its constraints and its dependent speeds come out of ``A(q) qd = 0``;
* target outputs: ``y_j(q[, qd]) = y*_j`` for the entries of output functions the user names.

The residual and its exact Jacobian are one CasADi SX graph built from the generated
functions' SX (``GeneratedFunction.sx``), parameters embedded. The solver is SciPy's
least squares (``scipy.optimize.least_squares``) with CasADi's exact Jacobian: Levenberg-Marquardt
(MINPACK) when there are at least as many equations as free unknowns, the trust-region reflective
method otherwise (MINPACK needs the former). Both are globalized (a trust region or a damping
that shrinks the step until the residual falls), so they converge from guesses where a plain
Newton step diverges, and least squares covers square, over-determined (consistent, e.g. hover:
six accelerations for four thrusts) and under-determined systems alike, which a root finder
(CasADi's ``rootfinder`` needs a square system) or an NLP solver (IPOPT, an extra dependency
at run time, for what is a least-squares problem) does not. After it, the solution is judged:

* the largest residual above ``tol``: no solution (:class:`TrimError` naming the worst
  equations), unless ``solution='least_squares'`` accepts the best fit;
* a Jacobian of lower rank than the number of free unknowns: the solution is not unique
  (:class:`TrimError` naming the unknowns the equations leave undetermined, i.e. those that
  move along the Jacobian's null space), unless ``solution='min_norm'``, which takes the
  solution nearest the guess: Gauss-Newton with minimum-norm steps from the guess (exactly the
  nearest solution for equations linear in the unknowns, first-order nearest otherwise).

Residuals are in the equations' own units (accelerations, constraint speeds, outputs), so
``tol`` is absolute; the rank is decided on the Jacobian with its columns scaled to unit norm
(the unknowns' units differ; columns below ``rank_tol`` times the largest count as zero), with
singular values below ``rank_tol`` times the largest counting as zero.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np
import scipy.optimize

from runtime.model import GeneratedModel, ParamsLike

__all__ = ["TrimError", "TrimResult", "trim", "variable_names"]

Solution = Literal["exact", "least_squares", "min_norm"]
SOLUTIONS = ("exact", "least_squares", "min_norm")


class TrimError(ValueError):
    """No trim: no solution within tolerance, a non-unique one, or a badly posed request."""


@dataclass
class TrimResult:
    """A trimmed state and input.

    Attributes
    ----------
    q, qd, u : ndarray
        Full coordinates, speeds and inputs.
    values : dict
        Every unknown by name.
    free : list of str
        The unknowns solved for.
    residual : ndarray
        The equations' residuals at the solution, named by ``equations``.
    equations : list of str
        What each residual row is (``"acceleration x_d"``, ``"constraint lam1"``, ...).
    residual_max : float
        ``max |residual|``.
    rank : int
        Rank of the Jacobian with respect to the free unknowns (columns scaled to unit norm).
    undetermined : list of str
        Free unknowns the equations leave undetermined (empty when the solution is unique).
    p : ndarray
        The parameter vector.
    """

    q: np.ndarray
    qd: np.ndarray
    u: np.ndarray
    values: dict
    free: list
    residual: np.ndarray
    equations: list
    residual_max: float
    rank: int
    undetermined: list = field(default_factory=list)
    p: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def state(self, model: GeneratedModel) -> np.ndarray:
        """The plant state ``[q; nu]`` (``nu``: the independent speeds, as in :mod:`runtime.plant`)."""
        from runtime.plant import ConstrainedPlant

        return np.r_[self.q, self.qd[ConstrainedPlant(model).independent]]


def _mode_functions(model: GeneratedModel, mode: str | None) -> tuple[str, list[str]]:
    """The forward-dynamics function of the input mode and its input names."""
    modes = model.manifest["inputs"]
    if mode is None:
        mode = "torque" if "torque" in modes else next(iter(modes))
    if mode not in modes:
        raise TrimError(f"model {model.name!r} has no input mode {mode!r}; modes: {', '.join(modes)}")
    return ("forward_dynamics" if mode == "torque" else f"forward_dynamics_{mode}"), list(modes[mode])


def variable_names(model: GeneratedModel, mode: str | None = None) -> tuple[list[str], list[str], list[str]]:
    """Names of the coordinates, speeds and inputs (of ``mode``) that :func:`trim` accepts."""
    coords = list(model.manifest["coordinates"])
    speeds = list(model.manifest.get("speeds") or [c + "_d" for c in coords])
    return coords, speeds, _mode_functions(model, mode)[1]


def trim(model: GeneratedModel, fixed: Mapping[str, float], free: Sequence[str] | None = None, *,
         accelerations: Mapping[str, float] | None = None,
         outputs: Mapping[str, Sequence[float | None]] | None = None,
         guess: Mapping[str, float] | None = None, p: ParamsLike = None, mode: str | None = None,
         solution: Solution = "exact", tol: float = 1e-9, rank_tol: float = 1e-9) -> TrimResult:
    """Solve for an equilibrium or a steady motion (module docstring).

    Parameters
    ----------
    model : GeneratedModel
    fixed : mapping
        Unknowns held at given values, by name (coordinates, speeds ``<coordinate>_d``, inputs).
    free : sequence of str, optional
        The unknowns to solve for; default: every one not fixed. Unknowns in neither stay at
        their ``guess`` (default 0).
    accelerations : mapping, optional
        Target accelerations by speed name (default: zero for every independent speed; a
        dependent speed's acceleration is constrained only when named here).
    outputs : mapping, optional
        ``{output function: values}``, one value per output row, None (or NaN) where free.
    guess : mapping, optional
        Starting values of free unknowns (default 0); with ``solution='min_norm'`` the point
        the solution is nearest to.
    p : parameters (None, dict of overrides, or full vector)
    mode : str, optional
        Input mode (default ``'torque'`` when the model has it).
    solution : {'exact', 'least_squares', 'min_norm'}
        ``exact``: a unique solution with every residual below ``tol``; ``least_squares``:
        the best fit, whatever its residual (still unique); ``min_norm``: the solution nearest
        the guess when the equations leave unknowns undetermined.
    tol : float
        Largest accepted residual (absolute, in the equations' units).
    rank_tol : float
        Relative singular-value threshold of the rank decision.

    Returns
    -------
    TrimResult

    Raises
    ------
    TrimError
        Unknown names, a name both fixed and free, no solution (naming the worst equations),
        or unknowns left undetermined (naming them).
    """
    if solution not in SOLUTIONS:
        raise TrimError(f"solution must be one of {SOLUTIONS}, got {solution!r}")
    coords, speeds, inputs = variable_names(model, mode)
    names = coords + speeds + inputs
    fixed, guess, targets = dict(fixed), dict(guess or {}), dict(accelerations or {})
    free_names = [n for n in names if n not in fixed] if free is None else list(free)
    for what, given in (("fixed", list(fixed)), ("free", free_names), ("guess", list(guess)),
                        ("accelerations", list(targets))):
        allowed = speeds if what == "accelerations" else names
        bad = [n for n in given if n not in allowed]
        if bad:
            raise TrimError(f"trim({model.name}): {what} names {bad} are not among the model's "
                            f"{'speeds' if what == 'accelerations' else 'coordinates, speeds and inputs'}: "
                            f"{', '.join(allowed)}")
    both = sorted(set(fixed) & set(free_names))
    if both:
        raise TrimError(f"trim({model.name}): {both} are both fixed and free")
    if not free_names:
        raise TrimError(f"trim({model.name}): nothing is free to solve for")
    pv = model.param_vector(p)
    base = np.array([float(fixed.get(n, guess.get(n, 0.0))) for n in names])
    idx = [names.index(n) for n in free_names]
    w = ca.SX.sym("w", len(idx))
    full = ca.SX(base)
    for j, i in enumerate(idx):
        full[i] = w[j]
    n_q, n_v = len(coords), len(speeds)
    q, qd, u = full[:n_q], full[n_q:n_q + n_v], full[n_q + n_v:]
    r, eq_names = _equations(model, mode, q, qd, u, pv, targets, outputs or {}, speeds)
    if len(eq_names) == 0:
        raise TrimError(f"trim({model.name}): no equations (no accelerations, constraints or outputs to meet)")
    F = ca.Function("trim_residual", [w], [r, ca.jacobian(r, w)])
    w0 = base[idx]
    w_sol = _solve(F, w0, solution)
    res, J = (np.asarray(v, dtype=float) for v in F(w_sol))
    res = res.ravel()
    worst = float(np.max(np.abs(res)))
    if not np.all(np.isfinite(res)):
        raise TrimError(f"trim({model.name}): the equations are not finite at the solution found "
                        f"({_describe(free_names, w_sol)})")
    if worst > tol and solution != "least_squares":
        order = np.argsort(-np.abs(res))[:3]
        raise TrimError(f"trim({model.name}): no solution within tol = {tol:g}: the worst equations are "
                        + ", ".join(f"{eq_names[i]} (residual {res[i]:.3e})" for i in order)
                        + f"; {len(eq_names)} equations in {len(idx)} free unknowns, best fit at "
                        f"{_describe(free_names, w_sol)}")
    rank, undetermined = _rank(J, free_names, rank_tol)
    if undetermined and solution != "min_norm":
        raise TrimError(f"trim({model.name}): the equations ({len(eq_names)}, rank {rank}) leave "
                        f"{len(idx) - rank} of {len(idx)} free unknowns undetermined; these move without changing "
                        f"them: {', '.join(undetermined)}. Fix some of them, or pass solution='min_norm' for the "
                        f"solution nearest the guess")
    vals = base.copy()
    vals[idx] = w_sol
    return TrimResult(q=vals[:n_q], qd=vals[n_q:n_q + n_v], u=vals[n_q + n_v:], values=dict(zip(names, vals)),
                      free=free_names, residual=res, equations=eq_names, residual_max=worst, rank=rank,
                      undetermined=undetermined, p=pv)


def _equations(model: GeneratedModel, mode: str | None, q, qd, u, pv: np.ndarray, targets: dict,
               outputs: Mapping, speeds: list[str]) -> tuple[ca.SX, list[str]]:
    """Residual rows and their names: accelerations, constraints, holonomic residuals, outputs."""
    fd_name, _ = _mode_functions(model, mode)
    man = model.manifest
    qdd = model.function(fd_name).sx(q, qd, u, pv)
    independent = list(man.get("independent_speeds") or speeds)
    acc = {s: 0.0 for s in independent}
    acc.update({s: float(v) for s, v in targets.items()})
    rows, names = [], []
    for s in speeds:
        if s in acc:
            rows.append(qdd[speeds.index(s)] - acc[s])
            names.append(f"acceleration {s}")
    constraints = list(man.get("constraints", []))
    if constraints:
        rows.append(model.constraint_matrix.sx(q, pv) @ qd)
        names += [f"constraint {c} (A qd)" for c in constraints]
    if "holonomic_residual" in model.functions:
        rows.append(model.holonomic_residual.sx(q, pv))
        names += [f"holonomic {h['name']} (position)" for h in man.get("holonomic", [])]
    for fname, values in outputs.items():
        f = model.function(fname).sx
        if f.n_out() != 1 or f.name_in(0) != "q" or f.n_in() not in (2, 3):
            raise TrimError(f"trim({model.name}): {fname!r} is not an output function (q[, qd], p) -> y")
        y = f(q, qd, pv) if f.n_in() == 3 else f(q, pv)
        target = [np.nan if v is None else float(v) for v in values]
        if len(target) != y.shape[0]:
            raise TrimError(f"trim({model.name}): outputs[{fname!r}] needs {y.shape[0]} values (None where free), "
                            f"got {len(target)}")
        for i, v in enumerate(target):
            if np.isfinite(v):
                rows.append(y[i] - v)
                names.append(f"output {fname}[{i}]")
    return (ca.vertcat(*rows) if rows else ca.SX(0, 1)), names


def _solve(F: ca.Function, w0: np.ndarray, solution: str) -> np.ndarray:
    """Trust-region least squares (or minimum-norm Gauss-Newton from the guess)."""
    def fun(w):
        return np.asarray(F(w)[0], dtype=float).ravel()

    def jac(w):
        return np.asarray(F(w)[1], dtype=float)

    if solution == "min_norm":
        return _min_norm_gauss_newton(fun, jac, w0)
    n_eq = F.size1_out(0)
    method = "lm" if n_eq >= w0.size else "trf"  # Levenberg-Marquardt needs at least as many equations
    out = scipy.optimize.least_squares(fun, w0, jac=jac, method=method, x_scale="jac",
                                       xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200 * (w0.size + 1))
    return np.asarray(out.x, dtype=float)


def _min_norm_gauss_newton(fun, jac, w0: np.ndarray, iterations: int = 100) -> np.ndarray:
    """Gauss-Newton with minimum-norm steps (``lstsq``) and backtracking on ``|r|^2``."""
    w = w0.astype(float).copy()
    r = fun(w)
    for _ in range(iterations):
        step = np.linalg.lstsq(jac(w), -r, rcond=None)[0]
        t, cost = 1.0, float(r @ r)
        while t > 1e-8:
            rn = fun(w + t * step)
            if np.all(np.isfinite(rn)) and float(rn @ rn) < cost or cost == 0.0:
                break
            t /= 2
        else:
            break
        w, r = w + t * step, rn
        if np.max(np.abs(t * step), initial=0.0) <= 1e-15 * (1 + np.max(np.abs(w), initial=0.0)):
            break
    return w


def _rank(J: np.ndarray, free: list[str], rank_tol: float) -> tuple[int, list[str]]:
    """Rank of ``J`` (columns scaled to unit norm) and the unknowns along its null space.

    Columns below ``rank_tol`` times the largest are zero: the unknown does not enter the equations.
    """
    norms = np.linalg.norm(J, axis=0)
    dead = norms <= rank_tol * np.max(norms, initial=0.0)  # round-off columns: scaling would make them count
    Js = np.where(dead, 0.0, J / np.where(dead, 1.0, norms))
    _, s, Vt = np.linalg.svd(Js)
    s_max = s[0] if s.size else 0.0
    rank = int(np.sum(s > rank_tol * s_max)) if s_max > 0 else 0
    null = Vt[rank:].T  # (n_free, n_free - rank), in scaled columns (same directions per unknown)
    moving = np.linalg.norm(null, axis=1) > 1e-6 if null.size else np.zeros(len(free), bool)
    return rank, [n for n, mv in zip(free, moving | dead) if mv]


def _describe(names: list[str], w: np.ndarray) -> str:
    return ", ".join(f"{n} = {v:.6g}" for n, v in zip(names, w))
