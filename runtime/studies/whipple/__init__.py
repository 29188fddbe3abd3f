"""Whipple bicycle study: the benchmark of Meijaard et al. (2007) from the generated model.

``python -m runtime report whipple`` writes the four matrices of the linearized equations
beside the published ones, the eigenvalues against forward speed (the paper's Fig. 3), the
weave and capsize speeds, and simulations of the nonlinear model (self-stable at 5 m/s, a
growing weave at 3 m/s, coasting with constant energy) with their constraint residuals.
Everything is computed from ``generated/whipple`` (``benchmark_matrices``, ``linear_model``,
``forward_dynamics`` and friends); nothing here knows the equations.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from runtime.report import Report

from .analysis import PUBLISHED, benchmark, eigenvalues, stability_bounds
from .simulation import lean_run

__all__ = ["run_report", "PARTS", "benchmark", "eigenvalues", "stability_bounds", "lean_run", "envelope_ratio"]

PARTS = ("matrices", "eigenvalues", "simulation")
WHERE = "Meijaard, Papadopoulos, Ruina, Schwab (2007), Proc. R. Soc. A 463, section 4 and Table 2"


def run_report(out: Path, quick: bool = False, only: str | None = None) -> Report:
    """Run the study and write ``out/report.md``, ``report.json`` and the figures.

    Parameters
    ----------
    out : Path
        Output folder (created).
    quick : bool
        A coarser speed grid and shorter simulations.
    only : str, optional
        One part of :data:`PARTS`.

    Returns
    -------
    runtime.report.Report
    """
    if only is not None and only not in PARTS:
        raise ValueError(f"run_report: only must be one of {PARTS}, got {only!r}")
    from runtime.model import load

    model = load("whipple")
    rep = Report("whipple", "Whipple bicycle: the Meijaard et al. (2007) benchmark from the generated model")
    seconds = {}
    for part in PARTS if only is None else (only,):
        t0 = time.perf_counter()
        {"matrices": _matrices, "eigenvalues": _eigenvalues, "simulation": _simulation}[part](model, rep, quick)
        seconds[part] = round(time.perf_counter() - t0, 3)
    rep.meta = {"quick": quick, "only": only, "seconds": seconds}
    rep.write(Path(out))
    print(rep.summary())
    return rep


def _matrices(model, rep, quick: bool) -> None:
    from runtime.report import Entry

    ours = benchmark(model)
    rows = ["| matrix | entry | published | ours | relative difference |", "|---|---|---|---|---|"]
    for name, pub in PUBLISHED.items():
        for i in range(2):
            for j in range(2):
                val, ref = float(ours[name][i, j]), float(pub[i, j])
                rep.add(Entry(id=f"{name}_{i + 1}{j + 1}", values={"generated": val}, default="generated", thesis=ref,
                              where=WHERE, group=name, rtol=1e-12, atol=1e-12 * float(np.max(np.abs(pub)))))
                rel = abs(val - ref) / abs(ref) if ref else abs(val - ref)
                rows.append(f"| {name} | {i + 1}{j + 1} | {ref:.14g} | {val:.14g} | {rel:.1e} |")
    rep.add_section("Linearized equations M qdd + v C1 qd + (g K0 + v^2 K2) q = f, q = [phi, delta]",
                    "\n".join(rows) + "\n\nTolerance of the verdicts: 1e-12 relative (zero entries: 1e-12 of the "
                    "matrix's largest entry).")


def _eigenvalues(model, rep, quick: bool) -> None:
    from runtime.report import Entry, new_figure

    speeds = np.linspace(0.0, 10.0, 51 if quick else 201)
    ev = eigenvalues(model, speeds)
    weave, capsize = stability_bounds(model)
    for ident, val, printed in (("weave_speed", weave, "4.292382536"), ("capsize_speed", capsize, "6.024262015")):
        rep.add(Entry(id=ident, values={"generated": val}, default="generated", thesis=float(printed),
                      printed=printed, unit="m/s", where=WHERE, group="speeds", rtol=1e-8))
    fig, ax = new_figure()
    ax.plot(speeds, ev.real, "k.", ms=2.5)
    ax.plot(speeds, np.abs(ev.imag), ".", color="0.6", ms=2.0)
    ax.axhline(0.0, color="k", lw=0.5)
    for v in (weave, capsize):
        ax.axvline(v, color="tab:blue", lw=0.7, ls="--")
    ax.axvspan(weave, capsize, color="tab:blue", alpha=0.08)
    ax.set(xlabel="forward speed v [m/s]", ylabel="eigenvalue [1/s]", ylim=(-10, 10), xlim=(0, 10),
           title="Real parts (black), |imaginary parts| (grey)")
    rep.add_figure("eigenvalues", fig, f"Eigenvalues of linear_model against speed (the paper's Fig. 3); "
                   f"self-stable between the weave speed {weave:.9f} m/s and the capsize speed {capsize:.9f} m/s.")
    rep.add_section("Self-stable speed range",
                    f"weave speed {weave:.10f} m/s (published 4.292382536), capsize speed {capsize:.10f} m/s "
                    "(published 6.024262015): from the eigenvalues of linear_model(p) at runtime speeds v.")


def _simulation(model, rep, quick: bool) -> None:
    from runtime.report import Entry, new_figure

    duration = 4.0 if quick else 8.0
    # at 3 m/s the weave grows by about e^1.7 per second: a small kick and a short run stay clear of a fall
    runs = {5.0: lean_run(model, 5.0, duration=duration, lean_rate=0.5),
            3.0: lean_run(model, 3.0, duration=2.5, lean_rate=0.05)}
    coast = lean_run(model, 5.0, duration=duration, lean_rate=0.0, lean=0.0, steer_rate=0.0)
    fig, axes = new_figure(1, 2, height=3.6)
    for v, r in runs.items():
        axes[0].plot(r["t"], np.degrees(r["phi"]), label=f"v = {v:g} m/s")
        axes[1].plot(r["t"], np.degrees(r["delta"]), label=f"v = {v:g} m/s")
    axes[0].set(xlabel="t [s]", ylabel="lean phi [deg]", title="Lean after a lean-rate kick (0.5 / 0.05 rad/s)")
    axes[1].set(xlabel="t [s]", ylabel="steer delta [deg]", title="Steer")
    axes[0].legend()
    rep.add_figure("lean_runs", fig, "Nonlinear model (generated forward_dynamics, RK4): the lean perturbation "
                   "decays at 5 m/s (self-stable) and grows at 3 m/s (weave unstable).")
    fig, axes = new_figure(1, 2, height=3.6)
    for v, r in runs.items():
        axes[0].semilogy(r["t"], np.maximum(r["holonomic"], 1e-18), label=f"|f(q)|, v = {v:g}")
        axes[0].semilogy(r["t"], np.maximum(r["nonholonomic"], 1e-18), "--", label=f"|A qd|, v = {v:g}")
    axes[0].set(xlabel="t [s]", ylabel="residual", title="Constraint residuals")
    axes[0].legend(fontsize=7)
    axes[1].plot(coast["t"], coast["energy"] - coast["energy"][0], label="coasting, upright")
    axes[1].plot(runs[5.0]["t"], runs[5.0]["energy"] - runs[5.0]["energy"][0], label="coasting after the kick")
    axes[1].set(xlabel="t [s]", ylabel="E(t) - E(0) [J]", title="Total energy T + V, no inputs")
    axes[1].legend(fontsize=7)
    rep.add_figure("residuals_energy", fig, "Holonomic and nonholonomic constraint residuals over the runs, "
                   "and the change of total energy while coasting without inputs.")
    worst = max(max(r["holonomic"].max(), r["nonholonomic"].max()) for r in (*runs.values(), coast))
    drift = max(abs(r["energy"] - r["energy"][0]).max() / abs(r["energy"][0]) for r in (runs[5.0], coast))
    growth5 = envelope_ratio(runs[5.0])
    growth3 = envelope_ratio(runs[3.0])
    rep.add(Entry(id="lean_5mps_decays", values={"generated": growth5}, default="generated", thesis=1.0,
                  relation="<", where="self-stable at 5 m/s (Table 2 range)", group="simulation",
                  note="ratio of the lean envelope in the last quarter of the run to the first"))
    rep.add(Entry(id="lean_3mps_grows", values={"generated": growth3}, default="generated", thesis=1.0,
                  relation=">", where="weave unstable at 3 m/s", group="simulation",
                  note="ratio of the lean envelope in the last quarter of the run to the first"))
    rep.add(Entry(id="constraint_residual", values={"generated": worst}, default="generated", kind="check",
                  baseline=1e-9, relation="<", group="simulation",
                  where="bound of ours: holonomic and nonholonomic residuals, all runs (not a published number)"))
    rep.add(Entry(id="energy_drift", values={"generated": drift}, default="generated", kind="check",
                  baseline=1e-9, relation="<", group="simulation",
                  where="bound of ours: relative change of T + V while coasting (not a published number)"))


def envelope_ratio(run: dict) -> float:
    """``max |phi|`` over the last quarter of a run divided by that over the first quarter."""
    t, phi = run["t"], np.abs(run["phi"])
    quarter = t[-1] / 4
    return float(phi[t >= t[-1] - quarter].max() / phi[t <= quarter].max())


from runtime.studies import Study, register  # noqa: E402


def demo() -> None:
    """The quick bicycle report (matrices, speeds, short runs)."""
    run_report(out=Path("reports") / "demo" / "whipple", quick=True)


register(Study("whipple", "Whipple bicycle: the Meijaard et al. (2007) benchmark from the generated model",
               run_report, parts=PARTS, demo=demo, order=40))
