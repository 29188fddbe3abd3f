"""Back to hover: the slung-load quadrotor of ``quadrotor_slung.py`` under LQR and under the MPC.

Run from this folder, after ``eomc derive quadrotor_slung.py --out build``::

    python hover.py            # writes hover_lqr.png, hover_mpc.png and prints the numbers

The functions take the loaded model, so the test suite runs them on a model it derived itself
(with fewer runs and a shorter horizon).
"""

from __future__ import annotations

import argparse
from typing import Literal

import numpy as np

import runtime
import runtime.plot
from runtime.mpc import LTVMPC, MPCSettings
from runtime.state_feedback import FeedbackRun, StateFeedbackLoop, lqr, plant_dynamics, state_names

TS = 0.02  # controller period [s]
COORDS = ["x", "y", "z", "psi", "theta", "phi", "alpha", "beta"]
Q = np.r_[10.0, 10.0, 10.0, 1.0, 1.0, 1.0, 5.0, 5.0, np.ones(8)]  # positions, angles, swing, then speeds
R = np.ones(4)
THRUST_RANGE = (0.9, 1.1)  # the rotors' thrust range, as fractions of the hover thrust


def hover(model: runtime.GeneratedModel) -> runtime.TrimResult:
    """Hover at the origin: everything at rest, the four thrusts solved for."""
    rest = {c: 0.0 for c in COORDS} | {c + "_d": 0.0 for c in COORDS}
    return runtime.trim(model, rest)


def start(model: runtime.GeneratedModel, point: runtime.TrimResult, offset: float = 0.3,
          swing_deg: float = 10.0) -> np.ndarray:
    """The initial state: ``offset`` metres off along x and the load swung by ``swing_deg`` about B.x."""
    z0 = point.state(model)
    names = state_names(model)
    z0[names.index("x")] += offset
    z0[names.index("alpha")] += np.radians(swing_deg)
    return z0


def lqr_runs(model: runtime.GeneratedModel, point: runtime.TrimResult, *, runs: int = 200, steps: int = 300,
             sigma: float = 0.005, latency_steps: int = 1, backend: Literal["c", "sx"] = "c"):
    """The LQR loop, many runs in one compiled call: the nominal run first (no noise, delay or
    limits), then runs with measurement noise (``sigma`` on every state), ``latency_steps`` of
    delay and the thrusts limited to ``THRUST_RANGE``, each with its own seed."""
    design = lqr(model, point, Q, R, TS)
    loop = StateFeedbackLoop(model, backend=backend)
    lo, hi = (f * point.u for f in THRUST_RANGE)
    rest = [FeedbackRun(design.K, sigma=sigma, seed=i, latency_steps=latency_steps, u_min=lo, u_max=hi)
            for i in range(1, runs)]
    reference = np.r_[design.z0, design.u0]
    results = loop.simulate(start(model, point), reference, [FeedbackRun(design.K), *rest], Ts=TS, steps=steps,
                            trace=True)
    return design, loop, results


def mpc_run(model: runtime.GeneratedModel, point: runtime.TrimResult, loop: StateFeedbackLoop, *,
            steps: int = 300, horizon: int = 20, jit: bool = False):
    """The OSQP MPC (thrusts bounded to ``THRUST_RANGE``) on the same plant, from Python each period.

    ``jit=True`` compiles the horizon linearization: faster per step, after a one-time gcc build that
    for this model outweighs a run of a few hundred steps on CasADi's virtual machine.
    """
    lo, hi = (f * point.u for f in THRUST_RANGE)
    settings = MPCSettings(horizon=horizon, Ts=TS, Q=np.diag(Q), R=np.diag(R), u_min=lo, u_max=hi, jit=jit)
    mpc = LTVMPC(plant_dynamics(model, point.p), settings)
    z_ref, u_ref = point.state(model), point.u
    run = loop.simulate_python(start(model, point), np.r_[z_ref, u_ref], FeedbackRun(np.zeros(loop.n_theta)),
                               Ts=TS, steps=steps, controller=lambda k, z: mpc.step(z, z_ref, u_ref))
    return mpc, run


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="The slung-load quadrotor back to hover: LQR and MPC, with plots.")
    ap.add_argument("folder", nargs="?", default="build/quadrotor_slung", help="the generated model folder")
    ap.add_argument("--runs", type=int, default=200, help="LQR runs in the one compiled call")
    ap.add_argument("--steps", type=int, default=300, help="controller periods per run")
    ap.add_argument("--backend", choices=["c", "sx"], default="c", help="the loop as C or on CasADi's VM")
    args = ap.parse_args(argv)
    model = runtime.load(args.folder)
    point = hover(model)
    mass = sum(model.param(k) for k in ("m", "m_L"))
    print(f"hover thrusts {point.u} N; (m + m_L) g / 4 = {mass * model.param('g') / 4:.6f} N")
    design, loop, res = lqr_runs(model, point, runs=args.runs, steps=args.steps, backend=args.backend)
    print(f"LQR: {len(res.final)} runs of {res.trace['t'][-1]:.0f} s in {res.seconds:.2f} s; "
          f"final |x| at most {np.abs(res.final[:, 0]).max():.2e} m, "
          f"thrust limit active {100 * res.saturated_fraction.mean():.1f} % of periods")
    fig, _ = runtime.plot.run(res, model=model, states=["x", "z", "theta", "alpha"], run=None, alpha=0.3,
                              reference=design.z0)
    fig.savefig("hover_lqr.png")
    mpc, run = mpc_run(model, point, loop, steps=args.steps)
    print(f"MPC: median step {1e3 * np.median(run.step_time[1:]):.2f} ms, fallbacks {mpc.stats.fallbacks}, "
          f"final |x| {abs(run.x[-1, 0]):.2e} m")
    fig, _ = runtime.plot.run(run, model=model, states=["x", "z", "theta", "alpha"], reference=design.z0)
    fig.savefig("hover_mpc.png")


if __name__ == "__main__":
    main()
