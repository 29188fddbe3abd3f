"""A generated model inside your own CasADi code: expressions, an integrator, an Opti plan.

Nothing here needs eomc's runtime beyond finding the files: a ``.casadi`` file is a
serialized CasADi ``Function`` that ``casadi.Function.load`` reads in any CasADi 3.8 program.

    python examples/casadi_interop.py
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np

GENERATED = Path(__file__).resolve().parents[1] / "generated"


# -- 1. acados-style: CasADi expressions from Function.call on symbols --------------------
def leonard_ode() -> dict:
    """Leonard's ODE ``[q, qd]' = [qd, qdd(q, qd, u, p)]`` as SX expressions.

    These are the fields an acados ``AcadosModel`` takes (``x``, ``u``, ``p``,
    ``f_expl_expr``; ``xdot`` and ``f_impl_expr`` for the implicit form).
    """
    fd = ca.Function.load(str(GENERATED / "leonard" / "forward_dynamics.casadi"))
    q, qd = ca.SX.sym("q", 3), ca.SX.sym("qd", 3)
    u = ca.SX.sym("u", fd.size1_in(2))  # wheel torques [C_R, C_L]
    p = ca.SX.sym("p", fd.size1_in(3))  # parameters, in the manifest's order
    (qdd,) = fd.call([q, qd, u, p])  # SX in, SX out: the expressions are inlined
    x, xdot = ca.vertcat(q, qd), ca.SX.sym("xdot", 6)
    f_expl = ca.vertcat(qd, qdd)
    return {"x": x, "u": u, "p": p, "xdot": xdot, "f_expl_expr": f_expl, "f_impl_expr": xdot - f_expl}


# -- 2. a CasADi integrator (CVODES) on the generated dynamics ------------------------------
def simulate(x0: np.ndarray, u: np.ndarray, p: np.ndarray, t_end: float) -> np.ndarray:
    """State at ``t_end`` from ``x0`` with the inputs ``u`` held, by CVODES."""
    m = leonard_ode()
    dae = {"x": m["x"], "p": ca.vertcat(m["u"], m["p"]), "ode": m["f_expl_expr"]}
    sim = ca.integrator("sim", "cvodes", dae, 0.0, t_end, {"abstol": 1e-12, "reltol": 1e-12})
    return np.asarray(sim(x0=x0, p=np.concatenate([u, p]))["xf"]).ravel()


# -- 3. casadi.Opti: a plan with the generated function called on MX decision variables ----
def plan_turn(p: np.ndarray, speed: float = 1.0, yaw_rate: float = 0.3, t_end: float = 2.0,
              steps: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Least-effort piecewise-constant torques that bring Leonard from rest to a turn.

    Multiple shooting with one RK4 step per interval; the final forward speed (along the
    body, ``s2``) is ``speed`` and the final yaw rate is ``yaw_rate`` (clockwise positive).

    Returns
    -------
    U : (steps, 2) numpy.ndarray
        Torques ``[C_R, C_L]`` per interval [N m].
    X : (steps + 1, 6) numpy.ndarray
        Planned states ``[x, y, phi, xd, yd, phid]``.
    """
    fd = ca.Function.load(str(GENERATED / "leonard" / "forward_dynamics.casadi"))
    h = t_end / steps

    def f(x, u):  # on MX symbols, fd(...) is a call node: the SX graph stays one function
        return ca.vertcat(x[3:], fd(x[:3], x[3:], u, p))

    opti = ca.Opti()
    X, U = opti.variable(6, steps + 1), opti.variable(2, steps)
    opti.subject_to(X[:, 0] == 0)
    for k in range(steps):
        xk, uk = X[:, k], U[:, k]
        k1 = f(xk, uk)
        k2 = f(xk + h / 2 * k1, uk)
        k3 = f(xk + h / 2 * k2, uk)
        k4 = f(xk + h * k3, uk)
        opti.subject_to(X[:, k + 1] == xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    phi, xd, yd = X[2, -1], X[3, -1], X[4, -1]
    opti.subject_to(xd * ca.sin(phi) + yd * ca.cos(phi) == speed)  # forward speed (eq. 22)
    opti.subject_to(X[5, -1] == yaw_rate)
    opti.minimize(ca.sumsqr(U))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-10})
    sol = opti.solve()
    return np.asarray(sol.value(U)).T, np.asarray(sol.value(X)).T


def main() -> None:
    import runtime

    leo = runtime.load("leonard")
    p = leo.params
    U, X = plan_turn(p)
    x_end = simulate(X[0], U[0], p, 0.1)  # the first interval again, by CVODES
    print(f"planned torques (first, last) [N m]: {U[0].round(3)}, {U[-1].round(3)}")
    print(f"final forward speed {X[-1, 3] * np.sin(X[-1, 2]) + X[-1, 4] * np.cos(X[-1, 2]):.6f} m/s, "
          f"yaw rate {X[-1, 5]:.6f} rad/s")
    print(f"CVODES over the first interval vs the plan: {np.abs(x_end - X[1]).max():.2e}")


if __name__ == "__main__":
    main()
